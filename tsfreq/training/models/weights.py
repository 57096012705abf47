"""Local weights for ``init_from``, and parameter counts that allocate nothing.

No pretrained weights can be downloaded in the study's setting, so models start from a
random initialisation; a user who has weights (a ``state_dict`` saved with
``torch.save``) points ``init_from`` at the file. A mismatch is reported by key and
shape, because a silently partial load would make a sweep compare different models.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tsfreq.errors import InputError, OptionError

_WRAPPER_KEYS = ("state_dict", "model", "model_state_dict")


def _unwrap(state: Any, path: Path) -> dict[str, torch.Tensor]:
    if isinstance(state, dict):
        for key in _WRAPPER_KEYS:
            if isinstance(state.get(key), dict):
                state = state[key]
                break
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError(f"init_from {path}: not a state_dict (a dict of tensor names to tensors, optionally under "
                         f"one of {', '.join(_WRAPPER_KEYS)})")
    if state and all(k.startswith("module.") for k in state):  # saved from DistributedDataParallel
        state = {k[len("module."):]: v for k, v in state.items()}
    return state


def _listing(names: list[str], limit: int = 6) -> str:
    more = f" (+{len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _read_state(path: Path, what: str) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise InputError(f"{what} {path}: no such file")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as exc:
        raise InputError(f"{what} {path}: cannot read it as torch weights ({exc})") from None
    return _unwrap(raw, path)


_TV_BLOCK = re.compile(r"^layer([1-4])\.(\d+)\.(.+)$")


def torchvision_resnet_key(name: str) -> str | None:
    """Our :class:`~tsfreq.training.models.resnet.ResNet18` name of a torchvision ResNet state-dict key.

    ``conv1`` / ``bn1`` are our ``stem.0`` / ``stem.1``; ``layerK.J.*`` is ``stages.(K-1).J.*`` with
    ``downsample.0`` / ``.1`` as ``shortcut.0`` / ``.1``; the classifier (``fc.*``) has no
    counterpart (None). Any other name raises, naming it.
    """
    if name.startswith("fc."):
        return None
    for prefix, ours in (("conv1.", "stem.0."), ("bn1.", "stem.1.")):
        if name.startswith(prefix):
            return ours + name[len(prefix):]
    match = _TV_BLOCK.match(name)
    if match is None:
        raise OptionError(f"{name!r} is not a key of torchvision's ResNet-18 layout (conv1, bn1, layer1-4, fc)")
    rest = match.group(3).replace("downsample.0.", "shortcut.0.").replace("downsample.1.", "shortcut.1.")
    return f"stages.{int(match.group(1)) - 1}.{match.group(2)}.{rest}"


def load_torchvision_resnet18(backbone: nn.Module, path: str | Path, what: str = "pretrained") -> list[str]:
    """Load an ImageNet ResNet-18 state dict in torchvision's layout into our ResNet-18 ``backbone``.

    Strict: every tensor of ``backbone`` must come from the file with its shape, and every
    file key must map to ours, except the classifier and the stages a shallower backbone
    leaves out (``layer4`` when the FPN reads C4), which are returned as skipped names. A
    missing, unknown or mis-shaped key is an error naming it in torchvision's spelling.
    """
    path = Path(path).expanduser()
    state = _read_state(path, what)
    own = backbone.state_dict()
    stages = len(getattr(backbone, "stages", []))
    mapped: dict[str, torch.Tensor] = {}
    origin: dict[str, str] = {}
    skipped: list[str] = []
    for name, tensor in state.items():
        try:
            ours = torchvision_resnet_key(name)
        except OptionError as exc:
            raise OptionError(f"{what} {path}: {exc}") from None
        if ours is None or (ours.startswith("stages.") and int(ours.split(".")[1]) >= stages):
            skipped.append(name)
            continue
        if ours not in own:
            raise OptionError(f"{what} {path}: {name!r} (ours {ours!r}) has no counterpart in the backbone")
        if tuple(tensor.shape) != tuple(own[ours].shape):
            raise OptionError(f"{what} {path}: {name!r} has shape {tuple(tensor.shape)}, the backbone's {ours!r} "
                              f"{tuple(own[ours].shape)} (a ResNet-18 at width 64?)")
        mapped[ours], origin[ours] = tensor, name
    missing = sorted(set(own) - set(mapped))
    if missing:
        raise OptionError(f"{what} {path}: {len(missing)} backbone tensor(s) missing from the file: "
                          f"{_listing(missing)} (a torchvision ResNet-18 state dict has them all)")
    backbone.load_state_dict(mapped, strict=True)
    return skipped


def load_weights(model: nn.Module, path: str | Path, model_name: str = "model") -> nn.Module:
    """Load the state_dict at ``path`` into ``model`` (strict: every key, every shape)."""
    path = Path(path).expanduser()
    state = _read_state(path, "init_from")
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in sorted(set(own) & set(state))
              if state[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing: {_listing(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected: {_listing(unexpected)}")
        if shapes:
            parts.append(f"{len(shapes)} with another shape (file vs model): {_listing(shapes)}")
        raise OptionError(f"init_from {path} does not fit {model_name} with these options: " + "; ".join(parts)
                          + " (same preset as the weights were trained with?)")
    model.load_state_dict(state, strict=True)
    return model


def with_init_from(factory: Callable[..., nn.Module], model_name: str) -> Callable[..., nn.Module]:
    """Wrap ``factory`` so that an ``init_from`` option (a path, or None) loads local weights."""

    def build(**options: Any) -> nn.Module:
        init_from = options.pop("init_from", None)
        model = factory(**options)
        if init_from is not None and init_from != "":
            if not isinstance(init_from, (str, Path)):
                raise OptionError(f"model {model_name!r}: init_from must be a path, got {init_from!r}")
            load_weights(model, init_from, model_name)
        return model

    build.__doc__ = f"Build {model_name} from preset options; ``init_from=PATH`` loads local weights."
    return build


def parameter_count(factory: Callable[..., Any], options: dict[str, Any]) -> int:
    """Trainable + frozen parameters of ``factory(**options)``, built on the meta device (no memory)."""
    options = {k: v for k, v in options.items() if k != "init_from"}
    try:
        with torch.device("meta"):
            model = factory(**options)
    except (NotImplementedError, RuntimeError):  # a factory that needs real tensors at construction
        model = factory(**options)
    return sum(p.numel() for p in model.parameters())
