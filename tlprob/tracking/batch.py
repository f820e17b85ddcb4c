"""The same filter and smoother as :func:`tlprob.tracking.kalman.run_track`, for many tracks at once.

filterpy steps one track at a time (~90 µs a step here); the corpus has millions of steps. This
module runs the identical equations compiled (numba), track by track over a batch padded to a common
length, with each step's transition computed once per distinct step length, and is tested against the
filterpy reference to 1e-9. Tracks are grouped by length so padding costs little.
"""

from __future__ import annotations

import numba
import numpy as np

from tlprob.tracking.kalman import TrackResult, check_measurements, project
from tlprob.tracking.models import StateSpace, censored_pseudo_measurement, initial_state, log_ndtr


def _transitions(model: StateSpace, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``F, Q`` (..., dim, dim) for an array of step lengths (one :meth:`StateSpace.transition` per distinct
    step, rounded to 1 µs; identity and zero for a step of 0)."""
    uniq, inverse = np.unique(np.round(dt, 6), return_inverse=True)
    inverse = inverse.reshape(dt.shape)
    m = model.dim
    mats = [model.transition(u) if u > 0 else (np.eye(m), np.zeros((m, m))) for u in uniq]
    return np.stack([m[0] for m in mats])[inverse], np.stack([m[1] for m in mats])[inverse]


def _filter_batch(model: StateSpace, t: np.ndarray, z: np.ndarray, valid: np.ndarray):
    """Forward pass over B padded tracks: t (B, L), z (B, L, 3), valid (B, L) (left-aligned). Returns the
    filtered means (B, L, dim) and covariances (B, L, dim, dim), the steps' ``F, Q`` (B, L, dim, dim),
    the rejected components (B, L, 3), the (re)starts (B, L) and each track's log-likelihood (B,)."""
    dt = np.zeros(valid.shape)
    dt[:, 1:] = np.where(valid[:, 1:], t[:, 1:] - t[:, :-1], 0.0)
    Fs, Qs = _transitions(model, dt)
    censor = -np.inf if model.censor is None else float(model.censor)  # -inf: no reading is censored
    xs, Ps, rejected, start, loglik = _filter_kernel(
        Fs,
        Qs,
        np.ascontiguousarray(z, float),
        valid,
        np.ascontiguousarray(model.H),
        np.asarray(model.sigmas, float),
        float(model.gate),
        int(model.reinit_after),
        censor,
        int(model.standstill_after),
        float(model.init_accel_sigma),
        float(model.bias_sigma),
    )
    return xs, Ps, Fs, Qs, rejected, start, loglik


@numba.njit(cache=True)
def _sandwich(A, P, plus, AP, out):
    """``out = A P A' + plus`` of small square matrices (``AP`` scratch), summed in a fixed order."""
    m = A.shape[0]
    for i in range(m):
        for j in range(m):
            acc = 0.0
            for n in range(m):
                acc += A[i, n] * P[n, j]
            AP[i, j] = acc
    for i in range(m):
        for j in range(m):
            acc = plus[i, j]
            for n in range(m):
                acc += AP[i, n] * A[j, n]
            out[i, j] = acc


@numba.njit(cache=True)
def _filter_kernel(
    Fs, Qs, z, valid, H, sigmas, gate, reinit_after, censor, standstill_after, init_accel_sigma, bias_sigma
):
    """:func:`tlprob.tracking.kalman.run_track`'s filter (predict, then each measured component in turn:
    censored speeds, the outlier gate and its streaks, Joseph-form updates, restarts), track by track."""
    B, L, m = Fs.shape[0], Fs.shape[1], Fs.shape[2]
    xs, Ps = np.zeros((B, L, m)), np.zeros((B, L, m, m))
    rejected = np.zeros((B, L, 3), dtype=np.bool_)
    start = np.zeros((B, L), dtype=np.bool_)
    loglik = np.zeros(B)
    sig2 = sigmas**2
    x, x_prev, K, PH = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    P, P_prev, IKH, rKK, AP = np.empty((m, m)), np.empty((m, m)), np.empty((m, m)), np.empty((m, m)), np.empty((m, m))
    for b in range(B):
        x[:], P[:] = initial_state(z[b, 0], sigmas, init_accel_sigma, bias_sigma)
        start[b, 0] = True
        streak = np.zeros(3, dtype=np.int64)
        still = 0  # censored speed readings in a row
        for k in range(L):
            if k > 0 and valid[b, k]:
                F = Fs[b, k]
                x_prev[:], P_prev[:] = x, P
                for i in range(m):  # x = Fx
                    acc = 0.0
                    for j in range(m):
                        acc += F[i, j] * x_prev[j]
                    x[i] = acc
                _sandwich(F, P_prev, Qs[b, k], AP, P)  # P = FPF' + Q
                for c in range(3):
                    zc = z[b, k, c]
                    if not (np.isfinite(sig2[c]) and np.isfinite(zc)):
                        continue
                    r, value, use, plain, cens = sig2[c], zc, True, True, False
                    if c == 1:
                        cens = zc <= censor
                        still = still + 1 if cens else 0
                        if cens:
                            loglik[b] += log_ndtr((censor - x[1]) / np.sqrt(P[1, 1] + sig2[1]))
                            plain = False
                            if still > standstill_after:  # at rest: a zero-velocity update
                                value, r = 0.0, sig2[1]
                            else:
                                value, r, use = censored_pseudo_measurement(x[1], P[1, 1], censor, sigmas[1])
                                if not use:
                                    r = 1.0
                    h = H[c]
                    y, S = value, r  # y = z - Hx, S = HPH' + R
                    for i in range(m):
                        y -= h[i] * x[i]
                        acc = 0.0
                        for j in range(m):
                            acc += P[i, j] * h[j]
                        PH[i] = acc
                    for i in range(m):
                        S += PH[i] * h[i]
                    outlier = plain and y * y > gate**2 * S and (c == 0 or streak[c] == 0)
                    rejected[b, k, c] = outlier
                    if not cens:
                        streak[c] = streak[c] + 1 if outlier else 0
                    if outlier or not use:
                        continue
                    if plain:
                        loglik[b] += -0.5 * (np.log(2 * np.pi * S) + y * y / S)
                    for i in range(m):  # K = PH'/S, x = x + Ky
                        K[i] = PH[i] / S
                        x[i] += K[i] * y
                    for i in range(m):
                        for j in range(m):
                            IKH[i, j] = (1.0 if i == j else 0.0) - K[i] * h[j]
                            rKK[i, j] = r * K[i] * K[j]
                    P_prev[:] = P
                    _sandwich(IKH, P_prev, rKK, AP, P)  # P = (I - KH) P (I - KH)' + r KK' (Joseph form)
                if streak[0] >= reinit_after:
                    x[:], P[:] = initial_state(z[b, k], sigmas, init_accel_sigma, bias_sigma)
                    start[b, k] = True
                    streak[:] = 0
                    still = 0
            xs[b, k], Ps[b, k] = x, P
    return xs, Ps, rejected, start, loglik


@numba.njit(cache=True)
def _smooth_batch(xs, Ps, Fs, Qs, valid, start):
    """Backward RTS pass over the filtered means ``xs`` (B, L, m) and covariances ``Ps`` of
    :func:`_filter_batch` (filterpy's rts_smoother, stretch by stretch between restarts), track by track."""
    B, L, m = xs.shape
    x_s, P_s = xs.copy(), Ps.copy()
    Pp, AP, G, GD, D = np.empty((m, m)), np.empty((m, m)), np.empty((m, m)), np.empty((m, m)), np.empty((m, m))
    dx = np.empty(m)
    for b in range(B):
        for k in range(L - 2, -1, -1):
            if not valid[b, k + 1] or start[b, k + 1]:
                continue
            F, P = Fs[b, k + 1], Ps[b, k]
            _sandwich(F, P, Qs[b, k + 1], AP, Pp)  # Pp = FPF' + Q
            G[:] = (np.linalg.solve(Pp, F @ P)).T  # G = P F' Pp^-1 (Pp symmetric)
            for i in range(m):  # dx = x_s[k+1] - F x[k]
                acc = 0.0
                for j in range(m):
                    acc += F[i, j] * xs[b, k, j]
                dx[i] = x_s[b, k + 1, i] - acc
            for i in range(m):
                acc = 0.0
                for j in range(m):
                    acc += G[i, j] * dx[j]
                x_s[b, k, i] = xs[b, k, i] + acc
            D[:] = P_s[b, k + 1] - Pp
            _sandwich(G, D, P, AP, GD)  # P_s = P + G (P_s[k+1] - Pp) G'
            P_s[b, k] = GD
    return x_s, P_s


def run_tracks(
    model: StateSpace,
    times: list[np.ndarray],
    z: list[np.ndarray],
    smooth: bool = True,
    batch_size: int = 512,
    progress=None,
) -> list[TrackResult]:
    """Filter (and smooth) many tracks; the same results as :func:`run_track` on each.

    Args:
        times: per track, (n,) strictly increasing times, s.
        z: per track, (n, 3) measurements, NaN where not measured.
        smooth: also run the RTS smoother (otherwise ``x_smooth`` is the filtered estimate).
        batch_size: tracks processed together (memory ~ batch_size x length x 100 bytes).
        progress: a tqdm bar to advance by the samples of each batch done (or ``None``).
    """
    for tt, zz in zip(times, z):
        check_measurements(np.asarray(tt, float), np.asarray(zz, float))
    order = np.argsort([len(tt) for tt in times], kind="stable")
    results: list[TrackResult | None] = [None] * len(times)
    for lo in range(0, len(order), batch_size):
        idx = order[lo : lo + batch_size]
        L = max(len(times[i]) for i in idx)
        B = len(idx)
        t = np.zeros((B, L))
        zz = np.full((B, L, 3), np.nan)
        valid = np.zeros((B, L), dtype=bool)
        for b, i in enumerate(idx):
            n = len(times[i])
            t[b, :n], zz[b, :n], valid[b, :n] = times[i], z[i], True
        xs, Ps, Fs, Qs, rej, start, ll = _filter_batch(model, t, zz, valid)
        if smooth:
            x_s, P_s = _smooth_batch(xs, Ps, Fs, Qs, valid, start)
        else:
            x_s, P_s = xs, Ps
        for b, i in enumerate(idx):
            n = len(times[i])
            results[i] = TrackResult(
                project(xs[b, :n], model),
                Ps[b, :n],
                project(x_s[b, :n], model),
                P_s[b, :n],
                rej[b, :n],
                start[b, :n],
                float(ll[b]),
            )
        if progress is not None:
            progress.update(int(valid.sum()))
    return results
