"""Physics baselines behind the forecaster's interface: constant velocity, constant acceleration,
and the intelligent driver model (IDM) that stops for red and yellow at a virtual vehicle on the line.

Each has ``most_probable(request, signals=None, horizon=5.0) -> Forecast`` like :class:`Forecaster`
and reads the same :class:`ForecastRequest`. The IDM is a strong baseline: its six parameters are
fitted on the training split (:func:`fit_idm`), it knows the V2I signal over the horizon, and the
front vehicle is rolled out with the same IDM.

IDM (Treiber et al. 2000): ``a = a_max [1 - (v / v0)^4 - (s* / s)²]`` with
``s* = s0 + v T + v Δv / (2 sqrt(a_max b))``. The leader is the nearer of the front vehicle and,
during red, or during yellow when the driver can still stop with ``b_yellow`` (``d >= v² / (2 b_yellow)``),
a standing vehicle on the stop line.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from tlprob.config import DEFAULT_GRID, TimeGrid
from tlprob.data.schema import NOMINAL_VEHICLE_LENGTH, Phase
from tlprob.dynamics import accel_estimate, advance
from tlprob.inference.forecast import Forecast
from tlprob.inference.request import ForecastRequest


def _step(d: np.ndarray, v: np.ndarray, a, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 6-7 (:func:`tlprob.dynamics.advance`: bounded action, speed >= 0) on float arrays (B,)."""
    t = lambda x: torch.from_numpy(np.array(np.broadcast_to(np.asarray(x, float), d.shape)))  # a writable copy
    d_next, v_next = advance(t(d), t(v), t(a), dt)
    return d_next.numpy(), v_next.numpy()


def _roll(d0, v0, accel_fn, steps, dt):
    """Integrate eq. 6-7 with ``a = accel_fn(k, d, v)``; returns (B, F) arrays of d, v and the applied action."""
    d, v = d0.astype(float).copy(), v0.astype(float).copy()
    D, V = (np.empty((len(d), steps)) for _ in range(2))
    for k in range(steps):
        D[:, k], V[:, k] = _step(d, v, accel_fn(k, d, v), dt)
        d, v = D[:, k], V[:, k]
    A = np.diff(V, axis=1, prepend=np.asarray(v0, float)[:, None]) / dt
    return D, V, A


def _forecast(request: ForecastRequest, d, v, a, phase, grid: TimeGrid, name: str, horizon: float) -> Forecast:
    B, F = d.shape
    return Forecast(
        times=grid.dt * np.arange(1, F + 1),
        d=d[:, None],
        v=v[:, None],
        a=a[:, None],
        d0=request.d_hist[:, -1].copy(),
        v0=request.v_hist[:, -1].copy(),
        tl_phase=phase,
        signal_status=np.full(B, "given", dtype=object),
        meta={"model": name, "deterministic": True, "particles": 1, "horizon_s": horizon},
    )


def _signal(request: ForecastRequest, steps: int) -> np.ndarray:
    if request.tl_phase is None or request.tl_phase.shape[-1] < steps:
        raise ValueError("baselines read the signal over the horizon from the request (tl_phase)")
    return request.tl_phase[..., :steps]


class ConstantVelocity:
    """Keeps the speed at t0."""

    name = "CV"

    def __init__(self, grid: TimeGrid = DEFAULT_GRID):
        self.grid = grid

    def most_probable(self, request: ForecastRequest, signals=None, horizon: float = 5.0) -> Forecast:
        """Roll out the speed at t0 unchanged (acceleration 0) over ``horizon`` seconds.

        Args:
            request: the B vehicles; its ``tl_phase`` must cover the horizon (it is copied into the forecast).
            signals: ignored; there for the interface of :meth:`Forecaster.most_probable`.
            horizon: forecast horizon, s, a positive multiple of the grid step.

        Returns:
            A deterministic :class:`Forecast` with ``d``, ``v``, ``a`` of shape (B, 1, F).

        Raises:
            ValueError: ``request.tl_phase`` is missing or shorter than the horizon, or ``horizon`` is not a
                multiple of the grid step.
        """
        steps = self.grid.steps_for(horizon)
        d, v, a = _roll(request.d_hist[:, -1], request.v_hist[:, -1], lambda k, d, v: 0.0 * v, steps, self.grid.dt)
        return _forecast(request, d, v, a, _signal(request, steps), self.grid, self.name, horizon)


class ConstantAcceleration:
    """Keeps the acceleration of the last 0.4 s of history (speed stays >= 0)."""

    name = "CA"

    def __init__(self, grid: TimeGrid = DEFAULT_GRID):
        self.grid = grid

    def most_probable(self, request: ForecastRequest, signals=None, horizon: float = 5.0) -> Forecast:
        """Roll out the acceleration at t0, ``(v[-1] - v[-3]) / (2 dt)`` of the history (m/s², clipped to the
        action bounds), over ``horizon`` seconds; the speed stays >= 0.

        Arguments, result and errors as :meth:`ConstantVelocity.most_probable`.
        """
        steps = self.grid.steps_for(horizon)
        a0 = accel_estimate(request.v_hist, self.grid.dt)
        d, v, a = _roll(request.d_hist[:, -1], request.v_hist[:, -1], lambda k, d, v: a0, steps, self.grid.dt)
        return _forecast(request, d, v, a, _signal(request, steps), self.grid, self.name, horizon)


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters (SI units): desired speed v0 (m/s), time headway T (s), jam gap s0 (m), maximum
    acceleration a_max and comfortable deceleration b (m/s²), and the deceleration b_yellow up to which a
    driver stops for a yellow (m/s²)."""

    v0: float = 16.0
    T: float = 1.2
    s0: float = 2.0
    a_max: float = 1.5
    b: float = 2.5
    b_yellow: float = 3.5

    def to_dict(self) -> dict:
        """JSON-ready dict of the six parameters (SI units); ``IDMParams(**d)`` is the inverse."""
        return asdict(self)


def idm_accel(p: IDMParams, v, gap, dv):
    """IDM acceleration, m/s², for speed v (m/s), gap to the leader (m; inf: none) and approach rate
    dv = v - v_leader (m/s)."""
    s_star = p.s0 + np.maximum(0.0, v * p.T + v * dv / (2 * np.sqrt(p.a_max * p.b)))
    interaction = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    return p.a_max * (1 - (v / p.v0) ** 4 - interaction)


class IDM:
    """The IDM with a virtual standing vehicle on the stop line during red (and stoppable yellow)."""

    name = "IDM"

    def __init__(self, params: IDMParams = IDMParams(), grid: TimeGrid = DEFAULT_GRID):
        self.params, self.grid = params, grid

    def _line_gap(self, phase_k, d, v, committed):
        """Gap to the virtual vehicle on the line (inf where none): red, or yellow that the driver can stop for."""
        stop_for = (phase_k == int(Phase.R)) | ((phase_k == int(Phase.Y)) & ~committed)
        return np.where(stop_for & (d > 0), d, np.inf)

    def most_probable(self, request: ForecastRequest, signals=None, horizon: float = 5.0) -> Forecast:
        """IDM rollout over ``horizon`` seconds with the signal of ``request.tl_phase``.

        The leader is the nearer of the front vehicle (where present at t0) and the virtual vehicle on the
        line during red, or during yellow unless the driver was already too close to stop at t0
        (``d0 < v0² / (2 b_yellow)``). The front vehicle is rolled out with the same IDM, its only leader the
        line. Arguments, result and errors as :meth:`ConstantVelocity.most_probable`.
        """
        steps = self.grid.steps_for(horizon)
        phase = _signal(request, steps)
        p, dt = self.params, self.grid.dt
        fd, fvv = request.fv_d_hist[:, -1].astype(float).copy(), request.fv_v_hist[:, -1].astype(float).copy()
        present = request.fv_present.copy()
        fv_length = NOMINAL_VEHICLE_LENGTH if request.fv_length is None else request.fv_length
        d0, v0 = request.d_hist[:, -1], request.v_hist[:, -1]
        committed = d0 < v0**2 / (2 * p.b_yellow)  # too close to stop for a yellow: goes
        f_committed = fd < fvv**2 / (2 * p.b_yellow)
        state = {"fd": fd, "fv": fvv}

        def accel(k, d, v):
            ph = phase[:, k]
            gap_fv = np.where(present, d - state["fd"] - fv_length, np.inf)
            gap_line = self._line_gap(ph, d, v, committed)
            use_fv = gap_fv < gap_line
            gap = np.where(use_fv, gap_fv, gap_line)
            dv = np.where(use_fv, v - state["fv"], v)
            a = idm_accel(p, v, gap, dv)
            # the front vehicle: the same IDM, leader only the line
            fa = idm_accel(p, state["fv"], self._line_gap(ph, state["fd"], state["fv"], f_committed), state["fv"])
            state["fd"], state["fv"] = _step(state["fd"], state["fv"], fa, dt)
            return a

        d, v, a = _roll(d0, v0, accel, steps, dt)
        return _forecast(request, d, v, a, phase, self.grid, self.name, horizon)


def fit_idm(
    request: ForecastRequest,
    truth_d: np.ndarray,
    horizon: float,
    grid: TimeGrid = DEFAULT_GRID,
    start: IDMParams = IDMParams(),
) -> IDMParams:
    """Fit the IDM parameters to training windows by minimising the mean position MAE (Nelder-Mead on logs)."""
    from scipy.optimize import minimize

    names = list(start.to_dict())

    def loss(logp):
        params = IDMParams(**dict(zip(names, np.exp(logp))))
        pred = IDM(params, grid).most_probable(request, horizon=horizon).d[:, 0]
        return float(np.mean(np.abs(pred - truth_d)))

    best = minimize(
        loss,
        np.log(list(start.to_dict().values())),
        method="Nelder-Mead",
        options={"xatol": 1e-3, "fatol": 1e-4, "maxiter": 600},
    )
    return IDMParams(**dict(zip(names, (float(x) for x in np.exp(best.x)))))
