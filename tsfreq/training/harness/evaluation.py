"""Evaluation on the shared val anchors: a model's ADE/FDE, its summed counts, and the kinematic baselines.

Owns: :func:`evaluate` and the baselines
(:data:`BASELINES`, :func:`baseline_metrics`, :func:`register_kinematics`).

Baselines, on exactly the val anchors the models are scored on (ego frame at the anchor,
x forward, y left; the anchor's velocity ``v`` and acceleration ``a`` from the sample):

* ``standing-still``: every future position is (0, 0);
* ``constant-velocity``: ``p(t) = v t``;
* ``constant-acceleration``: ``p(t) = v t + a t^2 / 2``.

Where each contract keeps ``v`` and ``a`` is registered per contract
(:data:`KINEMATICS`: the last step of ``history`` for the E2EDriver families,
``ego_state`` for Tiny-SSR, ``speed`` / ``acceleration`` along x for AutoVLA); a
contract without an entry gets no baseline rows. A model whose ADE at 3 s is not below
constant velocity's is flagged in the report.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any, Protocol

import torch

from tsfreq.training.harness.config import HORIZONS_S
from tsfreq.training.harness.metrics import DisplacementAccumulator

BASELINES = ("standing-still", "constant-velocity", "constant-acceleration")

Kinematics = Callable[[dict[str, Any]], tuple[torch.Tensor, torch.Tensor]]
"""batch -> (velocity [B, 2], acceleration [B, 2]) at the anchor, ego frame."""


class ValData(Protocol):
    future_step_s: float
    future_steps: int

    def val_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]: ...


def _history_kinematics(batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    last = torch.nan_to_num(batch["history"][:, -1].double())  # x, y, vx, vy, ax, ay at t
    return last[:, 2:4], last[:, 4:6]


def _ego_state_kinematics(batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    state = torch.nan_to_num(batch["ego_state"].double())  # speed, vx, vy, ax, ay
    return state[:, 1:3], state[:, 3:5]


def _speed_kinematics(batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    speed = torch.nan_to_num(batch["speed"].double()).reshape(-1)
    accel = torch.nan_to_num(batch["acceleration"].double()).reshape(-1)
    zero = torch.zeros_like(speed)
    return torch.stack([speed, zero], 1), torch.stack([accel, zero], 1)


KINEMATICS: dict[str, Kinematics] = {
    "e2edriver": _history_kinematics,
    "bev-e2edriver": _history_kinematics,
    "tiny-ssr": _ego_state_kinematics,
    "autovla": _speed_kinematics,
}


def register_kinematics(contract: str, kinematics: Kinematics) -> None:
    """Tell the baselines where ``contract``'s batches keep the anchor's velocity and acceleration."""
    KINEMATICS[contract] = kinematics


def baseline_trajectories(velocity: torch.Tensor, acceleration: torch.Tensor, step_s: float,
                          steps: int) -> dict[str, torch.Tensor]:
    """The three baselines' futures [B, steps, 2] at ``k * step_s``, ``k = 1..steps``."""
    t = torch.arange(1, steps + 1, dtype=torch.float64) * step_s
    v, a = velocity.double()[:, None, :], acceleration.double()[:, None, :]
    tt = t[None, :, None]
    return {
        "standing-still": torch.zeros(velocity.shape[0], steps, 2, dtype=torch.float64),
        "constant-velocity": v * tt,
        "constant-acceleration": v * tt + 0.5 * a * tt**2,
    }


def baseline_metrics(contract: str, data: ValData, batch_size: int = 64,
                     num_workers: int = 0) -> dict[str, dict[str, float]] | None:
    """Baseline name -> ADE/FDE dict over ``data``'s val set; None if ``contract`` has no kinematics."""
    kinematics = KINEMATICS.get(contract)
    if kinematics is None:
        return None
    accs = {name: DisplacementAccumulator(data.future_step_s, data.future_steps, HORIZONS_S) for name in BASELINES}
    for batch in data.val_batches(batch_size, num_workers):
        future = batch.get("future")
        if not isinstance(future, torch.Tensor) or future.shape[0] == 0:
            continue
        velocity, acceleration = kinematics(batch)
        preds = baseline_trajectories(velocity, acceleration, data.future_step_s, data.future_steps)
        for name, pred in preds.items():
            accs[name].update(pred, future.double(), batch.get("future_mask"))
    return {name: acc.result() for name, acc in accs.items()}


def autocast(device: torch.device, precision: str) -> Any:
    """The autocast context for ``precision`` (a no-op for fp32)."""
    import contextlib

    if precision == "fp32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


def batch_size_of(batch: dict[str, Any]) -> int:
    future = batch.get("future")
    if isinstance(future, torch.Tensor):
        return int(future.shape[0])
    return len(batch.get("sample_id", []))


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def evaluate(loss: Callable[[dict[str, Any], dict[str, Any]], torch.Tensor], model: torch.nn.Module,
             data: ValData, batches: Iterable[dict[str, Any]], device: torch.device, precision: str = "fp32",
             ) -> tuple[float, DisplacementAccumulator, dict[str, int]]:
    """Mean loss, the ADE/FDE accumulator and the summed model ``counts`` over ``batches``.

    A model may return ``"counts": {name: int}`` (e.g. malformed generations); they are
    summed over the batches.
    """
    acc = DisplacementAccumulator(data.future_step_s, data.future_steps, HORIZONS_S)
    counts: dict[str, int] = {}
    was_training = model.training
    model.eval()
    loss_sum, loss_n = 0.0, 0
    with torch.no_grad():
        for batch in batches:
            n = batch_size_of(batch)
            if n == 0:
                continue
            batch = to_device(batch, device)
            with autocast(device, precision):
                output = model(batch)
                value = float(loss(batch, output))
            loss_sum += value * n
            loss_n += n
            for key, count in (output.get("counts") or {}).items():
                counts[str(key)] = counts.get(str(key), 0) + int(count)
            modes = output.get("modes")
            acc.update(output["trajectory"].float(), batch["future"], batch.get("future_mask"),
                       None if modes is None else modes.float())
    model.train(was_training)
    return (loss_sum / loss_n if loss_n else math.nan), acc, counts
