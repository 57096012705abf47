"""Training-side consumers of manifests: frames, samples, datasets, sharding, exports.

Only this package imports torch, and only in the modules that need it (samples,
datasets, sharding); frames, cache, anchors and export work without it. Names are
resolved lazily so that ``import tsfreq.training`` itself imports nothing heavy.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ManifestDataset": "tsfreq.training.datasets",
    "IterableManifestDataset": "tsfreq.training.datasets",
    "collate": "tsfreq.training.datasets",
    "ShardedSampler": "tsfreq.training.sharding",
    "epoch_order": "tsfreq.training.sharding",
    "IMAGE_SPECS": "tsfreq.training.samples",
    "ImageSpec": "tsfreq.training.frames",
    "FrameReadError": "tsfreq.training.frames",
    "normalize_images": "tsfreq.training.frames",
    "FrameCache": "tsfreq.training.cache",
    "export_autovla": "tsfreq.training.export",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'tsfreq.training' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
