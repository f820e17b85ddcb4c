"""Loaders and writers for tracks tables, signal timelines and whole corpora (CSV or parquet).

Everything read goes through :func:`tlprob.data.schema.validate_tracks` or
:meth:`SignalTimeline.from_frame`, so a bad file gives one :class:`tlprob.DataError` naming file,
row, column and rule, and rows dropped on purpose are counted in a :class:`LoadReport`.

A *corpus directory* holds ``tracks.parquet`` (or ``tracks.csv``), ``signals.parquet`` (or
``signals.csv``) and an optional ``meta.json`` describing how it was made.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from tlprob.data.schema import LoadReport, Phase, validate_tracks
from tlprob.data.signals import SignalTimeline
from tlprob.errors import DataError

_FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}


def _format(path: Path) -> str:
    fmt = _FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise DataError("unreadable", f"unknown file type {path.suffix!r}; use .csv or .parquet", source=str(path))
    return fmt


def read_table(path: str | os.PathLike) -> tuple[pd.DataFrame, bool]:
    """Read a CSV (every value as text, so validation sees exactly what the file says) or parquet file.

    Returns:
        ``(table, is_csv)``.
    """
    path = Path(path)
    fmt = _format(path)
    if not path.is_file():
        raise DataError("unreadable", "file not found", source=str(path))
    try:
        if fmt == "csv":
            return pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True), True
        return pq.read_table(path).to_pandas(), False
    except (OSError, ValueError, pa.ArrowException, pd.errors.ParserError) as exc:
        raise DataError("unreadable", f"cannot parse as {fmt}: {exc}", source=str(path)) from exc


def load_tracks(path: str | os.PathLike) -> tuple[pd.DataFrame, LoadReport]:
    """Load and validate a tracks table (schema in :mod:`tlprob.data.schema`).

    Returns:
        ``(tracks, report)``: the canonical table and the count of rows dropped on purpose.
    """
    table, is_csv = read_table(path)
    return validate_tracks(table, source=str(path), csv=is_csv)


def load_signals(path: str | os.PathLike) -> SignalTimeline:
    """Load and validate a signal timeline (schema in :mod:`tlprob.data.signals`)."""
    table, is_csv = read_table(path)
    return SignalTimeline.from_frame(table, source=str(path), csv=is_csv)


def atomic_write(path: Path, write) -> None:
    """Write through a temporary file in the same directory, then rename: never a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def tracks_to_arrow(tracks: pd.DataFrame) -> pa.Table:
    """Compact Arrow form of a tracks table: float32 measurements, int8 phase codes, float64 time."""
    cols = {}
    for name in tracks.columns:
        x = tracks[name]
        if name == "time":
            cols[name] = pa.array(x.to_numpy(np.float64))
        elif name == "tl_phase":
            cols[name] = pa.array(x.to_numpy(np.int8))
        elif name == "signal_group":
            cols[name] = pa.array(x.astype(str).to_numpy()).dictionary_encode()
        elif pd.api.types.is_bool_dtype(x.dtype):
            cols[name] = pa.array(x.to_numpy(bool))
        elif pd.api.types.is_integer_dtype(x.dtype):
            cols[name] = pa.array(x.to_numpy(np.int32 if name != "trip_id" else np.int64))
        elif pd.api.types.is_float_dtype(x.dtype):
            cols[name] = pa.array(x.to_numpy(np.float32))
        else:
            cols[name] = pa.array(x.astype(str).to_numpy())
    return pa.table(cols)


def save_tracks(tracks: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write a canonical tracks table as CSV (phase names) or compact zstd parquet, atomically."""
    path = Path(path)
    if _format(path) == "csv":
        out = tracks.copy()
        out["tl_phase"] = [Phase(p).name for p in out["tl_phase"]]
        atomic_write(path, lambda tmp: out.to_csv(tmp, index=False))
        return
    table = tracks_to_arrow(tracks)
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
    atomic_write(path, lambda tmp: pq.write_table(
        table, tmp, compression="zstd", compression_level=19, use_byte_stream_split=floats,
        use_dictionary=[f.name for f in table.schema if not pa.types.is_floating(f.type)],
    ))


def save_signals(signals: SignalTimeline, path: str | os.PathLike) -> None:
    """Write a signal timeline as CSV or parquet, atomically."""
    path = Path(path)
    frame = signals.to_frame()
    if _format(path) == "csv":
        atomic_write(path, lambda tmp: frame.to_csv(tmp, index=False))
    else:
        atomic_write(path, lambda tmp: pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), tmp,
                                                        compression="zstd"))


@dataclass
class Corpus:
    """A tracks table with the signal timeline it refers to.

    Attributes:
        tracks: canonical tracks table (see :mod:`tlprob.data.schema`).
        signals: the SPaT of every (run_id, signal_group) in ``tracks``.
        meta: how the corpus was made (generator settings, seed, noise model), free-form JSON.
        report: what loading read and dropped.
        drivers: for simulated corpora, the sampled parameters of every trip's driver (index
            ``trip_id``); ``None`` for recorded data.
    """

    tracks: pd.DataFrame
    signals: SignalTimeline
    meta: dict = field(default_factory=dict)
    report: LoadReport | None = None
    drivers: pd.DataFrame | None = None

    def __post_init__(self) -> None:
        keys = set(self.signals.keys)
        pairs = self.tracks[["run_id", "signal_group"]].drop_duplicates()
        used = set(zip(pairs["run_id"].astype(int), pairs["signal_group"].astype(str)))
        missing = sorted(used - keys)
        if missing:
            raise DataError("signal_coverage", f"tracks use (run_id, signal_group) {missing[:3]} that the signal "
                            "timeline does not describe", source="corpus")

    def save(self, directory: str | os.PathLike, fmt: str = "parquet") -> Path:
        """Write ``tracks.<fmt>``, ``signals.<fmt>`` and ``meta.json`` into ``directory``."""
        directory = Path(directory)
        save_tracks(self.tracks, directory / f"tracks.{fmt}")
        save_signals(self.signals, directory / f"signals.{fmt}")
        if self.drivers is not None:
            table = pa.Table.from_pandas(self.drivers.reset_index(), preserve_index=False)
            atomic_write(directory / "drivers.parquet", lambda tmp: pq.write_table(table, tmp, compression="zstd"))
        atomic_write(directory / "meta.json", lambda tmp: Path(tmp).write_text(json.dumps(self.meta, indent=2)))
        return directory


def _find(directory: Path, stem: str) -> Path:
    for suffix in (".parquet", ".csv"):
        if (directory / f"{stem}{suffix}").is_file():
            return directory / f"{stem}{suffix}"
    raise DataError("unreadable", f"no {stem}.parquet or {stem}.csv in the corpus directory", source=str(directory))


def load_corpus(directory: str | os.PathLike) -> Corpus:
    """Load a corpus directory (tracks, signals, optional meta.json), validating both tables."""
    directory = Path(directory)
    tracks, report = load_tracks(_find(directory, "tracks"))
    signals = load_signals(_find(directory, "signals"))
    meta_path = directory / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    drivers_path = directory / "drivers.parquet"
    drivers = pq.read_table(drivers_path).to_pandas().set_index("trip_id") if drivers_path.is_file() else None
    return Corpus(tracks=tracks, signals=signals, meta=meta, report=report, drivers=drivers)
