"""The training side of tsfreq: consumers of manifests, in three tiers.

* :mod:`tsfreq.training.data` (bottom): anchors, frames, caches, samples, torch Datasets, sharding;
* :mod:`tsfreq.training.harness`: the model registry, the protocol and config, one run, torchrun,
  evaluation, results, sweeps, reports;
* users of the harness (top): :mod:`tsfreq.training.models` (E2EDriver, BEV-E2EDriver, Tiny-SSR),
  :mod:`tsfreq.training.autovla` (with the AutoVLA export) and :mod:`tsfreq.training.toy`.

A module imports only from its own tier or those below (import-linter enforces it).
The names below are this package's small public face; they are resolved lazily, so
``import tsfreq.training`` itself imports nothing heavy (no torch).
"""

from __future__ import annotations

from tsfreq.lazy import lazy_names

_EXPORTS = {
    "ManifestDataset": "tsfreq.training.data.datasets",
    "IterableManifestDataset": "tsfreq.training.data.datasets",
    "collate": "tsfreq.training.data.datasets",
    "ShardedSampler": "tsfreq.training.data.sharding",
    "epoch_order": "tsfreq.training.data.sharding",
    "IMAGE_SPECS": "tsfreq.training.data.samples",
    "ImageSpec": "tsfreq.training.data.frames",
    "FrameReadError": "tsfreq.training.data.frames",
    "normalize_images": "tsfreq.training.data.frames",
    "FrameCache": "tsfreq.training.data.cache",
    "export_autovla": "tsfreq.training.autovla.export",
}

__all__ = sorted(_EXPORTS)

__getattr__ = lazy_names(__name__, _EXPORTS)
