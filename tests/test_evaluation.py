"""Evaluation: metrics against hand-computed values, baselines, recalibration, and the report in a browser."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tlprob import DataError, Forecaster, ForecastRequest
from tlprob.data.schema import Phase
from tlprob.evaluation.baselines import IDM, ConstantAcceleration, ConstantVelocity, IDMParams, fit_idm
from tlprob.evaluation.calibration import LogisticStopModel
from tlprob.evaluation.metrics import (
    adn,
    auc,
    brier,
    central_interval_coverage,
    cluster_bootstrap_ci,
    crps,
    energy_score,
    expected_calibration_error,
    mae,
    pit,
    twae,
)
from tlprob.inference.calibration import Recalibrator, apply_platt, fit_platt


def test_paper_metrics_by_hand():
    times = np.array([0.2, 0.4, 0.6, 0.8])
    pred, truth = np.array([[1.0, 2.0, 3.0, 4.0]]), np.array([[1.0, 1.0, 1.0, 1.0]])
    err = np.array([0.0, 1.0, 2.0, 3.0])
    assert mae(pred, truth)[0] == pytest.approx(1.5)
    assert twae(pred, truth, times)[0] == pytest.approx((0.4 * 1 + 0.6 * 2 + 0.8 * 3) / 2.0)  # later steps weigh more
    assert adn(pred, truth)[0] == pytest.approx(3.0)
    assert twae(pred, truth, times)[0] > mae(pred, truth)[0]
    assert mae(np.abs(err)[None], np.zeros((1, 4)))[0] == pytest.approx(err.mean())


def test_crps_and_energy_score_of_gaussian_ensembles():
    rng = np.random.default_rng(0)
    samples = rng.standard_normal((2, 4000, 3))
    truth = np.zeros((2, 3))
    # CRPS of N(0, 1) at its mean: 2φ(0) - 1/sqrt(pi) = 0.2337
    np.testing.assert_allclose(crps(samples, truth), 2 / np.sqrt(2 * np.pi) - 1 / np.sqrt(np.pi), atol=0.01)
    assert (
        energy_score(samples, truth).shape == (2,)
        and energy_score(samples, truth + 3.0)[0] > energy_score(samples, truth)[0]
    )


def test_energy_score_is_scoringrules_estimator_and_crps_in_one_dimension():
    import scoringrules as sr

    rng = np.random.default_rng(2)
    samples, truth = rng.standard_normal((5, 60, 7)), rng.standard_normal((5, 7))
    np.testing.assert_allclose(
        energy_score(samples, truth), sr.es_ensemble(truth, samples, backend="numba"), rtol=1e-10
    )
    np.testing.assert_allclose(energy_score(samples[..., :1], truth[:, :1]), crps(samples[..., :1], truth[:, :1])[:, 0])


@settings(max_examples=40, deadline=None)
@given(
    shape=st.tuples(st.integers(1, 4), st.integers(1, 60), st.integers(1, 5)),
    dtype=st.sampled_from([np.float32, np.float64]),
    ties=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_crps_is_scoringrules_estimator_bit_for_bit(shape, dtype, ties, seed):
    import scoringrules as sr

    rng = np.random.default_rng(seed)
    samples, truth = rng.standard_normal(shape).astype(dtype), rng.standard_normal(shape[::2]).astype(dtype)
    if ties:  # particles that coincide with each other and with the truth
        samples, truth = np.round(samples), np.round(truth)
    truth[0, 0] = np.nan
    ours = crps(samples, truth)
    assert ours.dtype == dtype and ours.shape == truth.shape
    np.testing.assert_array_equal(ours, sr.crps_ensemble(truth, np.moveaxis(samples, 1, -1), backend="numba"))


def test_coverage_and_pit_of_a_calibrated_forecast():
    rng = np.random.default_rng(1)
    samples, truth = rng.standard_normal((3000, 400, 2)), rng.standard_normal((3000, 2))
    for level, hit in central_interval_coverage(samples, truth).items():
        assert hit.mean() == pytest.approx(level, abs=0.02)
    hist = np.histogram(pit(samples, truth), bins=10, range=(0, 1))[0] / truth.size
    np.testing.assert_allclose(hist, 0.1, atol=0.015)


def test_probability_scores_by_hand():
    p, y = np.array([0.9, 0.8, 0.3, 0.1]), np.array([1, 1, 0, 1])
    assert brier(p, y) == pytest.approx(np.mean([0.01, 0.04, 0.09, 0.81]))
    assert auc(p, y) == pytest.approx(2 / 3)  # positives 0.9, 0.8, 0.1 against the negative 0.3
    assert expected_calibration_error(np.full(10, 0.7), np.r_[np.ones(7), np.zeros(3)]) == pytest.approx(0.0)
    assert expected_calibration_error(np.full(4, 0.9), np.zeros(4)) == pytest.approx(0.9)


def test_cluster_bootstrap_interval_widens_with_within_cluster_correlation():
    rng = np.random.default_rng(3)
    assert cluster_bootstrap_ci(np.full(50, 0.3), np.arange(50) % 5) == pytest.approx((0.3, 0.3))
    effect = rng.standard_normal(20)  # 20 clusters of 50 events that share one effect
    clusters = np.repeat(np.arange(20), 50)
    shared = effect[clusters] + 0.1 * rng.standard_normal(1000)
    lo, hi = cluster_bootstrap_ci(shared, clusters, seed=1)
    assert lo < shared.mean() < hi
    lo_iid, hi_iid = cluster_bootstrap_ci(shared, np.arange(1000), seed=1)  # each event its own cluster
    assert hi - lo > 4 * (hi_iid - lo_iid)  # about sqrt(50) times wider: 20 effective samples, not 1000
    assert hi - lo == pytest.approx(2 * 1.96 * effect.std() / np.sqrt(20), rel=0.3)


def test_recalibration_fixes_an_overconfident_forecast():
    rng = np.random.default_rng(2)
    make = lambda n: (rng.standard_normal((n, 200, 4)) * 0.5, rng.standard_normal((n, 4)))  # twice too narrow
    r = Recalibrator.fit(*make(4000))
    samples, truth = make(4000)
    assert (central_interval_coverage(samples, truth)[0.9].mean(0) < 0.7).all()
    assert np.allclose(r.scale, 2.0, rtol=0.15)
    for level in (0.5, 0.8, 0.9, 0.95):
        lo, hi = r.interval(samples, level)
        assert ((truth >= lo) & (truth <= hi)).mean(0) == pytest.approx(np.full(4, level), abs=0.02)


def test_logistic_stop_model_and_platt_scaling():
    rng = np.random.default_rng(3)
    tts, v = rng.uniform(1, 6, 3000), rng.uniform(8, 18, 3000)
    stop = rng.random(3000) < 1 / (1 + np.exp(-(2.0 * (tts - 3.0))))
    model = LogisticStopModel.fit(tts, v, stop)
    assert model.w[1] == pytest.approx(2.0, rel=0.15) and abs(model.w[2]) < 0.1
    p = model.predict(tts, v)
    ab = fit_platt(np.clip(p**2, 1e-3, 1), stop)  # a distorted forecast is mapped back
    assert expected_calibration_error(apply_platt(p**2, ab), stop) < 0.03


def _request(d0, v0, phase, F=25):
    d = d0 + v0 * 0.2 * np.arange(9, -1, -1)
    return ForecastRequest.from_arrays(d, np.full(10, v0), 8.0, tl_phase=phase, tl_elapsed=np.zeros_like(phase, float))


def test_constant_velocity_and_acceleration_baselines():
    phase = np.zeros((1, 25), np.int64)
    cv = ConstantVelocity().most_probable(_request(100.0, 10.0, phase))
    np.testing.assert_allclose(cv.d[0, 0], 100.0 - 10.0 * 0.2 * np.arange(1, 26), atol=1e-9)
    v = np.linspace(12.0, 10.2, 10)  # decelerating at 1 m/s²
    req = ForecastRequest.from_arrays(100 - np.cumsum(v * 0.2), v, 8.0, tl_phase=phase, tl_elapsed=np.zeros((1, 25)))
    ca = ConstantAcceleration().most_probable(req)
    np.testing.assert_allclose(ca.v[0, 0], np.maximum(10.2 - 1.0 * 0.2 * np.arange(1, 26), 0), atol=1e-9)


def test_idm_stops_for_red_and_goes_on_green():
    red = np.full((1, 75), int(Phase.R))
    stop = IDM().most_probable(_request(60.0, 14.0, red), horizon=15.0)
    assert stop.d[0, 0, -1] > 0.0 and stop.v[0, 0, -1] < 0.3  # at rest before the line
    green = IDM().most_probable(_request(60.0, 14.0, np.zeros((1, 75), np.int64)), horizon=15.0)
    assert green.d[0, 0, -1] < -100.0
    yellow_close = np.full((1, 25), int(Phase.Y))
    assert (
        IDM(IDMParams(b_yellow=3.0)).most_probable(_request(15.0, 15.0, yellow_close)).d[0, 0, -1] < -30
    )  # too close: goes


def test_fit_idm_lowers_the_error():
    phase = np.full((4, 25), int(Phase.R))
    d0, v0 = np.array([40.0, 60.0, 80.0, 100.0]), np.array([12.0, 14.0, 15.0, 16.0])
    req = ForecastRequest.from_arrays(
        d0[:, None] + v0[:, None] * 0.2 * np.arange(9, -1, -1),
        np.repeat(v0[:, None], 10, 1),
        np.full(4, 8.0),
        tl_phase=phase,
        tl_elapsed=np.zeros((4, 25)),
    )
    truth = IDM(IDMParams(v0=15.0, T=1.5, s0=3.0, a_max=1.2, b=3.0)).most_probable(req).d[:, 0]
    start = IDMParams()
    fitted = fit_idm(req, truth, 5.0, start=start)
    loss = lambda p: np.abs(IDM(p).most_probable(req).d[:, 0] - truth).mean()
    assert loss(fitted) < 0.3 * loss(start)


@pytest.fixture(scope="module")
def small_evaluation(corpus):
    from tlprob.evaluation.evaluate import EvaluationConfig, run_evaluation

    config = EvaluationConfig(max_point_windows=40, prob_windows=12, particles=60, idm_windows=50)
    return run_evaluation(corpus, config=config, progress=False)


def test_evaluation_tables_cover_every_scenario_and_model(small_evaluation):
    ev = small_evaluation
    for var in ("position", "velocity"):
        t = ev.tables[var]
        assert list(t.index) == ["G", "R", "GY", "YR", "RG", "GYR"]
        models = {"All", "NoFV", "NoTL", "NoFVTL", "mdn_All", "mdn_NoFV", "mdn_NoTL", "mdn_NoFVTL", "CV", "CA", "IDM"}
        assert models == set(t.columns.get_level_values("model"))
        assert (t.to_numpy() >= 0).all()
    # the shipped models' own calibration is scored beside the raw particles and the evaluation's refit
    assert set(ev.coverage["stage"]) == {"raw", "calibrated", "recalibrated"}
    assert set(ev.probabilistic["stage"]) == {"raw", "calibrated", "recalibrated"}
    assert ev.passstop["stop"].isin([True, False]).all() and ev.passstop["p_model"].dropna().between(0, 1).all()
    scored = ev.passstop["p_model"].notna()
    calibrated = ev.passstop.loc[scored, "p_model_calibrated"]
    assert calibrated.between(0, 1).all()
    applied = ev.passstop.loc[scored, "decision_applied"].to_numpy(bool)
    assert (calibrated[~applied] == ev.passstop.loc[scored, "p_model"][~applied]).all()  # Platt only where deciding


def test_pass_stop_scores_every_decided_event_and_fits_platt_on_validation(small_evaluation, corpus, corpus_windows):
    """Every yellow-onset event within max_tts of the line is scored unless it is undecided or lacks
    its 2 s history, however soon after passing its record ends, and every other is counted with its
    reason; Platt scaling is fitted on the validation events (both outcomes, enough of them)."""
    from tlprob.data.events import yellow_onset_events
    from tlprob.evaluation.evaluate import passstop_counts

    ps = small_evaluation.passstop
    events, undecided = yellow_onset_events(corpus)
    split_of = corpus_windows[0].meta.drop_duplicates("trip_id").set_index("trip_id")["split"]
    events = events.assign(split=events["trip_id"].map(split_of))
    far = events["tts"] > small_evaluation.config.max_tts
    for split in ("val", "test"):
        counts = passstop_counts(ps, split)
        dropped = counts["dropped"]
        assert set(dropped) == {"beyond_max_tts", "undecided", "short_history"}
        assert counts["scored"] == (ps.split == split).sum() and counts["passes"] > 0 and counts["stops"] > 0
        assert ((events.split == split) & ~far).sum() == counts["scored"] + dropped["short_history"]
        assert ((events.split == split) & far).sum() == dropped["beyond_max_tts"]
    assert ps.attrs["platt_refused"] is None and ps.attrs["platt_split"] == "val"
    assert ps.loc[ps.split.isin(["val", "test"]), "p_model_recalibrated"].between(0, 1).all()


def test_passers_whose_record_ends_soon_after_the_line_are_scored(corpus):
    """Tracks cut 80 m past the line (as many real recordings end): a passer is known to have passed
    once it is 4.5 m past, so it is scored, though its record ends before the 8 s horizon."""
    from tlprob.data.summary import default_windows
    from tlprob.evaluation.evaluate import EvaluationConfig, event_probabilities

    tracks = corpus.tracks
    cut = type(corpus)(tracks[tracks["d_true"] > -80.0].reset_index(drop=True), corpus.signals, corpus.meta)
    short, _ = default_windows(corpus)
    config = EvaluationConfig(particles=20)
    table = event_probabilities(cut, short, Forecaster(), config, ("test",))
    test = table[table.split == "test"]
    full = event_probabilities(corpus, short, Forecaster(), config, ())
    assert len(test) == (full.split == "test").sum() > 50  # the same events, none dropped by the shorter record
    passers = test[~test["stop"]]
    assert len(passers) >= 10 and passers["p_model"].between(0, 1).all()
    assert table.attrs["dropped"]["test"]["undecided"] == 0


def test_platt_scaling_refuses_one_outcome_or_too_few_events():
    rng = np.random.default_rng(0)
    p = rng.uniform(0.2, 0.9, 40)
    with pytest.raises(DataError, match="too_short"):
        fit_platt(p[:13], np.ones(13, bool))  # 13 events that all stopped
    with pytest.raises(DataError, match="got 40 events, 40 of them stops"):
        fit_platt(p, np.ones(40, bool))
    with pytest.raises(DataError, match="got 20 events"):
        fit_platt(p[:20], np.arange(20) % 2 == 0)
    a, b = fit_platt(p, np.arange(40) % 3 == 0)
    assert np.isfinite([a, b]).all()


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed (.ci/run installs it)")
def test_report_renders_in_headless_chromium_with_every_figure(small_evaluation, tmp_path):
    import json

    from tlprob.evaluation.report import write_report

    path = write_report(small_evaluation, tmp_path)
    payload = json.loads((tmp_path / "report.json").read_text())
    figures = payload["figures"]
    assert {"adn_boxplots", "coverage", "pit", "reliability"} <= set(figures) and all(
        f["data"] for f in figures.values()
    )
    done = subprocess.run(
        [
            "chromium",
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--virtual-time-budget=5000",
            "--dump-dom",
            path.resolve().as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    dom = done.stdout
    assert 'data-images-ok="true"' in dom, done.stderr[-2000:]
    assert f'data-images="{len(figures)}"' in dom
    assert dom.count("<table") >= 6


def test_particle_median_is_the_per_step_median_of_the_particles():
    from tlprob.evaluation.ablation import ParticleMedian
    from tlprob.inference.forecaster import Forecaster

    dt = 0.2
    request = ForecastRequest.from_arrays(
        np.array([[60.0], [30.0], [-5.0]]) + 14 * dt * np.arange(9, -1, -1),
        np.full((3, 10), 14.0),
        12.0,
        tl_phase=np.full((3, 25), int(Phase.Y)),
        tl_elapsed=np.tile(dt * np.arange(25), (3, 1)),
    )
    forecaster = Forecaster()
    point = ParticleMedian(forecaster, particles=101, seed=3, chunk=2).most_probable(request, horizon=5.0)
    assert point.d.shape == (3, 1, 25) and point.n_particles == 1
    for lo in (0, 2):  # chunks of two vehicles, each with seed + its first index
        full = forecaster.forecast(request.take(slice(lo, lo + 2)), horizon=5.0, n_particles=101, seed=3 + lo)
        np.testing.assert_array_equal(point.d[lo : lo + 2, 0], np.median(full.d, axis=1))
        np.testing.assert_array_equal(point.v[lo : lo + 2, 0], np.median(full.v, axis=1))


def test_evaluation_with_an_independent_calibration_corpus_scores_its_test_split(corpus, tmp_path):
    """``run_evaluation(..., calibration=C)`` fits the recalibration on C's training split and scores C's
    test split beside the corpus's; the report shows both."""
    from tlprob.data.sumo.corpus import CorpusSpec, generate_corpus
    from tlprob.evaluation.evaluate import (
        EvaluationConfig,
        evaluated_splits,
        passstop_counts,
        passstop_scores,
        run_evaluation,
        worst_coverage_deviation,
    )
    from tlprob.evaluation.report import write_report

    calibration = generate_corpus(CorpusSpec(seed=11, n_runs=8, duration=240.0))
    config = EvaluationConfig(max_point_windows=20, prob_windows=10, particles=50, median_particles=20, idm_windows=50)
    ev = run_evaluation(corpus, config=config, progress=False, calibration=calibration)
    assert evaluated_splits(ev) == ["test", "calibration test"]
    assert set(ev.probabilistic["split"]) == {"test", "calibration test"}
    for split in ("test", "calibration test"):
        worst = worst_coverage_deviation(ev.coverage, split=split)
        assert worst.notna().all().all() and (worst.to_numpy() <= 1).all()
    ps = ev.passstop
    assert {"val", "test", "calibration train", "calibration test"} <= set(ps["split"])
    forecast = ps["split"] != "train"
    assert ps.loc[forecast, "p_model"].between(0, 1).all() and ps.loc[~forecast, "p_model"].isna().all()
    assert ps.loc[forecast & ps["decision_applied"], "p_intent"].between(0, 1).all()
    # the 8 short runs give the calibration corpus's training split too few yellow onsets to fit Platt
    # scaling on: it is refused, said so, and nothing is recalibrated
    counts = passstop_counts(ps, "calibration test")
    assert counts["platt_fitted_on"]["split"] == "calibration train" and counts["platt_fitted_on"]["events"] < 30
    assert (
        "Platt scaling needs at least 30 events" in counts["platt_refused"] and ps["p_model_recalibrated"].isna().all()
    )
    scores = passstop_scores(ps, "calibration test")
    scored = (ps.split == "calibration test").sum()
    assert counts["scored"] == scored == counts["stops"] + counts["passes"]
    assert (scores.drop(index="MDN forecast, recalibrated")["events"] == scored).all()  # the models' own too
    assert scores.loc["MDN forecast, recalibrated", "events"] == 0
    assert scores.drop(index="MDN forecast, recalibrated")["brier"].between(0, 1).all()
    page = write_report(ev, tmp_path).read_text()
    assert "calibration corpus, test split" in page and "fitted on the calibration corpus&#x27;s training split" in page
    assert "Platt scaling refused" in page and f"{scored} events scored" in page


def _runs(corpus, runs):
    from tlprob.data.io import Corpus

    tracks = corpus.tracks[corpus.tracks["run_id"].isin(runs)].reset_index(drop=True)
    return Corpus(tracks=tracks, signals=corpus.signals, meta=corpus.meta)


def test_a_corpus_of_two_recordings_is_split_by_vehicle_and_evaluated(corpus):
    """Two runs are two components of shared runs: too few for three splits, so the splits keep each
    vehicle's trips together instead, and the test split has windows to score."""
    from tlprob.data.windows import assign_splits
    from tlprob.evaluation.evaluate import EvaluationConfig, run_evaluation

    small = _runs(corpus, sorted(corpus.tracks["run_id"].unique())[:2])
    splits = assign_splits(small.tracks, seed=0)
    assert splits.attrs["grouped_by"] == "vehicle" and set(splits) == {"train", "val", "test"}
    assert assign_splits(corpus.tracks, seed=0).attrs["grouped_by"] == "site, run and vehicle"  # 12 sites
    assert assign_splits(corpus.tracks.drop(columns="site_id"), seed=0).attrs["grouped_by"] == "run and vehicle"
    config = EvaluationConfig(max_point_windows=15, prob_windows=8, particles=20, median_particles=10, idm_windows=30)
    ev = run_evaluation(small, config=config, progress=False)
    assert ev.counts["test windows"].sum() > 0 and (ev.coverage["split"] == "test").all()
    assert {"raw", "calibrated", "recalibrated"} == set(ev.coverage["stage"])


def test_score_all_scores_every_window_and_fits_nothing_on_the_corpus(corpus, tmp_path, capsys):
    from tlprob.cli import main
    from tlprob.evaluation.baselines import IDMParams
    from tlprob.evaluation.evaluate import EvaluationConfig, passstop_scores, run_evaluation

    one = _runs(corpus, sorted(corpus.tracks["run_id"].unique())[3:4])
    config = EvaluationConfig(
        max_point_windows=15, prob_windows=8, particles=20, median_particles=10, idm_windows=30, score_all=True
    )
    ev = run_evaluation(one, config=config, progress=False)
    assert ev.idm_params == IDMParams().to_dict()  # nothing fitted on the corpus
    flagged = ev.counts["out of distribution"]
    assert ((0 <= flagged) & (flagged <= ev.counts["test windows"])).all()
    assert set(ev.coverage["stage"]) == {"raw", "calibrated"}  # no recalibration without a fit split
    ps = ev.passstop
    assert (ps["split"] == "test").all() and ps["p_logistic"].isna().all() and ps["p_model_recalibrated"].isna().all()
    assert ps["p_model"].between(0, 1).all() and len(ps) > 0
    scores = passstop_scores(ps)
    assert scores.loc["MDN forecast", "brier"] >= 0 and np.isnan(scores.loc["MDN forecast", "brier_minus_logistic"])
    # one vehicle's one trip: nothing lands in the test split, and the evaluation says so on one line
    trip = one.tracks[one.tracks["trip_id"] == one.tracks["trip_id"].iloc[0]]
    path = type(one)(tracks=trip.reset_index(drop=True), signals=one.signals, meta=one.meta).save(tmp_path / "trip")
    code = main(["evaluate", "--corpus", str(path), "--scheduler", "none", "--quiet", "--prob-windows", "4"])
    err = capsys.readouterr().err
    assert code == 2 and "nothing to score" in err and "--score-all" in err and "Traceback" not in err
