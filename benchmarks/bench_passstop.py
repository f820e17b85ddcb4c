"""Pass/stop at yellow onset on the independent calibration corpus: the shipped forecaster against the
logistic dilemma-zone model, before and after Platt scaling.

Run: ``make runs/calibration/meta.json`` once (192 runs, seed 7, about 8 min), then
``.venv/bin/python benchmarks/bench_passstop.py [--calibration-corpus runs/calibration]`` (or ``make
bench``); writes ``benchmarks/results/passstop.json``.

This is the pass/stop stage of ``tlprob report --calibration-corpus runs/calibration`` alone: P(stop)
of every yellow-onset event within 6 s of the line, the logistic fitted on the training splits,
Platt scaling on the calibration corpus's training split, scored on its test split (and on the
embedded corpus's), with what was scored and dropped.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tlprob import shipped_fingerprints
from tlprob.data import default_corpus, default_windows, load_corpus
from tlprob.evaluation import EvaluationConfig, pass_stop, passstop_counts, passstop_scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--calibration-corpus", default="runs/calibration")
    args = parser.parse_args()
    corpus, calibration = default_corpus(), load_corpus(args.calibration_corpus)
    config = EvaluationConfig()
    started = time.perf_counter()
    table = pass_stop(corpus, default_windows(corpus)[0], None, config, calibration, default_windows(calibration)[0])
    result = {
        "config": config.to_dict(),
        "calibration_corpus": calibration.meta.get("spec", {}).get("seed"),
        "seconds": time.perf_counter() - started,
        "splits": {},
    }
    for split in ("test", "calibration test"):
        scores = passstop_scores(table, split)
        result["splits"][split] = {
            "scores": json.loads(scores.to_json(orient="index")),
            "counts": passstop_counts(table, split),
        }
        print(f"\n{split}:\n{scores.round(4).to_string()}\n{result['splits'][split]['counts']}")
    out = Path(__file__).parent / "results" / "passstop.json"
    result["shipped"] = shipped_fingerprints()
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
