"""The evaluation and forecast-batch on Dask: serial against a 2-worker local cluster, the whole calibrated
evaluation, and how it would scale with more workers.

Run: ``make runs/calibration/meta.json`` once, then ``.venv/bin/python benchmarks/bench_distributed.py``
(or ``make bench``); writes ``benchmarks/results/distributed.json``.

1. *Ratio*: ``run_evaluation`` of the embedded corpus with the calibration corpus at a tenth of the
   calibrated report's windows (``--max-windows 300 --prob-windows 150``), one run after the other on
   this machine, in ``ROUNDS`` rounds (this machine's speed drifts; a round's runs are close in time):
   serially (``--scheduler none``) in a fresh process pinned to one core with one thread, as each Dask
   worker runs; on a local cluster of 2 single-threaded workers, each on a core of its own; on one whose
   workers the operating system may move between the cores (not pinned); on one whose workers have
   glibc's ``MALLOC_TRIM_THRESHOLD_`` at 64 KiB, as Dask starts them by default (tlprob's local cluster
   leaves it out). The tables are checked identical.
2. *Whole*: the calibrated report's evaluation (``make calibrated-report``: ``--prob-windows 1500``),
   serially on one core as in 1, twice on the 2-worker cluster, and serially again, in that order (a
   drift of the machine's speed over the four runs weighs on both sides alike); the speed-up is the
   serial runs' mean time over the cluster runs'. For the first pair, Dask's task stream: every chunk's
   function, worker, start and end; and the CPU time (user and system) of the serial process over its run,
   of the command's own process (with the scheduler and the nannies) over the cluster's run, and of each
   worker process over its life. The tables are checked identical.
3. *Scaling*: from that task stream, the wall time on N workers is estimated as the client's own time
   (the wall time when no chunk ran) plus, per stage (a function whose chunks are gathered together),
   the larger of its chunks' total time over N and its longest chunk.
4. *forecast-batch*: 100 000 vehicles (the embedded corpus's test windows, resampled) x 100 particles
   x 5 s on the 2-worker cluster: throughput and each worker's peak resident memory.
"""

from __future__ import annotations

import json
import os
import resource
import tempfile
import time
from pathlib import Path

import dask
import numpy as np
import pandas as pd
from distributed.utils import key_split
from machine import record

from tlprob import shipped_fingerprints
from tlprob.data import default_corpus, default_windows, load_corpus
from tlprob.distributed import LOCAL_WORKER_CONFIG, cores, runner
from tlprob.evaluation import EvaluationConfig, causal_requests, run_evaluation
from tlprob.inference import compile_ahead, forecast_batch, requests_frame

RESULTS = Path(__file__).parent / "results" / "distributed.json"
CALIBRATION = "runs/calibration"
RATIO_CONFIG = EvaluationConfig(max_point_windows=300, prob_windows=150)
ROUNDS = 2
WHOLE_CONFIG = EvaluationConfig(prob_windows=1500)
BATCH_VEHICLES, BATCH_PARTICLES = 100_000, 100


def _tables(ev) -> list[pd.DataFrame]:
    return [ev.point_errors, ev.probabilistic, ev.coverage, ev.passstop]


def _cpu_s() -> float:
    """This process's CPU time so far, user and system, all its threads (not its children's), s."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _evaluate(scheduler: str, workers, config, corpus, calibration, stream: bool = False, pinned: bool = True):
    """``run_evaluation`` on ``scheduler``: the evaluation, its wall time (s), Dask's task stream (where
    ``stream``) and CPU times (s): ``{"client": this process's over the run, "workers": each worker's over its
    life (where ``stream``)}``. ``pinned`` False: the local cluster's workers may run on any core, as
    unpinned."""
    started, cpu_started = time.perf_counter(), _cpu_s()
    with runner(scheduler, workers, progress=False) as r:
        if not pinned:
            r.client.run(os.sched_setaffinity, 0, os.sched_getaffinity(0))
        if stream:
            from distributed import get_task_stream

            with get_task_stream(r.client) as ts:
                ev = run_evaluation(corpus, config=config, progress=False, calibration=calibration, runner=r)
            tasks, workers_cpu = ts.data, sorted(r.client.run(_cpu_s).values())
        else:
            ev = run_evaluation(corpus, config=config, progress=False, calibration=calibration, runner=r)
            tasks, workers_cpu = [], []
    cpu = {"client": _cpu_s() - cpu_started, "workers": workers_cpu}
    return ev, time.perf_counter() - started, tasks, cpu


def one_core(core: int | None = None) -> None:
    """Pin this process to ``core`` (default: the first it may run on) with one thread for torch, BLAS and
    OpenMP, as a Dask worker of ``--nthreads 1`` runs (also ``bench_cores``'s timed processes)."""
    import torch
    from threadpoolctl import threadpool_limits

    os.sched_setaffinity(0, {min(os.sched_getaffinity(0)) if core is None else core})
    torch.set_num_threads(1)
    one_core.limits = threadpool_limits(1)  # kept: the limits hold while the object lives


def _evaluate_on_one_core(config, calibration_path: str):
    """``_evaluate`` serially in a fresh process pinned to one core (:func:`one_core`): its tables, wall
    time and CPU time, s."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, multiprocessing.get_context("spawn"), initializer=one_core) as pool:
        return pool.submit(_evaluate_in_process, config, calibration_path).result()


def _evaluate_in_process(config, calibration_path: str):
    ev, seconds, _, cpu = _evaluate("none", None, config, default_corpus(), load_corpus(calibration_path))
    return _tables(ev), seconds, cpu["client"]


def _evaluate_with_dask_defaults(config, corpus, calibration):
    """``_evaluate`` on 2 workers with Dask's own settings (as this process's Dask configuration has them) in
    place of tlprob's :data:`~tlprob.distributed.LOCAL_WORKER_CONFIG`, for this run alone."""
    ours = dict(LOCAL_WORKER_CONFIG)
    LOCAL_WORKER_CONFIG.update({k: dask.config.get(k) for k in ours})
    try:
        ev, seconds, _, _ = _evaluate("local", 2, config, corpus, calibration)
        return ev, seconds
    finally:
        LOCAL_WORKER_CONFIG.update(ours)


def _stages(tasks: list[dict], wall: float) -> tuple[dict, float]:
    """Per function: chunks, their total and longest compute time and their span (s); and the client's
    own time, the wall time outside every stage's span."""
    rows = []
    for t in tasks:
        spans = [s for s in t["startstops"] if s["action"] == "compute"]
        if spans:
            rows.append({"stage": key_split(t["key"]), "start": spans[0]["start"], "stop": spans[-1]["stop"]})
    frame = pd.DataFrame(rows).assign(seconds=lambda f: f["stop"] - f["start"])
    stages = {}
    for name, g in frame.groupby("stage"):
        stages[name] = {
            "chunks": len(g),
            "total_s": float(g["seconds"].sum()),
            "longest_s": float(g["seconds"].max()),
        }
    busy = np.zeros(0)
    order = frame.sort_values("start")
    merged, (lo, hi) = [], (order["start"].iloc[0], order["stop"].iloc[0])
    for a, b in zip(order["start"], order["stop"]):
        if a > hi:
            merged.append((lo, hi))
            lo, hi = a, b
        hi = max(hi, b)
    merged.append((lo, hi))
    busy = sum(b - a for a, b in merged)
    return stages, max(0.0, wall - busy)


def _scaling(stages: dict, client_s: float, workers=(1, 2, 4, 8, 16, 32, 64)) -> dict:
    return {
        str(n): round(client_s + sum(max(s["total_s"] / n, s["longest_s"]) for s in stages.values()), 1)
        for n in workers
    }


def _peak_rss_mb() -> float:
    """This process's peak resident memory, MB (``VmHWM``: a spawned worker's own, not its parent's)."""
    status = Path("/proc/self/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM"))) / 1024


def main() -> None:
    compile_ahead()  # numba's cache warm before anything is timed (an edit of a kernel's file empties it)
    corpus, calibration = default_corpus(), load_corpus(CALIBRATION)
    result = {"cores": cores(), "workers": 2, "threads_per_worker": 1, **record()}

    rounds = []
    for i in range(ROUNDS):
        serial, serial_s, _ = _evaluate_on_one_core(RATIO_CONFIG, CALIBRATION)
        local, local_s, _, _ = _evaluate("local", 2, RATIO_CONFIG, corpus, calibration)
        unpinned, unpinned_s, _, _ = _evaluate("local", 2, RATIO_CONFIG, corpus, calibration, pinned=False)
        trimming, trimming_s = _evaluate_with_dask_defaults(RATIO_CONFIG, corpus, calibration)
        for other in (local, unpinned, trimming):
            for a, b in zip(serial, _tables(other)):
                pd.testing.assert_frame_equal(a, b, check_exact=True)
        times = {
            "serial_s": round(serial_s, 1),
            "two_workers_s": round(local_s, 1),
            "two_workers_unpinned_s": round(unpinned_s, 1),
            "two_workers_dask_malloc_trim_s": round(trimming_s, 1),
        }
        rounds.append(times | {"speedup": round(serial_s / local_s, 2)})
        print("round", i + 1, rounds[-1], flush=True)
    mean = {k: round(float(np.mean([r[k] for r in rounds])), 1) for k in times}
    result["ratio"] = {
        "config": RATIO_CONFIG.to_dict(),
        "rounds": rounds,
        **mean,
        "speedup": round(mean["serial_s"] / mean["two_workers_s"], 2),
        "speedup_unpinned": round(mean["serial_s"] / mean["two_workers_unpinned_s"], 2),
        "speedup_dask_malloc_trim": round(mean["serial_s"] / mean["two_workers_dask_malloc_trim_s"], 2),
        "tables_identical": True,
    }
    print(result["ratio"], flush=True)

    # serial, 2 workers, 2 workers, serial: a drift of this machine's speed that holds over the four runs
    # weighs on both sides alike
    whole_serial, whole_serial_s, serial_cpu = _evaluate_on_one_core(WHOLE_CONFIG, CALIBRATION)
    print("whole, serial on one core", round(whole_serial_s, 1), flush=True)
    whole, whole_s, tasks, cpu = _evaluate("local", 2, WHOLE_CONFIG, corpus, calibration, stream=True)
    print("whole, 2 workers", round(whole_s, 1), flush=True)
    again, again_s, _, _ = _evaluate("local", 2, WHOLE_CONFIG, corpus, calibration)
    print("whole, 2 workers again", round(again_s, 1), flush=True)
    again_serial, again_serial_s, _ = _evaluate_on_one_core(WHOLE_CONFIG, CALIBRATION)
    print("whole, serial again", round(again_serial_s, 1), flush=True)
    for other in (_tables(whole), _tables(again), again_serial):
        for a, b in zip(whole_serial, other):
            pd.testing.assert_frame_equal(a, b, check_exact=True)
    pairs = [
        {"serial_s": round(s, 1), "two_workers_s": round(c, 1), "speedup": round(s / c, 2)}
        for s, c in ((whole_serial_s, whole_s), (again_serial_s, again_s))
    ]
    serial_mean, two_workers_mean = (whole_serial_s + again_serial_s) / 2, (whole_s + again_s) / 2
    stages, client_s = _stages(tasks, whole_s)
    compute = sum(s["total_s"] for s in stages.values())  # the chunks' compute on the cluster
    result["whole"] = {
        "config": WHOLE_CONFIG.to_dict(),
        "pairs": pairs,
        "serial_s": round(serial_mean, 1),
        "two_workers_s": round(two_workers_mean, 1),
        "speedup": round(serial_mean / two_workers_mean, 2),
        "tables_identical": True,
        # the task stream and the CPU times below are the first pair's
        "client_s": round(client_s, 1),
        "stages": stages,
        "estimated_s_on_n_workers": _scaling(stages, client_s),
        "chunks_compute_s": round(compute, 1),
        # against the serial run's compute: its wall time less the command's own time
        "chunks_over_serial": round(compute / (whole_serial_s - client_s), 2),
        "cpu_s": {
            "serial": round(serial_cpu, 1),
            "client": round(cpu["client"], 1),
            "workers": [round(c, 1) for c in cpu["workers"]],
        },
    }
    print(result["whole"], flush=True)

    short, _ = default_windows(corpus)
    test = np.flatnonzero((short.meta["split"] == "test").to_numpy())
    request = causal_requests(corpus.tracks, short, np.sort(np.random.default_rng(0).choice(test, 5000, False)))
    frame = requests_frame(request)
    frame = frame.iloc[np.random.default_rng(1).integers(0, len(frame), BATCH_VEHICLES)].reset_index(drop=True)
    frame["trip_id"] = np.arange(BATCH_VEHICLES)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "requests.parquet"
        frame.to_parquet(path, index=False, row_group_size=10_000)
        with runner("local", 2, progress=False) as r:
            batch = forecast_batch(path, Path(tmp) / "out", particles=BATCH_PARTICLES, runner=r)
            peaks = r.client.run(_peak_rss_mb)
        size_mb = sum(f.stat().st_size for f in (Path(tmp) / "out").rglob("*.parquet")) / 1e6
    result["forecast_batch"] = {
        "vehicles": batch.vehicles,
        "particles": BATCH_PARTICLES,
        "horizon_s": 5.0,
        "partitions": batch.partitions,
        "seconds": round(batch.seconds, 1),
        "vehicles_per_s": round(batch.vehicles / batch.seconds, 1),
        "peak_rss_mb_per_worker": sorted(round(v) for v in peaks.values()),
        "output_mb": round(size_mb, 1),
    }
    print(result["forecast_batch"], flush=True)
    result["shipped"] = shipped_fingerprints()
    RESULTS.write_text(json.dumps(result, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    main()
