"""Forecast inputs: every bad request is refused with its documented error; forecasts leave the caller's RNG alone."""

from __future__ import annotations

import threading
import time

import numpy as np
import pandas as pd
import pytest
import torch

from tlprob import DataError, Forecaster, ForecastRequest
from tlprob.data import SignalTimeline
from tlprob.data.schema import Phase
from tlprob.dynamics import A_MAX, A_MIN

G, Y, R = int(Phase.G), int(Phase.Y), int(Phase.R)


@pytest.fixture(scope="module")
def forecaster():
    return Forecaster()


def _cruising(d0=45.0, v0=15.0, n=10, dt=0.2):
    return d0 + v0 * dt * np.arange(n - 1, -1, -1), np.full(n, v0)


def _green(B=1, F=25, elapsed=20.0):
    return np.full((B, F), G), elapsed + 0.2 * np.tile(np.arange(F), (B, 1))


def _refused(rule: str, **kwargs) -> DataError:
    d, v = _cruising()
    args = {"d_hist": d, "v_hist": v, "tod": 8.0} | kwargs
    with pytest.raises(DataError) as info:
        ForecastRequest.from_arrays(**args)
    assert info.value.rule == rule, str(info.value)
    assert "\n" not in str(info.value)
    return info.value


def test_non_finite_histories_name_the_vehicle():
    d, v = _cruising()
    batch_d = np.stack([d, d, np.full(10, np.nan)])
    err = _refused("nan", d_hist=batch_d, v_hist=np.stack([v, v, v]))
    assert err.row == 2 and "vehicle 2" in err.detail
    _refused("nan", v_hist=np.full(10, np.inf))


@pytest.mark.parametrize("tod", [np.inf, -0.5, 24.0])
def test_time_of_day_outside_0_24_is_refused(tod):
    assert _refused("out_of_range", tod=tod).column == "tod"


def test_signal_inputs_are_checked():
    phase, elapsed = _green()
    _refused("unknown_phase", tl_phase=np.where(np.arange(25) == 4, 9, phase), tl_elapsed=elapsed)
    _refused("out_of_range", tl_phase=phase, tl_elapsed=-elapsed)
    _refused("out_of_range", tl_phase=phase, tl_elapsed=np.where(np.arange(25) == 3, np.nan, elapsed))
    _refused("nan", tl_phase=phase)
    one = ForecastRequest.from_arrays(
        *_cruising(), 8.0, tl_phase=phase[0], tl_elapsed=elapsed[0]
    )  # 1-d for one vehicle
    assert one.tl_phase.shape == one.tl_elapsed.shape == (1, 25)
    d, v = _cruising()
    with pytest.raises(DataError, match="must both be"):
        ForecastRequest.from_arrays(np.stack([d, d]), np.stack([v, v]), 8.0, tl_phase=phase, tl_elapsed=elapsed[0])
    _refused("nan", run_id=[0], signal_group=["main"], t0=[np.nan])
    _refused("out_of_range", run_id=[0, 1], signal_group=["main"], t0=[1.0])


def test_front_vehicle_shapes_and_values_are_checked():
    d, v = _cruising()
    _refused("out_of_range", fv_d_hist=d[:5] + 20, fv_v_hist=v[:5])
    _refused("out_of_range", fv_d_hist=np.stack([d, d]) + 20, fv_v_hist=np.stack([v, v]))
    _refused("out_of_range", fv_d_hist=np.full(10, np.inf), fv_v_hist=v)
    seen_late = ForecastRequest.from_arrays(d, v, 8.0, np.where(np.arange(10) < 4, np.nan, d + 20), v)
    assert seen_late.fv_present[0] and np.isfinite(seen_late.fv_d_hist).all()


def test_empty_batches_and_bad_covariances():
    _refused("empty", d_hist=np.zeros((0, 10)), v_hist=np.zeros((0, 10)))
    _refused("out_of_range", x0_cov=np.array([[1.0, 2.0], [2.0, 1.0]]))
    _refused("out_of_range", x0_cov=np.full((2, 2), np.nan))
    _refused("out_of_range", x0_cov=np.eye(3))


def test_horizon_particles_and_seed_out_of_range_are_value_errors(forecaster):
    phase, elapsed = _green(F=400)
    req = ForecastRequest.from_arrays(*_cruising(), 8.0, tl_phase=phase, tl_elapsed=elapsed)
    for horizon in (0.0, -1.0, np.inf, np.nan, 100.0, 0.3):
        with pytest.raises(ValueError, match="'horizon'"):
            forecaster.forecast(req, horizon=horizon, n_particles=10)
        with pytest.raises(ValueError, match="'horizon'"):
            forecaster.most_probable(req, horizon=horizon)
    for n in (0, -3, 10**9, 2.5, True):
        with pytest.raises(ValueError, match="'n_particles'"):
            forecaster.forecast(req, n_particles=n)
    for seed in (-1, 2**64, 1.5):
        with pytest.raises(ValueError, match="'seed'"):
            forecaster.forecast(req, n_particles=10, seed=seed)


def test_a_forecast_origin_long_after_the_last_measurement_is_refused(forecaster, corpus):
    trip = corpus.tracks[corpus.tracks.trip_id == corpus.tracks.trip_id.iloc[0]]
    with pytest.raises(DataError, match="after trip") as info:
        forecaster.request_from_tracks(trip, t0=1e9)
    assert info.value.rule == "out_of_range"
    last = trip.time.max()
    assert forecaster.request_from_tracks(trip, t0=last + 0.5).batch == 1  # a short gap is bridged


def test_forecasts_leave_the_callers_torch_stream_alone(forecaster):
    phase, elapsed = _green()
    req = ForecastRequest.from_arrays(
        *_cruising(), 8.0, x0_cov=np.diag([0.04, 0.01]), tl_phase=phase, tl_elapsed=elapsed
    )
    torch.manual_seed(123)
    expected = torch.rand(5)
    torch.manual_seed(123)
    forecaster.forecast(req, n_particles=50, seed=0)
    forecaster.forecast(req, n_particles=50, seed=0, compiled=False)
    forecaster.most_probable(req)
    forecaster.condition(req, np.full((1, 25, 2), np.nan), n_particles=20, seed=3)
    assert torch.equal(torch.rand(5), expected)


def test_a_generator_as_seed_draws_each_calls_seed_from_its_state(forecaster):
    """Calls sharing one numpy (or torch) Generator draw apart; a Generator in the same state gives the
    same particles, and meta["seed"] is the seed drawn (rerunning with it reproduces them)."""
    phase, elapsed = _green()
    req = ForecastRequest.from_arrays(
        *_cruising(), 8.0, x0_cov=np.diag([0.04, 0.01]), tl_phase=phase, tl_elapsed=elapsed
    )
    rng = np.random.default_rng(5)
    first, second = (forecaster.forecast(req, n_particles=50, seed=rng) for _ in range(2))
    assert not np.allclose(first.d, second.d)
    again = forecaster.forecast(req, n_particles=50, seed=np.random.default_rng(5))
    np.testing.assert_array_equal(again.d, first.d)
    np.testing.assert_array_equal(forecaster.forecast(req, n_particles=50, seed=first.meta["seed"]).d, first.d)
    drawn = [forecaster.forecast(req, n_particles=50, seed=torch.Generator().manual_seed(9)) for _ in range(2)]
    np.testing.assert_array_equal(drawn[0].d, drawn[1].d)


def test_threads_forecasting_at_once_get_the_serial_particles(forecaster):
    phase, elapsed = _green()
    req = ForecastRequest.from_arrays(
        *_cruising(), 8.0, x0_cov=np.diag([0.04, 0.01]), tl_phase=phase, tl_elapsed=elapsed
    )
    serial = {seed: forecaster.forecast(req, n_particles=100, seed=seed, compiled=False).d for seed in range(4)}
    got = {}
    threads = [
        threading.Thread(
            target=lambda s=s: got.__setitem__(s, forecaster.forecast(req, n_particles=100, seed=s, compiled=False).d)
        )
        for s in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for seed in range(4):
        np.testing.assert_array_equal(got[seed], serial[seed])


@pytest.mark.parametrize("front_vehicle", [False, True])
def test_only_the_deciding_driver_draws_an_intent(forecaster, front_vehicle):
    """A batch with one driver at yellow onset and one at green (the latter behind a front vehicle or not):
    the one at yellow draws a pass/stop intent per particle, the other none, and the batch is drawn as
    many particles as it asks for."""
    at_yellow = _cruising(d0=45.0, v0=15.0)
    at_green = _cruising(d0=80.0, v0=12.0)
    yellow = (
        np.where(np.arange(40) < 18, Y, R)[None],
        np.where(np.arange(40) < 18, 0.2 * np.arange(40), 0.2 * (np.arange(40) - 18))[None],
    )
    green = _green(F=40)
    fv = {}
    if front_vehicle:  # 25 m ahead of the driver at green; none ahead of the one at yellow
        fv = {
            "fv_d_hist": np.stack([at_green[0] - 25.0, np.full(10, np.nan)]),
            "fv_v_hist": np.stack([at_green[1], np.full(10, np.nan)]),
        }
    batch = ForecastRequest.from_arrays(
        np.stack([at_green[0], at_yellow[0]]),
        np.stack([at_green[1], at_yellow[1]]),
        17.0,
        tl_phase=np.concatenate([green[0], yellow[0]]),
        tl_elapsed=np.concatenate([green[1], yellow[1]]),
        **fv,
    )
    both = forecaster.forecast(batch, horizon=8.0, n_particles=200, seed=4)
    assert both.d.shape == (2, 200, 40) and both.intent.shape == (2, 200)
    if front_vehicle:
        assert np.isfinite(both.fv_d[0]).all() and np.isnan(both.fv_d[1]).all()
    decision = both.meta["decision"]
    assert decision["applied"] == [False, True] and decision["p_stop"][0] is None and 0 < decision["p_stop"][1] < 1
    modes = both.modes()
    assert np.isnan(modes.p_stop_intent.iloc[0]) and 0 < modes.p_stop_intent.iloc[1] < 1
    assert (both.intent[0] == 0).all() and set(np.unique(both.intent[1])) <= {-1, 1}


def test_a_timeline_of_millisecond_phases_asked_past_its_end_is_quick(forecaster):
    starts = np.arange(3000) * 0.001
    timeline = SignalTimeline.from_frame(
        pd.DataFrame({"start": starts, "end": starts + 0.001, "phase": np.array(["G", "Y", "R"])[np.arange(3000) % 3]})
    )
    req = ForecastRequest.from_arrays(*_cruising(), 8.0, run_id=[0], signal_group=["main"], t0=[2.9995])
    started = time.perf_counter()
    fc = forecaster.forecast(req, timeline, horizon=5.0, n_particles=500, seed=0)
    assert fc.signal_status[0] == "sampled"
    assert time.perf_counter() - started < 20.0  # a guard against the per-particle loop (173 s), not a benchmark


@pytest.mark.parametrize("deterministic", [True, False])
def test_speeds_and_accelerations_stay_physical_at_the_longest_horizon(forecaster, deterministic):
    horizon = forecaster.grid.max_horizon_s
    F = forecaster.grid.steps_for(horizon)
    phase, elapsed = _green(B=3, F=F)
    d = np.stack([_cruising(d0=d0, v0=v0)[0] for d0, v0 in ((900.0, 19.0), (600.0, 25.0), (300.0, 5.0))])
    v = np.stack([np.full(10, v0) for v0 in (19.0, 25.0, 5.0)])
    req = ForecastRequest.from_arrays(d, v, 13.0, tl_phase=phase, tl_elapsed=elapsed)
    fc = (
        forecaster.most_probable(req, horizon=horizon)
        if deterministic
        else forecaster.forecast(req, horizon=horizon, n_particles=100)
    )
    v_max = forecaster._net("mdn", "All").normaliser.v_max
    assert (fc.v <= np.maximum(v[:, -1], v_max)[:, None, None] + 1e-4).all() and (fc.v >= 0).all()
    assert (fc.a >= A_MIN - 1e-3).all() and (fc.a <= A_MAX + 1e-3).all()


def test_forecasts_run_on_their_own_threads_and_restore_the_process_settings(forecaster):
    from threadpoolctl import threadpool_info

    phase, elapsed = _green()
    req = ForecastRequest.from_arrays(*_cruising(), 8.0, tl_phase=phase, tl_elapsed=elapsed)
    before_torch = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        before_pools = [p["num_threads"] for p in threadpool_info()]
        forecaster.forecast(req, n_particles=20)
        Forecaster(threads=None).most_probable(req)
        assert torch.get_num_threads() == 2
        assert [p["num_threads"] for p in threadpool_info()] == before_pools
    finally:
        torch.set_num_threads(before_torch)
    with pytest.raises(ValueError, match="'threads'"):
        Forecaster(threads=0)


def test_an_unknown_time_of_day_is_the_training_median_and_said_so(forecaster, corpus):
    d, v = _cruising()
    phase, elapsed = _green(B=2)
    known = ForecastRequest.from_arrays(
        np.stack([d, d]), np.stack([v, v]), [8.0, forecaster.default_tod], tl_phase=phase, tl_elapsed=elapsed
    )
    unknown = ForecastRequest.from_arrays(
        np.stack([d, d]), np.stack([v, v]), [8.0, np.nan], tl_phase=phase, tl_elapsed=elapsed
    )
    assert 7.0 < forecaster.default_tod < 17.0  # the shipped policies' training median, from ood.json
    a = forecaster.forecast(unknown, n_particles=50, seed=4)
    b = forecaster.forecast(known, n_particles=50, seed=4)
    np.testing.assert_array_equal(a.d, b.d)
    assert a.meta["tod_assumed"] == [False, True] and a.meta["tod_assumed_h"] == forecaster.default_tod
    assert "tod_assumed" not in b.meta
    assert np.isfinite(a.ood_score).all()  # scored on the inputs it has
    # a tracks table without the column reads as unknown; training refuses it
    from tlprob.data import validate_tracks
    from tlprob.inference.data import training_sequences

    tracks, _ = validate_tracks(corpus.tracks.drop(columns="tod").head(400))
    assert tracks["tod"].isna().all()
    with pytest.raises(DataError, match="time of day must be known to train") as err:
        training_sequences(type(corpus)(tracks, corpus.signals))
    assert err.value.column == "tod"


def test_a_front_vehicles_length_places_its_front_bumper_and_travels_with_the_request(corpus):
    from tlprob.data import validate_tracks
    from tlprob.data.schema import NOMINAL_VEHICLE_LENGTH
    from tlprob.inference import request_from_frame, requests_frame, requests_from_tracks

    d, v = _cruising()
    _refused("out_of_range", fv_d_hist=d + 20, fv_v_hist=v, fv_length=0.1)
    _refused("out_of_range", fv_d_hist=d + 20, fv_v_hist=v, fv_length=[4.5, 4.5])
    nominal = ForecastRequest.from_arrays(d, v, 8.0, d - 20, v, fv_length=np.nan)
    assert nominal.fv_length[0] == NOMINAL_VEHICLE_LENGTH
    trip = corpus.tracks[corpus.tracks["fv_present"]]["trip_id"].iloc[0]
    rows = corpus.tracks[corpus.tracks["trip_id"] == trip].drop(columns="fv_length")  # as recorded without lengths
    t0 = float(rows["time"][rows["fv_present"] & (rows["time"] > rows["time"].iloc[0] + 3)].iloc[0])
    plain = requests_from_tracks(rows, [trip], [t0])
    truck, _ = validate_tracks(rows.assign(fv_length=np.where(rows["fv_present"], 12.0, np.nan)))
    long = requests_from_tracks(truck, [trip], [t0])
    assert plain.fv_length is None and long.fv_length[0] == 12.0
    seen = long.fv_present[0]
    assert seen
    np.testing.assert_allclose(long.fv_d_hist[0, -1], plain.fv_d_hist[0, -1] - (12.0 - NOMINAL_VEHICLE_LENGTH))
    back = request_from_frame(requests_frame(long))
    np.testing.assert_array_equal(back.fv_length, long.fv_length)
