"""The reference trackers on filterpy: one track at a time, and the online tracker for live use.

:func:`run_track` filters one track with filterpy's ``KalmanFilter`` (sequential scalar updates,
Joseph form) and smooths it with ``rts_smoother``; :mod:`tlprob.tracking.batch` computes the same
numbers for thousands of tracks at once and is tested against it. Per step:

1. predict with ``F, Q`` of the actual step ``dt`` (irregular steps and dropouts need nothing else);
2. update with each measured component in turn: an innovation beyond ``gate`` standard deviations
   is an outlier, rejected and counted; a censored speed reading enters as its equivalent Gaussian
   pseudo-measurement; ``reinit_after`` consecutive rejected positions re-initialise the track
   from the measurement (a lost track, or for the lead a cut-in);
The smoother runs on each stretch between re-initialisations. The filter itself is Gaussian and
unconstrained; the speed estimates handed out (``TrackResult``, ``OnlineTracker.ego_mean``) are
clipped at 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from tlprob.errors import DataError
from tlprob.tracking.models import StateSpace, TrackerParams, censored_pseudo_measurement, log_ndtr


@dataclass
class TrackResult:
    """Estimates of one track of n steps.

    Attributes:
        x_filt, P_filt: filtered means (n, dim) and covariances (n, dim, dim) (``dim`` of the model: 3,
            or 4 with the GPS bias); speeds clipped at 0.
        x_smooth, P_smooth: RTS-smoothed means and covariances.
        rejected: (n, 3) measurement components rejected as outliers.
        start: (n,) steps where the track (re)started from a measurement.
        loglik: log-likelihood of the measurements under the model (innovations and censored readings).
    """

    x_filt: np.ndarray
    P_filt: np.ndarray
    x_smooth: np.ndarray
    P_smooth: np.ndarray
    rejected: np.ndarray
    start: np.ndarray
    loglik: float


def check_measurements(times: np.ndarray, z: np.ndarray, source: str = "track") -> None:
    """Refuse what no estimate can come from: time not strictly increasing, infinite values."""
    if times.ndim != 1 or z.shape != (len(times), 3):
        raise ValueError(f"times must be (n,) and z (n, 3); got {times.shape} and {z.shape}")
    back = np.flatnonzero(np.diff(times) <= 0)
    if back.size:
        k = int(back[0]) + 1
        raise DataError(
            "time_not_increasing", f"time goes from {times[k - 1]} to {times[k]} s", source=source, row=k, column="time"
        )
    bad = np.argwhere(np.isinf(z))
    if bad.size:
        raise DataError("out_of_range", "a measurement is infinite", source=source, row=int(bad[0, 0]))


def _start(model: StateSpace, z: np.ndarray) -> KalmanFilter:
    """A new filterpy filter initialised from measurement ``z``."""
    kf = KalmanFilter(dim_x=model.dim, dim_z=1)
    x0, P0 = model.initial(z)
    kf.x, kf.P = x0[:, None].copy(), P0.copy()
    return kf


def _step(
    kf: KalmanFilter, model: StateSpace, F: np.ndarray, Q: np.ndarray, z: np.ndarray, streak: np.ndarray
) -> tuple[np.ndarray, float]:
    """Predict with ``F, Q``, then update with each measured component of ``z`` in turn.

    Args:
        streak: (4,) consecutive rejections so far per component, and the censored speed readings in
            a row (``streak[3]``), updated in place. A rate or
            acceleration is rejected only if the previous one was not (a lone spike is an outlier,
            two in a row are a manoeuvre); positions are rejected until the track is re-initialised.

    Returns:
        ``(rejected, loglik)``: the (3,) components rejected as outliers, and the log-likelihood
        of the accepted components (innovations; a censored speed counts as ``log Φ``).
    """
    kf.predict(F=F, Q=Q)
    rejected, loglik = np.zeros(3, dtype=bool), 0.0
    for j in range(3):
        if not (np.isfinite(z[j]) and np.isfinite(model.sigmas[j])):
            continue
        H, r = model.H[j : j + 1], model.sigmas[j] ** 2
        if j == 1 and model.censor is not None:
            streak[3] = streak[3] + 1 if z[j] <= model.censor else 0
        if j == 1 and model.censor is not None and z[j] <= model.censor:
            loglik += float(log_ndtr((model.censor - kf.x[1, 0]) / np.sqrt(kf.P[1, 1] + r)))
            if streak[3] > model.standstill_after:  # at rest: a zero-velocity update
                kf.update(np.array([[0.0]]), R=np.array([[r]]), H=H)
                continue
            zc, rc, informative = censored_pseudo_measurement(kf.x[1, 0], kf.P[1, 1], model.censor, model.sigmas[1])
            if informative:
                kf.update(np.array([[float(zc)]]), R=np.array([[float(rc)]]), H=H)
            continue
        y, S = z[j] - (H @ kf.x).item(), (H @ kf.P @ H.T).item() + r  # y = z - Hx, S = HPH' + R
        if y * y > model.gate**2 * S and (j == 0 or streak[j] == 0):
            rejected[j] = True
            streak[j] += 1
            continue
        streak[j] = 0
        loglik += -0.5 * (np.log(2 * np.pi * S) + y * y / S)
        kf.update(np.array([[z[j]]]), R=np.array([[r]]), H=H)  # Joseph form inside filterpy
    return rejected, loglik


def project(x: np.ndarray, model: StateSpace) -> np.ndarray:
    """Estimates (..., dim) clipped to what is physically possible (ego speed >= 0)."""
    if model.nonnegative_rate:
        x = x.copy()
        x[..., 1] = np.maximum(x[..., 1], 0.0)
    return x


def run_track(model: StateSpace, times: np.ndarray, z: np.ndarray) -> TrackResult:
    """Filter and smooth one track with filterpy.

    Args:
        model: the ego or lead model (:meth:`TrackerParams.ego` / ``lead``).
        times: (n,) strictly increasing sample times, s.
        z: (n, 3) measurements of the three state components; NaN where not measured.
    """
    times = np.asarray(times, float)
    z = np.asarray(z, float)
    check_measurements(times, z)
    n, m = len(times), model.dim
    xs, Ps = np.zeros((n, m)), np.zeros((n, m, m))
    Fs, Qs = np.tile(np.eye(m), (n, 1, 1)), np.zeros((n, m, m))
    rejected = np.zeros((n, 3), dtype=bool)
    start = np.zeros(n, dtype=bool)
    start[0] = True
    kf = _start(model, z[0])
    streak, loglik = np.zeros(4, dtype=int), 0.0
    for k in range(1, n + 1):
        xs[k - 1], Ps[k - 1] = kf.x[:, 0], kf.P
        if k == n:
            break
        Fs[k], Qs[k] = model.transition(times[k] - times[k - 1])
        rejected[k], ll = _step(kf, model, Fs[k], Qs[k], z[k], streak)
        loglik += ll
        if streak[0] >= model.reinit_after:
            start[k], streak[:] = True, 0
            kf = _start(model, z[k])
    x_s, P_s = xs.copy(), Ps.copy()
    bounds = list(np.flatnonzero(start)) + [n]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a > 1:
            x_s[a:b], P_s[a:b], _, _ = kf.rts_smoother(xs[a:b], Ps[a:b], Fs=Fs[a:b], Qs=Qs[a:b])
    return TrackResult(project(xs, model), Ps, project(x_s, model), P_s, rejected, start, loglik)


class OnlineTracker:
    """Live tracking of the ego vehicle and its lead, one measurement time at a time (filterpy).

    Call :meth:`update` as measurements arrive; read :attr:`ego_mean`/:attr:`ego_cov` (``[d, v,
    a]``) and :attr:`lead_mean`/:attr:`lead_cov` (``[r, ṙ, a_r]``, ``None`` without a lead).
    A lead track starts when a front vehicle appears, restarts when its id changes or its range
    jumps (a cut-in), and ends when it disappears.

    Example:
        >>> tracker = OnlineTracker()
        >>> for t, d, v in [(0.0, 50.0, 10.0), (0.1, 49.0, 10.0), (0.2, 48.0, 10.0)]:
        ...     _ = tracker.update(t, d=d, v=v)
        >>> round(float(tracker.ego_mean[0]), 0), tracker.lead_mean is None
        (48.0, True)
    """

    def __init__(self, params: TrackerParams = TrackerParams()):
        self.params = params
        self._ego, self._lead = params.ego(), params.lead()
        self._ego_kf: KalmanFilter | None = None
        self._lead_kf: KalmanFilter | None = None
        self._lead_id: int | None = None
        self._t: float | None = None
        self._streak = {"ego": np.zeros(4, dtype=int), "lead": np.zeros(4, dtype=int)}
        self.outliers = {"d": 0, "v": 0, "a": 0, "fv_range": 0, "fv_range_rate": 0}
        self.restarts = {"ego": 0, "lead": 0}

    @property
    def time(self) -> float | None:
        """Time of the last :meth:`update`, s; None before the first."""
        return self._t

    @property
    def ego_mean(self) -> np.ndarray | None:
        """``[d, v, a]`` (m, m/s, m/s²), speed clipped at 0."""
        return None if self._ego_kf is None else project(self._ego_kf.x[:3, 0], self._ego)

    @property
    def ego_cov(self) -> np.ndarray | None:
        """(3, 3) covariance of the filter's ``[d, v, a]`` (SI units, speed not clipped; with a GPS bias
        state, its uncertainty included), a copy; None before the first update."""
        return None if self._ego_kf is None else self._ego_kf.P[:3, :3].copy()

    @property
    def lead_mean(self) -> np.ndarray | None:
        """``[r, ṙ, a_r]`` of the current lead (m, m/s, m/s²), a copy; None while no front vehicle is detected."""
        return None if self._lead_kf is None else self._lead_kf.x[:, 0].copy()

    @property
    def lead_cov(self) -> np.ndarray | None:
        """(3, 3) covariance of :attr:`lead_mean` (SI units), a copy; None while no front vehicle is detected."""
        return None if self._lead_kf is None else self._lead_kf.P.copy()

    def update(
        self,
        t: float,
        d: float | None = None,
        v: float | None = None,
        a: float | None = None,
        fv_range: float | None = None,
        fv_range_rate: float | None = None,
        fv_id: int | None = None,
    ) -> OnlineTracker:
        """Take the measurements of time ``t`` (s); ``None`` marks a component not measured.

        ``fv_range is None`` means no front vehicle is detected. Raises :class:`DataError` for NaN
        or infinite values, a negative speed or range, or time that does not increase.
        """
        values = {"d": d, "v": v, "a": a, "fv_range": fv_range, "fv_range_rate": fv_range_rate}
        for name, x in values.items():
            if x is not None and not np.isfinite(x):
                raise DataError(
                    "nan" if np.isnan(x) else "out_of_range",
                    f"{name}={x} is not a number; pass None for a component that was not measured",
                    source="OnlineTracker",
                    column=name,
                )
        if v is not None and v < 0:
            raise DataError("negative_speed", f"speed {v} m/s is below 0", source="OnlineTracker", column="v")
        if fv_range is not None and fv_range <= 0:
            raise DataError(
                "out_of_range", f"range {fv_range} m must be > 0", source="OnlineTracker", column="fv_range"
            )
        if self._t is not None and t <= self._t:
            raise DataError(
                "time_not_increasing", f"time {t} s is not after {self._t} s", source="OnlineTracker", column="time"
            )
        dt = None if self._t is None else t - self._t
        self._t = t
        nan = np.nan
        ego_z = np.array([nan if d is None else d, nan if v is None else v, nan if a is None else a])
        self._ego_kf = self._advance("ego", self._ego, self._ego_kf, dt, ego_z, ("d", "v", "a"))
        if fv_range is None:
            self._lead_kf, self._lead_id = None, None
        else:
            lead_z = np.array([fv_range, nan if fv_range_rate is None else fv_range_rate, nan])
            new_target = self._lead_kf is None or (fv_id is not None and fv_id != self._lead_id)
            if new_target and self._lead_kf is not None:
                self.restarts["lead"] += 1
            self._lead_id = fv_id
            self._lead_kf = self._advance(
                "lead",
                self._lead,
                None if new_target else self._lead_kf,
                dt,
                lead_z,
                ("fv_range", "fv_range_rate", None),
            )
        return self

    def _advance(
        self, key: str, model: StateSpace, kf: KalmanFilter | None, dt: float | None, z: np.ndarray, names: tuple
    ) -> KalmanFilter:
        if kf is None or dt is None:
            self._streak[key][:] = 0
            return _start(model, z)
        F, Q = model.transition(dt)
        rejected, _ = _step(kf, model, F, Q, z, self._streak[key])
        for j in np.flatnonzero(rejected):
            self.outliers[names[j]] += 1
        if self._streak[key][0] >= model.reinit_after:
            self.restarts[key] += 1
            return self._advance(key, model, None, None, z, names)
        return kf
