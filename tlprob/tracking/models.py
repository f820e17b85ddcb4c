"""Process and measurement models of the ego and lead trackers (SI units, filterpy notation).

**Ego** state ``x = [d, v, a]``: distance to the stop line (m), speed (m/s), acceleration (m/s²),
with ``d' = -v`` (d shrinks while approaching). **Lead** state ``x = [r, ṙ, a_r]``: range (m),
range rate (m/s) and relative acceleration ``a_r = a_FV - a_HV`` (m/s²), with ``r' = ṙ``.

The ego state may carry a fourth component, a slowly varying GPS position bias ``b`` (m): a
first-order Gauss-Markov process of stationary standard deviation ``gps_bias_sigma`` and correlation
time ``gps_bias_tau``, measured only through the position, ``z_d = d + b + e``. Speed (Doppler) and
acceleration (IMU) do not share it, so they tell the bias's changes from the vehicle's; its level stays
uncertain, and that uncertainty is part of the estimate's covariance, and so of the forecasts'.
With ``gps_bias_sigma = 0`` (the default) the state is ``[d, v, a]``.

Both use the Singer model for the acceleration, a first-order Gauss-Markov process
``a' = -a / tau + w`` with ``E[w(t) w(s)] = (2 sigma² / tau) δ(t - s)``: stationary standard
deviation ``sigma`` and correlation time ``tau``, plus white noise of spectral density ``q²`` on the
rate itself (``v' = a + u``), which carries the step-to-step jitter of real (and SUMO's) speed that
a smooth acceleration cannot. Irregular steps and dropouts need nothing special:
``F = expm(A·dt)`` and ``Q = ∫ F(s) G q Gᵀ F(s)ᵀ ds`` (Van Loan) for any ``dt``.

The filter state is Gaussian and unconstrained; estimates handed out are projected onto what is
physically possible (speed >= 0), which keeps the filter unbiased at standstill.

Measurements are ``z_j = h_j x + e_j`` (rows of ``H``) with diagonal ``R``: GPS position and Doppler speed and IMU
acceleration for the ego, radar range and range rate for the lead. A GPS speed is a magnitude, so
standing vehicles read ``max(0, v + e)``: readings at or below ``censor_speed`` are *censored*
(``v + e <= censor_speed``) and enter through an equivalent Gaussian pseudo-measurement that
matches the moments of the probit posterior (:func:`censored_pseudo_measurement`). Many sensors and
smoothed tracks report an exact 0 at rest instead, reading after reading, which the censored model
can only explain by a speed below 0, and ``d`` would creep back from where the vehicle stands. So a
run of ``standstill_after`` censored readings is taken for a vehicle at rest: from then on, each
censored reading of the run is a measurement ``v = 0`` (with the speed's sigma), a zero-velocity
update. Under ``max(0, v + e)`` noise a moving vehicle almost never reads that many in a row.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, fields
from functools import lru_cache

import numba
import numpy as np
from scipy.linalg import expm

from tlprob.compiled import announce_compilation

SQRT1_2 = math.sqrt(0.5)
LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)

log = logging.getLogger(__name__)

#: What the first compilation of the tracking kernels (here and in :mod:`tlprob.tracking.batch`) in a
#: process logs (warning level, so that it shows by default).
COMPILING = "compiling the tracking kernels (first use only, about 15 s; cached afterwards)"
announce_compilation((__name__, "tlprob.tracking.batch"), COMPILING, log)


@dataclass(frozen=True)
class TrackerParams:
    """Noise and logic parameters of the trackers (SI units; sigmas are standard deviations).

    The defaults are the corpus's documented sensor sigmas (its GPS bias included:
    ``tlprob.data.sumo.corpus.FAMILY_NOISE``) and the process parameters that
    :func:`tlprob.tracking.estimate_params` (``fit_measurement=False``, 100 trips, seed 0) fits on
    the train split of the embedded corpus: ``python benchmarks/bench_tracking.py --fit``.

    Attributes:
        d_sigma, v_sigma, a_sigma: GPS position (m), GPS speed (m/s), IMU acceleration (m/s²).
        range_sigma, range_rate_sigma: radar range (m) and range rate (m/s).
        ego_tau, ego_accel_sigma: Singer correlation time (s) and acceleration std (m/s²) of the HV.
        ego_rate_noise: white noise on the HV's speed, m/s per √s.
        lead_tau, lead_accel_sigma, lead_rate_noise: the same for the lead's range rate.
        gate: a scalar innovation farther than ``gate`` standard deviations is an outlier, rejected;
            but a speed or acceleration beyond the gate twice in a row is a manoeuvre, accepted.
            (Braking onsets of the corpus's drivers give genuine 5-7 sigma acceleration innovations.)
        reinit_after: that many consecutive rejected ego positions re-initialise the ego track.
        lead_reinit_after: that many consecutive rejected ranges start a new lead track (a cut-in).
        censor_speed: speed readings at or below this are censored (a standing vehicle), m/s.
        standstill_after: that many censored speed readings in a row are a vehicle at rest: the next
            ones of the run are measurements ``v = 0``.
        init_accel_sigma: prior std of the acceleration of a new track, m/s².
        gps_bias_sigma, gps_bias_tau: stationary std (m) and correlation time (s) of a slowly varying
            GPS position bias, a state of the ego tracker; 0 m: no bias state.
    """

    d_sigma: float = 1.0
    v_sigma: float = 0.10
    a_sigma: float = 0.20
    range_sigma: float = 0.30
    range_rate_sigma: float = 0.15
    ego_tau: float = 0.631
    ego_accel_sigma: float = 1.102
    ego_rate_noise: float = 0.0
    lead_tau: float = 4.457
    lead_accel_sigma: float = 1.018
    lead_rate_noise: float = 0.276
    gate: float = 8.0
    reinit_after: int = 10
    lead_reinit_after: int = 1
    censor_speed: float = 0.005
    standstill_after: int = 5
    init_accel_sigma: float = 1.5
    gps_bias_sigma: float = 0.5
    gps_bias_tau: float = 20.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("censor_speed", "gps_bias_sigma") or f.name.endswith("rate_noise"):
                ok, rule = np.isfinite(value) and value >= 0, ">= 0"
            elif f.name.endswith("reinit_after") or f.name == "standstill_after":
                ok, rule = isinstance(value, int) and value >= 1, "an int >= 1"
            else:
                ok, rule = np.isfinite(value) and value > 0, "> 0"
            if not ok:
                raise ValueError(f"The {f.name!r} parameter of TrackerParams must be {rule}. Got {value!r} instead.")

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields; ``TrackerParams(**d)`` is the inverse."""
        return asdict(self)

    def ego(self) -> StateSpace:
        """The ego tracker's :class:`StateSpace`: ``[d, v, a]`` (and the GPS bias ``b``) with ``d' = -v``;
        GPS/IMU sigmas, censored speed kept >= 0."""
        return StateSpace(
            sign=-1.0,
            tau=self.ego_tau,
            accel_sigma=self.ego_accel_sigma,
            rate_noise=self.ego_rate_noise,
            sigmas=(self.d_sigma, self.v_sigma, self.a_sigma),
            gate=self.gate,
            reinit_after=self.reinit_after,
            censor=self.censor_speed,
            standstill_after=self.standstill_after,
            init_accel_sigma=self.init_accel_sigma,
            nonnegative_rate=True,
            bias_sigma=self.gps_bias_sigma,
            bias_tau=self.gps_bias_tau,
        )

    def lead(self) -> StateSpace:
        """The lead tracker's :class:`StateSpace`: ``[r, ṙ, a_r]`` with ``r' = ṙ``; radar range and range rate
        measured, a_r not."""
        return StateSpace(
            sign=1.0,
            tau=self.lead_tau,
            accel_sigma=self.lead_accel_sigma,
            rate_noise=self.lead_rate_noise,
            sigmas=(self.range_sigma, self.range_rate_sigma, np.inf),
            gate=self.gate,
            reinit_after=self.lead_reinit_after,
            censor=None,
            standstill_after=self.standstill_after,
            init_accel_sigma=self.init_accel_sigma,
            nonnegative_rate=False,
        )


@dataclass(frozen=True)
class StateSpace:
    """One tracker's linear-Gaussian state-space model: ``x = [p, p', a]`` with ``dp/dt = sign · v``,
    and with ``bias_sigma > 0`` a fourth component, a Gauss-Markov bias of the measured position (``z_p = p + b + e``).

    Attributes:
        sign: -1 for the ego (d shrinks as it drives), +1 for the lead range.
        sigmas: measurement std of ``p``, ``p'`` and ``a`` (``inf``: never measured).
        censor: censoring threshold of the second component (ego speed), or ``None``.
        standstill_after: censored readings in a row after which the next ones are ``v = 0``.
        nonnegative_rate: the second component is a speed: estimates handed out are clipped at 0.
        bias_sigma, bias_tau: stationary std (m) and correlation time (s) of the position bias; 0: none.
    """

    sign: float
    tau: float
    accel_sigma: float
    rate_noise: float
    sigmas: tuple[float, float, float]
    gate: float
    reinit_after: int
    censor: float | None
    standstill_after: int
    init_accel_sigma: float
    nonnegative_rate: bool
    bias_sigma: float = 0.0
    bias_tau: float = 20.0

    @property
    def dim(self) -> int:
        """Size of the state: 3, or 4 with the position bias."""
        return 4 if self.bias_sigma > 0 else 3

    @property
    def H(self) -> np.ndarray:
        """(3, dim) measurement rows of ``p``, ``p'`` and ``a`` (the position reads ``p + b``), read-only."""
        return _rows(self.dim)

    def transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(F, Q)`` for a step of ``dt`` seconds (cached on ``dt`` rounded to 1 µs)."""
        dt = round(float(dt), 6)
        if self.dim == 3:
            return _singer(dt, self.sign, self.tau, self.accel_sigma, self.rate_noise)
        return _singer_with_bias(
            dt, self.sign, self.tau, self.accel_sigma, self.rate_noise, self.bias_sigma, self.bias_tau
        )

    def initial(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """State mean (dim,) and covariance (dim, dim) of a new track from a measurement ``z`` (3,) (NaN:
        missing): :func:`initial_state`."""
        sigmas = np.asarray(self.sigmas, float)
        return initial_state(np.asarray(z, float), sigmas, self.init_accel_sigma, self.bias_sigma)


@numba.njit(cache=True)
def initial_state(z: np.ndarray, sigmas: np.ndarray, init_accel_sigma: float, bias_sigma: float):
    """State mean (dim,) and covariance (dim, dim) of a new track from a measurement ``z`` (3,) (NaN:
    missing) of a :class:`StateSpace` with measurement stds ``sigmas`` (3,): the measured components,
    0 elsewhere; variances from the sensors (10² (m/s)² for an unmeasured speed, ``init_accel_sigma²``
    for an unmeasured acceleration). With a bias (``bias_sigma > 0``, dim 4), a measured position
    ``z_p`` gives ``p = z_p - b`` with ``b`` at its stationary prior: ``var p = sigma_p² + bias_sigma²``,
    ``cov(p, b) = -bias_sigma²``."""
    dim = 4 if bias_sigma > 0 else 3
    x, P = np.zeros(dim), np.zeros((dim, dim))
    for i in range(3):
        x[i] = z[i] if np.isfinite(z[i]) else 0.0
    P[0, 0], P[1, 1], P[2, 2] = sigmas[0] ** 2, sigmas[1] ** 2, init_accel_sigma**2
    if np.isfinite(sigmas[2]) and np.isfinite(z[2]):
        P[2, 2] = sigmas[2] ** 2
    if not np.isfinite(z[1]):
        P[1, 1] = 10.0**2
    if dim == 4:
        b2 = bias_sigma**2
        P[3, 3] = b2
        if np.isfinite(z[0]):
            P[0, 0] += b2
            P[0, 3] = P[3, 0] = -b2
    return x, P


@lru_cache(maxsize=2)
def _rows(dim: int) -> np.ndarray:
    H = np.eye(3, dim)
    if dim == 4:
        H[0, 3] = 1.0
    H.setflags(write=False)
    return H


@lru_cache(maxsize=4096)
def _singer_with_bias(
    dt: float, sign: float, tau: float, sigma: float, rate_noise: float, bias_sigma: float, bias_tau: float
) -> tuple[np.ndarray, np.ndarray]:
    """``F, Q`` (4, 4): the Singer blocks of :func:`_singer` and the bias's ``exp(-dt/bias_tau)``,
    ``bias_sigma²(1 - exp(-2dt/bias_tau))`` (exact for any step)."""
    f = np.exp(-dt / bias_tau)
    F, Q = np.zeros((4, 4)), np.zeros((4, 4))
    F[:3, :3], Q[:3, :3] = _singer(dt, sign, tau, sigma, rate_noise)
    F[3, 3], Q[3, 3] = f, bias_sigma**2 * (1.0 - f * f)
    F.setflags(write=False)
    Q.setflags(write=False)
    return F, Q


@lru_cache(maxsize=4096)
def _singer(dt: float, sign: float, tau: float, sigma: float, rate_noise: float) -> tuple[np.ndarray, np.ndarray]:
    """``F, Q`` of the Singer model plus white rate noise for a step of ``dt`` seconds.

    Van Loan's matrix exponential is exact and accurate while ``dt / tau`` is moderate; for long
    steps (dropouts) its ``exp(+dt / tau)`` block overflows, and Singer's (1970) closed form, free
    of cancellation there, is used instead.
    """
    if dt / tau <= 2.0:
        F, Q = _van_loan(dt, sign, tau, sigma, rate_noise)
    else:
        F, Q = _singer_closed_form(dt, sign, tau, sigma, rate_noise)
    Q = 0.5 * (Q + Q.T)
    F.setflags(write=False)
    Q.setflags(write=False)
    return F, Q


def _van_loan(dt, sign, tau, sigma, rate_noise):
    A = np.array([[0.0, sign, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau]])
    GqG = np.diag([0.0, rate_noise**2, 2.0 * sigma**2 / tau])
    # expm([[-A, GqG'], [0, A']] dt) = [[., F^-1 Q], [0, F']]
    M = np.zeros((6, 6))
    M[:3, :3], M[:3, 3:], M[3:, 3:] = -A, GqG, A.T
    E = expm(M * dt)
    F = E[3:, 3:].T
    return F, F @ E[:3, 3:]


def _singer_closed_form(h, s, tau, sigma, rate_noise):
    b = 1.0 / tau
    E = np.exp(-b * h)
    F = np.array([[1.0, s * h, s * (b * h - 1.0 + E) / b**2], [0.0, 1.0, (1.0 - E) / b], [0.0, 0.0, E]])
    q = 2.0 * sigma**2 * b  # spectral density of the acceleration's driving noise
    q11 = (1 - E**2 + 2 * b * h + 2 * b**3 * h**3 / 3 - 2 * b**2 * h**2 - 4 * b * h * E) / (2 * b**5)
    q12 = (E**2 + 1 - 2 * E + 2 * b * h * E - 2 * b * h + b**2 * h**2) / (2 * b**4)
    q13 = (1 - E**2 - 2 * b * h * E) / (2 * b**3)
    q22 = (4 * E - 3 - E**2 + 2 * b * h) / (2 * b**3)
    q23 = (E**2 + 1 - 2 * E) / (2 * b**2)
    q33 = (1 - E**2) / (2 * b)
    Q = q * np.array([[q11, s * q12, s * q13], [s * q12, q22, q23], [s * q13, q23, q33]])
    r = rate_noise**2  # white noise on the rate: a random walk of the speed
    Q += r * np.array([[h**3 / 3, s * h**2 / 2, 0.0], [s * h**2 / 2, h, 0.0], [0.0, 0.0, 0.0]])
    return F, Q


@numba.njit(cache=True)
def log_ndtr(x: float) -> float:
    """``log Φ(x)``, the log of the standard normal CDF, accurate in both tails (scipy's
    ``special.log_ndtr``, to a few ulps): ``log1p(-erfc(x/√2)/2)`` from -1 up, ``log(erfc(-x/√2)/2)``
    below, and below -37, where ``erfc`` underflows, the asymptotic series of Mills' ratio."""
    if x >= -1.0:
        return math.log1p(-0.5 * math.erfc(x * SQRT1_2))
    if x > -37.0:
        return math.log(0.5 * math.erfc(-x * SQRT1_2))
    u = 1.0 / (x * x)  # Φ(x) = φ(x) / -x · (1 - u + 3u² - 15u³ + 105u⁴ - 945u⁵ ...)
    series = 1.0 - u * (1.0 - u * (3.0 - u * (15.0 - u * (105.0 - u * 945.0))))
    return -0.5 * x * x - math.log(-x) - LOG_SQRT_2PI + math.log(series)


@numba.njit(cache=True)
def censored_pseudo_measurement(mean: float, var: float, threshold: float, sigma: float) -> tuple[float, float, bool]:
    """Equivalent Gaussian measurement of a censored reading ``v + e <= threshold``.

    Moment matching of the posterior ``N(v; mean, var) · Φ((threshold - v) / sigma)`` (the probit
    update of expectation propagation), turned into the ``(z, R)`` that a Kalman update needs to
    produce the same posterior mean and variance of ``v``.

    Args:
        mean, var: prior mean (m/s) and variance ((m/s)²) of the speed.
        threshold: censoring threshold, m/s.
        sigma: speed measurement std, m/s.

    Returns:
        ``(z, R, informative)``: pseudo-measurement and its variance (``inf`` where not informative),
        and whether it carries information (``False`` where the reading is no surprise and the update
        is skipped).
    """
    scale = math.sqrt(var + sigma**2)
    alpha = (threshold - mean) / scale
    lam = math.exp(-0.5 * alpha**2 - LOG_SQRT_2PI - log_ndtr(alpha))  # φ(α) / Φ(α)
    post_mean = mean - var * lam / scale
    post_var = max(var - var**2 / scale**2 * lam * (alpha + lam), 1e-12)
    gain = 1.0 / post_var - 1.0 / var
    if gain > 1e-9:
        R = 1.0 / gain
        return R * (post_mean / post_var - mean / var), R, True
    return 0.0, math.inf, False
