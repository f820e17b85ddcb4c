"""Forecast requests for evaluation windows built causally, from measurements up to t0 only.

The training windows use the RTS smoother over whole trips, which lets about a second of the future
leak into the last history samples. For evaluation every window's history is re-estimated from the
raw measurements of the ``lookback`` seconds up to its origin t0 (see
:mod:`tlprob.inference.history`) -- what a tracker on board knows at t0 -- and the signal over the
horizon is the window's own.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd

from tlprob.data.windows import Windows
from tlprob.distributed import Runner
from tlprob.inference.history import requests_in_chunks
from tlprob.inference.request import ForecastRequest
from tlprob.tracking import TrackerParams


def causal_requests(
    tracks: pd.DataFrame,
    windows: Windows,
    index: np.ndarray,
    params: TrackerParams = TrackerParams(),
    lookback: float = 10.0,
    runner: Runner | None = None,
) -> ForecastRequest:
    """Requests for ``windows[index]`` from the measured columns of ``tracks``.

    Args:
        lookback: seconds of measurements before t0 the tracker may use (at least the 2 s history).
        runner: where the tracking runs, in chunks (:func:`~tlprob.inference.history.requests_in_chunks`).
    """
    meta = windows.meta.iloc[index]
    request = requests_in_chunks(
        tracks, meta["trip_id"].to_numpy(), meta["t0"].to_numpy(), windows.spec.grid, params, lookback, runner
    )
    return with_window_signal(request, windows, index)


def with_window_signal(request: ForecastRequest, windows: Windows, index: np.ndarray) -> ForecastRequest:
    """``request`` (of ``windows[index]``) with the windows' own signal over the horizon, from t0 on."""
    H = windows.history_steps
    sig = windows.take(["tl_phase", "tl_elapsed"], index)
    return replace(request, tl_phase=sig["tl_phase"][:, H - 1 :], tl_elapsed=sig["tl_elapsed"][:, H - 1 :])
