"""Deterministic, atomic file output.

Every file tsfreq writes goes to a temporary name in the destination folder and is
renamed into place only when complete, so an interrupted or failed run never leaves a
partial file behind. Parquet is written with fixed options so that the same table gives
the same bytes on every run with the same library versions. Temporary files and folders
get the modes the process umask gives ordinary files (0644 / 0755 by default), not the
0600 / 0700 of :mod:`tempfile`, since they are renamed into place as the final output.
:func:`output_errors` turns a failed file-system operation (disk full, read-only, not a
folder, permission denied) into one named :class:`~tsfreq.errors.OutputError`.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

PARQUET_OPTIONS: dict[str, Any] = {
    "compression": "zstd",
    "compression_level": 3,
    "use_dictionary": True,
    "write_statistics": True,
    "row_group_size": 16_384,
    "data_page_version": "2.0",
    "version": "2.6",
}


def current_umask() -> int:
    """The process umask (read by setting and restoring it; there is no getter)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode a plain ``open(path, "w")`` would give a new file: 0o666 less the umask."""
    return 0o666 & ~current_umask()


def dir_mode() -> int:
    """The mode ``mkdir`` would give a new folder: 0o777 less the umask."""
    return 0o777 & ~current_umask()


def temp_file(folder: Path, name: str) -> tuple[int, str]:
    """A temporary file beside ``folder / name`` with the umask's mode (mkstemp makes it 0600)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder)
    os.fchmod(fd, file_mode())
    return fd, tmp


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_file(path.parent, path.name)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def canonical_json(value: Any) -> bytes:
    """JSON with sorted keys and a fixed layout, so equal values give equal bytes."""
    return (json.dumps(value, sort_keys=True, indent=2, ensure_ascii=False, allow_nan=False) + "\n").encode()


def atomic_write_json(path: Path, value: Any) -> None:
    atomic_write_bytes(path, canonical_json(value))


def write_parquet(path: Path, table: pa.Table) -> None:
    """Write ``table`` to ``path`` deterministically and atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_file(path.parent, path.name)
    os.close(fd)
    try:
        pq.write_table(table, tmp, **PARQUET_OPTIONS)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


class PartitionWriter:
    """Streams tables into one Parquet file with :data:`PARQUET_OPTIONS`, in call order.

    Used inside a staging folder (the folder, not the file, is published atomically), so
    a build of any size holds only one chunk of rows (plus at most one row group) in
    memory at a time. Rows are written in row groups of exactly ``row_group_size`` (the
    last one shorter), whatever the sizes of the written tables, so the file's bytes do
    not depend on how a build was chunked.
    """

    def __init__(self, path: Path, schema: pa.Schema) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        options = {k: v for k, v in PARQUET_OPTIONS.items() if k != "row_group_size"}
        self.path = path
        self.rows = 0
        self._group = int(PARQUET_OPTIONS["row_group_size"])
        self._pending: list[pa.Table] = []
        self._pending_rows = 0
        self._writer = pq.ParquetWriter(path, schema, **options)

    def write(self, table: pa.Table) -> None:
        if not table.num_rows:
            return
        self._pending.append(table)
        self._pending_rows += table.num_rows
        self.rows += table.num_rows
        if self._pending_rows >= self._group:
            self._flush(final=False)

    def _flush(self, final: bool) -> None:
        if not self._pending_rows:
            return
        buffered = pa.concat_tables(self._pending)
        full = (buffered.num_rows // self._group) * self._group
        cut = buffered.num_rows if final else full
        if cut:
            self._writer.write_table(buffered.slice(0, cut), row_group_size=self._group)
        rest = buffered.slice(cut)
        self._pending, self._pending_rows = ([rest] if rest.num_rows else []), rest.num_rows

    def close(self) -> None:
        try:
            self._flush(final=True)
        finally:
            self._writer.close()


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def staging_dir(final_parent: Path, prefix: str = ".tsfreq-staging-") -> Iterator[Path]:
    """A scratch folder beside the final output, removed whatever happens."""
    final_parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=final_parent))
    os.chmod(tmp, dir_mode())
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def replace_dir(src: Path, dst: Path) -> None:
    """Move the finished folder ``src`` to ``dst``, replacing any earlier ``dst``."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if dst.exists():
        old = dst.with_name(f".{dst.name}.old-{os.getpid()}")
        os.replace(dst, old)
    os.replace(src, dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _describe(exc: OSError) -> str:
    reasons = {
        errno.ENOSPC: "no space left on the device",
        errno.EDQUOT: "disk quota exceeded",
        errno.EROFS: "the file system is read-only",
        errno.EACCES: "permission denied",
        errno.EPERM: "operation not permitted",
        errno.ENOTDIR: "a path component is a file, not a folder",
        errno.EEXIST: "a file is in the way",
    }
    if exc.errno in reasons:
        return reasons[exc.errno]
    text = str(exc).lower()  # pyarrow's I/O errors carry the reason in the text, not in errno
    for code, phrase in ((errno.ENOSPC, "no space left"), (errno.EROFS, "read-only"), (errno.EACCES, "permission")):
        if phrase in text:
            return reasons[code]
    return exc.strerror or (str(exc).splitlines() or [type(exc).__name__])[0]


@contextlib.contextmanager
def output_errors(out: Path, what: str = "writing") -> Iterator[None]:
    """Turn an OSError raised inside into one :class:`OutputError` line naming the path.

    Raised errors of tsfreq's own types pass through unchanged.
    """
    from tsfreq.errors import OutputError

    try:
        yield
    except OSError as exc:
        where = exc.filename or out
        raise OutputError(f"{where}: {_describe(exc)} while {what} {out}; nothing of the previous "
                          "build was changed") from None
