"""Two adjustments to typer: plain values converted without pydantic, and list parameters' help.

Values. Why: typer (0.2x) converts every parameter of the command that runs, given or defaulted,
through a pydantic ``TypeAdapter``, so the first command run imports pydantic and builds
schemas: 0.1 s of an idle 2-core machine's 0.7 s ``tsfreq query``. :func:`install` wraps
typer's ``build_runtime_param`` so that a parameter gets a lazy converter: a value of a
plain type (``str``, ``int``, ``float``, ``bool``, ``pathlib.Path``, or a list of them, without
``min``/``max``, a custom parser, choices or file types) is converted here, exactly as typer
would (a ``Path`` through typer's own path checks), and any other value, including every
malformed one, goes to typer's own pydantic converter, built only then, so error messages
stay typer's.

Help. typer shows a list parameter's type as the Python annotation (``codebook build
MANIFESTS``: ``manifests... <list[Path]>``); :func:`install` shows the element's type as
typer shows one value (``manifests... <path>``: the name already says there may be several;
an option that takes a list is given once per value).

A typer without these internals is left as it is.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, get_args, get_origin

_INT = re.compile(r"-?[0-9]+\Z")
_FLOAT = re.compile(r"-?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z")
_UNHANDLED = object()
_installed = False
_original: Any = None  # typer's own build_runtime_param, once installed (the tests compare against it)


def _plain_kind(annotation: Any) -> Any:
    """``str``, ``int``, ``float``, ``bool`` or ``Path`` for a plain scalar annotation, else None."""
    if annotation in (str, int, float, bool):
        return annotation
    if isinstance(annotation, type) and issubclass(annotation, Path):
        return Path
    return None


def _kind(descriptor: Any) -> tuple[Any, bool] | None:
    """(scalar kind, is a list) when this converter may handle the parameter's values, else None."""
    info = descriptor.parameter_info
    if descriptor.file_annotation is not None or getattr(info, "parser", None) is not None:
        return None
    if getattr(info, "min", None) is not None or getattr(info, "max", None) is not None:
        return None
    if getattr(info, "click_type", None) is not None:
        return None
    annotation = descriptor.annotation
    is_list = get_origin(annotation) is list
    if is_list:
        args = get_args(annotation)
        if len(args) != 1:
            return None
        annotation = args[0]
    kind = _plain_kind(annotation)
    if kind is None:
        return None
    if kind is Path and getattr(info, "path_type", None) not in (None, Path):
        return None
    return kind, is_list


def _convert(kind: Any, value: Any, descriptor: Any, param: Any, ctx: Any) -> Any:
    """``value`` as typer would convert it, or _UNHANDLED to let typer's own converter decide."""
    if kind is str:
        return value if isinstance(value, str) else _UNHANDLED
    if kind is bool:
        return value if isinstance(value, bool) else _UNHANDLED
    if kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        return int(value) if isinstance(value, str) and _INT.match(value) else _UNHANDLED
    if kind is float:
        if isinstance(value, float):
            return value
        if isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        return float(value) if isinstance(value, str) and _FLOAT.match(value) else _UNHANDLED
    if isinstance(value, str | Path):
        from typer._param_types import coerce_cli_path

        return coerce_cli_path(Path(value), descriptor.parameter_info, path_type=Path, param=param, ctx=ctx)
    return _UNHANDLED


def install() -> None:
    """Wrap typer's runtime converter (once); a typer without the internals it expects is left alone."""
    global _installed, _original
    if _installed:
        return
    try:
        from typer import core
        from typer._coercion import RuntimeParam
    except ImportError:
        return
    found_original: Any = getattr(core, "build_runtime_param", None)
    if found_original is None:
        return
    original = found_original

    class LazyRuntimeParam(RuntimeParam):
        """Plain values converted here; anything else by typer's own converter, built on first need."""

        def __init__(self, descriptor: Any, kind: Any, is_list: bool) -> None:
            super().__init__(parameter_info=descriptor.parameter_info, annotation=descriptor.annotation)
            object.__setattr__(self, "_tsfreq", {"descriptor": descriptor, "kind": kind, "list": is_list})

        def _fallback(self) -> Any:
            state = self._tsfreq  # type: ignore[attr-defined]
            if "fallback" not in state:
                state["fallback"] = original(state["descriptor"])
            return state["fallback"]

        def _coerce_value(self, value: Any, param: Any, ctx: Any) -> Any:
            state = self._tsfreq  # type: ignore[attr-defined]
            kind, descriptor = state["kind"], state["descriptor"]
            if state["list"] and isinstance(value, list | tuple):
                items = [_convert(kind, item, descriptor, param, ctx) for item in value]
                if not any(item is _UNHANDLED for item in items):
                    return items
            elif not state["list"]:
                converted = _convert(kind, value, descriptor, param, ctx)
                if converted is not _UNHANDLED:
                    return converted
            return self._fallback()._coerce_value(value, param=param, ctx=ctx)

    def build_runtime_param(descriptor: Any) -> Any:
        found = _kind(descriptor)
        if found is None:
            return original(descriptor)
        return LazyRuntimeParam(descriptor, *found)

    core.build_runtime_param = build_runtime_param
    _original, _installed = original, True
    _install_list_display(core)


def _install_list_display(core: Any) -> None:
    """``<list[Path]>`` in help becomes ``<path>`` (the element, as typer shows one value)."""
    parameter = getattr(core, "_TyperParameter", None)
    display = getattr(parameter, "display_type", None)
    if parameter is None or display is None:
        return

    def display_type(self: Any, ctx: Any) -> str:
        shown: str = display(self, ctx)
        desc = getattr(self, "type_descriptor", None)
        if desc is None or not getattr(desc, "is_list", False) or getattr(desc, "is_choice", False):
            return shown
        args = get_args(desc.annotation)
        if len(args) != 1:
            return shown
        element = args[0]
        if isinstance(element, type) and issubclass(element, Path):
            label = desc.path_type
        else:
            label = getattr(element, "__name__", str(element))
        return f"<{label}>"

    parameter.display_type = display_type
