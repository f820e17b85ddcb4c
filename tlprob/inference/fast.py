"""A compiled evaluation of :func:`trajectory_model` for deterministic policies.

With a point action the model has no randomness: its rollout is a fixed function of the inputs,
which numba compiles here (LSTM step, MLP head, context, eq. 6-7 kinematics, the FV rolled out
alongside), cutting the hundreds of small tensor operations of the Pyro model to one call. It is
an optimisation only: ``tests/test_fast.py`` checks it gives the Pyro model's trajectories to
float32 precision, and :meth:`Forecaster.most_probable` falls back to the model when asked.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from tlprob.inference.model import A_MAX, A_MIN
from tlprob.policy.features import BEHIND_LINE, TL_FEATURES, variant_blocks
from tlprob.policy.networks import PolicyNet


def pack(net: PolicyNet) -> tuple:
    """The weights of a deterministic policy as float32 arrays, in the kernel's argument order.

    Each LSTM layer's fused matrix is split into its input and recurrent parts (no concatenation
    per step); the first MLP layer into its LSTM and context parts.
    """
    if net.config.head != "deterministic":
        raise ValueError("the compiled rollout is for deterministic policies")
    f32 = lambda t: np.ascontiguousarray(t.detach().numpy(), dtype=np.float32)
    (w1, b1), (w2, b2) = net.fused_lstm()  # cell-gate block doubled: g = 2σ(2g) - 1 = tanh(g)
    lin = [m for m in net.mlp if isinstance(m, torch.nn.Linear)]
    H = net.config.lstm_hidden
    l1 = lin[0].weight.T
    n = net.normaliser
    norm = np.array([n.d_mean, n.d_std, n.v_mean, n.v_std, n.r_mean, n.r_std, n.rr_mean, n.rr_std, n.a_mean, n.a_std], np.float32)
    return (f32(w1[:2]), f32(w1[2:]), f32(b1), f32(w2[:H]), f32(w2[H:]), f32(b2), f32(l1[:H]), f32(l1[H:]), f32(lin[0].bias),
            f32(lin[1].weight.T), f32(lin[1].bias), f32(lin[2].weight.T), f32(lin[2].bias), norm, *variant_blocks(net.config.variant))


_ONE = np.float32(1.0)
_HALF = np.float32(0.5)
_TL = TL_FEATURES


@numba.njit(cache=True)
def _sigmoid(x):
    return _ONE / (_ONE + np.exp(-x))


@numba.njit(cache=True)
def _lstm_layer(x, h, c, Wx, Wh, b):
    H = h.shape[1]
    gates = np.dot(x, Wx) + np.dot(h, Wh) + b
    i = _sigmoid(gates[:, :H])
    f = _sigmoid(gates[:, H:2 * H])
    g = np.float32(2.0) * _sigmoid(gates[:, 2 * H:3 * H]) - _ONE
    o = _sigmoid(gates[:, 3 * H:])
    c_new = f * c + i * g
    return o * np.tanh(c_new), c_new


@numba.njit(cache=True)
def _accel(h, ctx, l1h, l1c, c1, l2, c2, l3, c3, norm):
    z = np.dot(h, l1h) + np.dot(ctx, l1c) + c1
    z = z * _sigmoid(z)
    z = np.dot(z, l2) + c2
    z = z * _sigmoid(z)
    return norm[8] + norm[9] * (np.dot(z, l3) + c3)[:, 0]


@numba.njit(cache=True)
def _advance(d, v, a, dt, a_min, a_max):
    v_next = np.maximum(v + np.minimum(np.maximum(a, a_min), a_max) * dt, np.float32(0.0))
    return d - _HALF * (v + v_next) * dt, v_next, (v_next - v) / dt


@numba.njit(cache=True)
def _state(d, v, norm):
    out = np.empty((d.shape[0], 2), np.float32)
    out[:, 0] = (d - norm[0]) / norm[1]
    out[:, 1] = (v - norm[2]) / norm[3]
    return out


@numba.njit(cache=True)
def _behind_line(ctx, tl, d, behind):
    """In place: the TL block of ``ctx`` (starting at column ``tl``) becomes the behind-the-line
    encoding for the vehicles with ``d <= behind`` (``BEHIND_LINE``, passed in: a compiled global would
    outlive a change of it in numba's cache; see :meth:`Normaliser.behind_line`)."""
    for b in range(ctx.shape[0]):
        if d[b] <= behind:
            ctx[b, tl:tl + _TL - 1] = 0.0
            ctx[b, tl + _TL - 1] = _ONE


@numba.njit(cache=True)
def _rollout(w1x, w1h, b1, w2x, w2h, b2, l1h, l1c, c1, l2, c2, l3, c3, norm, uses_fv, uses_tl, h, c, d, v, static, present,
             fw1x, fw1h, fb1, fw2x, fw2h, fb2, fl1h, fl1c, fc1, fl2, fc2, fl3, fc3, fnorm, f_uses_tl, fh, fc, fd, fv, fstatic,
             roll_fv, dt, fv_length, a_min, a_max, behind):
    B, F = static.shape[0], static.shape[1]
    n_fv = 3 if uses_fv else 0
    out_d, out_v, out_a = np.empty((B, F), np.float32), np.empty((B, F), np.float32), np.empty((B, F), np.float32)
    out_fd, out_fv = np.empty((B, F), np.float32), np.empty((B, F), np.float32)
    ctx = np.zeros((B, n_fv + static.shape[2]), np.float32)
    h1, h2, c1_, c2_ = h[0].copy(), h[1].copy(), c[0].copy(), c[1].copy()
    fh1, fh2, fc1_, fc2_ = fh[0].copy(), fh[1].copy(), fc[0].copy(), fc[1].copy()
    for k in range(F):
        ctx[:, n_fv:] = static[:, k]
        if uses_tl:
            _behind_line(ctx, n_fv, d, behind)
        if uses_fv:
            for b in range(B):
                if present[b]:
                    ctx[b, 0] = _ONE
                    ctx[b, 1] = (d[b] - fd[b] - fv_length - norm[4]) / norm[5]
                    ctx[b, 2] = (fv[b] - v[b] - norm[6]) / norm[7]
                else:
                    ctx[b, 0] = 0.0
                    ctx[b, 1] = 0.0
                    ctx[b, 2] = 0.0
        a = _accel(h2, ctx, l1h, l1c, c1, l2, c2, l3, c3, norm)
        if roll_fv:
            fctx = np.ascontiguousarray(fstatic[:, k]).copy()
            if f_uses_tl:
                _behind_line(fctx, 0, fd, behind)
            fa = _accel(fh2, fctx, fl1h, fl1c, fc1, fl2, fc2, fl3, fc3, fnorm)
            fd, fv, _ = _advance(fd, fv, fa, dt, a_min, a_max)
            fh1, fc1_ = _lstm_layer(_state(fd, fv, fnorm), fh1, fc1_, fw1x, fw1h, fb1)
            fh2, fc2_ = _lstm_layer(fh1, fh2, fc2_, fw2x, fw2h, fb2)
            out_fd[:, k], out_fv[:, k] = fd, fv
        d, v, a_eff = _advance(d, v, a, dt, a_min, a_max)
        h1, c1_ = _lstm_layer(_state(d, v, norm), h1, c1_, w1x, w1h, b1)
        h2, c2_ = _lstm_layer(h1, h2, c2_, w2x, w2h, b2)
        out_d[:, k], out_v[:, k], out_a[:, k] = d, v, a_eff
    return out_d, out_v, out_a, out_fd, out_fv


def deterministic_rollout(hv: PolicyNet, fv: PolicyNet | None, inputs, steps: int, dt: float, fv_length: float = 4.5,
                          cache: dict | None = None) -> dict[str, np.ndarray]:
    """The deterministic rollout of :func:`trajectory_model` (no particles, FV rolled out with ``fv``).

    Returns numpy arrays ``d, v, a`` (B, F) and, when any FV is present, ``fv_d, fv_v``.
    """
    cache = cache if cache is not None else {}
    packed = cache.setdefault(id(hv), pack(hv))
    with torch.inference_mode():
        _, (h, c) = hv.encode(hv.normaliser.state(inputs.hist_d, inputs.hist_v))  # the whole history, t0 included
        static = hv.normaliser.context_static(hv.config.variant, inputs.tl_phase[:, :steps], inputs.tl_elapsed[:, :steps],
                                              inputs.tod[:, None]).numpy()
        roll_fv = fv is not None and bool(inputs.fv_present.any())
        if roll_fv:
            fpacked = cache.setdefault(id(fv), pack(fv))
            if fpacked[-2]:
                raise ValueError("the compiled rollout rolls the FV out with a policy that has no FV block (NoFV or NoFVTL)")
            _, (fh, fc) = fv.encode(fv.normaliser.state(inputs.fv_hist_d, inputs.fv_hist_v))
            fstatic = fv.normaliser.context_static(fv.config.variant, inputs.tl_phase[:, :steps], inputs.tl_elapsed[:, :steps],
                                                   inputs.tod[:, None]).numpy()
            fd0, fv0 = inputs.fv_hist_d[:, -1].numpy(), inputs.fv_hist_v[:, -1].numpy()
        else:
            fpacked, fh, fc, fstatic = packed, h, c, static
            fd0 = fv0 = inputs.hist_d[:, -1].numpy()
    f32 = lambda x: np.ascontiguousarray(x, dtype=np.float32)
    d, v, a, fd, fvv = _rollout(*packed, f32(h.numpy()), f32(c.numpy()), f32(inputs.hist_d[:, -1].numpy()),
                                f32(inputs.hist_v[:, -1].numpy()), f32(static), inputs.fv_present.numpy().astype(np.bool_),
                                *fpacked[:-2], fpacked[-1], f32(fh.numpy()), f32(fc.numpy()), f32(fd0), f32(fv0), f32(fstatic), roll_fv,
                                np.float32(dt), np.float32(fv_length), np.float32(A_MIN), np.float32(A_MAX),
                                np.float32(BEHIND_LINE))
    out = {"d": d, "v": v, "a": a}
    if roll_fv:
        out |= {"fv_d": fd, "fv_v": fvv}
    return out
