"""The adapter base: a few explicit hooks per dataset, one shared tail for all of them.

An adapter says how to *find* its inputs (:meth:`Adapter.discover`), how to *read* them into
frames, poses and calibrations (:meth:`Adapter.read`) and how to *fingerprint* them
(:meth:`Adapter.fingerprint`); it declares its typed options class
(:class:`tsfreq.adapters.options.AdapterOptions`). Everything else is shared and written once
in :meth:`Adapter.index`:

* options: the shared ones checked, the adapter's own parsed strictly (unknown key = error);
* split assignment (:func:`tsfreq.splits.assign_splits`: split file or hash split, or the
  dataset's official split where it defines one), leaving out and counting scenes a split
  file does not list, and naming split-file mistakes;
* skip counting (:class:`Skips`): every reason counted, zero counts dropped, sorted;
* finalising the timeline columns (:func:`tsfreq.timeline.finalize_timeline`: cast, sort,
  number frames, refuse empty / single-frame / non-finite timelines);
* the input fingerprint, the same dict from :meth:`Adapter.index` (stored in ``index.json``)
  and from the cheap :meth:`Adapter.input_fingerprint`, which reads no frames.
"""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tsfreq.adapters import IndexOptions, IndexResult
from tsfreq.adapters.options import AdapterOptions
from tsfreq.errors import OptionError
from tsfreq.splits import assign_splits, check_split_assignment

ProgressHook = Callable[[str, int, "int | None", int], None]
"""``hook(stage, done, total, frames)``: a stage of indexing, files done of total (None: unknown), frames read."""

_PROGRESS: ContextVar[ProgressHook | None] = ContextVar("tsfreq_index_progress", default=None)


@contextmanager
def index_progress(hook: ProgressHook | None) -> Iterator[None]:
    """Send indexing progress to ``hook`` while the block runs (the CLI's progress bar).

    A context rather than an option, so the recorded :class:`IndexOptions` (and with them
    the manifests' bytes) do not change; adapters report per file or shard, never per row.
    """
    token = _PROGRESS.set(hook)
    try:
        yield
    finally:
        _PROGRESS.reset(token)


def report_progress(stage: str, done: int = 0, total: int | None = None, frames: int = 0) -> None:
    """Tell the active :func:`index_progress` hook (if any) where indexing stands; cheap when none is."""
    hook = _PROGRESS.get()
    if hook is not None:
        hook(stage, done, total, frames)


class Skips:
    """Counts of skipped inputs by reason: counted, never silent (zero counts are not reported)."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def __call__(self, reason: str, count: int = 1) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + int(count)

    def update(self, counts: dict[str, int]) -> None:
        for reason, count in counts.items():
            self(reason, count)

    def report(self) -> dict[str, int]:
        return {k: v for k, v in sorted(self.counts.items()) if v}


@dataclass
class Frames:
    """What :meth:`Adapter.read` hands the tail.

    ``table`` holds every TIMELINE column except ``split`` and ``frame`` (the tail adds
    them); ``poses`` the POSES table or None; ``state`` anything the adapter's own
    :meth:`Adapter.fingerprint` wants from the read (e.g. per-shard digests).
    """

    table: pa.Table
    poses: pa.Table | None
    origin: str  # names the input in the tail's error messages
    notes: list[str] = field(default_factory=list)
    state: Any = None
    official_splits: dict[str, str] | None = None  # scene -> split, where the dataset defines one


class Adapter(ABC):
    """Base of every dataset adapter (see the module docstring for what is shared)."""

    name: ClassVar[str]
    options_class: ClassVar[type[AdapterOptions]]

    # ----------------------------------------------------------------- hooks

    @abstractmethod
    def discover(self, root: Path, options: IndexOptions, settings: Any) -> Any:
        """Find (and confine) the input files; raise InputError when the root is not this dataset."""

    @abstractmethod
    def read(self, inputs: Any, options: IndexOptions, settings: Any, skip: Skips) -> Frames:
        """Read frames, poses and calibrations; count every skipped record with ``skip``."""

    @abstractmethod
    def fingerprint(self, inputs: Any, options: IndexOptions, settings: Any, frames: Frames | None) -> dict[str, Any]:
        """The content fingerprint of the inputs (no absolute paths); ``frames`` is None when not read."""

    def finalize(self, table: pa.Table, origin: str) -> pa.Table:
        """Cast, sort, number and check the timeline (override only to do the same work cheaper)."""
        from tsfreq.timeline import finalize_timeline

        return finalize_timeline(table, origin)

    # ----------------------------------------------------------------- the shared tail

    def settings(self, options: IndexOptions) -> Any:
        """The shared options checked, and the adapter's own parsed from ``options.extra``."""
        workers = options.workers
        if workers != "auto" and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise OptionError(f"--workers: {workers!r} is below 1 (a count, or auto)")
        if options.on_corrupt not in ("error", "skip"):
            raise OptionError(f"--on-corrupt: {options.on_corrupt!r} is not 'error' or 'skip'")
        return self.options_class.from_extra(options.extra)

    def index(self, root: Path, options: IndexOptions) -> IndexResult:
        """Native files under ``root`` -> IndexResult (timeline, poses, fingerprint, skips, notes)."""
        settings = self.settings(options)
        report_progress("finding inputs")
        inputs = self.discover(Path(root), options, settings)
        skip = Skips()
        report_progress("reading")
        frames = self.read(inputs, options, settings, skip)
        report_progress("assigning splits", frames=frames.table.num_rows)
        table, poses, notes = assign_split_column(frames, options, settings, skip)
        skip("ego_values_nan_as_null", _nan_count(table))  # the timeline tail stores them as null
        report_progress("checking the timeline", frames=table.num_rows)
        timeline = self.finalize(table, frames.origin)
        report_progress("indexed", frames=timeline.num_rows)
        return IndexResult(
            dataset=self.name,
            timeline=timeline,
            poses=poses,
            fingerprint=self.fingerprint(inputs, options, settings, frames),
            skipped=skip.report(),
            notes=notes,
        )

    def input_fingerprint(self, root: Path, options: IndexOptions) -> dict[str, Any]:
        """The fingerprint :meth:`index` would record, computed without reading any frame."""
        settings = self.settings(options)
        return self.fingerprint(self.discover(Path(root), options, settings), options, settings, None)


def digest_name() -> str:
    """The hash that :func:`file_digest` uses here: ``blake3`` where installed, else ``sha256``.

    An input fingerprint names its hash (``{"bytes": n, "blake3": hex}``), so a fingerprint
    taken where the other hash is in use never compares equal by accident: timeline reuse
    then indexes again, which is always correct.
    """
    try:
        import blake3  # noqa: F401
    except ImportError:
        return "sha256"
    return "blake3"


def new_digest() -> Any:
    """A fresh hasher of :func:`digest_name` (``update`` / ``hexdigest``)."""
    if digest_name() == "blake3":
        import blake3

        return blake3.blake3()
    return hashlib.sha256()


def file_digest(path: Path) -> str:
    """Hex digest of a file's bytes with :func:`digest_name`'s hash.

    For input fingerprints, where the hash only has to notice a change. BLAKE3 costs about a
    third of SHA-256's CPU time (measured: 0.54 s against 1.46 s for 1.35 GB), which matters
    because the nuScenes adapter hashes 2 GB of JSON beside its scans on the same cores. The
    file is read in 4 MiB blocks into one reused buffer rather than memory-mapped: a map is a
    little cheaper (0.4 s against 0.66 s of CPU for 1.35 GB from the page cache) but every
    page it touches counts in the process's resident memory, which made hashing trainval's
    sample_data.json the peak of the whole index (+1.35 GB). Both hashes release the GIL.
    """
    digest = new_digest()
    buffer = bytearray(1 << 22)
    view = memoryview(buffer)
    with open(path, "rb", buffering=0) as handle:
        while count := handle.readinto(buffer):
            digest.update(view[:count])
    return str(digest.hexdigest())


_EGO_COLUMNS = ("speed", "vx", "vy", "ax", "ay", "x", "y", "yaw")


def _nan_count(table: pa.Table) -> int:
    """NaN values in the ego-state and pose columns (finalize_timeline turns them into nulls)."""
    total = 0
    for name in _EGO_COLUMNS:
        if name in table.column_names and table[name].null_count < len(table[name]):
            total += int(pc.sum(pc.is_nan(table[name])).as_py() or 0)
    return total


def assign_split_column(
    frames: Frames, options: IndexOptions, settings: Any, skip: Skips
) -> tuple[pa.Table, pa.Table | None, list[str]]:
    """Add the ``split`` column; leave out (and count) scenes a split file does not list.

    Vectorised: one dictionary lookup per scene, not per frame.
    """
    table, poses, notes = frames.table, frames.poses, list(frames.notes)
    scenes = sorted(pc.unique(table["scene_id"]).to_pylist()) if table.num_rows else []
    mode = getattr(settings, "split", "hash")
    if mode == "auto":  # the dataset's own split where it covers these inputs, unless a split file is given
        official_here = {frames.official_splits[s] for s in scenes if s in frames.official_splits} \
            if frames.official_splits is not None else set()
        mode = "official" if {"train", "val"} <= official_here and options.split_file is None else "hash"
        if mode == "hash" and frames.official_splits is not None and options.split_file is None:
            notes.append("splits: auto: the dataset's official split does not cover these inputs' train and val; "
                         "the hash split instead")
    official = mode == "official"
    if official:
        if frames.official_splits is None:
            raise OptionError(f"--option split=official: the {getattr(settings, 'dataset', '')} adapter found "
                              "no official split for these inputs")
        if options.split_file is not None:
            raise OptionError("--option split=official and --split-file exclude each other")
        membership = {s: frames.official_splits[s] for s in scenes if s in frames.official_splits}
        unlisted = [s for s in scenes if s not in frames.official_splits]
        if not membership:
            raise OptionError(
                f"--option split=official: none of the {len(scenes)} scenes (first: {scenes[:3]}) is in the "
                "dataset's official split"
            )
        for split in ("train", "val"):
            if split not in membership.values():
                raise OptionError(f"--option split=official: the official split leaves {split!r} empty here")
        notes.append(f"splits: the dataset's official split ({len(membership)} scenes)")
    else:
        membership, unlisted = assign_splits(scenes, options.split_file, options.val_fraction)
    if options.split_file is not None:
        notes.extend(check_split_assignment(options.split_file, scenes, membership))
    listed = pa.array(sorted(membership), pa.string())
    position = pc.index_in(table["scene_id"], value_set=listed)
    if unlisted:
        keep = pc.is_valid(position)
        kept = int(np.count_nonzero(keep.to_numpy(zero_copy_only=False)))
        skip("scenes_not_in_split_file", len(unlisted))
        skip("frames_not_in_split_file", table.num_rows - kept)
        where = "the official split" if official else "the split file"
        notes.append(f"{len(unlisted)} scene(s) not in {where} were left out (first: {unlisted[:3]})")
        table, position = table.filter(keep), position.filter(keep)
        if poses is not None:
            poses = poses.filter(pc.is_in(poses["scene_id"], value_set=listed))
    names = pa.array([membership[s] for s in listed.to_pylist()], pa.string())
    table = table.append_column("split", names.take(position))
    return table, poses, notes
