"""The same filter and smoother as :func:`tlprob.tracking.kalman.run_track`, for many tracks at once.

filterpy steps one track at a time (~90 µs a step here); the corpus has millions of steps. This
module runs the identical equations on a batch of tracks padded to a common length, one
vectorised numpy step per time index, and is tested against the filterpy reference to 1e-9.
Tracks are grouped by length so padding costs little.
"""

from __future__ import annotations

import numpy as np
from scipy.special import log_ndtr

from tlprob.tracking.kalman import TrackResult, check_measurements, project
from tlprob.tracking.models import StateSpace, censored_pseudo_measurement


def _transitions(model: StateSpace, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``F, Q`` (B, dim, dim) for a vector of step lengths (cached per distinct step)."""
    uniq, inverse = np.unique(np.round(dt, 6), return_inverse=True)
    m = model.dim
    mats = [model.transition(u) if u > 0 else (np.eye(m), np.zeros((m, m))) for u in uniq]
    F = np.stack([m[0] for m in mats])[inverse]
    Q = np.stack([m[1] for m in mats])[inverse]
    return F, Q


def _filter_batch(model: StateSpace, t: np.ndarray, z: np.ndarray, valid: np.ndarray):
    """Forward pass over B padded tracks: t (B, L), z (B, L, 3), valid (B, L) (left-aligned)."""
    B, L = valid.shape
    m, H = model.dim, model.H
    eye = np.eye(m)
    xs, Ps = np.zeros((B, L, m)), np.zeros((B, L, m, m))
    Fs, Qs = np.tile(eye, (B, L, 1, 1)), np.zeros((B, L, m, m))
    rejected = np.zeros((B, L, 3), dtype=bool)
    start = np.zeros((B, L), dtype=bool)
    loglik = np.zeros(B)
    x, P = _initial(model, z[:, 0])
    start[:, 0] = True
    streak = np.zeros((B, 3), dtype=int)
    still = np.zeros(B, dtype=int)  # censored speed readings in a row
    sig2 = np.asarray(model.sigmas, float) ** 2
    for k in range(L):
        if k > 0:
            act = valid[:, k]
            dt = np.where(act, t[:, k] - t[:, k - 1], 0.0)
            F, Q = _transitions(model, dt)
            Fs[:, k], Qs[:, k] = F, Q
            x = np.where(act[:, None], np.einsum("bij,bj->bi", F, x), x)  # x = Fx
            P = np.where(act[:, None, None], F @ P @ F.transpose(0, 2, 1) + Q, P)  # P = FPF' + Q
            for j in range(3):
                if not np.isfinite(sig2[j]):
                    continue
                zj = z[:, k, j]
                has = act & np.isfinite(zj)
                if not has.any():
                    continue
                r = np.full(B, sig2[j])
                value = np.where(has, zj, 0.0)
                use = has.copy()
                if j == 1 and model.censor is not None:
                    cens = has & (zj <= model.censor)
                    still = np.where(has, np.where(cens, still + 1, 0), still)
                    if cens.any():
                        zc, rc, informative = censored_pseudo_measurement(
                            x[:, 1], P[:, 1, 1], model.censor, model.sigmas[1]
                        )
                        loglik += np.where(
                            cens, log_ndtr((model.censor - x[:, 1]) / np.sqrt(P[:, 1, 1] + sig2[1])), 0.0
                        )
                        rest = cens & (still > model.standstill_after)  # at rest: a zero-velocity update
                        value = np.where(rest, 0.0, np.where(cens, zc, value))
                        r = np.where(rest, sig2[1], np.where(cens, np.where(informative, rc, 1.0), r))
                        use = np.where(rest, True, np.where(cens, informative, use))
                    plain = has & ~cens
                else:
                    plain = has
                h = H[j]
                y = value - x @ h  # y = z - Hx
                PH = P @ h  # PH' (B, m)
                S = PH @ h + r  # S = HPH' + R
                outlier = plain & (y * y > model.gate**2 * S) & ((streak[:, j] == 0) if j > 0 else True)
                rejected[:, k, j] = outlier
                streak[:, j] = np.where(
                    has & ~cens if j == 1 and model.censor is not None else has,
                    np.where(outlier, streak[:, j] + 1, 0),
                    streak[:, j],
                )
                use &= ~outlier
                loglik += np.where(plain & use, -0.5 * (np.log(2 * np.pi * S) + y * y / S), 0.0)
                K = PH / S[:, None]  # K = PH'/S
                x = np.where(use[:, None], x + K * y[:, None], x)
                IKH = eye - K[:, :, None] * h[None, None, :]  # I - KH
                P_new = (
                    IKH @ P @ IKH.transpose(0, 2, 1) + r[:, None, None] * K[:, :, None] * K[:, None, :]
                )  # Joseph form
                P = np.where(use[:, None, None], P_new, P)
            restart = act & (streak[:, 0] >= model.reinit_after)
            if restart.any():
                x0, P0 = _initial(model, z[:, k])
                x = np.where(restart[:, None], x0, x)
                P = np.where(restart[:, None, None], P0, P)
                start[:, k] = restart
                streak[restart], still[restart] = 0, 0
        xs[:, k], Ps[:, k] = x, P
    return xs, Ps, Fs, Qs, rejected, start, loglik


def _initial(model: StateSpace, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, P = zip(*(model.initial(row) for row in z))
    return np.stack(x), np.stack(P)


def _smooth_batch(model: StateSpace, xs, Ps, Fs, Qs, valid, start):
    """Backward RTS pass (filterpy's rts_smoother, stretch by stretch between restarts)."""
    B, L = valid.shape
    eye = np.eye(model.dim)
    x_s, P_s = xs.copy(), Ps.copy()
    for k in range(L - 2, -1, -1):
        link = valid[:, k + 1] & ~start[:, k + 1]
        if not link.any():
            continue
        F, Q = Fs[:, k + 1], Qs[:, k + 1]
        Pp = F @ Ps[:, k] @ F.transpose(0, 2, 1) + Q  # Pp = FPF' + Q
        G = Ps[:, k] @ F.transpose(0, 2, 1) @ np.linalg.inv(np.where(link[:, None, None], Pp, eye))
        dx = x_s[:, k + 1] - np.einsum("bij,bj->bi", F, xs[:, k])
        x_s[:, k] = np.where(link[:, None], xs[:, k] + np.einsum("bij,bj->bi", G, dx), xs[:, k])
        P_s[:, k] = np.where(link[:, None, None], Ps[:, k] + G @ (P_s[:, k + 1] - Pp) @ G.transpose(0, 2, 1), Ps[:, k])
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
            x_s, P_s = _smooth_batch(model, xs, Ps, Fs, Qs, valid, start)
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
