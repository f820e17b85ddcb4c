"""What two processes at once cost each other on this machine: the evaluation's work alone and side by side.

Run: ``.venv/bin/python benchmarks/bench_cores.py`` (or ``make bench``); writes
``benchmarks/results/cores.json``.

A 2-worker cluster runs two chunks at a time, one per core. Each kind of the calibrated evaluation's
chunks is timed here in two spawned processes, each pinned to a core with one thread (as a Dask worker of
``--nthreads 1`` runs), warmed up once: in each of ``ROUNDS`` rounds, each process alone, then both
together. This machine's speed drifts from minute to minute, so the slowdown is the median over the
rounds of each round's ratio. The work, on the embedded corpus's test windows of scenario G:

* ``point``: the ``mdn_All`` median point forecasts (``ParticleMedian``, 100 particles) of 500 windows,
  a point chunk of the evaluation;
* ``particles``: 200-particle forecasts of 40 windows, a particle chunk;
* ``scores``: the energy score and CRPS of those particles, the bulk of a score chunk;
* ``modes``: the pass/stop modes of 8 s forecasts of 40 yellow-onset events (200 particles), a pass/stop
  chunk;
* ``requests``: the tracked histories of 480 of those windows' requests (``requests_from_tracks``), a
  request chunk.

``2 / slowdown`` is then the most a 2-worker cluster can gain over one core on that work, however well it
is scheduled: the machine's own ceiling.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results" / "cores.json"
REPEATS = {"point": 4, "particles": 16, "scores": 16, "modes": 8, "requests": 4}
ROUNDS = 5


def _work(core: int, conn) -> None:
    """In a process pinned to ``core`` with one thread for torch, BLAS and OpenMP: warm up (:func:`_kinds`),
    say so on ``conn``, then time each kind of work (seconds per chunk, the mean over its repeats) whenever
    ``conn`` asks, until it sends None."""
    from bench_distributed import one_core  # a sibling script: benchmarks/ is on the path of its processes

    one_core(core)
    work = _kinds()
    for fn in work.values():
        fn()
    conn.send("ready")
    while conn.recv() is not None:
        times = {}
        for name, fn in work.items():
            started = time.perf_counter()
            for _ in range(REPEATS[name]):
                fn()
            times[name] = (time.perf_counter() - started) / REPEATS[name]
        conn.send(times)


def _kinds() -> dict:
    """Each kind of work (see the module's docs), a function of no arguments."""
    from tlprob import DEFAULT_GRID
    from tlprob.data import default_corpus, default_windows, yellow_onset_events
    from tlprob.evaluation import ParticleMedian, crps, energy_score, evaluation_sets
    from tlprob.inference import Forecaster, requests_from_tracks

    corpus = default_corpus()
    short, long = default_windows(corpus)
    windows = evaluation_sets(corpus.tracks, short, long, "test", 5, 500, 0)["G"]
    forecaster = Forecaster(variant="All")
    median = ParticleMedian(forecaster, 100, 0)
    forty = windows.request.take(slice(0, 40))
    truth = windows.truth_d[:40]
    draw = forecaster.forecast(forty, horizon=5.0, n_particles=200, seed=0, calibrated=False).d
    events = yellow_onset_events(corpus)[0]
    t0 = np.ceil(events.t_onset.to_numpy() / DEFAULT_GRID.dt) * DEFAULT_GRID.dt  # the first grid time at onset
    start = events.trip_id.map(corpus.tracks.groupby("trip_id")["time"].min()).to_numpy()
    at = np.flatnonzero(t0 - start > DEFAULT_GRID.history_s)[:40]  # with the whole history on record
    onsets = requests_from_tracks(corpus.tracks, events.trip_id.to_numpy()[at], t0[at], lookback=10.0)
    meta = windows.windows.meta.iloc[windows.index[:480]]
    return {
        "point": lambda: median.most_probable(windows.request, horizon=5.0),
        "particles": lambda: forecaster.forecast(forty, horizon=5.0, n_particles=200, seed=0, calibrated=False),
        "scores": lambda: (energy_score(draw, truth), crps(draw, truth)),
        "modes": lambda: forecaster.forecast(
            onsets, corpus.signals, horizon=8.0, n_particles=200, seed=0, calibrated=False
        ).modes(),
        "requests": lambda: requests_from_tracks(
            corpus.tracks, meta.trip_id.to_numpy(), meta.t0.to_numpy(), DEFAULT_GRID, lookback=10.0
        ),
    }


def _timed(conns: list) -> list[dict[str, float]]:
    """The times of the processes behind ``conns``, started together."""
    for conn in conns:
        conn.send("time")
    return [conn.recv() for conn in conns]


def main() -> None:
    from machine import record

    from tlprob import shipped_fingerprints

    cores = sorted(os.sched_getaffinity(0))[:2]
    if len(cores) < 2:
        raise SystemExit("bench_cores needs two cores")
    ctx = multiprocessing.get_context("spawn")
    pipes = [ctx.Pipe() for _ in cores]
    procs = [ctx.Process(target=_work, args=(core, child)) for core, (_, child) in zip(cores, pipes)]
    for p in procs:
        p.start()
    conns = [parent for parent, _ in pipes]
    for conn in conns:
        conn.recv()  # warmed up
    rounds = []  # per round: each core alone, then both together
    for _ in range(ROUNDS):
        alone = [_timed([conn])[0] for conn in conns]
        rounds.append((alone, _timed(conns)))
    for conn in conns:
        conn.send(None)
    for p in procs:
        p.join()
    kinds = {}
    for name in REPEATS:
        one = [sum(t[name] for t in alone) / 2 for alone, _ in rounds]
        both = [sum(t[name] for t in together) / 2 for _, together in rounds]
        slowdown = float(np.median([b / a for a, b in zip(one, both)]))
        kinds[name] = {
            "alone_s": round(float(np.median(one)), 4),
            "side_by_side_s": round(float(np.median(both)), 4),
            "slowdown_by_round": [round(b / a, 3) for a, b in zip(one, both)],
            "slowdown": round(slowdown, 3),
            "ceiling_on_two_cores": round(2 / slowdown, 2),
        }
        print(name, kinds[name], flush=True)
    result = {"cores": cores, "rounds": ROUNDS, **record(), "kinds": kinds, "shipped": shipped_fingerprints()}
    RESULTS.write_text(json.dumps(result, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    main()
