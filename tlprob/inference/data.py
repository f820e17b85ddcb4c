"""Training sequences for the policies: windows of the tracked corpus as teacher-forcing batches."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd
import torch

from tlprob.config import DEFAULT_GRID, TimeGrid
from tlprob.data.io import Corpus
from tlprob.data.schema import NOMINAL_VEHICLE_LENGTH, Phase
from tlprob.data.summary import SPLIT_SEED
from tlprob.data.windows import SOURCES, SPLITS, Windows, WindowSpec, assign_splits, build_grid, extract_windows
from tlprob.dynamics import PASS, STOP, outcomes
from tlprob.errors import DataError
from tlprob.inference.model import TeacherBatch
from tlprob.policy.decision import deciding
from tlprob.policy.features import Normaliser
from tlprob.policy.networks import INTENT_GO, INTENT_STOP

#: Share of the deciding drivers' training sequences whose intent input is left at 0 (none drawn), so
#: that the policies also learn a deciding driver whose intent they are not told (a front vehicle rolled
#: out alongside, a forecast without the decision model).
INTENT_DROPOUT = 0.25
#: Seed of the draw of those sequences.
INTENT_DROPOUT_SEED = 11
#: How far past t0 the outcome of a deciding driver is looked for, grid steps (20 s at 0.2 s).
OUTCOME_STEPS = 100
#: Suffix of the decision sequences' key in :func:`training_sequences` (``train_decisions``).
DECISIONS = "_decisions"


@dataclass(frozen=True)
class SequenceSpec:
    """How training sequences are cut: one set per (horizon, stride) pair.

    Attributes:
        grid: time grid (history 2 s at 0.2 s).
        horizons: teacher-forced steps per sequence of each set: 75 (15 s, the GYR horizon, so the
            policy has read sequences as long as any rollout it will do) and 10 (2 s: many more
            forecast origins, where the policy acts on exactly the 2 s history, as in the paper).
        strides: grid steps between sequence origins of one trip, per set (15 = 3 s, 10 = 2 s).
        source: inputs and targets: ``"tracked"`` (RTS-smoothed states, as the paper's smoothed data).
        decision_horizon: steps of the *decision* sequences (40 = 8 s, the pass/stop horizon): one from
            every grid step at which a driver is deciding at a yellow light, with its hindsight intent
            (:func:`hindsight_intent`). Only the policies with the intent input train on them: the other
            sets hold one origin every 2-3 s, too few of the few seconds a driver decides in.
    """

    grid: TimeGrid = DEFAULT_GRID
    horizons: tuple[int, ...] = (75, 10)
    strides: tuple[int, ...] = (15, 10)
    source: str = "tracked"
    decision_horizon: int = 40

    def window_spec(self, stride: int) -> WindowSpec:
        """The :class:`WindowSpec` of this spec's grid and source with ``stride`` grid steps between origins."""
        return WindowSpec(grid=self.grid, stride=stride, source=self.source)


def _deciding(windows: Windows, start: np.ndarray) -> np.ndarray:
    """Whether the driver of each window starting at grid row ``start`` is deciding at a yellow light at
    t0 (:func:`tlprob.policy.decision.deciding` on the input source's state, as a forecast sees it)."""
    origin = start + windows.history_steps - 1
    suffix = SOURCES[windows.spec.source]
    column = lambda name: windows.grid.columns[name][origin]
    return deciding(column("tl_phase") == int(Phase.Y), column(f"d{suffix}"), column(f"v{suffix}"))


def deciding_windows(windows: Windows) -> np.ndarray:
    """Indices of the windows whose driver is deciding at a yellow light at t0."""
    return np.flatnonzero(_deciding(windows, windows.start))


def hindsight_intent(windows: Windows, index: np.ndarray | None = None) -> np.ndarray:
    """The intent of each window's driver (all, or ``index``) as hindsight tells it, ``(n,)``:
    :data:`~tlprob.policy.networks.INTENT_STOP` or ``INTENT_GO`` where the driver is deciding at a yellow
    light at t0 (:func:`deciding_windows`) by the outcome that followed within ``OUTCOME_STEPS`` of its trip
    (:func:`tlprob.dynamics.outcomes`, on the noise-free states where the corpus has them); 0 for every
    other window and where the trip ends before the outcome."""
    grid = windows.grid
    start = windows.start if index is None else windows.start[index]
    origin = start + windows.history_steps - 1
    truth = "_true" if "d_true" in grid.columns else SOURCES[windows.spec.source]
    column = lambda name: grid.columns[name][origin]
    decides = _deciding(windows, start)
    stop = grid.trips["stop"].to_numpy()[grid.segment[origin]]
    rows = origin[:, None] + 1 + np.arange(OUTCOME_STEPS)[None, :]
    inside = rows < stop[:, None]
    rows = np.minimum(rows, len(grid) - 1)
    ahead = lambda name: np.where(inside, grid.columns[name][rows], np.nan)
    outcome, _ = outcomes(ahead(f"d{truth}"), ahead(f"v{truth}"), column(f"v{truth}"))
    label = np.where(outcome == STOP, INTENT_STOP, np.where(outcome == PASS, INTENT_GO, 0.0))
    return np.where(decides, label, 0.0).astype(np.float32)


def teacher_batch(windows: Windows, index: np.ndarray | None = None, intent: np.ndarray | None = None) -> TeacherBatch:
    """Teacher-forcing tensors of ``windows`` (all, or ``index``): history, actions, FV and signal per step,
    and the intent input ``intent`` ``(n,)`` (default 0: none drawn, as for scoring without hindsight)."""
    H, F = windows.history_steps, windows.horizon_steps
    x = windows.inputs(index)
    dt = windows.spec.grid.dt
    v = x["v"][:, H - 1 :]
    actions = (v[:, 1:] - v[:, :-1]) / dt  # a_k = (v_{k+1} - v_k) / dt
    sl = slice(H - 1, H - 1 + F)
    t = lambda a, dtype=torch.float32: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)
    return TeacherBatch(
        d_hist=t(x["d"][:, :H]),
        v_hist=t(x["v"][:, :H]),
        actions=t(actions),
        fv_present=t(x["fv_present"][:, sl], torch.bool),
        fv_d=t(x["fv_d"][:, sl]),
        fv_v=t(x["fv_v"][:, sl]),
        tl_phase=t(x["tl_phase"][:, sl], torch.long),
        tl_elapsed=t(x["tl_elapsed"][:, sl]),
        tod=t(x["tod"][:, H - 1]),
        intent=t(np.zeros(len(x["d"])) if intent is None else intent),
    )


def training_sequences(tracked: Corpus, spec: SequenceSpec = SequenceSpec()) -> dict[str, list[TeacherBatch]]:
    """Teacher-forcing sequences of each split (``train``, ``val``, ``test``): one batch per set of ``spec``,
    with the drivers' :func:`hindsight_intent` (left at 0 in a seeded ``INTENT_DROPOUT`` share), and under
    ``<split>_decisions`` the decision sequences (``spec.decision_horizon``).

    Raises:
        DataError: (``nan``) a row without a time of day: the policies read it.
    """
    unknown = np.flatnonzero(~np.isfinite(tracked.tracks["tod"].to_numpy(float)))
    if unknown.size:
        raise DataError(
            "nan",
            "the time of day must be known to train on: the policies read it",
            source="tracks",
            row=int(unknown[0]),
            column="tod",
        )
    grid = build_grid(tracked, spec.window_spec(1))
    splits = assign_splits(tracked.tracks, seed=SPLIT_SEED)
    out: dict[str, list[TeacherBatch]] = {name: [] for name in SPLITS}
    rng = np.random.default_rng(INTENT_DROPOUT_SEED)
    for horizon, stride in zip(spec.horizons, spec.strides):
        windows = extract_windows(grid, spec.window_spec(stride), horizon_steps=horizon)
        split = windows.meta["trip_id"].map(splits).to_numpy()
        intent = np.where(rng.random(len(windows)) < INTENT_DROPOUT, 0.0, hindsight_intent(windows))
        for name in SPLITS:
            index = np.flatnonzero(split == name)
            out[name].append(teacher_batch(windows, index, intent[index]))
    windows = extract_windows(grid, spec.window_spec(1), horizon_steps=spec.decision_horizon)
    index = deciding_windows(windows)
    intent = hindsight_intent(windows, index)
    index, intent = index[intent != 0], intent[intent != 0]  # decided within OUTCOME_STEPS
    intent = np.where(rng.random(len(index)) < INTENT_DROPOUT, 0.0, intent)
    split = windows.meta["trip_id"].to_numpy()[index]
    split = pd.Series(split).map(splits).to_numpy()
    for name in SPLITS:
        at = np.flatnonzero(split == name)
        out[f"{name}{DECISIONS}"] = [teacher_batch(windows, index[at], intent[at])]
    return out


def fit_normaliser(batch: TeacherBatch, dt: float) -> Normaliser:
    """Standardisation of the inputs and actions, from training sequences (FV at the origin) on a grid
    of step ``dt`` s; ``v_max`` spans the histories and the future speeds the actions lead to, so that
    the speed bound of :func:`tlprob.dynamics.kinematics` never binds on the training data."""
    present = batch.fv_present[:, 0].numpy()
    d0, v0 = batch.d_hist[:, -1].numpy(), batch.v_hist[:, -1].numpy()
    future_v = v0[:, None] + np.cumsum(batch.actions.numpy().astype(np.float64), axis=1) * dt
    return Normaliser.fit(
        d=batch.d_hist.numpy(),
        v=batch.v_hist.numpy(),
        v_max=float(max(batch.v_hist.max(), future_v.max())),
        fv_range=np.where(present, d0 - batch.fv_d[:, 0].numpy() - NOMINAL_VEHICLE_LENGTH, np.nan),
        fv_range_rate=np.where(present, batch.fv_v[:, 0].numpy() - v0, np.nan),
        tl_elapsed=batch.tl_elapsed.numpy(),
        accel=batch.actions.numpy(),
    )


def fingerprint(corpus: Corpus, spec: SequenceSpec) -> str:
    """A short hash of what the training data was made from (corpus generator settings, size, sequences)."""
    info = {
        "spec": corpus.meta.get("spec"),
        "tracker": corpus.meta.get("tracker"),
        "rows": len(corpus.tracks),
        "trips": int(corpus.tracks["trip_id"].nunique()),
        "sequences": asdict(spec),
        "split_seed": SPLIT_SEED,
        "sources": SOURCES[spec.source],
    }
    return hashlib.sha256(json.dumps(info, sort_keys=True, default=str).encode()).hexdigest()[:16]
