"""Bad command lines are refused with one line on stderr and exit status 2, before any heavy work; a full
disk is one line too; a killed ``tlprob simulate`` takes its worker processes with it."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from tlprob.inference.fast import COMPILING

ROOT = Path(__file__).resolve().parents[1]
TRIP, SIGNALS = ROOT / "examples" / "trip.csv", ROOT / "examples" / "signals.csv"
FORECAST = f"forecast {TRIP} --signals {SIGNALS}"

#: (command line, a fragment its one-line refusal must hold). ``{tmp}`` is a scratch directory holding
#: ``afile`` (a file), ``adir.nc`` (a directory), ``bad_meta`` (a corpus with a malformed meta.json),
#: ``empty`` (a corpus whose tracks file has a header and no rows) and ``work`` (a checkpoint of det_All
#: made with the default settings); ``{unwritable}`` is a directory that refuses new files.
REFUSALS = [
    (f"{FORECAST} --horizon 0 --out {{tmp}}/f.nc", "--horizon"),
    (f"{FORECAST} --horizon 100 --out {{tmp}}/f.nc", "--horizon"),
    (f"{FORECAST} --horizon inf --out {{tmp}}/f.nc", "--horizon"),
    (f"{FORECAST} --horizon nan --out {{tmp}}/f.nc", "--horizon"),
    (f"{FORECAST} --horizon 0.3 --out {{tmp}}/f.nc", "--horizon"),
    (f"{FORECAST} --particles 0 --out {{tmp}}/f.nc", "--particles"),
    (f"{FORECAST} --seed -1 --out {{tmp}}/f.nc", "--seed"),
    (f"{FORECAST} --seed {2**64} --out {{tmp}}/f.nc", "--seed"),
    (f"{FORECAST} --particles 1000000000 --out {{tmp}}/f.nc", "--particles"),
    (f"{FORECAST} --t0 nan --out {{tmp}}/f.nc", "--t0"),
    (f"{FORECAST} --t0 1e9 --out {{tmp}}/f.nc", "t0"),
    (f"{FORECAST} --trip 5 --out {{tmp}}/f.nc", "trip 5 is not in"),
    (f"{FORECAST} --out {{tmp}}/x.csv", ".nc or .parquet"),
    (f"{FORECAST} --out {{tmp}}/adir.nc", "is a directory"),
    (f"{FORECAST} --out {{tmp}}/afile/f.nc", "not a directory"),
    (f"{FORECAST} --out {{unwritable}}/f.nc", "cannot write in"),
    (f"{FORECAST} --out {{tmp}}/f.nc --plot {{tmp}}/f.xyz", "--plot"),
    (f"{FORECAST} --out {{tmp}}/f.nc --plot {{tmp}}/afile/f.png", "not a directory"),
    ("forecast {tmp}/nowhere.csv --out {tmp}/f.nc", "nowhere.csv"),
    ("corpus {tmp}/bad_meta", "meta.json"),
    ("corpus {tmp}/empty", "tracks.csv"),
    ("corpus {tmp}/empty --json {tmp}/adir.nc", "is a directory"),
    ("corpus {tmp}/empty --json {tmp}/afile/s.json", "not a directory"),
    ("corpus {tmp}/empty --plot {tmp}/dz.txt", "--plot"),
    ("simulate --out {tmp}/sim --runs 0", "--runs"),
    ("simulate --out {tmp}/sim --workers 0", "--workers"),
    ("simulate --out {tmp}/sim --duration 0", "--duration"),
    ("simulate --out {tmp}/sim --duration nan", "--duration"),
    ("simulate --out {tmp}/sim --seed -1", "--seed"),
    ("simulate --out {tmp}/afile", "not a directory"),
    ("track {tmp}/empty", "tracks.csv"),
    ("track {tmp}/empty --out {tmp}/afile", "not a directory"),
    ("train --epochs 0", "--epochs"),
    ("train --max-train 0", "--max-train"),
    ("train --workers 0", "--workers"),
    ("train --signal-weight 0", "--signal-weight"),
    ("train --out {tmp}/afile", "not a directory"),
    ("train --work {tmp}/afile/work", "not a directory"),
    ("train --work {tmp}/work --variants All --heads det --resume --seed 1", "seed=0, not seed=1"),
    (
        "train --work {tmp}/work --variants All --heads det --resume --signal-weight 2",
        "signal_weight=6.0, not signal_weight=2.0",
    ),
    ("train --work {tmp}/work --variants All --heads det --resume --epochs 20", "epochs=10, not epochs=20"),
    ("evaluate --max-windows 0", "--max-windows"),
    ("evaluate --prob-windows 0", "--prob-windows"),
    ("evaluate --particles 0", "--particles"),
    ("evaluate --median-particles 0", "--median-particles"),
    ("evaluate --out {tmp}/afile", "not a directory"),
    ("evaluate --corpus {tmp}/empty", "tracks.csv"),
    ("report --out {tmp}/afile", "not a directory"),
    ("demo --out {tmp}/afile/demo", "not a directory"),
]

#: Runs each command line of stdin's JSON list in a process of its own, forked after the imports (which
#: cost seconds), and prints the exit status and stderr of each.
RUNNER = r"""
import json, os, sys, tempfile, traceback
import matplotlib.backend_bases, tlprob.evaluation.evaluate, tlprob.inference.forecaster, tlprob.inference.train
from tlprob.cli import main

results = []
for argv in json.load(sys.stdin):
    with tempfile.TemporaryFile() as err:
        pid = os.fork()
        if pid == 0:
            os.dup2(err.fileno(), 2)
            os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code
            except BaseException:
                traceback.print_exc()
                code = 1
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        status = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
        err.seek(0)
        results.append((status, err.read().decode()))
print(json.dumps(results))
"""


def _unwritable(tmp: Path) -> Path:
    """A directory that refuses new files: a read-only one, or for root (whom modes do not stop) /sys."""
    readonly = tmp / "readonly"
    readonly.mkdir()
    readonly.chmod(0o555)
    for candidate in (readonly, Path("/sys")):
        try:
            tempfile.TemporaryFile(dir=candidate).close()
        except OSError:
            return candidate
    pytest.skip("no directory here refuses new files")


def _scratch(tmp: Path) -> None:
    """The files and folders that REFUSALS name."""
    from tlprob.inference.train import TrainConfig
    from tlprob.policy.networks import PolicyConfig

    (tmp / "afile").write_text("")
    (tmp / "adir.nc").mkdir()
    for name in ("bad_meta", "empty"):
        (tmp / name).mkdir()
        (tmp / name / "signals.csv").write_text(SIGNALS.read_text())
    (tmp / "bad_meta" / "tracks.csv").write_text(TRIP.read_text())
    (tmp / "bad_meta" / "meta.json").write_text('{"generator": ')
    (tmp / "empty" / "tracks.csv").write_text(TRIP.read_text().splitlines()[0] + "\n")
    checkpoint = tmp / "work" / "det_All" / "epoch-0"
    checkpoint.mkdir(parents=True)
    (checkpoint / "state.json").write_text(
        json.dumps(
            {
                "config": PolicyConfig(variant="All", head="det").to_dict(),
                "train": TrainConfig().for_head("det").to_dict(),
                "epoch": 0,
            }
        )
    )


@pytest.fixture(scope="module")
def refusals(tmp_path_factory):
    """Exit status and stderr of every command line of REFUSALS, run from a scratch directory."""
    tmp = tmp_path_factory.mktemp("refusals")
    _scratch(tmp)
    unwritable = _unwritable(tmp)
    argvs = [line.format(tmp=tmp, unwritable=unwritable).split() for line, _ in REFUSALS]
    done = subprocess.run(
        [sys.executable, "-c", RUNNER], input=json.dumps(argvs), capture_output=True, text=True, timeout=300, cwd=tmp
    )
    assert done.returncode == 0, done.stderr
    return {line: result for (line, _), result in zip(REFUSALS, json.loads(done.stdout))}


def assert_refused(status: int, stderr: str, fragment: str) -> None:
    """Exit status 2 and one line ``tlprob: error: ...`` holding ``fragment`` on stderr, no traceback (beside
    the one-time notice of a cold numba cache, which is not an error)."""
    lines = [line for line in stderr.splitlines() if line.strip() and not line.endswith(COMPILING)]
    assert status == 2 and len(lines) == 1 and lines[0].startswith("tlprob: error: ") and "Traceback" not in stderr, (
        f"exit {status}:\n{stderr}"
    )
    assert fragment in lines[0], lines[0]


@pytest.mark.parametrize("line, fragment", REFUSALS, ids=[line.replace(FORECAST, "forecast") for line, _ in REFUSALS])
def test_bad_invocation_exits_2_with_one_line(refusals, line, fragment):
    assert_refused(*refusals[line], fragment)


def test_train_writes_a_user_directory_by_default(tmp_path, monkeypatch):
    from tlprob.cli import build_parser

    monkeypatch.chdir(tmp_path)
    assert build_parser().parse_args(["train"]).out == "runs/models"


def test_resume_with_the_same_settings_is_allowed(tmp_path):
    from tlprob.inference.train import TrainConfig, resume_conflicts
    from tlprob.policy.networks import PolicyConfig

    _scratch(tmp_path)
    det, mdn = PolicyConfig(variant="All", head="det"), PolicyConfig(variant="All", head="mdn")
    assert resume_conflicts(tmp_path / "work", [det, mdn], TrainConfig()) == []  # mdn has no checkpoint: starts afresh
    assert resume_conflicts(tmp_path / "work", [det], TrainConfig(signal_weight=6.0)) == []  # det's default, spelt out


def test_a_full_disk_is_one_line_and_keeps_the_earlier_forecast(tmp_path):
    out = tmp_path / "f.nc"
    out.write_bytes(b"an earlier forecast")
    limit = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (50_000, 50_000))  # the forecast is about 300 kB
    done = subprocess.run(
        [sys.executable, "-m", "tlprob.cli", *FORECAST.split(), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit,
    )
    assert_refused(done.returncode, done.stderr, "File too large")
    assert out.read_bytes() == b"an earlier forecast" and sorted(p.name for p in tmp_path.iterdir()) == ["f.nc"]


def _stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name (state, ppid, ..., utime, stime, ...); None if gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _alive(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] not in "ZX"


def _busy_workers(parent: int, count: int, cpu_s: float, timeout: float = 120.0) -> list[int]:
    """The pool workers of ``parent`` once ``count`` of them have used ``cpu_s`` of CPU each."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert _alive(parent), "tlprob simulate ended before its workers got going"
        workers = []
        for stat_file in Path("/proc").glob("[0-9]*/stat"):
            pid = int(stat_file.parent.name)
            stat = _stat(pid)
            if (
                stat is not None
                and int(stat[1]) == parent
                and b"--multiprocessing-fork" in Path(f"/proc/{pid}/cmdline").read_bytes()
            ):
                workers.append((pid, (int(stat[11]) + int(stat[12])) / os.sysconf("SC_CLK_TCK")))
        if len(workers) == count and all(cpu >= cpu_s for _, cpu in workers):
            return [pid for pid, _ in workers]
        time.sleep(0.2)
    raise AssertionError(f"no {count} busy workers after {timeout} s")


@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")
def test_killed_simulate_takes_its_workers_along(tmp_path):
    # four runs of 8 h of departures: each takes a worker far longer than the test waits (two runs of 50 min
    # once ended on CI before both workers had used 2 s of CPU)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tlprob.cli",
            "simulate",
            "--out",
            str(tmp_path / "sim"),
            "--runs",
            "4",
            "--duration",
            "30000",
            "--workers",
            "2",
            "--quiet",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    workers = []
    try:
        workers = _busy_workers(proc.pid, count=2, cpu_s=2.0)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(map(_alive, workers)), "simulation workers outlived the killed tlprob simulate"
    finally:
        proc.kill()
        for pid in filter(_alive, workers):
            os.kill(pid, signal.SIGKILL)


def test_a_reader_that_goes_away_stops_the_command_quietly():
    """``tlprob corpus | true``: no traceback and no error line when the pipe is closed before it writes."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "tlprob.cli", "corpus"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    proc.stdout.close()  # long before the corpus is summarised
    stderr = proc.stderr.read()
    assert proc.wait(timeout=120) == 141, stderr
    assert stderr == ""
