"""Epoch order, sharding across ranks and DataLoader workers, and resumption.

Why the order is a pure function of (seed, epoch): every rank computes the same
permutation on its own, with no communication and no state to checkpoint, and a resumed
job recomputes exactly the order it was interrupted in. Each rank then takes a
contiguous, balanced slice of it, so across ranks every anchor appears exactly once per
epoch; no sample is duplicated to even the shards out (which a DistributedSampler does),
so rank sizes may differ by one and a DDP trainer should join uneven inputs (or drop the
remainder itself). Memory is O(anchors) for the map-style order and O(buffer) for the
streaming one.

Resumption is by (epoch, step), ``step`` being the batches a rank has already consumed in
that epoch: the remaining order is the same permutation with its first ``step *
batch_size`` entries skipped.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from typing import TypeVar

import numpy as np
import torch.distributed as dist
from torch.utils.data import Sampler

T = TypeVar("T")


def epoch_order(num_samples: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
    """The order of ``range(num_samples)`` in ``epoch``: a permutation drawn from (seed, epoch) alone."""
    if not shuffle:
        return np.arange(num_samples, dtype=np.int64)
    rng = np.random.default_rng([int(seed), int(epoch)])
    return rng.permutation(num_samples).astype(np.int64)


def shard_range(num_items: int, num_shards: int, shard: int) -> tuple[int, int]:
    """[start, stop) of shard ``shard`` when ``num_items`` are split into ``num_shards`` contiguous parts
    whose sizes differ by at most one."""
    if num_shards < 1 or not 0 <= shard < num_shards:
        raise ValueError(f"shard {shard} of {num_shards} does not exist")
    return shard * num_items // num_shards, (shard + 1) * num_items // num_shards


def rank_and_world(rank: int | None = None, world_size: int | None = None) -> tuple[int, int]:
    """Explicit values, else torch.distributed's, else the RANK/WORLD_SIZE environment, else (0, 1)."""
    if rank is None or world_size is None:
        if dist.is_available() and dist.is_initialized():
            rank = dist.get_rank() if rank is None else rank
            world_size = dist.get_world_size() if world_size is None else world_size
        else:
            rank = int(os.environ.get("RANK", "0")) if rank is None else rank
            world_size = int(os.environ.get("WORLD_SIZE", "1")) if world_size is None else world_size
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} is not in a world of {world_size}")
    return rank, world_size


def shuffle_buffer(items: Iterable[T], size: int, rng: np.random.Generator) -> Iterator[T]:
    """Items in a locally shuffled order: each output is drawn at random from the next ``size`` pending.

    Deterministic for a given input order and ``rng`` state; ``size <= 1`` keeps the order.
    """
    if size <= 1:
        yield from items
        return
    buffer: list[T] = []
    for item in items:
        if len(buffer) < size:
            buffer.append(item)
            continue
        j = int(rng.integers(size))
        buffer[j], item = item, buffer[j]
        yield item
    order = rng.permutation(len(buffer))
    for j in order:
        yield buffer[int(j)]


def worker_owns_batch(batch: int, start_step: int, worker: int, num_workers: int) -> bool:
    """Whether DataLoader worker ``worker`` produces batch ``batch`` of its rank's stream.

    Batches are dealt round-robin starting at the first one not yet consumed, the order in
    which a DataLoader collects them from its workers, so the rank's batch sequence does not
    depend on the number of workers.
    """
    return batch >= start_step and (batch - start_step) % num_workers == worker


class ShardedSampler(Sampler[int]):
    """This rank's share of the (seed, epoch) order, resumable at a step (see the module docstring).

    Use with a map-style dataset: ``DataLoader(ds, batch_size=B, sampler=s)``; the
    DataLoader deals the indices to its workers and returns batches in order, so every
    anchor is loaded exactly once per epoch across all ranks and workers. Call
    :meth:`set_epoch` before each epoch.
    """

    def __init__(self, num_samples: int, rank: int | None = None, world_size: int | None = None, seed: int = 0,
                 shuffle: bool = True) -> None:
        self.num_samples = num_samples
        self.rank, self.world_size = rank_and_world(rank, world_size)
        self.seed = seed
        self.shuffle = shuffle
        self.epoch = 0
        self.skip = 0

    def set_epoch(self, epoch: int, start_step: int = 0, batch_size: int = 1) -> None:
        """Iterate ``epoch`` next, skipping the first ``start_step`` batches of ``batch_size`` (to resume)."""
        if start_step < 0 or batch_size < 1:
            raise ValueError("start_step must be >= 0 and batch_size >= 1")
        self.epoch = epoch
        self.skip = start_step * batch_size

    def indices(self) -> np.ndarray:
        """This rank's indices for the current epoch, after the resume skip."""
        start, stop = shard_range(self.num_samples, self.world_size, self.rank)
        return epoch_order(self.num_samples, self.seed, self.epoch, self.shuffle)[start:stop][self.skip :]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices().tolist())

    def __len__(self) -> int:
        start, stop = shard_range(self.num_samples, self.world_size, self.rank)
        return max(0, stop - start - self.skip)
