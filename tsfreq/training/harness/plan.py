"""``tsfreq sweep CONFIG --dry-run``: the plan of a sweep, with its batch arithmetic, and nothing trained.

Owns: :func:`dry_run` (the plan as rows) and :func:`format_plan` (the printed form).

For every run the plan names the dataset, model, schedule, frequency, seeds, epochs and
the iteration-matched pairs it belongs to; for the protocol, the per-device batch, the
world size, the accumulation and the global batch of :meth:`TrainProtocol.batch_plan`
(for the devices of this launch, or ``world_size``); per frequency, the train anchors and
the optimizer updates per epoch and per run. Missing manifests are built first, as the
sweep itself would (the anchor counts come from their sidecars), but no model is built,
no weights or codebook are read and no results file is touched.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

from tsfreq.manifests.sampling import canonical_hz
from tsfreq.training.harness.config import SweepConfig


@dataclass(frozen=True)
class PlannedRun:
    dataset: str
    model: str
    schedule: str
    hz: float
    seeds: tuple[int, ...]
    epochs: float | None
    steps: int | None
    train_rows: int | None
    updates_per_epoch: int | None
    updates: int | None
    pairs: tuple[str, ...]


def _rows(entry: Any, contract: str, hz: float) -> int | None:
    from tsfreq.manifests.builder import partition_path
    from tsfreq.training.harness.sweep import _sidecar

    try:
        return int(_sidecar(entry.manifests / partition_path(entry.name, contract, "train", hz))["rows"])
    except Exception:  # a partition the build could not make: shown as unknown
        return None


def dry_run(config: SweepConfig, world_size: int | None = None, build: bool = True) -> dict[str, Any]:
    """The sweep's plan (see the module docstring) as plain data."""
    from tsfreq.training.harness.loop import updates_per_epoch
    from tsfreq.training.harness.sweep import plan_sweep

    if world_size is None:
        world_size = int(os.environ.get("WORLD_SIZE", "1") or 1)
    protocol = config.protocol
    batch = protocol.batch_plan(world_size)
    plans = plan_sweep(config) if build else []
    grouped: dict[tuple[str, str, str, str], list[Any]] = {}
    for plan in plans:
        grouped.setdefault((plan.dataset, plan.model.display, plan.schedule, canonical_hz(plan.hz)), []).append(plan)
    runs: list[PlannedRun] = []
    entries = {e.name: e for e in config.datasets}
    for (dataset, model, schedule, _), group in grouped.items():
        first = group[0]
        rows = _rows(entries[dataset], first.model.partition_contract, first.hz)
        per_epoch = updates_per_epoch(rows, protocol, world_size) if rows else None
        if first.steps is not None:
            total: int | None = first.steps
        elif per_epoch is not None:
            total = math.ceil((first.epochs or protocol.epochs) * per_epoch - 1e-9)
        else:
            total = None
        runs.append(PlannedRun(dataset, model, schedule, first.hz, tuple(p.seed for p in group), first.epochs,
                               first.steps, rows, per_epoch, total,
                               tuple(sorted({x for p in group for x in p.pairs}))))
    pairs = [p.label for p in (config.iteration_matched.pairs if config.iteration_matched else ())]
    return {"config": str(config.source), "runs": sum(len(r.seeds) for r in runs), "batch": batch.record(),
            "protocol_batch_size": protocol.batch_size, "devices_stated": protocol.devices,
            "precision": protocol.precision, "lr": protocol.lr, "epochs": protocol.epochs,
            "pairs": pairs, "plan": [r.__dict__ | {"seeds": list(r.seeds), "pairs": list(r.pairs)} for r in runs]}


def format_plan(plan: dict[str, Any]) -> str:
    """The plan as text: a header with the batch arithmetic, one line per (model, schedule, hz), the pairs."""
    b = plan["batch"]
    lines = [f"plan of {plan['config']}: {plan['runs']} run(s), nothing trained",
             f"batch: global {b['global_batch']} = {b['per_device_batch']} per device x {b['world_size']} "
             f"device(s) x accumulation {b['accumulate']}"
             + (f" (the config states {plan['protocol_batch_size']} per device on {plan['devices_stated']})"
                if plan["devices_stated"] else ""),
             f"precision {plan['precision']}, lr {plan['lr']:g}, {plan['epochs']:g} epochs",
             f"{'dataset':<10} {'model':<22} {'schedule':<14} {'hz':>5} {'seeds':<10} {'epochs':>6} "
             f"{'anchors':>8} {'upd/epoch':>9} {'updates':>8}  pairs"]
    for r in plan["plan"]:
        def show(v: Any) -> str:
            return "?" if v is None else f"{v:g}" if isinstance(v, float) else str(v)
        lines.append(f"{r['dataset']:<10} {r['model']:<22} {r['schedule']:<14} {canonical_hz(r['hz']):>5} "
                     f"{','.join(map(str, r['seeds'])):<10} {show(r['epochs']):>6} {show(r['train_rows']):>8} "
                     f"{show(r['updates_per_epoch']):>9} {show(r['updates']):>8}  {'; '.join(r['pairs'])}")
    lines.append("iteration-matched pairs: " + ("; ".join(plan["pairs"]) if plan["pairs"] else "none"))
    return "\n".join(lines)
