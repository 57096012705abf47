"""tsfreq.training.data.buffers: recycled batch buffers are never overwritten while a batch in them is alive."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from multiprocessing.reduction import ForkingPickler  # noqa: E402

from torch.utils.data import DataLoader, Dataset, get_worker_info  # noqa: E402
from torch.utils.data._utils.collate import default_collate  # noqa: E402

from tsfreq.training.data import buffers  # noqa: E402
from tsfreq.training.data.buffers import BufferPool  # noqa: E402
from tsfreq.training.data.datasets import ManifestDataset, collate  # noqa: E402


@pytest.fixture(scope="module")
def e2e_part(build_factory: Any) -> Path:
    out: Path = build_factory("pave", [10.0])
    return out / "dataset=pave/model=e2edriver/split=train/hz=10"


def expected_batches(part: Path, root: Path, batches: int, size: int = 2) -> list[torch.Tensor]:
    fresh = ManifestDataset(part, root, image_dtype="uint8", reuse_buffers=0)
    return [collate(fresh.__getitems__(list(range(i * size, (i + 1) * size))))["images"].clone()
            for i in range(batches)]


def test_in_process_a_buffer_is_reused_only_once_no_view_of_it_is_alive() -> None:
    pool = BufferPool(max_slots=4)
    a = pool.acquire((2, 3), torch.uint8, shared=False)
    a.fill_(7)
    address = a.untyped_storage().data_ptr()
    view = a[1]  # a view keeps the storage in use
    del a
    b = pool.acquire((2, 3), torch.uint8, shared=False)
    assert b.untyped_storage().data_ptr() != address
    b.fill_(9)
    assert torch.equal(view, torch.full((3,), 7, dtype=torch.uint8))
    del view
    c = pool.acquire((2, 3), torch.uint8, shared=False)
    assert c.untyped_storage().data_ptr() == address
    assert pool.allocated == 2 and pool.reused == 1
    other = pool.acquire((5,), torch.uint8, shared=False)  # another shape is another buffer
    assert other.untyped_storage().data_ptr() not in (address, b.untyped_storage().data_ptr())


def test_pool_limits_fall_back_to_one_off_buffers() -> None:
    pool = BufferPool(max_slots=2)
    held = [pool.acquire((4,), torch.float32, shared=False) for _ in range(5)]
    assert pool.allocated == 2 and pool.unpooled == 3
    assert len({t.untyped_storage().data_ptr() for t in held}) == 5
    small = BufferPool(max_slots=4, max_bytes=10)
    small.acquire((4,), torch.float32, shared=False)
    assert small.allocated == 0 and small.unpooled == 1
    off = BufferPool(max_slots=0)
    off.acquire((4,), torch.float32, shared=False)
    assert off.stats()["buffers"] == 0
    with pytest.raises(ValueError, match="max_slots"):
        BufferPool(max_slots=-1)


def test_held_batches_stay_intact_in_process_and_with_workers(e2e_part: Path, pave_root: Path) -> None:
    expected = expected_batches(e2e_part, pave_root, 12)
    ds = ManifestDataset(e2e_part, pave_root, image_dtype="uint8", reuse_buffers=3)
    for workers in (0, 1, 2):
        loader = DataLoader(ds, batch_size=2, sampler=range(24), num_workers=workers, collate_fn=collate,
                            prefetch_factor=2 if workers else None)
        held = [b["images"] for b in loader]  # far more batches than buffers, all kept
        assert all(torch.equal(h, e) for h, e in zip(held, expected, strict=True)), workers
        views = [b["images"][1, 0] for b in loader]  # only a view of each batch survives
        assert all(torch.equal(v, e[1, 0]) for v, e in zip(views, expected, strict=True)), workers


def _worker_pool_stats() -> dict[str, Any]:
    info = get_worker_info()
    assert info is not None
    return info.dataset.assembler.pool.stats()  # type: ignore[attr-defined, no-any-return]


def _collate_with_pool_stats(samples: list[Any]) -> dict[str, Any]:
    return {**collate(samples), "pool": _worker_pool_stats()}


def test_a_worker_recycles_buffers_once_the_main_process_lets_go(e2e_part: Path, pave_root: Path) -> None:
    expected = expected_batches(e2e_part, pave_root, 16)
    ds = ManifestDataset(e2e_part, pave_root, image_dtype="uint8")
    loader = DataLoader(ds, batch_size=2, sampler=range(32), num_workers=1, collate_fn=_collate_with_pool_stats)
    last: dict[str, Any] = {}
    for batch, want in zip(loader, expected, strict=True):
        assert torch.equal(batch["images"], want)  # each batch is checked, then dropped
        last = batch["pool"]
    assert last["reused"] > 0 and last["allocated"] <= 6 and last["unpooled"] == 0


def test_a_collate_of_the_users_own_that_passes_views_on_is_tracked_too(e2e_part: Path, pave_root: Path) -> None:
    """Not tsfreq's collate: a plain list of the image views. The wrapped tensor reducer still sees them leave."""

    def views(samples: list[Any]) -> dict[str, Any]:
        return {"images": [s["images"] for s in samples], "pool": _worker_pool_stats()}

    expected = expected_batches(e2e_part, pave_root, 10)
    ds = ManifestDataset(e2e_part, pave_root, image_dtype="uint8", reuse_buffers=4)
    loader = DataLoader(ds, batch_size=2, sampler=range(20), num_workers=1, collate_fn=views)
    last: dict[str, Any] = {}
    for batch, want in zip(loader, expected, strict=True):
        assert torch.equal(torch.stack(batch["images"]), want)
        last = batch["pool"]
    assert last["reused"] > 0 and last["forgotten"] == 0
    held = list(loader)  # and all kept: none reused, all intact
    assert all(torch.equal(torch.stack(b["images"]), e) for b, e in zip(held, expected, strict=True))


def test_a_copying_collate_makes_the_pool_forget_its_buffers(e2e_part: Path, pave_root: Path) -> None:
    def copying(samples: list[Any]) -> dict[str, Any]:
        return {**default_collate([{"images": s["images"]} for s in samples]), "pool": _worker_pool_stats()}

    expected = expected_batches(e2e_part, pave_root, 8)
    ds = ManifestDataset(e2e_part, pave_root, image_dtype="uint8", reuse_buffers=2)
    held = list(DataLoader(ds, batch_size=2, sampler=range(16), num_workers=1, collate_fn=copying))
    assert all(torch.equal(b["images"], e) for b, e in zip(held, expected, strict=True))
    assert held[-1]["pool"]["forgotten"] > 0 and held[-1]["pool"]["reused"] == 0


class _Tensors(Dataset[dict[str, Any]]):
    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {"small": torch.full((3,), float(i)), "big": torch.full((300_000,), i, dtype=torch.uint8)}

    def __getitems__(self, indices: list[int]) -> list[dict[str, Any]]:
        buffers.install_reducer()
        return [self[i] for i in indices]


def test_small_tensors_travel_by_value_and_large_ones_in_shared_memory() -> None:
    loader = DataLoader(_Tensors(), batch_size=2, num_workers=1, collate_fn=collate)
    batches = list(loader)
    assert torch.equal(batches[1]["small"], torch.tensor([[2.0] * 3, [3.0] * 3]))
    assert not batches[1]["small"].is_shared()
    assert batches[1]["big"].is_shared() and int(batches[1]["big"][1, -1]) == 3


def test_forwarding_a_lent_batch_from_the_main_process_pins_its_buffer(e2e_part: Path, pave_root: Path) -> None:
    expected = expected_batches(e2e_part, pave_root, 8)
    ds = ManifestDataset(e2e_part, pave_root, image_dtype="uint8", reuse_buffers=4)
    loader = DataLoader(ds, batch_size=2, sampler=range(16), num_workers=1, collate_fn=_collate_with_pool_stats,
                        prefetch_factor=1)
    batches = iter(loader)
    first = next(batches)
    entry = buffers._RECEIVED_BY_ADDRESS[first["images"].untyped_storage().data_ptr()]
    ForkingPickler.dumps(first["images"])  # what a torch.multiprocessing queue to a third process does
    assert entry.pinned  # (its owner is told through the release array; it may have reacted already)
    assert all(e is not entry for e in buffers._RECEIVED.values())  # never to be released
    kept = first["images"].clone()
    stats: dict[str, Any] = {}
    for batch, want in zip(batches, expected[1:], strict=True):  # each dropped in turn: the others are recycled
        assert torch.equal(batch["images"], want)
        stats = batch["pool"]
    assert torch.equal(first["images"], kept) and torch.equal(kept, expected[0])
    assert stats["forgotten"] >= 1 and stats["reused"] > 0


def test_a_pool_pickles_as_its_settings_and_starts_empty() -> None:
    pool = BufferPool(max_slots=3, max_bytes=1000)
    pool.acquire((4,), torch.uint8, shared=False)
    clone = pickle.loads(pickle.dumps(pool))
    assert clone.max_slots == 3 and clone.max_bytes == 1000 and clone.stats()["buffers"] == 0
