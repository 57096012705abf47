"""What the first CUDA run would hit, shown on the CPU: warnings, devices, precision, padding, schedules, kernels."""

from __future__ import annotations

import math
import warnings
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from tsfreq.errors import OptionError  # noqa: E402
from tsfreq.training.harness import distributed  # noqa: E402
from tsfreq.training.harness.config import TrainProtocol  # noqa: E402
from tsfreq.training.harness.loop import (  # noqa: E402
    WARNING_LIMIT,
    accumulate_gradients,
    deterministic_mode,
    optimizer_step,
    prepare_cublas,
)
from tsfreq.training.models import layers  # noqa: E402

CPU = torch.device("cpu")


def test_warnings_of_a_run_are_recorded_de_duplicated_and_bounded() -> None:
    with warnings.catch_warnings(record=True) as outside:
        warnings.simplefilter("always")
        with deterministic_mode(CPU, 0) as notes:
            for _ in range(20_000):  # as cuBLAS would warn on every matmul
                warnings.warn("the same warning every step", UserWarning, stacklevel=1)
            for i in range(3 * WARNING_LIMIT):
                warnings.warn(f"distinct warning {i}", UserWarning, stacklevel=1)
            warnings.warn("scatter_add does not have a deterministic implementation", UserWarning, stacklevel=1)
    texts = [str(w.message) for w in outside]
    assert len(texts) <= WARNING_LIMIT  # each distinct warning re-issued once, with its count
    assert "the same warning every step (x20000)" in texts
    assert any(n.startswith("nondeterministic op") for n in notes) or any("further warning" in n for n in notes)
    assert any("further warning(s) of other kinds not recorded" in n for n in notes)


def test_a_determinism_warning_marks_the_run_and_deterministic_false_is_recorded_as_such() -> None:
    with deterministic_mode(CPU, 0) as notes:
        assert torch.are_deterministic_algorithms_enabled()
        assert not torch.is_deterministic_algorithms_warn_only_enabled()  # strict: no silent once-per-process
        warnings.warn("index_add_ does not have a deterministic implementation", UserWarning, stacklevel=1)
    assert any(n.startswith("nondeterministic op: index_add_") for n in notes)
    with deterministic_mode(CPU, 0, deterministic=False) as notes:
        assert not torch.are_deterministic_algorithms_enabled()
    assert notes[0].startswith("not deterministic by request")


def test_cublas_workspace_config_is_set_unless_the_user_chose_one() -> None:
    env: dict[str, str] = {}
    assert prepare_cublas(env) and env == {"CUBLAS_WORKSPACE_CONFIG": ":4096:8"}
    mine = {"CUBLAS_WORKSPACE_CONFIG": ":0:0"}
    assert not prepare_cublas(mine) and mine == {"CUBLAS_WORKSPACE_CONFIG": ":0:0"}


def test_one_visible_cuda_device_is_the_ranks_device_whatever_local_rank_says(monkeypatch: Any) -> None:
    chosen: list[int] = []
    monkeypatch.setattr(torch.cuda, "set_device", chosen.append)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    for local_rank in (0, 3, 7):
        assert distributed._rank_device(torch.device("cuda"), local_rank) == torch.device("cuda", 0)
    assert chosen == [0, 0, 0]
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    assert distributed._rank_device(torch.device("cuda"), 2) == torch.device("cuda", 2)
    with pytest.raises(OptionError, match="LOCAL_RANK 5 but only 4 CUDA device"):
        distributed._rank_device(torch.device("cuda"), 5)
    assert distributed._rank_device(CPU, 5) == CPU


def test_camera_projection_stays_float32_under_bf16_autocast_within_a_hundredth_of_a_pixel() -> None:
    """nuScenes at quarter scale: 400 x 225 images, fx = fy = 316.6, the front camera 1.7 m ahead, 1.5 m up."""
    points = layers.bev_reference_points(50, 50, 51.2, 51.2, (-0.5, 0.5, 1.5, 2.5)).reshape(-1, 3)
    intr = torch.tensor([[316.6, 0.0, 204.1], [0.0, 316.6, 115.2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    rot = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)  # optical axes
    extr = torch.eye(4, dtype=torch.float64)
    extr[:3, :3], extr[:3, 3] = rot, torch.tensor([1.7, 0.01, 1.5], dtype=torch.float64)
    cam = (points.double() - extr[:3, 3]) @ rot
    pix = cam @ intr.T
    u, v = pix[:, 0] / pix[:, 2], pix[:, 1] / pix[:, 2]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        grid, valid = layers.project_to_cameras(points, intr.float()[None, None], extr.float()[None, None], None,
                                                (225, 400))
    assert grid.dtype == torch.float32
    ok = valid[0, 0]
    assert int(ok.sum()) > 500
    gu = ((grid[0, 0, :, 0].double() + 1) * 400 - 1) / 2
    gv = ((grid[0, 0, :, 1].double() + 1) * 225 - 1) / 2
    error = torch.maximum((gu - u).abs(), (gv - v).abs())[ok]
    assert float(error.max()) < 0.01


def test_deterministic_replacements_equal_the_library_kernels_within_1e_6() -> None:
    g = torch.Generator().manual_seed(0)
    values = torch.randn(3, 5, 9, 13, generator=g, dtype=torch.float64, requires_grad=True)
    grid = (torch.rand(3, 40, 1, 2, generator=g, dtype=torch.float64) * 2.6 - 1.3).requires_grad_(True)  # some outside
    ours = layers.grid_sample_by_gather(values, grid)
    theirs = torch.nn.functional.grid_sample(values, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    torch.testing.assert_close(ours, theirs, atol=1e-6, rtol=0)
    weights = torch.randn(ours.shape, generator=g, dtype=torch.float64)
    ga = torch.autograd.grad((ours * weights).sum(), (values, grid))
    gb = torch.autograd.grad((theirs * weights).sum(), (values, grid))
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    for size, out in (((50, 50), 4), ((7, 11), (3, 5)), ((16, 16), 16), ((37, 60), 16)):
        x = torch.randn(2, 3, *size, generator=g, dtype=torch.float64, requires_grad=True)
        a = layers.adaptive_avg_pool2d_by_matmul(x, out)
        b = torch.nn.functional.adaptive_avg_pool2d(x, out)
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
        w = torch.randn(a.shape, generator=g, dtype=torch.float64)
        torch.testing.assert_close(torch.autograd.grad((a * w).sum(), x)[0], torch.autograd.grad((b * w).sum(), x)[0],
                                   atol=1e-6, rtol=0)
    steps = torch.randn(4, 3, 20, 2, generator=g)
    torch.testing.assert_close(layers.cumsum_by_matmul(steps, 2), torch.cumsum(steps, 2), atol=1e-6, rtol=0)
    # in float32, as the models run: still within 1e-6 relative to the values' scale
    v32, g32 = values.detach().float(), grid.detach().float()
    torch.testing.assert_close(layers.grid_sample_by_gather(v32, g32), torch.nn.functional.grid_sample(
        v32, g32, mode="bilinear", padding_mode="zeros", align_corners=False), atol=1e-6, rtol=1e-6)


def test_the_zero_weight_padding_sample_leaves_batch_norm_statistics_alone() -> None:
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    model.train()

    def loss(batch: dict[str, Any], out: Any) -> Any:
        return ((out - batch["future"]) ** 2).mean()

    class Wrapped(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = model

        def forward(self, batch: dict[str, Any]) -> Any:
            return self.net(batch["x"])

    wrapped = Wrapped()
    pad = {"x": torch.randn(2, 3) * 50 + 100, "future": torch.zeros(2, 4), distributed.PAD_KEY: True}
    bn = model[1]
    before = (bn.running_mean.clone(), bn.running_var.clone(), int(bn.num_batches_tracked))
    accumulate_gradients(wrapped, loss, [pad], CPU, weights=[0.0])
    assert torch.equal(bn.running_mean, before[0]) and torch.equal(bn.running_var, before[1])
    assert int(bn.num_batches_tracked) == before[2] and bn.momentum == 0.1
    real = {"x": torch.randn(2, 3) * 50 + 100, "future": torch.zeros(2, 4)}
    accumulate_gradients(wrapped, loss, [real], CPU)
    assert not torch.equal(bn.running_mean, before[0])  # a real batch does move them


def test_a_step_the_fp16_scaler_skips_does_not_advance_the_lr_schedule() -> None:
    p = torch.nn.Parameter(torch.ones(2))
    optimizer = torch.optim.SGD([p], lr=0.1)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0 / (step + 1))
    scaler = torch.amp.GradScaler("cpu", init_scale=1024.0)
    scaler.scale((p * math.inf).sum()).backward()
    scaler.unscale_(optimizer)
    assert not optimizer_step(optimizer, scaler, scheduler)
    assert scheduler.last_epoch == 0 and optimizer.param_groups[0]["lr"] == 0.1 and torch.equal(p, torch.ones(2))
    optimizer.zero_grad()
    scaler.scale(p.sum()).backward()
    scaler.unscale_(optimizer)
    assert optimizer_step(optimizer, scaler, scheduler)
    assert scheduler.last_epoch == 1 and optimizer.param_groups[0]["lr"] == pytest.approx(0.05)


def test_sharded_evaluation_sums_equal_one_pass_over_all_batches() -> None:
    from tsfreq.training.harness.loop import _merge_accumulators
    from tsfreq.training.harness.metrics import DisplacementAccumulator

    g = torch.Generator().manual_seed(1)
    preds, targets = torch.randn(11, 20, 2, generator=g), torch.randn(11, 20, 2, generator=g)
    whole = DisplacementAccumulator(0.25, 20)
    whole.update(preds, targets, None)
    parts = [DisplacementAccumulator(0.25, 20) for _ in range(3)]
    for i, acc in enumerate(parts):  # batches 0-3, 4-7, 8-10 on three "ranks"
        acc.update(preds[4 * i:4 * i + 4], targets[4 * i:4 * i + 4], None)
    merged = _merge_accumulators(parts)
    assert merged.samples == 11
    for key, value in whole.result().items():
        assert merged.result()[key] == pytest.approx(value, rel=1e-12)


def test_the_sampler_tells_each_share_its_global_batch_so_no_collective_counts_it() -> None:
    ranks = [distributed.GlobalBatchShards(29, 4, rank=r, world_size=2, seed=0, epoch=0) for r in (0, 1)]
    assert sorted(r.padded[-1] for r in ranks) == [False, True]  # the last batch of one sample: one pad
    shards = ranks[0]
    assert shards.global_rows == [4] * 7 + [1]
    marked = list(distributed.mark_padding([{"future": torch.zeros(1, 2)}] * 8, shards.padded, shards.global_rows))
    assert [b[distributed.GLOBAL_ROWS_KEY] for b in marked] == shards.global_rows
    assert TrainProtocol(batch_size=4).batch_plan(2).micro_global == 4


def test_the_8bit_optimizer_fallback_is_behind_its_extra() -> None:
    from tsfreq.training.harness.loop import optimizer_class

    assert optimizer_class("adamw") is torch.optim.AdamW
    try:
        import bitsandbytes  # noqa: F401
    except ImportError:
        with pytest.raises(OptionError, match=r"adamw8bit' needs bitsandbytes: pip install 'tsfreq\[lowmem\]'"):
            optimizer_class("adamw8bit")
    else:  # pragma: no cover - only where the extra is installed
        assert optimizer_class("adamw8bit").__name__ == "AdamW8bit"
    assert TrainProtocol(optimizer="adamw8bit").optimizer == "adamw8bit"


def test_persistent_loader_workers_give_the_serial_batches_every_epoch(tmp_path: Any) -> None:
    from tsfreq.manifests.builder import BuildOptions, build_manifests
    from tsfreq.training.harness.sweep import ManifestRunData

    build_manifests(BuildOptions(dataset="pave", hz=[2.0, 10.0], out=tmp_path, models=["e2edriver"], val_hz=10.0))
    train = tmp_path / "dataset=pave/model=e2edriver/split=train/hz=2"
    val = tmp_path / "dataset=pave/model=e2edriver/split=val/hz=10"
    serial, workers = ManifestRunData(train, val, None), ManifestRunData(train, val, None)

    def ids(batches: Any, stop: int | None = None) -> list[tuple[str, ...]]:
        out = []
        for i, batch in enumerate(batches):
            if stop is not None and i >= stop:
                break
            out.append(tuple(batch["sample_id"]))
        return out

    for epoch, stop in ((0, None), (1, 2), (2, None), (1, None)):  # an epoch left early, then others
        assert ids(workers.train_batches(epoch, 8, 3, 2), stop) == ids(serial.train_batches(epoch, 8, 3, 0), stop)
    assert len(workers._persistent) == 1  # one loader, its workers kept across the epochs
