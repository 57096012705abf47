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
import stat
from pathlib import Path

from tsfreq.errors import InputError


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
