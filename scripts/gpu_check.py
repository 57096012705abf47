"""GPU acceptance check (run through scripts/gpu_check.sh): the four models under the study protocol on CUDA.

Per model, at its study architecture (AutoVLA: Qwen2.5-VL-3B's architecture, randomly initialised
from its published config, with tsfreq's locally built tokenizer; nothing is downloaded): 30
updates on the bundled PAVE sample under the study config's precision and batch (accumulation
derived for one GPU), then an evaluation. Then: two E2EDriver runs in one process must agree bit
for bit with deterministic = true; the loader at 0 and 2 workers (pinned memory on CUDA) must give
the serial reference's batches; with two or more GPUs, torchrun over 2 processes must equal one.

Prints one JSON line. Without CUDA it says so and exits 0. ``--dry-run`` runs every step on the
CPU at the cpu presets with 2 updates (what tests/test_gpu_check.py runs).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # before torch touches CUDA
os.environ["HF_HUB_OFFLINE"] = os.environ["TRANSFORMERS_OFFLINE"] = "1"

REPO = Path(__file__).resolve().parents[1]
STUDY_CONFIG = {"e2edriver": "pave-e2edriver.toml", "bev-e2edriver": "pave-bev-e2edriver.toml",
                "tiny-ssr": "pave-tiny-ssr.toml", "autovla": "pave-autovla.toml"}
BUDGET_S = 420.0  # the whole check stays within 8 minutes on one H100-class GPU (with start-up)


def _manifests(out: Path, models: list[str]) -> Path:
    from tsfreq.manifests.builder import BuildOptions, build_manifests

    build_manifests(BuildOptions(dataset="pave", hz=[10.0], out=out, models=models, val_hz=10.0))
    return out


def _codebook(out: Path, manifests: Path) -> tuple[str, str]:
    from tsfreq.training.autovla import codebook as cb

    book = cb.build_from_partitions([manifests / "dataset=pave/model=autovla/split=train/hz=10"],
                                    cb.BuildOptions(tokens=256))
    path = book.save(out / "codebook.parquet")
    return str(path), book.content_hash


def _params(name: str, dry: bool, codebook: tuple[str, str] | None) -> tuple[str, dict[str, Any]]:
    from tsfreq.training.harness.config import ModelEntry

    preset = "cpu" if dry else "study"
    params = ModelEntry(name, preset).resolved_params()
    if name == "tiny-ssr":
        params["pretrained"] = False  # no ImageNet file on the machine: the architecture and speed only
    if name == "autovla":
        assert codebook is not None
        params.update(codebook=codebook[0], codebook_hash=codebook[1])
        if not dry:
            params.update(size="3b", random_init=True, weights=None)
    return preset, params


def _run_model(name: str, dry: bool, manifests: Path, codebook: tuple[str, str] | None, device: Any,
               steps: int) -> dict[str, Any]:
    import torch

    from tsfreq.training.harness import load_config, registry
    from tsfreq.training.harness.config import ModelEntry
    from tsfreq.training.harness.loop import train_and_evaluate
    from tsfreq.training.harness.sweep import ManifestRunData, _collate_for

    spec = registry.get(name)
    protocol = load_config(REPO / "configs" / STUDY_CONFIG[name]).protocol
    protocol = dataclasses.replace(protocol, num_workers=0 if dry else 2, warmup_steps=0,
                                   eval_batch_size=min(protocol.eval_batch_size, 8))
    if dry:  # the study's precision and batch arithmetic, at a size the CPU runs in seconds
        protocol = dataclasses.replace(protocol, batch_size=2, devices=None, accumulate=1, global_batch_size=4,
                                       precision="fp32" if protocol.precision == "fp16" else protocol.precision)
    preset, params = _params(name, dry, codebook)
    entry = ModelEntry(name, preset, params)
    data = ManifestRunData(manifests / f"dataset=pave/model={name}/split=train/hz=10",
                           manifests / f"dataset=pave/model={name}/split=val/hz=10", None, _collate_for(entry))
    if dry:  # the CPU walk-through scores two val batches only (generation on the CPU is slow)
        import itertools

        full = data.val_batches
        data.val_batches = lambda batch_size, num_workers, **kw: itertools.islice(  # type: ignore[method-assign]
            full(batch_size, num_workers, **kw), 2)
    seen: dict[str, Any] = {"losses": []}

    def factory(**kw: Any) -> Any:
        model = spec.factory(**kw)
        seen["model"], seen["start"] = model, {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        return model

    def loss(batch: dict[str, Any], out: dict[str, Any]) -> Any:
        value = spec.loss(batch, out)
        if torch.is_grad_enabled():
            seen["losses"].append(value.detach())
        return value

    wrapped = dataclasses.replace(spec, factory=factory, loss=loss)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    outcome = train_and_evaluate(wrapped, params, data, protocol, 42, device, steps=steps)
    end = seen["model"].state_dict()
    moved = sum(float((end[k].detach().float().cpu() - v.float()).abs().sum()) for k, v in seen["start"].items()
                if v.is_floating_point())
    losses = [float(v) for v in seen["losses"]]
    return {"model": name, "precision": protocol.precision, **outcome.batch, "updates": outcome.steps,
            "updates_per_s": outcome.steps / outcome.train_s, "samples_per_s": outcome.samples_seen / outcome.train_s,
            "data_wait_share": max(0.0, 1.0 - outcome.compute_s / outcome.train_s),
            "peak_gpu_gib": torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else None,
            "loss_start": losses[0] if losses else None, "loss_end": losses[-1] if losses else None,
            "weights_moved_l1": moved, "ade_3s": outcome.metrics.get("ade_3s"), "eval_s": outcome.eval_s,
            "deterministic": outcome.deterministic, "params": outcome.params}


def _determinism(manifests: Path, device: Any, dry: bool) -> dict[str, Any]:
    import torch

    from tsfreq.training.harness import registry
    from tsfreq.training.harness.config import TrainProtocol
    from tsfreq.training.harness.loop import train_and_evaluate
    from tsfreq.training.harness.sweep import ManifestRunData

    spec = registry.get("e2edriver")
    states: list[dict[str, Any]] = []

    def factory(**kw: Any) -> Any:
        model = spec.factory(**kw)
        states.append(model.state_dict())
        return model

    wrapped = dataclasses.replace(spec, factory=factory)
    params = dict(spec.presets["cpu" if dry else "study"])
    protocol = TrainProtocol(lr=1e-4, batch_size=4 if dry else 16, precision="bf16", deterministic=True)
    outcomes = []
    for _ in range(2):
        data = ManifestRunData(manifests / "dataset=pave/model=e2edriver/split=train/hz=10",
                               manifests / "dataset=pave/model=e2edriver/split=val/hz=10", None)
        outcomes.append(train_and_evaluate(wrapped, params, data, protocol, 7, device, steps=3 if dry else 10))
    same = all(torch.equal(a, b) for a, b in zip(states[0].values(), states[1].values(), strict=True))
    return {"bitwise_equal": bool(same and outcomes[0].metrics == outcomes[1].metrics),
            "recorded_deterministic": [o.deterministic for o in outcomes], "notes": outcomes[0].notes[:4]}


def _loader(manifests: Path, device: Any) -> dict[str, Any]:
    import torch

    from tsfreq.training.harness.sweep import ManifestRunData

    data = ManifestRunData(manifests / "dataset=pave/model=e2edriver/split=train/hz=10",
                           manifests / "dataset=pave/model=e2edriver/split=val/hz=10", None)
    reference = list(data.train_batches(1, 8, 3, 0))
    result: dict[str, Any] = {}
    for workers in (0, 2):
        batches = list(data.train_batches(1, 8, 3, workers))
        equal = len(batches) == len(reference) and all(
            torch.equal(a[k].cpu(), b[k]) for a, b in zip(batches, reference, strict=True) for k in b
            if isinstance(b[k], torch.Tensor))
        result[f"workers_{workers}_equal"] = bool(equal)
        result[f"workers_{workers}_pinned"] = bool(device.type == "cuda" and batches[0]["future"].is_pinned())
    return result


def _ddp_run(manifests: Path, device: Any) -> dict[str, float]:
    """A short E2EDriver run (the study's global batch 64) whose metrics one process and two must share."""
    from tsfreq.training.harness import registry
    from tsfreq.training.harness.config import TrainProtocol
    from tsfreq.training.harness.loop import train_and_evaluate
    from tsfreq.training.harness.sweep import ManifestRunData

    spec = registry.get("e2edriver")
    data = ManifestRunData(manifests / "dataset=pave/model=e2edriver/split=train/hz=10",
                           manifests / "dataset=pave/model=e2edriver/split=val/hz=10", None)
    protocol = TrainProtocol(lr=1e-4, batch_size=32, global_batch_size=64, precision="bf16")
    outcome = train_and_evaluate(spec, dict(spec.presets["study"]), data, protocol, 5, device, steps=5)
    return {**outcome.metrics, "final_train_loss": outcome.final_train_loss}


def _torchrun(dry: bool, manifests: Path, device: Any) -> dict[str, Any] | None:
    """With 2+ GPUs: the same run under torchrun over 2 processes equals one process (float tolerance)."""
    import torch

    if dry or torch.cuda.device_count() < 2:
        return None
    one = _ddp_run(manifests, device)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "two.json"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", str(Path(__file__).resolve()),
               "--ddp-part", str(out), "--manifests", str(manifests)]
        subprocess.run(cmd, check=True, timeout=240, stdout=subprocess.DEVNULL)
        two = json.loads(out.read_text())
    worst = max(abs(one[k] - two[k]) / max(abs(one[k]), 1e-9) for k in one)
    return {"one": one, "two": two, "max_relative_difference": worst, "equal": worst < 1e-3}


def _ddp_part(out: Path, manifests: Path) -> int:
    """One rank of :func:`_torchrun`'s run; rank 0 writes the metrics."""
    import torch.distributed as dist

    from tsfreq.training.harness import distributed
    from tsfreq.training.harness.loop import resolve_device

    ctx, device = distributed.init_from_env(resolve_device("cuda"))
    metrics = _ddp_run(manifests, device)
    if ctx is None or ctx.is_main:
        out.write_text(json.dumps(metrics))
    distributed.finish(ctx)
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dry-run", action="store_true", help="every step on the CPU at the cpu presets")
    parser.add_argument("--ddp-part", help=argparse.SUPPRESS)  # one rank of the torchrun comparison
    parser.add_argument("--manifests", help=argparse.SUPPRESS)
    args = parser.parse_args()
    import torch

    if args.ddp_part:
        return _ddp_part(Path(args.ddp_part), Path(args.manifests))
    dry = bool(args.dry_run)
    if not dry and not torch.cuda.is_available():
        print(json.dumps({"cuda": False, "checked": False,
                          "message": "no CUDA device on this machine: nothing checked (use --dry-run for the "
                                     "CPU walk-through)"}))
        return 0
    from tsfreq.training.harness.loop import resolve_device

    device = resolve_device("cpu" if dry else "cuda")
    start = time.perf_counter()
    report: dict[str, Any] = {"cuda": device.type == "cuda", "dry_run": dry, "torch": torch.__version__,
                              "device": torch.cuda.get_device_name(0) if device.type == "cuda" else "cpu"}
    with tempfile.TemporaryDirectory() as tmp:
        manifests = _manifests(Path(tmp) / "manifests", ["e2edriver", "bev-e2edriver", "tiny-ssr", "autovla"])
        codebook = _codebook(Path(tmp), manifests)
        steps = 2 if dry else 30
        report["models"] = []
        for name in ("e2edriver", "bev-e2edriver", "tiny-ssr", "autovla"):
            if time.perf_counter() - start > BUDGET_S:
                report["models"].append({"model": name, "skipped": "time budget spent"})
                continue
            report["models"].append(_run_model(name, dry, manifests, codebook, device, steps))
        report["determinism"] = _determinism(manifests, device, dry)
        report["loader"] = _loader(manifests, device)
        report["ddp"] = _torchrun(dry, manifests, device)
    report["wall_s"] = time.perf_counter() - start
    report["ok"] = bool(report["determinism"]["bitwise_equal"]
                        and all(report["loader"][k] for k in report["loader"] if k.endswith("_equal"))
                        and (report["ddp"] is None or report["ddp"]["equal"]))
    print(json.dumps(report, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
