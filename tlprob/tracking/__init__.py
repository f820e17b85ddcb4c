"""Tracking: Kalman filtering and RTS smoothing of noisy ego and lead-vehicle states (filterpy).

* :class:`TrackerParams`: process and measurement models (SI units), with defaults fitted on the corpus.
* :class:`OnlineTracker`: live, step-by-step estimates with covariances, for forecasting.
* :func:`track_corpus` / :func:`track`: offline filter + smoother of every trip and lead track of a
  tracks table / corpus.
* :func:`estimate_params`: noise parameters from data, by maximum innovation likelihood.
"""

from tlprob.tracking.kalman import OnlineTracker, TrackResult, run_track
from tlprob.tracking.models import TrackerParams
from tlprob.tracking.pipeline import TrackingReport, estimate_params, track, track_corpus

__all__ = ["OnlineTracker", "TrackResult", "TrackerParams", "TrackingReport", "estimate_params", "run_track", "track",
           "track_corpus"]
