"""A slowly varying GPS bias: tracker consistency and forecast coverage, with and without its state.

Run: ``.venv/bin/python benchmarks/bench_gps_bias.py`` (or ``make bench``; a few minutes on 2 cores);
writes ``benchmarks/results/gps_bias.json``.

The embedded corpus's truth is measured again with its own sensor noise but a larger GPS position bias,
a Gauss-Markov process of sigma 1.2 m and tau 20 s per trip (``SensorNoise.d_bias_sigma``, seeded; the
embedded corpus's own is 0.5 m). Three trackers are compared on its test split: one without the bias
state, the default (a bias state fitted to the embedded corpus's sensors), and the one that
``estimate_params`` fits on 100 training trips of the biased corpus:

* NEES of the online filter's [d, v] and [d, v, a], one random step per trip, against the 95 % band
  (``tlprob.tracking.assess.nees_test``), and RMSE against the truth;
* coverage of the raw (not recalibrated) 90 % intervals of ``mdn_All``'s particle forecasts at 5 s,
  pooled over the 5 s scenarios, from requests tracked with each parameter set; beside it the same on
  the embedded corpus itself (its own sensors, default tracker).
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tlprob import Forecaster, shipped_fingerprints
from tlprob.data import (
    SCENARIOS,
    SPLIT_SEED,
    SensorNoise,
    add_sensor_noise,
    assign_splits,
    default_corpus,
    default_windows,
)
from tlprob.evaluation import central_interval_coverage, evaluation_sets
from tlprob.tracking import TrackerParams, estimate_params, nees_test, rmse_table, track_corpus

BIAS = {"d_bias_sigma": 1.2, "d_bias_tau": 20.0}
WINDOWS, PARTICLES = 300, 200


def coverage_at_5s(corpus, tracker: TrackerParams, forecaster: Forecaster) -> dict:
    """Share of test windows (5 s scenarios) whose truth at 5 s lies in the particles' central 90 % interval."""
    short, long = default_windows(corpus)
    sets = evaluation_sets(corpus.tracks, short, long, "test", 5, WINDOWS, seed=0, tracker=tracker)
    hits = {"d": [], "v": []}
    for scenario in SCENARIOS:
        if scenario == "GYR" or scenario not in sets:
            continue
        es = sets[scenario]
        for lo in range(0, len(es.index), 50):
            fc = forecaster.forecast(
                es.request.take(slice(lo, lo + 50)), horizon=es.horizon, n_particles=PARTICLES, seed=lo
            )
            for var, truth in (("d", es.truth_d), ("v", es.truth_v)):
                hit = central_interval_coverage(getattr(fc, var), truth[lo : lo + 50], (0.9,))[0.9]
                hits[var].append(hit[:, -1])
    return {var: float(np.concatenate(h).mean()) for var, h in hits.items()} | {
        "windows": int(sum(len(h) for h in hits["d"]))
    }


def main() -> None:
    corpus = default_corpus()
    own = SensorNoise.from_dict(corpus.meta["spec"]["noise"])  # the embedded corpus's sensors
    noise = replace(own, **BIAS)
    biased = replace(corpus, tracks=add_sensor_noise(corpus.tracks, noise, np.random.default_rng(7)))
    tr = biased.tracks
    split = tr["trip_id"].map(assign_splits(tr, seed=SPLIT_SEED)).to_numpy()
    started = time.perf_counter()
    fitted = estimate_params(tr[split == "train"], max_tracks=100)
    fit_s = time.perf_counter() - started
    print(f"fitted in {fit_s:.0f} s: {fitted}")
    test = tr[split == "test"].reset_index(drop=True)
    forecaster = Forecaster()
    result = {
        "bias": BIAS,
        "default_params": TrackerParams().to_dict(),
        "fit_trips": 100,
        "fit_seconds": fit_s,
        "fitted_params": fitted.to_dict(),
        "trackers": {},
    }
    trackers = {
        "no bias state": TrackerParams(gps_bias_sigma=0.0),
        "default (bias state)": TrackerParams(),
        "fitted (bias state)": fitted,
    }
    for name, params in trackers.items():
        tracked, _ = track_corpus(test, params, progress=False)
        nees = nees_test(tracked)
        result["trackers"][name] = {
            "nees": json.loads(nees.to_json(orient="index")),
            "rmse": json.loads(rmse_table(tracked).to_json(orient="index")),
            "coverage_90_at_5s": coverage_at_5s(biased, params, forecaster),
        }
        print(name, nees.round(3).to_string(), result["trackers"][name]["coverage_90_at_5s"], sep="\n")
    result["embedded corpus, default tracker"] = {
        "gps_bias_sigma": own.d_bias_sigma,
        "coverage_90_at_5s": coverage_at_5s(corpus, TrackerParams(), forecaster),
    }
    print(result["embedded corpus, default tracker"])
    out = Path(__file__).parent / "results" / "gps_bias.json"
    result["shipped"] = shipped_fingerprints()
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
