"""Live forecasts for every vehicle at an intersection, one call per tick (the V2I / automated-vehicle user).

:class:`LiveIntersection` takes, at each tick (say every 0.1 s), the measurements of every vehicle it
sees and the signal timeline as SPaT announces it, and returns each vehicle's forecast and P(stop).
Per vehicle it keeps an :class:`~tlprob.tracking.OnlineTracker` (filterpy) fed at every tick, the 2 s
history of the tracker's estimates on the model grid, and, once that history is full, a
:class:`~tlprob.inference.smc.ParticleFilter` stepped with the measurements at each grid time. A tick
therefore costs a tracker update per vehicle, and at grid times a filter step and one forecast per
vehicle from its filtered particles: nothing is re-filtered from the start. Between grid times the
filters do not move, so a tick returns the forecasts of the last grid time (they start there).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from tlprob.data.schema import NOMINAL_VEHICLE_LENGTH
from tlprob.data.signals import SignalTimeline
from tlprob.distributed import cores
from tlprob.errors import DataError
from tlprob.inference.forecast import Forecast
from tlprob.inference.request import ForecastRequest
from tlprob.inference.signal_future import signal_future
from tlprob.inference.smc import FilterCollapse, ParticleFilter, forecast_many, step_many
from tlprob.tracking import OnlineTracker

#: A vehicle not measured for this long, s, is forgotten.
FORGET_AFTER_S = 2.0


@dataclass
class _Vehicle:
    """What the live forecaster keeps of one vehicle."""

    tracker: OnlineTracker
    signal_group: str
    d: list[float] = field(default_factory=list)  # the tracker's estimates at grid times
    v: list[float] = field(default_factory=list)
    fv_d: list[float] = field(default_factory=list)  # NaN where no front vehicle
    fv_v: list[float] = field(default_factory=list)
    filter: ParticleFilter | None = None
    forecast: Forecast | None = None  # of the filter as it stands; None once it is stepped or started
    modes: dict | None = None  # the forecast's Forecast.modes, {column: value}
    last_seen: float = -np.inf
    last_grid: float | None = None  # the grid time of the newest history entry, s


@dataclass
class _Step:
    """A vehicle's filter step of a grid time, waiting to be taken with the other vehicles'."""

    row: object  # its measurement row of the tick
    vehicle: _Vehicle
    future: tuple  # (phase, elapsed) (1, F) of its signal group from the last grid time on
    z: np.ndarray  # (1, 2) measured [d, v]
    fv_z: np.ndarray | None  # (1, 2) its front vehicle's tracked [d, v], or None


@dataclass
class LiveTick:
    """What one :meth:`LiveIntersection.tick` returns.

    Attributes:
        time: the tick's time, s.
        vehicles: one row per vehicle seen: ``vehicle_id``, ``ready`` (its 2 s history is full and it is
            forecast), ``p_stop`` (the filter's P(stop | measurements so far), NaN where no intent is drawn),
            ``p_pass``, ``p_stop_bound`` and ``red_violation_rate`` of its forecast, ``ess`` (the filter's
            effective sample size), ``d_median_end`` (m, the median distance to the line at the horizon's end).
        forecasts: the forecast of each ready vehicle, by id, from its filter's last grid time (between grid
            times, the same forecast as at the last one).
    """

    time: float
    vehicles: pd.DataFrame
    forecasts: dict = field(default_factory=dict)


class LiveIntersection:
    """Per-tick forecasts and P(stop) of the vehicles approaching one intersection.

    Args:
        forecaster: the policies, decision model, grid and tracker parameters (default: the shipped models, on
            every core this process may use: the kernel splits each tick's particles over them).
        n_particles: particles of each vehicle's filter.
        horizon: forecast horizon, s.
        seed: seeds every vehicle's filter (with its id, so that vehicles draw apart).
        run_id: the run of the signal timeline that holds this intersection's signal groups.
    """

    #: The columns a tick's measurements must have; ``fv_range``/``fv_range_rate`` (NaN: no front vehicle)
    #: and ``fv_length`` may be given too.
    COLUMNS = ("vehicle_id", "d", "v", "signal_group", "tod")

    def __init__(self, forecaster=None, n_particles: int = 200, horizon: float = 5.0, seed: int = 0, run_id: int = 0):
        from tlprob.inference.forecaster import Forecaster

        self.forecaster = forecaster or Forecaster(threads=cores())
        self.n_particles, self.horizon, self.seed, self.run_id = n_particles, horizon, seed, run_id
        self.forecaster.grid.steps_for(horizon)  # a horizon off the grid is refused now
        self._vehicles: dict = {}

    @property
    def vehicles(self) -> list:
        """The ids of the vehicles kept."""
        return list(self._vehicles)

    def tick(self, time: float, measurements: pd.DataFrame, signals: SignalTimeline) -> LiveTick:
        """Take the measurements of ``time`` (s) and the signal as announced now; return every vehicle's state.

        Args:
            measurements: one row per vehicle measured now, columns :attr:`COLUMNS` (``d`` m to its
                stop line, ``v`` m/s, ``tod`` h) and optionally ``fv_range``, ``fv_range_rate`` (m, m/s;
                NaN: no front vehicle) and ``fv_length`` (m).
            signals: the timeline of every signal group (run ``run_id``) as far as SPaT announces it; past
                its end a phase is held.

        Raises:
            DataError: a missing column (``missing_column``), a vehicle measured twice (``conflicting_duplicate``), a
                measurement the tracker refuses, or a time not after the last tick's.
        """
        missing = [c for c in self.COLUMNS if c not in measurements]
        if missing:
            raise DataError("missing_column", f"the measurements lack {missing}", source="tick", column=missing[0])
        if measurements["vehicle_id"].duplicated().any():
            first = measurements.loc[measurements["vehicle_id"].duplicated(), "vehicle_id"].iloc[0]
            raise DataError(
                "conflicting_duplicate",
                f"vehicle {first} is measured twice in one tick",
                source="tick",
                column="vehicle_id",
            )
        grid = self.forecaster.grid
        on_grid = abs(time / grid.dt - round(time / grid.dt)) < 1e-6
        # the signal from the last grid time on: a filter's step from it to now reads its phase first
        futures = self._signal_futures(time - grid.dt, set(measurements["signal_group"].astype(str)), signals)
        seen, steps = [], []
        for row in measurements.itertuples(index=False):
            vehicle = self._vehicles.get(row.vehicle_id)
            if vehicle is None:
                vehicle = self._vehicles[row.vehicle_id] = _Vehicle(
                    OnlineTracker(self.forecaster.tracker), str(row.signal_group)
                )
            fv_range = getattr(row, "fv_range", np.nan)
            has_fv = bool(np.isfinite(fv_range))
            vehicle.tracker.update(
                time,
                d=float(row.d),
                v=float(row.v),
                fv_range=float(fv_range) if has_fv else None,
                fv_range_rate=float(row.fv_range_rate) if has_fv else None,
            )
            vehicle.last_seen = time
            if on_grid:
                step = self._on_grid_step(row, vehicle, futures[vehicle.signal_group], time, signals)
                if step is not None:
                    steps.append(step)
            seen.append(row.vehicle_id)
        self._step_filters(steps, time)
        ready = [vid for vid in seen if self._vehicles[vid].filter is not None]
        stale = [self._vehicles[vid] for vid in ready if self._vehicles[vid].forecast is None]
        if stale:
            for vehicle, forecast in zip(stale, forecast_many([v.filter for v in stale], self.horizon)):
                vehicle.forecast = forecast
                vehicle.modes = {name: x[0] for name, x in forecast.modes(frame=False).items()}
        forecasts = {vid: self._vehicles[vid].forecast for vid in ready}
        rows = [_summary(vid, self._vehicles[vid], forecasts.get(vid)) for vid in seen]
        for vid in [v for v, kept in self._vehicles.items() if time - kept.last_seen > FORGET_AFTER_S]:
            del self._vehicles[vid]
        return LiveTick(time, pd.DataFrame(rows, columns=_SUMMARY), forecasts)

    # ------------------------------------------------------------------ internals
    def _signal_futures(self, time: float, groups: set[str], signals: SignalTimeline) -> dict:
        """Per signal group, ``(phase, elapsed)`` (1, F) over a filter's signal span from ``time``, s."""
        from tlprob.inference.smc import SIGNAL_SPAN_S

        grid = self.forecaster.grid
        groups = sorted(groups)
        future = signal_future(
            signals,
            np.full(len(groups), self.run_id),
            groups,
            np.full(len(groups), time),
            grid.steps_for(SIGNAL_SPAN_S),
            grid.dt,
            "hold",
        )
        return {g: (future.phase[i : i + 1], future.elapsed[i : i + 1]) for i, g in enumerate(groups)}

    def _on_grid_step(self, row, vehicle: _Vehicle, future, time: float, signals: SignalTimeline) -> _Step | None:
        """At a grid time: the tracker's estimate into the history, and the filter started, or its step to now
        returned for :meth:`_step_filters` to take with the other vehicles'.

        Grid times the vehicle was not measured at (a dropout) get the history interpolated between the
        estimates on either side, and filter steps that only propagate (taken here, one by one)."""
        tracker, grid = vehicle.tracker, self.forecaster.grid
        H = grid.history_steps
        d, v = (float(x) for x in tracker.ego_mean[:2])
        lead = tracker.lead_mean
        length = float(getattr(row, "fv_length", NOMINAL_VEHICLE_LENGTH))
        fv_d, fv_v = (np.nan, np.nan) if lead is None else (d - lead[0] - length, v + lead[1])
        had_fv = bool(np.isfinite(vehicle.fv_d[-1])) if vehicle.fv_d else None
        missed = 0 if vehicle.last_grid is None else max(round((time - vehicle.last_grid) / grid.dt) - 1, 0)
        now = {"d": d, "v": v, "fv_d": fv_d, "fv_v": fv_v}
        for name, x in now.items():
            buffer = getattr(vehicle, name)
            if missed and buffer:
                buffer.extend(np.interp(np.arange(1, missed + 1), [0, missed + 1], [buffer[-1], x]).tolist())
            buffer.append(x)
            del buffer[:-H]
        vehicle.last_grid = time
        vehicle.forecast = None
        if vehicle.filter is not None and had_fv == bool(np.isfinite(fv_d)):
            fv_z = np.array([[fv_d, fv_v]]) if np.isfinite(fv_d) else None
            try:
                for k in range(missed, 0, -1):  # propagate through the grid times it was not measured at
                    gone = self._signal_futures(time - (k + 1) * grid.dt, {vehicle.signal_group}, signals)
                    vehicle.filter.step(np.full((1, 2), np.nan), None, *gone[vehicle.signal_group])
                return _Step(row, vehicle, future, np.array([[float(row.d), float(row.v)]]), fv_z)
            except FilterCollapse:
                pass  # started again below, from the tracker's history
        if len(vehicle.d) == H:
            vehicle.filter = self._start(row, vehicle, future, time)
        return None

    def _step_filters(self, steps: list[_Step], time: float) -> None:
        """The filter steps of a grid time, every vehicle's in one kernel pass (:func:`step_many`); a filter
        that collapses is started again from its vehicle's history."""
        if not steps:
            return
        results = step_many(
            [s.vehicle.filter for s in steps], [s.z for s in steps], [s.fv_z for s in steps], [s.future for s in steps]
        )
        for s, result in zip(steps, results):
            if isinstance(result, FilterCollapse):
                s.vehicle.filter = self._start(s.row, s.vehicle, s.future, time)

    def _start(self, row, vehicle: _Vehicle, future, time: float) -> ParticleFilter:
        """A filter for ``vehicle`` from its 2 s history (the front vehicle's where it had one throughout)."""
        fv_d, fv_v = np.array(vehicle.fv_d), np.array(vehicle.fv_v)
        with_fv = bool(np.isfinite(fv_d).all())
        request = ForecastRequest.from_arrays(
            np.array(vehicle.d),
            np.array(vehicle.v),
            float(row.tod),
            fv_d if with_fv else None,
            fv_v if with_fv else None,
            x0_cov=vehicle.tracker.ego_cov[:2, :2],
            tl_phase=future[0][:, 1:],  # from now on
            tl_elapsed=future[1][:, 1:],
            trip_id=np.array([row.vehicle_id]),
            t0=np.array([time]),
            fv_length=float(getattr(row, "fv_length", NOMINAL_VEHICLE_LENGTH)) if with_fv else None,
        )
        filt = ParticleFilter(self.forecaster, self.n_particles, seed=_vehicle_seed(self.seed, row.vehicle_id))
        filt.init(request)
        return filt


_SUMMARY = ["vehicle_id", "ready", "p_stop", "p_pass", "p_stop_bound", "red_violation_rate", "ess", "d_median_end"]


def _summary(vehicle_id, vehicle: _Vehicle, forecast: Forecast | None) -> list:
    """One row of :attr:`LiveTick.vehicles`."""
    if forecast is None:
        return [vehicle_id, False] + [np.nan] * (len(_SUMMARY) - 2)
    modes = vehicle.modes
    return [
        vehicle_id,
        True,
        float(vehicle.filter.p_stop()[0]),
        float(modes["p_pass"]),
        float(modes["p_stop_bound"]),
        float(modes["red_violation_rate"]),
        float(vehicle.filter.ess[0]),
        float(np.median(forecast.d[0, :, -1])),
    ]


def _vehicle_seed(seed: int, vehicle_id) -> int:
    """A seed per (seed, vehicle id): the same vehicle draws the same particles in every run."""
    import zlib

    return int(np.random.SeedSequence([seed, zlib.crc32(str(vehicle_id).encode())]).generate_state(1)[0])
