"""The documentation cannot rot: every README example and the dilemma-zone notebook run here.

README code blocks: a block preceded by ``<!-- file: NAME -->`` is written to ``NAME`` in a scratch
directory (with a copy of ``examples/``); then, in order, every ``python`` block runs in one shared
namespace and every ``tlprob`` line of a ``bash`` block runs through the installed console script.
``make`` lines are the set-up commands that CI itself runs; any other shell line fails the test, so
a new kind of example must be taught here rather than silently skipped.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib
import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(?:<!-- file: (?P<file>\S+) -->\n)?```(?P<lang>\w+)\n(?P<body>.*?)```", re.S)


def readme_blocks() -> list[tuple[str, str | None, str]]:
    """``(language, file name or None, body)`` of every fenced block of the README, in order."""
    text = (ROOT / "README.md").read_text()
    return [(m["lang"], m["file"], m["body"]) for m in BLOCK.finditer(text)]


def test_readme_blocks_are_all_understood():
    blocks = readme_blocks()
    assert sum(lang == "python" for lang, _, _ in blocks) >= 3
    for lang, name, body in blocks:
        assert name is not None or lang in ("python", "bash"), f"a {lang} block that no test uses:\n{body}"
        if lang == "bash":
            for line in filter(None, (ln.split("#")[0].strip() for ln in body.splitlines())):
                command = shlex.split(line)[0]
                assert command in ("tlprob", "make", ".venv/bin/pip"), f"README shell line that no test runs: {line}"


def test_readme_examples_run(tmp_path, monkeypatch):
    matplotlib.use("Agg")
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__readme__"}
    ran_python = ran_cli = 0
    blocks = readme_blocks()
    for lang, name, body in blocks:
        if name is not None:
            (tmp_path / name).write_text(body)
    for lang, name, body in blocks:
        if name is not None:
            continue
        if lang == "python":
            exec(compile(body, "README.md", "exec"), namespace)
            ran_python += 1
        elif lang == "bash":
            for line in filter(None, (ln.split("#")[0].strip() for ln in body.splitlines())):
                argv = shlex.split(line)
                if argv[0] != "tlprob":
                    continue
                done = subprocess.run([str(Path(sys.executable).parent / "tlprob"), *argv[1:]], capture_output=True, text=True)
                assert done.returncode == 0, f"{line}\n{done.stdout}\n{done.stderr}"
                ran_cli += 1
    assert ran_python >= 3 and ran_cli >= 2
    # what the examples promise they produce
    assert (tmp_path / "fan.png").stat().st_size > 10_000
    assert (tmp_path / "out" / "trip.nc").exists() and (tmp_path / "out" / "trip.png").exists()
    assert (tmp_path / "out" / "trip_notl.parquet").exists()
    modes, updated = namespace["modes"], namespace["updated"]
    assert 0.2 < modes.p_stop[0] < 0.8  # the worked example is a real dilemma
    assert updated.modes().p_stop[0] > modes.p_stop[0] + 0.05  # the driver was seen braking


def test_dilemma_zone_notebook_runs_headless(tmp_path):
    """The notebook runs top to bottom; a failing cell fails the suite (CellExecutionError)."""
    import nbformat
    from nbclient import NotebookClient

    notebook = nbformat.read(ROOT / "notebooks" / "dilemma_zone.ipynb", as_version=4)
    NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    figures = [o for o in outputs if o.output_type in ("display_data", "execute_result") and "image/png" in o.get("data", {})]
    assert len(figures) >= 4
    assert not [o for o in outputs if o.output_type == "error"]
