"""PartitionWriter on encode threads: same bytes as the serial writer, ordered, bounded, errors surfaced."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tsfreq import io
from tsfreq.errors import OptionError
from tsfreq.io import EncodePool, PartitionWriter, close_writers, file_sha256

SCHEMA = pa.schema([
    ("scene_id", pa.string()),
    ("frame", pa.int64()),
    ("x", pa.float64()),
    ("points", pa.list_(pa.struct([("dt", pa.float64()), ("v", pa.float32())]))),
])


def table(rows: int, seed: int = 0) -> pa.Table:
    rng = np.random.default_rng(seed)
    scene = np.array([f"scene-{i // 40:04d}" for i in range(rows)], dtype=object)
    k = 3
    points = pa.ListArray.from_arrays(
        pa.array(np.arange(rows + 1, dtype=np.int32) * k),
        pa.StructArray.from_arrays([pa.array(rng.normal(size=rows * k)),
                                    pa.array(rng.normal(size=rows * k).astype(np.float32))],
                                   fields=list(SCHEMA.field("points").type.value_type)),
    )
    return pa.table({"scene_id": pa.array(scene), "frame": pa.array(np.arange(rows)),
                     "x": pa.array(rng.normal(size=rows)), "points": points}, schema=SCHEMA)


def chunked(source: pa.Table, sizes: list[int]) -> list[pa.Table]:
    out, start = [], 0
    for size in sizes:
        out.append(source.slice(start, size))
        start += size
    out.append(source.slice(start))
    return out


@pytest.fixture
def small_groups(monkeypatch: pytest.MonkeyPatch) -> int:
    """Row groups of 500 rows, so a few thousand rows make many groups (the writer reads this at init)."""
    monkeypatch.setitem(io.PARQUET_OPTIONS, "row_group_size", 500)
    return 500


def write(path: Path, parts: list[pa.Table], pool: EncodePool) -> str:
    writer = PartitionWriter(path, SCHEMA, pool=pool)
    for part in parts:
        writer.write(part)
    writer.close()
    return file_sha256(path)


CHUNKINGS = {
    "whole": [],
    "ones-then-rest": [1, 1, 1, 7],
    "ragged": [499, 2, 1000, 37, 1501, 0, 250],
    "exact-groups": [500, 500, 1000],
}


def test_threaded_bytes_equal_serial_for_chunkings_and_threads(tmp_path: Path, small_groups: int) -> None:
    source = table(3_333)
    serial = EncodePool(0)
    reference = write(tmp_path / "reference.parquet", [source], serial)
    seen = set()
    for threads in (0, 1, 2, 4):
        pool = EncodePool(threads, max_pending=1 if threads == 1 else None)
        try:
            for name, sizes in CHUNKINGS.items():
                path = tmp_path / f"t{threads}-{name}.parquet"
                seen.add(write(path, chunked(source, sizes), pool))
                meta = pq.ParquetFile(path).metadata
                assert [meta.row_group(g).num_rows for g in range(meta.num_row_groups)] == [500] * 6 + [333]
        finally:
            pool.shutdown()
    assert seen == {reference}
    assert pq.read_table(tmp_path / "reference.parquet").equals(source)


def test_real_row_group_size_same_bytes(tmp_path: Path) -> None:
    """With the shipped options (16,384-row groups), threads and chunking leave the bytes as they are."""
    source = table(40_000, seed=3)
    serial, threaded = EncodePool(0), EncodePool(2)
    try:
        a = write(tmp_path / "a.parquet", chunked(source, [10_000, 10_000, 5]), serial)
        b = write(tmp_path / "b.parquet", chunked(source, [16_384, 1, 3_000]), threaded)
    finally:
        threaded.shutdown()
    assert a == b
    assert pq.ParquetFile(tmp_path / "b.parquet").metadata.num_row_groups == 3


def test_many_writers_interleaved_share_a_pool(tmp_path: Path, small_groups: int) -> None:
    """As a build writes: every partition receives a chunk in turn; each file keeps its own order."""
    sources = [table(2_100 + 300 * i, seed=i) for i in range(6)]
    expected = [write(tmp_path / f"serial-{i}.parquet", [s], EncodePool(0)) for i, s in enumerate(sources)]
    pool = EncodePool(2, max_pending=2)
    try:
        writers = [PartitionWriter(tmp_path / f"par-{i}.parquet", SCHEMA, pool=pool) for i in range(len(sources))]
        for start in range(0, 4_000, 333):
            for writer, source in zip(writers, sources, strict=True):
                if start < source.num_rows:
                    writer.write(source.slice(start, 333))
        close_writers(writers)
    finally:
        pool.shutdown()
    assert [file_sha256(tmp_path / f"par-{i}.parquet") for i in range(len(sources))] == expected
    assert [w.rows for w in writers] == [s.num_rows for s in sources]


def test_pool_bounds_pending_jobs() -> None:
    """However many threads, no more than max_pending jobs are queued or running at once."""
    pool = EncodePool(4, max_pending=2)
    lock, state = threading.Lock(), {"now": 0, "most": 0}

    def job() -> None:
        with lock:
            state["now"] += 1
            state["most"] = max(state["most"], state["now"])
        time.sleep(0.005)
        with lock:
            state["now"] -= 1

    try:
        futures = [pool.submit(job) for _ in range(20)]
        for future in futures:
            future.result()
    finally:
        pool.shutdown()
    assert 1 <= state["most"] <= 2


def test_encode_error_raised_at_next_write(tmp_path: Path, small_groups: int) -> None:
    pool = EncodePool(2)
    try:
        writer = PartitionWriter(tmp_path / "bad.parquet", SCHEMA, pool=pool)
        wrong = pa.table({"other": pa.array(np.arange(600))})  # fills a row group; fails in the encode thread
        writer.write(wrong)
        with pytest.raises(ValueError, match="schema"):
            writer.write(table(10))
        with pytest.raises(ValueError, match="earlier row group failed"):
            writer.write(table(10))
        writer.close()  # the error was raised already: close only closes the file
    finally:
        pool.shutdown()


def test_encode_error_raised_at_close_and_other_files_finish(tmp_path: Path, small_groups: int) -> None:
    pool = EncodePool(2)
    try:
        good = [PartitionWriter(tmp_path / f"good-{i}.parquet", SCHEMA, pool=pool) for i in range(3)]
        bad = PartitionWriter(tmp_path / "bad.parquet", SCHEMA, pool=pool)
        for writer in good:
            writer.write(table(1_234))
        bad.write(pa.table({"other": pa.array(np.arange(10))}))  # fails only in the final flush
        with pytest.raises(ValueError, match="schema"):
            close_writers([good[0], bad, *good[1:]])
    finally:
        pool.shutdown()
    for i in range(3):
        assert pq.read_table(tmp_path / f"good-{i}.parquet").equals(table(1_234))
    with pytest.raises(ValueError, match="after close"):
        good[0].write(table(1))


def test_serial_pool_raises_in_the_call(tmp_path: Path, small_groups: int) -> None:
    writer = PartitionWriter(tmp_path / "bad.parquet", SCHEMA, pool=EncodePool(0))
    writer.write(pa.table({"other": pa.array(np.arange(600))}))  # encoded at once; error kept for the next call
    with pytest.raises(ValueError, match="schema"):
        writer.close()


def test_encode_threads_from_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(io.ENCODE_THREADS_ENV, "3")
    assert io.default_encode_threads() == 3
    monkeypatch.setenv(io.ENCODE_THREADS_ENV, "0")
    assert io.default_encode_threads() == 0
    monkeypatch.delenv(io.ENCODE_THREADS_ENV)
    assert io.default_encode_threads() == 0  # serial unless asked: threads were not faster where measured
    for bad in ("-1", "two"):
        monkeypatch.setenv(io.ENCODE_THREADS_ENV, bad)
        with pytest.raises(OptionError, match=io.ENCODE_THREADS_ENV):
            io.default_encode_threads()


def test_build_bytes_do_not_depend_on_encode_threads(
    pave_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A whole build (two contracts, three frequencies) gives the same files serially and on threads."""
    from tsfreq.manifests.builder import BuildOptions, build_manifests
    from tsfreq.manifests.layout import MANIFEST_FILE

    files: list[dict[str, str]] = []
    for threads in (0, 2):
        pool = EncodePool(threads, max_pending=2)
        monkeypatch.setattr(io, "_DEFAULT_POOL", pool)
        out = tmp_path / f"t{threads}"
        try:
            build_manifests(BuildOptions("pave", [2.0, 6.0, 10.0], out, root=pave_root,
                                         models=["e2edriver", "autovla"], chunk_frames=64))
        finally:
            pool.shutdown()
        found = {str(p.relative_to(out)): file_sha256(p) for p in sorted(out.rglob("*.parquet"))}
        assert sum(p.endswith(MANIFEST_FILE) for p in found) == 8
        files.append(found)
    assert files[0] == files[1]
