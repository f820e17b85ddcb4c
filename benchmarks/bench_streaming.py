"""Pass/stop at yellow onset and after it, streamed through the particle filter; intent persistence.

Run: ``make runs/calibration/meta.json`` once (192 runs, seed 7), then
``.venv/bin/python benchmarks/bench_streaming.py [--calibration-corpus runs/calibration]``; writes
``benchmarks/results/streaming.json`` and the reliability diagrams ``docs/results/streaming.png``.

The events: every yellow onset of the calibration corpus's test split within ``MAX_TTS`` s of the line
(:func:`tlprob.data.yellow_onset_events`, true states), its outcome known. Each is started at the first
grid time at or after onset from its causal history (the tracker on the measurements up to then), with
the signal from the corpus's timeline, and fed the GPS measurements of the steps after it, 0.2 s apart
(:class:`tlprob.inference.ParticleFilter`, ``PARTICLES`` per vehicle). After each delay up to 1 s:

* ``intent``: the filter's P(stop), the weighted share of stop intents;
* ``forecast``: the share of the filter's forecast particles (``HORIZON_S`` ahead) that have not passed;
* ``exact``: the reference the filter approximates, P(stop | the *true* speeds since onset) with the
  intent enumerated exactly (:meth:`tlprob.inference.Forecaster.intent_posterior`; no measurement noise);
* ``speed_logistic``: what the true speeds since onset tell at all, a logistic on time to the line, speed
  and the true acceleration since onset, fitted on the training split (:func:`speed_logistic`);

each scored by Brier score and ECE, with the difference from a logistic model on time to the line and
speed at onset (fitted on the calibration corpus's training split, true states) and a 95 % interval from
resampling whole runs. What not braking yet tells (:func:`not_braking_evidence`): among the drivers whose
true acceleration has stayed above ``BRAKING`` since onset, the corpus's log ratio of the shares of stoppers
and goers still not braking, beside the log-likelihood ratio of stop against go the exact posterior gives
them. Intent persistence is read off the forecasts at onset: the share of stop-intent
particles that pass the line in red, and the red-light-violation rate of the particles of drivers who
passed cleanly (on green or yellow), for the shipped models and, as before, for the models of the
commit before the intent latent (``--before DIR``: their ``mdn_All``, no intent drawn).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tlprob import DEFAULT_GRID as GRID
from tlprob import shipped_fingerprints
from tlprob.data import SPLIT_SEED, assign_splits, fit_logistic, load_corpus, yellow_onset_events
from tlprob.evaluation import LogisticStopModel, brier, cluster_bootstrap_ci, expected_calibration_error, reliability
from tlprob.inference import Forecaster, ParticleFilter, requests_from_tracks

MAX_TTS = 6.0
PARTICLES = 200
HORIZON_S = 8.0
DELAYS = 5  # grid steps after onset: 0.2 .. 1.0 s
CHUNK = 100  # events per filter
BRAKING = -0.3  # m/s²: a driver whose true acceleration since onset stayed above it has not braked yet
KINDS = ("intent", "forecast", "exact")  # the filter's two P(stop), and the exact posterior on true speeds


def onset_events(corpus):
    """The yellow-onset events within MAX_TTS of the line, with split, grid start time and outcome."""
    events, _ = yellow_onset_events(corpus)
    events = events[(events.tts <= MAX_TTS) & (events.elapsed == 0)].copy()
    events["split"] = events["trip_id"].map(assign_splits(corpus.tracks, seed=SPLIT_SEED)).to_numpy()
    events["t0"] = np.ceil(events["t_onset"].to_numpy() / GRID.dt - 1e-6) * GRID.dt
    start = events["trip_id"].map(corpus.tracks.groupby("trip_id")["time"].min()).to_numpy()
    return events[events["t0"].to_numpy() - start >= GRID.history_s + 1e-6].reset_index(drop=True)


def measurements(corpus, events) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At t0 + k·dt, k = 1..DELAYS (NaN beyond a trip's record): the measured [d, v] (n, DELAYS, 2), the
    true speed (n, DELAYS) and the true [d, v] of the front vehicle (n, DELAYS, 2; NaN where none)."""
    z, v_true, fv = (np.full((len(events), DELAYS) + tail, np.nan) for tail in ((2,), (), (2,)))
    by_trip = corpus.tracks.groupby("trip_id")
    for i, (trip, t0) in enumerate(zip(events.trip_id, events.t0)):
        tr = by_trip.get_group(trip)
        t = t0 + GRID.dt * np.arange(1, DELAYS + 1)
        inside = t <= tr.time.iloc[-1] + 1e-9
        at = lambda column: np.interp(t[inside], tr.time, tr[column])
        z[i, inside, 0], z[i, inside, 1], v_true[i, inside] = at("d"), at("v"), at("v_true")
        ahead = np.interp(t[inside], tr.time, tr.fv_present.astype(float)) == 1.0
        fv_d = at("d_true") - at("fv_range_true") - at("fv_length")
        fv[i, inside, 0] = np.where(ahead, fv_d, np.nan)
        fv[i, inside, 1] = np.where(ahead, at("v_true") + at("fv_range_rate_true"), np.nan)
    return z, v_true, fv


def stream(forecaster, corpus, events, observed) -> dict[str, np.ndarray]:
    """P(stop) of every event after each delay, by intent, by forecast and, from the true speeds, by the
    exact enumeration of the intent (:meth:`Forecaster.intent_posterior`), and the filters' collapses."""
    z, v_true, fv_true = observed
    n = len(events)
    intent, bound, exact = (np.full((DELAYS + 1, n), np.nan) for _ in range(3))
    collapsed = np.zeros(n, bool)
    for lo in range(0, n, CHUNK):
        part = slice(lo, min(lo + CHUNK, n))
        ev = events.iloc[part]
        request = requests_from_tracks(
            corpus.tracks, ev.trip_id.to_numpy(), ev.t0.to_numpy(), GRID, forecaster.tracker, lookback=10.0
        )
        pf = ParticleFilter(forecaster, n_particles=PARTICLES, seed=lo, on_collapse="mark")
        pf.init(request, corpus.signals)
        for k in range(DELAYS + 1):
            if k:
                pf.step(z[part, k - 1])
            intent[k, part] = pf.p_stop()
            bound[k, part] = pf.forecast(HORIZON_S).modes().p_stop_bound.to_numpy()
        collapsed[part] = pf.collapsed
        recorded = np.isfinite(v_true[part]).all(1)  # the whole second after onset on record
        if recorded.any():
            keep = np.flatnonzero(recorded)
            posterior = forecaster.intent_posterior(
                request.take(keep), v_true[part][keep], fv_true[part][keep], corpus.signals
            )
            if posterior is not None:
                exact[:, lo + keep] = posterior.T
    return {"intent": intent, "forecast": bound, "exact": exact, "collapsed": collapsed}


def speed_logistic(train, train_v, test, test_v) -> np.ndarray:
    """(DELAYS + 1, n) P(stop) of the test events from a logistic on time to the line and speed at onset,
    their product, and the true mean acceleration since onset with its product with time to the line
    (after each delay; fitted on the training events): how much the first second of a driver's *true*
    speeds tells of the outcome, whatever the model."""
    from scipy.special import expit

    def features(events, v, k):
        onset = events[["tts", "v"]].to_numpy()
        accel = (v[:, k - 1] - events.v.to_numpy()) / (k * GRID.dt) if k else np.zeros(len(events))
        return np.column_stack([onset, onset[:, 0] * onset[:, 1], accel, accel * onset[:, 0]])

    out = np.full((DELAYS + 1, len(test)), np.nan)
    for k in range(DELAYS + 1):
        X, Xt = features(train, train_v, k), features(test, test_v, k)
        seen = np.isfinite(X).all(1)
        mean, sd = X[seen].mean(0), X[seen].std(0) + 1e-9
        w = fit_logistic((X[seen] - mean) / sd, train.stop.to_numpy()[seen])
        out[k] = expit(w[0] + ((Xt - mean) / sd) @ w[1:])
    return out


def not_braking_evidence(exact: np.ndarray, events, v_true: np.ndarray) -> dict:
    """After each delay, the drivers not braking yet (true acceleration above ``BRAKING`` at every step since
    onset): the shares of stoppers and of goers among them, the log of their ratio (the evidence that not
    braking is, in this corpus, nats) and the mean log-likelihood ratio of stop against go that the exact
    posterior ``exact`` (DELAYS + 1, n) gives the stoppers and the goers among them (its log odds less the
    prior's)."""
    from scipy.special import logit

    stop = events.stop.to_numpy().astype(bool)
    accel = np.diff(np.column_stack([events.v.to_numpy(), v_true]), axis=1) / GRID.dt
    ok = np.isfinite(exact).all(0)
    llr = logit(np.clip(exact, 1e-12, 1 - 1e-12)) - logit(np.clip(exact[:1], 1e-12, 1 - 1e-12))
    out = {}
    for k in range(1, DELAYS + 1):
        calm = ok & (accel[:, :k] > BRAKING).all(1)
        share_stop, share_go = calm[ok & stop].mean(), calm[ok & ~stop].mean()
        out[f"{k * GRID.dt:.1f}"] = {
            "share_of_stoppers": float(share_stop),
            "share_of_goers": float(share_go),
            "corpus_log_ratio": float(np.log(share_stop / share_go)),
            "model_log_ratio_stoppers": float(llr[k, calm & stop].mean()),
            "model_log_ratio_goers": float(llr[k, calm & ~stop].mean()),
        }
    return out


def scores(p: np.ndarray, events, logistic: np.ndarray) -> dict:
    """Brier, ECE, the Brier difference from the logistic with its run-bootstrap interval, reliability."""
    y = events.stop.to_numpy().astype(float)
    ok = np.isfinite(p)
    diff = ((p - y) ** 2 - (logistic - y) ** 2)[ok]
    lo, hi = cluster_bootstrap_ci(diff, events.run_id.to_numpy()[ok])
    rel = reliability(p[ok], y[ok])
    return {
        "events": int(ok.sum()),
        "brier": brier(p[ok], y[ok]),
        "ece": expected_calibration_error(p[ok], y[ok]),
        "brier_minus_logistic": float(diff.mean()),
        "ci95_lo": lo,
        "ci95_hi": hi,
        "reliability": {"predicted": rel[:, 0].tolist(), "observed": rel[:, 1].tolist(), "count": rel[:, 2].tolist()},
    }


def persistence(forecaster, corpus, events) -> dict:
    """From the forecasts at onset: stop-intent particles crossing in red; red violations of clean passers."""
    request = requests_from_tracks(
        corpus.tracks, events.trip_id.to_numpy(), events.t0.to_numpy(), GRID, forecaster.tracker, lookback=10.0
    )
    fc = forecaster.forecast(request, corpus.signals, horizon=HORIZON_S, n_particles=PARTICLES, seed=0)
    outcome, red = fc.outcomes()
    trip = corpus.tracks.set_index(["trip_id", "time"])
    clean = np.zeros(len(events), bool)
    for i, (tid, t_onset, dur, stop) in enumerate(zip(events.trip_id, events.t_onset, events.yellow, events.stop)):
        if not stop:  # a pass: clean if the true crossing of the line came before red
            tr = trip.loc[tid]
            crossed = tr.index[(tr["d_true"] <= 0).to_numpy()]
            clean[i] = crossed.size > 0 and crossed[0] < t_onset + dur
    out = {
        "events": len(events),
        "clean_passes": int(clean.sum()),
        "red_violation_rate_clean_passes": float(red[clean].mean()),
    }
    if fc.intent is not None:
        stop_intent = fc.intent == 1
        out["stop_intent_share_crossing_in_red"] = float(red[stop_intent].mean())
        out["stop_intent_share_passing"] = float((outcome[stop_intent] == 1).mean())
        out["go_intent_share_passing"] = float((outcome[fc.intent == -1] == 1).mean())
    return out


def plot(result: dict, path: Path) -> None:
    """Reliability diagrams at onset and after 0.6 s and 1.0 s, of each kind of P(stop)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    delays = ["0.0", "0.6", "1.0"]
    fig, axes = plt.subplots(1, len(delays), figsize=(11, 3.6), sharey=True)
    for ax, delay in zip(axes, delays):
        ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--")
        for kind, colour in zip(KINDS, ("C0", "C1", "C2")):
            s = result["delays"][delay][kind]
            rel = s["reliability"]
            ax.plot(rel["predicted"], rel["observed"], "o-", color=colour, label=f"{kind} (Brier {s['brier']:.3f})")
        ax.set(title=f"{delay} s after yellow onset", xlabel="predicted P(stop)", xlim=(0, 1), ylim=(0, 1))
        ax.legend(loc="upper left", fontsize=8)
    axes[0].set_ylabel("observed stop frequency")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--calibration-corpus", default="runs/calibration")
    parser.add_argument("--before", default=None, help="models directory of the commit before the intent latent")
    args = parser.parse_args()
    started = time.perf_counter()
    corpus = load_corpus(args.calibration_corpus)
    events = onset_events(corpus)
    train, test = events[events.split == "train"], events[events.split == "test"].reset_index(drop=True)
    logistic = LogisticStopModel.fit(train.tts.to_numpy(), train.v.to_numpy(), train.stop.to_numpy())
    p_logistic = logistic.predict(test.tts.to_numpy(), test.v.to_numpy())
    forecaster = Forecaster()
    observed = measurements(corpus, test)
    streamed = stream(forecaster, corpus, test, observed)
    streamed["speed_logistic"] = speed_logistic(train, measurements(corpus, train)[1], test, observed[1])
    result = {
        "calibration_corpus": corpus.meta.get("spec", {}).get("seed"),
        "max_tts": MAX_TTS,
        "particles": PARTICLES,
        "horizon_s": HORIZON_S,
        "events": len(test),
        "stops": int(test.stop.sum()),
        "collapsed": int(streamed["collapsed"].sum()),
        "logistic_brier": brier(p_logistic, test.stop.to_numpy()),
        "delays": {
            f"{k * GRID.dt:.1f}": {
                kind: scores(streamed[kind][k], test, p_logistic) for kind in (*KINDS, "speed_logistic")
            }
            for k in range(DELAYS + 1)
        },
        "braking_m_s2": BRAKING,
        "not_braking": not_braking_evidence(streamed["exact"], test, observed[1]),
        "persistence": {"shipped": persistence(forecaster, corpus, test)},
    }
    if args.before:
        result["persistence"]["before"] = persistence(Forecaster(args.before), corpus, test)
    result["seconds"] = time.perf_counter() - started
    out = Path(__file__).parent / "results" / "streaming.json"
    result["shipped"] = shipped_fingerprints()
    out.write_text(json.dumps(result, indent=2))
    plot(result, Path(__file__).parents[1] / "docs" / "results" / "streaming.png")
    print(json.dumps({k: v for k, v in result.items() if k != "delays"}, indent=2))
    for delay, by in result["delays"].items():
        print(delay, {kind: round(s["brier"], 4) for kind, s in by.items()})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
