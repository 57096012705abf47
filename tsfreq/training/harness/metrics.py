"""ADE and FDE at a horizon, masked, and their min-over-modes variants.

Definitions (shared/docs/models.md, Metrics), for a trajectory sampled at future steps
``k * step_s``, ``k = 1..T``:

* ADE at H: per sample, the mean L2 distance between predicted and true positions over
  the *valid* steps with ``0 < k * step_s <= H``; samples with no valid step there are
  left out. The reported value is the mean over the samples that count.
* FDE at H: per sample, the L2 distance at the step that lands on H (it must be a grid
  step: a horizon between steps is not interpolated); samples whose step at H is masked
  are left out.
* minADE / minFDE over M modes: per sample the smallest ADE (resp. FDE) of any mode,
  each chosen independently. They are reported beside the deterministic or most likely
  trajectory's metrics, never instead of them.

Only x, y are compared (a heading column, if any, is ignored). Sums and counts are kept
separately (:class:`DisplacementAccumulator`) so that metrics over a whole validation set
do not depend on how it was batched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

_EPS = 1e-6


def horizon_steps(step_s: float, steps: int, horizon_s: float) -> int | None:
    """How many future steps lie in (0, H], or None if no step lands on H (horizon not reported)."""
    if step_s <= 0 or horizon_s <= 0:
        return None
    k = round(horizon_s / step_s)
    if k < 1 or k > steps or abs(k * step_s - horizon_s) > _EPS:
        return None
    return int(k)


def _distances(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L2 over x, y: pred [..., T, >=2], target [B, T, >=2] -> [..., T]."""
    return torch.linalg.vector_norm(pred[..., :2].double() - target[..., :2].double(), dim=-1)


def per_sample_errors(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None,
                      k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(ade, ade_valid, fde, fde_valid) per sample over the first ``k`` steps.

    ``pred`` is [B, T, D] or [B, M, T, D] (then the results are [B, M], ``*_valid`` [B]);
    ``target`` [B, T, D]; ``mask`` [B, T] bool (None: every step valid).
    """
    if mask is None:
        mask = torch.ones(target.shape[:2], dtype=torch.bool, device=target.device)
    dist = _distances(pred[..., :k, :], target[:, None, :k] if pred.dim() == 4 else target[:, :k])
    m = mask[:, :k].to(dist.dtype)
    if pred.dim() == 4:
        m = m[:, None]
    count = m.sum(-1)
    ade = (dist * m).sum(-1) / count.clamp(min=1)
    fde = dist[..., k - 1]
    ade_valid = mask[:, :k].any(-1)
    fde_valid = mask[:, k - 1]
    return ade, ade_valid, fde, fde_valid


@dataclass
class _Sums:
    ade: float = 0.0
    ade_n: int = 0
    fde: float = 0.0
    fde_n: int = 0

    def add(self, ade: torch.Tensor, ade_valid: torch.Tensor, fde: torch.Tensor, fde_valid: torch.Tensor) -> None:
        self.ade += float(ade[ade_valid].sum())
        self.ade_n += int(ade_valid.sum())
        self.fde += float(fde[fde_valid].sum())
        self.fde_n += int(fde_valid.sum())

    def means(self) -> tuple[float, float]:
        ade = self.ade / self.ade_n if self.ade_n else math.nan
        fde = self.fde / self.fde_n if self.fde_n else math.nan
        return ade, fde


@dataclass
class DisplacementAccumulator:
    """ADE/FDE (and min-over-modes) at several horizons, accumulated over batches.

    ``step_s`` and ``steps`` describe the contract's future; horizons that no step lands
    on, or that lie beyond the last step, are silently not reported (:attr:`horizons`
    lists those that are).
    """

    step_s: float
    steps: int
    horizons_s: tuple[float, ...] = (3.0, 5.0)
    _k: dict[float, int] = field(init=False)
    _best: dict[float, _Sums] = field(init=False)
    _modes: dict[float, _Sums] = field(init=False)
    samples: int = field(init=False, default=0)
    has_modes: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        self._k = {}
        for h in self.horizons_s:
            k = horizon_steps(self.step_s, self.steps, h)
            if k is not None:
                self._k[h] = k
        self._best = {h: _Sums() for h in self._k}
        self._modes = {h: _Sums() for h in self._k}

    @property
    def horizons(self) -> list[float]:
        return sorted(self._k)

    def update(self, trajectory: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None,
               modes: torch.Tensor | None = None) -> None:
        """Add one batch: ``trajectory`` [B, T, D], ``target`` [B, T, D], ``modes`` [B, M, T, D] or None."""
        trajectory, target = trajectory.detach(), target.detach()
        self.samples += int(target.shape[0])
        for h, k in self._k.items():
            self._best[h].add(*per_sample_errors(trajectory, target, mask, k))
            if modes is not None:
                self.has_modes = True
                ade, ade_valid, fde, fde_valid = per_sample_errors(modes.detach(), target, mask, k)
                self._modes[h].add(ade.min(dim=1).values, ade_valid, fde.min(dim=1).values, fde_valid)

    def result(self) -> dict[str, float]:
        """``ade_3s``, ``fde_3s``, ... and, if modes were given, ``min_ade_3s``, ``min_fde_3s``, ..."""
        out: dict[str, float] = {}
        for h in self.horizons:
            tag = horizon_tag(h)
            out[f"ade_{tag}"], out[f"fde_{tag}"] = self._best[h].means()
            if self.has_modes:
                out[f"min_ade_{tag}"], out[f"min_fde_{tag}"] = self._modes[h].means()
        return out


def horizon_tag(horizon_s: float) -> str:
    """Column suffix of a horizon: 3.0 -> ``3s``, 1.5 -> ``1.5s``."""
    return f"{horizon_s:g}s"


def ade_fde(trajectory: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None, step_s: float,
            horizon_s: float) -> tuple[float, float]:
    """ADE and FDE at ``horizon_s`` of one batch (NaN where no sample counts); a convenience wrapper."""
    acc = DisplacementAccumulator(step_s, int(target.shape[1]), (horizon_s,))
    if not acc.horizons:
        raise ValueError(f"no future step lands on {horizon_s:g} s (step {step_s:g} s x {target.shape[1]})")
    acc.update(trajectory, target, mask)
    res = acc.result()
    tag = horizon_tag(horizon_s)
    return res[f"ade_{tag}"], res[f"fde_{tag}"]
