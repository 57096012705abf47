"""Bring your own dataset: a user-written timeline (``--dataset timeline --root FILE_OR_DIR``).

The input is a Parquet ``timeline.parquet`` following docs/timeline.md (the root is that
file, or a folder holding it), optionally with a ``poses.parquet`` beside it. This adapter
only validates, strictly, and hands the table to the same tail as every native adapter, so
everything downstream runs unchanged: a timeline exported from a native dataset (for example
``tsfreq index``'s ``OUT/timeline/dataset=<d>/``) gives the same manifests as that dataset.

Checked, each a named InputError: required columns present (``dataset``, ``scene_id``,
``t_us``; every other TIMELINE column may be absent and is then null, ``command``
``unknown``), every column castable to its TIMELINE type, one non-null dataset name, no null
scene or time, rows sorted by (scene_id, t_us) (an unsorted file is refused, not re-sorted,
because its frame numbers would not mean what the writer meant), no time repeated within a
scene, a ``frame`` column (if given) equal to 0, 1, ... per scene, a ``split`` column (if
given) of ``train``/``val`` only, and no NaN or infinite value in ego state, pose,
trajectory or calibration columns. ``poses.parquet`` gets the same checks against POSES.

Splits: ``--option split=auto`` (default) keeps the file's ``split`` column when it has one,
else the hash split; ``hash`` ignores the column; a ``--split-file`` always wins.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tsfreq.adapters import ADAPTERS, IndexOptions, IndexResult
from tsfreq.adapters.base import Adapter, Frames, Skips
from tsfreq.adapters.options import AdapterOptions, option
from tsfreq.errors import InputError
from tsfreq.paths import Confinement, check_name
from tsfreq.schema import CAMERA_ROLES, POSES, TIMELINE, TRAJECTORY_FIELDS
from tsfreq.splits import SPLITS

DATASET = "timeline"
REQUIRED = ("dataset", "scene_id", "t_us")
POSE_REQUIRED = ("dataset", "scene_id", "t_us")
FLOATS = ("speed", "vx", "vy", "ax", "ay", "x", "y", "yaw")
POSE_FLOATS = ("x", "y", "z", "yaw", "vx", "vy", "ax", "ay")


@dataclass(frozen=True)
class TimelineOptions(AdapterOptions):
    """Options of the user-timeline adapter."""

    dataset: ClassVar[str] = DATASET
    split: str = option("auto", "auto: the file's split column if any, else the hash split; hash",
                        choices=("auto", "hash"))


@dataclass
class TimelineFiles:
    timeline: Path
    poses: Path | None


class TimelineAdapter(Adapter):
    """A timeline (and poses) written by the user, validated strictly."""

    name = DATASET
    options_class = TimelineOptions

    def discover(self, root: Path, options: IndexOptions, settings: Any) -> TimelineFiles:
        if root.is_dir() or not root.exists():
            folder, name = root, "timeline.parquet"
        else:
            folder, name = root.parent, root.name
        if not folder.is_dir():
            raise InputError(f"{root}: no timeline here (a timeline.parquet, or a folder holding one)")
        confinement = Confinement(folder, options.follow_symlinks)
        timeline = confinement.file(name, "the timeline")
        poses = folder / "poses.parquet"
        return TimelineFiles(timeline, confinement.file("poses.parquet", "the poses") if poses.exists() else None)

    def read(self, inputs: TimelineFiles, options: IndexOptions, settings: Any, skip: Skips) -> Frames:
        table = _read_timeline(inputs.timeline)
        poses = _read_poses(inputs.poses, table) if inputs.poses is not None else None
        split_column = "split" in table.column_names
        official = None
        if split_column and settings.split == "auto":
            unique = table.select(["scene_id", "split"]).group_by(["scene_id", "split"], use_threads=False)
            pairs = unique.aggregate([])
            official = dict(zip(pairs["scene_id"].to_pylist(), pairs["split"].to_pylist(), strict=True))
            if len(official) != pairs.num_rows:
                raise InputError(f"{inputs.timeline}: a scene has rows in more than one split")
        if split_column:
            table = table.drop_columns(["split"])
        notes = [f"user timeline {inputs.timeline.name}" + (" with poses" if poses is not None else "")]
        return Frames(table, poses, str(inputs.timeline), notes, official_splits=official)

    def fingerprint(self, inputs: TimelineFiles, options: IndexOptions, settings: Any, frames: Frames | None) -> dict[str, Any]:
        files = {"timeline.parquet": inputs.timeline, "poses.parquet": inputs.poses}
        return {name: _digest(path) for name, path in files.items() if path is not None}

    def index(self, root: Path, options: IndexOptions) -> IndexResult:
        result = super().index(root, options)
        names = pc.unique(result.timeline["dataset"]).to_pylist()
        info = ADAPTERS.get(names[0]) if names else None
        roles = {c["role"] for cams in result.timeline["cameras"].to_pylist() if cams for c in cams}
        result.camera_roles = info.camera_roles if info is not None else tuple(r for r in CAMERA_ROLES if r in roles)
        return result


ADAPTER = TimelineAdapter()


def index_dataset(root: Path, options: IndexOptions) -> IndexResult:
    """Validate the user timeline at ``root`` (a file, or a folder with timeline.parquet)."""
    return ADAPTER.index(Path(root), options)


def _digest(path: Path) -> dict[str, Any]:
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
            size += len(block)
    return {"bytes": size, "sha256": digest.hexdigest()}


def _read_parquet(path: Path) -> pa.Table:
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{path}: not a readable Parquet file ({exc})") from None


def _cast(table: pa.Table, schema: pa.Schema, path: Path, required: tuple[str, ...]) -> pa.Table:
    missing = [name for name in required if name not in table.column_names]
    if missing:
        raise InputError(f"{path}: missing required column(s) {missing}; see docs/timeline.md")
    unknown = [name for name in table.column_names if name not in schema.names]
    if unknown:
        raise InputError(f"{path}: unknown column(s) {unknown}; the columns are {schema.names}")
    columns = {}
    for name in schema.names:
        target = schema.field(name).type
        if name not in table.column_names:
            continue
        try:
            columns[name] = table[name].cast(target)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
            raise InputError(
                f"{path}: column {name!r} of type {table[name].type} is not {target} ({exc})"
            ) from None
    return pa.table(columns)


def _first(table: pa.Table, mask: pa.ChunkedArray | pa.Array) -> str:
    row = int(pc.indices_nonzero(pc.fill_null(mask, False)).to_numpy()[0])
    scene = table["scene_id"][row].as_py() if "scene_id" in table.column_names else None
    return f"row {row} (scene {scene!r}, t_us {table['t_us'][row].as_py()})"


def _common_checks(table: pa.Table, path: Path, floats: tuple[str, ...]) -> None:
    for name in ("dataset", "scene_id", "t_us"):
        if table[name].null_count:
            raise InputError(f"{path}: column {name!r} is null at {_first(table, pc.is_null(table[name]))}")
    datasets = pc.unique(table["dataset"]).to_pylist()
    if len(datasets) > 1:
        raise InputError(f"{path}: one dataset per timeline, found {datasets}")
    if table.num_rows > 1:
        scene, t = table["scene_id"], table["t_us"]
        prev_scene, next_scene = scene.slice(0, len(scene) - 1), scene.slice(1)
        prev_t, next_t = t.slice(0, len(t) - 1), t.slice(1)
        backwards = pc.or_(
            pc.less(next_scene, prev_scene), pc.and_(pc.equal(next_scene, prev_scene), pc.less(next_t, prev_t))
        )
        if pc.any(backwards).as_py():
            row = int(pc.indices_nonzero(backwards.combine_chunks() if isinstance(backwards, pa.ChunkedArray)
                                         else backwards).to_numpy()[0]) + 1
            raise InputError(
                f"{path}: rows are not sorted by (scene_id, t_us): row {row} (scene "
                f"{scene[row].as_py()!r}, t_us {t[row].as_py()}) comes after scene {scene[row - 1].as_py()!r}, "
                f"t_us {t[row - 1].as_py()}"
            )
        repeated = pc.and_(pc.equal(next_scene, prev_scene), pc.equal(next_t, prev_t))
        if pc.any(repeated).as_py():
            row = int(pc.indices_nonzero(repeated.combine_chunks() if isinstance(repeated, pa.ChunkedArray)
                                         else repeated).to_numpy()[0]) + 1
            raise InputError(f"{path}: time repeated within a scene at row {row} "
                             f"(scene {scene[row].as_py()!r}, t_us {t[row].as_py()})")
    for name in floats:
        if name in table.column_names:
            bad = pc.invert(pc.is_finite(table[name]))
            if pc.any(bad).as_py():
                raise InputError(f"{path}: column {name!r} is not finite at {_first(table, bad)}")


def _read_timeline(path: Path) -> pa.Table:
    table = _cast(_read_parquet(path), TIMELINE, path, REQUIRED)
    if not table.num_rows:
        raise InputError(f"{path}: the timeline has no rows")
    _common_checks(table, path, FLOATS)
    if "split" in table.column_names:
        wrong = pc.invert(pc.is_in(table["split"], value_set=pa.array(SPLITS)))
        if pc.any(pc.fill_null(wrong, True)).as_py():
            raise InputError(f"{path}: split must be one of {', '.join(SPLITS)}; not at {_first(table, wrong)}")
    check_name(table["dataset"][0].as_py(), f"{path}: column 'dataset'", InputError)  # it names folders
    for name in ("past", "future"):
        if name in table.column_names:
            points = pc.list_flatten(table[name])
            for field_name in TRAJECTORY_FIELDS:
                if pc.any(pc.invert(pc.is_finite(pc.struct_field(points, field_name)))).as_py():
                    raise InputError(f"{path}: column {name!r} has a non-finite {field_name!r} value")
            _check_time_signs(table, name, path)
    if "cameras" in table.column_names:
        _check_cameras(table, path)
    if "calibrations" in table.column_names:
        calibrations = pc.list_flatten(table["calibrations"])
        for matrix in ("intrinsic", "distortion", "extrinsic"):
            if pc.any(pc.invert(pc.is_finite(pc.list_flatten(pc.struct_field(calibrations, matrix))))).as_py():
                raise InputError(f"{path}: column 'calibrations' has a non-finite {matrix!r} value")
        _check_calibrations(table, path)
    defaults: dict[str, Any] = {"command": pa.repeat(pa.scalar("unknown"), table.num_rows)}
    for name in TIMELINE.names:
        if name not in table.column_names and name not in ("frame", "split"):
            column = defaults.get(name, pa.nulls(table.num_rows, TIMELINE.field(name).type))
            table = table.append_column(TIMELINE.field(name), column)
    if "frame" in table.column_names:  # the rows are sorted, so the numbering is a per-scene row count
        given = table["frame"]
        table = table.drop_columns(["frame"])
        starts = pc.not_equal(table["scene_id"].slice(1), table["scene_id"].slice(0, table.num_rows - 1))
        first = np.r_[0, np.flatnonzero(starts.to_numpy(zero_copy_only=False)) + 1]
        lengths = np.diff(np.r_[first, table.num_rows])
        expected = pa.array(np.arange(table.num_rows) - np.repeat(first, lengths), pa.int32())
        differs = pc.not_equal(given, expected)
        if pc.any(pc.fill_null(differs, True)).as_py():
            raise InputError(f"{path}: column 'frame' is not 0, 1, ... per scene at {_first(table, differs)}")
    return table


UNSAFE_URI = r"^$|^/|^[A-Za-z]:|\\|\x00|(^|/)\.\.(/|$)"
"""A camera uri that is empty, absolute, drive-lettered, holds a backslash or NUL, or climbs with ``..``."""


def _bad_row(table: pa.Table, column: str, bad: pa.Array | pa.ChunkedArray, path: Path, what: str) -> None:
    """Raise naming the first timeline row whose ``column`` list holds an element where ``bad`` is true."""
    if isinstance(bad, pa.ChunkedArray):
        bad = bad.combine_chunks()
    hits = pc.indices_nonzero(pc.fill_null(bad, True)).to_numpy()
    if not len(hits):
        return
    parents = pc.list_parent_indices(table[column]).to_numpy()
    element = int(hits[0])
    row = int(parents[element])
    raise InputError(f"{path}: column {column!r}: {what} at row {row} (scene {table['scene_id'][row].as_py()!r}, "
                     f"t_us {table['t_us'][row].as_py()})")


def _check_cameras(table: pa.Table, path: Path) -> None:
    """The checks the native adapters apply to what they produce: docs/timeline.md's camera rules."""
    cameras = pc.list_flatten(table["cameras"])
    if not len(cameras):
        return
    uri = pc.struct_field(cameras, "uri")
    _bad_row(table, "cameras", pc.is_null(uri), path, "a camera without a uri")
    _bad_row(table, "cameras", pc.match_substring_regex(uri, UNSAFE_URI), path,
             "a uri that is not a relative path inside the dataset root (absolute, empty, or with '..')")
    for size in ("width", "height"):
        values = pc.struct_field(cameras, size)
        _bad_row(table, "cameras", pc.and_kleene(pc.is_valid(values), pc.less_equal(values, 0)), path,
                 f"a non-positive {size}")
    offset, length = pc.struct_field(cameras, "byte_offset"), pc.struct_field(cameras, "byte_length")
    _bad_row(table, "cameras", pc.not_equal(pc.is_null(offset), pc.is_null(length)), path,
             "a byte range with only one of byte_offset / byte_length")
    _bad_row(table, "cameras", pc.and_kleene(pc.is_valid(offset), pc.less(offset, 0)), path, "a negative byte_offset")
    _bad_row(table, "cameras", pc.and_kleene(pc.is_valid(length), pc.less_equal(length, 0)), path,
             "a non-positive byte_length")
    roles = pc.struct_field(cameras, "role")
    _bad_row(table, "cameras", pc.and_kleene(pc.is_valid(roles), pc.invert(pc.is_in(roles, pa.array(CAMERA_ROLES)))),
             path, f"a role not in {list(CAMERA_ROLES)}")


def _check_calibrations(table: pa.Table, path: Path) -> None:
    """Calibration shapes: K has 9 values (3x3), the extrinsic 16 (4x4); sizes positive."""
    calibrations = pc.list_flatten(table["calibrations"])
    if not len(calibrations):
        return
    for matrix, count in (("intrinsic", 9), ("extrinsic", 16)):
        values = pc.struct_field(calibrations, matrix)
        _bad_row(table, "calibrations", pc.not_equal(pc.fill_null(pc.list_value_length(values), 0), count), path,
                 f"a {matrix} of other than {count} values")
    for size in ("width", "height"):
        values = pc.struct_field(calibrations, size)
        _bad_row(table, "calibrations", pc.and_kleene(pc.is_valid(values), pc.less_equal(values, 0)), path,
                 f"a non-positive {size}")


def _check_time_signs(table: pa.Table, name: str, path: Path) -> None:
    """Past points have ``dt_s <= 0``, future points ``dt_s > 0`` (docs/timeline.md)."""
    dt = pc.struct_field(pc.list_flatten(table[name]), "dt_s")
    if not len(dt):
        return
    wrong = pc.greater(dt, 0.0) if name == "past" else pc.less_equal(dt, 0.0)
    _bad_row(table, name, pc.or_kleene(pc.is_null(dt), wrong), path,
             f"a point without dt_s or with dt_s {'> 0' if name == 'past' else '<= 0'}")


def _read_poses(path: Path, timeline: pa.Table) -> pa.Table:
    table = _cast(_read_parquet(path), POSES, path, POSE_REQUIRED)
    if table.num_rows:
        _common_checks(table, path, POSE_FLOATS)
        if not pc.all(pc.is_in(table["dataset"], value_set=pc.unique(timeline["dataset"]))).as_py():
            raise InputError(f"{path}: its dataset differs from the timeline's")
    for name in POSES.names:
        if name not in table.column_names:
            table = table.append_column(POSES.field(name), pa.nulls(table.num_rows, POSES.field(name).type))
    return table.select(POSES.names).cast(POSES)
