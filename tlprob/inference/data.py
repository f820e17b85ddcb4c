"""Training sequences for the policies: windows of the tracked corpus as teacher-forcing batches."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np
import torch

from tlprob.config import DEFAULT_GRID, TimeGrid
from tlprob.data.io import Corpus
from tlprob.data.schema import NOMINAL_VEHICLE_LENGTH
from tlprob.data.summary import SPLIT_SEED
from tlprob.data.windows import SOURCES, SPLITS, Windows, WindowSpec, assign_splits, build_grid, extract_windows
from tlprob.errors import DataError
from tlprob.inference.model import TeacherBatch
from tlprob.policy.features import Normaliser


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
    """

    grid: TimeGrid = DEFAULT_GRID
    horizons: tuple[int, ...] = (75, 10)
    strides: tuple[int, ...] = (15, 10)
    source: str = "tracked"

    def window_spec(self, stride: int) -> WindowSpec:
        """The :class:`WindowSpec` of this spec's grid and source with ``stride`` grid steps between origins."""
        return WindowSpec(grid=self.grid, stride=stride, source=self.source)


def teacher_batch(windows: Windows, index: np.ndarray | None = None) -> TeacherBatch:
    """Teacher-forcing tensors of ``windows`` (all, or ``index``): history, actions, FV and signal per step."""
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
    )


def training_sequences(tracked: Corpus, spec: SequenceSpec = SequenceSpec()) -> dict[str, list[TeacherBatch]]:
    """Teacher-forcing sequences of each split (``train``, ``val``, ``test``): one batch per set of ``spec``.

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
    for horizon, stride in zip(spec.horizons, spec.strides):
        windows = extract_windows(grid, spec.window_spec(stride), horizon_steps=horizon)
        split = windows.meta["trip_id"].map(splits).to_numpy()
        for name in SPLITS:
            out[name].append(teacher_batch(windows, np.flatnonzero(split == name)))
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
