"""The SFT data path: autovla batches -> Qwen2.5-VL chat inputs with action-token answers.

Owns: the tokenizer and processor (a local model directory's, or a small one built here
for the ``cpu`` preset), the action tokens added to the tokenizer, the prompt, and the
collator :class:`SFTCollator`. Images come from tsfreq's own datasets (decoded, resized to
about 28*28*128 pixels per frame with sides that are multiples of 28, CLIP-normalised, see
:data:`tsfreq.training.data.samples.IMAGE_SPECS`): the processor only cuts them into patches
(``do_resize=False``, and no second rescale/normalise for float32 images), so there is one
image path.

A sample becomes one chat: the system turn, a user turn with, per view (front,
front-left, front-right), a label and that view's 4 frames (t-1.5 ... t) as one video,
then the ego state (speed, acceleration) and the instruction; the assistant turn is the
10 action tokens of the codebook's closed-loop encoding followed by ``<|im_end|>``.
``labels`` are -100 everywhere but those 11 answer tokens (answer-only SFT). The prompt
alone (left-padded, for generation) travels in the same batch.

Video patches: transformers' ``Qwen2VLVideoProcessor`` needs torchvision. Where torchvision
cannot be imported (this CPU-only setup: no CPU torchvision wheel for torch 2.13 is
available to it), ``video_backend="auto"`` falls back to :func:`video_patches`, which
lays the already-resized, already-normalised frames out in the processor's
``pixel_values_videos`` / ``video_grid_thw`` format; the tokenizer, chat template and
placeholder expansion are still the processor's. ``video_backend="transformers"`` insists
on the processor's own path.
"""

from __future__ import annotations

import importlib.util
import json
import string
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tsfreq.errors import InputError, OptionError
from tsfreq.schema import COMMANDS
from tsfreq.training.autovla.codebook import STEP_S, Codebook
from tsfreq.training.autovla.export import DEFAULT_TEMPLATE, load_template
from tsfreq.training.data.anchors import INSTRUCTIONS

ACTION_TOKEN = "<|act_{:04d}|>"
IM_START, IM_END, PAD = "<|im_start|>", "<|im_end|>", "<|endoftext|>"
VISION_START, VISION_END = "<|vision_start|>", "<|vision_end|>"
IMAGE_PAD, VIDEO_PAD = "<|image_pad|>", "<|video_pad|>"
QWEN_SPECIAL = (PAD, IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD, VIDEO_PAD)
FRAMES_FPS = 2.0  # the autovla contract's frames are 0.5 s apart
VIEWS, FRAMES = 3, 4  # front, front-left, front-right x t-1.5, t-1.0, t-0.5, t
PATCH, MERGE, TEMPORAL_PATCH = 14, 2, 2  # Qwen2.5-VL's vision patching

USER_TEXT = (
    "The car is travelling at {speed:.1f} m/s with a longitudinal acceleration of {acceleration:.2f} m/s^2. "
    "Navigation: {instruction}. Plan the next {horizon_s:g} seconds as {steps} action tokens, one for every "
    "{step_s:g} s of motion."
)
"""tsfreq's own wording of the user turn's last part (the answer is action tokens, not numbers)."""

CHAT_TEMPLATE = (
    "{% for message in messages %}" + IM_START + "{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for item in message['content'] %}"
    "{% if item['type'] == 'text' %}{{ item['text'] }}"
    "{% elif item['type'] == 'video' %}" + VISION_START + VIDEO_PAD + VISION_END +
    "{% elif item['type'] == 'image' %}" + VISION_START + IMAGE_PAD + VISION_END +
    "{% endif %}{% endfor %}{% endif %}" + IM_END + "\n{% endfor %}"
    "{% if add_generation_prompt %}" + IM_START + "assistant\n{% endif %}"
)
"""The chat layout of the locally built tokenizer (Qwen's role markers; the wording is ours)."""


def action_token_strings(count: int) -> list[str]:
    return [ACTION_TOKEN.format(i) for i in range(count)]


def _corpus() -> list[str]:
    """Text the local tokenizer's BPE merges are learned from: our prompt wording, instructions and numbers."""
    words = [str(v) for k, v in DEFAULT_TEMPLATE.items() if isinstance(v, str)]
    words += [USER_TEXT]
    words += list(DEFAULT_TEMPLATE["instructions"].values()) + list(DEFAULT_TEMPLATE["views"].values())
    words += [f"{x:.2f}" for x in np.linspace(-20, 40, 241)]
    words += list(string.ascii_letters + string.digits + string.punctuation)
    return words


def local_tokenizer(vocab_size: int = 512) -> Any:
    """A small byte-level BPE tokenizer with Qwen2.5-VL's special tokens, built here (no hub, deterministic)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(QWEN_SPECIAL), show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(_corpus(), trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token=IM_END, pad_token=PAD,
                                   chat_template=CHAT_TEMPLATE)
    return fast


def torchvision_available() -> bool:
    if importlib.util.find_spec("torchvision") is None:
        return False
    try:
        import torchvision  # noqa: F401
    except (ImportError, RuntimeError, OSError):
        return False
    return True


@dataclass
class ChatCodec:
    """Tokenizer, processor, the action tokens' ids, the codebook and the prompt, shared by collator and model."""

    tokenizer: Any
    processor: Any  # None where torchvision is missing (video_backend "tsfreq")
    codebook: Codebook
    action_ids: torch.Tensor  # [K] token id of action token k
    video_backend: str  # "transformers" or "tsfreq"
    template: dict[str, Any]
    actions_added: bool = False  # the action tokens were new to the tokenizer (their embedding rows are untrained)

    @property
    def video_token_id(self) -> int:
        return int(self.tokenizer.convert_tokens_to_ids(VIDEO_PAD))

    @property
    def eos_id(self) -> int:
        return int(self.tokenizer.convert_tokens_to_ids(IM_END))

    @property
    def pad_id(self) -> int:
        return int(self.tokenizer.pad_token_id)

    def token_index(self, ids: torch.Tensor) -> torch.Tensor:
        """Codebook index of each token id (-1 where it is not an action token)."""
        first = int(self.action_ids[0])
        index = ids.long() - first
        ok = (index >= 0) & (index < len(self.action_ids))
        return torch.where(ok, index, torch.full_like(index, -1))


def make_processor(weights: str | None, video_backend: str = "auto") -> tuple[Any, Any, str]:
    """(tokenizer, Qwen2.5-VL processor or None, video backend): a local model directory's, or the cpu preset's.

    Without torchvision transformers cannot build the processor at all (its video part
    needs it), so the tokenizer, which carries the chat template, is used alone.
    """
    if video_backend not in ("auto", "transformers", "tsfreq"):
        raise OptionError(f"video_backend must be auto, transformers or tsfreq, got {video_backend!r}")
    have_tv = torchvision_available()
    if video_backend == "transformers" and not have_tv:
        raise OptionError("video_backend='transformers' needs torchvision (the build that matches your torch); "
                          "use video_backend='auto' to lay the video patches out with tsfreq's own code")
    use_tv = have_tv and video_backend != "tsfreq"
    if weights:
        path = Path(weights).expanduser()
        if not (path / "config.json").is_file():
            raise OptionError(f"weights {path}: not a local model directory (no config.json); download "
                              "Qwen2.5-VL-3B-Instruct once and point weights at its folder")
        if use_tv:
            from transformers import AutoProcessor

            processor = AutoProcessor.from_pretrained(path, local_files_only=True)
            return processor.tokenizer, processor, "transformers"
        from transformers import AutoTokenizer

        tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
        if not getattr(tokenizer, "chat_template", None):
            for name in ("chat_template.jinja", "chat_template.json"):
                if (path / name).is_file():
                    text = (path / name).read_text()
                    tokenizer.chat_template = json.loads(text)["chat_template"] if name.endswith("json") else text
                    break
        return tokenizer, None, "tsfreq"
    tokenizer = local_tokenizer()
    if not use_tv:
        return tokenizer, None, "tsfreq"
    from transformers import Qwen2_5_VLProcessor, Qwen2VLVideoProcessor

    processor = Qwen2_5_VLProcessor(image_processor=_image_processor(), tokenizer=tokenizer,
                                    video_processor=Qwen2VLVideoProcessor(do_resize=False, do_sample_frames=False),
                                    chat_template=CHAT_TEMPLATE)
    return tokenizer, processor, "transformers"


def _image_processor() -> Any:
    """The processor's image part (unused: the views are videos); torchvision is there on this path."""
    from transformers import Qwen2VLImageProcessor

    return Qwen2VLImageProcessor()


_CODECS: dict[tuple[Any, ...], ChatCodec] = {}


def codec_for(codebook: Codebook, weights: str | None = None, video_backend: str = "auto",
              template: str | None = None) -> ChatCodec:
    """The :class:`ChatCodec` for these options, made once per process (the collator and the model share it)."""
    key = (codebook.content_hash, weights, video_backend, template)
    if key in _CODECS:
        return _CODECS[key]
    tokenizer, processor, backend = make_processor(weights, video_backend)
    strings = action_token_strings(len(codebook))
    added = tokenizer.add_special_tokens({"additional_special_tokens": strings}, replace_extra_special_tokens=False)
    ids = torch.tensor(tokenizer.convert_tokens_to_ids(strings), dtype=torch.long)
    if not bool((ids.diff() == 1).all()):
        raise OptionError("action tokens did not get consecutive ids (the tokenizer already had some of them?)")
    tokenizer.padding_side = "right"
    words = load_template(Path(template) if template else None)
    if words["user"] == DEFAULT_TEMPLATE["user"]:  # the export's default asks for poses as text; ours for tokens
        words["user"] = USER_TEXT
    codec = ChatCodec(tokenizer, processor, codebook, ids, backend, words, actions_added=added > 0)
    _CODECS[key] = codec
    return codec


# --------------------------------------------------------------------------- video patches


def video_patches(videos: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames [T, 3, H, W] (already resized and normalised) -> (pixel_values_videos, video_grid_thw).

    The processor's layout: T padded to a multiple of the temporal patch by repeating the
    last frame, then patches ordered (t, h-block, w-block, h-in-block, w-in-block) with
    each row (channel, temporal, patch-y, patch-x). Sides must be multiples of 28.
    """
    rows, grids = [], []
    for v in videos:
        t, c, h, w = v.shape
        if h % (PATCH * MERGE) or w % (PATCH * MERGE):
            raise OptionError(f"video frames of {h}x{w}: sides must be multiples of {PATCH * MERGE} "
                              "(the autovla ImageSpec guarantees it)")
        if pad := -t % TEMPORAL_PATCH:
            v = torch.cat([v, v[-1:].expand(pad, -1, -1, -1)])
            t += pad
        gt, gh, gw = t // TEMPORAL_PATCH, h // PATCH, w // PATCH
        p = v.reshape(gt, TEMPORAL_PATCH, c, gh // MERGE, MERGE, PATCH, gw // MERGE, MERGE, PATCH)
        p = p.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)
        rows.append(p.reshape(gt * gh * gw, c * TEMPORAL_PATCH * PATCH * PATCH))
        grids.append([gt, gh, gw])
    return torch.cat(rows).float(), torch.tensor(grids, dtype=torch.long)


# --------------------------------------------------------------------------- the collator


def _crop_views(images: torch.Tensor, hw: torch.Tensor) -> list[torch.Tensor]:
    """[B, V, F, 3, H, W] (+ valid [B, V, F, 2]) -> B * V videos [F, 3, h, w], padding removed."""
    if not bool((hw == hw[:, :, -1:]).all()):
        raise InputError("a camera's frames differ in size within one sample; a video needs one frame size")
    out = []
    for b in range(images.shape[0]):
        for v in range(images.shape[1]):
            h, w = (int(x) for x in hw[b, v, -1])
            out.append(images[b, v, :, :, :h, :w])
    return out


class SFTCollator:
    """DataLoader collate_fn: tsfreq's autovla batch -> the batch plus Qwen2.5-VL inputs (see the module docstring).

    Keys added: ``input_ids``, ``attention_mask``, ``labels``, ``mm_token_type_ids``,
    ``pixel_values_videos``, ``video_grid_thw``, ``second_per_grid_ts``,
    ``prompt_input_ids`` / ``prompt_attention_mask`` / ``prompt_mm_token_type_ids``
    (left-padded prompts), ``action_tokens`` [B, T] and ``answer_length``. The decoded
    ``images`` are dropped (their patches travel instead); ``future``, ``future_mask`` and
    ``sample_id`` stay for the harness.
    """

    def __init__(self, codec: ChatCodec) -> None:
        self.codec = codec
        self.step_s = float(codec.codebook.header.get("future_step_s", STEP_S))

    def messages(self, batch: dict[str, Any], b: int) -> list[dict[str, Any]]:
        """The system and user turns of sample ``b`` (the template's wording; see the module docstring)."""
        words = self.codec.template
        steps = int(batch["future"].shape[1])
        step_s = self.step_s
        command = COMMANDS[int(batch["command"][b].argmax())]
        instruction = words["instructions"].get(command, "")
        if instruction == INSTRUCTIONS.get(command):  # not changed by the template: the dataset's own wording
            instruction = batch["instruction"][b]
        values = {"speed": float(batch["speed"][b]), "acceleration": float(batch["acceleration"][b]),
                  "instruction": instruction, "command": command, "trajectory": "",
                  "horizon_s": steps * step_s, "step_s": step_s, "steps": steps}
        frames = int(batch["images"].shape[2])
        user: list[dict[str, Any]] = []
        for view in ("front", "front_left", "front_right")[: int(batch["images"].shape[1])]:
            label = words["views"].get(view, view)
            user.append({"type": "text", "text": words["view"].format_map(
                {**values, "view": label, "frames": frames, "interval_s": 1.0 / FRAMES_FPS})})
            user.append({"type": "video"})
        user.append({"type": "text", "text": words["user"].format_map(values)})
        return [{"role": "system", "content": [{"type": "text", "text": words["system"].format_map(values)}]},
                {"role": "user", "content": user}]

    def __call__(self, samples: Any) -> dict[str, Any]:
        from tsfreq.training.data.datasets import collate

        batch = collate(samples)
        if not batch["sample_id"]:
            return batch
        codec = self.codec
        count = len(batch["sample_id"])
        views, frames = (int(n) for n in batch["images"].shape[1:3])
        if (views, frames) != (VIEWS, FRAMES):
            raise InputError(f"sample {batch['sample_id'][0]}: {views} views x {frames} frames; AutoVLA takes "
                             f"{VIEWS} views x {FRAMES} frames (t-1.5 ... t at 2 Hz, the autovla contract)")
        future = batch["future"].numpy()
        tokens = codec.codebook.encode(future[..., :3], self.step_s)
        batch["action_tokens"] = torch.from_numpy(tokens)
        answer = ["".join(ACTION_TOKEN.format(int(t)) for t in row) + IM_END for row in tokens]
        prompts = [codec.tokenizer.apply_chat_template(self.messages(batch, b), tokenize=False,
                                                       add_generation_prompt=True) for b in range(count)]
        videos = _crop_views(batch.pop("images"), batch.pop("images_hw"))
        texts = [p + a for p, a in zip(prompts, answer, strict=True)]
        inputs = self._process(texts, videos, float_images=videos[0].dtype == torch.float32)
        answer_len = tokens.shape[1] + 1
        ids, mask = inputs["input_ids"], inputs["attention_mask"]
        lengths = mask.sum(1)
        positions = torch.arange(ids.shape[1])[None]
        in_answer = (positions >= (lengths - answer_len)[:, None]) & (positions < lengths[:, None])
        expected = torch.cat([codec.action_ids[torch.from_numpy(tokens)], torch.full((count, 1), codec.eos_id)], 1)
        if not torch.equal(ids[in_answer].view(count, answer_len), expected):
            raise OptionError("the tokenizer did not end each text with its answer tokens (does it append or "
                              "merge tokens?); the labels would not be the answer")
        labels = torch.where(in_answer, ids, torch.full_like(ids, -100))
        batch.update({k: v for k, v in inputs.items()})
        batch["labels"] = labels
        batch["answer_length"] = answer_len
        batch.update(_left_padded_prompts(ids, mask, inputs["mm_token_type_ids"], lengths - answer_len,
                                          codec.pad_id))
        return batch

    def _process(self, texts: list[str], videos: list[torch.Tensor], float_images: bool) -> dict[str, torch.Tensor]:
        processor = self.codec.processor
        if self.codec.video_backend == "transformers":
            kwargs: dict[str, Any] = {"do_resize": False, "do_sample_frames": False, "fps": FRAMES_FPS}
            if float_images:
                kwargs.update(do_rescale=False, do_normalize=False)
            out = processor(text=texts, videos=videos, return_tensors="pt", padding=True, videos_kwargs=kwargs)
            result = {k: out[k] for k in ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values_videos",
                                          "video_grid_thw")}
            # the frames are 0.5 s apart whatever video metadata the processor assumed
            result["second_per_grid_ts"] = torch.full((len(videos),), TEMPORAL_PATCH / FRAMES_FPS)
            return result
        if not float_images:
            videos = [_normalise(v) for v in videos]
        pixels, grid = video_patches(videos)
        per_video = (grid.prod(-1) // (MERGE * MERGE)).tolist()
        expanded, k = [], 0
        for text in texts:
            parts = text.split(VIDEO_PAD)
            pieces = [parts[0]]
            for part in parts[1:]:
                pieces.append(VIDEO_PAD * per_video[k] + part)
                k += 1
            expanded.append("".join(pieces))
        tok = self.codec.tokenizer(expanded, return_tensors="pt", padding=True)
        mm = (tok["input_ids"] == self.codec.video_token_id).long() * 2
        seconds = torch.full((len(videos),), TEMPORAL_PATCH / FRAMES_FPS)
        return {"input_ids": tok["input_ids"], "attention_mask": tok["attention_mask"], "mm_token_type_ids": mm,
                "pixel_values_videos": pixels, "video_grid_thw": grid, "second_per_grid_ts": seconds}


def _normalise(video: torch.Tensor) -> torch.Tensor:
    """uint8 frames -> CLIP-normalised float32, the datasets' own normalisation (same values as float32 batches)."""
    from tsfreq.training.data.frames import CLIP_MEAN, CLIP_STD, normalize_images

    return normalize_images(video, CLIP_MEAN, CLIP_STD)


def _left_padded_prompts(ids: torch.Tensor, mask: torch.Tensor, mm: torch.Tensor, prompt_len: torch.Tensor,
                         pad_id: int) -> dict[str, torch.Tensor]:
    """The prompt part of each right-padded row, moved to the right end of a left-padded tensor (for generate)."""
    width = int(prompt_len.max())
    b = ids.shape[0]
    out_ids = torch.full((b, width), pad_id, dtype=ids.dtype)
    out_mask = torch.zeros((b, width), dtype=mask.dtype)
    out_mm = torch.zeros((b, width), dtype=mm.dtype)
    for i in range(b):
        n = int(prompt_len[i])
        out_ids[i, width - n:] = ids[i, :n]
        out_mask[i, width - n:] = 1
        out_mm[i, width - n:] = mm[i, :n]
    return {"prompt_input_ids": out_ids, "prompt_attention_mask": out_mask, "prompt_mm_token_type_ids": out_mm}
