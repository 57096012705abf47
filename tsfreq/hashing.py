"""Content hashes of Arrow tables that do not depend on how the table was stored.

A Parquet file's bytes depend on the writer (version, page sizes, compression), so the
file sha256 alone cannot say whether two manifests *mean* the same thing. The content
hash walks the logical values instead: the schema as text, the row count, and for every
column its validity and values in a canonical little-endian layout (list lengths rather
than offsets, values under nulls zeroed, NaN canonicalised), recursing into lists and
structs. Equal logical tables give equal hashes whatever wrote them.

Version 2 walks the rows in fixed logical blocks of :data:`HASH_BLOCK_ROWS` (every column
of block 0, then every column of block 1, ...), so a Parquet file of any size is hashed
one block at a time in bounded memory; the blocks are row ranges, not the file's row
groups, so the hash still does not depend on how the file was written.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from tsfreq.lazy import lazy_module

if TYPE_CHECKING:
    import pyarrow.compute as pc
else:  # imported on first use (start-up time of commands that never need it)
    pc = lazy_module("pyarrow.compute")

HASH_VERSION = 2
HASH_BLOCK_ROWS = 16_384  # rows per hashed block (a logical unit, independent of row groups)


def type_signature(kind: pa.DataType) -> str:
    """A type's text without container field names (Parquet renames list items)."""
    if pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind):
        return f"list<{type_signature(kind.value_type)}>"
    if pa.types.is_struct(kind):
        return "struct<" + ",".join(f"{f.name}:{type_signature(f.type)}" for f in kind) + ">"
    if pa.types.is_dictionary(kind):
        return type_signature(kind.value_type)
    if pa.types.is_large_string(kind):
        return "string"
    return str(kind)


def _update_validity(digest: Any, array: pa.Array) -> None:
    if array.null_count:
        valid = array.is_valid().to_numpy(zero_copy_only=False)
        digest.update(b"V" + np.packbits(valid).tobytes())
    else:
        digest.update(b"A")


def _update_array(digest: Any, array: pa.Array) -> None:
    kind = array.type
    digest.update(type_signature(kind).encode())
    _update_validity(digest, array)
    if pa.types.is_dictionary(kind):
        _update_array(digest, array.cast(kind.value_type))
    elif pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind):
        lengths = pc.list_value_length(array)
        digest.update(_int64_bytes(pc.fill_null(lengths, 0) if lengths.null_count else lengths))
        _update_array(digest, array.flatten())
    elif pa.types.is_struct(kind):
        for child in array.flatten():
            _update_array(digest, child)
    elif pa.types.is_string(kind) or pa.types.is_large_string(kind) or pa.types.is_binary(kind):
        filled = array.cast(pa.large_binary())
        if filled.null_count:
            filled = pc.fill_null(filled, b"")
        offset_buf, data_buf = filled.buffers()[1], filled.buffers()[2]
        offsets = np.frombuffer(offset_buf, dtype="<i8")[filled.offset : filled.offset + len(filled) + 1]
        digest.update((offsets - offsets[0]).astype("<i8").tobytes() if len(offsets) else b"")
        if data_buf is not None and len(offsets):
            digest.update(memoryview(data_buf)[offsets[0] : offsets[-1]])
    elif pa.types.is_boolean(kind):
        digest.update(np.packbits(pc.fill_null(array, False).to_numpy(zero_copy_only=False)).tobytes())
    elif pa.types.is_floating(kind):
        if array.null_count:
            array = pc.fill_null(array, 0.0)
        values = array.to_numpy(zero_copy_only=False).astype("<f8", copy=False)
        nan = np.isnan(values)
        if nan.any():  # one canonical NaN
            values = np.where(nan, np.nan, values)
        digest.update(_contiguous(values))
    elif pa.types.is_integer(kind) or pa.types.is_temporal(kind):
        digest.update(_int64_bytes(array))
    elif pa.types.is_null(kind):
        digest.update(len(array).to_bytes(8, "little"))
    else:
        raise TypeError(f"content_hash: unsupported column type {kind}")


def _int64_bytes(array: pa.Array) -> memoryview:
    """An integer or temporal array as little-endian int64 values, nulls as 0 (no copy where it is one)."""
    if array.type != pa.int64():
        array = array.cast(pa.int64())
    if array.null_count:
        array = pc.fill_null(array, 0)
    return _contiguous(array.to_numpy(zero_copy_only=False).astype("<i8", copy=False))


def _contiguous(values: np.ndarray) -> memoryview:
    """The bytes of a 1-d array, as a view where it is contiguous (what the digest reads)."""
    return memoryview(np.ascontiguousarray(values).data).cast("B")


def _header(digest: Any, schema: pa.Schema, num_rows: int) -> None:
    digest.update(f"tsfreq-content-hash-v{HASH_VERSION}\n".encode())
    for field in schema:
        digest.update(f"{field.name}:{type_signature(field.type)}\n".encode())
    digest.update(num_rows.to_bytes(8, "little"))


def _update_block(digest: Any, block: pa.Table | pa.RecordBatch) -> None:
    for column in block.columns:
        if isinstance(column, pa.ChunkedArray):
            if column.num_chunks == 0:
                column = pa.chunked_array([pa.array([], column.type)])
            column = column.combine_chunks() if column.num_chunks != 1 else column.chunk(0)
        _update_array(digest, column)


def content_hash(table: pa.Table) -> str:
    """sha256 over the logical contents of ``table`` (schema, rows, values)."""
    digest = hashlib.sha256()
    _header(digest, table.schema, table.num_rows)
    for start in range(0, table.num_rows, HASH_BLOCK_ROWS):
        _update_block(digest, table.slice(start, HASH_BLOCK_ROWS))
    return digest.hexdigest()


def _blocks(batches: Iterator[pa.RecordBatch], schema: pa.Schema) -> Iterator[pa.Table]:
    """Re-cut a stream of record batches into tables of exactly HASH_BLOCK_ROWS rows (the last shorter)."""
    pending: list[pa.RecordBatch] = []
    rows = 0
    for batch in batches:
        pending.append(batch)
        rows += batch.num_rows
        while rows >= HASH_BLOCK_ROWS:
            buffered = pa.Table.from_batches(pending, schema)
            yield buffered.slice(0, HASH_BLOCK_ROWS)
            rest = buffered.slice(HASH_BLOCK_ROWS)
            pending, rows = rest.to_batches(), rest.num_rows
    if rows:
        yield pa.Table.from_batches(pending, schema)


def content_hash_parquet(path: str | Path) -> str:
    """:func:`content_hash` of a Parquet file, read one block of rows at a time (bounded memory)."""
    import pyarrow.parquet as pq

    parquet = pq.ParquetFile(path)
    schema = parquet.schema_arrow
    digest = hashlib.sha256()
    _header(digest, schema, parquet.metadata.num_rows)
    for block in _blocks(parquet.iter_batches(batch_size=HASH_BLOCK_ROWS, use_threads=False), schema):
        _update_block(digest, block)
    return digest.hexdigest()
