"""Track a whole tracks table: ego and lead estimates (filtered and smoothed) for every row.

Adds to a canonical tracks table (see :mod:`tlprob.data.schema`):

================================  =====================================================
column                            meaning
================================  =====================================================
``d_est, v_est, a_est``           RTS-smoothed ego state (m, m/s, m/s²): offline estimates
``d_filt, v_filt, a_filt``        filtered ego state: what an online tracker knows at that time
``cov_filt_<ij>``                 filtered ego covariance, ``ij`` in dd, dv, da, vv, va, aa
``fv_range_est, fv_range_rate_est``  smoothed lead range (m) and range rate (m/s); NaN without FV
``fv_range_filt, fv_range_rate_filt``  filtered lead range and range rate
``cov_filt_rr, cov_filt_rrd, cov_filt_rdrd``  filtered lead covariance of (r, ṙ)
``fv_rel_accel_est``              smoothed relative acceleration a_FV - a_HV (m/s²)
================================  =====================================================

A lead track is a stretch of rows with a front vehicle present and the same ``fv_id`` (where the
table has ids); without ids a range jump beyond the gate starts a new track (a cut-in).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from tlprob.data.io import Corpus
from tlprob.tracking.batch import run_tracks
from tlprob.tracking.models import TrackerParams

EGO_COV = ("dd", "dv", "da", "vv", "va", "aa")
#: Where :func:`estimate_params` starts the GPS bias (sigma m, tau s) when ``params`` has none.
BIAS_START = {"gps_bias_sigma": 0.5, "gps_bias_tau": 20.0}
#: Bounds of fitted parameters: a bias slower than a few trips is a constant offset per trip, which no
#: likelihood of GPS, Doppler and IMU readings can tell from the position itself (its fit would wander).
FIT_BOUNDS = {"gps_bias_tau": (1.0, 120.0)}
_EGO_IJ = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
LEAD_COV = ("rr", "rrd", "rdrd")
_LEAD_IJ = ((0, 0), (0, 1), (1, 1))


@dataclass
class TrackingReport:
    """Counts of what the trackers did (nothing is silently dropped).

    Attributes:
        ego_tracks, lead_tracks: tracks filtered.
        outliers: measurement components rejected by the innovation gate, per column.
        ego_restarts: ego tracks re-initialised after consecutive rejected positions.
        lead_restarts: lead tracks re-initialised by a range jump (cut-ins without ids).
        loglik_ego, loglik_lead: log-likelihood of all measurements under the models.
    """

    ego_tracks: int = 0
    lead_tracks: int = 0
    outliers: dict[str, int] = field(default_factory=dict)
    ego_restarts: int = 0
    lead_restarts: int = 0
    loglik_ego: float = 0.0
    loglik_lead: float = 0.0

    def __str__(self) -> str:
        out = ", ".join(f"{k}: {v}" for k, v in self.outliers.items())
        return (
            f"{self.ego_tracks} ego and {self.lead_tracks} lead tracks; outliers rejected ({out}); "
            f"{self.ego_restarts} ego and {self.lead_restarts} lead re-initialisations"
        )


def track(
    corpus: Corpus, params: TrackerParams = TrackerParams(), progress: bool = True
) -> tuple[Corpus, TrackingReport]:
    """The corpus with its tracks filtered and smoothed (:func:`track_corpus`), meta noting the tracker."""
    tracks, report = track_corpus(corpus.tracks, params, progress=progress)
    meta = dict(corpus.meta) | {"tracker": params.to_dict(), "tracking_report": str(report)}
    return replace(corpus, tracks=tracks, meta=meta), report


def lead_segments(tracks: pd.DataFrame) -> list[np.ndarray]:
    """Row positions of each lead track: contiguous FV-present rows of one trip (and one fv_id)."""
    present = tracks["fv_present"].to_numpy()
    trip = tracks["trip_id"].to_numpy()
    key = np.where(present, tracks["fv_id"].to_numpy() if "fv_id" in tracks else 0, -1)
    breaks = np.flatnonzero((np.diff(trip) != 0) | (np.diff(key) != 0) | (np.diff(present.astype(int)) != 0)) + 1
    return [seg for seg in np.split(np.arange(len(tracks)), breaks) if present[seg[0]]]


def track_corpus(
    tracks: pd.DataFrame, params: TrackerParams = TrackerParams(), progress: bool = True, smooth: bool = True
) -> tuple[pd.DataFrame, TrackingReport]:
    """Filter and smooth every trip (ego) and every lead track of a canonical tracks table.

    Args:
        tracks: canonical table sorted by trip and time (as :func:`validate_tracks` returns it).
        params: tracker parameters.
        smooth: also run the RTS smoother (``*_est`` columns); otherwise only ``*_filt``.

    Returns:
        ``(tracked, report)``: a copy of ``tracks`` with the columns of this module's table.
    """
    out = tracks.copy()
    report = TrackingReport(outliers={"d": 0, "v": 0, "a": 0, "fv_range": 0, "fv_range_rate": 0})
    time = tracks["time"].to_numpy(float)
    present = tracks["fv_present"].to_numpy()
    bar = tqdm(
        total=len(tracks) + int(present.sum()),
        desc="tracking (ego + lead)",
        unit="sample",
        unit_scale=True,
        disable=not progress,
    )

    trips = list(tracks.groupby("trip_id", sort=False).indices.values())
    a = tracks["a"].to_numpy(float) if "a" in tracks else np.full(len(tracks), np.nan)
    zego = np.column_stack([tracks["d"].to_numpy(float), tracks["v"].to_numpy(float), a])
    res = run_tracks(params.ego(), [time[i] for i in trips], [zego[i] for i in trips], smooth=smooth, progress=bar)
    x_f, x_s = np.zeros((len(tracks), 3)), np.zeros((len(tracks), 3))
    cov = np.zeros((len(tracks), 6))
    for rows, r in zip(trips, res):
        x_f[rows], x_s[rows] = r.x_filt[:, :3], r.x_smooth[:, :3]
        cov[rows] = np.stack([r.P_filt[:, i, j] for i, j in _EGO_IJ], axis=1)
        for j, name in enumerate(("d", "v", "a")):
            report.outliers[name] += int(r.rejected[:, j].sum())
        report.ego_restarts += int(r.start.sum() - 1)
        report.loglik_ego += r.loglik
    report.ego_tracks = len(trips)
    for j, name in enumerate(("d", "v", "a")):
        out[f"{name}_filt"] = x_f[:, j]
        if smooth:
            out[f"{name}_est"] = x_s[:, j]
    for k, name in enumerate(EGO_COV):
        out[f"cov_filt_{name}"] = cov[:, k]

    segs = lead_segments(tracks)
    zlead = np.column_stack(
        [tracks["fv_range"].to_numpy(float), tracks["fv_range_rate"].to_numpy(float), np.full(len(tracks), np.nan)]
    )
    res = run_tracks(params.lead(), [time[s] for s in segs], [zlead[s] for s in segs], smooth=smooth, progress=bar)
    lf, ls = np.full((len(tracks), 3), np.nan), np.full((len(tracks), 3), np.nan)
    lcov = np.full((len(tracks), 3), np.nan)
    for rows, r in zip(segs, res):
        lf[rows], ls[rows] = r.x_filt, r.x_smooth
        lcov[rows] = np.stack([r.P_filt[:, i, j] for i, j in _LEAD_IJ], axis=1)
        report.outliers["fv_range"] += int(r.rejected[:, 0].sum())
        report.outliers["fv_range_rate"] += int(r.rejected[:, 1].sum())
        report.lead_restarts += int(r.start.sum() - 1)
        report.loglik_lead += r.loglik
    report.lead_tracks = len(segs)
    out["fv_range_filt"], out["fv_range_rate_filt"] = lf[:, 0], lf[:, 1]
    if smooth:
        out["fv_range_est"], out["fv_range_rate_est"], out["fv_rel_accel_est"] = ls[:, 0], ls[:, 1], ls[:, 2]
    for k, name in enumerate(LEAD_COV):
        out[f"cov_filt_{name}"] = lcov[:, k]
    bar.close()
    return out, report


#: The parameters :func:`estimate_params` fits, per tracker: the process, the sensors, the GPS bias.
EGO_PROCESS, EGO_SENSORS = ("ego_tau", "ego_accel_sigma", "ego_rate_noise"), ("d_sigma", "v_sigma", "a_sigma")
LEAD_PROCESS, LEAD_SENSORS = ("lead_tau", "lead_accel_sigma", "lead_rate_noise"), ("range_sigma", "range_rate_sigma")
EGO_FIT, LEAD_FIT = EGO_PROCESS + EGO_SENSORS + tuple(BIAS_START), LEAD_PROCESS + LEAD_SENSORS


def estimate_params(
    tracks: pd.DataFrame,
    params: TrackerParams = TrackerParams(),
    max_tracks: int = 400,
    seed: int = 0,
    fit_measurement: bool = True,
    only: tuple[str, ...] | None = None,
) -> TrackerParams:
    """Fit the trackers' noise parameters by maximising the innovation likelihood of the measurements.

    Ego: ``ego_tau``, ``ego_accel_sigma``, ``ego_rate_noise`` (and, with ``fit_measurement``,
    ``d_sigma``, ``v_sigma``, ``a_sigma`` and the GPS bias's ``gps_bias_sigma``, ``gps_bias_tau``); lead:
    ``lead_tau``, ``lead_accel_sigma``, ``lead_rate_noise`` (and ``range_sigma``, ``range_rate_sigma``).
    Fitting runs on up to ``max_tracks`` random trips (seeded), without the outlier gate (so a poor
    start does not throw data away), by Nelder-Mead on log-parameters: first everything but the bias,
    then ``d_sigma`` with the bias (which starts at ``BIAS_START`` where ``params`` has none), within
    ``FIT_BOUNDS``. Where the data has no bias its fitted sigma comes out small, which costs the
    estimates little. ``only``: fit just these parameters (of :data:`EGO_FIT` and :data:`LEAD_FIT`), in
    one stage, the rest as in ``params`` (e.g. the GPS error of a receiver on a vehicle whose dynamics
    the defaults describe). A user with other sensors gets a tracker tuned to them from their own data.
    """
    unknown = set(only or ()) - set(EGO_FIT) - set(LEAD_FIT)
    if unknown:
        raise ValueError(
            f"The 'only' parameter of estimate_params must name parameters of {EGO_FIT + LEAD_FIT}. "
            f"Got {sorted(unknown)} instead."
        )
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    trips = list(tracks.groupby("trip_id", sort=False).indices.values())
    pick = rng.choice(len(trips), size=min(max_tracks, len(trips)), replace=False)
    time = tracks["time"].to_numpy(float)
    a = tracks["a"].to_numpy(float) if "a" in tracks else np.full(len(tracks), np.nan)
    zego = np.column_stack([tracks["d"].to_numpy(float), tracks["v"].to_numpy(float), a])
    ego_T = [time[trips[i]] for i in pick]
    ego_Z = [zego[trips[i]] for i in pick]
    segs = [s for s in lead_segments(tracks) if len(s) >= 20]
    segs = [segs[i] for i in rng.choice(len(segs), size=min(max_tracks, len(segs)), replace=False)] if segs else []
    zlead = np.column_stack(
        [tracks["fv_range"].to_numpy(float), tracks["fv_range_rate"].to_numpy(float), np.full(len(tracks), np.nan)]
    )
    lead_T, lead_Z = [time[s] for s in segs], [zlead[s] for s in segs]

    def fit(base, names, T, Z, which):
        if not T or not names:
            return {}
        open_gate = replace(base, gate=1e6, reinit_after=10**9, lead_reinit_after=10**9)
        x0 = np.log([max(getattr(base, n), BIAS_START.get(n, 1e-3)) for n in names])  # rate noise and bias may be 0
        lo = np.array([np.log(FIT_BOUNDS[n][0]) if n in FIT_BOUNDS else -np.inf for n in names])
        hi = np.array([np.log(FIT_BOUNDS[n][1]) if n in FIT_BOUNDS else np.inf for n in names])
        values = lambda logp: np.exp(np.clip(logp, lo, hi))

        def nll(logp):
            p = replace(open_gate, **dict(zip(names, values(logp))))
            model = p.ego() if which == "ego" else p.lead()
            return -sum(r.loglik for r in run_tracks(model, T, Z, smooth=False))

        best = minimize(
            nll, np.clip(x0, lo, hi), method="Nelder-Mead", options={"xatol": 1e-3, "fatol": 1e-2, "maxiter": 400}
        )
        return dict(zip(names, (float(v) for v in values(best.x))))

    if only is not None:
        return replace(
            params,
            **fit(params, [n for n in EGO_FIT if n in only], ego_T, ego_Z, "ego"),
            **fit(params, [n for n in LEAD_FIT if n in only], lead_T, lead_Z, "lead"),
        )
    ego = EGO_PROCESS + (EGO_SENSORS if fit_measurement else ())
    lead = LEAD_PROCESS + (LEAD_SENSORS if fit_measurement else ())
    fitted = replace(params, **fit(params, ego, ego_T, ego_Z, "ego"), **fit(params, lead, lead_T, lead_Z, "lead"))
    if fit_measurement:  # then the position's error, split into white noise and the slowly varying bias
        fitted = replace(fitted, **fit(fitted, ["d_sigma", *BIAS_START], ego_T, ego_Z, "ego"))
    return fitted
