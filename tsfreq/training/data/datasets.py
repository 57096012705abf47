"""torch Datasets over one manifest partition: only the sampled frames, in each contract's shape.

Two access patterns, one sample format (see :mod:`tsfreq.training.data.samples`):

* :class:`ManifestDataset`, map-style: the partition is flattened into memory once
  (O(anchors)); use it with :meth:`ManifestDataset.sampler` for a globally shuffled,
  rank-sharded, resumable epoch.
* :class:`IterableManifestDataset`, streaming: reads the rank's share of the rows one row
  group at a time, in file order, through a shuffle buffer (O(buffer + row group)); it
  shards by rank and by DataLoader worker itself.

Both decode a batch of anchors at once into one buffer per image key (shared memory in a
worker), so pass ``collate_fn=collate`` to the DataLoader: it hands those buffers on
without copying, drops the None of a dropped sample, and reports the count in
``batch["dropped"]``. Errors: ``on_error="raise"`` (default) raises
:class:`~tsfreq.training.data.frames.FrameReadError` naming the uri and the sample id;
``on_error="drop"`` logs it, counts it and leaves the sample out of its batch.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info
from torch.utils.data._utils.collate import default_collate

from tsfreq.manifests.roots import RootsLike
from tsfreq.storage import RemoteFrameSource, is_url, location, readable_partition
from tsfreq.training.data.anchors import Anchor, AnchorTable, open_partition, resolve_root
from tsfreq.training.data.buffers import DEFAULT_MAX_SLOTS
from tsfreq.training.data.cache import DEFAULT_CACHE_BYTES, FrameCache
from tsfreq.training.data.frames import FrameLoader, ImageSpec, JpegDecoder
from tsfreq.training.data.samples import IMAGE_SPECS, SampleAssembler, SampleBatch, make_builder
from tsfreq.training.data.sharding import (
    ShardedSampler,
    rank_and_world,
    shard_range,
    shuffle_buffer,
    worker_owns_batch,
)


def cache_for(contract_offsets: Sequence[float], recon: float | None, cache_bytes: int | str) -> FrameCache | None:
    """The frame cache a contract benefits from.

    ``"auto"``: a cache only for contracts that read frames at several times (anchors of a
    single-frame contract never share a frame: two grid points on one native frame are a
    ``duplicate_snap`` drop), so E2EDriver pays no copy into a cache it would never hit.
    """
    if cache_bytes == "auto":
        cache_bytes = DEFAULT_CACHE_BYTES if len(contract_offsets) > 1 or recon is not None else 0
    if not isinstance(cache_bytes, int) or cache_bytes < 0:
        raise ValueError(f"cache_bytes must be 'auto' or a non-negative int, got {cache_bytes!r}")
    return FrameCache(cache_bytes) if cache_bytes > 0 else None


class _PartitionSamples:
    """What both datasets share: the partition, its contract's builder and the frame loader."""

    def __init__(self, partition: Path | str, root: RootsLike, spec: ImageSpec | None, image_dtype: str,
                 on_error: str, cache_bytes: int | str, decoder: str, builder: str | None,
                 reuse_buffers: int, verify: bool = True) -> None:
        # a URL partition is read from its cached copy (checked against the sidecar's sha256)
        self.partition = open_partition(readable_partition(partition), verify)
        self.root = resolve_root(self.partition, root)
        contract = self.partition.contract
        self.builder = make_builder(contract, builder)
        self.spec = spec or IMAGE_SPECS[self.builder.name]
        cache = cache_for(contract.context_offsets_s, contract.recon_offset_s, cache_bytes)
        self.loader = FrameLoader(self.root, JpegDecoder(decoder), cache)
        if is_url(self.root):  # a root in object storage: one ranged request per JPEG
            self.loader.source = RemoteFrameSource(str(location(self.root)))  # type: ignore[assignment]
        self.assembler = SampleAssembler(self.builder, self.spec, self.loader, image_dtype, on_error, reuse_buffers)

    def __repr__(self) -> str:
        where = self.partition.key.path if self.partition.key is not None else str(self.partition.manifest.parent)
        return (f"{type(self).__name__}({where!r}, contract={self.partition.contract.name!r}, "
                f"builder={self.builder.name!r}, len={len(self)})")  # type: ignore[arg-type]

    def stats(self) -> dict[str, Any]:
        """Counts of this process (a DataLoader worker has its own; batches carry per-sample counts)."""
        cache = self.loader.cache
        return {
            "frames_decoded": self.loader.decoded,
            "bytes_read": self.loader.source.bytes_read,
            "dropped": self.assembler.dropped,
            "drop_log": list(self.assembler.drop_log[-20:]),
            "cache": cache.stats() if cache is not None else None,
            "decoder": self.loader.decoder.backend,
            "buffers": self.assembler.pool.stats(),
        }


class ManifestDataset(Dataset[dict[str, Any] | None], _PartitionSamples):
    """Map-style samples of one manifest partition (see the module docstring).

    ``partition``: the partition folder (or its manifest.parquet); ``root``: the dataset
    root the uris are relative to, a directory or ``{dataset: directory}`` (default: the
    root recorded by the build, or the bundled sample it was built from). ``spec`` overrides the contract's :data:`~tsfreq.training.data.samples.IMAGE_SPECS`
    entry; ``image_dtype`` is "float32" (normalised on the CPU) or "uint8" (normalise on
    the GPU); ``cache_bytes`` is "auto", 0 or a size; ``decoder`` is "auto",
    "simplejpeg" or "opencv"; ``builder`` names the family of a user-defined contract;
    ``reuse_buffers`` is how many batch buffers each process recycles (0: none; a buffer
    is written again only once no batch in it is alive anywhere, see
    :mod:`tsfreq.training.data.buffers`); ``verify`` (default True) refuses a manifest.parquet
    whose sha256 differs from its sidecar's (hashed once per file and process).
    """

    def __init__(self, partition: Path | str, root: RootsLike = None, *, spec: ImageSpec | None = None,
                 image_dtype: str = "float32", on_error: str = "raise", cache_bytes: int | str = "auto",
                 decoder: str = "auto", builder: str | None = None, reuse_buffers: int = DEFAULT_MAX_SLOTS,
                 verify: bool = True) -> None:
        _PartitionSamples.__init__(self, partition, root, spec, image_dtype, on_error, cache_bytes, decoder, builder,
                                   reuse_buffers, verify)
        self.table = AnchorTable(self.partition.read())

    def __len__(self) -> int:
        return len(self.table)

    def anchor(self, index: int) -> Anchor:
        if not 0 <= index < len(self.table):
            raise IndexError(f"index {index} out of range for {len(self.table)} anchors")
        return self.table.anchor(index)

    def __getitem__(self, index: int) -> dict[str, Any] | None:
        return self.assembler.build([self.anchor(int(index))])[0]

    def __getitems__(self, indices: Sequence[int]) -> SampleBatch:
        """A whole batch at once (the DataLoader calls this), decoded into shared per-key buffers."""
        return self.assembler.build([self.anchor(int(i)) for i in indices])

    def sampler(self, rank: int | None = None, world_size: int | None = None, seed: int = 0,
                shuffle: bool = True) -> ShardedSampler:
        """A :class:`ShardedSampler` over this partition for ``rank`` of ``world_size``."""
        return ShardedSampler(len(self), rank, world_size, seed, shuffle)


class IterableManifestDataset(IterableDataset[dict[str, Any] | None], _PartitionSamples):
    """Streaming samples of one partition, sharded by rank and DataLoader worker.

    The rank reads its contiguous share of the rows (row groups in file order) through a
    shuffle buffer seeded by (seed, epoch, rank), and groups the result into batches of
    ``batch_size``; worker ``w`` of ``W`` decodes batches ``w, w + W, ...``. Pass the same
    ``batch_size`` to the DataLoader: it then returns the rank's batches in stream order,
    the same for any number of workers, and every anchor exactly once per epoch across
    ranks and workers. :meth:`set_epoch` (before creating the iterator; workers copy the
    dataset, so not with ``persistent_workers``) selects the epoch and the step to resume at.
    """

    def __init__(self, partition: Path | str, root: RootsLike = None, *, batch_size: int = 1,
                 shuffle_buffer: int = 256, seed: int = 0, rank: int | None = None,
                 world_size: int | None = None, spec: ImageSpec | None = None, image_dtype: str = "float32",
                 on_error: str = "raise", cache_bytes: int | str = "auto", decoder: str = "auto",
                 builder: str | None = None, reuse_buffers: int = DEFAULT_MAX_SLOTS, verify: bool = True) -> None:
        _PartitionSamples.__init__(self, partition, root, spec, image_dtype, on_error, cache_bytes, decoder, builder,
                                   reuse_buffers, verify)
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        self.batch_size = batch_size
        self.buffer_size = shuffle_buffer
        self.seed = seed
        self.rank, self.world_size = rank_and_world(rank, world_size)
        self.epoch = 0
        self.start_step = 0

    def set_epoch(self, epoch: int, start_step: int = 0) -> None:
        """Iterate ``epoch`` next, starting after the rank's first ``start_step`` batches."""
        if start_step < 0:
            raise ValueError("start_step must be >= 0")
        self.epoch = epoch
        self.start_step = start_step

    def __len__(self) -> int:
        start, stop = shard_range(self.partition.num_rows, self.world_size, self.rank)
        return max(0, stop - start - self.start_step * self.batch_size)

    def _rows(self) -> Iterator[tuple[AnchorTable, int]]:
        """The rank's rows in file order, as (row-group table, row) pairs; groups outside the share are not read."""
        start, stop = shard_range(self.partition.num_rows, self.world_size, self.rank)
        first = 0
        for group, rows in enumerate(self.partition.row_group_rows):
            lo, hi = max(start, first), min(stop, first + rows)
            if lo < hi:
                table = AnchorTable(self.partition.read_row_group(group), first)
                for i in range(lo - first, hi - first):
                    yield table, i
            first += rows

    def stream(self) -> Iterator[tuple[AnchorTable, int]]:
        """The rank's rows in this epoch's order (the shuffle buffer applied); no decoding."""
        seed = np.random.SeedSequence([int(self.seed), int(self.epoch), int(self.rank)])
        return shuffle_buffer(self._rows(), self.buffer_size, np.random.default_rng(seed))

    def __iter__(self) -> Iterator[dict[str, Any] | None]:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        pending: list[tuple[AnchorTable, int]] = []
        batch = 0
        for item in self.stream():
            pending.append(item)
            if len(pending) == self.batch_size:
                if worker_owns_batch(batch, self.start_step, worker, workers):
                    yield from self.assembler.build([t.anchor(i) for t, i in pending])
                pending = []
                batch += 1
        if pending and worker_owns_batch(batch, self.start_step, worker, workers):
            yield from self.assembler.build([t.anchor(i) for t, i in pending])


# --------------------------------------------------------------------------- collation


def _batch_view(tensors: list[torch.Tensor]) -> torch.Tensor | None:
    """The ``[B, ...]`` tensor the samples' tensors are consecutive slices of, if they are."""
    first = tensors[0]
    ptr = first.untyped_storage().data_ptr()
    step = first.numel()
    for i, t in enumerate(tensors):
        if (t.untyped_storage().data_ptr() != ptr or t.storage_offset() != first.storage_offset() + i * step
                or t.shape != first.shape or t.stride() != first.stride() or t.dtype != first.dtype):
            return None
    if sorted(first.stride()) != sorted(_dense_strides(first)):
        return None
    return torch.empty(0, dtype=first.dtype).set_(first.untyped_storage(), first.storage_offset(),
                                                   (len(tensors), *first.shape), (step, *first.stride()))


def _dense_strides(t: torch.Tensor) -> list[int]:
    """Strides of ``t``'s dims if it densely fills ``numel`` elements in some dim order."""
    order = sorted(range(t.dim()), key=lambda d: t.stride(d))
    strides, acc = [0] * t.dim(), 1
    for d in order:
        strides[d] = acc
        acc *= t.shape[d]
    return strides


def collate(samples: Sequence[dict[str, Any] | None]) -> dict[str, Any]:
    """Batch samples from the tsfreq datasets (pass as ``collate_fn``).

    A :class:`~tsfreq.training.data.samples.SampleBatch` (what ``__getitems__`` returns) becomes
    the batch dict directly, with no per-sample tensors. For a list of samples (the
    streaming dataset's), tensors that are already consecutive slices of one batch tensor
    are returned as that tensor (no copy), other tensors are stacked, everything else goes
    through torch's default collation. Either way dropped samples (None) are left out and
    counted in ``batch["dropped"]``; a batch whose samples were all dropped is
    ``{"sample_id": [], "dropped": n}``.
    """
    if isinstance(samples, SampleBatch):  # a whole batch from __getitems__: no per-sample tensors at all
        return samples.collated()
    kept = [s for s in samples if s is not None]
    dropped = len(samples) - len(kept)
    if not kept:
        return {"sample_id": [], "dropped": dropped}
    batch: dict[str, Any] = {}
    rest: dict[str, list[Any]] = {}
    for key in kept[0]:
        values = [s[key] for s in kept]
        if isinstance(values[0], torch.Tensor):
            view = _batch_view(values)
            if view is not None:
                batch[key] = view
                continue
        rest[key] = values
    for key, values in rest.items():
        if isinstance(values[0], torch.Tensor):  # private memory: small ones travel by value
            batch[key] = torch.stack(values)
        else:
            batch[key] = default_collate(values)
    batch["dropped"] = dropped
    return {key: batch[key] for key in [*kept[0].keys(), "dropped"]}
