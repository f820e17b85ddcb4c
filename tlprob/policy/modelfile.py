"""Model files: safetensors weights beside a JSON config. Loading never unpickles.

``<stem>.json`` holds the format version, the architecture (:class:`PolicyConfig`), the fitted
:class:`Normaliser`, the time step, the training-data fingerprint, the training metrics and the
SHA-256 of ``<stem>.safetensors``. :func:`load_policy` checks all of it and raises
:class:`tlprob.DataError` (rule ``bad_model_file``, a one-line message) for a missing, corrupt,
truncated, mismatched or tampered file.

The hash only tells a damaged file from its config: whoever edits the weights can rewrite it too.
So every value read is also checked against the bounds below, in an order that allocates nothing
large before the sizes are known to fit: the JSON's size, then each config field's type and range,
then the tensor names, types and shapes of the safetensors header (against the architecture built
on the ``meta`` device, which holds no data), and only then the weights themselves (finite and
bounded), so that an accepted model gives finite forecasts.
"""

from __future__ import annotations

import json
import math
import os
import reprlib
from dataclasses import MISSING, fields
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from tlprob.data.io import atomic_write, sha256_file
from tlprob.errors import DataError, one_line
from tlprob.policy.features import VARIANTS, Normaliser
from tlprob.policy.networks import HEADS, PolicyConfig, PolicyNet

#: Version 2: the TL block of the context has the behind-the-line flag (6 features instead of 5).
#: Version 3: every variant's context has the stop-line block (needed deceleration) after the FV block.
#: Version 4: the deterministic head is named ``"det"`` in the config, as in the file names.
#: Version 5: the config says whether the head reads the driver's intent (``intent``).
FORMAT_VERSION = 5
#: Versions :func:`load_policy` reads: a version-4 file is a policy without the intent input.
READ_VERSIONS = (4, 5)
#: Largest JSON file read, bytes (the shipped configs are about 3 KB, a decision model under 1 KB).
MAX_JSON_BYTES = 1_000_000
#: Allowed hidden units of the LSTM and MLP layers (shipped: 24 and 48). The bound keeps the largest
#: accepted network near 13 M parameters (50 MB).
HIDDEN_RANGE = (1, 1024)
#: Allowed mixture components K (shipped: 3; an MDN needs at least 2, see :class:`PolicyConfig`).
COMPONENTS_RANGE = (1, 64)
#: Largest ``scale_floor``, m/s² (shipped: 0.05): a component at least this wide says nothing.
MAX_SCALE_FLOOR = 10.0
#: Largest magnitude of a normaliser's mean or standard deviation, SI units (shipped: under 90).
MAX_NORMALISER = 1e6
#: Smallest standard deviation of a normaliser: the floor :meth:`Normaliser.fit` applies. A smaller
#: one (0 in particular) would blow the standardised inputs up to inf and the forecasts to NaN.
MIN_STD = 1e-3
#: Largest magnitude of a weight (the shipped models' largest is 1.74). With the bounds above every
#: intermediate value of a forward pass stays far inside float32's range.
MAX_ABS_WEIGHT = 1e4
#: The one dtype :func:`save_policy` writes.
WEIGHT_DTYPE = "F32"

_repr = reprlib.Repr()
_repr.maxstring = _repr.maxother = _repr.maxlong = 40


def short_repr(value) -> str:
    """``repr(value)`` cut to a few dozen characters (one line), for messages about values read from files."""
    return _repr.repr(value)


def as_float(value) -> float | None:
    """``value`` as a float if it is a JSON number (an int or float, not a bool), else ``None``;
    ints too large for a float become ``inf`` (so that range checks refuse them)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def read_model_json(path: Path):
    """Parse the JSON file ``path`` of at most :data:`MAX_JSON_BYTES` bytes.

    Raises:
        DataError: rule ``bad_model_file`` if it is missing, larger, unreadable, not JSON, nested
            too deep for the parser or holds an integer of more digits than Python converts.
    """
    source = str(path)
    if not path.is_file():
        raise DataError("bad_model_file", "model config not found", source=source)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_JSON_BYTES + 1)
    except OSError as exc:
        raise DataError("bad_model_file", f"cannot read the file ({one_line(exc)})", source=source) from exc
    if len(raw) > MAX_JSON_BYTES:
        raise DataError("bad_model_file", f"file is larger than {MAX_JSON_BYTES} bytes", source=source)
    try:
        return json.loads(raw)
    except RecursionError as exc:
        raise DataError("bad_model_file", "not valid JSON (nested too deep)", source=source) from exc
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an int of too many digits
        raise DataError("bad_model_file", f"not valid JSON ({one_line(exc)})", source=source) from exc


def save_policy(
    net: PolicyNet, stem: str | os.PathLike, dt: float, fingerprint: str, metrics: dict | None = None
) -> Path:
    """Write ``<stem>.safetensors`` then ``<stem>.json`` (each atomically; the JSON names the weights' hash)."""
    stem = Path(stem)
    weights = stem.with_suffix(".safetensors")
    tensors = {k: v.detach().contiguous().clone() for k, v in net.state_dict().items()}
    atomic_write(weights, lambda tmp: save_file(tensors, tmp, metadata={"format_version": str(FORMAT_VERSION)}))
    meta = {
        "format_version": FORMAT_VERSION,
        "config": net.config.to_dict(),
        "normaliser": net.normaliser.to_dict(),
        "dt": dt,
        "training_fingerprint": fingerprint,
        "metrics": metrics or {},
        "weights_sha256": sha256_file(weights),
    }
    atomic_write(stem.with_suffix(".json"), lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2)))
    return stem.with_suffix(".json")


def _check_keys(raw, cls, what: str, source: str, optional: bool) -> None:
    """``raw`` is a dict with no key that is not a field of dataclass ``cls``, naming every field
    (those with a default may be absent where ``optional``)."""
    if not isinstance(raw, dict):
        raise DataError("bad_model_file", f"{what} is not an object: {short_repr(raw)}", source=source)
    names = {f.name for f in fields(cls)}
    required = {f.name for f in fields(cls) if not optional or f.default is MISSING}
    if missing := sorted(required - set(raw)):
        raise DataError("bad_model_file", f"{what} lacks {missing}", source=source)
    if unknown := sorted(set(raw) - names):
        raise DataError("bad_model_file", f"{what} has unknown keys {short_repr(unknown)}", source=source)


def _config(raw, source: str, version: int) -> PolicyConfig:
    """The :class:`PolicyConfig` of a config's ``config`` entry, each field checked (type and range) first.
    Every field must be present (:func:`save_policy` writes them all), ``intent`` only from version 5 on."""
    if version == 4 and isinstance(raw, dict) and "intent" not in raw:
        raw = raw | {"intent": False}
    _check_keys(raw, PolicyConfig, "config", source, optional=False)

    def bad(name, rule):
        return DataError(
            "bad_model_file", f"config field {name!r} must be {rule}; got {short_repr(raw[name])}", source=source
        )

    for name, allowed in (("variant", VARIANTS), ("head", HEADS)):
        if not isinstance(raw[name], str) or raw[name] not in allowed:
            raise bad(name, f"one of {allowed}")
    for name, (lo, hi) in (
        ("components", COMPONENTS_RANGE),
        ("lstm_hidden", HIDDEN_RANGE),
        ("mlp_hidden", HIDDEN_RANGE),
    ):
        if type(raw[name]) is not int or not lo <= raw[name] <= hi:
            raise bad(name, f"an integer in {lo}..{hi}")
    if type(raw["intent"]) is not bool:
        raise bad("intent", "true or false")
    floor = as_float(raw["scale_floor"])
    if floor is None or not 0 < floor <= MAX_SCALE_FLOOR:
        raise bad("scale_floor", f"a number in (0, {MAX_SCALE_FLOOR}]")
    try:
        return PolicyConfig(**raw)
    except ValueError as exc:  # the rules PolicyConfig itself checks (an MDN needs 2 components)
        raise DataError("bad_model_file", f"config does not describe a policy: {one_line(exc)}", source=source) from exc


def _normaliser(raw, source: str) -> Normaliser:
    """The :class:`Normaliser` of a config's ``normaliser`` entry: means finite and at most
    :data:`MAX_NORMALISER` in magnitude, standard deviations in [:data:`MIN_STD`, :data:`MAX_NORMALISER`],
    ``v_max`` > 0 (``inf`` allowed; absent: ``inf``)."""
    _check_keys(raw, Normaliser, "normaliser", source, optional=True)
    values = {}
    for name, value in raw.items():
        x = as_float(value)
        if name == "v_max":
            ok, rule = x is not None and x > 0, "a number > 0 (inf allowed)"
        elif name.endswith("_std"):
            ok, rule = x is not None and MIN_STD <= x <= MAX_NORMALISER, f"a number in [{MIN_STD}, {MAX_NORMALISER}]"
        else:
            ok, rule = x is not None and abs(x) <= MAX_NORMALISER, f"a finite number of magnitude <= {MAX_NORMALISER}"
        if not ok:
            raise DataError(
                "bad_model_file", f"normaliser field {name!r} must be {rule}; got {short_repr(value)}", source=source
            )
        values[name] = x
    return Normaliser(**values)


def _read(stem: Path) -> tuple[dict, PolicyConfig, Normaliser]:
    """The validated JSON config of a model file, with its architecture and normaliser."""
    path = stem.with_suffix(".json")
    source = str(path)
    meta = read_model_json(path)
    version = meta.get("format_version") if isinstance(meta, dict) else None
    if type(version) is not int or version not in READ_VERSIONS:
        raise DataError(
            "bad_model_file", f"format version {short_repr(version)} is not one of {READ_VERSIONS}", source=source
        )
    for key in ("config", "normaliser", "dt", "weights_sha256"):
        if key not in meta:
            raise DataError("bad_model_file", f"config lacks {key!r}", source=source)
    dt = as_float(meta["dt"])
    if dt is None or not 0 < dt < math.inf:
        raise DataError(
            "bad_model_file", f"'dt' must be a finite number > 0 s; got {short_repr(meta['dt'])}", source=source
        )
    if not isinstance(meta["weights_sha256"], str):
        raise DataError(
            "bad_model_file", f"'weights_sha256' is not a string: {short_repr(meta['weights_sha256'])}", source=source
        )
    return meta, _config(meta["config"], source, version), _normaliser(meta["normaliser"], source)


def read_meta(stem: str | os.PathLike) -> dict:
    """The JSON config of a model file, validated as :func:`load_policy` does (without the weights)."""
    return _read(Path(stem))[0]


def _check_header(weights: Path, expected: dict[str, tuple[int, ...]]) -> None:
    """The safetensors header of ``weights`` names exactly the tensors ``expected`` (name -> shape),
    each float32 with that shape; reads the header only."""
    source = str(weights)
    try:
        with safe_open(weights, "pt") as f:
            got = {k: (tuple(f.get_slice(k).get_shape()), f.get_slice(k).get_dtype()) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise DataError("bad_model_file", f"cannot read safetensors: {one_line(exc)}", source=source) from exc
    if set(got) != set(expected):
        names = sorted(set(expected) ^ set(got))
        raise DataError(
            "bad_model_file", f"tensors do not fit the architecture in the config ({short_repr(names)})", source=source
        )
    for name, shape in expected.items():
        if got[name] != (shape, WEIGHT_DTYPE):
            raise DataError(
                "bad_model_file",
                f"tensors do not fit the architecture in the config ({name!r} is "
                f"{got[name][1]} {short_repr(got[name][0])}, expected {WEIGHT_DTYPE} {shape})",
                source=source,
            )


def load_policy(stem: str | os.PathLike) -> tuple[PolicyNet, dict]:
    """Load a policy network and its metadata; refuses anything that does not match its config or
    breaks the bounds of this module (see the module's docstring for the order of the checks)."""
    stem = Path(stem)
    meta, config, normaliser = _read(stem)
    weights = stem.with_suffix(".safetensors")
    source = str(weights)
    if not weights.is_file():
        raise DataError("bad_model_file", "weights file not found", source=source)
    if sha256_file(weights) != meta["weights_sha256"]:
        raise DataError(
            "bad_model_file",
            "weights do not match the hash in the config (corrupt, truncated or from another model)",
            source=source,
        )
    with torch.device("meta"):  # shapes only, no data
        expected = {k: tuple(v.shape) for k, v in PolicyNet(config, normaliser).state_dict().items()}
    _check_header(weights, expected)
    try:
        tensors = load_file(weights)
    except (SafetensorError, OSError) as exc:
        raise DataError("bad_model_file", f"cannot read safetensors: {one_line(exc)}", source=source) from exc
    for name, t in tensors.items():
        if not bool((t.abs() <= MAX_ABS_WEIGHT).all()):  # False for NaN and inf too
            raise DataError(
                "bad_model_file",
                f"tensor {name!r} holds a value that is not finite or exceeds {MAX_ABS_WEIGHT:g} in magnitude",
                source=source,
            )
    with torch.random.fork_rng(devices=[]):  # the random initialisation is overwritten: leave the caller's stream alone
        net = PolicyNet(config, normaliser)
    net.load_state_dict(tensors)
    net.eval()
    return net, meta
