"""The policies on the test split: one-step NLL and MSE per variant and scenario (every step of each
window, teacher-forced: :func:`tlprob.inference.scoring.one_step_scores`), multimodality in the
dilemma zone, and training time. Writes ``benchmarks/results/policy.json``.

Run: ``.venv/bin/python benchmarks/bench_policy.py [--models DIR]`` (default: the shipped models).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from tlprob import shipped_fingerprints
from tlprob.data import WindowSpec, default_corpus, default_windows
from tlprob.inference import dilemma_mixtures, one_step_table
from tlprob.policy import VARIANTS, default_models_dir, load_policy
from tlprob.tracking import track


def tl_aware_wins(score, head: str, scenarios=("R", "GY", "YR", "RG", "GYR")) -> dict:
    """Per scenario (lower score is better): does the better TL-aware variant (All, NoFV) beat the better
    non-TL one (NoTL, NoFVTL) -- ``best`` -- and do both TL-aware variants beat both non-TL ones -- ``both``."""
    aware, blind = score[[f"{head}_All", f"{head}_NoFV"]], score[[f"{head}_NoTL", f"{head}_NoFVTL"]]
    return {
        s: {
            "best": bool(aware.loc[s].min() < blind.loc[s].min()),
            "both": bool(aware.loc[s].max() < blind.loc[s].min()),
        }
        for s in scenarios
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--models", default=str(default_models_dir()))
    args = parser.parse_args()
    torch.set_num_threads(2)
    tracked, _ = track(default_corpus(), progress=False)
    short, long = default_windows(tracked, WindowSpec(source="tracked"))
    models, meta = {}, {}
    for head in ("det", "mdn"):
        for variant in VARIANTS:
            net, m = load_policy(Path(args.models) / f"{head}_{variant}")
            models[f"{head}_{variant}"], meta[f"{head}_{variant}"] = net, m
    table = one_step_table(models, short, long)
    nll = table["nll"][[f"mdn_{v}" for v in VARIANTS]]
    mse = table["mse"][[f"det_{v}" for v in VARIANTS]]
    mse_mdn = table["mse"][[f"mdn_{v}" for v in VARIANTS]]  # of the MDN's mean action, for comparison
    checks = {"nll_mdn": tl_aware_wins(nll, "mdn"), "mse_det": tl_aware_wins(mse, "det")}
    out = {
        "one_step_nll_mdn": nll.round(4).to_dict(orient="index"),
        "one_step_mse_det": mse.round(4).to_dict(orient="index"),
        "one_step_mse_mdn_mean": mse_mdn.round(4).to_dict(orient="index"),
        "windows": table["n"].iloc[:, 0].astype(int).to_dict()
        if table["n"].ndim > 1
        else table["n"].astype(int).to_dict(),
        "tl_aware_beats_non_tl": checks,
        "dilemma_mdn_All": dilemma_mixtures(models["mdn_All"], short),
        "dilemma_mdn_NoFV": dilemma_mixtures(models["mdn_NoFV"], short),
        "training_seconds": {k: round(sum(h["seconds"] for h in m["metrics"]["history"]), 1) for k, m in meta.items()},
        "epochs": {k: m["metrics"]["epochs_run"] for k, m in meta.items()},
    }
    out["training_seconds_total_single_process"] = round(sum(out["training_seconds"].values()), 1)
    path = Path(__file__).parent / "results" / "policy.json"
    out["shipped"] = shipped_fingerprints()
    path.write_text(json.dumps(out, indent=2))
    print("one-step NLL (MDN, nats):\n", nll.round(3).to_string())
    print("one-step MSE (deterministic, (m/s²)²):\n", mse.round(4).to_string())
    print("one-step MSE (MDN mean action, (m/s²)²):\n", mse_mdn.round(4).to_string())
    print(
        json.dumps(
            {
                k: out[k]
                for k in (
                    "tl_aware_beats_non_tl",
                    "dilemma_mdn_All",
                    "dilemma_mdn_NoFV",
                    "training_seconds_total_single_process",
                )
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
