"""Per-worker LRU cache of decoded frames, so anchors that share a native frame decode it once.

At high sampling frequencies neighbouring anchors of multi-frame contracts share frames:
Tiny-SSR's t-0.5 s frame is an earlier anchor's frame at t, and AutoVLA's four frames at
2 Hz overlap with those of the anchors 0.5 s, 1.0 s and 1.5 s before. Keys are the
image's uri, byte range and output geometry (the same bytes decoded to another size are
another entry). Capacity is in bytes of decoded pixels.

Each process has its own cache: a copy inherited through fork is emptied on first use
in the child, and a pickled copy (spawned workers) starts empty, so counts are always
per worker. :meth:`FrameCache.stats` reports them; the datasets also count hits per
sample so that a trainer can sum them across workers.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Hashable
from typing import Any

import numpy as np

DEFAULT_CACHE_BYTES = 256 * 1024 * 1024


class FrameCache:
    """Least-recently-used map from a frame key to its decoded image (see the module docstring)."""

    def __init__(self, max_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        if max_bytes < 0:
            raise ValueError(f"cache size must be non-negative, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self._reset()

    def _reset(self) -> None:
        self._items: OrderedDict[Hashable, np.ndarray] = OrderedDict()
        self._pid = os.getpid()
        self.bytes = 0
        self.hits = 0
        self.misses = 0
        self.evictions = 0

    def __getstate__(self) -> dict[str, Any]:
        return {"max_bytes": self.max_bytes}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.max_bytes = state["max_bytes"]
        self._reset()

    def _own(self) -> None:
        if self._pid != os.getpid():
            self._reset()

    def get(self, key: Hashable) -> np.ndarray | None:
        """The cached image for ``key`` (read-only), counting a hit or a miss."""
        self._own()
        image = self._items.get(key)
        if image is None:
            self.misses += 1
            return None
        self._items.move_to_end(key)
        self.hits += 1
        return image

    def put(self, key: Hashable, image: np.ndarray) -> None:
        """Keep ``image`` under ``key``, evicting the least recently used entries beyond capacity."""
        self._own()
        if image.nbytes > self.max_bytes:
            return
        old = self._items.pop(key, None)
        if old is not None:
            self.bytes -= old.nbytes
        self._items[key] = image
        self.bytes += image.nbytes
        while self.bytes > self.max_bytes:
            _, evicted = self._items.popitem(last=False)
            self.bytes -= evicted.nbytes
            self.evictions += 1

    def __len__(self) -> int:
        self._own()
        return len(self._items)

    @property
    def hit_rate(self) -> float:
        lookups = self.hits + self.misses
        return self.hits / lookups if lookups else 0.0

    def stats(self) -> dict[str, Any]:
        """Counts of this process: hits, misses, hit_rate, entries, bytes, evictions."""
        self._own()
        return {"hits": self.hits, "misses": self.misses, "hit_rate": self.hit_rate, "entries": len(self._items),
                "bytes": self.bytes, "evictions": self.evictions, "max_bytes": self.max_bytes}

    def clear(self) -> None:
        self._reset()
