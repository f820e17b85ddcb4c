"""What two processes at once cost each other on this machine: the evaluation's work alone and side by side.

Run: ``.venv/bin/python benchmarks/bench_cores.py`` (or ``make bench``); writes
``benchmarks/results/cores.json``.

A 2-worker cluster runs two chunks at a time, one per core. Each kind of the calibrated evaluation's
chunks is timed here in a spawned process pinned to one core with one thread (as a Dask worker of
``--nthreads 1`` runs): alone, then two such processes started together on the two cores. The work, on
the embedded corpus's test windows of scenario G:

* ``point``: the ``mdn_All`` median point forecasts (``ParticleMedian``, 100 particles) of 500 windows,
  a point chunk of the evaluation;
* ``particles``: 200-particle forecasts of 40 windows, a particle chunk;
* ``scores``: the energy score and CRPS of those particles, the bulk of a score chunk.

``2 / slowdown`` is then the most a 2-worker cluster can gain over one core on that work, however well it
is scheduled: the machine's own ceiling.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "cores.json"
REPEATS = {"point": 4, "particles": 16, "scores": 16}


def _work(core: int, ready, go, out) -> None:
    """In a process pinned to ``core`` with one thread for torch, BLAS and OpenMP: :func:`_time_work`."""
    os.sched_setaffinity(0, {core})
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    with threadpool_limits(1):
        _time_work(core, ready, go, out)


def _time_work(core: int, ready, go, out) -> None:
    """Warm up, say ``ready``, wait for ``go``, then time each kind of work (seconds per chunk, the mean over
    its repeats) into ``out``."""
    from tlprob.data import default_corpus, default_windows
    from tlprob.evaluation import ParticleMedian, crps, energy_score, evaluation_sets
    from tlprob.inference import Forecaster

    corpus = default_corpus()
    short, long = default_windows(corpus)
    windows = evaluation_sets(corpus.tracks, short, long, "test", 5, 500, 0)["G"]
    forecaster = Forecaster(variant="All")
    median = ParticleMedian(forecaster, 100, 0)
    forty = windows.request.take(slice(0, 40))
    truth = windows.truth_d[:40]
    draw = forecaster.forecast(forty, horizon=5.0, n_particles=200, seed=0, calibrated=False).d
    work = {
        "point": lambda: median.most_probable(windows.request, horizon=5.0),
        "particles": lambda: forecaster.forecast(forty, horizon=5.0, n_particles=200, seed=0, calibrated=False),
        "scores": lambda: (energy_score(draw, truth), crps(draw, truth)),
    }
    for fn in work.values():
        fn()
    ready.put(core)
    go.wait()
    times = {}
    for name, fn in work.items():
        started = time.perf_counter()
        for _ in range(REPEATS[name]):
            fn()
        times[name] = (time.perf_counter() - started) / REPEATS[name]
    out.put((core, times))


def _run(cores: list[int]) -> dict[int, dict[str, float]]:
    """Each of ``cores`` one process of :func:`_work`, started together once all have warmed up."""
    ctx = multiprocessing.get_context("spawn")
    ready, out, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=_work, args=(core, ready, go, out)) for core in cores]
    for p in procs:
        p.start()
    for _ in cores:
        ready.get()
    go.set()
    results = dict(out.get() for _ in cores)
    for p in procs:
        p.join()
    return results


def main() -> None:
    from tlprob import shipped_fingerprints

    cores = sorted(os.sched_getaffinity(0))[:2]
    if len(cores) < 2:
        raise SystemExit("bench_cores needs two cores")
    alone = {core: _run([core])[core] for core in cores}
    together = _run(cores)
    kinds = {}
    for name in REPEATS:
        one = sum(alone[c][name] for c in cores) / 2
        both = sum(together[c][name] for c in cores) / 2
        kinds[name] = {
            "alone_s": {str(c): round(alone[c][name], 4) for c in cores},
            "side_by_side_s": {str(c): round(together[c][name], 4) for c in cores},
            "slowdown": round(both / one, 3),
            "ceiling_on_two_cores": round(2 * one / both, 2),
        }
        print(name, kinds[name], flush=True)
    RESULTS.write_text(json.dumps({"cores": cores, "kinds": kinds, "shipped": shipped_fingerprints()}, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    main()
