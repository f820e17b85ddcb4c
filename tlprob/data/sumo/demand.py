"""Time-of-day demand: Poisson arrivals per approach with an hourly profile.

The profile follows a weekday urban arterial: quiet nights, an AM peak at 7-9 h, a moderate
midday and the heaviest PM peak at 16-18 h. The cross street carries ``cross_share`` of the
arterial's flow. Because queues, platoons and front vehicles depend on the flow, ``tod`` carries
information about how drivers move.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from tlprob.data.sumo.network import APPROACHES, CROSS_STREET

#: Arterial flow per approach (both lanes), vehicles per hour, for hours 0..23.
ARTERIAL_VEH_PER_HOUR: tuple[float, ...] = (
    120,
    80,
    60,
    60,
    80,
    200,
    450,
    850,
    800,
    550,
    450,
    500,
    550,
    500,
    500,
    650,
    850,
    900,
    650,
    450,
    350,
    280,
    220,
    160,
)


@dataclass(frozen=True)
class DemandProfile:
    """Hourly flows (veh/h per approach) and the cross street's share of them."""

    arterial_veh_per_hour: tuple[float, ...] = ARTERIAL_VEH_PER_HOUR
    cross_share: float = 0.55

    def rate(self, approach: str, tod: np.ndarray) -> np.ndarray:
        """Arrival rate, veh/s, at time of day ``tod`` (h), linearly interpolated between hour centres."""
        hours = np.arange(24) + 0.5
        flows = np.asarray(self.arterial_veh_per_hour, dtype=float)
        per_hour = np.interp(np.mod(tod, 24.0), hours, flows, period=24.0)
        share = self.cross_share if approach in CROSS_STREET else 1.0
        return share * per_hour / 3600.0

    def arrivals(
        self, tod_start: float, t_begin: float, t_end: float, rng: np.random.Generator
    ) -> list[tuple[float, str]]:
        """Departure times (s, run clock) and approaches of all vehicles in [t_begin, t_end).

        Non-homogeneous Poisson arrivals drawn by thinning, per approach, sorted by time.
        """
        out: list[tuple[float, str]] = []
        for approach in APPROACHES:
            grid = np.arange(t_begin, t_end + 60.0, 60.0)
            peak = float(self.rate(approach, tod_start + grid / 3600.0).max())
            n = rng.poisson(peak * (t_end - t_begin))
            times = np.sort(rng.uniform(t_begin, t_end, n))
            keep = rng.random(n) < self.rate(approach, tod_start + times / 3600.0) / peak
            out.extend((float(t), approach) for t in times[keep])
        out.sort()
        return out

    def scaled(self, factor: float) -> DemandProfile:
        """This profile with every hourly flow multiplied by ``factor``."""
        return replace(self, arterial_veh_per_hour=tuple(factor * f for f in self.arterial_veh_per_hour))

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields (flows in veh/h); read back by :meth:`SimulationConfig.from_dict`."""
        return asdict(self)
