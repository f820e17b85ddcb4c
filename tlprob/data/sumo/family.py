"""A family of intersections: site configurations drawn from one seed, each run simulated at one site.

A :class:`Site` is one signalized intersection: its geometry (lanes, speed limit, approach length),
its signal plan (fixed-time or actuated, cycle, a yellow by the ITE kinematic formula for its speed, an
all-red clearance for its width), its driver mix, its demand level and its shares of heavy vehicles
and of permissive left turns.
:func:`draw_sites` draws them from a :class:`FamilySpec` so that every two sites differ in at least
``min_differences`` of the attributes a model must transfer across (:data:`ATTRIBUTES`); a split that
never shares a site between training and test therefore tests each model on intersections that differ
from every training one in that many ways.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from tlprob.data.sumo.drivers import DriverPopulation
from tlprob.data.sumo.network import IntersectionSpec
from tlprob.data.sumo.signal_plan import SignalPlan

#: What two sites are compared on (:func:`differences`).
ATTRIBUTES = ("lanes", "speed_limit_kmh", "yellow", "control", "driver_mix")
#: ITE kinematic change interval (ITE 2020, Guidelines for Determining Traffic Signal Change and Clearance
#: Intervals): perception-reaction time, s, and deceleration, m/s², of ``Y = t + v / (2 a)`` on a level approach.
ITE_REACTION, ITE_DECEL = 1.0, 3.05
#: Length of the design vehicle clearing the intersection in the ITE all-red ``(W + L) / v``, m.
ITE_VEHICLE = 6.1
#: Lane width, m, and what a junction adds to its lanes (kerb radii, crosswalks), m: its width ``W``.
LANE_WIDTH, JUNCTION_MARGIN = 3.2, 8.0

#: Driver mixes: how a site's drivers differ from the base population. Shifts of the free speed's excess
#: over the limit (km/h) and of the stop threshold (s), and factors on the car-following ``tau`` and on
#: the share of red-light runners.
DRIVER_MIXES: dict[str, dict[str, float]] = {
    "calm": {"speed_excess": -3.0, "stop_tts": 0.25, "tau": 1.15, "red_runner_share": 0.5},
    "typical": {"speed_excess": 0.0, "stop_tts": 0.0, "tau": 1.0, "red_runner_share": 1.0},
    "assertive": {"speed_excess": 3.0, "stop_tts": -0.25, "tau": 0.87, "red_runner_share": 2.0},
}


def ite_yellow(speed: float) -> float:
    """The ITE kinematic yellow for an approach speed ``speed`` (m/s) on a level road, s: rounded up to
    0.1 s and held within 3-5 s (the usual bounds of practice)."""
    return float(np.clip(math.ceil(10 * (ITE_REACTION + speed / (2 * ITE_DECEL)) - 1e-9) / 10, 3.0, 5.0))


def ite_all_red(speed: float, width: float) -> float:
    """The ITE all-red clearance ``(W + L) / v`` for a crossing ``width`` (m) at ``speed`` (m/s), s: rounded up
    to 0.1 s and held within 1-2.5 s."""
    return float(np.clip(math.ceil(10 * (width + ITE_VEHICLE) / speed - 1e-9) / 10, 1.0, 2.5))


@dataclass(frozen=True)
class Site:
    """One intersection of a family.

    Attributes:
        site_id: its id in the corpus (the tracks' ``site_id``).
        intersection: its geometry and speed limit.
        plan: its signal plan.
        driver_mix: a key of :data:`DRIVER_MIXES`.
        demand_scale: its arterial flow per lane as a share of :class:`~tlprob.data.sumo.demand.DemandProfile`'s
            per-lane flow (the profile is for two lanes).
        heavy_share: share of heavy vehicles in its traffic (they are never host trips).
        left_share: share of its vehicles that turn left, permissively from the leftmost lane (never host
            trips).
    """

    site_id: int
    intersection: IntersectionSpec = IntersectionSpec()
    plan: SignalPlan = SignalPlan()
    driver_mix: str = "typical"
    demand_scale: float = 1.0
    heavy_share: float = 0.0
    left_share: float = 0.0

    def __post_init__(self) -> None:
        if self.driver_mix not in DRIVER_MIXES:
            raise ValueError(
                f"The 'driver_mix' parameter of Site must be one of {sorted(DRIVER_MIXES)}. "
                f"Got {self.driver_mix!r} instead."
            )

    def attributes(self) -> dict:
        """The values of :data:`ATTRIBUTES` (speed limit in km/h, yellow in s)."""
        return {
            "lanes": self.intersection.lanes,
            "speed_limit_kmh": round(self.intersection.speed_limit * 3.6),
            "yellow": self.plan.yellow,
            "control": self.plan.control,
            "driver_mix": self.driver_mix,
        }

    def population(self, base: DriverPopulation) -> DriverPopulation:
        """``base`` with this site's driver mix applied."""
        mix = DRIVER_MIXES[self.driver_mix]
        return replace(
            base,
            speed_excess=(base.speed_excess[0] + mix["speed_excess"], base.speed_excess[1]),
            stop_tts=(base.stop_tts[0] + mix["stop_tts"], base.stop_tts[1]),
            tau=(base.tau[0] * mix["tau"], base.tau[1]),
            red_runner_share=base.red_runner_share * mix["red_runner_share"],
        )

    def to_dict(self) -> dict:
        """JSON-ready dict (intersection and plan nested); inverse of :meth:`from_dict`."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Site:
        """Rebuild a site from :meth:`to_dict` output."""
        return cls(**{**d, "intersection": IntersectionSpec(**d["intersection"]), "plan": SignalPlan(**d["plan"])})


def differences(a: Site, b: Site) -> int:
    """In how many of :data:`ATTRIBUTES` two sites differ."""
    x, y = a.attributes(), b.attributes()
    return sum(x[k] != y[k] for k in ATTRIBUTES)


@dataclass(frozen=True)
class FamilySpec:
    """What the sites of a family are drawn from (uniformly among the choices; SI units unless named).

    Attributes:
        lanes: through lanes per direction.
        speed_limits_kmh: posted limits, km/h.
        approach_lengths: range of the approach length (stop line to the arm's end), m.
        actuated_share: probability of actuated control.
        cycles: cycle lengths, s.
        arterial_share: range of the arterial's share of green time.
        yellow_speeds: the approach speed the yellow is timed for: ``"limit"`` or ``"p85"`` (the limit
            plus ``p85_excess_kmh``, as agencies that time for the 85th-percentile speed do).
        p85_excess_kmh: the 85th-percentile speed's excess over the limit, km/h.
        driver_mixes, driver_mix_shares: keys of :data:`DRIVER_MIXES` and how often each is drawn.
        demand_scale: range of the sites' demand (:attr:`Site.demand_scale`).
        heavy_share: range of the sites' share of heavy vehicles.
        left_share: range of the sites' share of left turns.
        min_differences: every two sites differ in at least this many of :data:`ATTRIBUTES`.
    """

    lanes: tuple[int, ...] = (1, 2, 3)
    speed_limits_kmh: tuple[float, ...] = (40.0, 50.0, 60.0, 70.0)
    approach_lengths: tuple[float, float] = (200.0, 450.0)
    actuated_share: float = 0.3
    cycles: tuple[float, ...] = (60.0, 70.0, 80.0, 90.0, 100.0, 110.0, 120.0, 130.0, 140.0, 150.0, 160.0)
    arterial_share: tuple[float, float] = (0.5, 0.65)
    yellow_speeds: tuple[str, ...] = ("limit", "p85")
    p85_excess_kmh: float = 11.0
    driver_mixes: tuple[str, ...] = ("calm", "typical", "assertive")
    driver_mix_shares: tuple[float, ...] = (0.25, 0.5, 0.25)
    demand_scale: tuple[float, float] = (0.8, 1.3)
    heavy_share: tuple[float, float] = (0.0, 0.06)
    left_share: tuple[float, float] = (0.0, 0.12)
    min_differences: int = 2

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields; ``FamilySpec(**d)`` (lists as tuples) is the inverse."""
        return asdict(self)

    def draw(self, rng: np.random.Generator, site_id: int) -> Site:
        """One site, every attribute drawn independently."""
        lanes = int(rng.choice(self.lanes))
        limit = float(rng.choice(self.speed_limits_kmh)) / 3.6
        design = limit + (self.p85_excess_kmh / 3.6 if rng.choice(self.yellow_speeds) == "p85" else 0.0)
        approach = round(float(rng.uniform(*self.approach_lengths)), 1)
        width = 2 * lanes * LANE_WIDTH + JUNCTION_MARGIN
        plan = SignalPlan(
            control="actuated" if rng.random() < self.actuated_share else "fixed",
            cycle=float(rng.choice(self.cycles)),
            yellow=ite_yellow(design),
            all_red=ite_all_red(limit, width),
            arterial_share=round(float(rng.uniform(*self.arterial_share)), 3),
        )
        return Site(
            site_id=site_id,
            intersection=IntersectionSpec(arm_length=round(approach + width / 2, 1), lanes=lanes, speed_limit=limit),
            plan=plan,
            driver_mix=str(
                rng.choice(self.driver_mixes, p=np.asarray(self.driver_mix_shares) / sum(self.driver_mix_shares))
            ),
            demand_scale=round(float(rng.uniform(*self.demand_scale)), 3),
            heavy_share=round(float(rng.uniform(*self.heavy_share)), 4),
            left_share=round(float(rng.uniform(*self.left_share)), 4),
        )


def draw_sites(
    spec: FamilySpec, n: int, rng: np.random.Generator, avoid: tuple[Site, ...] = (), first_id: int = 0
) -> list[Site]:
    """``n`` sites of ``spec``, each differing from every other one and from every site of ``avoid`` in at
    least ``spec.min_differences`` attributes (redrawn until it does).

    Raises:
        ValueError: no such site was found in 10,000 draws (the family is too narrow for ``n`` sites).
    """
    sites: list[Site] = []
    for k in range(n):
        for _ in range(10_000):
            site = spec.draw(rng, first_id + k)
            if all(differences(site, other) >= spec.min_differences for other in (*avoid, *sites)):
                sites.append(site)
                break
        else:
            raise ValueError(
                f"no site of the family differs from the {len(avoid) + len(sites)} others in "
                f"{spec.min_differences} attributes: the family is too narrow for {n} sites"
            )
    return sites
