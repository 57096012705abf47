"""AutoVLA end to end: tsfreq's own action codebook, answer-only SFT of a Qwen2.5-VL model, decoding to waypoints.

Modules, one concern each:

* :mod:`~tsfreq.training.autovla.codebook` (NumPy only): motion primitives, k-means
  tokens, closed-loop encoding, decoding, the file format, reconstruction errors.
* :mod:`~tsfreq.training.autovla.chat`: tokenizer / processor, action tokens, prompt,
  the SFT collator (``vla`` extra).
* :mod:`~tsfreq.training.autovla.model`: the model factory, loss, constrained
  generation and the malformed-generation rule (``vla`` extra).

Importing this package registers the ``autovla`` model (contract ``autovla``) without
importing transformers; the factory and the collate hook import it when called.
Upstream AutoVLA code and codebook are under an academic-only licence: nothing of them is
used here; everything is built from the published description.

Presets: ``cpu`` (Qwen2.5-VL's architecture at tiny sizes, randomly initialised, a
tokenizer built locally) and ``study`` (local Qwen2.5-VL-3B weights, bfloat16; the
intended protocol: lr 2e-5, batch 1 x gradient accumulation 4, 5 epochs, seeds 42-44).
Both need ``codebook`` and ``codebook_hash`` in the config's ``params``.
"""

from __future__ import annotations

from typing import Any

from tsfreq.training.harness.registry import ModelSpec, register

STUDY_PROTOCOL: dict[str, Any] = {"optimizer": "adamw", "lr": 2e-5, "weight_decay": 0.0, "batch_size": 1,
                                  "grad_accum": 4, "epochs": 5, "seeds": [42, 43, 44]}
"""The study's AutoVLA protocol (shared/docs/models.md). The sweep config's ``[protocol]`` is what runs
(configs/autovla_study.toml sets it); it is not a model parameter, so it is not in the presets, whose
params go into every results row's config and must say only what the model was built with."""

PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {"size": "tiny", "freeze_vision": True, "lora": None, "constrained": True, "dtype": "float32"},
    "study": {"size": "3b", "freeze_vision": True, "lora": None, "constrained": True, "dtype": "bfloat16"},
}


def _factory(**params: Any) -> Any:
    from tsfreq.training.autovla.model import build

    return build(**params)


def _loss(batch: dict[str, Any], output: dict[str, Any]) -> Any:
    return output["loss"]


def _collate(params: dict[str, Any]) -> Any:
    from tsfreq.training.autovla.model import collate_for

    return collate_for(params)


SPEC = register(ModelSpec(
    name="autovla", contract="autovla", factory=_factory, loss=_loss,
    presets={k: {kk: (dict(vv) if isinstance(vv, dict) else vv) for kk, vv in v.items()} for k, v in PRESETS.items()},
    description="Qwen2.5-VL answering in action tokens of tsfreq's own 0.5 s motion-primitive codebook; answer-only "
                "SFT with the vision tower frozen; constrained greedy decoding to 10 poses",
    collate=_collate,
))

__all__ = ["PRESETS", "SPEC", "STUDY_PROTOCOL"]
