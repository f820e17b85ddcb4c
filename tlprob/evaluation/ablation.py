"""The paper's ablation (Tables II and III, Fig. 7) and the baselines, on the test split.

Every model forecasts the same evaluation windows from causal histories (:mod:`inputs`); errors of
position (m) and velocity (m/s) against the noise-free truth are summarised per scenario with the
paper's MAE, TWAE and ADN. Scenario GYR uses the 15 s windows, the others 5 s.

Beside the paper's deterministic policies (f_d, named by their variant) the probabilistic ones give
a point forecast too: :class:`ParticleMedian`, the per-step median of their particles (named
``mdn_<variant>``). Where the future is bimodal (a yellow: stop or pass) the MSE-trained f_d learns
the mean action, whose rollout is a hedge that neither stops nor passes; the median follows the
more likely mode.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from tlprob.data.windows import SCENARIOS, Windows
from tlprob.distributed import Runner
from tlprob.evaluation.metrics import METRICS
from tlprob.inference.request import ForecastRequest, submit_requests, with_window_signal
from tlprob.tracking import TrackerParams


@dataclass
class EvaluationSet:
    """Evaluation windows of one scenario: the requests, the truth and the horizon.

    Attributes:
        scenario: the label (G, R, GY, YR, RG, GYR).
        windows, index: where the windows come from.
        request: causal forecast requests.
        truth_d, truth_v: (B, F) noise-free future, m and m/s.
        horizon: seconds.
    """

    scenario: str
    windows: Windows
    index: np.ndarray
    request: ForecastRequest
    truth_d: np.ndarray
    truth_v: np.ndarray
    horizon: float


def submit_evaluation_sets(
    tracks: pd.DataFrame,
    short: Windows,
    long: Windows,
    split: str | tuple[str, ...] = "test",
    stride: int = 5,
    max_per_scenario: int | None = None,
    seed: int = 0,
    tracker: TrackerParams = TrackerParams(),
    runner: Runner | None = None,
) -> dict:
    """Submit the tracking of :func:`evaluation_sets` on ``runner`` (default: serially); returns what
    :func:`gather_evaluation_sets` turns into the sets. ``split``: one split's name, or several."""
    runner = runner or Runner(progress=False)
    rng = np.random.default_rng(seed)
    pending = {}
    for scenario in SCENARIOS:
        windows = long if scenario == "GYR" else short
        meta = windows.meta
        idx = np.flatnonzero((meta["split"].isin(np.atleast_1d(split)) & (meta["scenario"] == scenario)).to_numpy())
        idx = windows.every_nth_origin(idx, stride)
        if max_per_scenario is not None and len(idx) > max_per_scenario:
            idx = np.sort(rng.choice(idx, max_per_scenario, replace=False))
        if len(idx) == 0:
            continue
        at = meta.iloc[idx]
        handles, sizes = submit_requests(
            tracks, at["trip_id"].to_numpy(), at["t0"].to_numpy(), windows.spec.grid, tracker, 10.0, runner,
            f"tracking {'+'.join(np.atleast_1d(split))} {scenario} histories",
        )  # fmt: skip
        pending[scenario] = (windows, idx, handles, sizes)
    return pending


def gather_evaluation_sets(pending: dict, runner: Runner | None = None, desc: str = "tracking histories") -> dict:
    """The :class:`EvaluationSet` per scenario of chunks submitted by :func:`submit_evaluation_sets`."""
    runner = runner or Runner(progress=False)
    flat = [h for _, _, handles, _ in pending.values() for h in handles]
    parts = iter(runner.gather(flat, desc, [n for *_, sizes in pending.values() for n in sizes], "request"))
    runner.release(flat)
    out = {}
    for scenario, (windows, idx, handles, _) in pending.items():
        request = ForecastRequest.concat([next(parts) for _ in handles])
        truth = windows.truth(idx)
        H = windows.history_steps
        out[scenario] = EvaluationSet(
            scenario,
            windows,
            idx,
            with_window_signal(request, windows, idx),
            truth["d"][:, H:],
            truth["v"][:, H:],
            windows.horizon_steps * windows.spec.grid.dt,
        )
    return out


def evaluation_sets(
    tracks: pd.DataFrame,
    short: Windows,
    long: Windows,
    split: str = "test",
    stride: int = 5,
    max_per_scenario: int | None = None,
    seed: int = 0,
    tracker: TrackerParams = TrackerParams(),
    runner: Runner | None = None,
) -> dict[str, EvaluationSet]:
    """One :class:`EvaluationSet` per scenario of ``split``: every ``stride``-th window (5 = one per second of
    each trip), at most ``max_per_scenario`` (a seeded subset); the requests tracked causally
    (:mod:`~tlprob.inference.request`) with ``tracker`` (default: the defaults), in chunks run by ``runner``
    (default: serially)."""
    pending = submit_evaluation_sets(tracks, short, long, split, stride, max_per_scenario, seed, tracker, runner)
    return gather_evaluation_sets(pending, runner)


@dataclass
class ParticleMedian:
    """Point forecasts from a probabilistic policy: the per-step median of ``particles`` particles of
    ``forecaster.forecast`` (d in m, v in m/s, a in m/s²), behind the ``most_probable`` interface of
    the other point forecasts. The vehicles are forecast ``chunk`` at a time (vehicle ``i`` with seed
    ``seed`` plus the start of its chunk)."""

    forecaster: object
    particles: int = 100
    seed: int = 0
    chunk: int = 500

    def most_probable(self, request: ForecastRequest, signals=None, horizon: float = 5.0):
        """The median forecast of every vehicle of ``request``, a :class:`Forecast` with one particle."""
        parts = []
        for lo in range(0, request.batch, self.chunk):
            f = self.forecaster.forecast(
                request.take(slice(lo, lo + self.chunk)),
                signals,
                horizon=horizon,
                n_particles=self.particles,
                seed=self.seed + lo,
            )
            med = {k: np.median(getattr(f, k), axis=1, keepdims=True) for k in ("d", "v", "a")}
            parts.append(
                replace(
                    f, **med, tl_phase=f.tl_phase if f.tl_phase.ndim == 2 else f.tl_phase[:, 0], fv_d=None, fv_v=None
                )
            )
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])
        return replace(
            parts[0],
            **{k: cat(k) for k in ("d", "v", "a", "d0", "v0", "tl_phase", "signal_status")},
            meta=parts[0].meta | {"point_forecast": f"median of {self.particles} particles"},
        )


#: Windows per chunk of :func:`point_errors`.
POINT_CHUNK = 500


def _point_chunk(model, request: ForecastRequest, truth_d, truth_v, horizon: float, forecaster=None, seed=0) -> dict:
    """MAE, TWAE, ADN per window of ``model``'s point forecasts of ``request``: {(variable, metric): (B,)}.
    For a :class:`ParticleMedian`, ``forecaster`` and ``seed`` are its own for this chunk."""
    if forecaster is not None:
        model = replace(model, forecaster=forecaster, seed=seed)
    fc = model.most_probable(request, horizon=horizon)
    out = {}
    for var, truth in (("position", truth_d), ("velocity", truth_v)):
        pred = (fc.d if var == "position" else fc.v)[:, 0]
        for metric, fn in METRICS.items():
            out[(var, metric)] = fn(pred, truth, fc.times)
    return out


def submit_point_errors(models: dict, sets: dict[str, EvaluationSet], runner: Runner | None = None) -> dict:
    """Submit the point forecasts of :func:`point_errors` on ``runner`` (default: serially); returns what
    :func:`gather_point_errors` turns into the errors: {(scenario, model name): (chunk handles, windows per
    chunk)}."""
    runner = runner or Runner(progress=False)
    pending = {}
    for scenario, es in sets.items():
        for name, model in models.items():
            median = isinstance(model, ParticleMedian)
            shared = runner.share(model.forecaster if median else model)
            handles, sizes = [], []
            for lo in range(0, len(es.index), POINT_CHUNK):
                part = slice(lo, lo + POINT_CHUNK)
                extra = {"forecaster": shared, "seed": model.seed + lo} if median else {}
                handles.append(
                    runner.submit(
                        _point_chunk,
                        replace(model, forecaster=None) if median else shared,
                        es.request.take(part),
                        es.truth_d[part],
                        es.truth_v[part],
                        es.horizon,
                        label=f"point forecasts of {name}, {scenario} windows {lo}+",
                        **extra,
                    )
                )
                sizes.append(len(es.truth_d[part]))
            pending[(scenario, name)] = (handles, sizes)
    return pending


def gather_point_errors(pending: dict, runner: Runner | None = None) -> pd.DataFrame:
    """The errors of :func:`point_errors` from chunks submitted by :func:`submit_point_errors`, in the
    order of ``pending``'s keys."""
    runner = runner or Runner(progress=False)
    flat = [h for handles, _ in pending.values() for h in handles]
    sizes = [n for _, chunk_sizes in pending.values() for n in chunk_sizes]
    results = iter(runner.gather(flat, "point forecasts", sizes, "window"))
    runner.release(flat)
    rows = []
    for (scenario, name), (handles, _) in pending.items():
        chunks = [next(results) for _ in handles]
        for var, metric in chunks[0]:
            values = np.concatenate([c[(var, metric)] for c in chunks])
            rows.append(
                pd.DataFrame(
                    {
                        "scenario": scenario,
                        "model": name,
                        "variable": var,
                        "metric": metric,
                        "window": np.arange(len(values)),
                        "value": values,
                    }
                )
            )
    return pd.concat(rows, ignore_index=True)


def point_errors(models: dict, sets: dict[str, EvaluationSet], runner: Runner | None = None) -> pd.DataFrame:
    """Per window, model and scenario: MAE, TWAE, ADN of position and velocity (long format).

    Each model forecasts each scenario's windows :data:`POINT_CHUNK` at a time, a chunk each on
    ``runner`` (default: serially, no progress bar); a :class:`ParticleMedian` forecasts a chunk with its
    seed plus the chunk's first window.
    """
    runner = runner or Runner(progress=False)
    return gather_point_errors(submit_point_errors(models, sets, runner), runner)


def ablation_tables(errors: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """The paper's Tables II (position) and III (velocity): mean of each metric per scenario and model."""
    out = {}
    for var in ("position", "velocity"):
        t = (
            errors[errors.variable == var]
            .groupby(["scenario", "metric", "model"])["value"]
            .mean()
            .unstack(["metric", "model"])
        )
        order = [s for s in SCENARIOS if s in t.index]
        out[var] = t.loc[order]
    return out
