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
    return out / "timeline" / f"dataset={dataset}"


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
