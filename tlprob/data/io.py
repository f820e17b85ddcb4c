"""Loaders and writers for tracks tables, signal timelines and whole corpora (CSV or parquet).

Everything read goes through :func:`tlprob.data.schema.validate_tracks` or
:meth:`SignalTimeline.from_frame`, so a bad file gives one :class:`tlprob.DataError` naming file,
row, column and rule, and rows dropped on purpose are counted in a :class:`LoadReport`.

A *corpus directory* holds ``tracks.parquet`` (or ``tracks.csv``), ``signals.parquet`` (or
``signals.csv``) and an optional ``meta.json`` describing how it was made.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import tempfile
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from tlprob.data.schema import COLUMNS_BY_NAME, EMPTY_TOKENS, LoadReport, Phase, validate_tracks
from tlprob.data.signals import SignalTimeline
from tlprob.errors import DataError, one_line

_FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}


def _format(path: Path) -> str:
    fmt = _FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise DataError("unreadable", f"unknown file type {path.suffix!r}; use .csv or .parquet", source=str(path))
    return fmt


#: Tracks columns that hold numbers (read from CSV as float64 where every cell parses).
NUMERIC_TRACK_COLUMNS = frozenset(c.name for c in COLUMNS_BY_NAME.values() if c.kind in ("float", "int"))


def read_table(path: str | os.PathLike, numeric: Collection[str] = ()) -> tuple[pd.DataFrame, bool]:
    """Read a CSV or parquet file as the loaders' validation sees it.

    A CSV is parsed by Arrow (linear in file size; a line whose field count differs from the
    header's is refused with rule ``field_count``, and no data ever becomes an index). Cells are
    read as text, stripped of surrounding blanks. A ``numeric`` column whose every cell is a number
    or empty is handed on as float64 (empty as NaN); any other column stays text (categorical), so
    validation sees exactly what the file says and names the cell at fault. Header names are
    stripped; a name given twice is refused (``duplicate_column``).

    Returns:
        ``(table, is_csv)``.

    Raises:
        DataError: ``unreadable`` (missing, not UTF-8, not parquet, corrupt), ``field_count``,
            ``duplicate_column``.
    """
    path = Path(path)
    fmt = _format(path)
    if not path.is_file():
        raise DataError("unreadable", "file not found", source=str(path))
    try:
        table = _read_csv(path) if fmt == "csv" else pq.read_table(path)
    except DataError:
        raise
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, OSError, ValueError) as exc:
        raise DataError(
            "unreadable", f"cannot parse as {fmt}: {one_line(exc, _QUOTE_LIMIT)}", source=str(path)
        ) from exc
    names = [str(n).strip() for n in table.column_names]
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise DataError(
                "duplicate_column", f"column {name!r} appears twice in the header", source=str(path), column=name
            )
        seen.add(name)
    if fmt == "parquet":
        return table.rename_columns(names).to_pandas(), False
    return pd.DataFrame({name: _csv_column(table.column(i), name in numeric) for i, name in enumerate(names)}), True


#: Longest quotation of a parser's own message in a DataError, characters.
_QUOTE_LIMIT = 300


def _read_csv(path: Path) -> pa.Table:
    with open(path, "rb") as f:
        first = f.readline(1 << 20)
        header_only = not f.read(1 << 16).strip()
    if not first.strip():
        raise DataError("unreadable", "the file is empty (no header line)", source=str(path), line=1)
    try:
        header = next(csv.reader([first.decode("utf-8-sig").rstrip("\r\n")]))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise DataError(
            "unreadable", f"the header line is not UTF-8 CSV: {one_line(exc, _QUOTE_LIMIT)}", source=str(path), line=1
        ) from exc
    if header_only:
        return pa.table({name: pa.array([], pa.string()) for name in header})
    bad_rows: list = []

    def refuse(row) -> str:
        bad_rows.append(row)
        return "error"

    try:
        return pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(use_threads=False),
            parse_options=pacsv.ParseOptions(invalid_row_handler=refuse),
            convert_options=pacsv.ConvertOptions(
                column_types={name: pa.string() for name in header},
                strings_can_be_null=False,
                quoted_strings_can_be_null=False,
            ),
        )
    except pa.ArrowInvalid:
        if not bad_rows:
            raise
        row = bad_rows[0]
        line = None if row.number is None else int(row.number)
        raise DataError(
            "field_count",
            f"a line has {row.actual_columns} fields where the header has {row.expected_columns}",
            source=str(path),
            line=line,
            row=None if line is None else line - 2,
        ) from None


def _csv_column(column: pa.ChunkedArray, numeric: bool) -> np.ndarray | pd.Series:
    """One CSV column: float64 when ``numeric`` and every cell is a number or empty, else stripped text."""
    text = pc.utf8_trim_whitespace(column)
    if numeric:
        empty = pc.is_in(pc.utf8_lower(text), value_set=pa.array(sorted(EMPTY_TOKENS)))
        try:
            return pc.cast(pc.if_else(empty, None, text), pa.float64()).to_numpy(zero_copy_only=False)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            pass
    return text.dictionary_encode().to_pandas()


def load_tracks(path: str | os.PathLike) -> tuple[pd.DataFrame, LoadReport]:
    """Load and validate a tracks table (schema in :mod:`tlprob.data.schema`).

    Returns:
        ``(tracks, report)``: the canonical table and the count of rows dropped on purpose.
    """
    table, is_csv = read_table(path, numeric=NUMERIC_TRACK_COLUMNS)
    return validate_tracks(table, source=str(path), csv=is_csv)


def load_signals(path: str | os.PathLike) -> SignalTimeline:
    """Load and validate a signal timeline (schema in :mod:`tlprob.data.signals`)."""
    table, is_csv = read_table(path, numeric=("run_id", "start", "end"))
    return SignalTimeline.from_frame(table, source=str(path), csv=is_csv)


def json_tuples(value):
    """``value`` read from JSON with every list a tuple again, nested ones too (the frozen configs' fields)."""
    if isinstance(value, list):
        return tuple(json_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: json_tuples(v) for k, v in value.items()}
    return value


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


def figure_format(path: str | os.PathLike) -> str:
    """The image format that ``path``'s suffix names (``png`` for ``x.png``).

    Raises:
        ValueError: matplotlib writes no such format.
    """
    from matplotlib.backend_bases import FigureCanvasBase

    fmt = Path(path).suffix[1:].lower()
    formats = FigureCanvasBase.get_supported_filetypes()
    if fmt not in formats:
        raise ValueError(f"{path}: not an image format matplotlib writes (use one of {', '.join(sorted(formats))})")
    return fmt


def save_figure(fig, path: str | os.PathLike, **savefig_kwargs) -> Path:
    """Write a matplotlib figure to ``path`` atomically (a temporary file beside it, then a rename), in the
    format its suffix names (:func:`figure_format`), and close the figure; returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        fmt = figure_format(path)
        atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, **savefig_kwargs))
    finally:
        plt.close(fig)
    return path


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
    atomic_write(
        path,
        lambda tmp: pq.write_table(
            table,
            tmp,
            compression="zstd",
            compression_level=19,
            use_byte_stream_split=floats,
            use_dictionary=[f.name for f in table.schema if not pa.types.is_floating(f.type)],
        ),
    )


def save_signals(signals: SignalTimeline, path: str | os.PathLike) -> None:
    """Write a signal timeline as CSV or parquet, atomically."""
    path = Path(path)
    frame = signals.to_frame()
    if _format(path) == "csv":
        atomic_write(path, lambda tmp: frame.to_csv(tmp, index=False))
    else:
        atomic_write(
            path, lambda tmp: pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), tmp, compression="zstd")
        )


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
            raise DataError(
                "signal_coverage",
                f"tracks use (run_id, signal_group) {missing[:3]} that the signal timeline does not describe",
                source="corpus",
            )

    def save(self, directory: str | os.PathLike, fmt: str = "parquet") -> Path:
        """Write ``tracks.<fmt>``, ``signals.<fmt>``, ``drivers.parquet`` (simulated corpora) and
        ``meta.json`` into ``directory``, each atomically, then ``manifest.json`` with their SHA-256.

        :func:`load_corpus` checks the manifest, so a save that dies half-way over an earlier corpus
        (new tracks beside the old signal timeline) is refused, not read as one corpus.
        """
        if fmt not in ("parquet", "csv"):
            raise ValueError(f"The 'fmt' parameter of Corpus.save must be 'parquet' or 'csv'. Got {fmt!r} instead.")
        directory = Path(directory)
        written = [directory / f"tracks.{fmt}", directory / f"signals.{fmt}", directory / "meta.json"]
        save_tracks(self.tracks, written[0])
        save_signals(self.signals, written[1])
        if self.drivers is not None:
            table = pa.Table.from_pandas(self.drivers.reset_index(), preserve_index=False)
            written.append(directory / "drivers.parquet")
            atomic_write(written[-1], lambda tmp: pq.write_table(table, tmp, compression="zstd"))
        atomic_write(written[2], lambda tmp: Path(tmp).write_text(json.dumps(self.meta, indent=2)))
        manifest = {path.name: sha256_file(path) for path in written}
        atomic_write(directory / MANIFEST, lambda tmp: Path(tmp).write_text(json.dumps(manifest, indent=2)))
        return directory


#: The file of a corpus directory that lists the SHA-256 of every other file, written last by :meth:`Corpus.save`.
MANIFEST = "manifest.json"


def sha256_file(path: Path) -> str:
    """The SHA-256 of a file's bytes (hex), read in blocks."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _check_manifest(directory: Path) -> None:
    path = directory / MANIFEST
    if not path.is_file():
        return  # a corpus assembled by hand: nothing to check against
    manifest = _read_json(path)
    if not (isinstance(manifest, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in manifest.items())):
        raise DataError(
            "unreadable", "the manifest is not a mapping of file names to SHA-256 digests", source=str(path)
        )
    for name, digest in manifest.items():
        member = directory / Path(name).name
        if not member.is_file() or sha256_file(member) != digest:
            raise DataError(
                "unreadable",
                f"{name} does not match the manifest (a save that did not finish, or a file "
                "changed by hand); save the corpus again",
                source=str(directory),
            )


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DataError("unreadable", f"not valid JSON: {one_line(exc, _QUOTE_LIMIT)}", source=str(path)) from exc


def _find(directory: Path, stem: str) -> Path:
    for suffix in (".parquet", ".csv"):
        if (directory / f"{stem}{suffix}").is_file():
            return directory / f"{stem}{suffix}"
    raise DataError("unreadable", f"no {stem}.parquet or {stem}.csv in the corpus directory", source=str(directory))


def load_corpus(directory: str | os.PathLike) -> Corpus:
    """Load a corpus directory (tracks, signals, optional meta.json and drivers), validating each file
    and, where the directory has one, the manifest :meth:`Corpus.save` wrote."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DataError("unreadable", "not a corpus directory", source=str(directory))
    _check_manifest(directory)
    tracks, report = load_tracks(_find(directory, "tracks"))
    signals = load_signals(_find(directory, "signals"))
    meta_path = directory / "meta.json"
    meta = _read_json(meta_path) if meta_path.is_file() else {}
    if not isinstance(meta, dict):
        raise DataError("unreadable", "meta.json must hold a JSON object", source=str(meta_path))
    drivers_path = directory / "drivers.parquet"
    drivers = None
    if drivers_path.is_file():
        try:
            drivers = pq.read_table(drivers_path).to_pandas().set_index("trip_id")
        except (pa.ArrowException, OSError, KeyError) as exc:
            raise DataError(
                "unreadable", f"cannot read the drivers table: {one_line(exc, _QUOTE_LIMIT)}", source=str(drivers_path)
            ) from exc
    return Corpus(tracks=tracks, signals=signals, meta=meta, report=report, drivers=drivers)
