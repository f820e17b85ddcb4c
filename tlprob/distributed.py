"""Batch work in parallel: deterministic chunks run serially or on a dask.distributed cluster.

Every parallel job of tlprob (simulation runs, training one model each, the evaluation's forecast and
scoring batches, ``forecast-batch``) is cut into chunks fixed by the job itself, never by the number of
workers: each chunk carries its own seed, and results come back in chunk order. A job therefore gives
the same result serially, on one worker or on many.

:func:`runner` opens the place the chunks run:

- ``"none"``: in this process, one after the other;
- ``"local"`` (the default): a :class:`distributed.LocalCluster` of single-threaded worker processes,
  one per core unless ``workers`` says otherwise (each kept to a core of its own when there are no more
  workers than cores: :class:`~tlprob.workers.OneCoreEach`), closed at the end;
- ``"tcp://host:8786"`` (any Dask scheduler address): an existing cluster, whose workers have the same
  tlprob installed (checked on connecting).

A :class:`Runner` submits chunks (:meth:`Runner.submit`, which accepts the handles of earlier chunks as
arguments, so that their results stay where they were computed), shares large inputs once per worker
(:meth:`Runner.share`) and gathers results with a progress bar (:meth:`Runner.gather`).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import CancelledError
from dataclasses import dataclass, field
from typing import Any

from tqdm.auto import tqdm

from tlprob.errors import ClusterError, one_line

__all__ = [
    "CONNECT_TIMEOUT_S",
    "DEFAULT_SCHEDULER",
    "LOCAL_WORKER_CONFIG",
    "Runner",
    "check_scheduler",
    "cores",
    "runner",
]

#: The scheduler :func:`runner` uses when none is named: a local cluster of this machine's cores.
DEFAULT_SCHEDULER = "local"

#: How long :func:`runner` waits for a remote scheduler before giving up, s.
CONNECT_TIMEOUT_S = 10.0

#: Dask settings of the local cluster (``benchmarks/bench_distributed.py`` measures Dask's own against them).
#: Dask starts its workers with glibc's ``MALLOC_TRIM_THRESHOLD_`` at 64 KiB, to hand freed memory back to the
#: system at once; that turns off glibc's adaptive mmap threshold, so each of the forecast kernel's
#: megabyte-sized arrays is mapped and zeroed afresh, and the evaluation's chunks run longer. None leaves
#: glibc's default (a variable set in this process's environment still reaches the workers).
LOCAL_WORKER_CONFIG = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}

#: How long, s, a gather that saw a chunk fail waits for the other failures of the same moment before it
#: names the earliest chunk that failed.
FAILURE_GRACE_S = 1.0


def cores() -> int:
    """How many cores this process may run on (its CPU affinity where the platform tells it)."""
    ids = _core_ids()
    return len(ids) if ids else os.cpu_count() or 1


def _core_ids() -> list[int] | None:
    """The cores this process may run on, None where the platform does not say (not Linux)."""
    try:
        return sorted(os.sched_getaffinity(0))
    except AttributeError:
        return None


def check_scheduler(text: str) -> str:
    """``text`` if it names a scheduler :func:`runner` understands (``none``, ``local`` or an address
    ``scheme://host:port``), else ValueError."""
    if text in ("none", "local") or ("://" in text and text.split("://", 1)[1]):
        return text
    raise ValueError(f"scheduler must be 'none', 'local' or an address like tcp://host:8786; got {text!r}")


@dataclass
class _Deferred:
    """A chunk of a serial :class:`Runner`: run when its result is first asked for, then kept."""

    fn: Callable
    args: tuple
    kwargs: dict
    label: str = ""
    done: bool = False
    value: Any = None

    def result(self):
        if not self.done:
            self.value = self.fn(*_resolved(self.args), **_resolved(self.kwargs))
            self.done, self.fn, self.args, self.kwargs = True, None, (), {}
        return self.value


def _value(x):
    """``x`` itself: the task that holds a shared object on a cluster (:meth:`Runner.share`)."""
    return x


def _compute_synchronously(delayed):
    return delayed.compute(scheduler="synchronous")


def _resolved(x):
    """``x`` with every :class:`_Deferred` inside a tuple, list or dict replaced by its result."""
    if isinstance(x, _Deferred):
        return x.result()
    if isinstance(x, tuple | list):
        return type(x)(_resolved(v) for v in x)
    if isinstance(x, dict):
        return {k: _resolved(v) for k, v in x.items()}
    return x


@dataclass
class Runner:
    """Where chunks run: serially (``client`` None) or on the Dask cluster behind ``client``.

    Attributes:
        client: a :class:`distributed.Client`, or None to run in this process.
        workers: the workers chunks run on at once (1 when serial).
        progress: show progress bars in :meth:`gather`.
    """

    client: Any = None
    workers: int = 1
    progress: bool = True
    _shared: dict = field(default_factory=dict, repr=False)
    _labels: dict = field(default_factory=dict, repr=False)

    @property
    def serial(self) -> bool:
        """Whether chunks run in this process."""
        return self.client is None

    def share(self, obj):
        """A handle of ``obj`` (a model, a signal timeline) for :meth:`submit`'s arguments: on a cluster
        sent once and copied to the workers that need it (and sent again should every copy be lost with
        its worker), serially ``obj`` itself. The same object is sent once."""
        if self.serial:
            return obj
        key = id(obj)
        if key not in self._shared:
            self._shared[key] = (obj, self.client.submit(_value, obj, pure=False))
        return self._shared[key][1]

    def compute(self, delayed):
        """A handle of a :mod:`dask.delayed` value (a partition of a :mod:`dask.dataframe`, say) for
        :meth:`submit`'s arguments: on a cluster computed by a worker, serially when first needed."""
        if self.serial:
            return _Deferred(_compute_synchronously, (delayed,), {})
        return self.client.compute(delayed)

    def submit(self, fn: Callable, *args, label: str, priority: int = 0, **kwargs):
        """Run ``fn(*args, **kwargs)`` as one chunk, named ``label`` in errors; returns its handle.

        Arguments may be handles from :meth:`share` and :meth:`submit` (also inside tuples, lists and
        dicts): on a cluster the chunk runs where their results are. Serially it runs when its result is
        first gathered. On a cluster, chunks of higher ``priority`` run first, and chunks of a lower one
        fill the time the workers would otherwise wait.
        """
        if self.serial:
            return _Deferred(fn, args, kwargs, label)
        future = self.client.submit(fn, *args, **kwargs, pure=False, priority=priority)
        self._labels[future.key] = label
        return future

    def gather(self, handles: Sequence, desc: str, sizes: Sequence[int] | None = None, unit: str = "chunk") -> list:
        """The results of ``handles`` in their order, with a progress bar ``desc`` advanced by ``sizes[i]``
        (default 1) as chunk ``i`` completes.

        Raises:
            ClusterError: a chunk's worker died more often than Dask reruns a chunk (its
                ``distributed.scheduler.allowed-failures``, 3; the message names the chunk), or the
                cluster went away (it names ``desc``, and the chunk it left unfinished where it knows one).
                Any other error of a chunk is raised as it is, with a note naming the chunk.
        """
        sizes = [1] * len(handles) if sizes is None else list(sizes)
        bar = tqdm(total=sum(sizes), desc=desc, unit=unit, leave=False, disable=not self.progress)
        try:
            if self.serial:
                results = []
                for i, h in enumerate(handles):
                    try:
                        results.append(h.result())
                    except Exception as exc:
                        exc.add_note(f"in chunk {h.label or desc!r}")
                        raise
                    bar.update(sizes[i])
                return results
            from distributed import as_completed

            order = {h.key: i for i, h in enumerate(handles)}
            for done in as_completed(list(handles)):
                if done.status == "error":
                    self._raise(self._first_failed(handles, order), desc)
                if done.status == "cancelled":  # what the client makes of its chunks once the scheduler is gone
                    label = self._labels.get(done.key, desc)
                    raise ClusterError(f"{desc}: the cluster went away (chunk {label!r} was dropped unfinished)")
                bar.update(sizes[order[done.key]])
            try:  # one batched fetch: asking each handle for its result is a round trip to its worker apiece
                return self.client.gather(list(handles))
            except (OSError, TimeoutError, CancelledError) as exc:
                raise ClusterError(f"{desc}: the cluster went away ({one_line(exc, 200)})") from exc
        finally:
            bar.close()

    def release(self, handles: Sequence) -> None:
        """Let the cluster forget the results of ``handles`` (serially: nothing to do)."""
        if not self.serial:
            for h in handles:
                self._labels.pop(h.key, None)
                h.release()

    def map(self, fn: Callable, items: Sequence, desc: str, sizes=None, unit: str = "chunk", **kwargs) -> list:
        """``[fn(item, **kwargs) for item in items]``, one chunk per item, gathered (:meth:`gather`)."""
        handles = [
            self.submit(fn, item, label=f"{desc} {i + 1}/{len(items)}", **kwargs) for i, item in enumerate(items)
        ]
        try:
            return self.gather(handles, desc, sizes, unit)
        finally:
            self.release(handles)

    @staticmethod
    def _first_failed(handles: Sequence, order: dict):
        """The first of ``handles`` in their order that failed, once the failures of the same moment have
        arrived (up to :data:`FAILURE_GRACE_S`): a worker that dies takes every chunk it held with it, and
        the chunk to name is the earliest, not whichever failure the client heard of first."""
        from distributed import wait

        try:
            wait(list(handles), timeout=FAILURE_GRACE_S)
        except TimeoutError:
            pass  # chunks still running: they did not fail at that moment
        return min((h for h in handles if h.status == "error"), key=lambda h: order[h.key])

    def _raise(self, future, desc: str):
        exc = future.exception()
        label = self._labels.get(future.key, desc)
        if type(exc).__name__ == "KilledWorker":
            import dask

            tries = dask.config.get("distributed.scheduler.allowed-failures") + 1
            raise ClusterError(
                f"{label}: its worker died each of the {tries} times it ran (out of memory, or killed)"
            ) from None
        exc.add_note(f"in chunk {label!r}")
        raise exc.with_traceback(future.traceback())


@contextlib.contextmanager
def runner(
    scheduler: str | None = DEFAULT_SCHEDULER, workers: int | None = None, progress: bool = True
) -> Iterator[Runner]:
    """Open the place chunks run (see the module's docs), and close what it opened at the end.

    Args:
        scheduler: ``"none"``, ``"local"`` (None too) or the address of a Dask scheduler.
        workers: the local cluster's worker processes (default: :func:`cores`); ignored for an address.
        progress: show the gathering progress bars.

    Raises:
        ClusterError: the scheduler cannot be reached within :data:`CONNECT_TIMEOUT_S`, or a worker of it
            lacks tlprob or runs another version.
    """
    scheduler = check_scheduler(scheduler or DEFAULT_SCHEDULER)
    if scheduler == "none":
        yield Runner(progress=progress)
        return
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler == "local":
        n = workers or cores()
        # dask logs the scheduler's life at INFO through its own handler; say it only when asked (--verbose)
        logging.getLogger("distributed").setLevel(logging.getLogger().getEffectiveLevel())
        with (
            _environ_kept(),
            dask.config.set(LOCAL_WORKER_CONFIG),
            LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                scheduler_kwargs={"dashboard_address": ":0"},  # its HTTP server on a free port, not 8787
                silence_logs=logging.CRITICAL,
            ) as cluster,
            Client(cluster) as client,
        ):
            from tlprob.workers import EndWithClient, OneCoreEach

            client.register_plugin(EndWithClient(os.getpid()))
            ids = _core_ids()
            if ids and n <= len(ids):
                client.register_plugin(OneCoreEach(ids))
            yield Runner(client, n, progress)
        return
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(
            f"cannot reach the Dask scheduler at {scheduler} within {CONNECT_TIMEOUT_S:g} s ({one_line(exc, 160)}); "
            "start one (dask scheduler), or use --scheduler local or none"
        ) from None
    with client:
        _check_workers(client, scheduler)
        yield Runner(client, max(1, sum(client.nthreads().values())), progress)


@contextlib.contextmanager
def _environ_kept() -> Iterator[None]:
    """Put this process's environment back as it was on leaving. Each of Dask's nannies writes its
    ``distributed.nanny.pre-spawn-environ`` variables into its own process's environment (here, this one)
    before it starts its worker, and leaves them there; every process started later would inherit them
    (e.g. ``MALLOC_TRIM_THRESHOLD_`` from a cluster of Dask's settings, ``PYTHONHASHSEED``)."""
    kept = dict(os.environ)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(kept)


def _tlprob_version() -> str:
    try:
        import tlprob

        return tlprob.__version__
    except ImportError:
        return "missing"


def _check_workers(client, scheduler: str) -> None:
    """ClusterError unless the cluster has a worker and each runs this process's tlprob version."""
    import tlprob

    if not client.nthreads():
        raise ClusterError(f"the Dask scheduler at {scheduler} has no workers")
    versions = client.run(_tlprob_version)
    wrong = {w: v for w, v in versions.items() if v != tlprob.__version__}
    if wrong:
        worker, version = next(iter(wrong.items()))
        raise ClusterError(
            f"{len(wrong)} worker(s) of {scheduler} run tlprob {version} (e.g. {worker}), this process "
            f"{tlprob.__version__}; install the same package on every worker"
        )
