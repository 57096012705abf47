"""Lazily resolved package names: a package's public face without importing its modules.

``__getattr__ = lazy_names(__name__, {"Name": "pkg.module", ...})`` in a package's
``__init__`` makes ``pkg.Name`` import ``pkg.module`` on first use only, so importing the
package (to reach one light module) never pulls in torch or the other heavy ones.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_names(package: str, exports: Mapping[str, str]) -> Callable[[str], Any]:
    """A module-level ``__getattr__`` resolving each name of ``exports`` from its module."""

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module), name)

    return __getattr__
