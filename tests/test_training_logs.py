"""Training logs: a sweep's TensorBoard event files (read with tensorboard's own reader), W&B offline
files and an MLflow file store when selected, the extra hint when a library is missing, config errors."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from typer.testing import CliRunner  # noqa: E402

from tsfreq.errors import OptionError  # noqa: E402
from tsfreq.training.harness import logging as runlog  # noqa: E402
from tsfreq.training.harness import parse_config, read_results, registry, run_sweep  # noqa: E402


class TwoTermMLP(torch.nn.Module):
    """e2edriver contract, images ignored: history + command -> 20 future positions, a trunk and a head."""

    def __init__(self, hidden: int = 8) -> None:
        super().__init__()
        self.trunk = torch.nn.Linear(16 * 6 + 4, hidden)
        self.head = torch.nn.Linear(hidden, 40)

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        y = self.head(torch.relu(self.trunk(torch.cat([batch["history"].flatten(1), batch["command"]], 1))))
        return {"trajectory": y.reshape(-1, 20, 2)}


def two_term_loss(batch: dict[str, Any], output: dict[str, Any]) -> torch.Tensor:
    """A combined loss: position error plus a small penalty on the last step, both reported as terms."""
    mask = batch["future_mask"].unsqueeze(-1).float()
    error = ((output["trajectory"] - batch["future"]).square() * mask).mean()
    last = 0.1 * output["trajectory"][:, -1].square().mean()
    output["loss_terms"] = {"position": error, "last": last}
    return error + last


SPEC = registry.register(registry.ModelSpec("test-two-term-mlp", "e2edriver", TwoTermMLP, two_term_loss,
                                            {"tiny": {"hidden": 8}}))


def _config(folder: Path, root: Path, logging: dict[str, Any] | None, hz: list[float], steps: int = 3) -> Path:
    lines = [
        'results = "results.parquet"', "threads = 1", f"hz = {hz}", "seeds = [0]",
        "[[dataset]]", 'name = "pave"', f'root = "{root}"', 'manifests = "manifests"',
        "[[model]]", 'name = "test-two-term-mlp"', 'preset = "tiny"',
        "[protocol]", "lr = 1e-2", "batch_size = 8", f"steps = {steps}", "warmup_steps = 2",
        'lr_schedule = "linear"', "grad_clip = 0.0",
        "[[protocol.param_groups]]", 'match = "head.*"', "lr_mult = 0.5",
    ]
    if logging is not None:
        lines.append("[logging]")
        for key, value in logging.items():
            lines.append(f"{key} = {_toml(value)}")
    path = folder / "sweep.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _toml(value: Any) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    return json.dumps(value)


def _scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def _hparams(folder: Path) -> dict[str, Any]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    events = EventAccumulator(str(folder))
    events.Reload()
    content = events.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"])
    experiment = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"])
    values = {}
    for key, value in start.session_start_info.hparams.items():
        kind = value.WhichOneof("kind")
        values[key] = getattr(value, kind)
    return {"hparams": values, "metrics": [m.name.tag for m in experiment.experiment.metric_infos]}


@pytest.fixture(scope="module")
def default_sweep(pave_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A 2-run sweep through ``tsfreq sweep`` with no [logging] table: TensorBoard, the default."""
    pytest.importorskip("tensorboard")
    from tsfreq.cli import app

    folder = tmp_path_factory.mktemp("logged-sweep")
    config = _config(folder, pave_root, None, [2, 10])
    result = CliRunner().invoke(app, ["sweep", str(config), "--quiet"])
    assert result.exit_code == 0, result.output
    return {"folder": folder, "output": result.output, "rows": read_results(folder / "results.parquet")}


def test_a_two_run_sweep_writes_tensorboard_scalars_per_run(default_sweep: dict[str, Any]) -> None:
    folder = default_sweep["folder"]
    runs = sorted(p.relative_to(folder / "logs").as_posix() for p in (folder / "logs").glob("*/*/*"))
    assert runs == ["pave/test-two-term-mlp@tiny/10Hz_seed0", "pave/test-two-term-mlp@tiny/2Hz_seed0"]
    rows = {r["hz"]: r for r in default_sweep["rows"] if r["schedule"] != "baseline"}
    for run in runs:
        scalars = _scalars(folder / "logs" / run)
        for tag in ("train/loss", "train/loss_position", "train/loss_last", "train/lr/default", "train/lr/head.*",
                    "train/grad_norm", "train/samples_per_s", "train/data_wait_share", "val/loss", "val/ade_3s",
                    "val/fde_3s", "final/ade_3s", "final/val_loss"):
            assert tag in scalars, (run, tag, sorted(scalars))
        assert [s for s, _ in scalars["train/loss"]] == [1, 2, 3]  # one point per optimizer update
        for (_, total), (_, a), (_, b) in zip(scalars["train/loss"], scalars["train/loss_position"],
                                              scalars["train/loss_last"], strict=True):
            assert total == pytest.approx(a + b, rel=1e-5)  # the terms add up to the logged loss
        # warm-up over 2 of 3 updates, then linear decay: the lr of each update, per group
        lrs = [v for _, v in scalars["train/lr/default"]]
        assert lrs == pytest.approx([1e-2 / 3, 2e-2 / 3, 1e-2])
        assert [v for _, v in scalars["train/lr/head.*"]] == pytest.approx([x * 0.5 for x in lrs])
        assert all(v > 0 and math.isfinite(v) for _, v in scalars["train/grad_norm"])
        assert all(v > 0 for _, v in scalars["train/samples_per_s"])
        assert all(0.0 <= v <= 1.0 for _, v in scalars["train/data_wait_share"])
        hz = 2.0 if run.endswith("/2Hz_seed0") else 10.0
        row = rows[hz]
        assert scalars["val/ade_3s"] == [(3, pytest.approx(row["ade_3s"]))]
        assert scalars["train/loss"][-1][1] == pytest.approx(row["final_train_loss"])
        meta = _hparams(folder / "logs" / run)
        assert meta["hparams"]["run_id"] == row["run_id"] and meta["hparams"]["protocol/lr"] == pytest.approx(1e-2)
        assert meta["hparams"]["seed"] == 0 and meta["hparams"]["hz"] == ("2" if hz == 2.0 else "10")
        assert "final/ade_3s" in meta["metrics"] and "final/val_loss" in meta["metrics"]


def test_the_sweep_command_prints_where_the_logs_go(default_sweep: dict[str, Any]) -> None:
    logs = default_sweep["folder"] / "logs"
    output = " ".join(default_sweep["output"].split())  # rich may wrap a long path
    assert f"training logs (tensorboard): {logs}" in output
    assert f"tensorboard --logdir {logs}" in output


def test_a_rerun_replaces_the_runs_event_files(default_sweep: dict[str, Any], pave_root: Path) -> None:
    folder = default_sweep["folder"]
    config = parse_config({"hz": [2], "seeds": [0], "threads": 1,
                           "dataset": [{"name": "pave", "root": str(pave_root), "manifests": "manifests"}],
                           "model": [{"name": "test-two-term-mlp", "preset": "tiny"}],
                           "protocol": {"lr": 1e-2, "batch_size": 8, "steps": 2},
                           "results": "rerun.parquet", "logging": {"dir": "logs"}}, folder)
    summary = run_sweep(config, show_progress=False)  # another protocol: the same (model, hz, seed) folder
    assert summary.logs == str(folder / "logs") and len(summary.ran) == 1
    run = folder / "logs" / "pave" / "test-two-term-mlp@tiny" / "2Hz_seed0"
    assert len(list(run.glob("events.out.tfevents.*"))) == 1
    assert [s for s, _ in _scalars(run)["train/loss"]] == [1, 2]


def test_wandb_offline_and_mlflow_file_store_runs_write_their_files(pave_root: Path, tmp_path: Path) -> None:
    pytest.importorskip("wandb")
    pytest.importorskip("mlflow")
    from mlflow.tracking import MlflowClient

    config = _config(tmp_path, pave_root, {"backends": ["wandb", "mlflow"], "every": 2,
                                           "wandb": {"mode": "offline", "project": "tsfreq-test"},
                                           "mlflow": {"experiment": "tsfreq-test"}}, [10], steps=4)
    summary = run_sweep(config, show_progress=False)
    assert summary.logs == str(tmp_path / "logs") and len(summary.ran) == 1
    run = tmp_path / "logs" / "pave" / "test-two-term-mlp@tiny" / "10Hz_seed0"
    assert not list(run.glob("events.out.tfevents.*"))  # TensorBoard was not selected
    offline = list(run.glob("wandb/offline-run-*/run-*.wandb"))
    assert len(offline) == 1 and offline[0].stat().st_size > 0
    client = MlflowClient(tracking_uri=(tmp_path / "logs" / "mlruns").as_uri())
    experiment = client.get_experiment_by_name("tsfreq-test")
    assert experiment is not None
    (found,) = client.search_runs([experiment.experiment_id])
    assert found.info.run_name == "pave/test-two-term-mlp@tiny/10Hz_seed0" and found.info.status == "FINISHED"
    row = next(r for r in read_results(tmp_path / "results.parquet") if r["schedule"] != "baseline")
    assert found.data.params["run_id"] == row["run_id"] and found.data.params["protocol/batch_size"] == "8"
    assert [m.step for m in client.get_metric_history(found.info.run_id, "train/loss")] == [2, 4]  # every = 2
    assert {"train/loss_position", "train/grad_norm", "train/lr/head._", "val/ade_3s",  # MLflow: no "*"
            "final/ade_3s"} <= set(found.data.metrics)
    assert found.data.metrics["final/ade_3s"] == pytest.approx(row["ade_3s"])


def test_a_selected_backend_that_is_not_installed_is_the_one_line_extra_hint(
        monkeypatch: pytest.MonkeyPatch, pave_root: Path, tmp_path: Path) -> None:
    from tsfreq.cli import app

    real = runlog.installed
    monkeypatch.setattr(runlog, "installed", lambda backend: backend != "wandb" and real(backend))
    config = _config(tmp_path, pave_root, {"backends": ["wandb"]}, [10])
    result = CliRunner().invoke(app, ["sweep", str(config), "--quiet"])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "pip install 'tsfreq[wandb]'" in lines[0] and "Traceback" not in result.output
    assert not (tmp_path / "manifests").exists()  # refused before anything was built


def test_without_tensorboard_the_default_is_no_logs_and_a_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runlog, "installed", lambda backend: False)
    settings = runlog.LogSettings(dir=Path("logs"))
    assert settings.chosen() == ()
    assert runlog.open_run(settings, dataset="pave", model="m", hz="2", seed=0, schedule="epochs", run_id="x",
                           record={}) is runlog.NULL
    line = runlog.logs_line(settings)
    assert line is not None and "pip install 'tsfreq[logs]'" in line
    assert runlog.logs_line(runlog.LogSettings(backends=(), dir=Path("logs"))) is None  # turned off: silent


def test_logging_config_errors_name_the_key(tmp_path: Path) -> None:
    base = {"hz": [2], "dataset": [{"name": "pave"}], "model": [{"name": "test-two-term-mlp"}]}
    for logging, needle in (({"backend": ["tensorboard"]}, "logging.backend"),
                            ({"backends": ["tensorbored"]}, "'tensorbored'"),
                            ({"every": 0}, "logging.every"),
                            ({"wandb": "offline"}, "logging.wandb")):
        with pytest.raises(OptionError, match=needle):
            parse_config({**base, "logging": logging}, tmp_path, "cfg.toml")
    parsed = parse_config({**base, "logging": {"backends": [], "dir": "runs"}}, tmp_path, "cfg.toml").logging
    assert parsed.backends == () and parsed.dir == tmp_path / "runs" and parsed.chosen() == ()


def test_run_folders_stay_inside_the_log_folder(tmp_path: Path) -> None:
    folder = runlog.run_folder(tmp_path, "../pave", "../../etc/x y", "2", 0, "iteration_matched@10Hz")
    assert folder.resolve().parent.parent.parent == tmp_path.resolve()
    assert folder.name == "2Hz_seed0_iteration_matched@10Hz"
    assert runlog.run_folder(tmp_path, "..", ".", "2", 1).relative_to(tmp_path).parts[:2] == ("_", "_")


class _Recorder(runlog._Backend):
    def __init__(self) -> None:
        self.points: list[tuple[int, dict[str, float]]] = []
        self.final: tuple[dict[str, Any], dict[str, float], int] | None = None
        self.closed = False

    def scalars(self, values: dict[str, float], step: int) -> None:
        self.points.append((step, dict(values)))

    def hparams(self, params: dict[str, Any], metrics: dict[str, float], step: int) -> None:
        self.final = (params, metrics, step)

    def close(self) -> None:
        self.closed = True


def test_the_run_log_samples_every_n_updates_and_keeps_evaluation_time_out_of_data_wait() -> None:
    from types import SimpleNamespace

    recorder = _Recorder()
    log = runlog.RunLog([recorder], every=2, params={"protocol/lr": 0.1})
    optimizer = SimpleNamespace(param_groups=[{"name": "default", "lr": 0.1}, {"name": "head.*", "lr": 0.05}])
    log.begin()
    for step in (1, 2, 3, 4):
        import time

        start = time.perf_counter()
        log.update(step, float(step), {"a": step / 2}, optimizer, 1.5, [], 8, start)
        if step == 2:
            log.evaluation(step, {"loss": 0.5, "nan": float("nan")}, "holdout")
    steps = [s for s, _ in recorder.points]
    assert steps == [2, 2, 4]  # updates 1 and 3 are not sampled; the holdout point at 2
    update = recorder.points[0][1]
    assert update["train/loss"] == 2.0 and update["train/loss_a"] == 1.0 and update["train/grad_norm"] == 1.5
    assert update["train/lr/default"] == 0.1 and update["train/lr/head.*"] == 0.05
    assert 0.0 <= update["train/data_wait_share"] <= 1.0 and update["train/samples_per_s"] > 0
    assert recorder.points[1][1] == {"holdout/loss": 0.5}  # a NaN is left out
    log.finish(SimpleNamespace(metrics={"ade_3s": 1.25}, val_loss=0.75, final_train_loss=float("nan"), steps=4,
                               diverged=False))
    assert recorder.final is not None
    params, metrics, step = recorder.final
    assert params == {"protocol/lr": 0.1} and step == 4
    assert metrics == {"final/ade_3s": 1.25, "final/val_loss": 0.75, "final/steps": 4.0, "final/diverged": 0.0}
    log.close()
    assert recorder.closed and not log.active
    runlog.NULL.update(1, 1.0, {}, optimizer, None, [], 1, 0.0)  # writes nothing, needs no gradients
