"""How much data fine-tuning needs: a learning curve of ``tlprob train --init`` on a shifted intersection.

Run: ``.venv/bin/python benchmarks/bench_finetune.py`` (or ``make bench``) after
``benchmarks/bench_shift.py`` has simulated ``runs/shifted`` (70 km/h, cycles of 130-160 s, yellows of
4.5-5 s; the policies trained at 56 km/h and 90-110 s). Writes ``benchmarks/results/finetune.json``.

The shifted corpus's runs are split as the training does (:func:`tlprob.data.assign_splits`): the test
split's runs are scored, and the others are the data a user could record. From them the first 10, 30
and 60 min of recording (trips entering the approach within that time, runs taken in order) make
three training corpora. On each, ``det_All`` and ``mdn_All`` (and the decision model) are

* fine-tuned from the shipped ones (:meth:`TrainConfig.fine_tuning`), and
* trained from scratch (:class:`TrainConfig` defaults but ``--scratch-epochs`` epochs, 40 by default:
  on so little data ten epochs are too few to converge; the decision model fitted afresh where the
  data allow, else the shipped one kept),

and scored with the shipped models on the same test windows: ADN of position over 5 s (15 s for GYR)
per scenario, of f_d's most probable trajectory and the MDN's median of 100 particles. Calibration
files are left out of every models directory (they belong to the shipped policies), so the MDN arms
differ only in their policies and decision models. Each arm trains with ``--seeds`` seeds (the
initialisation from scratch, and the data order); the JSON has every seed's table and their mean.
A fine-tuning whose every epoch scores worse on its validation split than the shipped policy keeps the
shipped policy (``best_epoch`` -1).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from tlprob import Corpus, DataError, Forecaster, load_corpus, shipped_fingerprints
from tlprob.data import SPLIT_SEED, assign_splits, default_windows
from tlprob.distributed import runner
from tlprob.evaluation import ParticleMedian, ablation_tables, evaluation_sets, point_errors
from tlprob.inference import TrainConfig, fit_decision, train_all
from tlprob.policy import PolicyConfig, default_models_dir
from tlprob.tracking import track

MODELS = [PolicyConfig.shipped("All", h) for h in ("det", "mdn")]


def first_minutes(corpus: Corpus, runs: list[int], minutes: float) -> Corpus:
    """The trips of ``runs`` (in that order) entering within the first ``minutes`` of recording: whole runs
    while they fit, then the start of the next."""
    first = corpus.tracks.groupby("trip_id").agg(run_id=("run_id", "first"), start=("time", "min"))
    left, keep = minutes * 60.0, []
    for run in runs:
        trips = first[first["run_id"] == run]
        t0, t1 = trips["start"].min(), trips["start"].max()
        take = min(left, t1 - t0)
        keep.append(trips.index[trips["start"] <= t0 + take])
        left -= take
        if left <= 0:
            break
    tracks = corpus.tracks[corpus.tracks["trip_id"].isin(np.concatenate(keep))].reset_index(drop=True)
    return Corpus(tracks=tracks, signals=corpus.signals, meta=corpus.meta | {"minutes": minutes})


def models_dir(out: Path) -> Path:
    """A copy of the shipped models without their calibration files."""
    shutil.copytree(default_models_dir(), out, ignore=shutil.ignore_patterns("calibration_*.json"))
    return out


def train_arm(tracked: Corpus, out: Path, work: Path, fine_tune: bool, seed: int, scratch_epochs: int, r) -> dict:
    """Train ``MODELS`` and the decision model on the tracked corpus ``tracked`` into ``out`` (a copy of the
    shipped models); returns the training record."""
    if fine_tune:
        settings = TrainConfig.fine_tuning(default_models_dir(), seed=seed)
    else:
        settings = TrainConfig(seed=seed, epochs=scratch_epochs)
    started = time.perf_counter()
    trained = train_all(tracked, out, MODELS, work, settings, runner=r)
    try:
        decision = fit_decision(tracked, out, init=default_models_dir() if fine_tune else None)
    except DataError as exc:  # too few yellow-light samples for a fresh fit: the shipped one stays
        decision = {"kept_shipped": str(exc)}
    return {"models": trained, "decision": decision, "seconds": time.perf_counter() - started}


def adn_table(models: Path, sets: dict, r) -> dict:
    """{model: {scenario: ADN of position, m}} of f_d and the MDN median with ``models``."""
    forecaster = Forecaster(models, variant="All")
    errors = point_errors({"det_All": forecaster, "mdn_All": ParticleMedian(forecaster, 100, 0)}, sets, r)
    adn = ablation_tables(errors)["position"]["ADN"]
    return {m: {s: float(adn.loc[s, m]) for s in adn.index} for m in adn.columns}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--corpus", default="runs/shifted")
    parser.add_argument("--minutes", type=float, nargs="+", default=[10, 30, 60])
    parser.add_argument("--windows", type=int, default=300, help="test windows per scenario")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds per arm")
    parser.add_argument("--scratch-epochs", type=int, default=40, help="epochs of the training from scratch")
    args = parser.parse_args()
    started = time.perf_counter()
    shifted = load_corpus(args.corpus)
    split = assign_splits(shifted.tracks, seed=SPLIT_SEED)
    run_split = shifted.tracks.groupby("run_id")["trip_id"].first().map(split)
    pool = sorted(run_split.index[run_split != "test"])
    result = {
        "corpus": args.corpus,
        "windows_per_scenario": args.windows,
        "test_runs": int((run_split == "test").sum()),
        "seeds": args.seeds,
        "scratch_epochs": args.scratch_epochs,
        "fine_tune": TrainConfig.fine_tuning("shipped").to_dict(),
    }
    with runner("local", 2) as r, tempfile.TemporaryDirectory() as tmp:
        short, long = default_windows(shifted)
        sets = evaluation_sets(shifted.tracks, short, long, "test", 5, args.windows, 0, runner=r)
        result["test_windows"] = {s: len(es.index) for s, es in sets.items()}
        result["adn"] = {"shipped": adn_table(models_dir(Path(tmp) / "shipped"), sets, r)}
        result["training"], result["adn_per_seed"] = {}, {}
        for minutes in args.minutes:
            data = first_minutes(shifted, pool, minutes)
            tracked, _ = track(data, progress=False)
            for arm, fine_tune in (("fine-tuned", True), ("from scratch", False)):
                name = f"{arm}, {minutes:g} min"
                records, tables = [], []
                for seed in range(args.seeds):
                    out = models_dir(Path(tmp) / f"{name} seed {seed}")
                    record = train_arm(
                        tracked, out, Path(tmp) / f"work {name} seed {seed}", fine_tune, seed, args.scratch_epochs, r
                    )
                    records.append(record | {"seed": seed})
                    tables.append(adn_table(out, sets, r))
                    print(name, seed, json.dumps(tables[-1]), flush=True)
                result["training"][name] = {"trips": int(data.tracks["trip_id"].nunique()), "seeds": records}
                result["adn_per_seed"][name] = tables
                result["adn"][name] = {
                    m: {s: float(np.mean([t[m][s] for t in tables])) for s in tables[0][m]} for m in tables[0]
                }
    result["seconds"] = time.perf_counter() - started
    out = Path(__file__).parent / "results" / "finetune.json"
    result["shipped"] = shipped_fingerprints()
    out.write_text(json.dumps(result, indent=1, default=str))
    print(f"wrote {out} in {result['seconds']:.0f} s")


if __name__ == "__main__":
    main()
