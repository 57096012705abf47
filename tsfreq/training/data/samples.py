"""Sample builders: one manifest anchor -> the dict of tensors a model family consumes.

A batch of anchors is assembled at once (:class:`SampleAssembler`) into a
:class:`SampleBatch`: images decoded into one buffer per key, everything else stacked
once, so a DataLoader batch costs no per-sample tensors; indexing it gives the sample
dicts described here (views into the batch tensors).

Every sample has, besides its contract's keys listed below, ``sample_id`` (str), ``index``
(int, the partition row), ``cache_hits`` and ``frames_decoded`` (ints, this sample's
frames served from the frame cache or decoded). Images are RGB, ``[..., 3, H, W]``:
float32 normalised with the contract's mean/std (``image_dtype="float32"``), or uint8
(``"uint8"``) to be normalised on the GPU with :func:`tsfreq.training.data.frames.normalize_images`;
uint8 images are channels-last in memory (a permuted view of ``[..., H, W, 3]``) so that
no CPU time goes to transposing them. Cameras of one sample share a canvas (the largest
camera's size, padded bottom/right with zeros); ``<key>_hw`` [..., 2] int64 gives each
image's valid (height, width). V is the number of contract cameras, in contract order.

=================  ===========================  =========================================
contract           key                          shape, dtype
=================  ===========================  =========================================
e2edriver          images                       [V, 3, H, W]   cameras at t
                   history                      [16, 6] f32    x, y, vx, vy, ax, ay; oldest first
                   history_mask, future_mask    [16], [20] bool  finite steps
                   command                      [4] f32        one-hot: unknown, straight, left, right
                   future                       [20, 2] f32    x, y at 0.25 s steps over (0, 5 s]
                   camera_mask                  [V] bool
bev-e2edriver      (e2edriver's keys) +
                   intrinsics                   [V, 3, 3] f32  K of the output images (resize/crop applied)
                   extrinsics                   [V, 4, 4] f32  camera-to-ego
tiny-ssr           images                       [2, V, 3, H, W]  t-0.5 s, t
                   recon_images                 [V, 3, H, W]   the reconstruction frame (t + 0.5 s)
                   ego_state                    [6] f32        speed, vx, vy, ax, ay, yaw rate at t
                   command                      [4] f32
                   future, future_mask          [6, 2] f32, [6] bool
                   intrinsics, extrinsics       [V, 3, 3], [V, 4, 4] f32
autovla            images                       [3, 4, 3, H, W]  views front, front_left, front_right
                                                                 x frames t-1.5, t-1.0, t-0.5, t
                   speed, acceleration          [] f32         m/s; longitudinal ax, m/s^2
                   instruction                  str            from the command (INSTRUCTIONS)
                   command                      [4] f32
                   future, future_mask          [10, 3] f32, [10] bool  x, y, heading at 0.5 s steps
=================  ===========================  =========================================

Step counts come from the partition's contract, so an overridden contract (say
``future_steps = 12``) changes the shapes accordingly. Trajectories are in the anchor's
ego frame (x forward, y left, metres; heading in radians).
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, overload

import numpy as np
import torch
from torch.utils.data import get_worker_info

from tsfreq.errors import InputError
from tsfreq.manifests.contracts import Contract
from tsfreq.schema import COMMANDS
from tsfreq.training.data.anchors import INSTRUCTIONS, TRAJECTORY_COLUMNS, Anchor, CameraRef
from tsfreq.training.data.buffers import DEFAULT_MAX_SLOTS, BufferPool, install_reducer
from tsfreq.training.data.frames import (
    CLIP_MEAN,
    CLIP_STD,
    CameraGeometry,
    FrameLoader,
    FrameReadError,
    ImageSpec,
)

log = logging.getLogger("tsfreq.training")

IMAGE_SPECS: dict[str, ImageSpec] = {
    # E2EDriver: downsized by 4 (bicubic), [0, 1] then ImageNet mean/std.
    "e2edriver": ImageSpec(scale=0.25, interpolation="bicubic"),
    "bev-e2edriver": ImageSpec(scale=0.25, interpolation="bicubic"),
    # Tiny-SSR: upstream resizes 1600x900 to 640x360 (x0.4) and pads to a multiple of 32.
    "tiny-ssr": ImageSpec(scale=0.4, size_divisor=32, interpolation="bilinear"),
    # AutoVLA (Qwen2.5-VL): about 28*28*128 pixels per frame, sides multiples of 28.
    "autovla": ImageSpec(max_pixels=28 * 28 * 128, multiple=28, interpolation="bicubic", mean=CLIP_MEAN,
                         std=CLIP_STD),
}
"""Default image handling per contract (shared/docs/models.md); a dataset's ``spec`` overrides it."""

IMAGE_DTYPES = ("float32", "uint8")
HISTORY_FIELDS = ("x", "y", "vx", "vy", "ax", "ay")
EGO_STATE_FIELDS = ("speed", "vx", "vy", "ax", "ay")


@dataclass(frozen=True)
class ImageGroup:
    """Images that form one output tensor: ``key`` of shape ``[*shape, 3, H, W]``, cameras row-major."""

    key: str
    shape: tuple[int, ...]
    cameras: tuple[CameraRef, ...]


_ONE_HOT = np.eye(len(COMMANDS), dtype=np.float32)


def _one_hot(anchor: Anchor) -> np.ndarray:
    return _ONE_HOT[anchor.command_index]


def _steps(values: np.ndarray, expected: int, what: str, anchor: Anchor) -> None:
    if values.shape[0] != expected:
        raise InputError(f"sample {anchor.sample_id}: {what} has {values.shape[0]} steps, the contract expects "
                         f"{expected} (manifest built with another contract?)")


def _columns(values: np.ndarray, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    picked = values[:, [TRAJECTORY_COLUMNS[n] for n in names]].astype(np.float32)
    finite = np.isfinite(picked)
    if not finite.all():
        picked[~finite] = 0.0
    return picked, np.asarray(finite.all(axis=1))


YAW_RATE_MIN_SPEED = 0.5
"""m/s: below it the direction of travel, and so the yaw rate from it, is noise (the rate is 0)."""


def yaw_rate(vx: float, vy: float, ax: float, ay: float) -> float:
    """The ego's yaw rate at t (rad/s, counter-clockwise positive) from its velocity and acceleration.

    The rate at which the direction of travel turns, (v x a) / |v|^2, in the ego frame at t;
    equal to the yaw rate when the vehicle does not slip sideways (what a kinematic model
    assumes). The manifests carry no rate of their own, so it is derived here from the ego
    state every contract already has; 0 below :data:`YAW_RATE_MIN_SPEED`, NaN if a value is.
    """
    speed2 = vx * vx + vy * vy
    if not math.isfinite(speed2 + ax + ay):
        return math.nan
    if speed2 < YAW_RATE_MIN_SPEED * YAW_RATE_MIN_SPEED:
        return 0.0
    return (vx * ay - vy * ax) / speed2


class SampleBuilder:
    """The non-image part of a contract's sample, and which cameras fill which image tensor.

    Subclasses define :meth:`image_groups` and :meth:`tensors` (NumPy arrays or strings,
    stacked across the batch by the assembler); the dataset decodes the groups' cameras
    into shared buffers and merges both parts.
    """

    name = ""

    def __init__(self, contract: Contract) -> None:
        self.contract = contract

    def image_groups(self, anchor: Anchor) -> list[ImageGroup]:
        raise NotImplementedError

    def tensors(self, anchor: Anchor, geometries: dict[str, list[CameraGeometry]]) -> dict[str, np.ndarray | str]:
        raise NotImplementedError

    def _frames(self, anchor: Anchor) -> list[tuple[CameraRef, ...]]:
        """Context-frame cameras in offset order, checked against the contract."""
        frames = sorted(anchor.context_frames, key=lambda f: f.offset_s)
        offsets = [round(f.offset_s, 6) for f in frames]
        expected = [round(o, 6) for o in self.contract.context_offsets_s]
        if offsets != expected:
            raise InputError(f"sample {anchor.sample_id}: context frames at {offsets} s, the contract expects "
                             f"{expected} s")
        roles = [c.role for c in frames[-1].cameras]
        for f in frames:
            if [c.role for c in f.cameras] != roles:
                raise InputError(f"sample {anchor.sample_id}: context frame at {f.offset_s} s has cameras "
                                 f"{[c.role for c in f.cameras]}, the frame at t has {roles}")
        if not roles:
            raise InputError(f"sample {anchor.sample_id}: the frame at t has no cameras")
        return [f.cameras for f in frames]

    def _future(self, anchor: Anchor, names: tuple[str, ...]) -> dict[str, np.ndarray]:
        _steps(anchor.future, self.contract.future_steps, "future", anchor)
        future, mask = _columns(anchor.future, names)
        return {"future": future, "future_mask": mask}

    def _calibration(self, anchor: Anchor, cameras: tuple[CameraRef, ...],
                     geometries: list[CameraGeometry]) -> dict[str, np.ndarray]:
        ks, es = [], []
        for camera, geometry in zip(cameras, geometries, strict=True):
            cal = anchor.calibration(camera)
            size = (cal.width, cal.height) if cal.width > 0 and cal.height > 0 else None
            ks.append(geometry.adjust_intrinsics(cal.intrinsic, size))
            es.append(cal.extrinsic)
        return {"intrinsics": np.stack(ks).astype(np.float32), "extrinsics": np.stack(es).astype(np.float32)}


class E2EDriverBuilder(SampleBuilder):
    """All cameras at t, 16-step ego history, command one-hot, 20 future positions."""

    name = "e2edriver"

    def image_groups(self, anchor: Anchor) -> list[ImageGroup]:
        cameras = self._frames(anchor)[-1]
        return [ImageGroup("images", (len(cameras),), cameras)]

    def tensors(self, anchor: Anchor, geometries: dict[str, list[CameraGeometry]]) -> dict[str, np.ndarray | str]:
        _steps(anchor.history, self.contract.history_steps, "history", anchor)
        history, history_mask = _columns(anchor.history, HISTORY_FIELDS)
        return {
            "history": history,
            "history_mask": history_mask,
            "command": _one_hot(anchor),
            **self._future(anchor, ("x", "y")),
            "camera_mask": np.ones(len(geometries["images"]), dtype=bool),
        }


class BevE2EDriverBuilder(E2EDriverBuilder):
    """E2EDriver's sample plus per-camera intrinsics (of the output images) and camera-to-ego extrinsics."""

    name = "bev-e2edriver"

    def tensors(self, anchor: Anchor, geometries: dict[str, list[CameraGeometry]]) -> dict[str, np.ndarray | str]:
        out = super().tensors(anchor, geometries)
        out.update(self._calibration(anchor, self._frames(anchor)[-1], geometries["images"]))
        return out


class TinySSRBuilder(SampleBuilder):
    """All cameras at t-0.5 s and t, the reconstruction frame, ego state, command, 6 future positions."""

    name = "tiny-ssr"

    def image_groups(self, anchor: Anchor) -> list[ImageGroup]:
        frames = self._frames(anchor)
        if anchor.recon_frame is None:
            raise InputError(f"sample {anchor.sample_id}: the contract needs a reconstruction frame, the row has none")
        recon = anchor.recon_frame.cameras
        if [c.role for c in recon] != [c.role for c in frames[-1]]:
            raise InputError(f"sample {anchor.sample_id}: reconstruction frame cameras differ from those at t")
        return [ImageGroup("images", (len(frames), len(frames[-1])), tuple(c for f in frames for c in f)),
                ImageGroup("recon_images", (len(recon),), recon)]

    def tensors(self, anchor: Anchor, geometries: dict[str, list[CameraGeometry]]) -> dict[str, np.ndarray | str]:
        state = [getattr(anchor, f) for f in EGO_STATE_FIELDS]
        state.append(yaw_rate(*state[1:5]))  # vx, vy, ax, ay
        current = self._frames(anchor)[-1]
        return {
            "ego_state": np.nan_to_num(np.array(state, dtype=np.float64)).astype(np.float32),
            "command": _one_hot(anchor),
            **self._future(anchor, ("x", "y")),
            **self._calibration(anchor, current, geometries["images"][-len(current):]),
        }


class AutoVLABuilder(SampleBuilder):
    """Three front views x four frames at 2 Hz ending at t, speed, acceleration, instruction, 10 future poses."""

    name = "autovla"

    def __init__(self, contract: Contract, instructions: dict[str, str] | None = None) -> None:
        super().__init__(contract)
        self.instructions = {**INSTRUCTIONS, **(instructions or {})}

    def image_groups(self, anchor: Anchor) -> list[ImageGroup]:
        frames = self._frames(anchor)
        views = len(frames[-1])
        cameras = tuple(frames[f][v] for v in range(views) for f in range(len(frames)))
        return [ImageGroup("images", (views, len(frames)), cameras)]

    def tensors(self, anchor: Anchor, geometries: dict[str, list[CameraGeometry]]) -> dict[str, np.ndarray | str]:
        return {
            "speed": np.array(np.nan_to_num(anchor.speed), dtype=np.float32),
            "acceleration": np.array(np.nan_to_num(anchor.ax), dtype=np.float32),
            "instruction": self.instructions.get(anchor.command, self.instructions["unknown"]),
            "command": _one_hot(anchor),
            **self._future(anchor, ("x", "y", "heading")),
        }


BUILDERS: dict[str, Callable[[Contract], SampleBuilder]] = {
    "e2edriver": E2EDriverBuilder,
    "bev-e2edriver": BevE2EDriverBuilder,
    "tiny-ssr": TinySSRBuilder,
    "autovla": AutoVLABuilder,
}


def make_builder(contract: Contract, builder: str | None = None) -> SampleBuilder:
    """The builder for ``contract`` (by its name, or by ``builder`` for a user-defined contract)."""
    name = builder or contract.name
    if name not in BUILDERS:
        raise InputError(f"no sample builder for contract {contract.name!r}; pass builder= one of "
                         f"{', '.join(BUILDERS)} (the family it extends)")
    return BUILDERS[name](contract)


# --------------------------------------------------------------------------- assembly


class _Layout(NamedTuple):
    """An anchor's image groups, each camera's geometry and each group's canvas (width, height)."""

    groups: list[ImageGroup]
    geometries: dict[str, list[CameraGeometry]]
    canvases: dict[str, tuple[int, int]]

    def valid_hw(self, key: str) -> np.ndarray:
        """[*group shape, 2] int64: each image's valid (height, width) inside its canvas."""
        group = next(g for g in self.groups if g.key == key)
        sizes = [(geo.size[1], geo.size[0]) for geo in self.geometries[key]]
        return np.array(sizes, dtype=np.int64).reshape(*group.shape, 2)

    @property
    def signature(self) -> tuple[Any, ...]:
        """Equal for anchors whose images fit one batch buffer."""
        return tuple((g.key, g.shape, self.canvases[g.key]) for g in self.groups)


class SampleAssembler:
    """Decode the images of a batch of anchors into one buffer per image key, and build the samples.

    When every anchor of the batch has the same image layout, each key gets one
    ``[B, ...]`` buffer (shared memory inside a DataLoader worker) and the samples are
    views into it, which :func:`tsfreq.training.data.datasets.collate` hands on without
    copying. ``on_error="drop"`` turns a sample whose image cannot be read into None
    (counted in :attr:`dropped`, logged with its uri and sample id).

    ``reuse_buffers=K``: each process recycles up to K batch buffers through a
    :class:`~tsfreq.training.data.buffers.BufferPool`, which writes a buffer again only once no
    tensor of it is alive in this process or in the DataLoader's main process (so batches
    may be kept as long as you like). Why: at full resolution, fresh shared memory for every
    batch costs about as much as decoding the images into it. 0 allocates every batch anew.
    """

    def __init__(self, builder: SampleBuilder, spec: ImageSpec, loader: FrameLoader, image_dtype: str = "float32",
                 on_error: str = "raise", reuse_buffers: int = DEFAULT_MAX_SLOTS) -> None:
        if image_dtype not in IMAGE_DTYPES:
            raise ValueError(f"image_dtype must be one of {IMAGE_DTYPES}, got {image_dtype!r}")
        if on_error not in ("raise", "drop"):
            raise ValueError(f"on_error must be 'raise' or 'drop', got {on_error!r}")
        self.builder = builder
        self.spec = spec
        self.loader = loader
        self.image_dtype = image_dtype
        self.on_error = on_error
        if reuse_buffers < 0:
            raise ValueError(f"reuse_buffers must be >= 0, got {reuse_buffers}")
        self.pool = BufferPool(max_slots=reuse_buffers)
        self.dropped = 0
        self.drop_log: list[str] = []
        # the same float32 constants and operations as normalize_images, so both paths agree exactly
        self._mean = np.array(spec.mean, dtype=np.float32).reshape(3, 1, 1)
        self._inv_std = (1.0 / np.array(spec.std, dtype=np.float64)).astype(np.float32).reshape(3, 1, 1)

    def _layout(self, anchor: Anchor) -> _Layout:
        groups = self.builder.image_groups(anchor)
        geometries: dict[str, list[CameraGeometry]] = {}
        canvases: dict[str, tuple[int, int]] = {}
        for group in groups:
            geos = []
            for camera in group.cameras:
                if camera.width <= 0 or camera.height <= 0:
                    raise InputError(f"sample {anchor.sample_id}: camera {camera.name} has no image size in the "
                                     "manifest")
                geos.append(_geometry(self.spec, camera.width, camera.height))
            geometries[group.key] = geos
            canvases[group.key] = self.spec.canvas([g.size for g in geos])
        return _Layout(groups, geometries, canvases)

    def build(self, anchors: list[Anchor]) -> SampleBatch:
        """The samples of ``anchors`` as one :class:`SampleBatch` (dropped samples are None in it).

        Images are decoded into per-key batch buffers; everything else is stacked across
        the batch once, so that no per-sample tensor is made unless a sample is asked for.
        """
        shared = get_worker_info() is not None
        if shared:
            install_reducer()  # lent buffers are tracked, small tensors travel by value
        layouts = [self._layout(a) for a in anchors]
        count = len(anchors)
        uniform = bool(layouts) and all(lay.signature == layouts[0].signature for lay in layouts)
        images: dict[str, Any] = {}
        flats: list[dict[str, np.ndarray]] = [{} for _ in anchors]
        if uniform:
            for g in layouts[0].groups:
                buf = self._buffer(count, g.shape, layouts[0].canvases[g.key], shared)
                flat = buf.numpy().reshape(count, -1, *buf.shape[1 + len(g.shape):])  # numpy: cheaper slicing
                for b in range(count):
                    flats[b][g.key] = flat[b]
                images[g.key] = self._output_view(buf)
        else:  # cameras of different sizes across the batch: one buffer per sample (collate stacks or fails)
            for b, lay in enumerate(layouts):
                for g in lay.groups:
                    buf = self._buffer(1, g.shape, lay.canvases[g.key], shared)
                    flats[b][g.key] = buf.numpy().reshape(-1, *buf.shape[1 + len(g.shape):])
                    images.setdefault(g.key, []).append(self._output_view(buf)[0])
        kept = np.ones(count, dtype=bool)
        hits = np.zeros(count, dtype=np.int64)
        decoded = np.zeros(count, dtype=np.int64)
        rows: list[dict[str, np.ndarray | str] | None] = []
        cache = self.loader.cache
        for b, (anchor, lay) in enumerate(zip(anchors, layouts, strict=True)):
            hits_before = cache.hits if cache is not None else 0
            decoded_before = self.loader.decoded
            kept[b] = self._fill_images(anchor, lay, flats[b])
            hits[b] = (cache.hits if cache is not None else 0) - hits_before
            decoded[b] = self.loader.decoded - decoded_before
            rows.append(self.builder.tensors(anchor, lay.geometries) if kept[b] else None)
        data: dict[str, Any] = {"sample_id": [a.sample_id for a in anchors],
                                "index": np.array([a.index for a in anchors], dtype=np.int64)}
        for key, value in images.items():
            data[key] = value
            data[f"{key}_hw"] = torch.from_numpy(np.stack([lay.valid_hw(key) for lay in layouts]))
        data.update(_stack_rows(rows))
        data["cache_hits"] = hits
        data["frames_decoded"] = decoded
        return SampleBatch(data, kept)

    def _output_view(self, buf: torch.Tensor) -> torch.Tensor:
        """The buffer as the samples show it: uint8 ``[..., H, W, 3]`` storage as ``[..., 3, H, W]``."""
        return buf.movedim(-1, -3) if self.image_dtype == "uint8" else buf

    def _buffer(self, batch: int, shape: tuple[int, ...], canvas: tuple[int, int], shared: bool) -> torch.Tensor:
        w, h = canvas
        if self.image_dtype == "uint8":
            full, dtype = (batch, *shape, h, w, 3), torch.uint8
        else:
            full, dtype = (batch, *shape, 3, h, w), torch.float32
        return self.pool.acquire(full, dtype, shared)

    def _fill_images(self, anchor: Anchor, layout: _Layout, flats: dict[str, np.ndarray]) -> bool:
        """Decode the anchor's cameras into its slots; False if the sample is dropped (``on_error="drop"``)."""
        try:
            for group in layout.groups:
                flat = flats[group.key]
                for n, (camera, geometry) in enumerate(zip(group.cameras, layout.geometries[group.key], strict=True)):
                    self._fill(flat[n], camera, geometry, anchor.sample_id)
        except FrameReadError as exc:
            if self.on_error == "raise":
                raise
            self.dropped += 1
            if len(self.drop_log) < 1000:
                self.drop_log.append(str(exc))
            log.warning("dropped sample %s: %s", anchor.sample_id, exc)
            return False
        return True

    def _fill(self, slot: np.ndarray, camera: CameraRef, geometry: CameraGeometry, sample_id: str) -> None:
        """Decode one camera into ``slot`` ([H, W, 3] uint8 or [3, H, W] float32), zeroing the padding.

        NumPy throughout: no intra-op threads to contend with other workers, cheaper views.
        """
        tw, th = geometry.size
        if self.image_dtype == "uint8":
            self.loader.load(camera, geometry, out=slot[:th, :tw], sample_id=sample_id)
            if th < slot.shape[0] or tw < slot.shape[1]:
                slot[th:] = 0
                slot[:th, tw:] = 0
            return
        image = self.loader.load(camera, geometry, sample_id=sample_id)
        pixels = slot[:, :th, :tw]
        np.copyto(pixels, image.transpose(2, 0, 1))
        pixels -= self._mean
        pixels *= self._inv_std
        if th < slot.shape[1] or tw < slot.shape[2]:
            slot[:, th:] = 0
            slot[:, :th, tw:] = 0


@functools.lru_cache(maxsize=4096)
def _geometry(spec: ImageSpec, width: int, height: int) -> CameraGeometry:
    """``spec.geometry`` memoised: a partition has a handful of camera sizes and millions of lookups."""
    return spec.geometry(width, height)


def _stack_rows(rows: list[dict[str, np.ndarray | str] | None]) -> dict[str, Any]:
    """Builder outputs stacked across the batch: tensors [B, ...] (zeros in dropped rows), strings as lists."""
    template = next((r for r in rows if r is not None), None)
    if template is None:
        return {}
    out: dict[str, Any] = {}
    for key, first in template.items():
        if isinstance(first, str):
            out[key] = [r[key] if r is not None else "" for r in rows]
            continue
        if all(r is not None for r in rows):
            out[key] = torch.from_numpy(np.stack([r[key] for r in rows if r is not None]))
        else:
            blank = np.zeros_like(first)
            out[key] = torch.from_numpy(np.stack([r[key] if r is not None else blank for r in rows]))
    return out


class SampleBatch(Sequence[dict[str, Any] | None]):
    """The samples of one batch, stored as batch-level tensors; a sample (a dict of views) is made on access.

    ``data`` maps each key to a ``[B, ...]`` tensor, a NumPy array of per-sample scalars
    (``index``, ``cache_hits``, ``frames_decoded``; Python ints in a sample) or a list;
    ``kept[b]`` is False for a dropped sample (None in the sequence).
    :func:`tsfreq.training.data.datasets.collate` turns the whole batch into the DataLoader's
    batch dict without building the samples; any other collate function sees a sequence
    of sample dicts.
    """

    def __init__(self, data: dict[str, Any], kept: np.ndarray) -> None:
        self.data = data
        self.kept = kept

    def __len__(self) -> int:
        return len(self.kept)

    @overload
    def __getitem__(self, index: int) -> dict[str, Any] | None: ...

    @overload
    def __getitem__(self, index: slice) -> list[dict[str, Any] | None]: ...

    def __getitem__(self, index: int | slice) -> dict[str, Any] | list[dict[str, Any] | None] | None:
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample {index} out of range for a batch of {len(self)}")
        if not self.kept[index]:
            return None
        sample: dict[str, Any] = {}
        for key, value in self.data.items():
            if value is None:
                continue
            item = value[index]
            sample[key] = item.item() if isinstance(value, np.ndarray) else item
        return sample

    def collated(self) -> dict[str, Any]:
        """The batch dict of the kept samples (tensors [K, ...], lists), plus ``dropped``."""
        kept_rows = np.flatnonzero(self.kept)
        dropped = len(self) - len(kept_rows)
        if len(kept_rows) == 0:
            return {"sample_id": [], "dropped": dropped}
        every = dropped == 0
        index = torch.from_numpy(kept_rows)
        out: dict[str, Any] = {}
        for key, value in self.data.items():
            if value is None:
                continue
            if isinstance(value, np.ndarray):
                out[key] = torch.from_numpy(value if every else value[kept_rows])
            elif isinstance(value, torch.Tensor):
                out[key] = value if every else value.index_select(0, index)
            elif value and isinstance(value[0], torch.Tensor):  # per-sample image buffers of mixed layouts
                shapes = sorted({tuple(value[i].shape) for i in kept_rows})
                if len(shapes) > 1:
                    ids = [self.data["sample_id"][i] for i in kept_rows]
                    raise InputError(f"cannot batch {key!r}: samples {ids[0]} ... {ids[-1]} have image tensors of "
                                     f"shapes {shapes}; give the dataset an ImageSpec whose size does not depend on "
                                     "the camera, or use batch_size=1")
                out[key] = torch.stack([value[i] for i in kept_rows])
            else:
                out[key] = list(value) if every else [value[i] for i in kept_rows]
        out["dropped"] = dropped
        return out
