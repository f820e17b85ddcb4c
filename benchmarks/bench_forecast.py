"""Forecast speed on one core, measured side by side in one run; writes ``benchmarks/results/forecast.json``.

Run: ``.venv/bin/python benchmarks/bench_forecast.py``. Cases (the issue's targets in brackets):

* 1000 particles x 25 steps (5 s) for one vehicle, mode probabilities included  [<= 30 ms]
* the same for a driver deciding at yellow onset, each particle drawing its intent  [<= 30 ms, <= 1.3x]
* 1000 particles x 75 steps (15 s, GYR)                                           [<= 100 ms]
* one deterministic 5 s forecast                                                  [<= 2 ms]
* a batch of 1000 vehicles x 5 s deterministic                                    [<= 50 ms]
* one step of the streaming particle filter, 1000 particles, the deciding driver  [<= 2 ms]
* 40 filter steps in a row against the same 40 steps timed one by one, and the mean of
  steps 1-10 against steps 31-40 (linear: nothing re-traced)                      [<= 1x]
* ``Forecaster.condition`` on 5, 10, 20 and 40 measured steps (200 particles)
* one tick of the live API: the 16 vehicles nearest their line in a busy run of the
  embedded corpus, 200 particles x 5 s each, their filters and trackers kept, on one core and on all
  the cores (the live API's default: the kernel splits the particles over them)  [<= 100 ms]
* the paper's way: a naive loop over particles, each step re-encoding the particle's last 2 s
  with the LSTM at batch size 1 (the paper reports 5-10 s for 1000 rollouts on a laptop).

All run the shipped MDN/deterministic ``All`` policies (no front vehicle: one-vehicle timings), by
default through the compiled kernel (:mod:`tlprob.inference.fast`); the ``*_pyro_model_ms`` rows run
the same forecasts through the Pyro model itself, in the same run, for the ratio. torch and the BLAS
that the kernel calls are held to one thread; the ``*all_cores*`` rows and ``live_tick_16_vehicles_ms``
run the kernel's workers on every core (one BLAS thread each).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads OpenBLAS: one core

import json
import time
from pathlib import Path

import numpy as np
import torch
from machine import record

import tlprob
from tlprob import shipped_fingerprints
from tlprob.distributed import cores
from tlprob.inference import Forecaster, ForecastRequest, LiveIntersection, ParticleFilter, kinematics

#: The cores this process may use: the live API's default forecaster runs its kernel on all of them.
CORES = cores()


def median_ms(fn, repeats: int) -> float:
    fn()
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1000)


def naive_paper_loop(net, request, particles: int, steps: int, dt: float) -> np.ndarray:
    """One particle at a time, one step at a time, re-encoding the last 2 s window each step."""
    H = request.d_hist.shape[1]
    out = np.empty((particles, steps))
    with torch.inference_mode():
        static = net.normaliser.context_static(
            net.config.variant,
            torch.as_tensor(request.tl_phase[:, :steps]),
            torch.as_tensor(request.tl_elapsed[:, :steps], dtype=torch.float32),
            torch.as_tensor(request.tod[:, None], dtype=torch.float32),
        )
        fv_none, fv_zero = torch.zeros(1, dtype=torch.bool), torch.zeros(1)
        for p in range(particles):
            d = torch.as_tensor(request.d_hist[:1], dtype=torch.float32)
            v = torch.as_tensor(request.v_hist[:1], dtype=torch.float32)
            for k in range(steps):
                seq, _ = net.encode(net.normaliser.state(d[:, -H:], v[:, -H:]))
                dynamic = net.normaliser.context_dynamic(
                    net.config.variant, d[:, -1], v[:, -1], fv_none, fv_zero, fv_zero
                )
                ctx = torch.cat([dynamic, net.normaliser.behind_line(net.config.variant, static[:, k], d[:, -1])], -1)
                if net.config.intent:  # no intent drawn: a driver at green
                    ctx = torch.cat([ctx, torch.zeros(1, 1)], -1)
                a = net.distribution(seq[:, -1], ctx).sample()
                d_new, v_new, _ = kinematics(d[:, -1], v[:, -1], a, dt)
                d, v = torch.cat([d, d_new[:, None]], 1), torch.cat([v, v_new[:, None]], 1)
                out[p, k] = float(d_new)
    return out


def filter_timings(f: Forecaster, request: ForecastRequest) -> dict:
    """One filter step at 1000 particles (median), 40 steps in a row against 40 single steps, and
    ``condition`` on 5-40 measured steps (200 particles)."""
    dt = f.grid.dt
    truth = np.stack([45.0 - 15.0 * dt * np.arange(1, 61), np.full(60, 15.0)], -1)  # keeps going
    pf = ParticleFilter(f, n_particles=1000, seed=0)
    pf.init(request)
    singles = []
    for k in range(40):
        t = time.perf_counter()
        pf.step(truth[None, k])
        singles.append(time.perf_counter() - t)
    pf = ParticleFilter(f, n_particles=1000, seed=0)
    pf.init(request)
    t = time.perf_counter()
    for k in range(40):
        pf.step(truth[None, k])
    forty = time.perf_counter() - t
    out = {
        "filter_step_1000_particles_ms": float(np.median(singles[2:]) * 1000),
        "filter_40_steps_ms": forty * 1000,
        "filter_40_steps_over_40_single_steps": forty / float(np.sum(singles)),
        "filter_steps_1_to_10_ms": float(np.mean(singles[:10]) * 1000),
        "filter_steps_31_to_40_ms": float(np.mean(singles[30:]) * 1000),
    }
    for n in (5, 10, 20, 40):
        obs = np.full((1, 50, 2), np.nan)
        obs[0, :n] = truth[:n]
        out[f"condition_{n}_steps_200_particles_ms"] = median_ms(
            lambda obs=obs: f.condition(request, obs, horizon=10.0, n_particles=200), 5
        )
    return out


def live_tick_timings(f: Forecaster, key: str, vehicles: int = 16) -> dict:
    """Ticks of the live API over the busiest run of the embedded corpus, kept to the ``vehicles`` nearest
        their line: 2.5 s to fill their histories, then 10 ticks (0.1 s apart) timed, the 5 at grid times (filter
    steps and forecasts) apart from the 5 between them; results named ``key``."""
    corpus = tlprob.default_corpus()
    tracks = corpus.tracks[(corpus.tracks.d > 0) & (corpus.tracks.d < 150)]
    run, busiest = tracks.groupby(["run_id", "time"]).size().idxmax()
    at = tracks[(tracks.run_id == run) & np.isclose(tracks.time, busiest)].nsmallest(vehicles, "d")
    kept = corpus.tracks[(corpus.tracks.run_id == run) & corpus.tracks.vehicle_id.isin(at.vehicle_id)].copy()
    kept["fv_range"] = np.where(kept.fv_present, kept.fv_range, np.nan)
    times = np.sort(kept.time.unique())
    times = times[(times >= busiest - 2.5) & (times < busiest + 1.0 - 1e-9)]
    live = LiveIntersection(f, n_particles=200, run_id=int(run))
    dt = f.grid.dt
    timed: dict[bool, list[float]] = {True: [], False: []}  # on a grid time or between two
    for t in times:
        rows = kept[np.isclose(kept.time, t)][[*LiveIntersection.COLUMNS, "fv_range", "fv_range_rate"]]
        started = time.perf_counter()
        tick = live.tick(float(t), rows, corpus.signals)
        if t >= busiest - 1e-9:
            timed[abs(t / dt - round(t / dt)) < 1e-6].append((time.perf_counter() - started) * 1000)
    return {
        f"{key}_ms": float(np.median(timed[True])),
        f"{key}_max_ms": float(np.max(timed[True])),
        f"{key}_between_grid_times_ms": float(np.median(timed[False])),
        f"{key}_vehicles_ready": int(tick.vehicles.ready.sum()),
    }


def main() -> None:
    torch.set_num_threads(1)
    f = Forecaster()
    dt = f.grid.dt
    d = 45 + 15 * dt * np.arange(9, -1, -1)
    v = np.full(10, 15.0)
    phase = np.zeros((1, 75), np.int64)
    elapsed = 20 + dt * np.arange(75)[None]
    one = ForecastRequest.from_arrays(d, v, 8.0, x0_cov=np.diag([0.02, 0.003]), tl_phase=phase, tl_elapsed=elapsed)
    yellow_phase = np.where(np.arange(75) < 18, 1, 2)[None]  # yellow for 3.6 s from t0, then red
    yellow_elapsed = np.where(np.arange(75) < 18, 0.0, -3.6)[None] + dt * np.arange(75)[None]
    deciding = ForecastRequest.from_arrays(
        d, v, 8.0, x0_cov=np.diag([0.02, 0.003]), tl_phase=yellow_phase, tl_elapsed=yellow_elapsed
    )
    many = ForecastRequest.from_arrays(
        np.repeat(d[None], 1000, 0),
        np.repeat(v[None], 1000, 0),
        np.full(1000, 8.0),
        tl_phase=np.repeat(phase, 1000, 0),
        tl_elapsed=np.repeat(elapsed, 1000, 0),
    )
    results = {
        "particles_1000_x_5s_with_modes_ms": median_ms(lambda: f.forecast(one, n_particles=1000).modes(), 30),
        "particles_1000_x_5s_with_modes_pyro_model_ms": median_ms(
            lambda: f.forecast(one, n_particles=1000, compiled=False).modes(), 30
        ),
        "particles_1000_x_5s_deciding_at_yellow_ms": median_ms(
            lambda: f.forecast(deciding, n_particles=1000).modes(), 30
        ),
        "particles_1000_x_15s_ms": median_ms(lambda: f.forecast(one, horizon=15.0, n_particles=1000), 10),
        "particles_1000_x_15s_pyro_model_ms": median_ms(
            lambda: f.forecast(one, horizon=15.0, n_particles=1000, compiled=False), 10
        ),
        "deterministic_1_x_5s_ms": median_ms(lambda: f.most_probable(one), 200),
        "deterministic_1_x_5s_pyro_model_ms": median_ms(lambda: f.most_probable(one, compiled=False), 50),
        "deterministic_1000_x_5s_ms": median_ms(lambda: f.most_probable(many), 20),
        "deterministic_1000_x_5s_pyro_model_ms": median_ms(lambda: f.most_probable(many, compiled=False), 20),
    }
    results["deciding_over_green"] = (
        results["particles_1000_x_5s_deciding_at_yellow_ms"] / results["particles_1000_x_5s_with_modes_ms"]
    )
    results |= filter_timings(f, deciding)
    results |= live_tick_timings(f, "live_tick_16_vehicles_one_core")
    all_cores = Forecaster(threads=CORES)  # what LiveIntersection runs on by default
    results |= live_tick_timings(all_cores, "live_tick_16_vehicles")
    results["particles_1000_x_5s_with_modes_all_cores_ms"] = median_ms(
        lambda: all_cores.forecast(one, n_particles=1000).modes(), 30
    )
    results["live_tick_speedup_on_all_cores"] = (
        results["live_tick_16_vehicles_one_core_ms"] / results["live_tick_16_vehicles_ms"]
    )
    mdn = f._net("mdn", "All")
    started = time.perf_counter()
    naive_paper_loop(mdn, one, 1000, 25, dt)
    results["naive_paper_loop_1000_x_5s_ms"] = (time.perf_counter() - started) * 1000
    results["speedup_over_naive_loop"] = (
        results["naive_paper_loop_1000_x_5s_ms"] / results["particles_1000_x_5s_with_modes_ms"]
    )
    results["speedup_of_kernel_over_pyro_model_1000_x_5s"] = (
        results["particles_1000_x_5s_with_modes_pyro_model_ms"] / results["particles_1000_x_5s_with_modes_ms"]
    )
    out = {
        "torch_threads": 1,
        "cores": CORES,
        "blas_threads": os.environ["OPENBLAS_NUM_THREADS"],
        **record(),
        "targets_ms": {
            "particles_1000_x_5s_with_modes_ms": 30,
            "particles_1000_x_5s_deciding_at_yellow_ms": 30,
            "deciding_over_green": 1.3,
            "filter_step_1000_particles_ms": 2,
            "filter_40_steps_over_40_single_steps": 1.0,
            "live_tick_16_vehicles_ms": 100,
            "particles_1000_x_15s_ms": 100,
            "deterministic_1_x_5s_ms": 2,
            "deterministic_1000_x_5s_ms": 50,
        },
        "results": {k: round(v, 3) for k, v in results.items()},
    }
    path = Path(__file__).parent / "results" / "forecast.json"
    out["shipped"] = shipped_fingerprints()
    path.write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
