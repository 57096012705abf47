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
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa

from tsfreq.lazy import lazy_module

if TYPE_CHECKING:
    import pyarrow.parquet as pq
else:  # imported on first use (start-up time of commands that never need it)
    pq = lazy_module("pyarrow.parquet")

# Chosen by benchmarks/bench_codec.py (docs/benchmarks.md, "Parquet codec and parallel encode"):
# on manifests, dropped tables, timeline and poses of nuScenes at 85 scenes, zstd level 1 without
# dictionary encoding gave files 18 % smaller than zstd 3 with dictionaries and encoded faster;
# without dictionaries, levels 3-9 gained only 0.7-3.1 % for 1.5-2.8x the encode time. The codec
# changes file bytes (and so file sha256s), never a content hash, which is over logical values.
PARQUET_OPTIONS: dict[str, Any] = {
    "compression": "zstd",
    "compression_level": 1,
    "use_dictionary": False,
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


NAME_MAX_DEFAULT = 255
"""The longest file name most file systems take (bytes), where ``pathconf`` cannot say."""
_RANDOM_PART = 8
"""Characters :mod:`tempfile` adds to a temporary name."""


def name_max(folder: Path | str) -> int:
    """The longest file name (in bytes) the file system of ``folder`` allows."""
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return NAME_MAX_DEFAULT


def temp_prefix(folder: Path | str, name: str, suffix: str = "", lead: str = ".") -> str:
    """``f"{lead}{name}."`` shortened so that prefix, random part and ``suffix`` fit the file system's limit.

    A legal final name of 240 characters must not make its temporary name illegal: the
    name is cut (on a character boundary, by UTF-8 bytes) to leave room for the rest.
    """
    room = name_max(folder) - len(lead.encode()) - 1 - _RANDOM_PART - len(suffix.encode())
    encoded = name.encode()
    if len(encoded) > room:
        name = encoded[:max(room, 1)].decode(errors="ignore") or "t"
    return f"{lead}{name}."


def temp_file(folder: Path, name: str) -> tuple[int, str]:
    """A temporary file beside ``folder / name`` with the umask's mode (mkstemp makes it 0600)."""
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(folder, name, ".tmp"), suffix=".tmp", dir=folder)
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


ENCODE_THREADS_ENV = "TSFREQ_ENCODE_THREADS"
"""Environment variable: threads that encode partitions' row groups (0: in the caller, serially)."""


def default_encode_threads() -> int:
    """``$TSFREQ_ENCODE_THREADS`` if set, else 0: serial encoding.

    Serial is the default because threads were not shown to make builds faster
    (benchmarks/bench_codec.py on a loaded 2-core VM): a build's partitions mostly fit in
    one row group, so their encoding happens at close, which the builder calls one writer
    at a time; with :func:`close_writers` the encode phase alone took 0.66-1.16x the serial
    time (three runs) and whole builds 0.92-1.15x (four runs), within the noise. The threaded path
    gives the same bytes; set the variable to try it on a machine with more free cores.
    """
    value = os.environ.get(ENCODE_THREADS_ENV, "").strip()
    if not value:
        return 0
    try:
        threads = int(value)
    except ValueError:
        threads = -1
    if threads < 0:
        from tsfreq.errors import OptionError

        raise OptionError(f"${ENCODE_THREADS_ENV}={value!r}: expected a whole number >= 0 (0: encode serially)")
    return threads


class EncodePool:
    """Threads shared by :class:`PartitionWriter` s, so that different partitions encode at once.

    pyarrow releases the GIL while it encodes and compresses a row group, so row groups of
    different files proceed in parallel (and beside the build's own computation). Each
    writer keeps at most one job in flight, which keeps its row groups strictly in order;
    at most ``max_pending`` row groups are queued or encoding across all writers (the
    submitting thread waits for a free slot), which bounds the memory they hold. With
    ``threads=0`` every job runs at once in the caller: the serial writer.
    """

    def __init__(self, threads: int, max_pending: int | None = None) -> None:
        self.threads = threads
        self.max_pending = max_pending if max_pending is not None else max(1, 2 * threads)
        self._executor = (ThreadPoolExecutor(threads, thread_name_prefix="tsfreq-encode") if threads > 0
                          else None)
        self._slots = threading.BoundedSemaphore(self.max_pending)

    def submit(self, job: Callable[[], None]) -> Future[None]:
        """Run ``job`` on a pool thread (or now, with no threads); its error surfaces through the future."""
        future: Future[None]
        if self._executor is None:
            future = Future()
            try:
                job()
            except BaseException as exc:  # handed to the caller through the future, as a thread would
                future.set_exception(exc)
            else:
                future.set_result(None)
            return future
        self._slots.acquire()
        try:
            future = self._executor.submit(job)
        except BaseException:
            self._slots.release()
            raise
        future.add_done_callback(lambda _: self._slots.release())
        return future

    def shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True)


_DEFAULT_POOL: EncodePool | None = None
_DEFAULT_POOL_LOCK = threading.Lock()


def default_encode_pool() -> EncodePool:
    """The process-wide pool (:func:`default_encode_threads` threads), made on first use."""
    global _DEFAULT_POOL
    with _DEFAULT_POOL_LOCK:
        if _DEFAULT_POOL is None:
            _DEFAULT_POOL = EncodePool(default_encode_threads())
        return _DEFAULT_POOL


def _forget_pool_in_child() -> None:  # a forked child has none of the parent's threads
    global _DEFAULT_POOL
    _DEFAULT_POOL = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool_in_child)


class PartitionWriter:
    """Streams tables into one Parquet file with :data:`PARQUET_OPTIONS`, in call order.

    Used inside a staging folder (the folder, not the file, is published atomically), so
    a build of any size holds only one chunk of rows (plus at most one row group) in
    memory at a time. Rows are written in row groups of exactly ``row_group_size`` (the
    last one shorter), whatever the sizes of the written tables, so the file's bytes do
    not depend on how a build was chunked.

    Full row groups are encoded on ``pool`` (default :func:`default_encode_pool`), one at a
    time per writer and in order, so the bytes do not depend on the number of threads
    either. An encoding error is raised by the next :meth:`write` or by :meth:`close`;
    :meth:`close` waits until the file is complete (use :func:`close_writers` to finish
    many files at once).
    """

    def __init__(self, path: Path, schema: pa.Schema, pool: EncodePool | None = None) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        options = {k: v for k, v in PARQUET_OPTIONS.items() if k != "row_group_size"}
        self.path = path
        self.rows = 0
        self._group = int(PARQUET_OPTIONS["row_group_size"])
        self._pending: list[pa.Table] = []
        self._pending_rows = 0
        self._pool = pool if pool is not None else default_encode_pool()
        self._future: Future[None] | None = None
        self._failed = False
        self._closing = False
        self._closed = False
        self._writer = pq.ParquetWriter(path, schema, **options)

    def write(self, table: pa.Table) -> None:
        if self._closing:
            raise ValueError(f"{self.path}: write after close")
        if self._failed:
            raise ValueError(f"{self.path}: an earlier row group failed to encode; the file is incomplete")
        self._collect()
        if not table.num_rows:
            return
        self._pending.append(table)
        self._pending_rows += table.num_rows
        self.rows += table.num_rows
        if self._pending_rows >= self._group:
            self._flush(final=False)

    def _collect(self) -> None:
        """Wait for this writer's job in flight; raise its error (once)."""
        future, self._future = self._future, None
        if future is None:
            return
        try:
            future.result()
        except BaseException:
            self._failed = True
            raise

    def _flush(self, final: bool) -> None:
        """Hand the complete row groups (all rows, if ``final``) to the pool, after the previous job."""
        buffered = pa.concat_tables(self._pending) if self._pending else None
        rows = buffered.num_rows if buffered is not None else 0
        cut = rows if final else (rows // self._group) * self._group
        head = buffered.slice(0, cut) if buffered is not None and cut else None
        if buffered is not None:
            rest = buffered.slice(cut)
            self._pending, self._pending_rows = ([rest] if rest.num_rows else []), rest.num_rows
        writer, group = self._writer, self._group

        def job() -> None:
            if final:
                try:
                    if head is not None:
                        writer.write_table(head, row_group_size=group)
                finally:
                    writer.close()
            elif head is not None:
                writer.write_table(head, row_group_size=group)

        if head is not None or final:
            self._collect()
            self._future = self._pool.submit(job)

    def start_close(self) -> None:
        """Begin writing the last rows and the footer, without waiting (:meth:`finish_close` waits)."""
        if self._closing:
            return
        self._closing = True
        try:
            self._collect()
        except BaseException:
            self._writer.close()
            raise
        if self._failed:  # an error already raised by write(): close the file, write nothing more
            self._writer.close()
            return
        self._flush(final=True)

    def finish_close(self) -> None:
        """Wait until the file is complete; raise an encoding error not yet raised."""
        try:
            self._collect()
        finally:
            self._closed = True

    def close(self) -> None:
        try:
            self.start_close()
        finally:
            self.finish_close()


def close_writers(writers: Iterable[PartitionWriter]) -> None:
    """Close ``writers`` with their last row groups encoded in parallel; wait for all of them.

    Every file is closed, even when one fails; the first error is raised afterwards.
    """
    writers = list(writers)
    first: BaseException | None = None
    for writer in writers:
        try:
            writer.start_close()
        except BaseException as exc:
            first = first or exc
    for writer in writers:
        try:
            writer.finish_close()
        except BaseException as exc:
            first = first or exc
    if first is not None:
        raise first


def pid_alive(pid: int) -> bool:
    """Whether a process with this id runs on this host (a lock holder that died leaves a stale lock)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """An exclusive advisory lock beside ``path`` (``.<name>.lock``), held for the block.

    ``flock`` locks die with their process, so a killed writer never leaves a stale lock; the
    small lock file itself stays (it holds nothing). Where ``fcntl`` is missing (Windows) the
    block runs unlocked.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on Linux/macOS
        yield
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.with_name(f".{path.name}.lock"), os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0),
                 file_mode())
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def sized_sha256(data: bytes) -> dict[str, int | str]:
    """``{"bytes": n, "sha256": hex}`` of bytes already in memory (a file read for parsing anyway)."""
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks (outputs and records: the hash their readers check)."""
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
        old = dst.with_name(f"{temp_prefix(dst.parent, dst.name, f'old-{os.getpid()}')}old-{os.getpid()}")
        os.replace(dst, old)
    os.replace(src, dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


OUTPUT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.ENAMETOOLONG, errno.EISDIR,
                           errno.ENOTDIR, errno.EACCES, errno.EPERM, errno.EEXIST, errno.EFBIG})
"""OS errors that mean "this output cannot be written there": each is a named OutputError."""


def describe_os_error(exc: OSError) -> str:
    """A short reason for an OS error, in words (also for pyarrow errors that carry it in the text)."""
    return _describe(exc)


def _describe(exc: OSError) -> str:
    reasons = {
        errno.ENOSPC: "no space left on the device",
        errno.EDQUOT: "disk quota exceeded",
        errno.EROFS: "the file system is read-only",
        errno.EACCES: "permission denied",
        errno.EPERM: "operation not permitted",
        errno.ENOTDIR: "a path component is a file, not a folder",
        errno.EEXIST: "a file is in the way",
        errno.ENAMETOOLONG: "a file name is longer than the file system allows",
        errno.EISDIR: "is a folder, not a file",
        errno.EFBIG: "the file is larger than the file system allows",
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
