"""The process around a command: the one error policy, and the exit.

Owns what only the entry point decides (moved here from ``cli.py``, which declares commands):

* :func:`guarded_entry`: every failure of a command ends the same way. A named
  :class:`~tsfreq.errors.TsfreqError` is one line and its exit code (2: input, options,
  output; 1: a failed check); a missing optional extra is one line and exit 2; an
  output-side OS error that escaped a command (read-only, full disk, a name too long, a
  folder or file in the way) is one named OutputError line and exit 2; anything else is an
  *internal error*: one line naming the command, the exception and the log file the full
  traceback was written to, and exit 70 (``EX_SOFTWARE``), never a traceback on the terminal.
* :func:`run_process`: the fast process exit of the console script.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import sys
import tempfile
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

INTERNAL_ERROR_EXIT = 70
"""``EX_SOFTWARE`` of sysexits.h: a bug in tsfreq, not in what it was given."""
LOG_DIR_ENV = "TSFREQ_LOG_DIR"
"""Where internal-error tracebacks are written (default: ``<temp>/tsfreq-logs-<uid>``)."""


def log_dir() -> Path:
    """The folder for internal-error logs (``$TSFREQ_LOG_DIR``, else one per user in the temp folder)."""
    configured = os.environ.get(LOG_DIR_ENV, "").strip()
    if configured:
        return Path(configured)
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return Path(tempfile.gettempdir()) / f"tsfreq-logs-{uid}"


def write_traceback(command: str, exc: BaseException) -> Path | None:
    """The full traceback of ``exc`` in a new log file (None if no log could be written)."""
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    text = (f"tsfreq {command}: internal error at {stamp}\nargv: {sys.argv!r}\n\n"
            + "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
    for folder in (log_dir(), Path(tempfile.gettempdir())):
        try:
            folder.mkdir(parents=True, exist_ok=True, mode=0o700)
            fd, path = tempfile.mkstemp(prefix=f"tsfreq-internal-error-{stamp}-", suffix=".log", dir=folder)
            with os.fdopen(fd, "w") as handle:
                handle.write(text)
            return Path(path)
        except OSError:
            continue
    return None


def command_name() -> str:
    """The running command's path (``tsfreq verify``), or the argv words when click has none."""
    from tsfreq.commands.shell import current_context

    ctx = current_context()
    if ctx is not None and ctx.command_path:
        return ctx.command_path
    words = [a for a in sys.argv[1:3] if not a.startswith("-")]
    return " ".join(["tsfreq", *words[:1]])


def internal_error(exc: BaseException, command: str | None = None) -> int:
    """Report an unexpected exception as one line (traceback to a log file); returns the exit code."""
    from tsfreq.commands.shell import error_line

    command = command or command_name()
    log = write_traceback(command, exc)
    where = f"the traceback is in {log}" if log is not None else "no log file could be written"
    summary = (str(exc).splitlines() or [""])[0][:200]
    error_line(f"{command}: internal error ({type(exc).__name__}{': ' + summary if summary else ''}); {where}; "
               "please report it")
    return INTERNAL_ERROR_EXIT


def os_error_as_output_error(exc: OSError) -> Any:
    """An output-side OSError as the named OutputError it stands for (None: not one of those)."""
    from tsfreq.errors import OutputError
    from tsfreq.io import OUTPUT_ERRNOS, describe_os_error

    if exc.errno not in OUTPUT_ERRNOS:
        return None
    where = exc.filename if exc.filename is not None else "output"
    return OutputError(f"{where}: {describe_os_error(exc)}")


def guarded_entry(app: Callable[[], Any]) -> None:
    """Run the typer ``app`` under the one error policy (see the module docstring); exits on failure."""
    from tsfreq.commands.shell import error_line, missing_extra
    from tsfreq.errors import InjectedFault, TsfreqError

    try:
        app()
    except InjectedFault:
        raise
    except TsfreqError as exc:
        error_line(str(exc))
        sys.exit(exc.exit_code)
    except ModuleNotFoundError as exc:
        advice = missing_extra(exc)
        if advice is None:
            sys.exit(internal_error(exc))
        error_line(advice)
        sys.exit(2)
    except OSError as exc:
        named = os_error_as_output_error(exc)
        if named is None:
            sys.exit(internal_error(exc))
        error_line(str(named))
        sys.exit(named.exit_code)
    except Exception as exc:  # the policy's last line: never a raw traceback on the terminal
        sys.exit(internal_error(exc))


def run_process(main: Callable[[], None]) -> None:
    """The console script (``tsfreq``, ``python -m tsfreq``): ``main`` in a process of its own.

    Two things only a process that is wholly the command may do, each worth 0.1-0.4 s a command
    (measured on the 2-core VM):

    - pyarrow imports pandas, where it is installed, the first time it builds an array from
      NumPy (to check whether it was handed a pandas object): 0.25-0.4 s. No command hands
      pyarrow pandas objects, so pyarrow is let decide once, with pandas hidden, that there is
      none (``pyarrow_without_pandas``), right after pyarrow is first imported (a command
      that never reads Arrow data, ``--help`` or ``--version``, never imports pyarrow).
      pandas itself stays importable.
    - after a command that returned normally (with any exit status), the process exits without
      the interpreter's teardown of every module and object (0.1-0.3 s after indexing
      trainval): ``atexit`` handlers run and the output streams (Python's and C's) are flushed
      first, and the fast exit is taken only when no other thread is alive; a traceback exits
      the ordinary way. Output that cannot be written (a full disk, a closed pipe) is an error
      and exit status 120, as at Python's own exit.
    """
    _when_pyarrow_loads(pyarrow_without_pandas)
    try:
        main()
    except SystemExit as exc:
        code = exc.code
    else:
        code = 0
    _fast_exit(_exit_status(code))


def _exit_status(code: object) -> int:
    """The process status for ``sys.exit(code)``, as Python computes it (None 0, an int its low byte,
    anything else printed to stderr and 1)."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    with contextlib.suppress(OSError, ValueError):
        print(code, file=sys.stderr)
    return 1


def pyarrow_without_pandas() -> None:
    """Have pyarrow's pandas check run now with pandas hidden, so it never imports pandas later.

    Only for a process that is wholly a tsfreq command (see :func:`run`). Afterwards pyarrow
    takes a pandas object handed to ``pa.array`` for a plain sequence (NaN stays NaN rather
    than null, a categorical becomes strings; tests/test_entry_point.py pins this);
    ``to_pandas``, ``Table.from_pandas``, Polars' and DuckDB's pandas conversions still work.
    """
    if "pandas" in sys.modules:
        return
    import pyarrow as pa

    class HidePandas:
        @staticmethod
        def find_spec(name: str, path: Any = None, target: Any = None) -> None:
            if name == "pandas" or name.startswith("pandas."):
                raise ModuleNotFoundError("hidden while pyarrow checks for it", name=name)

    finder = HidePandas()
    sys.meta_path.insert(0, finder)
    try:
        pa.array([0])  # the first array built runs pyarrow's one-time pandas check
    finally:
        sys.meta_path.remove(finder)


class _AfterImport:
    """A meta-path finder that runs ``hook`` once, right after ``name`` is first imported, then leaves."""

    def __init__(self, name: str, hook: Any) -> None:
        self.name, self.hook = name, hook

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name != self.name:
            return None
        import importlib.util

        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        exec_module, hook = loader.exec_module, self.hook

        def exec_then_hook(module: Any) -> None:
            exec_module(module)
            hook()

        loader.exec_module = exec_then_hook
        return spec


def _when_pyarrow_loads(hook: Any) -> None:
    """``hook()`` now if pyarrow is imported already, else right after its first import."""
    if "pyarrow" in sys.modules:
        hook()
    else:
        sys.meta_path.insert(0, _AfterImport("pyarrow", hook))


def _fast_exit(code: int) -> None:
    import atexit
    import os
    import threading

    if threading.active_count() > 1:  # a thread still running: let the interpreter join it
        sys.exit(code)
    atexit._run_exitfuncs()
    lost = False
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a full disk, a closed pipe: the output is lost
            lost = lost or stream is sys.stdout
    with contextlib.suppress(OSError, AttributeError, TypeError):  # no C library by that name (Windows)
        import ctypes

        ctypes.CDLL(None).fflush(None)  # C stdio buffers of extension modules
    if lost:
        with contextlib.suppress(OSError, ValueError):
            os.write(2, b"tsfreq: could not write all of the output (standard output)\n")
        code = code or 120
    os._exit(code)
