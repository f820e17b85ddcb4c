"""Forecasts for many vehicles at once (``tlprob forecast-batch``): a table of requests in, a partitioned
parquet dataset of quantiles and mode probabilities out.

The requests table (parquet) has one row per vehicle (:data:`REQUEST_COLUMNS`): its histories as lists,
oldest first, and where to read its signal. It is read lazily with :mod:`dask.dataframe`, in partitions
of about :data:`PARTITION_VEHICLES` vehicles fixed by the file alone; each partition is one chunk of a
:class:`tlprob.distributed.Runner`, read, forecast :data:`BATCH_VEHICLES` vehicles at a time (so a
worker holds one batch's particles, whatever the table's size) and written by the worker that forecast
it. The batch whose first vehicle is row ``i`` of the table is forecast with seed ``seed + i``: the
output does not depend on the workers.

Written under ``out``: ``vehicles/part-KKKKK.parquet`` (:data:`VEHICLE_COLUMNS`, one row per vehicle),
``quantiles/part-KKKKK.parquet`` (one row per vehicle and horizon step: the quantiles of ``d`` and
``v``) and ``manifest.json`` (what was forecast, with what, and the row counts).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from tlprob.config import DEFAULT_GRID
from tlprob.data.io import atomic_write
from tlprob.distributed import Runner
from tlprob.errors import DataError, one_line
from tlprob.inference.forecaster import Forecaster
from tlprob.inference.request import ForecastRequest

#: The columns of a requests table: name -> what it holds. ``trip_id``, ``tod``, ``d_hist`` and
#: ``v_hist`` are required; the signal comes from ``tl_phase``/``tl_elapsed`` or from ``run_id``,
#: ``signal_group`` and ``t0`` with a signal timeline.
REQUEST_COLUMNS = {
    "trip_id": "the vehicle's id (integer), which names it in the output",
    "tod": "time of day at t0, h in [0, 24); NaN: unknown",
    "d_hist": "list of the last 2 s of distances to the stop line, m, oldest first, on the 0.2 s grid",
    "v_hist": "list of the speeds at the same times, m/s (>= 0)",
    "fv_d_hist": "optional list: the front vehicle's front-bumper distance to the line, m (null: not seen)",
    "fv_v_hist": "optional list: the front vehicle's speed, m/s (null: not seen)",
    "fv_length": "optional: the front vehicle's length, m (null: 4.5)",
    "x0_cov": "optional list of 4: the covariance of [d, v] at t0, row-major, m², m²/s, m²/s² (null: none)",
    "run_id": "optional: the run (recording) whose signal timeline applies",
    "signal_group": "optional: the vehicle's signal group in that timeline",
    "t0": "optional: the forecast origin in the run's clock, s",
    "tl_phase": "optional list: the signal phase code over the horizon, one per step (instead of a timeline)",
    "tl_elapsed": "optional list: seconds since that phase began, one per step",
}
_LISTS = ("d_hist", "v_hist", "fv_d_hist", "fv_v_hist", "x0_cov", "tl_phase", "tl_elapsed")

#: Vehicles per partition of the requests table (a chunk of work), and per forecast call within one.
PARTITION_VEHICLES = 5000
BATCH_VEHICLES = 1000

#: The quantile levels written by default.
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)

#: The per-vehicle columns of ``vehicles/`` (beside ``trip_id`` and ``t0`` where the requests have it).
VEHICLE_COLUMNS = (
    "p_pass",
    "p_stop",
    "p_undecided",
    "p_stop_bound",
    "red_violation_rate",
    "decision_applied",
    "p_stop_decision",
    "p_stop_intent",
    "ood_score",
    "out_of_distribution",
)


def requests_frame(request: ForecastRequest) -> pd.DataFrame:
    """``request`` as a requests table (:data:`REQUEST_COLUMNS`), lists per vehicle; FV histories are left
    out where no vehicle has a front vehicle, and are null lists where one has none."""
    B = request.batch
    frame = pd.DataFrame(
        {
            "trip_id": request.trip_id if request.trip_id is not None else np.arange(B),
            "tod": request.tod,
            "d_hist": list(request.d_hist),
            "v_hist": list(request.v_hist),
        }
    )
    if request.fv_present.any():
        for name in ("fv_d_hist", "fv_v_hist"):
            frame[name] = [x if p else None for x, p in zip(getattr(request, name), request.fv_present)]
    if request.x0_cov is not None:
        frame["x0_cov"] = list(request.x0_cov.reshape(B, 4))
    for name in ("run_id", "signal_group", "t0", "fv_length"):
        if getattr(request, name) is not None:
            frame[name] = getattr(request, name)
    if request.tl_phase is not None:
        frame["tl_phase"], frame["tl_elapsed"] = list(request.tl_phase), list(request.tl_elapsed)
    return frame


def request_from_frame(frame: pd.DataFrame, source: str = "requests", first_row: int = 0) -> ForecastRequest:
    """The validated :class:`ForecastRequest` of a requests table (rows ``first_row`` on of ``source``);
    other columns are not read.

    Raises:
        DataError: a required column is missing (``missing_column``), a list column holds a missing or
            ragged list (``nan``, ``out_of_range``), or a value breaks
            :meth:`ForecastRequest.from_arrays`'s rules; the row is the table's.
    """
    for name in ("trip_id", "tod", "d_hist", "v_hist"):
        if name not in frame:
            raise DataError("missing_column", f"a requests table needs {name}", source=source, column=name)
    arrays = {}
    for name in _LISTS:
        if name in frame:
            arrays[name] = _list_column(frame[name], name, source, first_row, optional=name.startswith("fv_"))
    cov = arrays.get("x0_cov")
    if cov is not None and cov.shape[1] != 4:
        raise DataError(
            "out_of_range", f"x0_cov must hold 4 values; got {cov.shape[1]}", source=source, column="x0_cov"
        )
    if arrays.get("fv_d_hist") is None or arrays.get("fv_v_hist") is None:
        arrays["fv_d_hist"] = arrays["fv_v_hist"] = None
    where = {k: frame[k].to_numpy() for k in ("run_id", "signal_group", "t0", "trip_id") if k in frame}
    if "fv_length" in frame:
        where["fv_length"] = pd.to_numeric(frame["fv_length"], errors="coerce").to_numpy(float)
    if "tl_phase" in arrays:
        where |= {"tl_phase": arrays["tl_phase"], "tl_elapsed": arrays.get("tl_elapsed")}
    try:
        return ForecastRequest.from_arrays(
            arrays["d_hist"],
            arrays["v_hist"],
            frame["tod"].to_numpy(float),
            arrays.get("fv_d_hist"),
            arrays.get("fv_v_hist"),
            None if cov is None else cov.reshape(-1, 2, 2),
            **where,
        )
    except DataError as exc:
        row = None if exc.row is None else first_row + exc.row
        raise DataError(exc.rule, exc.detail, source=source, row=row, column=exc.column) from None


def _list_column(column: pd.Series, name: str, source: str, first_row: int, optional: bool) -> np.ndarray:
    """A list column as a (B, L) float array (a null list: NaN where ``optional``, else an error); None
    where every list of an ``optional`` column is null."""
    lengths = column.map(lambda x: -1 if x is None or (np.ndim(x) == 0 and pd.isna(x)) else len(x)).to_numpy()
    given = lengths >= 0
    if not given.all() and not optional:
        row = int(np.flatnonzero(~given)[0])
        raise DataError("nan", f"{name} is missing", source=source, row=first_row + row, column=name)
    if not given.any():
        return None
    width = int(lengths[given][0])
    if (lengths[given] != width).any():
        row = int(np.flatnonzero(given & (lengths != width))[0])
        raise DataError(
            "out_of_range",
            f"{name} holds {lengths[row]} values where the first vehicle's holds {width}",
            source=source,
            row=first_row + row,
            column=name,
        )
    out = np.full((len(column), width), np.nan)
    out[given] = np.stack([np.asarray(x, float) for x in column[given]])
    return out


def read_origins(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The ``trip_id`` (integers) and ``t0`` (s, finite) columns of an origins table (CSV or parquet): the
    vehicles of a tracks table to forecast, and from when.

    Raises:
        DataError: the file cannot be read, a column is missing, or a value is not an integer id or a
            finite time (naming the row).
    """
    from tlprob.data.io import read_table

    frame, _ = read_table(path, numeric=("trip_id", "t0"))
    source = str(path)
    for column in ("trip_id", "t0"):
        if column not in frame:
            raise DataError("missing_column", f"an origins table needs {column}", source=source, column=column)
    if frame.empty:
        raise DataError("empty", "the origins table holds no row", source=source)
    for column in ("trip_id", "t0"):
        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(float)
        bad = ~np.isfinite(values) | ((values != np.round(values)) if column == "trip_id" else False)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            kind = "an integer id" if column == "trip_id" else "a finite time, s"
            raise DataError(
                "not_numeric", f"{frame[column].iloc[row]!r} is not {kind}", source=source, row=row, column=column
            )
        if column == "trip_id":
            trip_ids = values.astype(np.int64)
        else:
            t0 = values
    return trip_ids, t0


def summarise(forecast, request: ForecastRequest, quantiles=QUANTILES) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The two output tables of a forecast: per vehicle the mode probabilities (:data:`VEHICLE_COLUMNS`),
    and per vehicle and horizon step (``time`` after t0, s) the ``quantiles`` of ``d`` (m) and ``v``
    (m/s), columns ``d_q05``, ``v_q50``, ..."""
    ids = {"trip_id": request.trip_id}
    if request.t0 is not None:
        ids["t0"] = request.t0
    modes = forecast.modes()
    vehicles = pd.DataFrame(ids | {c: modes[c].to_numpy() for c in VEHICLE_COLUMNS})
    vehicles["signal_status"] = forecast.signal_status
    B, F = forecast.d.shape[0], forecast.d.shape[2]
    steps = pd.DataFrame({k: np.repeat(v, F) for k, v in ids.items()})
    steps["time"] = np.tile(forecast.times, B)
    for var in ("d", "v"):
        q = forecast.quantiles(quantiles, var)  # (Q, B, F)
        for level, values in zip(quantiles, q):
            steps[f"{var}_q{round(level * 100):02d}"] = values.reshape(-1)
    return vehicles, steps


def forecast_partition(
    part: pd.DataFrame,
    index: int,
    out_dir: str,
    forecaster: Forecaster,
    signals,
    horizon: float,
    particles: int,
    seed: int,
    quantiles=QUANTILES,
    source: str = "requests",
    first_row: int = 0,
    batch: int = BATCH_VEHICLES,
) -> dict:
    """Forecast partition ``index`` of a requests table (its rows from ``first_row`` on), ``batch``
    vehicles at a time, batch ``j`` with seed ``seed + first_row + j * batch``, and write its two output
    files; returns its counts (vehicles, quantile rows, vehicles out of distribution)."""
    part = part.reset_index(drop=True)
    vehicles, steps = [], []
    for lo in range(0, len(part), batch):
        request = request_from_frame(part.iloc[lo : lo + batch], source, first_row + lo)
        fc = forecaster.forecast(request, signals, horizon=horizon, n_particles=particles, seed=seed + first_row + lo)
        v, s = summarise(fc, request, quantiles)
        vehicles.append(v)
        steps.append(s)
    out = Path(out_dir)
    name = f"part-{index:05d}.parquet"
    for sub, tables in (("vehicles", vehicles), ("quantiles", steps)):
        table = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()
        atomic_write(out / sub / name, lambda tmp: table.to_parquet(tmp, index=False))
    return {
        "vehicles": int(sum(len(v) for v in vehicles)),
        "quantile_rows": int(sum(len(s) for s in steps)),
        "out_of_distribution": int(sum(v["out_of_distribution"].sum() for v in vehicles)),
    }


@dataclass
class BatchResult:
    """What :func:`forecast_batch` did: the vehicles and quantile rows written, how many vehicles were
    flagged out of distribution, the partitions, where, and how long it took (s)."""

    vehicles: int
    quantile_rows: int
    out_of_distribution: int
    partitions: int
    out: Path
    seconds: float


def forecast_batch(
    requests: str | Path,
    out: str | Path,
    forecaster: Forecaster | None = None,
    signals=None,
    horizon: float = 5.0,
    particles: int = 100,
    seed: int = 0,
    quantiles=QUANTILES,
    runner: Runner | None = None,
    partition_vehicles: int = PARTITION_VEHICLES,
    batch_vehicles: int = BATCH_VEHICLES,
) -> BatchResult:
    """Forecast every vehicle of the requests table ``requests`` (a parquet file, or a directory of them)
    into ``out`` (see the module's docs), one partition per chunk of ``runner`` (default: serially, no progress bar).

    ``signals`` is the timeline read by requests with ``run_id``, ``signal_group`` and ``t0``. The
    output directory must be visible to the runner's workers (a local cluster's are).

    Raises:
        DataError: the table cannot be read (``unreadable``), holds no vehicle (``empty``) or breaks a
            rule of :func:`request_from_frame` (naming the row).
    """
    import dask.dataframe as dd
    import pyarrow.dataset as ds

    started = time.perf_counter()
    runner = runner or Runner(progress=False)
    forecaster = forecaster or Forecaster()
    DEFAULT_GRID.steps_for(horizon)
    source = str(requests)
    try:
        dataset = ds.dataset(requests, format="parquet")
        rows = dataset.count_rows()
    except (OSError, ValueError) as exc:
        raise DataError("unreadable", f"not a parquet file or dataset ({one_line(exc, 200)})", source=source) from None
    if rows == 0:
        raise DataError("empty", "the requests table holds no vehicle", source=source)
    for name in ("trip_id", "tod", "d_hist", "v_hist"):
        if name not in dataset.schema.names:
            raise DataError("missing_column", f"a requests table needs {name}", source=source, column=name)
    table = dd.read_parquet(requests).repartition(npartitions=math.ceil(rows / partition_vehicles))
    lengths = table["trip_id"].map_partitions(len).compute(scheduler="synchronous").to_numpy()
    first_rows, n_parts = np.r_[0, np.cumsum(lengths)[:-1]], len(lengths)
    parts = table.to_delayed()
    shared, timeline = runner.share(forecaster), runner.share(signals)
    out = Path(out)
    handles = [
        runner.submit(
            forecast_partition,
            runner.compute(part),
            k,
            str(out),
            shared,
            timeline,
            horizon,
            particles,
            seed,
            tuple(quantiles),
            source,
            int(first_rows[k]),
            batch_vehicles,
            label=f"forecast-batch partition {k + 1}/{n_parts}",
        )
        for k, part in enumerate(parts)
    ]
    counts = runner.gather(handles, "forecasting vehicles", unit="partition")
    runner.release(handles)
    result = BatchResult(
        sum(c["vehicles"] for c in counts),
        sum(c["quantile_rows"] for c in counts),
        sum(c["out_of_distribution"] for c in counts),
        n_parts,
        out,
        time.perf_counter() - started,
    )
    manifest = {
        "requests": source,
        "rows_in": rows,
        "vehicles": result.vehicles,
        "quantile_rows": result.quantile_rows,
        "out_of_distribution": result.out_of_distribution,
        "partitions": n_parts,
        "horizon_s": horizon,
        "particles": particles,
        "seed": seed,
        "quantiles": list(quantiles),
        "model": {"variant": forecaster.variant, "models_dir": str(forecaster.models_dir or "shipped")},
        "calibration": None if forecaster.calibration is None else forecaster.calibration.summary(),
    }
    atomic_write(out / "manifest.json", lambda tmp: Path(tmp).write_text(json.dumps(manifest, indent=2)))
    return result
