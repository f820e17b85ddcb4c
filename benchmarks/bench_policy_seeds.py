"""One-step MSE of the deterministic policies over several training seeds: mean and sd per variant and
scenario on the embedded test split (teacher-forced, every step of each window, as in
``bench_policy.py``). Writes ``benchmarks/results/policy_seeds.json``.

Run, after training the extra seeds (about 4 min per seed and pair of variants on 2 cores)::

    for s in 1 2; do .venv/bin/tlprob train --heads det --seed $s --out runs/seeds/s$s --work runs/seeds/work$s; done
    .venv/bin/python benchmarks/bench_policy_seeds.py tlprob/assets/models runs/seeds/s1 runs/seeds/s2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd
import torch

from tlprob.data import default_corpus
from tlprob.data.summary import default_windows
from tlprob.data.windows import WindowSpec
from tlprob.inference.scoring import one_step_table
from tlprob.policy import load_policy
from tlprob.policy.features import VARIANTS
from tlprob.tracking import track

SCENARIOS = ("G", "R", "GY", "YR", "RG", "GYR")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model_dirs", nargs="+", help="one directory of det_<variant> models per training seed")
    args = parser.parse_args()
    torch.set_num_threads(2)
    tracked, _ = track(default_corpus(), progress=False)
    short, long = default_windows(tracked, WindowSpec(source="tracked"))
    models = {f"det_{v}@{i}": load_policy(Path(d) / f"det_{v}")[0] for i, d in enumerate(args.model_dirs) for v in VARIANTS}
    mse = one_step_table(models, short, long)["mse"]
    runs = {v: mse[[f"det_{v}@{i}" for i in range(len(args.model_dirs))]].loc[list(SCENARIOS)] for v in VARIANTS}
    mean = pd.DataFrame({v: r.mean(1) for v, r in runs.items()})
    sd = pd.DataFrame({v: r.std(1, ddof=1) for v, r in runs.items()})
    per_seed = {i: {s: bool(max(mse.loc[s, f"det_All@{i}"], mse.loc[s, f"det_NoFV@{i}"])
                            < min(mse.loc[s, f"det_NoTL@{i}"], mse.loc[s, f"det_NoFVTL@{i}"])) for s in SCENARIOS[1:]}
                for i in range(len(args.model_dirs))}
    out = {"model_dirs": args.model_dirs, "mean": mean.round(4).to_dict(orient="index"), "sd": sd.round(4).to_dict(orient="index"),
           "per_seed": {d: mse[[f"det_{v}@{i}" for v in VARIANTS]].loc[list(SCENARIOS)].round(4).to_dict(orient="index")
                        for i, d in enumerate(args.model_dirs)},
           "both_tl_aware_beat_both_non_tl": {"seed_mean": {s: bool(mean.loc[s, ["All", "NoFV"]].max() < mean.loc[s, ["NoTL", "NoFVTL"]].min())
                                                            for s in SCENARIOS[1:]},
                                              "per_seed": per_seed}}
    path = Path(__file__).parent / "results" / "policy_seeds.json"
    path.write_text(json.dumps(out, indent=2))
    print("mean over seeds\n", mean.round(4).to_string(), "\nsd\n", sd.round(4).to_string())
    print(json.dumps(out["both_tl_aware_beat_both_non_tl"], indent=2))


if __name__ == "__main__":
    main()
