"""One named test per class of bad file the loaders once mishandled: each now gets its documented DataError."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.conftest import synthetic_tracks
from tlprob.data import load_signals, load_tracks
from tlprob.errors import DataError


def _parquet(path, table: pd.DataFrame, **override: pa.Array):
    arrays = {c: override.get(c, pa.array(table[c].to_numpy(), from_pandas=True)) for c in table.columns}
    arrays |= {c: a for c, a in override.items() if c not in arrays}
    pq.write_table(pa.table(arrays), path)
    return path


def _refused(path, rule: str, loader=load_tracks) -> DataError:
    with pytest.raises(DataError) as info:
        loader(path)
    assert info.value.rule == rule, str(info.value)
    assert "\n" not in str(info.value)
    return info.value


def test_list_column_with_an_exact_duplicate_row(tmp_path):
    table = synthetic_tracks(n_trips=1, steps=30)
    table = pd.concat([table, table.iloc[[3]]], ignore_index=True)
    notes = pa.array([[x] for x in table["d"]], type=pa.list_(pa.float64()))  # the duplicate row repeats its list too
    tracks, report = load_tracks(_parquet(tmp_path / "extra.parquet", table, notes=notes))  # an extra column is carried
    assert report.dropped == {"exact duplicate row": 1} and "notes" in tracks
    err = _refused(
        _parquet(tmp_path / "known.parquet", table, d=pa.array([[x] for x in table["d"]])), "unsupported_type"
    )
    assert err.column == "d"
    struct = pa.array([{"x": x} for x in table["v"]], type=pa.struct([("x", pa.float64())]))
    _refused(_parquet(tmp_path / "struct.parquet", table, v=struct), "unsupported_type")


def test_all_null_signal_group_means_absent(tmp_path):
    table = synthetic_tracks(n_trips=2, steps=30)
    tracks, _ = load_tracks(_parquet(tmp_path / "t.parquet", table, signal_group=pa.nulls(len(table), pa.string())))
    assert set(tracks["signal_group"]) == {"main"}


def test_float16_signal_group_reads_as_labels(tmp_path):
    table = synthetic_tracks(n_trips=2, steps=30)
    tracks, _ = load_tracks(
        _parquet(tmp_path / "t.parquet", table, signal_group=pa.array(np.full(len(table), 3, np.float16)))
    )
    assert set(tracks["signal_group"]) == {"3.0"}


def test_trip_id_beyond_int64_is_out_of_range(tmp_path):
    table = synthetic_tracks(n_trips=2, steps=30)
    ids = table["trip_id"].to_numpy(np.uint64)
    ids[ids == ids.max()] = np.uint64(2**63 + 7)
    err = _refused(_parquet(tmp_path / "t.parquet", table, trip_id=pa.array(ids)), "out_of_range")
    assert err.column == "trip_id" and "9223372036854775815" in err.detail


@pytest.mark.parametrize("where", ["leading", "trailing"])
@pytest.mark.parametrize("n", [1, 3000])
def test_csv_line_with_more_fields_than_the_header(tmp_path, where, n):
    path = tmp_path / "t.csv"
    synthetic_tracks(n_trips=2, steps=30).to_csv(path, index=False)
    lines = path.read_text().splitlines()
    width = len(lines[0].split(","))
    extra = ",".join(["7"] * n)
    lines[5] = f"{extra},{lines[5]}" if where == "leading" else f"{lines[5]},{extra}"
    path.write_text("\n".join(lines) + "\n")
    err = _refused(path, "field_count")
    assert err.line == 6 and err.row == 4
    assert err.detail == f"a line has {width + n} fields where the header has {width}"


def test_csv_parse_errors_are_one_line(tmp_path):
    path = tmp_path / "t.csv"
    path.write_bytes(b"trip_id,time\n1,\xff\xfe\n")
    err = _refused(path, "unreadable")
    assert err.detail.startswith("cannot parse as csv")


def test_duplicated_csv_column_is_refused_even_when_the_copy_agrees(tmp_path):
    path = tmp_path / "t.csv"
    table = synthetic_tracks(n_trips=1, steps=30)
    pd.concat([table, table[["d"]]], axis=1).to_csv(path, index=False)
    err = _refused(path, "duplicate_column")
    assert err.column == "d"


def test_distance_stored_as_bool_is_refused(tmp_path):
    table = synthetic_tracks(n_trips=1, steps=30)
    err = _refused(_parquet(tmp_path / "t.parquet", table, d=pa.array(table["d"].to_numpy() > 60)), "unsupported_type")
    assert err.column == "d"


def test_header_only_files_are_empty(tmp_path):
    tracks, signals = tmp_path / "tracks.csv", tmp_path / "signals.csv"
    synthetic_tracks(n_trips=1, steps=3).iloc[:0].to_csv(tracks, index=False)
    signals.write_text("run_id,signal_group,start,end,phase\n")
    _refused(tracks, "empty")
    _refused(signals, "empty", load_signals)
    tracks.write_text("")
    _refused(tracks, "unreadable")


def test_dates_and_durations_are_refused(tmp_path):
    table = synthetic_tracks(n_trips=1, steps=30)
    stamps = pa.array(table["time"].to_numpy().astype("int64").astype("datetime64[s]"))
    err = _refused(_parquet(tmp_path / "t.parquet", table, time=stamps), "unsupported_type")
    assert err.column == "time"


def test_many_extra_fields_are_refused_fast(tmp_path):
    """A line with thousands of surplus fields is refused at once, not after minutes of index building."""
    path = tmp_path / "t.csv"
    synthetic_tracks(n_trips=20, steps=200).to_csv(path, index=False)
    lines = path.read_text().splitlines()
    lines[-1] = ",".join(["1"] * 20000) + "," + lines[-1]
    path.write_text("\n".join(lines) + "\n")
    started = time.perf_counter()
    _refused(path, "field_count")
    assert time.perf_counter() - started < 10.0  # a guard against the quadratic path, not a benchmark


# --------------------------------------------------------------------------- corpus directories
def _small_corpus(seed: int):
    from tlprob.data.io import Corpus
    from tlprob.data.schema import validate_tracks
    from tlprob.data.signals import SignalTimeline

    tracks, _ = validate_tracks(synthetic_tracks(n_trips=2, steps=30, seed=seed))
    signals = SignalTimeline.from_frame(
        pd.DataFrame({"run_id": 1, "signal_group": "E", "start": [0.0], "end": [100.0], "phase": ["R"]})
    )
    return Corpus(tracks=tracks, signals=signals, meta={"seed": seed})


def test_a_save_that_dies_half_way_over_a_corpus_is_refused(tmp_path, monkeypatch):
    import tlprob.data.io as io
    from tlprob.data import load_corpus

    _small_corpus(0).save(tmp_path)
    assert load_corpus(tmp_path).meta == {"seed": 0}

    def crash(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(io, "save_signals", crash)
    with pytest.raises(KeyboardInterrupt):
        _small_corpus(1).save(tmp_path)  # new tracks written, then killed before the signals
    err = _refused(tmp_path, "unreadable", load_corpus)
    assert "tracks.parquet does not match the manifest" in err.detail


def test_malformed_meta_json_and_empty_corpora(tmp_path):
    from tlprob.data import load_corpus

    _small_corpus(0).save(tmp_path)
    (tmp_path / "manifest.json").unlink()
    (tmp_path / "meta.json").write_text("{not json")
    _refused(tmp_path, "unreadable", load_corpus)
    (tmp_path / "meta.json").write_text("[1, 2]")
    _refused(tmp_path, "unreadable", load_corpus)
    (tmp_path / "meta.json").write_text("{}")
    pq.write_table(pq.read_table(tmp_path / "tracks.parquet").slice(0, 0), tmp_path / "tracks.parquet")
    _refused(tmp_path, "empty", load_corpus)
    _refused(tmp_path / "nowhere", "unreadable", load_corpus)
