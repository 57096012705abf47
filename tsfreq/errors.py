"""One error hierarchy: every user-facing failure names the file, record or option at fault.

The CLI maps :class:`TsfreqError` subclasses to exit codes (2: bad input or usage,
1: a failed check such as a verify mismatch) and prints only the message, so the
message must be enough for a user to act on. Any other exception is an internal error
(one line, the traceback in a log file, exit 70: :mod:`tsfreq.commands.process`).
"""

from __future__ import annotations


class TsfreqError(Exception):
    """Base class of every error tsfreq raises on purpose."""

    exit_code = 2


class InputError(TsfreqError):
    """A native dataset file is missing, malformed or unsafe (names the file and record)."""


class OptionError(TsfreqError):
    """A command-line or API option has an invalid value (names the option)."""


class ContractError(TsfreqError):
    """A model contract is unknown or its definition is invalid."""


class VerifyError(TsfreqError):
    """A manifest, hash or rebuild does not match what was recorded."""

    exit_code = 1


class OutputError(TsfreqError):
    """The output folder cannot be written (disk full, read-only, not a folder, locked by another build)."""


class StorageError(TsfreqError):
    """A storage URL is malformed, names an unknown protocol, needs a missing backend, or cannot be read or written."""


class RunError(TsfreqError):
    """Sweep runs executed as remote tasks (``--executor ray``) failed; the finished runs' rows are written."""


class InjectedFault(RuntimeError):
    """Raised by a fault-injection point (tests only); the error policy lets it through unchanged."""


class ExecutorError(TsfreqError):
    """A distributed executor (Ray) could not start or be reached, or lost a task more often than it retries."""
