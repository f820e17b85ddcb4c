"""Forecast windows: 2 s of history + a horizon on the 0.2 s grid, labelled by scenario, split leak-free.

The corpus is first resampled onto the model grid (:class:`Grid`, one contiguous array per
column over all trips); a window is then just the grid row where its history starts, so a million
overlapping windows cost 8 bytes each and materialise in batches (:meth:`Windows.take`).

Scenario labels follow the paper: the sequence of distinct phases of the HV's signal over the
prediction window ``[t0, t0 + T]`` (``G, Y, R, GY, YR, RG, GYR``, others possible), with the
sub-labels the paper names: ``d0`` (departure from zero speed) and ``a0`` (arrival to zero speed).

Every window carries, at each of its steps, the HV state, the front-vehicle (FV) range and range
rate and the FV's own derived state (``fv_d = d - fv_range - NOMINAL_VEHICLE_LENGTH``, ``fv_v = v +
fv_range_rate``) so that the FV can be rolled out too, and the signal phase and elapsed time read
from the signal timeline, i.e. known over the future as through V2I.

Splits (:func:`assign_splits`) keep every vehicle and every run in one split: trips are grouped
into connected components of shared run or vehicle, and whole components go to a split.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from tlprob.config import DEFAULT_GRID, TimeGrid
from tlprob.data.io import Corpus
from tlprob.data.schema import NOMINAL_VEHICLE_LENGTH, Phase

#: Input sources: which table columns feed the model, by the suffix of their names.
SOURCES: dict[str, str] = {"measured": "", "truth": "_true", "tracked": "_est", "filtered": "_filt"}
#: Quantities that come in one column per source.
STATE_QUANTITIES = ("d", "v", "fv_range", "fv_range_rate", "fv_d", "fv_v")
#: The six scenarios of the paper's evaluation.
SCENARIOS = ("G", "R", "GY", "YR", "RG", "GYR")
SPLITS = ("train", "val", "test")
_PHASE_LETTER = {
    int(Phase.G): "G",
    int(Phase.Y): "Y",
    int(Phase.R): "R",
    int(Phase.NO_DATA): "-",
    int(Phase.UNKNOWN): "?",
}


@dataclass(frozen=True)
class WindowSpec:
    """How windows are cut.

    Attributes:
        grid: step, history length and horizons.
        stride: grid steps between the origins of consecutive windows of a trip.
        source: which columns feed the model inputs: ``"measured"``, ``"truth"``, ``"tracked"``
            (the RTS-smoothed estimates ``<q>_est`` of :mod:`tlprob.tracking`) or ``"filtered"``
            (its online estimates ``<q>_filt``, what a live tracker knows at each time).
        max_gap: raw samples further apart than this, s, break a trip (no window spans a dropout).
        stop_speed: speeds below this count as standing, m/s (sub-labels d0 and a0).
        move_speed: a departure (d0) must reach, and an arrival (a0) start from, at least this
            speed, m/s, so that creeping up in a standing queue is neither.
    """

    grid: TimeGrid = DEFAULT_GRID
    stride: int = 1
    source: str = "measured"
    max_gap: float = 0.5
    stop_speed: float = 0.5
    move_speed: float = 3.0

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(
                f"The 'source' parameter of WindowSpec must be one of {list(SOURCES)}. Got {self.source!r} instead."
            )
        if not (isinstance(self.stride, int) and self.stride >= 1):
            raise ValueError(f"The 'stride' parameter of WindowSpec must be an int >= 1. Got {self.stride!r} instead.")


@dataclass
class Grid:
    """A corpus resampled onto the model grid.

    Attributes:
        dt: grid step, s.
        columns: one (M,) array per column, all trips concatenated; floats are float32 except
            ``time`` (float64); ``tl_phase`` int8 codes; ``fv_present`` bool.
        segment: (M,) int64 id of the contiguous segment each row belongs to (a trip without
            dropouts is one segment).
        trips: one row per segment: ``trip_id, run_id, vehicle_id, signal_group, first, stop``
            (rows ``first:stop`` of the arrays).
    """

    dt: float
    columns: dict[str, np.ndarray]
    segment: np.ndarray
    trips: pd.DataFrame

    def __len__(self) -> int:
        return len(self.segment)


def rows_by_trip(trip_id) -> tuple:
    """Each trip's rows together, trips in order of appearance: ``(ids, order, first, stop)``, the trips'
    ids, the row order that groups them (None where the rows already are, as in a validated table) and
    each trip's rows ``first:stop`` of that order."""
    codes, ids = pd.factorize(trip_id)
    order = None if (np.diff(codes) >= 0).all() else np.argsort(codes, kind="stable")
    rows = np.bincount(codes)
    stop = np.cumsum(rows)
    return ids, order, stop - rows, stop


def build_grid(corpus: Corpus, spec: WindowSpec = WindowSpec()) -> Grid:
    """Resample every trip of ``corpus`` onto the Δt grid (linear interpolation; exact where samples
    fall on the grid), split trips at dropouts longer than ``spec.max_gap`` and read the signal
    phase and elapsed time at every grid time from the signal timeline."""
    from tlprob.data.resampling import grid_neighbours

    tr = corpus.tracks
    dt = spec.grid.dt
    floats = [
        c
        for c in tr.columns
        if c
        not in (
            "trip_id",
            "run_id",
            "vehicle_id",
            "signal_group",
            "time",
            "fv_present",
            "fv_id",
            "tl_phase",
            "tl_elapsed",
        )
        and pd.api.types.is_float_dtype(tr[c].dtype)
    ]
    time = tr["time"].to_numpy(np.float64)
    values = {c: tr[c].to_numpy(np.float64) for c in floats}
    present = tr["fv_present"].to_numpy(bool)
    fv_id = tr["fv_id"].to_numpy(np.int64) if "fv_id" in tr else np.where(present, 0, -1)

    trip_ids, order, first, stop = rows_by_trip(tr["trip_id"])
    ordered = lambda x: x if order is None else x[order]
    time = ordered(time)
    trip, g, hi = grid_neighbours(time, first, stop, dt)
    lo = np.maximum(hi - 1, first[trip])
    exact = np.abs(time[hi] - g) < 1e-6
    lo = np.where(exact, hi, lo)
    ok = exact | ((time[hi] - time[lo]) <= spec.max_gap + 1e-9)
    w = np.where(exact, 0.0, (g - time[lo]) / np.where(time[hi] > time[lo], time[hi] - time[lo], 1.0))
    present, fv_id = ordered(present), ordered(fv_id)
    pres = present[lo] & present[hi] & (fv_id[lo] == fv_id[hi])
    keep = np.flatnonzero(ok)
    # contiguous runs of kept grid times of one trip form segments
    new_segment = np.ones(len(keep), bool)
    new_segment[1:] = (np.diff(keep) > 1) | (trip[keep[1:]] != trip[keep[:-1]])
    starts = np.flatnonzero(new_segment)
    cols = {"time": g[keep]}
    for c in floats:
        x = ordered(values[c])
        xi = x[lo] + w * (x[hi] - x[lo])
        cols[c] = (np.where(pres, xi, np.nan) if c.startswith("fv_") else xi)[keep]
    cols["fv_present"] = pres[keep]
    cols["fv_id"] = np.where(pres, fv_id[lo], -1)[keep]
    trips = pd.DataFrame(
        {
            "trip_id": trip_ids[trip[keep[starts]]].tolist(),  # the dtype pandas infers for the ids
            "first": starts,
            "stop": np.append(starts[1:], len(keep))[: len(starts)],
        }
    )
    info = tr[["run_id", "vehicle_id", "signal_group"]].iloc[first if order is None else order[first]]
    trips = trips.join(info.set_axis(pd.Index(trip_ids, name="trip_id")), on="trip_id")  # each trip's first row
    seg_first, seg_stop = trips["first"].to_numpy(), trips["stop"].to_numpy()
    segment = np.repeat(np.arange(len(trips)), seg_stop - seg_first)

    # Signal state at every grid time, from the timeline (what V2I would tell, future included).
    phase = np.full(len(segment), np.int8(Phase.NO_DATA), dtype=np.int8)
    elapsed = np.full(len(segment), np.nan)
    by_signal = trips.groupby(["run_id", "signal_group"], observed=True, sort=False).indices
    for (run, group), segs in by_signal.items():
        idx = np.concatenate([np.arange(a, b) for a, b in zip(seg_first[segs], seg_stop[segs])])
        phase[idx], elapsed[idx] = corpus.signals.state_at(run, group, cols["time"][idx])
    cols["tl_phase"] = phase
    cols["tl_elapsed"] = elapsed

    # Derived front-vehicle state per source: position of its front bumper and its speed.
    for suffix in SOURCES.values():
        if f"d{suffix}" in cols and f"fv_range{suffix}" in cols:
            cols[f"fv_d{suffix}"] = cols[f"d{suffix}"] - cols[f"fv_range{suffix}"] - NOMINAL_VEHICLE_LENGTH
            cols[f"fv_v{suffix}"] = cols[f"v{suffix}"] + cols[f"fv_range_rate{suffix}"]
    for c, x in cols.items():
        if x.dtype == np.float64 and c != "time":
            cols[c] = x.astype(np.float32)
    return Grid(dt=dt, columns=cols, segment=segment, trips=trips)


def scenario_labels(phase: np.ndarray) -> np.ndarray:
    """Collapse phase sequences (n, steps) int8 codes into labels such as ``"GYR"`` (n,) object."""
    letters = np.vectorize(_PHASE_LETTER.get, otypes=[object])(phase)
    change = np.ones(phase.shape, dtype=bool)
    change[:, 1:] = phase[:, 1:] != phase[:, :-1]
    return np.array(["".join(row[m]) for row, m in zip(letters, change)], dtype=object)


def _window_labels(phase: np.ndarray, origin: np.ndarray, steps: int):
    """Scenario labels (a pandas string array) of the windows ``phase[origin : origin + steps + 1]``, without
    materialising them.

    Equivalent to :func:`scenario_labels` on the stacked windows, in time linear in the number of
    phase changes: walk from change point to change point through a next-change index.
    """
    n = len(phase)
    change = np.ones(n, dtype=bool)
    change[1:] = phase[1:] != phase[:-1]
    positions = np.flatnonzero(change)
    nxt = positions[np.searchsorted(positions, np.arange(n), side="right").clip(max=len(positions) - 1)]
    nxt = np.where(nxt > np.arange(n), nxt, n)  # index of the next change after i (n: none)
    end = origin + steps
    code = phase[origin].astype(np.int64) + 1
    cursor = origin.copy()
    for _ in range(steps):
        cursor = np.where(cursor < n, nxt[np.minimum(cursor, n - 1)], n)
        inside = cursor <= end
        if not inside.any():
            break
        code = np.where(inside, code * 8 + phase[np.minimum(cursor, n - 1)] + 1, code)
        cursor = np.where(inside, cursor, n)
    inverse, uniq = pd.factorize(code)
    names = []
    for c in uniq:
        digits = []
        while c:
            digits.append(_PHASE_LETTER[int(c % 8) - 1])
            c //= 8
        names.append("".join(reversed(digits)))
    return pd.array(names, dtype="str").take(inverse)  # a string per label, not one per window


@dataclass
class Windows:
    """Forecast windows over a :class:`Grid`.

    Attributes:
        grid: the resampled corpus.
        start: (N,) grid row of each window's first history sample.
        horizon_steps: forecast steps F after the origin t0.
        spec: how the windows were cut.
        meta: one row per window: ``trip_id, run_id, vehicle_id, signal_group, t0`` (s),
            ``scenario``, ``d0``, ``a0`` and ``split`` (once assigned).
    """

    grid: Grid
    start: np.ndarray
    horizon_steps: int
    spec: WindowSpec
    meta: pd.DataFrame

    @property
    def history_steps(self) -> int:
        """History samples H of each window, ending at the origin t0 inclusive (from the spec's grid)."""
        return self.spec.grid.history_steps

    @property
    def steps(self) -> int:
        """History samples plus forecast steps, T = H + F; index H - 1 is the origin t0."""
        return self.history_steps + self.horizon_steps

    def __len__(self) -> int:
        return len(self.start)

    def every_nth_origin(self, index: np.ndarray, stride: int) -> np.ndarray:
        """The windows of ``index`` whose origin t0 is on every ``stride``-th grid step (5 at 5 Hz = one
        window per second; windows 0.2 s apart share nearly all their steps)."""
        if stride <= 1:
            return index
        return index[(self.meta["t0"].to_numpy()[index] / self.spec.grid.dt).round().astype(int) % stride == 0]

    def take(self, names: list[str] | tuple[str, ...], index: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Materialise grid columns over the window steps.

        Args:
            names: grid column names (``d``, ``v_true``, ``tl_phase``, ``fv_d_est``, ...).
            index: which windows (default all).

        Returns:
            One (n, T) array per name; step ``H - 1`` is t0.
        """
        start = self.start if index is None else self.start[index]
        rows = start[:, None] + np.arange(self.steps)[None, :]
        return {n: self.grid.columns[n][rows] for n in names}

    def inputs(self, index: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """State and context columns of the input source under source-free names (see :data:`STATE_QUANTITIES`),
        plus ``fv_present``, ``tl_phase``, ``tl_elapsed`` and ``tod``; each (n, T)."""
        suffix = SOURCES[self.spec.source]
        raw = self.take(
            [f"{q}{suffix}" for q in STATE_QUANTITIES] + ["fv_present", "tl_phase", "tl_elapsed", "tod"], index
        )
        return {q: raw[f"{q}{suffix}"] for q in STATE_QUANTITIES} | {
            k: raw[k] for k in ("fv_present", "tl_phase", "tl_elapsed", "tod")
        }

    def truth(self, index: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Noise-free ``d`` and ``v`` (n, T) where the corpus has them, else the input source's."""
        suffix = "_true" if "d_true" in self.grid.columns else SOURCES[self.spec.source]
        raw = self.take([f"d{suffix}", f"v{suffix}"], index)
        return {"d": raw[f"d{suffix}"], "v": raw[f"v{suffix}"]}

    def counts(self) -> pd.DataFrame:
        """Windows per scenario (rows) and split (columns), the six scenarios first."""
        split = self.meta["split"] if "split" in self.meta else pd.Series("all", index=self.meta.index)
        table = pd.crosstab(self.meta["scenario"], split)
        order = [s for s in SCENARIOS if s in table.index] + sorted(set(table.index) - set(SCENARIOS))
        return table.loc[order]


def _as_str(column: pd.Series):
    """The values of ``column`` as the table of :func:`extract_windows` holds them: a categorical of
    strings taken from its categories as strings (without a string per row), anything else as its array."""
    if isinstance(column.dtype, pd.CategoricalDtype) and column.cat.categories.dtype == "str":
        return pd.array(column.cat.categories, dtype="str").take(column.cat.codes.to_numpy(), allow_fill=True)
    return column.to_numpy()


def extract_windows(
    grid: Grid,
    spec: WindowSpec = WindowSpec(),
    horizon_steps: int | None = None,
    scenarios: tuple[str, ...] | None = None,
) -> Windows:
    """Cut windows of ``history + horizon_steps`` grid steps from every segment of ``grid``.

    Args:
        horizon_steps: forecast steps (default ``spec.grid.horizon_steps``; the paper uses
            ``long_horizon_steps`` for GYR).
        scenarios: keep only windows with these labels (e.g. ``("GYR",)``); default all.
    """
    H = spec.grid.history_steps
    F = spec.grid.horizon_steps if horizon_steps is None else horizon_steps
    T = H + F
    first = grid.trips["first"].to_numpy()
    length = (grid.trips["stop"] - grid.trips["first"]).to_numpy()
    n_per = np.maximum(0, (length - T) // spec.stride + 1)
    seg = np.repeat(np.arange(len(grid.trips)), n_per)
    offset = np.arange(n_per.sum()) - np.repeat(np.cumsum(n_per) - n_per, n_per)
    start = first[seg] + offset * spec.stride

    origin = start + H - 1
    label = _window_labels(grid.columns["tl_phase"], origin, F)
    keep = np.ones(len(start), dtype=bool) if scenarios is None else label.isin(list(scenarios))
    start, seg, origin, label = start[keep], seg[keep], origin[keep], label[keep]

    v = grid.columns["v_true" if "v_true" in grid.columns else f"v{SOURCES[spec.source]}"]
    v0 = v[origin]
    if 4 * len(origin) < len(v) or len(origin) == 0:  # few windows (one scenario): copy theirs out
        ahead, after = v[origin[:, None] + np.arange(1, F + 1)], slice(None)
    else:  # reduce every row of a sliding view (row i: the F speeds from row i on), no copy
        ahead, after = np.lib.stride_tricks.sliding_window_view(v, F), origin + 1
    fastest, slowest = ahead.max(axis=1)[after], ahead.min(axis=1)[after]  # over the horizon
    trips = grid.trips.iloc[seg]
    meta = pd.DataFrame(
        {
            "trip_id": trips["trip_id"].to_numpy(),
            "run_id": trips["run_id"].to_numpy(),
            "vehicle_id": trips["vehicle_id"].to_numpy(),
            "signal_group": _as_str(trips["signal_group"]),
            "t0": grid.columns["time"][origin],
            "scenario": label,
            "d0": (v0 < spec.stop_speed) & (fastest >= spec.move_speed),
            "a0": (v0 >= spec.move_speed) & (slowest < spec.stop_speed),
        }
    )
    return Windows(grid=grid, start=start.astype(np.int64), horizon_steps=F, spec=spec, meta=meta)


#: Fewer connected components of shared runs or vehicles than this, and :func:`assign_splits` keeps
#: only each vehicle's trips together: a corpus of a few long recordings still gets every split (with
#: six, the validation and test splits get one component each, the training split four).
MIN_SPLIT_COMPONENTS = 6


def assign_splits(
    tracks: pd.DataFrame, fractions: tuple[float, float, float] = (0.7, 0.15, 0.15), seed: int = 0
) -> pd.Series:
    """Assign every trip to ``train``, ``val`` or ``test`` so that no vehicle, no run and no site spans two splits.

    Trips sharing a run, a vehicle or (where the tracks have ``site_id``) a site form connected
    components; components are taken in order of their median time of day (so every split sees the
    whole day) and each goes to the split furthest below its target share of the rows assigned so far
    (ties broken by a seeded draw). Where there are fewer than :data:`MIN_SPLIT_COMPONENTS` components,
    sites are let span splits (a few sites), then runs too (a few recordings: the components are each
    vehicle's trips alone).

    Returns:
        The split name of every trip, indexed by ``trip_id``; ``attrs["grouped_by"]`` says how trips
        were kept together: ``"site, run and vehicle"``, ``"run and vehicle"`` or ``"vehicle"``.
    """
    if len(fractions) != 3 or min(fractions) < 0 or not np.isclose(sum(fractions), 1.0):
        raise ValueError(
            f"The 'fractions' parameter of assign_splits must be 3 shares summing to 1. Got {fractions!r} instead."
        )
    by_site = "site_id" in tracks
    agg = dict(
        run_id=("run_id", "first"), vehicle_id=("vehicle_id", "first"), rows=("time", "size"), tod=("tod", "median")
    )
    trips = tracks.groupby("trip_id").agg(**agg, **({"site_id": ("site_id", "first")} if by_site else {}))
    # union-find over sites, runs and vehicles
    parent: dict = {}

    def find(x):
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    def union(a, b):
        a, b = find(a), find(b)
        if a != b:
            parent[a] = b

    for run, veh in zip(trips["run_id"], trips["vehicle_id"]):
        union(("run", run), ("veh", veh))
    trips["component"], grouped_by = [find(("run", r)) for r in trips["run_id"]], "run and vehicle"
    if by_site:
        for run, site in zip(trips["run_id"], trips["site_id"]):
            union(("run", run), ("site", site))
        by_sites = [find(("run", r)) for r in trips["run_id"]]
        if len(set(by_sites)) >= MIN_SPLIT_COMPONENTS:
            trips["component"], grouped_by = by_sites, "site, run and vehicle"
    if trips["component"].nunique() < MIN_SPLIT_COMPONENTS:
        trips["component"], grouped_by = trips["vehicle_id"], "vehicle"
    comps = trips.groupby("component").agg(rows=("rows", "sum"), tod=("tod", "median"))
    rng = np.random.default_rng(seed)
    comps["tie"] = rng.random(len(comps))
    comps = comps.sort_values(["tod", "tie"])
    target = np.asarray(fractions, dtype=float)
    filled = np.zeros(3)
    chosen = {}
    for comp, rows in comps["rows"].items():
        deficit = target * (filled.sum() + rows) - filled  # keeps the shares right all along the day
        k = int(np.argmax(deficit + 1e-9 * rng.random(3)))
        chosen[comp] = SPLITS[k]
        filled[k] += rows
    split = trips["component"].map(chosen).rename("split")
    split.attrs["grouped_by"] = grouped_by
    return split


def windows_at(
    grid: Grid, spec: WindowSpec, trip_ids: np.ndarray, t0: np.ndarray, horizon_steps: int
) -> tuple[Windows, np.ndarray]:
    """Windows with their origin at given times (the first grid time at or after each ``t0``) of given trips.

    Returns:
        ``(windows, found)``: the windows that fit inside a segment (history and horizon), and a
        boolean mask over the inputs saying which did.
    """
    H, F = spec.grid.history_steps, horizon_steps
    time = grid.columns["time"]
    segs = grid.trips.reset_index(drop=True)
    by_trip = segs.groupby("trip_id").indices
    starts, found, rows = [], np.zeros(len(t0), dtype=bool), []
    for i, (trip, t) in enumerate(zip(trip_ids, t0)):
        for s in by_trip.get(trip, []):
            first, stop = int(segs.at[s, "first"]), int(segs.at[s, "stop"])
            origin = first + int(np.searchsorted(time[first:stop], t - 1e-6))
            if origin - (H - 1) >= first and origin + F < stop:
                starts.append(origin - (H - 1))
                rows.append(s)
                found[i] = True
                break
    start = np.asarray(starts, dtype=np.int64)
    trips = segs.iloc[rows]
    origin = start + H - 1
    meta = pd.DataFrame(
        {
            "trip_id": trips["trip_id"].to_numpy(),
            "run_id": trips["run_id"].to_numpy(),
            "vehicle_id": trips["vehicle_id"].to_numpy(),
            "signal_group": trips["signal_group"].to_numpy(),
            "t0": time[origin] if len(origin) else np.empty(0),
            "scenario": _window_labels(grid.columns["tl_phase"], origin, F) if len(origin) else np.empty(0, object),
        }
    )
    return Windows(grid=grid, start=start, horizon_steps=F, spec=spec, meta=meta), found
