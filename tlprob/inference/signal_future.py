"""The signal over a forecast horizon: from V2I (the SPaT timeline), or a documented fallback.

:func:`signal_future` reads phase and elapsed time at ``t0 + k·dt`` (k = 0..F-1) from the timeline.
When the timeline does not cover the horizon (V2I data missing or late), ``fallback`` decides:

* ``"error"``: raise :class:`tlprob.DataError` (rule ``signal_coverage``);
* ``"sample"``: sample the remaining time of the current phase and the durations of the phases
  after it from this signal group's own past intervals (G -> Y -> R -> G), one future per particle;
  without enough past (no complete interval of each phase) it holds the current phase;
* ``"hold"``: hold the current phase, its elapsed time growing.

Each vehicle's ``status`` says which happened: ``v2i``, ``sampled``, ``held`` or ``none`` (no
phase known even at t0: the model gets its no-data inputs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tlprob.data.schema import Phase
from tlprob.data.signals import SignalTimeline
from tlprob.errors import DataError

FALLBACKS = ("error", "sample", "hold")
#: Shortest phase duration, s, that the ``sample`` fallback draws: shorter ones in a timeline count as this
#: long, so that a timeline of very short phases cannot make the draw slow (half the model step of 0.2 s).
MIN_SAMPLED_PHASE_S = 0.1
_NEXT = {int(Phase.G): int(Phase.Y), int(Phase.Y): int(Phase.R), int(Phase.R): int(Phase.G)}


@dataclass
class SignalFuture:
    """Phase codes and elapsed times over a horizon.

    Attributes:
        phase, elapsed: (B, F), or (P, B, F) when any vehicle's future was sampled.
        status: (B,) one of ``v2i``, ``sampled``, ``held``, ``none``.
    """

    phase: np.ndarray
    elapsed: np.ndarray
    status: np.ndarray


def _durations(timeline: SignalTimeline, run: int, group: str, before: float) -> dict[int, np.ndarray]:
    """Durations, s, of each known phase's intervals of one group that ended by ``before``, less the first
    (it may have started before the record did)."""
    start, end, phase = timeline.intervals(run, group)
    ended = np.flatnonzero(end <= before)[1:]
    dur, codes = end[ended] - start[ended], phase[ended]
    return {int(p): dur[codes == int(p)] for p in Phase.known()}


def _sample_future(
    phase0: int,
    elapsed0: float,
    durations: dict[int, np.ndarray],
    times: np.ndarray,
    particles: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """(P, F) phases and elapsed times at ``times`` (s after t0) from sampled switch times.

    The phases follow each other in the fixed order G -> Y -> R -> G, so only the durations differ
    between particles: one vectorised draw per switch, each at least :data:`MIN_SAMPLED_PHASE_S`.
    """
    P = particles
    durations = {p: np.maximum(d, MIN_SAMPLED_PHASE_S) for p, d in durations.items()}
    longer = durations[phase0][durations[phase0] > elapsed0]
    first = rng.choice(longer, P) if len(longer) else np.full(P, elapsed0 + 0.1)
    starts, ends, phases = [np.full(P, -elapsed0)], [first - elapsed0], [phase0]  # relative to t0
    while ends[-1].min() <= times[-1]:
        phases.append(_NEXT[phases[-1]])
        starts.append(ends[-1])
        ends.append(ends[-1] + rng.choice(durations[phases[-1]], P))
    ends_pk = np.stack(ends, 1)  # (P, K): every particle's phase ends, increasing
    k = np.stack([np.searchsorted(e, times, side="right") for e in ends_pk])  # (P, F) the phase each time is in
    phase = np.asarray(phases, np.int8)[k]
    elapsed = times[None, :] - np.take_along_axis(np.stack(starts, 1), k, 1)
    return phase, elapsed


def signal_future(
    timeline: SignalTimeline,
    run_ids,
    groups,
    t0,
    steps: int,
    dt: float,
    fallback: str = "sample",
    particles: int | None = None,
    rng: np.random.Generator | None = None,
) -> SignalFuture:
    """The signal at ``t0 + k·dt``, k = 0..steps-1, of each vehicle's (run, signal group)."""
    if fallback not in FALLBACKS:
        raise ValueError(f"The 'fallback' parameter must be one of {FALLBACKS}. Got {fallback!r} instead.")
    rng = rng or np.random.default_rng(0)
    B = len(t0)
    offsets = np.arange(steps) * dt
    phase = np.empty((B, steps), dtype=np.int8)
    elapsed = np.empty((B, steps))
    status = np.empty(B, dtype=object)
    sampled: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for b in range(B):
        run, group, t = int(run_ids[b]), str(groups[b]), float(t0[b])
        phase[b], elapsed[b] = timeline.state_at(run, group, t + offsets)
        try:
            timeline.require_coverage(run, group, t, t + offsets[-1])
            status[b] = "v2i"
            continue
        except DataError:
            if fallback == "error":
                raise
        p0, e0 = phase[b, 0], elapsed[b, 0]
        if p0 not in [int(p) for p in Phase.known()]:
            status[b] = "none"
            phase[b], elapsed[b] = int(Phase.NO_DATA), np.nan
            continue
        durations = _durations(timeline, run, group, t)
        if fallback == "sample" and particles and all(len(d) for d in durations.values()):
            sampled[b] = _sample_future(int(p0), float(e0), durations, offsets, particles, rng)
            status[b] = "sampled"
        else:
            phase[b], elapsed[b] = p0, e0 + offsets
            status[b] = "held"
    if sampled:
        phase = np.repeat(phase[None], particles, 0)
        elapsed = np.repeat(elapsed[None], particles, 0)
        for b, (ph, el) in sampled.items():
            phase[:, b], elapsed[:, b] = ph, el
    return SignalFuture(phase=phase, elapsed=elapsed, status=status)
