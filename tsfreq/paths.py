"""Confinement of input paths to a dataset root (index time and load time).

Every file tsfreq reads from a dataset must be a regular file inside the dataset root
*after* symbolic links are resolved: a symlinked image (or ``images/`` folder) pointing
elsewhere, a path that climbs out with ``..``, or a FIFO or device at an image path would
otherwise let a dataset read arbitrary files or hang a reader. By default no symbolic link
below the root is followed at all; ``follow_symlinks=True`` (``--follow-symlinks``) allows
links whose target stays inside the root. The root itself may be a link (``/data ->
/mnt/data``): containment is judged against its resolved path.

Checks are cheap: :class:`Confinement` resolves each *folder* once (a dataset has few) and
judges the last path component with one ``lstat``/``stat``, so a million images cost a
million stat calls, not a million path walks.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

from tsfreq.errors import InputError, OptionError


class Confinement:
    """Judges paths relative to one dataset root; raises :class:`InputError` naming the path."""

    def __init__(self, root: Path | str, follow_symlinks: bool = False) -> None:
        self.root = Path(root)
        self.follow_symlinks = follow_symlinks
        self.real_root = os.path.realpath(self.root)
        self._folders: dict[str, str] = {}

    def folder(self, rel_dir: str) -> str:
        """The resolved folder ``rel_dir`` (relative to the root), checked to lie inside the root."""
        real = self._folders.get(rel_dir)
        if real is not None:
            return real
        lexical = os.path.normpath(os.path.join(self.real_root, rel_dir)) if rel_dir else self.real_root
        real = os.path.realpath(os.path.join(self.root, rel_dir)) if rel_dir else self.real_root
        if not self._inside(real):
            raise InputError(f"{self.root / rel_dir}: resolves to {real}, outside the dataset root {self.root}")
        if real != lexical and not self.follow_symlinks:
            raise InputError(
                f"{self.root / rel_dir}: is or passes through a symbolic link (to {real}); "
                "pass --follow-symlinks to allow links that stay inside the dataset root"
            )
        self._folders[rel_dir] = real
        return real

    def _inside(self, real: str) -> bool:
        return real == self.real_root or real.startswith(self.real_root.rstrip("/") + "/")

    @staticmethod
    def check_relative(rel: str, origin: str = "") -> None:
        """Refuse names that are absolute, empty, contain a backslash, NUL or a ``..`` component."""
        if not rel or rel.startswith("/") or "\\" in rel or "\0" in rel or ".." in rel.split("/"):
            where = f"{origin}: " if origin else ""
            raise InputError(f"{where}path {rel!r} is not a relative path inside the dataset root")

    def file(self, rel: str, origin: str = "") -> Path:
        """The regular file ``rel`` under the root, resolved; a named InputError otherwise."""
        self.check_relative(rel, origin)
        where = f" ({origin})" if origin else ""
        rel_dir, _, name = rel.rpartition("/")
        folder = self.folder(rel_dir)
        path = os.path.join(folder, name)
        try:
            info = os.lstat(path)
        except FileNotFoundError:
            raise InputError(f"{self.root / rel}: file not found{where}") from None
        except OSError as exc:
            raise InputError(f"{self.root / rel}: cannot stat ({exc.strerror}){where}") from None
        if stat.S_ISLNK(info.st_mode):
            real = os.path.realpath(path)
            if not self._inside(real):
                raise InputError(
                    f"{self.root / rel}: symbolic link to {real}, outside the dataset root {self.root}{where}"
                )
            if not self.follow_symlinks:
                raise InputError(
                    f"{self.root / rel}: is a symbolic link (to {real}); pass --follow-symlinks to allow "
                    f"links that stay inside the dataset root{where}"
                )
            try:
                info = os.stat(real)
            except OSError as exc:
                raise InputError(f"{self.root / rel}: broken symbolic link ({exc.strerror}){where}") from None
            path = real
        if not stat.S_ISREG(info.st_mode):
            raise InputError(f"{self.root / rel}: not a regular file ({_kind(info.st_mode)}){where}")
        return Path(path)

    def path(self, path: Path, origin: str = "") -> Path:
        """Like :meth:`file`, for a path that is already under the root (e.g. from a glob)."""
        try:
            rel = Path(os.path.relpath(path, self.root)).as_posix()
        except ValueError:
            raise InputError(f"{path}: not under the dataset root {self.root}") from None
        return self.file(rel, origin)


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def open_regular(path: str) -> int:
    """``os.open`` for reading that never blocks on a FIFO and refuses anything but a regular file.

    The descriptor is opened with ``O_NONBLOCK`` (so a FIFO without a writer cannot hang
    the caller) and ``O_NOFOLLOW`` is *not* used here: link policy is :class:`Confinement`'s.
    Raises ``ValueError`` (wrapped by the callers into a named error) for non-regular files.
    """
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise ValueError(f"not a regular file ({_kind(mode)})")
        if hasattr(os, "O_NONBLOCK"):
            os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


# --------------------------------------------------------------------------- names and output confinement

SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,127}$")
"""The one pattern every name that becomes a path part must match (dataset, contract,
split, hz, prefixed temporary names): a letter or digit first (so never ``.``, ``..``
or a hidden name), then letters, digits, ``.``, ``_``, ``+``, ``-``; at most 128
characters; never a ``/``, a backslash, a NUL or white space."""

SAFE_COMPONENT = re.compile(r"^(?:[a-z_]+=)?[A-Za-z0-9][A-Za-z0-9._+-]{0,127}$|^\.tsfreq-[A-Za-z0-9._-]{1,128}$"
                            r"|^[A-Za-z0-9_][A-Za-z0-9._-]{0,127}\.(?:json|parquet|md)$")
"""A component of a path relative to an output folder that a record may name: ``key=<safe
name>`` (a partition or timeline folder), a safe name, tsfreq's own ``.tsfreq-*`` entries,
or a file name of the layout."""


def check_name(value: object, what: str, error: type[Exception] | None = None) -> str:
    """``value`` if it is a safe path part (:data:`SAFE_NAME`); else ``error`` (default OptionError) naming it."""
    if isinstance(value, str) and SAFE_NAME.match(value):
        return value
    raise (error or OptionError)(
        f"{what} {value!r} is not a safe name (letters, digits, '.', '_', '+', '-', a letter or digit first, "
        "at most 128 characters): it would become a folder name"
    )


def check_out_rel(rel: object, what: str, error: type[Exception] | None = None) -> str:
    """A path relative to an output folder, as a record names it: refused unless every component is
    :data:`SAFE_COMPONENT` (so never absolute, never ``..``, never empty, never a backslash or NUL)."""
    if isinstance(rel, str) and rel and len(rel) <= 1024 and all(SAFE_COMPONENT.match(p) for p in rel.split("/")):
        return rel
    raise (error or InputError)(f"{what}: path {rel!r} is not a relative path inside the output folder")


def inside_out(out: Path | str, rel: object, what: str, error: type[Exception] | None = None) -> Path:
    """``out / rel`` after :func:`check_out_rel`, refused if a symbolic link on the way leads outside ``out``."""
    checked = check_out_rel(rel, what, error)
    base = os.path.realpath(out)
    target = os.path.join(base, checked)
    parent = os.path.realpath(os.path.dirname(target))
    if parent != base and not parent.startswith(base.rstrip("/") + "/"):
        raise (error or InputError)(f"{what}: {rel!r} resolves to {parent}, outside {out}")
    if os.path.islink(target):
        raise (error or InputError)(f"{what}: {rel!r} is a symbolic link; tsfreq never writes through links in OUT")
    return Path(out) / checked
