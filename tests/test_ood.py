"""The out-of-distribution score: its features, its quantile ranks, its file, and forecasts that carry it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tlprob.data.schema import Phase
from tlprob.errors import DataError
from tlprob.inference import Forecaster, ForecastRequest
from tlprob.policy.ood import FEATURES, OOD_THRESHOLD, OODModel, features


def test_features_at_t0():
    d = np.array([[50.0, 40.0], [-3.0, -5.0]])
    v = np.array([[10.0, 10.0], [8.0, 8.0]])
    x = features(d, v, [True, False], [[20.0, 15.0], [0, 0]], [[12.0, 11.0], [0, 0]], [int(Phase.Y), int(Phase.R)],
                 [1.5, 7.0], [8.0, 17.5])  # fmt: skip
    row = dict(zip(FEATURES, x[0]))
    assert row == pytest.approx(
        {"v": 10, "d": 40, "elapsed_Y": 1.5, "fv_gap": 25, "fv_closing": -1, "needed_decel": 100 / 80, "tod": 8}
        | {"elapsed_G": np.nan, "elapsed_R": np.nan},
        nan_ok=True,
    )
    past = dict(zip(FEATURES, x[1]))  # past the line: no needed deceleration; no FV
    assert past["elapsed_R"] == 7.0 and np.isnan([past["needed_decel"], past["fv_gap"], past["fv_closing"]]).all()


def _model(n: int = 5000, seed: int = 0) -> OODModel:
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.normal(10 + j, 1 + j, n) for j in range(len(FEATURES))])
    x[rng.random(n) < 0.5, 5:7] = np.nan  # half the windows without a front vehicle
    return OODModel.fit(x)


def test_score_is_zero_at_the_median_and_one_beyond_the_range():
    model = _model()
    median = np.nanmedian(model.quantiles, axis=1)[None]
    assert model.score(median)[0] == pytest.approx(0.0, abs=2e-3)
    beyond = median.copy()
    beyond[0, 0] = model.quantiles[0, -1] + 1.0  # faster than any training vehicle
    assert model.score(beyond)[0] == 1.0
    only_tod = np.full((1, len(FEATURES)), np.nan)
    only_tod[0, -1] = median[0, -1]
    assert model.score(only_tod)[0] == pytest.approx(0.0, abs=2e-3)  # the features it lacks are not held against it
    assert np.isnan(model.score(np.full((1, len(FEATURES)), np.nan))[0])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, len(FEATURES) - 1), st.floats(-6, 6), st.floats(0.05, 1.0))
def test_score_grows_as_one_input_moves_away_from_the_median(j, z, step):
    model = _model()
    base = np.nanmedian(model.quantiles, axis=1)
    scale = model.quantiles[j, 841] - model.quantiles[j, 500]
    near, far = base.copy(), base.copy()
    near[j] = base[j] + z * scale
    far[j] = base[j] + (z + np.sign(z or 1) * step) * scale
    s_near, s_far = model.score(np.stack([near, far]))
    assert 0.0 <= s_near <= s_far + 1e-12 <= 1.0 + 1e-12


def test_file_round_trip_and_refusals(tmp_path):
    model = _model()
    model.save(tmp_path)
    back = OODModel.load(tmp_path)
    np.testing.assert_array_equal(back.quantiles, model.quantiles)
    assert OODModel.load(tmp_path / "nowhere") is None
    body = json.loads((tmp_path / "ood.json").read_text())
    (tmp_path / "ood.json").write_text(json.dumps(body | {"features": ["v"]}))
    with pytest.raises(DataError, match="not an OOD file") as info:
        OODModel.load(tmp_path)
    assert info.value.rule == "bad_model_file"
    (tmp_path / "ood.json").write_text("{")
    with pytest.raises(DataError, match="cannot read"):
        OODModel.load(tmp_path)


def _request(v: float, tod: float = 8.0) -> ForecastRequest:
    d = 60.0 + v * 0.2 * np.arange(9, -1, -1)
    return ForecastRequest.from_arrays(
        d, np.full(10, v), tod, tl_phase=np.zeros((1, 25), int), tl_elapsed=20.0 + 0.2 * np.arange(25)[None]
    )


def test_forecasts_carry_the_shipped_models_score():
    forecaster = Forecaster()
    typical = forecaster.forecast(_request(12.0), n_particles=50).modes().iloc[0]
    assert 0.0 <= typical.ood_score < OOD_THRESHOLD and not typical.out_of_distribution
    reckless = forecaster.forecast(_request(45.0), n_particles=50)  # 162 km/h at a signal
    assert reckless.modes().iloc[0].out_of_distribution and reckless.ood_score[0] == 1.0
    assert forecaster.most_probable(_request(45.0)).ood_score[0] == 1.0
    ds = reckless.dataset()
    assert float(ds["ood_score"][0]) == 1.0 and bool(ds["out_of_distribution"][0])


def test_the_evaluation_warns_about_out_of_distribution_test_windows(corpus):
    """`Forecaster.ood_score` scores a request without forecasting it, as its forecast does; the
    evaluation counts the flagged test windows per scenario and warns in one line."""
    from types import SimpleNamespace

    import pandas as pd

    from tlprob.evaluation.evaluate import ood_warning

    forecaster = Forecaster()
    trip = int(corpus.tracks["trip_id"].iloc[0])
    request = forecaster.request_from_tracks(corpus.tracks, trip_id=trip)
    fc = forecaster.forecast(request, corpus.signals, n_particles=20, seed=0)
    np.testing.assert_array_equal(forecaster.ood_score(request, corpus.signals), fc.ood_score)
    counts = pd.DataFrame({"test windows": {"G": 6, "R": 4}, "out of distribution": {"G": 3, "R": 0}})
    line = ood_warning(SimpleNamespace(counts=counts))
    assert line.startswith("warning: 3 of 10 test windows (30.0 %)") and "\n" not in line
    assert ood_warning(SimpleNamespace(counts=counts.assign(**{"out of distribution": 0}))) is None


def test_a_value_the_training_data_holds_many_times_ranks_in_the_middle_of_them():
    """Speed 0 is a fifth of the training speeds (standing vehicles): a standing vehicle is typical, not
    at the training minimum; below the minimum or above the maximum stays out of distribution."""
    rng = np.random.default_rng(0)
    n = 5000
    x = np.full((n, len(FEATURES)), np.nan)
    x[:, 0] = np.where(rng.random(n) < 0.2, 0.0, rng.uniform(0.5, 20.0, n))
    model = OODModel.fit(x)
    at = lambda v: np.r_[v, np.full(len(FEATURES) - 1, np.nan)][None]
    assert model.score(at(0.0))[0] == pytest.approx(0.8, abs=0.01)  # mid-rank 0.1 of the zeros
    assert model.score(at(20.5))[0] == 1.0 and model.score(at(-0.1))[0] == 1.0
    assert model.score(at(7.81))[0] == pytest.approx(0.0, abs=0.02)  # the median: 0.2 + 0.8 (7.81 - 0.5) / 19.5
