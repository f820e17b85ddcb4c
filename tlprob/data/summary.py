"""A corpus at a glance: size, windows per scenario and split, and the dilemma-zone table."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from tlprob.data.events import TTS_BINS, TTS_BINS_FINE, stop_fraction_table, yellow_onset_events
from tlprob.data.io import Corpus, atomic_write, save_figure
from tlprob.data.windows import Windows, WindowSpec, assign_splits, build_grid, extract_windows

#: Seed of the train/validation/test assignment of the default corpus.
SPLIT_SEED = 0


@dataclass
class CorpusSummary:
    """What :func:`summarize` found.

    Attributes:
        trips, rows, runs, simulated_hours: corpus size (vehicle-hours of recorded trips).
        windows: windows per scenario and split (5 s horizon; GYR row: 15 s windows).
        dilemma, dilemma_fine: stop fraction and count per time-to-stop-line bin.
        events, undecided: yellow-onset events and how many were left out.
    """

    trips: int
    rows: int
    runs: int
    vehicle_hours: float
    windows: pd.DataFrame
    dilemma: pd.DataFrame
    dilemma_fine: pd.DataFrame
    events: pd.DataFrame
    undecided: int

    def to_text(self) -> str:
        """The summary as plain text: corpus size, windows per scenario and split, and both dilemma-zone tables."""
        lines = [
            f"{self.trips} trips, {self.rows} rows at 10 Hz, {self.runs} runs, {self.vehicle_hours:.1f} vehicle-hours",
            "",
            "windows per scenario and split (GYR: 15 s windows, others 5 s):",
            self.windows.to_string(),
            "",
            f"dilemma zone: {len(self.events)} yellow-onset events of vehicles > 5 m/s "
            f"({self.undecided} undecided left out)",
            self.dilemma.to_string(float_format=lambda x: f"{x:.2f}"),
            "",
            self.dilemma_fine.to_string(float_format=lambda x: f"{x:.2f}"),
        ]
        return "\n".join(lines)

    def save_json(self, path: str | os.PathLike) -> Path:
        """Write size, windows and the dilemma-zone table as JSON to ``path``, atomically; returns the path."""
        path = Path(path)
        text = json.dumps(
            {
                "trips": self.trips,
                "rows": self.rows,
                "runs": self.runs,
                "vehicle_hours": self.vehicle_hours,
                "windows": self.windows.to_dict(),
                "dilemma": self.dilemma.to_dict(orient="index"),
            },
            indent=2,
            default=float,
        )
        atomic_write(path, lambda tmp: Path(tmp).write_text(text))
        return path


def default_windows(corpus: Corpus, spec: WindowSpec = WindowSpec()) -> tuple[Windows, Windows]:
    """The evaluation windows of a corpus: 5 s windows of every scenario and 15 s GYR windows, with splits."""
    grid = build_grid(corpus, spec)
    splits = assign_splits(corpus.tracks, seed=SPLIT_SEED)
    short = extract_windows(grid, spec)
    long = extract_windows(grid, spec, horizon_steps=spec.grid.long_horizon_steps, scenarios=("GYR",))
    for w in (short, long):
        w.meta["split"] = w.meta["trip_id"].map(splits).array  # by position, strings kept as they are
    return short, long


def summarize(corpus: Corpus) -> CorpusSummary:
    """Count trips, windows and yellow-onset outcomes of ``corpus``."""
    short, long = default_windows(corpus)
    counts = short.counts()
    counts = counts.drop(index="GYR", errors="ignore")
    counts.loc["GYR"] = long.counts().reindex(columns=counts.columns, fill_value=0).loc["GYR"] if len(long) else 0
    six = ["G", "R", "GY", "YR", "RG", "GYR"]
    counts = counts.reindex(six + [s for s in counts.index if s not in six]).fillna(0).astype(int)
    events, undecided = yellow_onset_events(corpus)
    tr = corpus.tracks
    hours = tr.groupby("trip_id")["time"].agg(lambda t: t.iloc[-1] - t.iloc[0]).sum() / 3600.0
    return CorpusSummary(
        trips=int(tr.trip_id.nunique()),
        rows=len(tr),
        runs=int(tr.run_id.nunique()),
        vehicle_hours=float(hours),
        windows=counts,
        dilemma=stop_fraction_table(events, TTS_BINS),
        dilemma_fine=stop_fraction_table(events, TTS_BINS_FINE),
        events=events,
        undecided=undecided,
    )


def plot_dilemma(summary: CorpusSummary, path: str | Path) -> Path:
    """Stop probability against time to the stop line at yellow onset, with the event counts."""
    import matplotlib.pyplot as plt

    table = summary.dilemma_fine
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    centres = [(float(lo) + float(hi)) / 2 for lo, hi in (s.replace(" s", "").split("-") for s in table.index)]
    ax.plot(centres, table["stop_fraction"], "o-", color="tab:red")
    for x, (p, n) in zip(centres, table.itertuples(index=False)):
        ax.annotate(f"n={n}", (x, p), textcoords="offset points", xytext=(0, 7), ha="center", fontsize=7)
    ax.axvspan(2.5, 5.5, color="gold", alpha=0.15, label="Zegeer Type I zone (2.5-5.5 s)")
    ax.set(
        xlabel="time to stop line at yellow onset, s",
        ylabel="share of drivers who stop",
        ylim=(-0.02, 1.08),
        title="Dilemma zone of the corpus (vehicles > 5 m/s)",
    )
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)
