"""How simulated drivers respond to yellow and red: the decision at yellow onset and the stop.

SUMO's own signal logic is not human enough for a dilemma-zone corpus, for one reason: a driver
only looks ahead as far as its brake gap, so it meets a yellow or red at exactly the distance where
it needs its full deceleration. The pass/stop decision then becomes a coin-flip of perception
errors, late stoppers brake from 15 m/s to 0 within one step at the line, and overshooting
stoppers lock the junction. :class:`SignalResponse` replaces that part with a documented rule,
driving SUMO through libsumo with SUMO's own parameters of each driver. Distances are to the
painted stop line, which lies ``stop_line_setback`` metres before the end of SUMO's lane (where SUMO
itself would stop a vehicle at red), so drivers can stop a little past the line:

* **Decision at yellow onset.** Every driver within ``decision_horizon`` seconds of the line stops
  if its time to the line ``d / v`` is at least its own threshold ``stop_tts`` and it can still stop
  after its perception-reaction time ``y`` (``jmDriveAfterYellowTime``) braking at most the hardest
  any driver accepts for a signal.
  Drivers who go are *committed*: SUMO lets them through the yellow and, since every driver has
  ``jmDriveAfterRedTime = 0``, through an early red they reach unable to stop.
* **Stopping.** A driver who stops brakes at constant deceleration for its spot ``stop_offset``
  metres before the line (negative: past it), or behind a standing queue: stop-deciders ``y`` seconds
  after onset, at the deceleration needed or their own preferred ``stop_decel`` if that is harder
  (they then ease off once the deceleration their spot needs falls to ``EASE_SHARE`` of it, and brake
  at that to their spot); every other driver facing a yellow
  or red once the deceleration needed reaches its braking onset ``brake_onset · b`` (cautious drivers
  early and gently, assertive ones late and hard). At rest it is held there until green. SUMO's
  safe-speed checks stay on, so a slower leader always takes precedence.
* A driver that would need more than ``max(hardest braking, b)`` is committed and drives on. A red-light
  runner that would reach the line within the yellow and its ``drive_after_red`` is committed at onset
  (SUMO's ``jmDriveAfterRedTime`` lets it through); otherwise it decides and stops like everyone.
* At green every braking order is taken back, and SUMO's ``startupDelay`` of each driver delays its start.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tlprob.data.sumo.drivers import DriverPopulation

#: Drivers who stop behind a standing queue aim to halt this far behind it, m.
STOP_MARGIN = 0.5
#: SUMO's default speed mode (every check on), and the one of a driver braking for the signal: every check
#: but the vType's ``decel`` (its comfortable braking in car-following), so that it brakes as hard as its stop
#: needs (up to ``emergencyDecel``), as SUMO would otherwise cap the braking order silently.
SPEED_MODE_DEFAULT, SPEED_MODE_SIGNAL_STOP = 31, 31 & ~4
#: A braking driver slower than this is at rest and held there until green, m/s.
REST_SPEED = 0.05
#: A stop-decider braking harder than its spot needs eases off once the need falls to this share of its braking.
EASE_SHARE = 0.7


class SignalResponse:
    """The drivers' response to the signal of each approach (state kept across steps).

    Args:
        ls: the started libsumo module.
        edges: approach edge of each approach.
        drivers: the sampled drivers (row ``k`` is vehicle ``"k"``): ``decel``, ``drive_after_yellow``,
            ``stop_tts``, ``stop_offset``, ``brake_onset`` and ``red_runner``.
        population: where ``decision_horizon`` (s) and ``hardest_signal_braking`` (m/s²) come from.
        setback: how far the painted stop line lies before the end of each approach lane, m.
        yellow: the yellow interval, s.
    """

    def __init__(
        self,
        ls,
        edges: dict[str, str],
        drivers: pd.DataFrame,
        population: DriverPopulation,
        setback: float,
        yellow: float,
    ):
        self.ls, self.edges, self.setback = ls, edges, setback
        self.decel = drivers["decel"].to_numpy()
        self.reaction = drivers["drive_after_yellow"].to_numpy()
        self.stop_tts = drivers["stop_tts"].to_numpy()
        self.stop_offset = drivers["stop_offset"].to_numpy()
        self.stop_decel = drivers["stop_decel"].to_numpy()
        self.onset = drivers["brake_onset"].to_numpy() * self.decel
        self.hardest = population.hardest_signal_braking
        self.limit = np.maximum(self.decel, self.hardest)
        self.red_runner = drivers["red_runner"].to_numpy()
        self.drive_after_red = drivers["drive_after_red"].to_numpy()
        self.yellow = yellow
        self.decision_horizon = population.decision_horizon
        self.phase = {a: "G" for a in edges}
        self.committed: dict[str, set[str]] = {a: set() for a in edges}  # drive on, no braking order
        self.braking: dict[str, set[str]] = {a: set() for a in edges}  # braking order given
        self.held: set[str] = set()  # at rest after a braking order, held until green
        self.easing: dict[str, float] = {}  # braking harder than needed: the need at which it eases off, m/s²
        self.pending: list[tuple[float, str, str]] = []  # (time, approach, vehicle) of stop-deciders

    def phase_changed(self, approach: str, phase: str, now: float) -> None:
        """Call when ``approach`` switches to ``phase`` (``"G"``, ``"Y"`` or ``"R"``) at time ``now``, s."""
        self.phase[approach] = phase
        if phase == "G":
            for vid in self.braking[approach]:
                if vid in self._on_edge(approach):
                    self.ls.vehicle.setSpeed(vid, -1)  # hand control back to car-following
                    self.ls.vehicle.setSpeedMode(vid, SPEED_MODE_DEFAULT)
                self.held.discard(vid)
                self.easing.pop(vid, None)
            self.braking[approach].clear()
            self.committed[approach].clear()
            self.pending = [p for p in self.pending if p[1] != approach]
        elif phase == "Y":
            for vid in self._on_edge(approach):
                k = int(vid)
                d, v = self._state(vid)
                if v < 1.0 or d > self.decision_horizon * v:
                    continue
                if self.red_runner[k] and d <= v * (self.yellow + self.drive_after_red[k]):
                    self.committed[approach].add(vid)  # runs the early red
                    continue
                room = d - self.stop_offset[k] - v * self.reaction[k]
                if d >= v * self.stop_tts[k] and room > 0.0 and v * v / (2.0 * room) <= self.hardest:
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
            on_edge = set(self._on_edge(approach))
            for vid in (self.braking[approach] - self.held) & on_edge:
                d, v = self._state(vid)
                if vid in self.easing:
                    short = d - self.stop_offset[int(vid)]  # how far it still is from where it means to stop
                    need = v * v / (2.0 * max(short, 0.1))
                    if need <= self.easing[vid] and self._standing_leader(vid, short) is None:
                        self.ls.vehicle.slowDown(vid, 0.0, max(v, 0.1) / max(need, 0.1))  # to its spot
                        del self.easing[vid]
                if v < REST_SPEED:
                    self.ls.vehicle.setSpeed(vid, 0.0)  # stays (SUMO would creep on to the lane end)
                    self.held.add(vid)
                    self.easing.pop(vid, None)
            waiting = {p[2] for p in self.pending}
            for vid in on_edge:
                if vid in self.braking[approach] or vid in self.committed[approach] or vid in waiting:
                    continue
                self._brake(approach, vid, forced=False)

    # ------------------------------------------------------------------ helpers
    def _on_edge(self, approach: str) -> tuple[str, ...]:
        return self.ls.edge.getLastStepVehicleIDs(self.edges[approach])

    def _state(self, vid: str) -> tuple[float, float]:
        """Distance to the painted stop line, m, and speed, m/s."""
        v = self.ls.vehicle
        lane_end = self.ls.lane.getLength(v.getLaneID(vid)) - v.getLanePosition(vid)
        return lane_end - self.setback, v.getSpeed(vid)

    def _standing_leader(self, vid: str, within: float):
        """The gap to a standing leader within ``within`` metres (plus the setback), m; None if there is none."""
        leader = self.ls.vehicle.getLeader(vid, max(within, 0.0) + self.setback)
        if leader is not None and leader[0] and self.ls.vehicle.getSpeed(leader[0]) < 0.5:
            return leader[1]
        return None

    def _brake(self, approach: str, vid: str, forced: bool) -> None:
        k = int(vid)
        d, v = self._state(vid)
        if v < 0.5:
            return
        target = d - self.stop_offset[k]
        gap = self._standing_leader(vid, d)
        first = gap is None or gap - STOP_MARGIN >= target
        if not first:
            target = gap - STOP_MARGIN
        need = v * v / (2.0 * max(target, 0.1))
        if need > self.limit[k]:
            self.committed[approach].add(vid)  # cannot stop any more: drives on
            return
        if forced or need >= self.onset[k]:
            # a stop-decider first in line brakes at least as hard as it likes to (and then eases off)
            decel = max(need, self.stop_decel[k]) if forced and first else need
            self.ls.vehicle.setSpeedMode(vid, SPEED_MODE_SIGNAL_STOP)
            self.ls.vehicle.slowDown(vid, 0.0, v / decel)
            self.braking[approach].add(vid)
            if decel > need:
                self.easing[vid] = EASE_SHARE * decel
