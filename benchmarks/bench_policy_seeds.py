"""One-step MSE of the deterministic policies over several training seeds: mean and sd per variant and
scenario (teacher-forced, every step of each window, as in ``bench_policy.py``), and per scenario each
TL-aware minus non-TL difference (seeds averaged) with a 95 % interval from resampling whole
simulation runs. On the embedded test split by default; with ``--corpus`` on every window of a corpus
the policies never saw (e.g. the 192-run calibration corpus: 36,000 YR windows against the test
split's 1,000). Writes ``benchmarks/results/policy_seeds.json`` (``policy_seeds_<corpus>.json``).

Run, after training the extra seeds (about 6 min per seed on 2 cores)::

    for s in 1 2; do
        .venv/bin/tlprob train --heads det --seed $s --out runs/seeds/w6_s$s --work runs/seeds/w6_work$s
    done
    .venv/bin/python benchmarks/bench_policy_seeds.py tlprob/assets/models runs/seeds/w6_s1 runs/seeds/w6_s2
    .venv/bin/python benchmarks/bench_policy_seeds.py --corpus runs/calibration \
        tlprob/assets/models runs/seeds/w6_s1 runs/seeds/w6_s2
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from bench_policy import tl_aware_wins  # a sibling script: benchmarks/ is on the path when run as one

from tlprob import shipped_fingerprints
from tlprob.data import WindowSpec, default_corpus, default_windows, load_corpus
from tlprob.evaluation import cluster_bootstrap_ci
from tlprob.inference import one_step_scores, scenario_windows
from tlprob.policy import VARIANTS, load_policy
from tlprob.tracking import track

TL_AWARE, NON_TL = ("All", "NoFV"), ("NoTL", "NoFVTL")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model_dirs", nargs="+", help="one directory of det_<variant> models per training seed")
    parser.add_argument(
        "--corpus", help="score every window of this corpus directory instead of the embedded test split"
    )
    args = parser.parse_args()
    torch.set_num_threads(2)
    tracked, _ = track(load_corpus(args.corpus) if args.corpus else default_corpus(), progress=False)
    short, long = default_windows(tracked, WindowSpec(source="tracked"))
    seeds = range(len(args.model_dirs))
    models = {(v, i): load_policy(Path(d) / f"det_{v}")[0] for i, d in enumerate(args.model_dirs) for v in VARIANTS}
    mse, gaps, windows_n = {}, {}, {}
    for scenario, windows, idx in scenario_windows(short, long, split=None if args.corpus else "test"):
        se = {key: one_step_scores(net, windows, idx)["se"].to_numpy() for key, net in models.items()}
        runs = windows.meta["run_id"].to_numpy()[idx]
        windows_n[scenario] = len(idx)
        mse[scenario] = {key: float(x.mean()) for key, x in se.items()}
        gaps[scenario] = {}
        for aware, blind in itertools.product(TL_AWARE, NON_TL):  # seed-averaged per-window differences
            diff = np.mean([se[(aware, i)] - se[(blind, i)] for i in seeds], axis=0)
            lo, hi = cluster_bootstrap_ci(diff, runs)
            gaps[scenario][f"{aware}-{blind}"] = {
                "mean": round(float(diff.mean()), 5),
                "ci95": [round(lo, 5), round(hi, 5)],
            }
    table = pd.DataFrame(mse).T  # scenario x (variant, seed)
    mean = pd.DataFrame({v: table[[(v, i) for i in seeds]].mean(axis=1) for v in VARIANTS})
    sd = pd.DataFrame({v: table[[(v, i) for i in seeds]].std(axis=1, ddof=1) for v in VARIANTS})
    tested = [s for s in mean.index if s != "G"]
    named = lambda frame: frame.rename(columns=lambda v: f"det_{v}")  # the names tl_aware_wins reads
    both = lambda frame: {s: wins["both"] for s, wins in tl_aware_wins(named(frame), "det", tested).items()}
    out = {
        "model_dirs": args.model_dirs,
        "corpus": args.corpus or "embedded (test split)",
        "windows": windows_n,
        "mean": mean.round(4).to_dict(orient="index"),
        "sd": sd.round(4).to_dict(orient="index"),
        "per_seed": {
            d: {s: {v: round(table.loc[s, (v, i)], 4) for v in VARIANTS} for s in mean.index}
            for i, d in enumerate(args.model_dirs)
        },
        "tl_aware_minus_non_tl": gaps,
        "both_tl_aware_beat_both_non_tl": {
            "seed_mean": both(mean),
            "per_seed": {i: both(pd.DataFrame({v: table[(v, i)] for v in VARIANTS})) for i in seeds},
            "every_interval_below_zero": {s: all(g["ci95"][1] < 0 for g in gaps[s].values()) for s in tested},
        },
    }
    name = f"policy_seeds_{Path(args.corpus).name}.json" if args.corpus else "policy_seeds.json"
    out["shipped"] = shipped_fingerprints("corpus")
    (Path(__file__).parent / "results" / name).write_text(json.dumps(out, indent=2))
    print("mean over seeds\n", mean.round(4).to_string(), "\nsd\n", sd.round(4).to_string())
    print(json.dumps({"tl_aware_minus_non_tl": gaps, **out["both_tl_aware_beat_both_non_tl"]}, indent=1))


if __name__ == "__main__":
    main()
