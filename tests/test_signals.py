"""SignalTimeline: phase and elapsed time at any time, merging, gaps, coverage."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tlprob.data import SignalTimeline
from tlprob.data.schema import Phase
from tlprob.errors import DataError


def _timeline(rows):
    return SignalTimeline.from_frame(pd.DataFrame(rows, columns=["signal_group", "start", "end", "phase"]))


def test_state_and_elapsed_with_merged_red():
    tl = _timeline(
        [("E", 0, 50, "G"), ("E", 50, 53.5, "Y"), ("E", 53.5, 55, "R"), ("E", 55, 100, "R"), ("E", 100, 150, "G")]
    )
    phase, elapsed = tl.state_at(0, "E", np.array([0.0, 49.9, 50.0, 53.6, 99.9, 100.0, 149.99]))
    assert phase.tolist() == [Phase.G, Phase.G, Phase.Y, Phase.R, Phase.R, Phase.G, Phase.G]
    np.testing.assert_allclose(elapsed, [0.0, 49.9, 0.0, 0.1, 46.4, 0.0, 49.99], atol=1e-9)
    assert tl.onsets(0, "E", Phase.R).tolist() == [53.5]  # all-red and cross green are one red


def test_a_time_a_rounding_error_before_a_switch_reads_the_new_phase():
    """Times t0 + k·dt from two origins meet a switch at 30.3 s a rounding error apart (30.1 + 0.2 and
    29.9 + 2·0.2): both read the phase that begins there, elapsed 0."""
    tl = _timeline([("E", 0, 30.3, "Y"), ("E", 30.3, 60, "R")])
    times = np.array([30.1 + 0.2, 29.9 + 2 * 0.2, 30.3 - 1e-3])
    assert times[0] != times[1]  # float rounding
    phase, elapsed = tl.state_at(0, "E", times)
    assert phase.tolist() == [Phase.R, Phase.R, Phase.Y]
    np.testing.assert_allclose(elapsed, [0.0, 0.0, 30.299], atol=1e-6)


def test_outside_and_gaps_read_no_data():
    tl = _timeline([("N", 10, 20, "G"), ("N", 30, 40, "R")])
    phase, elapsed = tl.state_at(0, "N", np.array([5.0, 25.0, 45.0]))
    assert phase.tolist() == [Phase.NO_DATA] * 3 and np.isnan(elapsed).all()


def test_coverage_is_required_for_forecasts():
    tl = _timeline([("N", 0, 20, "G"), ("N", 20, 23, "Y"), ("N", 30, 40, "R")])
    tl.require_coverage(0, "N", 1.0, 22.0)
    with pytest.raises(DataError, match="no known phase at t=23.00 s") as info:
        tl.require_coverage(0, "N", 10.0, 31.0)
    assert info.value.rule == "signal_coverage"
    with pytest.raises(DataError, match="no group 'S'"):
        tl.state_at(0, "S", np.array([1.0]))


def test_overlapping_intervals_are_refused():
    with pytest.raises(DataError) as info:
        _timeline([("N", 0, 20, "G"), ("N", 15, 30, "Y")])
    assert (info.value.rule, info.value.row, info.value.column) == ("signal_overlap", 1, "start")


@pytest.mark.parametrize(
    "bad, rule",
    [({"phase": "amber"}, "unknown_phase"), ({"end": -1.0}, "out_of_range"), ({"start": "soon"}, "not_numeric")],
)
def test_bad_rows_are_refused(bad, rule):
    row = {"signal_group": "N", "start": 0.0, "end": 10.0, "phase": "G"} | bad
    with pytest.raises(DataError) as info:
        SignalTimeline.from_frame(pd.DataFrame([row]))
    assert info.value.rule == rule


@given(st.lists(st.tuples(st.floats(0.5, 60.0), st.sampled_from("GYR")), min_size=1, max_size=20), st.floats(0.0, 1.0))
def test_elapsed_counts_from_the_start_of_the_merged_phase(intervals, frac):
    starts = np.concatenate([[0.0], np.cumsum([d for d, _ in intervals])])
    rows = [("g", starts[i], starts[i + 1], p) for i, (_, p) in enumerate(intervals)]
    tl = _timeline(rows)
    t = frac * starts[-1] * 0.999
    phase, elapsed = tl.state_at(0, "g", np.array([t]))
    i = int(np.searchsorted(starts, t, side="right") - 1)
    j = i
    while j > 0 and intervals[j - 1][1] == intervals[i][1]:
        j -= 1
    assert Phase(phase[0]).name == intervals[i][1]
    assert elapsed[0] == pytest.approx(t - starts[j], abs=1e-9)
    back = SignalTimeline.from_frame(tl.to_frame())
    assert back.state_at(0, "g", np.array([t]))[0][0] == phase[0]
