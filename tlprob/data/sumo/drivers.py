"""A heterogeneous, human-like driver population, one SUMO vType per vehicle, drawn to meet field data.

Each parameter's distribution is set so that the corpus meets the published field measurements of
:data:`tlprob.data.realism.FIELD_TARGETS` (``tlprob corpus --validate`` checks it):

* **Queue discharge.** ``startupDelay`` (SUMO: the extra delay before a stopped vehicle drives off)
  gives each driver a start-up reaction; with Krauss car-following, ``tau`` and ``accel`` it makes the
  start-up lost time and the saturation headway.
* **Yellow onset.** Each driver stops at yellow if its time to the stop line is at least its own
  threshold ``stop_tts`` (a logistic draw: the field's logistic P(stop) curve, per driver), and can
  still stop; its perception-reaction time ``drive_after_yellow`` (lognormal, Gates et al. 2007) is
  also SUMO's ``jmDriveAfterYellowTime``. The stop itself is :mod:`tlprob.data.sumo.signal_response`.
* **Speeds.** A driver's free speed is the limit plus its own excess (normal, km/h): ``speedFactor``.
* **Stops at red.** A first-to-stop driver halts ``stop_offset`` metres before the painted line
  (negative: past it), so queue leaders stand spread around the line, as real ones do.
* Driving styles at signals (cautious, average, assertive: ``decel`` uniform within a style) set how
  early and how hard a driver brakes for red lights and queues; ``decel`` is also its braking limit in
  Krauss car-following.

Every driver has ``jmDriveAfterRedTime = 0`` (SUMO: pass the yellow, and a red only if it cannot
stop any more), except the red-light runners, who also enter up to ``drive_after_red`` seconds of
red. The driver-state device (awareness < 1) adds perception errors of gaps and speed
differences; ``maximalReactionTime`` is left unset because it would change the action step length
and silently switch the whole simulation to ballistic integration.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from tlprob.data.schema import NOMINAL_VEHICLE_LENGTH

#: Car length, m: the schema's nominal length, so front-vehicle positions derived from radar range are exact.
VEHICLE_LENGTH = NOMINAL_VEHICLE_LENGTH


@dataclass(frozen=True)
class DriverPopulation:
    """Distributions of the per-driver SUMO parameters (SI units unless a field says otherwise).

    Lognormal parameters are (median, sigma of the log), normal ones (mean, sd), logistic ones
    (location, scale), uniform ones (low, high); lognormal, normal and logistic draws are clipped to
    their bounds.
    """

    accel: tuple[float, float] = (1.9, 0.15)
    accel_bounds: tuple[float, float] = (1.1, 3.0)
    #: Driving styles at signals: (name, share, decel low, decel high), decel uniform within a style, m/s².
    decel_styles: tuple[tuple[str, float, float, float], ...] = (
        ("cautious", 0.20, 2.0, 2.5),
        ("average", 0.40, 2.5, 4.0),
        ("assertive", 0.40, 5.5, 6.5),
    )
    emergency_decel: float = 9.0
    #: Free speed less the speed limit, km/h (normal); night drivers add ``night_speed_excess``.
    speed_excess: tuple[float, float] = (4.0, 8.0)
    speed_excess_bounds: tuple[float, float] = (-15.0, 30.0)
    night_speed_excess: float = 3.0
    tau: tuple[float, float] = (0.9, 0.65)
    tau_bounds: tuple[float, float] = (0.35, 2.5)
    sigma: tuple[float, float] = (0.05, 0.3)  # uniform
    min_gap: tuple[float, float] = (1.5, 3.0)  # uniform, m
    #: SUMO's ``startupDelay``: extra delay before a stopped vehicle drives off, s (lognormal).
    startup_delay: tuple[float, float] = (0.8, 0.35)
    startup_delay_bounds: tuple[float, float] = (0.2, 3.0)
    #: Perception-reaction time at yellow onset, s (lognormal; also SUMO's ``jmDriveAfterYellowTime``).
    drive_after_yellow: tuple[float, float] = (0.9, 0.4)
    drive_after_yellow_bounds: tuple[float, float] = (0.3, 3.0)
    #: A driver stops at yellow if its time to the stop line is at least this, s (logistic).
    stop_tts: tuple[float, float] = (2.5, 0.42)
    stop_tts_bounds: tuple[float, float] = (0.5, 8.0)
    #: Where a first-to-stop driver halts, metres before the painted line (normal; negative: past it).
    stop_offset: tuple[float, float] = (1.0, 1.5)
    stop_offset_bounds: tuple[float, float] = (-2.5, 6.0)
    #: The deceleration a driver who stops at yellow likes to brake at, at least, m/s² (lognormal).
    stop_decel: tuple[float, float] = (2.4, 0.3)
    stop_decel_bounds: tuple[float, float] = (1.8, 4.5)
    brake_onset: tuple[float, float] = (0.5, 0.9)  # uniform; brakes for a red once it needs this share of decel
    red_runner_share: float = 0.05
    night_red_runner_factor: float = 2.0
    drive_after_red: tuple[float, float] = (0.3, 1.5)  # uniform, s
    red_speed_factor: float = 0.8  # jmDriveRedSpeed as a share of the speed limit
    awareness: tuple[float, float] = (0.5, 0.95)  # uniform; driver-state device
    #: Drivers at most this many seconds (d / v) from the line decide at yellow onset, s.
    decision_horizon: float = 8.0
    #: Heavy vehicles: length (m), and their acceleration, braking (``decel``) and free speed against a car's.
    heavy_length: float = 12.0
    heavy_accel_factor: float = 0.5
    heavy_decel_factor: float = 0.7
    heavy_speed_excess: float = -5.0  # km/h
    #: The hardest braking any driver accepts to stop for a signal, m/s² (SUMO's
    #: ``--tls.yellow.min-decel``); a driver that would need more drives on.
    hardest_signal_braking: float = 5.5

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields (SI units); read back by :meth:`SimulationConfig.from_dict`."""
        return asdict(self)


def is_night(tod: np.ndarray) -> np.ndarray:
    """Night hours, 22:00-05:00."""
    tod = np.asarray(tod)
    return (tod >= 22.0) | (tod < 5.0)


def sample_drivers(
    pop: DriverPopulation, tod: np.ndarray, speed_limit: float, rng: np.random.Generator, heavy_share: float = 0.0
) -> pd.DataFrame:
    """Draw one driver per entry of ``tod`` (h, the driver's departure time of day).

    Args:
        speed_limit: the site's posted limit, m/s.
        heavy_share: share of heavy vehicles (``heavy``: the population's ``heavy_*`` length, acceleration,
            braking and speed), drawn after every other parameter.

    Returns:
        One row per driver with SUMO vType attributes (``accel``, ``decel``, ``tau``, ``speed_factor``,
        ``startup_delay``, ...), the junction-model parameters, ``awareness``, and the signal response
        of :mod:`~tlprob.data.sumo.signal_response` (``stop_tts``, s; ``stop_offset``, m;
        ``stop_decel``, m/s²; ``brake_onset``); ``red_runner`` marks red-light runners, ``heavy`` heavy
        vehicles (``length``, m).
    """
    n = len(tod)
    night = is_night(tod)

    def lognormal(spec, bounds):
        median, s = spec
        return np.clip(median * np.exp(s * rng.standard_normal(n)), *bounds)

    def normal(spec, bounds, shift=0.0):
        return np.clip(spec[0] + shift + spec[1] * rng.standard_normal(n), *bounds)

    def logistic(spec, bounds):
        return np.clip(rng.logistic(*spec, n), *bounds)

    names, shares, lows, highs = zip(*pop.decel_styles)
    style = rng.choice(len(names), size=n, p=np.asarray(shares) / np.sum(shares))
    excess = normal(pop.speed_excess, pop.speed_excess_bounds, pop.night_speed_excess * night)  # km/h
    out = pd.DataFrame(
        {
            "style": np.asarray(names, dtype=object)[style],
            "accel": lognormal(pop.accel, pop.accel_bounds),
            "decel": rng.uniform(np.asarray(lows)[style], np.asarray(highs)[style]),
            "speed_factor": 1.0 + excess / 3.6 / speed_limit,
            "tau": lognormal(pop.tau, pop.tau_bounds),
            "sigma": rng.uniform(*pop.sigma, n),
            "min_gap": rng.uniform(*pop.min_gap, n),
            "startup_delay": lognormal(pop.startup_delay, pop.startup_delay_bounds),
            "drive_after_yellow": lognormal(pop.drive_after_yellow, pop.drive_after_yellow_bounds),
            "stop_tts": logistic(pop.stop_tts, pop.stop_tts_bounds),
            "stop_offset": normal(pop.stop_offset, pop.stop_offset_bounds),
            "awareness": rng.uniform(*pop.awareness, n),
            "brake_onset": rng.uniform(*pop.brake_onset, n),
            "stop_decel": lognormal(pop.stop_decel, pop.stop_decel_bounds),
        }
    )
    share = pop.red_runner_share * np.where(night, pop.night_red_runner_factor, 1.0)
    out["red_runner"] = rng.random(n) < share
    out["drive_after_red"] = np.where(out["red_runner"], rng.uniform(*pop.drive_after_red, n), 0.0)
    out["drive_red_speed"] = pop.red_speed_factor * speed_limit
    out["emergency_decel"] = pop.emergency_decel
    heavy = rng.random(n) < heavy_share
    out["heavy"] = heavy
    out["length"] = np.where(heavy, pop.heavy_length, VEHICLE_LENGTH)
    out.loc[heavy, "accel"] *= pop.heavy_accel_factor
    out.loc[heavy, "decel"] *= pop.heavy_decel_factor
    out.loc[heavy, "speed_factor"] += pop.heavy_speed_excess / 3.6 / speed_limit
    return out


def vtype_xml(type_id: str, driver: pd.Series) -> str:
    """A SUMO ``<vType>`` element for one driver (Krauss car-following, Euler integration; a truck if ``heavy``)."""
    jm = f'jmDriveAfterYellowTime="{driver.drive_after_yellow:.3f}"'
    if driver.red_runner:
        jm += f' jmDriveAfterRedTime="{driver.drive_after_red:.3f}" jmDriveRedSpeed="{driver.drive_red_speed:.3f}"'
    else:
        jm += ' jmDriveAfterRedTime="0"'
    return (
        f'  <vType id="{type_id}" vClass="{"truck" if driver.heavy else "passenger"}" length="{driver.length}" '
        f'minGap="{driver.min_gap:.3f}" '
        f'accel="{driver.accel:.3f}" decel="{driver.decel:.3f}" emergencyDecel="{driver.emergency_decel:.3f}" '
        f'speedFactor="{driver.speed_factor:.4f}" speedDev="0" tau="{driver.tau:.3f}" '
        f'startupDelay="{driver.startup_delay:.3f}" '
        f'sigma="{driver.sigma:.3f}" {jm}>\n'
        f'    <param key="has.driverstate.device" value="true"/>\n'
        f'    <param key="device.driverstate.initialAwareness" value="{driver.awareness:.3f}"/>\n'
        f'    <param key="device.driverstate.minAwareness" value="0.1"/>\n'
        f"  </vType>"
    )
