"""Forecast metrics as pure functions ``(forecast, truth) -> array``, gathered in :data:`METRICS`.

Shapes: ``pred`` (B, F) point forecasts or ``samples`` (B, P, F) particles; ``truth`` (B, F);
``times`` (F,) seconds after t0. The paper's metrics (eq. 10-12) are per window:

* MAE  = Σ_k |x̂_k - x_k| / N
* TWAE = Σ_k t_k |x̂_k - x_k| / Σ_k t_k
* ADN  = |x̂_N - x_N|
"""

from __future__ import annotations

import numba
import numpy as np

from tlprob.inference.calibration import particle_quantiles


def mae(pred: np.ndarray, truth: np.ndarray, times: np.ndarray | None = None) -> np.ndarray:
    """Mean absolute error over the horizon (eq. 10), per window (B,)."""
    return np.abs(pred - truth).mean(-1)


def twae(pred: np.ndarray, truth: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Time-weighted absolute error (eq. 11): later steps weigh more, per window (B,)."""
    return (np.abs(pred - truth) * times).sum(-1) / times.sum()


def adn(pred: np.ndarray, truth: np.ndarray, times: np.ndarray | None = None) -> np.ndarray:
    """Absolute deviation at the end of the horizon (eq. 12), per window (B,)."""
    return np.abs(pred[..., -1] - truth[..., -1])


#: The paper's point-forecast metrics, by name.
METRICS = {"MAE": mae, "TWAE": twae, "ADN": adn}


def crps(samples: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Continuous ranked probability score per window and step (B, F) of the particles ``x`` (B, P, F)
    against the truth ``y`` (B, F), in the units of ``x``: the quantile-decomposition estimator
    ``2/P² Σ_i (x_(i) - y) (P·1{y < x_(i)} - i + 1/2)`` over the sorted particles ``x_(1) ≤ … ≤ x_(P)``,
    scoringrules' default ``crps_ensemble``, computed as it does (float32 inputs in float32 steps, sums in
    float64) by a kernel in numba's cache: importing scoringrules compiles its kernels afresh in every
    process, about 4 s. NaN where the truth is NaN."""
    dtype = np.result_type(samples, truth, np.float32)
    return _crps(np.sort(np.asarray(samples, dtype), axis=1), np.asarray(truth, dtype))


@numba.njit(cache=True)
def _crps(ordered, truth):
    B, P, F = ordered.shape
    out = np.empty((B, F), truth.dtype)
    for b in range(B):
        for k in range(F):
            y = truth[b, k]
            if np.isnan(y):
                out[b, k] = np.nan
                continue
            above, integral = 0.0, 0.0  # the truth's CDF at x_(i); the sum
            for i in range(P):
                x = ordered[b, i, k]
                if y < x:
                    above = 1.0
                integral += (x - y) * (P * above - (i + 1) + 0.5)
            out[b, k] = (2 / P**2) * integral
    return out


def energy_score(samples: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Energy score of whole trajectories per window (B,), the multivariate CRPS:
    ``mean_i ||x_i - y|| - 1/(2 P²) Σ_ij ||x_i - x_j||`` over the P particles ``x_i`` (B, P, F) and the
    truth ``y`` (B, F): the estimator of scoringrules' ``es_ensemble``, without its allocation per pair of
    particles, and summed in a fixed order, so that a window's score does not depend on where its
    arrays lie in memory."""
    return _energy_score(np.asarray(samples, np.float64), np.asarray(truth, np.float64))


@numba.njit(cache=True)
def _energy_score(samples, truth):
    B, P, F = samples.shape
    out = np.empty(B)
    to_later = np.empty(P)  # ||x_i - x_j|| of the particle i at hand to each later one, j = i + 1 + index
    for b in range(B):
        x = np.ascontiguousarray(samples[b].T)  # (F, P): the loops over j run along rows and vectorise
        to_truth, spread = 0.0, 0.0  # Σ_i ||x_i - y||, Σ_{i<j} ||x_i - x_j||
        for i in range(P):
            s = 0.0
            for k in range(F):
                s += (samples[b, i, k] - truth[b, k]) ** 2
            to_truth += np.sqrt(s)
            n = P - i - 1
            to_later[:n] = 0.0
            for k in range(F):  # each pair's squares summed in the order k = 0..F-1
                xi, later = x[k, i], x[k, i + 1 :]
                # j from 0: a loop from i + 1 keeps numba's negative-index wraparound and does not vectorise
                for j in range(n):
                    step = xi - later[j]
                    to_later[j] += step * step
            for j in range(n):
                to_later[j] = np.sqrt(to_later[j])
            for j in range(n):
                spread += to_later[j]
        out[b] = to_truth / P - spread / P**2
    return out


def central_interval_coverage(
    samples: np.ndarray, truth: np.ndarray, levels=(0.5, 0.8, 0.9, 0.95)
) -> dict[float, np.ndarray]:
    """Whether the truth lies in each central interval of the particles, per window and step: {level: (B, F) bool}."""
    bounds = particle_quantiles(samples, [q for level in levels for q in ((1 - level) / 2, (1 + level) / 2)])
    return {level: (truth >= bounds[2 * i]) & (truth <= bounds[2 * i + 1]) for i, level in enumerate(levels)}


def pit(samples: np.ndarray, truth: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """Probability integral transform of the truth under the particle distribution (B, F), ties randomised."""
    rng = rng or np.random.default_rng(0)
    below = (samples < truth[:, None, :]).mean(1)
    equal = (samples == truth[:, None, :]).mean(1)
    return below + equal * rng.random(below.shape)


def brier(prob: np.ndarray, outcome: np.ndarray) -> float:
    """Mean squared error of predicted probabilities against 0/1 outcomes."""
    return float(np.mean((np.asarray(prob, float) - np.asarray(outcome, float)) ** 2))


def expected_calibration_error(prob: np.ndarray, outcome: np.ndarray, bins: int = 10) -> float:
    """ECE: the event-weighted mean |observed frequency - mean predicted probability| over equal-width bins."""
    prob, outcome = np.asarray(prob, float), np.asarray(outcome, float)
    idx = np.clip((prob * bins).astype(int), 0, bins - 1)
    total = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            total += m.sum() * abs(outcome[m].mean() - prob[m].mean())
    return float(total / len(prob))


def reliability(prob: np.ndarray, outcome: np.ndarray, bins: int = 10):
    """Per bin: mean predicted probability, observed frequency and count (for a reliability diagram)."""
    prob, outcome = np.asarray(prob, float), np.asarray(outcome, float)
    idx = np.clip((prob * bins).astype(int), 0, bins - 1)
    rows = [
        (prob[idx == b].mean(), outcome[idx == b].mean(), int((idx == b).sum()))
        for b in range(bins)
        if (idx == b).any()
    ]
    return np.array(rows).reshape(-1, 3)


def auc(prob: np.ndarray, outcome: np.ndarray) -> float:
    """Area under the ROC curve (the Mann-Whitney statistic), ties counted half."""
    from scipy.stats import rankdata

    prob, outcome = np.asarray(prob, float), np.asarray(outcome, bool)
    n1, n0 = outcome.sum(), (~outcome).sum()
    if n1 == 0 or n0 == 0:
        return float("nan")
    ranks = rankdata(prob)
    return float((ranks[outcome].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def cluster_bootstrap_ci(
    values: np.ndarray, clusters: np.ndarray, level: float = 0.95, resamples: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """Percentile interval of the mean of ``values`` (N,) under resampling whole ``clusters`` (N,) with
    replacement (e.g. simulation runs, whose events share signal cycles and traffic)."""
    values = np.asarray(values, float)
    _, inverse = np.unique(np.asarray(clusters), return_inverse=True)
    sums, counts = np.bincount(inverse, values), np.bincount(inverse)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(sums), (resamples, len(sums)))
    means = sums[pick].sum(1) / counts[pick].sum(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)
