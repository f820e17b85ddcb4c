"""The compiled deterministic rollout gives the Pyro model's trajectories."""

from __future__ import annotations

import numpy as np
import torch

from tlprob.inference.fast import deterministic_rollout
from tlprob.inference.model import RolloutInputs, trajectory_model
from tlprob.policy.features import BEHIND_LINE
from tests.test_policy import _batch, _net


def test_compiled_rollout_equals_the_pyro_model():
    hv, fv = _net("All", head="deterministic", seed=0), _net("NoFV", head="deterministic", seed=1)
    b = _batch(B=5, F=30, seed=4)
    inputs = RolloutInputs(b.hist_d, b.hist_v, b.tl_phase, b.tl_elapsed, b.tod, torch.tensor([True, False, True, True, False]),
                           b.hist_d - 25.0, b.hist_v + 1.0)
    with torch.inference_mode():
        ref = trajectory_model(hv, inputs, 30, 0.2, fv=fv)
    fast = deterministic_rollout(hv, fv, inputs, 30, 0.2)
    for key in ("d", "v", "a", "fv_d", "fv_v"):
        np.testing.assert_allclose(fast[key], ref[key].numpy(), atol=2e-4, rtol=1e-5, err_msg=key)
    no_fv = RolloutInputs(b.hist_d, b.hist_v, b.tl_phase, b.tl_elapsed, b.tod, torch.zeros(5, dtype=torch.bool),
                          b.hist_d, b.hist_v)
    with torch.inference_mode():
        ref = trajectory_model(_net("NoTL", head="deterministic", seed=2), no_fv, 30, 0.2, fv=fv)
    fast = deterministic_rollout(_net("NoTL", head="deterministic", seed=2), fv, no_fv, 30, 0.2)
    np.testing.assert_allclose(fast["d"], ref["d"].numpy(), atol=2e-4, rtol=1e-5)
    assert "fv_d" not in fast


def test_compiled_rollout_switches_the_signal_off_behind_the_line_like_the_model():
    hv, fv = _net("All", head="deterministic", seed=0), _net("NoFV", head="deterministic", seed=1)
    b = _batch(B=5, F=30, seed=4)
    near = b.hist_d - b.hist_d[:, -1:] + torch.tensor([[8.0], [2.0], [15.0], [30.0], [-5.0]])  # m before the line at t0
    inputs = RolloutInputs(near, b.hist_v, b.tl_phase, b.tl_elapsed, b.tod, torch.tensor([True, False, True, True, False]),
                           near - 10.0, b.hist_v + 1.0)
    with torch.inference_mode():
        ref = trajectory_model(hv, inputs, 30, 0.2, fv=fv)
    fast = deterministic_rollout(hv, fv, inputs, 30, 0.2)
    assert (ref["d"][:, -1] < BEHIND_LINE).sum() >= 3 and (ref["fv_d"][:, 0] < BEHIND_LINE).any()  # they get through
    for key in ("d", "v", "a", "fv_d", "fv_v"):
        np.testing.assert_allclose(fast[key], ref[key].numpy(), atol=2e-4, rtol=1e-5, err_msg=key)
