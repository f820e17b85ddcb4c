"""The shipped models at an intersection of other settings: the out-of-distribution score, and calibration.

Run: ``.venv/bin/python benchmarks/bench_shift.py`` (or ``make bench``); writes
``benchmarks/results/shift.json``. It simulates the shifted corpus into ``runs/shifted`` once: ``--runs``
runs of their own seed at four sites of the family's fast, long-signal corner (:func:`shifted_spec`:
every site at 70 km/h, the family's fastest limit, cycles of 130-160 s and yellows timed for the
85th-percentile speed), where the embedded corpus has few windows.

1. **Out-of-distribution score.** On causal 5 s windows of the embedded corpus's test split (the
   training distribution) and of the shifted corpus: the distribution of :attr:`Forecast.ood_score`,
   the share flagged, and its rank correlation (Spearman) with the 5 s position error of the MDN median
   (mdn_All, raw particles).
2. **Calibration where the settings differ.** On the shifted corpus's test split: the coverage of
   mdn_All's intervals raw, with the shipped calibration (fitted on the training settings), and with a
   calibration fitted by :func:`tlprob.evaluation.calibrate.fit_calibration` on the shifted corpus's
   training split (other runs and vehicles).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import bench_calibration
import cloudpickle
import numpy as np
from bench_calibration import _scores, submit_chunks
from scipy.stats import spearmanr

from tlprob import Forecaster, default_corpus, load_corpus, shipped_fingerprints
from tlprob.data import SPLIT_SEED, assign_splits, default_windows
from tlprob.distributed import runner
from tlprob.evaluation import (
    LEVELS,
    RECALIBRATION_GROUPS,
    EvaluationConfig,
    evaluation_sets,
    fit_calibration,
    write_calibrated_models,
)
from tlprob.policy import OOD_THRESHOLD

cloudpickle.register_pickle_by_value(bench_calibration)  # the workers cannot import a benchmark script


def shifted_spec(runs: int, seed: int):
    """The shifted corpus's :class:`~tlprob.data.sumo.CorpusSpec`."""
    from tlprob.data.sumo import CorpusSpec, FamilySpec

    family = FamilySpec(speed_limits_kmh=(70.0,), cycles=(130.0, 145.0, 160.0), yellow_speeds=("p85",))
    return CorpusSpec(seed=seed, n_runs=runs, n_sites=min(runs, 4), family=family)


def _ood_chunk(forecaster, request, truth_d, truth_v, horizon: float, particles: int, seed: int):
    """OOD score (B,) and the position error (B,) at ``horizon`` of the raw particles' median."""
    fc = forecaster.forecast(request, horizon=horizon, n_particles=particles, seed=seed, calibrated=False)
    return fc.ood_score, np.abs(np.median(fc.d[:, :, -1], axis=1) - truth_d[:, -1])


def _windows(corpus, split, n: int, seed: int, r) -> dict:
    short, long = default_windows(corpus)
    return evaluation_sets(corpus.tracks, short, long, split, 5, n, seed, runner=r)


def _coverage(chunks: dict, stage: str) -> dict:
    """{horizon: {"d 90%": coverage at the end, ...}} of :func:`_scores` chunks {scenario: [chunk]}."""
    out = {}
    for group, horizon in zip(RECALIBRATION_GROUPS, ("5 s", "15 s")):
        parts = [c for s in group for c in chunks.get(s, [])]
        if parts:
            out[horizon] = {
                f"{var} {int(level * 100)}%": float(
                    np.concatenate([p[stage][f"cover_{var}_{level}"] for p in parts])[:, -1].mean()
                )
                for var in ("d", "v")
                for level in LEVELS
            } | {"windows": int(sum(len(p[stage]["crps_d"]) for p in parts))}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--corpus", default="runs/shifted")
    parser.add_argument("--runs", type=int, default=48)
    parser.add_argument("--seed", type=int, default=31)
    parser.add_argument("--windows", type=int, default=300, help="windows per scenario")
    parser.add_argument("--particles", type=int, default=200)
    args = parser.parse_args()
    started = time.perf_counter()
    path = Path(args.corpus)
    with runner("local", 2) as r:
        if not (path / "meta.json").is_file():
            from tlprob.data.sumo import generate_corpus

            generate_corpus(shifted_spec(args.runs, args.seed), r).save(path)
        shifted = load_corpus(path)
        split = shifted.tracks["trip_id"].map(assign_splits(shifted.tracks, seed=SPLIT_SEED))
        result = {
            "corpus": args.corpus,
            "spec": shifted.meta["spec"],
            "sites": shifted.meta["sites"],
            "splits": {  # what the recalibration is fitted on (train) and scored on (test)
                name: {"runs": int(rows["run_id"].nunique()), "mean_speed": float(rows["v"].mean())}
                for name, rows in shifted.tracks.groupby(split.to_numpy())
            },
            "windows_per_scenario": args.windows,
            "particles": args.particles,
            "ood_threshold": OOD_THRESHOLD,
        }
        # 1. the OOD score on the training distribution and on the shifted corpus
        sets = {
            "embedded test split": _windows(default_corpus(), "test", args.windows, 0, r),
            "shifted corpus": _windows(shifted, ("train", "val", "test"), args.windows, 0, r),
        }
        forecaster = r.share(Forecaster())
        ood_handles = {
            name: [
                h
                for s, hs in submit_chunks(
                    r, _ood_chunk, forecaster, {s: e for s, e in windows.items() if s != "GYR"}, args.particles, 0, name
                ).items()
                for h in hs
            ]
            for name, windows in sets.items()
        }
        result["ood"] = {}
        for name, handles in ood_handles.items():
            parts = r.gather(handles, f"OOD scores, {name}", None, "chunk")
            score = np.concatenate([p[0] for p in parts])
            error = np.concatenate([p[1] for p in parts])
            flagged = score >= OOD_THRESHOLD
            rho = spearmanr(score, error, nan_policy="omit")
            result["ood"][name] = {
                "windows": len(score),
                "score_quantiles": dict(zip(("10%", "50%", "90%"), np.nanquantile(score, [0.1, 0.5, 0.9]).tolist())),
                "flagged_share": float(flagged.mean()),
                "spearman_score_error": float(rho.statistic),
                "spearman_p": float(rho.pvalue),
                "error_median_flagged": float(np.median(error[flagged])) if flagged.any() else None,
                "error_median_unflagged": float(np.median(error[~flagged])) if (~flagged).any() else None,
            }
        # 2. calibration on the shifted corpus: raw, the shipped one, one fitted on its training split
        test = _windows(shifted, "test", args.windows, 1, r)
        config = EvaluationConfig(prob_windows=args.windows, particles=args.particles, seed=5)
        own = fit_calibration(
            shifted, splits=("train",), config=config, variants=("All",), source=args.corpus, runner=r
        )
        with tempfile.TemporaryDirectory() as tmp:
            write_calibrated_models(own, None, tmp)
            stages = {}
            for name, models in (("shipped", None), ("refit on the shifted training split", tmp)):
                fc = r.share(Forecaster(models))
                handles = submit_chunks(r, _scores, fc, test, args.particles, 0, name)
                flat = [h for hs in handles.values() for h in hs]
                done = iter(r.gather(flat, f"coverage, {name}", None, "chunk"))
                stages[name] = {s: [next(done) for _ in hs] for s, hs in handles.items()}
        result["coverage"] = {
            "raw": _coverage(stages["shipped"], "raw"),
            "shipped calibration": _coverage(stages["shipped"], "calibrated"),
            "refit calibration": _coverage(stages["refit on the shifted training split"], "calibrated"),
        }
        result["refit"] = own["All"].summary()
    result["seconds"] = time.perf_counter() - started
    print(json.dumps({k: result[k] for k in ("ood", "coverage")}, indent=1))
    out = Path(__file__).parent / "results" / "shift.json"
    result["shipped"] = shipped_fingerprints()
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out} in {result['seconds']:.0f} s")


if __name__ == "__main__":
    main()
