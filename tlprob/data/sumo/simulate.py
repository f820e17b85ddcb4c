"""Run SUMO through libsumo and record host-vehicle tracks at 10 Hz with their signal timeline.

One *run* simulates one site of a family (:mod:`tlprob.data.sumo.family`) from an empty network:
``warmup`` seconds unrecorded, then ``duration`` seconds during which every departing car that goes
straight on is a recorded trip (heavy vehicles and left turns never are), then a drain until every
recorded trip has left the recording zone (new vehicles keep arriving, unrecorded, so the last trips
still see traffic). Per step and recorded vehicle inside ``record_from >= d >= record_to``: distance
to its stop line, speed, acceleration, its leader within radar range (range, range rate, id, length)
and its signal group. The signal timeline is read from the traffic light every step.

libsumo holds one simulation per process, so :func:`simulate_runs` runs one per chunk of a
:class:`tlprob.distributed.Runner`, whose workers are single-threaded processes.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from tlprob.data.io import json_tuples
from tlprob.data.schema import Phase
from tlprob.data.sumo import import_sumo
from tlprob.data.sumo.demand import DemandProfile
from tlprob.data.sumo.drivers import DriverPopulation, sample_drivers, vtype_xml
from tlprob.data.sumo.family import Site
from tlprob.data.sumo.network import APPROACHES, TLS_ID, Network, _binary, build_network
from tlprob.data.sumo.signal_plan import write_program
from tlprob.data.sumo.signal_response import SignalResponse
from tlprob.distributed import Runner

#: SUMO step, s: recording at 10 Hz.
SUMO_STEP = 0.1
#: Recording starts at least this far after a vehicle enters a short approach, m.
MIN_RUN_IN = 5.0
#: Trip ids are ``run_id * TRIP_ID_BASE + vehicle number``.
TRIP_ID_BASE = 1_000_000
_STATE_PHASE = {"G": Phase.G, "g": Phase.G, "y": Phase.Y, "Y": Phase.Y, "r": Phase.R, "u": Phase.R}


@dataclass(frozen=True)
class RecordingSpec:
    """What is recorded and where.

    Attributes:
        record_from: start recording a trip once its distance to the stop line is below this, m (on a
            shorter approach, :data:`MIN_RUN_IN` after it enters).
        record_to: stop recording once the trip is this far past the stop line (negative), m.
        radar_range: front vehicles farther than this are not detected, m.
        max_drain: longest time after the recording window to wait for recorded trips, s.
    """

    record_from: float = 250.0
    record_to: float = -120.0
    radar_range: float = 120.0
    max_drain: float = 400.0


@dataclass(frozen=True)
class RunSpec:
    """One simulation run.

    Attributes:
        run_id: id of the run (also the high digits of its trip ids).
        seed: seed of this run's random draws (demand, drivers) and of SUMO itself.
        tod_start: time of day at the run clock's t = 0, h.
        warmup: unrecorded start-up, s.
        duration: window of departures that are recorded, s.
        site: the intersection it simulates (geometry, signal plan, driver mix, demand, heavy vehicles).
    """

    run_id: int
    seed: int
    tod_start: float
    warmup: float
    duration: float
    site: Site

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields, the site as a nested dict; inverse of :meth:`from_dict`."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RunSpec:
        """Rebuild a run from :meth:`to_dict` output."""
        return cls(**{**d, "site": Site.from_dict(d["site"])})


@dataclass(frozen=True)
class SimulationConfig:
    """Everything a run shares with the other runs of a corpus: the driver population before its site's
    mix, the demand profile before its site's scale, and the recording."""

    population: DriverPopulation = field(default_factory=DriverPopulation)
    demand: DemandProfile = field(default_factory=DemandProfile)
    recording: RecordingSpec = field(default_factory=RecordingSpec)

    def to_dict(self) -> dict:
        """JSON-ready dict of the three nested configs; inverse of :meth:`from_dict`."""
        return {
            "population": self.population.to_dict(),
            "demand": self.demand.to_dict(),
            "recording": asdict(self.recording),
        }

    @classmethod
    def from_dict(cls, d: dict) -> SimulationConfig:
        """Rebuild the config from :meth:`to_dict` output (JSON lists become tuples again)."""
        pop, demand = json_tuples(d["population"]), json_tuples(d["demand"])
        return cls(
            DriverPopulation(**pop),
            DemandProfile(**demand),
            RecordingSpec(**d["recording"]),
        )


@dataclass
class RunResult:
    """Noise-free tracks and the signal timeline of one run.

    Attributes:
        tracks: truth columns ``d_true, v_true, a_true, fv_range_true, fv_range_rate_true`` plus
            ``trip_id, run_id, site_id, vehicle_id, signal_group, time, tod, fv_present, fv_id, fv_length``.
        signals: intervals with columns ``run_id, signal_group, start, end, phase`` (phase names).
        drivers: the sampled parameters of every recorded trip (index trip_id).
        info: counts (vehicles inserted, recorded, simulated seconds, ...).
    """

    tracks: pd.DataFrame
    signals: pd.DataFrame
    drivers: pd.DataFrame
    info: dict


def _routes_xml(network: Network, departures: list[tuple[float, str]], drivers: pd.DataFrame, left: np.ndarray) -> str:
    lines = ["<routes>"]
    for a in APPROACHES:
        lines.append(f'  <route id="r{a}" edges="{" ".join(network.route(a))}"/>')
        lines.append(f'  <route id="r{a}L" edges="{" ".join(network.route(a, left=True))}"/>')
    for k, ((t, approach), (_, drv)) in enumerate(zip(departures, drivers.iterrows())):
        lines.append(vtype_xml(f"t{k}", drv))
        route, lane = (f"r{approach}L", "best") if left[k] else (f"r{approach}", "free")
        lines.append(
            f'  <vehicle id="{k}" type="t{k}" route="{route}" depart="{t:.1f}" departLane="{lane}" departSpeed="max"/>'
        )
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


def simulate_run(
    spec: RunSpec, config: SimulationConfig = SimulationConfig(), workdir: str | Path | None = None
) -> RunResult:
    """Simulate one run and return its noise-free tracks and signal timeline. Deterministic given ``spec``."""
    libsumo = import_sumo("libsumo")

    with tempfile.TemporaryDirectory(prefix=f"tlprob_run{spec.run_id}_") as tmp:
        work = Path(workdir or tmp)
        site = spec.site
        network = build_network(site.intersection, work)
        tls_file = write_program(site.plan, network, work / "tls.add.xml")
        rng = np.random.default_rng(spec.seed)
        t_rec0, t_rec1 = spec.warmup, spec.warmup + spec.duration
        t_stop = t_rec1 + config.recording.max_drain
        demand = config.demand.scaled(site.demand_scale * site.intersection.lanes / 2)
        departures = demand.arrivals(spec.tod_start, 0.0, t_stop, rng)
        dep_tod = np.array([spec.tod_start + t / 3600.0 for t, _ in departures]) % 24.0
        population = site.population(config.population)
        drivers = sample_drivers(population, dep_tod, site.intersection.speed_limit, rng, site.heavy_share)
        left = rng.random(len(departures)) < site.left_share
        (work / "routes.rou.xml").write_text(_routes_xml(network, departures, drivers, left))
        through_car = ~drivers["heavy"].to_numpy() & ~left
        recorded = {str(k) for k, (t, _) in enumerate(departures) if t_rec0 <= t < t_rec1 and through_car[k]}

        cmd = [
            _binary("sumo"),
            "-n",
            str(network.net_file),
            "-r",
            str(work / "routes.rou.xml"),
            "-a",
            str(tls_file),
            "--step-length",
            str(SUMO_STEP),
            "--seed",
            str(spec.seed % 2**31),
            "--tls.yellow.min-decel",
            str(population.hardest_signal_braking),
            "--time-to-teleport",
            "-1",
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--duration-log.disable",
            "true",
            "--end",
            str(t_stop + 1.0),
        ]
        libsumo.start(cmd)
        try:
            rows, intervals, info = _record(
                libsumo, spec, config, network, recorded, drivers, population, t_rec1, t_stop
            )
        finally:
            libsumo.close()

    tracks = pd.DataFrame(
        rows,
        columns=[
            "vid",
            "time",
            "d_true",
            "v_true",
            "a_true",
            "fv_id",
            "fv_range_true",
            "fv_range_rate_true",
            "fv_length",
        ],
    )
    # SUMO's Euler step moves a vehicle by its *new* speed, x[n] = x[n-1] + v[n]·dt, which lags the
    # trajectory its speeds describe by half a step. Record the position consistent with those
    # speeds under the trapezoidal rule (the paper's eq. 7), x[n] - v[n]·dt/2, so that d' = -v and
    # r' = r_dot hold exactly in the truth and a rollout of the true actions reproduces it.
    tracks["d_true"] += 0.5 * SUMO_STEP * tracks["v_true"]
    tracks["fv_range_true"] -= 0.5 * SUMO_STEP * tracks["fv_range_rate_true"]
    vid = tracks.pop("vid").to_numpy()
    base = spec.run_id * TRIP_ID_BASE
    tracks.insert(0, "trip_id", base + vid)
    tracks.insert(1, "run_id", spec.run_id)
    tracks.insert(2, "site_id", site.site_id)
    tracks.insert(3, "vehicle_id", base + vid)
    tracks.insert(4, "signal_group", np.array([departures[k][1] for k in vid], dtype=object))
    tracks["tod"] = np.mod(spec.tod_start + tracks["time"] / 3600.0, 24.0)
    tracks["fv_present"] = tracks["fv_id"] >= 0
    tracks["fv_id"] = np.where(tracks["fv_present"], base + tracks["fv_id"], -1)
    tracks = tracks.sort_values(["trip_id", "time"], kind="stable").reset_index(drop=True)
    signals = pd.DataFrame(intervals, columns=["signal_group", "start", "end", "phase"])
    signals.insert(0, "run_id", spec.run_id)
    drv = drivers.iloc[sorted(int(k) for k in recorded)].copy()
    drv.index = base + drv.index.to_numpy()
    drv.index.name = "trip_id"
    info |= {
        "run_id": spec.run_id,
        "vehicles_scheduled": len(departures),
        "trips_recorded": int(tracks.trip_id.nunique()),
    }
    return RunResult(tracks=tracks, signals=signals, drivers=drv, info=info)


def _record(ls, spec, config, network, recorded, drivers, population, t_rec1, t_stop):
    """The 10 Hz loop: step SUMO, read the signal and every recorded vehicle in the zone."""
    rec = config.recording
    v_get, tl = ls.vehicle, ls.trafficlight
    min_gap, length = drivers["min_gap"].to_numpy(), drivers["length"].to_numpy()
    setback = spec.site.intersection.stop_line_setback
    record_from = min(rec.record_from, network.approach_length - setback - MIN_RUN_IN)
    edges = {a: network.approach_edge(a) for a in APPROACHES}
    response = SignalResponse(ls, edges, drivers, population, setback, spec.site.plan.yellow)
    first_link = {a: network.links[a][0] for a in APPROACHES}
    phase_now: dict[str, tuple[float, str]] = {}
    intervals: list[tuple[str, float, float, str]] = []
    line_odometer: dict[str, float] = {}
    finished: set[str] = set()
    rows: list[tuple] = []
    never_inserted = set(recorded)
    collisions: list[tuple] = []
    teleports: list[tuple] = []
    t = 0.0
    while True:
        ls.simulationStep()
        t = round(ls.simulation.getTime(), 3)
        collisions.extend(ls.simulation.getCollisions())
        teleports.extend((t, v) for v in ls.simulation.getStartingTeleportIDList())
        t_switch = round(t - SUMO_STEP, 3)  # the state read now has been in force since the step began
        state = tl.getRedYellowGreenState(TLS_ID)
        for a, i in first_link.items():
            ph = _STATE_PHASE[state[i]].name
            if a not in phase_now:
                phase_now[a] = (t_switch, ph)
            elif phase_now[a][1] != ph:
                intervals.append((a, phase_now[a][0], t_switch, phase_now[a][1]))
                phase_now[a] = (t_switch, ph)
                response.phase_changed(a, ph, t)
        response.step(t)
        for vid in v_get.getIDList():
            if vid not in recorded or vid in finished:
                continue
            never_inserted.discard(vid)
            odo = v_get.getDistance(vid)
            if vid not in line_odometer:
                line_odometer[vid] = odo + network.approach_length - v_get.getLanePosition(vid) - setback
            d = line_odometer[vid] - odo
            if d > record_from:
                continue
            if d < rec.record_to:
                finished.add(vid)
                continue
            speed = v_get.getSpeed(vid)
            leader = v_get.getLeader(vid, rec.radar_range)
            if leader is not None and leader[0]:
                lid, gap = leader
                rng_m = gap + min_gap[int(vid)]
                row_fv = (
                    (int(lid), rng_m, v_get.getSpeed(lid) - speed, length[int(lid)])
                    if 0 < rng_m <= rec.radar_range
                    else (-1, math.nan, math.nan, math.nan)
                )
            else:
                row_fv = (-1, math.nan, math.nan, math.nan)
            rows.append((int(vid), t, d, speed, v_get.getAcceleration(vid)) + row_fv)
        arrived = ls.simulation.getArrivedIDList()
        finished.update(v for v in arrived if v in recorded)
        if t >= t_rec1 and len(finished) >= len(recorded):
            break
        if t >= t_stop:
            break
    for a, (t0, ph) in phase_now.items():
        intervals.append((a, t0, t, ph))
    info = {
        "simulated_s": t,
        "trips_unfinished": len(recorded) - len(finished),
        "trips_never_inserted": len(never_inserted),
        "collisions": len(collisions),
        "teleports": len(teleports),
    }
    return rows, intervals, info


def simulate_runs(
    specs: list[RunSpec], config: SimulationConfig = SimulationConfig(), runner: Runner | None = None
) -> list[RunResult]:
    """Simulate several runs, one chunk each on ``runner`` (default: serially in this process, no
    progress bar), and return their results in ``specs`` order."""
    runner = runner or Runner(progress=False)
    return runner.map(simulate_run, specs, "simulating runs", unit="run", config=config)
