"""Yellow-onset events: who was where when the light turned yellow, and did they stop or pass.

An event is one trip approaching its signal (``d > 0``) when that signal turns yellow, moving faster
than ``min_speed``. Its outcome is *stop* if the vehicle comes to rest before it is ``overshoot``
metres past the stop line (a short overshoot of the line still is a stop), *pass* if it gets farther
first; events whose record ends before either are left out and counted. The time to the stop line
``tts = d / v`` at onset is the classic dilemma-zone coordinate (Zegeer's Type I zone: 2.5-5.5 s).
:func:`fit_logistic` fits P(stop) to such outcomes (the decision model, the field targets' stop curve).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from tlprob.data.io import Corpus
from tlprob.data.schema import Phase
from tlprob.data.windows import rows_by_trip
from tlprob.dynamics import OVERSHOOT, STOP, STOP_SPEED, UNDECIDED, outcomes

#: Time-to-stop-line bins, s, of the dilemma-zone table.
TTS_BINS = (1.5, 2.0, 3.0, 4.0, 6.0)
TTS_BINS_FINE = (1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0, 8.0)


@dataclass(frozen=True)
class EventSpec:
    """Thresholds of :func:`yellow_onset_events` and of forecast modes (SI units).

    ``stop_speed`` is 0.5 m/s so that particles, whose speeds jitter around zero when they stand,
    are classified like the data.
    """

    min_speed: float = 5.0
    stop_speed: float = STOP_SPEED
    overshoot: float = OVERSHOOT
    max_sample_gap: float = 0.15


def yellow_onset_events(
    corpus: Corpus,
    spec: EventSpec = EventSpec(),
    use_truth: bool = True,
    every: float | None = None,
    with_undecided: bool = False,
) -> tuple[pd.DataFrame, int]:
    """Every yellow-onset event of the corpus.

    Args:
        use_truth: read ``d_true``/``v_true`` where the corpus has them (simulated data), else the
            measured ``d``/``v``.
        every: also sample each event every ``every`` seconds after onset while the light is still
            yellow and the vehicle still approaches faster than ``spec.min_speed`` (the samples of the
            decision model, :mod:`tlprob.policy.decision`); None: the onset only.
        with_undecided: also return the onsets of the events left out (one row each, ``decided``
            False and ``stop`` False), so that a caller can say where they were.

    Returns:
        ``(events, undecided)``: one row per event (and sample) with ``trip_id, run_id, signal_group,
        t_onset`` (s), ``t`` (s, the sample's time; ``t_onset`` at onset), ``elapsed`` (s since onset),
        ``d`` (m), ``v`` (m/s), ``tts`` (s), ``fv_present``, ``yellow`` (s, yellow duration) and
        ``stop`` (bool, the event's outcome), and with ``with_undecided`` ``decided`` (bool); and the
        number of events left out because the record ended first.
    """
    tr = corpus.tracks
    suffix = "_true" if use_truth and "d_true" in tr else ""
    d_all, v_all = tr[f"d{suffix}"].to_numpy(), tr[f"v{suffix}"].to_numpy()
    t_all, fv_all = tr["time"].to_numpy(), tr["fv_present"].to_numpy()
    trip_all = tr["trip_id"].to_numpy()
    timed = set(corpus.signals.keys)
    rows, undecided = [], 0
    for (run, group), idx in tr.groupby(["run_id", "signal_group"], sort=True).indices.items():
        if (int(run), str(group)) not in timed:
            continue
        start, end, phase = corpus.signals.intervals(run, group)
        yellow = phase == int(Phase.Y)
        onsets, durations = start[yellow], (end - start)[yellow]
        trip_ids, order, first, stop = rows_by_trip(trip_all[idx])
        by_trip = idx if order is None else idx[order]
        for trip_id, lo, hi in zip(trip_ids, first, stop):
            rows_i = by_trip[lo:hi]
            t = t_all[rows_i]
            inside = np.flatnonzero((onsets >= t[0]) & (onsets <= t[-1]))
            for j in inside:
                i = int(np.searchsorted(t, onsets[j] - 1e-6))
                if i >= len(t) or t[i] - onsets[j] > spec.max_sample_gap:
                    continue
                d, v = d_all[rows_i], v_all[rows_i]
                if d[i] <= 0 or v[i] <= spec.min_speed:
                    continue
                row = lambda k, stop, decided: (
                    trip_id,
                    run,
                    group,
                    onsets[j],
                    t[k],
                    t[k] - t[i],
                    d[k],
                    v[k],
                    d[k] / v[k],
                    bool(fv_all[rows_i][k]),
                    durations[j],
                    stop,
                    decided,
                )
                outcome, _ = outcomes(d[i + 1 :], v[i + 1 :], v[i], spec.stop_speed, spec.overshoot)
                if outcome == UNDECIDED:
                    undecided += 1
                    if with_undecided:
                        rows.append(row(i, False, False))
                    continue
                stop = bool(outcome == STOP)
                samples = [i]
                if every is not None:
                    for t_k in onsets[j] + every * np.arange(1, int(durations[j] / every) + 1):
                        k = int(np.searchsorted(t, t_k - 1e-6))
                        if k >= len(t) or t[k] - t_k > spec.max_sample_gap or t[k] >= onsets[j] + durations[j]:
                            break
                        if d[k] <= 0 or v[k] <= spec.min_speed:
                            break
                        samples.append(k)
                rows.extend(row(k, stop, True) for k in samples)
    events = pd.DataFrame(
        rows,
        columns=[
            "trip_id",
            "run_id",
            "signal_group",
            "t_onset",
            "t",
            "elapsed",
            "d",
            "v",
            "tts",
            "fv_present",
            "yellow",
            "stop",
            "decided",
        ],
    )
    return (events if with_undecided else events.drop(columns="decided")), undecided


def stop_fraction_table(events: pd.DataFrame, bins: tuple[float, ...] = TTS_BINS) -> pd.DataFrame:
    """Stop fraction and event count per time-to-stop-line bin ``[lo, hi)``."""
    cut = pd.cut(events["tts"], list(bins), right=False)
    table = events.groupby(cut, observed=False)["stop"].agg(stop_fraction="mean", events="size")
    table.index = [f"{iv.left:g}-{iv.right:g} s" for iv in table.index]
    table.index.name = "time to stop line"
    return table


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-3, prior: np.ndarray | None = None) -> np.ndarray:
    """Weights ``w`` (1 + F,) of ``P(y) = expit(w0 + X·w[1:])`` by L2-penalised maximum likelihood (BFGS).
    ``X`` (N, F) should be standardised for the penalty to be fair. Without ``prior`` the slopes shrink to 0
    and the intercept is free; with weights ``prior`` (1 + F,) every weight shrinks to its prior value."""
    from scipy.optimize import minimize
    from scipy.special import expit

    Z = np.column_stack([np.ones(len(X)), X])
    y = np.asarray(y, float)
    centre = np.zeros(Z.shape[1]) if prior is None else np.asarray(prior, float)
    mask = np.r_[0.0 if prior is None else 1.0, np.ones(Z.shape[1] - 1)]

    def nll(w):
        z = Z @ w
        return np.mean(np.logaddexp(0, z) - y * z) + l2 * np.sum(mask * (w - centre) ** 2)

    def grad(w):
        return Z.T @ (expit(Z @ w) - y) / len(y) + 2 * l2 * mask * (w - centre)

    return minimize(nll, centre, jac=grad, method="BFGS").x
