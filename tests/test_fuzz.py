"""Fuzzing the loaders: every mutated tracks or signals file gives a documented DataError or a canonical table.

Hypothesis builds files from the example tables (``examples/``, a synthetic trip) and mutates them: cell
values (types, NaN/inf, huge and negative numbers, unicode), columns (shuffled, duplicated, extra, missing,
renamed), units (km/h, mph, feet, ms), rows (duplicated, truncated file, extra or missing fields), encodings
(BOM, CRLF) and, for parquet, odd Arrow types (float16, uint64 beyond int64, lists, structs, binary,
dictionaries, all-null columns, timestamps, decimals). Each file must load within ``FUZZ_BUDGET_S`` seconds.

``FUZZ_EXAMPLES`` (default 150 per format and loader) sets the number of files; a long run::

    FUZZ_EXAMPLES=2500 .venv/bin/python -m pytest -p no:xdist -q tests/test_fuzz.py
"""

from __future__ import annotations

import decimal
import io
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import synthetic_tracks
from tlprob.data import load_signals, load_tracks
from tlprob.data.schema import BOUNDS, TRACK_COLUMNS
from tlprob.errors import RULES, DataError

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "150"))
BUDGET_S = float(os.environ.get("FUZZ_BUDGET_S", "2.0"))
_EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "examples"


def _tracks_base() -> pd.DataFrame:
    table = synthetic_tracks(n_trips=3, steps=40)
    table["fv_id"] = np.where(table["fv_present"], 55, -1)
    table["d_true"] = table["d"]
    return pd.concat([table, pd.read_csv(_EXAMPLES_DIR / "trip.csv").iloc[:60]], ignore_index=True)


BASES = {"tracks": _tracks_base(), "signals": pd.read_csv(_EXAMPLES_DIR / "signals.csv")}
LOADERS = {"tracks": load_tracks, "signals": load_signals}

_JUNK_TEXT = st.one_of(
    st.text(max_size=8),
    st.sampled_from(
        [
            "",
            "nan",
            "NaN",
            "inf",
            "-inf",
            "1e999",
            "-1e308",
            "G",
            "y",
            "NO_DATA",
            "-0",
            "true",
            "False",
            "0x1F",
            "1,5",
            "١٢",
            "½",
            "None",
            "null",
            "<NA>",
            "9" * 30,
            "-9223372036854775809",
            "\x00",
            '"',
            "1e-400",
            " 3 ",
            "3.0.1",
        ]
    ),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**20), 10**20).map(str),
)


# --------------------------------------------------------------------------- mutations of the table
@st.composite
def mutated_tables(draw, kind: str) -> pd.DataFrame:
    table = BASES[kind].copy()
    columns = list(table.columns)
    for _ in range(draw(st.integers(0, 4))):
        op = draw(
            st.sampled_from(
                [
                    "cell",
                    "drop_col",
                    "dup_col",
                    "extra_col",
                    "shuffle_cols",
                    "rename",
                    "scale",
                    "negate",
                    "drop_rows",
                    "dup_rows",
                    "swap_rows",
                    "column_text",
                    "empty",
                ]
            )
        )
        col = draw(st.sampled_from(columns))
        if col not in table.columns and op not in ("extra_col", "shuffle_cols", "drop_rows", "dup_rows", "empty"):
            continue
        if list(table.columns).count(col) > 1 and op in ("scale", "negate", "column_text", "rename"):
            continue
        if op == "cell" and len(table):
            table = table.astype(object)
            table.iloc[draw(st.integers(0, len(table) - 1)), list(table.columns).index(col)] = draw(_JUNK_TEXT)
        elif op == "drop_col":
            table = table.drop(columns=[col])
        elif op == "dup_col":
            dup = table[[col]].copy()
            if draw(st.booleans()):
                dup[col] = "garbage"
            table = pd.concat([table, dup], axis=1)
        elif op == "extra_col":
            table[draw(st.sampled_from(["extra", "Unnamed: 0", "", "é", "d_true", "a_true", "0"]))] = draw(_JUNK_TEXT)
        elif op == "shuffle_cols":
            table = table[list(draw(st.permutations(list(table.columns))))]
        elif op == "rename":
            table = table.rename(columns={col: draw(st.sampled_from([col.upper(), f" {col} ", f"{col}\u200b", "x"]))})
        elif op in ("scale", "negate"):
            x = pd.to_numeric(table[col], errors="coerce")
            factor = draw(st.sampled_from([3.6, 1 / 3.6, 2.237, 3.281, 1000.0, 1e-3])) if op == "scale" else -1.0
            table[col] = x * factor
        elif op == "drop_rows" and len(table):
            table = table.iloc[draw(st.integers(0, len(table))) :]
        elif op == "dup_rows" and len(table):
            i = draw(st.integers(0, len(table) - 1))
            table = pd.concat([table, table.iloc[[i] * draw(st.integers(1, 3))]], ignore_index=True)
        elif op == "swap_rows" and len(table) > 1:
            order = np.arange(len(table))
            i, j = draw(st.integers(0, len(table) - 1)), draw(st.integers(0, len(table) - 1))
            order[[i, j]] = order[[j, i]]
            table = table.iloc[order]
        elif op == "column_text":
            table[col] = draw(_JUNK_TEXT)
        elif op == "empty":
            table = table.iloc[:0]
    return table.reset_index(drop=True)


# --------------------------------------------------------------------------- CSV files
@st.composite
def csv_files(draw, kind: str) -> bytes:
    table = draw(mutated_tables(kind))
    text = table.to_csv(index=False)
    lines = text.splitlines()
    for _ in range(draw(st.integers(0, 2))):
        op = draw(
            st.sampled_from(
                ["extra_fields", "missing_fields", "truncate", "blank_line", "quote", "bom", "crlf", "unicode", "nul"]
            )
        )
        if op in ("extra_fields", "missing_fields", "blank_line", "quote") and len(lines) > 1:
            i = draw(st.integers(1, len(lines) - 1))
            if op == "extra_fields":
                n = draw(st.sampled_from([1, 2, 50, 3000]))
                extra = ",".join(["7"] * n)
                lines[i] = f"{extra},{lines[i]}" if draw(st.booleans()) else f"{lines[i]},{extra}"
            elif op == "missing_fields":
                lines[i] = lines[i].rsplit(",", draw(st.integers(1, 3)))[0]
            elif op == "blank_line":
                lines.insert(i, "")
            else:
                lines[i] = '"' + lines[i]
        elif op == "truncate":
            cut = "\n".join(lines)
            lines = cut[: draw(st.integers(len(cut) // 2, len(cut)))].split("\n")
        elif op == "bom":
            lines[0] = "\ufeff" + lines[0]
        elif op == "unicode":
            lines[0] = lines[0].replace("d", "\u0501", 1)
        elif op == "nul":
            lines[-1] = lines[-1] + "\x00"
    sep = "\r\n" if draw(st.booleans()) else "\n"
    return sep.join(lines).encode("utf-8", errors="surrogatepass") if lines else b""


# --------------------------------------------------------------------------- parquet files
def _odd_array(draw, values: pd.Series) -> pa.Array:
    """The column as one of the Arrow types a user's tool might write."""
    numeric = pd.to_numeric(values.astype(object), errors="coerce").to_numpy(np.float64)
    n = len(values)
    choice = draw(
        st.sampled_from(
            [
                "float16",
                "float32",
                "uint64",
                "uint64_huge",
                "int8",
                "int64",
                "bool",
                "string",
                "large_string",
                "dictionary",
                "binary",
                "list",
                "struct",
                "null",
                "timestamp",
                "decimal",
                "date",
                "duration",
                "keep",
            ]
        )
    )
    finite = np.nan_to_num(numeric, nan=0.0, posinf=0.0, neginf=0.0)
    if choice == "float16":
        return pa.array(numeric.astype(np.float16))
    if choice == "float32":
        return pa.array(numeric.astype(np.float32))
    if choice in ("uint64", "uint64_huge"):
        x = np.abs(finite).astype(np.uint64)
        if choice == "uint64_huge" and n:
            x[draw(st.integers(0, n - 1))] = np.uint64(2**63 + 5)
        return pa.array(x)
    if choice == "int8":
        return pa.array(np.clip(finite, -128, 127).astype(np.int8))
    if choice == "int64":
        return pa.array(np.clip(finite, -(2**62), 2**62).astype(np.int64))
    if choice == "bool":
        return pa.array(finite != 0)
    if choice in ("string", "large_string"):
        return pa.array(values.astype(str).to_numpy(), type=pa.string() if choice == "string" else pa.large_string())
    if choice == "dictionary":
        return pa.array(values.astype(str).to_numpy()).dictionary_encode()
    if choice == "binary":
        return pa.array([str(x).encode() for x in values], type=pa.binary())
    if choice == "list":
        return pa.array([[float(x)] for x in finite], type=pa.list_(pa.float64()))
    if choice == "struct":
        return pa.array([{"value": float(x)} for x in finite], type=pa.struct([("value", pa.float64())]))
    if choice == "null":
        return pa.nulls(n)
    if choice == "timestamp":
        return pa.array(np.clip(finite, -1e9, 1e9).astype("int64").astype("datetime64[s]"))
    if choice == "decimal":
        return pa.array([decimal.Decimal(f"{x:.3f}") for x in np.clip(finite, -1e6, 1e6)], type=pa.decimal128(12, 3))
    if choice == "date":
        return pa.array(np.clip(finite, 0, 1e5).astype("int64").astype("datetime64[D]"))
    if choice == "duration":
        return pa.array(np.clip(finite, -1e9, 1e9).astype("int64").astype("timedelta64[s]"))
    return pa.array(values.to_numpy(), from_pandas=True)


@st.composite
def parquet_files(draw, kind: str) -> bytes:
    table = draw(mutated_tables(kind))
    table.columns = [str(c) for c in table.columns]
    table = table.loc[:, ~table.columns.duplicated()]  # parquet cannot hold two columns of one name
    odd = set(draw(st.lists(st.sampled_from(list(table.columns)), max_size=3))) if len(table.columns) else set()
    arrays = {}
    for col in table.columns:
        raw = table[col]
        try:
            with np.errstate(all="ignore"):
                arrays[col] = _odd_array(draw, raw) if col in odd else pa.array(raw.to_numpy(), from_pandas=True)
        except (pa.ArrowException, ValueError, TypeError, OverflowError):
            arrays[col] = pa.array([str(x) for x in raw], type=pa.string())
    buf = io.BytesIO()
    pq.write_table(pa.table(arrays) if arrays else pa.table({}), buf)
    data = buf.getvalue()
    if draw(st.integers(0, 9)) == 9:  # a truncated download
        data = data[: draw(st.integers(len(data) // 2, len(data) - 1))]
    return data


# --------------------------------------------------------------------------- the property
def _check_canonical_tracks(tracks: pd.DataFrame, rows_kept: int) -> None:
    assert len(tracks) == rows_kept
    for c in TRACK_COLUMNS:
        if c.required:
            assert c.name in tracks
    assert tracks["trip_id"].dtype == np.int64 and tracks["tl_phase"].dtype == np.int8
    for name in ("time", "d", "v"):
        assert tracks[name].dtype == np.float64 and np.isfinite(tracks[name]).all(), name
    tod = tracks["tod"]  # empty or absent: unknown, never infinite
    assert tod.dtype == np.float64 and not np.isinf(tod).any()
    for name, (lo, hi) in BOUNDS.items():
        if name in tracks:
            x = tracks[name].to_numpy()
            assert ((x >= lo) & (x <= hi) | np.isnan(x)).all(), name
    assert tracks.groupby("trip_id")["time"].apply(lambda t: t.is_monotonic_increasing and t.is_unique).all()


def _load(kind: str, data: bytes, suffix: str, tmp_path_factory) -> None:
    path = tmp_path_factory.mktemp("fuzz") / f"{kind}{suffix}"
    path.write_bytes(data)
    started = time.perf_counter()
    try:
        loaded = LOADERS[kind](path)
    except DataError as err:
        assert err.rule in RULES
        assert "\n" not in str(err) and "\r" not in str(err), repr(str(err))
        assert str(err).endswith(f"[rule: {err.rule}]")
    else:
        if kind == "tracks":
            _check_canonical_tracks(*loaded[:1], loaded[1].rows_kept)
        else:
            for key in loaded.keys:
                phase, _ = loaded.state_at(*key, np.array([0.0, 1e3]))
                assert phase.dtype == np.int8
    elapsed = time.perf_counter() - started
    assert elapsed < BUDGET_S, f"{path.name} ({len(data)} B) took {elapsed:.1f} s"


_SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture],
)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
@pytest.mark.parametrize("kind", ["tracks", "signals"])
def test_fuzzed_files_give_data_error_or_canonical_table(kind, suffix, tmp_path_factory):
    files = csv_files if suffix == ".csv" else parquet_files

    @_SETTINGS
    @given(files(kind))
    def check(data):
        _load(kind, data, suffix, tmp_path_factory)

    check()
