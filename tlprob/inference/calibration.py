"""Recalibration of the particle forecasts and of the pass/stop probability.

*Trajectory intervals* (:class:`Recalibrator`), per variable and horizon step, fitted on windows the
policies were not trained on:

1. a *spread factor* ``s_k`` about the particle median (``x' = m + s_k (x - m)``), the factor that
   brings the coverage of the 50/80/90/95% central intervals closest to nominal on average -- a
   dispersion temperature that also rescales the whole particle cloud, so CRPS and NLL can be
   recomputed after recalibration;
2. *conformal margins* ``δ_{L,k}`` (split-conformal, Romano et al. 2019): the central interval of
   level L of the rescaled particles is widened (or narrowed) by the ``⌈(n+1)L⌉/n`` quantile of
   the validation nonconformity ``max(lo - y, y - hi)``, which makes it cover L on exchangeable data.

*Pass/stop*: Platt scaling of the logit of P(stop), fitted on yellow-onset events.

A :class:`Calibration` is both, fitted for one policy variant and stored beside the policies
(``calibration_<variant>.json``, written by ``tlprob calibrate``); the forecaster applies it to its
particle forecasts by default (:meth:`tlprob.Forecaster.forecast`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit, logit

from tlprob.errors import DataError

LEVELS = (0.5, 0.8, 0.9, 0.95)
SCALES = np.exp(np.linspace(np.log(0.3), np.log(5.0), 57))
#: The physical floor of each forecast variable, which rescaled particles and interval bounds keep:
#: none for the distance ``d`` (m), 0 for the speed ``v`` (m/s).
FLOORS = {"d": -np.inf, "v": 0.0}


def particle_quantiles(samples: np.ndarray, q, axis: int = 1) -> np.ndarray:
    """``np.quantile(samples, q, axis=axis)`` (its default, linear interpolation; float64 out, NaN where a
    slice holds a NaN), bit for bit, from one sort of the particles: numpy selects each quantile's order
    statistics anew, which for many quantiles of (B, P, F) particles costs several sorts.

    Args:
        samples: particles, e.g. (B, P, F) with the particles along ``axis``.
        q: probabilities in [0, 1], a sequence (Q,).

    Returns:
        (Q, ...) the quantiles, ``samples``' shape without ``axis``.
    """
    q = np.atleast_1d(np.asarray(q, float))
    x = np.moveaxis(np.sort(samples, axis=axis), axis, 0)
    n = x.shape[0]
    virtual = (n - 1) * q
    below = np.floor(virtual)
    above = below + 1
    below[virtual >= n - 1], above[virtual >= n - 1] = -1, -1
    below[virtual < 0], above[virtual < 0] = 0, 0
    gamma = (virtual - below).reshape(q.shape + (1,) * (x.ndim - 1))
    lo, hi = x[below.astype(np.intp)], x[above.astype(np.intp)]
    diff = hi - lo
    out = np.add(lo, diff * gamma)
    np.subtract(hi, diff * (1 - gamma), out=out, where=gamma >= 0.5, casting="unsafe")
    last = x[-1]
    return np.where(np.isnan(last), last, out) if np.issubdtype(x.dtype, np.inexact) else out


def quantile_bounds(samples: np.ndarray, levels=LEVELS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median (B, F) and the central intervals' lower and upper quantiles (L, B, F) of the particles
    (B, P, F), per window: what :meth:`Recalibrator.fit_bounds` is fitted on."""
    q = particle_quantiles(samples, [0.5] + [(1 - p) / 2 for p in levels] + [(1 + p) / 2 for p in levels])
    n = len(levels)
    return q[0], q[1 : 1 + n], q[1 + n :]


@dataclass
class Recalibrator:
    """Spread factors (F,) and conformal margins {level: (F,)} of one variable, whose rescaled particles
    and interval bounds are kept at or above ``floor`` (:data:`FLOORS`): fitted on the same floored
    bounds it gives, so a speed interval of stopped vehicles is not narrowed past the speed they have."""

    scale: np.ndarray
    margins: dict
    floor: float = -np.inf

    @classmethod
    def fit(cls, samples: np.ndarray, truth: np.ndarray, levels=LEVELS, floor: float = -np.inf) -> Recalibrator:
        """Fit on validation particles (B, P, F) and truth (B, F)."""
        return cls.fit_bounds(quantile_bounds(samples, levels), truth, levels, floor)

    @classmethod
    def fit_bounds(cls, bounds: tuple, truth: np.ndarray, levels=LEVELS, floor: float = -np.inf) -> Recalibrator:
        """Fit on the :func:`quantile_bounds` of validation particles (for ``levels``) and truth (B, F)."""
        med, lo, hi = bounds
        scaled = lambda s, q: np.maximum(med + s * (q - med), floor)
        lv = np.asarray(levels)[:, None]
        best = np.ones(truth.shape[1])
        err_best = np.full(truth.shape[1], np.inf)
        for s in SCALES:
            cover = ((truth >= scaled(s, lo)) & (truth <= scaled(s, hi))).mean(1)  # (L, F)
            err = np.abs(cover - lv).mean(0)
            better = err < err_best
            best, err_best = np.where(better, s, best), np.where(better, err, err_best)
        n = len(truth)
        margins = {}
        for i, level in enumerate(levels):
            score = np.maximum(scaled(best, lo[i]) - truth, truth - scaled(best, hi[i]))
            rank = min(1.0, np.ceil((n + 1) * level) / n)
            margins[level] = np.quantile(score, rank, axis=0, method="higher")
        return cls(best, margins, floor)

    def upto(self, steps: int) -> Recalibrator:
        """The factors and margins of the first ``steps`` horizon steps; past the last fitted step, the
        last step's are held."""
        at = np.minimum(np.arange(steps), len(self.scale) - 1)
        return Recalibrator(self.scale[at], {level: m[at] for level, m in self.margins.items()}, self.floor)

    def apply(self, samples: np.ndarray) -> np.ndarray:
        """Rescaled particles (B, P, F), kept at or above the floor."""
        med = np.median(samples, axis=1, keepdims=True)
        return np.maximum(med + self.scale[None, None, :] * (samples - med), self.floor)

    def interval(self, samples: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
        """The recalibrated central interval of ``level`` (B, F) each, from raw particles."""
        med, lo, hi = quantile_bounds(samples, (level,))
        s, delta = self.scale[None, :], self.margins[level][None, :]
        bound = lambda q, sign: np.maximum(np.maximum(med + s * (q - med), self.floor) + sign * delta, self.floor)
        return bound(lo[0], -1), bound(hi[0], 1)


#: Platt scaling needs at least this many events, and this many of each outcome among them: with one
#: outcome alone its maximum-likelihood map sends every probability to that outcome.
PLATT_MIN_EVENTS, PLATT_MIN_PER_OUTCOME = 30, 5


def fit_platt(
    prob: np.ndarray,
    outcome: np.ndarray,
    source: str = "pass/stop events",
    if_stop: np.ndarray | None = None,
    if_go: np.ndarray | None = None,
) -> tuple[float, float]:
    """Platt scaling ``p' = expit(a·logit(p) + b)``, fitted by maximum likelihood.

    With ``if_stop`` and ``if_go`` (per event, the shares of the particles of either intent that end
    stop-bound: how well the rollouts keep their intent) the map is fitted for what it feeds: a forecast
    whose intents are drawn from ``p'`` is stop-bound with probability ``p'·if_stop + (1 - p')·if_go``,
    and that is what is made to match ``outcome`` (missing shares count as kept: 1 and 0).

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
    kept = if_stop is None
    s = np.ones_like(z) if kept else np.nan_to_num(np.asarray(if_stop, float), nan=1.0)
    g = np.zeros_like(z) if kept else np.nan_to_num(np.asarray(if_go, float), nan=0.0)

    def nll(ab):
        c = expit(ab[0] * z + ab[1])
        p = np.clip(c * s + (1 - c) * g, 1e-9, 1 - 1e-9)
        return -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p))

    a, b = minimize(nll, [1.0, 0.0], method="Nelder-Mead").x
    return float(a), float(b)


def apply_platt(prob: np.ndarray, ab: tuple[float, float]) -> np.ndarray:
    """Recalibrated probabilities ``expit(a·logit(p) + b)`` with ``ab = (a, b)`` from :func:`fit_platt`.

    ``prob`` is clipped to [1e-4, 1 - 1e-4] first, as in the fit.
    """
    return expit(ab[0] * logit(np.clip(prob, 1e-4, 1 - 1e-4)) + ab[1])


#: The file a :class:`Calibration` of a variant is stored in, in the models directory.
FILE_NAME = "calibration_{variant}.json"
FORMAT_VERSION = 1


@dataclass
class Calibration:
    """The recalibration of one policy variant's particle forecasts (``calibration_<variant>.json``).

    Applied to a forecast (:meth:`apply`): ``d`` (m) and ``v`` (m/s) of each horizon step are rescaled
    about the step's particle median by the spread factor of :attr:`d` and :attr:`v` (``v`` then floored
    at 0, as in the fit: :data:`FLOORS`); the central intervals of the fitted levels are widened by the
    conformal margins (:meth:`tlprob.inference.forecast.Forecast.interval`); P(stop) of a driver
    deciding at a yellow light is Platt-scaled before the forecaster weights the modes to it
    (:meth:`p_stop`). Beyond the last fitted step the last step's factor and margins hold.

    Attributes:
        variant, fv_variant: the HV and front-vehicle policies (context variants) it was fitted for.
        dt: horizon step, s.
        d, v: per horizon step, the :class:`Recalibrator` of ``d`` and of ``v``.
        platt: ``(a, b)`` of :func:`apply_platt`, or None where there were too few events to fit it.
        fitted_on: what it was fitted on: corpus, splits, windows and events (JSON-ready).
    """

    variant: str
    fv_variant: str
    dt: float
    d: Recalibrator
    v: Recalibrator
    platt: tuple[float, float] | None = None
    fitted_on: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """Horizon steps fitted."""
        return len(self.d.scale)

    def apply(self, d: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The particles ``d``, ``v`` (B, P, F) rescaled per horizon step."""
        steps = d.shape[-1]
        return tuple(
            getattr(self, var).upto(steps).apply(x).astype(x.dtype, copy=False) for var, x in (("d", d), ("v", v))
        )

    def margins(self, steps: int) -> dict:
        """The conformal margins {"d": {level: (F,)}, "v": {...}} of the first ``steps`` steps (m, m/s)."""
        return {var: getattr(self, var).upto(steps).margins for var in ("d", "v")}

    def p_stop(self, p: np.ndarray) -> np.ndarray:
        """Platt-scaled P(stop) of deciding drivers (unchanged without a Platt fit)."""
        return np.asarray(p, float) if self.platt is None else apply_platt(p, self.platt)

    def stop_bound(self, p: np.ndarray, if_stop: np.ndarray, if_go: np.ndarray) -> np.ndarray:
        """The stop-bound share of a forecast whose intents are drawn from ``p_stop(p)``, from the shares of
        either intent's particles that end stop-bound (:func:`fit_platt`; missing ones count as kept)."""
        c = self.p_stop(p)
        return c * np.nan_to_num(np.asarray(if_stop, float), nan=1.0) + (1 - c) * np.nan_to_num(
            np.asarray(if_go, float), nan=0.0
        )

    def summary(self) -> dict:
        """What a forecast's ``meta["calibration"]`` records: the variants, steps and what it was fitted on."""
        return {
            "variant": self.variant,
            "fv_variant": self.fv_variant,
            "steps": self.steps,
            "platt": self.platt is not None,
        } | self.fitted_on

    def save(self, directory: str | Path) -> Path:
        """Write ``directory/calibration_<variant>.json``."""
        from tlprob.data.io import atomic_write

        path = Path(directory) / FILE_NAME.format(variant=self.variant)
        recal = lambda r: {
            "scale": r.scale.tolist(),
            "margins": {str(level): m.tolist() for level, m in r.margins.items()},
            "floor": float(r.floor) if np.isfinite(r.floor) else None,
        }
        text = json.dumps(
            {
                "format_version": FORMAT_VERSION,
                "variant": self.variant,
                "fv_variant": self.fv_variant,
                "dt": self.dt,
                "d": recal(self.d),
                "v": recal(self.v),
                "platt": None if self.platt is None else list(self.platt),
                "fitted_on": self.fitted_on,
            },
            indent=1,
        )
        atomic_write(path, lambda tmp: Path(tmp).write_text(text))
        return path

    @classmethod
    def load(cls, directory: str | Path, variant: str) -> Calibration | None:
        """The calibration of ``variant`` in ``directory``; None where the directory has none.

        Raises:
            DataError: (``bad_model_file``) the file is not one this version wrote.
        """
        path = Path(directory) / FILE_NAME.format(variant=variant)
        if not path.is_file():
            return None
        try:
            raw = json.loads(path.read_text())
            recal = lambda r: Recalibrator(
                np.asarray(r["scale"], float),
                {float(level): np.asarray(m, float) for level, m in r["margins"].items()},
                -np.inf if r["floor"] is None else float(r["floor"]),
            )
            d, v = recal(raw["d"]), recal(raw["v"])
            ok = raw["format_version"] == FORMAT_VERSION and raw["variant"] == variant
            ok = ok and len(d.scale) == len(v.scale) > 0
            ok = ok and all(len(m) == len(d.scale) for r in (d, v) for m in r.margins.values())
            platt = None if raw["platt"] is None else (float(raw["platt"][0]), float(raw["platt"][1]))
            calibration = cls(variant, raw["fv_variant"], float(raw["dt"]), d, v, platt, raw.get("fitted_on", {}))
        except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
            raise DataError("bad_model_file", f"cannot read the calibration ({exc})", source=str(path)) from None
        if not ok:
            raise DataError(
                "bad_model_file", f"not a calibration of {variant} of this tlprob version", source=str(path)
            )
        return calibration
