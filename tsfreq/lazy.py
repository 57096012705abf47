"""Imports on first use: lazy modules and lazily resolved package names.

Why: the command line imports the modules a command might need before it knows which
command runs; polars alone is 0.1-0.2 s of import on the 2-core VM, and ``tsfreq query`` or
``--help`` never touch it. Two forms:

* ``pl = lazy_module("polars")``: a proxy that imports the module when an attribute is
  first read and then forwards every attribute read to it; type checkers see the real
  module through ``if TYPE_CHECKING: import polars as pl``;
* ``__getattr__ = lazy_names(__name__, {"Name": "pkg.module", ...})`` in a package's
  ``__init__``: ``pkg.Name`` imports ``pkg.module`` on first use only, so importing the
  package (to reach one light module) never pulls in torch or the other heavy ones.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from types import ModuleType
from typing import Any


class LazyModule:
    """Stands for module ``name`` until an attribute is read, then is a thin forwarder to it."""

    __slots__ = ("_module", "_name")

    def __init__(self, name: str) -> None:
        self._name = name
        self._module: ModuleType | None = None

    def __getattr__(self, attr: str) -> Any:
        module = self._module
        if module is None:
            module = self._module = importlib.import_module(self._name)
        return getattr(module, attr)

    def __repr__(self) -> str:
        state = "loaded" if self._module is not None else "not loaded yet"
        return f"<lazy module {self._name!r} ({state})>"


def lazy_module(name: str) -> Any:
    """A :class:`LazyModule` for ``name`` (typed ``Any``: annotate through ``TYPE_CHECKING``)."""
    return LazyModule(name)


def lazy_names(package: str, exports: Mapping[str, str]) -> Callable[[str], Any]:
    """A module-level ``__getattr__`` resolving each name of ``exports`` from its module."""

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module), name)

    return __getattr__
