"""What every command shares: the two consoles, JSON output, and the error guard.

Owns how a command reports to people and to machines, so the CLI entry point and the
command groups import it from here (it imports neither of them; the layering check keeps
it so). Failures raised as :class:`~tsfreq.errors.TsfreqError` print their message and
exit 2 (bad input) or 1 (a failed check); a missing optional dependency prints one line
naming the extra to install and exits 2, instead of a traceback.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from tsfreq.errors import TsfreqError

console = Console(stderr=True)
"""Messages, warnings, progress: standard error."""
out_console = Console()
"""Results for people: standard output."""

T = TypeVar("T")

OPTIONAL_EXTRAS: dict[str, str] = {
    "torch": "train",
    "simplejpeg": "train",
    "matplotlib": "plot",
    "transformers": "vla",
    "tokenizers": "vla",
    "peft": "vla",
    "accelerate": "vla",
}
"""Top-level module -> the tsfreq extra that installs it."""


def emit_json(value: Any) -> None:
    """``value`` as indented, key-sorted JSON on standard output (for ``--json``)."""
    sys.stdout.write(json.dumps(value, indent=2, sort_keys=True, default=str) + "\n")


def error_line(message: str) -> None:
    """One red ``error:`` line; the message is printed literally (no rich markup in it)."""
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)


def missing_extra(exc: ModuleNotFoundError) -> str | None:
    """The one-line advice for a missing optional dependency, or None if ``exc`` is not one."""
    module = (exc.name or "").split(".")[0]
    extra = OPTIONAL_EXTRAS.get(module)
    if extra is None:
        return None
    return (f"this command needs the '{extra}' extra ({module} is not installed): "
            f"pip install 'tsfreq[{extra}]'  (in a checkout: pip install -e '.[{extra}]')")


def run_guarded(fn: Callable[[], T]) -> T:
    """Run a command's work: tsfreq errors and missing extras become one line and an exit code."""
    try:
        return fn()
    except TsfreqError as exc:
        error_line(str(exc))
        raise typer.Exit(exc.exit_code) from None
    except ModuleNotFoundError as exc:
        advice = missing_extra(exc)
        if advice is None:
            raise
        error_line(advice)
        raise typer.Exit(2) from None
