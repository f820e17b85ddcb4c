"""The embedded default corpus: size, scenarios, sites, field targets, dilemma zone, noise model, reproducibility."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tlprob.data import FIELD_TARGETS, assign_splits, validate_realism
from tlprob.data.events import TTS_BINS, stop_fraction_table, yellow_onset_events
from tlprob.data.noise import SensorNoise
from tlprob.data.schema import validate_tracks
from tlprob.data.sumo.corpus import CorpusSpec, plan_runs, regenerate_run
from tlprob.data.sumo.family import ATTRIBUTES, Site, differences, ite_yellow
from tlprob.data.windows import SCENARIOS


def test_at_least_100k_windows_with_all_six_scenarios(corpus_windows):
    short, long = corpus_windows
    assert len(short) >= 100_000
    labels = set(short.meta["scenario"]) | set(long.meta["scenario"])
    assert set(SCENARIOS) <= labels
    test = short.meta[short.meta.split == "test"].scenario.value_counts()
    assert test["GY"] >= 150 and test["YR"] >= 150
    assert (long.meta.split == "test").sum() >= 60 and (long.meta.scenario == "GYR").all()


def test_splits_share_no_run_and_no_vehicle(corpus_windows):
    meta = corpus_windows[0].meta
    assert meta.groupby("run_id").split.nunique().max() == 1
    assert meta.groupby("vehicle_id").split.nunique().max() == 1
    assert set(meta.split) == {"train", "val", "test"}


def test_departure_and_arrival_sublabels_exist(corpus_windows):
    meta = corpus_windows[0].meta
    assert meta.d0.sum() > 1000 and meta.a0.sum() > 1000
    # departures happen on green (a few cars move up during red: queued ones, and drivers who stopped short)
    assert meta.loc[meta.d0, "scenario"].isin(["G", "RG", "GY"]).mean() > 0.97


def test_dilemma_zone_is_a_zone_not_a_cutoff(corpus):
    events, undecided = yellow_onset_events(corpus)
    table = stop_fraction_table(events, TTS_BINS)
    frac, n = table["stop_fraction"], table["events"]
    assert (n >= 30).all(), table
    # the field's logistic (50 % at about 3 s, 10-90 % over about 2 s) averages 0.3 and 0.7 over these bins
    assert frac["1.5-2 s"] <= 0.20
    assert 0.15 <= frac["2-3 s"] <= 0.6 and 0.5 <= frac["3-4 s"] <= 0.9
    assert frac["4-6 s"] >= 0.80
    assert frac.is_monotonic_increasing
    assert undecided <= 0.02 * len(events)


def test_measurement_noise_matches_the_documented_sigmas(corpus):
    tr = corpus.tracks
    noise = SensorNoise.from_dict(corpus.meta["spec"]["noise"])
    assert noise.d_bias_sigma > 0 and noise.dropout_rate > 0  # the family's sensors drift and drop out
    moving = tr["v_true"] > 1.0
    for q in ("d", "a", "fv_range", "fv_range_rate"):
        err = (tr[q] - tr[f"{q}_true"]).dropna()
        sigma = np.hypot(noise.sigma(q), noise.d_bias_sigma if q == "d" else 0.0)  # white error and GPS bias
        assert abs(err.mean()) < 0.01 and err.std() == pytest.approx(sigma, rel=0.03), q
    err_v = tr.loc[moving, "v"] - tr.loc[moving, "v_true"]
    assert err_v.std() == pytest.approx(noise.v_sigma, rel=0.03) and (tr["v"] >= 0).all()


def test_truth_is_physically_valid(corpus):
    tr = corpus.tracks
    g = tr.groupby("trip_id")
    step = g["time"].diff().round(3)
    # 10 Hz, but for the loggers' dropouts: under 1 % of the steps, each up to 1.5 s (two may overlap)
    assert (step.dropna() >= 0.1).all() and ((step.dropna() * 10).round(6) % 1 == 0).all()
    assert 0 < (step > 0.1).mean() < 0.01 and step.max() <= 2 * 1.5 + 0.1
    same = step == 0.1  # consecutive samples
    dv = g["v_true"].diff() / 0.1
    assert dv[same].min() >= -9.01 and dv[same].max() <= 3.6  # emergency decel and the strongest accel
    np.testing.assert_allclose(tr.loc[same, "a_true"], dv[same], atol=2e-3)  # Euler: a[n] = (v[n] - v[n-1]) / dt
    ddist = -g["d_true"].diff()
    assert ddist.min() >= -1e-3  # never moves backwards
    # positions follow the speeds by the paper's trapezoidal rule (eq. 7), to float32 precision
    trapezoid = 0.5 * (tr["v_true"] + g["v_true"].shift()) * 0.1
    assert (ddist - trapezoid)[same].abs().max() < 2e-4
    info = [run["info"] for run in corpus.meta["runs"]]
    assert sum(i["collisions"] + i["teleports"] + i["trips_unfinished"] + i["trips_never_inserted"] for i in info) == 0


def test_signal_plans_are_within_the_specified_ranges(corpus):
    sig = corpus.signals.to_frame()
    last = sig.groupby(["run_id", "signal_group"])["end"].transform("max") == sig["end"]  # cut off at the end of a run
    sig = sig[~last]
    dur = sig["end"] - sig["start"]
    yellow = dur[sig.phase == "Y"]
    assert yellow.between(2.99, 5.01).all()
    for run in corpus.meta["runs"]:
        plan, limit = run["site"]["plan"], run["site"]["intersection"]["speed_limit"]
        assert 60 <= plan["cycle"] <= 160 and 1 <= plan["all_red"] <= 2.5
        assert plan["yellow"] in (ite_yellow(limit), ite_yellow(limit + 11 / 3.6))  # ITE, for the limit or the 85 %
    controls = {r["site"]["plan"]["control"] for r in corpus.meta["runs"]}
    assert controls == {"fixed", "actuated"}
    demand = pd.Series({r["tod_start"]: r["info"]["trips_recorded"] for r in corpus.meta["runs"]})
    assert demand[demand.index >= 16.0].iloc[:2].mean() > 5 * demand[demand.index < 4.0].mean()  # PM peak vs night


def test_a_run_regenerates_identically(corpus):
    run_id = 3  # a night run: seconds to simulate
    tracks, signals = regenerate_run(corpus.meta, run_id)
    regenerated, _ = validate_tracks(tracks)
    shipped = corpus.tracks[corpus.tracks.run_id == run_id].reset_index(drop=True)
    assert len(regenerated) == len(shipped) > 1000
    for col in shipped.columns:
        a, b = shipped[col].to_numpy(), regenerated[col].to_numpy()
        if a.dtype.kind == "f" and col != "time":
            b = b.astype(np.float32).astype(np.float64)  # the shipped file stores float32
            assert np.array_equal(a, b, equal_nan=True), col
        else:
            assert np.array_equal(a, b), col
    shipped_sig = corpus.signals.to_frame().query("run_id == @run_id").reset_index(drop=True)
    from tlprob.data import SignalTimeline

    regen_sig = SignalTimeline.from_frame(signals).to_frame()
    pd.testing.assert_frame_equal(shipped_sig, regen_sig, check_dtype=False, check_categorical=False)


@pytest.mark.parametrize("n_runs", [1, 24, 96, 500])
def test_any_number_of_runs_gets_a_plan_spread_over_the_day(n_runs):
    runs = plan_runs(CorpusSpec(n_runs=n_runs))
    tods = np.array([r.tod_start for r in runs])
    assert len(runs) == n_runs and ((tods >= 0) & (tods < 24)).all()
    assert len({r.seed for r in runs}) == n_runs
    assert np.all(np.diff(tods[: n_runs // 2]) >= 0)  # in slot order over the first half of the day


def test_the_embedded_corpus_meets_every_field_target(corpus):
    report = validate_realism(corpus)
    assert report.passed, report.to_text()
    assert len(report.table) == len(FIELD_TARGETS)


def test_sites_are_reproducible_from_the_seed_and_differ_pairwise(corpus):
    spec = CorpusSpec.from_dict(corpus.meta["spec"])
    shipped = [Site.from_dict(s) for s in corpus.meta["sites"]]
    assert shipped == spec.sites() == CorpusSpec(seed=spec.seed, n_sites=spec.n_sites).sites()
    assert len(shipped) == spec.n_sites and CorpusSpec(seed=spec.seed + 1).sites() != shipped
    for i, a in enumerate(shipped):
        for b in shipped[i + 1 :]:
            assert differences(a, b) >= spec.family.min_differences, (a.attributes(), b.attributes())
    attributes = pd.DataFrame([s.attributes() for s in shipped])
    assert all(attributes[k].nunique() >= 2 for k in ATTRIBUTES)
    per_run = {r["run_id"]: r["site"]["site_id"] for r in corpus.meta["runs"]}
    assert corpus.tracks.groupby("run_id")["site_id"].first().to_dict() == per_run


def test_no_split_shares_a_site(corpus):
    split = assign_splits(corpus.tracks, seed=0)
    assert split.attrs["grouped_by"] == "site, run and vehicle"
    sites = corpus.tracks.groupby("trip_id")["site_id"].first()
    per_site = split.groupby(sites.reindex(split.index)).nunique()
    assert (per_site == 1).all() and set(split) == {"train", "val", "test"}
