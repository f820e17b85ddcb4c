"""The streaming particle filter: its proposal by hand, what measurements do to P(stop), the protocol's errors."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from tests.test_decision import G, R, Y, _request
from tlprob import Forecaster
from tlprob.inference.fast import _adapted_action
from tlprob.inference.smc import FilterCollapse, ParticleFilter, forecast_many, step_many
from tlprob.tracking import TrackerParams


@pytest.fixture(scope="module")
def forecaster():
    return Forecaster()


def test_the_adapted_proposal_weighs_by_the_exact_predictive_density():
    """One particle, a 3-component mixture: the log-weight is log Σ_j π_j N(z; c + b·μ_j, s_j² b bᵀ + Σ) with
    c = [d - v·dt, v], b = [-dt²/2, dt]; with one component of z missing, the same on the other alone."""
    dt, sigma = np.float32(0.2), np.array([1.0, 0.1])
    logits, loc, raw = np.array([0.3, -1.0, 0.5]), np.array([-3.0, 0.2, 1.0]), np.array([-0.5, 0.0, 0.4])
    out = np.concatenate([logits, loc, raw]).astype(np.float32)[:, None]
    scale = np.array([0.05, 1.3], np.float32)
    s = 0.05 + 1.3 * np.log1p(np.exp(raw))
    pi = np.exp(logits) / np.exp(logits).sum()
    d, v = np.array([30.0], np.float32), np.array([12.0], np.float32)
    c, b = np.array([30.0 - 12.0 * 0.2, 12.0]), np.array([-0.02, 0.2])
    no_noise = np.zeros((1, 3), np.float32), np.zeros(1, np.float32)
    for z in ([27.0, 11.5], [27.0, np.nan], [np.nan, 12.3]):
        z = np.array([z])
        seen = np.isfinite(z[0])
        expected = np.log(
            sum(
                p
                * multivariate_normal(
                    (c + b * m)[seen], (sj**2 * np.outer(b, b) + np.diag(sigma**2))[np.ix_(seen, seen)]
                ).pdf(z[0][seen])
                for p, m, sj in zip(pi, loc, s)
            )
        )
        a, loglik = np.zeros(1, np.float32), np.zeros(1)
        _adapted_action(
            out, np.zeros((1, 3), np.float32), np.zeros(1, np.float32), scale, d, v, dt, z, sigma, a, loglik
        )
        assert loglik[0] == pytest.approx(expected, rel=1e-4)
    a, loglik = np.zeros(1, np.float32), np.zeros(1)
    _adapted_action(out, *no_noise, scale, d, v, dt, np.full((1, 2), np.nan), sigma, a, loglik)
    assert loglik[0] == 0.0 and a[0] == pytest.approx(loc[2] + 0.0, abs=1e-6)  # not measured: the prior's draw


def _stream(forecaster, request, truth, steps, seed=0, n_particles=1000, **kwargs):
    """P(stop) before and after each of ``steps`` measurements of ``truth`` ((F, 2) [d, v]), and the filter."""
    pf = ParticleFilter(forecaster, n_particles=n_particles, seed=seed, **kwargs)
    pf.init(request)
    p = [pf.p_stop()[0]]
    for k in range(steps):
        pf.step(truth[None, k])
        p.append(pf.p_stop()[0])
    return np.array(p), pf


def test_measurements_of_a_braking_driver_raise_p_stop_and_of_a_driver_going_on_lower_it(forecaster):
    """45 m from the line at 15 m/s as the light turns yellow: 1 s of a driver braking at 3 m/s² and of one
    keeping 15 m/s, measured without noise, take P(stop) to either side of the prior."""
    request = _request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0)], F=60)
    t = 0.2 * np.arange(1, 11)
    braking = np.stack([45.0 - 15.0 * t + 1.5 * t**2, 15.0 - 3.0 * t], -1)
    going = np.stack([45.0 - 15.0 * t, np.full(10, 15.0)], -1)
    up, _ = _stream(forecaster, request, braking, 5)
    down, pf = _stream(forecaster, request, going, 5)
    assert 0.2 < up[0] < 0.8 and up[0] == down[0]  # the prior: the decision model's
    assert up[-1] > up[0] + 0.15 and down[-1] < down[0] - 0.15
    fc = pf.forecast(5.0)
    assert fc.times.size == 25 and fc.meta["filtered_steps"] == 5 and fc.modes().p_pass.iloc[0] > 0.6


def test_the_exact_intent_posterior_is_what_the_filter_approximates(forecaster):
    """Yellow onset 45 m from the line at 15 m/s: 1 s of braking at 3 m/s² and of holding 15 m/s. The
    intent enumerated exactly on the speeds (Forecaster.intent_posterior) starts at the forecast's prior
    and moves away from it; a 2000-particle filter fed the same states with next to no measurement noise
    gives the same P(stop) at every step (to its sampling error)."""
    request = _request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0)], F=60)
    exact_states = Forecaster(tracker=replace(TrackerParams(), d_sigma=0.05, v_sigma=0.01))
    start = replace(request, x0_cov=np.diag([1e-6, 1e-6])[None])
    t = 0.2 * np.arange(1, 6)
    prior = forecaster.intent_prior(request.d_hist, request.v_hist, request.tl_phase, request.tl_elapsed)
    for accel, direction in ((-3.0, 1), (0.0, -1)):
        v = 15.0 + accel * t
        exact = forecaster.intent_posterior(request, v[None])
        assert exact.shape == (1, 6) and exact[0, 0] == pytest.approx(forecaster.calibration.p_stop(prior)[0])
        assert direction * (exact[0, -1] - exact[0, 0]) > 0.3
        states = np.stack([45.0 - 15.0 * t - 0.5 * accel * t**2, v], -1)
        filtered, _ = _stream(exact_states, start, states, 5, n_particles=2000)
        np.testing.assert_allclose(exact[0], filtered, atol=0.03)
    with pytest.raises(ValueError, match=r"v must be \(B, K\)"):
        forecaster.intent_posterior(request, np.zeros(5))
    with pytest.raises(ValueError, match="front vehicle"):
        forecaster.intent_posterior(replace(request, fv_present=np.array([True])), np.zeros((1, 5)))
    assert forecaster.intent_posterior(_request(45.0, 15.0, [(G, 0, 5.0)], F=60), np.full((1, 5), 15.0)) is None


def test_the_same_seed_gives_the_same_stream_and_missing_measurements_leave_the_weights(forecaster):
    request = _request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0)], F=60)
    t = 0.2 * np.arange(1, 6)
    truth = np.stack([45.0 - 15.0 * t, np.full(5, 15.0)], -1)
    a, _ = _stream(forecaster, request, truth, 5, seed=4)
    b, pf = _stream(forecaster, request, truth, 5, seed=4)
    np.testing.assert_array_equal(a, b)
    w = pf.weights()
    pf.step(np.full((1, 2), np.nan))
    np.testing.assert_allclose(pf.weights(), w)
    assert pf.k == 6


def test_a_spat_message_that_repeats_the_held_signal_changes_nothing_and_a_new_one_applies(forecaster):
    """Stepped with the signal it holds as a SPaT message each step, the filter is the one stepped without
    messages; a message that moves the red 2 s earlier changes its forecast; one that announces further
    than the filter holds extends what its forecasts read."""
    request = _request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0)], F=60)
    t = 0.2 * np.arange(1, 6)
    truth = np.stack([45.0 - 15.0 * t, np.full(5, 15.0)], -1)
    plain, repeated, earlier = (ParticleFilter(forecaster, n_particles=300, seed=2) for _ in range(3))
    for pf in (plain, repeated, earlier):
        pf.init(request)
    red_sooner = _request(45.0, 15.0, [(Y, 0, 0.0), (R, 8, 0.0)], F=60)
    for k in range(5):
        plain.step(truth[None, k])
        repeated.step(truth[None, k], tl_phase=request.tl_phase[:, k:], tl_elapsed=request.tl_elapsed[:, k:])
        earlier.step(truth[None, k], tl_phase=red_sooner.tl_phase[:, k:], tl_elapsed=red_sooner.tl_elapsed[:, k:])
    np.testing.assert_array_equal(repeated.weights(), plain.weights())
    np.testing.assert_array_equal(repeated.forecast(5.0).d, plain.forecast(5.0).d)
    np.testing.assert_array_equal(earlier.forecast(5.0).tl_phase, red_sooner.tl_phase[:, 5:30])
    np.testing.assert_array_equal(plain.forecast(5.0).tl_phase, request.tl_phase[:, 5:30])
    assert not np.allclose(earlier.forecast(5.0).d, plain.forecast(5.0).d)
    # a message that repeats 6 s of what the filter holds and announces 6 s more, green from 10 s on
    longer = _request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0), (G, 50, 0.0)], F=65)
    extended = ParticleFilter(forecaster, n_particles=300, seed=2)
    extended.init(_request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0)], F=35))
    for k in range(5):
        extended.step(truth[None, k], tl_phase=longer.tl_phase[:, k:], tl_elapsed=longer.tl_elapsed[:, k:])
    np.testing.assert_array_equal(extended.weights(), plain.weights())
    np.testing.assert_array_equal(extended.forecast(10.0).tl_phase, longer.tl_phase[:, 5:55])


def test_a_driver_who_comes_to_a_yellow_after_t0_draws_an_intent_then(forecaster):
    """At green at t0 no intent is drawn (P(stop) NaN); once the light turns yellow 0.6 s later, the
    driver decides, and from then on P(stop) is the weighted share of stop intents."""
    request = _request(60.0, 15.0, [(G, 0, 20.0), (Y, 3, 0.0), (R, 21, 0.0)], F=60)
    t = 0.2 * np.arange(1, 8)
    truth = np.stack([60.0 - 15.0 * t, np.full(7, 15.0)], -1)
    p, _ = _stream(forecaster, request, truth, 6)
    assert np.isnan(p[:4]).all() and np.isfinite(p[4:]).all()


def test_a_measurement_far_from_every_particle_collapses_the_filter_with_a_clear_error(forecaster):
    request = _request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0)], F=60)
    pf = ParticleFilter(forecaster, n_particles=200, seed=0, min_ess=5.0)
    pf.init(request)
    with pytest.raises(FilterCollapse, match="collapsed at step 1") as caught:
        pf.step(np.array([[45.0 - 3.0 + 80.0, 15.0]]))  # 80 m behind where it can be
    assert caught.value.vehicles.tolist() == [0] and caught.value.ess[0] < 5.0


def test_bad_use_of_the_filter_is_refused(forecaster):
    with pytest.raises(RuntimeError, match="init"):
        ParticleFilter(forecaster).step(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="n_particles"):
        ParticleFilter(forecaster, n_particles=0)
    pf = ParticleFilter(forecaster, n_particles=50)
    pf.init(_request(45.0, 15.0, [(G, 0, 5.0)], F=30))
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        pf.step(np.zeros(2))
    with pytest.raises(ValueError, match="keeps its paths"):
        pf.forecast(5.0, since_t0=True)
    with pytest.raises(ValueError, match="tl_phase and tl_elapsed"):
        pf.step(np.zeros((1, 2)) + np.nan, tl_phase=np.zeros((2, 5)), tl_elapsed=np.zeros((2, 5)))


def _four_requests():
    """Requests of a driver at yellow, two alone at green and red, and one behind a front vehicle."""
    requests = [
        _request(45.0, 15.0, [(Y, 0, 0.0), (R, 18, 0.0)], F=60),
        _request(80.0, 14.0, [(G, 0, 5.0)], F=60),
        _request(30.0, 10.0, [(R, 0, 5.0)], F=60),
    ]
    ahead = _request(55.0, 12.0, [(G, 0, 5.0)], F=60)
    requests.append(replace(ahead, fv_present=np.array([True]), fv_d_hist=ahead.d_hist - 20.0, fv_v_hist=ahead.v_hist))
    return requests


def _started(forecaster, requests):
    """A 64-particle filter started from each of ``requests``, seeded by its place."""
    out = []
    for i, request in enumerate(requests):
        pf = ParticleFilter(forecaster, n_particles=64, seed=i)
        pf.init(request)
        out.append(pf)
    return out


def test_steps_of_many_filters_in_one_pass_are_each_filters_own(forecaster):
    """step_many stacks the filters (with and without a front vehicle apart) into one kernel pass per group:
    each filter's weights, ESS, P(stop) and particles after each step equal its own step's, and a filter
    whose measurement is implausible reports its collapse without stopping the others."""
    requests = _four_requests()

    def measured(k):  # each vehicle keeps its speed; at step 3 the second one jumps 60 m
        z = [np.array([[r.d_hist[0, -1] - (k + 1) * 0.2 * r.v_hist[0, -1], r.v_hist[0, -1]]]) for r in requests]
        if k == 2:
            z[1] = z[1] + np.array([[-60.0, 0.0]])
        return z, [None, None, None, np.array([[z[3][0, 0] - 20.0, z[3][0, 1]]])]

    together, alone = _started(forecaster, requests), _started(forecaster, requests)
    for k in range(3):
        z, z_fv = measured(k)
        results = step_many(together, z, z_fv)
        for i, (pf, result) in enumerate(zip(alone, results)):
            if isinstance(result, FilterCollapse):
                assert (k, i) == (2, 1)
                with pytest.raises(FilterCollapse):
                    pf.step(z[i], z_fv[i])
                continue
            np.testing.assert_allclose(result, pf.step(z[i], z_fv[i]), rtol=1e-6)
            np.testing.assert_allclose(together[i].weights(), pf.weights(), rtol=1e-5, atol=1e-9)
            np.testing.assert_allclose(together[i]._kernel.state[0], pf._kernel.state[0], atol=1e-4)
            np.testing.assert_allclose(together[i].p_stop(), pf.p_stop(), atol=1e-6)
    assert isinstance(results[1], FilterCollapse) and not isinstance(results[0], FilterCollapse)
    assert np.isfinite(together[0].p_stop()).all() and together[3]._kernel.roll_fv  # a decider; two groups
    with pytest.raises(ValueError, match="one measurement"):
        step_many(together, z[:2])


def test_forecasts_of_many_filters_in_one_pass_are_each_filters_own(forecaster):
    """forecast_many stacks the filters (with and without a front vehicle apart) into one kernel pass per
    group: each forecast equals the one its filter gives alone."""
    requests = _four_requests()

    def filters():
        out = _started(forecaster, requests)
        for pf, request in zip(out, requests):
            pf.step(np.array([[request.d_hist[0, -1] - 2.8, request.v_hist[0, -1]]]))
        return out

    together = forecast_many(filters(), 5.0)
    alone = [pf.forecast(5.0) for pf in filters()]
    assert together[3].fv_d is not None and together[0].fv_d is None  # two groups
    for a, b in zip(together, alone):
        np.testing.assert_allclose(a.d, b.d, atol=1e-4)
        if b.intent is not None:
            np.testing.assert_array_equal(a.intent, b.intent)
