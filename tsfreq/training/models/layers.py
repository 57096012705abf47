"""Building blocks shared by the reference models: ego branch, trajectory heads, camera sampling.

The ego branch and the three trajectory heads are shared by E2EDriver and BEV-E2EDriver
(the study compares their image encoders, so everything else must be identical); the
camera projection and the sampling cross-attention are shared by BEV-E2EDriver and
Tiny-SSR. Shapes follow :mod:`tsfreq.training.data.samples`.
"""

from __future__ import annotations

import itertools
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from tsfreq.errors import OptionError
from tsfreq.training.data.frames import normalize_images

HEADS = ("deterministic", "gmm", "multimodal", "combined")
"""E2EDriver's trajectory heads: MSE regression, Gaussian mixture (NLL), winner-takes-all with mode probabilities."""


def float_images(images: torch.Tensor, hw: torch.Tensor | None) -> torch.Tensor:
    """Images as float, normalising uint8 batches (``image_dtype="uint8"``) on their device."""
    if images.is_floating_point():
        return images
    return normalize_images(images, image_hw=hw)


def mlp(sizes: list[int], dropout: float = 0.0) -> nn.Sequential:
    """Linear layers with GELU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.GELU())
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


def transformer(dim: int, heads: int, layers: int, mlp_ratio: float, dropout: float = 0.0) -> nn.TransformerEncoder:
    """A pre-norm transformer encoder (batch first)."""
    layer = nn.TransformerEncoderLayer(dim, heads, int(dim * mlp_ratio), dropout, activation="gelu",
                                       batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class EgoEncoder(nn.Module):
    """MLP over the flattened ego history (x, y, vx, vy, ax, ay per step), its validity mask and the command.

    Unknown history steps are zero in the sample; the mask tells the MLP which zeros
    are real. ``scale`` divides the history so that metres and m/s enter at order one.
    """

    def __init__(self, history_steps: int, command_dim: int, dim: int, hidden: int, scale: float = 10.0) -> None:
        super().__init__()
        self.history_steps = history_steps
        self.scale = scale
        self.net = mlp([history_steps * 6 + history_steps + command_dim, hidden, dim])

    def forward(self, history: torch.Tensor, history_mask: torch.Tensor | None, command: torch.Tensor) -> torch.Tensor:
        b, steps = history.shape[0], history.shape[1]
        if steps != self.history_steps:
            raise OptionError(f"model built for {self.history_steps} history steps, the batch has {steps} "
                              "(set the preset's history_steps to the contract's)")
        mask = history_mask if history_mask is not None else torch.ones(b, steps, dtype=torch.bool,
                                                                        device=history.device)
        m = mask.to(history.dtype)
        x = torch.cat([(history * m[..., None]).reshape(b, -1) / self.scale, m, command.to(history.dtype)], dim=-1)
        return self.net(x)


class TrajectoryHead(nn.Module):
    """One of E2EDriver's three heads over a fused feature vector.

    * ``deterministic``: one trajectory (trained with MSE).
    * ``gmm``: K Gaussian trajectories with per-step diagonal sigmas and mixture logits
      (trained with the mixture NLL); ``trajectory`` is the mean of the most probable
      component.
    * ``multimodal``: M trajectories with mode logits (winner-takes-all + -log p of the
      winner); ``trajectory`` is the most probable mode.
    * ``combined``: all three at once, trained with the study's combined objective
      ``l_mse * MSE + l_gmm * GMM-NLL + l_mnll * multi-modal`` (``loss_weights``);
      ``trajectory`` is the deterministic head's, ``modes`` / ``mode_logits`` the
      multi-modal head's, the mixture's are ``gmm_modes`` / ``gmm_sigmas`` / ``gmm_logits``.

    Positions are predicted in units of ``position_scale`` metres so that a freshly
    initialised head starts at the right order of magnitude for 5 s of driving.
    """

    def __init__(self, kind: str, in_dim: int, hidden: int, steps: int, modes: int = 4,
                 position_scale: float = 10.0, min_sigma: float = 0.01,
                 loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> None:
        super().__init__()
        if kind not in HEADS:
            raise OptionError(f"head {kind!r}: choose one of {', '.join(HEADS)}")
        if len(loss_weights) != 3 or any(w < 0 for w in loss_weights):
            raise OptionError(f"loss_weights {loss_weights!r}: three non-negative weights (mse, gmm, mnll)")
        self.loss_weights = tuple(float(w) for w in loss_weights)
        if kind == "combined":
            self.parts = nn.ModuleDict({k: TrajectoryHead(k, in_dim, hidden, steps, modes, position_scale, min_sigma)
                                        for k in ("deterministic", "gmm", "multimodal")})
            self.kind, self.steps, self.modes = kind, steps, modes
            return
        self.kind, self.steps, self.modes = kind, steps, (1 if kind == "deterministic" else modes)
        self.position_scale, self.min_sigma = position_scale, min_sigma
        per_mode = steps * 2 * (2 if kind == "gmm" else 1)
        logits = 0 if kind == "deterministic" else self.modes
        self.net = mlp([in_dim, hidden, self.modes * per_mode + logits])

    def forward(self, feature: torch.Tensor) -> dict[str, Any]:
        if self.kind == "combined":
            det = self.parts["deterministic"](feature)
            gmm = self.parts["gmm"](feature)
            multi = self.parts["multimodal"](feature)
            return {"trajectory": det["trajectory"], "modes": multi["modes"], "mode_logits": multi["mode_logits"],
                    "gmm_modes": gmm["modes"], "gmm_sigmas": gmm["sigmas"], "gmm_logits": gmm["mode_logits"],
                    "loss_weights": self.loss_weights}
        b = feature.shape[0]
        raw = self.net(feature)
        if self.kind == "deterministic":
            return {"trajectory": raw.view(b, self.steps, 2) * self.position_scale}
        logits, rest = raw[:, : self.modes], raw[:, self.modes :]
        if self.kind == "gmm":
            rest = rest.view(b, self.modes, self.steps, 4)
            modes = rest[..., :2] * self.position_scale
            sigmas = F.softplus(rest[..., 2:]) * self.position_scale * 0.1 + self.min_sigma
        else:
            modes = rest.view(b, self.modes, self.steps, 2) * self.position_scale
        best = logits.argmax(dim=-1)
        out = {"trajectory": modes[torch.arange(b, device=modes.device), best], "modes": modes,
               "mode_logits": logits}
        if self.kind == "gmm":
            out["sigmas"] = sigmas
        return out


def command_dim_check(command: torch.Tensor, expected: int) -> None:
    if command.shape[-1] != expected:
        raise OptionError(f"model built for a {expected}-way command, the batch has {command.shape[-1]}")


# --------------------------------------------------------------------------- cameras


def add_bev_grid(module: nn.Module, size: int, dim: int, bev_range: float, heights: tuple[float, ...]) -> None:
    """Give ``module`` a square BEV grid: learned queries and positions per cell, and its reference points.

    Registers ``bev_queries`` and ``bev_pos`` [size * size, dim] and the non-persistent
    buffer ``reference_points`` [size * size * P, 3] (see :func:`bev_reference_points`).
    """
    cells = size * size
    module.bev_queries = nn.Parameter(torch.randn(cells, dim) * 0.02)
    module.bev_pos = nn.Parameter(torch.randn(cells, dim) * 0.02)
    module.register_buffer("reference_points", bev_reference_points(size, size, bev_range, bev_range,
                                                                    heights).reshape(-1, 3), persistent=False)


def bev_reference_points(rows: int, cols: int, x_range: float, y_range: float,
                         heights: tuple[float, ...]) -> torch.Tensor:
    """Ego-frame points [rows * cols, P, 3] at BEV cell centres and pillar heights.

    Row 0 is the farthest ahead (x = +x_range side), column 0 the farthest left
    (y = +y_range), so the grid reads like a map with the car facing up.
    """
    xs = (torch.arange(rows, dtype=torch.float32) + 0.5) / rows * (-2 * x_range) + x_range
    ys = (torch.arange(cols, dtype=torch.float32) + 0.5) / cols * (-2 * y_range) + y_range
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    z = torch.tensor(heights, dtype=torch.float32)
    pts = torch.stack(torch.broadcast_tensors(gx[..., None], gy[..., None], z.view(1, 1, -1)), dim=-1)
    return pts.reshape(rows * cols, len(heights), 3)


def project_to_cameras(points: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                       image_hw: torch.Tensor | None, canvas_hw: tuple[int, int],
                       min_depth: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ego-frame points into every camera: grid_sample coordinates and a validity mask.

    points: [N, 3] (x forward, y left, z up, metres); intrinsics: [B, V, 3, 3] of the
    output images (OpenCV pixel centres); extrinsics: [B, V, 4, 4] camera-to-ego in the
    optical convention (x right, y down, z forward); image_hw: [B, V, 2] valid
    (height, width) inside the zero-padded canvas of size ``canvas_hw``.
    Returns grid [B, V, N, 2] in [-1, 1] (align_corners=False) and valid [B, V, N]:
    in front of the camera (depth > ``min_depth``) and inside the camera's valid image.
    """
    rot = extrinsics[..., :3, :3]  # camera axes in ego coordinates
    trans = extrinsics[..., :3, 3]
    rel = points[None, None] - trans[:, :, None, :]  # [B, V, N, 3]
    cam = rel @ rot  # R^T (p - t) for row vectors
    depth = cam[..., 2]
    pix = cam @ intrinsics.transpose(-1, -2)
    z = pix[..., 2].clamp_min(1e-5)
    u, v = pix[..., 0] / z, pix[..., 1] / z
    canvas_h, canvas_w = canvas_hw
    if image_hw is None:
        valid_h = torch.full_like(u, float(canvas_h))
        valid_w = torch.full_like(u, float(canvas_w))
    else:
        hw = image_hw.to(u.dtype)
        valid_h, valid_w = hw[..., 0, None], hw[..., 1, None]
    valid = (depth > min_depth) & (u >= -0.5) & (u < valid_w - 0.5) & (v >= -0.5) & (v < valid_h - 0.5)
    grid = torch.stack([(2 * u + 1) / canvas_w - 1, (2 * v + 1) / canvas_h - 1], dim=-1)
    grid = torch.where(valid[..., None], grid, torch.full_like(grid, -2.0))  # outside: grid_sample gives zeros
    return grid, valid


class CameraSamplingAttention(nn.Module):
    """Spatial cross-attention by sampling: each BEV query reads the image features at the
    projections of its pillar points into every camera that sees them.

    The query predicts one weight per (head, pillar height); weights are softmaxed over the
    valid (camera, height) samples only, so points behind a camera, outside its image or
    in its padding contribute nothing, and a query seen by no camera reads zeros. This is
    BEVFormer's spatial cross-attention without the learned sampling offsets.
    """

    def __init__(self, dim: int, heads: int, heights: int, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % heads:
            raise OptionError(f"dim {dim} must be divisible by heads {heads}")
        self.dim, self.heads, self.heights = dim, heads, heights
        self.value = nn.Conv2d(dim, dim, 1)
        self.weights = nn.Linear(dim, heads * heights)
        self.out = nn.Linear(dim, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, queries: torch.Tensor, features: torch.Tensor, grid: torch.Tensor, valid: torch.Tensor,
                camera_mask: torch.Tensor | None = None) -> torch.Tensor:
        """queries [B, N, C]; features [B, V, C, h, w]; grid [B, V, N * P, 2]; valid [B, V, N * P] -> [B, N, C]."""
        b, v, c, h, w = features.shape
        n, p, heads = queries.shape[1], self.heights, self.heads
        values = self.value(features.reshape(b * v, c, h, w))
        sampled = F.grid_sample(values, grid.reshape(b * v, n * p, 1, 2), mode="bilinear", padding_mode="zeros",
                                align_corners=False)  # [B*V, C, N*P, 1]
        sampled = sampled.view(b, v, heads, c // heads, n, p)
        ok = valid.view(b, v, n, p)
        if camera_mask is not None:
            ok = ok & camera_mask[:, :, None, None]
        logits = self.weights(queries).view(b, n, heads, p).permute(0, 2, 1, 3)  # [B, heads, N, P]
        logits = logits[:, None].expand(b, v, heads, n, p)
        logits = logits.masked_fill(~ok[:, :, None], float("-inf"))
        flat = logits.permute(0, 2, 3, 1, 4).reshape(b, heads, n, v * p)
        attn = torch.softmax(flat, dim=-1).nan_to_num(0.0)  # all-invalid rows: zeros
        attn = attn.view(b, heads, n, v, p).permute(0, 3, 1, 2, 4)  # [B, V, heads, N, P]
        out = torch.einsum("bvhcnp,bvhnp->bnhc", sampled, attn).reshape(b, n, c)
        return self.dropout(self.out(out))


class BevEncoderLayer(nn.Module):
    """BEV queries -> (optional self-attention) -> camera sampling cross-attention -> FFN, pre-norm residuals."""

    def __init__(self, dim: int, heads: int, heights: int, mlp_ratio: float, self_attention: bool = True,
                 dropout: float = 0.0) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True) if self_attention \
            else None
        self.norm_self = nn.LayerNorm(dim) if self_attention else None
        self.norm_cross = nn.LayerNorm(dim)
        self.cross = CameraSamplingAttention(dim, heads, heights, dropout)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = mlp([dim, int(dim * mlp_ratio), dim], dropout)

    def forward(self, bev: torch.Tensor, pos: torch.Tensor, features: torch.Tensor, grid: torch.Tensor,
                valid: torch.Tensor, camera_mask: torch.Tensor | None) -> torch.Tensor:
        if self.self_attn is not None and self.norm_self is not None:
            q = self.norm_self(bev) + pos
            bev = bev + self.self_attn(q, q, self.norm_self(bev), need_weights=False)[0]
        bev = bev + self.cross(self.norm_cross(bev) + pos, features, grid, valid, camera_mask)
        return bev + self.ffn(self.norm_ffn(bev))
