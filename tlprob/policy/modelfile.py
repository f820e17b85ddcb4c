"""Model files: safetensors weights beside a JSON config. Loading never unpickles.

``<stem>.json`` holds the format version, the architecture (:class:`PolicyConfig`), the fitted
:class:`Normaliser`, the time step, the training-data fingerprint, the training metrics and the
SHA-256 of ``<stem>.safetensors``. :func:`load_policy` checks all of it and raises
:class:`tlprob.DataError` (rule ``bad_model_file``) for a missing, corrupt, truncated or
mismatched file.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from tlprob.data.io import atomic_write
from tlprob.errors import DataError
from tlprob.policy.features import Normaliser
from tlprob.policy.networks import PolicyConfig, PolicyNet

#: Version 2: the TL block of the context has the behind-the-line flag (6 features instead of 5).
#: Version 3: every variant's context has the stop-line block (needed deceleration) after the FV block.
FORMAT_VERSION = 3


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_policy(net: PolicyNet, stem: str | os.PathLike, dt: float, fingerprint: str, metrics: dict | None = None) -> Path:
    """Write ``<stem>.safetensors`` then ``<stem>.json`` (each atomically; the JSON names the weights' hash)."""
    stem = Path(stem)
    weights = stem.with_suffix(".safetensors")
    tensors = {k: v.detach().contiguous().clone() for k, v in net.state_dict().items()}
    atomic_write(weights, lambda tmp: save_file(tensors, tmp, metadata={"format_version": str(FORMAT_VERSION)}))
    meta = {"format_version": FORMAT_VERSION, "config": net.config.to_dict(), "normaliser": net.normaliser.to_dict(),
            "dt": dt, "training_fingerprint": fingerprint, "metrics": metrics or {}, "weights_sha256": _sha256(weights)}
    atomic_write(stem.with_suffix(".json"), lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2)))
    return stem.with_suffix(".json")


def read_meta(stem: str | os.PathLike) -> dict:
    """The JSON config of a model file, validated."""
    path = Path(stem).with_suffix(".json")
    if not path.is_file():
        raise DataError("bad_model_file", "model config not found", source=str(path))
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError("bad_model_file", f"config is not valid JSON ({exc})", source=str(path)) from exc
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        version = meta.get("format_version") if isinstance(meta, dict) else None
        raise DataError("bad_model_file", f"format version {version!r} is not {FORMAT_VERSION}", source=str(path))
    for key in ("config", "normaliser", "dt", "weights_sha256"):
        if key not in meta:
            raise DataError("bad_model_file", f"config lacks {key!r}", source=str(path))
    return meta


def load_policy(stem: str | os.PathLike) -> tuple[PolicyNet, dict]:
    """Load a policy network and its metadata; refuses anything that does not match its config."""
    stem = Path(stem)
    meta = read_meta(stem)
    weights = stem.with_suffix(".safetensors")
    source = str(weights)
    if not weights.is_file():
        raise DataError("bad_model_file", "weights file not found", source=source)
    if _sha256(weights) != meta["weights_sha256"]:
        raise DataError("bad_model_file", "weights do not match the hash in the config (corrupt, truncated or "
                        "from another model)", source=source)
    try:
        config = PolicyConfig(**meta["config"])
        normaliser = Normaliser(**meta["normaliser"])
    except (TypeError, ValueError) as exc:
        raise DataError("bad_model_file", f"config does not describe a policy: {exc}", source=str(stem.with_suffix(".json"))) from exc
    try:
        tensors = load_file(weights)
    except (SafetensorError, OSError) as exc:
        raise DataError("bad_model_file", f"cannot read safetensors: {exc}", source=source) from exc
    net = PolicyNet(config, normaliser)
    expected = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if expected != got:
        missing = sorted(set(expected) ^ set(got)) or [k for k in expected if expected[k] != got[k]]
        raise DataError("bad_model_file", f"tensors do not fit the architecture in the config ({missing[:3]})", source=source)
    net.load_state_dict(tensors)
    net.eval()
    return net, meta
