"""The paper's smoother as a baseline: Savitzky-Golay (least-squares polynomial) filters per trip.

Each quantity is smoothed with its own window and polynomial order; a speed can also come from
the derivative of the smoothed position and an acceleration from the derivative of the smoothed
speed. :func:`select_savgol` picks, per quantity, the candidate with the lowest RMSE against the
truth on validation trips (the paper's approach, given its best shot).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter

from tlprob.tracking.pipeline import lead_segments

#: quantity -> (measured column it is computed from, derivative order, sign)
CANDIDATE_SOURCES: dict[str, list[tuple[str, int, float]]] = {
    "d": [("d", 0, 1.0)],
    "v": [("v", 0, 1.0), ("d", 1, -1.0)],
    "a": [("a", 0, 1.0), ("v", 1, 1.0)],
    "fv_range": [("fv_range", 0, 1.0)],
    "fv_range_rate": [("fv_range_rate", 0, 1.0), ("fv_range", 1, 1.0)],
}
WINDOWS = (5, 7, 9, 11, 15, 21, 31, 41, 61, 81)
ORDERS = (1, 2, 3)


@dataclass(frozen=True)
class SavgolChoice:
    """One Savitzky-Golay setting: source column, derivative, sign, window (samples), polynomial order."""

    source: str
    deriv: int
    sign: float
    window: int
    order: int


def _segments(tracks: pd.DataFrame, quantity: str) -> list[np.ndarray]:
    if quantity.startswith("fv_"):
        return lead_segments(tracks)
    return list(tracks.groupby("trip_id", sort=False).indices.values())


def savgol_column(tracks: pd.DataFrame, quantity: str, choice: SavgolChoice, dt: float = 0.1) -> np.ndarray:
    """Savitzky-Golay estimate of ``quantity`` for every row (NaN where the quantity does not exist)."""
    x = tracks[choice.source].to_numpy(float)
    out = np.full(len(tracks), np.nan)
    for rows in _segments(tracks, quantity):
        n = len(rows)
        window = min(choice.window, n if n % 2 else n - 1)
        if window <= choice.order:
            out[rows] = x[rows] if choice.deriv == 0 else np.nan
            continue
        out[rows] = choice.sign * savgol_filter(
            x[rows], window, choice.order, deriv=choice.deriv, delta=dt, mode="interp"
        )
    if quantity == "v":
        out = np.maximum(out, 0.0)
    return out


def select_savgol(tracks: pd.DataFrame, quantities=tuple(CANDIDATE_SOURCES)) -> dict[str, SavgolChoice]:
    """The best setting per quantity on ``tracks`` (which must have ``<q>_true`` columns)."""
    best = {}
    for q in quantities:
        truth = tracks[f"{q}_true"].to_numpy(float)
        scores = []
        for source, deriv, sign in CANDIDATE_SOURCES[q]:
            for window in WINDOWS:
                for order in ORDERS:
                    if order < deriv + 1 or order >= window:
                        continue
                    choice = SavgolChoice(source, deriv, sign, window, order)
                    est = savgol_column(tracks, q, choice)
                    ok = np.isfinite(est) & np.isfinite(truth)
                    scores.append((float(np.sqrt(np.mean((est[ok] - truth[ok]) ** 2))), choice))
        best[q] = min(scores, key=lambda s: s[0])[1]
    return best
