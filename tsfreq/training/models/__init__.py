"""The study's reference models, registered with :mod:`tsfreq.training.harness.registry` at import.

=============  ==============  ===========  ==============================================
name           contract        study size   what
=============  ==============  ===========  ==============================================
e2edriver      e2edriver       ~12 M        per-camera CNN + ViT, cross-camera transformer
bev-e2edriver  bev-e2edriver   ~10 M        E2EDriver's ego branch and heads, BEVFormer-style encoder
tiny-ssr       tiny-ssr        ~18 M        ResNet-18 + FPN, 50x50 BEV, waypoint queries, world model
=============  ==============  ===========  ==============================================

Presets: ``study`` (the study's sizes), ``cpu`` (small enough for CPU sweeps on the
bundled samples), and for the two E2EDriver families ``<preset>-gmm``,
``<preset>-multimodal`` and ``<preset>-combined`` selecting the other heads (``head`` can
also be set as an option; ``combined`` trains all three heads with the study's combined
loss, weights ``loss_weights = [mse, gmm, mnll]``). Every factory accepts ``init_from=PATH`` to load local weights; models start
from a random initialisation otherwise.
"""

from __future__ import annotations

from typing import Any

from tsfreq.training.harness.registry import ModelSpec, register
from tsfreq.training.models import bev_e2edriver, e2edriver, tiny_ssr
from tsfreq.training.models.losses import head_loss, tiny_ssr_loss
from tsfreq.training.models.weights import parameter_count, with_init_from

STUDY_PARAMETERS: dict[str, int] = {"e2edriver": 12_000_000, "bev-e2edriver": 10_000_000, "tiny-ssr": 18_000_000}
"""The parameter counts the study quotes; the ``study`` presets stay within 15 % of them."""

_E2E_CPU: dict[str, Any] = {"dim": 64, "tokens": 4, "vit_heads": 4, "fusion_heads": 4, "cnn_width": 0.25,
                            "ego_dim": 64, "ego_hidden": 64, "head_hidden": 128}
_BEV_CPU: dict[str, Any] = {"bev_size": 8, "dim": 64, "heads": 4, "layers": 1, "cnn_width": 0.25,
                            "scene_dim": 128, "ego_dim": 64, "ego_hidden": 64, "head_hidden": 128}
_SSR_CPU: dict[str, Any] = {"width": 16, "fpn_level": 4, "dim": 64, "heads": 4, "bev_size": 10, "world_blocks": 1}
_STUDY_AUGMENT: dict[str, Any] = {"image_noise": 0.1}  # E2EDriver's training noise on the normalised images


def _with_heads(study: dict[str, Any], cpu: dict[str, Any]) -> dict[str, dict[str, Any]]:
    presets = {"study": dict(study), "cpu": dict(cpu)}
    for head in ("gmm", "multimodal", "combined"):
        presets[f"study-{head}"] = {**study, "head": head}
        presets[f"cpu-{head}"] = {**cpu, "head": head}
    return presets


SPECS: tuple[ModelSpec, ...] = (
    ModelSpec(
        name="e2edriver", contract="e2edriver", factory=with_init_from(e2edriver.build, "e2edriver"),
        loss=head_loss, presets=_with_heads(_STUDY_AUGMENT, _E2E_CPU),
        description="per-camera SqueezeNet-like CNN, 16x16-token ViT, cross-camera transformer, ego MLP; "
                    "deterministic / GMM (K=4) / multi-modal (M=4) head",
    ),
    ModelSpec(
        name="bev-e2edriver", contract="bev-e2edriver", factory=with_init_from(bev_e2edriver.build, "bev-e2edriver"),
        loss=head_loss, presets=_with_heads(_STUDY_AUGMENT, _BEV_CPU),
        description="E2EDriver's ego branch and heads over a BEVFormer-style encoder (BEV queries sampling "
                    "the cameras at projected pillar points)",
    ),
    ModelSpec(
        name="tiny-ssr", contract="tiny-ssr", factory=with_init_from(tiny_ssr.build, "tiny-ssr"),
        loss=tiny_ssr_loss, presets={"study": {}, "cpu": dict(_SSR_CPU)},
        description="ResNet-18 + one-level FPN, 50x50 BEV over t-0.5 s and t, command-conditioned waypoint "
                    "queries, latent world model (L1 + BEV reconstruction MSE)",
    ),
)

for _spec in SPECS:
    register(_spec)

__all__ = ["SPECS", "STUDY_PARAMETERS", "parameter_count"]
