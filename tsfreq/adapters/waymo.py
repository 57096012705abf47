"""WOD-E2E (Waymo Open Dataset, end-to-end release) adapter: E2EDFrame shards -> timeline.

Each TFRecord holds one ``E2EDFrame``: the current 10 Hz camera frame (eight JPEGs and
the calibrations), 4 Hz past and future ego states and the routing intent. Records of one
sequence are shuffled across shards and ``timestamp_micros`` is zero in this release, so

* every shard is scanned (in parallel, one process per shard at a time) and order comes
  from ``frame.context.name = "<sequence id>-<frame index>"``: scene_id is the sequence id,
  ``t_us = frame index * 100_000``. A gap in the index stays a gap in time; indices need
  not start at 0. A nonzero ``timestamp_micros`` is counted in the notes, never used for
  order, so one clock rules the whole dataset.
* JPEG payloads are never read: the walker in :mod:`tsfreq.tfrecord` jumps over
  them and each camera keeps its payload's absolute byte range inside its shard.

Derived values (documented because they are not in the data):

* camera ``t_us`` is the frame time, shifted by ``pose_timestamp - timestamp_micros`` when
  both are nonzero and differ by less than one frame period (real Perception frames carry
  such offsets; WOD-E2E's are zero, so there its cameras share the frame time).
* trajectory ``heading`` (relative to the ego heading at dt = 0, which is 0 by definition):
  the direction of the state's velocity, which at the rear-axle origin has no sideslip in
  the kinematic bicycle model, resolved modulo pi by continuity outward from dt = 0 (so
  reversing keeps the vehicle's heading); where the speed is below 0.5 m/s the previous
  heading is held; where velocity is absent the displacement between neighbouring states
  is used instead.
* ego ``speed, vx, vy, ax, ay`` come from the last past state (dt = 0). Global x, y, yaw
  are null: WOD-E2E gives no global pose.
* past states are placed at dt = -(n-1-i) * 0.25 s (last one at 0) and future states at
  (i+1) * 0.25 s, the release's 4 Hz grid.

Preference trajectories (rater-scored alternatives, validation set only) are counted in the
notes but not kept: the timeline has no column for them.

Options: ``workers`` and ``on_corrupt`` as for every adapter; ``extra["crc"]`` is
``"header"`` (default: length CRCs checked, payloads never read) or ``"full"`` (every
payload CRC verified, every byte read; see :mod:`tsfreq.tfrecord`), and
``extra["readahead"]`` the positional-read window in bytes (default 1024), ``extra["split"]``
``"hash"`` or ``"official"`` (training*/validation* shards). ``workers="auto"`` starts a
process pool only when the estimated serial time clearly exceeds the pool's start-up cost
(:func:`auto_workers`; on the development VM a pool cost ~1.2 s, so a few thousand records
stay serial).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import multiprocessing
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tsfreq import geometry
from tsfreq.adapters import IndexOptions, IndexResult
from tsfreq.adapters.base import Adapter, Frames, Skips, report_progress
from tsfreq.adapters.options import SPLIT_MODES, AdapterOptions, option
from tsfreq.errors import InputError, TsfreqError
from tsfreq.executors import current_executor
from tsfreq.paths import Confinement, open_regular
from tsfreq.schema import CALIBRATION, CAMERA, TRAJECTORY_POINT
from tsfreq.storage import RangeFile, find_files, is_url, location, url_join
from tsfreq.tfrecord import (
    CRC_MODES,
    DEFAULT_READAHEAD,
    WIRE_FIXED64,
    WIRE_LEN,
    WIRE_VARINT,
    ByteSource,
    CorruptRecordError,
    ShardFile,
    TFRecordReader,
    WireField,
    WireFormatError,
    as_double,
    as_int64,
    group_fields,
    iter_fields,
    read_string,
    repeated_floats,
    walk_fields,
)

DATASET = "waymo"
FRAME_PERIOD_US = 100_000  # 10 Hz camera frames
STATE_STEP_S = 0.25  # 4 Hz past / future states
HEADING_MIN_SPEED = 0.5  # m/s; below it the heading is held, not read from a noisy velocity
COMMAND_SOURCE = "wod_intent"

CAMERA_NAMES = {
    1: "FRONT",
    2: "FRONT_LEFT",
    3: "FRONT_RIGHT",
    4: "SIDE_LEFT",
    5: "SIDE_RIGHT",
    6: "REAR_LEFT",
    7: "REAR",
    8: "REAR_RIGHT",
}
"""CameraName.Name enum -> native name."""
CAMERA_ROLES = {number: name.lower() for number, name in CAMERA_NAMES.items()}
"""CameraName.Name enum -> canonical role (the native names lower-cased are the roles)."""
INTENT_COMMANDS = {0: "unknown", 1: "straight", 2: "left", 3: "right"}
"""EgoIntent.Intent enum -> command."""

# Field numbers, from docs/formats.md.
E2ED_FRAME, E2ED_FUTURE, E2ED_PAST, E2ED_INTENT, E2ED_PREFERENCE = 1, 5, 6, 7, 8
FRAME_CONTEXT, FRAME_TIMESTAMP, FRAME_IMAGES = 1, 2, 4
CONTEXT_NAME, CONTEXT_CALIBRATIONS = 1, 2
IMAGE_NAME, IMAGE_DATA, IMAGE_POSE_TIMESTAMP = 1, 2, 5
CAL_NAME, CAL_INTRINSIC, CAL_EXTRINSIC, CAL_WIDTH, CAL_HEIGHT = 1, 2, 3, 4, 5
TRANSFORM_MATRIX = 1
STATE_ARRAYS = (1, 2, 3, 4, 5, 6, 7)  # pos_x, pos_y, pos_z, vel_x, vel_y, accel_x, accel_y

SHARD_GLOB = "*.tfrecord*"
MAX_IMAGE_SIDE = 65_535
MAX_FRAME_INDEX = 10**12 - 1  # 10**12 frames at 10 Hz: ~3,000 years; keeps t_us far inside int64
MAX_POSE_TIMESTAMP_S = 4_102_444_800.0  # 2100-01-01
_COMPRESSED_SUFFIXES = (".gz", ".zlib", ".zz", ".zst", ".bz2", ".snappy")


# --------------------------------------------------------------------------- decoded records


@dataclass(frozen=True)
class Calibration:
    """One camera's calibration as the timeline stores it."""

    number: int
    width: int | None
    height: int | None
    intrinsic: tuple[float, ...]  # K, 3x3 row-major
    distortion: tuple[float, ...]  # k1, k2, p1, p2, k3 (as many as present)
    extrinsic: tuple[float, ...]  # camera -> vehicle, 4x4 row-major (16) or empty


@dataclass
class States:
    """An EgoTrajectoryStates message: rows pos_x..accel_y (7, n); ``present`` marks shipped rows."""

    values: np.ndarray
    present: np.ndarray


@dataclass
class FrameRecord:
    """What indexing keeps of one E2EDFrame (JPEG payloads only as byte ranges)."""

    name: str = ""
    timestamp_micros: int = 0
    images: list[tuple[int, int, int, float]] = field(default_factory=list)  # enum, offset, length, pose_ts
    images_without_payload: int = 0
    calibrations: list[Calibration] = field(default_factory=list)
    past: States | None = None
    future: States | None = None
    intent: int = 0
    preferences: int = 0


@contextlib.contextmanager
def _located(base: int) -> Iterator[None]:
    """Re-raise wire errors of an in-memory sub-message at their absolute shard position."""
    try:
        yield
    except WireFormatError as exc:
        raise WireFormatError(base + exc.position, exc.reason) from None


def _expect(field_: WireField, wire_type: int, what: str) -> None:
    if field_.wire_type != wire_type:
        raise WireFormatError(
            field_.offset, f"{what} (field {field_.number}) has wire type {field_.wire_type}"
        )


OPTICAL_TO_WAYMO_CAMERA = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def _to_optical(matrix: np.ndarray) -> np.ndarray:
    """``matrix @ OPTICAL_TO_WAYMO_CAMERA``, done as the column permutation and negation it is.

    Exact, and the same bits everywhere: a BLAS product's zero signs depend on how it
    accumulates (``+ 0.0`` gives every exact zero the sign a sum from +0 gives it).
    """
    return np.column_stack([-matrix[:, 1], -matrix[:, 2], matrix[:, 0], matrix[:, 3]]) + 0.0


def decode_calibration(buf: bytes | memoryview) -> Calibration:
    """A CameraCalibration message: K from f_u, f_v, c_u, c_v; distortion k1..k3; extrinsic 4x4."""
    groups = group_fields(buf)
    number = _varint(groups, CAL_NAME, "camera name")
    raw = repeated_floats(buf, groups.get(CAL_INTRINSIC, ()), "d")
    if raw.size < 4:
        raise WireFormatError(
            0, f"camera {number}: intrinsic has {raw.size} values, needs f_u, f_v, c_u, c_v"
        )
    if not np.isfinite(raw).all():
        raise WireFormatError(0, f"camera {number}: intrinsic has a non-finite value ({raw.tolist()})")
    if not (raw[0] > 0 and raw[1] > 0):
        raise WireFormatError(0, f"camera {number}: focal lengths f_u={raw[0]}, f_v={raw[1]} are not positive")
    f_u, f_v, c_u, c_v = (float(v) for v in raw[:4])
    extrinsic: tuple[float, ...] = ()
    for transform in groups.get(CAL_EXTRINSIC, ()):
        _expect(transform, WIRE_LEN, "extrinsic")
        end = transform.offset + transform.length
        entries = [f for f in iter_fields(buf, transform.offset, end) if f.number == TRANSFORM_MATRIX]
        matrix = repeated_floats(buf, entries, "d")
        if matrix.size != 16:
            raise WireFormatError(
                transform.offset, f"camera {number}: extrinsic has {matrix.size} values, not 16"
            )
        if not np.isfinite(matrix).all():
            raise WireFormatError(transform.offset, f"camera {number}: extrinsic has a non-finite value")
        # Waymo's camera frame is x forward, y left, z up; the timeline's convention is the
        # optical frame (x right, y down, z along the optical axis), so that K projects
        # points taken through the inverse extrinsic directly.
        extrinsic = tuple(float(v) for v in _to_optical(matrix.reshape(4, 4)).ravel())
    width = _varint(groups, CAL_WIDTH, "width", None)
    height = _varint(groups, CAL_HEIGHT, "height", None)
    for side, value in (("width", width), ("height", height)):
        if value is not None and not 0 < value <= MAX_IMAGE_SIDE:
            raise WireFormatError(0, f"camera {number}: {side} {value} is outside [1, {MAX_IMAGE_SIDE}]")
    return Calibration(
        number=number,
        width=width,
        height=height,
        intrinsic=(f_u, 0.0, c_u, 0.0, f_v, c_v, 0.0, 0.0, 1.0),
        distortion=tuple(float(v) for v in raw[4:9]),
        extrinsic=extrinsic,
    )


def _varint(groups: dict[int, list[WireField]], number: int, what: str, default: int | None = 0) -> Any:
    """The last occurrence of a varint field (protobuf's rule for repeated scalars), type-checked."""
    if number not in groups:
        return default
    last = groups[number][-1]
    _expect(last, WIRE_VARINT, what)
    return last.value


def decode_states(buf: bytes | memoryview) -> States:
    """An EgoTrajectoryStates message (packed or unpacked floats) as a (7, n) array."""
    groups = group_fields(buf)
    rows = [repeated_floats(buf, groups.get(number, ()), "f") for number in STATE_ARRAYS]
    n = rows[0].size
    if rows[1].size != n:
        raise WireFormatError(0, f"trajectory has {n} pos_x but {rows[1].size} pos_y values")
    values = np.full((len(STATE_ARRAYS), n), np.nan)
    present = np.zeros(len(STATE_ARRAYS), dtype=bool)
    for i, row in enumerate(rows):
        if row.size == n:
            values[i] = row
            present[i] = True
        elif row.size:
            raise WireFormatError(0, f"trajectory array {STATE_ARRAYS[i]} has {row.size} values, not {n}")
    if not np.isfinite(values[present]).all():
        bad = int(np.flatnonzero(~np.isfinite(values).all(axis=1) & present)[0])
        raise WireFormatError(0, f"trajectory array {STATE_ARRAYS[bad]} has a non-finite value")
    return States(values, present)


class _Decoder:
    """Decodes E2EDFrame records from a byte source; caches calibrations by their bytes.

    A sequence repeats the same eight calibrations in every record, so decoding each
    distinct calibration message once keeps the per-record cost to a dictionary lookup.
    """

    def __init__(self) -> None:
        self.calibrations: dict[bytes, Calibration] = {}

    def record(self, source: ByteSource, start: int, end: int) -> FrameRecord:
        out = FrameRecord()
        frames = 0
        for f in walk_fields(source, start, end):
            if f.number == E2ED_FRAME:
                _expect(f, WIRE_LEN, "frame")
                frames += 1
                self._frame(source, f, out)
            elif f.number in (E2ED_PAST, E2ED_FUTURE):
                _expect(f, WIRE_LEN, "ego states")
                with _located(f.offset):
                    states = decode_states(source.read(f.offset, f.length))
                if f.number == E2ED_PAST:
                    out.past = states
                else:
                    out.future = states
            elif f.number == E2ED_INTENT:
                _expect(f, WIRE_VARINT, "intent")
                out.intent = as_int64(f.value)
            elif f.number == E2ED_PREFERENCE:
                out.preferences += 1  # payload skipped, see the module docstring
        if frames != 1:
            raise WireFormatError(start, f"E2EDFrame has {frames} frame fields, expected 1")
        if not out.name:
            raise WireFormatError(start, "frame.context.name is missing")
        return out

    def _frame(self, source: ByteSource, frame: WireField, out: FrameRecord) -> None:
        for f in walk_fields(source, frame.offset, frame.offset + frame.length):
            if f.number == FRAME_CONTEXT:
                _expect(f, WIRE_LEN, "context")
                with _located(f.offset):
                    self._context(source.read(f.offset, f.length), out)
            elif f.number == FRAME_TIMESTAMP:
                _expect(f, WIRE_VARINT, "timestamp_micros")
                out.timestamp_micros = as_int64(f.value)
            elif f.number == FRAME_IMAGES:
                _expect(f, WIRE_LEN, "image")
                self._image(source, f, out)

    def _context(self, buf: bytes | memoryview, out: FrameRecord) -> None:
        for f in iter_fields(buf):
            if f.number == CONTEXT_NAME:
                out.name = read_string(buf, f)
            elif f.number == CONTEXT_CALIBRATIONS:
                _expect(f, WIRE_LEN, "camera calibration")
                key = bytes(buf[f.offset : f.offset + f.length])
                calibration = self.calibrations.get(key)
                if calibration is None:
                    with _located(f.offset):
                        calibration = decode_calibration(key)
                    self.calibrations[key] = calibration
                out.calibrations.append(calibration)

    @staticmethod
    def _image(source: ByteSource, image: WireField, out: FrameRecord) -> None:
        number, payload, pose_ts = 0, None, 0.0
        for f in walk_fields(source, image.offset, image.offset + image.length):
            if f.number == IMAGE_NAME:
                _expect(f, WIRE_VARINT, "camera name")
                number = f.value
            elif f.number == IMAGE_DATA:
                _expect(f, WIRE_LEN, "image bytes")
                payload = (f.offset, f.length)  # the JPEG itself is never read
            elif f.number == IMAGE_POSE_TIMESTAMP:
                _expect(f, WIRE_FIXED64, "pose_timestamp")
                pose_ts = as_double(f.value)
                if not math.isfinite(pose_ts) or abs(pose_ts) > MAX_POSE_TIMESTAMP_S:
                    raise WireFormatError(f.offset, f"pose_timestamp {pose_ts} is not a finite time in seconds")
        if payload is None:
            out.images_without_payload += 1
            return
        out.images.append((number, payload[0], payload[1], pose_ts))


def parse_frame_name(name: str) -> tuple[str, int]:
    """``"<sequence id>-<frame index>"`` -> (sequence id, index); the id may itself hold dashes."""
    sequence, dash, index = name.rpartition("-")
    if not dash or not sequence or not (index.isascii() and index.isdigit()):
        raise ValueError(f"frame.context.name {name!r} is not '<sequence id>-<frame index>'")
    if len(index) > 12:
        raise ValueError(f"frame.context.name {name!r}: frame index above {MAX_FRAME_INDEX}")
    return sequence, int(index)


# --------------------------------------------------------------------------- trajectories


def derive_heading(x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray, past: bool) -> np.ndarray:
    """Heading (radians, relative to dt = 0) per state; arrays are (records, steps).

    Past arrays are right-aligned (the last column is dt = 0, heading 0), future arrays
    left-aligned (the first column is dt = 0.25 s). Vectorised over records; the loop is
    over the (at most ~20) steps, walking outward from dt = 0. See the module docstring.
    """
    rows, steps = x.shape
    heading = np.zeros((rows, steps))
    prev = np.zeros(rows)
    prev_x = np.zeros(rows)
    prev_y = np.zeros(rows)
    order = range(steps - 1, -1, -1) if past else range(steps)
    for k in order:
        if past and k == steps - 1:
            prev_x, prev_y = x[:, k], y[:, k]
            continue
        if past:  # motion from this (older) state toward the newer one
            dx, dy = prev_x - x[:, k], prev_y - y[:, k]
        else:
            dx, dy = x[:, k] - prev_x, y[:, k] - prev_y
        speed = geometry.hypot(vx[:, k], vy[:, k])
        from_disp = ~np.isfinite(speed)
        mx = np.where(from_disp, dx, vx[:, k])
        my = np.where(from_disp, dy, vy[:, k])
        magnitude = np.where(from_disp, geometry.hypot(dx, dy) / STATE_STEP_S, speed)
        turn = geometry.wrap_angle(geometry.heading(mx, my) - prev)
        turn = np.where(np.abs(turn) > np.pi / 2, geometry.wrap_angle(turn - np.pi), turn)  # velocity behind: reversing
        with np.errstate(invalid="ignore"):
            moving = magnitude >= HEADING_MIN_SPEED
        prev = np.where(moving, prev + turn, prev)
        heading[:, k] = prev
        prev_x, prev_y = x[:, k], y[:, k]
    return geometry.wrap_angle(heading)


def trajectory_column(states: list[States | None], past: bool) -> tuple[pa.Array, np.ndarray]:
    """list<TRAJECTORY_POINT> for each record (null where absent), and the dt = 0 state.

    The second result is a (records, 7) array of the last past state (NaN where none),
    meaningful only for ``past=True``.
    """
    count = len(states)
    lengths = np.array([0 if s is None else s.values.shape[1] for s in states], dtype=np.int64)
    valid = np.array([s is not None for s in states], dtype=bool)
    steps = int(lengths.max()) if count else 0
    grid = np.full((count, len(STATE_ARRAYS), steps), np.nan)
    present = np.zeros((count, len(STATE_ARRAYS)), dtype=bool)
    for r, s in enumerate(states):
        if s is None or not s.values.shape[1]:
            continue
        n = s.values.shape[1]
        if past:
            grid[r, :, steps - n :] = s.values
        else:
            grid[r, :, :n] = s.values
        present[r] = s.present
    column = np.arange(steps)
    if past:
        dt = np.broadcast_to((column - (steps - 1)) * STATE_STEP_S, (count, steps))
        inside = column[None, :] >= steps - lengths[:, None]
    else:
        dt = np.broadcast_to((column + 1) * STATE_STEP_S, (count, steps))
        inside = column[None, :] < lengths[:, None]
    x, y, vx, vy, ax, ay = (grid[:, i] for i in (0, 1, 3, 4, 5, 6))
    heading = derive_heading(x, y, vx, vy, past)

    def flat(values: np.ndarray, row: int | None = None) -> pa.Array:
        data = values[inside]
        if row is None:
            return pa.array(data, pa.float64())
        missing = np.broadcast_to(~present[:, row : row + 1], (count, steps))[inside]
        return pa.array(data, pa.float64(), mask=missing)

    points = pa.StructArray.from_arrays(
        [flat(dt), flat(x, 0), flat(y, 1), flat(heading), flat(vx, 3), flat(vy, 4), flat(ax, 5), flat(ay, 6)],
        fields=list(TRAJECTORY_POINT),
    )
    offsets = pa.array(np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32))
    column_array = pa.ListArray.from_arrays(offsets, points, mask=pa.array(~valid))
    current = np.full((count, len(STATE_ARRAYS)), np.nan)
    if steps:
        has = lengths > 0
        current[has] = np.where(present[has], grid[has, :, steps - 1], np.nan)
    return column_array, current


# --------------------------------------------------------------------------- one shard


@dataclass(frozen=True)
class ShardTask:
    """What a worker needs to index one shard (plain values, so it pickles cheaply)."""

    path: str
    uri: str  # the shard's path relative to the dataset root, as stored in the timeline
    crc: str = "header"
    readahead: int = DEFAULT_READAHEAD
    on_corrupt: str = "error"


@dataclass
class ShardIndex:
    """One shard's rows (a table with the columns listed in :func:`_shard_table`) and counts."""

    uri: str
    size: int
    table: pa.Table
    records: int
    framing_sha256: str
    bytes_read: int
    reads: int
    corrupt: list[CorruptRecordError]
    counts: dict[str, int]


class _ShardRows:
    """Columns of one shard, appended record by record and turned into Arrow at the end."""

    def __init__(self, uri: str) -> None:
        self.uri = uri
        self.scene: list[str] = []
        self.index: list[int] = []
        self.name: list[str] = []
        self.offset: list[int] = []
        self.timestamp: list[int] = []
        self.intent: list[int] = []
        self.past: list[States | None] = []
        self.future: list[States | None] = []
        self.camera_counts: list[int] = []
        self.camera_number: list[int] = []
        self.camera_t_us: list[int] = []
        self.camera_width: list[int | None] = []
        self.camera_height: list[int | None] = []
        self.camera_offset: list[int] = []
        self.camera_length: list[int] = []
        self.calibration_counts: list[int] = []
        self.calibration_ids: list[int] = []
        self.unique_calibrations: dict[Calibration, int] = {}
        self.counts = {
            "timestamp_nonzero": 0,
            "camera_time_offset": 0,
            "preference_frames": 0,
            "preference_trajectories": 0,
            "unknown_intent": 0,
            "unknown_camera_image": 0,
            "unknown_camera_calibration": 0,
            "camera_without_image": 0,
        }

    def add(self, record: FrameRecord, offset: int) -> None:
        sequence, index = parse_frame_name(record.name)
        numbers = [n for n, *_ in record.images]
        if len(set(numbers)) != len(numbers):
            raise ValueError(f"frame {record.name!r} has camera {max(numbers, key=numbers.count)} twice")
        t_us = index * FRAME_PERIOD_US
        self.scene.append(sequence)
        self.index.append(index)
        self.name.append(record.name)
        self.offset.append(offset)
        self.timestamp.append(record.timestamp_micros)
        self.intent.append(record.intent)
        self.past.append(record.past)
        self.future.append(record.future)
        counts = self.counts
        counts["timestamp_nonzero"] += record.timestamp_micros != 0
        counts["preference_frames"] += record.preferences > 0
        counts["preference_trajectories"] += record.preferences
        counts["unknown_intent"] += record.intent not in INTENT_COMMANDS
        counts["camera_without_image"] += record.images_without_payload
        calibrations = {c.number: c for c in record.calibrations if c.number in CAMERA_NAMES}
        counts["unknown_camera_calibration"] += len(record.calibrations) - len(calibrations)
        kept = 0
        for number, start, length, pose_ts in sorted(record.images):
            if number not in CAMERA_NAMES:
                counts["unknown_camera_image"] += 1
                continue
            kept += 1
            shift = 0
            if record.timestamp_micros and pose_ts:
                shift = round(pose_ts * 1e6) - record.timestamp_micros
                if abs(shift) >= FRAME_PERIOD_US:
                    shift = 0
                counts["camera_time_offset"] += shift != 0
            calibration = calibrations.get(number)
            self.camera_number.append(number)
            self.camera_t_us.append(t_us + shift)
            self.camera_width.append(calibration.width if calibration else None)
            self.camera_height.append(calibration.height if calibration else None)
            self.camera_offset.append(start)
            self.camera_length.append(length)
        self.camera_counts.append(kept)
        self.calibration_counts.append(len(calibrations))
        for number in sorted(calibrations):
            ids = self.unique_calibrations
            self.calibration_ids.append(ids.setdefault(calibrations[number], len(ids)))

    def table(self) -> pa.Table:
        past, current = trajectory_column(self.past, past=True)
        future, _ = trajectory_column(self.future, past=False)
        vx, vy, ax, ay = (
            pa.array(current[:, i], pa.float64(), mask=np.isnan(current[:, i])) for i in (3, 4, 5, 6)
        )
        speed = geometry.hypot(current[:, 3], current[:, 4])
        commands = pa.array(["unknown", *INTENT_COMMANDS.values()])
        intent = np.array(self.intent, dtype=np.int64)
        command_index = np.where(np.isin(intent, list(INTENT_COMMANDS)), intent + 1, 0)
        return pa.table(
            {
                "scene_id": pa.array(self.scene, pa.string()),
                "frame_index": pa.array(self.index, pa.int64()),
                "source_id": pa.array(self.name, pa.string()),
                "t_us": pa.array(np.array(self.index, dtype=np.int64) * FRAME_PERIOD_US, pa.int64()),
                "shard": pa.repeat(pa.scalar(self.uri, pa.string()), len(self.scene)),
                "record_offset": pa.array(self.offset, pa.int64()),
                "timestamp_micros": pa.array(self.timestamp, pa.int64()),
                "cameras": self._cameras(),
                "speed": pa.array(speed, pa.float64(), mask=np.isnan(speed)),
                "vx": vx,
                "vy": vy,
                "ax": ax,
                "ay": ay,
                "command": commands.take(pa.array(command_index)),
                "past": past,
                "future": future,
                "calibrations": self._calibrations(),
            }
        )

    def _cameras(self) -> pa.Array:
        numbers = pa.array(np.array(self.camera_number, dtype=np.int64))
        names = pa.array(["", *CAMERA_NAMES.values()]).take(numbers)
        roles = pa.array(["", *CAMERA_ROLES.values()]).take(numbers)
        values = pa.StructArray.from_arrays(
            [
                names,
                roles,
                pa.repeat(pa.scalar(self.uri, pa.string()), len(self.camera_number)),
                pa.array(self.camera_t_us, pa.int64()),
                pa.array(self.camera_width, pa.int32()),
                pa.array(self.camera_height, pa.int32()),
                pa.array(self.camera_offset, pa.int64()),
                pa.array(self.camera_length, pa.int64()),
            ],
            fields=list(CAMERA),
        )
        offsets = np.concatenate([[0], np.cumsum(np.array(self.camera_counts, dtype=np.int64))]).astype(
            np.int32
        )
        return pa.ListArray.from_arrays(pa.array(offsets), values)

    def _calibrations(self) -> pa.Array:
        unique = sorted(self.unique_calibrations, key=self.unique_calibrations.__getitem__)
        table = pa.StructArray.from_arrays(
            [
                pa.array([CAMERA_NAMES[c.number] for c in unique], pa.string()),
                pa.array([CAMERA_ROLES[c.number] for c in unique], pa.string()),
                pa.array([c.width for c in unique], pa.int32()),
                pa.array([c.height for c in unique], pa.int32()),
                pa.array([list(c.intrinsic) for c in unique], pa.list_(pa.float64())),
                pa.array([list(c.distortion) for c in unique], pa.list_(pa.float64())),
                pa.array([list(c.extrinsic) for c in unique], pa.list_(pa.float64())),
            ],
            fields=list(CALIBRATION),
        )
        values = table.take(pa.array(np.array(self.calibration_ids, dtype=np.int64)))
        offsets = np.concatenate([[0], np.cumsum(np.array(self.calibration_counts, dtype=np.int64))]).astype(
            np.int32
        )
        return pa.ListArray.from_arrays(pa.array(offsets), values)


def index_shard(task: ShardTask) -> ShardIndex:
    """Index one shard: framing checks, E2EDFrame structure, JPEG byte ranges (never the JPEGs)."""
    decoder = _Decoder()
    rows = _ShardRows(task.uri)
    with ShardFile(task.path, task.readahead) as shard:
        reader = TFRecordReader(shard, task.uri, crc=task.crc, on_corrupt=task.on_corrupt)
        for record in reader:
            try:
                decoded = decoder.record(record.source, record.data_offset, record.data_end)
                rows.add(decoded, record.offset)
            except (WireFormatError, ValueError) as exc:
                error = CorruptRecordError(
                    f"{task.uri}: record at byte offset {record.offset} is not a valid E2EDFrame: {exc}",
                    record.offset,
                    True,
                )
                if task.on_corrupt != "skip":
                    raise error from None
                reader.corrupt.append(error)
        return ShardIndex(
            uri=task.uri,
            size=shard.size,
            table=rows.table(),
            records=reader.records,
            framing_sha256=reader.framing_digest,
            bytes_read=shard.bytes_read,
            reads=shard.reads,
            corrupt=reader.corrupt,
            counts=rows.counts,
        )


# --------------------------------------------------------------------------- the dataset


def find_shards(root: Path, follow_symlinks: bool = False) -> list[Path]:
    """Every ``*.tfrecord*`` file under ``root`` (hidden paths ignored), by relative path.

    Each must be a regular file inside the root (symbolic links only with ``follow_symlinks``
    and only to targets inside the root); anything else at a shard name is a named error.
    """
    if is_url(root):
        return [Path(url) for _, url in _remote_shards(root)]
    if not root.is_dir():
        raise InputError(f"{root}: not a directory (expected WOD-E2E *.tfrecord* shards)")
    confinement = Confinement(root, follow_symlinks)
    shards = sorted(
        (
            p
            for p in root.rglob(SHARD_GLOB)
            if not any(part.startswith(".") for part in p.relative_to(root).parts)
            and not (p.is_dir() and not p.is_symlink())
        ),
        key=lambda p: p.relative_to(root).as_posix(),
    )
    for shard in shards:
        confinement.path(shard, "a WOD-E2E shard")
    if not shards:
        raise InputError(f"{root}: no {SHARD_GLOB} shards found")
    for shard in shards:
        if shard.name.endswith(_COMPRESSED_SUFFIXES):
            raise InputError(f"{shard}: compressed TFRecord shards are not supported; decompress them first")
    return shards


def _remote_shards(root: Path | str) -> list[tuple[str, str]]:
    """``(relative path, URL)`` of every shard under a URL root (object stores hold no links to confine)."""
    url = str(location(root))
    shards = find_files(url, SHARD_GLOB)
    if not shards:
        raise InputError(f"{url}: no {SHARD_GLOB} shards found")
    for rel, _ in shards:
        if rel.endswith(_COMPRESSED_SUFFIXES):
            raise InputError(f"{url_join(url, rel)}: compressed TFRecord shards are not supported; decompress them first")
    return shards


def _shard_tasks(root: Path, options: IndexOptions, settings: Any) -> list[ShardTask]:
    """One task per shard; a URL root gives tasks whose ``path`` is the shard's URL."""
    if is_url(root):
        return [ShardTask(url, rel, settings.crc, settings.readahead, options.on_corrupt)
                for rel, url in _remote_shards(root)]
    return [
        ShardTask(str(path), path.relative_to(root).as_posix(), settings.crc, settings.readahead, options.on_corrupt)
        for path in find_shards(root, options.follow_symlinks)
    ]


@dataclass(frozen=True)
class WaymoOptions(AdapterOptions):
    """The adapter's own options (``IndexOptions.extra``; ``--crc`` is ``crc``)."""

    dataset: ClassVar[str] = DATASET
    crc: str = option("header", "header: length CRCs only, JPEGs never read; full: every payload CRC",
                      choices=CRC_MODES)
    split: str = option("hash", "hash (default), official (training*/validation* shards) or auto (official where "
                        "the shards give both)", choices=SPLIT_MODES)
    readahead: int = option(DEFAULT_READAHEAD, "positional-read window (bytes)", low=16, high=1 << 26,
                            low_inclusive=True)


def _pool_context() -> multiprocessing.context.BaseContext:
    """``forkserver`` with this module preloaded where available, else ``spawn``; never ``fork``.

    ``fork`` would copy a parent whose Arrow and Polars thread pools may be running. The
    fork server imports this module once (it imports neither Polars nor the timeline code,
    see :func:`index_dataset`), so later pools start in milliseconds instead of paying an
    interpreter start and the imports per worker, as ``spawn`` does.

    Both start their processes with ``python -c``, which puts the current folder first on
    ``sys.path``: a ``tsfreq/`` folder there would shadow the installed package in the
    workers (BrokenProcessPool). ``PYTHONSAFEPATH`` (Python 3.11+) keeps it off.
    """
    os.environ.setdefault("PYTHONSAFEPATH", "1")
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([__name__])
        return context
    return multiprocessing.get_context("spawn")


POOL_START_S = 1.5
"""Cost of starting the worker pool (forkserver, this module preloaded), rounded up from ~1.2 s
measured on the loaded 2-core development VM; results also travel back pickled."""
RECORD_S = 5e-4
"""Serial indexing time per record (header CRCs): the lower of the in-process rates measured on
the idle 2-core VM (0.50 ms per small-JPEG record, 0.67 ms per realistic one; bench_waymo_index).
With 2.5e-4, ``auto`` stayed serial on 7,917 records where 2 workers were 1.28x faster as whole
commands; rounding down still makes ``auto`` choose a pool only when it clearly pays."""


def auto_workers(tasks: list[ShardTask], cpus: int | None = None) -> tuple[int, int]:
    """(workers, estimated records) for ``--workers auto``: a pool only where it is clearly faster.

    The record count of each shard is estimated from its size and its first record's length
    (one 12-byte read per shard). Shards are indexed whole, so with w workers the slowest one
    gets ceil(shards / w) of them: w is the count that minimises
    ``POOL_START_S + serial x ceil(shards / w) / shards``, and 1 unless that beats the serial time.
    """
    cpus = cpus if cpus is not None else len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)
    records = sum(_estimated_records(task) for task in tasks)
    serial = records * RECORD_S
    best, best_time = 1, serial
    for workers in range(2, min(cpus, len(tasks)) + 1):
        estimate = POOL_START_S + serial * math.ceil(len(tasks) / workers) / len(tasks)
        if estimate < best_time:
            best, best_time = workers, estimate
    return best, records


def _estimated_records(task: ShardTask) -> int:
    if is_url(task.path):
        try:
            remote = RangeFile(str(location(task.path)))
            size, header = remote.size, remote.pread(8, 0)
        except (TsfreqError, OSError):
            return 0
        return max(1, size // max(int.from_bytes(header, "little") + 16, 16)) if len(header) == 8 else 0
    try:
        fd = open_regular(task.path)
    except (OSError, ValueError):
        return 0
    try:
        size = os.fstat(fd).st_size
        header = os.pread(fd, 8, 0)
    finally:
        os.close(fd)
    if len(header) < 8:
        return 0
    length = int.from_bytes(header, "little")
    return max(1, size // max(length + 16, 16)) if length < size else 1


def index_shards(tasks: list[ShardTask], workers: int) -> list[ShardIndex]:
    """Index shards serially (one worker), in a process pool, or as Ray tasks; results in task order.

    Under ``--executor ray`` (:func:`tsfreq.executors.current_executor`) each shard is one
    Ray task and ``workers`` is not used: the cluster's CPUs set the parallelism. Every
    worker must read the shards at the same path (a shared filesystem).
    """
    done: list[ShardIndex] = []
    frames = 0

    def step(shard: ShardIndex) -> None:
        nonlocal frames
        done.append(shard)
        frames += shard.table.num_rows
        report_progress("reading shards", len(done), len(tasks), frames)

    report_progress("reading shards", 0, len(tasks), 0)
    executor = current_executor()
    if executor.distributed:
        for shard in executor.map_ordered(index_shard, ((task,) for task in tasks), kind="shard"):
            step(shard)
        return done
    if workers == 1 or len(tasks) == 1:
        for task in tasks:
            step(index_shard(task))
        return done
    with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=_pool_context()) as pool:
        for shard in pool.map(index_shard, tasks):
            step(shard)
    return done


def _scene_codes(frames: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """Integer codes of scene_id and the frame indices, for vectorised checks."""
    codes = pc.dictionary_encode(frames["scene_id"]).combine_chunks().indices.to_numpy()
    return codes.astype(np.int64), frames["frame_index"].to_numpy()


def _check_duplicates(frames: pa.Table, root: Path) -> None:
    codes, index = _scene_codes(frames)
    order = np.lexsort((index, codes))
    same = (codes[order][1:] == codes[order][:-1]) & (index[order][1:] == index[order][:-1])
    if not same.any():
        return
    first = order[int(np.argmax(same))]
    scene, frame_index = frames["scene_id"][first].as_py(), int(index[first])
    hits = frames.filter(
        pc.and_(pc.equal(frames["scene_id"], scene), pc.equal(frames["frame_index"], frame_index))
    )
    places = sorted(zip(hits["shard"].to_pylist(), hits["record_offset"].to_pylist(), strict=True))
    (shard_a, offset_a), (shard_b, offset_b) = places[0], places[1]
    raise InputError(
        f"{root}: frame {scene}-{frame_index} appears more than once: "
        f"in {shard_a} at byte offset {offset_a} and in {shard_b} at byte offset {offset_b} "
        f"({int(same.sum())} duplicate records share a '<sequence id>-<frame index>' name)"
    )


def fingerprint(shards: list[ShardIndex]) -> dict[str, Any]:
    """Shard names, sizes and record framing digests, plus one digest over all of them."""
    entries = [
        {"name": s.uri, "size": s.size, "records": s.records, "framing_sha256": s.framing_sha256}
        for s in shards
    ]
    overall = hashlib.sha256(json.dumps(entries, sort_keys=True).encode()).hexdigest()
    return {
        "method": (
            "tfrecord-framing-sha256/v1: per shard, sha256 over each record's uint64 length and its stored "
            "masked CRC-32C of the payload, in file order; the stored CRC covers every payload byte (JPEGs "
            "included) as written, so any re-written content changes it, for 16 bytes read per record. "
            "Bytes altered without a matching CRC are corruption, which crc='full' detects."
        ),
        "shards": entries,
        "sha256": overall,
    }


def _notes(frames: pa.Table, shards: list[ShardIndex], counts: dict[str, int], crc: str) -> list[str]:
    total = frames.num_rows
    codes, index = _scene_codes(frames)
    order = np.lexsort((index, codes))
    gaps = int(np.count_nonzero((np.diff(index[order]) > 1) & (np.diff(codes[order]) == 0)))
    read = sum(s.bytes_read for s in shards)
    size = sum(s.size for s in shards)
    nonzero = counts["timestamp_nonzero"]
    notes = [
        "order and time: frame.context.name '<sequence id>-<frame index>' gives scene_id and order; "
        f"t_us = frame index x {FRAME_PERIOD_US} us (10 Hz); index gaps stay gaps ({gaps} gaps)",
        f"frame.timestamp_micros: nonzero in {nonzero} of {total} frames"
        + ("; recorded here only, order and t_us follow the frame index" if nonzero else " (as released)"),
        "camera t_us: the frame time, shifted by pose_timestamp - timestamp_micros where both are nonzero "
        f"and closer than one frame ({counts['camera_time_offset']} camera images shifted)",
        "trajectories: past at dt = -(n-1-i) x 0.25 s, future at (i+1) x 0.25 s; heading derived from the "
        f"velocity direction (continuity-resolved, held below {HEADING_MIN_SPEED} m/s), relative to dt = 0; "
        "ego speed/vx/vy/ax/ay from the last past state; global x/y/yaw null",
        f"preference trajectories: {counts['preference_trajectories']} "
        f"in {counts['preference_frames']} frames, counted but not kept (no timeline column for them)",
        f"crc={crc}: "
        + (
            "length headers checked, payload CRCs read for the fingerprint but not verified (JPEGs not read)"
            if crc == "header"
            else "length headers and payload CRCs verified (every byte read)"
        )
        + f"; read {read} of {size} bytes ({100.0 * read / max(size, 1):.3f}%) in "
        f"{sum(s.reads for s in shards)} positional reads",
    ]
    if counts["unknown_intent"]:
        notes.append(f"{counts['unknown_intent']} frames carry an intent outside the enum; command 'unknown'")
    corrupt = [str(error) for s in shards for error in s.corrupt]
    notes.extend(f"skipped: {message}" for message in corrupt[:20])
    if len(corrupt) > 20:
        notes.append(f"skipped: ... and {len(corrupt) - 20} more corrupt records")
    return notes


class WaymoAdapter(Adapter):
    """WOD-E2E: every ``*.tfrecord*`` shard under the root (see the module docstring)."""

    name = DATASET
    options_class = WaymoOptions

    def discover(self, root: Path, options: IndexOptions, settings: Any) -> tuple[Path, list[ShardTask]]:
        return root, _shard_tasks(root, options, settings)

    def read(
        self, inputs: tuple[Path, list[ShardTask]], options: IndexOptions, settings: Any, skip: Skips
    ) -> Frames:
        root, tasks = inputs
        workers = options.workers
        chosen = ""
        if workers == "auto":
            workers, estimate = auto_workers(tasks)
            chosen = f"workers=auto: {workers} for {len(tasks)} shard(s), about {estimate} records"
        shards = index_shards(tasks, int(workers))
        frames = pa.concat_tables([s.table for s in shards])
        _check_duplicates(frames, root)
        counts: dict[str, int] = {}
        for s in shards:
            for key, value in s.counts.items():
                counts[key] = counts.get(key, 0) + value
        errors = [error for s in shards for error in s.corrupt]
        skip("corrupt_record", sum(error.resumable for error in errors))  # one record lost each
        skip("corrupt_shard_tail", sum(not error.resumable for error in errors))  # the rest of a shard each
        for key in ("unknown_camera_image", "unknown_camera_calibration", "camera_without_image"):
            skip(key, counts[key])
        rows = frames.num_rows
        table = frames.append_column("dataset", pa.repeat(pa.scalar(DATASET, pa.string()), rows))
        for name in ("x", "y", "yaw"):
            table = table.append_column(name, pa.nulls(rows, pa.float64()))
        table = table.append_column("command_source", pa.repeat(pa.scalar(COMMAND_SOURCE, pa.string()), rows))
        notes = _notes(frames, shards, counts, settings.crc) + ([chosen] if chosen else [])
        return Frames(table, None, str(root), notes, state=shards,
                      official_splits=_official_splits(frames) if settings.split in ("official", "auto") else None)

    def fingerprint(
        self, inputs: tuple[Path, list[ShardTask]], options: IndexOptions, settings: Any, frames: Frames | None
    ) -> dict[str, Any]:
        shards = frames.state if frames is not None else [_framing(task) for task in inputs[1]]
        return fingerprint(shards)

    def finalize(self, table: pa.Table, origin: str) -> pa.Table:
        # Imported here, not at the top, so that pool workers (which run index_shard only)
        # never import Polars: lighter to start, and nothing of Polars' threads near a fork.
        from tsfreq.timeline import finalize_timeline

        return finalize_timeline(table, origin)


def _framing(task: ShardTask) -> ShardIndex:
    """A shard's framing digest and record count only (what the fingerprint needs; nothing decoded)."""
    with ShardFile(task.path, task.readahead) as shard:
        reader = TFRecordReader(shard, task.uri, crc=task.crc, on_corrupt=task.on_corrupt)
        for _ in reader:
            pass
        return ShardIndex(task.uri, shard.size, pa.table({}), reader.records, reader.framing_digest,
                          shard.bytes_read, shard.reads, reader.corrupt, {})


def _official_splits(frames: pa.Table) -> dict[str, str] | None:
    """WOD-E2E's own split: scenes of ``training*`` shards -> train, ``validation*`` -> val.

    None when any shard name says neither (then the hash split is the only one), or when a
    sequence has records in both kinds of shard (it has no single official split).
    """
    if not frames.num_rows:
        return None
    kinds: dict[str, str] = {}
    pairs = frames.select(["scene_id", "shard"]).group_by(["scene_id", "shard"], use_threads=False).aggregate([])
    for scene, shard in sorted(zip(pairs["scene_id"].to_pylist(), pairs["shard"].to_pylist(), strict=True)):
        name = shard.rsplit("/", 1)[-1]
        kind = "train" if name.startswith("training") else "val" if name.startswith("validation") else None
        if kind is None:
            return None
        if kinds.setdefault(scene, kind) != kind:
            raise InputError(f"sequence {scene!r} has records in both training and validation shards")
    return kinds


ADAPTER = WaymoAdapter()


def index_dataset(root: Path, options: IndexOptions) -> IndexResult:
    """Index every WOD-E2E shard under ``root`` into a timeline (see the module docstring)."""
    return ADAPTER.index(Path(root), options)
