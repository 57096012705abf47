"""Manifest partitions as anchors: the rows a trainer reads, decoded once into plain arrays.

A manifest row holds nested lists of structs (context frames of cameras, calibrations,
trajectories). Converting one row at a time with ``to_pylist`` costs far more than the
row is worth, so :class:`AnchorTable` flattens a whole table (or one row group) once into
numpy arrays and Python lists, and :meth:`AnchorTable.anchor` only indexes into them.
This module needs no torch, so the AutoVLA export can use it on a machine without one.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tsfreq.errors import InputError
from tsfreq.manifests.contracts import Contract, load_contracts
from tsfreq.manifests.layout import (
    MANIFEST_FILE,
    SIDECAR_FILE,
    PartitionKey,
    parse_partition,
    partition_out,
    with_keys,
)
from tsfreq.manifests.roots import RootsLike, dataset_root
from tsfreq.schema import COMMANDS, MANIFEST, TRAJECTORY_FIELDS

TRAJECTORY_COLUMNS = {name: i for i, name in enumerate(TRAJECTORY_FIELDS)}
"""Column of each TRAJECTORY_POINT field in the ``[T, 8]`` arrays of :class:`Anchor`."""

INSTRUCTIONS = {
    "unknown": "follow the road",
    "straight": "keep going straight",
    "left": "turn left at the next opportunity",
    "right": "turn right at the next opportunity",
}
"""Default driving instruction for each command (tsfreq's own wording; a template may override it)."""


class CameraRef(NamedTuple):
    """One camera image of a context frame, as the manifest's CAMERA struct describes it."""

    name: str
    role: str
    uri: str  # relative to the dataset root: an image file or a TFRecord shard
    t_us: int
    width: int
    height: int
    byte_offset: int | None  # JPEG byte range inside ``uri``; None for a whole file
    byte_length: int | None


class FrameRef(NamedTuple):
    """A context (or reconstruction) frame: its offset from the anchor and its cameras."""

    offset_s: float
    frame: int
    t_us: int
    cameras: tuple[CameraRef, ...]


class Calibration(NamedTuple):
    name: str
    role: str
    width: int  # image size the intrinsic matrix refers to
    height: int
    intrinsic: np.ndarray  # [3, 3]
    extrinsic: np.ndarray  # [4, 4] camera-to-ego


@dataclass(frozen=True)
class Anchor:
    """Everything a sample builder needs from one manifest row."""

    index: int  # row number within the partition
    sample_id: str
    dataset: str
    split: str
    scene_id: str
    hz: float
    t_us: int
    context_frames: tuple[FrameRef, ...]
    recon_frame: FrameRef | None
    calibrations: tuple[Calibration, ...]
    history: np.ndarray  # [history_steps, 8] float64, TRAJECTORY_FIELDS order, oldest first
    future: np.ndarray  # [future_steps, 8] float64
    command: str
    speed: float
    vx: float
    vy: float
    ax: float
    ay: float

    def calibration(self, camera: CameraRef) -> Calibration:
        """The calibration of ``camera`` (matched by role, then by native name)."""
        for cal in self.calibrations:
            if cal.role == camera.role:
                return cal
        for cal in self.calibrations:
            if cal.name == camera.name:
                return cal
        raise InputError(f"sample {self.sample_id}: no calibration for camera {camera.name} ({camera.role})")

    @property
    def command_index(self) -> int:
        """Index into :data:`tsfreq.schema.COMMANDS`; an unknown or missing command is 0."""
        try:
            return COMMANDS.index(self.command)
        except ValueError:
            return 0


def _offsets(array: pa.ListArray) -> np.ndarray:
    """List offsets rebased to the flattened values (a sliced array's offsets do not start at 0)."""
    offsets = array.offsets.to_numpy().astype(np.int64)
    return offsets - offsets[0]


def _numbers(array: pa.Array, fill: float) -> np.ndarray:
    return np.asarray(pc.fill_null(array, fill).to_numpy(zero_copy_only=False))


class _Cameras:
    """Flattened CAMERA structs of a list<CAMERA> column, addressable by flat index."""

    def __init__(self, cameras: pa.StructArray) -> None:
        self.name = cameras.field("name").to_pylist()
        self.role = cameras.field("role").to_pylist()
        self.uri = cameras.field("uri").to_pylist()
        self.t_us = _numbers(cameras.field("t_us"), 0).astype(np.int64).tolist()
        self.width = _numbers(cameras.field("width"), 0).astype(np.int64).tolist()
        self.height = _numbers(cameras.field("height"), 0).astype(np.int64).tolist()
        self.byte_offset = cameras.field("byte_offset").to_pylist()
        self.byte_length = cameras.field("byte_length").to_pylist()

    def ref(self, i: int) -> CameraRef:
        return CameraRef(self.name[i], self.role[i], self.uri[i], self.t_us[i], self.width[i], self.height[i],
                         self.byte_offset[i], self.byte_length[i])


class _Frames:
    """Flattened CONTEXT_FRAME structs (each with its list of cameras)."""

    def __init__(self, frames: pa.StructArray) -> None:
        self.offset_s = _numbers(frames.field("offset_s"), np.nan).astype(np.float64).tolist()
        self.frame = _numbers(frames.field("frame"), -1).astype(np.int64).tolist()
        self.t_us = _numbers(frames.field("t_us"), 0).astype(np.int64).tolist()
        cameras = frames.field("cameras")
        self.camera_offsets = _offsets(cameras)
        self.valid = np.asarray(frames.is_valid().to_numpy(zero_copy_only=False), dtype=bool)
        self.cameras = _Cameras(cameras.flatten())

    def ref(self, i: int) -> FrameRef:
        start, stop = self.camera_offsets[i], self.camera_offsets[i + 1]
        cams = tuple(self.cameras.ref(j) for j in range(start, stop))
        return FrameRef(self.offset_s[i], self.frame[i], self.t_us[i], cams)


def _trajectories(column: pa.ListArray) -> tuple[np.ndarray, np.ndarray]:
    """(offsets, values [n_points, 8]) of a list<TRAJECTORY_POINT> column; nulls become NaN."""
    points = column.flatten()
    values = np.stack([_numbers(points.field(f), np.nan).astype(np.float64) for f in TRAJECTORY_FIELDS], axis=1) \
        if len(points) else np.zeros((0, len(TRAJECTORY_FIELDS)))
    return _offsets(column), values


class AnchorTable:
    """The rows of one manifest table, flattened once (see the module docstring).

    ``first_index`` is the partition row number of the table's first row, so anchors from
    row groups keep their partition-wide index.
    """

    def __init__(self, table: pa.Table, first_index: int = 0) -> None:
        self.first_index = first_index
        self.num_rows = table.num_rows

        def col(name: str) -> Any:
            return table.column(name).combine_chunks()

        self.sample_id = col("sample_id").to_pylist()
        self.dataset = col("dataset").to_pylist()
        self.split = col("split").to_pylist()
        self.scene_id = col("scene_id").to_pylist()
        self.hz = _numbers(col("hz"), np.nan).astype(np.float64).tolist()
        self.t_us = _numbers(col("t_us"), 0).astype(np.int64).tolist()
        self.command = col("command").to_pylist()
        self.state = {k: _numbers(col(k), np.nan).astype(np.float64).tolist() for k in ("speed", "vx", "vy", "ax", "ay")}
        context = col("context_frames")
        self.context_offsets = _offsets(context)
        self.context = _Frames(context.flatten())
        recon = col("recon_frame")
        self.recon = _Frames(recon)
        self.recon_valid = self.recon.valid
        calib = col("calibrations")
        self.calib_offsets = _offsets(calib)
        cal = calib.flatten()
        self.cal_name = cal.field("name").to_pylist()
        self.cal_role = cal.field("role").to_pylist()
        self.cal_width = _numbers(cal.field("width"), 0).astype(np.int64).tolist()
        self.cal_height = _numbers(cal.field("height"), 0).astype(np.int64).tolist()
        self.cal_intrinsic = self._matrices(cal.field("intrinsic"), 3)
        self.cal_extrinsic = self._matrices(cal.field("extrinsic"), 4)
        self.history_offsets, self.history_values = _trajectories(col("history"))
        self.future_offsets, self.future_values = _trajectories(col("future"))

    def _matrices(self, column: pa.ListArray, size: int) -> list[np.ndarray | None]:
        offsets = _offsets(column)
        values = _numbers(column.flatten(), np.nan).astype(np.float64)
        out: list[np.ndarray | None] = []
        for i in range(len(column)):
            start, stop = offsets[i], offsets[i + 1]
            out.append(values[start:stop].reshape(size, size) if stop - start == size * size else None)
        return out

    def __len__(self) -> int:
        return self.num_rows

    def anchor(self, i: int) -> Anchor:
        """Row ``i`` of this table as an :class:`Anchor`."""
        sample_id = self.sample_id[i]
        frames = tuple(self.context.ref(j) for j in range(self.context_offsets[i], self.context_offsets[i + 1]))
        recon = self.recon.ref(i) if self.recon_valid[i] else None
        calibrations = []
        for j in range(self.calib_offsets[i], self.calib_offsets[i + 1]):
            k, e = self.cal_intrinsic[j], self.cal_extrinsic[j]
            if k is None or e is None:
                raise InputError(f"sample {sample_id}: calibration of {self.cal_name[j]} is not a 3x3 K and a 4x4 "
                                 "camera-to-ego matrix")
            calibrations.append(Calibration(self.cal_name[j], self.cal_role[j], self.cal_width[j], self.cal_height[j],
                                            k, e))
        hist = self.history_values[self.history_offsets[i] : self.history_offsets[i + 1]]
        fut = self.future_values[self.future_offsets[i] : self.future_offsets[i + 1]]
        return Anchor(
            index=self.first_index + i, sample_id=sample_id, dataset=self.dataset[i], split=self.split[i],
            scene_id=self.scene_id[i], hz=self.hz[i], t_us=self.t_us[i], context_frames=frames, recon_frame=recon,
            calibrations=tuple(calibrations), history=hist, future=fut, command=self.command[i] or "unknown",
            speed=self.state["speed"][i], vx=self.state["vx"][i], vy=self.state["vy"][i], ax=self.state["ax"][i],
            ay=self.state["ay"][i],
        )


# --------------------------------------------------------------------------- partitions


@dataclass(frozen=True)
class Partition:
    """One manifest partition on disk: its parquet file, model and contract."""

    manifest: Path
    model: str
    dataset: str
    contract: Contract
    num_rows: int
    row_group_rows: tuple[int, ...]
    key: PartitionKey | None = None  # the partition keys (from the sidecar or the path), if known

    def _logical(self, table: pa.Table) -> pa.Table:
        """The stored rows with the partition keys (kept in the path, not the file) added back."""
        return with_keys(table, self.key, MANIFEST) if self.key is not None else table

    def read(self) -> pa.Table:
        return self._logical(pq.read_table(self.manifest))

    def read_row_group(self, i: int) -> pa.Table:
        return self._logical(pq.ParquetFile(self.manifest).read_row_group(i))


def contract_from_record(record: dict[str, Any]) -> Contract:
    """A :class:`Contract` from the ``contract`` record of a partition sidecar."""
    try:
        cameras = record["cameras"]
        return Contract(
            name=str(record["name"]),
            description=str(record.get("description", "")),
            cameras=cameras if isinstance(cameras, str) else tuple(cameras),
            context_offsets_s=tuple(float(o) for o in record["context_offsets_s"]),
            history_steps=int(record["history_steps"]),
            history_step_s=float(record["history_step_s"]),
            future_steps=int(record["future_steps"]),
            future_step_s=float(record["future_step_s"]),
            requires_calibration=bool(record["requires_calibration"]),
            recon_offset_s=None if record.get("recon_offset_s") is None else float(record["recon_offset_s"]),
            **{key: tuple(str(v) for v in record[key])
               for key in ("history_fields", "future_fields", "ego_fields") if key in record},
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"partition sidecar: contract record is incomplete ({exc})") from exc


_VERIFIED: dict[tuple[str, int, int, int], str] = {}
"""sha256 of partition files already checked in this process, by (path, inode, size, mtime)."""


def check_file_hash(manifest: Path, expected: str | None) -> None:
    """Refuse ``manifest`` if its sha256 differs from the sidecar's (once per file version and process).

    A sidecar that records no sha256 (not written by build-manifest) leaves nothing to check.

    The hash is computed once per (path, inode, size, mtime), so every DataLoader worker
    and every re-open after the first is free; a file rewritten in place is hashed again.
    """
    from tsfreq.errors import VerifyError
    from tsfreq.io import file_sha256

    if expected is None:  # a hand-written sidecar (not from build-manifest) records no hash to check against
        return
    stat = manifest.stat()
    key = (str(manifest.resolve()), stat.st_ino, stat.st_size, stat.st_mtime_ns)
    digest = _VERIFIED.get(key)
    if digest is None:
        digest = file_sha256(manifest)
        _VERIFIED[key] = digest
    if digest != expected:
        raise VerifyError(f"{manifest}: sha256 {digest[:16]}... differs from {expected[:16]}... recorded in its "
                          f"{SIDECAR_FILE}: the file changed after it was built. Run `tsfreq verify` on the manifest "
                          "folder and rebuild (or pass verify=False to read it anyway)")


def open_partition(path: Path | str, verify: bool = True) -> Partition:
    """The partition at ``path`` (its folder, or its ``manifest.parquet``).

    The contract comes from the ``_manifest.json`` sidecar written with the partition, so a
    manifest built with overridden contracts is read with the contract it was built for;
    without a sidecar the default contract of the rows' model is used. With ``verify``
    (default) and a sidecar, the file's sha256 must equal the sidecar's
    (:func:`check_file_hash`, a :class:`~tsfreq.errors.VerifyError` otherwise).
    """
    path = Path(path)
    manifest = path / MANIFEST_FILE if path.is_dir() else path
    if not manifest.is_file():
        raise InputError(f"{path}: no manifest.parquet (expected a partition folder "
                         "OUT/dataset=<d>/model=<m>/split=<s>/hz=<f> or its manifest.parquet)")
    try:
        meta = pq.ParquetFile(manifest).metadata
    except (OSError, pa.ArrowInvalid) as exc:
        raise InputError(f"{manifest}: not a readable Parquet file ({exc})") from exc
    sidecar = manifest.parent / SIDECAR_FILE
    stored = set(meta.schema.to_arrow_schema().names)
    in_file = [c for c in ("model", "dataset") if c in stored]  # a manifest from before the keys left the files
    head = pq.ParquetFile(manifest).read_row_group(0, columns=in_file) if meta.num_row_groups and in_file else None
    model = head.column("model")[0].as_py() if head is not None and head.num_rows and "model" in in_file else None
    dataset = head.column("dataset")[0].as_py() if head is not None and head.num_rows and "dataset" in in_file else None
    key = None
    with contextlib.suppress(ValueError, IndexError):
        key = parse_partition(manifest.parent.relative_to(partition_out(manifest.parent)).as_posix())
    if sidecar.is_file():
        record = json.loads(sidecar.read_text())
        if verify:
            check_file_hash(manifest, record.get("files", {}).get(MANIFEST_FILE))
        contract = contract_from_record(record["contract"])
        model = model or record["partition"]["model"]
        dataset = dataset or record["partition"]["dataset"]
        with contextlib.suppress(KeyError, TypeError):
            key = PartitionKey(**{k: str(record["partition"][k]) for k in ("dataset", "model", "split", "hz")})
    else:
        if model is None:
            raise InputError(f"{manifest}: empty manifest without a {SIDECAR_FILE} sidecar; cannot tell its contract")
        known = load_contracts()
        if model not in known:
            raise InputError(f"{manifest}: model {model!r} has no default contract and there is no {SIDECAR_FILE}")
        contract = known[model]
    rows = tuple(meta.row_group(i).num_rows for i in range(meta.num_row_groups))
    if key is None and not {"dataset", "split", "hz"} <= stored:
        raise InputError(f"{manifest}: the partition keys are in its path, but it is not in a "
                         "dataset=<d>/model=<m>/split=<s>/hz=<f> folder and has no sidecar")
    return Partition(manifest, str(model or (key.model if key else contract.name)),
                     str(dataset or (key.dataset if key else "")), contract, meta.num_rows, rows, key)


def resolve_root(partition: Partition, root: RootsLike) -> Path:
    """The dataset root for ``partition`` (see :mod:`tsfreq.manifests.roots`).

    ``root``: a directory, a mapping ``{dataset: directory}``, or None for the root
    recorded in ``OUT/timeline/dataset=<d>/build.json`` when the partition was built (the
    bundled sample, or the ``--root`` of the build).
    """
    try:
        out: Path | None = partition_out(partition.manifest.parent)
    except IndexError:
        out = None
    return dataset_root(out, partition.dataset, root, what=str(partition.manifest))
