"""JPEG frames: read only the bytes an anchor needs, decode at the smallest size that serves.

Sources: a CAMERA struct names either a whole JPEG file under the dataset root (PAVE,
nuScenes) or a byte range inside a TFRecord shard (Waymo). Byte ranges are read with one
``os.pread`` on a file descriptor kept open per process, so no record is ever parsed or
read whole, and the reads are safe to issue from many DataLoader workers at once.

Decoding: libjpeg-turbo through ``simplejpeg`` where installed (the fastest well-kept
decoder measured on real Waymo camera JPEGs), else OpenCV's ``imdecode``. Both can decode
in the DCT domain at 1/2, 1/4 or 1/8 of the native size, which costs about half of a
full decode followed by a resize; :class:`CameraGeometry` picks the largest such
reduction that still leaves at least the target size, and only the remainder is resized.

Normalisation is the caller's choice: float32 on the CPU, or uint8 handed to the GPU and
normalised there with :func:`normalize_images` (a full-size float conversion costs more
CPU time than the decode itself).
"""

from __future__ import annotations

import contextlib
import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from tsfreq.errors import InputError
from tsfreq.jpeg import jpeg_size
from tsfreq.paths import Confinement, open_regular
from tsfreq.training.data.anchors import CameraRef
from tsfreq.training.data.cache import FrameCache

if TYPE_CHECKING:
    import torch

try:  # optional: libjpeg-turbo bindings, the fastest decoder where installed
    import simplejpeg
except ImportError:  # pragma: no cover - exercised where simplejpeg is absent
    simplejpeg = None

IMAGENET_MEAN = (123.675, 116.28, 103.53)
"""ImageNet mean in 0..255 units (E2EDriver's [0, 1] scaling then mean/std, folded into one step)."""
IMAGENET_STD = (58.395, 57.12, 57.375)
CLIP_MEAN = (122.7709383, 116.7460125, 104.09373615)
"""The CLIP image mean/std that Qwen2.5-VL's processor uses, in 0..255 units."""
CLIP_STD = (68.5005327, 66.6321579, 70.32316305)

REDUCTIONS = (8, 4, 2, 1)
"""DCT-domain scale denominators both decoders support, largest first."""

_INTERPOLATION = {
    "bicubic": cv2.INTER_CUBIC,
    "bilinear": cv2.INTER_LINEAR,
    "area": cv2.INTER_AREA,
    "nearest": cv2.INTER_NEAREST,
}
_CV2_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                8: cv2.IMREAD_REDUCED_COLOR_8}


class FrameReadError(InputError):
    """An image could not be read or decoded; the message names the uri and the sample."""


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class ImageSpec:
    """How a contract wants its camera images: size, padding and normalisation.

    The size is per camera: ``ceil(side * scale)`` of the (cropped) native image, or, with
    ``max_pixels``, about that many pixels at the native aspect ratio; either way each side
    is then rounded to a multiple of ``multiple``. Cameras of one sample are padded
    (bottom/right, which leaves intrinsics unchanged) to a common canvas whose sides are
    multiples of ``size_divisor``. ``mean``/``std`` are in 0..255 units.
    """

    scale: float = 1.0
    max_pixels: int | None = None
    multiple: int = 1
    size_divisor: int = 1
    crop: tuple[int, int, int, int] | None = None  # (left, top, width, height), native pixels
    interpolation: str = "bicubic"
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    reduced_decode: bool = True

    def __post_init__(self) -> None:
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise ValueError(f"ImageSpec.scale must be positive, got {self.scale}")
        if self.interpolation not in _INTERPOLATION:
            raise ValueError(f"ImageSpec.interpolation must be one of {sorted(_INTERPOLATION)}")
        if self.multiple < 1 or self.size_divisor < 1:
            raise ValueError("ImageSpec.multiple and size_divisor must be at least 1")

    def geometry(self, width: int, height: int) -> CameraGeometry:
        """Crop box and target size for a native ``width`` x ``height`` image."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size {width}x{height} is not positive")
        x0, y0, cw, ch = self.crop if self.crop is not None else (0, 0, width, height)
        if x0 < 0 or y0 < 0 or cw <= 0 or ch <= 0 or x0 + cw > width or y0 + ch > height:
            raise ValueError(f"crop {self.crop} does not fit a {width}x{height} image")
        if self.max_pixels is not None:
            s = math.sqrt(self.max_pixels / (cw * ch))
            tw, th = cw * s, ch * s
            m = self.multiple
            size = (max(m, round(tw / m) * m), max(m, round(th / m) * m))
        else:
            tw_i, th_i = math.ceil(cw * self.scale - 1e-9), math.ceil(ch * self.scale - 1e-9)
            m = self.multiple
            size = (max(m, math.ceil(tw_i / m) * m), max(m, math.ceil(th_i / m) * m)) if m > 1 else (tw_i, th_i)
        return CameraGeometry((width, height), (x0, y0, cw, ch), size, self.reduced_decode, self.interpolation)

    def canvas(self, sizes: list[tuple[int, int]]) -> tuple[int, int]:
        """(width, height) that holds every size in ``sizes``, rounded up to ``size_divisor``."""
        d = self.size_divisor
        w = max(s[0] for s in sizes)
        h = max(s[1] for s in sizes)
        return (math.ceil(w / d) * d, math.ceil(h / d) * d)


@dataclass(frozen=True)
class CameraGeometry:
    """Native size, crop box and target size of one camera image, and what follows from them.

    Pixel convention: integer coordinates are pixel centres (OpenCV, Waymo, nuScenes).
    A native pixel coordinate ``u`` maps to ``(u + 0.5 - x0) * sx - 0.5`` in the output,
    with ``sx = target_width / crop_width``; DCT-domain reduction and OpenCV's resize both
    follow this mapping, so :meth:`adjust_intrinsics` is exact for them.
    """

    native: tuple[int, int]
    crop: tuple[int, int, int, int]
    size: tuple[int, int]
    reduced_decode: bool = True
    interpolation: str = "bicubic"

    @property
    def scale_xy(self) -> tuple[float, float]:
        return self.size[0] / self.crop[2], self.size[1] / self.crop[3]

    @property
    def reduction(self) -> int:
        """Largest DCT-domain reduction whose output still covers the target size."""
        if not self.reduced_decode:
            return 1
        x0, y0, cw, ch = self.crop
        tw, th = self.size
        for d in REDUCTIONS:
            if x0 % d == 0 and y0 % d == 0 and math.ceil(cw / d) >= tw and math.ceil(ch / d) >= th:
                return d
        return 1

    @property
    def key(self) -> tuple[Any, ...]:
        """What distinguishes two decodes of the same bytes (for the frame cache)."""
        return (self.crop, self.size, self.reduced_decode, self.interpolation)

    def adjust_intrinsics(self, intrinsic: np.ndarray, calibrated_size: tuple[int, int] | None = None) -> np.ndarray:
        """The 3x3 camera matrix for the output image, from the one for the native image.

        ``calibrated_size`` is the image size ``intrinsic`` refers to, if it differs from
        the native size (the matrix is first rescaled to the native image).
        """
        k = np.array(intrinsic, dtype=np.float64).reshape(3, 3)
        if calibrated_size is not None and tuple(calibrated_size) != tuple(self.native):
            k = _rescale_intrinsics(k, self.native[0] / calibrated_size[0], self.native[1] / calibrated_size[1], 0, 0)
        sx, sy = self.scale_xy
        return _rescale_intrinsics(k, sx, sy, self.crop[0], self.crop[1])


def _rescale_intrinsics(k: np.ndarray, sx: float, sy: float, x0: float, y0: float) -> np.ndarray:
    out = k.copy()
    out[0, 0] = k[0, 0] * sx
    out[0, 1] = k[0, 1] * sx
    out[0, 2] = (k[0, 2] + 0.5 - x0) * sx - 0.5
    out[1, 1] = k[1, 1] * sy
    out[1, 2] = (k[1, 2] + 0.5 - y0) * sy - 0.5
    return out


# --------------------------------------------------------------------------- decoding


class JpegDecoder:
    """RGB uint8 decoding, at full size or reduced in the DCT domain by 2, 4 or 8.

    ``backend``: "simplejpeg" (libjpeg-turbo), "opencv", or "auto" (simplejpeg where
    installed). Errors are ValueError with the decoder's reason; truncated data is an
    error for both backends (simplejpeg in strict mode, OpenCV by the end-of-image marker).
    """

    def __init__(self, backend: str = "auto") -> None:
        if backend == "auto":
            backend = "simplejpeg" if simplejpeg is not None else "opencv"
        if backend not in ("simplejpeg", "opencv"):
            raise ValueError(f"unknown JPEG backend {backend!r} (simplejpeg, opencv or auto)")
        if backend == "simplejpeg" and simplejpeg is None:
            raise ValueError("JPEG backend 'simplejpeg' requested but simplejpeg is not installed")
        self.backend = backend

    def size(self, data: bytes) -> tuple[int, int]:
        """(width, height) of the native image."""
        if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
            raise ValueError("not a JPEG (no start-of-image marker)")
        if self.backend == "simplejpeg":
            try:
                height, width, _, _ = simplejpeg.decode_jpeg_header(data)
            except ValueError as exc:
                raise ValueError(f"corrupt JPEG header ({exc})") from None
            return int(width), int(height)
        return jpeg_size(data)

    def decode(self, data: bytes, reduction: int = 1, native: tuple[int, int] | None = None,
               out: np.ndarray | None = None) -> np.ndarray:
        """Decode ``data`` at 1/``reduction`` of its size, into ``out`` when given (a C-contiguous array).

        ``native`` is the (width, height) already read from the header, if known.
        """
        width, height = native if native is not None else self.size(data)
        shape = (math.ceil(height / reduction), math.ceil(width / reduction), 3)
        if out is not None and (out.shape != shape or out.dtype != np.uint8 or not out.flags.c_contiguous):
            raise ValueError(f"output buffer {out.shape} does not match the decoded size {shape}")
        if self.backend == "simplejpeg":
            kwargs: dict[str, Any] = {"colorspace": "RGB", "strict": True}
            if reduction > 1:
                kwargs.update(min_width=shape[1], min_height=shape[0])
            if out is not None:
                kwargs["buffer"] = out
            try:
                image = simplejpeg.decode_jpeg(data, **kwargs)
            except ValueError as exc:
                raise ValueError(f"cannot decode JPEG ({exc})") from None
            if image.shape != shape:
                raise ValueError(f"decoded {image.shape} instead of {shape}")
            return out if out is not None else image
        if bytes(data[-2:]) != b"\xff\xd9":
            raise ValueError("truncated JPEG (no end-of-image marker)")
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), _CV2_REDUCED[reduction])
        if bgr is None:
            raise ValueError("cannot decode JPEG (OpenCV imdecode failed)")
        if bgr.shape != shape:
            raise ValueError(f"decoded {bgr.shape} instead of {shape}")
        if out is not None:
            cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out)
            return out
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# --------------------------------------------------------------------------- sources


class FrameSource:
    """JPEG bytes for a CAMERA struct: a whole file under ``root``, or a byte range read with ``os.pread``.

    File descriptors of byte-range shards stay open (at most ``max_open``, least recently
    used closed first) and belong to the process that opened them: after a fork, a worker
    opens its own, and a pickled source (spawned workers) carries none.
    """

    def __init__(self, root: Path | str, max_open: int = 64, follow_symlinks: bool = False) -> None:
        self.root = Path(root)
        self._root = os.fspath(self.root)
        self.max_open = max_open
        self.follow_symlinks = follow_symlinks
        self._confinement: Confinement | None = None
        self._fds: OrderedDict[str, int] = OrderedDict()
        self._pid = os.getpid()
        self.bytes_read = 0
        self.reads = 0

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_fds"] = OrderedDict()
        return state

    def path(self, uri: str) -> str:
        """``uri`` under the root, resolved: a regular file inside the root after following links.

        Absolute uris, ``..`` components, links out of the root (or any link without
        ``follow_symlinks``) and non-regular files (a FIFO would hang a worker) are refused
        with a ValueError naming the reason. Folders are resolved once per process
        (:class:`tsfreq.paths.Confinement`), so a check costs one ``lstat``.
        """
        if not uri or uri[0] == "/" or (".." in uri and ".." in uri.split("/")):
            raise ValueError(f"uri {uri!r} is not a path inside the dataset root")
        if self._confinement is None:
            self._confinement = Confinement(self.root, self.follow_symlinks)
        try:
            return os.fspath(self._confinement.file(uri))
        except InputError as exc:
            raise ValueError(str(exc)) from None

    def read(self, camera: CameraRef) -> bytes:
        """The JPEG bytes of ``camera``; OSError/ValueError with the reason otherwise."""
        if camera.byte_offset is None:
            data = _read_file(self.path(camera.uri))
        else:
            if camera.byte_length is None or camera.byte_length <= 0 or camera.byte_offset < 0:
                raise ValueError(f"invalid byte range (offset {camera.byte_offset}, length {camera.byte_length})")
            data = os.pread(self._fd(camera.uri), camera.byte_length, camera.byte_offset)
            if len(data) != camera.byte_length:
                raise ValueError(f"short read: {len(data)} of {camera.byte_length} bytes at offset "
                                 f"{camera.byte_offset} (file too short for the range)")
        self.bytes_read += len(data)
        self.reads += 1
        return data

    def _fd(self, uri: str) -> int:
        if self._pid != os.getpid():  # inherited through fork: those descriptors are the parent's
            self._fds = OrderedDict()
            self._pid = os.getpid()
        fd = self._fds.get(uri)
        if fd is not None:
            self._fds.move_to_end(uri)
            return fd
        fd = open_regular(self.path(uri))
        self._fds[uri] = fd
        while len(self._fds) > self.max_open:
            _, old = self._fds.popitem(last=False)
            os.close(old)
        return fd

    def close(self) -> None:
        if self._pid == os.getpid():
            for fd in self._fds.values():
                os.close(fd)
        self._fds = OrderedDict()

    def __del__(self) -> None:
        with contextlib.suppress(OSError, AttributeError):
            self.close()


# --------------------------------------------------------------------------- loading


class FrameLoader:
    """Read, decode, crop and resize one camera image to its :class:`CameraGeometry`.

    With a :class:`FrameCache`, a decoded image is kept (keyed by uri, byte range and
    geometry) so that neighbouring anchors sharing a native frame decode it once; the
    cache owns its arrays and callers get a copy in ``out``. Without one, a decode that
    needs no resize is written straight into ``out`` (no copy at all).
    """

    def __init__(self, root: Path | str, decoder: JpegDecoder | str = "auto", cache: FrameCache | None = None,
                 check_size: bool = True, follow_symlinks: bool = False) -> None:
        self.source = FrameSource(root, follow_symlinks=follow_symlinks)
        self.decoder = decoder if isinstance(decoder, JpegDecoder) else JpegDecoder(decoder)
        self.cache = cache
        self.check_size = check_size
        self.decoded = 0

    def load(self, camera: CameraRef, geometry: CameraGeometry, out: np.ndarray | None = None,
             sample_id: str = "?") -> np.ndarray:
        """The image of ``camera`` as [height, width, 3] uint8 RGB at ``geometry.size``.

        Written into ``out`` when given (a [h, w, 3] uint8 view, rows may be strided).
        Raises :class:`FrameReadError` naming the uri and ``sample_id``.
        """
        key = None
        if self.cache is not None:
            key = (camera.uri, camera.byte_offset, camera.byte_length, geometry.key)
            cached = self.cache.get(key)
            if cached is not None:
                if out is None:
                    return cached
                np.copyto(out, cached)
                return out
        try:
            image = self._decode(camera, geometry, None if key is not None else out)
        except (OSError, ValueError) as exc:
            where = camera.uri if camera.byte_offset is None else \
                f"{camera.uri} [bytes {camera.byte_offset}+{camera.byte_length}]"
            raise FrameReadError(f"{where}: {_reason(exc)} (sample {sample_id}, camera {camera.name})") from exc
        self.decoded += 1
        if key is not None and self.cache is not None:
            image.flags.writeable = False
            self.cache.put(key, image)
            if out is not None:
                np.copyto(out, image)
                return out
        return image

    def _decode(self, camera: CameraRef, geometry: CameraGeometry, out: np.ndarray | None) -> np.ndarray:
        data = self.source.read(camera)
        native = self.decoder.size(data)
        if self.check_size and camera.width > 0 and native != (camera.width, camera.height):
            raise ValueError(f"JPEG is {native[0]}x{native[1]} but the manifest says {camera.width}x{camera.height}")
        if native != geometry.native:
            geometry = CameraGeometry(native, geometry.crop, geometry.size, geometry.reduced_decode,
                                      geometry.interpolation)
        d = geometry.reduction
        x0, y0, cw, ch = geometry.crop
        tw, th = geometry.size
        decoded_size = (math.ceil(native[0] / d), math.ceil(native[1] / d))
        whole = (x0, y0, cw, ch) == (0, 0, native[0], native[1])
        if whole and decoded_size == (tw, th):
            direct = out if out is not None and out.flags.c_contiguous else None
            image = self.decoder.decode(data, d, native, direct)
            if out is not None and direct is None:
                np.copyto(out, image)
                return out
            return image
        image = self.decoder.decode(data, d, native)
        if not whole:
            image = image[y0 // d : math.ceil((y0 + ch) / d), x0 // d : math.ceil((x0 + cw) / d)]
        if image.shape[1] == tw and image.shape[0] == th:
            resized = np.ascontiguousarray(image)
        else:
            resized = cv2.resize(image, (tw, th), interpolation=_INTERPOLATION[geometry.interpolation])
        if out is not None:
            np.copyto(out, resized)
            return out
        return resized


def _read_file(path: str) -> bytes:
    """A whole file with plain system calls (no buffered file object: a fraction of the cost for small files)."""
    fd = open_regular(path)  # O_NONBLOCK, regular files only: a FIFO cannot hang the loader
    try:
        size = os.fstat(fd).st_size
        data = os.read(fd, size)
        if len(data) < size:  # a short read (signal, network file system): finish it
            parts, got = [data], len(data)
            while got < size and (chunk := os.read(fd, size - got)):
                parts.append(chunk)
                got += len(chunk)
            data = b"".join(parts)
        return data
    finally:
        os.close(fd)


def _reason(exc: BaseException) -> str:
    if isinstance(exc, FileNotFoundError):
        return "file not found"
    if isinstance(exc, OSError):
        return exc.strerror or str(exc)
    return str(exc)


# --------------------------------------------------------------------------- normalisation


def normalize_images(images: torch.Tensor, mean: tuple[float, ...] = IMAGENET_MEAN,
                     std: tuple[float, ...] = IMAGENET_STD, image_hw: torch.Tensor | None = None,
                     dtype: torch.dtype | None = None) -> torch.Tensor:
    """Normalise uint8 images ``[..., 3, H, W]`` on whatever device they are on.

    Gives the same values as the datasets' CPU normalisation (``image_dtype="float32"``);
    with ``image_hw`` (``[..., 2]`` valid heights and widths), padding is zeroed after
    normalising, as the CPU path leaves it.
    """
    import torch

    dtype = dtype or torch.float32
    shape = (1,) * (images.dim() - 3) + (3, 1, 1)
    m = torch.tensor(mean, dtype=dtype, device=images.device).view(shape)
    inv = (1.0 / torch.tensor(std, dtype=torch.float64)).to(dtype=dtype, device=images.device).view(shape)
    out = (images.to(dtype) - m) * inv
    if image_hw is not None:
        h, w = images.shape[-2], images.shape[-1]
        rows = torch.arange(h, device=images.device).view(h, 1)
        cols = torch.arange(w, device=images.device).view(1, w)
        hw = image_hw.to(images.device)
        valid = (rows < hw[..., 0, None, None]) & (cols < hw[..., 1, None, None])
        out = out * valid.unsqueeze(-3).to(dtype)
    return out
