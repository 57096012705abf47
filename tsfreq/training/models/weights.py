"""Local weights for ``init_from``, and parameter counts that allocate nothing.

No pretrained weights can be downloaded in the study's setting, so models start from a
random initialisation; a user who has weights (a ``state_dict`` saved with
``torch.save``) points ``init_from`` at the file. A mismatch is reported by key and
shape, because a silently partial load would make a sweep compare different models.
"""

from __future__ import annotations

import pickle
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


def load_weights(model: nn.Module, path: str | Path, model_name: str = "model") -> nn.Module:
    """Load the state_dict at ``path`` into ``model`` (strict: every key, every shape)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise InputError(f"init_from {path}: no such file")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as exc:
        raise InputError(f"init_from {path}: cannot read it as torch weights ({exc})") from None
    state = _unwrap(raw, path)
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
