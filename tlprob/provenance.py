"""Fingerprints of what ships with the package: the embedded corpus and the shipped models.

A benchmark records those it measures on beside its results (``"shipped"`` in its JSON), so that a
results page can say when its numbers come from a corpus or models other than those the package ships
now (``docs/hooks.py``).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

#: What :func:`shipped_fingerprints` can fingerprint: the embedded corpus and the shipped models.
PARTS = ("corpus", "models")
#: Hex digits of a fingerprint.
DIGITS = 12


def fingerprint(directory: str | os.PathLike) -> str:
    """The first :data:`DIGITS` hex digits of the SHA-256 over the name and the SHA-256 of every file of
    ``directory`` (not its subdirectories), in name order: any change to a file's bytes changes it."""
    from tlprob.data.io import sha256_file

    files = sorted(p for p in Path(directory).iterdir() if p.is_file())
    if not files:
        raise FileNotFoundError(f"no files to fingerprint in {directory}")
    digest = hashlib.sha256("".join(f"{p.name}\0{sha256_file(p)}\n" for p in files).encode())
    return digest.hexdigest()[:DIGITS]


def shipped_fingerprints(*parts: str) -> dict[str, str]:
    """``{part: fingerprint}`` of the embedded corpus (``"corpus"``) and the shipped models directory
    (``"models"``), for the ``parts`` named (default: both)."""
    from tlprob.data import default_corpus_path
    from tlprob.policy import default_models_dir

    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        raise ValueError(f"The parts of shipped_fingerprints must be among {PARTS}. Got {unknown[0]!r} instead.")
    where = {"corpus": default_corpus_path, "models": default_models_dir}
    return {p: fingerprint(where[p]()) for p in parts or PARTS}
