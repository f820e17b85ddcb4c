"""The forecaster: reproducibility, physics, V2I effects, dilemma modes, conditioning, bad input, CLI."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from tlprob import DataError, Forecaster, ForecastRequest
from tlprob.data import SignalTimeline
from tlprob.data.schema import Phase
from tlprob.inference.signal_future import MIN_SAMPLED_PHASE_S

G, Y, R = int(Phase.G), int(Phase.Y), int(Phase.R)
NEXT = {G: Y, Y: R, R: G}  # the order of the phases


@pytest.fixture(scope="module")
def forecaster():
    return Forecaster()


def _cruising(d0=45.0, v0=15.0, n=10, dt=0.2):
    d = d0 + v0 * dt * np.arange(n - 1, -1, -1)
    return d, np.full(n, v0)


def _signal(phases, F=25):
    """(1, F) phase codes and elapsed times from a list of (phase, start_step, elapsed_at_start)."""
    phase, elapsed = np.empty((1, F), np.int64), np.empty((1, F))
    for ph, k0, e0 in phases:
        phase[0, k0:] = ph
        elapsed[0, k0:] = e0 + 0.2 * np.arange(F - k0)
    return phase, elapsed


def test_same_seed_same_particles_and_physical_validity(forecaster):
    d, v = _cruising()
    phase, elapsed = _signal([(G, 0, 20.0)])
    req = ForecastRequest.from_arrays(d, v, 8.0, x0_cov=np.diag([0.04, 0.01]), tl_phase=phase, tl_elapsed=elapsed)
    a, b = forecaster.forecast(req, n_particles=200, seed=7), forecaster.forecast(req, n_particles=200, seed=7)
    np.testing.assert_array_equal(a.d, b.d)
    c = forecaster.forecast(req, n_particles=200, seed=8)
    assert not np.array_equal(a.d, c.d)
    assert (a.v >= 0).all() and (a.a >= -9.0 - 1e-4).all() and (a.a <= 4.0 + 1e-4).all()
    assert a.d.shape == (1, 200, 25) and np.all(np.diff(a.d, axis=-1) <= 1e-4)  # never backwards


def test_stopped_at_red_departs_when_v2i_says_green_in_0_35_s(forecaster):
    """The paper's motivating example: standing at a red that turns green at t0 + 0.35 s (here the first
    car of the queue, 2 m before the line; with cars ahead their departure tells the NoTL model too)."""
    d, v = np.full(10, 2.0), np.zeros(10)
    phase, elapsed = _signal([(R, 0, 40.0), (G, 2, 0.05)])  # red at 0 and 0.2 s, green from 0.4 s (0.05 s in)
    req = ForecastRequest.from_arrays(d, v, 9.0, tl_phase=phase, tl_elapsed=elapsed)
    aware = forecaster.most_probable(req)
    blind = Forecaster(variant="NoTL").most_probable(req)
    assert aware.v[0, 0, -1] > 3.0 and aware.d[0, 0, -1] < -5.0  # departed, across the junction
    assert blind.v[0, 0, -1] < 1.0 and abs(blind.d[0, 0, -1] - 2.0) < 1.5  # stays put
    probabilistic = forecaster.forecast(req, n_particles=300, seed=0)
    assert np.median(probabilistic.v[0, :, -1]) > 3.0


def test_yellow_onset_in_the_dilemma_zone_has_both_modes(forecaster):
    """Over 8 s, the pass/stop horizon of the evaluation: a gentle stop from 15 m/s takes longer than 5 s."""
    d, v = _cruising(d0=45.0, v0=15.0)  # 3 s from the line when the yellow comes on
    phase, elapsed = _signal([(Y, 0, 0.0), (R, 18, 0.0)], F=40)
    req = ForecastRequest.from_arrays(d, v, 17.0, x0_cov=np.diag([0.02, 0.003]), tl_phase=phase, tl_elapsed=elapsed)
    modes = forecaster.forecast(req, horizon=8.0, n_particles=1000, seed=0).modes().iloc[0]
    assert modes.p_pass >= 0.1 and modes.p_stop >= 0.1, modes
    far = ForecastRequest.from_arrays(*_cruising(d0=120.0), 17.0, tl_phase=phase, tl_elapsed=elapsed)
    assert forecaster.forecast(far, n_particles=300, seed=0).modes().iloc[0].p_pass < 0.05  # 8 s away: no one runs it


def test_conditioning_moves_the_forecast_toward_the_measurement(forecaster):
    d, v = _cruising(d0=45.0, v0=15.0)
    phase, elapsed = _signal([(Y, 0, 0.0), (R, 18, 0.0)])
    req = ForecastRequest.from_arrays(d, v, 17.0, tl_phase=phase, tl_elapsed=elapsed)
    prior = forecaster.forecast(req, n_particles=800, seed=0)
    k = 9  # 2 s after t0 the vehicle is seen farther from the line than most particles: it is braking
    target = np.quantile(prior.d[0, :, k], 0.85)
    obs = np.full((1, 25, 2), np.nan)
    obs[0, k, 0] = target
    post, ess = forecaster.condition(req, obs, n_particles=800, seed=0)
    assert abs(post.mean("d")[0, k] - target) < 0.5 * abs(prior.mean("d")[0, k] - target)
    assert 1 <= ess[0] < 800
    assert post.modes().iloc[0].p_pass < 0.5 * prior.modes().iloc[0].p_pass  # braking drivers do not run the light


def test_results_work_with_xarray_and_arviz(forecaster, tmp_path):
    d, v = _cruising()
    phase, elapsed = _signal([(G, 0, 5.0)])
    fc = forecaster.forecast(
        ForecastRequest.from_arrays(d, v, 8.0, tl_phase=phase, tl_elapsed=elapsed), n_particles=100
    )
    ds = fc.dataset()
    assert ds["d"].dims == ("vehicle", "particle", "time") and ds["d"].attrs["units"] == "m"
    assert np.allclose(ds["d"].quantile(0.5, dim="particle").values, fc.quantiles(0.5)[0])
    ds.to_netcdf(tmp_path / "f.nc", engine="h5netcdf")
    idata = fc.to_inference_data()
    assert idata.posterior_predictive["v"].shape == (1, 100, 1, 25)
    hdi = fc.hdi(0.9, "v")
    inside = ((fc.v[0] >= hdi[0, :, 0]) & (fc.v[0] <= hdi[0, :, 1])).mean(0)
    assert hdi.shape == (1, 25, 2) and (inside >= 0.89).all()
    ld = fc.log_density("d", fc.mean("d"))
    assert np.isfinite(ld).all() and ld.shape == (1, 25)


def test_bad_input_gives_clear_errors(forecaster, tmp_path):
    d, v = _cruising()
    phase, elapsed = _signal([(G, 0, 5.0)])
    with pytest.raises(DataError, match="needs 10 history samples") as info:
        ForecastRequest.from_arrays(d[:5], v[:5], 8.0)
    assert info.value.rule == "too_short"
    with pytest.raises(DataError, match="rule: nan"):
        ForecastRequest.from_arrays(np.where(np.arange(10) == 3, np.nan, d), v, 8.0)
    short = SignalTimeline.from_frame(pd.DataFrame({"start": [0.0], "end": [102.0], "phase": ["G"]}))
    req = ForecastRequest.from_arrays(d, v, 8.0, run_id=[0], signal_group=["main"], t0=[100.0])
    with pytest.raises(DataError, match="rule: signal_coverage"):
        Forecaster(fallback="error").forecast(req, short, n_particles=10)
    held = Forecaster(fallback="hold").most_probable(req, short)
    assert held.signal_status[0] == "held"
    with pytest.raises(DataError, match="rule: bad_model_file"):
        Forecaster(models_dir=tmp_path).forecast(
            ForecastRequest.from_arrays(d, v, 8.0, tl_phase=phase, tl_elapsed=elapsed)
        )
    with pytest.raises(ValueError, match="'n_particles' parameter"):
        forecaster.forecast(req, short, n_particles=0)


def test_missing_v2i_samples_switch_times_from_the_signal_history(forecaster, corpus):
    """The timeline of run 8's group N (actuated) ends 0.5 s after t0, 9.5 s into a green; its past greens
    lasted 10-17 s, its yellows 4.3 s: each particle's future goes G -> Y -> R, switching where a past
    duration of each phase puts it, and the particles draw every first switch those durations allow."""
    sig = corpus.signals.to_frame()
    run, group = 8, "N"
    own = sig[(sig.run_id == run) & (sig.signal_group == group)].reset_index(drop=True)
    cut = own.start.iloc[26]
    timeline = SignalTimeline.from_frame(sig[(sig.run_id != run) | (sig.signal_group != group) | (sig.start < cut)])
    t0 = cut - 0.5
    past = own[own.end <= t0].iloc[1:]  # the intervals the fallback reads (the first may predate the record)
    durations = {
        int(Phase[p]): np.maximum((g.end - g.start).to_numpy(), MIN_SAMPLED_PHASE_S) for p, g in past.groupby("phase")
    }
    now = own[(own.start <= t0) & (own.end > t0)].iloc[0]
    phase0, elapsed0 = int(Phase[now.phase]), t0 - now.start
    assert np.ptp(durations[phase0]) > 1.0  # the past greens vary
    d, v = _cruising(d0=150.0)
    req = ForecastRequest.from_arrays(d, v, 12.5, run_id=[run], signal_group=[group], t0=[t0])
    fc = forecaster.forecast(req, timeline, horizon=5.0, n_particles=200, seed=1)
    assert fc.signal_status[0] == "sampled" and fc.tl_phase.shape == (1, 200, 25)
    phases = fc.tl_phase[0]  # (P, F): the phase at t0 + k·dt, k = 0..F-1
    steps = 0.2 * np.arange(phases.shape[1])
    first_switch = set()
    for row in phases:
        k = np.flatnonzero(np.diff(row)) + 1  # the steps where a new phase shows
        assert row[0] == phase0 and all(NEXT[a] == b for a, b in zip(row[k - 1], row[k]))
        # a phase that shows from step i to step j - 1 started in (steps[i-1], steps[i]] and ended in
        # (steps[j-1], steps[j]], the last one after steps[-1]: some past duration of it fits between
        starts = np.r_[-elapsed0, steps[k - 1]], np.r_[-elapsed0, steps[k]]
        ends = np.r_[steps[k - 1], steps[-1]], np.r_[steps[k], np.inf]
        for p, start_lo, start_hi, end_lo, end_hi in zip(row[np.r_[0, k]], *starts, *ends):
            past_d = durations[int(p)]
            assert ((past_d > end_lo - start_hi - 1e-9) & (past_d < end_hi - start_lo + 1e-9)).any()
        first_switch.add(int(k[0]) if k.size else len(steps))
    longer = durations[phase0][durations[phase0] > elapsed0] - elapsed0  # the first switch, s after t0
    assert first_switch == {int(np.searchsorted(steps, s)) for s in longer}
    assert len(first_switch) > 1 and len(np.unique(phases, axis=0)) > 1


def test_cli_forecast_writes_netcdf_and_a_fan_chart(corpus, tmp_path):
    trip = corpus.tracks[corpus.tracks.run_id == 3]
    trip_id = int(trip.trip_id.iloc[0])
    one = trip[trip.trip_id == trip_id]
    tracks_path = tmp_path / "trip.csv"
    from tlprob.data import save_signals, save_tracks

    save_tracks(one.drop(columns=[c for c in one.columns if c.endswith("_true")]), tracks_path)
    save_signals(corpus.signals, tmp_path / "signals.parquet")
    t0 = float(one.time.iloc[150])
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "tlprob.cli",
            "forecast",
            str(tracks_path),
            "--signals",
            str(tmp_path / "signals.parquet"),
            "--t0",
            str(t0),
            "--particles",
            "300",
            "--out",
            str(tmp_path / "f.nc"),
            "--plot",
            str(tmp_path / "fan.png"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "P(pass)=" in done.stdout and (tmp_path / "fan.png").stat().st_size > 20_000
    assert "calibrated with the models' calibration (fitted on runs/calibration)" in done.stdout
    import xarray as xr

    ds = xr.open_dataset(tmp_path / "f.nc", engine="h5netcdf")
    assert ds["d"].shape == (1, 300, 25) and ds.attrs["calibrated"] == 1
    ds.close()
    raw = subprocess.run(
        [sys.executable, "-m", "tlprob.cli", "forecast", str(tracks_path), "--signals",
         str(tmp_path / "signals.parquet"), "--t0", str(t0), "--particles", "300", "--raw", "--out",
         str(tmp_path / "raw.nc")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert raw.returncode == 0 and "raw particles: not calibrated" in raw.stdout, raw.stderr
    assert xr.open_dataset(tmp_path / "raw.nc", engine="h5netcdf").attrs["calibrated"] == 0


def test_conditioning_on_a_long_window_of_precise_measurements_keeps_its_particles(forecaster, corpus):
    """Sequential resampling: 2 s of GPS measurements of a braking driver (trip 12000071 of the corpus,
    yellow at 302.5 s) do not collapse the particle set to a few ancestors, and the forecast turns to stop."""
    trip = corpus.tracks[corpus.tracks.trip_id == 12000071]
    req = forecaster.request_from_tracks(corpus.tracks, trip_id=12000071, t0=302.5)
    prior = forecaster.forecast(req, corpus.signals, horizon=8.0, n_particles=1000, seed=0)
    seen = 302.5 + prior.times[:10]
    obs = np.full((1, prior.times.size, 2), np.nan)
    obs[0, :10] = np.stack([np.interp(seen, trip.time, trip.d), np.interp(seen, trip.time, trip.v)], -1)
    post, ess = forecaster.condition(req, obs, corpus.signals, horizon=8.0, n_particles=1000, seed=0)
    assert ess[0] > 50  # of 1000: one-shot importance weights over these 20 measurements left about 2
    assert post.modes().p_stop[0] > prior.modes().p_stop[0] + 0.05
    np.testing.assert_allclose(
        post.mean("v")[0, 9], trip.v_true.to_numpy()[np.searchsorted(trip.time, seen[-1] - 1e-6)], atol=1.0
    )


def test_a_vehicle_standing_at_t0_passes_when_it_drives_off_and_stops_when_it_stays(forecaster):
    """The outcome follows what happens after t0: standing at the line when the light turns green is no
    stop, standing through a red is."""
    F = 40
    go = np.r_[np.full(5, 2), np.full(F - 5, 0)][None], np.r_[20 + 0.2 * np.arange(5), 0.2 * np.arange(F - 5)][None]
    red = np.full((1, F), 2), (5 + 0.2 * np.arange(F))[None]
    modes = {}
    for name, (phase, elapsed) in (("green", go), ("red", red)):
        request = ForecastRequest.from_arrays(np.full(10, 2.0), np.zeros(10), 12.0, tl_phase=phase, tl_elapsed=elapsed)
        modes[name] = forecaster.forecast(request, horizon=8.0, n_particles=300, seed=1).modes().iloc[0]
    assert modes["green"]["p_pass"] > 0.95 and modes["green"]["p_stop"] < 0.05
    assert modes["red"]["p_stop"] > 0.95


@pytest.mark.parametrize("compiled", [True, False])
def test_a_vehicle_standing_just_past_the_line_at_red_waits_there(forecaster, compiled):
    """Real drivers stop up to a few metres past the line at red: the signal still holds them."""
    F = 40
    red = np.full((2, F), 2), np.tile(5 + 0.2 * np.arange(F), (2, 1))
    request = ForecastRequest.from_arrays(
        np.stack([np.full(10, -2.0), np.full(10, -2.0)]),
        np.stack([np.zeros(10), np.full(10, 6.0)]),  # the second drives on: it has crossed
        12.0,
        tl_phase=red[0],
        tl_elapsed=red[1],
    )
    fc = forecaster.forecast(request, horizon=8.0, n_particles=200, seed=2, compiled=compiled)
    assert fc.meta["held_at_line"] == [True, False]
    assert fc.d0[0] == -2.0 and np.quantile(np.abs(fc.d[0, :, -1] + 2.0), 0.9) < 1.0  # it waits where it stands
    assert fc.modes()["p_stop"].iloc[0] > 0.9
    # a vehicle that has driven past the line goes on: every particle passes (none rests within 4.5 m of it)
    assert fc.modes()["p_pass"].iloc[1] == 1.0 and np.median(fc.d[1, :, -1]) < -30
    f_d = forecaster.most_probable(request, horizon=8.0, compiled=compiled).d
    assert abs(f_d[0, 0, -1] + 2.0) < 1.0
