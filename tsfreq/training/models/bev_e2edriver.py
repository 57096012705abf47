"""BEV-E2EDriver: E2EDriver with its image encoder replaced by a BEVFormer-style BEV encoder.

No public code exists; this follows shared/docs/models.md. Each camera's image goes
through the same SqueezeNet-like CNN as E2EDriver; a grid of learned BEV queries (the
ego-centred ground plane, x forward, y left) reads those features through sampling
cross-attention at the projections of each cell's pillar points into the cameras, using
the batch's intrinsics and camera-to-ego extrinsics (points behind a camera, outside
its image or in its padding are masked). Self-attention mixes the BEV cells; the BEV map
is then pooled into one scene vector, and the ego branch and trajectory heads are
E2EDriver's, so the two models differ only in how they see.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from tsfreq.errors import OptionError
from tsfreq.training.models.e2edriver import SqueezeCNN, add_image_noise
from tsfreq.training.models.layers import (
    AdaptiveAvgPool2d,
    BevEncoderLayer,
    EgoEncoder,
    TrajectoryHead,
    add_bev_grid,
    command_dim_check,
    float_images,
    project_to_cameras,
)


@dataclass(frozen=True)
class BevE2EDriverConfig:
    """Options of BEV-E2EDriver."""

    head: str = "deterministic"  # deterministic | gmm | multimodal | combined
    loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # combined head: (mse, gmm, mnll)
    modes: int = 4
    bev_size: int = 32  # BEV cells per side
    bev_range: float = 51.2  # metres from the ego origin to the BEV edge, in x and in y
    pillar_heights: tuple[float, ...] = (-0.5, 0.5, 1.5, 2.5)  # metres above the ego origin
    dim: int = 256
    heads: int = 8
    layers: int = 5
    mlp_ratio: float = 4.0
    cnn_width: float = 1.0
    scene_dim: int = 512  # pooled BEV vector
    ego_dim: int = 256
    ego_hidden: int = 256
    head_hidden: int = 512
    history_steps: int = 16
    future_steps: int = 20
    command_dim: int = 4
    image_noise: float = 0.0
    dropout: float = 0.0


class BevE2EDriver(nn.Module):
    """BEV-E2EDriver over the ``bev-e2edriver`` contract's batches (see the module docstring)."""

    bev_queries: nn.Parameter  # [cells, dim], set by add_bev_grid
    bev_pos: nn.Parameter  # [cells, dim]
    reference_points: torch.Tensor  # [cells * pillars, 3] ego-frame points, a non-persistent buffer

    def __init__(self, config: BevE2EDriverConfig) -> None:
        super().__init__()
        self.config = cfg = config
        if cfg.dim % cfg.heads:
            raise OptionError(f"bev-e2edriver: dim {cfg.dim} must be divisible by heads {cfg.heads}")
        if cfg.bev_size < 4:
            raise OptionError(f"bev-e2edriver: bev_size {cfg.bev_size} must be at least 4")
        self.cnn = SqueezeCNN(cfg.cnn_width)
        self.project = nn.Conv2d(self.cnn.out_channels, cfg.dim, 1)
        add_bev_grid(self, cfg.bev_size, cfg.dim, cfg.bev_range, cfg.pillar_heights)
        self.layers = nn.ModuleList(BevEncoderLayer(cfg.dim, cfg.heads, len(cfg.pillar_heights), cfg.mlp_ratio,
                                                    True, cfg.dropout) for _ in range(cfg.layers))
        self.bev_norm = nn.LayerNorm(cfg.dim)
        self.pool = nn.Sequential(
            nn.Conv2d(cfg.dim, cfg.dim, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(cfg.dim, cfg.dim, 3, stride=2, padding=1), nn.GELU(),
            AdaptiveAvgPool2d(4), nn.Flatten(), nn.Linear(cfg.dim * 16, cfg.scene_dim), nn.GELU(),
        )
        self.ego = EgoEncoder(cfg.history_steps, cfg.command_dim, cfg.ego_dim, cfg.ego_hidden)
        self.head = TrajectoryHead(cfg.head, cfg.scene_dim + cfg.ego_dim, cfg.head_hidden, cfg.future_steps,
                                   cfg.modes, loss_weights=cfg.loss_weights)

    def bev_features(self, batch: dict[str, Any]) -> torch.Tensor:
        """The encoded BEV map [B, dim, bev_size, bev_size] (row 0 ahead, column 0 left)."""
        for key in ("intrinsics", "extrinsics"):
            if key not in batch:
                raise OptionError(f"bev-e2edriver needs {key!r} in the batch: use manifests of the bev-e2edriver "
                                  "contract (it carries calibrations)")
        images = float_images(batch["images"], batch.get("images_hw"))
        images = add_image_noise(images, self.config.image_noise, self.training)
        b, v, _, h, w = images.shape
        feats = self.project(self.cnn(images.flatten(0, 1)))
        feats = feats.view(b, v, *feats.shape[1:])
        grid, valid = project_to_cameras(self.reference_points, batch["intrinsics"].to(images.dtype),
                                         batch["extrinsics"].to(images.dtype), batch.get("images_hw"), (h, w))
        mask = batch.get("camera_mask")
        bev = self.bev_queries[None].expand(b, -1, -1)
        for layer in self.layers:
            bev = layer(bev, self.bev_pos[None], feats, grid, valid, mask.bool() if mask is not None else None)
        s = self.config.bev_size
        return self.bev_norm(bev).transpose(1, 2).reshape(b, -1, s, s)

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        command_dim_check(batch["command"], self.config.command_dim)
        scene = self.pool(self.bev_features(batch))
        ego = self.ego(batch["history"], batch.get("history_mask"), batch["command"])
        return self.head(torch.cat([scene, ego], dim=-1))


def build(**options: Any) -> BevE2EDriver:
    from tsfreq.training.models.config import from_options

    return BevE2EDriver(from_options(BevE2EDriverConfig, "bev-e2edriver", options))
