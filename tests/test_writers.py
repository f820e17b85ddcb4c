"""Every file tlprob writes survives a SIGKILL mid-write: the earlier file at the path is kept whole, or,
where there was none, no file takes the path.

A child process writes an output with the real writer, then writes it again with the lowest layer of
that write (Python's ``open``, HDF5's dataset write or Arrow's parquet writer) stalled after writing
part of the file; the test kills it there with SIGKILL and compares the directory with what it held.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

#: The child: ``WRITER`` defines ``write(k)``, which writes version k of the output into ``OUT``; ``STALL``
#: makes the next write stop partway. argv: the output directory, and ``earlier`` or ``fresh``.
CHILD = r"""
import os, sys, time
from pathlib import Path

import numpy as np
import pandas as pd

OUT = Path(sys.argv[1])


def stall():
    print("stalled", flush=True)
    time.sleep(600)

{writer}

if sys.argv[2] == "earlier":
    write(0)
print("ready", flush=True)
sys.stdin.readline()
{stall}
write(1)
print("finished", flush=True)
"""

STALLS = {
    # a file opened for writing in OUT writes half of its first write, flushed, then stalls
    "open": r"""
import builtins, io

_open = io.open


class _Stalling:
    def __init__(self, file):
        self._file = file

    def write(self, data):
        self._file.write(data[: max(1, len(data) // 2)])
        self._file.flush()
        stall()

    def __getattr__(self, name):
        return getattr(self._file, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._file.close()


def _stalling_open(file, mode="r", *args, **kwargs):
    opened = _open(file, mode, *args, **kwargs)
    ours = isinstance(file, (str, os.PathLike)) and Path(file).parent == OUT and set(mode) & set("wax+")
    return _Stalling(opened) if ours else opened


builtins.open = io.open = _stalling_open
""",
    # the first row group is written, the footer never is
    "parquet": r"""
import pyarrow.parquet as pq

_write_table = pq.ParquetWriter.write_table


def _stalling_write_table(self, *args, **kwargs):
    _write_table(self, *args, **kwargs)
    stall()


pq.ParquetWriter.write_table = _stalling_write_table
""",
}

#: Code that builds version k of what a writer writes: ``forecast(k)``, ``summary(k)``.
MAKERS = {
    "forecast": r"""
from tlprob.inference.forecast import Forecast


def forecast(k):
    rng = np.random.default_rng(k)
    shape = (1, 2000, 25)
    return Forecast(times=0.2 * np.arange(1, 26), d=40.0 - np.cumsum(rng.uniform(0, 2, shape), -1),
                    v=rng.uniform(0, 12, shape), a=rng.normal(size=shape), d0=np.array([40.0]), v0=np.array([10.0]),
                    tl_phase=np.zeros((1, 25), np.int8),
                    signal_status=np.array(["v2i"]))
""",
    "summary": r"""
from tlprob.data.summary import CorpusSummary, plot_dilemma


def summary(k):
    dilemma = pd.DataFrame({"stop_fraction": [0.2, 0.5 + 0.1 * k], "n": [10, 20]}, index=["0.0-1.0 s", "1.0-2.0 s"])
    windows = pd.DataFrame({"train": [1, 2]}, index=["G", "R"])
    return CorpusSummary(trips=10 + k, rows=100, runs=1, vehicle_hours=0.5, windows=windows,
                         dilemma=dilemma, dilemma_fine=dilemma, events=pd.DataFrame(), undecided=0)
""",
}

#: The child's ``write(k)``, how its second write stalls (``STALLS``), and the files it writes.
CASES = {
    "forecast netCDF": (MAKERS["forecast"] + 'write = lambda k: forecast(k).save(OUT / "f.nc")', "open", ["f.nc"]),
    "forecast parquet": (
        MAKERS["forecast"] + 'write = lambda k: forecast(k).save(OUT / "f.parquet")',
        "parquet",
        ["f.parquet"],
    ),
    "forecast fan chart": (
        MAKERS["forecast"] + 'write = lambda k: forecast(k).plot(0, OUT / "fan.png")',
        "open",
        ["fan.png"],
    ),
    "evaluate tables": (
        r"""
from types import SimpleNamespace
from tlprob.cli import _write_tables


def write(k):
    frame = pd.DataFrame({"model": ["All"] * 1000, "value": np.arange(1000.0) + k})
    _write_tables(SimpleNamespace(point_errors=frame, coverage=frame, passstop=frame, probabilistic=frame), OUT)
""",
        "parquet",
        ["point_errors.parquet", "coverage.parquet", "passstop.parquet", "probabilistic.csv"],
    ),
    "report": (
        r"""
from tlprob.evaluation import report


def write(k):
    report.render_report = lambda ev, title: (f"<html>{k}" + "x" * 100_000 + "</html>", {"version": k})
    report.write_report(None, OUT)
""",
        "open",
        ["report.html", "report.json"],
    ),
    "corpus json": (MAKERS["summary"] + 'write = lambda k: summary(k).save_json(OUT / "s.json")', "open", ["s.json"]),
    "corpus plot": (
        MAKERS["summary"] + 'write = lambda k: plot_dilemma(summary(k), OUT / "dz.png")',
        "open",
        ["dz.png"],
    ),
}


def _files(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in directory.iterdir()}


def _kill_mid_write(out: Path, case: str, earlier: bool) -> tuple[dict[str, bytes], dict[str, bytes]]:
    """The files in ``out`` before the second write of ``case``, and after a SIGKILL in the middle of it."""
    writer, stall, _ = CASES[case]
    out.mkdir()
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            CHILD.format(writer=writer, stall=STALLS[stall]),
            str(out),
            "earlier" if earlier else "fresh",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    watchdog = threading.Timer(120, child.kill)  # a child that never reports ends the readlines below
    watchdog.start()
    try:
        assert child.stdout.readline() == "ready\n", child.communicate()[1]
        before = _files(out)
        child.stdin.write("go\n")
        child.stdin.flush()
        assert child.stdout.readline() == "stalled\n", child.communicate()[1]
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=30) == -signal.SIGKILL
    finally:
        watchdog.cancel()
        child.kill()
        child.wait()
    return before, _files(out)


def assert_only_temporaries_added(before: dict[str, bytes], after: dict[str, bytes], names: list[str]) -> None:
    """What the kill left beside the earlier files is the write under way: temporaries named for an output."""
    added = set(after) - set(before)
    assert added, "nothing was being written when the child was killed"
    assert all(any(a.startswith(f".{n}.") and a.endswith(".tmp") for n in names) for a in added), sorted(added)


@pytest.mark.parametrize("case", CASES)
def test_sigkill_mid_write_keeps_the_earlier_file(tmp_path, case):
    names = CASES[case][2]
    before, after = _kill_mid_write(tmp_path / "out", case, earlier=True)
    assert sorted(before) == sorted(names)
    assert {n: after.get(n) for n in names} == before
    assert_only_temporaries_added(before, after, names)


@pytest.mark.parametrize("case", ["forecast netCDF", "report"])
def test_sigkill_mid_first_write_leaves_no_file(tmp_path, case):
    names = CASES[case][2]
    before, after = _kill_mid_write(tmp_path / "out", case, earlier=False)
    assert before == {} and not set(after) & set(names)
    assert_only_temporaries_added(before, after, names)
