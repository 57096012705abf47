"""``--workers auto`` for WOD-E2E: a process pool only where the estimate says it clearly pays."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tsfreq.adapters import IndexOptions, index_dataset, waymo
from tsfreq.adapters.waymo import POOL_START_S, RECORD_S, ShardTask, auto_workers
from tsfreq.errors import OptionError
from tsfreq.sample_data import waymo as waymo_fixture
from tsfreq.tfrecord import encode_record


def _sparse_shard(path: Path, record_bytes: int, records: int) -> ShardTask:
    """A shard whose first record says ``record_bytes`` and whose size holds ``records`` of them."""
    path.write_bytes(encode_record(b"\0" * record_bytes))
    os.truncate(path, (record_bytes + 16) * records)
    return ShardTask(str(path), path.name)


def test_small_inputs_stay_serial(tmp_path: Path) -> None:
    root = waymo_fixture.generate(tmp_path, sequences=2, seconds=4.0, shards=4)
    tasks = waymo.ADAPTER.discover(root, IndexOptions(), waymo.WaymoOptions())[1]
    workers, records = auto_workers(tasks, cpus=16)
    assert workers == 1 and records == pytest.approx(80, rel=0.5)
    result = index_dataset("waymo", root, IndexOptions(workers="auto"))
    assert any("workers=auto: 1 for 4 shard(s)" in note for note in result.notes)
    assert result.timeline.equals(index_dataset("waymo", root).timeline)


def test_large_inputs_use_a_pool_bounded_by_cpus_and_shards(tmp_path: Path) -> None:
    per_shard = int(4 * POOL_START_S / RECORD_S)  # each shard alone is worth four pool starts
    tasks = [_sparse_shard(tmp_path / f"s{i}.tfrecord", 1_000, per_shard) for i in range(3)]
    assert auto_workers(tasks, cpus=2)[0] == 2
    assert auto_workers(tasks, cpus=16)[0] == 3  # never more workers than shards
    assert auto_workers(tasks, cpus=1)[0] == 1
    one = [_sparse_shard(tmp_path / "big.tfrecord", 1_000, 10 * per_shard)]
    assert auto_workers(one, cpus=16)[0] == 1  # a single shard cannot be split


def test_the_estimate_never_prefers_a_pool_that_is_not_faster(tmp_path: Path) -> None:
    for records in (10, 1_000, 10_000, 20_000, 100_000):
        tasks = [_sparse_shard(tmp_path / f"r{records}-{i}.tfrecord", 500, records // 4) for i in range(4)]
        workers, estimate = auto_workers(tasks, cpus=8)
        serial = estimate * RECORD_S
        if workers > 1:
            assert POOL_START_S + serial * -(-4 // workers) / 4 < serial


@pytest.mark.parametrize("value", ["0", "some", "-2"])
def test_cli_workers_values_are_checked(value: str) -> None:
    from tsfreq.cli import _index_options

    with pytest.raises(OptionError, match="--workers"):
        _index_options(None, 0.2, value, "error", None, None, None)
    assert _index_options(None, 0.2, "AUTO", "error", None, None, None).workers == "auto"
