"""A build on worker processes writes the serial build's bytes; failures and settings are clear."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest

from tsfreq.errors import ExecutorError, InputError, OptionError
from tsfreq.executors import WORKERS_ENV, WorkerProcesses, local_workers
from tsfreq.manifests import builder
from tsfreq.manifests.builder import BuildOptions, build_manifests, contract_groups, contract_weight
from tsfreq.manifests.contracts import resolve_contracts


def _digests(out: Path) -> dict[str, str]:
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file() and not p.name.startswith(".lock")}


def _child_pids() -> set[int]:
    pid = os.getpid()
    found: set[int] = set()
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            found.update(int(c) for c in Path(f"/proc/{pid}/task/{task}/children").read_text().split())
        except OSError:
            continue
    return found


@pytest.mark.parametrize("dataset", ["nuscenes", "pave"])
def test_worker_processes_write_the_serial_bytes(
    dataset: str, pave_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every file (partitions, sidecars, timeline, release.json) is byte-identical for 1, 2 and 3 processes."""
    monkeypatch.setattr(builder, "MIN_PARALLEL_FRAMES", 0)  # the samples are small: force the workers
    root = pave_root if dataset == "pave" else None
    found = {}
    for workers in ("1", "2", "3"):
        monkeypatch.setenv(WORKERS_ENV, workers)
        out = tmp_path / f"w{workers}"
        report = build_manifests(BuildOptions(dataset, [2.0, 6.0, 10.0], out, root=root, chunk_frames=256))
        assert len(report.partitions) == 16
        found[workers] = (_digests(out), [(p.path, p.content_hash) for p in report.partitions])
    assert found["2"] == found["1"]
    assert found["3"] == found["1"]
    assert len(found["1"][0]) > 16 * 3  # manifest, dropped and sidecar of every partition, plus the rest


def test_a_failing_chunk_publishes_nothing_and_ends_the_workers(
    pave_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(builder, "MIN_PARALLEL_FRAMES", 0)
    monkeypatch.setenv(WORKERS_ENV, "2")
    out = tmp_path / "out"
    build_manifests(BuildOptions("pave", [2.0], out, root=pave_root, models=["autovla"]))
    before = _digests(out)
    children = _child_pids()
    monkeypatch.setenv("TSFREQ_FAULT_TASK", "chunk:1")  # every group fails at its second chunk
    with pytest.raises(InputError, match="injected fault in chunk task 1"):
        build_manifests(BuildOptions("pave", [2.0, 4.0], out, root=pave_root, chunk_frames=64))
    assert _digests(out) == before
    assert _child_pids() <= children  # no worker left running


def test_a_worker_that_dies_is_an_executor_error() -> None:
    with WorkerProcesses(1) as workers, pytest.raises(ExecutorError, match="exited with status 3"):
        list(workers.map_unordered(os._exit, [(3,)]))


def test_worker_results_and_errors_come_back_as_raised() -> None:
    with WorkerProcesses(2) as workers:
        assert sorted(workers.map_unordered(pow, [(2, 3), (3, 2), (5, 1)])) == [(0, 8), (1, 9), (2, 5)]
        with pytest.raises(ZeroDivisionError):
            list(workers.map_unordered(divmod, [(1, 0)]))


def test_local_workers_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(WORKERS_ENV, "3")
    assert local_workers(4) == 3
    assert local_workers(2) == 2  # never more than the pieces of work
    monkeypatch.setenv(WORKERS_ENV, "0")
    assert local_workers(4) == 1
    monkeypatch.setenv(WORKERS_ENV, "two")
    with pytest.raises(OptionError, match=WORKERS_ENV):
        local_workers(4)


def test_contract_groups_share_the_work() -> None:
    contracts = resolve_contracts(None)
    for count in (1, 2, 3, 4, 9):
        groups = contract_groups(contracts, count)
        assert len(groups) == min(count, len(contracts))
        assert sorted(c.name for g in groups for c in g) == sorted(c.name for c in contracts)
        for group in groups:  # the build's order within a group
            assert [contracts.index(c) for c in group] == sorted(contracts.index(c) for c in group)
    heavy = {c.name for c in contracts if contract_weight(c) > 200}
    assert heavy == {"e2edriver", "bev-e2edriver"}  # the wide partitions (about 2.5x the bytes at scale)
    assert all(len({c.name for c in g} & heavy) == 1 for g in contract_groups(contracts, 2))
