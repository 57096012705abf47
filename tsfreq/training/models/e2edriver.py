"""E2EDriver: per-camera CNN + in-camera ViT, a transformer across cameras, ego MLP, one of three heads.

Written from the description in shared/docs/models.md (no upstream code): each camera
image goes through a small SqueezeNet-like CNN whose feature map is pooled to a fixed
``tokens x tokens`` grid (16 x 16 at the study's size, whatever the image size), a
2-block ViT fuses those tokens into one embedding per camera, a 2-layer transformer
mixes the cameras (padded cameras masked out), and the result is concatenated with the
ego branch (history + command) before the trajectory head picked by ``head``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from tsfreq.errors import OptionError
from tsfreq.training.models.layers import (
    AdaptiveAvgPool2d,
    EgoEncoder,
    TrajectoryHead,
    command_dim_check,
    float_images,
    transformer,
)


@dataclass(frozen=True)
class E2EDriverConfig:
    """Options of E2EDriver (and of the ego branch and heads BEV-E2EDriver shares)."""

    head: str = "deterministic"  # deterministic | gmm | multimodal | combined
    loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # combined head: (mse, gmm, mnll)
    modes: int = 4  # K of the mixture, M of the multi-modal head
    dim: int = 512  # in-camera ViT width
    tokens: int = 16  # the CNN map is pooled to tokens x tokens
    vit_layers: int = 2
    vit_heads: int = 8
    vit_mlp_ratio: float = 4.0
    fusion_layers: int = 2  # transformer across cameras
    fusion_heads: int = 8
    fusion_mlp_ratio: float = 2.0
    cnn_width: float = 1.0  # SqueezeNet channel multiplier
    ego_dim: int = 256
    ego_hidden: int = 256
    head_hidden: int = 512
    max_cameras: int = 8
    history_steps: int = 16
    future_steps: int = 20
    command_dim: int = 4
    image_noise: float = 0.0  # std of Gaussian noise added to the (normalised) images while training
    random_erasing: float = 0.0  # probability of erasing one rectangle per image while training (torchvision's)
    dropout: float = 0.0


class Fire(nn.Module):
    """SqueezeNet's fire module: 1x1 squeeze, then parallel 1x1 and 3x3 expands, concatenated."""

    def __init__(self, cin: int, squeeze: int, expand: int) -> None:
        super().__init__()
        self.squeeze = nn.Sequential(nn.Conv2d(cin, squeeze, 1), nn.ReLU(inplace=True))
        self.expand1 = nn.Sequential(nn.Conv2d(squeeze, expand, 1), nn.ReLU(inplace=True))
        self.expand3 = nn.Sequential(nn.Conv2d(squeeze, expand, 3, padding=1), nn.ReLU(inplace=True))
        self.out_channels = 2 * expand

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.squeeze(x)
        return torch.cat([self.expand1(s), self.expand3(s)], dim=1)


class SqueezeCNN(nn.Module):
    """A SqueezeNet-1.1-like feature extractor at stride 16 (about 0.7 M parameters at width 1)."""

    def __init__(self, width: float = 1.0) -> None:
        super().__init__()

        def c(n: int) -> int:
            return max(4, int(round(n * width)))

        plan: list[tuple[int, int] | str] = [(16, 64), (16, 64), "pool", (32, 128), (32, 128), "pool",
                                              (48, 192), (48, 192), (64, 256), (64, 256)]
        layers: list[nn.Module] = [nn.Conv2d(3, c(64), 3, stride=2, padding=1), nn.ReLU(inplace=True),
                                   nn.MaxPool2d(3, 2, padding=1)]
        channels = c(64)
        for step in plan:
            if step == "pool":
                layers.append(nn.MaxPool2d(3, 2, padding=1))
                continue
            assert isinstance(step, tuple)
            fire = Fire(channels, c(step[0]), c(step[1]))
            layers.append(fire)
            channels = fire.out_channels
        self.features = nn.Sequential(*layers)
        self.out_channels = channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)


def add_image_noise(images: torch.Tensor, std: float, training: bool) -> torch.Tensor:
    """The study's training augmentation: Gaussian noise on the normalised images (train mode only)."""
    if training and std > 0:
        return images + torch.randn_like(images) * std
    return images


ERASE_SCALE = (0.02, 0.33)
ERASE_RATIO = (0.3, 3.3)
ERASE_ATTEMPTS = 10
"""torchvision's RandomErasing defaults: area share, aspect ratio (drawn log-uniformly), tries per image."""


def random_erasing(images: torch.Tensor, p: float, value: float = 0.0,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """torchvision's ``RandomErasing(p, scale=(0.02, 0.33), ratio=(0.3, 3.3), value=0)`` on normalised images.

    images [..., C, H, W]: each image independently, with probability ``p``, gets one
    rectangle of all channels set to ``value``; its area is a uniform share of the image in
    ``scale``, its aspect ratio log-uniform in ``ratio``, and up to 10 draws are tried for
    one that fits (none fits: the image is left as it is), as torchvision does. Vectorised
    over the images; the draws come from ``generator`` (CPU) or torch's default generator.
    """
    if p <= 0:
        return images
    *lead, _, h, w = images.shape
    n = math.prod(lead)
    k = ERASE_ATTEMPTS
    draw = torch.rand(n, 2 * k + 3, generator=generator)
    area = h * w * (ERASE_SCALE[0] + (ERASE_SCALE[1] - ERASE_SCALE[0]) * draw[:, :k])
    log_lo, log_hi = torch.log(torch.tensor(ERASE_RATIO[0])), torch.log(torch.tensor(ERASE_RATIO[1]))
    aspect = torch.exp(log_lo + (log_hi - log_lo) * draw[:, k:2 * k])
    eh = torch.round(torch.sqrt(area * aspect)).long()
    ew = torch.round(torch.sqrt(area / aspect)).long()
    fits = (eh < h) & (ew < w)
    first = torch.where(fits.any(1), fits.float().argmax(1), torch.full((n,), -1))
    rows = torch.arange(n)
    eh, ew = eh[rows, first.clamp_min(0)], ew[rows, first.clamp_min(0)]
    apply = (draw[:, -3] < p) & (first >= 0)
    top = (draw[:, -2] * (h - eh + 1).float()).long().clamp_max(h - 1)
    left = (draw[:, -1] * (w - ew + 1).float()).long().clamp_max(w - 1)
    device = images.device
    ys = torch.arange(h, device=device)[None, :, None]
    xs = torch.arange(w, device=device)[None, None, :]
    top, left, eh, ew, apply = (t.to(device) for t in (top, left, eh, ew, apply))
    mask = ((ys >= top[:, None, None]) & (ys < (top + eh)[:, None, None]) & (xs >= left[:, None, None])
            & (xs < (left + ew)[:, None, None]) & apply[:, None, None])
    mask = mask.view(*lead, 1, h, w)
    return images.masked_fill(mask, value)


class E2EDriver(nn.Module):
    """Multi-camera E2EDriver over the ``e2edriver`` contract's batches (see the module docstring)."""

    def __init__(self, config: E2EDriverConfig) -> None:
        super().__init__()
        self.config = cfg = config
        if cfg.dim % cfg.vit_heads or cfg.dim % cfg.fusion_heads:
            raise OptionError(f"e2edriver: dim {cfg.dim} must be divisible by vit_heads and fusion_heads")
        self.cnn = SqueezeCNN(cfg.cnn_width)
        self.project = nn.Conv2d(self.cnn.out_channels, cfg.dim, 1)
        self.pool = AdaptiveAvgPool2d(cfg.tokens)  # deterministic on CUDA (layers.AdaptiveAvgPool2d)
        self.token_pos = nn.Parameter(torch.randn(1, cfg.tokens * cfg.tokens, cfg.dim) * 0.02)
        self.vit = transformer(cfg.dim, cfg.vit_heads, cfg.vit_layers, cfg.vit_mlp_ratio, cfg.dropout)
        self.vit_norm = nn.LayerNorm(cfg.dim)
        self.camera_embedding = nn.Parameter(torch.randn(cfg.max_cameras, cfg.dim) * 0.02)
        self.fusion = transformer(cfg.dim, cfg.fusion_heads, cfg.fusion_layers, cfg.fusion_mlp_ratio, cfg.dropout)
        self.fusion_norm = nn.LayerNorm(cfg.dim)
        self.ego = EgoEncoder(cfg.history_steps, cfg.command_dim, cfg.ego_dim, cfg.ego_hidden)
        self.head = TrajectoryHead(cfg.head, cfg.dim + cfg.ego_dim, cfg.head_hidden, cfg.future_steps, cfg.modes,
                                   loss_weights=cfg.loss_weights)

    def camera_embeddings(self, images: torch.Tensor) -> torch.Tensor:
        """[B, V, 3, H, W] -> one embedding per camera [B, V, dim]."""
        b, v = images.shape[:2]
        x = self.cnn(images.flatten(0, 1))
        x = self.pool(self.project(x)).flatten(2).transpose(1, 2)  # [B*V, tokens^2, dim]
        x = self.vit_norm(self.vit(x + self.token_pos))
        return x.mean(dim=1).view(b, v, -1)

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        images = float_images(batch["images"], batch.get("images_hw"))
        b, v = images.shape[:2]
        if v > self.config.max_cameras:
            raise OptionError(f"e2edriver: the batch has {v} cameras, the model at most max_cameras = "
                              f"{self.config.max_cameras}")
        command_dim_check(batch["command"], self.config.command_dim)
        images = add_image_noise(images, self.config.image_noise, self.training)
        if self.training:
            images = random_erasing(images, self.config.random_erasing)
        cams = self.camera_embeddings(images) + self.camera_embedding[:v]
        mask = batch.get("camera_mask")
        present = mask.bool() if mask is not None else torch.ones(b, v, dtype=torch.bool, device=images.device)
        fused = self.fusion_norm(self.fusion(cams, src_key_padding_mask=~present))
        weights = present.to(fused.dtype)[..., None]
        scene = (fused * weights).sum(1) / weights.sum(1).clamp_min(1.0)
        ego = self.ego(batch["history"], batch.get("history_mask"), batch["command"])
        return self.head(torch.cat([scene, ego], dim=-1))


def build(**options: Any) -> E2EDriver:
    from tsfreq.training.models.config import from_options

    return E2EDriver(from_options(E2EDriverConfig, "e2edriver", options))

