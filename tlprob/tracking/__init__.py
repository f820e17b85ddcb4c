"""Tracking: Kalman filtering and RTS smoothing of noisy ego and lead-vehicle states (filterpy).

* :class:`TrackerParams`: process and measurement models (SI units), with defaults fitted on the corpus.
* :class:`OnlineTracker`: live, step-by-step estimates with covariances, for forecasting.
* :func:`track_corpus` / :func:`track`: offline filter + smoother of every trip and lead track of a
  tracks table / corpus; :func:`run_track`, one track.
* :func:`estimate_params`: noise parameters from data, by maximum innovation likelihood.
* Assessment against the simulated truth: :func:`rmse_table`, :func:`nees_test`; the paper's
  Savitzky-Golay baseline: :func:`savgol_column`, :func:`select_savgol`.
"""

from tlprob.tracking.assess import nees_test, rmse_table
from tlprob.tracking.kalman import OnlineTracker, TrackResult, run_track
from tlprob.tracking.models import TrackerParams
from tlprob.tracking.pipeline import TrackingReport, estimate_params, track, track_corpus
from tlprob.tracking.savgol import SavgolChoice, savgol_column, select_savgol

__all__ = [
    "OnlineTracker",
    "SavgolChoice",
    "TrackResult",
    "TrackerParams",
    "TrackingReport",
    "estimate_params",
    "nees_test",
    "rmse_table",
    "run_track",
    "savgol_column",
    "select_savgol",
    "track",
    "track_corpus",
]
