"""The AutoVLA trainer's model: a Qwen2.5-VL vision-language model that answers in action tokens.

Owns: building the model (a local model directory, or a tiny random one of the same
architecture for the ``cpu`` preset), freezing the vision tower, optional LoRA, the SFT
loss, constrained generation, and decoding generated tokens to waypoints with the
scoring rule for malformed generations. transformers' ``Qwen2_5_VLForConditionalGeneration``
is the model; nothing of it is re-implemented.

Forward (the registry's interface, batches from :class:`~tsfreq.training.autovla.chat.SFTCollator`):

* training: ``{"loss"}``, the cross-entropy over the answer tokens (labels are -100
  elsewhere), plus ``action_loss_weight`` times the cross-entropy over the action-token
  positions alone (0 by default: the answer is all action tokens but ``<|im_end|>``).
* evaluation: the same loss, and greedy generation from the prompt: ``trajectory``
  [B, T, 3] (x, y, heading decoded by the codebook) and ``counts``.

Constrained decoding (default): a logits processor allows only action tokens for the
first T new tokens and only ``<|im_end|>`` after them, so every generation is T tokens.
With ``constrained=False`` the model may emit anything; a generation is *malformed* when
the tokens before its first ``<|im_end|>`` (or the end) are not exactly T action tokens.
Scoring rule for a malformed generation (counted in ``counts["malformed_generations"]``,
never dropped): its leading run of action tokens (at most T) is decoded, and each
missing step holds the last decoded pose (the car stops; (0, 0, 0) with no valid token),
so a malformed answer is scored, and scored as a poor plan.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tsfreq.errors import OptionError
from tsfreq.training.autovla import codebook as cb
from tsfreq.training.autovla.chat import ChatCodec, codec_for

QWEN25_VL_3B: dict[str, Any] = {
    "text_config": {"hidden_size": 2048, "intermediate_size": 11008, "num_hidden_layers": 36,
                    "num_attention_heads": 16, "num_key_value_heads": 2, "vocab_size": 151936,
                    "max_position_embeddings": 128000, "rope_theta": 1000000.0, "tie_word_embeddings": True,
                    "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]}},
    "vision_config": {"depth": 32, "hidden_size": 1280, "intermediate_size": 3420, "num_heads": 16,
                      "out_hidden_size": 2048, "patch_size": 14, "spatial_merge_size": 2, "temporal_patch_size": 2,
                      "window_size": 112, "fullatt_block_indexes": [7, 15, 23, 31]},
}
"""Qwen2.5-VL-3B's published architecture: used only to count the study preset's parameters without weights."""

TINY: dict[str, Any] = {
    "text_config": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
                    "num_key_value_heads": 2, "max_position_embeddings": 8192, "tie_word_embeddings": True,
                    "rope_scaling": {"type": "mrope", "mrope_section": [2, 3, 3]}},
    "vision_config": {"depth": 2, "hidden_size": 32, "intermediate_size": 64, "num_heads": 2, "out_hidden_size": 64,
                      "patch_size": 14, "spatial_merge_size": 2, "temporal_patch_size": 2, "window_size": 448,
                      "fullatt_block_indexes": [1]},
}
"""The ``cpu`` preset: Qwen2.5-VL's architecture at tiny sizes, randomly initialised (a 448 px attention
window spans a whole frame of the bundled samples: a few large attention calls instead of thousands of tiny ones)."""

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
VOCAB_MULTIPLE = 64
QWEN25_TOKENIZER = 151_665
"""Tokens of Qwen2.5-VL's tokenizer (its embedding matrix is padded to 151,936 rows)."""
"""Embedding and output matrices are padded to a multiple of this many rows."""


class ActionConstraint:
    """Logits processor: action tokens only for the first ``steps`` new tokens, then only ``eos``."""

    def __init__(self, prompt_width: int, steps: int, action_ids: torch.Tensor, eos_id: int) -> None:
        self.prompt_width = prompt_width
        self.steps = steps
        self.first, self.count = int(action_ids[0]), len(action_ids)
        self.eos_id = eos_id

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        made = input_ids.shape[1] - self.prompt_width
        allowed = torch.full_like(scores, float("-inf"))
        if made < self.steps:
            allowed[:, self.first:self.first + self.count] = 0.0
        else:
            allowed[:, self.eos_id] = 0.0
        return scores + allowed


def parse_generation(codec: ChatCodec, generated: torch.Tensor, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Generated ids [B, N] -> (codebook indices [B, steps] with -1 for missing, malformed [B] bool).

    A row is well formed when the ids before its first eos (or its end) are exactly
    ``steps`` action tokens; otherwise its leading run of action tokens is kept.
    """
    index = codec.token_index(generated).numpy()
    ids = generated.numpy()
    out = np.full((len(ids), steps), -1, dtype=np.int64)
    malformed = np.zeros(len(ids), dtype=bool)
    for b in range(len(ids)):  # B rows of at most steps + 1 tokens
        stop = np.flatnonzero((ids[b] == codec.eos_id) | (ids[b] == codec.pad_id))
        answer = index[b, : stop[0] if len(stop) else len(ids[b])]
        bad = np.flatnonzero(answer < 0)
        run = answer[: bad[0] if len(bad) else len(answer)][:steps]
        out[b, : len(run)] = run
        malformed[b] = len(answer) != steps or len(bad) > 0
    return out, malformed


def decode_with_rule(book: cb.Codebook, tokens: np.ndarray) -> np.ndarray:
    """Poses [B, T, 3] of tokens [B, T] where -1 marks a missing step: it holds the last decoded pose."""
    poses = book.decode(np.where(tokens < 0, 0, tokens))
    missing = tokens < 0
    if missing.any():
        first = np.where(missing.any(1), missing.argmax(1), tokens.shape[1])
        for b in np.flatnonzero(first < tokens.shape[1]):
            poses[b, first[b]:] = poses[b, first[b] - 1] if first[b] > 0 else 0.0
    return poses


class AutoVLA(nn.Module):
    """A Qwen2.5-VL model, its chat codec and the decoding rule (see the module docstring)."""

    def __init__(self, vlm: nn.Module, codec: ChatCodec, constrained: bool = True,
                 action_loss_weight: float = 0.0) -> None:
        super().__init__()
        self.vlm = vlm
        self.codec = codec
        self.constrained = constrained
        self.action_loss_weight = action_loss_weight

    @property
    def codebook_hash(self) -> str:
        return self.codec.codebook.content_hash

    def _inputs(self, batch: dict[str, Any], prompt: bool = False) -> dict[str, Any]:
        pre = "prompt_" if prompt else ""
        inputs = {"input_ids": batch[f"{pre}input_ids"], "attention_mask": batch[f"{pre}attention_mask"],
                  "mm_token_type_ids": batch[f"{pre}mm_token_type_ids"],
                  "pixel_values_videos": batch["pixel_values_videos"], "video_grid_thw": batch["video_grid_thw"],
                  "second_per_grid_ts": batch["second_per_grid_ts"]}
        dtype = next(self.vlm.parameters()).dtype
        inputs["pixel_values_videos"] = inputs["pixel_values_videos"].to(dtype)
        return inputs

    def sft_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        """Answer-only cross-entropy, with logits computed only from the first answer position on.

        The prompt (about a thousand tokens of video and text) needs no logits: over a
        153k-token vocabulary its logits would be the largest tensor of the step. The mean
        over the answer tokens equals transformers' own causal-LM loss over all positions.
        """
        labels = batch["labels"]
        width = labels.shape[1]
        answer = torch.nonzero((labels != -100).any(0)).flatten()
        keep = width - int(answer.min()) + 1 if len(answer) else 2  # logits at first-1 .. width-1
        out = self.vlm(**self._inputs(batch), use_cache=False, logits_to_keep=keep)
        logits = out.logits[:, :-1].float()  # positions width-keep .. width-2 predict the next token
        target = labels[:, width - keep + 1:]
        loss = nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.reshape(-1),
                                           ignore_index=-100)
        if self.action_loss_weight > 0:
            is_action = self.codec.token_index(target) >= 0
            ce = nn.functional.cross_entropy(logits[is_action], target[is_action])
            loss = loss + self.action_loss_weight * ce
        return loss

    @torch.no_grad()
    def generate_tokens(self, batch: dict[str, Any], steps: int) -> torch.Tensor:
        """Greedy generation from the prompts; returns the new ids [B, <= steps + 1] on the CPU."""
        inputs = self._inputs(batch, prompt=True)
        width = inputs["input_ids"].shape[1]
        kwargs: dict[str, Any] = {"max_new_tokens": steps + 1, "do_sample": False,
                                  "eos_token_id": self.codec.eos_id, "pad_token_id": self.codec.pad_id}
        if self.constrained:
            from transformers import LogitsProcessorList

            kwargs["logits_processor"] = LogitsProcessorList(
                [ActionConstraint(width, steps, self.codec.action_ids, self.codec.eos_id)])
        out: torch.Tensor = self.vlm.generate(**inputs, **kwargs)  # type: ignore[operator]
        return out[:, width:].cpu()

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        loss = self.sft_loss(batch)
        if self.training:
            return {"loss": loss}
        steps = int(batch["future"].shape[1])
        generated = self.generate_tokens(batch, steps)
        tokens, malformed = parse_generation(self.codec, generated, steps)
        poses = decode_with_rule(self.codec.codebook, tokens)
        device = batch["future"].device
        return {"loss": loss, "trajectory": torch.from_numpy(poses).float().to(device),
                "action_tokens": torch.from_numpy(tokens),
                "counts": {"generated": len(tokens), "malformed_generations": int(malformed.sum())}}


def sft_loss(batch: dict[str, Any], output: dict[str, Any]) -> torch.Tensor:
    """The registry's loss: the model computes it (answer-only cross-entropy)."""
    loss: torch.Tensor = output["loss"]
    return loss


# --------------------------------------------------------------------------- factory


def _on_meta() -> bool:
    return torch.empty(0).device.type == "meta"


def _config(sizes: dict[str, Any], codec: ChatCodec | None, vocab: int) -> Any:
    from transformers import Qwen2_5_VLConfig

    text = {**sizes["text_config"], "vocab_size": vocab}
    ids: dict[str, Any] = {}
    if codec is not None:
        tok = codec.tokenizer
        ids = {"image_token_id": int(tok.convert_tokens_to_ids("<|image_pad|>")),
               "video_token_id": codec.video_token_id,
               "vision_start_token_id": int(tok.convert_tokens_to_ids("<|vision_start|>")),
               "vision_end_token_id": int(tok.convert_tokens_to_ids("<|vision_end|>"))}
        text.update(eos_token_id=codec.eos_id, pad_token_id=codec.pad_id, bos_token_id=None)
    return Qwen2_5_VLConfig(text_config=text, vision_config=dict(sizes["vision_config"]), **ids,
                            tie_word_embeddings=text.get("tie_word_embeddings", False))


def _plain_greedy(codec: ChatCodec) -> Any:
    """A generation config of plain greedy decoding, replacing whatever the weights folder shipped.

    Qwen2.5-VL-Instruct's ``generation_config.json`` asks for sampling and a repetition
    penalty (1.05); transformers fills every option a call leaves unset from it, and a
    repetition penalty would push the plan away from repeating an action token (a steady
    drive is the same token ten times). Evaluation is the argmax of the model, nothing else.
    """
    from transformers import GenerationConfig

    return GenerationConfig(do_sample=False, num_beams=1, repetition_penalty=1.0, eos_token_id=codec.eos_id,
                            pad_token_id=codec.pad_id, bos_token_id=None)


@torch.no_grad()
def _init_action_rows(vlm: Any, codec: ChatCodec) -> None:
    """Start every new action token's embedding (and output row, if untied) at the mean of the text rows.

    ``resize_token_embeddings`` initialises only rows past the checkpoint's matrix, but
    Qwen2.5's matrix is padded past its tokenizer (151,936 rows for 151,665 tokens), so the
    first action tokens would otherwise start from the padding rows and the rest from the
    resize's own initialisation: one rule for all of them instead. Only when the weights
    folder's tokenizer lacked the action tokens: a fine-tuned folder keeps its trained rows.
    """
    first = int(codec.action_ids[0])
    ids = codec.action_ids
    for emb in {id(m): m for m in (vlm.get_input_embeddings(), vlm.get_output_embeddings()) if m is not None}.values():
        weight = emb.weight
        weight[ids] = weight[:first].float().mean(0).to(weight.dtype)


def _freeze_vision(vlm: nn.Module) -> None:
    visual = getattr(getattr(vlm, "model", vlm), "visual", None)
    if visual is None:
        raise OptionError("freeze_vision: the model has no vision tower at model.visual")
    for p in visual.parameters():
        p.requires_grad_(False)


def _apply_lora(vlm: nn.Module, lora: dict[str, Any]) -> nn.Module:
    from peft import LoraConfig, get_peft_model

    known = {"r", "alpha", "dropout", "target_modules"}
    unknown = sorted(set(lora) - known)
    if unknown:
        raise OptionError(f"lora: unknown keys {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    config = LoraConfig(
        r=int(lora.get("r", 16)), lora_alpha=int(lora.get("alpha", 32)), lora_dropout=float(lora.get("dropout", 0.05)),
        # the language model's projections only (the vision tower stays frozen); the embeddings and the
        # head stay trainable in full, since the action tokens' rows are new
        target_modules=lora.get("target_modules", r"^model\.language_model\..*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)$"),
        modules_to_save=["embed_tokens", "lm_head"],
    )
    return get_peft_model(vlm, config)


def build(codebook: str | None = None, codebook_hash: str | None = None, weights: str | None = None,
          size: str = "tiny", freeze_vision: bool = True, lora: dict[str, Any] | None = None,
          constrained: bool = True, video_backend: str = "auto", template: str | None = None,
          action_loss_weight: float = 0.0, dtype: str = "float32", attn_implementation: str = "sdpa",
          random_init: bool = False) -> AutoVLA | nn.Module:
    """The AutoVLA model for the sweep (parameters documented in docs/autovla.md).

    ``codebook`` (a file from ``tsfreq codebook build``) and ``codebook_hash`` (its content
    hash, or a prefix of at least 12 characters) are required, so that every results row
    records the codebook through the config. ``weights``: a local Qwen2.5-VL model
    directory (nothing is fetched); without it ``size="tiny"`` builds the cpu preset's random
    model. The training protocol is the sweep config's ``[protocol]``, not a parameter here.
    ``dtype`` is the parameters' dtype: float32 (master weights) for training under the
    protocol's bf16 autocast; bfloat16 weights train only with ``precision = "bf16-pure"``.
    ``random_init=True`` with ``size="3b"`` and no weights builds Qwen2.5-VL-3B's architecture
    from its published config, randomly initialised (scripts/gpu_check.sh: speed and memory
    without weights; never a study run).
    """
    if dtype not in DTYPES:
        raise OptionError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    if size not in ("tiny", "3b"):
        raise OptionError(f"size must be 'tiny' or '3b', got {size!r}")
    if _on_meta() and (codebook is None or weights is not None):  # parameter counting (tsfreq models)
        from transformers import Qwen2_5_VLForConditionalGeneration

        sizes = QWEN25_VL_3B if (weights is not None or size == "3b") else TINY
        vocab = sizes["text_config"].get("vocab_size", 512) + cb.DEFAULT_TOKENS
        return Qwen2_5_VLForConditionalGeneration(_config(sizes, None, vocab))
    if codebook is None or codebook_hash is None:
        raise OptionError("autovla needs params codebook = PATH and codebook_hash = HASH (both printed by "
                          "`tsfreq codebook build`), so that every run records which codebook it used")
    if len(codebook_hash) < 12:
        raise OptionError(f"codebook_hash {codebook_hash!r}: give at least 12 hex digits")
    book = cb.load(Path(codebook).expanduser(), codebook_hash)
    codec = codec_for(book, weights, video_backend, template)
    from transformers import Qwen2_5_VLForConditionalGeneration

    vlm: Any
    if weights is not None:
        vlm = Qwen2_5_VLForConditionalGeneration.from_pretrained(
            Path(weights).expanduser(), local_files_only=True, dtype=DTYPES[dtype],
            attn_implementation=attn_implementation)
        # rows for the action tokens, the matrix padded to a multiple of 64 (an odd vocabulary makes the
        # output projection fall off the tensor-core tile sizes); padding rows are never a target
        vlm.resize_token_embeddings(len(codec.tokenizer), pad_to_multiple_of=VOCAB_MULTIPLE)
        if codec.actions_added:
            _init_action_rows(vlm, codec)
    else:
        if size == "3b" and not random_init:
            raise OptionError("size='3b' without weights would train a random 3B model; give weights = DIR")
        rows = -(-len(codec.tokenizer) // VOCAB_MULTIPLE) * VOCAB_MULTIPLE
        if size == "3b":  # the real tokenizer's 151,665 tokens and the action tokens: the study's matrix sizes
            rows = max(rows, -(-(QWEN25_TOKENIZER + len(codec.action_ids)) // VOCAB_MULTIPLE) * VOCAB_MULTIPLE)
        vlm = Qwen2_5_VLForConditionalGeneration(_config(QWEN25_VL_3B if size == "3b" else TINY, codec, rows))
        vlm.config._attn_implementation = attn_implementation
        vlm = vlm.to(dtype=DTYPES[dtype])
    vlm.generation_config = _plain_greedy(codec)
    if freeze_vision:
        _freeze_vision(vlm)
    if lora:
        vlm = _apply_lora(vlm, dict(lora))
    return AutoVLA(vlm, codec, constrained, float(action_loss_weight))


def collate_for(params: dict[str, Any]) -> Any:
    """The registry's collate hook: the :class:`~tsfreq.training.autovla.chat.SFTCollator` for ``params``."""
    from tsfreq.training.autovla.chat import SFTCollator

    codebook, codebook_hash = params.get("codebook"), params.get("codebook_hash")
    if codebook is None or codebook_hash is None:
        raise OptionError("autovla needs params codebook = PATH and codebook_hash = HASH (tsfreq codebook build)")
    book = cb.load(Path(codebook).expanduser(), codebook_hash)
    return SFTCollator(codec_for(book, params.get("weights"), params.get("video_backend", "auto"),
                                 params.get("template")))
