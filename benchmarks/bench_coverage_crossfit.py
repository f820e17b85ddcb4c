"""Is the 15 s (GYR) coverage error of the recalibrated forecasts on a test split sampling noise?

The evaluation fits the recalibration on the calibration corpus's training split and scores its
test split: about 30 runs, whose windows come in a few hundred signal cycles that move together.
Here the whole corpus is cut into ``--folds`` folds of runs; the recalibration
(:class:`tlprob.evaluation.calibration.Recalibrator`) is fitted on the other folds and scored on
each fold, which is then one test split of the evaluation's size. Per fold and level: the largest
``|coverage - nominal|`` over the 75 horizon steps. Beside it, the same statistic for a sample of
the fold's size drawn from all folds' scored windows by resampling whole signal cycles (run, signal
group and yellow onset) -- the spread a test split of that size shows by chance alone when every
fold is the same. (The coverage pooled over all folds is close to nominal by construction -- every
window is scored against margins from the others -- so it is reported but proves little.)

Run: ``.venv/bin/python benchmarks/bench_coverage_crossfit.py [--corpus runs/calibration]``
(``make runs/calibration/meta.json`` simulates the corpus; about 4 min on 2 cores). Writes
``benchmarks/results/coverage_crossfit.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from tlprob import shipped_fingerprints
from tlprob.data import Phase, default_windows, load_corpus
from tlprob.evaluation import LEVELS, Recalibrator, causal_requests
from tlprob.inference import Forecaster


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--corpus", default="runs/calibration")
    parser.add_argument("--windows", type=int, default=6000, help="GYR windows over the whole corpus (a seeded subset)")
    parser.add_argument("--particles", type=int, default=200, help="particles per window (the evaluation's default)")
    parser.add_argument("--folds", type=int, default=6)
    parser.add_argument("--boot", type=int, default=1000, help="cluster-bootstrap resamples")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    started = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    corpus = load_corpus(args.corpus)
    _, long = default_windows(corpus)
    idx = long.every_nth_origin(np.flatnonzero((long.meta["scenario"] == "GYR").to_numpy()), 5)
    idx = np.sort(rng.choice(idx, min(args.windows, len(idx)), replace=False))
    meta = long.meta.iloc[idx].reset_index(drop=True)
    H = long.history_steps
    truth = long.truth(idx)
    truth = {"d": truth["d"][:, H:], "v": truth["v"][:, H:]}
    phase = long.take(["tl_phase"], idx)["tl_phase"][:, H - 1 :]
    onset = meta["t0"].to_numpy() + long.spec.grid.dt * (phase == int(Phase.Y)).argmax(1)
    cycle = np.unique(
        np.column_stack(
            [meta["run_id"].to_numpy(), meta["signal_group"].astype("category").cat.codes, np.round(onset)]
        ),
        axis=0,
        return_inverse=True,
    )[1].ravel()
    request = causal_requests(corpus.tracks, long, idx)
    forecaster = Forecaster()
    d, v = [], []
    for lo in tqdm(range(0, len(idx), 40), desc="GYR forecasts", unit="batch"):
        fc = forecaster.forecast(
            request.take(slice(lo, lo + 40)), horizon=15.0, n_particles=args.particles, seed=args.seed + lo
        )
        d.append(fc.d)
        v.append(fc.v)
    samples = {"d": np.concatenate(d), "v": np.concatenate(v)}
    runs = np.unique(meta["run_id"])
    fold_of_run = dict(zip(rng.permutation(runs), np.arange(len(runs)) % args.folds))
    fold = meta["run_id"].map(fold_of_run).to_numpy()
    hits = {(var, level): np.zeros_like(truth[var], dtype=bool) for var in ("d", "v") for level in LEVELS}
    for k in range(args.folds):
        fit, held = fold != k, fold == k
        for var in ("d", "v"):
            recal = Recalibrator.fit(samples[var][fit], truth[var][fit])
            for level in LEVELS:
                lo_, hi_ = recal.interval(samples[var][held], level)
                hits[(var, level)][held] = (truth[var][held] >= lo_) & (truth[var][held] <= hi_)
    out = {
        "corpus": args.corpus,
        "windows": len(idx),
        "runs": len(runs),
        "signal_cycles": int(cycle.max() + 1),
        "particles": args.particles,
        "folds": args.folds,
        "levels": {},
    }
    members = [np.flatnonzero(cycle == c) for c in range(cycle.max() + 1)]
    per_fold_cycles = int(round(len(members) / args.folds))
    for (var, level), h in hits.items():
        pooled = h.mean(0)
        fold_worst = [float(np.abs(h[fold == k].mean(0) - level).max()) for k in range(args.folds)]
        chance = []
        for _ in range(args.boot):  # a fold-sized sample of cycles, scored against the pooled coverage
            pick = np.concatenate([members[i] for i in rng.integers(0, len(members), per_fold_cycles)])
            chance.append(float(np.abs(h[pick].mean(0) - pooled).max()))
        out["levels"][f"{var} {level:.0%}"] = {
            "pooled_worst_abs_deviation": round(float(np.abs(pooled - level).max()), 4),
            "fold_worst_abs_deviation": [round(x, 4) for x in fold_worst],
            "chance_worst_abs_deviation_median": round(float(np.median(chance)), 4),
            "chance_worst_abs_deviation_90pct": round(float(np.quantile(chance, 0.9)), 4),
            "chance_share_within_0.03": round(float(np.mean(np.array(chance) <= 0.03)), 3),
        }
    np.savez_compressed(
        Path(args.corpus) / "crossfit_hits.npz",
        fold=fold,
        cycle=cycle,
        **{f"{var}_{level}": h for (var, level), h in hits.items()},
    )
    out["seconds"] = round(time.perf_counter() - started, 1)
    path = Path(__file__).parent / "results" / "coverage_crossfit.json"
    out["shipped"] = shipped_fingerprints()
    path.write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
