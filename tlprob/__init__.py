"""tlprob: calibrated probabilistic forecasts of human-driven vehicles near signalized intersections.

Implements Oh & Peng, "Impact of Traffic Lights on Trajectory Forecasting of Human-driven Vehicles
Near Signalized Intersections", on top of a SUMO corpus, Kalman tracking and Pyro policy models.
"""

from tlprob.config import DEFAULT_GRID, TimeGrid
from tlprob.data import Corpus, Phase, SignalTimeline, default_corpus, load_corpus, load_signals, load_tracks
from tlprob.errors import DataError

__version__ = "0.1.0"

__all__ = ["Corpus", "DEFAULT_GRID", "DataError", "Phase", "SignalTimeline", "TimeGrid", "default_corpus",
           "load_corpus", "load_signals", "load_tracks"]
