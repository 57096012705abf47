"""Publishing into a manifest folder: one writer at a time, and a swap a crash cannot half-do.

Owns the three things that keep ``OUT`` consistent while builds come and go:

* **The lock** (``OUT/.tsfreq.lock``): created atomically (a complete file is hard-linked
  into place, so it is never seen empty) with the holder's pid, host, start time and
  command. A second writer fails fast with an :class:`OutputError` naming the holder; a
  lock left by a process of this host that no longer runs is taken over with a note.
* **The swap** (:func:`publish`): every item (a partition folder, the dataset's timeline
  folder, ``release.json``) is complete in a staging folder beside ``OUT`` first. A
  journal (``OUT/.tsfreq-publish.json``) is written, then each item already in ``OUT``
  is renamed into an aside folder, each new item is renamed in, and removing the
  journal commits. Renames within one file system are atomic, so at any instant every
  item is either its old or its new version, and the journal says which set is whole.
* **Recovery** (:func:`recover`): run under the lock by the next build or ``verify``.
  A journal means the publish did not commit: new items go back to staging, the aside
  items are renamed back, and ``OUT`` is exactly the previous build again. Leftover
  staging and aside folders (a build killed before it published) are removed. Both are
  reported as notes.

``TSFREQ_FAULT_INJECT`` (tests only) kills the process with SIGKILL at a named step
(``stage``: staged, nothing published; ``rename:N``: before the N-th rename of the swap;
``commit``: every rename done, the journal not yet removed), so the fault tests can crash
a build at every publishing step.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import re
import shutil
import socket
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tsfreq import faults
from tsfreq.errors import InputError, OutputError
from tsfreq.io import atomic_write_json, dir_mode, file_mode, output_errors, pid_alive
from tsfreq.paths import check_out_rel, inside_out
from tsfreq.records import LockRecord, load_json, read_record

LOCK_NAME = ".tsfreq.lock"
JOURNAL_NAME = ".tsfreq-publish.json"
STAGING_PREFIX = ".tsfreq-staging-"
ASIDE_PREFIX = ".tsfreq-aside-"
FAULT_ENV = faults.FAULT_ENV  # the one fault-injection hook (tsfreq.faults)
_TEMP_FOLDER = re.compile(r"^\.tsfreq-(?:staging|aside)-[A-Za-z0-9_]{1,64}$")
"""The names :func:`tempfile.mkdtemp` gives the stage and aside folders: a journal naming anything else is refused."""
MAX_JOURNAL_ITEMS = 100_000


def fault_point(step: str) -> None:
    """SIGKILL this process if ``TSFREQ_FAULT_INJECT`` names ``step`` (fault tests only; :mod:`tsfreq.faults`)."""
    faults.kill_at(step)


# --------------------------------------------------------------------------- lock


def _read_holder(path: Path) -> dict[str, Any] | None:
    try:
        return read_record(path, LockRecord, max_bytes=1 << 16)
    except InputError:
        return None


@dataclass
class OutLock:
    """A held lock on a manifest folder; :meth:`release` (or the context manager) frees it."""

    path: Path
    holder: dict[str, Any]
    notes: list[str] = field(default_factory=list)

    def release(self) -> None:
        current = _read_holder(self.path)
        if current is not None and current.get("token") == self.holder["token"]:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: is a file, not a folder; pass another --out")


def acquire_lock(out: Path, command: str = "build-manifest") -> OutLock:
    """Take the lock of ``out`` (created if needed) or fail naming who holds it."""
    out = Path(out)
    with output_errors(out, "locking"):
        _check_out(out)
        out.mkdir(parents=True, exist_ok=True)
        path = out / LOCK_NAME
        holder = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "command": command,
            "argv": sys.argv[:8],
            "token": f"{os.getpid()}-{os.urandom(8).hex()}",
        }
        notes: list[str] = []
        for _ in range(3):
            fd, tmp = tempfile.mkstemp(prefix=f"{LOCK_NAME}.", suffix=".tmp", dir=out)
            try:
                os.fchmod(fd, file_mode())
                with os.fdopen(fd, "w") as handle:
                    json.dump(holder, handle)
                try:
                    os.link(tmp, path)  # atomic, fails if a lock exists; the lock is never seen half-written
                    return OutLock(path, holder, notes)
                except FileExistsError:
                    pass
            finally:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
            current = _read_holder(path)
            if current is None:
                if path.exists():
                    raise OutputError(f"{path}: unreadable lock file; another tsfreq may be writing {out} "
                                      "(remove the file if none is)")
                continue  # released meanwhile
            same_host = current.get("host") == socket.gethostname()
            if same_host and isinstance(current.get("pid"), int) and not pid_alive(current["pid"]):
                stale = path.with_name(f"{LOCK_NAME}.stale-{os.getpid()}")
                with contextlib.suppress(FileNotFoundError):
                    os.replace(path, stale)
                    stale.unlink()
                    notes.append(f"took over a stale lock of {out}: pid {current['pid']} "
                                 f"(started {current.get('started')}) is no longer running")
                continue
            raise OutputError(
                f"{out} is being written by another tsfreq process: pid {current.get('pid')} on "
                f"{current.get('host')}, {current.get('command')} started {current.get('started')} "
                f"(lock file {path}); wait for it to finish, or delete the lock file if that process is gone"
            )
        raise OutputError(f"{path}: could not take the lock (it kept changing hands)")


@contextlib.contextmanager
def locked(out: Path, command: str = "build-manifest") -> Iterator[OutLock]:
    """The lock of ``out`` for the duration of the block."""
    lock = acquire_lock(out, command)
    try:
        yield lock
    finally:
        lock.release()


def lock_holder(out: Path) -> dict[str, Any] | None:
    """Who holds the lock of ``out`` right now (None: nobody, or a dead process)."""
    current = _read_holder(Path(out) / LOCK_NAME)
    if current is None:
        return None
    if current.get("host") == socket.gethostname() and isinstance(current.get("pid"), int):
        return current if pid_alive(current["pid"]) else None
    return current


# --------------------------------------------------------------------------- swap


def new_stage(out: Path) -> Path:
    """A fresh staging folder inside ``out`` (same file system, so the swap is renames only)."""
    stage = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=out))
    os.chmod(stage, dir_mode())
    return stage


def _rename(src: Path, dst: Path, counter: list[int]) -> None:
    counter[0] += 1
    fault_point(f"rename:{counter[0]}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(src, dst)


def _prune_empty(out: Path, rel: str) -> None:
    """Remove folders above ``out / rel`` that became empty (an emptied model= or dataset= folder)."""
    parent = (out / rel).parent
    while parent != out and out in parent.parents:
        try:
            parent.rmdir()
        except OSError:
            return
        parent = parent.parent


@dataclass(frozen=True)
class PublishPlan:
    """What a publish does: items renamed in from the stage, items only removed."""

    moves: tuple[str, ...]  # relative paths present in the stage, replacing any in OUT
    removes: tuple[str, ...] = ()  # relative paths removed from OUT (--clean, a replaced val set)


def publish(out: Path, stage: Path, plan: PublishPlan) -> None:
    """Swap ``plan``'s items into ``out`` (see the module docstring); rolls back on any error."""
    out, stage = Path(out), Path(stage)
    for rel in (*plan.moves, *plan.removes):
        check_out_rel(rel, "publish", OutputError)
    aside = Path(tempfile.mkdtemp(prefix=ASIDE_PREFIX, dir=out))
    journal = {
        "pid": os.getpid(),
        "stage": stage.name,
        "aside": aside.name,
        "moves": list(plan.moves),
        "removes": list(plan.removes),
    }
    try:
        atomic_write_json(out / JOURNAL_NAME, journal)
    except BaseException:  # nothing moved yet: leave no empty aside folder behind
        shutil.rmtree(aside, ignore_errors=True)
        raise
    counter = [0]
    try:
        for rel in (*plan.moves, *plan.removes):
            if os.path.lexists(out / rel):
                _rename(out / rel, aside / rel, counter)
        for rel in plan.moves:
            _rename(stage / rel, out / rel, counter)
        fault_point("commit")
    except BaseException:
        _roll_back(out, journal)
        raise
    (out / JOURNAL_NAME).unlink()  # the commit point: the new set is the build now
    shutil.rmtree(aside, ignore_errors=True)
    for rel in plan.removes:
        _prune_empty(out, rel)


def check_journal(out: Path, journal: object) -> dict[str, Any]:
    """``journal`` if every path in it stays inside ``out``; else an InputError, before anything is touched.

    A journal is read back from a folder that may have been downloaded or shared, so its
    ``stage``/``aside`` must be tsfreq's own temporary folders directly in ``out`` (never an
    absolute path, a link or ``..``) and every item of ``moves``/``removes`` a relative path
    of the layout that resolves inside ``out``, the stage and the aside folder.
    """
    where = f"{Path(out) / JOURNAL_NAME}"
    if not isinstance(journal, dict):
        raise InputError(f"{where}: expected a JSON object, got {type(journal).__name__}")
    for key in ("stage", "aside"):
        name = journal.get(key)
        if not isinstance(name, str) or not _TEMP_FOLDER.match(name):
            raise InputError(f"{where}: field {key}: expected a .tsfreq-staging-/.tsfreq-aside- folder name in OUT, "
                             f"got {name!r}; nothing was touched")
        folder = Path(out) / name
        if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
            raise InputError(f"{where}: field {key}: {name} is not a folder of OUT (a link or a file); nothing was "
                             "touched")
    for key in ("moves", "removes"):
        items = journal.get(key)
        if not isinstance(items, list) or len(items) > MAX_JOURNAL_ITEMS:
            raise InputError(f"{where}: field {key}: expected a list of at most {MAX_JOURNAL_ITEMS} paths, got "
                             f"{type(items).__name__}; nothing was touched")
        for rel in items:
            for base in (out, out / journal["stage"], out / journal["aside"]):
                inside_out(base, rel, f"{where}: field {key}", InputError)
    return journal


def _roll_back(out: Path, journal: dict[str, Any]) -> int:
    """Restore the previous set from the journal's aside folder; returns the items restored."""
    check_journal(out, journal)
    stage, aside = out / journal["stage"], out / journal["aside"]
    restored = 0
    for rel in journal["moves"]:
        if os.path.lexists(out / rel) and not os.path.lexists(stage / rel):  # the new item was moved in
            (stage / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(out / rel, stage / rel)
    for rel in (*journal["moves"], *journal["removes"]):
        if os.path.lexists(aside / rel):
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(aside / rel, out / rel)
            restored += 1
    for rel in journal["moves"]:
        _prune_empty(out, rel)
    (out / JOURNAL_NAME).unlink(missing_ok=True)
    shutil.rmtree(aside, ignore_errors=True)
    shutil.rmtree(stage, ignore_errors=True)
    return restored


def _removable_temp(path: Path) -> bool:
    """A leftover temporary file; a lock candidate younger than a minute may be another process's, in use."""
    import time

    if not (path.name.startswith(".") and path.name.endswith(".tmp")):
        return False
    try:
        return not path.name.startswith(f"{LOCK_NAME}.") or time.time() - path.stat().st_mtime > 60.0
    except FileNotFoundError:
        return False


def recover(out: Path) -> list[str]:
    """Undo an interrupted publish and remove leftovers of killed builds (call with the lock held).

    Returns one note per thing done, for the caller to show.
    """
    out = Path(out)
    notes: list[str] = []
    if not out.is_dir():
        return notes
    with output_errors(out, "recovering"):
        journal_path = out / JOURNAL_NAME
        if journal_path.is_file():
            try:
                journal = check_journal(out, load_json(journal_path))
                restored = _roll_back(out, journal)
            except (ValueError, KeyError, TypeError, RecursionError) as exc:
                raise OutputError(f"{journal_path}: unreadable publish journal ({exc}); move it away and "
                                  "check the folder by hand") from None
            notes.append(f"recovered {out} from a publish interrupted by pid {journal.get('pid')}: "
                         f"the previous build is back ({restored} item(s) restored, the new ones discarded)")
        for leftover in sorted(out.iterdir()):
            name = leftover.name
            if leftover.is_symlink():  # never followed: a link named like a leftover is not tsfreq's
                continue
            if leftover.is_dir() and name.startswith((STAGING_PREFIX, ASIDE_PREFIX)):
                shutil.rmtree(leftover, ignore_errors=True)
                notes.append(f"removed {leftover.name}, left behind by an interrupted build")
            elif name.startswith(f"{LOCK_NAME}.stale-") or _removable_temp(leftover):
                leftover.unlink(missing_ok=True)
    return notes
