"""The live, multi-vehicle API: ticks of one run of the embedded corpus, as a V2I unit would see them."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tlprob.errors import DataError
from tlprob.inference import LiveIntersection

COLUMNS = [*LiveIntersection.COLUMNS, "fv_range", "fv_range_rate"]


def _ticks(corpus, run: int, start: float, seconds: float):
    """The corpus's measurements of ``run`` at each 0.1 s tick from ``start`` on, as tick tables."""
    tracks = corpus.tracks[corpus.tracks.run_id == run]
    times = np.sort(tracks.time.unique())
    for t in times[(times >= start - 1e-9) & (times < start + seconds - 1e-9)]:
        rows = tracks[np.isclose(tracks.time, t)].copy()
        rows["fv_range"] = np.where(rows.fv_present, rows.fv_range, np.nan)
        yield float(t), rows[COLUMNS]


@pytest.fixture(scope="module")
def busy_run(corpus):
    """A run and a time at which many vehicles approach their signal at once."""
    tracks = corpus.tracks[(corpus.tracks.d > 0) & (corpus.tracks.d < 150)]
    counts = tracks.groupby(["run_id", "time"]).size()
    run, t = counts.idxmax()
    return int(run), float(t)


def test_ticks_keep_each_vehicle_and_forecast_it_once_its_history_is_full(corpus, busy_run):
    run, t = busy_run
    live = LiveIntersection(n_particles=64, run_id=run)
    ticks = list(_ticks(corpus, run, t - 2.5, 3.0))
    first_seen, results = {}, []
    for time, rows in ticks:
        for vid in rows.vehicle_id:
            first_seen.setdefault(vid, time)
        results.append(live.tick(time, rows, corpus.signals))
    last = results[-1]
    table = last.vehicles.set_index("vehicle_id")
    assert len(table) == len(ticks[-1][1]) and table.ready.sum() >= 5
    for vid, row in table.iterrows():
        assert row.ready == (last.time - first_seen[vid] >= 1.8 - 1e-6)  # 10 grid samples of tracker estimates
        if row.ready:
            fc = last.forecasts[vid]
            assert fc.times.size == 25 and fc.n_particles == 64 and 0 <= row.p_pass <= 1 and row.ess > 1
            assert fc.t0[0] == pytest.approx(last.time)
    assert set(last.forecasts) == set(table.index[table.ready])
    # between grid times the filters stand still: a tick hands back the last grid time's forecasts
    dt = live.forecaster.grid.dt
    for before, now in zip(results, results[1:]):
        on_grid = abs(now.time / dt - round(now.time / dt)) < 1e-6
        for vid in set(before.forecasts) & set(now.forecasts):
            assert (now.forecasts[vid] is before.forecasts[vid]) != on_grid


def test_a_driver_at_a_yellow_gets_p_stop_and_one_at_green_none(corpus):
    """Trip 12000071 of the corpus is in a dilemma at the yellow of 302.5 s and brakes from 303.7 s on: before
    the yellow its P(stop) is NaN (no intent drawn); the filter draws intents on its first grid step that
    starts in the yellow (302.6 to 302.8 s), and from then on P(stop) is a probability; the forecast's share
    of passing particles falls once the driver brakes."""
    trip = corpus.tracks[corpus.tracks.trip_id == 12000071]
    run = int(trip.run_id.iloc[0])
    live = LiveIntersection(n_particles=200, run_id=run)
    p = {}
    for time, rows in _ticks(corpus, run, 300.0, 5.0):
        rows = rows[rows.vehicle_id == trip.vehicle_id.iloc[0]]
        out = live.tick(time, rows, corpus.signals).vehicles.iloc[0]
        p[round(time, 1)] = out.p_stop, out.p_pass
    assert np.isnan(p[302.3][0]) and np.isnan(p[302.7][0]) and 0 < p[302.8][0] < 1
    assert p[304.7][1] < p[302.8][1] - 0.3


def test_bad_ticks_are_refused_with_a_clear_error(corpus, busy_run):
    run, t = busy_run
    live = LiveIntersection(n_particles=16, run_id=run)
    time, rows = next(_ticks(corpus, run, t, 0.1))
    with pytest.raises(DataError, match="missing_column"):
        live.tick(time, rows.drop(columns="tod"), corpus.signals)
    with pytest.raises(DataError, match="conflicting_duplicate"):
        live.tick(time, pd.concat([rows, rows.iloc[:1]]), corpus.signals)
    live.tick(time, rows, corpus.signals)
    with pytest.raises(DataError, match="time_not_increasing"):
        live.tick(time, rows, corpus.signals)
