"""Generator of a small PAVE-layout dataset with the real release's quirks.

Writes ``<out>/PAVE_sample/data.json`` and ``images/`` exactly as the public release lays
them out: frame groups at 30 fps with millisecond timestamps (so native gaps are 33 and
34 ms), four cameras with some groups lacking one and a few listed images absent on disk,
both published record layouts (``driver_intent``/``driver_mode`` and
``drive_intent``/``drive_mode`` with ``z_m``/``speed_mps``), calibrations as strings,
lists or null, filename times that disagree with the JSON by whole hours, a 20 Hz
trajectory of 6 s past and 5 s future in the vehicle frame at the image time (origin at
the front bumper), GNSS coverage that starts late on one drive and ends early on another,
a few dropped frame groups inside a drive and one long gap that splits a drive in two.

Everything is a pure function of the constants below, so the same library versions give
the same bytes on every run.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import orjson

from tsfreq import geometry

GENERATOR_VERSION = 3
FPS = 30.0
GNSS_HZ = 20.0
PAST_S, FUTURE_S = 6.0, 5.0
BUMPER_OFFSET_M = 3.9  # rear axle to front bumper
IMAGE_W, IMAGE_H = 64, 48
FILENAME_CLOCK_SKEW_H = 8  # filename times are local time, JSON is UTC
CAMERAS = ("front_wide", "front_tele", "left_wide", "right_wide")


@dataclass(frozen=True)
class Drive:
    name: str
    start_ms: int
    duration_s: float
    manoeuvre: str  # straight | left_turn | lane_change_left | right_turn
    speed_mps: float
    layout: str  # "a": driver_* keys, "b": drive_* keys
    gnss_lead_s: float = PAST_S  # GNSS coverage before the first frame
    gnss_tail_s: float = FUTURE_S  # GNSS coverage after the last frame
    dropped_frames: tuple[int, ...] = ()  # frame groups missing inside the drive
    gap: tuple[float, float] | None = None  # a long stretch with no frame groups (s)


DRIVES = (
    Drive("straight", 1_714_557_600_000, 6.0, "straight", 12.0, "a", gnss_lead_s=2.0, dropped_frames=(100,)),
    Drive("left", 1_714_561_200_000, 7.0, "left_turn", 5.0, "a", gnss_tail_s=3.0),
    Drive("lanechange", 1_714_564_800_000, 10.0, "lane_change_left", 14.0, "b", gap=(2.5, 4.0)),
    Drive("right", 1_714_568_400_000, 6.0, "right_turn", 5.0, "b", dropped_frames=(61, 62)),
)


def _kinematics(drive: Drive, t: np.ndarray) -> dict[str, np.ndarray]:
    """Rear-axle position and heading at times t (s from the drive's start).

    Integrated once on a fine 1 ms grid and interpolated, so that every caller sees the
    same continuous path whatever times it asks for.
    """
    fine = np.arange(-10.0, drive.duration_s + 10.0, 0.001)
    speed = drive.speed_mps + 0.4 * geometry.sin(0.3 * fine)
    step = np.full_like(fine, 0.001)
    if drive.manoeuvre in ("left_turn", "right_turn"):
        sign = 1.0 if drive.manoeuvre == "left_turn" else -1.0
        s = np.clip((fine - 2.0) / 4.0, 0.0, 1.0)  # a 90 degree turn between 2 s and 6 s
        yaw_rate = sign * (np.pi / 2) / 4.0 * 2.0 * geometry.sin(np.pi * s) ** 2
        yaw = np.cumsum(yaw_rate * step)
        x = np.cumsum(speed * geometry.cos(yaw) * step)
        y = np.cumsum(speed * geometry.sin(yaw) * step)
    else:
        x = np.cumsum(speed * step)
        if drive.manoeuvre == "lane_change_left":
            s = np.clip((fine - 5.0) / 4.0, 0.0, 1.0)
            y = 3.5 * (s - geometry.sin(2 * np.pi * s) / (2 * np.pi))
        else:
            y = 0.05 * geometry.sin(0.5 * fine)
        yaw = geometry.atan2(np.gradient(y, fine), np.gradient(x, fine))
    return {"x": np.interp(t, fine, x), "y": np.interp(t, fine, y), "yaw": np.interp(t, fine, np.unwrap(yaw))}


def _bumper_track(drive: Drive, t: np.ndarray) -> dict[str, np.ndarray]:
    """Front-bumper position with its velocity and acceleration in the global frame."""
    k = _kinematics(drive, t)
    bx = k["x"] + BUMPER_OFFSET_M * geometry.cos(k["yaw"])
    by = k["y"] + BUMPER_OFFSET_M * geometry.sin(k["yaw"])
    eps = 0.01
    ahead, behind = _kinematics(drive, t + eps), _kinematics(drive, t - eps)

    def bumper(k: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        return k["x"] + BUMPER_OFFSET_M * geometry.cos(k["yaw"]), k["y"] + BUMPER_OFFSET_M * geometry.sin(k["yaw"])

    (fx, fy), (rx, ry) = bumper(ahead), bumper(behind)
    vx, vy = (fx - rx) / (2 * eps), (fy - ry) / (2 * eps)
    ax, ay = (fx - 2 * bx + rx) / eps**2, (fy - 2 * by + ry) / eps**2
    return {"x": bx, "y": by, "yaw": k["yaw"], "vx": vx, "vy": vy, "ax": ax, "ay": ay}


def _intent(drive: Drive, t_s: float) -> int:
    if drive.manoeuvre == "left_turn" and 0.5 <= t_s <= 6.0:
        return 2
    if drive.manoeuvre == "right_turn" and 0.5 <= t_s <= 6.0:
        return 3
    if drive.manoeuvre == "lane_change_left" and 4.5 <= t_s <= 8.0:
        return 2
    return 1


def _image(frame: int, camera: int, lateral: float, rng: np.random.Generator,
           size: tuple[int, int] = (IMAGE_W, IMAGE_H)) -> bytes:
    """A road-like JPEG whose lane markings move with the lateral offset (drawn for 64 px wide, scaled)."""
    width, height = size
    k = width / IMAGE_W
    img = np.empty((height, width, 3), np.uint8)
    img[: height // 2] = (200 - 20 * camera, 170, 120)  # sky
    img[height // 2 :] = (70, 70, 70)  # road
    centre = width // 2 + int(round(k * (6 * lateral + (camera - 1) * 10)))
    for lane in (-24, 0, 24):
        x = centre + int(round(k * lane))
        dash = (frame // 4) % 2
        cv2.line(img, (x, height - 1), (width // 2 + int(round(k * lane / 4)), height // 2), (240, 240, 240),
                 max(1, int(round(k * (1 + dash)))))
    noisy: np.ndarray = cv2.add(img, rng.integers(0, 12, img.shape, dtype=np.uint8))
    ok, buf = cv2.imencode(".jpg", noisy, [cv2.IMWRITE_JPEG_QUALITY, 70])
    assert ok
    return bytes(buf.tobytes())


def _calibration(camera: int, style: int, size: tuple[int, int] = (IMAGE_W, IMAGE_H)) -> dict[str, object]:
    # K for the published image size (the release's images are smaller than the 2592x1944 sensor)
    scale = size[0] / 2592.0
    fx = (2800.0 if CAMERAS[camera] == "front_tele" else 1400.0) * scale
    k = [[round(fx, 6), 0.0, size[0] / 2.0], [0.0, round(fx, 6), size[1] / 2.0], [0.0, 0.0, 1.0]]
    yaw = {0: 0.0, 1: 0.0, 2: 0.9, 3: -0.9}[camera]
    c, s = float(geometry.cos(yaw)), float(geometry.sin(yaw))
    # camera (z forward, x right, y down) to vehicle (x forward, y left, z up)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    ext = np.eye(4)
    ext[:3, :3] = rot
    ext[:3, 3] = (-1.5, 0.0, 1.4)
    distortion = [-0.05, 0.01, 0.0, 0.0, 0.0]
    if style == 0:
        return {"intrinsic": k, "distortion": distortion, "extrinsic": ext.round(6).tolist()}
    if style == 1:
        return {"intrinsic": str(k), "distortion": str(distortion), "extrinsic": str(ext.round(6).tolist())}
    return {"intrinsic": None, "distortion": None, "extrinsic": None}


def _filename_time(ms: int) -> str:
    moment = dt.datetime.fromtimestamp(ms / 1000, tz=dt.timezone.utc) + dt.timedelta(hours=FILENAME_CLOCK_SKEW_H)
    return moment.strftime("%Y%m%d_%H%M%S.") + f"{ms % 1000:03d}"


def _drive_groups(drive: Drive, drive_index: int, image_dir: Path, rng: np.random.Generator,
                  size: tuple[int, int] = (IMAGE_W, IMAGE_H)) -> list[dict]:
    n_frames = int(round(drive.duration_s * FPS))
    frame_t = np.round(np.arange(n_frames) * 1000.0 / FPS).astype(np.int64)  # ms from start
    keep = np.ones(n_frames, bool)
    keep[list(drive.dropped_frames)] = False
    if drive.gap is not None:
        keep &= ~((frame_t >= drive.gap[0] * 1000) & (frame_t < drive.gap[1] * 1000))
    gnss_t = np.arange(
        -drive.gnss_lead_s * 1000.0, drive.duration_s * 1000.0 + drive.gnss_tail_s * 1000.0 + 1, 1000.0 / GNSS_HZ
    )
    track = _bumper_track(drive, gnss_t / 1000.0)
    frame_track = _bumper_track(drive, frame_t / 1000.0)
    groups = []
    for i in np.flatnonzero(keep):
        t_ms = int(frame_t[i])
        stamp = drive.start_ms + t_ms
        fgid = f"{drive_index:02d}{i:05d}{int(rng.integers(0, 16**6)):06x}"
        # GNSS samples on its own 20 Hz clock, bracketing the 6 s / 5 s window by one sample
        half_step = 1000.0 / GNSS_HZ
        window = (gnss_t > t_ms - PAST_S * 1000 - half_step) & (gnss_t < t_ms + FUTURE_S * 1000 + half_step)
        yaw0 = frame_track["yaw"][i]
        c, s = float(geometry.cos(-yaw0)), float(geometry.sin(-yaw0))
        dx = track["x"][window] - frame_track["x"][i]
        dy = track["y"][window] - frame_track["y"][i]

        def rot(u: np.ndarray, v: np.ndarray, c: float = c, s: float = s) -> tuple[np.ndarray, np.ndarray]:
            return c * u - s * v, s * u + c * v

        px, py = rot(dx, dy)
        pvx, pvy = rot(track["vx"][window], track["vy"][window])
        pax, pay = rot(track["ax"][window], track["ay"][window])
        trajectory = []
        for j, ts in enumerate(gnss_t[window]):
            point = {
                "timestamp": int(drive.start_ms + round(ts)),
                "x_m": round(float(px[j]), 3),
                "y_m": round(float(py[j]), 3),
                "vx_mps": round(float(pvx[j]), 3),
                "vy_mps": round(float(pvy[j]), 3),
                "ax_mps2": round(float(pax[j]), 3),
                "ay_mps2": round(float(pay[j]), 3),
            }
            if drive.layout == "b":
                point["z_m"] = 0.0
                point["speed_mps"] = round(float(geometry.hypot(pvx[j], pvy[j])), 3)
            trajectory.append(point)
        frames = []
        for cam, camera in enumerate(CAMERAS):
            if camera == "front_tele" and i % 37 == 5:
                continue  # some groups have fewer than four frames
            name = f"{fgid}_{_filename_time(stamp)}_{camera}_1080.jpg"
            if not (i % 97 == 11 and camera == "left_wide"):  # a few listed images absent on disk
                (image_dir / name).write_bytes(_image(int(i), cam, float(frame_track["y"][i]), rng, size))
            frames.append(
                {
                    "image_name": name,
                    "camera_type": camera,
                    "camera_calibration": _calibration(cam, 2 if i % 151 == 7 else int(i + cam) % 2, size),
                    "annotations": [],
                }
            )
        intent = _intent(drive, t_ms / 1000.0)
        group: dict[str, object] = {"framegroup_id": fgid, "timestamp": stamp, "frames": frames}
        if drive.layout == "a":
            group.update(driver_mode="human", driver_intent=intent, scenario_annotation={"weather": "clear"})
        else:
            group.update(drive_mode="auto", drive_intent=intent, environment={"weather": "clear"})
            group["scenario_annotation"] = None
        group["trajectory"] = trajectory
        groups.append(group)
    return groups


def generate(out: Path, image_size: tuple[int, int] = (IMAGE_W, IMAGE_H),
             drives: tuple[Drive, ...] = DRIVES) -> Path:
    """Write the sample under ``out`` (atomically) and return the dataset root.

    The bundled sample uses the defaults. ``image_size`` (width, height) draws the same
    scenes at another size, such as the release's 1440x1080, and ``drives`` picks other
    drives; benchmarks use both to time decoding at real image sizes.
    """
    out = Path(out)
    root = out / "PAVE_sample"
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".pave-sample-", dir=out))
    try:
        image_dir = tmp / "images"
        image_dir.mkdir()
        rng = np.random.default_rng(20240501)
        groups: list[dict] = []
        for index, drive in enumerate(drives):
            groups.extend(_drive_groups(drive, index, image_dir, rng, (int(image_size[0]), int(image_size[1]))))
        # publication order is not time order across drives
        order = sorted(range(len(groups)), key=lambda g: (groups[g]["framegroup_id"][2:7], g))
        data = [groups[g] for g in order]
        (tmp / "data.json").write_bytes(orjson.dumps(data))
        if root.exists():
            shutil.rmtree(root)
        os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root
