"""Shared fixtures: the embedded corpus (loaded once) and small synthetic tables."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from tlprob.data import default_corpus
from tlprob.data.summary import default_windows

# `make test` runs two xdist workers on two cores: one torch thread each, or their thread pools
# oversubscribe the cores and small rollouts wait on each other's threads.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def corpus():
    return default_corpus()


@pytest.fixture(scope="session")
def corpus_windows(corpus):
    """(5 s windows, 15 s GYR windows) of the embedded corpus, with splits."""
    return default_windows(corpus)


def synthetic_tracks(n_trips: int = 3, steps: int = 120, dt: float = 0.1, seed: int = 0) -> pd.DataFrame:
    """A small valid tracks table: vehicles braking towards a stop line at 10 Hz, FV ahead half the time."""
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n_trips):
        t = np.arange(steps) * dt + 10.0 * k
        v = np.maximum(0.0, 14.0 - 1.0 * np.arange(steps) * dt + 0.05 * rng.standard_normal(steps))
        d = 120.0 - np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
        present = np.arange(steps) < steps // 2
        rows.append(
            pd.DataFrame(
                {
                    "trip_id": 100 + k,
                    "run_id": 1,
                    "vehicle_id": 7 + k,
                    "signal_group": "E",
                    "time": t,
                    "d": d,
                    "v": v,
                    "a": np.gradient(v, dt),
                    "fv_present": present,
                    "fv_range": np.where(present, 30.0 - 0.2 * np.arange(steps) * dt, np.nan),
                    "fv_range_rate": np.where(present, -0.2, np.nan),
                    "tl_phase": "R",
                    "tl_elapsed": 5.0 + t - t[0],
                    "tod": 8.0 + t / 3600.0,
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


@pytest.fixture
def tracks_table():
    return synthetic_tracks()


@pytest.fixture(scope="session")
def tracked_corpus(corpus):
    """The embedded corpus, filtered and smoothed with the default tracker."""
    from tlprob.tracking import track

    return track(corpus, progress=False)[0]
