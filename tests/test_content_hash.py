"""The content hash (v2) is computed a block of rows at a time and does not depend on storage.

A build hashes each finished partition from its Parquet file, streaming blocks of
HASH_BLOCK_ROWS rows, so memory does not grow with the partition; the hash of the
in-memory table must be the same whatever row groups or chunks the data came in.
Outputs written with the older whole-column hash (v1) are named as such, never
reported as tampered.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tsfreq.errors import InputError
from tsfreq.hashing import HASH_BLOCK_ROWS, HASH_VERSION, content_hash, content_hash_parquet
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.manifests.verify import verify_hashes


def _table(rows: int) -> pa.Table:
    rng = np.random.default_rng(rows)
    values = rng.normal(size=rows)
    values[::11] = np.nan
    return pa.table({
        "i": pa.array(np.arange(rows), pa.int64()),
        "f": pa.array(values, mask=np.arange(rows) % 13 == 0),
        "s": pa.array([None if i % 7 == 0 else f"scene-{i % 97}" for i in range(rows)]),
        "l": pa.array([None if i % 5 == 0 else [float(i)] * (i % 4) for i in range(rows)], pa.list_(pa.float64())),
        "st": pa.array([{"a": i, "b": str(i)} for i in range(rows)]),
        "b": pa.array([i % 3 == 0 for i in range(rows)]),
    })


@pytest.mark.parametrize("rows", [0, 1, HASH_BLOCK_ROWS - 1, HASH_BLOCK_ROWS, 2 * HASH_BLOCK_ROWS + 17])
def test_the_hash_of_a_file_is_the_hash_of_its_table_whatever_its_row_groups(tmp_path: Path, rows: int) -> None:
    table = _table(rows)
    expected = content_hash(table)
    for group in (1_000, 7_777, HASH_BLOCK_ROWS, 100_000):
        pq.write_table(table, tmp_path / "t.parquet", row_group_size=group)
        assert content_hash_parquet(tmp_path / "t.parquet") == expected, group
    pieces = [table.slice(0, rows // 3), table.slice(rows // 3)]
    assert content_hash(pa.concat_tables(pieces)) == expected  # chunked in memory: the same


def test_the_hash_sees_a_changed_value_row_order_and_schema() -> None:
    table = _table(HASH_BLOCK_ROWS + 5)
    base = content_hash(table)
    changed = table.set_column(0, "i", pa.array(np.r_[np.arange(HASH_BLOCK_ROWS + 4), 0], pa.int64()))
    assert content_hash(changed) != base
    assert content_hash(table.take(np.r_[1, 0, np.arange(2, table.num_rows)])) != base
    assert content_hash(table.rename_columns(["j", "f", "s", "l", "st", "b"])) != base
    assert content_hash(table.slice(0, table.num_rows - 1)) != base


def test_outputs_of_the_older_hash_are_named_as_such(tmp_path: Path) -> None:
    out = tmp_path / "out"
    build_manifests(BuildOptions("pave", [2.0], out, models=["autovla"]))
    sidecar = out / "dataset=pave/model=autovla/split=train/hz=2/_manifest.json"
    record = json.loads(sidecar.read_text())
    assert record["content_hash_version"] == HASH_VERSION
    record.pop("content_hash_version")
    sidecar.write_text(json.dumps(record))
    failures = verify_hashes(out).failures
    assert any("content-hash v1, this tsfreq computes v2" in f for f in failures), failures

    folder = out / "timeline/dataset=pave"
    index = json.loads((folder / "index.json").read_text())
    assert index["content_hash_version"] == HASH_VERSION
    index.pop("content_hash_version")
    (folder / "index.json").write_text(json.dumps(index))
    with pytest.raises(InputError, match="content hashes are v1, this tsfreq computes v2; index the inputs again"):
        build_manifests(BuildOptions("pave", [2.0], tmp_path / "m", models=["autovla"], timeline=folder))
    report = build_manifests(BuildOptions("pave", [2.0], out, models=["autovla"]))  # OUT's own: re-indexed
    assert any("re-indexing: content hashes v1" in n for n in report.notes), report.notes
    assert verify_hashes(out).ok


def _edge_table() -> pa.Table:
    """Every kind of value the hash canonicalises: NaN payloads and signs, nulls, narrow types, lists."""
    nan_bits = np.array([0x7FF8000000000001, 0xFFF8000000000000, 0x7FF4000000000000], dtype=np.uint64)
    f64 = np.r_[1.5, -0.0, nan_bits.view(np.float64), np.inf, 2.0, -3.5]
    n = len(f64)
    return pa.table({
        "f64": pa.array(f64),
        "f64_nulls": pa.array(f64, mask=np.arange(n) % 3 == 0),
        "f32": pa.array(np.r_[1.5, np.nan, -2.0, 0.25, np.nan, 1e30, 3.0, 4.0].astype(np.float32)),
        "i8": pa.array(np.arange(n, dtype=np.int8), mask=np.arange(n) % 2 == 0),
        "i32": pa.array(np.arange(n, dtype=np.int32) * -7),
        "u64": pa.array(np.arange(n, dtype=np.uint64) * (1 << 40)),
        "ts": pa.array(np.arange(n).astype("datetime64[us]")),
        "lists": pa.array([[1.0, float("nan")], None, [], [2.0], [3.0, 4.0, 5.0], None, [6.0], [float("nan")]]),
        "s": pa.array(["a", None, "", "bc", "d", "e", None, "fgh"]),
    })


def test_the_v2_hash_of_edge_values_is_pinned() -> None:
    """Digests computed by the first v2 implementation: a faster walk must not change one bit.

    (The walk skips fill_null and copies where there are no nulls, NaNs or narrow types.)
    """
    table = _edge_table()
    whole = "a69c342ab7ddccedefab5cb4304244405b054aa1cc3dc8133a34d41a679e3888"
    assert content_hash(table) == whole
    assert content_hash(pa.concat_tables([table.slice(0, 3), table.slice(3)])) == whole
    assert content_hash(table.slice(2, 5)) == "dde5763d9f7051a5e8aa7dd51fb7f819965eb7b330bb280d8c6d5decaa1d2aa1"


def _more_edge_table() -> pa.Table:
    """The walk's fast paths (no nulls, no NaN, wide and narrow types) and the other kinds it accepts."""
    n = 6
    return pa.table({
        "f64": pa.array(np.linspace(-1.5, 2.5, n)),
        "f32": pa.array(np.linspace(0.25, 3.0, n).astype(np.float32)),
        "f16": pa.array(np.linspace(0.5, 2.0, n).astype(np.float16)),
        "u8": pa.array(np.arange(n, dtype=np.uint8) * 40),
        "i64_big": pa.array(np.array([2**62, -(2**62), 0, 1, -1, 2**40], dtype=np.int64)),
        "lists": pa.array([[1.0], [2.0, 3.0], [], [4.0], [5.0, 6.0, 7.0], [8.0]]),
        "nested": pa.array([[[1, 2]], [[3], []], [], [[4]], [[5, 6, 7]], [[8], [9]]], pa.list_(pa.list_(pa.int32()))),
        "large_list": pa.array([[1], [2, 3], [], [4], [5], [6]], pa.large_list(pa.int16())),
        "fixed": pa.array([[1.0, 2.0]] * n, pa.list_(pa.float64(), 2)),
        "s": pa.array(["a", "bb", "", "ccc", "d", "ee"]),
        "large_s": pa.array(["x", None, "yz", "", "w", "v"], pa.large_string()),
        "bin": pa.array([b"\x00", b"\xff\x01", b"", None, b"ab", b"c"], pa.binary()),
        "flag": pa.array([True, False, None, True, True, False]),
        "flag_full": pa.array([True, False, False, True, True, False]),
        "struct": pa.array([{"a": 1, "b": "x"}, None, {"a": None, "b": "y"}, {"a": 4, "b": None}, {"a": 5, "b": "z"},
                            {"a": 6, "b": "w"}], pa.struct([("a", pa.int32()), ("b", pa.string())])),
        "dict": pa.array(["p", "q", "p", None, "r", "q"]).dictionary_encode(),
        "nothing": pa.nulls(n),
        "duration": pa.array(np.arange(n) * 1000, pa.duration("ms")),
    })


def test_the_v2_hash_of_fast_path_and_other_kinds_is_pinned() -> None:
    """Digests computed by the first v2 implementation, for columns without nulls or NaN (where the
    walk now skips its copies) and for every other kind of column it accepts."""
    table = _more_edge_table()
    whole = "5d2ac60ea20230e6d4d4344d17c24cb6fbe96d21a821a86801b86963d46e9d9e"
    assert content_hash(table) == whole
    assert content_hash(pa.concat_tables([table.slice(0, 2), table.slice(2)])) == whole
    assert content_hash(table.slice(1, 3)) == "a183eb1cf0b50fd87b388ccd5eb36a8e0a14647b066ea95bc132178c903e56ee"
