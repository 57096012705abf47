"""Recycled batch buffers that are written again only once nobody can still see them.

Why: a batch of full-resolution camera images is tens of megabytes, and memory fresh
from the kernel costs a page fault and a page of zeroing per 4 KiB. Inside a DataLoader
worker the buffers are shared memory, which gets no transparent huge pages, and fresh
ones cost as much as decoding the images into them (measured in benchmarks/
bench_datasets.py). Recycling them removes that cost, but a recycled buffer must never be
overwritten while a batch that lives in it is still in use somewhere.

How a buffer is known to be free:

* In the process that owns it: the storage's use count (every tensor or view of it holds
  one) is back to the pool's own references.
* Where a DataLoader worker has sent it to the main process: the tensor reducer of
  :mod:`multiprocessing`'s ForkingPickler is wrapped (in the processes that use a pool) so
  that pickling any tensor of a pooled storage marks the buffer as lent, under a
  generation number. The main process rebuilds such tensors through
  :func:`_receive_leased`, which keeps a weak reference to the rebuilt storage; whenever a
  further lent tensor arrives it writes the generation of every storage that has since
  died into a small shared array of the worker, and only then may the worker reuse the
  buffer. A buffer that left its process by any other path (its tensors copied, or
  pickled before the wrapper was installed) is never reused: the pool forgets it.
* The main process forwarding a lent tensor to yet another process pins the buffer: the
  third process's references are invisible to the main process, so it writes the negated
  generation instead, and the owner drops the buffer from its pool (the memory lives on
  while anyone holds it). An in-process buffer pickled for another process is dropped
  from its pool the same way.

When no buffer is free the pool allocates a new one (up to ``max_slots`` buffers and
``max_bytes`` in all per process, then unpooled ones), so recycling never blocks and never
changes a batch's contents; it only saves the page faults.
"""

from __future__ import annotations

import os
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

DEFAULT_MAX_SLOTS = 8
"""Buffers a process keeps (a DataLoader worker needs about prefetch_factor + 2 in flight)."""
DEFAULT_MAX_BYTES = 2 << 30
RELEASE_SLOTS = 64
"""Size of a worker's release array: at most this many pooled buffers per process."""

_USE_COUNT: Callable[[int], int] | None = getattr(torch._C, "_storage_Use_Count", None)
"""The StorageImpl's strong reference count; without it (another torch) nothing is pooled."""


def _use_count(storage: torch.UntypedStorage) -> int:
    assert _USE_COUNT is not None
    return _USE_COUNT(storage._cdata)


def empty_tensor(shape: tuple[int, ...], dtype: torch.dtype, shared: bool) -> torch.Tensor:
    """An uninitialised C-contiguous tensor, in shared memory when ``shared`` (a DataLoader
    worker's batch then reaches the main process without another copy)."""
    if not shared:
        return torch.empty(shape, dtype=dtype)
    numel = int(np.prod(shape))
    storage = torch.UntypedStorage._new_shared(max(1, numel) * torch.empty(0, dtype=dtype).element_size())
    strides = [1] * len(shape)
    for d in range(len(shape) - 2, -1, -1):
        strides[d] = strides[d + 1] * shape[d + 1]
    return torch.empty(0, dtype=dtype).set_(storage, 0, shape, strides)


@dataclass(eq=False)
class _Slot:
    """One pooled buffer and what is known about who may still read it."""

    tensor: torch.Tensor
    storage: torch.UntypedStorage
    key: tuple[Any, ...]
    index: int  # position in the owner's release array (shared slots only)
    baseline: int = 0  # use count with only the pool's references
    generation: int = 0  # bumped each time the buffer is handed out
    lent: bool = False  # pickled through the leasing reducer since it was handed out
    pinned: bool = False  # left the process where its release cannot be observed
    release: torch.Tensor | None = None  # the owner's release array (shared slots only)
    __weakref__: Any = field(default=None, init=False, repr=False)

    @property
    def shared(self) -> bool:
        return self.index >= 0

    def in_use(self) -> bool:
        return _use_count(self.storage) > self.baseline


_SLOTS: weakref.WeakValueDictionary[int, _Slot] = weakref.WeakValueDictionary()
"""This process's pooled buffers by storage address (for the reducer)."""


class BufferPool:
    """Per-process pool of batch buffers keyed by (shape, dtype, shared); see the module docstring."""

    def __init__(self, max_slots: int = DEFAULT_MAX_SLOTS, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        if max_slots < 0 or max_slots > RELEASE_SLOTS:
            raise ValueError(f"max_slots must be between 0 and {RELEASE_SLOTS}, got {max_slots}")
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be non-negative, got {max_bytes}")
        self.max_slots = max_slots if _USE_COUNT is not None else 0
        self.max_bytes = max_bytes
        self._reset()

    def _reset(self) -> None:
        self._slots: list[_Slot] = []
        self._release: torch.Tensor | None = None
        self._pid = os.getpid()
        self.allocated = 0  # pooled buffers created
        self.reused = 0  # batches served by a recycled buffer
        self.unpooled = 0  # batches that got a one-off buffer (pool full)
        self.forgotten = 0  # buffers dropped because they left the process untracked

    def __getstate__(self) -> dict[str, Any]:
        return {"max_slots": self.max_slots, "max_bytes": self.max_bytes}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.max_slots = state["max_slots"]
        self.max_bytes = state["max_bytes"]
        self._reset()

    def _own(self) -> None:
        if self._pid != os.getpid():  # forked: the parent's buffers are the parent's
            self._reset()

    @property
    def nbytes(self) -> int:
        return sum(s.storage.nbytes() for s in self._slots)

    def acquire(self, shape: tuple[int, ...], dtype: torch.dtype, shared: bool) -> torch.Tensor:
        """A C-contiguous buffer of ``shape``: a free pooled one, a new pooled one, or a one-off."""
        self._own()
        key = (shape, dtype, shared)
        if self.max_slots == 0:
            return empty_tensor(shape, dtype, shared)
        release = self._release.numpy() if self._release is not None else None
        for slot in list(self._slots):
            if slot.pinned or (slot.shared and release is not None and release[slot.index] == -slot.generation):
                self._forget(slot)  # sent on to where its release cannot be seen: leave it to its holders
                continue
            if slot.in_use():
                continue
            if slot.shared and not slot.lent:  # handed out, not in use here, never seen leaving: unknown fate
                self._forget(slot)
                continue
            if slot.key != key:
                continue
            if slot.shared and (release is None or release[slot.index] < slot.generation):
                continue  # the main process may still hold it
            self.reused += 1
            return self._hand_out(slot)
        nbytes = int(np.prod(shape)) * torch.empty(0, dtype=dtype).element_size()
        if len(self._slots) >= self.max_slots or self.nbytes + nbytes > self.max_bytes:
            self._evict_idle(key)
            if len(self._slots) >= self.max_slots or self.nbytes + nbytes > self.max_bytes:
                self.unpooled += 1
                return empty_tensor(shape, dtype, shared)
        index = -1
        if shared:
            used = {s.index for s in self._slots}
            index = next(i for i in range(RELEASE_SLOTS) if i not in used)
            if self._release is None:
                self._release = empty_tensor((RELEASE_SLOTS,), torch.int64, True)
                self._release.zero_()
            else:
                self._release[index] = 0
            install_reducer()
        tensor = empty_tensor(shape, dtype, shared)
        slot = _Slot(tensor, tensor.untyped_storage(), key, index, release=self._release if shared else None)
        slot.baseline = _use_count(slot.storage)
        self._slots.append(slot)
        _SLOTS[slot.storage.data_ptr()] = slot
        self.allocated += 1
        return self._hand_out(slot)

    def _hand_out(self, slot: _Slot) -> torch.Tensor:
        """A new tensor object on the slot's storage: holding it counts as a use (the slot's own does not)."""
        slot.generation += 1
        slot.lent = False
        return slot.tensor.view(slot.tensor.shape)

    def _forget(self, slot: _Slot) -> None:
        self._slots.remove(slot)
        _SLOTS.pop(slot.storage.data_ptr(), None)
        self.forgotten += 1

    def _evict_idle(self, keep: tuple[Any, ...]) -> None:
        """Drop free buffers of other layouts, to make room for ``keep``'s."""
        release = self._release.numpy() if self._release is not None else None
        for slot in list(self._slots):
            if slot.key == keep or slot.pinned or slot.in_use():
                continue
            if slot.shared and (release is None or release[slot.index] < slot.generation):
                continue
            self._slots.remove(slot)
            _SLOTS.pop(slot.storage.data_ptr(), None)

    def stats(self) -> dict[str, Any]:
        """Counts of this process."""
        self._own()
        return {"buffers": len(self._slots), "bytes": self.nbytes, "allocated": self.allocated,
                "reused": self.reused, "unpooled": self.unpooled, "forgotten": self.forgotten}


# --------------------------------------------------------------------------- leasing across processes


_reducer_lock = threading.Lock()
_installed = False
_torch_reducers: dict[type, Any] = {}


def _in_worker() -> bool:
    from torch.utils.data import get_worker_info

    return get_worker_info() is not None


def install_reducer() -> None:
    """Wrap the ForkingPickler reducers of torch's tensor types with :func:`_reduce_tensor` (once per process).

    That reducer leases pooled buffers and, in a DataLoader worker, sends small private
    tensors by value; every other tensor goes through torch's own reducer unchanged.
    """
    global _installed
    if _installed:
        return
    with _reducer_lock:
        if _installed:
            return
        from multiprocessing.reduction import ForkingPickler

        import torch.multiprocessing  # its import registers torch's reducers, which are wrapped here

        reducers: dict[Any, Any] = ForkingPickler._extra_reducers  # type: ignore[attr-defined]
        for cls, reducer in list(reducers.items()):
            if isinstance(cls, type) and issubclass(cls, torch.Tensor) and reducer is not _reduce_tensor:
                _torch_reducers[cls] = reducer
                ForkingPickler.register(cls, _reduce_tensor)
        _installed = True


BY_VALUE_BYTES = 256 << 10
"""A DataLoader worker pickles smaller private CPU tensors by value: cheaper than a file descriptor each.
Tensors already in shared memory keep torch's sharing reducer (their sharing is the point)."""
_BY_VALUE_DTYPES = frozenset({torch.float64, torch.float32, torch.float16, torch.int64, torch.int32, torch.int16,
                              torch.int8, torch.uint8, torch.bool})


def _reduce_tensor(tensor: torch.Tensor) -> tuple[Any, tuple[Any, ...]]:
    if tensor.device.type != "cpu":
        return _torch_reducers[type(tensor)](tensor)
    address = tensor.untyped_storage().data_ptr()
    slot = _SLOTS.get(address)
    if (slot is None and type(tensor) is torch.Tensor and tensor.dtype in _BY_VALUE_DTYPES
            and tensor.nbytes <= BY_VALUE_BYTES and not tensor.requires_grad and tensor.layout == torch.strided
            and not tensor.is_conj() and not tensor.is_neg() and not tensor.is_shared() and _in_worker()):
        return torch.from_numpy, (np.array(tensor.numpy(), copy=True),)
    rebuild, args = _torch_reducers[type(tensor)](tensor)
    if slot is not None:
        if not slot.shared or slot.pinned:  # an in-process buffer sent away: its readers are out of sight
            slot.pinned = True
            return rebuild, args
        slot.lent = True
        return _receive_leased, (rebuild, args, slot.release, slot.index, slot.generation)
    received = _RECEIVED_BY_ADDRESS.get(address)
    if received is not None:  # the main process forwarding a lent batch: tell its owner never to reuse it
        with _received_lock:
            if not received.pinned:
                received.pinned = True
                received.release.numpy()[received.index] = -received.generation
                _RECEIVED.pop((received.release.untyped_storage().data_ptr(), received.index, received.generation),
                              None)
                for other in received.addresses:
                    if _RECEIVED_BY_ADDRESS.get(other) is received:
                        del _RECEIVED_BY_ADDRESS[other]
    return rebuild, args


@dataclass(eq=False)
class _Received:
    """A lent buffer as seen by the receiving process."""

    refs: list[Any]
    addresses: list[int]
    release: torch.Tensor
    index: int
    generation: int
    pinned: bool = False


_received_lock = threading.Lock()
_RECEIVED: dict[tuple[int, int, int], _Received] = {}
_RECEIVED_BY_ADDRESS: dict[int, _Received] = {}


def _receive_leased(rebuild: Any, args: tuple[Any, ...], release: torch.Tensor, index: int,
                    generation: int) -> torch.Tensor:
    """Unpickling side of a lent tensor: rebuild it, remember its storage, release the dead ones."""
    from torch.multiprocessing.reductions import StorageWeakRef

    tensor: torch.Tensor = rebuild(*args)
    install_reducer()
    storage = tensor.untyped_storage()
    with _received_lock:
        key = (release.untyped_storage().data_ptr(), index, generation)
        entry = _RECEIVED.get(key)
        if entry is None:
            entry = _RECEIVED[key] = _Received([], [], release, index, generation)
        entry.refs.append(StorageWeakRef(storage))
        entry.addresses.append(storage.data_ptr())
        _RECEIVED_BY_ADDRESS[storage.data_ptr()] = entry
        _sweep()
    return tensor


def _sweep() -> None:
    """Write the generation of every received buffer whose storages have all died into its owner's array."""
    for key, entry in list(_RECEIVED.items()):
        if entry.pinned or not all(ref.expired() for ref in entry.refs):
            continue
        del _RECEIVED[key]
        for address in entry.addresses:
            if _RECEIVED_BY_ADDRESS.get(address) is entry:
                del _RECEIVED_BY_ADDRESS[address]
        values = entry.release.numpy()
        if values[entry.index] < entry.generation:
            values[entry.index] = entry.generation
