"""Worker processes that end with the process that started them, and local workers kept to a core each.

:func:`die_with_parent` is the initializer of tlprob's process pools (simulation, training): a worker
whose parent is killed (SIGKILL included) ends too, instead of running on as an orphan. The worker plugins
:class:`EndWithClient` and :class:`OneCoreEach` are what the local Dask cluster of
:func:`tlprob.distributed.runner` registers.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

from distributed.diagnostics.plugin import WorkerPlugin

#: prctl(2) option: the signal the kernel sends this process when its parent ends.
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int) -> None:
    """Make this worker process end when its parent, process ``parent``, ends however it ends
    (a SIGKILL included), instead of running on as an orphan.

    On Linux the kernel sends the worker SIGKILL (``prctl(PR_SET_PDEATHSIG)``); elsewhere a daemon thread
    checks every second whether the worker has been handed to another parent. If the parent died before
    this ran, the worker exits at once.
    """
    if not _kernel_kills_orphan():
        threading.Thread(target=_exit_when_orphaned, args=(parent,), daemon=True).start()
    if os.getppid() != parent:
        os._exit(1)


def _kernel_kills_orphan() -> bool:
    """Ask Linux to SIGKILL this process when its parent ends; False where that cannot be had."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _exit_when_orphaned(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


class EndWithClient(WorkerPlugin):
    """Worker plugin of a local cluster: each worker, restarted ones too, ends when the process that
    started the cluster (``client_pid``, the workers' parent) ends (:func:`die_with_parent`)."""

    name = "tlprob-end-with-client"

    def __init__(self, client_pid: int):
        self.client_pid = client_pid

    def setup(self, worker) -> None:
        die_with_parent(self.client_pid)


class OneCoreEach(WorkerPlugin):
    """Worker plugin of a local cluster with no more workers than ``cores``: the worker named ``i`` (a
    :class:`distributed.LocalCluster` names its workers 0, 1, ...; a restarted one keeps its name) runs on
    core ``cores[i]`` alone, so that the operating system does not move the single-threaded workers
    between cores (``benchmarks/bench_distributed.py`` measures what that costs). A worker of another
    name runs unpinned."""

    name = "tlprob-one-core-each"

    def __init__(self, cores: list[int]):
        self.cores = list(cores)

    def setup(self, worker) -> None:
        if isinstance(worker.name, int) and 0 <= worker.name < len(self.cores):
            os.sched_setaffinity(0, {self.cores[worker.name]})
