"""The signal timeline (SPaT): phase intervals per run and signal group.

Through V2I a vehicle knows not only the current phase but its future; :class:`SignalTimeline`
answers "which phase, and how long in it, at time t" for any t it covers, past or future.

File schema (one row per interval; times in the run's clock, s):

============  ====  ==========================================================
column        unit  meaning
============  ====  ==========================================================
run_id        --    recording session (optional, default 0)
signal_group  --    signal group (approach); optional, default "main"
start         s     interval start (inclusive)
end           s     interval end (exclusive), > start
phase         --    G, Y, R, NO_DATA or UNKNOWN
============  ====  ==========================================================

Consecutive intervals with the same phase are merged, so ``tl_elapsed`` counts from the first of
them (a red that spans SUMO's all-red and the cross street's green is one red). Gaps between
intervals read as ``NO_DATA``; overlapping intervals are refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from tlprob.data.schema import PHASE_CODES, Phase, _first, _Where, check_frame, convert_column
from tlprob.errors import DataError

SIGNAL_COLUMNS = ("run_id", "signal_group", "start", "end", "phase")

#: A time this close before a switch, s, reads the phase that begins there: times computed as ``t0 + k·dt``
#: from different origins land on either side of a switch by rounding, and would read different phases.
SWITCH_TOLERANCE_S = 1e-6


@dataclass(frozen=True)
class _Group:
    start: np.ndarray  # (n,) s, sorted
    end: np.ndarray  # (n,) s
    phase: np.ndarray  # (n,) int8 Phase codes


class SignalTimeline:
    """Phase intervals of every signal group of every run.

    Build it with :meth:`from_frame` (validates) from a table with :data:`SIGNAL_COLUMNS`.
    """

    def __init__(self, groups: dict[tuple[int, str], _Group]):
        self._groups = groups

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_frame(cls, table: pd.DataFrame, source: str = "<signals>", csv: bool = False) -> SignalTimeline:
        """Validate a signal table and build the timeline.

        Raises:
            DataError: missing column, non-numeric or empty time, ``end <= start``, unknown phase
                code, or overlapping intervals within one (run, group).
        """
        where = _Where(source, np.arange(len(table)), csv)
        table = check_frame(table, where, optional=("run_id", "signal_group"))
        for name in ("start", "end", "phase"):
            if name not in table.columns:
                raise where.error("missing_column", f"required column {name} not found", None, name)
        n = len(table)
        start = convert_column(table["start"], "start", "float", where)
        end = convert_column(table["end"], "end", "float", where)
        for name, x in (("start", start), ("end", end)):
            bad = _first(np.isnan(x))
            if bad is not None:
                raise where.error("nan", f"{name} must not be empty", bad, name)
        phase = convert_column(table["phase"], "phase", "phase", where)
        run = (
            convert_column(table["run_id"], "run_id", "int", where)
            if "run_id" in table
            else np.zeros(n, dtype=np.int64)
        )
        group = (
            np.asarray(convert_column(table["signal_group"], "signal_group", "str", where), dtype=object)
            if "signal_group" in table
            else np.full(n, "main", dtype=object)
        )
        bad = _first(end <= start)
        if bad is not None:
            raise where.error(
                "out_of_range", f"interval end {end[bad]} s is not after start {start[bad]} s", bad, "end"
            )

        groups: dict[tuple[int, str], _Group] = {}
        keys = pd.DataFrame({"run": run, "group": group})
        for (r, g), idx in keys.groupby(["run", "group"], sort=True).indices.items():
            idx = idx[np.argsort(start[idx], kind="stable")]
            overlap = _first(start[idx][1:] < end[idx][:-1] - 1e-9)
            if overlap is not None:
                raise where.error(
                    "signal_overlap",
                    f"interval at {start[idx][overlap + 1]} s starts before the previous "
                    f"one ends ({end[idx][overlap]} s) in run {r}, group {g!r}",
                    int(idx[overlap + 1]),
                    "start",
                )
            groups[(int(r), str(g))] = _merge(start[idx], end[idx], phase[idx])
        return cls(groups)

    def to_frame(self) -> pd.DataFrame:
        """The (merged) intervals as a table with :data:`SIGNAL_COLUMNS`, phases as codes."""
        parts = []
        for (run, group), g in sorted(self._groups.items()):
            parts.append(
                pd.DataFrame(
                    {
                        "run_id": run,
                        "signal_group": group,
                        "start": g.start,
                        "end": g.end,
                        "phase": [Phase(p).name for p in g.phase],
                    }
                )
            )
        if not parts:
            return pd.DataFrame(columns=list(SIGNAL_COLUMNS))
        return pd.concat(parts, ignore_index=True)

    # ------------------------------------------------------------------ queries
    @property
    def keys(self) -> list[tuple[int, str]]:
        """The (run_id, signal_group) pairs this timeline describes."""
        return sorted(self._groups)

    def state_at(self, run_id: int, group: str, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Phase and elapsed time at ``times``.

        Args:
            times: (...,) s, any shape.

        Returns:
            ``(phase, elapsed)``: int8 :class:`Phase` codes and seconds since the phase began, both of
            ``times``' shape. A time within :data:`SWITCH_TOLERANCE_S` before a switch reads the phase
            that begins there. Outside the timeline or in a gap the phase is ``NO_DATA``; elapsed is NaN
            for ``NO_DATA`` and ``UNKNOWN``.
        """
        g = self._group(run_id, group)
        t = np.asarray(times, dtype=np.float64) + SWITCH_TOLERANCE_S
        i = np.searchsorted(g.start, t, side="right") - 1
        inside = (i >= 0) & (t < g.end[np.clip(i, 0, None)])
        ic = np.clip(i, 0, None)
        phase = np.where(inside, g.phase[ic], np.int8(Phase.NO_DATA)).astype(np.int8)
        timed = inside & np.isin(phase, [int(p) for p in Phase.known()])
        elapsed = np.where(timed, np.maximum(t - SWITCH_TOLERANCE_S - g.start[ic], 0.0), np.nan)
        return phase, elapsed

    def require_coverage(self, run_id: int, group: str, t_start: float, t_end: float) -> None:
        """Raise ``DataError(signal_coverage)`` unless known phases cover [t_start, t_end] without gaps."""
        g = self._group(run_id, group)
        i = np.searchsorted(g.start, t_start, side="right") - 1
        t = t_start
        while True:
            if i < 0 or i >= len(g.start) or g.start[i] > t + 1e-9 or g.phase[i] not in Phase.known():
                raise DataError(
                    "signal_coverage",
                    f"no known phase at t={t:.2f} s for run {run_id}, group {group!r}; "
                    f"the forecast needs [{t_start:.2f}, {t_end:.2f}] s",
                    source="signal timeline",
                )
            if g.end[i] >= t_end - 1e-9:
                return
            t = float(g.end[i])
            i += 1

    def intervals(self, run_id: int, group: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The (merged) intervals of one group in time order: starts and ends, s, and int8 :class:`Phase`
        codes (gaps are ``NO_DATA`` intervals)."""
        g = self._group(run_id, group)
        return g.start.copy(), g.end.copy(), g.phase.copy()

    def onsets(self, run_id: int, group: str, phase: Phase) -> np.ndarray:
        """Start times, s, of every interval of ``phase`` (after merging)."""
        g = self._group(run_id, group)
        return g.start[g.phase == int(phase)].copy()

    def _group(self, run_id: int, group: str) -> _Group:
        try:
            return self._groups[(int(run_id), str(group))]
        except KeyError:
            raise DataError(
                "signal_coverage",
                f"the signal timeline has no group {group!r} in run {run_id} (it has {self.keys})",
                source="signal timeline",
            ) from None


def _merge(start: np.ndarray, end: np.ndarray, phase: np.ndarray) -> _Group:
    """Merge touching intervals of the same phase; gaps become NO_DATA intervals."""
    s, e, p = [start[0]], [end[0]], [phase[0]]
    for a, b, ph in zip(start[1:], end[1:], phase[1:]):
        if a > e[-1] + 1e-9:  # a gap: nothing known in between
            s.append(e[-1])
            e.append(a)
            p.append(np.int8(Phase.NO_DATA))
        if ph == p[-1] and abs(a - e[-1]) <= 1e-9:
            e[-1] = b
        else:
            s.append(a)
            e.append(b)
            p.append(ph)
    return _Group(np.asarray(s, np.float64), np.asarray(e, np.float64), np.asarray(p, np.int8))


__all__ = ["SignalTimeline", "SIGNAL_COLUMNS", "PHASE_CODES"]
