"""Shim: the import path the README shows; the code is :mod:`tsfreq.training.data.frames`."""

from tsfreq.training.data.frames import FrameReadError, ImageSpec, normalize_images

__all__ = ["FrameReadError", "ImageSpec", "normalize_images"]
