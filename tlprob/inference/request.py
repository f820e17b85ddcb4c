"""What to forecast, and every way a forecast request is built: :class:`ForecastRequest`, the validated
inputs of B vehicles' forecasts.

* From arrays: :meth:`ForecastRequest.from_arrays`.
* From measured tracks (:func:`requests_from_tracks`, :func:`requests_in_chunks`, :func:`submit_requests`;
  :meth:`tlprob.Forecaster.request_from_tracks` for one table): what an on-board tracker knows at the
  forecast origin t0. For every (trip, t0) the trip's raw measurements up to t0 (at most ``lookback``
  seconds of them) are filtered and smoothed by the Kalman tracker -- the smoother only ever sees the
  past -- and the 2 s history is read on the model grid. The covariance of ``[d, v]`` at t0 is the
  filter's. All requests are tracked at once by the batch engine of :func:`tlprob.tracking.track_corpus`.
* For evaluation windows (:func:`causal_requests`, :func:`with_window_signal`): the training windows use
  the RTS smoother over whole trips, which lets about a second of the future leak into the last history
  samples; for evaluation every window's history is re-estimated as above from the measurements up to
  its origin, and the signal over the horizon is the window's own.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from tlprob.config import DEFAULT_GRID, TimeGrid
from tlprob.data.schema import BOUNDS, NOMINAL_VEHICLE_LENGTH, Phase, _first
from tlprob.data.windows import Windows
from tlprob.distributed import Runner
from tlprob.errors import DataError
from tlprob.tracking import TrackerParams, track_corpus


@dataclass
class ForecastRequest:
    """What to forecast, for B vehicles (numpy arrays, SI units).

    Attributes:
        d_hist, v_hist: (B, H) distance to the stop line and speed over the last 2 s, oldest first.
        tod: (B,) time of day, h; NaN where unknown (the forecaster then assumes its models' median).
        fv_present: (B,) a front vehicle at t0.
        fv_d_hist, fv_v_hist: (B, H) its front bumper's distance to the line and its speed (NaN
            where it was not seen: filled assuming constant speed); zeros where there is none at t0.
        x0_cov: (B, 2, 2) covariance of ``[d, v]`` at t0, or None (start from the point estimate).
        run_id, signal_group, t0: where to read the signal timeline (t0 in the run's clock, s).
        tl_phase, tl_elapsed: (B, F) or longer: the signal over the horizon given directly.
        trip_id: (B,) the vehicles' ids, which name them in the forecast (:attr:`Forecast.vehicle`).
        fv_length: (B,) m, the length of each vehicle's front vehicle (its front bumper is ``fv_d_hist``,
            its rear ``fv_length`` behind); None: :data:`~tlprob.data.schema.NOMINAL_VEHICLE_LENGTH`.
    """

    d_hist: np.ndarray
    v_hist: np.ndarray
    tod: np.ndarray
    fv_present: np.ndarray
    fv_d_hist: np.ndarray
    fv_v_hist: np.ndarray
    x0_cov: np.ndarray | None = None
    run_id: np.ndarray | None = None
    signal_group: np.ndarray | None = None
    t0: np.ndarray | None = None
    tl_phase: np.ndarray | None = None
    tl_elapsed: np.ndarray | None = None
    trip_id: np.ndarray | None = None
    fv_length: np.ndarray | None = None

    @property
    def batch(self) -> int:
        """B, the vehicles in the request."""
        return len(self.d_hist)

    def take(self, index) -> ForecastRequest:
        """The request of the vehicles ``index`` (slice, integer or boolean array)."""
        from dataclasses import fields

        pick = lambda x: None if x is None else x[index]
        return ForecastRequest(**{f.name: pick(getattr(self, f.name)) for f in fields(self)})

    @classmethod
    def concat(cls, parts: list[ForecastRequest]) -> ForecastRequest:
        """The vehicles of ``parts``, in order, as one request (a field None in every part stays None)."""
        from dataclasses import fields

        join = lambda xs: None if all(x is None for x in xs) else np.concatenate(xs)
        return cls(**{f.name: join([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    @classmethod
    def from_arrays(
        cls,
        d_hist,
        v_hist,
        tod,
        fv_d_hist=None,
        fv_v_hist=None,
        x0_cov=None,
        grid: TimeGrid = DEFAULT_GRID,
        fv_length=None,
        **where,
    ) -> ForecastRequest:
        """Validate arrays (one vehicle's 1-d histories or a batch's 2-d) into a request.

        ``where`` takes ``run_id``, ``signal_group`` and ``t0`` (B,), or ``tl_phase`` and ``tl_elapsed``
        (B, F) (1-d for one vehicle); and ``trip_id`` (B,). ``fv_length`` is one length or one per
        vehicle (m; NaN: the nominal length).

        Raises:
            DataError: naming the vehicle (``row``) where there is one: no vehicle (``empty``); a
                history shorter than ``grid.history_steps`` (``too_short``); NaN or infinite
                histories or t0 (``nan``, ``out_of_range``); negative speeds; a time of day outside
                [0, 24) h; FV histories of another shape than the HV's, or infinite; a covariance
                that is not positive definite; unknown phase codes, or negative or missing elapsed
                times at a known phase; a front-vehicle length outside ``BOUNDS['fv_length']``.
        """
        error = lambda rule, detail, column, row=None: DataError(
            rule, detail, source="forecast request", row=row, column=column
        )
        d = np.atleast_2d(np.asarray(d_hist, float))
        v = np.atleast_2d(np.asarray(v_hist, float))
        H = grid.history_steps
        if d.ndim != 2 or d.shape != v.shape:
            raise error("out_of_range", f"d_hist {d.shape} and v_hist {v.shape} must be one (B, H) shape", "d_hist")
        B = len(d)
        if B == 0:
            raise error("empty", "the request holds no vehicle", "d_hist")
        if d.shape[1] < H:
            raise error(
                "too_short",
                f"a forecast needs {H} history samples ({grid.history_s:.1f} s at {grid.dt} s); got {d.shape[1]}",
                "d_hist",
            )
        d, v = d[:, -H:], v[:, -H:]
        for name, x in (("d_hist", d), ("v_hist", v)):
            bad = ~np.isfinite(x).all(1)
            if bad.any():
                raise error("nan", f"{name} of vehicle {_first(bad)} has NaN or infinite values", name, _first(bad))
        if (v < 0).any():
            raise error("negative_speed", "v_hist has speeds below 0 m/s", "v_hist", _first((v < 0).any(1)))
        tod = _per_vehicle(tod, B, "tod", error)
        bad = np.isinf(tod) | (np.isfinite(tod) & ~((tod >= 0) & (tod < 24)))  # NaN: unknown
        if bad.any():
            raise error("out_of_range", f"tod = {tod[_first(bad)]} h is outside [0, 24)", "tod", _first(bad))
        if fv_d_hist is None and fv_v_hist is None:
            fv_d, fv_v, present = np.zeros((B, H)), np.zeros((B, H)), np.zeros(B, bool)  # never read (masked)
        else:
            fv_d = np.atleast_2d(np.asarray(fv_d_hist if fv_d_hist is not None else np.nan, float))
            fv_v = np.atleast_2d(np.asarray(fv_v_hist if fv_v_hist is not None else np.nan, float))
            if fv_d.shape[0] != B or fv_d.shape != fv_v.shape or fv_d.ndim != 2 or fv_d.shape[1] < H:
                raise error(
                    "out_of_range",
                    f"fv_d_hist {fv_d.shape} and fv_v_hist {fv_v.shape} must both be (B, >= H) = ({B}, >= {H})",
                    "fv_d_hist",
                )
            fv_d, fv_v = fv_d[:, -H:], fv_v[:, -H:]
            bad = np.isinf(fv_d).any(1) | np.isinf(fv_v).any(1)
            if bad.any():
                raise error(
                    "out_of_range",
                    f"the FV history of vehicle {_first(bad)} is infinite (NaN marks 'not seen')",
                    "fv_d_hist",
                    _first(bad),
                )
            present = np.isfinite(fv_d[:, -1]) & np.isfinite(fv_v[:, -1])
            fv_d, fv_v = _backfill(fv_d, fv_v, grid.dt)
        if x0_cov is not None:
            try:
                x0_cov = np.broadcast_to(np.asarray(x0_cov, float), (B, 2, 2)).copy()
            except ValueError:
                raise error(
                    "out_of_range", f"x0_cov must be (2, 2) or (B, 2, 2); got {np.shape(x0_cov)}", "x0_cov"
                ) from None
            finite = np.isfinite(x0_cov).all((1, 2))
            bad = ~finite | ~(np.linalg.eigvalsh(np.where(finite[:, None, None], x0_cov, 1.0)) > 0).all(1)
            if bad.any():
                raise error(
                    "out_of_range",
                    f"x0_cov of vehicle {_first(bad)} must be finite and positive definite",
                    "x0_cov",
                    _first(bad),
                )
        if fv_length is not None:
            fv_length = _per_vehicle(fv_length, B, "fv_length", error)
            fv_length = np.where(np.isnan(fv_length), NOMINAL_VEHICLE_LENGTH, fv_length)
            lo, hi = BOUNDS["fv_length"]
            bad = ~((fv_length >= lo) & (fv_length <= hi))
            if bad.any():
                raise error(
                    "out_of_range",
                    f"fv_length = {fv_length[_first(bad)]} m is outside [{lo:g}, {hi:g}]",
                    "fv_length",
                    _first(bad),
                )
        return cls(d, v, tod, present, fv_d, fv_v, x0_cov, **_where_arrays(where, B, error), fv_length=fv_length)


def _per_vehicle(value, B: int, name: str, error) -> np.ndarray:
    """``value`` (one number or one per vehicle) as a (B,) float array; ``out_of_range`` otherwise."""
    try:
        return np.broadcast_to(np.asarray(value, float), (B,)).copy()
    except ValueError:
        raise error(
            "out_of_range", f"{name} must be one value or one per vehicle ({B}); got shape {np.shape(value)}", name
        ) from None


def _where_arrays(where: dict, B: int, error) -> dict:
    """The signal arguments and trip ids of :meth:`ForecastRequest.from_arrays`, checked: (B,) run_id,
    signal_group, t0 and trip_id; (B, F) tl_phase and tl_elapsed."""
    unknown = set(where) - {"run_id", "signal_group", "t0", "tl_phase", "tl_elapsed", "trip_id"}
    if unknown:
        raise TypeError(f"ForecastRequest.from_arrays() got unexpected arguments {sorted(unknown)}")
    out = {}
    for name in ("run_id", "signal_group", "t0", "trip_id"):
        if where.get(name) is not None:
            out[name] = (
                np.broadcast_to(np.asarray(where[name]), (B,)).copy()
                if np.ndim(where[name]) == 0
                else np.asarray(where[name])
            )
            if out[name].shape != (B,):
                raise error(
                    "out_of_range", f"{name} must hold one value per vehicle ({B}); got shape {out[name].shape}", name
                )
    if "t0" in out and not np.isfinite(out["t0"].astype(float)).all():
        raise error("nan", "t0 must be finite", "t0", _first(~np.isfinite(out["t0"].astype(float))))
    phase, elapsed = where.get("tl_phase"), where.get("tl_elapsed")
    if (phase is None) != (elapsed is None):
        raise error(
            "nan", "tl_phase and tl_elapsed must be given together", "tl_elapsed" if elapsed is None else "tl_phase"
        )
    if phase is not None:
        phase, elapsed = np.asarray(phase), np.asarray(elapsed, float)
        if B == 1 and phase.ndim == 1:
            phase, elapsed = phase[None], elapsed[None] if elapsed.ndim == 1 else elapsed
        if phase.ndim != 2 or phase.shape[0] != B or elapsed.shape != phase.shape:
            raise error(
                "out_of_range",
                f"tl_phase {phase.shape} and tl_elapsed {elapsed.shape} must both be (B, F) with B = {B}",
                "tl_phase",
            )
        codes = [int(p) for p in Phase]
        bad = ~np.isin(phase, codes).all(1)
        if bad.any():
            raise error(
                "unknown_phase",
                f"tl_phase of vehicle {_first(bad)} holds codes outside {codes}",
                "tl_phase",
                _first(bad),
            )
        timed = np.isin(phase, [int(p) for p in Phase.known()])
        bad = (timed & ~(np.isfinite(elapsed) & (elapsed >= 0))).any(1)
        if bad.any():
            raise error(
                "out_of_range",
                f"tl_elapsed of vehicle {_first(bad)} is negative or missing at a G, Y or R phase",
                "tl_elapsed",
                _first(bad),
            )
        out["tl_phase"], out["tl_elapsed"] = phase.astype(np.int64), elapsed
    return out


def _backfill(fv_d: np.ndarray, fv_v: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Fill the samples before an FV was first seen by constant-speed extrapolation backwards; zeros for a
    vehicle with no FV at the last sample (t0), whose FV history is never read (masked)."""
    fv_d, fv_v = fv_d.copy(), fv_v.copy()
    for b in range(len(fv_d)):
        seen = np.flatnonzero(np.isfinite(fv_d[b]) & np.isfinite(fv_v[b]))
        if seen.size == 0 or seen[-1] != fv_d.shape[1] - 1:
            fv_d[b], fv_v[b] = 0.0, 0.0  # no FV at t0
            continue
        first = seen[0]
        k = np.arange(first)
        fv_v[b, :first] = fv_v[b, first]
        fv_d[b, :first] = fv_d[b, first] + fv_v[b, first] * (first - k) * dt
        bad = ~(np.isfinite(fv_d[b]) & np.isfinite(fv_v[b]))
        fv_d[b, bad], fv_v[b, bad] = (
            np.interp(np.flatnonzero(bad), seen, fv_d[b, seen]),
            np.interp(np.flatnonzero(bad), seen, fv_v[b, seen]),
        )
    return fv_d, fv_v


#: The measured columns the tracker reads (the rest of a tracks table is never looked at).
MEASURED = ["time", "d", "v", "a", "fv_present", "fv_range", "fv_range_rate", "fv_id"]


#: Longest gap, s, between a trip's last measurement and the forecast origin t0 that the tracker bridges.
MAX_EXTRAPOLATION_S = 1.0


def requests_from_tracks(
    tracks: pd.DataFrame,
    trip_ids,
    t0,
    grid: TimeGrid = DEFAULT_GRID,
    params: TrackerParams = TrackerParams(),
    lookback: float | None = None,
) -> ForecastRequest:
    """One request per ``(trip_ids[i], t0[i])`` from a canonical tracks table.

    Args:
        tracks: canonical tracks table (measured columns; ``run_id``/``signal_group`` where present).
        trip_ids, t0: (B,) the trips and their forecast origins, s in the run's clock.
        lookback: seconds of measurements before t0 the tracker may use (``None``: the whole trip up to t0).

    Raises:
        DataError: an unknown trip (``nan``), less than the grid's history before t0 (``too_short``),
            or a t0 that is not finite or lies more than :data:`MAX_EXTRAPOLATION_S` after the trip's
            last measurement before it (``out_of_range``).
    """
    trip_ids, t0 = np.asarray(trip_ids), np.asarray(t0, float)
    if not np.isfinite(t0).all():
        raise DataError("out_of_range", f"t0 = {t0[~np.isfinite(t0)][0]} is not finite", source="tracks", column="time")
    H, dt = grid.history_steps, grid.dt
    tracks = _sorted(tracks)
    trip, time = tracks["trip_id"].to_numpy(), tracks["time"].to_numpy()
    bounds = pd.Series(np.arange(len(tracks))).groupby(trip).agg(["min", "max"])
    unknown = ~np.isin(trip_ids, bounds.index.to_numpy())
    if unknown.any():
        raise DataError("nan", f"no measurements of trip {trip_ids[unknown][0]}", source="tracks", column="trip_id")
    lo_row, hi_row = bounds.loc[trip_ids, "min"].to_numpy(), bounds.loc[trip_ids, "max"].to_numpy() + 1
    grid_t = t0[:, None] - dt * np.arange(H - 1, -1, -1)[None, :]
    rows, owner = [], []
    for w, (a, b, t) in enumerate(zip(lo_row, hi_row, t0)):
        tt = time[a:b]
        if tt[0] > grid_t[w, 0] + 1e-6:
            raise DataError(
                "too_short",
                f"trip {trip_ids[w]} has {max(t - tt[0], 0.0):.2f} s of data before t0 = {t:.2f} s; "
                f"a forecast needs {grid.history_s:.1f} s",
                source="tracks",
                column="time",
            )
        keep = a + np.flatnonzero((tt <= t + 1e-6) & ((tt >= t - lookback - 1e-6) if lookback is not None else True))
        if not keep.size or t - time[keep[-1]] > MAX_EXTRAPOLATION_S + 1e-6:
            last = tt[tt <= t + 1e-6].max()
            raise DataError(
                "out_of_range",
                f"t0 = {t:.2f} s is {t - last:.2f} s after trip {trip_ids[w]}'s last measurement "
                f"({last:.2f} s); a forecast starts at most {MAX_EXTRAPOLATION_S:g} s after one",
                source="tracks",
                column="time",
            )
        rows.append(keep)
        owner.append(np.full(len(keep), w))
    rows, owner = np.concatenate(rows), np.concatenate(owner)
    prefix = tracks[[c for c in MEASURED if c in tracks]].iloc[rows].reset_index(drop=True)
    prefix.insert(0, "trip_id", owner)
    tracked, _ = track_corpus(prefix, params, progress=False)

    B = len(trip_ids)
    d, v = np.empty((B, H)), np.empty((B, H))
    fv_d, fv_v = np.full((B, H), np.nan), np.full((B, H), np.nan)
    cov = np.empty((B, 2, 2))
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    ends = np.r_[starts[1:], len(owner)]
    tt = tracked["time"].to_numpy()
    de, ve = tracked["d_est"].to_numpy(), tracked["v_est"].to_numpy()
    re, rre, pres = (
        tracked["fv_range_est"].to_numpy(),
        tracked["fv_range_rate_est"].to_numpy(),
        tracked["fv_present"].to_numpy(),
    )
    cdd, cdv, cvv = (tracked[c].to_numpy() for c in ("cov_filt_dd", "cov_filt_dv", "cov_filt_vv"))
    # the FV's length at each window's last measurement (the FV the rollout continues)
    fv_length = np.full(B, NOMINAL_VEHICLE_LENGTH)
    if "fv_length" in tracks:
        last = rows[np.r_[starts[1:], len(owner)] - 1]
        fv_length = np.nan_to_num(tracks["fv_length"].to_numpy(float)[last], nan=NOMINAL_VEHICLE_LENGTH)
    for w, (a, b) in enumerate(zip(starts, ends)):
        t = tt[a:b]
        d[w] = np.interp(grid_t[w], t, de[a:b])
        v[w] = np.maximum(np.interp(grid_t[w], t, ve[a:b]), 0.0)
        present = np.interp(grid_t[w], t, pres[a:b].astype(float)) > 0.999
        if present.any():
            r = np.interp(grid_t[w], t, np.nan_to_num(re[a:b]))
            rr = np.interp(grid_t[w], t, np.nan_to_num(rre[a:b]))
            fv_d[w] = np.where(present, d[w] - r - fv_length[w], np.nan)
            fv_v[w] = np.where(present, v[w] + rr, np.nan)
        cov[w] = [[cdd[b - 1], cdv[b - 1]], [cdv[b - 1], cvv[b - 1]]]
    tod_all = tracks["tod"].to_numpy(float)
    tod = np.array([np.interp(t, time[a:b], tod_all[a:b]) for a, b, t in zip(lo_row, hi_row, t0)])
    where = {}
    if "run_id" in tracks:
        where["run_id"] = tracks["run_id"].to_numpy()[lo_row]
    if "signal_group" in tracks:
        where["signal_group"] = tracks["signal_group"].astype(str).to_numpy()[lo_row]
    if "fv_length" in tracks:
        where["fv_length"] = fv_length
    return ForecastRequest.from_arrays(d, v, tod, fv_d, fv_v, cov, grid=grid, t0=t0, trip_id=trip_ids, **where)


def _sorted(tracks: pd.DataFrame) -> pd.DataFrame:
    """``tracks`` ordered by trip and time (itself where it already is)."""
    trip, time = tracks["trip_id"].to_numpy(), tracks["time"].to_numpy()
    same = trip[1:] == trip[:-1]
    if (trip[1:] >= trip[:-1]).all() and (time[1:][same] >= time[:-1][same]).all():
        return tracks
    return tracks.sort_values(["trip_id", "time"], kind="stable").reset_index(drop=True)


#: Requests tracked per chunk by :func:`submit_requests` (a multiple of the evaluation's 40-window
#: forecast chunks, which then each read one tracked chunk).
REQUEST_CHUNK = 480


def submit_requests(
    tracks: pd.DataFrame,
    trip_ids,
    t0,
    grid: TimeGrid = DEFAULT_GRID,
    params: TrackerParams = TrackerParams(),
    lookback: float = 10.0,
    runner: Runner | None = None,
    desc: str = "tracking histories",
    priority: int = 0,
) -> tuple[list, list[int]]:
    """Submit :func:`requests_from_tracks` of :data:`REQUEST_CHUNK` requests at a time as chunks of
    ``runner`` (default: serial, no progress bar), each receiving only the rows it reads: of each
    request's trip, those from ``lookback`` seconds before t0 to t0, and one more on either side (which
    decide whether the trip began too late and the time of day at t0), at ``priority``
    (:meth:`Runner.submit`). Returns the chunks' handles and sizes; :meth:`ForecastRequest.concat` of
    their results equals one call's result to rounding (the tracker's batched arithmetic, 1e-13)."""
    runner = runner or Runner(progress=False)
    tracks = _sorted(tracks)
    trip_ids, t0 = np.asarray(trip_ids), np.asarray(t0, float)
    trip, time = tracks["trip_id"].to_numpy(), tracks["time"].to_numpy()
    first, last = np.searchsorted(trip, trip_ids, "left"), np.searchsorted(trip, trip_ids, "right")
    handles, sizes = [], []
    n_chunks = -(-len(trip_ids) // REQUEST_CHUNK)
    for k, lo in enumerate(range(0, len(trip_ids), REQUEST_CHUNK)):
        part = slice(lo, lo + REQUEST_CHUNK)
        rows = []
        for a, b, t in zip(first[part], last[part], t0[part]):
            tt = time[a:b]
            start = a + np.searchsorted(tt, t - lookback - 1e-6, "left")
            end = a + np.searchsorted(tt, t + 1e-6, "right")
            rows.append(np.arange(max(start - 1, a), min(end + 1, b)))
        table = tracks.iloc[np.unique(np.concatenate(rows))].reset_index(drop=True)
        handles.append(
            runner.submit(
                requests_from_tracks,
                table,
                trip_ids[part],
                t0[part],
                grid,
                params,
                lookback,
                label=f"{desc} {k + 1}/{n_chunks}",
                priority=priority,
            )
        )
        sizes.append(len(trip_ids[part]))
    return handles, sizes


def requests_in_chunks(
    tracks: pd.DataFrame,
    trip_ids,
    t0,
    grid: TimeGrid = DEFAULT_GRID,
    params: TrackerParams = TrackerParams(),
    lookback: float = 10.0,
    runner: Runner | None = None,
    desc: str = "tracking histories",
) -> ForecastRequest:
    """The requests of :func:`submit_requests`, gathered into one."""
    runner = runner or Runner(progress=False)
    handles, sizes = submit_requests(tracks, trip_ids, t0, grid, params, lookback, runner, desc)
    parts = runner.gather(handles, desc, sizes, unit="request")
    runner.release(handles)
    return ForecastRequest.concat(parts)


def causal_requests(
    tracks: pd.DataFrame,
    windows: Windows,
    index: np.ndarray,
    params: TrackerParams = TrackerParams(),
    lookback: float = 10.0,
    runner: Runner | None = None,
) -> ForecastRequest:
    """Requests for ``windows[index]`` from the measured columns of ``tracks``.

    Args:
        lookback: seconds of measurements before t0 the tracker may use (at least the 2 s history).
        runner: where the tracking runs, in chunks (:func:`requests_in_chunks`).
    """
    meta = windows.meta.iloc[index]
    request = requests_in_chunks(
        tracks, meta["trip_id"].to_numpy(), meta["t0"].to_numpy(), windows.spec.grid, params, lookback, runner
    )
    return with_window_signal(request, windows, index)


def with_window_signal(request: ForecastRequest, windows: Windows, index: np.ndarray) -> ForecastRequest:
    """``request`` (of ``windows[index]``) with the windows' own signal over the horizon, from t0 on."""
    H = windows.history_steps
    sig = windows.take(["tl_phase", "tl_elapsed"], index)
    return replace(request, tl_phase=sig["tl_phase"][:, H - 1 :], tl_elapsed=sig["tl_elapsed"][:, H - 1 :])
