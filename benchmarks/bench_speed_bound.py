"""The speed bound of the rollouts: the deterministic policies' point forecasts with and without it.

Run: ``.venv/bin/python benchmarks/bench_speed_bound.py`` (or ``make bench``); writes
``benchmarks/results/speed_bound.json``.

A policy read beyond the speeds of its training data extrapolates its actions; the rollouts therefore
never accelerate a vehicle past the policy's ``Normaliser.v_max`` (``tlprob.dynamics.kinematics``).
On the embedded corpus's test split (every window origin one second apart, causal histories) this
scores the four f_d per scenario with the shipped bound and with none (``v_max = inf``), in one run:
mean ADN of position (m) and the fastest forecast speed (m/s). Then free-road starts at green at
10-30 m/s, 15 s ahead: the speed each f_d reaches.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from tlprob import Forecaster, ForecastRequest, shipped_fingerprints
from tlprob.data import default_corpus, default_windows
from tlprob.evaluation import ablation_tables, evaluation_sets, point_errors
from tlprob.policy import VARIANTS


def unbounded(variant: str) -> Forecaster:
    """A forecaster of ``variant`` whose HV and FV policies have no speed bound."""
    forecaster = Forecaster(variant=variant)
    for head, v in (("det", variant), ("det", forecaster.fv_variant)):
        net = forecaster._net(head, v)
        net.normaliser = replace(net.normaliser, v_max=np.inf)
    return forecaster


def main() -> None:
    corpus = default_corpus()
    short, long = default_windows(corpus)
    sets = evaluation_sets(corpus.tracks, short, long, "test", stride=5)
    models = {f"{v} bounded": Forecaster(variant=v) for v in VARIANTS} | {
        f"{v} unbounded": unbounded(v) for v in VARIANTS
    }
    errors = point_errors(models, sets)
    adn = ablation_tables(errors)["position"]["ADN"]
    fastest = {}
    for scenario, es in sets.items():
        fastest[scenario] = {
            name: float(model.most_probable(es.request, horizon=es.horizon).v.max()) for name, model in models.items()
        }
    free = {}
    dt, H, F = 0.2, 10, 75
    for v0 in (10.0, 15.0, 19.0, 20.0, 22.0, 25.0, 30.0):
        request = ForecastRequest.from_arrays(
            250.0 + v0 * dt * np.arange(H - 1, -1, -1),
            np.full(H, v0),
            12.0,
            tl_phase=np.zeros((1, F), np.int64),
            tl_elapsed=10.0 + dt * np.arange(F)[None],
        )
        free[f"{v0:g}"] = {
            name: float(model.most_probable(request, horizon=15.0).v[0, 0, -1]) for name, model in models.items()
        }
    v_max = Forecaster()._net("det", "All").normaliser.v_max
    result = {
        "v_max_m_s": v_max,
        "windows": {s: len(es.index) for s, es in sets.items()},
        "adn_position_m": json.loads(adn.to_json(orient="index")),
        "fastest_forecast_speed_m_s": fastest,
        "free_road_speed_after_15_s_m_s": free,
    }
    out = Path(__file__).parent / "results" / "speed_bound.json"
    result["shipped"] = shipped_fingerprints()
    out.write_text(json.dumps(result, indent=2))
    print(adn.round(3).to_string())
    print(json.dumps(free, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
