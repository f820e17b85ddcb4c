"""Step dynamics, written once: eq. 6-7, the stop-line feature, the behind-the-line switch, the
pass/stop outcome rule and the acceleration estimate of a history.

The generative model (:mod:`tlprob.inference.model`), its compiled kernel (:mod:`tlprob.inference.fast`),
the streaming filter, the physics baselines, the policy features, the decision model and the yellow-onset
events all take these rules from here. Where both the Pyro model and the kernel need a rule it has a
torch form (batched tensors, any shape) and a numba form (``*_nb``: scalars, inlined into the kernel's
loops) side by side; ``tests/test_dynamics.py`` checks each pair on the same inputs. Units: m, m/s, m/s², s;
``d`` is the distance *to* the stop line (it decreases, ``d <= BEHIND_LINE`` has crossed it).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

#: Physical bounds of an action, m/s²: emergency braking and the strongest acceleration.
A_MIN, A_MAX = -9.0, 4.0
#: Distance to the stop line, m, at and below which a vehicle has crossed it (the signal is behind it).
BEHIND_LINE = 0.0
#: Deceleration needed to stop at the line, m/s², at which the stop-line feature saturates (above the
#: emergency braking of 9 m/s²: a vehicle that needs more cannot stop).
A_REQ_CAP = 10.0
#: Distance below which the needed deceleration is taken at this distance, m (no division by ~0).
D_FLOOR = 1e-3
#: Speeds below this count as standing, m/s (particles' speeds jitter around zero when they stand).
STOP_SPEED = 0.5
#: A vehicle that comes to rest less than this far past the line, m, has stopped; one farther has passed.
OVERSHOOT = 4.5
#: Outcome codes of :func:`outcomes`.
PASS, STOP, UNDECIDED = 1, 0, -1

_F32 = np.float32
_inline = numba.njit(cache=True, error_model="numpy", inline="always")
_jit = numba.njit(cache=True, error_model="numpy")


# ---------------------------------------------------------------------- eq. 6-7
def advance(
    d: torch.Tensor, v: torch.Tensor, a: torch.Tensor, dt: float, v_max: float = math.inf
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(d', v')`` of :func:`kinematics`, without the applied action (a rollout derives all of them at once)."""
    v_next = torch.clamp(v + torch.clamp(a, A_MIN, A_MAX) * dt, min=0.0)
    v_next = torch.minimum(v_next, torch.clamp(v, min=v_max))
    return d - 0.5 * (v + v_next) * dt, v_next


def kinematics(
    d: torch.Tensor, v: torch.Tensor, a: torch.Tensor, dt: float, v_max: float = math.inf
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the paper's eq. 6-7.

    ``a`` is bounded to [A_MIN, A_MAX], the speed kept >= 0 and never raised past ``v_max`` (m/s; the
    policy's :attr:`Normaliser.v_max <tlprob.policy.features.Normaliser>`, the fastest speed of its
    training data: beyond it a policy extrapolates), while a vehicle already faster may keep its speed:
    ``v' = min(max(0, v + a·dt), max(v, v_max))``, ``d' = d - (v + v')·dt/2``.

    Returns:
        ``(d', v', a_eff)`` with ``a_eff = (v' - v) / dt`` the action actually applied.
    """
    d_next, v_next = advance(d, v, a, dt, v_max)
    return d_next, v_next, (v_next - v) / dt


@_inline
def advance_nb(d, v, a, dt, v_max):
    """:func:`advance` of float32 scalars: ``(d', v')``."""
    v_next = min(max(v + min(max(a, _F32(A_MIN)), _F32(A_MAX)) * dt, _F32(0.0)), max(v, v_max))
    return d - _F32(0.5) * (v + v_next) * dt, v_next


# ---------------------------------------------------------------------- the stop line
def behind_line(d: torch.Tensor) -> torch.Tensor:
    """Where the vehicle has crossed its stop line (``d <= BEHIND_LINE``): the signal is behind it."""
    return d <= BEHIND_LINE


@_inline
def behind_line_nb(d):
    """:func:`behind_line` of a scalar."""
    return d <= _F32(BEHIND_LINE)


def select_behind_line(d: torch.Tensor, behind: torch.Tensor, ahead: torch.Tensor) -> torch.Tensor:
    """Per vehicle, ``behind`` where it has crossed its stop line (:func:`behind_line`) and ``ahead``
    elsewhere; the two ``(..., C)`` alternatives broadcast against ``d``'s shape plus the feature dimension."""
    return torch.where(behind_line(d).unsqueeze(-1), behind, ahead)


def stop_line_need(d: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """The stop-line feature, shaped as ``d``: the deceleration needed to stop at the line,
    ``min(v²/(2d), A_REQ_CAP) / A_REQ_CAP`` before it (``d`` floored at ``D_FLOOR``), 0 behind it."""
    need = torch.clamp(v * v / (2 * torch.clamp(d, min=D_FLOOR)), max=A_REQ_CAP) / A_REQ_CAP
    return torch.where(behind_line(d), torch.zeros_like(need), need)


@_inline
def stop_line_need_nb(d, v):
    """:func:`stop_line_need` of float32 scalars."""
    if behind_line_nb(d):
        return _F32(0.0)
    return min(v * v / (_F32(2.0) * max(d, _F32(D_FLOOR))), _F32(A_REQ_CAP)) / _F32(A_REQ_CAP)


# ---------------------------------------------------------------------- the acceleration estimate
def accel_estimate(v_hist, dt: float):
    """The mean acceleration over the last two steps of a history, ``(v[-1] - v[-3]) / (2 dt)`` (m/s²;
    0.4 s on the 0.2 s grid), of arrays or tensors ``(..., H)`` -> ``(...)``."""
    return (v_hist[..., -1] - v_hist[..., -3]) / (2 * dt)


# ---------------------------------------------------------------------- the outcome rule
@_jit
def _outcomes(d, v, v0, stop_speed, overshoot):
    """The loop of :func:`outcomes` over rows ``(N, F)``: ``(outcome, first step at or past the line)``."""
    N, F = d.shape
    outcome = np.full(N, UNDECIDED, np.int8)
    crossed_at = np.full(N, F, np.int64)
    for n in range(N):
        moved = v0[n] >= stop_speed
        for k in range(F):
            if crossed_at[n] == F and d[n, k] <= BEHIND_LINE:
                crossed_at[n] = k
            if outcome[n] != UNDECIDED:
                continue
            if d[n, k] <= -overshoot:
                outcome[n] = PASS
            elif v[n, k] < stop_speed and (moved or k == F - 1):
                outcome[n] = STOP
            moved = moved or v[n, k] >= stop_speed
    return outcome, crossed_at


def outcomes(
    d: np.ndarray, v: np.ndarray, v0: np.ndarray, stop_speed: float = STOP_SPEED, overshoot: float = OVERSHOOT
) -> tuple[np.ndarray, np.ndarray]:
    """The pass/stop outcome of trajectories that start at speed ``v0``.

    A trajectory *passes* at its first step ``overshoot`` m or more past the line, and *stops* at its
    first step at rest (below ``stop_speed``) short of that, counting rest only once it has moved: a
    vehicle standing at the start stops only if it is still standing at the last step, or comes to
    rest again after moving off. Whichever comes first decides; neither is *undecided*.

    Args:
        d, v: ``(..., F)`` states after the start (m, m/s).
        v0: ``(...)`` speeds at the start, m/s (broadcast against ``d[..., 0]``).

    Returns:
        ``(outcome, crossed_at)`` shaped ``(...)``: :data:`PASS`, :data:`STOP` or :data:`UNDECIDED`
        (int8), and the first step at or past the line (``d <= BEHIND_LINE``; ``F`` where never).
    """
    d = np.asarray(d)
    shape, F = d.shape[:-1], d.shape[-1]
    v0 = np.broadcast_to(np.asarray(v0, np.float64), shape).reshape(-1)
    rows = lambda x: np.ascontiguousarray(np.asarray(x, np.float64).reshape(len(v0), F))
    outcome, crossed_at = _outcomes(rows(d), rows(v), np.ascontiguousarray(v0), float(stop_speed), float(overshoot))
    return outcome.reshape(shape), crossed_at.reshape(shape)
