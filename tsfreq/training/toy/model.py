"""The toy temporal CNN + MLP: two BEV frames stacked on channels plus the ego history -> future ego positions.

Width W sets capacity: the CNN has W, 2W, 4W, 8W, 8W channels (a stem of stride
``stem_stride``, three stride-2 stages and one at the lowest resolution), pooled to
2 x 2; the ego history goes through a two-layer MLP of width 2W; a two-layer MLP of
width 4W fuses both and regresses the future. The default stem is a 5 x 5 convolution
of stride 4, so a 64 px raster costs what a 32 px one costs with a stride-2 stem while
the first layer still sees every pixel (``stem_stride=2`` is a 3 x 3 stride-2 stem).
Nearly every weight scales with W^2, so parameters grow about quadratically with W
(W = 16, 48, 64 give 292,428, 2,582,124 and 4,579,452 parameters with the default stem,
290,892, 2,577,516 and 4,573,308 with the stride-2 one, with 6 input channels, 11
history steps and 30 future steps, for any raster size; :func:`parameter_count` says
exactly).

By default (``residual=False``, the paper's plain CNN + MLP) the head regresses the
future positions directly, with PyTorch's default initialisation everywhere. With
``residual=True`` (an option, recorded in the run's model parameters) the network
predicts a correction to the constant-velocity extrapolation of the ego's last history
velocity (``v * k * 0.1 s``) and its last layer starts at zero, so an untrained model *is*
constant velocity. Either way the parameter count is the same.

Batch keys (the toy's own contract, ``toy-bev``): ``bev`` [B, 2C, H, W] (frame at t - 0.5 s,
then t), ``history`` [B, Th, 4] (x, y, vx, vy in the anchor ego frame, oldest first),
``future`` [B, T, 2], ``future_mask`` [B, T].
"""

from __future__ import annotations

import itertools
from typing import Any

import torch
from torch import nn

POSITION_SCALE = 10.0  # metres per unit of the network's output and history inputs: keeps both near 1


class ToyBEVNet(nn.Module):
    def __init__(self, width: int = 16, in_channels: int = 6, history_steps: int = 11, future_steps: int = 30,
                 residual: bool = False, step_s: float = 0.1, stem_stride: int = 4) -> None:
        super().__init__()
        w = int(width)
        if w < 1:
            raise ValueError(f"width must be >= 1, got {width}")
        if stem_stride not in (2, 4):
            raise ValueError(f"stem_stride must be 2 or 4, got {stem_stride}")
        chans = [in_channels, w, 2 * w, 4 * w, 8 * w]
        kernel = 3 if stem_stride == 2 else 5
        layers: list[nn.Module] = [nn.Conv2d(in_channels, w, kernel, stride=stem_stride, padding=kernel // 2),
                                   nn.ReLU(inplace=True)]
        for cin, cout in itertools.pairwise(chans[1:]):
            layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.ReLU(inplace=True)]
        layers += [nn.Conv2d(8 * w, 8 * w, 3, padding=1), nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(2),
                   nn.Flatten()]
        self.cnn = nn.Sequential(*layers)
        self.history = nn.Sequential(nn.Linear(history_steps * 4, 2 * w), nn.ReLU(inplace=True),
                                     nn.Linear(2 * w, 2 * w), nn.ReLU(inplace=True))
        self.head = nn.Sequential(nn.Linear(32 * w + 2 * w, 4 * w), nn.ReLU(inplace=True),
                                  nn.Linear(4 * w, 4 * w), nn.ReLU(inplace=True), nn.Linear(4 * w, future_steps * 2))
        self.future_steps = future_steps
        self.residual = residual
        last = self.head[-1]
        assert isinstance(last, nn.Linear)
        if residual:
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        self.register_buffer("times", torch.arange(1, future_steps + 1, dtype=torch.float32) * step_s,
                             persistent=False)

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        bev = batch["bev"].float()
        history = batch["history"].float().flatten(1) / POSITION_SCALE
        fused = torch.cat([self.cnn(bev), self.history(history)], dim=1)
        trajectory = self.head(fused).view(-1, self.future_steps, 2) * POSITION_SCALE
        if self.residual:
            velocity = batch["history"][:, -1, 2:4].float()
            times: torch.Tensor = self.times  # type: ignore[assignment]
            trajectory = trajectory + velocity[:, None, :] * times[None, :, None]
        return {"trajectory": trajectory}


def toy_loss(batch: dict[str, Any], output: dict[str, Any]) -> torch.Tensor:
    """Masked MSE on the future positions, in units of POSITION_SCALE metres."""
    mask = batch["future_mask"].unsqueeze(-1).to(output["trajectory"].dtype)
    err = (output["trajectory"] - batch["future"]) / POSITION_SCALE
    return (err.square() * mask).sum() / (mask.sum() * 2).clamp(min=1)


def toy_kinematics(batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """The anchor's velocity (last history step) and acceleration (velocity change over the last 0.5 s)."""
    history = batch["history"].double()
    velocity = history[:, -1, 2:4]
    lag = min(5, history.shape[1] - 1)
    acceleration = (velocity - history[:, -1 - lag, 2:4]) / (0.1 * lag) if lag else torch.zeros_like(velocity)
    return velocity, acceleration


def parameter_count(width: int, **kwargs: Any) -> int:
    return sum(p.numel() for p in ToyBEVNet(width, **kwargs).parameters())
