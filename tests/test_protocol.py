"""The harness's protocol: accumulation, parameter groups, divergence, baselines, pairs, precision, hooks."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest

torch = pytest.importorskip("torch")

from tsfreq.errors import OptionError  # noqa: E402
from tsfreq.training.harness import registry  # noqa: E402
from tsfreq.training.harness.config import ModelEntry, ParamGroup, TrainProtocol, parse_config  # noqa: E402
from tsfreq.training.harness.evaluation import baseline_metrics, baseline_trajectories  # noqa: E402
from tsfreq.training.harness.iteration import paired_table  # noqa: E402
from tsfreq.training.harness.loop import (  # noqa: E402
    accumulate_gradients,
    build_optimizer,
    resolve_device,
    train_and_evaluate,
)
from tsfreq.training.harness.report import write_report  # noqa: E402
from tsfreq.training.harness.results import read_results  # noqa: E402
from tsfreq.training.harness.sweep import RunPlan, execute  # noqa: E402

CPU = resolve_device("cpu")

# --------------------------------------------------------------------------- a small model and in-memory data


class Linear(torch.nn.Module):
    """e2edriver-shaped batches: history [B, 16, 6] -> 20 future positions; ``counts`` in eval mode."""

    def __init__(self, blow_up_after: int = 0) -> None:
        super().__init__()
        self.backbone = torch.nn.Linear(16 * 6, 8)
        self.head = torch.nn.Linear(8, 40)
        self.frozen = torch.nn.Linear(2, 2)
        self.frozen.requires_grad_(False)
        self.blow_up_after = blow_up_after
        self.calls = 0

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {"trajectory": self.head(torch.tanh(self.backbone(batch["history"].flatten(1))))
                               .view(-1, 20, 2)}
        if self.training:
            self.calls += 1
            if self.blow_up_after and self.calls > self.blow_up_after:
                out["trajectory"] = out["trajectory"] * math.inf
        else:
            out["counts"] = {"generated": int(batch["future"].shape[0]), "malformed": 1}
        return out


def mse(batch: dict[str, Any], output: dict[str, Any]) -> torch.Tensor:
    return (output["trajectory"] - batch["future"]).square().mean()


SPEC = registry.register(registry.ModelSpec("test-linear", "e2edriver", Linear, mse, {"boom": {"blow_up_after": 3}}))


class MemoryData:
    """RunData over fixed random tensors (no manifests): 64 train rows, 24 val rows."""

    future_step_s = 0.25
    future_steps = 20

    def __init__(self, train_rows: int = 64, val_rows: int = 24, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.train = self._make(train_rows, g)
        self.val = self._make(val_rows, g)
        self.train_rows, self.val_rows = train_rows, val_rows
        self.train_hash, self.val_hash = f"train-{seed}-{train_rows}", f"val-{seed}-{val_rows}"
        self.val_hz = 10.0

    @staticmethod
    def _make(n: int, g: Any) -> dict[str, Any]:
        return {"history": torch.randn(n, 16, 6, generator=g), "future": torch.randn(n, 20, 2, generator=g),
                "future_mask": torch.ones(n, 20, dtype=torch.bool)}

    def _batches(self, data: dict[str, Any], order: np.ndarray, batch_size: int) -> Iterator[dict[str, Any]]:
        for start in range(0, len(order), batch_size):
            idx = torch.from_numpy(order[start:start + batch_size])
            yield {k: v[idx] for k, v in data.items()}

    def train_batches(self, epoch: int, batch_size: int, seed: int, num_workers: int) -> Iterable[dict[str, Any]]:
        return self._batches(self.train, np.arange(self.train_rows), batch_size)

    def val_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]:
        return self._batches(self.val, np.arange(self.val_rows), batch_size)

    def holdout_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]:
        return self._batches(self.train, np.arange(16), batch_size)


def _plans(model: ModelEntry, data: MemoryData, hz: list[float], seeds: list[int], epochs: float = 1.0
           ) -> list[RunPlan]:
    return [RunPlan("mem", model, f, s, "epochs", epochs, None, lambda: data) for f in hz for s in seeds]


# --------------------------------------------------------------------------- accumulation


def test_batch_16_x_1_gives_the_gradients_of_batch_4_x_4() -> None:
    data = MemoryData()
    batch = next(iter(data.train_batches(0, 16, 0, 0)))
    torch.manual_seed(0)
    model = Linear()
    model.zero_grad()
    whole = accumulate_gradients(model, mse, [batch], CPU)
    grads = [p.grad.clone() for p in model.parameters() if p.requires_grad]
    model.zero_grad()
    micro = [{k: v[i:i + 4] for k, v in batch.items()} for i in range(0, 16, 4)]
    parts = accumulate_gradients(model, mse, micro, CPU)
    assert parts == pytest.approx(whole, rel=1e-6)
    for a, p in zip(grads, [p for p in model.parameters() if p.requires_grad], strict=True):
        torch.testing.assert_close(p.grad, a, rtol=1e-5, atol=1e-7)


def test_accumulated_runs_take_the_same_updates_as_the_effective_batch() -> None:
    data = MemoryData()
    plain = train_and_evaluate(SPEC, {}, data, TrainProtocol(optimizer="sgd", lr=0.1, batch_size=16, epochs=1), 0,
                               CPU)
    accumulated = train_and_evaluate(SPEC, {}, data, TrainProtocol(optimizer="sgd", lr=0.1, batch_size=4,
                                                                   effective_batch_size=16, epochs=1), 0, CPU)
    assert plain.steps == accumulated.steps == 4 and accumulated.samples_seen == 64
    assert accumulated.metrics["ade_3s"] == pytest.approx(plain.metrics["ade_3s"], rel=1e-5)
    with pytest.raises(OptionError, match="multiple of batch_size"):
        TrainProtocol(batch_size=4, effective_batch_size=10)


# --------------------------------------------------------------------------- parameter groups


def test_parameter_groups_get_their_learning_rates_and_frozen_parameters_are_left_out() -> None:
    protocol = TrainProtocol(lr=2e-4, weight_decay=0.01,
                             param_groups=(ParamGroup("backbone.*", lr_mult=0.1, weight_decay=0.0),))
    model = Linear()
    optimizer = build_optimizer(model, protocol)
    groups = {g["name"]: g for g in optimizer.param_groups}
    assert groups["backbone.*"]["lr"] == pytest.approx(2e-5) and groups["backbone.*"]["weight_decay"] == 0.0
    assert groups["default"]["lr"] == pytest.approx(2e-4) and groups["default"]["weight_decay"] == 0.01
    ids = {id(p) for g in optimizer.param_groups for p in g["params"]}
    assert ids == {id(p) for p in [*model.backbone.parameters(), *model.head.parameters()]}


def test_the_tiny_ssr_config_trains_the_backbone_at_a_tenth() -> None:
    config_path = Path(__file__).resolve().parents[1] / "configs" / "pave-tiny-ssr.toml"
    from tsfreq.training.harness.config import load_config

    config = load_config(config_path)
    spec = registry.get("tiny-ssr")
    model = spec.factory(**spec.presets["cpu"])
    optimizer = build_optimizer(model, config.protocol)
    by_name = {g["name"]: g for g in optimizer.param_groups}
    assert by_name["backbone.*"]["lr"] == pytest.approx(config.protocol.lr * 0.1)
    backbone = {id(p) for p in model.backbone.parameters()}
    assert {id(p) for p in by_name["backbone.*"]["params"]} == backbone
    assert not backbone & {id(p) for p in by_name["default"]["params"]}


# --------------------------------------------------------------------------- divergence


def test_a_diverged_run_is_marked_excluded_and_not_rerun_unless_asked(tmp_path: Path) -> None:
    data = MemoryData()
    good, boom = ModelEntry("test-linear", label="lin"), ModelEntry("test-linear", "boom", label="lin")
    results = tmp_path / "results.parquet"
    protocol = TrainProtocol(lr=0.01, batch_size=8, epochs=1)
    plans = [RunPlan("mem", good, 10.0, 0, "epochs", 1.0, None, lambda: data),
             RunPlan("mem", boom, 10.0, 1, "epochs", 1.0, None, lambda: data),
             RunPlan("mem", good, 10.0, 2, "epochs", 1.0, None, lambda: data)]
    first = execute(plans, protocol, results, show_progress=False)
    assert len(first.ran) == 3 and len(first.diverged) == 1  # the sweep went on after the divergence
    rows = {r["seed"]: r for r in read_results(results) if r["schedule"] == "epochs"}
    assert rows[1]["diverged"] and "update 4" in rows[1]["diverged_reason"] and rows[1]["ade_3s"] is None
    assert not rows[0]["diverged"] and rows[0]["ade_3s"] is not None
    again = execute(plans, protocol, results, show_progress=False)
    assert again.ran == [] and len(again.skipped) == 3
    forced = execute(plans, protocol, results, show_progress=False, rerun_diverged=True)
    assert forced.ran == [rows[1]["run_id"]]
    files = write_report(results, tmp_path / "report", plots=False)
    summary = pl.read_csv(files.summary_csv)
    row = summary.row(0, named=True)
    assert row["excluded"] == 1 and row["seeds"] == 2
    assert row["ade_3s_mean"] == pytest.approx((rows[0]["ade_3s"] + rows[2]["ade_3s"]) / 2)
    assert "†1" in files.markdown.read_text()


def test_a_loss_above_the_bound_is_a_divergence() -> None:
    outcome = train_and_evaluate(SPEC, {}, MemoryData(), TrainProtocol(lr=0.01, batch_size=8, max_loss=1e-3), 0, CPU)
    assert outcome.diverged and outcome.steps == 0 and "bound 0.001" in outcome.diverged_reason


# --------------------------------------------------------------------------- baselines


def test_baselines_match_a_hand_computation() -> None:
    # two anchors, 1 s steps, 3 steps; velocity (1, 0) and acceleration (2, 0) at t
    velocity = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    acceleration = torch.tensor([[2.0, 0.0], [0.0, 0.0]])
    preds = baseline_trajectories(velocity, acceleration, 1.0, 3)
    torch.testing.assert_close(preds["constant-acceleration"][0],
                               torch.tensor([[2.0, 0.0], [6.0, 0.0], [12.0, 0.0]], dtype=torch.float64))

    class Data:
        future_step_s, future_steps = 1.0, 3

        def val_batches(self, batch_size: int, num_workers: int) -> list[dict[str, Any]]:
            history = torch.zeros(2, 16, 6)
            history[:, -1, 2:4] = velocity
            history[:, -1, 4:6] = acceleration
            # the truth: anchor 0 drives at constant 1 m/s, anchor 1 stands still
            future = torch.tensor([[[1.0, 0], [2.0, 0], [3.0, 0]], [[0.0, 0], [0.0, 0], [0.0, 0]]])
            return [{"history": history, "future": future, "future_mask": torch.ones(2, 3, dtype=torch.bool)}]

    metrics = baseline_metrics("e2edriver", Data())
    assert metrics is not None
    # constant velocity: anchor 0 exact; anchor 1 errors 2, 4, 6 -> ADE 4, FDE 6
    assert metrics["constant-velocity"]["ade_3s"] == pytest.approx((0 + 4) / 2)
    assert metrics["constant-velocity"]["fde_3s"] == pytest.approx((0 + 6) / 2)
    # constant acceleration: anchor 0 errors 1, 4, 9 -> ADE 14/3, FDE 9; anchor 1 as constant velocity
    assert metrics["constant-acceleration"]["ade_3s"] == pytest.approx((14 / 3 + 4) / 2)
    # standing still: anchor 0 errors 1, 2, 3 -> ADE 2, FDE 3; anchor 1 exact
    assert metrics["standing-still"]["ade_3s"] == pytest.approx(1.0)
    assert metrics["standing-still"]["fde_3s"] == pytest.approx(1.5)
    assert baseline_metrics("no-such-contract", Data()) is None


def test_every_report_shows_the_baselines_and_flags_models_that_do_not_beat_constant_velocity(tmp_path: Path) -> None:
    data = MemoryData()  # random futures: nothing beats anything, a model is flagged when it loses to CV
    results = tmp_path / "results.parquet"
    execute(_plans(ModelEntry("test-linear", label="lin"), data, [5.0, 10.0], [0]),
            TrainProtocol(lr=0.01, batch_size=8), results, show_progress=False)
    rows = read_results(results)
    baselines = {r["model"]: r for r in rows if r["schedule"] == "baseline"}
    assert set(baselines) == {"standing-still", "constant-velocity", "constant-acceleration"}
    assert all(r["val_hash"] == data.val_hash for r in baselines.values())
    files = write_report(results, tmp_path / "report", plots=False)
    best = pl.read_csv(files.best_csv).row(0, named=True)
    assert best["cv_ade_3s"] == pytest.approx(baselines["constant-velocity"]["ade_3s"])
    assert best["beats_cv"] == (best["value"] < best["cv_ade_3s"])
    text = files.markdown.read_text()
    assert "## Baselines (same val anchors)" in text and "constant-acceleration" in text
    if not best["beats_cv"]:
        assert "does not beat constant velocity" in text


# --------------------------------------------------------------------------- the paired table


def test_the_paired_table_matches_a_hand_computed_example() -> None:
    pair = json.dumps(["6Hz x 8ep vs 10Hz x 5ep"])
    rows = [
        # 6 Hz x 8 epochs, two seeds; 10 Hz x 5 epochs, two seeds (one diverged: left out)
        {"dataset": "d", "model": "m", "hz": 6.0, "epochs": 8.0, "seed": 0, "steps": 96, "ade_3s": 1.0,
         "fde_3s": 2.0, "ade_5s": 3.0, "fde_5s": 6.0, "pairs": pair, "diverged": False},
        {"dataset": "d", "model": "m", "hz": 6.0, "epochs": 8.0, "seed": 1, "steps": 96, "ade_3s": 1.2,
         "fde_3s": 2.2, "ade_5s": 3.2, "fde_5s": 6.2, "pairs": pair, "diverged": False},
        {"dataset": "d", "model": "m", "hz": 10.0, "epochs": 5.0, "seed": 0, "steps": 100, "ade_3s": 1.25,
         "fde_3s": 2.5, "ade_5s": 3.5, "fde_5s": 7.0, "pairs": pair, "diverged": False},
        {"dataset": "d", "model": "m", "hz": 10.0, "epochs": 5.0, "seed": 1, "steps": 100, "ade_3s": None,
         "fde_3s": None, "ade_5s": None, "fde_5s": None, "pairs": pair, "diverged": True},
        {"dataset": "d", "model": "m", "hz": 2.0, "epochs": 5.0, "seed": 0, "steps": 20, "ade_3s": 9.0,
         "fde_3s": 9.0, "ade_5s": 9.0, "fde_5s": 9.0, "pairs": "[]", "diverged": False},
    ]
    table = paired_table(pl.DataFrame(rows))
    assert table.height == 1
    r = table.row(0, named=True)
    assert r["config"] == "6 Hz x 8 ep" and r["vs_config"] == "10 Hz x 5 ep"
    assert r["seeds"] == 2 and r["vs_seeds"] == 1 and r["updates"] == 96 and r["vs_updates"] == 100
    assert r["ade_3s"] == pytest.approx(1.1) and r["vs_ade_3s"] == pytest.approx(1.25)
    assert r["delta_ade_3s_pct"] == pytest.approx(100 * (1.1 - 1.25) / 1.25)  # -12 %
    assert r["delta_fde_3s_pct"] == pytest.approx(100 * (2.1 - 2.5) / 2.5)  # -16 %
    assert r["delta_ade_5s_pct"] == pytest.approx(100 * (3.1 - 3.5) / 3.5)
    assert r["delta_fde_5s_pct"] == pytest.approx(100 * (6.1 - 7.0) / 7.0)


def test_pairs_parse_from_the_config_and_name_the_file(tmp_path: Path) -> None:
    base = {"dataset": [{"name": "pave"}], "model": [{"name": "test-linear"}], "hz": [10]}
    config = parse_config({**base, "iteration_matched": {"pairs": [[6, 8, 10, 5]]}}, tmp_path, tmp_path / "s.toml")
    assert config.iteration_matched is not None
    assert [p.label for p in config.iteration_matched.pairs] == ["6Hz x 8ep vs 10Hz x 5ep"]
    with pytest.raises(OptionError, match=r"s\.toml: iteration_matched\.pairs"):
        parse_config({**base, "iteration_matched": {"pairs": [[6, 8, 10]]}}, tmp_path, tmp_path / "s.toml")
    with pytest.raises(OptionError, match=r"s\.toml: unknown keys protocol\.lr_mul"):
        parse_config({**base, "protocol": {"lr_mul": 2}}, tmp_path, tmp_path / "s.toml")
    with pytest.raises(OptionError, match=r"s\.toml: protocol\.precision"):
        parse_config({**base, "protocol": {"precision": "fp8"}}, tmp_path, tmp_path / "s.toml")
    with pytest.raises(OptionError, match=r"s\.toml: model 'nope'"):
        parse_config({**base, "model": [{"name": "nope"}]}, tmp_path, tmp_path / "s.toml")


# --------------------------------------------------------------------------- precision, hooks


def test_bf16_autocast_runs_on_the_cpu_and_fp16_needs_cuda() -> None:
    data = MemoryData()
    outcome = train_and_evaluate(SPEC, {}, data, TrainProtocol(lr=0.01, batch_size=16, precision="bf16"), 0, CPU)
    assert not outcome.diverged and math.isfinite(outcome.metrics["ade_3s"])
    if not torch.cuda.is_available():
        with pytest.raises(OptionError, match="fp16"):
            train_and_evaluate(SPEC, {}, data, TrainProtocol(precision="fp16"), 0, CPU)


def test_model_counts_are_summed_into_the_results_row(tmp_path: Path) -> None:
    data = MemoryData(val_rows=24)
    results = tmp_path / "results.parquet"
    execute(_plans(ModelEntry("test-linear", label="lin"), data, [10.0], [0]), TrainProtocol(eval_batch_size=10),
            results, show_progress=False)
    row = next(r for r in read_results(results) if r["schedule"] == "epochs")
    assert json.loads(row["eval_counts"]) == {"generated": 24, "malformed": 3}  # 3 val batches of <= 10
    text = write_report(results, tmp_path / "report", plots=False).markdown.read_text()
    assert "generated: 24, malformed: 3" in text


def test_early_stopping_restores_the_best_holdout_weights() -> None:
    protocol = TrainProtocol(lr=0.5, batch_size=8, steps=40, eval_every=4, early_stopping=2)
    outcome = train_and_evaluate(SPEC, {}, MemoryData(), protocol, 0, CPU, steps=40)
    assert outcome.best_step is not None and outcome.best_step % 4 == 0 and outcome.holdout_loss is not None
    with pytest.raises(OptionError, match="eval_every"):
        TrainProtocol(early_stopping=2)


# --------------------------------------------------------------------------- user contracts, the collate hook


COLLATED: list[int] = []


def _counting_collate(params: dict[str, Any]) -> Any:
    from tsfreq.training.data.datasets import collate

    def run(samples: Any) -> dict[str, Any]:
        COLLATED.append(len(samples))
        return collate(samples)

    return run


@dataclass(frozen=True)
class _SpecWithCollate(registry.ModelSpec):
    collate: Any = None  # interfaces.md 1 (the field helper "auto" adds to ModelSpec)


COLLATE_SPEC = registry.register(_SpecWithCollate("test-linear-collate", "e2edriver", Linear, mse,
                                                  collate=_counting_collate))


def test_a_user_contract_of_the_family_is_sweepable_and_the_collate_hook_is_used(pave_root: Path,
                                                                                 tmp_path: Path) -> None:
    from tsfreq.training.harness.sweep import run_sweep

    contracts = tmp_path / "contracts.toml"
    contracts.write_text('[mine]\nextends = "e2edriver"\ndescription = "e2edriver, mine"\n')
    data = {"hz": [10], "seeds": [0],
            "dataset": [{"name": "pave", "root": str(pave_root), "manifests": "m", "contracts": "contracts.toml"}],
            "model": [{"name": "test-linear-collate", "contract": "mine"}],
            "protocol": {"lr": 1e-2, "batch_size": 16, "steps": 2}}
    COLLATED.clear()
    summary = run_sweep(parse_config(data, tmp_path, tmp_path / "sweep.toml"), show_progress=False)
    assert len(summary.ran) == 1 and COLLATED  # train and val batches went through the model's collate
    row = next(r for r in read_results(tmp_path / "results.parquet") if r["schedule"] == "epochs")
    assert row["contract"] == "mine" and row["ade_3s"] is not None
    assert row["train_dropped"] is not None and row["val_hz"] == 10.0
    with pytest.raises(OptionError, match="not of test-linear-collate's family"):
        other = dict(data, dataset=[dict(data["dataset"][0], contracts=None)])
        other["dataset"][0].pop("contracts")
        parse_config(other, tmp_path, tmp_path / "sweep.toml")


def test_the_keyframe_share_of_a_nuscenes_partition(tmp_path: Path) -> None:
    from tsfreq.training.harness.sweep import keyframe_fraction

    def frame(uris: list[str], offset: float = 0.0) -> dict[str, Any]:
        return {"offset_s": offset, "cameras": [{"uri": u} for u in uris]}

    rows = [  # anchor 0 on a keyframe (its earlier context frame is a sweep: only t counts), anchor 1 is not
        {"dataset": "nuscenes", "context_frames": [frame(["sweeps/CAM_FRONT/a.jpg"], -0.5),
                                                   frame(["samples/CAM_FRONT/b.jpg", "samples/CAM_BACK/c.jpg"])]},
        {"dataset": "nuscenes", "context_frames": [frame(["samples/CAM_FRONT/d.jpg", "sweeps/CAM_BACK/e.jpg"])]},
    ]
    pl.DataFrame(rows).write_parquet(tmp_path / "manifest.parquet")
    assert keyframe_fraction(tmp_path) == pytest.approx(0.5)
    pl.DataFrame([dict(rows[0], dataset="pave")]).write_parquet(tmp_path / "manifest.parquet")
    assert keyframe_fraction(tmp_path) is None
    # in a manifest folder the dataset is a key of the path, not a column of the file
    for dataset, expected in (("nuscenes", 0.5), ("pave", None)):
        folder = tmp_path / "out" / f"dataset={dataset}/model=e2edriver/split=train/hz=2"
        folder.mkdir(parents=True)
        pl.DataFrame([{"context_frames": r["context_frames"]} for r in rows]).write_parquet(folder / "manifest.parquet")
        assert keyframe_fraction(folder) == (pytest.approx(expected) if expected else None)


def test_on_the_nuscenes_sample_the_2hz_grid_lands_on_keyframes_only(tmp_path: Path) -> None:
    from tsfreq.manifests.builder import BuildOptions, build_manifests, partition_path
    from tsfreq.training.harness.sweep import keyframe_fraction

    build_manifests(BuildOptions("nuscenes", [2.0, 12.0], tmp_path, models=["e2edriver"]))
    two = keyframe_fraction(tmp_path / partition_path("nuscenes", "e2edriver", "train", 2.0))
    twelve = keyframe_fraction(tmp_path / partition_path("nuscenes", "e2edriver", "train", 12.0))
    assert two == 1.0
    assert twelve is not None and 0.0 < twelve < 0.5  # keyframes come at 2 Hz among 12 Hz camera frames


def test_the_report_needs_no_torch(tmp_path: Path) -> None:
    import subprocess
    import sys

    results = tmp_path / "results.parquet"
    execute(_plans(ModelEntry("test-linear", label="lin"), MemoryData(), [5.0, 10.0], [0]), TrainProtocol(),
            results, show_progress=False)
    code = ("import sys; sys.modules['torch'] = None\n"  # any import of torch now fails
            "from tsfreq.training.harness.report import write_report\n"
            f"write_report({str(results)!r}, {str(tmp_path / 'r')!r}, plots=False)\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
    assert (tmp_path / "r" / "report.md").read_text().startswith("# Frequency response")
