"""What every command shares: the two consoles, JSON output, and the error guard.

Owns how a command reports to people and to machines, so the CLI entry point and the
command groups import it from here (it imports neither of them; the layering check keeps
it so). Failures raised as :class:`~tsfreq.errors.TsfreqError` print their message and
exit 2 (bad input) or 1 (a failed check); a missing optional dependency prints one line
naming the extra to install and exits 2, instead of a traceback.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from tsfreq.errors import InjectedFault, TsfreqError

console = Console(stderr=True)
"""Messages, warnings, progress: standard error."""
out_console = Console()
"""Results for people: standard output."""

T = TypeVar("T")

# --------------------------------------------------------------------------- options every command shares
# Declared once here; cli.py and the command groups use these (tests/test_cli_feedback.py checks --json).

JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON (nothing else on stdout)")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress display")]
ExecutorOpt = Annotated[str, typer.Option(
    "--executor", help="local (default) or ray: the work as Ray tasks (RAY_ADDRESS, else a local Ray); "
    "sweep: local runs data-parallel under torchrun")]

OPTIONAL_EXTRAS: dict[str, str] = {
    "torch": "train",
    "simplejpeg": "train",
    "matplotlib": "plot",
    "transformers": "vla",
    "tokenizers": "vla",
    "peft": "vla",
    "accelerate": "vla",
    "fsspec": "scale",
    "ray": "scale",
}
"""Top-level module -> the tsfreq extra that installs it."""

# typer >= 0.2x runs on its own vendored copy of click (and no longer installs click);
# older typer runs on click itself. Exits and usage errors come from whichever it uses.
try:
    from typer._click import exceptions as _click_exceptions
    from typer._click.globals import get_current_context as _get_current_context
except ImportError:  # pragma: no cover - typer before it vendored click
    from click import exceptions as _click_exceptions  # type: ignore[no-redef]
    from click import get_current_context as _get_current_context  # type: ignore[no-redef]

CLI_EXITS: tuple[type[BaseException], ...] = (
    typer.Exit, typer.Abort, _click_exceptions.ClickException,
    *(getattr(_click_exceptions, name) for name in ("Exit", "Abort") if hasattr(_click_exceptions, name)))
"""typer's and click's own exits and usage errors: what the error policy lets through untouched."""
_PASS_THROUGH: tuple[type[BaseException], ...] = (InjectedFault, *CLI_EXITS)


def current_context() -> Any:
    """The running command's click context (typer's), or None outside a command."""
    return _get_current_context(silent=True)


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
    """Run a command's work under the one error policy (:mod:`tsfreq.commands.process`).

    tsfreq errors, missing extras and output-side OS errors become one line and exit 2 (1
    for a failed check); any other exception is an internal error: one line, the traceback
    in a log file, exit 70.
    """
    from tsfreq.commands.process import internal_error, os_error_as_output_error

    try:
        return fn()
    except TsfreqError as exc:
        error_line(str(exc))
        raise typer.Exit(exc.exit_code) from None
    except _PASS_THROUGH:
        raise  # a test's simulated crash must look like one; click's own exits and usage errors are click's
    except ModuleNotFoundError as exc:
        advice = missing_extra(exc)
        if advice is None:
            raise typer.Exit(internal_error(exc)) from None
        error_line(advice)
        raise typer.Exit(2) from None
    except OSError as exc:
        named = os_error_as_output_error(exc)
        if named is None:
            raise typer.Exit(internal_error(exc)) from None
        error_line(str(named))
        raise typer.Exit(named.exit_code) from None
    except Exception as exc:
        raise typer.Exit(internal_error(exc)) from None


@dataclass
class BuildProgress:
    """A rich progress display for ``index`` and ``build-manifest``: stage, counts, elapsed and ETA.

    ``index_hook`` takes the adapters' ``(stage, files done, files total, frames)`` reports
    (:func:`tsfreq.adapters.base.index_progress`); ``partition`` takes the builder's
    per-partition summaries. Does nothing when disabled (``--quiet``, ``--json``, or
    standard error is not a terminal).
    """

    progress: Any = None
    task: Any = None
    partitions: int = 0
    rows: int = 0
    frames: int = 0
    stages: list[str] = field(default_factory=list)

    def index_hook(self, stage: str, done: int, total: int | None, frames: int) -> None:
        self.frames = max(self.frames, frames)
        self.stages.append(stage)
        if self.progress is None:
            return
        label = f"indexing: {stage}" + (f", {self.frames:,} frames" if self.frames else "")
        if total is None:  # a stage of the shared tail: keep the file counts shown so far
            self.progress.update(self.task, description=label)
        else:
            self.progress.update(self.task, description=label, completed=done, total=total)

    def partition(self, summary: Any) -> None:
        self.partitions += 1
        self.rows += int(getattr(summary, "rows", 0))
        self.stages.append("partition")
        if self.progress is None:
            return
        self.progress.update(self.task, description=f"writing: {self.partitions} partitions "
                             f"({self.rows:,} anchors), last {getattr(summary, 'path', '')}",
                             completed=self.partitions, total=None)


def progress_enabled(quiet: bool, as_json: bool = False) -> bool:
    """Progress only for a person watching: not with --quiet or --json, nor when stderr is no terminal."""
    return not quiet and not as_json and console.is_terminal


@contextmanager
def build_progress(enabled: bool) -> Iterator[BuildProgress]:
    """A :class:`BuildProgress` shown on standard error while the block runs (when ``enabled``)."""
    state = BuildProgress()
    if not enabled:
        yield state
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), console=console,
                  transient=True) as bar:
        state.progress, state.task = bar, bar.add_task("starting", total=None)
        yield state


_RANGE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(?:-|:|\.\.)\s*(\d+(?:\.\d+)?)\s*$")


def parse_hz_text(text: str, flag: str = "--hz") -> list[float]:
    """``--hz`` values; a range written ``2-20`` is refused with the spelling that works (``2,4,...,20``)."""
    from tsfreq.errors import OptionError
    from tsfreq.manifests.builder import parse_hz

    match = _RANGE.match(text)
    if match:
        first, last = float(match.group(1)), float(match.group(2))
        step = first if first > 0 and abs(round((last - first) / first) * first - (last - first)) < 1e-9 else 1.0
        second = first + step
        hint = f"{first:g},{second:g},...,{last:g}" if last > second else f"{first:g},{last:g}"
        raise OptionError(f"{flag} {text!r}: a range is written as a list with '...': try {flag} {hint}")
    return parse_hz(text)


GOLDEN_CARDS = "*.card.json"


def check_out_folder(out: Path) -> Path:
    """Refuse an OUT that is the repository's committed golden-card folder (``manifests/*.card.json``).

    Those cards are checked by a test; a build written next to them would be committed by accident.
    """
    from tsfreq.errors import OptionError

    if out.is_dir() and any(out.glob(GOLDEN_CARDS)):
        raise OptionError(f"--out {out}: this folder holds the committed golden cards ({GOLDEN_CARDS}); "
                          "choose another output folder (the default is ./tsfreq-out)")
    return out
