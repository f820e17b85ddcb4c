"""tlprob.distributed on real Dask clusters: the same results serially, on one worker and on two; chunk
errors that name the chunk; an unreachable scheduler refused on one line."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace

import dask
import distributed  # noqa: F401 (its defaults join Dask's configuration on import, before a test sets one)
import numpy as np
import pandas as pd
import pytest

from tlprob.distributed import Runner, check_scheduler, runner
from tlprob.errors import ClusterError


def _square(x, factor=1):
    return x * x * factor


def _fails_at_three(x):
    if x == 3:
        raise ValueError("three is refused")
    return x


def _getenv(name):
    return os.environ.get(name)


def _affinity():
    return sorted(os.sched_getaffinity(0))


def _settled_affinities(client, within_s=30.0):
    """The workers' cores, sorted, once every one of them is pinned or ``within_s`` has passed: a worker
    the nanny has just restarted may answer before its plugins have run."""
    deadline = time.monotonic() + within_s
    while True:
        cores = sorted(client.run(_affinity).values())
        if all(len(c) == 1 for c in cores) or time.monotonic() > deadline:
            return cores
        time.sleep(0.2)


def _dies_at_two(x):
    if x == 2:
        os._exit(1)  # the worker process dies, as one killed for memory would
    return x


def test_serial_runner_runs_chunks_in_order_with_chained_handles():
    r = Runner(progress=False)
    assert r.map(_square, [1, 2, 3], "squares", factor=r.share(2)) == [2, 8, 18]
    first = [r.submit(_square, x, label=f"a{x}") for x in range(4)]
    second = [r.submit(_square, h, label=f"b{i}", factor=10) for i, h in enumerate(first)]
    assert r.gather(second, "chained") == [0, 10, 160, 810]


def test_serial_runner_notes_the_failing_chunk():
    with pytest.raises(ValueError, match="three is refused") as info:
        Runner(progress=False).map(_fails_at_three, [1, 2, 3, 4], "numbers")
    assert info.value.__notes__ == ["in chunk 'numbers 3/4'"]


@pytest.mark.slow
def test_local_cluster_gives_the_serial_results_and_names_failed_chunks():
    environ = dict(os.environ)
    # a variable Dask's nannies set for their workers, as they set MALLOC_TRIM_THRESHOLD_ by default
    with dask.config.set({"distributed.nanny.pre-spawn-environ.TLPROB_PROBE": "1"}), runner("local", 2, False) as r:
        assert list(r.client.run(_getenv, "TLPROB_PROBE").values()) == ["1"] * 2
        assert not r.serial and r.workers == 2
        shared = r.share(np.arange(5.0))
        assert r.map(_square, [1, 2, 3], "squares", factor=shared)[2].tolist() == (9 * np.arange(5.0)).tolist()
        first = [r.submit(_square, x, label=f"a{x}") for x in range(4)]
        second = [r.submit(_square, h, label=f"b{i}", factor=10) for i, h in enumerate(first)]
        assert r.gather(second, "chained") == [0, 10, 160, 810]
        with pytest.raises(ValueError, match="three is refused") as info:
            r.map(_fails_at_three, [1, 2, 3, 4], "numbers")
        assert info.value.__notes__ == ["in chunk 'numbers 3/4'"]
        # a chunk whose worker dies every time it runs: Dask reruns it on fresh workers, then gives up
        with pytest.raises(ClusterError, match=r"^numbers 3/4: its worker died each of the 4 times it ran"):
            r.map(_dies_at_two, [0, 1, 2, 3], "numbers")
        assert r.map(_square, [4], "after the deaths") == [16]  # the cluster carries on
        r.client.wait_for_workers(r.workers, timeout=120)  # the nannies may still be restarting one
        # glibc's allocator at its default on the workers, restarted ones too (LOCAL_WORKER_CONFIG)
        trim = "MALLOC_TRIM_THRESHOLD_"
        assert list(r.client.run(_getenv, trim).values()) == [os.environ.get(trim)] * 2
        if len(_affinity()) >= 2:  # each worker on a core of its own, restarted ones too (OneCoreEach)
            assert _settled_affinities(r.client) == [[c] for c in _affinity()[:2]]
    assert dict(os.environ) == environ  # the nannies' variables do not stay in this process's environment


@pytest.mark.slow
def test_a_cluster_that_goes_away_mid_gather_is_a_cluster_error_naming_the_chunk():
    with runner("local", 1, progress=False) as r:
        pending = r.submit(time.sleep, 60, label="a minute asleep")
        threading.Timer(1.0, r.client.cluster.close).start()
        started = time.monotonic()
        with pytest.raises(
            ClusterError, match=r"^sleepers: the cluster went away \(chunk 'a minute asleep' was dropped"
        ):
            r.gather([pending], "sleepers")
        assert time.monotonic() - started < 50  # told, not left waiting for the chunk


@pytest.mark.slow
def test_local_cluster_of_more_workers_than_cores_leaves_them_unpinned():
    with runner("local", workers=len(_affinity()) + 1, progress=False) as r:
        assert list(r.client.run(_affinity).values()) == [_affinity()] * r.workers


def test_scheduler_names_are_checked():
    assert check_scheduler("none") == "none" and check_scheduler("tcp://10.0.0.1:8786") == "tcp://10.0.0.1:8786"
    for bad in ("", "loca", "10.0.0.1:8786", "tcp://"):
        with pytest.raises(ValueError, match="scheduler must be"):
            check_scheduler(bad)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_unreachable_scheduler_is_one_line_and_exit_2(tmp_path):
    address = f"tcp://127.0.0.1:{_free_port()}"  # nothing listens there
    done = subprocess.run(
        [sys.executable, "-m", "tlprob.cli", "evaluate", "--scheduler", address, "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tlprob: error: cannot reach the Dask scheduler at {address}")


def test_bad_scheduler_option_is_an_argparse_error():
    done = subprocess.run(
        [sys.executable, "-m", "tlprob.cli", "evaluate", "--scheduler", "somewhere"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and "scheduler must be 'none', 'local' or an address" in done.stderr


@pytest.mark.slow
def test_evaluation_is_identical_serially_on_one_worker_and_on_two(corpus):
    """The whole evaluation (tracking, point and particle forecasts, recalibration, pass/stop) on a small
    corpus: bit-identical tables whatever runs the chunks."""
    from tlprob.evaluation import EvaluationConfig, run_evaluation

    config = EvaluationConfig(max_point_windows=30, prob_windows=45, particles=20, median_particles=10, idm_windows=50)
    runs = sorted(corpus.tracks["run_id"].unique())[:8]  # enough runs for three splits by run
    small = replace(corpus, tracks=corpus.tracks[corpus.tracks["run_id"].isin(runs)].reset_index(drop=True))
    tables = {}
    for scheduler, workers in (("none", None), ("local", 1), ("local", 2)):
        with runner(scheduler, workers, progress=False) as r:
            ev = run_evaluation(small, config=config, progress=False, runner=r)
        tables[(scheduler, workers)] = (ev.point_errors, ev.probabilistic, ev.coverage, ev.passstop)
    reference = tables.pop(("none", None))
    assert len(reference[1]) > 0 and len(reference[3]) > 0
    for got in tables.values():
        for a, b in zip(reference, got):
            pd.testing.assert_frame_equal(a, b, check_exact=True)
