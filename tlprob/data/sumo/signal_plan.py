"""Signal programs for the simulated intersection: fixed-time and actuated two-phase plans.

Each plan serves the arterial (E-W) and the cross street (N-S) in turn, each green followed by a
yellow and an all-red clearance: ``[arterial G, Y, all-red, cross G, Y, all-red]``; left turns are
permissive during their approach's green (``g``: they yield to the opposing through traffic).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from tlprob.data.sumo.network import ARTERIAL, CROSS_STREET, TLS_ID, Network

PROGRAM_ID = "tlprob"


@dataclass(frozen=True)
class SignalPlan:
    """One signal plan.

    Attributes:
        control: ``"fixed"`` (fixed-time) or ``"actuated"`` (SUMO's gap-based actuation; greens
            extend between ``min_green`` and the fixed-time green while detectors see traffic).
        cycle: cycle length, s (the maximum cycle for actuated control).
        yellow: yellow interval, s.
        all_red: all-red clearance after each yellow, s.
        arterial_share: share of the cycle's green time given to the arterial.
        min_green: shortest green of an actuated phase, s.
        offset: program offset, s.
    """

    control: str = "fixed"
    cycle: float = 100.0
    yellow: float = 3.5
    all_red: float = 1.5
    arterial_share: float = 0.6
    min_green: float = 10.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        if self.control not in ("fixed", "actuated"):
            raise ValueError(
                f"The 'control' parameter of SignalPlan must be 'fixed' or 'actuated'. Got {self.control!r} instead."
            )
        if self.cross_green < self.min_green or self.arterial_green < self.min_green:
            raise ValueError(f"SignalPlan {self} leaves a green shorter than min_green={self.min_green} s")

    @property
    def total_green(self) -> float:
        """Green time of both phases per cycle, s: the cycle less two yellows and two all-red clearances."""
        return self.cycle - 2 * (self.yellow + self.all_red)

    @property
    def arterial_green(self) -> float:
        """Green of the arterial (E-W) phase, s: ``arterial_share`` of :attr:`total_green`, rounded to 0.1 s.

        Under actuated control this is the longest green the phase can extend to.
        """
        return round(self.arterial_share * self.total_green, 1)

    @property
    def cross_green(self) -> float:
        """Green of the cross-street (N-S) phase, s: the rest of :attr:`total_green`, rounded to 0.1 s.

        Under actuated control this is the longest green the phase can extend to.
        """
        return round(self.total_green - self.arterial_green, 1)

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields; ``SignalPlan(**d)`` is the inverse."""
        return asdict(self)


def write_program(plan: SignalPlan, network: Network, path: str | Path) -> Path:
    """Write ``plan`` as a SUMO additional file holding one tlLogic (loaded last, so it is the active one)."""

    def state(green: tuple[str, ...], char: str) -> str:
        s = ["r"] * network.n_links
        for approach in green:
            for i in network.links[approach]:
                s[i] = char
            for i in network.left_links[approach]:
                s[i] = "g" if char == "G" else char  # permissive: yields to the opposing through traffic
        return "".join(s)

    def green(duration: float, approaches: tuple[str, ...]) -> str:
        extra = f' minDur="{plan.min_green}" maxDur="{duration}"' if plan.control == "actuated" else ""
        return f'    <phase duration="{duration}"{extra} state="{state(approaches, "G")}"/>'

    phases = []
    for approaches, duration in ((ARTERIAL, plan.arterial_green), (CROSS_STREET, plan.cross_green)):
        phases.append(green(duration, approaches))
        phases.append(f'    <phase duration="{plan.yellow}" state="{state(approaches, "y")}"/>')
        phases.append(f'    <phase duration="{plan.all_red}" state="{state((), "r")}"/>')
    kind = "static" if plan.control == "fixed" else "actuated"
    params = (
        '\n    <param key="max-gap" value="3.0"/>\n    <param key="detector-gap" value="2.0"/>'
        if plan.control == "actuated"
        else ""
    )
    xml = (
        f'<additional>\n  <tlLogic id="{TLS_ID}" type="{kind}" programID="{PROGRAM_ID}" offset="{plan.offset}">'
        f"{params}\n" + "\n".join(phases) + "\n  </tlLogic>\n</additional>\n"
    )
    path = Path(path)
    path.write_text(xml)
    return path
