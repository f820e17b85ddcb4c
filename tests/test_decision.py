"""The pass/stop decision model: its samples, its fit, its file, and how the forecaster mixes the modes with it."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import expit

from tlprob import DataError, Forecaster, ForecastRequest
from tlprob.data.events import EventSpec, fit_logistic, yellow_onset_events
from tlprob.data.schema import Phase
from tlprob.policy.decision import (
    FEATURES,
    REMAINING_CAP,
    TTS_CAP,
    StopDecisionModel,
    decision_features,
    yellow_remaining,
)

G, Y, R = int(Phase.G), int(Phase.Y), int(Phase.R)


def test_yellow_samples_follow_each_event_through_the_yellow(corpus):
    onsets, undecided = yellow_onset_events(corpus)
    samples, undecided_too = yellow_onset_events(corpus, every=0.4)
    assert undecided_too == undecided
    first = samples[samples["elapsed"] == 0].reset_index(drop=True)
    assert first[onsets.columns].equals(onsets)  # the onset rows are the events themselves
    later = samples[samples["elapsed"] > 0]
    assert len(later) > len(onsets)  # most events are sampled again while the light is yellow
    assert (
        (later["elapsed"] < later["yellow"]).all()
        and (later["d"] > 0).all()
        and (later["v"] > EventSpec().min_speed).all()
    )
    steps = later["elapsed"] / 0.4
    assert np.abs(steps - steps.round()).max() < 0.15 / 0.4  # on the 0.4 s raster, up to the sample gap
    assert (samples.groupby(["trip_id", "t_onset"])["stop"].nunique() == 1).all()  # one outcome per event


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(30, 400), st.floats(-3, 3))
def test_logistic_fit_matches_the_base_rate_and_recovers_weights(seed, n, bias):
    """With an unpenalised intercept the fitted probabilities average to the observed rate (the
    intercept's score equation); with much data the weights come back."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, 3))
    y = rng.random(n) < expit(bias + X @ np.array([1.5, -1.0, 0.0]))
    if y.all() or not y.any():
        return
    w = fit_logistic(X, y)
    assert expit(w[0] + X @ w[1:]).mean() == pytest.approx(y.mean(), abs=1e-4)


def test_logistic_fit_recovers_known_weights():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((40_000, 3))
    truth = np.array([0.5, 1.5, -1.0, 0.0])
    y = rng.random(len(X)) < expit(truth[0] + X @ truth[1:])
    np.testing.assert_allclose(fit_logistic(X, y, l2=0.0), truth, atol=0.05)


def test_fine_tuning_the_decision_model_moves_from_its_prior_as_the_data_grow():
    rng = np.random.default_rng(1)
    F = len(FEATURES)
    prior = StopDecisionModel(np.r_[-1.0, np.linspace(1.0, -1.0, F)], np.zeros(F), np.ones(F), {})
    truth = np.r_[1.0, np.linspace(-0.5, 0.5, F)]

    def fitted(n):
        X = rng.standard_normal((n, F))
        y = rng.random(n) < expit(truth[0] + X @ truth[1:])
        return StopDecisionModel.fit(X, y, prior=prior).weights

    few, many = fitted(30), fitted(50_000)
    assert np.abs(few - prior.weights).max() < np.abs(few - truth).max()  # 30 samples: near the prior
    np.testing.assert_allclose(many, truth, atol=0.06)  # 50 000: the data's weights


@settings(max_examples=50, deadline=None)
@given(st.floats(-50, 300), st.floats(0, 40), st.floats(-9, 4), st.floats(0, 6), st.floats(0, 100))
def test_decision_features_are_finite_and_bounded(d, v, a, elapsed, remaining):
    x = decision_features([d], [v], [a], [elapsed], [remaining])[0]
    assert x.shape == (len(FEATURES),) and np.isfinite(x).all()
    named = dict(zip(FEATURES, x))
    assert abs(named["tts"]) <= TTS_CAP and 0 <= named["demand"] <= 10 and (d > 0 or named["demand"] == 0)
    assert 0 <= named["remaining"] <= REMAINING_CAP


@settings(max_examples=50, deadline=None)
@given(st.floats(0.0, 6.0), st.floats(1.0, 8.0), st.integers(5, 40))
def test_yellow_remaining_is_read_from_the_signal_future(elapsed0, duration, steps):
    """The time left in a yellow comes from where the future turns red (the red's own elapsed time
    says when it began), not from the grid step; a yellow outlasting the horizon gives the horizon."""
    dt = 0.2
    t = dt * np.arange(steps)
    end = max(duration - elapsed0, 0.0)  # s after t0
    phase = np.where(t < end, Y, R)[None]
    elapsed = np.where(t < end, elapsed0 + t, t - end)[None]
    got = yellow_remaining(phase, elapsed, dt)[0]
    assert got == pytest.approx(end if phase[0, -1] == R else steps * dt, abs=1e-9)


def test_the_forecaster_reads_the_time_left_in_the_yellow_from_spat():
    """Same driver 1 s into a yellow of 2 s or of 4.4 s (longer than any the models were trained on):
    the decision model gets the time left from the signal over the horizon, and its P(stop) is the one
    for that time; the policies read the later red onset through the signal at every step."""
    forecaster = Forecaster()
    model = StopDecisionModel.load(forecaster._models_dir())
    got, paths = [], []
    for left in (1.0, 3.4):
        request = _request(50.0, 12.5, [(Y, 0, 1.0), (R, int(round(left / 0.2)), 0.0)])
        result = forecaster.forecast(request, horizon=8.0, n_particles=200, seed=0, calibrated=False)  # no Platt
        expected = model.predict(decision_features([50.0], [12.5], [0.0], [1.0], [left]))[0]
        assert result.meta["decision"]["p_stop"][0] == pytest.approx(expected, rel=1e-6)
        got.append(expected)
        paths.append(forecaster.most_probable(request, horizon=8.0).v[0, 0])
    assert got[0] != got[1]
    assert np.abs(paths[0] - paths[1]).max() > 0.5  # the f_d trajectory follows the red onset, m/s


def test_decision_model_file_round_trips_and_refuses_bad_files(tmp_path):
    rng = np.random.default_rng(1)
    X = rng.standard_normal((200, len(FEATURES)))
    model = StopDecisionModel.fit(X, rng.random(200) < expit(X[:, 0]), {"samples": 200})
    model.save(tmp_path)
    back = StopDecisionModel.load(tmp_path)
    np.testing.assert_array_equal(back.predict(X), model.predict(X))
    body = json.loads((tmp_path / "decision.json").read_text())
    (tmp_path / "decision.json").write_text(json.dumps(body | {"features": ["tts", "v"]}))
    with pytest.raises(DataError, match="bad_model_file"):
        StopDecisionModel.load(tmp_path)
    (tmp_path / "decision.json").write_text(json.dumps(body)[:50])
    with pytest.raises(DataError, match="bad_model_file"):
        StopDecisionModel.load(tmp_path)
    with pytest.raises(DataError, match="decision model not found"):
        StopDecisionModel.load(tmp_path / "elsewhere")
    with pytest.raises(DataError, match="at least 20"):
        StopDecisionModel.fit(X[:10], np.arange(10) % 2 == 0)


def _request(d0, v0, phases, F=40, n=10, dt=0.2):
    d = d0 + v0 * dt * np.arange(n - 1, -1, -1)
    phase, elapsed = np.empty((1, F), np.int64), np.empty((1, F))
    for ph, k0, e0 in phases:
        phase[0, k0:] = ph
        elapsed[0, k0:] = e0 + dt * np.arange(F - k0)
    return ForecastRequest.from_arrays(
        d, np.full(n, v0), 17.0, x0_cov=np.diag([0.02, 0.003]), tl_phase=phase, tl_elapsed=elapsed
    )


def test_the_prior_of_a_deciding_driver_does_not_depend_on_the_horizon():
    """A 4 s yellow at onset, 50 m at 14 m/s: the decision model's P(stop) reads the yellow's end from the
    whole signal given, or from the timeline, so a 1 s forecast draws from the 8 s one's prior (a 1 s
    horizon used to see the yellow outlast it: 0.862 against 0.823)."""
    import pandas as pd

    from tlprob.data import SignalTimeline

    forecaster = Forecaster()
    spat = _request(50.0, 14.0, [(Y, 0, 0.0), (R, 20, 0.0)], F=60)
    timeline = SignalTimeline.from_frame(
        pd.DataFrame([("main", -60.0, 0.0, "G"), ("main", 0.0, 4.0, "Y"), ("main", 4.0, 90.0, "R")],
                     columns=["signal_group", "start", "end", "phase"])
    )  # fmt: skip
    from_timeline = replace(spat, tl_phase=None, tl_elapsed=None, t0=np.array([0.0]))
    for request, signals in ((spat, None), (from_timeline, timeline)):
        priors = [
            forecaster.forecast(request, signals, horizon=h, n_particles=20).meta["decision"]["p_stop"][0]
            for h in (1.0, 8.0)
        ]
        assert priors[0] == pytest.approx(priors[1], abs=1e-6) and 0.7 < priors[1] < 0.9


def test_a_deciding_driver_stops_with_the_decision_models_probability():
    forecaster = Forecaster()
    yellow = _request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0)])  # 3 s from the line at yellow onset
    result = forecaster.forecast(yellow, horizon=8.0, n_particles=1000, seed=0)
    decision = result.meta["decision"]
    assert decision["applied"] == [True] and result.n_particles == 1000
    p = decision["p_stop"][0]
    assert 0.1 < p < 0.9
    modes = result.modes().iloc[0]
    # each particle drew its intent from P(stop) once (1000 draws: within 4 standard deviations) ...
    assert modes.p_stop_intent == pytest.approx(p, abs=4 * np.sqrt(p * (1 - p) / 1000))
    assert modes.p_stop_intent == pytest.approx(decision["p_stop_intent"][0])
    # P(stop-bound) is each intent's share of it, weighed by the P(stop) the intents were drawn from (not by
    # the share of particles that drew each): the plain share plus the noise of the intent draws
    mixed = p * modes.p_stop_bound_if_stop + (1 - p) * modes.p_stop_bound_if_go
    assert modes.p_stop_bound == pytest.approx(mixed) and modes.p_stop_bound_if_stop > modes.p_stop_bound_if_go
    drawn = modes.p_stop_intent * modes.p_stop_bound_if_stop + (1 - modes.p_stop_intent) * modes.p_stop_bound_if_go
    assert drawn == pytest.approx(result.stop_bound()[0].mean())
    assert modes.p_pass + modes.p_stop + modes.p_undecided == pytest.approx(1.0)
    columns = result.modes(frame=False)  # the same table as arrays
    pd.testing.assert_frame_equal(pd.DataFrame(columns), result.modes())
    # ... and keeps it: the particles that intend to stop stop, the others pass
    outcome, red = result.outcomes()
    stop_intent = result.intent[0] == 1
    # (on the shipped models 85 % of the stop-intent particles stop; the rest brake too late and pass)
    assert (outcome[0][stop_intent] != 1).mean() >= 0.8 and (outcome[0][~stop_intent] == 1).mean() >= 0.7
    assert modes.p_stop_bound == pytest.approx(p, abs=0.08) and modes.p_stop_bound == pytest.approx(1 - modes.p_pass)
    again = forecaster.forecast(yellow, horizon=8.0, n_particles=1000, seed=0)
    np.testing.assert_array_equal(again.d, result.d)  # same seed, same particles
    np.testing.assert_array_equal(again.intent, result.intent)
    # without the decision model: no intent, the policy's own step-by-step choice
    alone = Forecaster(decision=False).forecast(yellow, horizon=8.0, n_particles=1000, seed=0)
    assert "decision" not in alone.meta and alone.intent is None and alone.modes().p_stop_intent.isna().all()


def test_drivers_not_deciding_and_variants_blind_to_the_signal_are_left_to_the_rollout():
    green = _request(45.0, 15.0, [(G, 0, 10.0)], F=25)
    a, b = (
        Forecaster().forecast(green, n_particles=300, seed=3),
        Forecaster(decision=False).forecast(green, n_particles=300, seed=3),
    )
    np.testing.assert_array_equal(a.d, b.d)
    assert "decision" not in a.meta
    modes = a.modes()
    assert not modes.decision_applied.any() and modes.p_stop_intent.isna().all() and a.intent is None
    yellow = _request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0)], F=25)
    assert "decision" not in Forecaster(variant="NoTL").forecast(yellow, n_particles=100, seed=0).meta
    assert "decision" in Forecaster(variant="NoFV").forecast(yellow, n_particles=100, seed=0).meta


def test_fine_tuning_on_too_few_yellow_lights_keeps_the_starting_decision_model_and_says_so(tracked_corpus, tmp_path):
    from dataclasses import replace

    from tlprob.inference.train import fit_decision
    from tlprob.policy import default_models_dir

    trips = tracked_corpus.tracks["trip_id"].drop_duplicates().iloc[:40]
    few = replace(tracked_corpus, tracks=tracked_corpus.tracks[tracked_corpus.tracks["trip_id"].isin(trips)])
    fitted = fit_decision(few, tmp_path, init=default_models_dir())
    assert "at least 20 yellow-light samples" in fitted["kept"]
    kept, shipped = StopDecisionModel.load(tmp_path), StopDecisionModel.load(default_models_dir())
    np.testing.assert_array_equal(kept.weights, shipped.weights)
    assert kept.fitted_on["kept"] == fitted["kept"]
