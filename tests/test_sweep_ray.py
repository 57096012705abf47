"""``--executor ray``: one Ray task per run gives the local executor's rows, and a failed sweep resumes.

One module-scoped local Ray (2 CPUs) serves every test and is shut down after. The test
model is pickled by value (cloudpickle) so the Ray workers can build it without importing
this module; a run fails on purpose while a flag file exists (seed 1 only), which stands
for a crash or an interruption of that run.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from tsfreq.errors import OptionError, RunError  # noqa: E402
from tsfreq.training.harness import registry  # noqa: E402
from tsfreq.training.harness.config import parse_config  # noqa: E402
from tsfreq.training.harness.results import read_results  # noqa: E402
from tsfreq.training.harness.sweep import run_sweep  # noqa: E402

METRICS = ("ade_3s", "fde_3s", "ade_5s", "fde_5s", "val_loss", "final_train_loss", "steps", "samples_seen",
           "val_samples", "run_id", "config_hash", "train_hash", "val_hash")


class FlakyMLP(torch.nn.Module):
    """e2edriver contract, images ignored; refuses to be built for seed 1 while ``fail_flag`` exists."""

    def __init__(self, hidden: int = 8, fail_flag: str = "") -> None:
        super().__init__()
        if fail_flag and Path(fail_flag).exists() and torch.initial_seed() == 1:
            raise RuntimeError("injected fault: seed 1")
        self.net = torch.nn.Sequential(torch.nn.Linear(16 * 6 + 4, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, 40))

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        y = self.net(torch.cat([batch["history"].flatten(1), batch["command"]], 1))
        return {"trajectory": y.reshape(-1, 20, 2)}


def mse(batch: dict[str, Any], output: dict[str, Any]) -> torch.Tensor:
    mask = batch["future_mask"].unsqueeze(-1).float()
    return ((output["trajectory"] - batch["future"]).square() * mask).mean()


SPEC = registry.ModelSpec("test-ray-mlp", "e2edriver", FlakyMLP, mse, {"tiny": {"hidden": 8}})
try:
    registry.get(SPEC.name)
except OptionError:
    registry.register(SPEC)


@pytest.fixture(scope="module")
def ray_local() -> Iterator[Any]:
    ray = pytest.importorskip("ray")
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers do not import this module
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def _config(folder: Path, root: Path, manifests: Path, flag: Path) -> Any:
    data = {
        "results": str(folder / "results.parquet"), "threads": 1, "hz": [2], "seeds": [0, 1],
        "dataset": [{"name": "pave", "root": str(root), "manifests": str(manifests), "val_hz": 10}],
        "model": [{"name": "test-ray-mlp", "preset": "tiny", "params": {"fail_flag": str(flag)}}],
        "protocol": {"lr": 1e-2, "batch_size": 8, "epochs": 2, "eval_batch_size": 16},
    }
    return parse_config(data, folder)


@pytest.fixture(scope="module")
def local_rows(pave_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The local executor's sweep (it builds the manifests the Ray sweeps reuse)."""
    folder = tmp_path_factory.mktemp("local")
    manifests = folder / "manifests"
    flag = folder / "fail-seed-1"
    threads = torch.get_num_threads()
    try:
        run_sweep(_config(folder, pave_root, manifests, flag), show_progress=False)
    finally:
        torch.set_num_threads(threads)
    return {"rows": _by_key(read_results(folder / "results.parquet")), "manifests": manifests, "flag": flag,
            "root": pave_root}


def _by_key(rows: list[dict[str, Any]]) -> dict[tuple[Any, ...], dict[str, Any]]:
    return {(r["model"], r["schedule"], r["hz"], r["seed"]): r for r in rows}


def _assert_same_runs(got: dict[tuple[Any, ...], dict[str, Any]], want: dict[tuple[Any, ...], dict[str, Any]]) -> None:
    assert got.keys() == want.keys()
    for key, row in got.items():
        for column in METRICS:
            assert row[column] == want[key][column], (key, column)


def test_a_ray_sweep_writes_the_local_executors_rows(ray_local: Any, local_rows: dict[str, Any],
                                                     tmp_path: Path) -> None:
    config = _config(tmp_path, local_rows["root"], local_rows["manifests"], local_rows["flag"])
    summary = run_sweep(config, show_progress=False, executor="ray")
    assert len(summary.ran) == 2 and summary.skipped == []
    rows = _by_key(read_results(config.results))
    assert len([k for k in rows if k[1] != "baseline"]) == 2
    _assert_same_runs(rows, local_rows["rows"])  # same thread count: bit for bit
    assert {r["device"] for k, r in rows.items() if k[1] != "baseline"} == {"cpu"}


def test_a_failed_ray_sweep_keeps_the_finished_runs_and_resumes_only_the_missing_one(
        ray_local: Any, local_rows: dict[str, Any], tmp_path: Path) -> None:
    flag = local_rows["flag"]
    config = _config(tmp_path, local_rows["root"], local_rows["manifests"], flag)
    flag.write_text("fail")
    try:
        with pytest.raises(RunError, match=r"1 of 2 sweep run\(s\) failed .* seed 1: RuntimeError: injected fault"):
            run_sweep(config, show_progress=False, executor="ray")
    finally:
        flag.unlink()
    kept = _by_key(read_results(config.results))
    assert [k[3] for k in kept if k[1] != "baseline"] == [0]  # seed 0 finished and was written
    again = run_sweep(config, show_progress=False, executor="ray")
    want = local_rows["rows"]
    seed1 = next(r["run_id"] for k, r in want.items() if k[1] != "baseline" and k[3] == 1)
    seed0 = next(r["run_id"] for k, r in want.items() if k[1] != "baseline" and k[3] == 0)
    assert again.ran == [seed1] and again.skipped == [seed0]
    _assert_same_runs(_by_key(read_results(config.results)), want)


def test_a_missing_ray_is_the_one_line_extra_message(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from tsfreq.cli import app

    config = tmp_path / "sweep.toml"
    config.write_text('hz = [2]\nseeds = [0]\n[[dataset]]\nname = "pave"\nroot = "bundled"\n'
                      'manifests = "m"\n[[model]]\nname = "e2edriver"\npreset = "cpu"\n')
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ModuleNotFoundError
    result = CliRunner().invoke(app, ["sweep", str(config), "--executor", "ray", "--quiet"])
    assert result.exit_code == 2
    assert "needs the 'scale' extra (ray is not installed)" in result.output
    assert not (tmp_path / "m").exists()  # refused before any manifest was built
    result = CliRunner().invoke(app, ["sweep", str(config), "--executor", "dask", "--quiet"])
    assert result.exit_code == 2 and "executor: 'dask' is not one of local, ray" in result.output
