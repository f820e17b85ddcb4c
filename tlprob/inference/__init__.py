"""Inference: the Pyro generative model, training, forecasting and conditioning on measurements.

* :class:`Forecaster`: forecasts from the shipped (or your) policies, particles or the most probable
  trajectory; :class:`ForecastRequest` is what it forecasts from, :class:`Forecast` what it returns.
* :func:`requests_from_tracks`: causal requests (tracked histories) for many vehicles of a tracks table;
  :func:`requests_in_chunks` the same in chunks on a :class:`tlprob.distributed.Runner`.
* :func:`forecast_batch`: a requests table (:func:`requests_frame`, :func:`request_from_frame`) in,
  partitioned parquet of quantiles and mode probabilities out.
* :class:`ParticleFilter`: the streaming filter (``init``/``step``/``forecast``/``p_stop``) over the
  model, :func:`step_many` and :func:`forecast_many` many filters' steps and forecasts in one pass each;
  :class:`LiveIntersection`: per-tick forecasts and P(stop) of every vehicle at an intersection.
* :func:`trajectory_model`: the Pyro model itself; :class:`RolloutInputs` its inputs and
  :func:`kinematics` its eq. 6-7 step (m, m/s, m/s²); :func:`compile_ahead` compiles the kernel that
  evaluates it into numba's cache (``make install`` does; a worker on a fresh machine would on first use).
* :class:`SignalFuture` / :func:`signal_future`: the signal over the horizon, from the SPaT timeline or
  by a fallback of :data:`FALLBACKS`.
* :func:`train_all` / :class:`TrainConfig`, :func:`fit_decision`, :func:`fit_ood`: behaviour cloning of
  the policies, the yellow-light decision model and the out-of-distribution quantiles.
* :func:`one_step_scores`, :func:`one_step_table`, :func:`scenario_windows`, :func:`dilemma_mixtures`:
  one-step scores of the policies on corpus windows.
"""

from tlprob.dynamics import kinematics
from tlprob.inference.batch import (
    BatchResult,
    forecast_batch,
    read_origins,
    request_from_frame,
    requests_frame,
)
from tlprob.inference.fast import compile_ahead
from tlprob.inference.forecast import Forecast
from tlprob.inference.forecaster import MAX_PARTICLES, Forecaster
from tlprob.inference.live import LiveIntersection, LiveTick
from tlprob.inference.model import RolloutInputs, trajectory_model
from tlprob.inference.request import ForecastRequest, requests_from_tracks, requests_in_chunks
from tlprob.inference.scoring import dilemma_mixtures, one_step_scores, one_step_table, scenario_windows
from tlprob.inference.signal_future import FALLBACKS, SignalFuture, signal_future
from tlprob.inference.smc import FilterCollapse, ParticleFilter, forecast_many, step_many
from tlprob.inference.train import TrainConfig, fit_decision, fit_ood, train_all

__all__ = [
    "BatchResult",
    "FALLBACKS",
    "FilterCollapse",
    "Forecast",
    "ForecastRequest",
    "Forecaster",
    "LiveIntersection",
    "LiveTick",
    "MAX_PARTICLES",
    "ParticleFilter",
    "RolloutInputs",
    "SignalFuture",
    "TrainConfig",
    "compile_ahead",
    "dilemma_mixtures",
    "fit_decision",
    "fit_ood",
    "forecast_batch",
    "forecast_many",
    "kinematics",
    "one_step_scores",
    "one_step_table",
    "read_origins",
    "request_from_frame",
    "requests_frame",
    "requests_from_tracks",
    "requests_in_chunks",
    "scenario_windows",
    "signal_future",
    "step_many",
    "train_all",
    "trajectory_model",
]
