"""Tampered model folders: each gives DataError ``bad_model_file`` (one line), or a model with finite forecasts.

The shipped models are copied to a temporary folder and tampered with: the JSON config (huge
integers, deep nesting, long strings, wrong types, out-of-range sizes and normalisers, missing and
unknown keys, truncation), the safetensors weights (NaN, inf and huge values, another dtype, shapes,
names, a broken header; written with safetensors and the config's hash rewritten, so that only the
checks beyond the hash can catch them) and ``decision.json``. A property test then mutates random
leaves of a config and forecasts with whatever loads.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import struct
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file

from tlprob import DataError, Forecaster, ForecastRequest
from tlprob.data.schema import Phase
from tlprob.policy import default_models_dir, modelfile
from tlprob.policy.decision import StopDecisionModel
from tlprob.policy.features import Normaliser
from tlprob.policy.modelfile import MAX_ABS_WEIGHT, MAX_JSON_BYTES, load_policy, read_meta
from tlprob.policy.networks import PolicyConfig, PolicyNet

STEM = "mdn_All"
RAW = "__raw_json_text__"  # a placeholder value, replaced by raw JSON text after dumping
DELETE = object()


@pytest.fixture
def models(tmp_path) -> Path:
    folder = tmp_path / "models"
    shutil.copytree(default_models_dir(), folder)
    return folder


def _set(body, keys: tuple, value) -> None:
    for key in keys[:-1]:
        body = body[key]
    if value is DELETE:
        del body[keys[-1]]
    else:
        body[keys[-1]] = value


def _json_edit(name: str, keys: tuple, value, raw: str | None = None):
    """An edit of the folder: ``name``'s value at ``keys`` set to ``value`` (or to the raw JSON ``raw``)."""

    def edit(folder: Path) -> None:
        path = folder / name
        body = json.loads(path.read_text())
        _set(body, keys, RAW if raw is not None else value)
        text = json.dumps(body, indent=2)
        path.write_text(text.replace(f'"{RAW}"', raw) if raw is not None else text)

    return edit


def config(*keys, value=None, raw=None):
    return _json_edit(f"{STEM}.json", keys, value, raw)


def decision(*keys, value=None, raw=None):
    return _json_edit("decision.json", keys, value, raw)


def text(name: str, change):
    """An edit: the bytes of ``name`` replaced by ``change(bytes)``."""

    def edit(folder: Path) -> None:
        (folder / name).write_bytes(change((folder / name).read_bytes()))

    return edit


def _rehash(folder: Path) -> None:
    body = json.loads((folder / f"{STEM}.json").read_text())
    body["weights_sha256"] = hashlib.sha256((folder / f"{STEM}.safetensors").read_bytes()).hexdigest()
    (folder / f"{STEM}.json").write_text(json.dumps(body, indent=2))


def weights(change):
    """An edit: the tensors rewritten as ``change(tensors)`` with safetensors, and the config's hash with them."""

    def edit(folder: Path) -> None:
        path = folder / f"{STEM}.safetensors"
        tensors = change(load_file(path))
        save_file(tensors, path, metadata={"format_version": str(modelfile.FORMAT_VERSION)})
        _rehash(folder)

    return edit


def weight_bytes(change):
    """An edit: the safetensors file's bytes replaced by ``change(bytes)``, and the config's hash with them."""

    def edit(folder: Path) -> None:
        text(f"{STEM}.safetensors", change)(folder)
        _rehash(folder)

    return edit


def _with(tensors: dict, name: str, value: torch.Tensor) -> dict:
    return tensors | {name: value}


def _poke(value: float):
    def change(tensors):
        w = tensors["mlp.2.weight"].clone()
        w[3, 5] = value
        return _with(tensors, "mlp.2.weight", w)

    return change


def _yellow_request() -> ForecastRequest:
    """A driver 3 s from the line at 15 m/s as the yellow comes on (the decision model applies)."""
    d, v = 45.0 + 15.0 * 0.2 * np.arange(9, -1, -1), np.full(10, 15.0)
    phase, elapsed = np.full((1, 10), int(Phase.Y)), 0.2 * np.arange(10)[None]
    return ForecastRequest.from_arrays(d, v, 17.0, tl_phase=phase, tl_elapsed=elapsed)


NESTED = "[" * 100_000 + "]" * 100_000

POLICY_CASES = {
    # JSON the parser refuses or that is too big to read
    "digits_beyond_int_limit": config("config", "lstm_hidden", raw="9" * 100_000),
    "nested_too_deep": config("config", raw=NESTED),
    "file_over_size_cap": config("training_fingerprint", value="x" * (MAX_JSON_BYTES + 1)),
    "truncated": text(f"{STEM}.json", lambda b: b[: len(b) // 2]),
    "empty": text(f"{STEM}.json", lambda b: b""),
    "not_utf8": text(f"{STEM}.json", lambda b: b"\xff\xfe\x00" + b[3:]),
    "top_level_list": text(f"{STEM}.json", lambda b: b"[1, 2]"),
    "top_level_null": text(f"{STEM}.json", lambda b: b"null"),
    # format and keys
    "format_version_float": config("format_version", value=3.0),
    "format_version_bool": config("format_version", value=True),
    "format_version_string": config("format_version", value="3"),
    "no_config": config("config", value=DELETE),
    "no_normaliser": config("normaliser", value=DELETE),
    "no_dt": config("dt", value=DELETE),
    "no_hash": config("weights_sha256", value=DELETE),
    "hash_not_string": config("weights_sha256", value=12345),
    "config_not_object": config("config", value=[1, 2, 3]),
    "config_lacks_field": config("config", "lstm_hidden", value=DELETE),
    "config_unknown_field": config("config", "num_layers", value=2),
    "normaliser_not_object": config("normaliser", value="1.0"),
    "normaliser_lacks_field": config("normaliser", "d_std", value=DELETE),
    "normaliser_unknown_field": config("normaliser", "x_std", value=1.0),
    # integer sizes
    "hidden_huge_int": config("config", "lstm_hidden", value=10**4000),
    "hidden_billion": config("config", "mlp_hidden", value=10**9),
    "hidden_above_bound": config("config", "lstm_hidden", value=modelfile.HIDDEN_RANGE[1] + 1),
    "hidden_zero": config("config", "lstm_hidden", value=0),
    "hidden_negative": config("config", "mlp_hidden", value=-48),
    "hidden_bool": config("config", "lstm_hidden", value=True),
    "hidden_float": config("config", "lstm_hidden", value=24.0),
    "hidden_string": config("config", "mlp_hidden", value="48"),
    "hidden_nested_list": config("config", "mlp_hidden", raw="[" * 500 + "48" + "]" * 500),
    "components_zero": config("config", "components", value=0),
    "components_one_for_mdn": config("config", "components", value=1),
    "components_huge": config("config", "components", value=10**6),
    "components_bool": config("config", "components", value=True),
    # strings
    "variant_unknown": config("config", "variant", value="Everything"),
    "variant_long_string": config("config", "variant", value="A" * 500_000),
    "variant_list": config("config", "variant", value=["All"]),
    "head_null": config("config", "head", value=None),
    "head_with_newline": config("config", "head", value="mdn\nrule: fine"),
    # floats
    "scale_floor_zero": config("config", "scale_floor", value=0.0),
    "scale_floor_nan": config("config", "scale_floor", raw="NaN"),
    "scale_floor_huge": config("config", "scale_floor", value=1e308),
    "scale_floor_string": config("config", "scale_floor", value="0.05"),
    "intent_string": config("config", "intent", value="yes"),
    "intent_int": config("config", "intent", value=1),
    "intent_for_a_policy_blind_to_the_signal": config("config", "variant", value="NoTL"),
    "dt_zero": config("dt", value=0.0),
    "dt_negative": config("dt", value=-0.2),
    "dt_nan": config("dt", raw="NaN"),
    "dt_inf": config("dt", raw="Infinity"),
    "dt_huge_int": config("dt", value=10**4000),
    "dt_string": config("dt", value="0.2"),
    "dt_bool": config("dt", value=True),
    # normaliser
    "d_std_zero": config("normaliser", "d_std", value=0.0),
    "v_std_negative": config("normaliser", "v_std", value=-7.5),
    "a_std_tiny": config("normaliser", "a_std", value=1e-12),
    "a_std_huge": config("normaliser", "a_std", value=1e30),
    "r_std_nan": config("normaliser", "r_std", raw="NaN"),
    "rr_std_inf": config("normaliser", "rr_std", raw="Infinity"),
    "d_mean_nan": config("normaliser", "d_mean", raw="NaN"),
    "v_mean_inf": config("normaliser", "v_mean", raw="-Infinity"),
    "elapsed_mean_huge": config("normaliser", "elapsed_mean", value=1e300),
    "a_mean_string": config("normaliser", "a_mean", value="0"),
    "a_mean_bool": config("normaliser", "a_mean", value=False),
    "v_max_zero": config("normaliser", "v_max", value=0.0),
    "v_max_nan": config("normaliser", "v_max", raw="NaN"),
    "v_max_null": config("normaliser", "v_max", value=None),
    # architecture against the weights
    "hidden_in_bounds_but_not_the_weights": config("config", "lstm_hidden", value=1024),
    "variant_of_another_size": config("config", "variant", value="NoFVTL"),
    "head_of_another_size": config("config", "head", value="det"),
    # weights, the hash rewritten
    "weight_nan": weights(_poke(float("nan"))),
    "weight_inf": weights(_poke(float("-inf"))),
    "weight_huge": weights(_poke(1e30)),
    "weight_above_bound": weights(_poke(2 * MAX_ABS_WEIGHT)),
    "bias_nan": weights(lambda t: _with(t, "lstm.bias_hh_l1", torch.full_like(t["lstm.bias_hh_l1"], float("nan")))),
    "weights_float64": weights(lambda t: _with(t, "mlp.4.bias", t["mlp.4.bias"].double())),
    "weights_float16": weights(lambda t: {k: v.half() for k, v in t.items()}),
    "weights_int64": weights(lambda t: _with(t, "mlp.4.bias", torch.full(t["mlp.4.bias"].shape, 2**62))),
    "weight_shape": weights(lambda t: _with(t, "mlp.2.weight", t["mlp.2.weight"][:-1].clone())),
    "weight_missing": weights(lambda t: {k: v for k, v in t.items() if k != "mlp.0.bias"}),
    "weight_extra": weights(lambda t: _with(t, "mlp.9.weight", torch.zeros(2, 2))),
    "weight_renamed": weights(lambda t: {k.replace("mlp.4", "mlp.5"): v for k, v in t.items()}),
    "weights_truncated": weight_bytes(lambda b: b[: len(b) // 2]),
    "weights_empty": weight_bytes(lambda b: b""),
    "weights_header_length_huge": weight_bytes(lambda b: struct.pack("<Q", 2**62) + b[8:]),
    "weights_header_not_json": weight_bytes(lambda b: b[:8] + b"\xff" * 20 + b[28:]),
    "weights_pickle": weight_bytes(lambda b: b"\x80\x04\x95" + b[3:]),
    "weights_missing": lambda folder: (folder / f"{STEM}.safetensors").unlink(),
    "weights_corrupt_hash_kept": text(f"{STEM}.safetensors", lambda b: b[:-9] + b"\x00" * 9),
}

DECISION_CASES = {
    "truncated": text("decision.json", lambda b: b[:50]),
    "empty": text("decision.json", lambda b: b""),
    "not_json": text("decision.json", lambda b: b"{weights: [1, 2]}"),
    "top_level_list": text("decision.json", lambda b: b"[2]"),
    "nested_too_deep": decision("weights", raw=NESTED),
    "digits_beyond_int_limit": decision("weights", raw="[" + "7" * 100_000 + "]"),
    "file_over_size_cap": decision("fitted_on", "note", value="x" * (MAX_JSON_BYTES + 1)),
    "format_version_string": decision("format_version", value="2"),
    "format_version_float": decision("format_version", value=2.0),
    "features_reordered": decision("features", value=["v", "tts", "demand", "accel", "elapsed", "remaining"]),
    "features_missing": decision("features", value=DELETE),
    "weights_missing": decision("weights", value=DELETE),
    "weights_too_short": decision("weights", value=[1.0] * 6),
    "weights_too_long": decision("weights", value=[1.0] * 8),
    "weights_object": decision("weights", value={"0": 1.0}),
    "weights_string": decision("weights", value="1,2,3,4,5,6,7"),
    "weight_string": decision("weights", 2, value="0.5"),
    "weight_bool": decision("weights", 2, value=True),
    "weight_null": decision("weights", 2, value=None),
    "weight_nested": decision("weights", 2, value=[[0.5]]),
    "weight_nan": decision("weights", 0, raw="NaN"),
    "weight_inf": decision("weights", 1, raw="Infinity"),
    "weight_huge": decision("weights", 3, value=1e300),
    "weight_huge_int": decision("weights", 3, value=10**4000),
    "mean_nan": decision("mean", 1, raw="NaN"),
    "mean_huge": decision("mean", 1, value=1e30),
    "mean_too_short": decision("mean", value=[0.0] * 5),
    "scale_zero": decision("scale", 2, value=0.0),
    "scale_negative": decision("scale", 2, value=-1.0),
    "scale_tiny": decision("scale", 2, value=1e-300),
    "scale_inf": decision("scale", 2, raw="Infinity"),
    "fitted_on_list": decision("fitted_on", value=[1, 2]),
}


def _refused(call) -> DataError:
    with pytest.raises(DataError) as info:
        call()
    err = info.value
    assert err.rule == "bad_model_file", err
    assert "\n" not in str(err) and len(str(err)) < 500, str(err)
    return err


@pytest.mark.parametrize("case", POLICY_CASES, ids=str)
def test_a_tampered_policy_file_gives_bad_model_file(models, case):
    POLICY_CASES[case](models)
    _refused(lambda: load_policy(models / STEM))


@pytest.mark.parametrize("case", DECISION_CASES, ids=str)
def test_a_tampered_decision_file_gives_bad_model_file(models, case):
    DECISION_CASES[case](models)
    _refused(lambda: StopDecisionModel.load(models))


def test_read_meta_refuses_what_load_policy_refuses_in_the_json(models):
    config("normaliser", "d_std", value=0.0)(models)
    err = _refused(lambda: read_meta(models / STEM))
    assert "'d_std'" in err.detail


def test_the_shipped_models_and_a_rewritten_copy_load(models):
    for path in sorted(models.glob("*.safetensors")):
        net, meta = load_policy(path.with_suffix(""))
        assert meta["config"]["variant"] in path.stem
    assert np.isfinite(StopDecisionModel.load(models).predict(np.ones((2, 6)))).all()
    weights(lambda t: t)(models)  # the same tensors written anew, the hash rewritten: still a valid model
    config("normaliser", "v_max", value=DELETE)(models)  # absent v_max: no speed bound
    net, _ = load_policy(models / STEM)
    assert net.normaliser.v_max == float("inf")


def test_a_small_json_cannot_force_a_large_allocation(models, monkeypatch):
    """Sizes within the bounds but not those of the weights are refused from the safetensors header,
    with the network built only on the meta device (no data)."""
    devices = []

    class Spy(PolicyNet):
        def __init__(self, *args, **kwargs):
            devices.append(torch.get_default_device().type)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(modelfile, "PolicyNet", Spy)
    config("config", "mlp_hidden", value=modelfile.HIDDEN_RANGE[1])(models)
    config("config", "lstm_hidden", value=modelfile.HIDDEN_RANGE[1])(models)
    assert "do not fit the architecture" in _refused(lambda: load_policy(models / STEM)).detail
    assert devices == ["meta"]


@pytest.mark.parametrize(
    "std, mean", [(modelfile.MIN_STD, modelfile.MAX_NORMALISER), (modelfile.MAX_NORMALISER, -modelfile.MAX_NORMALISER)]
)
def test_models_at_the_bounds_forecast_finite_values(models, std, mean):
    """The bounds are safe: every normaliser at a corner of its range and every weight at +-MAX_ABS_WEIGHT
    (random signs) still give finite particles and most probable paths."""
    g = torch.Generator().manual_seed(0)
    for stem in ("mdn_All", "mdn_NoFV", "det_All"):
        path = models / f"{stem}.json"
        body = json.loads(path.read_text())
        body["normaliser"] = {k: std if k.endswith("_std") else mean for k in body["normaliser"] if k != "v_max"}
        weights_path = path.with_suffix(".safetensors")
        shapes = {k: v.shape for k, v in load_file(weights_path).items()}
        save_file(
            {k: MAX_ABS_WEIGHT * torch.sign(torch.randn(shape, generator=g)) for k, shape in shapes.items()},
            weights_path,
        )
        body["weights_sha256"] = hashlib.sha256(weights_path.read_bytes()).hexdigest()
        path.write_text(json.dumps(body))
    forecaster = Forecaster(models_dir=models)
    particles = forecaster.forecast(_yellow_request(), horizon=2.0, n_particles=50, seed=0)
    path = forecaster.most_probable(_yellow_request(), horizon=2.0)
    assert all(np.isfinite(x).all() for x in (particles.d, particles.v, particles.a, path.d, path.v, path.a))


def test_a_decision_model_at_the_bounds_gives_finite_probabilities(models):
    from tlprob.policy.decision import MAX_ABS_COEF, MAX_ABS_MEAN, SCALE_RANGE

    decision("weights", value=[MAX_ABS_COEF, -MAX_ABS_COEF] * 3 + [MAX_ABS_COEF])(models)
    decision("mean", value=[MAX_ABS_MEAN, -MAX_ABS_MEAN] * 3)(models)
    decision("scale", value=[SCALE_RANGE[0]] * 6)(models)
    X = np.array([[-1e6, 1e6, 0.0, -1e6, 1e6, 0.0], [1e6] * 6])
    assert np.isfinite(StopDecisionModel.load(models).predict(X)).all()


def test_a_version_4_file_is_a_policy_without_the_intent_input(models):
    """Files written before the intent input (format 4, no ``intent`` in the config) still load; a version-4
    file that names ``intent`` does not."""
    stem = models / "mdn_NoTL"
    body = json.loads(stem.with_suffix(".json").read_text())
    old = body | {"format_version": 4, "config": {k: v for k, v in body["config"].items() if k != "intent"}}
    stem.with_suffix(".json").write_text(json.dumps(old))
    net, meta = load_policy(stem)
    assert meta["format_version"] == 4 and net.config.intent is False
    stem.with_suffix(".json").write_text(json.dumps(old | {"format_version": 3}))
    with pytest.raises(DataError, match="format version 3 is not one of"):
        load_policy(stem)


def test_every_config_field_is_checked():
    """The checks of :mod:`tlprob.policy.modelfile` name each field; a new field needs a check too."""
    assert {f.name for f in fields(PolicyConfig)} == {
        "variant",
        "head",
        "components",
        "lstm_hidden",
        "mlp_hidden",
        "scale_floor",
        "intent",
    }
    assert all(f.name == "v_max" or f.name.endswith(("_mean", "_std")) for f in fields(Normaliser))


# ---------------------------------------------------------------- property test: random leaves of a config
def _leaves(body, prefix=()):
    """Paths to the leaves (scalars) of a JSON document, the training metrics left out."""
    if isinstance(body, dict):
        return [p for k, v in body.items() if k != "metrics" for p in _leaves(v, prefix + (k,))]
    if isinstance(body, list):
        return [p for i, v in enumerate(body) for p in _leaves(v, prefix + (i,))]
    return [prefix]


BASE = json.loads((default_models_dir() / f"{STEM}.json").read_text())
LEAVES = _leaves(BASE)
SCALARS = st.one_of(
    st.integers(-(10**6), 10**6),
    st.integers(-(10**400), 10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e7, 1e7),
    st.booleans(),
    st.none(),
    st.text(max_size=12),
    st.sampled_from(
        [
            0,
            1,
            2,
            3,
            24,
            48,
            1024,
            1025,
            -1,
            0.0,
            1e-3,
            1e-12,
            1e6,
            1e300,
            "All",
            "NoFV",
            "NoTL",
            "NoFVTL",
            "mdn",
            "det",
            "",
        ]
    ),
)
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=3), st.dictionaries(st.text(max_size=4), SCALARS, max_size=2))


@st.composite
def mutations(draw):
    """1-3 (leaf path, new value) pairs; a number may also be scaled, so that some mutants still load."""
    out = []
    for path in draw(st.lists(st.sampled_from(LEAVES), min_size=1, max_size=3, unique=True)):
        old = BASE
        for key in path:
            old = old[key]
        numeric = isinstance(old, (int, float)) and not isinstance(old, bool)
        if numeric and draw(st.booleans()):
            value = old * draw(st.sampled_from([0.5, 2.0, -1.0, 1e-3, 1e3]))
        else:
            value = draw(VALUES)
        out.append((path, value))
    return out


@pytest.fixture(scope="module")
def mutable_models(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("mutants")
    shutil.copytree(default_models_dir(), folder, dirs_exist_ok=True)
    return folder


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(mutations())
def test_a_mutated_config_is_refused_or_forecasts_finite_values(mutable_models, changes):
    body = json.loads(json.dumps(BASE))
    for path, value in changes:
        _set(body, path, value)
    (mutable_models / f"{STEM}.json").write_text(json.dumps(body))
    try:
        result = Forecaster(models_dir=mutable_models).forecast(_yellow_request(), horizon=2.0, n_particles=20, seed=0)
    except DataError as err:
        assert err.rule == "bad_model_file" and "\n" not in str(err), err
        return
    assert all(np.isfinite(x).all() for x in (result.d, result.v, result.a))
