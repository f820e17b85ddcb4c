"""Calibrated forecasts: the Calibration file, what the forecaster applies by default, and `tlprob calibrate`."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tlprob import DataError, Forecaster
from tlprob.cli import main
from tlprob.inference.calibration import FILE_NAME, FLOORS, LEVELS, Calibration, Recalibrator, particle_quantiles
from tlprob.policy import default_models_dir


def _calibration(steps=5, scale=2.0, margin=0.5, platt=(1.5, -0.2), variant="All") -> Calibration:
    recal = lambda var: Recalibrator(
        np.full(steps, scale), {level: np.full(steps, margin) for level in LEVELS}, FLOORS[var]
    )
    return Calibration(variant, "NoFV", 0.2, recal("d"), recal("v"), platt, {"corpus": "synthetic"})


@pytest.fixture(scope="module")
def calibrated_models(tmp_path_factory, corpus):
    """The shipped models with a calibration fitted by `tlprob calibrate` on the embedded corpus's
    validation split (few windows and particles: a test of the path, not of the numbers)."""
    out = tmp_path_factory.mktemp("calibrated")
    argv = ["calibrate", "--corpus", "tlprob/assets/corpus", "--splits", "val", "--prob-windows", "15"]
    argv += ["--particles", "40", "--variants", "All", "NoTL", "--out", str(out), "--scheduler", "none", "--quiet"]
    assert main(argv) == 0
    return out


def test_upto_holds_the_last_fitted_step():
    r = Recalibrator(np.array([1.0, 2.0, 3.0]), {0.9: np.array([0.1, 0.2, 0.3])})
    longer = r.upto(5)
    assert longer.scale.tolist() == [1, 2, 3, 3, 3] and longer.margins[0.9].tolist() == [0.1, 0.2, 0.3, 0.3, 0.3]
    assert r.upto(2).scale.tolist() == [1, 2]


def test_calibration_file_round_trip_and_bad_files(tmp_path):
    c = _calibration()
    c.save(tmp_path)
    back = Calibration.load(tmp_path, "All")
    assert back.platt == c.platt and back.fv_variant == "NoFV" and back.fitted_on == {"corpus": "synthetic"}
    assert np.array_equal(back.d.scale, c.d.scale) and back.v.margins.keys() == set(LEVELS)
    assert Calibration.load(tmp_path, "NoTL") is None  # none for that variant
    path = tmp_path / FILE_NAME.format(variant="All")
    raw = json.loads(path.read_text())
    raw["d"]["margins"]["0.9"] = [0.1]  # fewer steps than the spread factors
    path.write_text(json.dumps(raw))
    with pytest.raises(DataError, match="not a calibration of All") as err:
        Calibration.load(tmp_path, "All")
    assert err.value.rule == "bad_model_file"
    path.write_text("{not json")
    with pytest.raises(DataError, match="cannot read the calibration"):
        Calibration.load(tmp_path, "All")


@settings(max_examples=40, deadline=None)
@given(
    scale=st.floats(0.3, 5.0),
    seed=st.integers(0, 2**32 - 1),
    steps=st.integers(1, 8),
)
def test_apply_keeps_each_steps_median_and_ranks_and_speeds_nonnegative(scale, seed, steps):
    rng = np.random.default_rng(seed)
    d = rng.normal(30, 5, (2, 51, steps)).astype(np.float32)
    v = np.abs(rng.normal(3, 3, (2, 51, steps))).astype(np.float32)
    c = _calibration(steps=3, scale=scale)
    d2, v2 = c.apply(d, v)
    assert d2.dtype == d.dtype and v2.dtype == v.dtype and (v2 >= 0).all()
    np.testing.assert_allclose(np.median(d2, 1), np.median(d, 1), rtol=1e-5, atol=1e-4)
    assert (np.argsort(d2, 1, kind="stable") == np.argsort(d, 1, kind="stable")).all()  # a monotone map per step
    spread = lambda x: np.subtract(*np.quantile(x, [0.9, 0.1], axis=1))
    np.testing.assert_allclose(spread(d2), scale * spread(d), rtol=1e-4, atol=1e-3)


@settings(max_examples=60, deadline=None)
@given(
    shape=st.tuples(st.integers(1, 4), st.integers(1, 60), st.integers(1, 5)),
    q=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=9),
    dtype=st.sampled_from([np.float32, np.float64]),
    ties=st.booleans(),
    nan=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_particle_quantiles_are_numpys_bit_for_bit(shape, q, dtype, ties, nan, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(20, 5, shape).astype(dtype)
    if ties:  # standing vehicles: many particles at one value
        x = np.round(x / 5) * 5
    if nan:
        x[0, rng.integers(shape[1]), 0] = np.nan
    expected = np.quantile(x, q, axis=1)
    got = particle_quantiles(x, q)
    assert got.dtype == expected.dtype and got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)


def test_forecasts_are_calibrated_by_default_and_raw_on_request(corpus, tmp_path):
    source = default_models_dir()
    for path in source.iterdir():
        if path.is_file() and not path.name.startswith("calibration_"):
            shutil.copy2(path, tmp_path / path.name)
    raw_models = Forecaster(tmp_path)
    assert raw_models.calibration is None
    trip = corpus.tracks.loc[corpus.tracks["d"].between(30, 60), "trip_id"].iloc[0]
    t0 = float(corpus.tracks.loc[(corpus.tracks.trip_id == trip) & (corpus.tracks.d < 40), "time"].iloc[0])
    request = raw_models.request_from_tracks(corpus.tracks, t0=t0, trip_id=trip)
    raw = raw_models.forecast(request, corpus.signals, n_particles=101, seed=3)
    assert raw.meta["calibrated"] is False and raw.margins is None
    with pytest.raises(DataError, match="no calibration of All") as err:
        raw_models.forecast(request, corpus.signals, n_particles=101, seed=3, calibrated=True)
    assert err.value.rule == "bad_model_file"

    _calibration(steps=raw.d.shape[-1] - 3, scale=2.0, margin=0.5).save(tmp_path)
    models = Forecaster(tmp_path)
    fc = models.forecast(request, corpus.signals, n_particles=101, seed=3)
    assert fc.meta["calibrated"] is True and fc.meta["calibration"]["corpus"] == "synthetic"
    again = models.forecast(request, corpus.signals, n_particles=101, seed=3, calibrated=False)
    np.testing.assert_array_equal(again.d, raw.d)  # raw on request: the rollout's own particles
    np.testing.assert_allclose(np.median(fc.d, 1), np.median(raw.d, 1), atol=1e-4)
    spread = lambda x: np.subtract(*np.quantile(x, [0.95, 0.05], axis=1))
    np.testing.assert_allclose(spread(fc.d), 2.0 * spread(raw.d), rtol=1e-4, atol=1e-3)  # past the fit: held
    assert fc.modes().equals(raw.modes())  # the modes are the rollout's
    lo, hi = np.moveaxis(fc.interval(0.9), -1, 0)
    q = fc.quantiles([0.05, 0.95])
    np.testing.assert_allclose(lo, q[0] - 0.5)
    np.testing.assert_allclose(hi, q[1] + 0.5)
    np.testing.assert_allclose(fc.interval(0.7)[..., 0], fc.quantiles(0.15)[0])  # no margin fitted for 70 %
    assert (fc.interval(0.9, "v") >= 0).all()
    # a calibration for another front-vehicle policy does not apply
    assert Forecaster(tmp_path, fv_variant="NoFVTL").calibration is None
    # the deterministic forecast and the conditioned posterior are not calibrated
    assert models.most_probable(request, corpus.signals).meta["calibrated"] is False
    obs = np.full((1, 25, 2), np.nan)
    posterior, _ = models.condition(request, obs, corpus.signals, n_particles=50, seed=1)
    assert posterior.meta["calibrated"] is False
    ds = fc.dataset()
    assert ds.attrs["calibrated"] == 1 and json.loads(ds.attrs["calibration_json"])["steps"] == raw.d.shape[-1] - 3


def test_platt_scaling_moves_the_decision_models_p_stop(corpus, tmp_path):
    for path in default_models_dir().iterdir():
        if path.is_file() and not path.name.startswith("calibration_"):
            shutil.copy2(path, tmp_path / path.name)
    _calibration(platt=(1.0, 2.0)).save(tmp_path)  # logit + 2: every deciding driver more likely to stop
    models = Forecaster(tmp_path)
    from tlprob.inference.request import ForecastRequest

    t = np.arange(-10, 1) * 0.2
    request = ForecastRequest.from_arrays(  # at 12 m/s, 25 m short of the line, 0.5 s into a 3 s yellow
        d_hist=25.0 - 12.0 * t,
        v_hist=np.full(11, 12.0),
        tod=8.0,
        tl_phase=np.r_[np.full(13, 1), np.full(12, 2)],
        tl_elapsed=np.r_[0.5 + 0.2 * np.arange(13), 0.2 * np.arange(12)],
    )
    raw = models.forecast(request, n_particles=400, seed=0, calibrated=False).meta["decision"]["p_stop"][0]
    fc = models.forecast(request, n_particles=400, seed=0)
    p = fc.meta["decision"]["p_stop"][0]
    assert 0 < raw < p < 1
    assert p == pytest.approx(1 / (1 + np.exp(-(np.log(raw / (1 - raw)) + 2.0))), rel=1e-6)
    assert fc.modes()["p_stop_intent"].iloc[0] == pytest.approx(p, abs=0.06)  # 400 draws of the prior


def test_tlprob_calibrate_writes_models_that_forecast_calibrated(calibrated_models, corpus, capsys):
    names = {p.name for p in calibrated_models.iterdir()}
    assert {"calibration_All.json", "calibration_NoTL.json", "mdn_All.safetensors", "decision.json"} <= names
    assert "calibration_NoFV.json" not in names  # not asked for, and not copied from the source
    c = Calibration.load(calibrated_models, "All")
    assert c.steps == 75 and c.fitted_on["splits"] == ["val"] and sum(c.fitted_on["windows"].values()) > 0
    assert (c.d.scale > 0).all() and set(c.d.margins) == set(LEVELS)
    assert Calibration.load(calibrated_models, "NoTL").platt is None  # its policy does not read the signal
    assert Forecaster(calibrated_models, variant="NoTL").calibration is not None


def test_calibration_refuses_a_corpus_without_windows(corpus):
    from tlprob.data.io import Corpus
    from tlprob.evaluation.calibrate import fit_calibration

    first = corpus.tracks[corpus.tracks["trip_id"] == corpus.tracks["trip_id"].iloc[0]].iloc[:5]
    with pytest.raises(DataError, match="no forecast windows in the val split") as err:
        fit_calibration(Corpus(first, corpus.signals), splits=("val",), source="five rows")
    assert err.value.rule == "too_short" and "five rows" in str(err.value)


def test_platt_fitted_for_the_stop_bound_share_it_feeds_recovers_the_map():
    """Events whose intents are drawn from expit(1.5·logit(p) + 0.5) and whose rollouts keep a stop intent
    in a share s and end stop-bound under a go intent in a share g: given s and g, the fit finds the map
    (1.5, 0.5); fitted on the outcomes alone it does not (the leaks compress what the map must undo)."""
    from scipy.special import expit, logit

    from tlprob.inference.calibration import apply_platt, fit_platt

    rng = np.random.default_rng(0)
    p = rng.uniform(0.02, 0.98, 40_000)
    s, g = rng.uniform(0.6, 1.0, p.size), rng.uniform(0.0, 0.3, p.size)
    c = expit(1.5 * logit(p) + 0.5)
    stop = rng.random(p.size) < c * s + (1 - c) * g
    a, b = fit_platt(p, stop, if_stop=s, if_go=g)
    assert a == pytest.approx(1.5, abs=0.1) and b == pytest.approx(0.5, abs=0.1)
    plain = fit_platt(p, stop)
    assert abs(plain[0] - 1.5) > 0.3
    mapped = apply_platt(p, (a, b))
    calibration = Calibration("All", "NoFV", 0.2, None, None, platt=(a, b))
    np.testing.assert_allclose(calibration.stop_bound(p, s, g), mapped * s + (1 - mapped) * g)
