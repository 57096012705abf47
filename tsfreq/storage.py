"""Storage URLs: manifest folders, timelines, releases, results and WOD-E2E shards behind fsspec.

Anywhere a command takes OUT (or a results file, a bundle, a partition, a WOD-E2E root) it
also takes a URL: ``s3://bucket/out``, ``gs://bucket/out``, ``memory://bucket/out`` (one
process only, for tests), or ``file:///abs/path`` (the same as the plain path). fsspec is
imported only when a URL is used; it is in the ``scale`` extra, and ``s3://``/``gs://`` need
``s3fs``/``gcsfs`` besides. See docs/storage.md for where URLs are accepted and what a crash
leaves behind.

How the rest of tsfreq stays unchanged:

* **Reading** a remote OUT (stats, query, plot, release, ManifestDataset) mirrors the
  files ``release.json`` names into a cache folder under ``TSFREQ_CACHE_DIR``
  (:func:`readable_out`, :func:`readable_partition`). Each file is keyed by its URL and the
  sha256 the release (or the sidecar) records: a cached copy with the right digest is
  reused, anything else is downloaded and its digest checked before it is used.
  ``verify`` downloads every file afresh (:func:`verified_copy`): it is the check.
* **Writing** to a remote OUT (``index``, ``build-manifest``) runs the normal local build
  in a work folder that holds what the build reads from OUT (release.json, every
  partition sidecar, the timeline folders), then uploads what changed through a journal
  (:func:`remote_out`): every new file goes under a staging prefix first; one small
  journal object then commits the intent; the files are copied into place, data files
  before sidecars, removals next, ``release.json`` last; journal and staging prefix go.
  A crash before the journal leaves the remote OUT as it was (plus a staging prefix the
  next writer deletes); a crash after it is rolled forward by the next ``index``,
  ``build-manifest`` or ``verify`` on the URL, from the staged copies. Object stores have
  no locks: a lock object (:data:`LOCK_NAME`) refuses a second writer that starts while
  one is running, but two writers starting in the same instant are not detected.
* **Dataset roots**: WOD-E2E shards are read with byte-range requests
  (:class:`RangeFile`), at indexing time (record headers, sequentially, in windows of at
  least :data:`REMOTE_READAHEAD` bytes) and at training time (exactly the JPEG ranges of
  the frames used, :class:`RemoteFrameSource`). nuScenes and PAVE roots must be local.

``pathlib.Path("s3://bucket/key")`` collapses the two slashes (``s3:/bucket/key``), and the
CLI's options are Paths: :func:`location` recognises that form again, so a URL survives
being passed around as a Path. A local folder whose first component ends in ``:``
(``s3:/...``) is taken for a URL only when no such local folder exists.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import socket
import tempfile
import time
import uuid
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tsfreq import faults
from tsfreq.errors import InjectedFault, InputError, OutputError, StorageError
from tsfreq.io import file_sha256, pid_alive, temp_prefix
from tsfreq.paths import check_out_rel
from tsfreq.records import ReleaseRecord, SidecarRecord, load_json, parse_record

_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*)://(.*)$")
_COLLAPSED = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*):(?:/(?!/)(.*))?$")
LOCAL_SCHEMES = ("file", "local")

LOCK_NAME = ".tsfreq-remote-lock.json"
"""The lock object of a remote OUT while a command writes to it."""
JOURNAL_NAME = ".tsfreq-upload.json"
"""Written once every new file is staged: the commit of an upload (see the module docstring)."""
UPLOAD_PREFIX = ".tsfreq-upload-"
"""Staging prefix of one upload: ``OUT/.tsfreq-upload-<token>/<relative path>``."""
REMOTE_READAHEAD = 256 * 1024
"""Smallest read window for a remote shard at indexing time: one request costs milliseconds."""
FAULT_ENV = faults.FAULT_ENV  # the one fault-injection hook (tsfreq.faults): steps "staged", "copied"
"""Tests only: the upload step at which :func:`remote_out` raises (``staged``, ``copied``)."""
RELEASE_FILE = "release.json"
SIDECAR_FILE = "_manifest.json"
MANIFEST_FILE = "manifest.parquet"
DROPPED_FILE = "_dropped.parquet"
_PARTITION = re.compile(r"^dataset=[^/]+/model=[^/]+/split=[^/]+/hz=[^/]+$")




# --------------------------------------------------------------------------- URLs


def _fsspec() -> Any:
    """fsspec, imported on first use (a ModuleNotFoundError names the ``scale`` extra via the CLI)."""
    import fsspec

    return fsspec


def location(value: Path | str) -> Path | str:
    """A local Path, or a URL string for a remote location (``file://`` maps to a local Path).

    Accepts the form ``Path`` leaves of a URL (``memory:/bucket/x``) as well as the URL.
    """
    text = os.fspath(value)
    match = _URL.match(text)
    if match is None:
        collapsed = _COLLAPSED.match(text)
        if collapsed is not None and not Path(text.split("/", 1)[0]).exists():
            match = _URL.match(f"{collapsed.group(1)}://{collapsed.group(2) or ''}")
    if match is None:
        return Path(value)
    scheme, rest = match.group(1).lower(), match.group(2)
    if scheme in LOCAL_SCHEMES:
        return Path(rest if rest.startswith("/") else "/" + rest)
    return f"{scheme}://{rest}"


def is_url(value: Path | str | None) -> bool:
    """True for a remote location (any ``scheme://`` other than ``file://``, or its Path form)."""
    return value is not None and isinstance(location(value), str)


def url_join(url: str, *parts: str) -> str:
    """``url`` with relative ``parts`` appended, one slash between each."""
    return "/".join([url.rstrip("/"), *(p.strip("/") for p in parts if p)])


def filesystem(url: str | Path) -> tuple[Any, str]:
    """The fsspec filesystem of ``url`` and the path inside it (a StorageError for a bad URL)."""
    text = location(url)
    if not isinstance(text, str):
        raise StorageError(f"{url}: not a URL")
    scheme, _, rest = text.partition("://")
    fsspec = _fsspec()
    from fsspec.registry import known_implementations

    if scheme not in known_implementations and scheme not in fsspec.available_protocols():
        raise StorageError(f"{text}: unknown storage protocol {scheme!r} "
                           "(s3://, gs://, memory://, file:// and the other fsspec protocols are accepted)")
    if not rest.strip("/"):
        raise StorageError(f"{text}: no bucket or path after {scheme}://")
    try:
        fs, path = fsspec.core.url_to_fs(text)
    except ImportError as exc:
        package = {"s3": "s3fs", "s3a": "s3fs", "gs": "gcsfs", "gcs": "gcsfs"}.get(scheme, "the fsspec backend")
        raise StorageError(f"{text}: {scheme}:// needs {package} (pip install {package}): {exc}") from None
    except Exception as exc:  # a backend's own failure (dir:// without its target, a bad option): named
        raise StorageError(f"{text}: cannot open the storage ({type(exc).__name__}: {exc})") from None
    return fs, str(path).rstrip("/") or "/"


@contextlib.contextmanager
def storage_errors(url: str, what: str) -> Iterator[None]:
    """OSError / fsspec failures while talking to ``url`` as one named StorageError."""
    try:
        yield
    except (StorageError, InjectedFault):
        raise
    except FileNotFoundError as exc:
        raise StorageError(f"{url}: {what}: not found ({exc})") from None
    except (OSError, ValueError) as exc:
        raise StorageError(f"{url}: {what} failed ({type(exc).__name__}: {exc})") from None


def read_bytes(url: str | Path) -> bytes:
    """The whole object at ``url``."""
    fs, path = filesystem(url)
    with storage_errors(str(location(url)), "reading"):
        data: bytes = fs.cat_file(path)
    return data


def write_bytes(url: str | Path, data: bytes) -> None:
    """Write one object (a single PUT: readers see the old or the new object, never a part)."""
    fs, path = filesystem(url)
    with storage_errors(str(location(url)), "writing"):
        parent = path.rsplit("/", 1)[0]
        if parent:
            fs.makedirs(parent, exist_ok=True)
        fs.pipe_file(path, data)


def exists(url: str | Path) -> bool:
    fs, path = filesystem(url)
    with storage_errors(str(location(url)), "listing"):
        return bool(fs.exists(path))


def cache_root() -> Path:
    """Where remote copies are kept: ``$TSFREQ_CACHE_DIR/remote`` (default ``~/.cache/tsfreq/remote``)."""
    base = os.environ.get("TSFREQ_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "tsfreq")
    return Path(base) / "remote"


def _cache_folder(url: str) -> Path:
    return cache_root() / hashlib.sha256(url.rstrip("/").encode()).hexdigest()[:24]


# --------------------------------------------------------------------------- byte ranges


class RangeFile:
    """A remote file read by byte ranges (``cat_file(start, end)``), for :class:`tsfreq.tfrecord.ShardFile`."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.fs, self.path = filesystem(url)
        with storage_errors(url, "opening a shard"):
            info = self.fs.info(self.path)
        if info.get("type") != "file":
            raise InputError(f"{url}: not a file ({info.get('type')})")
        self.size = int(info["size"])

    def pread(self, n: int, pos: int) -> bytes:
        """Up to ``n`` bytes at ``pos`` (like ``os.pread``)."""
        end = min(pos + n, self.size)
        if end <= pos:
            return b""
        with storage_errors(self.url, f"reading bytes {pos}-{end}"):
            data: bytes = self.fs.cat_file(self.path, start=pos, end=end)
        return data


def find_files(url: str, pattern: str) -> list[tuple[str, str]]:
    """``(relative path, URL)`` of every file under ``url`` whose name matches ``pattern`` (hidden parts skipped)."""
    import fnmatch

    fs, root = filesystem(url)
    with storage_errors(url, "listing"):
        if not fs.isdir(root):
            raise InputError(f"{url}: not a folder (expected WOD-E2E *.tfrecord* shards)")
        found = fs.find(root, detail=True)
    base = root.rstrip("/") + "/"
    scheme = url.split("://", 1)[0]
    out = []
    for path, info in found.items():
        rel = str(path)[len(base):] if str(path).startswith(base) else str(path).lstrip("/")
        if info.get("type") != "file" or any(part.startswith(".") for part in rel.split("/")):
            continue
        if fnmatch.fnmatch(rel.rsplit("/", 1)[-1], pattern):
            out.append((rel, url_join(url, rel) if scheme else path))
    return sorted(out)


class RemoteFrameSource:
    """JPEG bytes for a CAMERA struct under a remote dataset root: the byte range only, or the whole file.

    Stands in for :class:`tsfreq.training.data.frames.FrameSource` (same ``read`` and
    ``bytes_read``); a WOD-E2E frame costs one ranged request of exactly its JPEG's bytes.
    """

    def __init__(self, root: str) -> None:
        self.root = root
        self.bytes_read = 0
        self.reads = 0
        self._fs: Any = None
        self._path = ""

    def __getstate__(self) -> dict[str, Any]:
        return {"root": self.root, "bytes_read": 0, "reads": 0, "_fs": None, "_path": ""}

    def _filesystem(self) -> tuple[Any, str]:
        if self._fs is None:
            self._fs, self._path = filesystem(self.root)
        return self._fs, self._path

    def read(self, camera: Any) -> bytes:
        """The JPEG bytes of ``camera`` (OSError/ValueError with the reason otherwise, as FrameSource)."""
        uri = str(camera.uri)
        if not uri or uri.startswith("/") or "\\" in uri or "\0" in uri or ".." in uri.split("/"):
            raise ValueError(f"uri {uri!r} is not a path inside the dataset root")
        fs, root = self._filesystem()
        path = f"{root.rstrip('/')}/{uri}"
        if camera.byte_offset is None:
            data: bytes = fs.cat_file(path)
        else:
            offset, length = int(camera.byte_offset), camera.byte_length
            if length is None or length <= 0 or offset < 0:
                raise ValueError(f"invalid byte range (offset {offset}, length {length})")
            data = fs.cat_file(path, start=offset, end=offset + int(length))
            if len(data) != int(length):
                raise ValueError(f"short read: {len(data)} of {length} bytes at offset {offset} "
                                 "(file too short for the range)")
        self.bytes_read += len(data)
        self.reads += 1
        return data

    def close(self) -> None:
        """Nothing is held open (each read is one request)."""


# --------------------------------------------------------------------------- reading a remote OUT


def _download(fs: Any, path: str, dest: Path) -> None:
    """``path`` into ``dest`` through a temp name of this process, so concurrent readers never see a part."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    tail = f"{os.getpid()}.{uuid.uuid4().hex[:8]}.part"
    part = dest.with_name(temp_prefix(dest.parent, dest.name, tail) + tail)
    try:
        fs.get_file(path, str(part))
        os.replace(part, dest)
    finally:
        with contextlib.suppress(FileNotFoundError):
            part.unlink()


def _write_local(path: Path, data: bytes) -> None:
    """``data`` at ``path`` through a temp name of this process (readers in other processes see old or new)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tail = f"{os.getpid()}.{uuid.uuid4().hex[:8]}.part"
    temp = path.with_name(temp_prefix(path.parent, path.name, tail) + tail)
    temp.write_bytes(data)
    os.replace(temp, path)


def _write_state(path: Path, state: dict[str, str]) -> None:
    _write_local(path, json.dumps(state, sort_keys=True).encode())


def _release_files(release: dict[str, Any]) -> dict[str, str]:
    """Relative path -> sha256 of every file ``release.json`` names."""
    files: dict[str, str] = {}
    for entry in release.get("partitions", []):
        if isinstance(entry, dict) and isinstance(entry.get("path"), str):
            for name, digest in (entry.get("files") or {}).items():
                files[f"{entry['path']}/{name}"] = str(digest)
    for name, meta in (release.get("datasets") or {}).items():
        for file, digest in ((meta or {}).get("files") or {}).items():
            files[f"timeline/dataset={name}/{file}"] = str(digest)
    for rel in files:  # each becomes a path in the local mirror: never outside it
        check_out_rel(rel, f"{RELEASE_FILE} of a remote OUT")
    return files


def _sync(fs: Any, root: str, url: str, want: dict[str, str], folder: Path) -> None:
    """Make ``folder/<rel>`` hold the bytes of every ``want`` entry, downloading only what the cache lacks."""
    state_path = folder / ".tsfreq-cache.json"
    try:
        state: dict[str, str] = load_json(state_path)
        if not isinstance(state, dict) or not all(isinstance(v, str) for v in state.values()):
            state = {}
    except InputError:  # the cache's own bookkeeping: a broken one is rebuilt, never trusted
        state = {}
    for rel, digest in sorted(want.items()):
        local = folder / rel
        if state.get(rel) == digest and local.is_file():
            continue
        with storage_errors(url_join(url, rel), "downloading"):
            _download(fs, f"{root}/{rel}", local)
        got = file_sha256(local)
        if got != digest:
            local.unlink()
            raise StorageError(f"{url_join(url, rel)}: sha256 {got[:12]} is not the {digest[:12]} release.json "
                               f"records; the remote OUT is inconsistent: run `tsfreq verify {url}`")
        state[rel] = digest
        _write_state(state_path, state)


def readable_out(out: Path | str) -> Path:
    """A local manifest folder for ``out``: ``out`` itself, or the cached mirror of a remote OUT or bundle.

    The mirror holds exactly the files the remote ``release.json`` names (each checked
    against its recorded sha256) and nothing else, so every reader of a local folder
    (DuckDB views, plots, release bundles, export) works on it unchanged.
    """
    where = location(out)
    if isinstance(where, Path):
        return where
    fs, root = filesystem(where)
    with storage_errors(where, "reading"):
        if fs.isfile(root):  # a release bundle (.tar.gz) at a URL
            folder = _cache_folder(where)
            target = folder / root.rsplit("/", 1)[-1]
            _download(fs, root, target)
            return target
        _refuse_unfinished(fs, root, where)
        if not fs.isfile(f"{root}/{RELEASE_FILE}"):
            raise InputError(f"{url_join(where, RELEASE_FILE)}: no release.json (is {where} a tsfreq manifest folder?)")
        release_bytes = fs.cat_file(f"{root}/{RELEASE_FILE}")
    release = parse_record(release_bytes, ReleaseRecord, url_join(where, RELEASE_FILE))
    folder = _cache_folder(where)
    want = _release_files(release)
    _sync(fs, root, where, want, folder)
    for path in sorted(folder.rglob("*"), reverse=True):  # files the release no longer names
        rel = path.relative_to(folder).as_posix()
        hidden = any(part.startswith(".") for part in rel.split("/"))  # the state, other processes' downloads
        if path.is_file() and rel not in want and not hidden and rel != RELEASE_FILE:
            path.unlink()
        elif path.is_dir() and not any(path.iterdir()):
            path.rmdir()
    _write_local(folder / RELEASE_FILE, release_bytes)
    return folder


def readable_partition(partition: Path | str) -> Path:
    """A local partition folder for ``partition``: itself, or a cached copy in a mirrored OUT layout.

    Copies the partition's sidecar, its ``manifest.parquet`` (checked against the sidecar's
    sha256) and the dataset's ``build.json`` (for the recorded root), at the same relative
    places under a cache folder keyed by the remote OUT's URL.
    """
    where = location(partition)
    if isinstance(where, Path):
        return where
    text = where.rstrip("/")
    if text.endswith("/" + MANIFEST_FILE):
        text = text[: -len(MANIFEST_FILE) - 1]
    parts = text.split("/")
    if len(parts) < 5 or not _PARTITION.match("/".join(parts[-4:])):
        raise InputError(f"{where}: not a partition URL (expected OUT/dataset=<d>/model=<m>/split=<s>/hz=<f>)")
    out_url, rel = "/".join(parts[:-4]), "/".join(parts[-4:])
    fs, root = filesystem(out_url)
    _refuse_unfinished(fs, root, out_url)
    folder = _cache_folder(out_url)
    with storage_errors(url_join(out_url, rel), "reading the partition"):
        sidecar_bytes = fs.cat_file(f"{root}/{rel}/{SIDECAR_FILE}")
    sidecar = parse_record(sidecar_bytes, SidecarRecord, url_join(out_url, rel, SIDECAR_FILE))
    if MANIFEST_FILE not in sidecar.get("files", {}):
        raise InputError(f"{url_join(out_url, rel, SIDECAR_FILE)}: field files: expected the sha256 of "
                         f"{MANIFEST_FILE}, got none")
    digest = str(sidecar["files"][MANIFEST_FILE])
    dataset = str(sidecar["partition"]["dataset"])
    _sync(fs, root, out_url, {f"{rel}/{MANIFEST_FILE}": digest}, folder)
    _write_local(folder / rel / SIDECAR_FILE, sidecar_bytes)
    build = f"timeline/dataset={dataset}/build.json"
    with storage_errors(url_join(out_url, build), "reading"):
        if fs.isfile(f"{root}/{build}"):
            _write_local(folder / build, fs.cat_file(f"{root}/{build}"))
    return folder / rel


@dataclass
class Downloaded:
    folder: Path
    files: int = 0
    bytes: int = 0
    notes: list[str] = field(default_factory=list)


def verified_copy(url: str, dest: Path) -> Downloaded:
    """Every file under the remote OUT ``url`` (hidden names aside) downloaded afresh into ``dest``, for verify.

    An interrupted upload is first rolled forward (reported in ``notes``). A URL naming a
    file (a release bundle) is downloaded as that one file.
    """
    fs, root = filesystem(url)
    result = Downloaded(dest)
    with storage_errors(url, "downloading for verify"):
        if fs.isfile(root):
            target = dest / root.rsplit("/", 1)[-1]
            _download(fs, root, target)
            result.folder, result.files, result.bytes = target, 1, target.stat().st_size
            return result
        if not fs.isdir(root):
            raise InputError(f"{url}: manifest folder or release bundle not found")
        if _unfinished(fs, root):  # roll forward under the lock, never beside a writer that is uploading
            with _remote_lock(fs, root, url, "verify") as lock_notes:
                result.notes += [*lock_notes, *finish_upload(fs, root, url)]
        for rel, path in _listing(fs, root).items():
            _download(fs, path, dest / rel)
            result.files += 1
            result.bytes += (dest / rel).stat().st_size
    return result


def _listing(fs: Any, root: str) -> dict[str, str]:
    """Relative path -> filesystem path of every file under ``root`` outside hidden (``.``) names."""
    base = root.rstrip("/") + "/"
    files: dict[str, str] = {}
    if not fs.isdir(root):
        return files
    for path, info in fs.find(root, detail=True).items():
        text = str(path)
        rel = text[len(base):] if text.startswith(base) else text.lstrip("/")
        if info.get("type") == "file" and not any(p.startswith(".") for p in rel.split("/")):
            files[rel] = text
    return files


# --------------------------------------------------------------------------- writing a remote OUT


def _unfinished(fs: Any, root: str) -> bool:
    """A journal or a staging prefix in the remote OUT ``root``."""
    if fs.isfile(f"{root}/{JOURNAL_NAME}"):
        return True
    return any(str(e).rstrip("/").rsplit("/", 1)[-1].startswith(UPLOAD_PREFIX) for e in fs.ls(root, detail=False))


def _refuse_unfinished(fs: Any, root: str, url: str) -> None:
    if fs.isfile(f"{root}/{JOURNAL_NAME}"):
        raise StorageError(f"{url}: an upload to it was interrupted; run `tsfreq verify {url}` "
                           "(or the build again) to complete it")


def _fault(step: str) -> None:
    faults.raise_at(step)


def _copy_order(rel: str) -> tuple[int, str]:
    """Data files before sidecars before timeline records; release.json is copied separately, last."""
    name = rel.rsplit("/", 1)[-1]
    rank = 1 if name == SIDECAR_FILE else 2 if name in ("index.json", "build.json") else 0
    return rank, rel


def _check_upload_journal(journal: object) -> None:
    """An upload journal read back must name only a hex token and relative paths of the layout."""
    where = JOURNAL_NAME + " (upload journal)"
    if not isinstance(journal, dict):
        raise InputError(f"{where}: expected a JSON object, got {type(journal).__name__}")
    token = journal.get("token")
    if not isinstance(token, str) or not re.fullmatch(r"[0-9a-f]{1,64}", token):
        raise InputError(f"{where}: field token: expected a hex string, got {token!r}; nothing was touched")
    for key in ("copy", "remove"):
        items = journal.get(key)
        if not isinstance(items, list):
            raise InputError(f"{where}: field {key}: expected a list, got {type(items).__name__}")
        for rel in items:
            check_out_rel(rel, f"{where}: field {key}")


def _apply(fs: Any, root: str, journal: dict[str, Any]) -> None:
    """Copy the staged files of ``journal`` into place, remove what it removes, release.json last, then clean up."""
    _check_upload_journal(journal)
    stage = f"{root}/{UPLOAD_PREFIX}{journal['token']}"
    copies = [str(r) for r in journal["copy"]]
    for rel in sorted((r for r in copies if r != RELEASE_FILE), key=_copy_order):
        fs.copy(f"{stage}/{rel}", f"{root}/{rel}")
        _fault("copied")
    for rel in journal["remove"]:
        if fs.exists(f"{root}/{rel}"):
            fs.rm_file(f"{root}/{rel}")
    if RELEASE_FILE in copies:
        fs.copy(f"{stage}/{RELEASE_FILE}", f"{root}/{RELEASE_FILE}")
    fs.rm_file(f"{root}/{JOURNAL_NAME}")
    if fs.exists(stage):
        fs.rm(stage, recursive=True)


def finish_upload(fs: Any, root: str, url: str) -> list[str]:
    """Roll an interrupted upload forward from its staged copies; delete stagings that never committed."""
    notes: list[str] = []
    journal_path = f"{root}/{JOURNAL_NAME}"
    if fs.isfile(journal_path):
        journal = load_json(fs.cat_file(journal_path), url_join(url, JOURNAL_NAME))
        _apply(fs, root, journal)
        notes.append(f"completed an interrupted upload to {url} ({len(journal['copy'])} file(s) copied into "
                     f"place, {len(journal['remove'])} removed; started {journal.get('started', '?')})")
    if fs.isdir(root):
        for entry in fs.ls(root, detail=False):
            name = str(entry).rstrip("/").rsplit("/", 1)[-1]
            if name.startswith(UPLOAD_PREFIX):
                fs.rm(str(entry), recursive=True)
                notes.append(f"removed {name} (an upload to {url} that stopped before it committed)")
    return notes


def _holder() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(), "token": uuid.uuid4().hex,
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


@contextlib.contextmanager
def _remote_lock(fs: Any, root: str, url: str, command: str) -> Iterator[list[str]]:
    """The best-effort lock object of a remote OUT (see the module docstring); yields notes."""
    with storage_errors(url, "taking the lock"):
        notes, path, me = _acquire(fs, root, url, command)
    try:
        yield notes
    finally:
        with contextlib.suppress(OSError, ValueError):
            if json.loads(fs.cat_file(path)).get("token") == me["token"]:
                fs.rm_file(path)


def _acquire(fs: Any, root: str, url: str, command: str) -> tuple[list[str], str, dict[str, Any]]:
    path = f"{root}/{LOCK_NAME}"
    notes: list[str] = []
    if fs.isfile(path):
        try:
            held = load_json(fs.cat_file(path), url_join(url, LOCK_NAME))
        except InputError:
            held = {}
        held = held if isinstance(held, dict) else {}
        if held.get("host") == socket.gethostname() and isinstance(held.get("pid"), int) and not pid_alive(held["pid"]):
            notes.append(f"took over the lock of {url} left by pid {held['pid']} on this host, which is gone")
        else:
            raise OutputError(f"{url}: another tsfreq command ({held.get('command', '?')}, pid {held.get('pid')} on "
                              f"{held.get('host')}, since {held.get('started')}) is writing to it; if it died, "
                              f"delete {url_join(url, LOCK_NAME)}")
    me = {**_holder(), "command": command}
    fs.makedirs(root, exist_ok=True)
    fs.pipe_file(path, json.dumps(me).encode())
    if json.loads(fs.cat_file(path)).get("token") != me["token"]:
        raise OutputError(f"{url}: another tsfreq command took the lock at the same time; try again")
    return notes, path, me


def _wanted_remote(listing: dict[str, str], timelines: Iterable[str] | None) -> list[str]:
    """What a build reads from OUT: release.json, every sidecar, the timeline folders (all, or these datasets')."""
    keep = set(timelines) if timelines is not None else None
    wanted = []
    for rel in listing:
        parts = rel.split("/")
        sidecar = parts[-1] == SIDECAR_FILE and _PARTITION.match("/".join(parts[:-1])) is not None
        timeline = (len(parts) == 3 and parts[0] == "timeline" and parts[1].startswith("dataset=")
                    and (keep is None or parts[1][len("dataset="):] in keep))
        if rel == RELEASE_FILE or sidecar or timeline:
            wanted.append(rel)
    return sorted(wanted)


@dataclass
class RemoteOut:
    """A local work folder standing for the remote OUT ``url`` (:func:`remote_out`)."""

    url: str
    folder: Path
    notes: list[str] = field(default_factory=list)
    uploaded: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)


@contextlib.contextmanager
def remote_out(url: str, command: str = "build-manifest", timelines: Iterable[str] | None = None) -> Iterator[RemoteOut]:
    """Run a local build for the remote OUT ``url`` and upload its changes (see the module docstring).

    The block writes into ``.folder`` (a local OUT holding release.json, every partition
    sidecar and the timeline folders of ``timelines``, None: every dataset's, as they are
    remotely). When it returns, the files that differ from what was mirrored are uploaded
    and the files and partition folders that went are removed remotely, through the
    journal. If it raises, nothing remote changes.
    """
    fs, root = filesystem(url)
    work = Path(tempfile.mkdtemp(prefix="tsfreq-remote-"))
    try:
        with _remote_lock(fs, root, url, command) as lock_notes:
            with storage_errors(url, "completing an earlier upload"):
                notes = finish_upload(fs, root, url)
            state = RemoteOut(url, work / "out", [*lock_notes, *notes])
            state.folder.mkdir()
            with storage_errors(url, "mirroring the remote OUT"):
                listing = _listing(fs, root)
                before: dict[str, str] = {}
                for rel in _wanted_remote(listing, timelines):
                    _download(fs, listing[rel], state.folder / rel)
                    before[rel] = file_sha256(state.folder / rel)
            yield state
            _upload(fs, root, url, state, listing, before)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _upload(fs: Any, root: str, url: str, state: RemoteOut, listing: dict[str, str], before: dict[str, str]) -> None:
    after = {p.relative_to(state.folder).as_posix(): p for p in state.folder.rglob("*")
             if p.is_file() and not any(part.startswith(".") for part in p.relative_to(state.folder).parts)}
    changed = sorted(rel for rel, path in after.items() if rel not in before or file_sha256(path) != before[rel])
    gone_partitions = {rel.rsplit("/", 1)[0] for rel in before
                       if rel.endswith("/" + SIDECAR_FILE) and rel not in after}
    removed = sorted(rel for rel in listing if rel not in after and (
        rel in before or rel.rsplit("/", 1)[0] in gone_partitions))
    if not changed and not removed:
        return
    token = uuid.uuid4().hex
    stage = f"{root}/{UPLOAD_PREFIX}{token}"
    with storage_errors(url, "uploading"):
        for rel in changed:
            fs.makedirs(f"{stage}/{rel}".rsplit("/", 1)[0], exist_ok=True)
            fs.put_file(str(after[rel]), f"{stage}/{rel}")
        _fault("staged")
        journal = {"token": token, "copy": changed, "remove": removed,
                   "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        fs.pipe_file(f"{root}/{JOURNAL_NAME}", json.dumps(journal, sort_keys=True).encode())
        _apply(fs, root, journal)
    state.uploaded, state.removed = changed, removed


@contextlib.contextmanager
def local_file_for(target: Path | str) -> Iterator[Path]:
    """A local path to write ``target`` at: itself, or a temp file uploaded (one PUT) when the block succeeds."""
    where = location(target)
    if isinstance(where, Path):
        yield where
        return
    filesystem(where)  # a bad URL fails before the work
    with tempfile.TemporaryDirectory(prefix="tsfreq-upload-") as scratch:
        local = Path(scratch) / where.rstrip("/").rsplit("/", 1)[-1]
        yield local
        if local.is_file():
            write_bytes(where, local.read_bytes())


@contextlib.contextmanager
def local_timeline(timeline: Path | str) -> Iterator[Path]:
    """A local timeline folder for ``--timeline``: itself, or a temporary copy of the remote folder."""
    where = location(timeline)
    if isinstance(where, Path):
        yield where
        return
    fs, root = filesystem(where)
    with tempfile.TemporaryDirectory(prefix="tsfreq-timeline-") as scratch:
        folder = Path(scratch) / root.rstrip("/").rsplit("/", 1)[-1]
        folder.mkdir()
        with storage_errors(where, "downloading the timeline"):
            for rel, path in _listing(fs, root).items():
                if "/" not in rel:
                    _download(fs, path, folder / rel)
        yield folder


def check_root(dataset: str, root: Path | str | None) -> Path | str | None:
    """``--root`` as a Path or a URL; a URL root only for the adapters that read it remotely (WOD-E2E)."""
    if root is None:
        return None
    where = location(root)
    if isinstance(where, str):
        filesystem(where)
        if dataset != "waymo":
            raise StorageError(f"--root {where}: a URL dataset root is read by --dataset waymo only; copy the "
                               f"{dataset} root to a local folder (or mount the bucket) and pass that")
    return where


@contextlib.contextmanager
def writable_out(out: Path | str, command: str, timelines: Iterable[str] | None = None) -> Iterator[RemoteOut]:
    """The OUT a command writes: a local one as it is, a remote one through :func:`remote_out`."""
    where = location(out)
    if isinstance(where, Path):
        yield RemoteOut(str(where), where)
        return
    with remote_out(where, command, timelines) as state:
        yield state


def verify_location(out: Path | str, verify: Any) -> Any:
    """``verify(folder)`` on a local OUT or bundle, or on a fresh download of a remote one (notes say what came down)."""
    where = location(out)
    if isinstance(where, Path):
        return verify(where)
    with tempfile.TemporaryDirectory(prefix="tsfreq-verify-") as scratch:
        copy = verified_copy(where, Path(scratch) / "out")
        report = verify(copy.folder)
        report.notes[:0] = [*copy.notes, f"verified a fresh download of {where} ({copy.files} file(s), "
                                          f"{copy.bytes:,} bytes)"]
        return report


@contextlib.contextmanager
def local_copy(source: Path | str) -> Iterator[Path]:
    """A local path to read ``source`` at: itself, or a temporary download of the object at a URL."""
    where = location(source)
    if isinstance(where, Path):
        yield where
        return
    fs, path = filesystem(where)
    with tempfile.TemporaryDirectory(prefix="tsfreq-download-") as scratch:
        local = Path(scratch) / path.rstrip("/").rsplit("/", 1)[-1]
        with storage_errors(where, "downloading"):
            if not fs.isfile(path):
                raise InputError(f"{where}: not found")
            _download(fs, path, local)
        yield local
