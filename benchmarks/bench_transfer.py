"""Zero-shot transfer: the shipped models at intersections of the family unlike any they were trained at.

Run: ``.venv/bin/python benchmarks/bench_transfer.py`` (or ``make bench``); writes
``benchmarks/results/transfer.json``. It simulates two corpora into ``runs/`` once, both with seeds of
their own:

* ``runs/transfer-in``: new runs at the sites of the embedded corpus's training split (in-distribution);
* ``runs/transfer-out``: ``--sites`` new sites of the family, each differing from every site of the
  embedded corpus in at least ``FamilySpec.min_differences`` of lanes, speed limit, yellow, control and
  driver mix (held out).

On each, nothing is fitted: every window is scored (``--windows`` per scenario) with the shipped models
as they are, and with the IDM fitted on the embedded corpus's training split.

1. **Position error** per scenario: ADN (5 s; GYR 15 s) of ``mdn_All`` and ``mdn_NoTL`` (the median of
   their particles), f_d ``All`` and ``NoTL``, constant velocity and the IDM.
2. **Coverage** of ``mdn_All``'s 90 % intervals of position at the horizon, with the shipped calibration.
3. **Queue discharge.** For queue leaders standing at the line when the light turns green, the forecast
   (``mdn_All``'s particles from the green onset) against the truth: the start-up delay (s until 0.5 m/s)
   and the distance travelled in 5 s, mean and 10/90 %.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from bench_calibration import _scores, submit_chunks

from tlprob import Forecaster, default_corpus, load_corpus, shipped_fingerprints
from tlprob.data import assign_splits, default_windows, queues_at_green
from tlprob.distributed import runner
from tlprob.evaluation import (
    IDM,
    ConstantVelocity,
    ParticleMedian,
    ablation_tables,
    evaluation_sets,
    fit_idm,
    point_errors,
)
from tlprob.inference import ForecastRequest

MODELS = ("mdn_All", "mdn_NoTL", "All", "NoTL", "CV", "IDM")
STOP_SPEED = 0.5  # m/s: moving, as the field targets measure the start-up delay


def corpora(embedded, args, r) -> dict:
    """The in-distribution and held-out corpora, simulated into ``runs/`` the first time."""
    import numpy.random as npr

    from tlprob.data.sumo import CorpusSpec, Site, draw_sites, generate_corpus

    spec = CorpusSpec.from_dict(embedded.meta["spec"])
    sites = [Site.from_dict(s) for s in embedded.meta["sites"]]
    split = assign_splits(embedded.tracks, seed=0)
    site_of = embedded.tracks.groupby("trip_id")["site_id"].first()
    train = sorted(set(site_of[split[split == "train"].index]))
    plans = {
        "in-distribution": ([s for s in sites if s.site_id in train], args.seed),
        "held-out": (
            draw_sites(spec.family, args.sites, npr.default_rng(args.seed + 1), avoid=tuple(sites), first_id=100),
            args.seed + 2,
        ),
    }
    out = {}
    for name, (chosen, seed) in plans.items():
        path = Path("runs") / ("transfer-in" if name == "in-distribution" else "transfer-out")
        if not (path / "meta.json").is_file():
            runs = len(chosen) * args.runs_per_site
            generate_corpus(CorpusSpec(seed=seed, n_runs=runs, n_sites=len(chosen)), r, sites=chosen).save(path)
        out[name] = load_corpus(path)
    return out, train


def every_window(corpus, n: int, seed: int, r) -> dict:
    """Evaluation sets of every scenario over all the corpus's windows (nothing of it is trained on)."""
    short, long = default_windows(corpus)
    for w in (short, long):
        w.meta["split"] = "test"
    return evaluation_sets(corpus.tracks, short, long, "test", 5, n, seed, runner=r)


def discharge(corpus, forecaster: Forecaster, particles: int, r) -> dict:
    """Queue leaders at green onset: forecast and true start-up delay and 5 s travel, mean and 10/90 %."""
    leaders = queues_at_green(corpus)
    leaders = leaders[(leaders.position == 1) & (leaders.d0 > 0)]
    short, long = default_windows(corpus)
    meta = short.meta
    onset = leaders.set_index("trip_id")["onset"]
    at_green = meta["trip_id"].map(onset)
    chosen = (meta["t0"] - at_green).between(-1e-6, short.spec.grid.dt - 1e-6).to_numpy()
    short.meta["split"] = np.where(chosen, "test", "none")
    long.meta["split"] = "none"
    sets = evaluation_sets(corpus.tracks, short, long, "test", 1, None, 0, runner=r)
    request = ForecastRequest.concat([es.request for es in sets.values()])
    truth_d = np.concatenate([es.truth_d for es in sets.values()])
    truth_v = np.concatenate([es.truth_v for es in sets.values()])
    fc = forecaster.forecast(request, horizon=5.0, n_particles=particles, seed=0)

    def delay(v):  # s after t0 until the speed first reaches STOP_SPEED (the horizon if never)
        moving = v >= STOP_SPEED
        return np.where(moving.any(-1), fc.times[moving.argmax(-1)], fc.times[-1])

    summary = lambda x: {
        "mean": float(np.mean(x)),
        "p10": float(np.percentile(x, 10)),
        "p90": float(np.percentile(x, 90)),
    }
    d0 = request.d_hist[:, -1]  # the tracked position at t0, the start of both distances
    return {
        "leaders": int(len(truth_d)),
        "startup_delay": {"forecast": summary(delay(fc.v)), "truth": summary(delay(truth_v))},
        "travel_5s": {
            "forecast": summary(d0[:, None] - fc.d[:, :, -1]),
            "truth": summary(d0 - truth_d[:, -1]),
        },
    }


def targets(result: dict) -> dict:
    """The issue's transfer targets on the held-out corpus, per scenario: held-out over in-distribution ADN
    of ``mdn_All`` (target <= 1.3), ``mdn_All`` below CV and the IDM, ``mdn_All`` over ``mdn_NoTL`` (<= 0.5
    in RG and GYR), and the 90 % coverage less 0.9 (within 0.05)."""
    cin, out = result["corpora"]["in-distribution"], result["corpora"]["held-out"]
    return {
        s: {
            "adn_ratio": row["mdn_All"] / cin["adn"][s]["mdn_All"],
            "below_cv_and_idm": bool(row["mdn_All"] < row["CV"] and row["mdn_All"] < row["IDM"]),
            "over_mdn_notl": row["mdn_All"] / row["mdn_NoTL"],
            "coverage_gap": out["coverage_d_90"][s] - 0.9,
        }
        for s, row in out["adn"].items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sites", type=int, default=4, help="held-out sites")
    parser.add_argument("--runs-per-site", type=int, default=3)
    parser.add_argument("--seed", type=int, default=41)
    parser.add_argument("--windows", type=int, default=400, help="windows per scenario")
    parser.add_argument("--particles", type=int, default=200)
    args = parser.parse_args()
    started = time.perf_counter()
    embedded = default_corpus()
    with runner("local", 2) as r:
        sets_of, train_sites = corpora(embedded, args, r)
        short, long = default_windows(embedded)
        fit = evaluation_sets(embedded.tracks, short, long, "train", 5, 120, 2, runner=r)
        fit = [e for s, e in fit.items() if s != "GYR"]
        idm = fit_idm(ForecastRequest.concat([e.request for e in fit]), np.concatenate([e.truth_d for e in fit]), 5.0)
        models = {
            "mdn_All": ParticleMedian(Forecaster(variant="All"), 100, 0),
            "mdn_NoTL": ParticleMedian(Forecaster(variant="NoTL"), 100, 0),
            "All": Forecaster(variant="All"),
            "NoTL": Forecaster(variant="NoTL"),
            "CV": ConstantVelocity(),
            "IDM": IDM(idm),
        }
        forecaster = Forecaster()
        shared = r.share(forecaster)
        result = {
            "training_sites": train_sites,
            "windows_per_scenario": args.windows,
            "particles": args.particles,
            "idm": idm.to_dict(),
            "corpora": {},
        }
        for name, corpus in sets_of.items():
            sets = every_window(corpus, args.windows, 0, r)
            adn = ablation_tables(point_errors(models, sets, r))["position"]["ADN"]
            handles = submit_chunks(r, _scores, shared, sets, args.particles, 0, f"coverage, {name}")
            coverage = {}
            for s, hs in handles.items():
                parts = r.gather(hs, f"coverage {name} {s}", None, "chunk")
                hits = np.concatenate([p["calibrated"]["cover_d_0.9"][:, -1] for p in parts])
                coverage[s] = float(hits.mean())
            result["corpora"][name] = {
                "sites": [s["site_id"] for s in corpus.meta["sites"]],
                "site_attributes": corpus.meta["sites"],
                "windows": {s: len(es.index) for s, es in sets.items()},
                "adn": {s: {m: float(adn.loc[s, m]) for m in MODELS} for s in adn.index},
                "coverage_d_90": coverage,
                "discharge": discharge(corpus, forecaster, args.particles, r),
            }
            print(name, json.dumps(result["corpora"][name]["adn"], indent=1))
    result["targets"] = targets(result)
    result["seconds"] = time.perf_counter() - started
    out = Path(__file__).parent / "results" / "transfer.json"
    result["shipped"] = shipped_fingerprints()
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out} in {result['seconds']:.0f} s")


if __name__ == "__main__":
    main()
