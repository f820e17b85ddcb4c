"""Data: the canonical schema, signal timelines, loaders, the SUMO corpus and forecast windows."""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

from tlprob.data.io import Corpus, load_corpus, load_signals, load_tracks, save_signals, save_tracks
from tlprob.data.schema import TRACK_COLUMNS, LoadReport, Phase, validate_tracks
from tlprob.data.signals import SignalTimeline
from tlprob.data.windows import SCENARIOS, Windows, WindowSpec, assign_splits, build_grid, extract_windows


def default_corpus_path() -> Path:
    """Directory of the corpus that ships with tlprob (made by ``tlprob simulate`` with the default seed)."""
    return Path(str(resources.files("tlprob") / "assets" / "corpus"))


@lru_cache(maxsize=1)
def default_corpus() -> Corpus:
    """The embedded default corpus, loaded and validated once per process."""
    return load_corpus(default_corpus_path())


__all__ = ["Corpus", "LoadReport", "Phase", "SCENARIOS", "SignalTimeline", "TRACK_COLUMNS", "Windows", "WindowSpec",
           "assign_splits", "build_grid", "default_corpus", "default_corpus_path", "extract_windows", "load_corpus",
           "load_signals", "load_tracks", "save_signals", "save_tracks", "validate_tracks"]
