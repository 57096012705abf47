"""The sweep harness, metrics and report: complete results, resumption, tables that match the results."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import polars as pl
import pytest

torch = pytest.importorskip("torch")

from tsfreq.training.harness import (  # noqa: E402
    parse_config,
    read_results,
    registry,
    run_sweep,
)
from tsfreq.training.harness.metrics import DisplacementAccumulator, ade_fde, horizon_steps  # noqa: E402
from tsfreq.training.harness.report import write_report  # noqa: E402

# --------------------------------------------------------------------------- a tiny test model


class HistoryMLP(torch.nn.Module):
    """e2edriver contract, images ignored: history + command -> 20 future positions (and optional modes)."""

    def __init__(self, hidden: int = 16, modes: int = 0) -> None:
        super().__init__()
        self.modes = modes
        self.net = torch.nn.Sequential(torch.nn.Linear(16 * 6 + 4, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, 20 * 2 * (1 + modes)))

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        y = self.net(torch.cat([batch["history"].flatten(1), batch["command"]], 1))
        out = {"trajectory": y[:, :40].reshape(-1, 20, 2)}
        if self.modes:
            out["modes"] = y[:, 40:].reshape(-1, self.modes, 20, 2)
        return out


def mse(batch: dict[str, Any], output: dict[str, Any]) -> torch.Tensor:
    mask = batch["future_mask"].unsqueeze(-1).float()
    return ((output["trajectory"] - batch["future"]).square() * mask).mean()


SPEC = registry.register(registry.ModelSpec("test-history-mlp", "e2edriver", HistoryMLP, mse,
                                            {"tiny": {"hidden": 8}, "modes": {"hidden": 8, "modes": 2}}))

# --------------------------------------------------------------------------- metrics


def test_ade_fde_match_hand_computed_values() -> None:
    # steps at 1 s; errors per step: 3-4-5 triangle (5), 0, 1, then 2 (beyond H=3)
    target = torch.zeros(1, 4, 2)
    pred = torch.tensor([[[3.0, 4.0], [0.0, 0.0], [1.0, 0.0], [0.0, 2.0]]])
    ade, fde = ade_fde(pred, target, None, 1.0, 3.0)
    assert ade == pytest.approx((5 + 0 + 1) / 3)
    assert fde == pytest.approx(1.0)
    mask = torch.tensor([[True, False, True, True]])  # the masked step leaves the mean
    ade, fde = ade_fde(pred, target, mask, 1.0, 3.0)
    assert ade == pytest.approx((5 + 1) / 2)
    assert fde == pytest.approx(1.0)


def test_fde_leaves_out_samples_masked_at_the_horizon_and_ade_averages_per_sample() -> None:
    target = torch.zeros(2, 2, 2)
    pred = torch.tensor([[[1.0, 0.0], [3.0, 0.0]], [[2.0, 0.0], [4.0, 0.0]]])
    mask = torch.tensor([[True, True], [True, False]])
    acc = DisplacementAccumulator(0.5, 2, (1.0,))
    acc.update(pred[:1], target[:1], mask[:1])  # batching must not matter
    acc.update(pred[1:], target[1:], mask[1:])
    res = acc.result()
    assert res["ade_1s"] == pytest.approx(((1 + 3) / 2 + 2 / 1) / 2)
    assert res["fde_1s"] == pytest.approx(3.0)
    assert "min_ade_1s" not in res


def test_min_over_modes_picks_the_best_mode_per_sample_and_is_reported_separately() -> None:
    target = torch.zeros(1, 2, 2)
    modes = torch.tensor([[[[1.0, 0], [1.0, 0]], [[0.0, 0], [3.0, 0]]]])  # ADE 1, 1.5; FDE 1, 3
    trajectory = modes[:, 1]
    acc = DisplacementAccumulator(1.0, 2, (2.0, 5.0))
    acc.update(trajectory, target, None, modes)
    res = acc.result()
    assert acc.horizons == [2.0]  # 5 s is beyond the last step: not reported
    assert res["ade_2s"] == pytest.approx(1.5) and res["fde_2s"] == pytest.approx(3.0)
    assert res["min_ade_2s"] == pytest.approx(1.0) and res["min_fde_2s"] == pytest.approx(1.0)


def test_a_horizon_between_steps_is_not_reported() -> None:
    assert horizon_steps(0.25, 20, 3.0) == 12
    assert horizon_steps(0.25, 20, 5.0) == 20
    assert horizon_steps(0.4, 20, 3.0) is None
    assert horizon_steps(0.5, 6, 5.0) is None


# --------------------------------------------------------------------------- the sweep


@pytest.fixture(scope="module")
def sweep(pave_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    folder = tmp_path_factory.mktemp("sweep")
    data = {
        "hz": [2, 10], "seeds": [0, 1],
        "dataset": [{"name": "pave", "root": str(pave_root), "manifests": "manifests"}],
        "model": [{"name": "test-history-mlp", "preset": "tiny"}, {"name": "test-history-mlp", "preset": "modes"}],
        "protocol": {"lr": 1e-2, "batch_size": 16, "epochs": 2},
        "iteration_matched": {"reference_hz": 10, "epochs": 2, "pairs": [[2, 4, 10, 2]]},
    }
    config = parse_config(data, folder)
    first = run_sweep(config, show_progress=False)
    return {"config": config, "first": first, "folder": folder, "data": data}


def test_a_sweep_writes_one_complete_row_per_run(sweep: dict[str, Any]) -> None:
    config, first = sweep["config"], sweep["first"]
    rows = [r for r in read_results(config.results) if r["schedule"] != "baseline"]
    # models x seeds x (hz x (epochs, iteration-matched) + the pair's 2 Hz x 4 epochs; its 10 Hz x 2 epochs
    # side is the main schedule's run)
    assert len(rows) == len(first.ran) == 2 * 2 * (2 * 2 + 1)
    for row in rows:
        for column in ("ade_3s", "fde_3s", "ade_5s", "fde_5s", "steps", "samples_seen", "wall_s", "params",
                       "train_hash", "val_hash", "config_hash", "device"):
            assert row[column] is not None, column
        assert math.isfinite(row["ade_3s"]) and row["ade_3s"] > 0
        assert (row["min_ade_3s"] is not None) == (row["model"] == "test-history-mlp@modes")
        assert row["deterministic"] and "thread count" in row["determinism_notes"]
    val_hashes = {r["val_hash"] for r in rows}
    assert len(val_hashes) == 1  # every frequency is evaluated on the same val anchors
    assert len({r["train_hash"] for r in rows}) == 2


def test_iteration_matched_runs_take_the_reference_step_count(sweep: dict[str, Any]) -> None:
    rows = [r for r in read_results(sweep["config"].results) if r["schedule"] != "baseline"]
    matched = [r for r in rows if r["schedule"].startswith("iteration_matched")]
    reference = {r["steps"] for r in matched if r["hz"] == 10.0}
    assert len(reference) == 1 and {r["steps"] for r in matched} == reference
    plain = {r["hz"]: r["steps"] for r in rows if r["schedule"] == "epochs"}
    assert plain[2.0] < plain[10.0]
    paired = [r for r in rows if r["schedule"] == "epochs@4"]
    assert {r["hz"] for r in paired} == {2.0} and all(r["steps"] == 2 * plain[2.0] for r in paired)
    label = "2Hz x 4ep vs 10Hz x 2ep"
    assert all(label in r["pairs"] for r in paired)
    assert all(label in r["pairs"] for r in rows if r["schedule"] == "epochs" and r["hz"] == 10.0)


def test_the_report_has_the_paired_table(sweep: dict[str, Any], tmp_path: Path) -> None:
    files = write_report(sweep["config"].results, tmp_path, plots=False)
    assert files.paired_csv is not None
    paired = pl.read_csv(files.paired_csv)
    assert paired.height == 2 and set(paired["config"]) == {"2 Hz x 4 ep"}
    rows = pl.read_parquet(sweep["config"].results)
    for r in paired.iter_rows(named=True):
        mine = rows.filter((pl.col("model") == r["model"]) & (pl.col("schedule") == "epochs") & (pl.col("hz") == 10.0))
        assert r["vs_ade_3s"] == pytest.approx(mine["ade_3s"].mean())
        assert r["delta_ade_3s_pct"] == pytest.approx(100 * (r["ade_3s"] - r["vs_ade_3s"]) / r["vs_ade_3s"])
    assert "## Iteration-matched pairs" in files.markdown.read_text()


def test_a_second_sweep_skips_every_finished_run(sweep: dict[str, Any]) -> None:
    config = sweep["config"]
    before = Path(config.results).read_bytes()
    again = run_sweep(config, show_progress=False)
    assert again.ran == [] and len(again.skipped) == len(sweep["first"].ran)
    assert Path(config.results).read_bytes() == before


def test_a_run_is_deterministic_for_its_seed(sweep: dict[str, Any], tmp_path: Path) -> None:
    data = dict(sweep["data"], hz=[2], seeds=[1], model=[{"name": "test-history-mlp", "preset": "tiny"}])
    data.pop("iteration_matched")
    data["dataset"] = [dict(data["dataset"][0], manifests=str(sweep["folder"] / "manifests"))]
    run_sweep(parse_config(data, tmp_path), show_progress=False)
    fresh = next(r for r in read_results(tmp_path / "results.parquet") if r["schedule"] != "baseline")
    old = next(r for r in read_results(sweep["config"].results)
               if r["run_id"] == fresh["run_id"])
    assert fresh["ade_3s"] == old["ade_3s"] and fresh["final_train_loss"] == old["final_train_loss"]


def test_changing_the_protocol_reruns_and_replaces_rows(sweep: dict[str, Any], tmp_path: Path) -> None:
    data = dict(sweep["data"], hz=[2], seeds=[0], model=[{"name": "test-history-mlp", "preset": "tiny"}])
    data.pop("iteration_matched")
    data["dataset"] = [dict(data["dataset"][0], manifests=str(sweep["folder"] / "manifests"))]
    run_sweep(parse_config(data, tmp_path), show_progress=False)
    data["protocol"] = dict(data["protocol"], lr=5e-3)
    second = run_sweep(parse_config(data, tmp_path), show_progress=False)
    assert len(second.ran) == 1
    rows = [r for r in read_results(tmp_path / "results.parquet") if r["schedule"] != "baseline"]
    assert len(rows) == 1 and rows[0]["run_id"] == second.ran[0]


def test_the_report_table_matches_the_results_file(sweep: dict[str, Any], tmp_path: Path) -> None:
    results = pl.read_parquet(sweep["config"].results).filter(pl.col("schedule") != "baseline")
    files = write_report(sweep["config"].results, tmp_path)
    summary = pl.read_csv(files.summary_csv)
    expected = results.group_by("dataset", "model", "schedule", "hz").agg(
        pl.col("ade_3s").mean().alias("m"), pl.col("ade_3s").std().alias("s"), pl.col("fde_5s").mean().alias("f"))
    joined = summary.join(expected, on=["dataset", "model", "schedule", "hz"])
    assert joined.height == expected.height == summary.height
    for r in joined.iter_rows(named=True):
        assert r["ade_3s_mean"] == pytest.approx(r["m"])
        assert r["ade_3s_std"] == pytest.approx(r["s"])
        assert r["fde_5s_mean"] == pytest.approx(r["f"])
    best = pl.read_csv(files.best_csv)
    for r in best.iter_rows(named=True):
        group = expected.filter((pl.col("model") == r["model"]) & (pl.col("schedule") == r["schedule"]))
        assert r["best_hz"] == group.sort("m")["hz"][0]
    text = files.markdown.read_text()
    tiny = summary.filter((pl.col("model") == "test-history-mlp@tiny") & (pl.col("schedule") == "epochs")
                          & (pl.col("hz") == 2.0)).row(0, named=True)
    assert f"{tiny['ade_3s_mean']:.3f} ± {tiny['ade_3s_std']:.3f}" in text
    assert len(files.plots) == 6 + 3 and all(p.stat().st_size > 1000 for p in files.plots)


def test_config_errors_name_the_key(tmp_path: Path) -> None:
    from tsfreq.errors import OptionError

    with pytest.raises(OptionError, match="hz"):
        parse_config({"dataset": [{"name": "pave"}], "model": [{"name": "x"}], "hz": []}, tmp_path)
    with pytest.raises(OptionError, match="unknown keys"):
        parse_config({"dataset": [{"name": "pave"}], "model": [{"name": "x"}], "hz": [2], "typo": 1}, tmp_path)
    with pytest.raises(OptionError, match="optimizer"):
        parse_config({"dataset": [{"name": "pave"}], "model": [{"name": "x"}], "hz": [2],
                      "protocol": {"optimizer": "lbfgs"}}, tmp_path)
