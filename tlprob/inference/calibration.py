"""Recalibration of the particle forecasts and of the pass/stop probability.

*Trajectory intervals* (:class:`Recalibrator`), per variable and horizon step, fitted on
validation windows:

1. a *spread factor* ``s_k`` about the particle median (``x' = m + s_k (x - m)``), the factor that
   brings the coverage of the 50/80/90/95% central intervals closest to nominal on average -- a
   dispersion temperature that also rescales the whole particle cloud, so CRPS and NLL can be
   recomputed after recalibration;
2. *conformal margins* ``δ_{L,k}`` (split-conformal, Romano et al. 2019): the central interval of
   level L of the rescaled particles is widened (or narrowed) by the ``⌈(n+1)L⌉/n`` quantile of
   the validation nonconformity ``max(lo - y, y - hi)``, which makes it cover L on exchangeable data.

*Pass/stop*: Platt scaling of the logit of P(stop), fitted on validation events.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit, logit

from tlprob.errors import DataError
from tlprob.policy.decision import fit_logistic

LEVELS = (0.5, 0.8, 0.9, 0.95)
SCALES = np.exp(np.linspace(np.log(0.3), np.log(5.0), 57))


def quantile_bounds(samples: np.ndarray, levels=LEVELS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median (B, F) and the central intervals' lower and upper quantiles (L, B, F) of the particles
    (B, P, F), per window: what :meth:`Recalibrator.fit_bounds` is fitted on."""
    q = np.quantile(samples, [0.5] + [(1 - p) / 2 for p in levels] + [(1 + p) / 2 for p in levels], axis=1)
    n = len(levels)
    return q[0], q[1 : 1 + n], q[1 + n :]


@dataclass
class Recalibrator:
    """Spread factors (F,) and conformal margins {level: (F,)} of one variable."""

    scale: np.ndarray
    margins: dict

    @classmethod
    def fit(cls, samples: np.ndarray, truth: np.ndarray, levels=LEVELS) -> Recalibrator:
        """Fit on validation particles (B, P, F) and truth (B, F)."""
        return cls.fit_bounds(quantile_bounds(samples, levels), truth, levels)

    @classmethod
    def fit_bounds(cls, bounds: tuple, truth: np.ndarray, levels=LEVELS) -> Recalibrator:
        """Fit on the :func:`quantile_bounds` of validation particles (for ``levels``) and truth (B, F)."""
        med, lo, hi = bounds
        lv = np.asarray(levels)[:, None]
        best = np.ones(truth.shape[1])
        err_best = np.full(truth.shape[1], np.inf)
        for s in SCALES:
            cover = ((truth >= med + s * (lo - med)) & (truth <= med + s * (hi - med))).mean(1)  # (L, F)
            err = np.abs(cover - lv).mean(0)
            better = err < err_best
            best, err_best = np.where(better, s, best), np.where(better, err, err_best)
        n = len(truth)
        margins = {}
        for i, level in enumerate(levels):
            score = np.maximum(med + best * (lo[i] - med) - truth, truth - (med + best * (hi[i] - med)))
            rank = min(1.0, np.ceil((n + 1) * level) / n)
            margins[level] = np.quantile(score, rank, axis=0, method="higher")
        return cls(best, margins)

    def apply(self, samples: np.ndarray) -> np.ndarray:
        """Rescaled particles (B, P, F)."""
        med = np.median(samples, axis=1, keepdims=True)
        return med + self.scale[None, None, :] * (samples - med)

    def interval(self, samples: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
        """The recalibrated central interval of ``level`` (B, F) each, from raw particles."""
        med, lo, hi = quantile_bounds(samples, (level,))
        s, delta = self.scale[None, :], self.margins[level][None, :]
        return med + s * (lo[0] - med) - delta, med + s * (hi[0] - med) + delta


#: Platt scaling needs at least this many events, and this many of each outcome among them: with one
#: outcome alone its maximum-likelihood map sends every probability to that outcome.
PLATT_MIN_EVENTS, PLATT_MIN_PER_OUTCOME = 30, 5


def fit_platt(prob: np.ndarray, outcome: np.ndarray, source: str = "pass/stop events") -> tuple[float, float]:
    """Platt scaling ``p' = expit(a·logit(p) + b)``, fitted by maximum likelihood.

    Raises:
        DataError: (rule ``too_short``) fewer than :data:`PLATT_MIN_EVENTS` events, or fewer than
            :data:`PLATT_MIN_PER_OUTCOME` of either outcome; ``source`` names them in the message.
    """
    y = np.asarray(outcome, float)
    n_true = int(y.sum())
    if len(y) < PLATT_MIN_EVENTS or min(n_true, len(y) - n_true) < PLATT_MIN_PER_OUTCOME:
        raise DataError(
            "too_short",
            f"Platt scaling needs at least {PLATT_MIN_EVENTS} events with {PLATT_MIN_PER_OUTCOME} "
            f"of each outcome; got {len(y)} events, {n_true} of them stops",
            source=source,
        )
    z = logit(np.clip(prob, 1e-4, 1 - 1e-4))

    def nll(ab):
        p = np.clip(expit(ab[0] * z + ab[1]), 1e-9, 1 - 1e-9)
        return -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p))

    a, b = minimize(nll, [1.0, 0.0], method="Nelder-Mead").x
    return float(a), float(b)


def apply_platt(prob: np.ndarray, ab: tuple[float, float]) -> np.ndarray:
    """Recalibrated probabilities ``expit(a·logit(p) + b)`` with ``ab = (a, b)`` from :func:`fit_platt`.

    ``prob`` is clipped to [1e-4, 1 - 1e-4] first, as in the fit.
    """
    return expit(ab[0] * logit(np.clip(prob, 1e-4, 1 - 1e-4)) + ab[1])


@dataclass
class LogisticStopModel:
    """The dilemma-zone standard: ``P(stop) = expit(w0 + w1·tts + w2·v)`` at yellow onset."""

    w: np.ndarray

    @classmethod
    def fit(cls, tts: np.ndarray, v: np.ndarray, stop: np.ndarray, l2: float = 1e-3) -> LogisticStopModel:
        """Fit the weights by L2-penalised maximum likelihood (BFGS).

        Args:
            tts: (N,) time to the stop line at yellow onset, d / v, s.
            v: (N,) speed at yellow onset, m/s.
            stop: (N,) whether the vehicle stopped (bool or 0/1).
            l2: penalty on the squared slopes ``w1, w2`` (the intercept is not penalised).
        """
        return cls(fit_logistic(np.column_stack([tts, v]), stop, l2))

    def predict(self, tts: np.ndarray, v: np.ndarray) -> np.ndarray:
        """P(stop) for times to the stop line ``tts`` (s) and speeds ``v`` (m/s) at yellow onset, broadcast together."""
        return expit(self.w[0] + self.w[1] * np.asarray(tts) + self.w[2] * np.asarray(v))
