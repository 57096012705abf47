"""Shim: the import path the README shows; the code is :mod:`tsfreq.training.data.datasets`."""

from tsfreq.training.data.datasets import IterableManifestDataset, ManifestDataset, collate

__all__ = ["IterableManifestDataset", "ManifestDataset", "collate"]
