"""The command line, end to end: simulate a small corpus, summarise it, refuse bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pandas as pd
import pytest

from tlprob.data import load_corpus
from tlprob.data.sumo import CorpusSpec

#: Two short runs at two family sites, seed 5: the corpus of the simulate tests.
SMALL_SIMULATION = ("--runs", "2", "--duration", "120", "--seed", "5", "--family", "2")


def _tlprob(*args, check=True):
    done = subprocess.run([sys.executable, "-m", "tlprob.cli", *args], capture_output=True, text=True, timeout=600)
    if check and done.returncode != 0:
        raise AssertionError(f"tlprob {' '.join(args)} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
    return done


@pytest.fixture(scope="module")
def small_corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "corpus"
    done = _tlprob("simulate", "--out", str(out), *SMALL_SIMULATION, "--scheduler", "none")
    return out, done.stdout


def test_simulate_writes_a_loadable_corpus(small_corpus):
    out, stdout = small_corpus
    corpus = load_corpus(out)
    assert set(corpus.tracks.run_id) == {0, 1} and corpus.tracks.trip_id.nunique() > 10
    assert {"d", "d_true", "tl_phase", "tl_elapsed"} <= set(corpus.tracks.columns)
    assert corpus.drivers is not None and set(corpus.drivers.index) == set(corpus.tracks.trip_id)
    assert corpus.meta["spec"]["seed"] == 5 and len(corpus.meta["runs"]) == 2
    sites = corpus.meta["sites"]  # one per run, drawn from the seed, differing in two attributes or more
    assert [s["site_id"] for s in sites] == [0, 1] and set(corpus.tracks.site_id) == {0, 1}
    assert sites == [s.to_dict() for s in CorpusSpec(seed=5, n_sites=2).sites()]
    assert "windows per scenario and split" in stdout and "dilemma zone" in stdout


def test_simulate_is_deterministic(small_corpus, tmp_path):
    out, _ = small_corpus
    _tlprob("simulate", "--out", str(tmp_path / "again"), *SMALL_SIMULATION, "--workers", "2", "--quiet")
    a, b = pd.read_parquet(out / "tracks.parquet"), pd.read_parquet(tmp_path / "again" / "tracks.parquet")
    pd.testing.assert_frame_equal(a, b)


def test_corpus_summary_json_and_plot(small_corpus, tmp_path):
    out, _ = small_corpus
    _tlprob("corpus", str(out), "--json", str(tmp_path / "s.json"), "--plot", str(tmp_path / "dz.png"))
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["runs"] == 2 and summary["trips"] > 10
    assert (tmp_path / "dz.png").stat().st_size > 10_000


def test_bad_input_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "tracks.csv").write_text("trip_id,time\n1,0.0\n")
    (bad / "signals.csv").write_text("start,end,phase\n0,10,G\n")
    done = _tlprob("corpus", str(bad), check=False)
    assert done.returncode == 2
    assert done.stderr.startswith("tlprob: error: ") and "[rule: missing_column]" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_track_writes_a_tracked_corpus(small_corpus, tmp_path):
    out, _ = small_corpus
    done = _tlprob("track", str(out), "--out", str(tmp_path / "tracked"), "--quiet")
    assert "rts smoother" in done.stdout and "ego_dv" in done.stdout
    tracked = load_corpus(tmp_path / "tracked")
    assert {"d_est", "v_filt", "cov_filt_vv", "fv_range_est"} <= set(tracked.tracks.columns)
    assert "tracker" in tracked.meta


def test_track_a_corpus_without_the_optional_acceleration(small_corpus, tmp_path):
    out, _ = small_corpus
    corpus = load_corpus(out)
    no_imu = corpus.tracks.drop(columns=["a", "a_true"])
    type(corpus)(no_imu, corpus.signals, corpus.meta).save(tmp_path / "no_imu")
    done = _tlprob("track", str(tmp_path / "no_imu"), "--quiet")
    assert "rts smoother" in done.stdout and "ego_dv" in done.stdout and "ego_dva" not in done.stdout
    rows = [line.split()[0] for line in done.stdout.splitlines() if line.split()]
    assert "d" in rows and "a" not in rows  # no truth of a to score against


@pytest.mark.parametrize("args", [["nowhere"], ["--fit", "--fit-trips", "0"], ["--fit-trips", "x"], ["--bogus"]])
def test_bad_track_invocations_exit_2_with_one_line(tmp_path, args):
    done = _tlprob("track", *[str(tmp_path / a) if a == "nowhere" else a for a in args], "--quiet", check=False)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "error:" in done.stderr and "Traceback" not in done.stderr
