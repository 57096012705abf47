"""nuScenes adapter: ``<root>/v1.0-*/`` JSON tables in, one timeline frame per CAM_FRONT record out.

Reading. Only the columns used are read, with DuckDB's ``read_json`` (explicit columns, so no
type sniffing and no Python objects per record). DuckDB scans one JSON array with one thread,
so ``sample_data`` and ``ego_pose`` (the two big tables: 1.3 GB and 0.5 GB at trainval scale)
are scanned concurrently by two DuckDB instances while the small tables, the CAN-bus files
and the fingerprint hashes are handled beside them. The references of sample_data (to its
ego pose, calibrated sensor and sample) come out of the scan as DuckDB's 64-bit hashes of the
token strings and are joined in NumPy by sort and binary search, far cheaper in time and memory
than carrying and hash-joining 2.6 M strings per column (see ``_join`` for why this is exact).
The dense pose track and the frames' camera lists are then built side by side, and transparent
huge pages are off for the process while indexing (``_without_transparent_huge_pages``). The
devkit is never imported.

Frames. Every camera ``sample_data`` record (keyframes and sweeps) is considered. A frame is a
CAM_FRONT record; its time is that record's timestamp. Each other camera joins the frame with
the record that is *mutually* nearest: the record nearest to the CAM_FRONT time whose own
nearest CAM_FRONT record is this one, within ``group_tolerance_s`` (default half the nominal
1/12 s period, 41.7 ms; the six cameras fire within about 25 ms of CAM_FRONT). A record is
therefore used at most once and never lent to a neighbouring cycle: a dropped sweep leaves
its camera absent from that frame (and a dropped CAM_FRONT leaves a real gap in the
timeline), and the orphaned records are counted in ``skipped``. Each camera keeps its own
timestamp, size and ``filename`` (relative to the root; names escaping it are refused), and
its calibration (K row-major; 4x4 camera-to-ego from translation + quaternion [w, x, y, z];
no distortion: nuScenes images are undistorted). ``prev``/``next`` chains are not followed:
per-sensor timestamp order is the same sequence and needs no per-record walk.

Poses. Every ego_pose record referenced by a ``sample_data`` record (cameras, lidar and radar)
belongs to the scene of that record's sample (``sample_data -> sample -> scene``), which is
exact; unreferenced poses cannot be placed and are counted. The POSES table is that dense track
per scene, one row per distinct timestamp. A frame's x, y, yaw are its CAM_FRONT record's own
ego pose.

Ego state (vx, vy, ax, ay in the ego frame, speed). From ``can_bus/<scene>_pose.json`` (vel and
accel, interpolated linearly) where the file covers the time; otherwise from the pose track by
finite differences over the poses within +-``diff_half_window_s`` (default 0.25 s, truncated
at the scene's ends): velocity as the chord slope, acceleration as the second difference, both
rotated into the ego frame at the pose's yaw. Both are computed at every pose of the POSES table;
a frame takes the values at its CAM_FRONT pose.

Command. The pose track at ``t + command_horizon_s`` (default 3 s), in the frame's ego frame
(x forward, y left): lateral offset >= ``command_threshold_m`` (default 2 m) is ``left``,
<= -threshold ``right``, otherwise ``straight``; ``unknown`` where the track ends before the
horizon. ``command_source`` names the rule, e.g. ``future_lateral_2m_3s``. ``past``/``future``
stay null: nuScenes ships no embedded trajectories (the operators use the pose table).

Splits come from ``options.split_file`` (scene names per split) or the deterministic default;
scenes a split file does not list are left out and counted.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import duckdb
import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc

from tsfreq import geometry
from tsfreq.adapters import ADAPTERS, IndexOptions, IndexResult
from tsfreq.adapters.base import Adapter, Frames, Skips, digest_name, file_digest, new_digest
from tsfreq.adapters.nuscenes_splits import official_splits
from tsfreq.adapters.options import SPLIT_MODES, AdapterOptions, option
from tsfreq.errors import InputError
from tsfreq.lazy import lazy_module
from tsfreq.paths import Confinement
from tsfreq.schema import CALIBRATION, CAMERA, COMMANDS, POSES, TIMELINE, TRAJECTORY_POINT
from tsfreq.timeline import finalize_timeline

if TYPE_CHECKING:
    import polars as pl
else:
    pl = lazy_module("polars")  # imported on first use (start-up time)

DATASET = "nuscenes"
NOMINAL_PERIOD_S = 1.0 / 12.0
ANCHOR_CHANNEL = "CAM_FRONT"
CHANNEL_ROLES = {
    "CAM_FRONT": "front",
    "CAM_FRONT_LEFT": "front_left",
    "CAM_FRONT_RIGHT": "front_right",
    "CAM_BACK_LEFT": "rear_left",
    "CAM_BACK": "rear",
    "CAM_BACK_RIGHT": "rear_right",
}
ROLE_ORDER = ADAPTERS[DATASET].camera_roles
TABLES_READ = ("sensor", "calibrated_sensor", "scene", "sample", "sample_data", "ego_pose")
CAN_POSE_MAX_GAP_US = 500_000  # CAN samples further apart than this do not bracket a frame time

_PR_SET_THP_DISABLE, _PR_GET_THP_DISABLE = 41, 42  # prctl(2) options, Linux >= 3.15
_CHUNK = 1 << 17  # rows per slice in the vectorised passes over millions of records
_SCENE_SHIFT = 42  # (scene << 42) + µs since the scene's base time: one sortable int64 per (scene, t)
_SCENE_MARGIN_US = 1 << 34  # ~4.8 h of room before a scene's first record (CAN runs a little early)
_SCENE_SPAN_US = 1 << 41  # a scene may span ~25 days before its keys would collide

# yaw = atan2(YAW_Y, YAW_X) of the rotation quaternion (w, x, y, z) = r[1..4]: the scan does the
# products and sums (IEEE operations, one vectorised operator each), tsfreq.geometry the atan2
# (DuckDB's atan2 is the C library's, whose last bits differ between machines)
_YAW_Y_SQL = "2 * (r[1] * r[4] + r[2] * r[3])"
_YAW_X_SQL = "r[1] * r[1] + r[2] * r[2] - r[3] * r[3] - r[4] * r[4]"

_COLUMNS: dict[str, dict[str, str]] = {
    "sensor": {"token": "VARCHAR", "channel": "VARCHAR", "modality": "VARCHAR"},
    "calibrated_sensor": {
        "token": "VARCHAR",
        "sensor_token": "VARCHAR",
        "translation": "DOUBLE[]",
        "rotation": "DOUBLE[]",
        "camera_intrinsic": "DOUBLE[][]",
    },
    "scene": {"token": "VARCHAR", "name": "VARCHAR"},
    "sample": {"token": "VARCHAR", "scene_token": "VARCHAR"},
    "sample_data": {
        "token": "VARCHAR",
        "sample_token": "VARCHAR",
        "ego_pose_token": "VARCHAR",
        "calibrated_sensor_token": "VARCHAR",
        "timestamp": "BIGINT",
        "filename": "VARCHAR",
        "width": "INTEGER",
        "height": "INTEGER",
    },
    "ego_pose": {
        "token": "VARCHAR",
        "timestamp": "BIGINT",
        "translation": "DOUBLE[]",
        "rotation": "DOUBLE[]",
    },
}
_REQUIRED: dict[str, tuple[str, ...]] = {
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation"),
    "scene": ("token", "name"),
    "sample": ("token", "scene_token"),
    "sample_data": ("sample_key", "ego_pose_key", "calibrated_sensor_key", "timestamp"),
    "ego_pose": ("key", "timestamp", "x", "y", "z", "yaw"),
}


@dataclass(frozen=True)
class NuScenesOptions(AdapterOptions):
    """The adapter's own options (``IndexOptions.extra``), with their documented defaults."""

    dataset: ClassVar[str] = DATASET
    version: str | None = option(None, "which v1.0-* folder, when the root holds several (e.g. mini)")
    group_tolerance_s: float = option(
        0.5 * NOMINAL_PERIOD_S, "max time between CAM_FRONT and a joining camera record (s)", low=0, high=1.0
    )
    command_horizon_s: float = option(3.0, "look-ahead of the command rule (s)", low=0, high=60.0)
    command_threshold_m: float = option(2.0, "lateral offset at the horizon that makes a turn (m)", low=0)
    diff_half_window_s: float = option(
        0.25, "half window of the pose-track finite differences (s)", low=0, high=10.0
    )
    split: str = option("hash", "hash (default), official (the release's scene lists, shipped) or auto (official "
                        "where the lists cover the scenes)", choices=SPLIT_MODES)

    @property
    def command_source(self) -> str:
        return f"future_lateral_{self.command_threshold_m:g}m_{self.command_horizon_s:g}s"


@dataclass
class _Found:
    """The files one index reads, found and confined by :meth:`NuScenesAdapter.discover`."""

    root: Path
    folder: Path  # the v1.0-* folder
    paths: dict[str, Path]  # table name -> file
    can_files: list[Path]  # this version's CAN-bus pose files


class NuScenesAdapter(Adapter):
    """nuScenes: the ``v1.0-*`` JSON tables and ``can_bus/`` (see the module docstring)."""

    name = DATASET
    options_class = NuScenesOptions

    def index(self, root: Path, options: IndexOptions) -> IndexResult:
        with _without_transparent_huge_pages():
            result = super().index(root, options)
        _trim_heap()
        return result

    def discover(self, root: Path, options: IndexOptions, settings: Any) -> _Found:
        folder = _version_folder(root, settings.version)
        paths = {name: folder / f"{name}.json" for name in TABLES_READ}
        confinement = Confinement(root, options.follow_symlinks)
        for path in paths.values():
            if not os.path.lexists(path):
                raise InputError(f"{path}: table missing")
            confinement.path(path)  # a regular file inside the root, or a named error
        # the CAN expansion ships every scene of the release; read (and fingerprint) only this version's
        names = _scene_names(paths["scene"])
        can_dir = root / "can_bus"
        can_files = sorted(
            path
            for path in (can_dir.glob("scene-*_pose.json") if can_dir.is_dir() else [])
            if path.name.removesuffix("_pose.json") in names
        )
        for path in can_files:
            confinement.path(path)
        return _Found(root, folder, paths, can_files)

    def read(self, inputs: _Found, options: IndexOptions, settings: Any, skip: Skips) -> Frames:
        return _read(inputs, options, settings, skip)

    def fingerprint(self, inputs: _Found, options: IndexOptions, settings: Any, frames: Frames | None) -> dict[str, Any]:
        if frames is not None:
            return dict(frames.state)
        files = [*inputs.paths.values(), *inputs.can_files]
        with ThreadPoolExecutor(max_workers=2) as pool:
            digests = dict(zip(files, pool.map(file_digest, files), strict=True))
        return _fingerprint(inputs.root, inputs.folder, inputs.paths, inputs.can_files, digests)

    def finalize(self, table: pa.Table, origin: str) -> pa.Table:
        columns = {name: _single_chunk(table[name]) for name in table.column_names}
        return _finalize(columns, ("cameras", "calibrations"), origin)


def _scene_names(path: Path) -> set[str]:
    """The scene names of scene.json (a small table), to pick this version's CAN files.

    A malformed file gives no names here; the typed scan of the read reports it, naming the record.
    """
    try:
        records = orjson.loads(path.read_bytes())
    except (OSError, orjson.JSONDecodeError):
        return set()
    if not isinstance(records, list):
        return set()
    return {r["name"] for r in records if isinstance(r, dict) and isinstance(r.get("name"), str)}


ADAPTER = NuScenesAdapter()


def index_dataset(root: Path, options: IndexOptions) -> IndexResult:
    """Read the nuScenes tables under ``root`` into a timeline and a dense pose table."""
    return ADAPTER.index(Path(root), options)


@contextlib.contextmanager
def _without_transparent_huge_pages() -> Iterator[None]:
    """On Linux, no transparent huge pages for this process while indexing; the setting is restored.

    Indexing trainval allocates and frees gigabytes of short-lived buffers (DuckDB, Arrow, NumPy).
    Where THP is ``always``, first touches fault in and zero whole 2 MiB pages, again and again
    as allocators hand memory back in smaller pieces: measured on the 2-core development VM it
    multiplied kernel time by five and wall time by two. The flag changes nothing but speed.
    """
    prctl = _prctl()
    previous = prctl(_PR_GET_THP_DISABLE, 0, 0, 0, 0) if prctl is not None else -1
    if prctl is None or previous < 0 or prctl(_PR_SET_THP_DISABLE, 1, 0, 0, 0) != 0:
        yield
        return
    try:
        yield
    finally:
        prctl(_PR_SET_THP_DISABLE, previous, 0, 0, 0)


def _trim_heap() -> None:
    """Hand the C heap's free memory back to the system (glibc ``malloc_trim``), where there is one.

    Indexing frees hundreds of megabytes of NumPy and DuckDB temporaries; glibc keeps much of
    that mapped, and the Parquet write that follows would stack its own buffers on top. Measured
    at 85 scenes: 42 MiB returned in a few milliseconds. Changes nothing but the process's RSS.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # not glibc (e.g. musl)
        return
    trim(0)


def _prctl() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


def _read(found: _Found, options: IndexOptions, settings: NuScenesOptions, skip: Skips) -> Frames:
    try:
        inputs, records = _inputs_and_records(found, hashed=True)
    except _HashCollision:  # two distinct tokens share a 64-bit hash: join on the strings instead
        inputs, records = _inputs_and_records(found, hashed=False)
    _trim_heap()  # the scans' buffers
    skipped: dict[str, int] = {}
    pose_skipped: dict[str, int] = {}
    cameras = _camera_records(records, inputs, skipped)
    # the dense pose track (with its ego state) and the frames' camera lists are independent:
    # build them side by side (NumPy, Arrow and Polars release the GIL)
    with ThreadPoolExecutor(max_workers=1) as pool:
        track = pool.submit(_pose_pipeline, records, inputs, settings, pose_skipped)
        frames = _group_frames(cameras, settings.group_tolerance_s, skipped)
        lists = _camera_lists(inputs, cameras, frames)
        poses, pose_state, can = track.result()
    skipped.update(pose_skipped)
    skip.update(skipped)
    inputs.release_big_tables()
    _trim_heap()
    table = _timeline(inputs, records, cameras, frames, lists, poses, pose_state, settings)

    notes = [
        f"frames: one per {ANCHOR_CHANNEL} record; the other cameras join one-to-one (mutually nearest "
        f"records) within {settings.group_tolerance_s * 1e3:.1f} ms",
        f"ego state: CAN-bus pose messages for {can.scenes} of {len(records.scene_names)} scenes, "
        f"elsewhere pose-track differences over +-{settings.diff_half_window_s:g} s",
        f"command: {settings.command_source} (lateral offset of the pose track at the horizon)",
    ]
    if options.on_corrupt != "error":
        notes.append("on_corrupt has no effect for nuScenes: a malformed table is always an error")
    return Frames(
        table=table,
        poses=_pose_table(poses, pose_state, records.scene_names),
        origin=str(inputs.paths["sample_data"].parent),
        notes=notes,
        state=inputs.fingerprint,
        official_splits=official_splits(found.folder.name, records.scene_names),
    )


# --------------------------------------------------------------------------- reading


class _HashCollision(Exception):
    """Two different tokens of one table share a 64-bit hash: redo the joins on the strings."""


@dataclass
class _Inputs:
    """Everything read from disk. The two big tables are trimmed once resolved, to bound memory."""

    sensor: pa.Table
    calibrated_sensor: pa.Table
    scene: pa.Table
    sample: pa.Table
    sample_data: pa.Table
    ego_pose: pa.Table
    can: pa.Table  # scene name, utime, vx, vy, ax, ay (possibly empty)
    fingerprint: dict[str, Any]
    paths: dict[str, Path]

    def release_big_tables(self) -> None:
        """Keep only the sample_data tokens (the frames' source ids); drop everything else big."""
        self.sample_data = self.sample_data.select(["token"])
        self.ego_pose = self.ego_pose.schema.empty_table()


def _version_folder(root: Path, version: str | None) -> Path:
    """The ``v1.0-*`` folder to read: the one named by ``version``, or the only one present."""
    if not root.is_dir():
        raise InputError(f"{root}: dataset root not found")
    if version is not None:
        name = version if version.startswith("v1.0-") else f"v1.0-{version}"
        folder = root / name
        if not (folder / "sample_data.json").is_file():
            raise InputError(f"{folder}: no nuScenes tables here (option version={version!r})")
        return folder
    found = sorted(p for p in root.glob("v1.0-*") if (p / "sample_data.json").is_file())
    if not found:
        raise InputError(f"{root}: no v1.0-*/sample_data.json here (not a nuScenes root)")
    if len(found) > 1:
        names = ", ".join(p.name for p in found)
        raise InputError(
            f"{root}: several nuScenes versions ({names}); choose one with the option version=NAME"
        )
    return found[0]


def _inputs_and_records(found: _Found, hashed: bool) -> tuple[_Inputs, _Records]:
    """Read and resolve. sample_data's token-uniqueness check runs beside the ego_pose scan and the
    joins, off the read's long pole (0.2 s at trainval scale), and a repeated token is reported
    before any error those raise, in the order of the checks when it ran inside the scan."""
    with ThreadPoolExecutor(max_workers=1) as checks:
        inputs, token_check = _read_inputs(found, hashed, checks)
        try:
            records = _resolve_records(inputs)
        except BaseException:
            token_check.result()
            raise
        token_check.result()
    return inputs, records


def _read_inputs(found: _Found, hashed: bool, checks: ThreadPoolExecutor) -> tuple[_Inputs, Future[None]]:
    """All inputs; the two big scans run concurrently with the hashes, small tables and CAN files."""
    small = _connect()  # one instance for the small tables and CAN (opening one costs 20-50 ms)
    try:
        return _read_all(found, hashed, small, checks)
    finally:
        small.close()


def _read_all(
    found: _Found, hashed: bool, small: duckdb.DuckDBPyConnection, checks: ThreadPoolExecutor
) -> tuple[_Inputs, Future[None]]:
    root, folder, paths, can_files = found.root, found.folder, found.paths, found.can_files
    sensor = _scan(paths["sensor"], "sensor", hashed, con=small)
    calibrated_sensor = _scan(paths["calibrated_sensor"], "calibrated_sensor", hashed, con=small)
    scene = _scan(paths["scene"], "scene", hashed, con=small)
    cameras = pl.DataFrame(pl.from_arrow(sensor.select(["token", "channel"]))).filter(
        pl.col("channel").is_in(list(CHANNEL_ROLES))
    )
    camera_cs = pl.DataFrame(pl.from_arrow(calibrated_sensor.select(["token", "sensor_token"]))).filter(
        pl.col("sensor_token").is_in(cameras["token"].implode())
    )
    with ThreadPoolExecutor(max_workers=2) as pool:
        sample_data = pool.submit(
            _scan, paths["sample_data"], "sample_data", hashed, camera_cs["token"].to_arrow()
        )
        ego_pose = pool.submit(_scan, paths["ego_pose"], "ego_pose", hashed)
        digests = {path: pool.submit(file_digest, path) for path in [*paths.values(), *can_files]}
        sample = _scan(paths["sample"], "sample", hashed, con=small)
        can = _read_can(can_files, small)
        hashes = {path: future.result() for path, future in digests.items()}
        sample_data_table = sample_data.result()
        token_check = checks.submit(_check_unique_tokens, sample_data_table, paths["sample_data"])
        try:
            ego_pose_table = ego_pose.result()
        except BaseException:
            token_check.result()  # a repeated sample_data token is reported first
            raise
        inputs = _Inputs(
            sensor=sensor,
            calibrated_sensor=calibrated_sensor,
            scene=scene,
            sample=sample,
            sample_data=sample_data_table,
            ego_pose=ego_pose_table,
            can=can,
            fingerprint=_fingerprint(root, folder, paths, can_files, hashes),
            paths=paths,
        )
        return inputs, token_check


def _connect(threads: int = 2) -> duckdb.DuckDBPyConnection:
    """A private in-memory DuckDB instance, so that two scans run on two cores at once."""
    return duckdb.connect(config={"threads": threads})


def _sql_string(path: Path) -> str:
    return "'" + str(path).replace("'", "''") + "'"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _source(path: Path, table: str) -> str:
    columns = ", ".join(f"{name}: '{kind}'" for name, kind in _COLUMNS[table].items())
    return f"read_json({_sql_string(path)}, format = 'array', columns = {{{columns}}})"


def _key(column: str, hashed: bool, alias: str) -> str:
    """A token column as a join key: DuckDB's 64-bit hash of the string (null stays null), or the string."""
    if hashed:
        return f"CASE WHEN {column} IS NOT NULL THEN hash({column}) END AS {alias}"
    return f"{column} AS {alias}"


def _scan(
    path: Path,
    table: str,
    hashed: bool,
    camera_cs: pa.Array | None = None,
    con: duckdb.DuckDBPyConnection | None = None,
) -> pa.Table:
    """The used columns of one table as Arrow, in file order; join keys and pose angles computed in the scan.

    ``con``: a connection to use (and leave open); by default a private instance of its own.
    """
    source = _source(path, table)
    if table == "sample_data":
        camera = "calibrated_sensor_token IN (SELECT token FROM camera_cs)"
        select = (
            f"SELECT {_key('sample_token', hashed, 'sample_key')}, "
            f"{_key('ego_pose_token', hashed, 'ego_pose_key')}, "
            f"{_key('calibrated_sensor_token', hashed, 'calibrated_sensor_key')}, timestamp, "
            "CASE WHEN camera THEN token END AS token, CASE WHEN camera THEN filename END AS filename, width, height, "
            "hash(token) AS token_hash "
            f"FROM (SELECT *, {camera} AS camera FROM {source})"
        )
    elif table == "ego_pose":
        ok = (
            "len(translation) = 3 AND len(r) = 4 AND isfinite(translation[1]) AND isfinite(translation[2]) "
            "AND isfinite(translation[3]) AND isfinite(r[1]) AND isfinite(r[2]) AND isfinite(r[3]) "
            "AND isfinite(r[4]) AND r[1] * r[1] + r[2] * r[2] + r[3] * r[3] + r[4] * r[4] > 1e-12"
        )
        select = (
            f"SELECT {_key('token', hashed, 'key')}, timestamp, CASE WHEN {ok} THEN translation[1] END AS x, "
            f"CASE WHEN {ok} THEN translation[2] END AS y, CASE WHEN {ok} THEN translation[3] END AS z, "
            f"CASE WHEN {ok} THEN {_YAW_Y_SQL} END AS yaw_y, CASE WHEN {ok} THEN {_YAW_X_SQL} END AS yaw_x "
            f"FROM (SELECT *, rotation AS r FROM {source})"
        )
    else:
        select = f"SELECT *, {_key('token', hashed, 'key')} FROM {source}"
    own = con is None
    con = _connect() if con is None else con
    try:
        if camera_cs is not None:
            con.register("camera_cs", pa.table({"token": camera_cs}))
        reader = con.sql(select).to_arrow_reader(1 << 24)  # one chunk: zero-copy NumPy views
        result = pa.Table.from_batches(list(reader), schema=reader.schema)
        if table == "ego_pose":
            result = _with_yaw(result)
    except (duckdb.Error, pa.ArrowException, OSError) as exc:  # a truncated file fails while batches stream
        raise InputError(f"{path}: cannot read as a nuScenes table ({_first_line(exc)})") from None
    finally:
        if own:
            con.close()
    _require_fields(result, path, table)
    _check_values(result, path, table)
    return result


def _with_yaw(table: pa.Table) -> pa.Table:
    """The scanned ego_pose table with ``yaw`` (null where the pose is unusable) for yaw_y, yaw_x."""
    y, x = (table[c].combine_chunks() for c in ("yaw_y", "yaw_x"))
    valid = y.is_valid()
    yaw = geometry.atan2(y.to_numpy(zero_copy_only=False), x.to_numpy(zero_copy_only=False))
    yaw_array = pa.array(yaw, pa.float64(), mask=pc.invert(valid).to_numpy(zero_copy_only=False))
    return table.drop_columns(["yaw_y", "yaw_x"]).append_column("yaw", yaw_array)


MAX_TIMESTAMP_US = 4_102_444_800_000_000  # 2100-01-01; nuScenes times are Unix microseconds
MAX_IMAGE_SIDE = 65_535


def _check_values(table: pa.Table, path: Path, name: str) -> None:
    """Range checks of one scanned table: timestamps and image sizes (tokens: :func:`_check_unique_tokens`)."""
    # NumPy (nulls read as NaN and fail no test): cheaper than pyarrow.compute's masks here
    checks: list[tuple[str, np.ndarray, str]] = []
    if name in ("sample_data", "ego_pose"):
        t = table["timestamp"].to_numpy()
        checks.append(("timestamp", (t < 0) | (t >= MAX_TIMESTAMP_US), f"outside [0, {MAX_TIMESTAMP_US}) microseconds"))
    if name == "sample_data":
        camera = table["token"].is_valid().to_numpy(zero_copy_only=False)
        for column in ("width", "height"):
            side = table[column].to_numpy()
            checks.append((column, camera & ((side <= 0) | (side > MAX_IMAGE_SIDE)), f"outside [1, {MAX_IMAGE_SIDE}] pixels"))
    for column, bad, problem in checks:
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            record = _record_at(path, name, row)
            raise InputError(
                f"{path}: record {record.get('token')!r} has {column} {record.get(column)!r}, {problem}"
            )


def _check_unique_tokens(table: pa.Table, path: Path) -> None:
    """Every sample_data record's token, by its 64-bit hash; a shared hash is checked exactly.

    Run beside the ego_pose scan and the joins (see :func:`_inputs_and_records`).
    """
    hashes = pl.Series(table["token_hash"])
    repeated = hashes.is_duplicated()  # a hash table pass, no sort
    if not repeated.any():
        return
    groups: dict[int, list[int]] = {}
    for row in repeated.arg_true().to_list():
        groups.setdefault(int(hashes[row]), []).append(row)
    for members in list(groups.values())[:16]:
        first, second = (_record_at(path, "sample_data", members[k]).get("token") for k in (0, 1))
        if first == second and first is not None:
            raise InputError(f"{path}: token {first!r} is used by more than one record")


def _record_at(path: Path, table: str, row: int) -> dict[str, Any]:
    """The ``row``-th record of a table (error messages only: one more, single-threaded, scan)."""
    con = _connect(threads=1)
    try:
        found = con.sql(f"SELECT * FROM {_source(path, table)} LIMIT 1 OFFSET {int(row)}").fetchall()
        names = list(_COLUMNS[table])
    finally:
        con.close()
    return dict(zip(names, found[0], strict=True)) if found else {}


def _require_fields(table: pa.Table, path: Path, name: str) -> None:
    """Refuse records lacking a required field, naming the first such record."""
    for column in _REQUIRED[name]:
        nulls = table[column].null_count
        if not nulls:
            continue
        row = int(pc.indices_nonzero(pc.is_null(table[column])).to_numpy()[0])
        token = _record_at(path, name, row).get("token")
        record = f"record {token!r}" if token else f"record {row} (which has no token)"
        if column in ("x", "y", "z", "yaw"):
            problem = "lacks a 3-number 'translation' or a 4-number 'rotation' (finite, rotation non-zero)"
        else:
            problem = f"lacks {column.replace('_key', '_token') if column != 'key' else 'token'!r}"
        raise InputError(f"{path}: {record} {problem} ({nulls} record(s) affected)")


def _read_can(files: list[Path], con: duckdb.DuckDBPyConnection | None = None) -> pa.Table:
    """vel and accel (ego frame) of every CAN-bus pose message, tagged with its scene name.

    Messages without a time or with short vel/accel vectors come out with ``ok`` false, to be
    counted and left out.
    """
    schema = pa.schema(
        [
            ("scene", pa.string()),
            ("utime", pa.int64()),
            *((k, pa.float64()) for k in ("vx", "vy", "ax", "ay")),
            ("ok", pa.bool_()),
        ]
    )
    if not files:
        return schema.empty_table()
    listing = ", ".join(_sql_string(f) for f in files)
    own = con is None
    con = _connect() if con is None else con
    try:
        table = con.sql(
            "SELECT regexp_extract(filename, '(scene-[^/\\\\]*)_pose\\.json$', 1) AS scene, utime, "
            "vel[1] AS vx, vel[2] AS vy, accel[1] AS ax, accel[2] AS ay, "
            "coalesce(utime IS NOT NULL AND len(vel) >= 2 AND len(accel) >= 2 AND isfinite(vel[1]) "
            "AND isfinite(vel[2]) AND isfinite(accel[1]) AND isfinite(accel[2]), false) AS ok "
            f"FROM read_json([{listing}], format = 'array', filename = true, "
            "columns = {utime: 'BIGINT', vel: 'DOUBLE[]', accel: 'DOUBLE[]'})"
        ).to_arrow_table()
    except (duckdb.Error, pa.ArrowException, OSError) as exc:
        raise InputError(
            f"{files[0].parent}: cannot read the CAN-bus pose files ({_first_line(exc)})"
        ) from None
    finally:
        if own:
            con.close()
    return table.cast(schema)


def _fingerprint(
    root: Path, folder: Path, paths: dict[str, Path], can_files: list[Path], digests: dict[Path, str]
) -> dict[str, Any]:
    """Names (relative to the root), sizes and digests of every file the output depends on.

    The digest is :func:`~tsfreq.adapters.base.file_digest`'s (BLAKE3 where installed, else
    SHA-256), under the hash's name.
    """
    algorithm = digest_name()
    tables = {
        f"{folder.name}/{path.name}": {"bytes": path.stat().st_size, algorithm: digests[path]}
        for path in paths.values()
    }
    listing = new_digest()
    total = 0
    for path in can_files:
        size = path.stat().st_size
        total += size
        listing.update(f"{path.relative_to(root).as_posix()}\0{size}\0{digests[path]}\n".encode())
    return {
        "dataset": DATASET,
        "version": folder.name,
        "tables": tables,
        "can_bus": {"files": len(can_files), "bytes": total, algorithm: listing.hexdigest()},
    }


# --------------------------------------------------------------------------- joins


class _RepeatedKey(Exception):
    def __init__(self, first: int, second: int) -> None:
        super().__init__(first, second)
        self.rows = (first, second)


def _row_index_hashed(probe: np.ndarray, build: np.ndarray) -> np.ndarray:
    """For each probe hash, the row of ``build`` with that hash (-1 where none), by sort and search."""
    if len(build) == 0:
        return np.full(len(probe), -1, dtype=np.int64)
    order = np.argsort(build)
    ordered = build[order]
    repeated = np.flatnonzero(ordered[1:] == ordered[:-1])
    if repeated.size:
        raise _RepeatedKey(int(order[repeated[0]]), int(order[repeated[0] + 1]))
    rows = np.empty(len(probe), dtype=np.int64)
    sort_needles = len(build) > 1 << 16  # sorted needles keep the searches of a big table in cache
    probe_order = np.argsort(probe) if sort_needles else None
    for start in range(0, len(probe), _CHUNK):
        part = (
            probe_order[start : start + _CHUNK] if probe_order is not None else slice(start, start + _CHUNK)
        )
        needles = probe[part]
        position = np.minimum(np.searchsorted(ordered, needles), len(ordered) - 1)
        rows[part] = np.where(ordered[position] == needles, order[position], -1)
    return rows


def _row_index_polars(probe: pa.ChunkedArray, build: pa.ChunkedArray) -> np.ndarray:
    """The exact string join (small tables, and the fallback after a hash collision)."""
    right = pl.DataFrame({"key": pl.Series(build), "row": np.arange(len(build), dtype=np.int64)})
    repeated = right.filter(pl.col("key").is_duplicated()).sort("key", "row")["row"]
    if len(repeated):
        raise _RepeatedKey(int(repeated[0]), int(repeated[1]))
    left = pl.DataFrame({"key": pl.Series(probe)})
    joined = left.join(right, on="key", how="left", maintain_order="left")
    return joined["row"].fill_null(-1).to_numpy().astype(np.int64)


def _join(
    probe: pa.Table,
    probe_column: str,
    probe_table: str,
    build: pa.Table,
    build_table: str,
    paths: dict[str, Path],
) -> np.ndarray:
    """Rows of ``build`` referenced by ``probe``; dangling references and repeated tokens are errors.

    The big joins (sample_data -> ego_pose, calibrated_sensor, sample) match DuckDB's 64-bit hashes
    of the tokens, which is exact for every reference that resolves once the table's own hashes are
    known to be distinct (a collision between two tokens triggers the string join instead); a
    reference to a missing token is missed only if its hash equals one of the table's (~1e-13).
    """
    column, key = probe[probe_column], build["key"]
    try:
        if pa.types.is_unsigned_integer(column.type):
            rows = _row_index_hashed(column.to_numpy(), key.to_numpy())
        else:
            rows = _row_index_polars(column, key)
    except _RepeatedKey as repeat:
        first, second = (_record_at(paths[build_table], build_table, row).get("token") for row in repeat.rows)
        if first != second:
            raise _HashCollision from None
        raise InputError(f"{paths[build_table]}: token {first!r} is used by more than one record") from None
    missing = np.flatnonzero(rows < 0)
    if missing.size:
        record = _record_at(paths[probe_table], probe_table, int(missing[0]))
        reference = probe_column.replace("_key", "_token")
        raise InputError(
            f"{paths[probe_table]}: record {record.get('token')!r} has {reference} {record.get(reference)!r}, "
            f"which {build_table}.json does not contain ({missing.size} record(s) affected)"
        )
    return rows


class _SceneClock:
    """Maps (scene, t_us) to one sortable int64, so per-scene searches vectorise over all scenes.

    key = (scene << 42) + (t - base[scene]), with base a few hours before the scene's first
    record. Keys of different scenes lie ~2**42 µs (51 days) apart, far beyond any window used
    here, so a nearest-record or interpolation search never reaches into another scene.
    """

    def __init__(self, first_us: np.ndarray) -> None:
        self.base_us = first_us.astype(np.int64) - _SCENE_MARGIN_US
        self._origin = self.base_us - (np.arange(len(first_us), dtype=np.int64) << _SCENE_SHIFT)

    def key(self, scene: np.ndarray, t_us: np.ndarray) -> np.ndarray:
        """Keys of times within [base, base + span) of their scene: every record, and hours around."""
        key = self._origin[scene]
        np.subtract(t_us, key, out=key)
        return key

    def covers(self, scene: np.ndarray, t_us: np.ndarray) -> np.ndarray:
        offset = t_us - self.base_us[scene]
        return (offset >= 0) & (offset < _SCENE_SPAN_US)


@dataclass
class _Records:
    """sample_data rows resolved to scene, sensor and ego pose (arrays over sample_data rows)."""

    scene: np.ndarray  # index into scene_names (sorted, so index order is timeline order)
    cs_row: np.ndarray  # row in calibrated_sensor
    ego_row: np.ndarray  # row in ego_pose
    t: np.ndarray
    scene_names: list[str]
    cs_role: np.ndarray  # per calibrated_sensor row: index into ROLE_ORDER, -1 if not one of the six cameras
    cs_is_camera: np.ndarray
    clock: _SceneClock


def _resolve_records(inputs: _Inputs) -> _Records:
    """Follow every sample_data record to its calibrated sensor, sample, scene and ego pose."""
    paths = inputs.paths
    sd, cs = inputs.sample_data, inputs.calibrated_sensor
    sensor = inputs.sensor.set_column(
        inputs.sensor.schema.get_field_index("key"), "key", inputs.sensor["token"]
    )
    scene_table = inputs.scene.set_column(
        inputs.scene.schema.get_field_index("key"), "key", inputs.scene["token"]
    )

    sensor_row = _join(cs, "sensor_token", "calibrated_sensor", sensor, "sensor", paths)
    channel = pl.Series(inputs.sensor["channel"]).gather(sensor_row)
    role_of_channel = {channel: ROLE_ORDER.index(role) for channel, role in CHANNEL_ROLES.items()}
    cs_role = channel.replace_strict(role_of_channel, default=-1, return_dtype=pl.Int64).to_numpy()
    cs_is_camera = (pl.Series(inputs.sensor["modality"]).gather(sensor_row) == "camera").to_numpy()

    names = pl.Series(inputs.scene["name"])
    if names.is_duplicated().any():
        raise InputError(
            f"{paths['scene']}: scene name {names.filter(names.is_duplicated())[0]!r} is used twice"
        )
    scene_names = names.sort().to_list()
    rank = names.rank("ordinal").cast(pl.Int64).to_numpy() - 1  # scene row -> index in scene_names
    sample_scene_row = _join(inputs.sample, "scene_token", "sample", scene_table, "scene", paths)

    # the ego-pose join (two big tables: most of the time here) runs beside the other two
    with ThreadPoolExecutor(max_workers=1) as pool:
        ego = pool.submit(_join, sd, "ego_pose_key", "sample_data", inputs.ego_pose, "ego_pose", paths)
        cs_row = _join(sd, "calibrated_sensor_key", "sample_data", cs, "calibrated_sensor", paths)
        sample_row = _join(sd, "sample_key", "sample_data", inputs.sample, "sample", paths)
        ego_row = ego.result()

    scene = rank[sample_scene_row][sample_row]
    t = sd["timestamp"].to_numpy()
    extent = pl.DataFrame({"scene": scene, "t": t}).group_by("scene").agg(first=pl.min("t"), last=pl.max("t"))
    first = np.zeros(len(scene_names), dtype=np.int64)
    first[extent["scene"].to_numpy()] = extent["first"].to_numpy()
    span = (extent["last"] - extent["first"]).to_numpy()
    if span.size and span.max() > _SCENE_SPAN_US - 2 * _SCENE_MARGIN_US:
        worst = scene_names[int(extent["scene"][int(np.argmax(span))])]
        raise InputError(
            f"{paths['sample_data']}: scene {worst!r} spans {span.max() / 3.6e9:.0f} h of timestamps"
        )
    return _Records(
        scene=scene,
        cs_row=cs_row,
        ego_row=ego_row,
        t=t,
        scene_names=scene_names,
        cs_role=cs_role,
        cs_is_camera=cs_is_camera,
        clock=_SceneClock(first),
    )


# --------------------------------------------------------------------------- poses


@dataclass
class _PoseTrack:
    """The dense ego-pose track, sorted by (scene, t), one row per distinct (scene, t)."""

    scene: np.ndarray
    t: np.ndarray
    key: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    first: np.ndarray  # per scene: first and last pose time (0 for scenes without poses)
    last: np.ndarray

    def subset(self, keep: np.ndarray) -> _PoseTrack:
        if keep.all():
            return self
        arrays = {name: getattr(self, name)[keep] for name in ("scene", "t", "key", "x", "y", "z", "yaw")}
        return _PoseTrack(**arrays, first=self.first, last=self.last)


def _pose_pipeline(
    records: _Records, inputs: _Inputs, settings: NuScenesOptions, skipped: dict[str, int]
) -> tuple[_PoseTrack, dict[str, np.ndarray], _CanTrack]:
    """The dense pose track of every scene, its CAN track and the ego state at every pose.

    Ego state at a pose uses poses of its own scene only, so leaving scenes out afterwards
    (the split tail) gives the same values as leaving them out first.
    """
    poses = _pose_track(records, inputs.ego_pose, skipped)
    can = _can_track(inputs.can, records, skipped)
    return poses, _pose_ego_state(poses, can, round(settings.diff_half_window_s * 1e6)), can


def _pose_track(records: _Records, ego_pose: pa.Table, skipped: dict[str, int]) -> _PoseTrack:
    """Every referenced ego pose under its record's scene; a repeated (scene, t) is kept once."""
    referenced = np.zeros(ego_pose.num_rows, dtype=bool)
    referenced[records.ego_row] = True
    skipped["ego_pose_unreferenced"] = int((~referenced).sum())
    pose_t = ego_pose["timestamp"].to_numpy()[records.ego_row]
    key = records.clock.key(records.scene, pose_t)
    order = np.argsort(key, kind="stable")  # sample_data rows come in file order: deterministic
    key = key[order]
    keep = np.r_[True, key[1:] != key[:-1]] if len(key) else np.zeros(0, dtype=bool)
    skipped["ego_pose_duplicate_time"] = int((~keep).sum())
    order = order[keep]
    rows, scene, t = records.ego_row[order], records.scene[order], pose_t[order]
    first = np.zeros(len(records.scene_names), dtype=np.int64)
    last = np.zeros(len(records.scene_names), dtype=np.int64)
    if len(t):
        starts = np.flatnonzero(np.r_[True, scene[1:] != scene[:-1]])
        ends = np.r_[starts[1:], len(t)] - 1
        first[scene[starts]], last[scene[starts]] = t[starts], t[ends]
    columns = {c: ego_pose[c].to_numpy()[rows] for c in ("x", "y", "z", "yaw")}
    return _PoseTrack(scene=scene, t=t, key=key[keep], first=first, last=last, **columns)


@dataclass
class _Interpolation:
    values: list[np.ndarray]  # NaN where the query lies outside its own scene's track
    valid: np.ndarray
    gap_us: np.ndarray  # time between the two bracketing samples (0 on an exact hit)


def _interp(
    track_key: np.ndarray,
    track_t: np.ndarray,
    values: list[np.ndarray],
    query_key: np.ndarray,
    query_t: np.ndarray,
) -> _Interpolation:
    """Linear interpolation on a (scene, t)-sorted track, for queries of all scenes at once.

    A query is answered only from two samples of its own scene that bracket it (or one that hits
    it exactly); keys of two samples of one scene share their high bits.
    """
    n, m = len(track_key), len(query_key)
    if n == 0:
        return _Interpolation([np.full(m, np.nan) for _ in values], np.zeros(m, bool), np.zeros(m, np.int64))
    after = np.searchsorted(track_key, query_key)
    right = np.minimum(after, n - 1)
    left = np.maximum(after - 1, 0)
    key_right, key_left = track_key[right], track_key[left]
    exact = key_right == query_key
    valid = exact | (
        (key_left < query_key)
        & (query_key < key_right)
        & (key_left >> _SCENE_SHIFT == key_right >> _SCENE_SHIFT)
    )
    np.copyto(left, right, where=exact)
    t_left = track_t[left]
    gap = track_t[right] - t_left
    weight = (query_t - t_left) / np.maximum(gap, 1)
    invalid = ~valid
    out = []
    for value in values:
        low = value[left]
        result = value[right] - low
        result *= weight
        result += low
        result[invalid] = np.nan
        out.append(result)
    return _Interpolation(out, valid, gap)


# --------------------------------------------------------------------------- ego state and command


@dataclass
class _CanTrack:
    key: np.ndarray
    t: np.ndarray
    values: list[np.ndarray]  # vx, vy, ax, ay in the ego frame
    scenes: int  # how many indexed scenes have CAN data


def _can_track(can: pa.Table, records: _Records, skipped: dict[str, int]) -> _CanTrack:
    """CAN-bus pose messages of the indexed scenes, sorted by (scene, utime); malformed ones counted."""
    ok = can["ok"].to_numpy(zero_copy_only=False)
    skipped["can_messages_malformed"] = int((~ok).sum())
    index = {name: i for i, name in enumerate(records.scene_names)}
    scene = pl.Series(can["scene"]).replace_strict(index, default=-1, return_dtype=pl.Int64).to_numpy()
    utime = pc.fill_null(can["utime"], 0).to_numpy()
    keep = ok & (scene >= 0)
    keep[keep] = records.clock.covers(scene[keep], utime[keep])  # hours away from the scene: irrelevant
    scene, t = scene[keep], utime[keep]
    key = records.clock.key(scene, t)
    order = np.argsort(key, kind="stable")
    values = [pc.fill_null(can[c], np.nan).to_numpy()[keep][order] for c in ("vx", "vy", "ax", "ay")]
    return _CanTrack(key=key[order], t=t[order], values=values, scenes=len(np.unique(scene)))


def _pose_ego_state(poses: _PoseTrack, can: _CanTrack, half_window_us: int) -> dict[str, np.ndarray]:
    """vx, vy, ax, ay (ego frame) at every pose: CAN where it brackets the time, else pose differences.

    Worked in slices of the track so that the temporaries stay small and are reused by the
    allocator: fresh memory, not arithmetic, is what a dense track of millions of poses costs.
    """
    state = [np.full(len(poses.t), np.nan) for _ in range(4)]
    for start in range(0, len(poses.t), _CHUNK):
        part = slice(start, start + _CHUNK)
        derive = np.ones(len(poses.t[part]), dtype=bool)
        if len(can.key):
            found = _interp(can.key, can.t, can.values, poses.key[part], poses.t[part])
            covered = found.valid & (found.gap_us <= CAN_POSE_MAX_GAP_US)
            for column, values in zip(state, found.values, strict=True):
                np.copyto(column[part], values, where=covered)
            derive = ~covered
        rows = np.flatnonzero(derive) + start
        for column, values in zip(state, _pose_differences(poses, rows, half_window_us), strict=True):
            column[rows] = values
    return dict(zip(("vx", "vy", "ax", "ay"), state, strict=True))


def _pose_differences(
    poses: _PoseTrack, rows: np.ndarray, half_window_us: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Finite differences at the given poses over the samples within +-window (truncated at scene ends).

    Velocity is the chord between the first and last sample of the window; acceleration the
    second difference through those two and the sample nearest the window's centre (NaN with
    fewer than three samples). Both are rotated into the ego frame at the pose's own yaw.
    """
    keys, t = poses.key, poses.t
    here = keys[rows]
    low = np.searchsorted(keys, here - half_window_us)  # keys of other scenes lie far outside +-window
    high = np.searchsorted(keys, here + half_window_us, side="right") - 1
    mid = np.clip(np.searchsorted(keys, (keys[low] + keys[high]) // 2), low, high)
    with np.errstate(divide="ignore", invalid="ignore"):
        h1 = (t[mid] - t[low]) / 1e6
        h2 = (t[high] - t[mid]) / 1e6
        span = h1 + h2
        x0, x1, x2 = poses.x[low], poses.x[mid], poses.x[high]
        y0, y1, y2 = poses.y[low], poses.y[mid], poses.y[high]
        vx, vy = (x2 - x0) / span, (y2 - y0) / span
        ax = ((x2 - x1) / h2 - (x1 - x0) / h1) * (2 / span)
        ay = ((y2 - y1) / h2 - (y1 - y0) / h1) * (2 / span)
    sin, cos = geometry.sincos(poses.yaw[rows])  # into the ego frame: a rotation by -yaw
    return (*geometry.rotate(vx, vy, cos, -sin), *geometry.rotate(ax, ay, cos, -sin))


def _commands(
    scene: np.ndarray,
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    poses: _PoseTrack,
    clock: _SceneClock,
    settings: NuScenesOptions,
) -> np.ndarray:
    """Codes into COMMANDS: left / right / straight from the lateral offset at the horizon, else unknown."""
    target = t + round(settings.command_horizon_s * 1e6)
    future = _interp(poses.key, poses.t, [poses.x, poses.y], clock.key(scene, target), target)
    fx, fy = future.values
    lateral = geometry.to_frame(fx - x, fy - y, yaw)[1]
    threshold = settings.command_threshold_m
    code = np.where(lateral >= threshold, COMMANDS.index("left"), COMMANDS.index("straight"))
    code = np.where(lateral <= -threshold, COMMANDS.index("right"), code)
    known = future.valid & (target <= poses.last[scene])
    return np.where(known, code, COMMANDS.index("unknown"))


# --------------------------------------------------------------------------- frames


@dataclass
class _Cameras:
    """Camera records of the six known channels, sorted by (role, scene, t)."""

    role: np.ndarray  # index into ROLE_ORDER
    scene: np.ndarray
    t: np.ndarray
    key: np.ndarray
    cs_row: np.ndarray
    row: np.ndarray  # sample_data row
    x: np.ndarray  # the record's own ego pose
    y: np.ndarray
    yaw: np.ndarray


_UNSAFE_NAME = r"(^/)|(^[A-Za-z]:)|\\|(^|/)\.\.(/|$)|^$"


def _unsafe_names(names: pa.ChunkedArray) -> pa.ChunkedArray:
    """True where a file name is absolute, empty, has a drive or backslash, or a '..' component.

    Literal substring tests screen all names cheaply; only the few that contain '..', '\\' or
    ':' go through the regular expression.
    """
    screen = pc.or_(pc.starts_with(names, "/"), pc.equal(pc.binary_length(names), 0))
    candidates = pc.or_(
        pc.or_(pc.match_substring(names, ".."), pc.match_substring(names, "\\")),
        pc.match_substring(names, ":"),
    )
    if not pc.any(candidates).as_py():
        return screen
    return pc.or_(screen, pc.and_(candidates, pc.match_substring_regex(names, _UNSAFE_NAME)))


def _camera_records(records: _Records, inputs: _Inputs, skipped: dict[str, int]) -> _Cameras:
    """The records of the six cameras, sorted by (role, scene, t); exact repeats dropped (counted)."""
    role = records.cs_role[records.cs_row]
    is_camera = records.cs_is_camera[records.cs_row]
    skipped["camera_records_unknown_channel"] = int((is_camera & (role < 0)).sum())
    rows = np.flatnonzero(role >= 0)
    key = records.clock.key(records.scene[rows], records.t[rows])
    order = np.lexsort((key, role[rows]))
    rows, key = rows[order], key[order]
    role = role[rows]
    repeat = np.r_[False, (role[1:] == role[:-1]) & (key[1:] == key[:-1])] if len(rows) else np.zeros(0, bool)
    skipped["camera_records_duplicate_time"] = int(repeat.sum())
    rows, key, role = rows[~repeat], key[~repeat], role[~repeat]
    pose_rows = records.ego_row[rows]
    return _Cameras(
        role=role,
        scene=records.scene[rows],
        t=records.t[rows],
        key=key,
        cs_row=records.cs_row[rows],
        row=rows,
        x=inputs.ego_pose["x"].to_numpy()[pose_rows],
        y=inputs.ego_pose["y"].to_numpy()[pose_rows],
        yaw=inputs.ego_pose["yaw"].to_numpy()[pose_rows],
    )


def _nearest(sorted_keys: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest sorted key to each query (the earlier one on ties), and the distance."""
    n = len(sorted_keys)
    right = np.minimum(np.searchsorted(sorted_keys, query), n - 1)
    left = np.maximum(right - 1, 0)
    d_left, d_right = np.abs(query - sorted_keys[left]), np.abs(sorted_keys[right] - query)
    take_left = d_left <= d_right
    return np.where(take_left, left, right), np.where(take_left, d_left, d_right)


@dataclass
class _Frames:
    """Frames as indices into _Cameras: each frame's CAM_FRONT record and its members by (frame, role)."""

    anchor: np.ndarray
    member_frame: np.ndarray
    member_camera: np.ndarray

    def subset(self, keep: np.ndarray) -> _Frames:
        """Drop frames (and their members) where ``keep`` is False, renumbering the rest."""
        if keep.all():
            return self
        renumber = np.cumsum(keep) - 1
        members = keep[self.member_frame]
        return _Frames(self.anchor[keep], renumber[self.member_frame[members]], self.member_camera[members])


def _group_frames(cameras: _Cameras, tolerance_s: float, skipped: dict[str, int]) -> _Frames:
    """One frame per CAM_FRONT record; each other camera joins with its mutually nearest record.

    Mutual nearness (the record nearest to the CAM_FRONT time, whose own nearest CAM_FRONT record
    is this one) makes the match one-to-one and keeps a camera from lending a record to the
    neighbouring cycle when that cycle's own record was dropped.
    """
    tolerance_us = tolerance_s * 1e6
    bounds = np.searchsorted(cameras.role, np.arange(len(ROLE_ORDER) + 1))
    anchors = np.arange(bounds[0], bounds[1])
    n_frames = len(anchors)
    member_frame, member_camera = [np.arange(n_frames)], [anchors]
    for role in range(1, len(ROLE_ORDER)):
        candidates = np.arange(bounds[role], bounds[role + 1])
        matched = np.zeros(n_frames, dtype=bool)
        if n_frames and len(candidates):
            pick, distance = _nearest(cameras.key[candidates], cameras.key[anchors])
            back, _ = _nearest(cameras.key[anchors], cameras.key[candidates])
            matched = (distance <= tolerance_us) & (back[pick] == np.arange(n_frames))
            member_frame.append(np.flatnonzero(matched))
            member_camera.append(candidates[pick[matched]])
        skipped[f"camera_records_unmatched_{ROLE_ORDER[role]}"] = len(candidates) - int(matched.sum())
        skipped[f"frames_missing_{ROLE_ORDER[role]}"] = n_frames - int(matched.sum())
    frame, camera = np.concatenate(member_frame), np.concatenate(member_camera)
    order = np.lexsort((cameras.role[camera], frame))
    frame, camera = frame[order], camera[order]
    skipped["frames_missing_camera"] = int((np.bincount(frame, minlength=n_frames) < len(ROLE_ORDER)).sum())
    return _Frames(anchors, frame, camera)


# --------------------------------------------------------------------------- splits and output tables


def _timeline(
    inputs: _Inputs,
    records: _Records,
    cameras: _Cameras,
    frames: _Frames,
    lists: tuple[pa.ListArray, pa.ListArray],
    poses: _PoseTrack,
    pose_state: dict[str, np.ndarray],
    settings: NuScenesOptions,
) -> pa.Table:
    """The TIMELINE table: one row per frame, with its cameras, ego state, pose and command."""
    anchor = frames.anchor
    scene, t = cameras.scene[anchor], cameras.t[anchor]
    x, y, yaw = cameras.x[anchor], cameras.y[anchor], cameras.yaw[anchor]
    # frames sit on their CAM_FRONT record's own pose, so this interpolation hits poses exactly
    state = _interp(poses.key, poses.t, list(pose_state.values()), records.clock.key(scene, t), t).values
    ego = dict(zip(pose_state, state, strict=True))
    ego["speed"] = geometry.hypot(ego["vx"], ego["vy"])
    command = _commands(scene, t, x, y, yaw, poses, records.clock, settings)
    camera_list, calibration_list = lists
    n = len(anchor)
    trajectory = pa.list_(TRAJECTORY_POINT)
    columns: dict[str, Any] = {
        "dataset": _labels(np.zeros(n, np.int32), [DATASET]),
        "scene_id": _labels(scene, records.scene_names),
        "t_us": pa.array(t, pa.int64()),
        "source_id": _single_chunk(inputs.sample_data["token"].take(pa.array(cameras.row[anchor]))),
        "cameras": camera_list,
        **{name: pa.array(ego[name], pa.float64()) for name in ("speed", "vx", "vy", "ax", "ay")},
        "x": pa.array(x, pa.float64()),
        "y": pa.array(y, pa.float64()),
        "yaw": pa.array(yaw, pa.float64()),
        "command": _labels(command, list(COMMANDS)),
        "command_source": _labels(np.zeros(n, np.int32), [settings.command_source]),
        "past": pa.nulls(n, trajectory),
        "future": pa.nulls(n, trajectory),
        "calibrations": calibration_list,
    }
    inputs.sample_data = inputs.sample_data.schema.empty_table()
    return pa.table(columns)


def _finalize(columns: dict[str, Any], heavy: tuple[str, ...], origin: str) -> pa.Table:
    """``finalize_timeline`` on the light columns, with the heavy list columns attached after.

    Our rows already come in the order finalize_timeline sorts to (scene names sorted, then
    time), so its reordering copy of ~1 M camera and calibration structs would be wasted work
    and memory. It still validates, numbers and casts every row; the heavy columns are attached
    only when its order is verifiably ours, else it is run on the whole table.
    """
    light = {name: (pa.nulls(len(v), v.type) if name in heavy else v) for name, v in columns.items()}
    table = finalize_timeline(pa.table(light), origin)
    same_order = table["t_us"].equals(pa.chunked_array([columns["t_us"]])) and table["scene_id"].equals(
        pa.chunked_array([columns["scene_id"]])
    )
    if not same_order:
        return finalize_timeline(pa.table(columns), origin)
    for name in heavy:
        table = table.set_column(table.schema.get_field_index(name), table.schema.field(name), columns[name])
    return table.cast(TIMELINE)


_CHANNEL_OF_ROLE = [next(c for c, r in CHANNEL_ROLES.items() if r == role) for role in ROLE_ORDER]


def _labels(codes: np.ndarray, names: list[str]) -> pa.Array:
    """Strings by code, built through a dictionary array (no Python object per row)."""
    dictionary = pa.DictionaryArray.from_arrays(
        pa.array(codes.astype(np.int32)), pa.array(names, pa.string())
    )
    return dictionary.cast(pa.string())


def _single_chunk(column: pa.ChunkedArray) -> pa.Array:
    """The column as one array, copying only when it really has several chunks."""
    return column.chunk(0) if column.num_chunks == 1 else column.combine_chunks()


def _fixed_lists(values: np.ndarray) -> pa.ListArray:
    """An (n, k) float array as n lists of k values."""
    n, k = values.shape
    offsets = pa.array(np.arange(n + 1, dtype=np.int32) * k)
    return pa.ListArray.from_arrays(offsets, pa.array(values.ravel(), pa.float64()))


def _calibration_matrices(cs: pa.Table, cs_rows: np.ndarray, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """K (row-major 3x3) and the camera-to-ego 4x4 (row-major) of the given calibrated_sensor rows."""
    frame = pl.DataFrame(
        pl.from_arrow(cs.take(pa.array(cs_rows)).select(list(_COLUMNS["calibrated_sensor"])))
    )
    intrinsic = frame["camera_intrinsic"]
    checks = {
        "translation": (frame["translation"].list.len() == 3, 3),
        "rotation": (frame["rotation"].list.len() == 4, 4),
        "camera_intrinsic": (
            (intrinsic.list.len() == 3) & intrinsic.list.eval(pl.element().list.len() == 3).list.all(),
            9,
        ),
    }
    arrays = {}
    for column, (ok, size) in checks.items():
        bad = (~ok.fill_null(False)).arg_true()
        if len(bad):
            token = frame["token"][int(bad[0])]
            raise InputError(f"{path}: camera calibration {token!r} needs {size} numbers in {column!r}")
        values = frame[column].explode()
        values = values.explode() if column == "camera_intrinsic" else values
        arrays[column] = values.cast(pl.Float64).to_numpy().reshape(frame.height, size)
        finite = np.isfinite(arrays[column]).all(axis=1)
        if not finite.all():
            token = frame["token"][int(np.argmin(finite))]
            raise InputError(f"{path}: camera calibration {token!r} has a non-finite value in {column!r}")
    q = arrays["rotation"]  # |q| summed in a fixed order (a library norm's reduction order is its own)
    norm = np.sqrt(((q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1]) + q[:, 2] * q[:, 2]) + q[:, 3] * q[:, 3])[:, None]
    k = arrays["camera_intrinsic"]
    for wrong, problem in (
        (norm[:, 0] <= 1e-6, "a zero quaternion in 'rotation'"),
        ((k[:, 0] <= 0) | (k[:, 4] <= 0), "non-positive focal lengths in 'camera_intrinsic'"),
    ):
        if wrong.any():
            token = frame["token"][int(np.argmax(wrong))]
            raise InputError(f"{path}: camera calibration {token!r} has {problem}")
    w, x, y, z = (arrays["rotation"] / norm).T
    rotation = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=1,
    )  # fmt: skip
    extrinsic = np.zeros((frame.height, 16))
    extrinsic[:, [0, 1, 2, 4, 5, 6, 8, 9, 10]] = rotation
    extrinsic[:, [3, 7, 11]] = arrays["translation"]
    extrinsic[:, 15] = 1.0
    return k, extrinsic


def _camera_columns(sample_data: pa.Table, rows: np.ndarray, path: Path) -> pa.Table:
    """filename, width and height of the emitted camera records; unsafe or missing values refused."""
    columns = sample_data.select(["filename", "width", "height"]).take(pa.array(rows))
    for name in columns.column_names:
        if columns[name].null_count:
            bad = int(rows[pc.indices_nonzero(pc.is_null(columns[name])).to_numpy()[0]])
            raise InputError(f"{path}: camera record {sample_data['token'][bad].as_py()!r} lacks {name!r}")
    unsafe = _unsafe_names(columns["filename"])
    if pc.any(unsafe).as_py():
        bad = int(rows[pc.indices_nonzero(unsafe).to_numpy()[0]])
        raise InputError(
            f"{path}: record {sample_data['token'][bad].as_py()!r} has filename "
            f"{sample_data['filename'][bad].as_py()!r}, which is not a relative path inside the dataset root"
        )
    return columns


def _camera_lists(inputs: _Inputs, cameras: _Cameras, frames: _Frames) -> tuple[pa.ListArray, pa.ListArray]:
    """The ``cameras`` and ``calibrations`` list columns, members in canonical role order."""
    members = frames.member_camera
    n = len(members)
    columns = _camera_columns(inputs.sample_data, cameras.row[members], inputs.paths["sample_data"])
    roles = cameras.role[members]
    name, role = _labels(roles, _CHANNEL_OF_ROLE), _labels(roles, list(ROLE_ORDER))
    width = _single_chunk(columns["width"]).cast(pa.int32())
    height = _single_chunk(columns["height"]).cast(pa.int32())
    camera = pa.StructArray.from_arrays(
        [
            name,
            role,
            _single_chunk(columns["filename"]),
            pa.array(cameras.t[members], pa.int64()),
            width,
            height,
            pa.nulls(n, pa.int64()),
            pa.nulls(n, pa.int64()),
        ],
        fields=list(CAMERA),
    )
    cs_rows = cameras.cs_row[members]
    needed = np.flatnonzero(np.bincount(cs_rows, minlength=inputs.calibrated_sensor.num_rows))
    lookup = np.zeros(inputs.calibrated_sensor.num_rows, dtype=np.int64)
    lookup[needed] = np.arange(len(needed))
    position = lookup[cs_rows]
    path = inputs.paths["calibrated_sensor"]
    intrinsic, extrinsic = _calibration_matrices(inputs.calibrated_sensor, needed, path)
    calibration = pa.StructArray.from_arrays(
        [
            name,
            role,
            width,
            height,
            _fixed_lists(np.take(intrinsic, position, axis=0)),
            pa.ListArray.from_arrays(pa.array(np.zeros(n + 1, np.int32)), pa.array([], pa.float64())),
            _fixed_lists(np.take(extrinsic, position, axis=0)),
        ],
        fields=list(CALIBRATION),
    )
    counts = np.bincount(frames.member_frame, minlength=len(frames.anchor))
    offsets = pa.array(np.r_[0, np.cumsum(counts)].astype(np.int32))
    return pa.ListArray.from_arrays(offsets, camera), pa.ListArray.from_arrays(offsets, calibration)


def _pose_table(poses: _PoseTrack, state: dict[str, np.ndarray], scene_names: list[str]) -> pa.Table:
    """The POSES table: the dense track with its ego state, already sorted by (scene_id, t_us)."""
    columns: dict[str, Any] = {
        "dataset": _labels(np.zeros(len(poses.t), np.int32), [DATASET]),
        "scene_id": _labels(poses.scene, scene_names),
        "t_us": pa.array(poses.t, pa.int64()),
    }
    for name in ("x", "y", "z", "yaw"):
        columns[name] = pa.array(getattr(poses, name), pa.float64())
    for name in ("vx", "vy", "ax", "ay"):
        columns[name] = pa.array(state[name], pa.float64())
    return pa.table(columns).cast(POSES)
