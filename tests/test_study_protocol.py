"""The study presets reproduce the paper's protocol: precision, batch semantics, Tiny-SSR's backbone, configs.

Each test states the protocol fact it pins (docs/study.md lists them all).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from tsfreq.errors import OptionError  # noqa: E402
from tsfreq.training.harness import load_config  # noqa: E402
from tsfreq.training.harness.config import TrainProtocol  # noqa: E402
from tsfreq.training.harness.loop import (  # noqa: E402
    accumulate_gradients,
    build_optimizer,
    check_precision,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
STUDY = {  # config -> (registry name, the paper's global batch)
    **{f"{d}-{m}.toml": (m, 64) for d in ("waymo", "nuscenes", "pave") for m in ("e2edriver", "bev-e2edriver")},
    **{f"{d}-tiny-ssr.toml": ("tiny-ssr", 128) for d in ("waymo", "nuscenes", "pave")},
    **{f"{d}-autovla.toml": ("autovla", 32) for d in ("waymo", "nuscenes", "pave")},
}
PAPER_HZ = {"waymo": [2, 4, 6, 8, 10], "nuscenes": [2, 4, 6, 8, 10, 12], "pave": [2, 4, 6, 8, 10, 12, 15, 18, 20]}
PAPER_PAIRS = {  # the paper's iteration-matched table: (hz, epochs, vs_hz, vs_epochs)
    "waymo-e2edriver": (6, 8, 10, 5), "nuscenes-e2edriver": (6, 10, 12, 5), "pave-e2edriver": (10, 10, 20, 5),
    "waymo-bev-e2edriver": (6, 8, 10, 5), "nuscenes-bev-e2edriver": (6, 10, 12, 5),
    "pave-bev-e2edriver": (10, 10, 20, 5), "waymo-tiny-ssr": (8, 10, 10, 8), "nuscenes-tiny-ssr": (10, 12, 12, 10),
    "pave-tiny-ssr": (15, 16, 20, 12),
}


# --------------------------------------------------------------------------- precision


def _tiny_vlm(dtype: Any) -> Any:
    """Qwen2.5-VL's architecture at the cpu preset's tiny sizes, weights re-drawn from N(0, 0.03)."""
    pytest.importorskip("transformers")
    from transformers import Qwen2_5_VLForConditionalGeneration

    from tsfreq.training.autovla.model import TINY, _config

    torch.manual_seed(0)
    model = Qwen2_5_VLForConditionalGeneration(_config(TINY, None, 512))
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() == 2:
                p.normal_(0.0, 0.03)
    return model.to(dtype)


class _TextLM(torch.nn.Module):
    def __init__(self, vlm: Any) -> None:
        super().__init__()
        self.vlm = vlm

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        return {"loss": self.vlm(input_ids=batch["input_ids"], labels=batch["input_ids"]).loss}


def _movement(dtype: Any, precision: str) -> tuple[float, float]:
    """Mean |change| of the norm weights and of the N(0, 0.03) matrices after 20 AdamW updates at lr 2e-5."""
    vlm = _tiny_vlm(dtype)
    before = {n: p.detach().float().clone() for n, p in vlm.named_parameters()}
    model = _TextLM(vlm)
    protocol = TrainProtocol(lr=2e-5, precision=precision)
    check_precision(model, protocol)
    optimizer = build_optimizer(model, protocol)
    ids = torch.randint(0, 512, (2, 24), generator=torch.Generator().manual_seed(1))
    batch = {"input_ids": ids, "future": torch.zeros(2, 1, 2)}
    for _ in range(20):
        optimizer.zero_grad()
        accumulate_gradients(model, lambda b, o: o["loss"], [batch], torch.device("cpu"), precision)
        optimizer.step()
    moved = {n: float((p.detach().float() - before[n]).abs().mean()) for n, p in vlm.named_parameters()}
    norms = [v for n, v in moved.items() if "norm" in n]
    mats = [v for n, v in moved.items() if before[n].dim() == 2]
    return sum(norms) / len(norms), sum(mats) / len(mats)


def test_the_autovla_study_precision_moves_weights_as_fp32_does_and_pure_bf16_is_refused() -> None:
    config = load_config(CONFIGS / "pave-autovla.toml")
    model = config.models[0]
    dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[model.resolved_params()["dtype"]]
    precision = config.protocol.precision
    assert (dtype, precision) == (torch.float32, "bf16")  # fp32 master weights under bf16 autocast
    fp32 = _movement(torch.float32, "fp32")
    study = _movement(dtype, precision)
    assert study[0] >= 0.9 * fp32[0] and study[1] >= 0.9 * fp32[1], (study, fp32)
    # what the preset did before: bf16 weights and AdamW state; asked for by name it runs, and shows why not
    pure = _movement(torch.bfloat16, "bf16-pure")
    assert pure[0] < 0.1 * fp32[0] and pure[1] < 0.5 * fp32[1], (pure, fp32)
    for name in ("fp32", "bf16", "fp16"):
        with pytest.raises(OptionError, match=r"without fp32 master weights.*bf16-pure"):
            check_precision(_TextLM(_tiny_vlm(torch.bfloat16)), TrainProtocol(precision=name))


# --------------------------------------------------------------------------- batch semantics


@pytest.mark.parametrize("name", sorted(STUDY))
def test_each_study_config_reaches_the_papers_global_batch_on_1_and_on_8_devices(name: str) -> None:
    model, global_batch = STUDY[name]
    config = load_config(CONFIGS / name)
    assert config.models[0].name == model and config.models[0].preset == "study"
    protocol = config.protocol
    assert protocol.global_batch == global_batch
    for world in (1, 8):
        plan = protocol.batch_plan(world)
        assert plan.per_device == min(protocol.batch_size, global_batch // world) and plan.world_size == world
        assert plan.per_device * world * plan.accumulate == global_batch
    # the paper's own split of it: Tiny-SSR 16 x 8, AutoVLA 1 x 4 x 8, the E2EDriver families 64 x 1
    paper = {"tiny-ssr": (16, 1), "autovla": (1, 4)}.get(model, (64, 1))
    eight = protocol.batch_plan(8 if model in ("tiny-ssr", "autovla") else 1)
    assert (eight.per_device, eight.accumulate) == paper
    dataset = name.split("-")[0]
    assert list(config.hz) == PAPER_HZ[dataset] and list(config.seeds) == [42, 43, 44]
    key = name.removesuffix(".toml")
    pairs = [] if config.iteration_matched is None else [
        (p.hz, p.epochs, p.vs_hz, p.vs_epochs) for p in config.iteration_matched.pairs]
    assert pairs == ([PAPER_PAIRS[key]] if key in PAPER_PAIRS else [])
    assert config.datasets[0].options.get("split") == (None if dataset == "pave" else "auto")


def test_batch_plans_derive_the_accumulation_and_refuse_what_cannot_reach_the_global_batch() -> None:
    autovla = TrainProtocol(batch_size=1, accumulate=4, devices=8)
    assert [autovla.batch_plan(w).accumulate for w in (1, 2, 4, 8, 16, 32)] == [32, 16, 8, 4, 2, 1]
    with pytest.raises(OptionError, match=r"global batch 32 cannot be split over 3 devices"):
        autovla.batch_plan(3)
    ssr = TrainProtocol(batch_size=16, global_batch_size=128)
    assert [(ssr.batch_plan(w).per_device, ssr.batch_plan(w).accumulate) for w in (1, 8, 16)] == [
        (16, 8), (16, 1), (8, 1)]
    with pytest.raises(OptionError, match=r"global batch 128 cannot be split over 3 devices"):
        ssr.batch_plan(3)
    e2e = TrainProtocol(batch_size=64, devices=1)
    assert [(e2e.batch_plan(w).per_device, e2e.batch_plan(w).accumulate) for w in (1, 8)] == [(64, 1), (8, 1)]
    with pytest.raises(OptionError, match="contradicts"):
        TrainProtocol(batch_size=16, devices=8, global_batch_size=64)
    # the older global form: batch_size x accumulate is the global batch, split across the ranks
    legacy = TrainProtocol(batch_size=16, accumulate=2)
    assert legacy.batch_plan(1).record() == {"per_device_batch": 16, "world_size": 1, "accumulate": 2,
                                             "global_batch": 32}
    assert legacy.batch_plan(8).record() == {"per_device_batch": 2, "world_size": 8, "accumulate": 2,
                                             "global_batch": 32}
    # the AutoVLA form as the configs stated it before (batch 1 x accumulate 4, global 4) on 4 ranks: 1 x 4 x 1
    assert TrainProtocol(batch_size=1, accumulate=4).batch_plan(4).record()["accumulate"] == 1
    with pytest.raises(OptionError, match="must be divisible by the 8 ranks"):
        TrainProtocol(batch_size=1, accumulate=4).batch_plan(8)


def test_a_results_row_records_the_batch_plan_and_the_split(tmp_path: Path) -> None:
    """A one-update run of the tiny e2edriver on in-memory data: the row carries the four batch numbers."""
    from tsfreq.training.harness import registry
    from tsfreq.training.harness.config import ModelEntry
    from tsfreq.training.harness.loop import RunPlan, train_and_evaluate
    from tsfreq.training.harness.results import RESULTS, config_record, result_row, sha256

    class Data:
        future_step_s, future_steps, train_hash, val_hash = 0.25, 20, "t", "v"
        train_rows, val_rows, split = 8, 4, "official"

        def _batch(self, n: int) -> dict[str, Any]:
            g = torch.Generator().manual_seed(n)
            return {"images": torch.rand(n, 8, 3, 32, 48, generator=g), "history": torch.randn(n, 16, 6, generator=g),
                    "command": torch.eye(4)[torch.zeros(n, dtype=torch.long)], "future": torch.randn(n, 20, 2),
                    "future_mask": torch.ones(n, 20, dtype=torch.bool)}

        def train_batches(self, epoch: int, batch_size: int, seed: int, num_workers: int) -> Any:
            return [self._batch(batch_size) for _ in range(self.train_rows // batch_size)]

        def val_batches(self, batch_size: int, num_workers: int) -> Any:
            return [self._batch(self.val_rows)]

    spec = registry.get("e2edriver")
    protocol = TrainProtocol(batch_size=2, global_batch_size=8, lr=1e-4)
    entry = ModelEntry("e2edriver", "cpu")
    outcome = train_and_evaluate(spec, entry.resolved_params(), Data(), protocol, 0, torch.device("cpu"), steps=1)
    assert outcome.batch == {"per_device_batch": 2, "world_size": 1, "accumulate": 4, "global_batch": 8}
    assert outcome.samples_seen == 8
    plan = RunPlan("pave", entry, 2.0, 0, "epochs", None, 1, Data)
    record = config_record(plan, protocol, torch.device("cpu"))
    row = result_row(plan, "e2edriver", Data(), outcome, "id", sha256(record), record, torch.device("cpu"), 1.0)
    assert {k: row[k] for k in ("per_device_batch", "world_size", "accumulate", "global_batch", "split")} == {
        "per_device_batch": 2, "world_size": 1, "accumulate": 4, "global_batch": 8, "split": "official"}
    assert {"per_device_batch", "world_size", "accumulate", "global_batch", "split"} <= set(RESULTS.names)
    assert json.loads(row["config"])["protocol"]["global_batch_size"] == 8


# --------------------------------------------------------------------------- Tiny-SSR's pretrained backbone


def _torchvision_resnet18_names(width: int = 64) -> dict[str, tuple[int, ...]]:
    """torchvision's ResNet-18 state-dict names and shapes, written out from its published layout."""
    def bn(prefix: str, c: int) -> dict[str, tuple[int, ...]]:
        return {f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
                f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()}

    names: dict[str, tuple[int, ...]] = {"conv1.weight": (width, 3, 7, 7), **bn("bn1", width)}
    cin = width
    for layer in range(1, 5):
        cout = width * 2 ** (layer - 1)
        for block in range(2):
            p = f"layer{layer}.{block}"
            names[f"{p}.conv1.weight"] = (cout, cin if block == 0 else cout, 3, 3)
            names.update(bn(f"{p}.bn1", cout))
            names[f"{p}.conv2.weight"] = (cout, cout, 3, 3)
            names.update(bn(f"{p}.bn2", cout))
            if block == 0 and layer > 1:
                names[f"{p}.downsample.0.weight"] = (cout, cin, 1, 1)
                names.update(bn(f"{p}.downsample.1", cout))
        cin = cout
    names["fc.weight"], names["fc.bias"] = (1000, 8 * width), (1000,)
    return names


def _state(names: dict[str, tuple[int, ...]]) -> dict[str, Any]:
    g = torch.Generator().manual_seed(3)
    return {k: (torch.tensor(7) if not shape else torch.rand(shape, generator=g) + 0.5) for k, shape in names.items()}


def test_tiny_ssr_loads_a_torchvision_resnet18_state_dict_into_every_backbone_tensor(tmp_path: Path) -> None:
    from tsfreq.training.harness import registry

    spec = registry.get("tiny-ssr")
    state = _state(_torchvision_resnet18_names())
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    small = {"dim": 32, "heads": 4, "bev_size": 4, "world_blocks": 1}
    torch.manual_seed(0)
    random_init = spec.factory(**small).backbone.state_dict()
    torch.manual_seed(0)
    loaded = spec.factory(**small, pretrained=str(path)).backbone.state_dict()
    assert len(loaded) == 6 + 8 * 12 + 3 * 6 == len(state) - 2  # stem, 8 blocks, 3 projections; no fc
    for name, tensor in loaded.items():
        assert not torch.equal(tensor, random_init[name]), name
    assert torch.equal(loaded["stem.0.weight"], state["conv1.weight"])
    assert torch.equal(loaded["stages.2.0.shortcut.1.running_var"], state["layer3.0.downsample.1.running_var"])
    assert torch.equal(loaded["stages.3.1.conv2.weight"], state["layer4.1.conv2.weight"])
    # a missing or mis-shaped key is an error naming it (torchvision's spelling)
    torch.save({k: v for k, v in state.items() if k != "layer2.0.bn1.running_mean"}, path)
    with pytest.raises(OptionError, match=r"missing from the file: stages\.1\.0\.bn1\.running_mean"):
        spec.factory(**small, pretrained=str(path))
    torch.save({**state, "layer1.0.conv1.weight": torch.zeros(64, 64, 1, 1)}, path)
    with pytest.raises(OptionError, match=r"'layer1\.0\.conv1\.weight' has shape \(64, 64, 1, 1\)"):
        spec.factory(**small, pretrained=str(path))
    torch.save({**state, "head.weight": torch.zeros(3)}, path)
    with pytest.raises(OptionError, match=r"'head\.weight' is not a key of torchvision's ResNet-18 layout"):
        spec.factory(**small, pretrained=str(path))


def test_the_tiny_ssr_study_preset_requires_pretrained_weights_unless_false_is_set() -> None:
    from tsfreq.training.harness import registry

    spec = registry.get("tiny-ssr")
    small = {"dim": 32, "heads": 4, "bev_size": 4, "world_blocks": 1}
    with pytest.raises(OptionError, match=r"params\.pretrained is required"):
        spec.factory(**{**spec.presets["study"], **small})
    model = spec.factory(**{**spec.presets["study"], **small, "pretrained": False})
    # the study preset freezes the stem and first stage and keeps the backbone's batch norm in eval mode
    model.train()
    assert not any(p.requires_grad for p in model.backbone.stem.parameters())
    assert not any(p.requires_grad for p in model.backbone.stages[0].parameters())
    assert all(p.requires_grad for n, p in model.backbone.stages[1].named_parameters() if "bn" not in n
               and "shortcut.1" not in n)
    norms = [m for m in model.backbone.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert norms and not any(m.training for m in norms) and model.fpn.training
    cfg = load_config(CONFIGS / "nuscenes-tiny-ssr.toml")
    assert "pretrained" in cfg.models[0].resolved_params()


def test_the_tiny_ssr_configs_cite_the_schedule_they_take_from_ssrs_public_config() -> None:
    for dataset in PAPER_HZ:
        text = (CONFIGS / f"{dataset}-tiny-ssr.toml").read_text()
        assert "SSR_e2e.py" in text and re.search(r"could\s*#?\s*not be reached", text)
        p = load_config(CONFIGS / f"{dataset}-tiny-ssr.toml").protocol
        assert (p.lr_schedule, p.warmup_steps, p.min_lr_ratio, p.grad_clip) == ("cosine", 500, 1e-3, 35.0)
        assert p.warmup_start == pytest.approx(1 / 3)
        assert [(g.match, g.lr_mult) for g in p.param_groups] == [("backbone.*", 0.1)]


# --------------------------------------------------------------------------- the dry run


@pytest.mark.parametrize("name", sorted(STUDY))
def test_the_dry_run_of_each_study_config_prints_the_plan(name: str, tmp_path_factory: Any) -> None:
    """Runs, global batch, accumulation, updates per epoch per frequency and the pairs; nothing trained."""
    from typer.testing import CliRunner

    from tsfreq.cli import app

    dataset = name.split("-")[0]
    shared = tmp_path_factory.getbasetemp() / f"dry-{dataset}"  # one manifests folder per dataset
    shared.mkdir(exist_ok=True)
    text = re.sub(r'manifests = "[^"]+"', 'manifests = "manifests"', (CONFIGS / name).read_text())
    text = re.sub(r'results = "[^"]+"', f'results = "{name}.parquet"', text)
    path = shared / name
    path.write_text(text)
    out = CliRunner().invoke(app, ["sweep", str(path), "--dry-run", "--world-size", "8"])
    assert out.exit_code == 0, out.output
    _model, global_batch = STUDY[name]
    config = load_config(path)
    plan = config.protocol.batch_plan(8)
    assert (f"batch: global {global_batch} = {plan.per_device} per device x 8 device(s) x accumulation "
            f"{plan.accumulate}") in out.stdout
    lines = [line for line in out.stdout.splitlines() if line.startswith(dataset + " ")]
    assert {int(float(line.split()[3])) for line in lines} == set(PAPER_HZ[dataset])
    for line in lines:
        anchors, per_epoch = int(line.split()[6]), int(line.split()[7])
        assert per_epoch == max(1, -(-anchors // global_batch))  # updates per epoch at the global batch
    key = name.removesuffix(".toml")
    if key in PAPER_PAIRS:
        hz, ep, vs_hz, vs_ep = PAPER_PAIRS[key]
        assert f"iteration-matched pairs: {hz}Hz x {ep}ep vs {vs_hz}Hz x {vs_ep}ep" in out.stdout
    else:
        assert "iteration-matched pairs: none" in out.stdout
    assert not (shared / f"{name}.parquet").exists()  # nothing trained, no results written
    as_json = CliRunner().invoke(app, ["sweep", str(path), "--dry-run", "--json"])
    record = json.loads(as_json.stdout)
    assert record["batch"]["world_size"] == 1 and record["batch"]["global_batch"] == global_batch
    assert record["runs"] == sum(len(r["seeds"]) for r in record["plan"])


# --------------------------------------------------------------------------- E2EDriver's random erasing


def test_random_erasing_follows_torchvisions_semantics_on_the_normalised_tensor() -> None:
    from tsfreq.training.harness import registry
    from tsfreq.training.models.e2edriver import random_erasing

    g = torch.Generator().manual_seed(0)
    images = torch.randn(400, 8, 3, 36, 64, generator=g) + 5.0  # normalised values, never 0 by chance
    out = random_erasing(images, 1.0, generator=torch.Generator().manual_seed(1))
    erased = out == 0
    assert torch.equal(erased[:, :, 0], erased[:, :, 1]) and torch.equal(erased[:, :, 0], erased[:, :, 2])
    share = erased[:, :, 0].float().mean((-1, -2)).flatten()
    assert bool((share > 0).all())  # at 36 x 64 some draw always fits in 10 tries
    assert float(share.min()) > 0.02 * 0.7 and float(share.max()) < 0.33 * 1.3  # area in scale (rounding)
    rows = erased[:, :, 0].any(-1).sum(-1).flatten().float()
    cols = erased[:, :, 0].any(-2).sum(-1).flatten().float()
    assert torch.equal(rows * cols, erased[:, :, 0].sum((-1, -2)).flatten().float())  # one rectangle each
    assert float((rows / cols).min()) > 0.3 / 1.3 and float((rows / cols).max()) < 3.3 * 1.3
    half = random_erasing(images, 0.5, generator=torch.Generator().manual_seed(2))
    fraction = float((half == 0).any(-1).any(-1).any(-1).float().mean())
    assert 0.45 < fraction < 0.55
    assert torch.equal(random_erasing(images, 0.0), images)
    spec = registry.get("e2edriver")
    assert spec.presets["study"]["random_erasing"] == 0.5 and spec.presets["study"]["image_noise"] == 0.1
    assert "random_erasing" not in registry.get("bev-e2edriver").presets["study"]
    assert "random_erasing" not in spec.presets["cpu"]
