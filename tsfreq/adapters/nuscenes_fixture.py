"""Writes a synthetic nuScenes dataset in the *native* layout, quirks included.

The tests and the benchmark need nuScenes tables without the real (licensed) data, so
this module writes ``<out>/v1.0-<version>/*.json``, ``samples/`` and ``sweeps/`` JPEGs,
``maps/`` and ``can_bus/`` the way the real release lays them out, with the quirks
that a reader must honour (see docs/formats.md):

* cameras at a nominal 12 Hz with **dropped sweeps** (sometimes 4 instead of 5 between
  keyframes), a keyframe every 6th camera frame, the lidar at 20 Hz and five radars at
  13 Hz interleaved, every record with its **own ego pose**;
* the six cameras fire at **per-camera offsets** (up to 25 ms from CAM_FRONT), so one
  frame spans tens of milliseconds;
* ``prev``/``next`` chains per sensor and scene, ended by **empty strings**; a sweep's
  ``sample_token`` names the next keyframe in time;
* scene 4, 8, ... (index % 4 == 3) loses ``CAM_BACK_LEFT`` for a stretch of its middle;
* CAN-bus ``scene-XXXX_pose.json`` (50 Hz, ego-frame vel/accel) for even-indexed scenes
  only; manoeuvres cycle straight, left turn, right turn so derived commands vary.

Everything is drawn from NumPy generators seeded by ``(seed, scene, purpose)``, so a run
writes the same bytes every time (given the same NumPy, Polars and OpenCV versions) and a
scene's content does not depend on how many scenes are generated. Columns are built with
NumPy and Polars and written scene batch by scene batch, which keeps the trainval-scale
benchmark tables (850 scenes, ~2.7 M sample_data records) to a couple of minutes and
bounded memory. JSON is laid out like the release (one key per line), so file sizes are
close to the real ones. Lidar and radar payload files are not written.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np
import polars as pl

CAMERA_PERIOD_US = 1e6 / 12
LIDAR_PERIOD_US = 50_000
RADAR_PERIOD_US = 1e6 / 13
SAMPLE_PERIOD_US = 500_000
CAMERA_FRAMES_PER_SAMPLE = 6
LIDAR_SWEEPS_PER_SAMPLE = 10
FRONT_DELAY_US = 10_000  # CAM_FRONT fires this long after the lidar keyframe time
DROP_PROBABILITY = 0.05  # per camera sweep (never a keyframe)
MISSING_CAMERA = "CAM_BACK_LEFT"
MISSING_STRETCH = (0.35, 0.65)  # fraction of the scene's duration without MISSING_CAMERA

# channel -> (offset from CAM_FRONT in µs, mount yaw in rad, mount translation x, y, z in m)
CAMERA_RIG: dict[str, tuple[int, float, tuple[float, float, float]]] = {
    "CAM_FRONT": (0, 0.0, (1.70, 0.02, 1.51)),
    "CAM_FRONT_RIGHT": (8_000, -0.96, (1.55, -0.49, 1.50)),
    "CAM_BACK_RIGHT": (17_000, -1.92, (1.05, -0.48, 1.56)),
    "CAM_BACK": (25_000, math.pi, (0.03, 0.00, 1.57)),
    "CAM_BACK_LEFT": (-25_000, 1.92, (1.04, 0.48, 1.56)),
    "CAM_FRONT_LEFT": (-8_000, 0.96, (1.52, 0.49, 1.51)),
}
LIDAR = "LIDAR_TOP"
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
CHANNELS = (*CAMERA_RIG, LIDAR, *RADARS)
LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")
MANOEUVRES = ("straight", "left", "right")
OPTICAL_TO_EGO = (0.5, -0.5, 0.5, -0.5)  # camera axes (x right, y down, z forward) to ego (x fwd, y left)
BASE_TIME_US = 1_531_281_439_000_000  # 2018-07-11, like the release
_PURPOSES = {"tokens": 1, "timing": 2, "drops": 3, "motion": 4, "calib": 5, "can": 6, "noise": 7}


@dataclass(frozen=True)
class ScenePlan:
    """What one generated scene contains; tests use it to know which quirk lives where."""

    index: int
    name: str
    log: int
    t0_us: int  # the first keyframe (sample) time
    n_samples: int
    manoeuvre: str  # straight | left | right
    has_can_bus: bool
    missing_camera: tuple[str, int, int] | None  # channel and [start, end) in µs absolute


def plan_scenes(scenes: int, scene_seconds: float) -> list[ScenePlan]:
    """The scene plan for ``generate(scenes=..., scene_seconds=...)``, without writing anything."""
    n_samples = max(2, round(scene_seconds * 2))
    duration_us = (n_samples - 1) * SAMPLE_PERIOD_US
    per_log = max(1, min(12, scenes // 2))
    plans = []
    for index in range(scenes):
        log, position = divmod(index, per_log)
        log_start = BASE_TIME_US + log * 259_200_000_000 + (log * 7919 % 3600) * 1_000_000
        t0 = log_start + position * (duration_us + 30_000_000)
        missing = None
        if index % 4 == 3:
            start, end = (round(t0 + f * duration_us) for f in MISSING_STRETCH)
            missing = (MISSING_CAMERA, start, end)
        plans.append(
            ScenePlan(
                index=index,
                name=f"scene-{index + 1:04d}",
                log=log,
                t0_us=t0,
                n_samples=n_samples,
                manoeuvre=MANOEUVRES[index % len(MANOEUVRES)],
                has_can_bus=index % 2 == 0,
                missing_camera=missing,
            )
        )
    return plans


def generate(
    out: Path,
    *,
    scenes: int = 4,
    scene_seconds: float = 10.0,
    seed: int = 0,
    images: bool = True,
    image_size: tuple[int, int] = (64, 36),
    version: str = "v1.0-mini",
) -> Path:
    """Write a native nuScenes layout under ``out`` and return ``out`` (the dataset root).

    Defaults give a v1.0-mini-like set: 4 scenes of ~10 s, 64x36 JPEGs, about 2 MB.
    """
    out = Path(out)
    tables = out / version
    tables.mkdir(parents=True, exist_ok=True)
    plans = plan_scenes(scenes, scene_seconds)
    meta = _rng(seed, -1, "tokens")
    sensor_tokens = _tokens(meta, len(CHANNELS))
    n_logs = plans[-1].log + 1 if plans else 0
    log_tokens = _tokens(meta, n_logs)
    map_tokens = _tokens(meta, len(LOCATIONS))
    logfiles = [_logfile(log) for log in range(n_logs)]

    _write_static_tables(tables, out, sensor_tokens, log_tokens, map_tokens, logfiles)
    with (
        _JsonArray(tables / "sample_data.json") as sample_data,
        _JsonArray(tables / "ego_pose.json") as ego_pose,
        _JsonArray(tables / "sample.json") as sample,
        _JsonArray(tables / "scene.json") as scene,
        _JsonArray(tables / "calibrated_sensor.json") as calibrated,
    ):
        for batch in _batches(plans, 25):
            parts = [
                _scene_tables(plan, seed, sensor_tokens, log_tokens, logfiles, image_size) for plan in batch
            ]
            sample_data.write(pl.concat([p.sample_data for p in parts]))
            ego_pose.write(pl.concat([p.ego_pose for p in parts]))
            sample.write(pl.concat([p.sample for p in parts]))
            scene.write(pl.concat([p.scene for p in parts]))
            calibrated.write(pl.concat([p.calibrated_sensor for p in parts]))
            for plan, part in zip(batch, parts, strict=True):
                if part.can_pose is not None:
                    with _JsonArray(out / "can_bus" / f"{plan.name}_pose.json") as can:
                        can.write(part.can_pose)
                if images:
                    _write_images(out, part.sample_data, image_size)
    return out


def generate_trainval(out: Path, *, seed: int = 0) -> Path:
    """The benchmark's trainval-scale tables: 850 scenes of ~20 s, ~2.7 M sample_data, no JPEGs."""
    return generate(
        out, scenes=850, scene_seconds=20.0, seed=seed, images=False, image_size=(1600, 900), version="v1.0-trainval"
    )


@dataclass
class _SceneTables:
    sample_data: pl.DataFrame
    ego_pose: pl.DataFrame
    sample: pl.DataFrame
    scene: pl.DataFrame
    calibrated_sensor: pl.DataFrame
    can_pose: pl.DataFrame | None


def _scene_tables(
    plan: ScenePlan,
    seed: int,
    sensor_tokens: list[str],
    log_tokens: list[str],
    logfiles: list[str],
    image_size: tuple[int, int],
) -> _SceneTables:
    """All records of one scene: keyframes, sweeps of every sensor, poses, calibrations, CAN."""
    records = _sensor_times(plan, seed)
    tokens = _rng(seed, plan.index, "tokens")
    sample_times = records.filter(pl.col("channel") == LIDAR, pl.col("is_key_frame"))["timestamp"].to_numpy()
    sample_tokens = _tokens(tokens, plan.n_samples)
    cs_tokens = _tokens(tokens, len(CHANNELS))
    records = records.with_columns(
        token=pl.Series(_tokens(tokens, records.height)),
        ego_pose_token=pl.Series(_tokens(tokens, records.height)),
    )
    # A keyframe belongs to its own sample; a sweep points to the next keyframe in time.
    next_key = np.clip(np.searchsorted(sample_times, records["timestamp"].to_numpy(), side="left"), 0, None)
    key_index = np.where(records["key_index"].to_numpy() >= 0, records["key_index"].to_numpy(), next_key)
    key_index = np.minimum(key_index, plan.n_samples - 1)
    channel_index = records["channel"].replace_strict({c: i for i, c in enumerate(CHANNELS)}).to_numpy()
    width, height = image_size
    is_camera = pl.col("channel").str.starts_with("CAM_")
    folder = pl.when(pl.col("is_key_frame")).then(pl.lit("samples/")).otherwise(pl.lit("sweeps/"))
    extension = (
        pl.when(is_camera).then(pl.lit(".jpg")).when(pl.col("channel") == LIDAR).then(pl.lit(".pcd.bin"))
    ).otherwise(pl.lit(".pcd"))
    records = records.with_columns(
        sample_token=pl.Series(np.asarray(sample_tokens, dtype=object)[key_index].tolist(), dtype=pl.String),
        calibrated_sensor_token=pl.Series(np.asarray(cs_tokens, dtype=object)[channel_index].tolist()),
        fileformat=pl.when(is_camera).then(pl.lit("jpg")).otherwise(pl.lit("pcd")),
        height=pl.when(is_camera).then(pl.lit(height)).otherwise(pl.lit(0)),
        width=pl.when(is_camera).then(pl.lit(width)).otherwise(pl.lit(0)),
        filename=pl.concat_str(
            folder,
            pl.col("channel"),
            pl.lit(f"/{logfiles[plan.log]}__"),
            pl.col("channel"),
            pl.lit("__"),
            pl.col("timestamp").cast(pl.String),
            extension,
        ),
    ).with_columns(
        prev=pl.col("token").shift(1).over("channel").fill_null(""),
        next=pl.col("token").shift(-1).over("channel").fill_null(""),
    )
    motion = _Motion(plan, seed)
    x, y, yaw = motion.pose(records["timestamp"].to_numpy())
    noise = _rng(seed, plan.index, "noise")
    x = x + noise.normal(0.0, 0.002, x.size)
    y = y + noise.normal(0.0, 0.002, y.size)
    ego_pose = pl.DataFrame(
        {
            "token": records["ego_pose_token"],
            "timestamp": records["timestamp"],
            "rotation": _yaw_quaternions(yaw),
            "translation": np.stack([x, y, np.zeros_like(x)], axis=1),
        }
    )
    sample_data = records.select(
        "token",
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "timestamp",
        "fileformat",
        "is_key_frame",
        "height",
        "width",
        "filename",
        "prev",
        "next",
    )
    scene_token = _tokens(tokens, 1)[0]
    sample = pl.DataFrame(
        {
            "token": sample_tokens,
            "timestamp": sample_times,
            "prev": ["", *sample_tokens[:-1]],
            "next": [*sample_tokens[1:], ""],
            "scene_token": [scene_token] * plan.n_samples,
        }
    )
    scene = pl.DataFrame(
        {
            "token": [scene_token],
            "log_token": [log_tokens[plan.log]],
            "nbr_samples": [plan.n_samples],
            "first_sample_token": [sample_tokens[0]],
            "last_sample_token": [sample_tokens[-1]],
            "name": [plan.name],
            "description": [f"synthetic {plan.manoeuvre} drive"],
        }
    )
    return _SceneTables(
        sample_data=sample_data,
        ego_pose=ego_pose,
        sample=sample,
        scene=scene,
        calibrated_sensor=_calibrations(plan, seed, cs_tokens, sensor_tokens, image_size),
        can_pose=_can_pose(plan, seed, motion) if plan.has_can_bus else None,
    )


def _sensor_times(plan: ScenePlan, seed: int) -> pl.DataFrame:
    """Timestamps of every sensor record of a scene, sorted by time: the heart of the quirks."""
    timing = _rng(seed, plan.index, "timing")
    drops = _rng(seed, plan.index, "drops")
    n = plan.n_samples
    frames: list[pl.DataFrame] = []

    sweep = np.arange(LIDAR_SWEEPS_PER_SAMPLE * (n - 1) + 1)
    lidar_key = sweep % LIDAR_SWEEPS_PER_SAMPLE == 0
    lidar_t = plan.t0_us + sweep * LIDAR_PERIOD_US + np.where(lidar_key, 0, timing.integers(-150, 151, sweep.size))
    frames.append(_sensor_frame(LIDAR, lidar_t, np.where(lidar_key, sweep // LIDAR_SWEEPS_PER_SAMPLE, -1)))
    sample_t = lidar_t[lidar_key]

    cycle = np.arange(CAMERA_FRAMES_PER_SAMPLE * (n - 1) + 1)
    camera_key = cycle % CAMERA_FRAMES_PER_SAMPLE == 0
    nominal = plan.t0_us + FRONT_DELAY_US + np.round(cycle * CAMERA_PERIOD_US).astype(np.int64)
    for channel, (offset, _, _) in CAMERA_RIG.items():
        t = nominal + offset + timing.integers(-500, 501, cycle.size)
        keep = camera_key | (drops.random(cycle.size) >= DROP_PROBABILITY)
        if plan.missing_camera is not None and plan.missing_camera[0] == channel:
            keep &= (t < plan.missing_camera[1]) | (t >= plan.missing_camera[2])
        key_index = np.where(camera_key, cycle // CAMERA_FRAMES_PER_SAMPLE, -1)
        frames.append(_sensor_frame(channel, t[keep], key_index[keep]))

    for channel in RADARS:
        phase = int(timing.integers(0, int(RADAR_PERIOD_US)))
        count = int((sample_t[-1] - sample_t[0] + RADAR_PERIOD_US) // RADAR_PERIOD_US) + 1
        t = (
            plan.t0_us
            - int(RADAR_PERIOD_US // 2)
            + phase
            + np.round(np.arange(count) * RADAR_PERIOD_US).astype(np.int64)
            + timing.integers(-300, 301, count)
        )
        t = t[t <= sample_t[-1] + int(RADAR_PERIOD_US // 2)]
        nearest = _nearest(t, sample_t)
        key_index = np.full(t.size, -1)
        key_index[nearest] = np.arange(n)
        frames.append(_sensor_frame(channel, t, key_index))

    order = {c: i for i, c in enumerate(CHANNELS)}
    return (
        pl.concat(frames)
        .with_columns(rank=pl.col("channel").replace_strict(order, return_dtype=pl.Int32))
        .sort("timestamp", "rank")
        .drop("rank")
    )


def _sensor_frame(channel: str, t: np.ndarray, key_index: np.ndarray) -> pl.DataFrame:
    return pl.DataFrame(
        {
            "channel": [channel] * t.size,
            "timestamp": t.astype(np.int64),
            "is_key_frame": key_index >= 0,
            "key_index": key_index.astype(np.int64),
        }
    )


def _nearest(t: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Index into sorted ``t`` of the element nearest to each target."""
    right = np.clip(np.searchsorted(t, targets), 1, t.size - 1)
    left = right - 1
    return np.where(np.abs(t[left] - targets) <= np.abs(t[right] - targets), left, right)


class _Motion:
    """A smooth drive for one scene: speed profile and yaw-rate bump integrated on a 5 ms grid."""

    STEP_S = 0.005

    def __init__(self, plan: ScenePlan, seed: int) -> None:
        rng = _rng(seed, plan.index, "motion")
        duration = (plan.n_samples - 1) * SAMPLE_PERIOD_US / 1e6
        self.t0_us = plan.t0_us
        self.t = np.arange(-2.0, duration + 2.0 + self.STEP_S, self.STEP_S)
        v0, dv = rng.uniform(6.0, 10.0), rng.uniform(-2.0, 2.0)
        ramp = np.clip(self.t / duration, 0.0, 1.0)
        self.speed = v0 + dv * 0.5 * (1.0 - np.cos(math.pi * ramp))
        self.accel = np.gradient(self.speed, self.t)
        if plan.manoeuvre == "straight":
            self.yaw_rate = 0.01 * np.sin(2 * math.pi * self.t / duration)
        else:
            start, end = 0.3 * duration, 0.8 * duration
            phase = np.clip((self.t - start) / (end - start), 0.0, 1.0)
            bump = 0.5 * (1.0 - np.cos(2 * math.pi * phase))
            self.yaw_rate = (1.0 if plan.manoeuvre == "left" else -1.0) * rng.uniform(0.3, 0.4) * bump
        self.yaw = rng.uniform(-math.pi, math.pi) + _cumtrapz(self.yaw_rate, self.STEP_S)
        self.x = rng.uniform(300.0, 1500.0) + _cumtrapz(self.speed * np.cos(self.yaw), self.STEP_S)
        self.y = rng.uniform(300.0, 1500.0) + _cumtrapz(self.speed * np.sin(self.yaw), self.STEP_S)

    def _at(self, values: np.ndarray, t_us: np.ndarray) -> np.ndarray:
        return np.interp((t_us - self.t0_us) / 1e6, self.t, values)

    def pose(self, t_us: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._at(self.x, t_us), self._at(self.y, t_us), self._at(self.yaw, t_us)

    def ego_state(self, t_us: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Forward speed, longitudinal and lateral acceleration (ego frame, no sideslip)."""
        speed = self._at(self.speed, t_us)
        return speed, self._at(self.accel, t_us), speed * self._at(self.yaw_rate, t_us)


def _can_pose(plan: ScenePlan, seed: int, motion: _Motion) -> pl.DataFrame:
    """The CAN-bus ``pose`` message at 50 Hz, a little beyond the scene at both ends."""
    rng = _rng(seed, plan.index, "can")
    duration_us = (plan.n_samples - 1) * SAMPLE_PERIOD_US
    utime = plan.t0_us - 1_000_000 + np.arange(0, duration_us + 2_000_000, 20_000)
    utime = utime + rng.integers(-200, 201, utime.size)
    speed, accel, lateral = motion.ego_state(utime)
    x, y, yaw = motion.pose(utime)
    zeros = np.zeros(utime.size)
    return pl.DataFrame(
        {
            "accel": np.stack([accel + rng.normal(0, 0.02, utime.size), lateral, zeros + 9.81], axis=1),
            "orientation": _yaw_quaternions(yaw),
            "pos": np.stack([x, y, zeros], axis=1),
            "rotation_rate": np.stack([zeros, zeros, motion._at(motion.yaw_rate, utime)], axis=1),
            "utime": utime.astype(np.int64),
            "vel": np.stack([speed + rng.normal(0, 0.01, utime.size), zeros, zeros], axis=1),
        }
    )


def _calibrations(
    plan: ScenePlan, seed: int, cs_tokens: list[str], sensor_tokens: list[str], image_size: tuple[int, int]
) -> pl.DataFrame:
    """One calibrated_sensor record per sensor and scene, slightly perturbed like real rigs."""
    rng = _rng(seed, plan.index, "calib")
    width, height = image_size
    translations, rotations, intrinsics = [], [], []
    for channel in CHANNELS:
        if channel in CAMERA_RIG:
            _, mount_yaw, mount = CAMERA_RIG[channel]
            yaw = mount_yaw + rng.normal(0, 0.005)
            rotation = _quaternion_product((math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)), OPTICAL_TO_EGO)
            f = 1266.4 * width / 1600 * (1 + rng.normal(0, 0.002))
            intrinsic = [[f, 0.0, 816.3 * width / 1600], [0.0, f, 491.5 * height / 900], [0.0, 0.0, 1.0]]
        else:
            mount = (0.94, 0.0, 1.84) if channel == LIDAR else (3.41, 0.0, 0.5)
            yaw = rng.normal(0, 0.005)
            rotation = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            intrinsic = []
        translations.append([m + rng.normal(0, 0.002) for m in mount])
        rotations.append(list(rotation))
        intrinsics.append(intrinsic)
    return pl.DataFrame(
        {
            "token": cs_tokens,
            "sensor_token": sensor_tokens,
            "translation": translations,
            "rotation": rotations,
            "camera_intrinsic": intrinsics,
        },
        schema_overrides={"camera_intrinsic": pl.List(pl.List(pl.Float64))},
    )


def _write_static_tables(
    tables: Path,
    out: Path,
    sensor_tokens: list[str],
    log_tokens: list[str],
    map_tokens: list[str],
    logfiles: list[str],
) -> None:
    """Tables that do not grow with the scenes (sensor, log, map, taxonomy, empty annotations)."""
    modality = ["camera" if c in CAMERA_RIG else "lidar" if c == LIDAR else "radar" for c in CHANNELS]
    frames = {
        "sensor": pl.DataFrame({"token": sensor_tokens, "channel": list(CHANNELS), "modality": modality}),
        "log": pl.DataFrame(
            {
                "token": log_tokens,
                "logfile": logfiles,
                "vehicle": ["n015" if i % 2 == 0 else "n008" for i in range(len(log_tokens))],
                "date_captured": [name[5:15] for name in logfiles],
                "location": [LOCATIONS[i % len(LOCATIONS)] for i in range(len(log_tokens))],
            }
        ),
        "map": pl.DataFrame(
            {
                "category": ["semantic_prior"] * len(LOCATIONS),
                "token": map_tokens,
                "filename": [f"maps/{token}.png" for token in map_tokens],
                "log_tokens": [log_tokens[i :: len(LOCATIONS)] for i in range(len(LOCATIONS))],
            },
            schema_overrides={"log_tokens": pl.List(pl.String)},
        ),
        "category": pl.DataFrame(
            {
                "token": _tokens(_rng(0, -2, "tokens"), 2),
                "name": ["vehicle.car", "human.pedestrian.adult"],
                "description": ["Vehicle designed primarily for personal use.", "Adult subcategory."],
            }
        ),
        "attribute": pl.DataFrame(
            {
                "token": _tokens(_rng(0, -3, "tokens"), 2),
                "name": ["vehicle.moving", "vehicle.parked"],
                "description": ["Vehicle is moving.", "Vehicle is stationary."],
            }
        ),
        "visibility": pl.DataFrame(
            {
                "description": ["visibility of whole object is between 0 and 40%"],
                "token": ["1"],
                "level": ["v0-40"],
            }
        ),
    }
    for name, frame in frames.items():
        with _JsonArray(tables / f"{name}.json") as table:
            table.write(frame)
    for name in ("instance", "sample_annotation"):
        (tables / f"{name}.json").write_bytes(b"[]\n")
    for token in map_tokens:
        path = out / "maps" / f"{token}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes())


def _write_images(out: Path, sample_data: pl.DataFrame, image_size: tuple[int, int]) -> None:
    """A small real JPEG per camera record: a gradient whose stripe moves with the timestamp."""
    width, height = image_size
    cameras = sample_data.filter(pl.col("fileformat") == "jpg").select("filename", "timestamp")
    gradient = np.linspace(40, 200, width, dtype=np.float32)[None, :].repeat(height, axis=0)
    for folder in {str(Path(name).parent) for name in cameras["filename"]}:
        (out / folder).mkdir(parents=True, exist_ok=True)
    for filename, timestamp in cameras.iter_rows():
        image = np.stack([gradient, gradient[::-1], np.full_like(gradient, 90.0)], axis=2).astype(np.uint8)
        stripe = (timestamp // 10_000) % width
        image[:, stripe : stripe + 3] = 255
        ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
        assert ok
        (out / filename).write_bytes(encoded.tobytes())


class _JsonArray:
    """Writes one JSON array from DataFrame batches, laid out one key per line like the release."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._handle = open(path, "wb")  # noqa: SIM115 - closed in __exit__
        self._handle.write(b"[")
        self._empty = True

    def write(self, frame: pl.DataFrame) -> None:
        if frame.height == 0:
            return
        text = frame.write_json().encode()
        for old, new in ((b'":', b'": '), (b',"', b',\n"'), (b'{"', b'{\n"'), (b"},{", b"\n},\n{")):
            text = text.replace(old, new)
        self._handle.write((b"\n" if self._empty else b",\n") + text[1:-2] + b"\n}")
        self._empty = False

    def __enter__(self) -> _JsonArray:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self._handle.write(b"]\n" if self._empty else b"\n]\n")
        self._handle.close()


def _rng(seed: int, scene: int, purpose: str) -> np.random.Generator:
    return np.random.default_rng([seed, scene + 16, _PURPOSES[purpose]])


def _tokens(rng: np.random.Generator, n: int) -> list[str]:
    """``n`` nuScenes-style tokens (32 lowercase hex digits), vectorised."""
    raw = rng.integers(0, 256, size=(n, 16), dtype=np.uint8)
    digits = np.frombuffer(b"0123456789abcdef", dtype=np.uint8)
    chars = np.empty((n, 32), dtype=np.uint8)
    chars[:, 0::2], chars[:, 1::2] = digits[raw >> 4], digits[raw & 15]
    return pl.Series(chars.view("S32").ravel()).cast(pl.String).to_list()


def _logfile(log: int) -> str:
    start = BASE_TIME_US + log * 259_200_000_000 + (log * 7919 % 3600) * 1_000_000
    local = datetime.fromtimestamp(start / 1e6, tz=timezone(timedelta(hours=8)))
    return f"{'n015' if log % 2 == 0 else 'n008'}-{local:%Y-%m-%d-%H-%M-%S}+0800"


def _yaw_quaternions(yaw: np.ndarray) -> np.ndarray:
    """[w, x, y, z] rows for rotations about the up axis."""
    zeros = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zeros, zeros, np.sin(yaw / 2)], axis=1)


def _quaternion_product(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _cumtrapz(values: np.ndarray, step: float) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum((values[1:] + values[:-1]) * 0.5 * step)])


def _batches(plans: list[ScenePlan], size: int) -> Iterator[list[ScenePlan]]:
    for start in range(0, len(plans), size):
        yield plans[start : start + size]
