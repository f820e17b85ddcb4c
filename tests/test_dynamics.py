"""The step dynamics of tlprob.dynamics: each rule by hand, and each torch form against its numba form."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from tlprob import dynamics
from tlprob.dynamics import (
    A_MIN,
    A_REQ_CAP,
    D_FLOOR,
    PASS,
    STOP,
    UNDECIDED,
    accel_estimate,
    advance,
    advance_nb,
    behind_line,
    behind_line_nb,
    kinematics,
    outcomes,
    stop_line_need,
    stop_line_need_nb,
)
from tlprob.inference import fast

f32 = np.float32
floats = lambda lo, hi: st.floats(lo, hi, width=32)


def test_kinematics_follow_eq_6_7_keep_speed_nonnegative_and_bound_actions():
    d, v, a = torch.tensor([50.0, 5.0, 5.0]), torch.tensor([10.0, 1.0, 3.0]), torch.tensor([-2.0, -9.0, -50.0])
    d1, v1, a_eff = kinematics(d, v, a, 0.2)
    torch.testing.assert_close(v1, torch.tensor([9.6, 0.0, 3.0 + A_MIN * 0.2]))
    torch.testing.assert_close(d1, d - 0.5 * (v + v1) * 0.2)
    torch.testing.assert_close(a_eff, torch.tensor([-2.0, -5.0, A_MIN]))


def test_kinematics_never_accelerate_past_v_max_but_keep_a_faster_speed():
    d, v, a = torch.full((4,), 50.0), torch.tensor([20.0, 21.0, 25.0, 25.0]), torch.tensor([3.0, 3.0, 3.0, -2.0])
    _, v1, a_eff = kinematics(d, v, a, 0.2, v_max=21.0)
    torch.testing.assert_close(v1, torch.tensor([20.6, 21.0, 25.0, 24.6]))  # capped, held, held, braking as asked
    torch.testing.assert_close(a_eff, torch.tensor([3.0, 0.0, 0.0, -2.0]))
    torch.testing.assert_close(kinematics(d, v, a, 0.2)[1], v + 0.2 * a)  # no bound by default


@settings(max_examples=300, deadline=None)
@given(floats(-50.0, 300.0), floats(0.0, 40.0), floats(-30.0, 30.0), floats(5.0, 40.0))
def test_advance_torch_and_numba_agree(d, v, a, v_max):
    d1, v1 = advance(torch.tensor(d), torch.tensor(v), torch.tensor(a), 0.2, v_max)
    d2, v2 = advance_nb(f32(d), f32(v), f32(a), f32(0.2), f32(v_max))
    assert float(v2) == pytest.approx(float(v1), abs=1e-5) and float(d2) == pytest.approx(float(d1), abs=1e-4)


@settings(max_examples=300, deadline=None)
@given(floats(-50.0, 300.0), floats(0.0, 40.0))
def test_stop_line_need_is_the_needed_deceleration_bounded_and_the_two_forms_agree(d, v):
    """In [0, 1]; the needed deceleration v²/(2d) over the cap ahead of the line (saturating where no
    stop is possible), 0 behind it; it grows with speed and as the line nears; numba's form is torch's."""
    x = float(stop_line_need(torch.tensor(d, dtype=torch.float64), torch.tensor(v, dtype=torch.float64)))
    assert 0.0 <= x <= 1.0
    need = v * v / (2 * max(d, D_FLOOR))  # at the line itself, taken D_FLOOR before it
    if d <= 0:
        assert x == 0.0
    elif need < A_REQ_CAP:
        assert x == pytest.approx(need / A_REQ_CAP, rel=1e-9)
    else:
        assert x == 1.0
    need_at = lambda d_, v_: float(
        stop_line_need(torch.tensor(d_, dtype=torch.float64), torch.tensor(v_, dtype=torch.float64))
    )
    if d > 0:
        assert need_at(d, v + 1.0) >= x
        if d / 2 > 0:  # still before the line (the smallest subnormal d halves to 0: on it)
            assert need_at(d / 2, v) >= x
    assert float(stop_line_need_nb(f32(d), f32(v))) == pytest.approx(
        float(stop_line_need(torch.tensor(d), torch.tensor(v))), abs=1e-6
    )
    assert bool(behind_line_nb(f32(d))) == bool(behind_line(torch.tensor(d))) == (d <= 0)


def test_accel_estimate_is_the_mean_over_the_last_two_steps_for_arrays_and_tensors():
    v = np.array([[10.0, 10.4, 10.8, 11.0], [5.0, 5.0, 4.0, 3.0]])
    np.testing.assert_allclose(accel_estimate(v, 0.2), [0.6 / 0.4, -2.0 / 0.4])
    torch.testing.assert_close(accel_estimate(torch.tensor(v), 0.2), torch.tensor(accel_estimate(v, 0.2)))


def _outcome_by_hand(d, v, v0):
    """The rule as the docs state it, one trajectory at a time."""
    moved = v0 >= dynamics.STOP_SPEED
    for k in range(len(d)):
        if d[k] <= -dynamics.OVERSHOOT:
            return PASS
        if v[k] < dynamics.STOP_SPEED and (moved or k == len(d) - 1):
            return STOP
        moved = moved or v[k] >= dynamics.STOP_SPEED
    return UNDECIDED


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(floats(-10.0, 30.0), floats(0.0, 3.0)), min_size=1, max_size=12),
    floats(0.0, 3.0),
)
def test_outcomes_follow_the_rule_stated_in_the_docs(steps, v0):
    d, v = np.array(steps, float).T
    outcome, crossed_at = outcomes(d[None], v[None], np.array([v0]))
    assert outcome[0] == _outcome_by_hand(d, v, v0)
    first = np.flatnonzero(d <= 0)
    assert crossed_at[0] == (first[0] if first.size else len(d))


def test_outcomes_of_a_standing_vehicle_follow_what_happens_after_it():
    d = np.array([[10.0, 10.0, 10.0], [10.0, 9.0, -5.0], [10.0, 9.0, 8.9]])
    v = np.array([[0.0, 0.0, 0.0], [0.0, 5.0, 10.0], [0.0, 2.0, 0.1]])
    outcome, _ = outcomes(d, v, np.zeros(3))
    assert outcome.tolist() == [STOP, PASS, STOP]  # stands still, departs through, moves off and stops again
    assert outcomes(d[:, :0], v[:, :0], np.zeros(3))[0].tolist() == [UNDECIDED] * 3  # no steps: nothing known


def test_the_kernel_cache_digest_is_that_of_dynamics():
    """numba keys the kernels' cache on fast.py alone: editing dynamics.py means updating fast.DYNAMICS_DIGEST."""
    source = Path(dynamics.__file__).read_bytes()
    digest = hashlib.sha256(source).hexdigest()[:12]
    assert fast.DYNAMICS_DIGEST == digest, f"set DYNAMICS_DIGEST = {digest!r} in tlprob/inference/fast.py"
