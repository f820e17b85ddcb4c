"""Grid resampling, window extraction, scenario labels and leak-free splits."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import synthetic_tracks
from tlprob.data import Corpus, SignalTimeline, WindowSpec, assign_splits, build_grid, extract_windows, validate_tracks
from tlprob.data.windows import scenario_labels


def _corpus(tracks):
    tracks, _ = validate_tracks(tracks)
    signals = SignalTimeline.from_frame(
        pd.DataFrame(
            {
                "run_id": 1,
                "signal_group": "E",
                "start": [0.0, 15.0, 18.0, 60.0],
                "end": [15.0, 18.0, 60.0, 100.0],
                "phase": ["G", "Y", "R", "G"],
            }
        )
    )
    return Corpus(tracks=tracks, signals=signals)


def test_scenario_labels_collapse_repeats():
    codes = np.array([[0, 0, 1, 1, 2], [2, 2, 2, 2, 2], [2, 0, 0, 0, 0], [0, 1, 2, 2, 2]], dtype=np.int8)
    assert scenario_labels(codes).tolist() == ["GYR", "R", "RG", "GYR"]


def test_grid_takes_every_second_sample_of_10hz_data_and_reads_the_timeline():
    corpus = _corpus(synthetic_tracks(n_trips=1, steps=201))
    grid = build_grid(corpus)
    raw = corpus.tracks
    np.testing.assert_allclose(grid.columns["time"], raw["time"].to_numpy()[::2], atol=1e-9)
    np.testing.assert_allclose(grid.columns["d"], raw["d"].to_numpy()[::2], rtol=1e-6)
    t = grid.columns["time"]
    assert (grid.columns["tl_phase"][(t >= 15) & (t < 18)] == 1).all()  # yellow from the timeline
    np.testing.assert_allclose(grid.columns["tl_elapsed"][np.isclose(t, 16.0)], [1.0], atol=1e-5)
    present = grid.columns["fv_present"]
    np.testing.assert_allclose(
        grid.columns["fv_d"][present], (grid.columns["d"] - grid.columns["fv_range"] - 4.5)[present], atol=1e-4
    )


def test_windows_never_span_a_dropout():
    tracks = synthetic_tracks(n_trips=1, steps=300)
    tracks = tracks[(tracks.time < 10.0) | (tracks.time > 12.05)]  # a 2 s dropout
    corpus = _corpus(tracks)
    grid = build_grid(corpus)
    assert len(grid.trips) == 2  # the trip is split at the gap
    windows = extract_windows(grid, WindowSpec(), horizon_steps=25)
    times = windows.take(["time"])["time"]
    np.testing.assert_allclose(np.diff(times, axis=1), 0.2, atol=1e-6)
    lengths = (grid.trips["stop"] - grid.trips["first"]).to_numpy()
    assert len(windows) == sum(max(0, n - 35 + 1) for n in lengths)


def test_stride_and_labels_on_a_known_timeline():
    corpus = _corpus(synthetic_tracks(n_trips=1, steps=300))
    grid = build_grid(corpus)
    every = extract_windows(grid)
    strided = extract_windows(grid, WindowSpec(stride=5))
    assert len(strided) == (len(every) - 1) // 5 + 1
    meta = every.meta
    # a window whose origin is at t0 spans phases over [t0, t0 + 5]
    row = meta[np.isclose(meta.t0, 12.0)].iloc[0]
    assert row.scenario == "GY"
    assert meta[np.isclose(meta.t0, 14.0)].scenario.iloc[0] == "GYR"
    assert meta[np.isclose(meta.t0, 20.0)].scenario.iloc[0] == "R"


def test_splits_keep_runs_and_vehicles_apart():
    parts = []
    for run in range(12):
        t = synthetic_tracks(n_trips=3, steps=50, seed=run)
        t["run_id"] = run
        t["trip_id"] = 1000 * run + t["trip_id"]
        t["tod"] = (2 * run + t["tod"] - 8.0) % 24
        parts.append(t)
    tracks = pd.concat(parts, ignore_index=True)
    tracks["vehicle_id"] = tracks["trip_id"] % 1000  # the same three cars drive in every run ...
    tracks.loc[tracks.run_id >= 6, "vehicle_id"] += 50  # ... and three other cars from run 6 on
    # shared cars join runs 0-5 and runs 6-11 into two components: too few for three splits, so only
    # each car's trips stay together
    split = assign_splits(tracks, seed=1)
    by_trip = tracks.groupby("trip_id")[["run_id", "vehicle_id"]].first().join(split)
    assert split.attrs["grouped_by"] == "vehicle" and set(split) == {"train", "val", "test"}
    assert by_trip.groupby("vehicle_id")["split"].nunique().max() == 1
    # twelve runs of cars of their own: twelve components, and no run or car spans two splits
    single = tracks.copy()
    single["vehicle_id"] = single["trip_id"]
    split = assign_splits(single, seed=1)
    by_trip = single.groupby("trip_id")[["run_id", "vehicle_id"]].first().join(split)
    assert split.attrs["grouped_by"] == "run and vehicle"
    assert by_trip.groupby("run_id")["split"].nunique().max() == 1
    shares = single["trip_id"].map(split).value_counts(normalize=True)
    assert shares["train"] == pytest.approx(0.7, abs=0.1) and set(shares.index) == {"train", "val", "test"}


@given(st.lists(st.sampled_from([0, 1, 2, 3]), min_size=2, max_size=80), st.integers(1, 20))
def test_fast_labels_equal_the_plain_definition(codes, steps):
    from tlprob.data.windows import _window_labels

    phase = np.asarray(codes, dtype=np.int8)
    origin = np.arange(max(0, len(phase) - steps))
    if len(origin) == 0:
        return
    plain = scenario_labels(phase[origin[:, None] + np.arange(steps + 1)[None, :]])
    assert _window_labels(phase, origin, steps).tolist() == plain.tolist()


@settings(deadline=None)  # the first example loads the compiled resampling
@given(
    gaps=st.lists(
        st.lists(st.sampled_from([0.05, 0.1, 0.2, 0.3, 0.7, 1.3]), min_size=2, max_size=40), min_size=1, max_size=4
    ),
    starts=st.lists(st.floats(0.0, 5.0), min_size=4, max_size=4),
    interleave=st.booleans(),
)
def test_grid_resamples_each_trip_by_its_bracketing_samples(gaps, starts, interleave):
    """Every grid time of a trip from its first sample to its last is kept where a sample falls on it or
    the samples around it are at most max_gap apart, with d interpolated linearly between them; the kept
    times of a trip form one segment per unbroken run; trips whose rows interleave resample alike."""
    frames = []
    for k, steps in enumerate(gaps):
        t = np.round(starts[k] + np.concatenate([[0.0], np.cumsum(steps)]), 6)
        moving = {"time": t, "d": 120.0 - 10.0 * (t - t[0]) + np.sin(t), "v": 10.0 - np.cos(t), "a": np.sin(t)}
        frames.append(synthetic_tracks(n_trips=1, steps=len(t)).assign(trip_id=100 + k, vehicle_id=7 + k, **moving))
    corpus = _corpus(pd.concat(frames, ignore_index=True))
    if interleave:  # rows of the trips mixed, each trip's still in time order
        corpus = Corpus(tracks=corpus.tracks.sort_values("time", kind="stable"), signals=corpus.signals)
    spec = WindowSpec()
    grid = build_grid(corpus, spec)
    dt = spec.grid.dt
    for trip_id, raw in corpus.tracks.groupby("trip_id", sort=False):
        t, d = raw["time"].to_numpy(), raw["d"].to_numpy()
        g = np.arange(np.ceil(t[0] / dt - 1e-6), np.floor(t[-1] / dt + 1e-6) + 1) * dt
        hi = np.clip(np.searchsorted(t, g - 1e-6), 0, len(t) - 1)
        exact = np.abs(t[hi] - g) < 1e-6
        kept = exact | (t[hi] - t[np.maximum(hi - 1, 0)] <= spec.max_gap + 1e-9)
        rows = grid.trips[grid.trips.trip_id == trip_id]
        got = np.concatenate([np.arange(a, b) for a, b in zip(rows["first"], rows["stop"])] or [np.zeros(0, int)])
        np.testing.assert_allclose(grid.columns["time"][got], g[kept], atol=1e-9)
        np.testing.assert_allclose(grid.columns["d"][got], np.interp(g[kept], t, d), atol=1e-3)
        runs = np.count_nonzero(np.diff(np.concatenate([[0], kept.astype(int)])) == 1)
        assert len(rows) == runs
