"""Timeline tables: finalising what an adapter built, and reading and writing them.

Adapters build their columns however suits the native format, then call
:func:`finalize_timeline`, which casts to :data:`tsfreq.schema.TIMELINE`, sorts by
(scene_id, t_us), numbers frames in time order and refuses tables that break the
invariants every operator relies on (one frame per timestamp per scene, no null times).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from tsfreq import __version__
from tsfreq.errors import InputError
from tsfreq.hashing import HASH_VERSION, content_hash
from tsfreq.io import atomic_write_json, file_sha256, write_parquet
from tsfreq.lazy import lazy_module
from tsfreq.paths import check_name
from tsfreq.schema import TIMELINE, TIMELINE_SCHEMA_VERSION, TRAJECTORY_FIELDS

if TYPE_CHECKING:
    import polars as pl
    import pyarrow.compute as pc
else:
    pl = lazy_module("polars")  # imported on first use (start-up time)
    pc = lazy_module("pyarrow.compute")


@dataclass
class IndexResult:
    """What an adapter hands to the operators: the timeline, its poses, and how it was made.

    Defined with the timeline (the core), not with the adapters, so that everything
    downstream depends on the timeline's module only.
    """

    dataset: str
    timeline: pa.Table  # tsfreq.schema.TIMELINE, sorted by (scene_id, frame)
    poses: pa.Table | None  # tsfreq.schema.POSES, sorted by (scene_id, t_us), or None
    fingerprint: dict[str, Any]  # content fingerprint of the native inputs (no absolute paths)
    skipped: dict[str, int] = field(default_factory=dict)  # counted, never silent
    notes: list[str] = field(default_factory=list)
    camera_roles: tuple[str, ...] | None = None  # the rig, where the dataset's registry entry cannot say


def finalize_timeline(table: pa.Table, origin: str) -> pa.Table:
    """Cast, sort and number frames; ``origin`` names the input in error messages."""
    missing = [name for name in TIMELINE.names if name not in table.column_names and name != "frame"]
    if missing:
        raise InputError(f"{origin}: adapter produced no column(s) {missing}")
    if table.num_rows and pc.any(pc.is_null(table["t_us"])).as_py():
        raise InputError(f"{origin}: frames without a timestamp")
    order = pc.sort_indices(table, sort_keys=[("scene_id", "ascending"), ("t_us", "ascending")])
    table = table.take(order)
    scene = pl.from_arrow(table.select(["scene_id", "t_us"]))
    assert isinstance(scene, pl.DataFrame)
    numbered = scene.with_columns(frame=pl.int_range(pl.len()).over("scene_id").cast(pl.Int32))
    dupes = numbered.filter(pl.struct("scene_id", "t_us").is_duplicated())
    if dupes.height:
        first = dupes.row(0, named=True)
        raise InputError(
            f"{origin}: {dupes.height} frames share a timestamp within a scene "
            f"(first: scene {first['scene_id']!r}, t_us {first['t_us']})"
        )
    if not table.num_rows:
        raise InputError(f"{origin}: no frames to index (empty input, or every frame skipped)")
    if numbered["frame"].max() == 0:
        raise InputError(
            f"{origin}: {table.num_rows} frame(s), but no scene has two frames, so the native frame "
            "rate is undefined"
        )
    columns = {name: table[name] for name in TIMELINE.names if name != "frame"}
    columns["frame"] = numbered["frame"].to_arrow()
    result = pa.table({name: columns[name] for name in TIMELINE.names}).cast(TIMELINE)
    return _finite_values(result, origin)


_SCALARS = ("speed", "vx", "vy", "ax", "ay", "x", "y", "yaw")


def _finite_values(table: pa.Table, origin: str) -> pa.Table:
    """Refuse infinities anywhere; NaN in ego state / pose columns becomes null ("not known").

    Adapters check their native values and name the record at fault; this is the last line
    that keeps a non-finite value out of every timeline, whatever the adapter.
    """
    for name in _SCALARS:
        column = table[name]
        if column.null_count == len(column):
            continue
        if pc.any(pc.is_inf(column)).as_py():
            raise InputError(f"{origin}: column {name!r} holds an infinite value at {_first_row(table, column)}")
        nan = pc.is_nan(column)
        if pc.any(nan).as_py():
            index = table.schema.get_field_index(name)
            table = table.set_column(index, table.schema.field(name), pc.if_else(nan, None, column))
    for name, fields in (("past", TRAJECTORY_FIELDS), ("future", TRAJECTORY_FIELDS)):
        points = pc.list_flatten(table[name])
        for point_field in fields:
            values = pc.struct_field(points, point_field)
            if pc.any(pc.invert(pc.is_finite(values))).as_py():
                raise InputError(f"{origin}: trajectory column {name!r} holds a non-finite {point_field!r} value")
    calibrations = pc.list_flatten(table["calibrations"])
    for matrix in ("intrinsic", "distortion", "extrinsic"):
        values = pc.list_flatten(pc.struct_field(calibrations, matrix))
        if pc.any(pc.invert(pc.is_finite(values))).as_py():
            raise InputError(f"{origin}: a camera calibration holds a non-finite {matrix!r} value")
    return table


def _first_row(table: pa.Table, column: pa.ChunkedArray) -> str:
    row = int(pc.indices_nonzero(pc.fill_null(pc.is_inf(column), False).combine_chunks()).to_numpy()[0])
    return f"scene {table['scene_id'][row].as_py()!r}, t_us {table['t_us'][row].as_py()}"


def native_rate_hz(timeline: pa.Table) -> float:
    """The dataset's native camera rate: 1 / median of all within-scene frame gaps."""
    frame = pl.from_arrow(timeline.select(["scene_id", "t_us"]))
    assert isinstance(frame, pl.DataFrame)
    gaps = frame.sort("scene_id", "t_us").select(pl.col("t_us").diff().over("scene_id")).drop_nulls()
    if gaps.height == 0:
        return float("nan")
    return float(1e6 / np.median(gaps.to_series().to_numpy()))


def timeline_dir(out: Path, dataset: str) -> Path:
    """``out/timeline/dataset=<d>``; a dataset name that is not a safe name is an InputError (never a path)."""
    return out / "timeline" / f"dataset={check_name(dataset, 'dataset', InputError)}"


STORED_FILES = ("timeline.parquet", "poses.parquet")
"""The Parquet files of a stored timeline folder, each hashed in its ``index.json``."""
RATE_TOLERANCE = 1e-5
"""Relative difference allowed between a recorded and a recomputed native rate (it is stored rounded)."""


def check_stored_timeline(folder: Path, record: dict[str, Any]) -> float:
    """Check a stored timeline folder's files against its (already typed) ``index.json``; the native rate.

    ``index.json`` is not trusted: every Parquet file present must be listed with its
    sha256, the timeline's frames, scenes and content hash (and the poses' rows and content
    hash) are recomputed from the rows, the rows' ``dataset`` must be the recorded one
    (a user timeline, recorded as ``timeline``, carries one name of its own), and the native
    rate is recomputed from the timestamps and returned, never taken from the record.
    Raises InputError naming the file and the fact that differs.
    """
    from tsfreq.hashing import content_hash_parquet

    index_path = folder / "index.json"
    files = record.get("files") or {}
    for name in STORED_FILES:
        present = (folder / name).is_file()
        if present and name not in files:
            raise InputError(f"{index_path}: field files: {name} is in the folder but not listed with its sha256; "
                             "index the inputs again")
        if name in files and not present:
            raise InputError(f"{folder / name}: listed in index.json but missing")
        if name in files and file_sha256(folder / name) != files[name]:
            raise InputError(f"{folder / name}: changed since it was indexed (sha256 differs from index.json); "
                             "index the inputs again")
    if "timeline.parquet" not in files:
        raise InputError(f"{index_path}: field files: expected timeline.parquet with its sha256, got "
                         f"{sorted(files)}")
    if record.get("poses") is not None and "poses.parquet" not in files:
        raise InputError(f"{index_path}: records {record['poses']} poses but lists no poses.parquet")
    timeline_path = folder / "timeline.parquet"
    try:
        import pyarrow.parquet as pq

        keys = pq.read_table(timeline_path, columns=["dataset", "scene_id", "t_us"])
        digest = content_hash_parquet(timeline_path)
    except (OSError, pa.ArrowException, KeyError) as exc:
        raise InputError(f"{timeline_path}: cannot be read as a timeline ({exc})") from None
    facts = {"frames": keys.num_rows, "scenes": len(pc.unique(keys["scene_id"])), "timeline_content_hash": digest}
    for field_name, value in facts.items():
        if record.get(field_name) != value:
            raise InputError(f"{index_path}: field {field_name}: the timeline's rows give {value!r}, index.json says "
                             f"{record.get(field_name)!r}; index the inputs again")
    names = pc.unique(keys["dataset"]).to_pylist()
    if len(names) != 1 or not isinstance(names[0], str):
        raise InputError(f"{timeline_path}: expected rows of one dataset, got {names[:5]}")
    check_name(names[0], f"{timeline_path}: dataset", InputError)
    if record.get("dataset") != "timeline" and names != [record.get("dataset")]:
        raise InputError(f"{timeline_path}: its rows are of dataset {names}, index.json says {record.get('dataset')!r} "
                         "(a relabelled timeline); index the inputs again")
    if "poses.parquet" in files:
        poses_path = folder / "poses.parquet"
        try:
            import pyarrow.parquet as pq

            rows = pq.ParquetFile(poses_path).metadata.num_rows
            poses_digest = content_hash_parquet(poses_path)
        except (OSError, pa.ArrowException) as exc:
            raise InputError(f"{poses_path}: cannot be read ({exc})") from None
        if rows != record.get("poses") or poses_digest != record.get("poses_content_hash"):
            raise InputError(f"{poses_path}: rows or content hash differ from index.json; index the inputs again")
    rate = native_rate_hz(keys)
    recorded = record.get("native_rate_hz")
    if not isinstance(recorded, int | float) or not abs(recorded - rate) <= RATE_TOLERANCE * max(rate, 1.0):
        raise InputError(f"{index_path}: field native_rate_hz: the timestamps give {rate:.6f} Hz, index.json says "
                         f"{recorded!r}; index the inputs again")
    return rate


def write_index(result: IndexResult, folder: Path, options: dict[str, Any]) -> dict[str, Any]:
    """Write timeline.parquet, poses.parquet (if any) and index.json into ``folder``.

    The Parquet writes and the content hashes of the timeline and the poses are four
    independent jobs over tables that are only read; they run on two threads (Parquet
    encoding, compression and hashing release the GIL), so with two free cores the tail
    takes about half as long as the four jobs one after another. Bytes and hashes are the
    same either way.
    """
    from concurrent.futures import ThreadPoolExecutor

    folder.mkdir(parents=True, exist_ok=True)
    tables = {"timeline.parquet": result.timeline}
    if result.poses is not None:
        tables["poses.parquet"] = result.poses

    def write(name: str) -> str:
        write_parquet(folder / name, tables[name])
        return file_sha256(folder / name)

    with ThreadPoolExecutor(max_workers=2) as pool:
        # longest first (measured at trainval scale: timeline hash, timeline write, poses write,
        # poses hash), so that each thread takes the next job as it frees up and both end together
        hashed = {"timeline.parquet": pool.submit(content_hash, result.timeline)}
        written = {name: pool.submit(write, name) for name in tables}
        if result.poses is not None:
            hashed["poses.parquet"] = pool.submit(content_hash, result.poses)
        record: dict[str, Any] = {
            "tsfreq_version": __version__,
            "timeline_schema_version": TIMELINE_SCHEMA_VERSION,
            "dataset": result.dataset,
            "frames": result.timeline.num_rows,
            "scenes": len(pc.unique(result.timeline["scene_id"])),
            "native_rate_hz": round(native_rate_hz(result.timeline), 6),
            "content_hash_version": HASH_VERSION,
            "timeline_content_hash": hashed["timeline.parquet"].result(),
            "fingerprint": result.fingerprint,
            "skipped": dict(sorted(result.skipped.items())),
            "notes": result.notes,
            "options": options,
        }
        if result.camera_roles is not None:  # a user timeline's rig, so a build from this folder sees it too
            record["camera_roles"] = list(result.camera_roles)
        if result.poses is not None:
            record["poses"] = result.poses.num_rows
            record["poses_content_hash"] = hashed["poses.parquet"].result()
        files = {name: future.result() for name, future in written.items()}
    record["files"] = files
    atomic_write_json(folder / "index.json", record)
    return record
