"""The paper's ablation (Tables II and III, Fig. 7) and the baselines, on the test split.

Every model forecasts the same evaluation windows from causal histories (:mod:`inputs`); errors of
position (m) and velocity (m/s) against the noise-free truth are summarised per scenario with the
paper's MAE, TWAE and ADN. Scenario GYR uses the 15 s windows, the others 5 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from tlprob.data.windows import SCENARIOS, Windows
from tlprob.evaluation.metrics import METRICS
from tlprob.inference.forecaster import ForecastRequest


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


def evaluation_sets(tracks: pd.DataFrame, short: Windows, long: Windows, split: str = "test", stride: int = 5,
                    max_per_scenario: int | None = None, seed: int = 0) -> dict[str, EvaluationSet]:
    """One :class:`EvaluationSet` per scenario of ``split``: every ``stride``-th window (5 = one per second of
    each trip), at most ``max_per_scenario`` (a seeded subset)."""
    from tlprob.evaluation.inputs import causal_requests

    rng = np.random.default_rng(seed)
    out = {}
    for scenario in SCENARIOS:
        windows = long if scenario == "GYR" else short
        meta = windows.meta
        idx = np.flatnonzero(((meta["split"] == split) & (meta["scenario"] == scenario)).to_numpy())
        idx = idx[(meta["t0"].to_numpy()[idx] * 5).round().astype(int) % stride == 0] if stride > 1 else idx
        if max_per_scenario is not None and len(idx) > max_per_scenario:
            idx = np.sort(rng.choice(idx, max_per_scenario, replace=False))
        if len(idx) == 0:
            continue
        truth = windows.truth(idx)
        H = windows.history_steps
        out[scenario] = EvaluationSet(scenario, windows, idx, causal_requests(tracks, windows, idx), truth["d"][:, H:],
                                      truth["v"][:, H:], windows.horizon_steps * windows.spec.grid.dt)
    return out


def point_errors(models: dict, sets: dict[str, EvaluationSet]) -> pd.DataFrame:
    """Per window, model and scenario: MAE, TWAE, ADN of position and velocity (long format)."""
    rows = []
    for scenario, es in sets.items():
        for name, model in models.items():
            fc = model.most_probable(es.request, horizon=es.horizon)
            for var, truth in (("position", es.truth_d), ("velocity", es.truth_v)):
                pred = (fc.d if var == "position" else fc.v)[:, 0]
                for metric, fn in METRICS.items():
                    rows.append(pd.DataFrame({"scenario": scenario, "model": name, "variable": var, "metric": metric,
                                              "window": np.arange(len(truth)), "value": fn(pred, truth, fc.times)}))
    return pd.concat(rows, ignore_index=True)


def ablation_tables(errors: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """The paper's Tables II (position) and III (velocity): mean of each metric per scenario and model."""
    out = {}
    for var in ("position", "velocity"):
        t = errors[errors.variable == var].groupby(["scenario", "metric", "model"])["value"].mean().unstack(["metric", "model"])
        order = [s for s in SCENARIOS if s in t.index]
        out[var] = t.loc[order]
    return out
