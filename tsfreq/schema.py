"""Arrow schemas of every table tsfreq writes, with their versions, in one place.

The timeline is the contract between adapters and operators: one row per native
camera frame, real timestamps, per-camera image references, ego state, command,
embedded trajectories and calibrations. Manifests are the contract between
operators and trainers. Bump a version whenever the meaning of a column changes;
the versions are recorded in every file's metadata and in every manifest sidecar.
See docs/timeline.md for the column-by-column description.
"""

from __future__ import annotations

import pyarrow as pa

TIMELINE_SCHEMA_VERSION = 1
MANIFEST_SCHEMA_VERSION = 1

COMMANDS = ("unknown", "straight", "left", "right")
"""Command vocabulary, in the order of the Waymo intent enum (used for one-hot encodings)."""

CAMERA_ROLES = (
    "front",
    "front_left",
    "front_right",
    "side_left",
    "side_right",
    "rear_left",
    "rear",
    "rear_right",
    "front_tele",
)
"""Canonical camera roles shared by all datasets; adapters map native names onto these."""

CAMERA = pa.struct(
    [
        pa.field("name", pa.string()),  # native camera name, e.g. CAM_FRONT, FRONT, front_wide
        pa.field("role", pa.string()),  # canonical role from CAMERA_ROLES
        pa.field("uri", pa.string()),  # path relative to the dataset root (file or TFRecord shard)
        pa.field("t_us", pa.int64()),  # the camera's own exposure time
        pa.field("width", pa.int32()),
        pa.field("height", pa.int32()),
        pa.field("byte_offset", pa.int64()),  # JPEG byte range inside `uri`; null for whole files
        pa.field("byte_length", pa.int64()),
    ]
)

CALIBRATION = pa.struct(
    [
        pa.field("name", pa.string()),
        pa.field("role", pa.string()),
        pa.field("width", pa.int32()),
        pa.field("height", pa.int32()),
        pa.field("intrinsic", pa.list_(pa.float64())),  # 3x3 camera matrix K, row-major (9 values)
        pa.field("distortion", pa.list_(pa.float64())),  # native distortion coefficients, may be empty
        # 4x4 camera-to-ego transform, row-major (16); the camera frame is the optical one
        # (x right, y down, z along the optical axis) for every dataset, so that
        # K @ (inverse(extrinsic) @ p_ego)[:3] projects an ego-frame point into the image
        pa.field("extrinsic", pa.list_(pa.float64())),
    ]
)

TRAJECTORY_POINT = pa.struct(
    [
        pa.field("dt_s", pa.float64()),  # seconds relative to the frame's own time
        pa.field("x", pa.float64()),  # metres, ego frame at the frame's time: x forward, y left
        pa.field("y", pa.float64()),
        pa.field("heading", pa.float64()),  # radians, relative to the ego heading at dt = 0
        pa.field("vx", pa.float64()),
        pa.field("vy", pa.float64()),
        pa.field("ax", pa.float64()),
        pa.field("ay", pa.float64()),
    ]
)
TRAJECTORY_FIELDS = ("dt_s", "x", "y", "heading", "vx", "vy", "ax", "ay")

EGO_STATE_COLUMNS = ("speed", "vx", "vy", "ax", "ay")

TIMELINE = pa.schema(
    [
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("frame", pa.int32(), nullable=False),  # 0.. in time order within the scene
        pa.field("t_us", pa.int64(), nullable=False),  # frame time, microseconds
        pa.field("source_id", pa.string()),  # native record id (framegroup id, sample_data token, ...)
        pa.field("cameras", pa.list_(CAMERA)),
        pa.field("speed", pa.float64()),
        pa.field("vx", pa.float64()),
        pa.field("vy", pa.float64()),
        pa.field("ax", pa.float64()),
        pa.field("ay", pa.float64()),
        pa.field("x", pa.float64()),  # global pose, null where the dataset has none
        pa.field("y", pa.float64()),
        pa.field("yaw", pa.float64()),
        pa.field("command", pa.string()),  # one of COMMANDS
        pa.field("command_source", pa.string()),  # e.g. driver_intent, wod_intent, future_lateral_2m
        pa.field("past", pa.list_(TRAJECTORY_POINT)),  # embedded trajectories, null where not shipped
        pa.field("future", pa.list_(TRAJECTORY_POINT)),
        pa.field("calibrations", pa.list_(CALIBRATION)),
    ],
    metadata={"tsfreq.table": "timeline", "tsfreq.schema_version": str(TIMELINE_SCHEMA_VERSION)},
)

POSES = pa.schema(
    [
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("t_us", pa.int64(), nullable=False),
        pa.field("x", pa.float64()),  # global frame, metres
        pa.field("y", pa.float64()),
        pa.field("z", pa.float64()),
        pa.field("yaw", pa.float64()),  # radians
        pa.field("vx", pa.float64()),  # ego frame, where known
        pa.field("vy", pa.float64()),
        pa.field("ax", pa.float64()),
        pa.field("ay", pa.float64()),
    ],
    metadata={"tsfreq.table": "poses", "tsfreq.schema_version": str(TIMELINE_SCHEMA_VERSION)},
)

CONTEXT_FRAME = pa.struct(
    [
        pa.field("offset_s", pa.float64()),  # the contract's offset from the anchor time
        pa.field("frame", pa.int32()),
        pa.field("t_us", pa.int64()),
        pa.field("cameras", pa.list_(CAMERA)),  # only the contract's roles, in contract order
    ]
)

GRID_COLUMNS = ("hz", "replica", "phase_s", "grid_t_us", "snap_error_us")
"""Columns that describe how an anchor was reached; everything else is the sample's content."""

MANIFEST = pa.schema(
    [
        pa.field("sample_id", pa.string(), nullable=False),  # "<dataset>/<scene_id>/<t_us>"
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("model", pa.string(), nullable=False),
        pa.field("hz", pa.float64(), nullable=False),
        pa.field("replica", pa.int16(), nullable=False),
        pa.field("phase_s", pa.float64(), nullable=False),
        pa.field("grid_t_us", pa.int64(), nullable=False),
        pa.field("snap_error_us", pa.int64(), nullable=False),
        pa.field("frame", pa.int32(), nullable=False),
        pa.field("t_us", pa.int64(), nullable=False),
        pa.field("source_id", pa.string()),
        pa.field("context_frames", pa.list_(CONTEXT_FRAME)),
        pa.field("recon_frame", CONTEXT_FRAME),  # null unless the contract asks for one
        pa.field("calibrations", pa.list_(CALIBRATION)),  # contract roles; null unless required
        pa.field("history", pa.list_(TRAJECTORY_POINT)),  # contract steps, anchor ego frame
        pa.field("future", pa.list_(TRAJECTORY_POINT)),
        pa.field("command", pa.string()),
        pa.field("command_source", pa.string()),
        pa.field("speed", pa.float64()),
        pa.field("vx", pa.float64()),
        pa.field("vy", pa.float64()),
        pa.field("ax", pa.float64()),
        pa.field("ay", pa.float64()),
        pa.field("x", pa.float64()),
        pa.field("y", pa.float64()),
        pa.field("yaw", pa.float64()),
    ],
    metadata={"tsfreq.table": "manifest", "tsfreq.schema_version": str(MANIFEST_SCHEMA_VERSION)},
)

DROP_REASONS = (
    "no_native_frame",  # no native frame within the snap tolerance of the grid point
    "duplicate_snap",  # the grid point snapped to a frame an earlier grid point already took
    "missing_camera",  # a required camera role is absent at the anchor frame
    "context_out_of_scene",  # a context-frame time falls before the scene's first frame
    "no_context_frame",  # a context-frame time falls inside a gap with no native frame
    "context_missing_camera",  # a context frame lacks a required camera role
    "recon_out_of_scene",  # the reconstruction frame falls after the scene's last frame
    "no_recon_frame",  # the reconstruction frame falls inside a gap
    "missing_calibration",  # the contract needs calibrations that the frame lacks
    "history_short",  # the trajectory does not cover the contract's history window
    "future_short",  # the trajectory does not cover the contract's future horizon
    "nonfinite_state",  # ego state or trajectory values are NaN or infinite
)

DROPPED = pa.schema(
    [
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("model", pa.string(), nullable=False),
        pa.field("hz", pa.float64(), nullable=False),
        pa.field("replica", pa.int16(), nullable=False),
        pa.field("phase_s", pa.float64(), nullable=False),
        pa.field("grid_t_us", pa.int64(), nullable=False),
        pa.field("frame", pa.int32()),  # null when no frame was reached
        pa.field("t_us", pa.int64()),
        pa.field("reason", pa.string(), nullable=False),  # one of DROP_REASONS
        pa.field("detail", pa.string()),
    ],
    metadata={"tsfreq.table": "dropped", "tsfreq.schema_version": str(MANIFEST_SCHEMA_VERSION)},
)
