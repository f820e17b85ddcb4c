"""How far a forecast's inputs lie from the policies' training data: a per-vehicle out-of-distribution score.

The inputs at the forecast origin t0 (:data:`FEATURES`, NaN where one does not apply): speed (m/s),
distance to the stop line (m), the elapsed time of the signal phase it is in, one feature per phase
G, Y, R (s), the front vehicle's gap ``d - fv_d`` (m) and closing speed ``v - fv_v`` (m/s) where there
is one, the deceleration needed to stop at the line ``v² / 2d`` (m/s², approaching vehicles) and the
time of day (h).

:class:`OODModel` stores each feature's training quantiles (``ood.json`` beside the policies). A
vehicle's rank in a feature is the training share below its value, ``u`` (the mid-rank where training
values equal it: a standing vehicle's speed 0 ranks in the middle of the training's many zeros); its
*tail* ``2 min(u, 1 - u)`` is 1 at the training median and 0 at or beyond the training extremes. The
score is ``1 -`` the smallest tail over the features the vehicle has: 0.99 means some input lies in
the outer 1 % of what the policies were trained on, 1 that it lies at or beyond the training range.
Forecasts flag vehicles at or above :data:`OOD_THRESHOLD`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tlprob.data.schema import Phase
from tlprob.errors import DataError

#: The features scored, in order.
FEATURES = ("v", "d", "elapsed_G", "elapsed_Y", "elapsed_R", "fv_gap", "fv_closing", "needed_decel", "tod")

#: Vehicles with a score at or above this are flagged out of distribution: some input in the outer 0.2 %
#: of the training values, or beyond them.
OOD_THRESHOLD = 0.998

#: Quantile levels stored per feature.
LEVELS = np.linspace(0.0, 1.0, 1001)

FILE_NAME = "ood.json"
FORMAT_VERSION = 1


def features(d_hist, v_hist, fv_present, fv_d_hist, fv_v_hist, phase0, elapsed0, tod) -> np.ndarray:
    """The (B, len(FEATURES)) inputs of B vehicles at t0: histories (B, H) (their last sample is t0), the
    phase code and its elapsed time at t0 (B,), the time of day (B,); NaN where a feature does not apply."""
    d, v = np.asarray(d_hist, float)[:, -1], np.asarray(v_hist, float)[:, -1]
    B = len(d)
    fv = np.asarray(fv_present, bool)
    out = np.full((B, len(FEATURES)), np.nan)
    out[:, 0], out[:, 1], out[:, 8] = v, d, np.asarray(tod, float)
    phase0, elapsed0 = np.asarray(phase0), np.asarray(elapsed0, float)
    for column, phase in ((2, Phase.G), (3, Phase.Y), (4, Phase.R)):
        out[:, column] = np.where(phase0 == int(phase), elapsed0, np.nan)
    out[:, 5] = np.where(fv, d - np.asarray(fv_d_hist, float)[:, -1], np.nan)
    out[:, 6] = np.where(fv, v - np.asarray(fv_v_hist, float)[:, -1], np.nan)
    approaching = d > 0.5
    out[:, 7] = np.where(approaching, v**2 / (2 * np.where(approaching, d, 1.0)), np.nan)
    return out


@dataclass
class OODModel:
    """Training quantiles (len(FEATURES), len(LEVELS)) of each feature, and what they were fitted on."""

    quantiles: np.ndarray
    fitted_on: dict

    @classmethod
    def fit(cls, x: np.ndarray, fitted_on: dict | None = None) -> OODModel:
        """The quantiles of the feature rows ``x`` (N, len(FEATURES)) (NaN: not applicable)."""
        q = np.full((len(FEATURES), len(LEVELS)), np.nan)
        counts = {}
        for j, name in enumerate(FEATURES):
            col = x[:, j][np.isfinite(x[:, j])]
            counts[name] = len(col)
            if len(col):
                q[j] = np.quantile(col, LEVELS)
        return cls(q, (fitted_on or {}) | {"values_per_feature": counts})

    def median(self, feature: str) -> float:
        """The training median of ``feature`` (one of :data:`FEATURES`); NaN where it had no values."""
        return float(np.interp(0.5, LEVELS, self.quantiles[FEATURES.index(feature)]))

    def score(self, x: np.ndarray) -> np.ndarray:
        """The score (B,) of the feature rows ``x`` (B, len(FEATURES)): see the module's docs; NaN for a
        vehicle without any feature the model has quantiles of."""
        tails = np.full(x.shape, np.nan)
        for j in range(len(FEATURES)):
            q = self.quantiles[j]
            if not np.isfinite(q).all():
                continue
            u = _rank(x[:, j], q)
            tail = 2 * np.minimum(u, 1 - u)
            tails[:, j] = np.where((x[:, j] < q[0]) | (x[:, j] > q[-1]), 0.0, tail)  # beyond the training range
            tails[~np.isfinite(x[:, j]), j] = np.nan
        has = np.isfinite(tails).any(1)
        return np.where(has, 1 - np.nanmin(np.where(has[:, None], tails, 1.0), axis=1), np.nan)

    def save(self, directory: str | Path) -> Path:
        """Write ``directory/ood.json``."""
        from tlprob.data.io import atomic_write

        path = Path(directory) / FILE_NAME
        text = json.dumps(
            {
                "format_version": FORMAT_VERSION,
                "features": list(FEATURES),
                "levels": len(LEVELS),
                "quantiles": np.where(np.isfinite(self.quantiles), self.quantiles, None).tolist(),
                "fitted_on": self.fitted_on,
            }
        )
        atomic_write(path, lambda tmp: Path(tmp).write_text(text))
        return path

    @classmethod
    def load(cls, directory: str | Path) -> OODModel | None:
        """The model of ``directory/ood.json``; None where the directory has none.

        Raises:
            DataError: (``bad_model_file``) the file is not one this version wrote.
        """
        path = Path(directory) / FILE_NAME
        if not path.is_file():
            return None
        try:
            raw = json.loads(path.read_text())
            q = np.array(raw["quantiles"], dtype=float)
            ok = raw["format_version"] == FORMAT_VERSION and tuple(raw["features"]) == FEATURES
            ok = ok and q.shape == (len(FEATURES), len(LEVELS))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise DataError("bad_model_file", f"cannot read the OOD quantiles ({exc})", source=str(path)) from None
        if not ok:
            raise DataError("bad_model_file", "not an OOD file of this tlprob version", source=str(path))
        return cls(q, raw.get("fitted_on", {}))


def _rank(x: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The training share below each value of ``x`` from the quantiles ``q`` at :data:`LEVELS`: interpolated
    between them, and the mid-rank of the levels a value equals (a point mass of the training values)."""
    first = np.clip(np.searchsorted(q, x, "left"), 0, len(q) - 1)
    last = np.clip(np.searchsorted(q, x, "right") - 1, 0, len(q) - 1)
    tied = q[first] == x
    return np.where(tied, (LEVELS[first] + LEVELS[last]) / 2, np.interp(x, q, LEVELS))
