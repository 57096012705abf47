"""Export an AutoVLA manifest partition to one JSON file per sample, with a chat-message form.

Each file carries the AutoVLA input contract (shared/docs/models.md): image paths per view
(front, front-left, front-right) and frame (t-1.5, t-1.0, t-0.5, t, exactly the four
ending at the anchor), speed, acceleration, the driving instruction and the ground-truth
trajectory (10 poses x, y, heading at 0.5 s steps). ``messages`` holds the same sample
as a system / user / assistant chat whose user turn interleaves a label per view with that
view's four frames as image items (``{"type": "image", "path": ...}``), the form a Hugging
Face multimodal processor's ``apply_chat_template`` accepts. The assistant turn is the
trajectory as text; encoding it into action tokens needs the trainer's own codebook.

The wording comes from a template: tsfreq's default (:data:`DEFAULT_TEMPLATE`, our own
words) or a user's TOML file with any of the keys ``system``, ``view``, ``user``,
``assistant`` and the tables ``instructions`` (command -> text) and ``views`` (role ->
label). Placeholders: {speed}, {acceleration}, {instruction}, {command}, {trajectory},
{horizon_s}, {step_s}, {steps}, and in ``view`` also {view}, {frames} and {interval_s}; format specs
such as {speed:.1f} are allowed.

Image paths are absolute. Whole-file sources point at the dataset's own files; frames
stored as byte ranges (TFRecord shards) are written once to ``DIR/images/`` and pointed
at there. This module does not need torch.
"""

from __future__ import annotations

import math
import string
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from tsfreq.errors import InputError, OptionError
from tsfreq.io import atomic_write_bytes, atomic_write_json
from tsfreq.manifests.roots import RootsLike
from tsfreq.training.data.anchors import (
    INSTRUCTIONS,
    TRAJECTORY_COLUMNS,
    Anchor,
    AnchorTable,
    CameraRef,
    open_partition,
    resolve_root,
)
from tsfreq.training.data.frames import FrameSource

FORMAT = "tsfreq-autovla/1"
VIEWS = ("front", "front_left", "front_right")

DEFAULT_TEMPLATE: dict[str, Any] = {
    "system": (
        "You are the planning module of a self-driving car. You are shown short clips from the car's "
        "front cameras together with its current motion, and you plan where the car should be over the "
        "next few seconds."
    ),
    "view": "{view} camera, {frames} frames {interval_s:g} s apart, the last one taken now:",
    "user": (
        "The car is travelling at {speed:.1f} m/s with a longitudinal acceleration of {acceleration:.2f} m/s^2. "
        "Navigation: {instruction}. Plan the next {horizon_s:g} seconds as {steps} poses, one every {step_s:g} s, "
        "each written as (x, y, heading): x forward and y to the left in metres, heading in radians, all relative "
        "to the car's current position and direction."
    ),
    "assistant": "{trajectory}",
    "instructions": dict(INSTRUCTIONS),
    "views": {"front": "Front", "front_left": "Front-left", "front_right": "Front-right"},
}
"""tsfreq's own prompt wording (never AutoVLA's); a template file overrides any part of it."""

_TEXT_KEYS = ("system", "view", "user", "assistant")
_PLACEHOLDERS = {"speed", "acceleration", "instruction", "command", "trajectory", "horizon_s", "step_s", "steps"}
_VIEW_PLACEHOLDERS = _PLACEHOLDERS | {"view", "frames", "interval_s"}


class TemplateError(OptionError):
    """A prompt template file is missing, not TOML, or uses an unknown key or placeholder."""


def load_template(path: Path | None = None) -> dict[str, Any]:
    """The default template with ``path``'s keys applied, checked for unknown keys and placeholders."""
    template = {k: (dict(v) if isinstance(v, dict) else v) for k, v in DEFAULT_TEMPLATE.items()}
    if path is None:
        return template
    path = Path(path)
    if not path.is_file():
        raise TemplateError(f"--template {path}: file not found")
    try:
        user = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise TemplateError(f"--template {path}: not valid TOML ({exc})") from exc
    for key, value in user.items():
        if key in _TEXT_KEYS:
            if not isinstance(value, str):
                raise TemplateError(f"--template {path}: {key} must be a string")
            template[key] = value
        elif key in ("instructions", "views"):
            if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
                raise TemplateError(f"--template {path}: [{key}] must be a table of strings")
            template[key].update(value)
        else:
            raise TemplateError(f"--template {path}: unknown key {key!r} (known: {', '.join(_TEXT_KEYS)}, "
                                "instructions, views)")
    for key in _TEXT_KEYS:
        allowed = _VIEW_PLACEHOLDERS if key == "view" else _PLACEHOLDERS
        for _, name, _, _ in string.Formatter().parse(str(template[key])):
            if name is not None and name not in allowed:
                raise TemplateError(f"--template {path}: {key} uses unknown placeholder {{{name}}} "
                                    f"(allowed: {', '.join(sorted(allowed))})")
    return template


@dataclass
class ExportReport:
    partition: Path
    to_dir: Path
    samples: int = 0
    images_extracted: int = 0
    files: list[Path] = field(default_factory=list)


def _safe_name(sample_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-._" else "_" for c in sample_id.replace("/", "__"))


class _ImagePaths:
    """Absolute image paths: the dataset's files, or byte ranges written once under ``DIR/images``."""

    def __init__(self, root: Path, to_dir: Path) -> None:
        self.root = root.resolve()
        self.images = to_dir / "images"
        self.source = FrameSource(root)
        self.extracted = 0
        self._done: dict[tuple[str, int, int], str] = {}

    def path(self, camera: CameraRef, sample_id: str) -> str:
        if camera.byte_offset is None:
            path = self.root / camera.uri
            if not path.is_file():
                raise InputError(f"{camera.uri}: file not found (sample {sample_id}, camera {camera.name})")
            return str(path)
        key = (camera.uri, int(camera.byte_offset), int(camera.byte_length or 0))
        if key not in self._done:
            try:
                data = self.source.read(camera)
            except (OSError, ValueError) as exc:
                raise InputError(f"{camera.uri} [bytes {camera.byte_offset}+{camera.byte_length}]: {exc} "
                                 f"(sample {sample_id})") from exc
            stem = _safe_name(camera.uri.rsplit(".", 1)[0])
            target = self.images / f"{stem}-{camera.byte_offset}.jpg"
            atomic_write_bytes(target, data)
            self.extracted += 1
            self._done[key] = str(target.resolve())
        return self._done[key]


def _format(text: str, values: dict[str, Any], where: str) -> str:
    try:
        return text.format_map(values)
    except (ValueError, KeyError, TypeError) as exc:
        raise TemplateError(f"template {where}: cannot format ({exc})") from exc


def sample_record(anchor: Anchor, image_paths: dict[str, list[str]], template: dict[str, Any],
                  future_step_s: float) -> dict[str, Any]:
    """The JSON record of one sample (see the module docstring)."""
    fut = anchor.future
    poses = [[float(fut[i, TRAJECTORY_COLUMNS[k]]) for k in ("x", "y", "heading")] for i in range(len(fut))]
    if not all(math.isfinite(v) for p in poses for v in p):
        raise InputError(f"sample {anchor.sample_id}: future trajectory has non-finite values")
    command = anchor.command if anchor.command in template["instructions"] else "unknown"
    instruction = template["instructions"].get(command, INSTRUCTIONS["unknown"])
    trajectory_text = ", ".join(f"({x:.2f}, {y:.2f}, {h:.3f})" for x, y, h in poses)
    values: dict[str, Any] = {
        "speed": float(anchor.speed), "acceleration": float(anchor.ax), "instruction": instruction,
        "command": command, "trajectory": trajectory_text, "horizon_s": len(poses) * future_step_s,
        "step_s": future_step_s, "steps": len(poses),
    }
    offsets = [f.offset_s for f in sorted(anchor.context_frames, key=lambda f: f.offset_s)]
    interval = (offsets[-1] - offsets[0]) / (len(offsets) - 1) if len(offsets) > 1 else 0.0
    user: list[dict[str, Any]] = []
    for view, paths in image_paths.items():
        label = template["views"].get(view, view)
        view_values = {**values, "view": label, "frames": len(paths), "interval_s": interval}
        user.append({"type": "text", "text": _format(template["view"], view_values, "view")})
        user.extend({"type": "image", "image": p, "path": p} for p in paths)
    user.append({"type": "text", "text": _format(template["user"], values, "user")})
    return {
        "format": FORMAT,
        "sample_id": anchor.sample_id,
        "dataset": anchor.dataset,
        "split": anchor.split,
        "scene_id": anchor.scene_id,
        "t_us": anchor.t_us,
        "hz": anchor.hz,
        "views": list(image_paths),
        "frame_offsets_s": offsets,
        "images": image_paths,
        "speed": float(anchor.speed),
        "acceleration": float(anchor.ax),
        "command": command,
        "instruction": instruction,
        "trajectory": {"dt_s": [float(d) for d in fut[:, TRAJECTORY_COLUMNS["dt_s"]]], "poses": poses,
                       "fields": ["x", "y", "heading"]},
        "messages": [
            {"role": "system", "content": [{"type": "text", "text": _format(template["system"], values, "system")}]},
            {"role": "user", "content": user},
            {"role": "assistant",
             "content": [{"type": "text", "text": _format(template["assistant"], values, "assistant")}]},
        ],
    }


def export_autovla(partition: Path | str, root: RootsLike, to_dir: Path | str,
                   template: Path | str | None = None) -> ExportReport:
    """Write ``to_dir/samples/<sample>.json`` for every anchor of an AutoVLA ``partition``, and ``export.json``.

    ``root`` is the dataset root the manifest's uris are relative to: a directory, a
    mapping ``{dataset: directory}``, or None for the root the build recorded (or the
    bundled sample it was built from). Raises InputError for a partition of another
    contract, a missing image file or an unreadable byte range.
    """
    part = open_partition(partition)
    contract = part.contract
    if contract.name != "autovla" and contract.cameras != VIEWS:
        raise InputError(f"{part.manifest}: partition of contract {contract.name!r}, not autovla")
    words = load_template(Path(template) if template is not None else None)
    dataset_root = resolve_root(part, root)
    out = Path(to_dir)
    report = ExportReport(part.manifest.parent, out)
    images = _ImagePaths(dataset_root, out)
    table = AnchorTable(part.read())
    for i in range(len(table)):
        anchor = table.anchor(i)
        frames = sorted(anchor.context_frames, key=lambda f: f.offset_s)
        if len(frames) != len(contract.context_offsets_s):
            raise InputError(f"sample {anchor.sample_id}: {len(frames)} context frames, the contract has "
                             f"{len(contract.context_offsets_s)}")
        roles = [c.role for c in frames[-1].cameras]
        paths: dict[str, list[str]] = {}
        for v, role in enumerate(roles):
            paths[role] = []
            for frame in frames:
                if frame.cameras[v].role != role:
                    raise InputError(f"sample {anchor.sample_id}: camera order differs between context frames")
                paths[role].append(images.path(frame.cameras[v], anchor.sample_id))
        record = sample_record(anchor, paths, words, contract.future_step_s)
        target = out / "samples" / f"{_safe_name(anchor.sample_id)}.json"
        atomic_write_json(target, record)
        report.files.append(target)
        report.samples += 1
    report.images_extracted = images.extracted
    atomic_write_json(out / "export.json", {
        "format": FORMAT, "partition": str(part.manifest.parent), "samples": report.samples,
        "images_extracted": report.images_extracted, "template": str(template) if template else "default",
        "contract": contract.as_record(),
    })
    return report
