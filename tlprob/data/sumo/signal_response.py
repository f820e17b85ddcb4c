"""How simulated drivers respond to yellow and red: the decision at yellow onset and the stop.

SUMO's own signal logic is not human enough for a dilemma-zone corpus, for one reason: a driver
only looks ahead as far as its brake gap, so it meets a yellow or red at exactly the distance where
it needs its full deceleration. The pass/stop decision then becomes a coin-flip of perception
errors, late stoppers brake from 15 m/s to 0 within one step at the line, and overshooting
stoppers lock the junction. :class:`SignalResponse` replaces that part with a documented rule,
driving SUMO through libsumo with SUMO's own parameters of each driver:

* **Decision at yellow onset.** Every driver within ``decision_horizon`` seconds of the line
  stops if, after its perception-reaction time ``y`` (``jmDriveAfterYellowTime``), it can still
  stop with its comfortable deceleration ``b`` (``decel``): ``d - v·y >= v²/(2b)`` -- SUMO's rule,
  evaluated at onset. Drivers who go are *committed*: SUMO lets them through the yellow and, since
  every driver has ``jmDriveAfterRedTime = 0``, through an early red they reach unable to stop.
* **Stopping.** A driver who stops brakes at the constant deceleration that brings it to rest just
  before the line (or behind a standing queue): stop-deciders ``y`` seconds after onset, every other
  driver facing a yellow or red once the deceleration needed reaches its braking onset
  ``brake_onset · b`` (cautious drivers early and gently, assertive ones late and hard). SUMO's
  safe-speed checks stay on, so a slower leader always takes precedence.
* A driver that would need more than ``max(hardest braking, b)`` is committed and drives on; red-light
  runners are left to SUMO's ``jmDriveAfterRedTime``. At green every braking order is taken back.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tlprob.data.sumo.drivers import DriverPopulation

#: Drivers who stop aim to halt this far before the stop line (or behind the queue), m.
STOP_MARGIN = 0.5


class SignalResponse:
    """The drivers' response to the signal of each approach (state kept across steps).

    Args:
        ls: the started libsumo module.
        edges: approach edge of each approach.
        drivers: the sampled drivers (row ``k`` is vehicle ``"k"``): ``decel``, ``drive_after_yellow``,
            ``brake_onset`` and ``red_runner``.
        population: where ``decision_horizon`` (s) and ``hardest_signal_braking`` (m/s²) come from.
    """

    def __init__(self, ls, edges: dict[str, str], drivers: pd.DataFrame, population: DriverPopulation):
        self.ls, self.edges = ls, edges
        self.decel = drivers["decel"].to_numpy()
        self.reaction = drivers["drive_after_yellow"].to_numpy()
        self.onset = drivers["brake_onset"].to_numpy() * self.decel
        self.limit = np.maximum(self.decel, population.hardest_signal_braking)
        self.red_runner = drivers["red_runner"].to_numpy()
        self.decision_horizon = population.decision_horizon
        self.phase = {a: "G" for a in edges}
        self.committed: dict[str, set[str]] = {a: set() for a in edges}  # drive on, no braking order
        self.braking: dict[str, set[str]] = {a: set() for a in edges}  # braking order given
        self.pending: list[tuple[float, str, str]] = []  # (time, approach, vehicle) of stop-deciders

    def phase_changed(self, approach: str, phase: str, now: float) -> None:
        """Call when ``approach`` switches to ``phase`` (``"G"``, ``"Y"`` or ``"R"``) at time ``now``, s."""
        self.phase[approach] = phase
        if phase == "G":
            for vid in self.braking[approach]:
                if vid in self._on_edge(approach):
                    self.ls.vehicle.setSpeed(vid, -1)  # hand control back to car-following
            self.braking[approach].clear()
            self.committed[approach].clear()
            self.pending = [p for p in self.pending if p[1] != approach]
        elif phase == "Y":
            for vid in self._on_edge(approach):
                k = int(vid)
                if self.red_runner[k]:
                    continue
                d, v = self._state(vid)
                if v < 1.0 or d > self.decision_horizon * v:
                    continue
                if d - v * self.reaction[k] >= v * v / (2.0 * self.decel[k]):
                    self.pending.append((now + self.reaction[k], approach, vid))
                else:
                    self.committed[approach].add(vid)

    def step(self, now: float) -> None:
        """Give braking orders due at time ``now``, s (call once per simulation step)."""
        due = [p for p in self.pending if p[0] <= now + 1e-9]
        if due:
            self.pending = [p for p in self.pending if p[0] > now + 1e-9]
            for _, approach, vid in due:
                if vid in self._on_edge(approach):
                    self._brake(approach, vid, forced=True)
        for approach, phase in self.phase.items():
            if phase == "G":
                continue
            waiting = {p[2] for p in self.pending}
            for vid in self._on_edge(approach):
                if (
                    vid in self.braking[approach]
                    or vid in self.committed[approach]
                    or vid in waiting
                    or self.red_runner[int(vid)]
                ):
                    continue
                self._brake(approach, vid, forced=False)

    # ------------------------------------------------------------------ helpers
    def _on_edge(self, approach: str) -> tuple[str, ...]:
        return self.ls.edge.getLastStepVehicleIDs(self.edges[approach])

    def _state(self, vid: str) -> tuple[float, float]:
        """Distance to the stop line, m, and speed, m/s."""
        v = self.ls.vehicle
        return self.ls.lane.getLength(v.getLaneID(vid)) - v.getLanePosition(vid), v.getSpeed(vid)

    def _brake(self, approach: str, vid: str, forced: bool) -> None:
        k = int(vid)
        d, v = self._state(vid)
        if v < 0.5:
            return
        target = d - STOP_MARGIN
        leader = self.ls.vehicle.getLeader(vid, d)
        if leader is not None and leader[0] and self.ls.vehicle.getSpeed(leader[0]) < 0.5:
            target = min(target, leader[1] - STOP_MARGIN)
        need = v * v / (2.0 * max(target, 0.1))
        if need > self.limit[k]:
            self.committed[approach].add(vid)  # cannot stop any more: drives on
            return
        if forced or need >= self.onset[k]:
            self.ls.vehicle.slowDown(vid, 0.0, 2.0 * max(target, 0.1) / v)
            self.braking[approach].add(vid)
