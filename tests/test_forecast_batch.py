"""forecast-batch: a requests table in, partitioned parquet out; the same output serially and on a local
cluster, equal to the forecaster's own forecasts; bad input refused on one line."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tlprob.distributed import runner
from tlprob.errors import DataError
from tlprob.inference import batch as fb
from tlprob.inference.forecaster import Forecaster
from tlprob.inference.request import ForecastRequest, requests_from_tracks

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def request_120(corpus, corpus_windows):
    short, _ = corpus_windows
    idx = np.sort(np.random.default_rng(3).choice(len(short.meta), 120, replace=False))
    meta = short.meta.iloc[idx]
    return requests_from_tracks(corpus.tracks, meta["trip_id"].to_numpy(), meta["t0"].to_numpy(), lookback=10.0)


def test_requests_table_round_trip(request_120, tmp_path):
    path = tmp_path / "requests.parquet"
    fb.requests_frame(request_120).to_parquet(path, index=False)
    back = fb.request_from_frame(pd.read_parquet(path))
    assert request_120.fv_present.any() and not request_120.fv_present.all()
    for f in fields(ForecastRequest):
        want, got = getattr(request_120, f.name), getattr(back, f.name)
        if want is None:
            assert got is None, f.name
        else:
            np.testing.assert_array_equal(got, want, err_msg=f.name)


def test_requests_table_errors_name_the_row():
    frame = pd.DataFrame({"trip_id": [1, 2], "tod": [8.0, 8.0], "d_hist": [[50.0] * 10, [40.0] * 10]})
    with pytest.raises(DataError, match="needs v_hist") as info:
        fb.request_from_frame(frame, "r.parquet")
    assert info.value.rule == "missing_column"
    frame["v_hist"] = [[10.0] * 10, [10.0] * 9]
    with pytest.raises(DataError, match="holds 9 values") as info:
        fb.request_from_frame(frame, "r.parquet", first_row=100)
    assert info.value.row == 101 and info.value.column == "v_hist"
    frame["v_hist"] = [[10.0] * 10, [-1.0] * 10]
    with pytest.raises(DataError) as info:
        fb.request_from_frame(frame, "r.parquet", first_row=100)
    assert info.value.rule == "negative_speed" and info.value.row == 101


@pytest.mark.slow
def test_forecast_batch_is_the_same_serially_and_on_a_cluster(request_120, corpus, tmp_path):
    """Three partitions of two batches each: every batch equals Forecaster.forecast with its documented
    seed, and a 2-worker local cluster writes the same files as a serial run."""
    path = tmp_path / "requests.parquet"
    fb.requests_frame(request_120).to_parquet(path, index=False)
    outputs = {}
    for scheduler in ("none", "local"):
        with runner(scheduler, 2, progress=False) as r:
            result = fb.forecast_batch(
                path,
                tmp_path / scheduler,
                signals=corpus.signals,
                particles=30,
                seed=4,
                runner=r,
                partition_vehicles=50,
                batch_vehicles=25,
            )
        assert (result.vehicles, result.partitions) == (120, 3)
        outputs[scheduler] = {sub: pd.read_parquet(tmp_path / scheduler / sub) for sub in ("vehicles", "quantiles")}
    for sub in ("vehicles", "quantiles"):
        pd.testing.assert_frame_equal(outputs["none"][sub], outputs["local"][sub], check_exact=True)
    vehicles, quantiles = outputs["none"]["vehicles"], outputs["none"]["quantiles"]
    assert len(quantiles) == 120 * 25 and list(vehicles["trip_id"]) == list(request_120.trip_id)
    # partition 1 (vehicles 40-79: 120 split in three) holds batches of 25 and 15, seeds 4 + their first rows
    forecaster = Forecaster()
    for lo, hi, seed in ((40, 65, 44), (65, 80, 69)):
        fc = forecaster.forecast(request_120.take(slice(lo, hi)), corpus.signals, n_particles=30, seed=seed)
        v, q = fb.summarise(fc, request_120.take(slice(lo, hi)))
        pd.testing.assert_frame_equal(vehicles.iloc[lo:hi].reset_index(drop=True), v, check_exact=True)
        pd.testing.assert_frame_equal(quantiles.iloc[lo * 25 : hi * 25].reset_index(drop=True), q, check_exact=True)
    manifest = (tmp_path / "none" / "manifest.json").read_text()
    assert '"vehicles": 120' in manifest and '"particles": 30' in manifest


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "tlprob.cli", "forecast-batch", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.slow
def test_cli_forecast_batch_of_a_tracks_table_at_origins(tmp_path):
    origins = tmp_path / "origins.csv"
    origins.write_text("trip_id,t0\n12000071,302.5\n12000071,309.5\n12000071,319.5\n")
    done = _cli(
        str(ROOT / "examples" / "trip.csv"),
        "--origins",
        str(origins),
        "--signals",
        str(ROOT / "examples" / "signals.csv"),
        "--out",
        str(tmp_path / "out"),
        "--horizon",
        "8",
        "--scheduler",
        "none",
        "--quiet",
    )
    assert done.returncode == 0, done.stderr
    assert "forecast 3 vehicles x 100 particles in 1 partitions" in done.stdout
    vehicles = pd.read_parquet(tmp_path / "out" / "vehicles")
    assert list(vehicles["t0"]) == [302.5, 309.5, 319.5] and (vehicles["signal_status"] == "v2i").all()
    quantiles = pd.read_parquet(tmp_path / "out" / "quantiles")
    assert len(quantiles) == 3 * 40 and (quantiles["d_q05"] <= quantiles["d_q95"]).all()


def test_cli_forecast_batch_refuses_bad_input_on_one_line(tmp_path):
    bad = tmp_path / "requests.parquet"
    pd.DataFrame({"trip_id": [1], "tod": [8.0], "d_hist": [[50.0] * 10]}).to_parquet(bad)
    origins = tmp_path / "origins.csv"
    origins.write_text("trip_id,t0\n12000071,abc\n")
    cases = {
        (str(bad), "--out", str(tmp_path / "o1")): "column 'v_hist': a requests table needs v_hist",
        (str(tmp_path / "missing.parquet"), "--out", str(tmp_path / "o2")): "not a parquet file or dataset",
        (str(ROOT / "examples" / "trip.csv"), "--origins", str(origins), "--out", str(tmp_path / "o3")): "'abc'",
    }
    for args, message in cases.items():
        done = _cli(*args, "--scheduler", "none", "--quiet")
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1 and message in lines[0], done.stderr


@pytest.mark.slow
def test_cli_forecast_batch_on_an_existing_cluster_matches_the_serial_run(tmp_path):
    """``--scheduler tcp://...``: a cluster started apart (as `dask scheduler` / `dask worker` would), its
    workers checked for tlprob on connecting, writes what a serial run writes."""
    from distributed import LocalCluster

    origins = tmp_path / "origins.csv"
    origins.write_text("trip_id,t0\n12000071,302.5\n12000071,309.5\n")
    args = [str(ROOT / "examples" / "trip.csv"), "--origins", str(origins)]
    args += ["--signals", str(ROOT / "examples" / "signals.csv"), "--horizon", "8", "--quiet"]
    with LocalCluster(
        n_workers=1, threads_per_worker=1, dashboard_address=None, scheduler_kwargs={"dashboard_address": ":0"}
    ) as cluster:
        remote = _cli(*args, "--out", str(tmp_path / "remote"), "--scheduler", cluster.scheduler_address)
    assert remote.returncode == 0, remote.stderr
    serial = _cli(*args, "--out", str(tmp_path / "serial"), "--scheduler", "none")
    assert serial.returncode == 0, serial.stderr
    for sub in ("vehicles", "quantiles"):
        pd.testing.assert_frame_equal(
            pd.read_parquet(tmp_path / "remote" / sub), pd.read_parquet(tmp_path / "serial" / sub), check_exact=True
        )
