"""The index arithmetic of :func:`tlprob.data.windows.build_grid`, compiled: for every grid time of every
trip, the raw samples on either side of it.

A module of its own so that loading a tracks table imports no numba: :func:`build_grid` imports it on
first use.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def grid_neighbours(time: np.ndarray, first: np.ndarray, stop: np.ndarray, dt: float):
    """The grid times of each trip and the samples around them.

    Args:
        time: (N,) sample times, s, increasing within each trip.
        first, stop: (T,) each trip's rows ``first:stop`` of ``time`` (at least one row each).
        dt: the grid step, s.

    Returns:
        ``(trip, g, hi)``, one entry per grid time, trips in order and each trip's times increasing: the
        trip's index (into ``first``), the grid time ``g`` (s; every multiple of ``dt`` from the trip's
        first sample to its last, within 1e-6 of a step) and ``hi``, the trip's first row whose time is
        at or after ``g - 1e-6`` (its last row where none is).
    """
    T = first.shape[0]
    start = np.empty(T)
    count = np.zeros(T, np.int64)
    for i in range(T):
        a = np.ceil(time[first[i]] / dt - 1e-6)
        b = np.floor(time[stop[i] - 1] / dt + 1e-6)
        start[i] = a
        count[i] = max(int(b + 1 - a), 0)
    M = count.sum()
    trip = np.empty(M, np.int64)
    g = np.empty(M)
    hi = np.empty(M, np.int64)
    m = 0
    for i in range(T):
        j, last = first[i], stop[i] - 1
        for k in range(count[i]):
            gk = (start[i] + k) * dt
            while j < last and time[j] < gk - 1e-6:
                j += 1
            trip[m], g[m], hi[m] = i, gk, j
            m += 1
    return trip, g, hi
