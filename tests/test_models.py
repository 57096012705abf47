"""tsfreq.training.models: losses against hand-computed values, camera projection, the three
reference models on real manifest batches, evaluation heads, parameter counts, init_from, CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from typer.testing import CliRunner  # noqa: E402

from tsfreq.errors import InputError, OptionError  # noqa: E402
from tsfreq.training.data.datasets import ManifestDataset, collate  # noqa: E402
from tsfreq.training.harness import registry  # noqa: E402
from tsfreq.training.harness.metrics import DisplacementAccumulator  # noqa: E402
from tsfreq.training.models import STUDY_PARAMETERS, parameter_count  # noqa: E402
from tsfreq.training.models.layers import TrajectoryHead, project_to_cameras  # noqa: E402
from tsfreq.training.models.losses import (  # noqa: E402
    bev_reconstruction_loss,
    command_l1_loss,
    gmm_nll,
    head_loss,
    mse_loss,
    tiny_ssr_loss,
    wta_loss,
)
from tsfreq.training.models.weights import load_weights  # noqa: E402

MODELS = ("e2edriver", "bev-e2edriver", "tiny-ssr")
LOG_2PI = math.log(2 * math.pi)


def t(values: Any) -> Any:
    return torch.tensor(values, dtype=torch.float32)


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Any:
    """One intra-op thread: the models are tiny, and on shared cores torch's thread pool spins."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --------------------------------------------------------------------------- losses by hand


def test_mse_leaves_masked_steps_out() -> None:
    pred = t([[[1.0, 2.0], [100.0, 100.0]]])
    target = torch.zeros(1, 2, 2)
    assert mse_loss(pred, target, torch.tensor([[True, False]])).item() == pytest.approx((1 + 4) / 2)
    assert mse_loss(pred, target, torch.tensor([[False, False]])).item() == 0.0


def test_gmm_nll_is_the_log_sum_exp_over_whole_trajectories() -> None:
    # two components, one valid step (the second is masked and wild), target (1, 0)
    means = t([[[[0.0, 0.0], [50.0, 50.0]], [[1.0, 1.0], [-50.0, 9.0]]]])  # [B=1, K=2, T=2, 2]
    sigmas = t([[[[1.0, 1.0], [0.1, 0.1]], [[2.0, 2.0], [0.1, 0.1]]]])
    logits = t([[0.0, math.log(3.0)]])  # pi = 0.25, 0.75
    target = t([[[1.0, 0.0], [0.0, 0.0]]])
    mask = torch.tensor([[True, False]])
    log_n0 = (-0.5 * 1.0 - 0.5 * LOG_2PI) + (-0.5 * LOG_2PI)  # z = (1, 0), sigma 1
    log_n1 = (-math.log(2) - 0.5 * LOG_2PI) + (-0.5 * 0.25 - math.log(2) - 0.5 * LOG_2PI)  # z = (0, -0.5), sigma 2
    expected = -math.log(0.25 * math.exp(log_n0) + 0.75 * math.exp(log_n1))
    assert gmm_nll(means, sigmas, logits, target, mask).item() == pytest.approx(expected, rel=1e-5)


def test_gmm_nll_sums_log_densities_over_steps_before_mixing() -> None:
    # per-step mixing would give another value: check against the trajectory-level formula
    means = t([[[[0.0, 0.0], [0.0, 0.0]], [[2.0, 0.0], [2.0, 0.0]]]])
    sigmas = torch.ones(1, 2, 2, 2)
    logits = torch.zeros(1, 2)
    target = t([[[0.0, 0.0], [2.0, 0.0]]])  # step 1 near component 0, step 2 near component 1
    per_comp = [-(0.0 + 2.0) - 2 * LOG_2PI, -(2.0 + 0.0) - 2 * LOG_2PI]  # sum_t sum_d of log N
    expected = -math.log(0.5 * math.exp(per_comp[0]) + 0.5 * math.exp(per_comp[1]))
    assert gmm_nll(means, sigmas, logits, target).item() == pytest.approx(expected, rel=1e-5)


def test_wta_regresses_the_winner_and_classifies_it() -> None:
    modes = t([[[[0.0, 0.0]], [[2.0, 2.0]]]])  # [B=1, M=2, T=1, 2]
    logits = t([[1.0, 0.0]])
    target = t([[[1.8, 2.1]]])
    expected = (0.2**2 + 0.1**2) / 2 + math.log(1 + math.e)  # winner 1; -log softmax(1, 0)[1]
    assert wta_loss(modes, logits, target).item() == pytest.approx(expected, rel=1e-5)
    assert wta_loss(modes, logits, target, class_weight=0.0).item() == pytest.approx(0.025, rel=1e-4)


def test_command_l1_uses_only_the_commanded_trajectory() -> None:
    per_command = t([[[[1.0, 1.0], [9.0, 9.0]], [[3.0, -1.0], [9.0, 9.0]]]])  # [B=1, C=2, T=2, 2]
    target = torch.zeros(1, 2, 2)
    mask = torch.tensor([[True, False]])
    assert command_l1_loss(per_command, t([[0.0, 1.0]]), target, mask).item() == pytest.approx((3 + 1) / 2)
    assert command_l1_loss(per_command, t([[1.0, 0.0]]), target, mask).item() == pytest.approx(1.0)


def test_bev_reconstruction_is_mse_with_the_target_detached() -> None:
    predicted = torch.zeros(1, 2, 1, 1, requires_grad=True)
    target = t([[[[1.0]], [[3.0]]]]).requires_grad_(True)
    loss = bev_reconstruction_loss(predicted, target)
    assert loss.item() == pytest.approx((1 + 9) / 2)
    loss.backward()
    assert target.grad is None and predicted.grad is not None


def test_tiny_ssr_loss_adds_the_weighted_reconstruction() -> None:
    batch = {"command": t([[1.0, 0.0]]), "future": torch.zeros(1, 1, 2), "future_mask": torch.tensor([[True]])}
    output = {"per_command": t([[[[2.0, 0.0]], [[5.0, 5.0]]]]), "bev_predicted": torch.zeros(1, 1, 1, 1),
              "bev_target": torch.full((1, 1, 1, 1), 2.0)}
    assert tiny_ssr_loss(batch, output).item() == pytest.approx(1.0 + 4.0)
    assert tiny_ssr_loss(batch, output, recon_weight=0.5).item() == pytest.approx(1.0 + 2.0)


def test_head_loss_dispatches_on_the_head_output() -> None:
    batch = {"future": torch.zeros(1, 1, 2), "future_mask": torch.tensor([[True]])}
    det = {"trajectory": t([[[1.0, 1.0]]])}
    assert head_loss(batch, det).item() == pytest.approx(1.0)
    multi = {"trajectory": t([[[1.0, 1.0]]]), "modes": t([[[[1.0, 1.0]], [[3.0, 3.0]]]]), "mode_logits": t([[0.0, 0.0]])}
    assert head_loss(batch, multi).item() == pytest.approx(1.0 + math.log(2), rel=1e-5)
    gmm = {**multi, "sigmas": torch.ones(1, 2, 1, 2)}
    assert head_loss(batch, gmm).item() == pytest.approx(gmm_nll(multi["modes"], gmm["sigmas"],
                                                                 multi["mode_logits"], batch["future"]).item())


# --------------------------------------------------------------------------- camera geometry


def _front_camera() -> tuple[Any, Any]:
    """A 16x12 camera at (1, 0, 1.5) looking along ego x (optical: x right = -y ego, y down = -z ego)."""
    k = t([[10.0, 0.0, 7.5], [0.0, 10.0, 5.5], [0.0, 0.0, 1.0]])
    e = torch.eye(4)
    e[:3, :3] = t([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    e[:3, 3] = t([1.0, 0.0, 1.5])
    return k[None, None], e[None, None]


def test_projection_hits_the_image_centre_and_masks_points_behind_outside_and_in_padding() -> None:
    k, e = _front_camera()
    points = t([[11.0, 0.0, 1.5],  # straight ahead: the principal point
                [-9.0, 0.0, 1.5],  # behind the camera
                [2.0, 30.0, 1.5],  # far left: outside the image
                [11.0, -7.0, 1.5]])  # right: u = 7.5 + 10 * 0.7 = 14.5, inside 16 but not inside a valid width 10
    grid, valid = project_to_cameras(points, k, e, torch.tensor([[[12, 16]]]), (12, 16))
    assert valid[0, 0].tolist() == [True, False, False, True]
    assert grid[0, 0, 0].tolist() == pytest.approx([(2 * 7.5 + 1) / 16 - 1, (2 * 5.5 + 1) / 12 - 1])
    _, valid = project_to_cameras(points, k, e, torch.tensor([[[12, 10]]]), (12, 16))
    assert valid[0, 0].tolist() == [True, False, False, False]


# --------------------------------------------------------------------------- real batches


@pytest.fixture(scope="module")
def batches(pave_root: Path, build_factory: Any) -> dict[str, dict[str, Any]]:
    """One 6-sample batch per contract from the bundled PAVE sample at 10 Hz."""
    out = build_factory("pave", [10.0])
    found = {}
    for model in MODELS:
        ds = ManifestDataset(out / f"dataset=pave/model={model}/split=train/hz=10", pave_root)
        found[model] = collate(ds.__getitems__(list(range(0, 60, 10))))
    return found


CASES = [("e2edriver", "cpu"), ("e2edriver", "cpu-gmm"), ("e2edriver", "cpu-multimodal"),
         ("bev-e2edriver", "cpu"), ("bev-e2edriver", "cpu-multimodal"), ("tiny-ssr", "cpu")]


def _model(name: str, preset: str, seed: int = 0) -> tuple[Any, Any]:
    torch.manual_seed(seed)
    spec = registry.get(name)
    return spec, spec.factory(**spec.presets[preset])


@pytest.mark.parametrize(("name", "preset"), CASES)
def test_forward_backward_on_a_real_batch(name: str, preset: str, batches: dict[str, dict[str, Any]]) -> None:
    spec, model = _model(name, preset)
    batch = batches[spec.contract]
    out = model(batch)
    b, steps = batch["future"].shape[:2]
    assert out["trajectory"].shape == (b, steps, 2)
    if "modes" in out:
        assert out["modes"].shape == (b, 4, steps, 2) and out["mode_logits"].shape == (b, 4)
    loss = spec.loss(batch, out)
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0


@pytest.mark.parametrize(("name", "preset"), CASES)
def test_loss_decreases_over_a_few_steps_on_a_fixed_batch(name: str, preset: str,
                                                          batches: dict[str, dict[str, Any]]) -> None:
    spec, model = _model(name, preset)
    batch = batches[spec.contract]
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(8):
        loss = spec.loss(batch, model(batch))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0], losses


def test_tiny_ssr_trajectory_follows_the_command_and_the_world_model_has_a_detached_target(
        batches: dict[str, dict[str, Any]]) -> None:
    _, model = _model("tiny-ssr", "cpu")
    batch = batches["tiny-ssr"]
    out = model(batch)
    chosen = batch["command"].argmax(-1)
    assert torch.equal(out["trajectory"], out["per_command"][torch.arange(len(chosen)), chosen])
    assert out["bev_predicted"].shape == out["bev_target"].shape and not out["bev_target"].requires_grad
    assert "modes" not in out  # per-command plans are not modes: no min-over-modes on them
    without = model({k: v for k, v in batch.items() if k != "recon_images"})
    assert "bev_target" not in without


def test_bev_model_without_calibration_says_which_contract_to_use(batches: dict[str, dict[str, Any]]) -> None:
    _, model = _model("bev-e2edriver", "cpu")
    with pytest.raises(OptionError, match="bev-e2edriver contract"):
        model(batches["e2edriver"])


# --------------------------------------------------------------------------- evaluation


def test_the_combined_head_trains_all_three_heads_with_the_weighted_loss() -> None:
    from tsfreq.training.models.losses import gmm_nll, head_loss, mse_loss, wta_loss

    torch.manual_seed(0)
    head = TrajectoryHead("combined", 8, 16, steps=3, modes=4, loss_weights=(1.0, 0.5, 2.0))
    out = head(torch.randn(5, 8))
    batch = {"future": torch.randn(5, 3, 2), "future_mask": torch.ones(5, 3, dtype=torch.bool)}
    target, mask = batch["future"], batch["future_mask"]
    expected = (mse_loss(out["trajectory"], target, mask)
                + 0.5 * gmm_nll(out["gmm_modes"], out["gmm_sigmas"], out["gmm_logits"], target, mask)
                + 2.0 * wta_loss(out["modes"], out["mode_logits"], target, mask))
    loss = head_loss(batch, out)
    torch.testing.assert_close(loss, expected)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
    spec = registry.get("e2edriver")
    assert spec.presets["cpu-combined"]["head"] == "combined"
    with pytest.raises(OptionError, match="loss_weights"):
        TrajectoryHead("combined", 8, 16, steps=3, loss_weights=(1.0, -1.0, 1.0))


def test_heads_return_the_most_likely_mode_as_the_trajectory() -> None:
    for kind in ("gmm", "multimodal"):
        head = TrajectoryHead(kind, 8, 16, steps=3, modes=4)
        out = head(torch.randn(5, 8))
        best = out["mode_logits"].argmax(-1)
        assert torch.equal(out["trajectory"], out["modes"][torch.arange(5), best])
        assert ("sigmas" in out) == (kind == "gmm")


def test_evaluation_scores_the_most_likely_trajectory_and_min_over_modes_separately(
        batches: dict[str, dict[str, Any]]) -> None:
    """The harness's accumulator on a trained-for-nothing multi-modal model: ``trajectory`` is the
    argmax mode, its ADE is reported as ade_*, and min_ade_* (never larger) only beside it."""
    _, model = _model("e2edriver", "cpu-multimodal")
    model.eval()
    batch = batches["e2edriver"]
    with torch.no_grad():
        out = model(batch)
    best = out["mode_logits"].argmax(-1)
    assert torch.equal(out["trajectory"], out["modes"][torch.arange(len(best)), best])
    acc = DisplacementAccumulator(0.25, batch["future"].shape[1])
    acc.update(out["trajectory"], batch["future"], batch["future_mask"], out.get("modes"))
    m = acc.result()
    assert {"ade_3s", "fde_3s", "ade_5s", "fde_5s", "min_ade_3s", "min_fde_5s"} <= set(m)
    assert m["min_ade_3s"] <= m["ade_3s"] and m["min_fde_5s"] <= m["fde_5s"]
    det_acc = DisplacementAccumulator(0.25, batch["future"].shape[1])
    _, det = _model("e2edriver", "cpu")
    with torch.no_grad():
        det_out = det.eval()(batch)
    det_acc.update(det_out["trajectory"], batch["future"], batch["future_mask"], det_out.get("modes"))
    assert "min_ade_3s" not in det_acc.result()


# --------------------------------------------------------------------------- sizes, weights, registry, CLI


@pytest.mark.parametrize("name", MODELS)
def test_study_presets_are_within_15_percent_of_the_study_sizes(name: str) -> None:
    spec = registry.get(name)
    for preset, options in spec.presets.items():
        if preset.startswith("study"):
            count = parameter_count(spec.factory, options)
            assert abs(count / STUDY_PARAMETERS[name] - 1) < 0.15, (preset, count)


def test_registry_lists_the_three_models_under_their_contracts() -> None:
    for name in MODELS:
        spec = registry.get(name)
        assert spec.contract == name and {"study", "cpu"} <= set(spec.presets)


def test_init_from_loads_local_weights_and_names_a_mismatch(tmp_path: Path) -> None:
    spec, model = _model("e2edriver", "cpu", seed=1)
    path = tmp_path / "weights.pt"
    torch.save({"state_dict": model.state_dict()}, path)
    loaded = spec.factory(**spec.presets["cpu"], init_from=str(path))
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values(),
                                                 strict=True))
    with pytest.raises(OptionError, match=r"another shape|missing"):
        spec.factory(**spec.presets["cpu-gmm"], init_from=str(path))
    with pytest.raises(InputError, match="no such file"):
        spec.factory(**spec.presets["cpu"], init_from=str(tmp_path / "absent.pt"))
    (tmp_path / "junk.pt").write_bytes(b"not torch")
    with pytest.raises(InputError, match="cannot read"):
        load_weights(model, tmp_path / "junk.pt")


def test_unknown_or_mistyped_option_names_the_option() -> None:
    spec = registry.get("tiny-ssr")
    with pytest.raises(OptionError, match="bev_sise"):
        spec.factory(bev_sise=10)
    with pytest.raises(OptionError, match="dim"):
        spec.factory(dim="wide")


def test_models_command_prints_the_counts() -> None:
    from tsfreq.cli import app

    result = CliRunner().invoke(app, ["models", "--preset", "study", "--json"])
    assert result.exit_code == 0, result.output
    rows = {r["model"]: r for r in json.loads(result.stdout)}
    assert set(MODELS) <= set(rows)
    assert all(abs(rows[m]["deviation"]) < 0.15 for m in MODELS)
    table = CliRunner().invoke(app, ["models"])
    assert table.exit_code == 0 and "tiny-ssr" in table.stdout
    assert CliRunner().invoke(app, ["models", "--preset", "nope"]).exit_code == 2
