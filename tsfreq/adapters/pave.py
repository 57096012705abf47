"""PAVE reader: ``data.json`` frame groups and ``images/`` into a timeline.

What the release gives and how it is read (facts in shared formats.md, PAVE section):

* ``data.json`` is one array of frame groups with Unix-millisecond timestamps; both
  published key layouts are accepted (``driver_intent``/``driver_mode`` and
  ``drive_intent``/``drive_mode``). Groups are sorted by the JSON timestamp, never by the
  time embedded in image names (it is off by whole hours in published examples).
* Nothing names a drive, so drives are recovered by time continuity: a new scene starts
  wherever consecutive groups are more than ``gap_s`` apart (default 1.0 s, i.e. about
  30 missing frames at 30 fps; shorter holes stay inside the scene as gaps).
* Up to four cameras per group; a camera whose image file is absent is left out of that
  frame (and counted), so the operators drop anchors that need it instead of padding.
* The 20 Hz trajectory (6 s past, 5 s future, vehicle frame at the image time) becomes the
  embedded ``past``/``future``; heading is derived from the trajectory's own path
  tangent (held through stretches slower than 0.5 m/s) relative to the tangent at
  dt = 0, because the origin is the front bumper, whose path direction differs from the
  vehicle's heading by a near-constant slip angle in a turn; the ego state at the frame
  is the trajectory interpolated at dt = 0.
* ``driver_intent`` 1/2/3 maps to straight/left/right (anything else: unknown).
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import orjson
import pyarrow as pa

from tsfreq import geometry
from tsfreq.adapters import IndexOptions, IndexResult
from tsfreq.adapters.base import Adapter, Frames, Skips
from tsfreq.adapters.options import AdapterOptions, option
from tsfreq.errors import InputError
from tsfreq.io import sized_sha256
from tsfreq.jpeg import jpeg_file_size
from tsfreq.paths import Confinement
from tsfreq.schema import CALIBRATION, CAMERA, TRAJECTORY_POINT

DEFAULT_GAP_S = 1.0
SLOW_SPEED_MPS = 0.5
MAX_TIMESTAMP_MS = 4_102_444_800_000  # 2100-01-01: later (or negative) Unix-ms times are not PAVE times
CAMERA_ROLE = {"front_wide": "front", "front_tele": "front_tele", "left_wide": "front_left", "right_wide": "front_right"}
INTENT_COMMAND = {1: "straight", 2: "left", 3: "right"}
_NUMBER = re.compile(r"[-+]?(?:nan|inf(?:inity)?|\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", re.IGNORECASE)


@dataclass(frozen=True)
class PaveOptions(AdapterOptions):
    """The adapter's own options (``IndexOptions.extra``; ``--gap-s`` is ``gap_s``)."""

    dataset: ClassVar[str] = "pave"
    gap_s: float = option(DEFAULT_GAP_S, "a new drive starts after a gap longer than this (s)", low=0,
                          high=86_400.0)


def find_data_json(root: Path, confinement: Confinement | None = None) -> Path:
    """``root/data.json``, or the single ``root/PAVE_*/data.json`` (confined to the root)."""
    if not root.is_dir():
        raise InputError(f"{root}: dataset root not found")
    confinement = confinement or Confinement(root)
    direct = root / "data.json"
    if os.path.lexists(direct):
        confinement.file("data.json")
        return direct
    nested = sorted(p for p in root.glob("PAVE_*/data.json") if os.path.lexists(p))
    if len(nested) == 1:
        confinement.path(nested[0])
        return nested[0]
    if not nested:
        raise InputError(f"{root}: no data.json here nor in a PAVE_*/ folder")
    raise InputError(f"{root}: several PAVE releases ({', '.join(str(p.parent.name) for p in nested)}); pick one")


def _numbers(value: Any, origin: str, name: str = "calibration") -> list[float] | None:
    """Flatten a calibration entry given as nested lists, a string or null; every value finite."""
    flat = _flatten(value, origin, name)
    if flat is not None and not all(math.isfinite(v) for v in flat):
        raise InputError(f"{origin}: camera_calibration.{name} has a non-finite value ({flat})")
    return flat


def _flatten(value: Any, origin: str, name: str) -> list[float] | None:
    if value is None:
        return None
    if isinstance(value, str):
        return [float(v) for v in _NUMBER.findall(value)] or None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return [float(value)]
    if isinstance(value, list):
        flat: list[float] = []
        for item in value:
            inner = _flatten(item, origin, name)
            if inner:
                flat.extend(inner)
        return flat or None
    raise InputError(
        f"{origin}: camera_calibration.{name} of type {type(value).__name__} is not a list, number or string"
    )


def _number(value: Any, origin: str, name: str, low: float = -math.inf, high: float = math.inf) -> float:
    """A finite JSON number (or numeric string) within [low, high); a named InputError otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise InputError(f"{origin}: {name} {value!r} is not a number")
    try:
        number = float(value)
    except (ValueError, OverflowError):
        raise InputError(f"{origin}: {name} {value!r} is not a number") from None
    if not math.isfinite(number):
        raise InputError(f"{origin}: {name} {value!r} is not finite")
    if not low <= number < high:
        raise InputError(f"{origin}: {name} {value!r} is outside [{low:g}, {high:g})")
    return number


def _intrinsic_matrix(values: list[float] | None, origin: str = "") -> list[float] | None:
    if values is None:
        return None
    matrix: list[float] | None = None
    if len(values) == 9:
        matrix = values
    elif len(values) == 4:  # fx, fy, cx, cy
        fx, fy, cx, cy = values
        matrix = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    if matrix is not None and not (matrix[0] > 0 and matrix[4] > 0):
        raise InputError(f"{origin}: camera_calibration.intrinsic has focal lengths {matrix[0]}, {matrix[4]}")
    return matrix


def _extrinsic_matrix(values: list[float] | None) -> list[float] | None:
    if values is None:
        return None
    if len(values) == 16:
        return values
    if len(values) == 12:
        return [*values, 0.0, 0.0, 0.0, 1.0]
    return None


def _safe_image_uri(name: Any, origin: str, root: Path) -> str:
    if not isinstance(name, str) or not name:
        raise InputError(f"{origin}: image_name must be a non-empty string")
    rel = name if "/" in name else f"images/{name}"
    if os.path.isabs(name) or ".." in Path(rel).parts or "\\" in name or "\0" in name:
        raise InputError(f"{origin}: image_name {name!r} escapes the dataset root {root}")
    return rel


def _field(record: dict[str, Any], keys: tuple[str, ...], origin: str, required: bool = True) -> Any:
    for key in keys:
        if key in record:
            return record[key]
    if required:
        raise InputError(f"{origin}: missing {' or '.join(repr(k) for k in keys)}")
    return None


def _derive_heading(dt_s: np.ndarray, x: np.ndarray, y: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Path-tangent heading per point, vectorised over all groups (``starts``: group offsets)."""
    n = len(x)
    heading = np.zeros(n)
    if n == 0:
        return heading
    group = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    prev = np.arange(n) - 1
    nxt = np.arange(n) + 1
    filled = np.diff(starts) > 0  # groups without points have no ends (and may sit at offset n)
    first, last = starts[:-1][filled], starts[1:][filled] - 1
    prev[first] = first  # one-sided differences at group ends
    nxt[last] = last
    nxt = np.minimum(nxt, n - 1)
    dx, dy = x[nxt] - x[prev], y[nxt] - y[prev]
    span = dt_s[nxt] - dt_s[prev]
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = geometry.hypot(dx, dy) / span
    reliable = np.isfinite(speed) & (speed >= SLOW_SPEED_MPS)
    raw = geometry.heading(dx, dy)
    # hold the last reliable heading through slow stretches (forward, then backward fill)
    idx = np.where(reliable, np.arange(n), -1)
    seg_start = starts[group]
    idx = np.maximum.accumulate(np.where(idx >= seg_start, idx, -1))
    fwd_ok = idx >= seg_start
    back = np.where(reliable, np.arange(n), n)
    back = np.minimum.accumulate(back[::-1])[::-1]
    seg_end = starts[group + 1]
    back_ok = back < seg_end
    heading = np.where(fwd_ok, raw[np.clip(idx, 0, n - 1)], np.where(back_ok, raw[np.clip(back, 0, n - 1)], 0.0))
    return heading


def _interp_at_zero(dt_s: np.ndarray, values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Each group's trajectory value at dt = 0 (NaN where 0 is outside the trajectory)."""
    out = np.full(len(starts) - 1, np.nan)
    if len(dt_s) == 0:
        return out
    group = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    key = group * 1e4 + dt_s  # dt within +-6 s, so groups never overlap in key space
    targets = np.arange(len(starts) - 1) * 1e4
    hi = np.searchsorted(key, targets, side="left")
    has_points = np.diff(starts) > 0
    inside = has_points & (hi < starts[1:]) & (hi >= starts[:-1])
    lo = np.where(inside & (hi > starts[:-1]), hi - 1, hi)
    hi_c, lo_c = np.clip(hi, 0, len(key) - 1), np.clip(lo, 0, len(key) - 1)
    exact = inside & (dt_s[hi_c] == 0.0)
    between = inside & (dt_s[lo_c] < 0.0) & (dt_s[hi_c] > 0.0)
    span = dt_s[hi_c] - dt_s[lo_c]
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(span > 0, -dt_s[lo_c] / span, 0.0)
    interp = values[lo_c] * (1 - w) + values[hi_c] * w
    out[exact] = values[hi_c][exact]
    out[between] = interp[between]
    return out


@dataclass
class PaveInputs:
    """The files of one PAVE release, found and confined by :meth:`PaveAdapter.discover`."""

    data_path: Path
    base: Path  # the folder holding data.json and images/
    confinement: Confinement
    image_rel: str  # images/ relative to the dataset root
    images: set[str]  # "images/<name>" of every readable image (regular file, or an allowed link)
    refused: set[str]  # entries that are not: refused (with the reason) only if data.json names one


class PaveAdapter(Adapter):
    """PAVE: ``data.json`` + ``images/`` (see the module docstring)."""

    name = "pave"
    options_class = PaveOptions

    def discover(self, root: Path, options: IndexOptions, settings: Any) -> PaveInputs:
        confinement = Confinement(root, options.follow_symlinks)
        data_path = find_data_json(root, confinement)
        base = data_path.parent
        images: set[str] = set()
        refused: set[str] = set()
        image_dir = base / "images"
        image_rel = Path(os.path.relpath(image_dir, root)).as_posix()
        if os.path.lexists(image_dir):  # absent: refused by read(), after data.json's own errors
            with os.scandir(confinement.folder(image_rel)) as entries:
                for e in entries:
                    if e.is_file(follow_symlinks=False):
                        images.add(f"images/{e.name}")
                    elif e.is_symlink() or not e.is_dir(follow_symlinks=False):
                        refused.add(f"images/{e.name}")
        if options.follow_symlinks:
            for uri in sorted(refused):
                with contextlib.suppress(InputError):
                    confinement.file(f"{image_rel}/{uri.removeprefix('images/')}")
                    images.add(uri)
            refused -= images
        return PaveInputs(data_path, base, confinement, image_rel, images, refused)

    def fingerprint(
        self, inputs: PaveInputs, options: IndexOptions, settings: Any, frames: Frames | None
    ) -> dict[str, Any]:
        digest = frames.state if frames is not None else _file_digest(inputs.confinement.path(inputs.data_path))
        return {"data.json": digest, "images": _listing_fingerprint(inputs.base, sorted(inputs.images))}

    def read(self, inputs: PaveInputs, options: IndexOptions, settings: Any, skip: Skips) -> Frames:
        frames = _read(inputs, settings.gap_s, skip)  # data.json's record errors first, named
        image_dir = inputs.base / "images"
        if not os.path.lexists(image_dir):  # every camera would be skipped as image_file_missing: not a PAVE root
            raise InputError(f"{image_dir}: no images/ folder beside {inputs.data_path.name}; a PAVE root holds "
                             "both (is this the right root?)")
        return frames


def _file_digest(path: Path) -> dict[str, Any]:
    return sized_sha256(path.read_bytes())


ADAPTER = PaveAdapter()


def index_dataset(root: Path, options: IndexOptions) -> IndexResult:
    """Read the PAVE release under ``root`` into a timeline."""
    return ADAPTER.index(Path(root), options)


def _read(inputs: PaveInputs, gap_s: float, skip: Skips) -> Frames:
    data_path, base, confinement, image_rel = inputs.data_path, inputs.base, inputs.confinement, inputs.image_rel
    images_on_disk, linked_images = inputs.images, inputs.refused
    raw = confinement.path(data_path).read_bytes()
    try:
        groups = orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        raise InputError(f"{data_path}: not valid JSON ({exc})") from exc
    if not isinstance(groups, list):
        raise InputError(f"{data_path}: expected a top-level array of frame groups, got {type(groups).__name__}")
    if not groups:
        raise InputError(f"{data_path}: the array of frame groups is empty")

    stamps: list[int] = []
    source_ids: list[str] = []
    first_record: dict[str, int] = {}
    commands: list[str] = []
    cameras: list[list[dict[str, Any]]] = []
    calibrations: list[list[dict[str, Any]]] = []
    traj_offsets = [0]
    traj_parts: list[np.ndarray] = []
    size_cache: dict[str, tuple[int, int] | None] = {}
    for i, group in enumerate(groups):
        origin = f"{data_path} record {i}"
        if not isinstance(group, dict):
            raise InputError(f"{origin}: frame group is a {type(group).__name__}, not an object")
        fgid = _field(group, ("framegroup_id",), origin)
        if isinstance(fgid, bool) or not isinstance(fgid, (str, int)) or fgid == "":
            raise InputError(f"{origin}: framegroup_id {fgid!r} is not a non-empty string or integer")
        fgid = str(fgid)
        if fgid in first_record:
            raise InputError(
                f"{origin}: framegroup_id {fgid!r} is used again (first by record {first_record[fgid]}); "
                "frame group ids name scenes and frames, so they must be unique"
            )
        first_record[fgid] = i
        origin = f"{data_path} record {i} (framegroup_id={fgid})"
        raw_stamp = _field(group, ("timestamp",), origin)
        if isinstance(raw_stamp, str):
            raise InputError(f"{origin}: timestamp {raw_stamp!r} is not a number of milliseconds")
        stamp_ms = _number(raw_stamp, origin, "timestamp (ms)", 0, MAX_TIMESTAMP_MS)
        stamp = int(round(stamp_ms))
        stamps.append(stamp)
        source_ids.append(fgid)
        intent = _field(group, ("driver_intent", "drive_intent"), origin, required=False)
        known_intent = isinstance(intent, int) and not isinstance(intent, bool)
        commands.append(INTENT_COMMAND.get(intent, "unknown") if known_intent else "unknown")
        frames = _field(group, ("frames",), origin)
        if not isinstance(frames, list):
            raise InputError(f"{origin}: 'frames' must be a list")
        group_cams: list[dict[str, Any]] = []
        group_calib: list[dict[str, Any]] = []
        for j, frame in enumerate(frames):
            f_origin = f"{origin} frames[{j}]"
            if not isinstance(frame, dict):
                raise InputError(f"{f_origin}: not an object")
            camera = _field(frame, ("camera_type",), f_origin)
            if not isinstance(camera, str):
                raise InputError(f"{f_origin}: camera_type {camera!r} is not a string")
            role = CAMERA_ROLE.get(camera)
            if role is None:
                skip(f"unknown_camera_type:{camera}")
                continue
            uri = _safe_image_uri(_field(frame, ("image_name",), f_origin), f_origin, base)
            if uri in linked_images:
                confinement.file(f"{image_rel}/{uri.removeprefix('images/')}", f_origin)  # refuses, naming why
            if uri not in images_on_disk:
                skip("image_file_missing")
                continue
            if uri not in size_cache:
                size_cache[uri] = jpeg_file_size(base / uri)
            size = size_cache[uri]
            if size is None:
                skip("image_not_jpeg")
                continue
            group_cams.append(
                {"name": camera, "role": role, "uri": uri, "t_us": stamp * 1000,
                 "width": size[0], "height": size[1], "byte_offset": None, "byte_length": None}
            )
            calib = frame.get("camera_calibration") or {}
            if not isinstance(calib, dict):
                raise InputError(f"{f_origin}: camera_calibration must be an object or null")
            k = _intrinsic_matrix(_numbers(calib.get("intrinsic"), f_origin, "intrinsic"), f_origin)
            ext = _extrinsic_matrix(_numbers(calib.get("extrinsic"), f_origin, "extrinsic"))
            if k is not None and ext is not None:
                group_calib.append(
                    {"name": camera, "role": role, "width": size[0], "height": size[1], "intrinsic": k,
                     "distortion": _numbers(calib.get("distortion"), f_origin, "distortion") or [],
                     "extrinsic": ext}
                )
            else:
                skip("calibration_missing")
        cameras.append(group_cams)
        calibrations.append(group_calib)
        trajectory = _field(group, ("trajectory",), origin, required=False) or []
        if not isinstance(trajectory, list):
            raise InputError(f"{origin}: 'trajectory' must be a list")
        points = _trajectory_points(trajectory, origin, stamp)
        traj_parts.append(points)
        traj_offsets.append(traj_offsets[-1] + len(points))

    n = len(stamps)
    stamp_arr = np.asarray(stamps, dtype=np.int64)
    starts = np.asarray(traj_offsets, dtype=np.int64)
    every_point = np.concatenate(traj_parts) if traj_parts else np.zeros((0, len(_POINT_KEYS)))
    cols = {k: np.ascontiguousarray(every_point[:, i]) for i, k in enumerate(("t", "x", "y", "vx", "vy", "ax", "ay"))}
    group_of_point = np.repeat(np.arange(n), np.diff(starts))
    dt_s = (cols["t"] - stamp_arr[group_of_point]) / 1000.0 if n else np.zeros(0)
    heading = _derive_heading(dt_s, cols["x"], cols["y"], starts)
    heading_at_zero = np.nan_to_num(_interp_at_zero(dt_s, heading, starts))
    heading = heading - heading_at_zero[group_of_point]  # relative to the path direction at the frame
    ego = {k: _interp_at_zero(dt_s, cols[k], starts) for k in ("vx", "vy", "ax", "ay")}

    # drives by time continuity, in JSON-timestamp order
    order = np.argsort(stamp_arr, kind="stable")
    sorted_stamps = stamp_arr[order]
    duplicate = np.concatenate([[False], np.diff(sorted_stamps) == 0])
    if duplicate.any():
        skip("duplicate_timestamp", int(duplicate.sum()))
    new_drive = np.concatenate([[True], np.diff(sorted_stamps) > gap_s * 1000])
    drive_no = np.cumsum(new_drive) - 1
    first_of_drive = order[new_drive]
    scene_of_sorted = np.array([f"pave-{source_ids[g]}" for g in first_of_drive], dtype=object)[drive_no]
    scene_ids = np.empty(n, dtype=object)
    scene_ids[order] = scene_of_sorted
    keep = np.ones(n, bool)
    keep[order[duplicate]] = False

    point_struct = pa.StructArray.from_arrays(
        [pa.array(dt_s), pa.array(cols["x"]), pa.array(cols["y"]), pa.array(heading), pa.array(cols["vx"]),
         pa.array(cols["vy"]), pa.array(cols["ax"]), pa.array(cols["ay"])],
        fields=list(TRAJECTORY_POINT),
    )
    is_past = dt_s <= 0.0
    past_idx = np.flatnonzero(is_past)
    future_idx = np.flatnonzero(~is_past)
    past_counts = np.bincount(group_of_point[past_idx], minlength=n)
    future_counts = np.bincount(group_of_point[future_idx], minlength=n)
    past = pa.ListArray.from_arrays(
        pa.array(np.concatenate([[0], np.cumsum(past_counts)]).astype(np.int32)), point_struct.take(past_idx)
    )
    future = pa.ListArray.from_arrays(
        pa.array(np.concatenate([[0], np.cumsum(future_counts)]).astype(np.int32)), point_struct.take(future_idx)
    )
    speed = geometry.hypot(ego["vx"], ego["vy"])
    table = pa.table(
        {
            "dataset": pa.array(["pave"] * n, pa.string()),
            "scene_id": pa.array(scene_ids.tolist(), pa.string()),
            "t_us": pa.array(stamp_arr * 1000, pa.int64()),
            "source_id": pa.array(source_ids, pa.string()),
            "cameras": pa.array(cameras, pa.list_(CAMERA)),
            "speed": pa.array(speed),
            "vx": pa.array(ego["vx"]),
            "vy": pa.array(ego["vy"]),
            "ax": pa.array(ego["ax"]),
            "ay": pa.array(ego["ay"]),
            "x": pa.nulls(n, pa.float64()),
            "y": pa.nulls(n, pa.float64()),
            "yaw": pa.nulls(n, pa.float64()),
            "command": pa.array(commands, pa.string()),
            "command_source": pa.array(["driver_intent"] * n, pa.string()),
            "past": past,
            "future": future,
            "calibrations": pa.array(calibrations, pa.list_(CALIBRATION)),
        }
    ).filter(pa.array(keep))
    notes = [f"drives split where consecutive frame groups are more than {gap_s:g} s apart"]
    digest = sized_sha256(raw)
    return Frames(table, None, str(data_path), notes, state=digest)


_POINT_KEYS = ("timestamp", "x_m", "y_m", "vx_mps", "vy_mps", "ax_mps2", "ay_mps2")
MAX_TRAJECTORY_OFFSET_MS = 600_000  # a point ten minutes from its frame is not part of a 6 s + 5 s window


_PLAIN_NUMBERS = (float, int)


def _trajectory_points(trajectory: list[Any], origin: str, stamp_ms: int) -> np.ndarray:
    """A group's points as an (n, 7) array (t_ms, x, y, vx, vy, ax, ay), sorted by time (then values).

    Fast path: plain JSON numbers, checked for finiteness and time offset with NumPy at once.
    Anything else (strings, bools, missing keys, a bad value) takes the per-point path, which
    either accepts it (numeric strings) or raises the InputError naming the point and field.
    """
    try:
        rows = [tuple(p[key] for key in _POINT_KEYS) for p in trajectory]
        plain = all(type(v) in _PLAIN_NUMBERS for row in rows for v in row)
        values = np.array(rows, dtype=np.float64).reshape(len(rows), len(_POINT_KEYS)) if plain else None
    except (KeyError, TypeError, OverflowError):
        values = None
    if values is not None and not (
        np.isfinite(values).all() and (np.abs(values[:, 0] - stamp_ms) <= MAX_TRAJECTORY_OFFSET_MS).all()
    ):
        values = None
    if values is None:  # the per-point path names what is wrong (or accepts numeric strings)
        points = [_trajectory_point(p, f"{origin} trajectory[{j}]", stamp_ms) for j, p in enumerate(trajectory)]
        values = np.array(points, dtype=np.float64).reshape(len(points), len(_POINT_KEYS))
    order = np.lexsort(values.T[::-1])  # lexicographic by (t, x, y, ...), as sorting the tuples would
    return values[order]


def _trajectory_point(point: Any, origin: str, stamp_ms: int) -> tuple[float, ...]:
    """(t_ms, x, y, vx, vy, ax, ay) of one trajectory point; every value a finite number."""
    if not isinstance(point, dict):
        raise InputError(f"{origin}: trajectory point is a {type(point).__name__}, not an object")
    values = []
    for key in _POINT_KEYS:
        if key not in point:
            raise InputError(f"{origin}: trajectory point lacks {key!r}")
        values.append(_number(point[key], origin, key))
    if abs(values[0] - stamp_ms) > MAX_TRAJECTORY_OFFSET_MS:
        raise InputError(
            f"{origin}: trajectory timestamp {point['timestamp']!r} is more than "
            f"{MAX_TRAJECTORY_OFFSET_MS / 1000:g} s from the frame time {stamp_ms}"
        )
    return tuple(values)


def _listing_fingerprint(base: Path, uris: list[str]) -> dict[str, Any]:
    """Count, total size and a hash of (name, size) for every image: cheap, and catches edits."""
    digest = hashlib.sha256()
    total = 0
    for uri in uris:
        size = (base / uri).stat().st_size
        total += size
        digest.update(f"{uri}\0{size}\n".encode())
    return {"files": len(uris), "bytes": total, "listing_sha256": digest.hexdigest()}
