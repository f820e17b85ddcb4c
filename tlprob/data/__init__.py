"""Data: the canonical schema, signal timelines, loaders, forecast windows, events and sensor noise.

* Loaders and writers: :func:`load_tracks`, :func:`load_signals`, :func:`load_corpus` (one
  :class:`Corpus`: tracks, signals, drivers, meta), :func:`save_tracks`, :func:`save_signals`;
  :func:`default_corpus`, the embedded corpus. Bad input raises :class:`tlprob.DataError`.
* The schema: :data:`TRACK_COLUMNS` (SI units), :class:`Phase` codes, :func:`validate_tracks`,
  :class:`LoadReport`; :class:`SignalTimeline`, the SPaT intervals of each signal group.
* Windows: :func:`build_grid`, :func:`extract_windows` (:class:`WindowSpec` -> :class:`Windows`),
  :data:`SCENARIOS`, :func:`assign_splits`; :func:`default_windows`, the 5 s and 15 s windows of a
  corpus split with :data:`SPLIT_SEED`.
* Events: :func:`yellow_onset_events` (:class:`EventSpec`), :func:`fit_logistic` (the stop models' fit),
  :func:`summarize` (:class:`CorpusSummary`) and :func:`plot_dilemma`.
* Sensor noise: :class:`SensorNoise`, :func:`add_sensor_noise`.
* Realism: :data:`FIELD_TARGETS`, published field measurements of drivers at signals;
  :func:`measure_realism` and :func:`validate_realism` (:class:`RealismReport`) hold a corpus against them;
  :func:`queues_at_green`, the queues they measure discharge on.

Simulating a corpus with SUMO is :mod:`tlprob.data.sumo` (``pip install 'tlprob[sim]'``); nothing here
imports SUMO.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

from tlprob import _lazy_exports
from tlprob.data.io import Corpus, load_corpus, load_signals, load_tracks, save_signals, save_tracks
from tlprob.data.noise import SensorNoise, add_sensor_noise
from tlprob.data.schema import TRACK_COLUMNS, LoadReport, Phase, validate_tracks
from tlprob.data.signals import SignalTimeline
from tlprob.data.windows import SCENARIOS, Windows, WindowSpec, assign_splits, build_grid, extract_windows

#: Names imported on first use: their modules read the pass/stop outcome rule of :mod:`tlprob.dynamics`,
#: which imports torch, and loading a tracks table should not.
_LAZY = {
    **dict.fromkeys(("EventSpec", "fit_logistic", "yellow_onset_events"), "tlprob.data.events"),
    **dict.fromkeys(
        ("FIELD_TARGETS", "RealismReport", "measure_realism", "queues_at_green", "validate_realism"),
        "tlprob.data.realism",
    ),
    **dict.fromkeys(
        ("SPLIT_SEED", "CorpusSummary", "default_windows", "plot_dilemma", "summarize"), "tlprob.data.summary"
    ),
}
__getattr__, __dir__ = _lazy_exports(__name__, _LAZY)


def default_corpus_path() -> Path:
    """Directory of the corpus that ships with tlprob (made by ``tlprob simulate`` with the default seed)."""
    return Path(str(resources.files("tlprob") / "assets" / "corpus"))


@lru_cache(maxsize=1)
def default_corpus() -> Corpus:
    """The embedded default corpus, loaded and validated once per process."""
    return load_corpus(default_corpus_path())


__all__ = [
    "Corpus",
    "CorpusSummary",
    "EventSpec",
    "FIELD_TARGETS",
    "LoadReport",
    "Phase",
    "RealismReport",
    "SCENARIOS",
    "SPLIT_SEED",
    "SensorNoise",
    "SignalTimeline",
    "TRACK_COLUMNS",
    "Windows",
    "WindowSpec",
    "add_sensor_noise",
    "assign_splits",
    "build_grid",
    "default_corpus",
    "default_corpus_path",
    "default_windows",
    "extract_windows",
    "fit_logistic",
    "load_corpus",
    "load_signals",
    "load_tracks",
    "measure_realism",
    "queues_at_green",
    "plot_dilemma",
    "save_signals",
    "save_tracks",
    "summarize",
    "validate_realism",
    "validate_tracks",
    "yellow_onset_events",
]
