"""Tracking accuracy against the noise-free truth, filter consistency (NEES) and throughput.

Run: ``.venv/bin/python benchmarks/bench_tracking.py`` (or ``make bench``); writes
``benchmarks/results/tracking.json``. ``--fit`` re-estimates the default ``TrackerParams`` on the
train split (how the shipped defaults were made).

* RMSE on the test split of the embedded corpus of: the raw measurements, Savitzky-Golay (the
  paper's smoother; window, order and source chosen per quantity on validation trips), the Kalman
  filter (online) and the RTS smoother (offline).
* NEES of the online filter, one sample per trip (see ``tlprob.tracking.assess.nees_test``).
* Throughput of offline filtering + smoothing, ego and lead, in vehicle-steps per second: the
  compiled batch engine and the filterpy reference it is tested against, measured in one run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tlprob import shipped_fingerprints
from tlprob.data import SPLIT_SEED, assign_splits, default_corpus
from tlprob.tracking import (
    TrackerParams,
    estimate_params,
    nees_test,
    rmse_table,
    run_track,
    savgol_column,
    select_savgol,
    track_corpus,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--fit", action="store_true", help="re-estimate the default tracker parameters")
    args = parser.parse_args()
    corpus = default_corpus()
    tr = corpus.tracks
    split = tr["trip_id"].map(assign_splits(tr, seed=SPLIT_SEED)).to_numpy()
    if args.fit:
        params = estimate_params(tr[split == "train"], max_tracks=100, fit_measurement=False)
        print(json.dumps(params.to_dict(), indent=2))
        return
    params = TrackerParams()
    test = tr[split == "test"].reset_index(drop=True)
    val = tr[split == "val"]
    val = val[val["trip_id"].isin(val["trip_id"].unique()[::3])].reset_index(drop=True)

    started = time.perf_counter()
    tracked, report = track_corpus(test, params, progress=False)
    batch_s = time.perf_counter() - started
    samples = len(test) + int(test["fv_present"].sum())

    choices = select_savgol(val)
    sg = {q: savgol_column(test, q, c) for q, c in choices.items()}
    table = rmse_table(tracked, extra={"savitzky-golay": sg})
    consistency = nees_test(tracked)

    ids = test["trip_id"].unique()[::25][:40]
    ref_rows = 0
    started = time.perf_counter()
    for trip_id in ids:
        g = test[test["trip_id"] == trip_id]
        run_track(params.ego(), g["time"].to_numpy(), g[["d", "v", "a"]].to_numpy())
        ref_rows += len(g)
        lead = g[g["fv_present"]]
        if len(lead) > 1:
            run_track(
                params.lead(),
                lead["time"].to_numpy(),
                np.column_stack([lead["fv_range"], lead["fv_range_rate"], np.full(len(lead), np.nan)]),
            )
            ref_rows += len(lead)
    ref_s = time.perf_counter() - started

    out = {
        "split": "test",
        "trips": int(test["trip_id"].nunique()),
        "rows": len(test),
        "rmse": {
            q: {k: round(v, 4) for k, v in row.items()} for q, row in table.round(4).to_dict(orient="index").items()
        },
        "units": {"d": "m", "v": "m/s", "a": "m/s^2", "fv_range": "m", "fv_range_rate": "m/s"},
        "savitzky_golay_choice": {q: vars(c) for q, c in choices.items()},
        "smoother_beats_savgol": {
            q: bool(table.loc[q, "rts smoother"] < table.loc[q, "savitzky-golay"]) for q in table.index
        },
        "nees": consistency.round(4).to_dict(orient="index"),
        "report": str(report),
        "throughput": {
            "batch_steps_per_s": round(samples / batch_s),
            "filterpy_steps_per_s": round(ref_rows / ref_s),
            "speed_ratio": round((samples / batch_s) / (ref_rows / ref_s), 1),
        },
        "params": params.to_dict(),
    }
    path = Path(__file__).parent / "results" / "tracking.json"
    out["shipped"] = shipped_fingerprints("corpus")
    path.write_text(json.dumps(out, indent=2))
    print(table.round(4).to_string())
    print(consistency.round(3).to_string())
    print(json.dumps(out["throughput"]))


if __name__ == "__main__":
    main()
