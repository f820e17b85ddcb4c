"""One-step scores of the policies (the paper's behaviour-cloning view): NLL and MSE of the next action."""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from tlprob.data.schema import Phase
from tlprob.data.windows import SCENARIOS, SOURCES, Windows
from tlprob.inference.data import teacher_batch
from tlprob.inference.model import teacher_forced_outputs
from tlprob.policy.networks import PolicyNet


@torch.no_grad()
def one_step_scores(net: PolicyNet, windows: Windows, index: np.ndarray, chunk: int = 2048) -> pd.DataFrame:
    """Per window: mean over its steps of the one-step-ahead NLL of the next action (MDN heads; nats) and
    squared error of the most probable / mean action ((m/s²)²).

    Each step's prediction reads the *true* history and context up to that step (teacher forcing: the
    behaviour-cloning view, no rollout). Scoring every step of the window, not only its first action,
    is what makes the scenario matter: a GY window is green at t0, its yellow comes later.
    """
    nll, se = [], []
    for lo in range(0, len(index), chunk):
        batch = teacher_batch(windows, index[lo : lo + chunk])
        h, ctx = teacher_forced_outputs(net, batch, windows.spec.grid.dt)  # once for both scores
        a = batch.actions
        se.append(((net.mean_action(h, ctx) - a) ** 2).mean(1).numpy())
        nll.append((-net.log_prob(h, ctx, a)).mean(1).numpy() if net.config.head == "mdn" else np.full(len(a), np.nan))
    return pd.DataFrame({"nll": np.concatenate(nll), "se": np.concatenate(se)})


def _first_step(batch):
    """The batch cut to its first step: the next action a_0 from the history and the context at t0."""
    from tlprob.inference.model import TeacherBatch

    cut = lambda x: x[:, :1]
    return TeacherBatch(
        batch.d_hist,
        batch.v_hist,
        cut(batch.actions),
        cut(batch.fv_present),
        cut(batch.fv_d),
        cut(batch.fv_v),
        cut(batch.tl_phase),
        cut(batch.tl_elapsed),
        batch.tod,
        batch.intent,
    )


def scenario_windows(short: Windows, long: Windows, split: str | None = "test", stride: int = 5):
    """Per scenario, ``(scenario, windows, index)`` of the windows one-step scores are taken on.

    Scenarios G, R, GY, YR, RG come from the 5 s windows, GYR from the 15 s windows, as in the paper;
    windows of ``split`` (None: every window, e.g. of a corpus the policies never saw), every
    ``stride``-th window origin of each trip (5 = one per second: windows that start 0.2 s apart share
    nearly all their steps).
    """
    for windows, labels in ((short, [s for s in SCENARIOS if s != "GYR"]), (long, ["GYR"])):
        meta = windows.meta
        for scenario in labels:
            pick = meta["scenario"] == scenario
            if split is not None:
                pick &= meta["split"] == split
            yield scenario, windows, windows.every_nth_origin(np.flatnonzero(pick.to_numpy()), stride)


def one_step_table(
    models: dict[str, PolicyNet], short: Windows, long: Windows, split: str | None = "test", stride: int = 5
) -> pd.DataFrame:
    """Mean one-step NLL (MDN models) and MSE (all) per scenario (:func:`one_step_scores` on the
    windows of :func:`scenario_windows`).

    Returns:
        index = scenario, columns = ``(metric, model)``; ``n`` holds the window counts.
    """
    rows = {}
    for scenario, windows, idx in scenario_windows(short, long, split, stride):
        row = {("n", ""): len(idx)}
        for model, net in models.items():
            scores = one_step_scores(net, windows, idx)
            row[("mse", model)] = float(scores["se"].mean())
            if net.config.head == "mdn":
                row[("nll", model)] = float(scores["nll"].mean())
        rows[scenario] = row
    table = pd.DataFrame(rows).T
    table.columns = pd.MultiIndex.from_tuples(table.columns)
    return table.loc[list(SCENARIOS)]


@torch.no_grad()
def dilemma_mixtures(net: PolicyNet, windows: Windows, split: str = "test") -> dict:
    """Mixture weights on braking (mean <= -1 m/s²) and non-braking (mean >= -0.3 m/s²) components of the
    next action, on windows right after yellow onset (elapsed <= 1 s) of vehicles 2-5 s from the line."""
    origin = windows.start + windows.history_steps - 1
    suffix = SOURCES[windows.spec.source]
    col = lambda name: windows.grid.columns[name][origin]
    phase, elapsed, d, v = col("tl_phase"), col("tl_elapsed"), col(f"d{suffix}"), col(f"v{suffix}")
    onset_d = d + elapsed * v  # where the vehicle was at onset, cruising
    tts = onset_d / np.maximum(v, 1e-3)
    pick = np.flatnonzero(
        (windows.meta["split"] == split).to_numpy()
        & (phase == int(Phase.Y))
        & (elapsed <= 1.0)
        & (v > 5.0)
        & (tts >= 2.0)
        & (tts <= 5.0)
        & (d > 0)
    )
    batch = _first_step(teacher_batch(windows, pick))
    h, ctx = teacher_forced_outputs(net, batch, windows.spec.grid.dt)
    out = net.head(h[:, 0], ctx[:, 0])
    w = torch.softmax(out["logits"], -1).numpy()
    loc = out["loc"].numpy()
    brake = (w * (loc <= -1.0)).sum(-1)
    keep = (w * (loc >= -0.3)).sum(-1)
    return {
        "windows": int(len(pick)),
        "mean_weight_braking": float(brake.mean()),
        "mean_weight_non_braking": float(keep.mean()),
        "share_with_both_above_0.1": float(np.mean((brake >= 0.1) & (keep >= 0.1))),
        "observed_next_action_braking_share": float((batch.actions[:, 0].numpy() <= -1.0).mean()),
    }
