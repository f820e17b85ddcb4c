"""A compiled evaluation of :func:`trajectory_model` for forecasts, both heads.

The Pyro model takes some 80 tensor operations per step, each a pass over a ``(particles, 96)``
array; a 1000-particle forecast spends most of its time moving those arrays through memory. The
kernel here does one step in one pass per layer: the matrix products go to BLAS, and everything in
between (LSTM gates, SiLU, the mixture draw, eq. 6-7 kinematics, the front vehicle rolled out
alongside) runs fused in compiled loops, with a vectorisable tanh (the rational approximation of
Eigen, a few float32 ulp from ``torch.tanh``).

It evaluates the *same* model: the start (the draw of the tracker's state ``x0``, the LSTM's reading of the
history, the projected TL/TOD context) is :func:`tlprob.inference.model.start_state`,
:func:`~tlprob.inference.model.lstm_start` and :func:`~tlprob.inference.model.static_shares`, the very code of
the Pyro model, and the random numbers of every action draw are :meth:`GaussianMixture.noise`, drawn in the
model's order (HV, then FV, step by step), so for the same seed the kernel gives the Pyro model's particles to
float32 precision (``tests/test_fast.py``). The model itself stays the reference and serves what the kernel
does not: training, scoring, conditioning (Pyro traces) and a front vehicle known over the horizon."""

from __future__ import annotations

import logging

import numba
import numpy as np
import torch
from numba.core import event as numba_event

from tlprob.data.schema import NOMINAL_VEHICLE_LENGTH
from tlprob.dynamics import advance_nb, behind_line_nb, stop_line_need_nb
from tlprob.inference.model import RolloutInputs, lstm_start, rollout_plates, start_state, static_shares
from tlprob.policy.distributions import GaussianMixture
from tlprob.policy.features import Variant, dynamic_size
from tlprob.policy.networks import PolicyNet

#: The start of the sha256 of ``tlprob/dynamics.py``, whose numba forms the kernels here inline. numba keys
#: its cache on this file alone: an edit of dynamics.py must come with this digest's update (checked by
#: ``tests/test_fast.py``), which recompiles the kernels; otherwise cached ones would keep the old rules.
DYNAMICS_DIGEST = "67ebc05b685e"

_F32 = np.float32
_TANH_LIMIT = _F32(7.90531110763549805)  # tanh is ±1 in float32 beyond this
# Eigen's float32 rational approximation of tanh: x·P(x²)/Q(x²), coefficients highest power first
_P6, _P5, _P4, _P3, _P2, _P1, _P0 = (
    _F32(c)
    for c in (
        -2.76076847742355e-16,
        2.00018790482477e-13,
        -8.60467152213735e-11,
        5.12229709037114e-08,
        1.48572235717979e-05,
        6.37261928875436e-04,
        4.89352455891786e-03,
    )
)
_Q3, _Q2, _Q1, _Q0 = (
    _F32(c) for c in (1.19825839466702e-06, 1.18534705686654e-04, 2.26843463243900e-03, 4.89352518554385e-03)
)
_HALF = _F32(0.5)
_ZERO = _F32(0.0)
_ONE = _F32(1.0)

# error_model="numpy": a float division never raises, so the loops vectorise.
_jit = numba.njit(cache=True, error_model="numpy")
_inline = numba.njit(cache=True, error_model="numpy", inline="always")

log = logging.getLogger(__name__)

#: What the first compilation of a kernel in a process logs (warning level, so that it shows by default).
COMPILING = "compiling the rollout kernel (first use only, up to a minute; cached afterwards)"


class _CompileNotice(numba_event.Listener):
    """Logs :data:`COMPILING` once per process, when numba starts compiling a kernel of this module.

    numba compiles only where its cache has no entry (``cache=True``: ``__pycache__`` beside this file,
    or ``NUMBA_CACHE_DIR``) for the kernel, its argument types and this CPU: a warm cache loads in
    milliseconds and says nothing.
    """

    said = False

    def on_start(self, event) -> None:
        function = getattr(event.data.get("dispatcher"), "py_func", None)
        if not self.said and getattr(function, "__module__", None) == __name__:
            self.said = True
            log.warning(COMPILING)

    def on_end(self, event) -> None:
        pass


numba_event.register("numba:compile", _CompileNotice())


def compile_ahead() -> None:
    """Compile the kernels into numba's cache now (``make install`` does), by forecasting one vehicle
    with and without a front vehicle through each head, so that no later forecast waits for them."""
    from tlprob.inference.forecaster import Forecaster
    from tlprob.inference.request import ForecastRequest

    d, v = 45.0 + 3.0 * np.arange(9, -1, -1), np.full(10, 15.0)
    signal = {"tl_phase": np.zeros((1, 25), np.int64), "tl_elapsed": 20.0 + 0.2 * np.arange(25)[None]}
    forecaster = Forecaster()
    for fv in (None, (d + 30.0, v)):
        request = ForecastRequest.from_arrays(d, v, 8.0, *(fv or (None, None)), x0_cov=np.diag([0.04, 0.01]), **signal)
        forecaster.forecast(request, n_particles=8)
        forecaster.most_probable(request)


@_inline
def _tanh(x):
    """tanh of a float32 by Eigen's rational approximation (odd degree-13 over even degree-6)."""
    x = min(max(x, -_TANH_LIMIT), _TANH_LIMIT)
    x2 = x * x
    p = (((((_P6 * x2 + _P5) * x2 + _P4) * x2 + _P3) * x2 + _P2) * x2 + _P1) * x2 + _P0
    q = ((_Q3 * x2 + _Q2) * x2 + _Q1) * x2 + _Q0
    return x * p / q


@_inline
def _sigmoid(x):
    return _HALF + _HALF * _tanh(_HALF * x)


def pack(net: PolicyNet, fused=None) -> tuple:
    """A policy's weights as float32 arrays in the kernel's order, each ``(outputs, inputs)``.

    LSTM: :meth:`PolicyNet.fused_lstm` (the first layer reads ``[d, v]`` in SI units, the cell-gate
    blocks are doubled), the first layer's matrix split into its state and recurrent columns; head:
    the first layer's LSTM and dynamic-context (FV, SL) columns (the TL and TOD columns enter as
    projections made once per forecast), then the second and last layers with the action
    de-standardisation folded in (:meth:`PolicyNet.head_weights`). Last, the MDN's
    ``(scale floor, a_std)``. ``fused``: the net's ``fused_lstm(raw_state=True)`` when the caller has it
    already.
    """
    f32 = lambda t: np.ascontiguousarray(t.detach().numpy(), dtype=np.float32)
    (w0, b0), (w1, b1) = fused or net.fused_lstm(raw_state=True)
    H = net.config.lstm_hidden
    (l1, _), (l2, c2), (l3, c3) = net.head_weights()
    n_dyn = dynamic_size(net.config.variant)
    scale = np.array([net.config.scale_floor, net.normaliser.a_std], np.float32)
    return (
        f32(w0[:2].T),
        f32(w0[2:].T),
        f32(b0),
        f32(w1.T),
        f32(b1),
        f32(l1[:, :H]),
        f32(l1[:, H : H + n_dyn]),
        f32(l2),
        f32(c2),
        f32(l3),
        f32(c3),
        scale,
    )


# The kernel keeps every array feature-major, (features, N): its loops run over the N particles, long
# enough to vectorise (a loop over the 24 hidden units is shorter than one vector body).


@_jit
def _lstm_step(net, d, v, h1, c1, h2, c2, h12):
    """Both LSTM layers after reading the state ``(d, v)`` (N,), SI units; ``h*, c*`` (H, N) in place,
    and ``h12`` (2H, N), the second layer's input ``[h1; h2]``, kept alongside."""
    w0x, w0h, b0, w1, b1 = net[0], net[1], net[2], net[3], net[4]
    H, N = h1.shape
    g = np.dot(w0h, h1)
    for j in range(4 * H):
        for n in range(N):
            g[j, n] += w0x[j, 0] * d[n] + w0x[j, 1] * v[n] + b0[j]
    for j in range(H):  # gate order i, f, g, o; the cell-gate block is doubled: tanh(g) = tanh(G / 2)
        for n in range(N):
            c = _sigmoid(g[H + j, n]) * c1[j, n] + _sigmoid(g[j, n]) * _tanh(_HALF * g[2 * H + j, n])
            c1[j, n] = c
            h1[j, n] = _sigmoid(g[3 * H + j, n]) * _tanh(c)
    h12[:H] = h1
    g = np.dot(w1, h12)
    for j in range(4 * H):
        for n in range(N):
            g[j, n] += b1[j]
    for j in range(H):
        for n in range(N):
            c = _sigmoid(g[H + j, n]) * c2[j, n] + _sigmoid(g[j, n]) * _tanh(_HALF * g[2 * H + j, n])
            c2[j, n] = c
            h2[j, n] = _sigmoid(g[3 * H + j, n]) * _tanh(c)
    h12[H:] = h2


@_jit
def _static_share(ahead, behind, uses_tl, d, share):
    """Into ``share`` (M, N): column ``n % S`` of the step's projected TL/TOD context ``(M, S)``, the
    behind-the-line one where the vehicle has crossed (:func:`~tlprob.dynamics.behind_line_nb`) and the
    variant reads the signal. (S is 1 for
    one vehicle and N for a signal future per particle: loops without an index modulo, which would not
    vectorise.)"""
    M, N = share.shape
    S = ahead.shape[1]
    crossed = np.empty(N, np.bool_)
    for n in range(N):
        crossed[n] = uses_tl and behind_line_nb(d[n])
    for m in range(M):
        if S == 1:
            a, b = ahead[m, 0], behind[m, 0]
            for n in range(N):
                share[m, n] = b if crossed[n] else a
        elif S == N:
            for n in range(N):
                share[m, n] = behind[m, n] if crossed[n] else ahead[m, n]
        else:
            for n in range(N):
                share[m, n] = behind[m, n % S] if crossed[n] else ahead[m, n % S]


@_jit
def _add_dynamic_share(share, cols, d, v, fv_seen, fd, fvv, fv_length, norm):
    """In place: the dynamic context blocks times their columns ``cols`` (M, 4 or 1) of the head's
    first layer, added to ``share`` (M, N): with 4 columns the FV block (flag, standardised range and
    range rate from the FV state ``fd, fvv`` and its length ``fv_length`` (B,), N particle-major over B;
    zeros where ``fv_seen`` is False), then the SL block (:func:`~tlprob.dynamics.stop_line_need_nb` of ``d, v``)."""
    M, N = share.shape
    with_fv = cols.shape[1] == 4
    sl = cols.shape[1] - 1
    flag, r, rr, need = (
        np.zeros(N, np.float32),
        np.zeros(N, np.float32),
        np.zeros(N, np.float32),
        np.empty(N, np.float32),
    )
    for n in range(N):
        need[n] = stop_line_need_nb(d[n], v[n])
        if with_fv and fv_seen[n]:
            flag[n] = _ONE
            r[n] = (d[n] - fd[n] - fv_length[n % fv_length.shape[0]] - norm[0]) / norm[1]
            rr[n] = (fvv[n] - v[n] - norm[2]) / norm[3]
    for m in range(M):
        w_sl = cols[m, sl]
        for n in range(N):
            share[m, n] += need[n] * w_sl
        if with_fv:
            w0, w1, w2 = cols[m, 0], cols[m, 1], cols[m, 2]
            for n in range(N):
                share[m, n] += flag[n] * w0 + r[n] * w1 + rr[n] * w2


@_jit
def _silu_add(z, add):
    """In place: ``z <- silu(z + add)``, ``add`` a column ``(M, 1)`` or a full ``(M, N)``."""
    M, N = z.shape
    full = add.shape[1] == N
    for m in range(M):
        for n in range(N):
            x = z[m, n] + (add[m, n] if full else add[m, 0])
            z[m, n] = x * _sigmoid(x)


@_jit
def _head(net, h2, share):
    """The MLP head's outputs (n_out, N) in SI units from the top LSTM output and the context's share."""
    l1h, l2, c2, l3, c3 = net[5], net[7], net[8], net[9], net[10]
    z = np.dot(l1h, h2)
    _silu_add(z, share)
    z2 = np.dot(l2, z)
    _silu_add(z2, c2.reshape(-1, 1))
    out = np.dot(l3, z2)
    for j in range(out.shape[0]):
        for n in range(out.shape[1]):
            out[j, n] += c3[j]
    return out


@_jit
def _action(out, log_neg_log_u, eps, scale, a):
    """Into ``a`` (N,): the deterministic head's action, or the MDN's draw: the component by Gumbel-max
    on the logits (``log_neg_log_u`` = log(-log u), (N, K)), then ``loc + scale·eps`` of that component,
    ``scale = floor + a_std·softplus(raw)`` (``scale`` holds floor, a_std)."""
    n_out, N = out.shape
    if n_out == 1:
        a[:] = out[0]
        return
    K = n_out // 3
    for n in range(N):
        best = 0
        top = out[0, n] - log_neg_log_u[n, 0]
        for j in range(1, K):
            score = out[j, n] - log_neg_log_u[n, j]
            if score > top:
                best, top = j, score
        raw = out[2 * K + best, n]
        softplus = raw if raw > 20.0 else np.log1p(np.exp(raw))  # torch's threshold
        a[n] = out[K + best, n] + (scale[0] + scale[1] * softplus) * eps[n]


@_jit
def _advance(d, v, a, dt, v_max, applied):
    """Eq. 6-7 in place on ``d, v`` (N,) (:func:`~tlprob.dynamics.advance_nb`); the applied action into ``applied``."""
    for n in range(d.shape[0]):
        d_next, v_next = advance_nb(d[n], v[n], a[n], dt, v_max)
        applied[n] = (v_next - v[n]) / dt
        d[n], v[n] = d_next, v_next


@_jit
def _rollout(
    hv,
    hv_uses_tl,
    state,
    ahead,
    behind,
    noise,
    present,
    fv_norm,
    fv,
    fv_uses_tl,
    fv_state,
    fv_ahead,
    fv_behind,
    fv_noise,
    roll_fv,
    dt,
    fv_length,
    v_max,
):
    """The steps of :func:`trajectory_model` for N = particles x vehicles (particle-major), the HV and,
    with ``roll_fv``, its FV; the states ``(d, v, h1, c1, h2, c2)`` ((N,) and (H, N)) are updated in
    place; ``ahead``/``behind`` are (F, M, S); ``v_max`` (2,) the speed bounds of the HV and FV policies.
    Returns ``d, v, a, fv_d, fv_v`` stacked, (5, N, F)."""
    d, v, h1, c1, h2, c2 = state
    fd, fvv, fh1, fc1, fh2, fc2 = fv_state
    h12 = np.concatenate((h1, h2))
    fh12 = np.concatenate((fh1, fh2))
    N = d.shape[0]
    fv_seen = np.zeros(N, np.bool_)  # the HV's FV: present at t0 and rolled out
    if roll_fv:
        for n in range(N):
            fv_seen[n] = present[n % present.shape[0]]
    F, M = ahead.shape[0], ahead.shape[1]
    out = np.empty((5, N, F), np.float32)
    share = np.empty((M, N), np.float32)
    fv_share = np.empty((fv_ahead.shape[1], N), np.float32)
    a, fa, applied = np.empty(N, np.float32), np.empty(N, np.float32), np.empty(N, np.float32)
    for k in range(F):
        _static_share(ahead[k], behind[k], hv_uses_tl, d, share)
        _add_dynamic_share(share, hv[6], d, v, fv_seen, fd, fvv, fv_length, fv_norm)
        _action(_head(hv, h2, share), noise[0][k], noise[1][k], hv[11], a)
        if roll_fv:
            _static_share(fv_ahead[k], fv_behind[k], fv_uses_tl, fd, fv_share)
            _add_dynamic_share(fv_share, fv[6], fd, fvv, fv_seen, fd, fvv, fv_length, fv_norm)  # SL only: no FV block
            _action(_head(fv, fh2, fv_share), fv_noise[0][k], fv_noise[1][k], fv[11], fa)
            _advance(fd, fvv, fa, dt, v_max[1], applied)
            _lstm_step(fv, fd, fvv, fh1, fc1, fh2, fc2, fh12)
            out[3, :, k], out[4, :, k] = fd, fvv
        _advance(d, v, a, dt, v_max[0], applied)
        _lstm_step(hv, d, v, h1, c1, h2, c2, h12)
        out[0, :, k], out[1, :, k], out[2, :, k] = d, v, applied
    return out


def _prepare(net: PolicyNet, fused, d_hist, v_hist, d0, v0, inputs: RolloutInputs, steps: int, N: int) -> tuple:
    """The kernel's inputs for one agent, by the model's own code: its state ``(d, v, h1, c1, h2, c2)``
    after the history and the origin ``d0, v0`` (particle x vehicle tensors), in the kernel's layout
    (copies: the kernel updates them in place), and the projected TL/TOD context ``(F, M, S)`` ahead of
    and behind the stop line. ``fused``: the net's :meth:`PolicyNet.fused_lstm` for SI states."""
    H = net.config.lstm_hidden
    _, (hs, cs) = lstm_start(net, d_hist[:, :-1], v_hist[:, :-1], d0, v0, fused)
    rows = lambda x: np.array(x.reshape(N).numpy(), dtype=np.float32)
    features_first = lambda x: np.array(x.reshape(N, H).numpy().T, dtype=np.float32, order="C")
    state = (
        rows(d0),
        rows(v0),
        features_first(hs[0]),
        features_first(cs[0]),
        features_first(hs[1]),
        features_first(cs[1]),
    )
    shares = [
        np.ascontiguousarray(x[:steps].reshape(steps, -1, x.shape[-1]).transpose(1, 2).numpy(), dtype=np.float32)
        for x in static_shares(net, inputs)
    ]
    return state, *shares


def _fv_length(inputs) -> np.ndarray:
    """(B,) float32 FV lengths of the rollout's vehicles, m (the nominal length where not given)."""
    if inputs.fv_length is None:
        return np.full(inputs.batch, NOMINAL_VEHICLE_LENGTH, np.float32)
    return inputs.fv_length.numpy().astype(np.float32)


def _draw_noise(nets: list[PolicyNet], shape: tuple[int, ...], steps: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per net, the random numbers of its action draws as the model draws them (step by step, the
    nets in turn): ``log(-log u)`` (F, N, K) and ``eps`` (F, N); empty for a deterministic head."""
    draws = [[] for _ in nets]
    for _ in range(steps):
        for net, own in zip(nets, draws):
            if net.config.head == "mdn":
                own.append(GaussianMixture.noise(torch.Size(shape), net.config.components))
    N = int(np.prod(shape))
    noise = []
    for own in draws:
        if own:
            u, eps = (torch.stack(x) for x in zip(*own))
            noise.append(
                (
                    np.ascontiguousarray(torch.log(-torch.log(u)).reshape(steps, N, -1).numpy()),
                    np.ascontiguousarray(eps.reshape(steps, N).numpy()),
                )
            )
        else:
            noise.append((np.zeros((steps, N, 0), np.float32), np.zeros((steps, N), np.float32)))
    return noise


def compiled_rollout(
    hv: PolicyNet,
    inputs: RolloutInputs,
    steps: int,
    dt: float,
    fv: PolicyNet | None = None,
    particles: int | None = None,
    cache: dict | None = None,
) -> dict[str, torch.Tensor]:
    """``trajectory_model(hv, inputs, steps, dt, fv=fv, particles=particles)`` evaluated by the kernel:
    the same outputs (``d``, ``v``, ``a`` and, with an FV rolled out, ``fv_d``, ``fv_v``, each
    ``(…, F)``), and for the same torch seed the same particles. ``cache``: a dict that keeps the
    weights in the kernel's form between calls (keyed by the net's id: for nets that do not change).

    Raises:
        ValueError: a front vehicle known over the horizon (``inputs.fv_future``: use the model), or
            an FV rolled out by a policy that itself reads a front vehicle.
    """
    if inputs.fv_future is not None:
        raise ValueError("the compiled rollout rolls the FV out; with a known FV future use trajectory_model")
    roll_fv = fv is not None and bool(inputs.fv_present.any())
    if roll_fv and Variant(fv.config.variant).reads_fv:
        raise ValueError("the compiled rollout rolls the FV out with a policy that has no FV block (NoFV or NoFVTL)")
    cache = cache if cache is not None else {}
    B = inputs.batch
    shape = (particles, B) if particles else (B,)
    N = int(np.prod(shape))
    with torch.inference_mode():
        vehicle_plate, particle_plate = rollout_plates(B, particles)
        with vehicle_plate, particle_plate:
            d0, v0 = start_state(inputs, shape)  # the model's own start: the same draw of x0
        agents = [hv, fv] if roll_fv else [hv]
        for net in agents:  # the torch and the kernel forms of the weights, once per net
            if id(net) not in cache:
                lstm = net.fused_lstm(raw_state=True)
                cache[id(net)] = (lstm, pack(net, lstm))
        fused, packed = zip(*(cache[id(net)] for net in agents))
        prepared = [_prepare(hv, fused[0], inputs.d_hist, inputs.v_hist, d0, v0, inputs, steps, N)]
        if roll_fv:
            fv_d0, fv_v0 = inputs.fv_d_hist[:, -1].expand(shape), inputs.fv_v_hist[:, -1].expand(shape)
            prepared.append(_prepare(fv, fused[1], inputs.fv_d_hist, inputs.fv_v_hist, fv_d0, fv_v0, inputs, steps, N))
        noise = _draw_noise(agents, shape, steps)
    # without an FV, the HV's arrays stand in for the FV's (never read; the state a copy, as it is written)
    f = 1 if roll_fv else 0
    fv_state = prepared[1][0] if roll_fv else tuple(x.copy() for x in prepared[0][0])
    n = hv.normaliser
    fv_norm = np.array([n.r_mean, n.r_std, n.rr_mean, n.rr_std], np.float32)
    res = _rollout(
        packed[0],
        Variant(hv.config.variant).reads_tl,
        *prepared[0],
        noise[0],
        inputs.fv_present.numpy().astype(np.bool_),
        fv_norm,
        packed[f],
        Variant(agents[f].config.variant).reads_tl,
        fv_state,
        *prepared[f][1:],
        noise[f],
        roll_fv,
        np.float32(dt),
        _fv_length(inputs),
        np.array([hv.normaliser.v_max, agents[f].normaliser.v_max], np.float32),
    )
    names = ("d", "v", "a", "fv_d", "fv_v") if roll_fv else ("d", "v", "a")
    return {name: torch.from_numpy(res[i].reshape(shape + (steps,))) for i, name in enumerate(names)}
