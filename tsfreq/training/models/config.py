"""Model options as frozen dataclasses, built from plain preset dicts.

Why dataclasses: a sweep config is plain data (TOML), so a preset is a dict; turning it
into a typed config in one place gives a user an error naming the option they
mistyped, instead of a TypeError deep inside a constructor.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from tsfreq.errors import OptionError

C = TypeVar("C")


def from_options(cls: type[C], model: str, options: dict[str, Any]) -> C:
    """``cls(**options)``, with unknown names and wrong types reported as :class:`OptionError`."""
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise OptionError(f"model {model!r}: unknown option(s) {', '.join(unknown)}; known: "
                          f"{', '.join(sorted(fields))}")
    values: dict[str, Any] = {}
    for name, value in options.items():
        default = fields[name].default
        if isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)  # TOML arrays
        if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        union = "|" in str(fields[name].type)  # e.g. ``str | bool | None``: any of them
        if (default is not dataclasses.MISSING and default is not None and not union
                and not isinstance(value, type(default))):
            raise OptionError(f"model {model!r}: option {name} = {value!r} should be a {type(default).__name__}")
        values[name] = value
    return cls(**values)
