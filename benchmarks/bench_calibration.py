"""Calibrated forecasts from the API against raw ones, on windows neither the policies nor the calibration saw.

Run: ``make runs/calibration/meta.json`` once (192 runs, seed 7), then
``.venv/bin/python benchmarks/bench_calibration.py`` (or ``make bench``); writes
``benchmarks/results/calibration.json``.

The shipped calibration (``make calibration``) is fitted on the training split of ``runs/calibration``;
this scores the test split (other runs, other vehicles). For each MDN variant, ``--windows`` causal
windows per scenario are forecast through :meth:`tlprob.Forecaster.forecast` twice, with the same seed:
``calibrated=False`` (raw) and the default (calibrated). Scored per horizon step: the hits of
:meth:`tlprob.inference.forecast.Forecast.interval` at 50/80/90/95 % for ``d`` and ``v``, pooled over
the 5 s scenarios and for GYR (15 s), and the CRPS. Then P(stop) at the test split's yellow-onset
events (within 6 s of the line): Brier and ECE of ``Forecast.modes``' ``p_stop_bound`` of the raw and of
the calibrated forecast (whose intents are drawn from the Platt-scaled decision prior), with the same seed.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tlprob import Forecaster, load_corpus, shipped_fingerprints
from tlprob.data import default_windows
from tlprob.distributed import runner
from tlprob.evaluation import (
    LEVELS,
    RECALIBRATION_GROUPS,
    EvaluationConfig,
    brier,
    crps,
    evaluation_sets,
    event_probabilities,
    expected_calibration_error,
)
from tlprob.policy import VARIANTS

CHUNK = 40


def _scores(forecaster: Forecaster, request, truth_d, truth_v, horizon: float, particles: int, seed: int) -> dict:
    """Per stage (raw, calibrated): interval hits (B, F) per variable and level, and CRPS (B, F) per variable."""
    out = {}
    truth = {"d": truth_d, "v": truth_v}
    for stage, calibrated in (("raw", False), ("calibrated", True)):
        fc = forecaster.forecast(request, horizon=horizon, n_particles=particles, seed=seed, calibrated=calibrated)
        out[stage] = {f"crps_{var}": crps(getattr(fc, var), truth[var]) for var in ("d", "v")}
        for var in ("d", "v"):
            for level in LEVELS:
                lo, hi = np.moveaxis(fc.interval(level, var), -1, 0)
                out[stage][f"cover_{var}_{level}"] = (truth[var] >= lo) & (truth[var] <= hi)
    return out


def submit_chunks(r, fn, forecaster, sets: dict, particles: int, seed: int, label: str) -> dict:
    """Submit ``fn(forecaster, request, truth_d, truth_v, horizon, particles, seed + first window)`` on
    :data:`CHUNK` windows at a time of each evaluation set; returns {scenario: handles}."""
    return {
        s: [
            r.submit(
                fn,
                forecaster,
                es.request.take(slice(lo, lo + CHUNK)),
                es.truth_d[lo : lo + CHUNK],
                es.truth_v[lo : lo + CHUNK],
                es.horizon,
                particles,
                seed + lo,
                label=f"{label} {s} windows {lo}+",
            )
            for lo in range(0, len(es.index), CHUNK)
        ]
        for s, es in sets.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--calibration-corpus", default="runs/calibration")
    parser.add_argument("--windows", type=int, default=300, help="test windows per scenario and variant")
    parser.add_argument("--particles", type=int, default=200)
    args = parser.parse_args()
    started = time.perf_counter()
    corpus = load_corpus(args.calibration_corpus)
    short, long = default_windows(corpus)
    config = EvaluationConfig(prob_windows=args.windows, particles=args.particles, seed=11)
    result = {
        "corpus": args.calibration_corpus,
        "windows_per_scenario": args.windows,
        "particles": args.particles,
        "levels": list(LEVELS),
        "calibration": Forecaster().calibration.summary(),
        "variants": {},
    }
    with runner("local", 2) as r:
        sets = evaluation_sets(corpus.tracks, short, long, "test", config.stride, args.windows, config.seed, runner=r)
        result["windows"] = {s: len(es.index) for s, es in sets.items()}
        handles = {}
        for variant in VARIANTS:
            shared = r.share(Forecaster(variant=variant))
            for s, hs in submit_chunks(r, _scores, shared, sets, args.particles, config.seed, f"mdn_{variant}").items():
                handles[(variant, s)] = hs
        keys = list(handles)
        flat = [h for k in keys for h in handles[k]]
        sizes = [min(CHUNK, len(sets[s].index) - lo) for v, s in keys for lo in range(0, len(sets[s].index), CHUNK)]
        done = iter(r.gather(flat, "raw and calibrated forecasts", sizes, "window"))
        chunks = {k: [next(done) for _ in handles[k]] for k in keys}
        table = event_probabilities(corpus, short, Forecaster(), config, ("test",), r)
        calibrated = event_probabilities(corpus, short, Forecaster(), config, ("test",), r, calibrated=True)
    for variant in VARIANTS:
        per_horizon = {}
        for group, horizon in zip(RECALIBRATION_GROUPS, ("5 s", "15 s")):
            parts = [c for s in group if (variant, s) in chunks for c in chunks[(variant, s)]]
            if not parts:
                continue
            entry = {}
            for stage in ("raw", "calibrated"):
                cat = lambda key: np.concatenate([p[stage][key] for p in parts])
                cover = {}
                for var in ("d", "v"):
                    for level in LEVELS:
                        by_step = cat(f"cover_{var}_{level}").mean(0)
                        cover[f"{var} {int(level * 100)}%"] = {
                            "at_end": float(by_step[-1]),
                            "worst_abs_deviation": float(np.abs(by_step - level).max()),
                            "by_step": by_step.round(4).tolist(),
                        }
                entry[stage] = {
                    "coverage": cover,
                    "crps_d": float(cat("crps_d").mean()),
                    "crps_v": float(cat("crps_v").mean()),
                }
            entry["windows"] = int(sum(len(p["raw"]["crps_d"]) for p in parts))
            per_horizon[horizon] = entry
        result["variants"][variant] = per_horizon
    test = table[table.split == "test"]
    applied = test["decision_applied"].to_numpy(bool)
    p_raw = test["p_model"].to_numpy(float)
    p_cal = calibrated.loc[calibrated.split == "test", "p_model"].to_numpy(float)
    y = test["stop"].to_numpy(float)
    result["passstop"] = {
        "events": len(test),
        "stops": int(y.sum()),
        "decision_applied": int(applied.sum()),
        "raw": {"brier": brier(p_raw, y), "ece": expected_calibration_error(p_raw, y)},
        "calibrated": {"brier": brier(p_cal, y), "ece": expected_calibration_error(p_cal, y)},
    }
    result["seconds"] = time.perf_counter() - started
    for variant, h in result["variants"].items():
        for horizon, e in h.items():
            line = "  ".join(
                f"{k} {e['raw']['coverage'][k]['at_end']:.3f}->{e['calibrated']['coverage'][k]['at_end']:.3f}"
                for k in ("d 90%", "v 90%")
            )
            print(f"mdn_{variant} {horizon} ({e['windows']} windows): {line}")
    print(json.dumps(result["passstop"], indent=1))
    out = Path(__file__).parent / "results" / "calibration.json"
    result["shipped"] = shipped_fingerprints()
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out} in {result['seconds']:.0f} s")


if __name__ == "__main__":
    main()
