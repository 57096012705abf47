"""Model registry: any torch module that takes a contract's batch dict can be swept.

A model is registered under a name with a factory and the contract its batches follow.
The harness only relies on this interface:

* ``factory(**preset) -> torch.nn.Module``; ``module(batch) -> dict`` with at least
  ``"trajectory"``: [B, T, 2] (or [B, T, 3] with heading) — the deterministic or most
  likely prediction at the contract's future steps, the one ADE/FDE are computed on;
  optionally ``"modes"``: [B, M, T, 2] and ``"mode_logits"``: [B, M] (min-over-modes
  metrics are reported separately, never instead).
* ``loss(batch, output) -> torch.Tensor`` (a scalar), given by the spec.
* optionally ``collate(params) -> collate_fn``: a model whose batches need more than
  tsfreq's own collation (AutoVLA's chat inputs) builds its DataLoader collate function
  from its resolved params; the harness uses it for train and val batches. A custom
  collate keeps ``future`` (and ``future_mask``) and ``sample_id``.
* during evaluation the output may carry ``"counts"``: dict[str, int] (summed over the
  val set into the results row's ``eval_counts``), e.g. malformed generations.

Registration is explicit (``register``) and lookup is by name, so sweep configs stay
plain data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from tsfreq.errors import OptionError


@dataclass(frozen=True)
class ModelSpec:
    name: str
    contract: str  # the manifest contract whose batches the model consumes
    factory: Callable[..., Any]  # (**preset) -> torch.nn.Module
    loss: Callable[[dict[str, Any], dict[str, Any]], Any]  # (batch, output) -> scalar tensor
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)  # e.g. "study", "cpu"
    description: str = ""
    collate: Callable[[dict[str, Any]], Callable[[Any], dict[str, Any]]] | None = None
    """Given the model's resolved preset params, the DataLoader collate_fn for its batches
    (default None: tsfreq.training.data.datasets.collate)."""


_REGISTRY: dict[str, ModelSpec] = {}


def register(spec: ModelSpec) -> ModelSpec:
    """Add ``spec``; registering a different spec under a taken name is an error."""
    existing = _REGISTRY.get(spec.name)
    if existing is not None and existing is not spec:
        raise OptionError(f"model {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def get(name: str) -> ModelSpec:
    _load_builtin()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise OptionError(f"unknown model {name!r}; registered: {', '.join(sorted(_REGISTRY))}") from None


def names() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


BUILTIN_MODULES = ("tsfreq.training.models", "tsfreq.training.toy", "tsfreq.training.autovla")
"""Modules whose import registers the built-in models (absent ones are skipped)."""


def _load_builtin() -> None:
    import importlib

    for module in BUILTIN_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
