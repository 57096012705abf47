"""Typed adapter options: each adapter declares one frozen dataclass, parsed strictly from ``extra``.

``IndexOptions.extra`` holds the adapter-specific options as plain values (from ``--option
KEY=VALUE`` and from the adapter-specific flags ``--gap-s`` and ``--crc``). An adapter's
options class turns them into typed, validated values: an unknown key, a value of the wrong
type, a non-finite number or one out of bounds is an :class:`OptionError` that names the key
and lists the valid ones, so a misspelt ``--option comand_horizon_s=1`` can no longer be
ignored silently.

Bounds are declared per field with :func:`option`; the field's annotation gives its type
(``float``, ``int``, ``str`` or ``str | None``).
"""

from __future__ import annotations

import math
import typing
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar, TypeVar

from tsfreq.errors import OptionError

T = TypeVar("T", bound="AdapterOptions")

SPLIT_MODES = ("hash", "official", "auto")
"""``--option split=``: the hash split (default; or a split file), the dataset's official split, or ``auto``:
the official split where it covers the inputs' train and val, else the hash split (said in the notes)."""

CLI_FLAGS = {"gap_s": "--gap-s", "crc": "--crc"}
"""Options that have their own command-line flag (named so in messages)."""


def option(
    default: Any,
    help: str,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = False,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A dataclass field with its documentation and bounds (``low < value <= high`` by default)."""
    return field(
        default=default,
        metadata={"help": help, "low": low, "high": high, "low_inclusive": low_inclusive, "choices": choices},
    )


@dataclass(frozen=True)
class AdapterOptions:
    """Base of every adapter's options class."""

    dataset: ClassVar[str] = ""

    @classmethod
    def keys(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def describe(cls) -> dict[str, dict[str, Any]]:
        """Per key: default and help text (for ``--help``-like listings and docs)."""
        return {
            f.name: {"default": None if f.default is MISSING else f.default, "help": f.metadata.get("help", "")}
            for f in fields(cls)
        }

    @classmethod
    def from_extra(cls: type[T], extra: dict[str, Any]) -> T:
        """Parse and validate ``extra``; unknown keys and invalid values are OptionErrors."""
        valid = cls.keys()
        for key in sorted(extra):
            if key not in valid:
                flag = CLI_FLAGS.get(key)
                what = f"{flag} does not apply" if flag else f"--option {key}: not an option"
                listed = ", ".join(valid) if valid else "none"
                raise OptionError(f"{what} to the {cls.dataset} adapter; valid option keys: {listed}")
        hints = typing.get_type_hints(cls)
        values = {
            f.name: _coerce(cls.dataset, f.name, extra[f.name], hints[f.name], f.metadata)
            for f in fields(cls)
            if extra.get(f.name) is not None
        }
        return cls(**values)

    def as_record(self) -> dict[str, Any]:
        """Values that differ from the defaults (what ``extra`` would have to hold to recreate them)."""
        return {
            f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) != f.default
        }


def _name(key: str) -> str:
    return CLI_FLAGS.get(key, f"--option {key}")


def _coerce(dataset: str, key: str, value: Any, kind: Any, meta: Any) -> Any:
    """``value`` as the field's type, within its bounds, or an OptionError naming ``key``."""
    name = _name(key)
    if kind in (str, str | None):
        text = str(value)
        choices = meta.get("choices")
        if choices and text not in choices:
            raise OptionError(f"{name}: {text!r} is not one of {', '.join(choices)} ({dataset} adapter)")
        return text
    if isinstance(value, bool):
        raise OptionError(f"{name}: expected a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise OptionError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise OptionError(f"{name}: must be a finite number, got {value!r}")
    if kind is int:
        if number != int(number):
            raise OptionError(f"{name}: expected a whole number, got {value!r}")
        number = int(number)
    low, high = meta.get("low"), meta.get("high")
    low_ok = low is None or (number >= low if meta.get("low_inclusive") else number > low)
    if not low_ok or (high is not None and number > high):
        lo = "" if low is None else (f">= {low:g}" if meta.get("low_inclusive") else f"> {low:g}")
        hi = "" if high is None else f"<= {high:g}"
        raise OptionError(f"{name}: {value!r} must be {' and '.join(p for p in (lo, hi) if p)}")
    return number
