"""tlprob: calibrated probabilistic forecasts of human-driven vehicles near signalized intersections.

Implements Oh & Peng, "Impact of Traffic Lights on Trajectory Forecasting of Human-driven Vehicles
Near Signalized Intersections", on top of a SUMO corpus, Kalman tracking and Pyro policy models.
"""

from tlprob.config import DEFAULT_GRID, TimeGrid
from tlprob.data import Corpus, Phase, SignalTimeline, default_corpus, load_corpus, load_signals, load_tracks
from tlprob.errors import DataError
from tlprob.tracking import OnlineTracker, TrackerParams

_LAZY = {"Forecaster": "tlprob.inference.forecaster", "ForecastRequest": "tlprob.inference.forecaster",
         "Forecast": "tlprob.inference.forecast"}


def __getattr__(name: str):
    """The forecasting API imports torch and Pyro; load it on first use, not with ``import tlprob``."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'tlprob' has no attribute {name!r}")

__version__ = "0.1.0"

__all__ = ["Corpus", "DEFAULT_GRID", "DataError", "Forecast", "ForecastRequest", "Forecaster", "OnlineTracker", "Phase",
           "SignalTimeline", "TimeGrid", "TrackerParams", "default_corpus", "load_corpus", "load_signals", "load_tracks"]
