"""Training under torchrun: 2 gloo CPU processes give the one-process metrics for the same global batch.

Run as a script (``torchrun ... tests/test_distributed.py CONFIG LOGDIR``) this module is the
worker of :func:`test_torchrun_sweep_matches_one_process_and_only_rank_0_writes`: it
registers the tiny test model, records every results write of its rank, and runs the CLI.

Tolerance: the 2-rank run sums the same per-sample terms in another order (each rank's
share, then the all-reduce), so metrics agree to float32 rounding over a few updates, not
bit for bit: compared with ``rel=1e-6, abs=1e-9`` (measured: relative differences of 1e-10 to 1e-8).
"""

from __future__ import annotations

import json
import os
import pickle
import socket
import subprocess
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tsfreq.errors import OptionError  # noqa: E402
from tsfreq.training.data.sharding import epoch_order  # noqa: E402
from tsfreq.training.harness import distributed, registry  # noqa: E402
from tsfreq.training.harness.config import TrainProtocol  # noqa: E402

REL, ABS = 1e-6, 1e-9
METRICS = ("ade_3s", "fde_3s", "ade_5s", "fde_5s", "val_loss", "final_train_loss")


class HistoryMLP(torch.nn.Module):
    """e2edriver contract, images ignored: history + command -> 20 future positions."""

    def __init__(self, hidden: int = 8) -> None:
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(16 * 6 + 4, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, 20 * 2))

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        y = self.net(torch.cat([batch["history"].flatten(1), batch["command"]], 1))
        return {"trajectory": y.reshape(-1, 20, 2)}


def mse(batch: dict[str, Any], output: dict[str, Any]) -> torch.Tensor:
    mask = batch["future_mask"].unsqueeze(-1).float()
    return ((output["trajectory"] - batch["future"]).square() * mask).mean()


SPEC = registry.ModelSpec("test-ddp-mlp", "e2edriver", HistoryMLP, mse, {"tiny": {"hidden": 8}})


def _register() -> None:
    try:
        registry.get(SPEC.name)
    except OptionError:
        registry.register(SPEC)


# --------------------------------------------------------------------------- pure sharding


def test_each_rank_gets_its_share_of_every_global_batch_exactly_once() -> None:
    n, batch, world = 23, 6, 4  # last global batch: 5 samples over 4 ranks
    order = epoch_order(n, 3, 1)
    shards = [distributed.GlobalBatchShards(n, batch, r, world, seed=3, epoch=1) for r in range(world)]
    assert len({len(s) for s in shards}) == 1  # every rank steps through the same number of batches
    seen: list[int] = []
    for k in range(len(shards[0])):
        real = [i for s in shards if not s.padded[k] for i in s.batches[k]]
        assert sorted(real) == sorted(order[k * batch:(k + 1) * batch].tolist())  # the one-process batch k
        seen += real
    assert sorted(seen) == list(range(n))
    shards = [distributed.GlobalBatchShards(9, 4, r, 4, seed=0, epoch=0) for r in range(4)]
    assert [s.padded[-1] for s in shards] == [True, True, True, False]  # 1 sample left over 4 ranks
    assert all(len(s.batches[-1]) == 1 for s in shards)


def test_a_global_batch_that_does_not_divide_by_the_world_is_refused() -> None:
    assert distributed.per_rank_batch(16, 2) == 8
    with pytest.raises(OptionError, match=r"batch_size = 15 .* divisible by the 2 ranks"):
        distributed.per_rank_batch(15, 2)


def test_launch_detection_needs_a_world_of_several() -> None:
    assert not distributed.launched({})
    assert not distributed.launched({"WORLD_SIZE": "1", "RANK": "0", "MASTER_ADDR": "x"})
    assert distributed.launched({"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": "x"})


def test_batch_norm_under_cpu_ddp_is_noted_and_left_per_rank() -> None:
    from tsfreq.training.harness.loop import _sync_batch_norm

    notes: list[str] = []
    bn = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    assert _sync_batch_norm(bn, torch.device("cpu"), notes) is bn  # torch has no CPU SyncBatchNorm
    assert len(notes) == 1 and notes[0].startswith("batch norm on the CPU under DDP")
    plain = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4))
    assert _sync_batch_norm(plain, torch.device("cpu"), notes) is plain and len(notes) == 1


# --------------------------------------------------------------------------- the loop, 2 processes


class ArrayData:
    """In-memory e2edriver-like batches: no ``shards_batches``, so the loop slices global batches itself."""

    future_step_s = 0.25
    future_steps = 20
    train_hash = val_hash = "x"

    def __init__(self, train: int = 29, val: int = 11) -> None:
        g = torch.Generator().manual_seed(5)
        rows = train + val
        self.history = torch.randn(rows, 16, 6, generator=g)
        self.command = torch.randn(rows, 4, generator=g)
        steps = self.command[:, None, :2] + 0.5 * torch.randn(rows, 20, 2, generator=g)  # learnable, noisy
        self.future = torch.cumsum(steps, 1)
        self.train_rows, self.val_rows = train, val

    def _batches(self, idx: np.ndarray, size: int) -> Iterator[dict[str, Any]]:
        for start in range(0, len(idx), size):
            rows = torch.from_numpy(idx[start:start + size])
            yield {"history": self.history[rows], "command": self.command[rows], "future": self.future[rows],
                   "future_mask": torch.ones(len(rows), 20, dtype=torch.bool)}

    def train_batches(self, epoch: int, batch_size: int, seed: int, num_workers: int) -> Iterable[dict[str, Any]]:
        return self._batches(epoch_order(self.train_rows, seed, epoch), batch_size)

    def val_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]:
        return self._batches(np.arange(self.train_rows, self.train_rows + self.val_rows), batch_size)

    def holdout_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]:
        return self._batches(np.arange(self.train_rows, self.train_rows + 6), batch_size)  # a stand-in


PROTOCOL = TrainProtocol(lr=1e-2, batch_size=4, accumulate=2, epochs=3, lr_schedule="cosine", warmup_steps=2,
                         grad_clip=1.0, eval_batch_size=5)
EARLY = TrainProtocol(lr=3e-2, batch_size=6, epochs=30, early_stopping=2, eval_every=3, eval_batch_size=4)


def _one_run(protocol: TrainProtocol = PROTOCOL) -> Any:
    from tsfreq.training.harness.loop import train_and_evaluate

    return train_and_evaluate(SPEC, {"hidden": 8}, ArrayData(), protocol, seed=7, device=torch.device("cpu"))


def _spawned(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    outcome = _one_run(), _one_run(EARLY)
    from tsfreq.training.harness.loop import train_and_evaluate

    try:  # a global batch the 2 ranks cannot split is refused, on every rank
        train_and_evaluate(SPEC, {"hidden": 8}, ArrayData(), TrainProtocol(batch_size=5), 0, torch.device("cpu"))
        refused = ""
    except OptionError as exc:
        refused = str(exc)
    Path(out, f"rank{rank}.pkl").write_bytes(pickle.dumps((outcome, refused)))
    distributed.finish(distributed.active())
    torch.distributed.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_two_gloo_processes_train_like_one_with_the_same_global_batch(tmp_path: Path) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        singles = _one_run(), _one_run(EARLY)
    finally:
        torch.set_num_threads(threads)
    # 29 anchors in global batches of 4: the last batch has 1 sample, so rank 1 runs a zero-weight pad
    torch.multiprocessing.spawn(_spawned, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    ranks = [pickle.loads(Path(tmp_path, f"rank{r}.pkl").read_bytes()) for r in range(2)]
    assert all("batch_size = 5 is the global batch and must be divisible by the 2 ranks" in r for _, r in ranks)
    for single, ranks_outcomes in zip(singles, zip(*(outcome for outcome, _ in ranks), strict=True), strict=True):
        _assert_same_outcome(single, list(ranks_outcomes))
    assert 0 < singles[1].best_step < singles[1].steps < 150  # early stopping stopped the run, on every rank alike


def _assert_same_outcome(single: Any, ranks: list[Any]) -> None:
    for outcome in ranks:
        assert outcome.steps == single.steps and outcome.samples_seen == single.samples_seen
        assert outcome.val_samples == single.val_samples == 11
        assert outcome.best_step == single.best_step
        if single.holdout_loss is None:
            assert outcome.holdout_loss is None
        else:
            assert outcome.holdout_loss == pytest.approx(single.holdout_loss, rel=REL, abs=ABS)
        assert outcome.metrics.keys() == single.metrics.keys()
        for key, value in single.metrics.items():
            assert outcome.metrics[key] == pytest.approx(value, rel=REL, abs=ABS), key
        assert outcome.val_loss == pytest.approx(single.val_loss, rel=REL, abs=ABS)
        assert outcome.final_train_loss == pytest.approx(single.final_train_loss, rel=REL, abs=ABS)
        assert any(n.startswith("DDP over 2 ranks (gloo)") for n in outcome.notes)
    assert ranks[0].metrics == ranks[1].metrics  # rank 0 evaluated and broadcast


# --------------------------------------------------------------------------- torchrun + the CLI


def _toml(results: Path, root: Path, manifests: Path, batch_size: int) -> str:
    return f"""results = "{results}"
device = "cpu"
threads = 1
hz = [2]
seeds = [0, 1]

[[dataset]]
name = "pave"
root = "{root}"
manifests = "{manifests}"
val_hz = 10

[[model]]
name = "test-ddp-mlp"
preset = "tiny"

[protocol]
lr = 1e-2
batch_size = {batch_size}
accumulate = 2
epochs = 2
eval_batch_size = 16
"""


def _torchrun(config: Path, logs: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(
        [str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
               "--master_port", str(_free_port()), __file__, str(config), str(logs)]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)


# slow on purpose (a torchrun launch of 2 workers that import torch, 2 runs): see the timing in the report
def test_torchrun_sweep_matches_one_process_and_only_rank_0_writes(pave_root: Path, tmp_path: Path) -> None:
    from tsfreq.training.harness.results import read_results
    from tsfreq.training.harness.sweep import run_sweep

    _register()
    manifests = tmp_path / "manifests"
    one = tmp_path / "one.toml"
    one.write_text(_toml(tmp_path / "one.parquet", pave_root, manifests, 6))
    threads = torch.get_num_threads()
    try:
        run_sweep(one, show_progress=False)  # builds the manifests too
    finally:
        torch.set_num_threads(threads)
    two = tmp_path / "two.toml"
    two.write_text(_toml(tmp_path / "two.parquet", pave_root, manifests, 6))
    logs = tmp_path / "logs"
    logs.mkdir()
    done = _torchrun(two, logs)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    writes = {r: json.loads(Path(logs, f"rank{r}.json").read_text()) for r in range(2)}
    assert writes[1] == [] and writes[0] and all(p == str(tmp_path / "two.parquet") for p in writes[0])
    assert done.stdout.count("run(s) done") == 1  # rank 0 alone reports
    key = ("model", "schedule", "hz", "seed")
    ref = {tuple(r[k] for k in key): r for r in read_results(tmp_path / "one.parquet")}
    got = {tuple(r[k] for k in key): r for r in read_results(tmp_path / "two.parquet")}
    assert got.keys() == ref.keys() and len([k for k in got if k[1] != "baseline"]) == 2
    for k, row in got.items():
        assert row["run_id"] == ref[k]["run_id"]  # the same experiment: a resume on one process skips it
        assert row["steps"] == ref[k]["steps"] and row["samples_seen"] == ref[k]["samples_seen"]
        for m in METRICS:
            if ref[k][m] is None:
                assert row[m] is None, (k, m)
            else:
                assert row[m] == pytest.approx(ref[k][m], rel=REL, abs=ABS), (k, m)


def _worker_main(config: str, logs: str) -> None:
    """torchrun worker: the CLI's sweep, with this rank's results writes recorded."""
    import tsfreq.training.harness.sweep as sweep
    from tsfreq.cli import main

    _register()
    rank = os.environ["RANK"]
    written: list[str] = []
    original = sweep.write_results

    def recording(path: Path, rows: list[dict[str, Any]]) -> None:
        written.append(str(path))
        Path(logs, f"rank{rank}.json").write_text(json.dumps(written))
        original(path, rows)

    sweep.write_results = recording  # type: ignore[assignment]
    Path(logs, f"rank{rank}.json").write_text("[]")
    sys.argv = ["tsfreq", "sweep", config, "--quiet"]
    main()


if __name__ == "__main__":
    _worker_main(sys.argv[1], sys.argv[2])
