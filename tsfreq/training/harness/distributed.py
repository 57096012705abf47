"""Data-parallel training under ``torchrun``: launch detection, the process group, per-rank shares of each batch.

Owns: :class:`DistContext`, :func:`launched`, :func:`init_from_env`, :func:`active`,
:func:`finish`, :func:`per_rank_batch`, :func:`batch_share`, :class:`GlobalBatchShards`,
:func:`shard_batches`, :data:`PAD_KEY` and the small collectives the harness needs
(:func:`all_reduce_sum`, :func:`broadcast`, :func:`barrier`).

What a distributed run means here: the same run as on one process. ``protocol.batch_size``
stays the *global* micro-batch; each of the ``W`` ranks takes its contiguous share of every
global batch (:func:`batch_share`, sizes differing by at most one), so the samples of every
optimizer update, the number of updates, the learning-rate schedule and the seeds are
those of the single-process run. The epoch order is the same pure function of
(seed, epoch) (:func:`tsfreq.training.data.sharding.epoch_order`) on every rank, and each anchor
is loaded by exactly one rank per epoch. (The epoch-contiguous
:class:`~tsfreq.training.data.sharding.ShardedSampler` would give each rank the same number of
anchors but other update compositions, hence other results than one process.)

A rank whose share of a batch is empty (the last batch of an epoch holding fewer samples
than there are ranks) still takes part in the collective backward: it gets one sample of
that batch marked with :data:`PAD_KEY`, which the loop weights by zero.

Backends: gloo on the CPU, nccl on CUDA (``cuda:LOCAL_RANK``).
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import Sampler

from tsfreq.errors import OptionError
from tsfreq.training.data.sharding import epoch_order, shard_range

PAD_KEY = "ddp_pad"
"""A batch carrying ``PAD_KEY: True`` holds padding only: it runs forward/backward with weight zero."""

LAUNCH_VARS = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
"""What torchrun (and torch.distributed.launch / SLURM wrappers that mimic it) set for every worker."""

TIMEOUT = datetime.timedelta(minutes=60)
"""Collective timeout: rank 0 evaluates alone while the others wait at a barrier."""


@dataclass(frozen=True)
class DistContext:
    """This process's place in the process group."""

    rank: int
    world_size: int
    local_rank: int
    backend: str
    owns_group: bool = False  # this module initialised the group (and destroys it in :func:`finish`)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def note(self) -> str:
        return f"DDP over {self.world_size} ranks ({self.backend}): global batches split per rank, float sums " \
               "reordered (metrics equal one process within float tolerance)"


def launched(env: dict[str, str] | None = None) -> bool:
    """Whether this process was started by a distributed launcher with more than one process."""
    env = dict(os.environ) if env is None else env
    if not all(k in env for k in ("WORLD_SIZE", "RANK", "MASTER_ADDR")):
        return False
    try:
        return int(env["WORLD_SIZE"]) > 1
    except ValueError:
        raise OptionError(f"WORLD_SIZE={env['WORLD_SIZE']!r} is not an integer") from None


def _rank_device(device: torch.device, local_rank: int) -> torch.device:
    if device.type != "cuda":
        return device
    if local_rank >= torch.cuda.device_count():
        raise OptionError(f"LOCAL_RANK {local_rank} but only {torch.cuda.device_count()} CUDA device(s) visible")
    torch.cuda.set_device(local_rank)
    return torch.device("cuda", local_rank)


def active() -> DistContext | None:
    """The context of an initialised process group of more than one rank, else None."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() < 2:
        return None
    return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")),
                       str(dist.get_backend()))


def init_from_env(device: torch.device) -> tuple[DistContext | None, torch.device]:
    """Under a distributed launch, join the process group; returns (context or None, this rank's device).

    ``device`` is the configured one: a CUDA device becomes ``cuda:LOCAL_RANK`` (nccl), the
    CPU stays the CPU (gloo). A group someone else initialised is used as it is.
    """
    ctx = active()
    if ctx is not None:
        return ctx, _rank_device(device, ctx.local_rank)
    if not launched():
        return None, device
    if not dist.is_available():
        raise OptionError("a distributed launch (WORLD_SIZE > 1) but this torch build has no torch.distributed")
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    rank_device = _rank_device(device, local_rank)
    backend = "nccl" if rank_device.type == "cuda" else "gloo"
    kwargs: dict[str, Any] = {"backend": backend, "timeout": TIMEOUT}
    if rank_device.type == "cuda":
        kwargs["device_id"] = rank_device
    dist.init_process_group(**kwargs)
    ctx = DistContext(dist.get_rank(), dist.get_world_size(), local_rank, backend, owns_group=True)
    return ctx, rank_device


def finish(ctx: DistContext | None, ok: bool = True) -> None:
    """Every rank waits for the others (when ``ok``), then the group this module opened is closed."""
    if ctx is None:
        return
    if ok:
        dist.barrier()
    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def per_rank_batch(batch_size: int, world_size: int, what: str = "protocol.batch_size") -> int:
    """``batch_size / world_size``; refused unless it divides (the global batch must mean the same)."""
    if batch_size % world_size:
        raise OptionError(f"{what} = {batch_size} is the global batch and must be divisible by the "
                          f"{world_size} ranks (each rank takes batch_size / world_size samples)")
    return batch_size // world_size


def batch_share(size: int, world_size: int, rank: int) -> tuple[int, int]:
    """[start, stop) of ``rank``'s share of a global batch of ``size`` samples."""
    return shard_range(size, world_size, rank)


# --------------------------------------------------------------------------- collectives


def _tensor_device(ctx: DistContext) -> torch.device:
    return torch.device("cuda", torch.cuda.current_device()) if ctx.backend == "nccl" else torch.device("cpu")


def all_reduce_sum(values: list[float], ctx: DistContext) -> list[float]:
    """Element-wise sums over the ranks (float64)."""
    t = torch.tensor(values, dtype=torch.float64, device=_tensor_device(ctx))
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return [float(v) for v in t.cpu().tolist()]


def broadcast(value: Any, ctx: DistContext, src: int = 0) -> Any:
    """``value`` of rank ``src`` on every rank (any picklable object)."""
    box = [value if ctx.rank == src else None]
    dist.broadcast_object_list(box, src=src, device=_tensor_device(ctx))
    return box[0]


def barrier(ctx: DistContext | None) -> None:
    if ctx is not None:
        dist.barrier()


# --------------------------------------------------------------------------- sharding


class GlobalBatchShards(Sampler[list[int]]):
    """For a map-style dataset: this rank's share of every global batch of the (seed, epoch) order.

    Pass as ``batch_sampler``. Yields one index list per global batch (never empty: an
    empty share becomes the batch's first index, reported in :attr:`padded`), so every rank
    yields the same number of batches and every anchor is loaded by exactly one rank.
    """

    def __init__(self, num_samples: int, batch_size: int, rank: int, world_size: int, seed: int, epoch: int,
                 shuffle: bool = True) -> None:
        order = epoch_order(num_samples, seed, epoch, shuffle)
        self.batches: list[list[int]] = []
        self.padded: list[bool] = []
        for start in range(0, num_samples, batch_size):
            chunk = order[start:start + batch_size]
            lo, hi = batch_share(len(chunk), world_size, rank)
            share = chunk[lo:hi] if hi > lo else chunk[:1]
            self.batches.append([int(i) for i in share])
            self.padded.append(hi <= lo)

    def __iter__(self) -> Iterator[list[int]]:
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


def mark_padding(batches: Iterable[dict[str, Any]], padded: list[bool]) -> Iterator[dict[str, Any]]:
    """``batches`` with :data:`PAD_KEY` set on those ``padded`` flags (same order, same count)."""
    for batch, pad in zip(batches, padded, strict=True):
        if pad:
            batch = {**batch, PAD_KEY: True}
        yield batch


def _rows_of(batch: dict[str, Any]) -> int:
    future = batch.get("future")
    if isinstance(future, torch.Tensor):
        return int(future.shape[0])
    return len(batch.get("sample_id", []))


def slice_batch(batch: dict[str, Any], start: int, stop: int) -> dict[str, Any]:
    """Rows [start, stop) of a collated batch: tensors, arrays and lists with the batch's length are sliced."""
    n = _rows_of(batch)
    out: dict[str, Any] = {}
    for key, value in batch.items():
        rows = (value.shape[0] if value.ndim else None) if isinstance(value, (torch.Tensor, np.ndarray)) else (
            len(value) if isinstance(value, (list, tuple)) else None)
        if rows == n:
            out[key] = value[start:stop]
        else:
            out[key] = value
    return out


def shard_batches(batches: Iterable[dict[str, Any]], ctx: DistContext) -> Iterator[dict[str, Any]]:
    """This rank's share of each global batch of ``batches``, for run data that cannot shard by itself.

    Correct (the same update compositions) but every rank loads every batch; data with a
    ``train_batches(..., rank=, world_size=)`` (``shards_batches = True``) loads only its share.
    """
    for batch in batches:
        n = _rows_of(batch)
        lo, hi = batch_share(n, ctx.world_size, ctx.rank)
        if hi > lo or n == 0:
            yield slice_batch(batch, lo, hi)
        else:
            yield {**slice_batch(batch, 0, 1), PAD_KEY: True}
