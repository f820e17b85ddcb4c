"""How good the estimates are, against the noise-free truth of simulated data: RMSE and NEES."""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.stats import chi2

from tlprob.tracking.pipeline import EGO_COV, LEAD_COV

QUANTITIES = ("d", "v", "a", "fv_range", "fv_range_rate")


def rmse_table(tracked: pd.DataFrame, extra: dict[str, dict[str, np.ndarray]] | None = None) -> pd.DataFrame:
    """RMSE against ``<q>_true`` of the raw measurement, the filter (``_filt``) and the smoother (``_est``).

    Args:
        extra: more estimators, ``{name: {quantity: (n,) estimate}}`` (e.g. Savitzky-Golay).

    Returns:
        rows = quantities with a ``<q>_true`` column, columns = estimators, in the quantity's unit; an
        estimator the table lacks (e.g. ``raw`` for a corpus without ``a``) is NaN.
    """
    table = {}
    for q in QUANTITIES:
        if f"{q}_true" not in tracked:  # e.g. no IMU: neither a measured nor a true acceleration
            continue
        truth = tracked[f"{q}_true"].to_numpy(float)
        column = lambda name: tracked[name].to_numpy(float) if name in tracked else None
        cols = {"raw": column(q), "kalman filter": column(f"{q}_filt"), "rts smoother": column(f"{q}_est")}
        for name, est in (extra or {}).items():
            cols[name] = est.get(q)
        row = {}
        for name, est in cols.items():
            if est is None:
                continue
            ok = np.isfinite(truth) & np.isfinite(est)
            row[name] = float(np.sqrt(np.mean((est[ok] - truth[ok]) ** 2))) if ok.any() else np.nan
        table[q] = row
    order = ["raw", "savitzky-golay", "kalman filter", "rts smoother"]
    frame = pd.DataFrame(table).T
    return frame[[c for c in order if c in frame] + [c for c in frame if c not in order]]


def _cov(tracked: pd.DataFrame, names: tuple[str, ...], dim: int) -> np.ndarray:
    idx = [(i, j) for i in range(dim) for j in range(i, dim)]
    P = np.zeros((len(tracked), dim, dim))
    for name, (i, j) in zip(names, idx):
        P[:, i, j] = P[:, j, i] = tracked[f"cov_filt_{name}"].to_numpy(float)
    return P


def nees(tracked: pd.DataFrame) -> dict[str, np.ndarray]:
    """Normalised estimation error squared of the online filter at every row.

    Returns:
        ``ego_dv`` (d, v; 2 dof), ``ego_dva`` (d, v, a; 3 dof; where the table has ``a_true``) for
        every row, and ``lead`` (r, ṙ; 2 dof) for rows with a front vehicle.
    """
    truth = tracked[["d_true", "v_true"]].to_numpy(float)
    truth = np.column_stack(
        [truth, tracked["a_true"].to_numpy(float) if "a_true" in tracked else np.full(len(truth), np.nan)]
    )
    e = truth - tracked[["d_filt", "v_filt", "a_filt"]].to_numpy(float)
    P = _cov(tracked, EGO_COV, 3)
    out = {"ego_dv": np.einsum("ni,nij,nj->n", e[:, :2], np.linalg.inv(P[:, :2, :2]), e[:, :2])}
    if "a_true" in tracked:
        out["ego_dva"] = np.einsum("ni,nij,nj->n", e, np.linalg.inv(P), e)
    m = tracked["fv_present"].to_numpy()
    lead = tracked.loc[m]
    el = lead[["fv_range_true", "fv_range_rate_true"]].to_numpy(float) - lead[
        ["fv_range_filt", "fv_range_rate_filt"]
    ].to_numpy(float)
    Pl = _cov(lead, LEAD_COV, 2)
    out["lead"] = np.einsum("ni,nij,nj->n", el, np.linalg.inv(Pl), el)
    return out


def nees_test(tracked: pd.DataFrame, seed: int = 0, draws: int = 20) -> pd.DataFrame:
    """The NEES consistency test on independent samples: one random step per track.

    Steps of one track are strongly correlated, so the χ² band of the average NEES is computed for
    N samples taken one per track (ego: per trip; lead: per trip with a front vehicle). Repeated
    for ``draws`` seeded draws.

    Returns:
        one row per state (``ego_dv``, ``ego_dva``, ``lead``): dof, N, the 95% band of the average
        NEES, the mean over draws of the average NEES, the share of draws inside the band, and the
        average NEES over every row.
    """
    rng = np.random.default_rng(seed)
    values = nees(tracked)
    trips = tracked["trip_id"].to_numpy()
    rows = []
    for name, dof in (("ego_dv", 2), ("ego_dva", 3), ("lead", 2)):
        if name not in values:
            continue
        owner = trips[tracked["fv_present"].to_numpy()] if name == "lead" else trips
        groups = pd.Series(np.arange(len(owner))).groupby(owner).indices
        positions = list(groups.values())
        n = len(positions)
        lo, hi = chi2.ppf([0.025, 0.975], dof * n) / n
        means = np.array([values[name][[p[rng.integers(len(p))] for p in positions]].mean() for _ in range(draws)])
        rows.append(
            {
                "state": name,
                "dof": dof,
                "N": n,
                "band_low": lo,
                "band_high": hi,
                "anees": float(means.mean()),
                "share_in_band": float(np.mean((means >= lo) & (means <= hi))),
                "anees_all_rows": float(values[name].mean()),
            }
        )
    return pd.DataFrame(rows).set_index("state")
