"""Results files: locked for writing and merged, so two sweeps writing one file never lose a run;
a truncated or foreign results file is a named InputError."""

from __future__ import annotations

import multiprocessing
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

pytest.importorskip("torch")

from tsfreq.errors import InputError
from tsfreq.training.harness.results import read_results, write_results


def row(seed: int, writer: str) -> dict[str, object]:
    return {"run_id": f"{writer}-{seed}", "dataset": "pave", "model": writer, "contract": "e2edriver",
            "schedule": "epochs", "hz": 10.0, "seed": seed}


def _writer(path: str, writer: str, count: int) -> None:
    mine: list[dict[str, object]] = []
    for seed in range(count):  # each sweep keeps only its own rows in memory, as a real sweep does
        mine.append(row(seed, writer))
        write_results(Path(path), mine)


def test_two_sweeps_writing_one_file_at_once_lose_no_run(tmp_path: Path) -> None:
    path = tmp_path / "results.parquet"
    context = multiprocessing.get_context("spawn")
    workers = [context.Process(target=_writer, args=(str(path), name, 15)) for name in ("a", "b")]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(300)
        assert worker.exitcode == 0
    ids = sorted(r["run_id"] for r in read_results(path))
    assert ids == sorted(f"{w}-{s}" for w in ("a", "b") for s in range(15))


def test_a_rewritten_row_replaces_the_one_with_its_key(tmp_path: Path) -> None:
    path = tmp_path / "results.parquet"
    write_results(path, [row(1, "a"), row(2, "a")])
    again = {**row(1, "a"), "run_id": "redone"}
    write_results(path, [again])
    assert sorted(r["run_id"] for r in read_results(path)) == ["a-2", "redone"]


def test_a_truncated_or_foreign_results_file_is_named(tmp_path: Path) -> None:
    path = tmp_path / "results.parquet"
    write_results(path, [row(1, "a")])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="not a readable results file"):
        read_results(path)
    pq.write_table(pa.table({"x": [1, 2]}), path)
    with pytest.raises(InputError, match="not a tsfreq results file"):
        read_results(path)
    with pytest.raises(InputError):
        write_results(path, [row(2, "a")])  # never overwrites a file it cannot read
    assert pq.read_table(path).column_names == ["x"]
