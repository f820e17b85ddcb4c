"""Tracking: the models against closed forms, the batch engine against filterpy, robustness, consistency."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import norm

from tlprob.data import validate_tracks
from tlprob.errors import DataError
from tlprob.tracking import OnlineTracker, TrackerParams, estimate_params, run_track, track_corpus
from tlprob.tracking.batch import run_tracks
from tlprob.tracking.models import censored_pseudo_measurement


def simulate_model(model, times, rng, x0=(120.0, 12.0, 0.0)):
    """Truth drawn from the tracker's own process model (a GPS bias, where the model has one, from its
    stationary distribution), and measurements from its measurement model."""
    x = np.array(x0, float)
    if model.dim == 4:
        x = np.r_[x, model.bias_sigma * rng.standard_normal()]
    xs = [x.copy()]
    for dt in np.diff(times):
        F, Q = model.transition(dt)
        x = F @ x + rng.multivariate_normal(np.zeros(model.dim), Q)
        xs.append(x.copy())
    truth = np.array(xs)
    sig = np.where(np.isfinite(model.sigmas), model.sigmas, np.nan)
    z = truth @ model.H.T + rng.standard_normal((len(truth), 3)) * sig
    return truth, z


def test_transition_tends_to_constant_acceleration_kinematics():
    model = TrackerParams(ego_tau=1e7, ego_accel_sigma=1e-6, ego_rate_noise=0.0, gps_bias_sigma=0.0).ego()
    F, Q = model.transition(0.2)
    np.testing.assert_allclose(F, [[1, -0.2, -0.02], [0, 1, 0.2], [0, 0, 1]], atol=1e-6)
    assert np.abs(Q).max() < 1e-12
    q = 0.3
    F, Q = TrackerParams(ego_tau=1e7, ego_accel_sigma=1e-9, ego_rate_noise=q).ego().transition(0.5)
    # white noise on the speed: a random walk, Q_vv = q² dt, Q_dv = -q² dt²/2, Q_dd = q² dt³/3
    np.testing.assert_allclose(
        Q[:2, :2], q**2 * np.array([[0.5**3 / 3, -(0.5**2) / 2], [-(0.5**2) / 2, 0.5]]), rtol=1e-6
    )


def test_singer_stationary_variance():
    model = TrackerParams(ego_tau=0.7, ego_accel_sigma=1.3).ego()
    F, Q = model.transition(50.0)  # long step: the acceleration forgets its start
    assert F[2, 2] == pytest.approx(np.exp(-50 / 0.7), abs=1e-12)
    assert Q[2, 2] == pytest.approx(1.3**2, rel=1e-6)


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.5, 1.0), st.floats(1e-4, 0.25), st.floats(0.02, 0.3))
def test_censored_update_matches_numerical_posterior(mean, var, sigma):
    c = 0.005
    width = 12 * max(np.sqrt(var), sigma)
    v = np.linspace(min(mean, c) - width, max(mean, c) + width, 400_001)
    log_post = norm.logpdf(v, mean, np.sqrt(var)) + norm.logcdf((c - v) / sigma)
    post = np.exp(log_post - log_post.max())
    Z = np.trapezoid(post, v)
    m1 = np.trapezoid(v * post, v) / Z
    m2 = np.trapezoid(v * v * post, v) / Z
    z, R, informative = censored_pseudo_measurement(mean, var, c, sigma)
    if informative:  # a Kalman update with (z, R) reproduces the exact posterior moments
        k = var / (var + R)
        assert mean + k * (z - mean) == pytest.approx(m1, abs=1e-6 + 1e-4 * np.sqrt(var))
        assert (1 - k) * var == pytest.approx(m2 - m1**2, rel=1e-3, abs=1e-9)


def _corpus_trips(corpus, n, step=97):
    tr = corpus.tracks
    ids = tr.trip_id.unique()[::step][:n]
    return [tr[tr.trip_id == i] for i in ids]


@pytest.mark.parametrize("which", ["ego", "ego with GPS bias", "lead"])
def test_batch_engine_equals_filterpy_reference(corpus, which):
    params = TrackerParams(gps_bias_sigma=1.2 if "bias" in which else 0.0)
    model = params.lead() if which == "lead" else params.ego()
    assert model.dim == (4 if "bias" in which else 3)
    T, Z = [], []
    for g in _corpus_trips(corpus, 25):
        if which != "lead":
            T.append(g.time.to_numpy())
            Z.append(g[["d", "v", "a"]].to_numpy())
        else:
            g = g[g.fv_present]
            if len(g) < 3:
                continue
            T.append(g.time.to_numpy())
            Z.append(np.column_stack([g.fv_range, g.fv_range_rate, np.full(len(g), np.nan)]))
    ref = [run_track(model, t, z) for t, z in zip(T, Z)]
    bat = run_tracks(model, T, Z, batch_size=7)
    for r, b in zip(ref, bat):
        np.testing.assert_allclose(b.x_filt, r.x_filt, atol=1e-9)
        np.testing.assert_allclose(b.P_filt, r.P_filt, atol=1e-9)
        np.testing.assert_allclose(b.x_smooth, r.x_smooth, atol=1e-9)
        np.testing.assert_allclose(b.P_smooth, r.P_smooth, atol=1e-9)
        assert (b.rejected == r.rejected).all() and (b.start == r.start).all()
        assert b.loglik == pytest.approx(r.loglik, abs=1e-6)


def test_online_tracker_equals_the_offline_filter(corpus):
    g = _corpus_trips(corpus, 1, step=1234)[0]
    plain = TrackerParams(gps_bias_sigma=0.0)  # no bias state: the filter's [d, v, a] are its whole state
    offline = run_track(plain.ego(), g.time.to_numpy(), g[["d", "v", "a"]].to_numpy())
    tracker = OnlineTracker(plain)
    means, covs = [], []
    for row in g.itertuples():
        tracker.update(row.time, d=row.d, v=row.v, a=row.a)
        means.append(tracker.ego_mean)
        covs.append(tracker.ego_cov)
    np.testing.assert_allclose(np.array(means), offline.x_filt, atol=1e-9)
    np.testing.assert_allclose(np.array(covs), offline.P_filt, atol=1e-9)


def test_filter_is_consistent_on_data_from_its_own_model_with_irregular_steps():
    rng = np.random.default_rng(3)
    model = TrackerParams(gps_bias_sigma=0.0).ego()
    results, truths = [], []
    for _ in range(60):
        times = np.cumsum(rng.uniform(0.05, 0.3, 150))
        truth, z = simulate_model(model, times, rng, x0=(200.0, 40.0, 0.0))  # fast enough never to stop
        results.append(run_track(model, times, z))
        truths.append(truth)
    e = np.concatenate([t - r.x_filt for t, r in zip(truths, results)])
    P = np.concatenate([r.P_filt for r in results])
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(P), e)
    assert nees.mean() == pytest.approx(3.0, rel=0.08)
    es = np.concatenate([t - r.x_smooth for t, r in zip(truths, results)])
    assert np.sqrt((es**2).mean(0))[0] < np.sqrt((e**2).mean(0))[0]  # the smoother beats the filter


def test_gps_bias_state_keeps_the_filter_consistent():
    """Positions with a slowly varying bias (sigma 1.2 m, tau 20 s) on top of white noise: the tracker
    with the bias state is consistent on [d, v] (NEES ~ 2), the one without it is not."""
    rng = np.random.default_rng(4)
    biased = TrackerParams(gps_bias_sigma=1.2, gps_bias_tau=20.0)
    times = np.round(np.arange(0, 40, 0.1), 6)
    runs = [simulate_model(biased.ego(), times, rng, x0=(500.0, 40.0, 0.0)) for _ in range(40)]  # never stops
    nees = {}
    for name, params in (("with bias state", biased), ("without", TrackerParams())):
        values = []
        for (truth, _), r in zip(runs, run_tracks(params.ego(), [times] * len(runs), [z for _, z in runs])):
            e = truth[:, :2] - r.x_filt[:, :2]
            values.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(r.P_filt[:, :2, :2]), e)[50:])  # after the start
        nees[name] = float(np.concatenate(values).mean())
    assert nees["with bias state"] == pytest.approx(2.0, rel=0.15), nees
    assert nees["without"] > 4.0, nees


def test_estimate_params_finds_a_gps_bias():
    """Trips of 50 s with a GPS bias of sigma 1.2 m, tau 20 s: the fit splits the position error into
    white noise and the bias (trips much shorter than tau would show only the bias's drift rate). The
    full fit from the defaults on a biased corpus is in ``benchmarks/bench_gps_bias.py``."""
    rng = np.random.default_rng(12)
    true = TrackerParams(
        d_sigma=0.5, v_sigma=0.2, a_sigma=0.3, ego_tau=2.0, ego_accel_sigma=0.8, gps_bias_sigma=1.2, gps_bias_tau=20.0
    )
    times = np.round(np.arange(0, 50, 0.1), 6)
    frames = [
        _tracks_from(times, *simulate_model(true.ego(), times, rng, x0=(1600.0, 30.0, 0.0)), trip=k) for k in range(24)
    ]
    tracks, _ = validate_tracks(pd.concat(frames, ignore_index=True))
    start = replace(true, d_sigma=1.0, gps_bias_sigma=0.0)  # the process known, the GPS error not
    fitted = estimate_params(tracks, start, max_tracks=24, only=("d_sigma", "gps_bias_sigma", "gps_bias_tau"))
    assert (fitted.v_sigma, fitted.ego_tau) == (true.v_sigma, true.ego_tau)  # only what was asked is fitted
    with pytest.raises(ValueError, match="'only' parameter of estimate_params"):
        estimate_params(tracks, only=("d_sigmaa",))
    assert fitted.gps_bias_sigma == pytest.approx(1.2, rel=0.3) and fitted.d_sigma == pytest.approx(0.5, rel=0.15), (
        fitted
    )
    assert 8.0 < fitted.gps_bias_tau < 50.0, fitted


def test_simulated_gps_bias_is_a_gauss_markov_process_per_trip():
    from tlprob.data.noise import SensorNoise, add_sensor_noise, gauss_markov

    rng = np.random.default_rng(0)
    t = np.tile(np.round(np.arange(0, 300, 0.1), 6), 40)
    trip = np.repeat(np.arange(40), 3000)
    b = gauss_markov(trip, t, 1.2, 20.0, rng)
    assert b.std() == pytest.approx(1.2, rel=0.1)
    same = np.diff(trip, 200) == 0  # pairs 20 s apart within a trip
    assert np.corrcoef(b[:-200][same[: len(b) - 200]], b[200:][same[: len(b) - 200]])[0, 1] == pytest.approx(
        np.exp(-1), abs=0.08
    )
    irregular = np.sort(rng.uniform(0, 300, 3000))  # dropouts and jitter: the same process
    assert gauss_markov(np.zeros(3000), irregular, 1.2, 20.0, rng).std() == pytest.approx(1.2, rel=0.35)
    frame = pd.DataFrame(
        {
            "trip_id": trip[:600],
            "time": t[:600],
            "d_true": 100.0,
            "v_true": 10.0,
            "a_true": 0.0,
            "fv_range_true": np.nan,
            "fv_range_rate_true": np.nan,
        }
    )
    plain = add_sensor_noise(frame, SensorNoise(), np.random.default_rng(1))
    drifting = add_sensor_noise(frame, SensorNoise(d_bias_sigma=1.2), np.random.default_rng(1))
    for col in ("v", "a"):  # the bias is drawn last: every other error is the same
        np.testing.assert_array_equal(plain[col], drifting[col])
    assert np.abs(drifting["d"] - plain["d"]).max() > 0.1
    with pytest.raises(ValueError, match="d_bias_sigma >= 0"):
        SensorNoise(d_bias_sigma=-1.0)


def test_dropouts_grow_the_uncertainty_and_are_survived():
    rng = np.random.default_rng(5)
    model = TrackerParams(gps_bias_sigma=0.0).ego()
    times = np.round(np.arange(0, 30, 0.1), 6)
    truth, z = simulate_model(model, times, rng, x0=(300.0, 14.0, 0.0))
    keep = (times < 10.0) | (times >= 14.0)  # a 4 s dropout
    r = run_track(model, times[keep], z[keep])
    before, after = np.flatnonzero(keep)[[99, 100]]
    assert r.P_filt[100, 0, 0] > 10 * r.P_filt[99, 0, 0]  # uncertainty after the gap
    err = truth[keep] - r.x_smooth
    assert np.sqrt((err[:, 1] ** 2).mean()) < 0.1 and r.start.sum() == 1


def _tracks_from(times, truth, z, trip=1, fv=None):
    d = z[:, 0]
    frame = pd.DataFrame(
        {
            "trip_id": trip,
            "time": times,
            "d": d,
            "v": np.maximum(z[:, 1], 0),
            "a": z[:, 2],
            "fv_present": False,
            "fv_range": np.nan,
            "fv_range_rate": np.nan,
            "tl_phase": "G",
            "tl_elapsed": 1.0 + times,
            "tod": 10.0,
        }
    )
    if fv is not None:
        frame["fv_present"], frame["fv_range"], frame["fv_range_rate"], frame["fv_id"] = True, fv[0], fv[1], fv[2]
    return frame


def test_outliers_are_rejected_and_counted(corpus):
    g = _corpus_trips(corpus, 1, step=2222)[0].reset_index(drop=True)
    spiky = g.copy()
    rows = np.arange(30, len(g) - 30, 40)
    spiky.loc[rows, "d"] += 25.0  # GPS multipath jumps
    spiky.loc[rows + 7, "v"] += 4.0
    clean, _ = track_corpus(g, progress=False)
    dirty, report = track_corpus(spiky, progress=False)
    assert report.outliers["d"] == len(rows) and report.outliers["v"] >= len(rows)
    for q in ("d", "v"):
        rmse = lambda t: np.sqrt(np.mean((t[f"{q}_est"] - t[f"{q}_true"]) ** 2))
        assert rmse(dirty) < 1.3 * rmse(clean)


def test_lost_position_track_is_reinitialised():
    rng = np.random.default_rng(1)
    model = TrackerParams().ego()
    times = np.round(np.arange(0, 20, 0.1), 6)
    truth, z = simulate_model(model, times, rng, x0=(300.0, 14.0, 0.0))
    z[100:, 0] += 40.0  # the position reference jumps for good (a new map match)
    r = run_track(model, times, z)
    assert r.start.sum() == 2 and r.start[100 + TrackerParams().reinit_after - 1]
    assert abs(r.x_filt[-1, 0] - z[-1, 0]) < 3.0


def test_cut_in_starts_a_new_lead_track_with_and_without_ids():
    t = np.round(np.arange(0, 20, 0.1), 6)
    r1 = 40.0 - 0.5 * t  # the first front vehicle, closing at 0.5 m/s
    r2 = 15.0 + 0.2 * (t - 10)  # a car cuts in at t = 10 s
    rng = np.random.default_rng(0)
    r = np.where(t < 10, r1, r2) + 0.3 * rng.standard_normal(len(t))
    rr = np.where(t < 10, -0.5, 0.2) + 0.15 * rng.standard_normal(len(t))
    truth = np.column_stack([120 - 10 * t, np.full(len(t), 10.0), np.zeros(len(t))])
    z = truth + rng.standard_normal(truth.shape) * [1.0, 0.1, 0.2]
    for ids in (np.where(t < 10, 7, 8), np.full(len(t), -1)):
        frame = _tracks_from(t, truth, z, fv=(r, rr, ids))
        if (ids < 0).all():
            frame = frame.drop(columns="fv_id")
        tracks, _ = validate_tracks(frame)
        out, report = track_corpus(tracks, progress=False)
        after = out[(out.time > 10.5)]
        assert np.abs(after.fv_range_est - (15.0 + 0.2 * (after.time - 10))).max() < 1.0
        if "fv_id" in frame:
            assert report.lead_tracks == 2 and report.lead_restarts == 0
        else:
            assert report.lead_tracks == 1 and report.lead_restarts == 1


def test_bad_input_gives_the_documented_errors():
    tracker = OnlineTracker()
    tracker.update(0.0, d=10.0, v=1.0)
    with pytest.raises(DataError) as info:
        tracker.update(0.1, d=float("nan"), v=1.0)
    assert (info.value.rule, info.value.column) == ("nan", "d")
    with pytest.raises(DataError, match="rule: time_not_increasing"):
        tracker.update(0.0, d=10.0)
    with pytest.raises(DataError, match="rule: negative_speed"):
        tracker.update(0.2, v=-1.0)
    with pytest.raises(ValueError, match="'v_sigma' parameter of TrackerParams must be > 0. Got -0.1 instead"):
        TrackerParams(v_sigma=-0.1)
    with pytest.raises(DataError, match="rule: time_not_increasing") as info:
        run_track(TrackerParams().ego(), np.array([0.0, 0.2, 0.1]), np.ones((3, 3)))
    assert info.value.row == 2
    assert tracker.time == 0.0 and np.isfinite(tracker.ego_mean).all()  # refused input changed nothing


def test_estimate_params_recovers_the_noise_of_simulated_sensors():
    rng = np.random.default_rng(11)
    true = TrackerParams(
        d_sigma=0.5, v_sigma=0.2, a_sigma=0.3, ego_tau=2.0, ego_accel_sigma=0.8, ego_rate_noise=0.05, gps_bias_sigma=0.0
    )
    frames = []
    for k in range(30):
        times = np.round(np.arange(0, 30, 0.1), 6)
        truth, z = simulate_model(true.ego(), times, rng, x0=(400.0, 14.0, 0.0))
        frames.append(_tracks_from(times, truth, z, trip=k))
    tracks, _ = validate_tracks(pd.concat(frames, ignore_index=True))
    fitted = estimate_params(tracks, TrackerParams(gps_bias_sigma=0.0), max_tracks=30)
    for name in ("d_sigma", "v_sigma", "a_sigma"):
        assert getattr(fitted, name) == pytest.approx(getattr(true, name), rel=0.1), name
    assert fitted.gps_bias_sigma < 0.15, fitted  # no bias in these positions: next to none fitted
    # over 30 s trips what is identifiable is the acceleration noise's spectral density 2 sigma² / tau
    spectral = lambda p: 2 * p.ego_accel_sigma**2 / p.ego_tau
    assert spectral(fitted) == pytest.approx(spectral(true), rel=0.3), fitted


def test_online_filter_is_consistent_on_the_corpus(corpus):
    """The default filter has the corpus's GPS bias as a state: its errors match its covariances. A filter
    without the bias state is overconfident on these positions."""
    from tlprob.data import SensorNoise
    from tlprob.tracking import track
    from tlprob.tracking.assess import nees_test

    noise = SensorNoise.from_dict(corpus.meta["spec"]["noise"])
    assert (TrackerParams().gps_bias_sigma, TrackerParams().gps_bias_tau) == (noise.d_bias_sigma, noise.d_bias_tau)
    sub = replace(corpus, tracks=corpus.tracks[corpus.tracks.run_id % 3 == 0].reset_index(drop=True))
    results = {
        name: nees_test(track(sub, p, progress=False)[0].tracks)
        for name, p in (("default", TrackerParams()), ("no bias state", TrackerParams(gps_bias_sigma=0.0)))
    }
    for state in ("ego_dv", "lead"):
        row = results["default"].loc[state]
        # within 10 % of its degrees of freedom: the chi-square band of a perfect model is narrower, and
        # the filter's kinematic model is not SUMO's drivers (ANEES of d, v was 2.10 for 2 on these runs)
        assert 0.9 * row.dof <= row.anees <= 1.1 * row.dof, results["default"]
    assert results["no bias state"].loc["ego_dv", "anees"] > 3 * results["no bias state"].loc["ego_dv", "dof"]


def test_smoother_beats_savitzky_golay_on_every_quantity(tracked_corpus):
    from tlprob.data.summary import SPLIT_SEED
    from tlprob.data.windows import assign_splits
    from tlprob.tracking.assess import rmse_table
    from tlprob.tracking.savgol import savgol_column, select_savgol

    tr = tracked_corpus.tracks
    split = tr["trip_id"].map(assign_splits(tr, seed=SPLIT_SEED)).to_numpy()
    pick = lambda name, k: tr[
        (split == name) & tr["trip_id"].isin(tr.loc[split == name, "trip_id"].unique()[::k])
    ].reset_index(drop=True)
    val, test = pick("val", 8), pick("test", 4)
    sg = {q: savgol_column(test, q, c) for q, c in select_savgol(val).items()}
    table = rmse_table(test, extra={"savitzky-golay": sg})
    assert (table["rts smoother"] < table["savitzky-golay"]).all(), table
    assert (table["rts smoother"] < table["kalman filter"]).all(), table


def test_tracked_windows_use_the_estimates(tracked_corpus):
    from tlprob.data import WindowSpec, build_grid, extract_windows

    sub = tracked_corpus.tracks[tracked_corpus.tracks.run_id == 3]
    from dataclasses import replace as dc_replace

    corpus = dc_replace(tracked_corpus, tracks=sub.reset_index(drop=True))
    for source, suffix in (("tracked", "_est"), ("filtered", "_filt")):
        spec = WindowSpec(source=source)
        windows = extract_windows(build_grid(corpus, spec), spec)
        x = windows.inputs(np.arange(50))
        raw = windows.take([f"v{suffix}", f"fv_d{suffix}"], np.arange(50))
        np.testing.assert_array_equal(x["v"], raw[f"v{suffix}"])
        np.testing.assert_array_equal(x["fv_d"], raw[f"fv_d{suffix}"], strict=False)
        assert (x["v"] >= 0).all()


@pytest.mark.parametrize("t0", [2.0, 12.0])
def test_a_vehicle_standing_with_exact_zero_speed_stays_where_it_stands(t0):
    """Sensors and smoothed tracks that read an exact 0 at rest: d(t0) of the request within 0.1 m of
    the measured 5.000 m, from the batch filter and from the online tracker alike."""
    from tlprob.config import DEFAULT_GRID
    from tlprob.inference.request import requests_from_tracks

    t = np.arange(0, 14.0, 0.1)
    tracks = pd.DataFrame(
        {"trip_id": 1, "run_id": 1, "vehicle_id": 1, "signal_group": "E", "time": t, "d": 5.0, "v": 0.0, "a": 0.0,
         "fv_present": False, "fv_range": np.nan, "fv_range_rate": np.nan, "tl_phase": "R", "tl_elapsed": 5 + t,
         "tod": 8.0}
    )  # fmt: skip
    request = requests_from_tracks(tracks, np.array([1]), np.array([t0]), DEFAULT_GRID, TrackerParams())
    assert abs(request.d_hist[0, -1] - 5.0) < 0.1 and (request.v_hist[0] < 0.01).all()
    online = OnlineTracker()
    for row in tracks[tracks.time <= t0 + 1e-9].itertuples():
        online.update(row.time, d=row.d, v=row.v, a=row.a)
    assert abs(online.ego_mean[0] - 5.0) < 0.1


def test_standing_under_clipped_speed_noise_stays_unbiased():
    """A standing vehicle whose speed reads max(0, v + e) (the corpus's sensor model): the censored
    updates and the zero-velocity updates of runs of zeros leave d(t0) unbiased."""
    from tlprob.config import DEFAULT_GRID
    from tlprob.inference.request import requests_from_tracks

    rng = np.random.default_rng(0)
    t = np.arange(0, 14.0, 0.1)
    tracks = pd.concat(
        [
            pd.DataFrame(
                {
                    "trip_id": k,
                    "run_id": 1,
                    "vehicle_id": k,
                    "signal_group": "E",
                    "time": t,
                    "d": 5.0 + rng.normal(0, 1.0, len(t)),
                    "v": np.maximum(0, rng.normal(0, 0.1, len(t))),
                    "a": rng.normal(0, 0.2, len(t)),
                    "fv_present": False,
                    "fv_range": np.nan,
                    "fv_range_rate": np.nan,
                    "tl_phase": "R",
                    "tl_elapsed": 5 + t,
                    "tod": 8.0,
                }
            )  # fmt: skip
            for k in range(100)
        ],
        ignore_index=True,
    )
    request = requests_from_tracks(tracks, np.arange(100), np.full(100, 12.0), DEFAULT_GRID, TrackerParams())
    error = request.d_hist[:, -1] - 5.0
    assert abs(error.mean()) < 3 * error.std() / 10 + 0.02 and np.sqrt((error**2).mean()) < 0.2
