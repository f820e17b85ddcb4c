"""Packaging and the public API: ``import tlprob`` and ``tlprob --help`` stay light, the subpackages'
faces export what the notebook and the benchmarks use, SUMO is optional (the ``sim`` extra), long
evaluation stages show progress per batch, and the rollout kernel says once when it compiles."""

from __future__ import annotations

import ast
import importlib
import json
import os
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Where users import from: the package and its subpackages' faces.
FACES = (
    "tlprob",
    "tlprob.data",
    "tlprob.data.sumo",
    "tlprob.distributed",
    "tlprob.evaluation",
    "tlprob.inference",
    "tlprob.policy",
    "tlprob.tracking",
)
HEAVY = ("filterpy", "matplotlib", "numba", "numpy", "pandas", "pyarrow", "pyro", "scipy", "torch")
SUMO = ("libsumo", "sumo", "sumolib", "traci")
#: Prepended to a subprocess's code: every import of a SUMO module fails as if it were not installed.
WITHOUT_SUMO = f"""
import sys
class _NoSumo:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {SUMO!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, _NoSumo())
"""


def python(code: str, cwd: Path, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter of this environment, from ``cwd`` (not the repository)."""
    return subprocess.run(
        [sys.executable, "-c", code],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def test_import_tlprob_help_and_version_load_nothing_heavy(tmp_path):
    done = python(
        f"""
import sys
import tlprob
from tlprob.cli import main
try:
    main(["--help"])
except SystemExit as exc:
    assert exc.code == 0, exc.code
print(sorted(m for m in {HEAVY!r} if m in sys.modules), file=sys.stderr)
""",
        tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip() == "[]" and "forecast" in done.stdout
    done = subprocess.run(
        [sys.executable, "-m", "tlprob.cli", "--version"], cwd=tmp_path, capture_output=True, text=True
    )
    assert done.returncode == 0 and done.stdout == f"tlprob {version('tlprob')}\n", done.stderr


def test_every_face_exports_its_all():
    for face in FACES:
        module = importlib.import_module(face)
        assert len(set(module.__all__)) == len(module.__all__), face
        missing = [name for name in module.__all__ if not hasattr(module, name)]
        assert not missing, f"{face} lists {missing} in __all__ but has no such attribute"
        assert set(module.__all__) <= set(dir(module)), face
    from tlprob import DataError, Forecaster, ForecastRequest  # noqa: F401 (the quick start's names)


def _tlprob_imports(source: str, where: str) -> list[tuple[str, str, list[str]]]:
    """``(where, module, names)`` of every import of a tlprob module in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "tlprob":
            found.append((where, node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            found += [(where, a.name, []) for a in node.names if a.name.split(".")[0] == "tlprob"]
    return found


def test_notebook_and_benchmarks_import_only_from_the_faces():
    imports = []
    for path in sorted((ROOT / "benchmarks").glob("*.py")):
        imports += _tlprob_imports(path.read_text(), path.name)
    notebook = json.loads((ROOT / "notebooks" / "dilemma_zone.ipynb").read_text())
    for k, cell in enumerate(notebook["cells"]):
        if cell["cell_type"] == "code":
            imports += _tlprob_imports("".join(cell["source"]), f"notebook cell {k}")
    assert imports
    for where, module, names in imports:
        assert module in FACES, f"{where} imports from {module}, which is no public face"
        exported = importlib.import_module(module).__all__
        extra = sorted(set(names) - set(exported))
        assert not extra, f"{where} imports {extra} from {module}, not in its __all__"


def test_point_errors_forecast_in_chunks_with_the_chunks_seeds(monkeypatch):
    """point_errors cuts each scenario into POINT_CHUNK windows; a ParticleMedian forecasts chunk k with its
    seed plus the chunk's first window, so its errors equal those of one call per chunk."""
    from tlprob.data import Phase
    from tlprob.evaluation import ConstantVelocity, EvaluationSet, ParticleMedian, ablation, point_errors
    from tlprob.evaluation.metrics import METRICS
    from tlprob.inference import Forecaster, ForecastRequest

    monkeypatch.setattr(ablation, "POINT_CHUNK", 2)
    dt, B = 0.2, 3
    d_hist = np.array([[60.0], [30.0], [-5.0]]) + 14 * dt * np.arange(9, -1, -1)
    request = ForecastRequest.from_arrays(
        d_hist,
        np.full((B, 10), 14.0),
        12.0,
        tl_phase=np.full((B, 25), int(Phase.Y)),
        tl_elapsed=np.tile(dt * np.arange(25), (B, 1)),
    )
    truth = np.zeros((B, 25))
    es = EvaluationSet("GY", None, np.arange(B), request, truth, truth, 5.0)
    median = ParticleMedian(Forecaster(), particles=5, seed=7)
    errors = point_errors({"CV": ConstantVelocity(), "mdn_All": median}, {"GY": es})
    assert set(errors["model"]) == {"CV", "mdn_All"}
    got = errors[(errors.model == "mdn_All") & (errors.variable == "position") & (errors.metric == "MAE")]
    for lo in (0, 2):
        fc = ParticleMedian(median.forecaster, particles=5, seed=7 + lo).most_probable(
            request.take(slice(lo, lo + 2)), horizon=5.0
        )
        want = METRICS["MAE"](fc.d[:, 0], truth[lo : lo + 2], fc.times)
        np.testing.assert_array_equal(got["value"].to_numpy()[lo : lo + 2], want)


@pytest.mark.slow
def test_csv_forecast_and_evaluation_run_without_sumo(tmp_path):
    """With every SUMO import failing (the ``sim`` extra not installed): every module but the simulator
    imports, a CSV loads, a trip is forecast, a small evaluation runs with its progress bars, and
    ``tlprob simulate`` refuses with one line."""
    done = python(
        WITHOUT_SUMO
        + f"""
import importlib, pkgutil
import tlprob
for info in pkgutil.walk_packages(tlprob.__path__, "tlprob."):
    if not info.name.startswith("tlprob.data.sumo."):
        importlib.import_module(info.name)
tracks, _ = tlprob.load_tracks({str(ROOT / "examples" / "trip.csv")!r})
signals = tlprob.load_signals({str(ROOT / "examples" / "signals.csv")!r})
forecaster = tlprob.Forecaster()
forecast = forecaster.forecast(forecaster.request_from_tracks(tracks, trip_id=12000071, t0=302.5), signals, horizon=8.0,
                               n_particles=200, seed=0)
assert 0 <= forecast.modes()["p_stop"].iloc[0] <= 1
from tlprob.evaluation import EvaluationConfig, run_evaluation, passstop_scores
config = EvaluationConfig(max_point_windows=20, prob_windows=10, particles=20, median_particles=10, idm_windows=50)
ev = run_evaluation(tlprob.default_corpus(), config=config, progress=True)
assert len(ev.probabilistic) and len(passstop_scores(ev.passstop))
print(sorted(m for m in sys.modules if m.partition(".")[0] in {SUMO!r}))
""",
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == "[]"
    bars = ("evaluating", "tracking test histories", "point forecasts", "to recalibrate on")
    for bar in bars + ("particle forecasts, scores", "pass/stop forecasts"):
        assert bar in done.stderr, bar
    done = python(
        WITHOUT_SUMO
        + f"""
from tlprob.cli import main
raise SystemExit(main(["simulate", "--out", {str(tmp_path / "corpus")!r}]))
""",
        tmp_path,
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr == "tlprob: error: SUMO is not installed: pip install 'tlprob[sim]'\n", done.stderr
    assert not (tmp_path / "corpus").exists()


ROLLOUT_KERNEL = """
import numpy as np
from tlprob.inference import fast
z = lambda: np.zeros(4, np.float32)
for _ in range(2):
    fast._advance(z(), z(), z(), np.float32(0.2), np.float32(20.0), z())
"""
TRACKING_KERNEL = """
from tlprob.tracking.models import censored_pseudo_measurement
for _ in range(2):
    censored_pseudo_measurement(0.2, 0.01, 0.005, 0.1)
"""


@pytest.mark.parametrize(
    "code, notice",
    [(ROLLOUT_KERNEL, "tlprob.inference.fast"), (TRACKING_KERNEL, "tlprob.tracking.models")],
    ids=["rollout", "tracking"],
)
def test_the_kernel_says_once_that_it_compiles_and_nothing_when_cached(tmp_path, code, notice):
    """On an empty numba cache (``NUMBA_CACHE_DIR``) the first kernel compiled logs the notice, once; the
    next process, on the cache it left, says nothing."""
    compiling = importlib.import_module(notice).COMPILING
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    cold = python(code, tmp_path, env)
    assert cold.returncode == 0 and cold.stderr == compiling + "\n", cold.stderr
    warm = python(code, tmp_path, env)
    assert warm.returncode == 0 and warm.stderr == "", warm.stderr
