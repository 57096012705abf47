"""Deterministic WOD-E2E fixture: E2EDFrame TFRecord shards with the release's real quirks.

Written with tsfreq's own wire encoder (no protobuf or TensorFlow), field numbers from
docs/formats.md. What it reproduces, so the adapter is tested against the awkward parts:

* records of every sequence shuffled over several shards;
* ``timestamp_micros`` zero (written explicitly in some records, omitted in others);
* a first frame index above 0, an index gap of several frames and one of a single frame;
* trajectories packed in some records and unpacked in others, calibration intrinsics
  unpacked (as the real files are) in some sequences and packed in others;
* camera images written in a shuffled order, preference trajectories on some frames only,
  intent omitted (UNKNOWN) on a sequence's first frames;
* plausible kinematics from one integrated rear-axle path per sequence (a straight drive
  with a full stop, a left turn, a right turn), so intents vary and headings are known.

``future_states="positions"`` writes future states with pos_x/pos_y/pos_z only, as the
real WOD-E2E releases do (no velocities or accelerations); the default ``"full"`` writes
all seven arrays (the bundled sample).

``jpeg="small"`` writes distinct tiny JPEGs (96 px wide, the role's colour, a bar that
moves with the frame index): a few MB in all. ``jpeg="realistic"`` writes one ~100-300 KB
JPEG per camera at the release's image sizes and reuses its bytes in every record, for
benchmarks of what indexing reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from tsfreq import geometry
from tsfreq.tfrecord import (
    encode_record,
    field_bytes,
    field_double,
    field_float,
    field_repeated,
    field_string,
    field_varint,
)

GENERATOR_VERSION = 2

# The release's facts (shared/docs/formats.md), written here rather than imported from the
# adapter, so that a wrong constant in the reader cannot be wrong in its test data as well.
FRAME_PERIOD_US = 100_000  # camera frames at 10 Hz
STATE_STEP_S = 0.25  # past and future states at 4 Hz
CAMERA_NAMES = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT",
                6: "REAR_LEFT", 7: "REAR", 8: "REAR_RIGHT"}
"""CameraName.Name enum values -> names, as in the release's protobuf."""
SAMPLE_FOLDER = "WOD_E2E_sample"
PAST_STEPS, FUTURE_STEPS = 16, 20
INTENT_STRAIGHT, INTENT_LEFT, INTENT_RIGHT = 1, 2, 3
TURN_INTENT_RAD = 0.35  # heading change over the 5 s future that makes a turn intent

SMALL_SIZES = {
    1: (96, 64),
    2: (96, 64),
    3: (96, 64),
    4: (96, 64),
    5: (96, 64),
    6: (96, 48),
    7: (96, 40),
    8: (96, 48),
}
"""(width, height) per camera enum for the small fixture; the rear cameras are shorter, as in the release."""
REALISTIC_SIZES = {
    1: (972, 1079),
    2: (972, 1079),
    3: (972, 1079),
    4: (972, 1079),
    5: (972, 1079),
    6: (972, 587),
    7: (972, 551),
    8: (972, 587),
}
"""(width, height) per camera enum as docs/formats.md lists them (unverified there, fine here)."""
CAMERA_YAW_DEG = {1: 0, 2: 45, 3: -45, 4: 90, 5: -90, 6: 135, 7: 180, 8: -135}
ROLE_COLOURS = {
    1: (40, 40, 200),
    2: (40, 200, 40),
    3: (200, 40, 40),
    4: (40, 200, 200),
    5: (200, 40, 200),
    6: (200, 200, 40),
    7: (120, 120, 120),
    8: (230, 230, 230),
}
"""BGR background per camera enum, so a test can tell which camera a decoded JPEG shows."""


# --------------------------------------------------------------------------- kinematics


def _bump(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """Raised-cosine bump: 0 outside [start, end], 1 at the middle; its integral is (end - start) / 2."""
    phase = np.clip((t - start) / (end - start), 0.0, 1.0)
    return 0.5 - 0.5 * geometry.cos(2 * np.pi * phase)


def _ramp(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """Smooth step from 0 (before ``start``) to 1 (after ``end``)."""
    phase = np.clip((t - start) / (end - start), 0.0, 1.0)
    return 0.5 - 0.5 * geometry.cos(np.pi * phase)


@dataclass(frozen=True)
class SequenceSpec:
    """One fixture sequence: its id, manoeuvre, first frame index, length and missing indices."""

    sequence_id: str
    manoeuvre: str  # "straight_stop", "left" or "right"
    first_index: int
    frames: int  # index span, gaps included
    gaps: frozenset[int] = field(default_factory=frozenset)
    packed_calibration: bool = False

    @property
    def indices(self) -> list[int]:
        return [i for i in range(self.first_index, self.first_index + self.frames) if i not in self.gaps]

    @cached_property
    def motion(self) -> Motion:
        return Motion(self.manoeuvre, self.frames * FRAME_PERIOD_US / 1e6)


class Motion:
    """A rear-axle path integrated from speed and curvature profiles, sampled at any time.

    Time ``t`` is seconds since the sequence's first frame; the path covers the 4 s before
    it and the 5 s after its last frame, so every frame has full past and future states.
    """

    STEP = 0.01

    def __init__(self, manoeuvre: str, seconds: float) -> None:
        t = np.arange(-4.5, seconds + 5.5, self.STEP)
        if manoeuvre == "straight_stop":
            speed = 8.0 * (1.0 - _ramp(t, 6.0, 9.0) + _ramp(t, 11.0, 14.0))
            curvature = 0.002 * geometry.sin(0.3 * t)
        elif manoeuvre in ("left", "right"):
            sign = 1.0 if manoeuvre == "left" else -1.0
            speed = np.full_like(t, 7.0)
            start, end = (8.0, 13.0) if manoeuvre == "left" else (6.0, 11.0)
            curvature = sign * math.pi / (7.0 * (end - start)) * _bump(t, start, end)  # a 90 degree turn
        else:
            raise ValueError(f"unknown manoeuvre {manoeuvre!r}")
        yaw = np.concatenate(
            [[0.0], np.cumsum(0.5 * (speed * curvature)[1:] + 0.5 * (speed * curvature)[:-1])]
        )
        yaw *= self.STEP
        x = np.concatenate([[0.0], np.cumsum(speed[1:] * geometry.cos(yaw[1:]))]) * self.STEP
        y = np.concatenate([[0.0], np.cumsum(speed[1:] * geometry.sin(yaw[1:]))]) * self.STEP
        self.t, self.x, self.y, self.yaw, self.speed = t, x, y, yaw, speed
        self.accel = np.gradient(speed, self.STEP)
        self.curvature = curvature

    def sample(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """Global x, y, yaw, speed, longitudinal accel and lateral accel (v^2 kappa) at ``t``."""
        get = {
            name: np.interp(t, self.t, getattr(self, name)) for name in ("x", "y", "yaw", "speed", "accel")
        }
        get["lateral"] = get["speed"] ** 2 * np.interp(t, self.t, self.curvature)
        return get

    def ego_states(self, t0: float, dts: np.ndarray) -> dict[str, np.ndarray]:
        """States at ``t0 + dts`` in the vehicle frame at ``t0`` (x forward, y left), with the true yaw."""
        now = self.sample(np.array([t0]))
        at = self.sample(t0 + dts)
        yaw0 = float(now["yaw"][0])
        cos0, sin0 = float(geometry.cos(-yaw0)), float(geometry.sin(-yaw0))
        dx, dy = at["x"] - now["x"][0], at["y"] - now["y"][0]
        heading = at["yaw"] - yaw0
        gvx, gvy = at["speed"] * geometry.cos(at["yaw"]), at["speed"] * geometry.sin(at["yaw"])
        gax = at["accel"] * geometry.cos(at["yaw"]) - at["lateral"] * geometry.sin(at["yaw"])
        gay = at["accel"] * geometry.sin(at["yaw"]) + at["lateral"] * geometry.cos(at["yaw"])
        return {
            "x": cos0 * dx - sin0 * dy,
            "y": sin0 * dx + cos0 * dy,
            "z": np.zeros_like(dx),
            "vx": cos0 * gvx - sin0 * gvy,
            "vy": sin0 * gvx + cos0 * gvy,
            "ax": cos0 * gax - sin0 * gay,
            "ay": sin0 * gax + cos0 * gay,
            "heading": (heading + np.pi) % (2 * np.pi) - np.pi,
        }


PAST_DT = (np.arange(PAST_STEPS) - (PAST_STEPS - 1)) * STATE_STEP_S
FUTURE_DT = (np.arange(FUTURE_STEPS) + 1) * STATE_STEP_S


def default_sequences(count: int = 3, seconds: float = 20.0) -> list[SequenceSpec]:
    """The fixture's sequences: manoeuvres cycle straight_stop, left, right; ids are fixed hex strings."""
    frames = round(seconds * 1e6 / FRAME_PERIOD_US)
    specs = []
    for k in range(count):
        manoeuvre = ("straight_stop", "left", "right")[k % 3]
        first = (3, 17, 0)[k % 3] + 40 * (k // 3)
        gaps: frozenset[int] = frozenset()
        if k % 3 == 0 and frames > 60:
            gaps = frozenset(range(first + frames // 2 - 20, first + frames // 2 - 15))  # five frames missing
        elif k % 3 == 1 and frames > 30:
            gaps = frozenset({first + frames // 2})
        sequence_id = f"{(0x3F2A9C1E07D84B5C * (k + 1)) % (1 << 64):016x}"
        specs.append(SequenceSpec(sequence_id, manoeuvre, first, frames, gaps, packed_calibration=k % 2 == 1))
    return specs


def intent_for(spec: SequenceSpec, index: int) -> int:
    """Intent from the heading change over the future (0 = UNKNOWN on a sequence's first 4 frames)."""
    if index < spec.first_index + 4:
        return 0
    t0 = (index - spec.first_index) * FRAME_PERIOD_US / 1e6
    turn = float(spec.motion.ego_states(t0, FUTURE_DT[-1:])["heading"][0])
    if turn > TURN_INTENT_RAD:
        return INTENT_LEFT
    if turn < -TURN_INTENT_RAD:
        return INTENT_RIGHT
    return INTENT_STRAIGHT


# --------------------------------------------------------------------------- messages


def encode_states(states: dict[str, np.ndarray], packed: bool, score: float | None = None) -> bytes:
    """EgoTrajectoryStates: pos_x..accel_y as repeated floats, optional preference_score."""
    names = ("x", "y", "z", "vx", "vy", "ax", "ay")
    body = b"".join(field_repeated(i + 1, states[n], "f", packed) for i, n in enumerate(names) if n in states)
    if score is not None:
        body += field_float(8, score)
    return body


def _transform(matrix: np.ndarray, packed: bool) -> bytes:
    return field_repeated(1, matrix.reshape(-1), "d", packed)


def camera_extrinsic(number: int) -> np.ndarray:
    """Camera-to-vehicle 4x4 (Waymo camera frame: x along the optical axis, y left, z up)."""
    yaw = math.radians(CAMERA_YAW_DEG[number])
    c, s = float(geometry.cos(yaw)), float(geometry.sin(yaw))
    matrix = np.eye(4)
    matrix[:2, :2] = [[c, -s], [s, c]]
    matrix[:3, 3] = [1.5 * c + 1.0, 0.9 * s, 2.1]
    return matrix


def camera_intrinsic(number: int, width: int, height: int) -> list[float]:
    """f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 for a camera of the given size."""
    focal = 1.05 * width
    return [focal, focal, width / 2 + 0.5 * number, height / 2 - 0.25 * number, -0.3 + 0.01 * number, 0.1,
            0.001, -0.0005, 0.0]  # fmt: skip


def encode_calibration(number: int, width: int, height: int, packed: bool) -> bytes:
    return (
        field_varint(1, number)
        + field_repeated(2, camera_intrinsic(number, width, height), "d", packed)
        + field_bytes(3, _transform(camera_extrinsic(number), packed))
        + field_varint(4, width)
        + field_varint(5, height)
        + field_varint(6, 2)  # rolling_shutter_direction: present in real files, ignored by the reader
    )


def small_jpeg(number: int, index: int, size: tuple[int, int]) -> bytes:
    """A tiny JPEG in the camera's colour with a bar whose position encodes the frame index."""
    width, height = size
    image = np.empty((height, width, 3), dtype=np.uint8)
    image[:] = ROLE_COLOURS[number]
    column = (index * 7) % (width - 8)
    image[:, column : column + 8] = 0
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 70, cv2.IMWRITE_JPEG_OPTIMIZE, 1])
    assert ok
    return bytes(data.tobytes())


def realistic_jpeg(number: int, size: tuple[int, int], seed: int = 0) -> bytes:
    """A ~100-300 KB JPEG at the release's size: smoothed noise over a gradient, like a street scene."""
    width, height = size
    rng = np.random.default_rng(seed + number)
    noise = cv2.GaussianBlur(rng.normal(0.0, 40.0, (height, width, 3)).astype(np.float32), (0, 0), 1.2)
    ramp = np.linspace(60, 190, height, dtype=np.float32)[:, None, None]
    image = np.clip(noise + ramp + np.array(ROLE_COLOURS[number], np.float32) * 0.3, 0, 255).astype(np.uint8)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    return bytes(data.tobytes())


def _pose_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = float(geometry.cos(yaw)), float(geometry.sin(yaw))
    matrix = np.eye(4)
    matrix[:2, :2] = [[c, -s], [s, c]]
    matrix[:2, 3] = [x, y]
    return matrix


class _RecordWriter:
    """Builds E2EDFrame records for one fixture configuration (calibrations encoded once)."""

    def __init__(self, jpeg: str, seed: int, future_states: str = "full") -> None:
        self.jpeg = jpeg
        self.future_states = future_states
        self.sizes = SMALL_SIZES if jpeg == "small" else REALISTIC_SIZES
        self.rng = np.random.default_rng(seed)
        self.realistic = (
            {n: realistic_jpeg(n, self.sizes[n], seed) for n in CAMERA_NAMES} if jpeg == "realistic" else {}
        )
        self._calibrations: dict[bool, bytes] = {}

    def calibrations(self, packed: bool) -> bytes:
        if packed not in self._calibrations:
            self._calibrations[packed] = b"".join(
                field_bytes(2, encode_calibration(n, *self.sizes[n], packed)) for n in CAMERA_NAMES
            )
        return self._calibrations[packed]

    def image(self, number: int, index: int) -> bytes:
        if self.jpeg == "realistic":
            return self.realistic[number]
        return small_jpeg(number, index, self.sizes[number])

    def record(self, spec: SequenceSpec, index: int) -> bytes:
        t0 = (index - spec.first_index) * FRAME_PERIOD_US / 1e6
        motion = spec.motion
        now = motion.sample(np.array([t0]))
        pose = _transform(_pose_matrix(float(now["x"][0]), float(now["y"][0]), float(now["yaw"][0])), True)
        context = field_string(1, f"{spec.sequence_id}-{index}") + self.calibrations(spec.packed_calibration)
        frame = field_bytes(1, context)
        if index % 2 == 0:
            frame += field_varint(2, 0)  # timestamp_micros: zero in this release, sometimes written
        frame += field_bytes(3, pose)
        speed = float(now["speed"][0])
        velocity = field_float(1, speed) + field_float(2, 0.0) + field_float(3, 0.0)
        for number in self.rng.permutation(list(CAMERA_NAMES)):
            number = int(number)
            image = (
                field_varint(1, number)
                + field_bytes(2, self.image(number, index))
                + field_bytes(3, pose)
                + field_bytes(4, velocity)
                + field_double(5, 0.0)  # pose_timestamp
                + field_double(6, 0.004)  # shutter
                + field_double(7, 0.0)
                + field_double(8, 0.0)
            )
            frame += field_bytes(4, image)
        packed = index % 2 == 0
        future = motion.ego_states(t0, FUTURE_DT)
        past = motion.ego_states(t0, PAST_DT)
        out = field_bytes(1, frame)
        shipped = future if self.future_states == "full" else {k: future[k] for k in ("x", "y", "z")}
        out += field_bytes(5, encode_states(shipped, packed))
        out += field_bytes(6, encode_states(past, not packed if index % 3 == 0 else packed))
        intent = intent_for(spec, index)
        if intent:
            out += field_varint(7, intent)
        if spec.manoeuvre == "left" and index % 10 == 0:
            for k, score in enumerate((9.0, 6.5, 3.0)):
                alternative = {"x": future["x"], "y": future["y"] + 0.5 * (k - 1)}
                out += field_bytes(8, encode_states(alternative, True, score))
        return out


def generate(
    out: Path,
    *,
    sequences: int = 3,
    seconds: float = 20.0,
    shards: int = 4,
    seed: int = 0,
    jpeg: str = "small",
    future_states: str = "full",
) -> Path:
    """Write ``shards`` E2EDFrame shards into ``out/WOD_E2E_sample`` and return that dataset root.

    Deterministic in all arguments. The defaults give three 20 s sequences (about 600
    records, ~4 MB) in a few seconds; ``jpeg="realistic"`` gives ~1.6 MB records for
    benchmarks (keep ``sequences * seconds`` small there). ``future_states="positions"``
    writes positions-only futures (see the module docstring).
    """
    if jpeg not in ("small", "realistic"):
        raise ValueError(f"jpeg must be 'small' or 'realistic', not {jpeg!r}")
    if future_states not in ("full", "positions"):
        raise ValueError(f"future_states must be 'full' or 'positions', not {future_states!r}")
    root = Path(out) / SAMPLE_FOLDER
    root.mkdir(parents=True, exist_ok=True)
    writer = _RecordWriter(jpeg, seed, future_states)
    specs = default_sequences(sequences, seconds)
    keys = [(spec, index) for spec in specs for index in spec.indices]
    order = np.random.default_rng(seed + 1).permutation(len(keys))
    for number, chunk in enumerate(np.array_split(order, shards)):
        path = root / f"training.tfrecord-{number:05d}-of-{shards:05d}"
        with open(path, "wb") as handle:
            for position in chunk:
                spec, index = keys[int(position)]
                handle.write(encode_record(writer.record(spec, index)))
    return root
