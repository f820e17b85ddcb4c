"""A heterogeneous, human-like driver population, one SUMO vType per vehicle.

What makes the yellow-light dilemma zone: at yellow onset every driver within reach of the line
decides (in :mod:`tlprob.data.sumo.simulate`) with SUMO's own rule: stop if, after its
perception-reaction time ``y`` (``jmDriveAfterYellowTime``), it can still stop with its
comfortable deceleration ``b`` (``decel``), i.e. if

    time-to-stop-line  >=  y + v / (2 b).

Drivers come in three styles at signals (cautious, average, assertive: ``b`` uniform within a
style), so that threshold spreads over 1.5-5 s and drivers at the same time-to-stop-line sometimes
stop and sometimes go: a real dilemma zone, not a sharp cut-off. ``decel`` is also the driver's
braking limit in Krauss car-following, so assertive drivers brake late and hard for red lights and
queues, cautious ones early and gently.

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
    """Distributions of the per-driver SUMO parameters (SI units).

    Lognormal parameters are (median, sigma of the log), normal ones (mean, sd), uniform ones
    (low, high); lognormal and normal draws are clipped to their bounds.
    """

    accel: tuple[float, float] = (2.2, 0.2)
    accel_bounds: tuple[float, float] = (1.2, 3.5)
    #: Driving styles at signals: (name, share, decel low, decel high), decel uniform within a style, m/s².
    decel_styles: tuple[tuple[str, float, float, float], ...] = (
        ("cautious", 0.20, 2.0, 2.5),
        ("average", 0.40, 2.5, 4.0),
        ("assertive", 0.40, 5.5, 6.5),
    )
    emergency_decel: float = 9.0
    speed_factor: tuple[float, float] = (1.05, 0.08)  # normal (mean, sd)
    speed_factor_bounds: tuple[float, float] = (0.8, 1.35)
    night_speed_bonus: float = 0.05
    tau: tuple[float, float] = (1.2, 0.3)
    tau_bounds: tuple[float, float] = (0.5, 2.5)
    sigma: tuple[float, float] = (0.05, 0.5)  # uniform
    min_gap: tuple[float, float] = (1.5, 3.0)  # uniform, m
    drive_after_yellow: tuple[float, float] = (0.2, 0.8)  # uniform perception-reaction time at yellow, s
    brake_onset: tuple[float, float] = (0.5, 0.9)  # uniform; brakes for a red once it needs this share of decel
    red_runner_share: float = 0.03
    night_red_runner_factor: float = 2.0
    drive_after_red: tuple[float, float] = (0.5, 2.0)  # uniform, s
    red_speed_factor: float = 0.8  # jmDriveRedSpeed as a share of the speed limit
    awareness: tuple[float, float] = (0.5, 0.95)  # uniform; driver-state device
    #: Drivers at most this many seconds (d / v) from the line decide at yellow onset, s.
    decision_horizon: float = 8.0
    #: The hardest braking any driver accepts to stop for a signal, m/s² (SUMO's
    #: ``--tls.yellow.min-decel``); a driver that would need more drives on.
    hardest_signal_braking: float = 5.0

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields (SI units); read back by :meth:`SimulationConfig.from_dict`."""
        return asdict(self)


def is_night(tod: np.ndarray) -> np.ndarray:
    """Night hours, 22:00-05:00."""
    tod = np.asarray(tod)
    return (tod >= 22.0) | (tod < 5.0)


def sample_drivers(
    pop: DriverPopulation, tod: np.ndarray, speed_limit: float, rng: np.random.Generator
) -> pd.DataFrame:
    """Draw one driver per entry of ``tod`` (h, the driver's departure time of day).

    Returns:
        One row per driver with SUMO vType attributes (``accel``, ``decel``, ``tau``, ...), the
        junction-model parameters and ``awareness``; ``red_runner`` marks red-light runners.
    """
    n = len(tod)
    night = is_night(tod)

    def lognormal(spec, bounds):
        median, s = spec
        return np.clip(median * np.exp(s * rng.standard_normal(n)), *bounds)

    names, shares, lows, highs = zip(*pop.decel_styles)
    style = rng.choice(len(names), size=n, p=np.asarray(shares) / np.sum(shares))
    out = pd.DataFrame(
        {
            "style": np.asarray(names, dtype=object)[style],
            "accel": lognormal(pop.accel, pop.accel_bounds),
            "decel": rng.uniform(np.asarray(lows)[style], np.asarray(highs)[style]),
            "speed_factor": np.clip(
                pop.speed_factor[0] + pop.night_speed_bonus * night + pop.speed_factor[1] * rng.standard_normal(n),
                *pop.speed_factor_bounds,
            ),
            "tau": lognormal(pop.tau, pop.tau_bounds),
            "sigma": rng.uniform(*pop.sigma, n),
            "min_gap": rng.uniform(*pop.min_gap, n),
            "drive_after_yellow": rng.uniform(*pop.drive_after_yellow, n),
            "awareness": rng.uniform(*pop.awareness, n),
            "brake_onset": rng.uniform(*pop.brake_onset, n),
        }
    )
    share = pop.red_runner_share * np.where(night, pop.night_red_runner_factor, 1.0)
    out["red_runner"] = rng.random(n) < share
    out["drive_after_red"] = np.where(out["red_runner"], rng.uniform(*pop.drive_after_red, n), 0.0)
    out["drive_red_speed"] = pop.red_speed_factor * speed_limit
    out["emergency_decel"] = pop.emergency_decel
    return out


def vtype_xml(type_id: str, driver: pd.Series) -> str:
    """A SUMO ``<vType>`` element for one driver (Krauss car-following, Euler integration)."""
    jm = f'jmDriveAfterYellowTime="{driver.drive_after_yellow:.3f}"'
    if driver.red_runner:
        jm += f' jmDriveAfterRedTime="{driver.drive_after_red:.3f}" jmDriveRedSpeed="{driver.drive_red_speed:.3f}"'
    else:
        jm += ' jmDriveAfterRedTime="0"'
    return (
        f'  <vType id="{type_id}" vClass="passenger" length="{VEHICLE_LENGTH}" minGap="{driver.min_gap:.3f}" '
        f'accel="{driver.accel:.3f}" decel="{driver.decel:.3f}" emergencyDecel="{driver.emergency_decel:.3f}" '
        f'speedFactor="{driver.speed_factor:.4f}" speedDev="0" tau="{driver.tau:.3f}" '
        f'sigma="{driver.sigma:.3f}" {jm}>\n'
        f'    <param key="has.driverstate.device" value="true"/>\n'
        f'    <param key="device.driverstate.initialAwareness" value="{driver.awareness:.3f}"/>\n'
        f'    <param key="device.driverstate.minAwareness" value="0.1"/>\n'
        f"  </vType>"
    )
