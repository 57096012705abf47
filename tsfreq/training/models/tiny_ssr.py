"""Tiny-SSR: ResNet-18 + one-level FPN, a 50x50 BEV encoder over two frames, command-conditioned
waypoint queries and a latent world model (the compact SSR of shared/docs/models.md).

Per forward pass:

1. Every camera of every context frame (t - 0.5 s, t) goes through ResNet-18 and a
   one-level FPN (``fpn_level`` 5: C5 at stride 32) to ``dim`` channels.
2. One encoder layer builds each frame's BEV map: learned BEV queries are fused with
   the previous frame's BEV (the queries themselves for the oldest frame), then read
   the image features by camera-sampling cross-attention (intrinsics, extrinsics) and
   pass an FFN. Frames are encoded oldest first, each one the next one's "previous".
   Previous BEV maps are not warped by the ego motion (the grid is ego-centred per
   frame); the fusion layer has to learn the shift.
3. One decoder layer: ``future_steps`` waypoint queries per command, conditioned on the
   command's embedding and the ego state, attend to the current BEV map; each query
   predicts a displacement, accumulated into waypoints. ``per_command`` holds all the
   commands' trajectories; ``trajectory`` is the sample's command's.
4. The latent world model predicts the next step's BEV map from the current one,
   modulated (FiLM) by the chosen plan's queries. Its target, when the batch carries
   ``recon_images`` (the reconstruction frame, t + 0.5 s by the contract), is the BEV map
   the same encoder builds from that frame with the current map as "previous",
   computed without gradients (detached).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from tsfreq.errors import OptionError
from tsfreq.training.models.layers import (
    BevEncoderLayer,
    add_bev_grid,
    command_dim_check,
    cumsum,
    float_images,
    mlp,
    project_to_cameras,
)
from tsfreq.training.models.resnet import ResNet18


@dataclass(frozen=True)
class TinySSRConfig:
    """Options of Tiny-SSR."""

    width: int = 64  # ResNet-18 base width
    fpn_level: int = 5  # the one FPN level: 4 (stride 16) or 5 (stride 32)
    dim: int = 256
    heads: int = 8
    bev_size: int = 50
    bev_range: float = 51.2
    pillar_heights: tuple[float, ...] = (-0.5, 0.5, 1.5, 2.5)
    encoder_mlp_ratio: float = 4.0
    decoder_mlp_ratio: float = 4.0
    world_blocks: int = 2  # residual 3x3 conv blocks of the world model
    future_steps: int = 6
    command_dim: int = 4
    ego_state_dim: int = 6  # speed, vx, vy, ax, ay, yaw rate (the sample's ego_state)
    position_scale: float = 5.0  # metres per unit of a waypoint displacement
    dropout: float = 0.0
    pretrained: str | bool | None = False  # a torchvision ResNet-18 state dict; None: required (study preset)
    frozen_stages: int = -1  # -1: none; 0: the stem; k: the stem and stages 1..k (mmdet's meaning)
    norm_eval: bool = False  # backbone batch norm: running statistics and affine parameters frozen


class OneLevelFPN(nn.Module):
    """FPN reduced to one output level: a 1x1 lateral and a 3x3 output convolution."""

    def __init__(self, cin: int, dim: int) -> None:
        super().__init__()
        self.lateral = nn.Conv2d(cin, dim, 1)
        self.output = nn.Conv2d(dim, dim, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.output(self.lateral(x))


class WaypointDecoderLayer(nn.Module):
    """Self-attention among the waypoint queries, cross-attention to the BEV tokens, FFN (pre-norm)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ffn = mlp([dim, int(dim * mlp_ratio), dim], dropout)

    def forward(self, queries: torch.Tensor, memory: torch.Tensor, memory_pos: torch.Tensor) -> torch.Tensor:
        q = self.norm1(queries)
        queries = queries + self.self_attn(q, q, q, need_weights=False)[0]
        queries = queries + self.cross_attn(self.norm2(queries), memory + memory_pos, memory, need_weights=False)[0]
        return queries + self.ffn(self.norm3(queries))


class WorldModel(nn.Module):
    """Next-step BEV features from the current ones, FiLM-modulated by the plan (residual conv blocks)."""

    def __init__(self, dim: int, blocks: int) -> None:
        super().__init__()
        self.film = nn.Linear(dim, 2 * dim)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), nn.GELU(), nn.Conv2d(dim, dim, 3, padding=1))
            for _ in range(blocks))

    def forward(self, bev: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(plan)[..., None, None].chunk(2, dim=1)
        x = bev * (1 + gamma) + beta
        for block in self.blocks:
            x = x + block(x)
        return x


class TinySSR(nn.Module):
    """Tiny-SSR over the ``tiny-ssr`` contract's batches (see the module docstring)."""

    bev_queries: nn.Parameter  # [cells, dim], set by add_bev_grid
    bev_pos: nn.Parameter  # [cells, dim]
    reference_points: torch.Tensor  # [cells * pillars, 3] ego-frame points, a non-persistent buffer

    def __init__(self, config: TinySSRConfig) -> None:
        super().__init__()
        self.config = cfg = config
        if cfg.fpn_level not in (4, 5):
            raise OptionError(f"tiny-ssr: fpn_level {cfg.fpn_level} must be 4 or 5")
        if cfg.dim % cfg.heads:
            raise OptionError(f"tiny-ssr: dim {cfg.dim} must be divisible by heads {cfg.heads}")
        self.backbone = ResNet18(cfg.width, stages=cfg.fpn_level - 1)
        self.fpn = OneLevelFPN(self.backbone.channels[-1], cfg.dim)
        add_bev_grid(self, cfg.bev_size, cfg.dim, cfg.bev_range, cfg.pillar_heights)
        self.temporal = nn.Linear(2 * cfg.dim, cfg.dim)
        self.encoder = BevEncoderLayer(cfg.dim, cfg.heads, len(cfg.pillar_heights), cfg.encoder_mlp_ratio,
                                       self_attention=False, dropout=cfg.dropout)
        self.bev_norm = nn.LayerNorm(cfg.dim)
        self.waypoint_queries = nn.Parameter(torch.randn(cfg.future_steps, cfg.dim) * 0.02)
        self.command_embedding = nn.Parameter(torch.randn(cfg.command_dim, cfg.dim) * 0.02)
        self.ego = mlp([cfg.ego_state_dim, cfg.dim, cfg.dim])
        self.decoder = WaypointDecoderLayer(cfg.dim, cfg.heads, cfg.decoder_mlp_ratio, cfg.dropout)
        self.waypoint_out = nn.Linear(cfg.dim, 2)
        self.world = WorldModel(cfg.dim, cfg.world_blocks)
        if not -1 <= cfg.frozen_stages <= len(self.backbone.stages):
            raise OptionError(f"tiny-ssr: frozen_stages {cfg.frozen_stages} must be -1..{len(self.backbone.stages)}")
        self._freeze()

    def _freeze(self) -> None:
        """Frozen stages take no gradient; under ``norm_eval`` no backbone batch norm layer does either."""
        cfg = self.config
        frozen: list[nn.Module] = []
        if cfg.frozen_stages >= 0:
            frozen.append(self.backbone.stem)
            frozen += list(self.backbone.stages)[:cfg.frozen_stages]
        if cfg.norm_eval:
            frozen += [m for m in self.backbone.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        for module in frozen:
            for p in module.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> TinySSR:
        """As nn.Module.train; frozen stages and (``norm_eval``) the backbone's batch norms stay in eval mode."""
        super().train(mode)
        cfg = self.config
        if mode and cfg.frozen_stages >= 0:
            self.backbone.stem.eval()
            for stage in list(self.backbone.stages)[:cfg.frozen_stages]:
                stage.eval()
        if mode and cfg.norm_eval:
            for m in self.backbone.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    def image_features(self, images: torch.Tensor) -> torch.Tensor:
        """[B, F, V, 3, H, W] -> [B, F, V, dim, h, w] (one FPN level)."""
        lead = images.shape[:-3]
        levels = self.backbone(images.flatten(0, len(lead) - 1))
        feats = self.fpn(levels[-1])
        return feats.view(*lead, *feats.shape[1:])

    def encode(self, feats: torch.Tensor, previous: torch.Tensor | None, grid: torch.Tensor, valid: torch.Tensor,
               camera_mask: torch.Tensor | None) -> torch.Tensor:
        """One frame's BEV tokens [B, cells, dim] from its features [B, V, dim, h, w] and the previous BEV."""
        b = feats.shape[0]
        queries = self.bev_queries[None].expand(b, -1, -1)
        prev = queries if previous is None else previous
        bev = queries + self.temporal(torch.cat([queries, prev], dim=-1))
        return self.bev_norm(self.encoder(bev, self.bev_pos[None], feats, grid, valid, camera_mask))

    def _to_map(self, tokens: torch.Tensor) -> torch.Tensor:
        s = self.config.bev_size
        return tokens.transpose(1, 2).reshape(tokens.shape[0], -1, s, s)

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        cfg = self.config
        images = batch["images"]
        if images.dim() != 6:
            raise OptionError(f"tiny-ssr expects images [B, frames, V, 3, H, W], got {tuple(images.shape)} "
                              "(use manifests of the tiny-ssr contract)")
        command = batch["command"]
        command_dim_check(command, cfg.command_dim)
        images = float_images(images, batch.get("images_hw"))
        b, frames, _v, _, h, w = images.shape
        hw = batch.get("images_hw")
        grid, valid = project_to_cameras(self.reference_points, batch["intrinsics"].to(images.dtype),
                                         batch["extrinsics"].to(images.dtype), hw[:, -1] if hw is not None else None,
                                         (h, w))
        mask = batch.get("camera_mask")
        camera_mask = mask.bool() if mask is not None else None
        feats = self.image_features(images)
        bev: torch.Tensor | None = None
        for f in range(frames):
            bev = self.encode(feats[:, f], bev, grid, valid, camera_mask)
        assert bev is not None

        c, t = cfg.command_dim, cfg.future_steps
        ego = self.ego(batch["ego_state"].to(images.dtype))  # [B, dim]
        queries = (self.waypoint_queries[None, None] + self.command_embedding[None, :, None]
                   + ego[:, None, None])  # [B, C, T, dim]
        decoded = self.decoder(queries.reshape(b, c * t, -1), bev, self.bev_pos[None]).view(b, c, t, -1)
        per_command = cumsum(self.waypoint_out(decoded) * cfg.position_scale, dim=2)
        chosen = command.argmax(dim=-1)
        rows = torch.arange(b, device=images.device)
        out = {"trajectory": per_command[rows, chosen], "per_command": per_command}

        bev_map = self._to_map(bev)
        out["bev_predicted"] = self.world(bev_map, decoded[rows, chosen].mean(dim=1))
        if "recon_images" in batch:
            with torch.no_grad():
                recon = float_images(batch["recon_images"], batch.get("recon_images_hw"))
                target = self.encode(self.image_features(recon[:, None])[:, 0], bev.detach(), grid, valid,
                                     camera_mask)
            out["bev_target"] = self._to_map(target).detach()
        return out


PRETRAINED_REQUIRED = (
    "tiny-ssr: params.pretrained is required by this preset: the path of a local ImageNet ResNet-18 state dict "
    "in torchvision's layout (e.g. resnet18-f37072fd.pth; nothing is downloaded), since the protocol's backbone "
    "lr x 0.1 presumes a pretrained backbone; set pretrained = false to train from random weights (the results "
    "row's config records it)")


def build(**options: Any) -> TinySSR:
    """Tiny-SSR from preset options; ``pretrained`` (a path) loads the backbone from a torchvision ResNet-18."""
    from tsfreq.training.models.config import from_options
    from tsfreq.training.models.weights import load_torchvision_resnet18

    config = from_options(TinySSRConfig, "tiny-ssr", options)
    if config.pretrained is None and not _on_meta():  # (parameter counting builds on the meta device)
        raise OptionError(PRETRAINED_REQUIRED)
    if config.pretrained is True or (isinstance(config.pretrained, str) and not config.pretrained):
        raise OptionError("tiny-ssr: pretrained must be a path to a torchvision ResNet-18 state dict, or false")
    model = TinySSR(config)
    if isinstance(config.pretrained, str) and not _on_meta():
        load_torchvision_resnet18(model.backbone, config.pretrained, "tiny-ssr: pretrained")
    return model


def _on_meta() -> bool:
    return torch.empty(0).device.type == "meta"
