"""build-manifest as a library call: timeline -> Sample_f -> Valid_m -> partitions.

The train split is built at every requested frequency; the val split once, at the
highest frequency (or ``val_hz``), so every training frequency is evaluated on the same
anchors. Everything is computed and written into a staging folder first; partitions
replace earlier ones in ``out`` only when the whole build has succeeded, through the
lock and crash-safe swap of :mod:`tsfreq.manifests.publish`.

A build replaces exactly the partitions it builds (and its dataset's timeline) and keeps
every other partition in ``out``. It refuses to leave ``out`` inconsistent: a model keeps
one val partition, so a build whose val frequency differs from the one in ``out`` for
that model, or a build from different inputs than the partitions it would keep, is an
:class:`OptionError` naming them unless ``clean`` is set, which removes every partition
of the dataset the build did not produce. A partition that keeps no anchor, or a build
that keeps under :data:`MIN_KEPT_SHARE` of its anchors, is reported in
:attr:`BuildReport.warnings` with the top drop reasons; ``strict`` makes it an error.
"""

from __future__ import annotations

import contextlib
import gc
import math
import shutil
import sys
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tsfreq import __version__
from tsfreq.adapters import IndexOptions, dataset_info, index_dataset, input_fingerprint
from tsfreq.errors import InputError, OptionError
from tsfreq.executors import ExecutorSpec, WorkerProcesses, current_executor, local_workers, open_executor
from tsfreq.hashing import HASH_VERSION, content_hash_parquet
from tsfreq.io import PartitionWriter, atomic_write_json, close_writers, file_sha256, output_errors
from tsfreq.lazy import lazy_module
from tsfreq.manifests import DEFAULT_CHUNK_FRAMES  # declared once, where the CLI reads it without this module
from tsfreq.manifests.assemble import assemble
from tsfreq.manifests.contracts import Contract, resolve_contracts
from tsfreq.manifests.layout import (
    DROPPED_FILE,
    DROPPED_STORED,
    MANIFEST_FILE,
    MANIFEST_STORED,
    RELEASE_FILE,
    SIDECAR_FILE,
    dataset_of,
    list_partitions,
    parse_partition,
    partition_path,
    sort_key,
    timeline_rel,
)
from tsfreq.manifests.publish import PublishPlan, fault_point, locked, new_stage, publish, recover
from tsfreq.manifests.sampling import (
    DEFAULT_TOLERANCE_FACTOR,
    build_frame_index,
    canonical_hz,
    check_frequency,
    phase_offsets,
    sample_anchors,
)
from tsfreq.manifests.validity import evaluate_frames
from tsfreq.records import IndexRecord, SidecarRecord, load_json, read_record
from tsfreq.schema import MANIFEST_SCHEMA_VERSION, POSES, TIMELINE, TIMELINE_SCHEMA_VERSION
from tsfreq.timeline import check_stored_timeline, native_rate_hz, timeline_dir, write_index

if TYPE_CHECKING:
    import polars as pl
else:
    pl = lazy_module("polars")  # imported on first use (start-up time)

TRAIN, VAL = "train", "val"
__all__ = ["BuildOptions", "BuildReport", "PartitionSummary", "build_manifests", "list_partitions", "parse_hz",
           "partition_path", "release_record", "write_release"]  # layout names re-exported for callers
TIMELINE_FILES = ("timeline.parquet", "poses.parquet", "index.json", "build.json")
"""The files of OUT/timeline/dataset=<d>/ whose sha256 release.json records."""
MAX_FREQUENCIES = 256
"""Most frequencies one build may ask for."""
MAX_PHASES = 64
"""Most phase-shifted replicas (``phases``) of one build."""
MAX_PARTITIONS = 2_048
"""Most partitions one build may write (each holds two open Parquet writers while building)."""
MAX_CHUNK_FRAMES = 10_000_000
"""Largest ``--chunk-frames``."""
MIN_PARALLEL_FRAMES = 8_192
"""Timeline frames from which a local build writes its contracts' partitions in worker processes
(:func:`tsfreq.executors.local_workers`); smaller builds take less time than starting interpreters."""
MIN_KEPT_SHARE = 0.05
"""A build that keeps fewer than this share of the anchors Valid_m judged (kept + Valid_m drops) warns."""
SAMPLING_REASONS = frozenset({"no_native_frame", "duplicate_snap"})
"""Drops made by Sample_f (the grid), not by a contract: not counted against the kept share."""


class LowYieldError(InputError):
    """``strict``: a partition kept no anchor, or the build kept under MIN_KEPT_SHARE (exit 2)."""


MIN_HZ = 1e-3
"""The lowest frequency a build takes (one anchor per 1000 s; below it a partition name loses digits)."""
MAX_HZ = 1e4
"""The highest (no camera comes close; a bound, so a typo cannot ask for billions of anchors)."""


def parse_hz(text: str) -> list[float]:
    """``2,4,8``, ``7.5`` and the range form ``2,4,...,20`` (step from the first two)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    values: list[float] = []
    for i, part in enumerate(parts):
        if part in ("...", "…"):
            if len(values) < 2 or i != len(parts) - 2:
                raise OptionError(f"--hz {text!r}: the range form is 'a,b,...,z' (two values, '...', a last value)")
            continue
        try:
            values.append(float(part))
        except ValueError:
            raise OptionError(f"--hz {text!r}: {part!r} is not a number") from None
    if "..." in parts or "…" in parts:
        first, second, last = values[0], values[1], values[-1]
        step = second - first
        if step <= 0 or last < second:
            raise OptionError(f"--hz {text!r}: the range must increase")
        if not all(math.isfinite(v) for v in (first, second, last)):
            raise OptionError(f"--hz {text!r}: the range bounds must be finite numbers")
        count = int(round((last - first) / step))
        if count + 1 > MAX_FREQUENCIES:
            raise OptionError(f"--hz {text!r}: {count + 1} frequencies, at most {MAX_FREQUENCIES}")
        if abs(first + count * step - last) > 1e-9:
            raise OptionError(f"--hz {text!r}: {last:g} is not reached in steps of {step:g} from {first:g}")
        values = [round(first + k * step, 9) for k in range(count + 1)]
    if not values:
        raise OptionError(f"--hz {text!r}: no frequency given")
    if len(values) > MAX_FREQUENCIES:
        raise OptionError(f"--hz {text!r}: {len(values)} frequencies, at most {MAX_FREQUENCIES}")
    for hz in values:
        if not np.isfinite(hz) or hz <= 0:
            raise OptionError(f"--hz: {hz:g} is not a positive frequency")
    return sorted(set(values))


@dataclass
class BuildOptions:
    dataset: str
    hz: list[float]
    out: Path
    root: Path | None = None  # None: the bundled sample
    models: list[str] | None = None
    phase_s: float = 0.0
    phases: int = 1
    val_hz: float | None = None
    tolerance_factor: float = DEFAULT_TOLERANCE_FACTOR
    contracts_file: Path | None = None
    index: IndexOptions = field(default_factory=IndexOptions)
    chunk_frames: int = DEFAULT_CHUNK_FRAMES  # scenes are processed in chunks of about this many frames
    strict: bool = False  # an empty partition or a low kept share is an error, not a warning
    clean: bool = False  # remove every partition of the dataset this build does not produce
    timeline: Path | None = None  # a stored timeline folder to build from instead of indexing the inputs
    reindex: bool = False  # index the inputs even when OUT holds a current timeline of them
    executor: ExecutorSpec = field(default_factory=ExecutorSpec)  # where chunks (and shards) run; never recorded

    def validate(self) -> None:
        """Refuse options that are not finite or not in range, before any work (OptionError)."""
        if not self.hz:
            raise OptionError("--hz: no frequency given")
        if len(self.hz) > MAX_FREQUENCIES:
            raise OptionError(f"--hz: {len(self.hz)} frequencies, at most {MAX_FREQUENCIES}")
        for hz in [*self.hz, *([self.val_hz] if self.val_hz is not None else [])]:
            if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not math.isfinite(hz) or hz <= 0:
                raise OptionError(f"--hz/--val-hz: {hz!r} is not a positive finite frequency")
            if not MIN_HZ <= hz <= MAX_HZ:
                raise OptionError(f"--hz/--val-hz: {hz!r} is outside {MIN_HZ:g}..{MAX_HZ:g} Hz (a partition name "
                                  "spells a frequency with at most 6 decimals)")
        spelled: dict[str, float] = {}
        for hz in self.hz:  # two frequencies one partition name stands for would overwrite each other
            other = spelled.setdefault(canonical_hz(hz), hz)
            if other != hz:
                raise OptionError(f"--hz: {other!r} and {hz!r} name the same partition (hz={canonical_hz(hz)}); "
                                  "give frequencies that differ in the first 6 decimals")
        checks = (
            ("--phase", self.phase_s, math.isfinite(self.phase_s) and self.phase_s >= 0),
            ("--tolerance", self.tolerance_factor, math.isfinite(self.tolerance_factor) and self.tolerance_factor > 0),
            ("--val-fraction", self.index.val_fraction,
             math.isfinite(self.index.val_fraction) and 0 <= self.index.val_fraction <= 1),
        )
        for name, value, ok in checks:
            if not ok:
                raise OptionError(f"{name}: {value!r} is out of range (a finite number; see --help)")
        if isinstance(self.phases, bool) or not 1 <= self.phases <= MAX_PHASES:
            raise OptionError(f"--phases: {self.phases} must be between 1 and {MAX_PHASES}")
        if isinstance(self.chunk_frames, bool) or not isinstance(self.chunk_frames, int) \
                or not 1 <= self.chunk_frames <= MAX_CHUNK_FRAMES:
            raise OptionError(f"--chunk-frames: {self.chunk_frames!r} must be a whole number from 1 to "
                              f"{MAX_CHUNK_FRAMES}")
        if self.reindex and self.timeline is not None:
            raise OptionError("--reindex and --timeline exclude each other (index the inputs, or read a timeline)")

    @classmethod
    def from_record(cls, record: dict[str, Any], out: Path, root: Path | None,
                    contracts_file: Path | None = None) -> BuildOptions:
        """The options of a recorded build (:meth:`as_record`), to rebuild it into ``out``."""
        idx = record["index"]
        return cls(
            dataset=record["dataset"],
            hz=parse_hz(",".join(record["hz"])),
            out=out,
            root=root if record["source"] != "bundled-sample" else None,
            models=record["models"],
            phase_s=record["phase_s"],
            phases=record["phases"],
            val_hz=float(record["val_hz"]) if record["val_hz"] else None,
            tolerance_factor=record["tolerance_factor"],
            contracts_file=contracts_file,
            index=IndexOptions(
                val_fraction=idx["val_fraction"],
                on_corrupt=idx["on_corrupt"],
                extra={k: v for k, v in idx.items() if k not in ("val_fraction", "on_corrupt", "split_file")},
            ),
        )

    def as_record(self) -> dict[str, Any]:
        """The options that define the build (no absolute paths)."""
        return {
            "dataset": self.dataset,
            "hz": [canonical_hz(h) for h in self.hz],
            "models": self.models,
            "phase_s": self.phase_s,
            "phases": self.phases,
            "val_hz": canonical_hz(self.val_hz) if self.val_hz else None,
            "tolerance_factor": self.tolerance_factor,
            "contracts_file": self.contracts_file.name if self.contracts_file else None,
            "source": "bundled-sample" if self.root is None else "root",
            "index": self.index.as_record(),
        }


@dataclass
class PartitionSummary:
    path: str
    dataset: str
    model: str
    split: str
    hz: str
    rows: int
    dropped_rows: int
    content_hash: str
    dropped_by_reason: dict[str, int]


@dataclass
class BuildReport:
    out: Path
    dataset: str
    native_hz: float
    frames: int
    scenes: int
    skipped: dict[str, int]
    partitions: list[PartitionSummary]
    warnings: list[str] = field(default_factory=list)  # empty partitions, a low kept share
    notes: list[str] = field(default_factory=list)  # recovery, lock take-over, partitions removed


def _resolve_root(options: BuildOptions) -> Path:
    if options.root is not None:
        return options.root
    from tsfreq.sample_data import bundled_root

    return bundled_root(options.dataset)


def _split_plan(options: BuildOptions) -> dict[str, list[float]]:
    val_hz = options.val_hz if options.val_hz is not None else max(options.hz)
    return {TRAIN: list(options.hz), VAL: [val_hz]}


def index_record_options(index: IndexOptions) -> dict[str, Any]:
    """``index.json``'s ``options``: the index options, and the split file's sha256 where one is given.

    The options record only the split file's name; its digest lets a later build tell an
    edited split file from the one the timeline was indexed with.
    """
    record: dict[str, Any] = {"index": index.as_record()}
    if index.split_file is not None and Path(index.split_file).is_file():
        record["split_file_sha256"] = file_sha256(Path(index.split_file))
    return record


def reuse_or_index(out: Path, options: BuildOptions) -> tuple[TimelineSource, str | None]:
    """The timeline already in ``out`` when it is current for these inputs and options, else a fresh index.

    Returns the source and a note: "reusing ..." or "re-indexing: <what changed>" (no note
    when ``out`` holds no timeline of the dataset yet). See :func:`stale_reason`.
    """
    folder = timeline_dir(out, options.dataset)
    root = _resolve_root(options)
    present = (folder / "index.json").is_file()
    if options.reindex:
        reason: str | None = "--reindex"
    else:
        reason = stale_reason(folder, options, root) if present else "no timeline in OUT"
        if reason is None:
            return TimelineSource.stored(folder, options), (
                f"reusing {timeline_rel(options.dataset)}: inputs and index options unchanged (--reindex to index again)")
    source = TimelineSource.indexed(index_dataset(options.dataset, root, options.index), options)
    return source, f"re-indexing: {reason}" if present else None


def stale_reason(folder: Path, options: BuildOptions, root: Path) -> str | None:
    """Why the timeline in ``folder`` cannot stand for indexing ``root`` now (None: it can).

    Checked, cheapest first: a readable index.json of this dataset, schema and tsfreq
    version; the same index options (and split-file sha256); every timeline file's sha256
    as index.json recorded it; and the input fingerprint of ``root``
    (:func:`tsfreq.adapters.input_fingerprint`, which reads no frame) equal to the one
    recorded, naming the inputs that differ.
    """
    try:
        record = read_record(folder / "index.json", IndexRecord, f"{timeline_rel(options.dataset)}/index.json")
    except InputError as exc:
        return f"{exc}"
    if record.get("dataset") != options.dataset:
        return f"the timeline in OUT is of {record.get('dataset')!r}"
    if record.get("timeline_schema_version") != TIMELINE_SCHEMA_VERSION:
        return f"timeline schema v{record.get('timeline_schema_version')}, this tsfreq writes v{TIMELINE_SCHEMA_VERSION}"
    if record.get("content_hash_version", 1) != HASH_VERSION:
        return f"content hashes v{record.get('content_hash_version', 1)}, this tsfreq computes v{HASH_VERSION}"
    if record.get("tsfreq_version") != __version__:
        return f"indexed by tsfreq {record.get('tsfreq_version')}, this is {__version__}"
    stored_options: dict[str, Any] = record["options"] if isinstance(record.get("options"), dict) else {}
    wanted, recorded = options.index.as_record(), stored_options.get("index") or {}
    differ = sorted(k for k in set(wanted) | set(recorded) if wanted.get(k) != recorded.get(k))
    if differ:
        return "index options changed (" + ", ".join(
            f"{k}: {recorded.get(k)!r} -> {wanted.get(k)!r}" for k in differ) + ")"
    if options.index.split_file is not None:
        now = index_record_options(options.index).get("split_file_sha256")
        if stored_options.get("split_file_sha256") != now:
            return f"split file {Path(options.index.split_file).name} changed (or its sha256 was not recorded)"
    for name, digest in (record.get("files") or {}).items():
        if not (folder / name).is_file() or file_sha256(folder / name) != digest:
            return f"{timeline_rel(options.dataset)}/{name} changed since it was indexed"
    if not (folder / "timeline.parquet").is_file():
        return "no timeline.parquet in OUT"
    changes = fingerprint_changes(record.get("fingerprint"), input_fingerprint(options.dataset, root, options.index))
    if changes:
        shown = ", ".join(changes[:5]) + (f" and {len(changes) - 5} more" if len(changes) > 5 else "")
        return f"inputs changed since indexing: {shown}"
    return None


def fingerprint_changes(old: Any, new: Any, path: str = "") -> list[str]:
    """The inputs two fingerprints disagree on, by name (``tables: v1.0-mini/sample.json``).

    A level holding nested records (tables, shards) names the records that differ, not its
    own summary digests; a level of plain values (bytes, sha256) is one input. Lists of
    records are matched by their ``name``.
    """
    if old == new:
        return []
    if isinstance(old, list) and isinstance(new, list) and all(
            isinstance(e, dict) and "name" in e for e in [*old, *new]):
        old, new = {e["name"]: e for e in old}, {e["name"]: e for e in new}
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return [path or "the fingerprint"]
    keys = sorted(str(k) for k in {*old, *new} if old.get(k) != new.get(k))
    containers = [k for k in keys if isinstance(old.get(k), (dict, list)) or isinstance(new.get(k), (dict, list))]
    if path and not containers:  # a record of plain values (bytes, sha256): one input
        return [path]
    changes: list[str] = []
    for key in containers or keys:
        name = f"{path}: {key}" if path else key
        if key not in old:
            changes.append(f"{name} (new)")
        elif key not in new:
            changes.append(f"{name} (gone)")
        else:
            changes.extend(fingerprint_changes(old[key], new[key], name))
    return changes


def build_manifests(options: BuildOptions, progress: Any = None) -> BuildReport:
    """Build every partition of one dataset into ``options.out`` (see module docstring).

    Parameters
    ----------
    options
        What to build; :meth:`BuildOptions.validate` runs first.
    progress
        Called with each finished :class:`PartitionSummary` (for a progress bar).

    Raises :class:`OptionError` for bad options or a build that would leave ``out``
    inconsistent, :class:`~tsfreq.errors.OutputError` when ``out`` cannot be written or
    another build holds it, :class:`LowYieldError` with ``strict``. Whatever fails, the
    previous content of ``out`` is unchanged.
    """
    options.validate()
    info = dataset_info(options.dataset)
    contracts = resolve_contracts(options.models, options.contracts_file)
    plan = _split_plan(options)
    count = sum(len(h) for h in plan.values()) * len(contracts)
    if count > MAX_PARTITIONS:
        raise OptionError(f"--hz/--model: this build would write {count} partitions, at most {MAX_PARTITIONS}")
    out = Path(options.out)
    with locked(out) as lock, open_executor(options.executor):  # Ray connects on its first task
        notes = [*lock.notes, *recover(out)]
        if options.timeline is not None:
            source = TimelineSource.stored(Path(options.timeline), options)
        else:
            source, note = reuse_or_index(out, options)
            notes += [note] if note else []
        native = source.native_hz
        for hz in sorted({h for hzs in plan.values() for h in hzs}):
            check_frequency(hz, native, options.dataset)
            phase_offsets(hz, options.phase_s, options.phases)
        with output_errors(out, "building into"):
            stage = new_stage(out)
            workers = None
            try:
                workers = _start_workers(source, contracts)  # they import while the timeline is written
                source = source.materialize(stage / timeline_rel(options.dataset), options)
                rig = source.camera_roles or info.camera_roles  # a user timeline names its rig
                _release_memory()
                report = _build_into(stage, out, options, contracts, plan, source, rig, progress, workers)
                report.native_hz, report.notes = native, notes + report.notes
                fault_point("stage")
                moves = (timeline_rel(options.dataset), *[p.path for p in report.partitions], RELEASE_FILE)
                publish(out, stage, PublishPlan(moves, tuple(report.removed)))
            finally:
                if workers is not None:
                    workers.close(kill=sys.exc_info()[0] is not None)
                shutil.rmtree(stage, ignore_errors=True)
    return report


def _start_workers(source: TimelineSource, contracts: list[Contract]) -> WorkerProcesses | None:
    """Worker processes for this build's contract groups but one (this process builds one), or None.

    None for a distributed executor (Ray runs the chunks), a timeline under
    :data:`MIN_PARALLEL_FRAMES` frames (starting interpreters would cost more than it
    saves), a single contract, or ``$TSFREQ_BUILD_WORKERS`` 0/1.
    """
    if current_executor().distributed or source.frames < MIN_PARALLEL_FRAMES:
        return None
    count = local_workers(len(contracts))  # this process is one of them
    return WorkerProcesses(count - 1) if count > 1 else None


def _release_memory() -> None:
    """Hand memory freed by indexing back to the OS before the partitions are built (peak RSS of the tree)."""
    gc.collect()
    pa.default_memory_pool().release_unused()
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6").malloc_trim(0)  # glibc keeps freed heap pages otherwise


@dataclass
class _StagedBuild(BuildReport):
    removed: list[str] = field(default_factory=list)


@dataclass
class TimelineSource:
    """What a build reads: a dataset's timeline (as whole-scene chunks), its poses and its index record.

    :meth:`indexed` wraps a fresh adapter result; :meth:`stored` reads a timeline folder
    written by ``tsfreq index`` or an earlier build (index once, build many), streaming
    the timeline row group by row group and reading only the chunk's scenes of the dense
    pose track (:meth:`poses_for`), so memory is bounded by a chunk. Both give the same
    chunks' content, and the partition writers' fixed row groups make the files
    byte-identical either way.
    """

    dataset: str
    index_record: dict[str, Any]
    poses: pa.Table | None
    native_hz: float
    skipped: dict[str, int]
    camera_roles: tuple[str, ...] | None = None  # the rig, where the dataset's registry entry cannot say
    _table: pa.Table | None = None  # in memory (indexed) ...
    _folder: Path | None = None  # ... or on disk (stored)
    _result: Any = None  # the adapter's result, for writing its timeline folder

    @classmethod
    def indexed(cls, result: Any, options: BuildOptions) -> TimelineSource:
        record = {"frames": result.timeline.num_rows, "scenes": len(pc.unique(result.timeline["scene_id"]))}
        return cls(options.dataset, record, result.poses, native_rate_hz(result.timeline), dict(result.skipped),
                   result.camera_roles, _table=result.timeline, _result=result)

    def materialize(self, folder: Path, options: BuildOptions) -> TimelineSource:
        """The timeline written into ``folder`` (a build's staged timeline folder), read back from there.

        A fresh adapter result is written once (timeline, poses, index.json) and then
        dropped, so the build itself streams from the files in whole-scene chunks whatever
        produced the timeline: a fresh index and a reused timeline take the same path,
        and memory during the build is bounded by a chunk.
        """
        if self._table is not None:
            record = write_index(self._result, folder, index_record_options(options.index))
        else:
            assert self._folder is not None
            folder.mkdir(parents=True, exist_ok=True)
            for name in ("timeline.parquet", "poses.parquet", "index.json"):
                if (self._folder / name).is_file():
                    shutil.copyfile(self._folder / name, folder / name)
            record = self.index_record
        return TimelineSource(self.dataset, record, None, self.native_hz, self.skipped, self.camera_roles,
                              _folder=folder)

    @classmethod
    def stored(cls, folder: Path, options: BuildOptions) -> TimelineSource:
        """A timeline folder, checked: complete, unchanged since indexing, same dataset and index options.

        ``folder`` may also be the OUT folder ``tsfreq index --out`` wrote (or a manifest OUT):
        its ``timeline/dataset=<dataset>`` is used; an OUT without that dataset's timeline is an
        error listing the datasets it holds.
        """
        if not (folder / "index.json").is_file() and (folder / "timeline").is_dir():
            held = sorted(p.name.removeprefix("dataset=") for p in (folder / "timeline").glob("dataset=*")
                          if (p / "index.json").is_file())
            if options.dataset in held or len(held) == 1:
                folder = timeline_dir(folder, options.dataset if options.dataset in held else held[0])
            else:
                raise OptionError(f"--timeline {folder}: an index OUT folder without a timeline of "
                                  f"{options.dataset!r}; it holds {', '.join(held) or 'no timeline'} "
                                  f"(pass --dataset one of them, or {folder / 'timeline' / 'dataset=<name>'})")
        index_path, timeline_path = folder / "index.json", folder / "timeline.parquet"
        if not index_path.is_file() or not timeline_path.is_file():
            raise InputError(f"--timeline {folder}: no timeline.parquet and index.json here (run `tsfreq index`)")
        record = read_record(index_path, IndexRecord)
        if record.get("dataset") != options.dataset:
            raise OptionError(f"--timeline {folder}: a timeline of {record.get('dataset')!r}, not {options.dataset!r}")
        if record.get("timeline_schema_version") != TIMELINE_SCHEMA_VERSION:
            raise InputError(f"{index_path}: timeline schema v{record.get('timeline_schema_version')}, this tsfreq "
                             f"reads v{TIMELINE_SCHEMA_VERSION}; index the inputs again")
        if record.get("content_hash_version", 1) != HASH_VERSION:
            raise InputError(f"{index_path}: content hashes are v{record.get('content_hash_version', 1)}, this "
                             f"tsfreq computes v{HASH_VERSION}; index the inputs again")
        wanted, recorded = options.index.as_record(), (record.get("options") or {}).get("index") or {}
        differ = sorted(k for k in set(wanted) | set(recorded) if wanted.get(k) != recorded.get(k))
        if differ:
            shown = ", ".join(f"{k}: indexed with {recorded.get(k)!r}, asked {wanted.get(k)!r}" for k in differ)
            raise OptionError(f"--timeline {folder}: indexed with other options ({shown}); index again or match them")
        rate = check_stored_timeline(folder, record)  # hashes, counts, dataset and rate from the rows, not trusted
        roles = record.get("camera_roles")  # poses are read per chunk (poses_for), never whole
        return cls(options.dataset, record, None, rate, dict(record.get("skipped", {})),
                   tuple(roles) if roles else None, _folder=folder)

    def poses_for(self, chunk: pa.Table) -> pa.Table | None:
        """The dense poses of ``chunk``'s scenes, read from the stored (or materialized) folder.

        The stored track is sorted by (scene_id, t_us), so a range filter on scene_id
        reads only the row groups that hold the chunk's scenes (Parquet statistics).
        Builds read a materialized source (:meth:`materialize`), never an in-memory one.
        """
        assert self._folder is not None, "materialize() the source first"
        path = self._folder / "poses.parquet"
        if not path.is_file() or chunk.num_rows == 0:
            return None
        scenes = pc.unique(chunk["scene_id"])
        bounds = pc.min_max(scenes)
        lo, hi = bounds["min"].as_py(), bounds["max"].as_py()
        table = pq.read_table(path, filters=[("scene_id", ">=", lo), ("scene_id", "<=", hi)])
        return table.filter(pc.is_in(table["scene_id"], value_set=scenes)).cast(POSES)

    @property
    def frames(self) -> int:
        return int(self.index_record["frames"])

    def chunks(self, max_frames: int) -> Iterator[pa.Table]:
        """The whole timeline in chunks of whole scenes, in scene order (from the stored folder)."""
        assert self._folder is not None, "materialize() the source first"
        pool = pa.default_memory_pool()
        for chunk in iter_scene_chunks_parquet(self._folder / "timeline.parquet", max_frames):
            yield chunk.cast(TIMELINE)
            pool.release_unused()  # hand the finished chunk's pages back, so RSS follows the chunk, not history

def _build_into(
    stage: Path, out: Path, options: BuildOptions, contracts: list[Contract], plan: dict[str, list[float]],
    source: TimelineSource, rig: tuple[str, ...], progress: Any, workers: WorkerProcesses | None = None,
) -> _StagedBuild:
    """Write every partition, the timeline and the final release.json into ``stage``."""
    index_record = source.index_record
    atomic_write_json(stage / timeline_rel(options.dataset) / "build.json", build_record(options))
    inputs = {
        "dataset": options.dataset,
        "fingerprint": index_record["fingerprint"],
        "timeline_content_hash": index_record["timeline_content_hash"],
    }
    summaries = _build_partitions(stage, options, contracts, plan, source, rig, inputs, progress, workers)
    warnings = yield_warnings(summaries)
    if warnings and options.strict:
        raise LowYieldError("--strict: " + "; ".join(warnings))
    removed, notes = _reconcile(out, options, summaries, inputs)
    sources = {rel: out / rel for rel in list_partitions(out) if rel not in removed}
    sources.update({p.path: stage / p.path for p in summaries})
    timelines = {d: timeline_dir(out, d) for d in {dataset_of(r) for r in sources}}
    timelines[options.dataset] = stage / timeline_rel(options.dataset)
    atomic_write_json(stage / RELEASE_FILE, release_record(sources, timelines))
    return _StagedBuild(out=out, dataset=options.dataset, native_hz=float("nan"), frames=source.frames,
                        scenes=index_record["scenes"], skipped=source.skipped, partitions=summaries,
                        warnings=warnings, notes=notes, removed=removed)


def _build_unit(
    stage: Path, options: BuildOptions, contracts: list[Contract], plan: dict[str, list[float]],
    source: TimelineSource, rig: tuple[str, ...], inputs: dict[str, Any], progress: Any = None,
) -> list[PartitionSummary]:
    """Write, hash and describe every partition of ``contracts`` into ``stage``: one pass over the chunks.

    A pure function of its arguments and of the files it reads (the stage's timeline
    folder), so it runs in this process or in a worker process alike: each partition's
    file receives the same tables in the same order either way, and its bytes are the same.
    """
    writers: dict[str, tuple[PartitionWriter, PartitionWriter]] = {}
    partitions: list[tuple[str, Contract, float, str]] = []
    try:
        for split, hz_list in plan.items():
            for contract in contracts:
                for hz in hz_list:
                    rel = partition_path(options.dataset, contract.name, split, hz)
                    writers[rel] = (
                        PartitionWriter(stage / rel / MANIFEST_FILE, MANIFEST_STORED),
                        PartitionWriter(stage / rel / DROPPED_FILE, DROPPED_STORED),
                    )
                    partitions.append((rel, contract, hz, split))
        for tables in _chunk_results(source, options, contracts, plan, rig):
            _write_chunk(tables, writers)
    finally:
        close_writers(w for pair in writers.values() for w in pair)
    summaries = []
    for rel, contract, hz, split in partitions:
        summary = _finish_partition(stage / rel, rel, options, contract, hz, split, inputs)
        summaries.append(summary)
        if progress is not None:
            progress(summary)
    return summaries


def contract_groups(contracts: list[Contract], groups: int) -> list[list[Contract]]:
    """``contracts`` dealt into at most ``groups`` groups of about equal work, each in the build's order.

    Largest first onto the least loaded group, by :func:`contract_weight`; a group keeps
    the contracts in the order the build lists them, so its partitions come out as the
    serial build orders them.
    """
    loads = [0.0] * max(1, min(groups, len(contracts)))
    members: list[list[int]] = [[] for _ in loads]
    ranked = sorted(range(len(contracts)), key=lambda i: (-contract_weight(contracts[i]), i))
    for i in ranked:
        g = min(range(len(loads)), key=lambda k: (loads[k], k))
        loads[g] += contract_weight(contracts[i])
        members[g].append(i)
    return [[contracts[i] for i in sorted(group)] for group in members if group]


def contract_weight(contract: Contract) -> float:
    """A contract's share of a build's work, roughly: the trajectory points and camera entries of a row.

    Only how contracts are shared among workers depends on it, never the output. Encoding
    and hashing a partition cost about its Parquet bytes; at nuScenes trainval scale the
    e2edriver and bev-e2edriver partitions are 2.3-2.6x the bytes of tiny-ssr's and autovla's,
    which these weights (a trajectory point 8, a camera entry 3, a fixed 20 for Valid_m's
    checks) reproduce.
    """
    roles = 6 if contract.cameras == "all" else len(contract.cameras)
    frames = len(contract.context_offsets_s) + (1 if contract.recon_offset_s is not None else 0)
    points = contract.history_steps + contract.future_steps
    return 20.0 + 8.0 * points + 3.0 * frames * roles + (roles if contract.requires_calibration else 0)


def _build_partitions(
    stage: Path, options: BuildOptions, contracts: list[Contract], plan: dict[str, list[float]],
    source: TimelineSource, rig: tuple[str, ...], inputs: dict[str, Any], progress: Any,
    workers: WorkerProcesses | None,
) -> list[PartitionSummary]:
    """Every partition's summary in the build's order: in this process, or contract groups on ``workers`` too.

    The contracts are dealt into one group per worker process plus one for this process,
    which builds its group while the workers build theirs. Each writes whole partitions
    (all chunks of its contracts), so no table crosses a process boundary and every file is
    what the serial build writes. Progress is reported as each group finishes.
    """
    groups = contract_groups(contracts, workers.workers + 1) if workers is not None else [contracts]
    if workers is None or len(groups) < 2:
        return _build_unit(stage, options, contracts, plan, source, rig, inputs, progress)
    found: dict[str, PartitionSummary] = {}
    lock = threading.Lock()

    def collect(summaries: list[PartitionSummary]) -> None:
        with lock:
            for summary in summaries:
                found[summary.path] = summary
                if progress is not None:
                    progress(summary)

    failure: list[BaseException] = []

    def serve() -> None:  # the other groups, on the worker processes, while this process builds the first
        try:
            tasks = [(stage, options, group, plan, source, rig, inputs) for group in groups[1:]]
            for _, summaries in workers.map_unordered(_build_unit, tasks):
                collect(summaries)
        except BaseException as exc:  # raised below, after this process's own group
            failure.append(exc)

    thread = threading.Thread(target=serve, name="tsfreq-build-workers", daemon=True)
    thread.start()
    try:
        collect(_build_unit(stage, options, groups[0], plan, source, rig, inputs))
    except BaseException:
        workers.close(kill=True)
        raise
    finally:
        thread.join()
    if failure:
        raise failure[0]
    return [found[partition_path(options.dataset, contract.name, split, hz)]
            for split, hz_list in plan.items() for contract in contracts for hz in hz_list]


def build_record(options: BuildOptions) -> dict[str, Any]:
    """``build.json``: the options (:meth:`BuildOptions.as_record`) plus the dataset root read,
    and the numeric libraries and CPU features of the build (:func:`tsfreq.geometry.numeric_environment`).

    The root is an absolute path (None for the bundled sample), so ``export``,
    ``ManifestDataset`` and ``verify --rebuild`` find the inputs without being told
    (:mod:`tsfreq.manifests.roots`). It is kept out of the sidecars, whose options stay
    free of machine-specific paths.
    """
    from tsfreq.geometry import numeric_environment
    from tsfreq.storage import location

    root = None if options.root is None else location(options.root)  # a URL root stays a URL
    return {**options.as_record(), "root": root if isinstance(root, str) else str(Path(root).resolve()) if root else None,
            "environment": numeric_environment()}  # informational: libraries and CPU features, never hashed


def yield_warnings(summaries: list[PartitionSummary]) -> list[str]:
    """One line per partition that kept no anchor, and one if the build kept under MIN_KEPT_SHARE.

    The kept share counts only what Valid_m judged: grid points Sample_f dropped
    (``no_native_frame``, ``duplicate_snap``) depend on the frequency, not on the data.
    """
    def top(reasons: dict[str, int]) -> str:
        ranked = sorted(reasons.items(), key=lambda kv: (-kv[1], kv[0]))[:3]
        return ", ".join(f"{r}={c}" for r, c in ranked) or "no grid point"

    warnings = [f"{p.path}: kept no anchor (top drop reasons: {top(p.dropped_by_reason)})"
                for p in summaries if p.rows == 0]
    totals: dict[str, int] = {}
    for p in summaries:
        for reason, n in p.dropped_by_reason.items():
            if reason not in SAMPLING_REASONS:
                totals[reason] = totals.get(reason, 0) + n
    kept = sum(p.rows for p in summaries)
    judged = kept + sum(totals.values())
    if judged and kept / judged < MIN_KEPT_SHARE:
        warnings.append(f"the build kept {kept} of {judged} anchors ({kept / judged:.1%}, under "
                        f"{MIN_KEPT_SHARE:.0%}; top drop reasons: {top(totals)})")
    return warnings


def _read_sidecar(path: Path) -> dict[str, Any]:
    try:
        return read_record(path, SidecarRecord)
    except InputError as exc:
        raise InputError(f"{exc}; run `tsfreq verify`") from None


def _reconcile(
    out: Path, options: BuildOptions, summaries: list[PartitionSummary], inputs: dict[str, Any]
) -> tuple[list[str], list[str]]:
    """Which partitions of the dataset already in ``out`` go, and the notes saying so.

    Kept by default; removed with ``clean``. Without ``clean``, a val partition of a
    rebuilt model at another frequency, or a partition built from other inputs, is an
    OptionError: keeping it would break the one-val-set-per-model invariant or mix inputs.
    """
    built = {p.path for p in summaries}
    new_val = {p.model: p.hz for p in summaries if p.split == VAL}
    existing = [r for r in list_partitions(out) if dataset_of(r) == options.dataset and r not in built]
    if options.clean:
        return existing, [f"removed {rel} (--clean: not produced by this build)" for rel in existing]
    conflicts = []
    for rel in existing:
        sidecar = _read_sidecar(out / rel / SIDECAR_FILE)
        part = sidecar.get("partition", {})
        if part.get("split") == VAL and part.get("model") in new_val:
            trains = [r for r in existing if parse_partition(r).model == part["model"] and parse_partition(r).split == TRAIN]
            conflicts.append(
                f"{rel} is {part['model']}'s val set and this build's is hz={new_val[part['model']]}; "
                f"train partitions built against the old one: {', '.join(trains) or 'none'} "
                f"(pass --val-hz {part.get('hz')} to keep it)"
            )
        elif sidecar.get("inputs", {}).get("timeline_content_hash") != inputs["timeline_content_hash"]:
            conflicts.append(f"{rel} was built from other inputs (timeline content hash "
                             f"{str(sidecar.get('inputs', {}).get('timeline_content_hash'))[:12]}, now "
                             f"{inputs['timeline_content_hash'][:12]})")
    if conflicts:
        raise OptionError(
            f"{out}: this build would leave partitions inconsistent with it: " + "; ".join(conflicts)
            + f". Pass --clean to replace them (removes every partition of dataset={options.dataset} "
            "this build does not produce)"
        )
    return [], []


def scene_chunks(timeline: pa.Table, max_frames: int) -> list[pa.Table]:
    """Contiguous slices of whole scenes with at most ``max_frames`` frames (one scene may exceed it).

    Sample_f and Valid_m act on each scene independently, so chunking changes neither
    which anchors are kept nor their content; it bounds memory for datasets of any size.
    """
    if timeline.num_rows == 0:
        return []
    scenes = pl.from_arrow(timeline.select(["scene_id"]))
    assert isinstance(scenes, pl.DataFrame)
    sizes = scenes.group_by("scene_id", maintain_order=True).len()["len"].to_numpy()
    chunks, start, length = [], 0, 0
    for size in sizes.tolist():
        if length and length + size > max_frames:
            chunks.append(timeline.slice(start, length))
            start, length = start + length, 0
        length += size
    chunks.append(timeline.slice(start, length))
    return chunks


def iter_scene_chunks_parquet(path: Path, max_frames: int) -> Iterator[pa.Table]:
    """Whole-scene chunks of a timeline.parquet read row group by row group.

    The timeline is sorted by scene, so a scene straddling a row-group boundary is carried
    over to the next chunk; memory stays at about one chunk plus one row group.
    """
    parquet = pq.ParquetFile(path)
    pending: list[pa.Table] = []
    pending_rows = 0
    for group in range(parquet.num_row_groups):
        pending.append(parquet.read_row_group(group))
        pending_rows += pending[-1].num_rows
        if pending_rows < max_frames:
            continue
        table = pa.concat_tables(pending)
        last_scene = table["scene_id"][-1]
        tail_start = int(pc.index(table["scene_id"], last_scene).as_py())
        if tail_start == 0:  # one scene fills the whole buffer: keep reading
            continue
        yield from scene_chunks(table.slice(0, tail_start), max_frames)
        pending, pending_rows = [table.slice(tail_start)], table.num_rows - tail_start
    if pending_rows:
        yield from scene_chunks(pa.concat_tables(pending), max_frames)


_NOT_SHIPPED = object()


def _write_chunk(
    tables: Iterable[tuple[str, pa.Table, pa.Table]], writers: dict[str, tuple[PartitionWriter, PartitionWriter]],
) -> None:
    """Append one chunk's partition tables to their writers (inline: computing them as it goes)."""
    for rel, manifest, dropped in tables:
        manifest_writer, dropped_writer = writers[rel]
        manifest_writer.write(manifest)
        dropped_writer.write(dropped)


def _chunk_results(
    source: TimelineSource, options: BuildOptions, contracts: list[Contract], plan: dict[str, list[float]],
    rig: tuple[str, ...],
) -> Iterator[Iterable[tuple[str, pa.Table, pa.Table]]]:
    """Each chunk's partition tables (:func:`chunk_partitions`), in chunk order, on the current executor.

    Inline (local) each chunk's tables are produced while the caller writes them, as
    before; on Ray one task per chunk, with the options shipped once and each chunk's
    poses shipped once per distinct table (an indexed source hands every chunk the same
    one). The driver writes the results in chunk order, so the files are the same bytes.
    """
    executor = current_executor()
    common = executor.put((plan, contracts, options, rig))
    shipped: list[Any] = [_NOT_SHIPPED, None]  # the last poses table and its handle

    def tasks() -> Iterator[tuple[Any, ...]]:
        for chunk in source.chunks(options.chunk_frames):
            poses = source.poses_for(chunk)
            if poses is not shipped[0]:
                shipped[:] = [poses, executor.put(poses)]
            yield chunk, shipped[1], common

    yield from executor.map_ordered(_chunk_task, tasks(), kind="chunk")


def _chunk_task(
    chunk: pa.Table, poses: pa.Table | None, common: tuple[Any, ...],
) -> Iterator[tuple[str, pa.Table, pa.Table]]:
    plan, contracts, options, rig = common
    return chunk_partitions(chunk, poses, plan, contracts, options, rig)


def chunk_partitions(
    chunk: pa.Table, poses: pa.Table | None, plan: dict[str, list[float]], contracts: list[Contract],
    options: BuildOptions, rig: tuple[str, ...],
) -> Iterator[tuple[str, pa.Table, pa.Table]]:
    """One whole-scene chunk's ``(partition path, manifest rows, dropped rows)`` for every partition.

    A pure function of its arguments (it reads and writes nothing), so a chunk may be
    computed anywhere: inline, or in a Ray task (:mod:`tsfreq.executors`). Splits in
    ``plan`` order, then contracts, then frequencies: the order the partition writers
    receive them in.
    """
    split_column = chunk["split"]
    for split, hz_list in plan.items():
        part = chunk.filter(pc.equal(split_column, split))
        if part.num_rows:
            yield from _build_chunk(part, split, hz_list, contracts, options, rig, poses)


def _build_chunk(
    chunk: pa.Table, split: str, hz_list: list[float], contracts: list[Contract], options: BuildOptions,
    rig: tuple[str, ...], poses: pa.Table | None,
) -> Iterator[tuple[str, pa.Table, pa.Table]]:
    frame_df = pl.from_arrow(chunk.select(["scene_id", "frame", "t_us"]))
    assert isinstance(frame_df, pl.DataFrame)
    index = build_frame_index(frame_df, options.tolerance_factor)
    sampled = {}
    for hz in hz_list:
        parts = [
            sample_anchors(index, hz, phase, replica)
            for replica, phase in enumerate(phase_offsets(hz, options.phase_s, options.phases))
        ]
        sampled[hz] = (pl.concat([p[0] for p in parts]), pl.concat([p[1] for p in parts]))
    for contract in contracts:
        validity = evaluate_frames(chunk, index, contract, rig, poses)
        for hz in hz_list:
            anchors, dropped_grid = sampled[hz]
            dataset = chunk["dataset"][0].as_py() if chunk.num_rows else options.dataset  # a user timeline's own name
            manifest, dropped = assemble(chunk, anchors, dropped_grid, validity, contract.name, split, dataset)
            yield partition_path(options.dataset, contract.name, split, hz), manifest, dropped


def _finish_partition(
    folder: Path, rel: str, options: BuildOptions, contract: Contract, hz: float, split: str, inputs: dict[str, Any],
) -> PartitionSummary:
    dropped = pq.ParquetFile(folder / DROPPED_FILE)
    by_reason = reason_counts(dropped)
    rows = pq.ParquetFile(folder / MANIFEST_FILE).metadata.num_rows
    mhash = content_hash_parquet(folder / MANIFEST_FILE)
    record = {
        "tsfreq_version": __version__,
        "manifest_schema_version": MANIFEST_SCHEMA_VERSION,
        "timeline_schema_version": TIMELINE_SCHEMA_VERSION,
        "partition": {"dataset": options.dataset, "model": contract.name, "split": split, "hz": canonical_hz(hz)},
        "rows": rows,
        "dropped_rows": dropped.metadata.num_rows,
        "dropped_by_reason": by_reason,
        "content_hash_version": HASH_VERSION,
        "content_hash": mhash,
        "dropped_content_hash": content_hash_parquet(folder / DROPPED_FILE),
        "files": {name: file_sha256(folder / name) for name in (MANIFEST_FILE, DROPPED_FILE)},
        "options": options.as_record(),
        "contract": contract.as_record(),
        "inputs": inputs,
    }
    atomic_write_json(folder / SIDECAR_FILE, record)
    return PartitionSummary(rel, options.dataset, contract.name, split, canonical_hz(hz), rows,
                            dropped.metadata.num_rows, mhash, by_reason)


def reason_counts(dropped: pq.ParquetFile) -> dict[str, int]:
    """Dropped rows per reason, sorted by reason, read a row group of one column at a time."""
    counts: dict[str, int] = {}
    for group in range(dropped.num_row_groups):
        column = dropped.read_row_group(group, columns=["reason"])["reason"]
        for item in pc.value_counts(column).to_pylist():
            counts[item["values"]] = counts.get(item["values"], 0) + int(item["counts"])
    return dict(sorted(counts.items()))


def release_record(sources: dict[str, Path], timelines: dict[str, Path]) -> dict[str, Any]:
    """``release.json`` for the partitions at ``sources`` (relative path -> folder) and the timeline folders.

    Every partition with its keys, counts and hashes (the sidecar's own sha256 included);
    per dataset the inputs, the recorded build options and the sha256 of every timeline
    file, so ``verify`` covers everything a build writes.
    """
    partitions = []
    datasets: dict[str, Any] = {}
    for rel in sorted(sources, key=sort_key):
        sidecar_path = sources[rel] / SIDECAR_FILE
        sidecar = _read_sidecar(sidecar_path)
        partitions.append(
            {
                "path": rel,
                **sidecar["partition"],
                "rows": sidecar["rows"],
                "dropped_rows": sidecar["dropped_rows"],
                "content_hash": sidecar["content_hash"],
                "dropped_content_hash": sidecar["dropped_content_hash"],
                "files": {**sidecar["files"], SIDECAR_FILE: file_sha256(sidecar_path)},
            }
        )
        name = sidecar["partition"]["dataset"]
        if name not in datasets:
            folder = timelines.get(name)
            build_path = folder / "build.json" if folder is not None else None
            files = {}
            if folder is not None:
                for file in TIMELINE_FILES:
                    if (folder / file).is_file():
                        files[file] = file_sha256(folder / file)
            datasets[name] = {
                "inputs": sidecar["inputs"],
                "build": load_json(build_path) if build_path is not None and build_path.is_file()
                else None,
                "files": files,
            }
    return {
        "tsfreq_version": __version__,
        "manifest_schema_version": MANIFEST_SCHEMA_VERSION,
        "datasets": datasets,
        "partitions": partitions,
    }


def write_release(out: Path) -> dict[str, Any]:
    """Rewrite ``out/release.json`` from every partition sidecar and timeline folder present in ``out``."""
    sources = {rel: out / rel for rel in list_partitions(out)}
    release = release_record(sources, {d: timeline_dir(out, d) for d in {dataset_of(r) for r in sources}})
    atomic_write_json(out / RELEASE_FILE, release)
    return release
