"""Self-describing results: the Dataset, its netCDF and parquet files, and ArviZ's InferenceData name
the trips, their t0, signal status, mode probabilities and per-particle outcomes, with units."""

from __future__ import annotations

import json
from dataclasses import replace

import matplotlib

matplotlib.use("Agg")

import arviz as az
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
import xarray as xr

from tlprob import Forecaster, ForecastRequest
from tlprob.data.schema import Phase
from tlprob.inference.request import requests_from_tracks

#: Trip 29 at its 101st sample (not at a yellow light) and trip 12000071 at 302.5 s (deciding at a yellow):
#: the forecaster rolls them out apart and puts them back together in this order.
TRIPS = np.array([29, 12000071])


@pytest.fixture(scope="module")
def forecaster():
    return Forecaster()


@pytest.fixture(scope="module")
def request_(corpus):
    t0 = [float(corpus.tracks[corpus.tracks.trip_id == 29].time.iloc[100]), 302.5]
    return requests_from_tracks(corpus.tracks, TRIPS, t0)


@pytest.fixture(scope="module")
def forecast(forecaster, request_, corpus):
    return forecaster.forecast(request_, corpus.signals, horizon=5.0, n_particles=200, seed=0)


def test_forecasts_name_their_trips_and_origins(forecaster, forecast, request_, corpus):
    assert forecast.meta["decision"]["applied"] == [False, True]  # only the second draws an intent
    np.testing.assert_array_equal(forecast.vehicle, TRIPS)
    np.testing.assert_array_equal(forecast.t0, request_.t0)
    assert forecast.t0[1] == 302.5
    one = forecaster.most_probable(request_.take([1]), corpus.signals)
    assert one.vehicle.tolist() == [12000071] and one.t0.tolist() == [302.5]
    d, v = request_.d_hist[0], request_.v_hist[0]
    given = dict(tl_phase=np.zeros((1, 25), int), tl_elapsed=np.arange(25.0)[None])
    unnamed = forecaster.most_probable(ForecastRequest.from_arrays(d, v, 8.0, **given))
    assert unnamed.vehicle.tolist() == [0] and np.isnan(unnamed.t0).all()
    named = forecaster.most_probable(ForecastRequest.from_arrays(d, v, 8.0, trip_id="north-7", **given))
    assert named.dataset().vehicle.values.tolist() == ["north-7"]


def test_dataset_says_what_it_forecasts(forecast):
    ds = forecast.dataset()
    assert ds.vehicle.values.tolist() == TRIPS.tolist() and ds.sizes == {"vehicle": 2, "particle": 200, "time": 25}
    assert ds.sel(time=0.6, vehicle=12000071)["d"].shape == (200,)
    np.testing.assert_array_equal(ds.time, np.round(0.2 * np.arange(1, 26), 9))
    units = {
        "d": "m",
        "v": "m/s",
        "a": "m/s^2",
        "time": "s",
        "t0": "s",
        "d0": "m",
        "v0": "m/s",
        "p_pass": "1",
        "p_stop_decision": "1",
    }
    assert {name: ds[name].attrs["units"] for name in units} == units
    assert all("long_name" in ds[name].attrs for name in ds.variables)
    assert ds.t0.sel(vehicle=12000071) == 302.5 and ds.signal_status.values.tolist() == ["v2i", "v2i"]
    modes = forecast.modes()
    for column in modes:
        np.testing.assert_array_equal(ds[column].values, modes[column].to_numpy(), err_msg=column)
    p_stop = forecast.meta["decision"]["p_stop"][1]
    assert np.isnan(ds.p_stop_decision.values[0]) and ds.p_stop_decision.values[1] == p_stop
    flags = dict(zip(ds.outcome.attrs["flag_meanings"].split(), ds.outcome.attrs["flag_values"].tolist()))
    assert flags == {"undecided": -1, "stop": 0, "pass": 1}
    np.testing.assert_array_equal(ds.outcome, forecast.outcomes()[0])
    np.testing.assert_array_equal(ds.intent, forecast.intent)
    assert dict(zip(ds.intent.attrs["flag_meanings"].split(), ds.intent.attrs["flag_values"].tolist())) == {
        "stop": 1,
        "go": -1,
        "none": 0,
    }
    passes, intent = (ds.outcome == flags["pass"]).values, ds.intent.values
    assert ds.p_pass.values[0] == pytest.approx(passes[0].mean())  # no intents drawn: the share that passes
    given = lambda z: passes[1][intent[1] == z].mean()  # else each intent's share, weighed by P(stop)
    assert ds.p_pass.values[1] == pytest.approx(p_stop * given(1) + (1 - p_stop) * given(-1))
    phases = dict(zip(ds.tl_phase.attrs["flag_meanings"].split(), ds.tl_phase.attrs["flag_values"].tolist()))
    assert phases == {p.name: int(p) for p in Phase}
    np.testing.assert_array_equal(ds.tl_phase, forecast.tl_phase)
    attrs = ds.attrs
    assert attrs["seed"] == 0 and type(attrs["seed"]) is int and attrs["horizon_s"] == 5.0
    assert attrs["deterministic"] == 0 and type(attrs["deterministic"]) is int
    assert json.loads(attrs["decision_json"]) == forecast.meta["decision"] and "decision" not in attrs
    assert all(type(value) in (int, float, str) for value in attrs.values())


@pytest.mark.parametrize("ids", [TRIPS, np.array(["north-7", "south-2"], object)], ids=["trip ids", "names"])
def test_netcdf_and_parquet_files_hold_the_dataset(forecast, ids, tmp_path):
    named = replace(forecast, vehicle=ids)
    ds = named.dataset()
    with xr.open_dataset(named.save(tmp_path / "f.nc"), engine="h5netcdf") as back:
        xr.testing.assert_identical(back.load(), ds)
        assert back.decision_applied.dtype == bool and back.outcome.dtype == np.int8
    table = pd.read_parquet(named.save(tmp_path / "f.parquet"))
    pd.testing.assert_frame_equal(table, ds.to_dataframe().reset_index())
    assert {k: v for k, v in table.attrs.items() if k != "column_attrs"} == ds.attrs
    assert table.attrs["column_attrs"]["d"] == {"units": "m", "long_name": "distance to the stop line"}
    assert table.attrs["column_attrs"]["outcome"]["flag_values"] == [-1, 0, 1]
    columns = ["t0", "p_pass", "p_stop", "p_undecided", "signal_status"]
    per_vehicle = table.groupby("vehicle", sort=False)[columns].first()
    assert per_vehicle.index.tolist() == ids.tolist()
    pd.testing.assert_frame_equal(per_vehicle.reset_index(drop=True), ds[columns].to_dataframe().reset_index(drop=True))


def test_inference_data_groups(forecast):
    idata = forecast.to_inference_data(truth={"d": forecast.mean("d")})
    groups = {"posterior", "posterior_predictive", "predictions", "observed_data", "predictions_constant_data"}
    assert set(idata.groups()) == groups
    d = idata.predictions["d"]
    assert d.dims == ("chain", "draw", "vehicle", "time") and d.shape == (1, 200, 2, 25) and d.attrs["units"] == "m"
    np.testing.assert_array_equal(d.values[0], np.moveaxis(forecast.d, 1, 0))
    for group in ("posterior", "posterior_predictive"):
        xr.testing.assert_identical(idata[group], idata.predictions)
    assert idata.predictions.vehicle.values.tolist() == TRIPS.tolist() and idata.predictions.attrs["seed"] == 0
    assert idata.observed_data["d"].dims == ("vehicle", "time") and idata.observed_data["d"].attrs["units"] == "m"
    assert idata.predictions_constant_data.t0.sel(vehicle=12000071) == 302.5
    assert "observed_data" not in forecast.to_inference_data().groups()
    with pytest.raises(ValueError, match="'truth'"):
        forecast.to_inference_data(truth={"x": forecast.mean("d")})
    with pytest.raises(ValueError, match="'truth'"):
        forecast.to_inference_data(truth={"v": forecast.mean("v")[:, :3]})


@pytest.fixture(scope="module")
def observed(forecaster, request_, corpus):
    """InferenceData of trip 12000071's forecast over 1 s, against what the trip did then."""
    fc = forecaster.forecast(request_.take([1]), corpus.signals, horizon=1.0, n_particles=100, seed=0)
    trip = corpus.tracks[corpus.tracks.trip_id == 12000071]
    at = fc.t0[:, None] + fc.times
    return fc.to_inference_data(truth={"d": np.interp(at, trip.time, trip.d), "v": np.interp(at, trip.time, trip.v)})


@pytest.fixture
def figures():
    yield
    plt.close("all")


def test_arviz_summary_on_defaults(observed):
    table = az.summary(observed)
    assert len(table) == 3 * 5 and "d[12000071, 0.6]" in table.index


def test_arviz_plot_posterior_on_defaults(observed, figures):
    assert np.size(az.plot_posterior(observed)) == 3 * 5  # d, v, a at 5 times
    assert np.size(az.plot_posterior(observed, coords={"vehicle": 12000071, "time": 0.6})) == 3


def test_arviz_plot_forest_on_defaults(observed, figures):
    assert np.size(az.plot_forest(observed)) == 1


def test_arviz_plot_ppc_on_defaults(observed, figures):
    assert np.size(az.plot_ppc(observed)) == 2  # the observed d and v
