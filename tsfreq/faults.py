"""The one fault-injection hook (tests only): ``TSFREQ_FAULT_INJECT=<step>`` crashes a command at ``step``.

Steps are named by the code that offers them: publishing (:mod:`tsfreq.manifests.publish`)
kills the process with SIGKILL at ``stage``, ``rename:N`` or ``commit``; uploading to a
remote OUT (:mod:`tsfreq.storage`) raises :class:`~tsfreq.errors.InjectedFault` at
``staged`` or ``copied``. Unset (always, outside tests) it has no effect. Ray task faults
(``TSFREQ_FAULT_TASK``, :mod:`tsfreq.executors`) stay separate: they are per task and
attempt, read in the driver and shipped to the workers.
"""

from __future__ import annotations

import os
import signal

from tsfreq.errors import InjectedFault

FAULT_ENV = "TSFREQ_FAULT_INJECT"


def injected(step: str) -> bool:
    """Whether the fault variable names ``step``."""
    return os.environ.get(FAULT_ENV) == step


def kill_at(step: str) -> None:
    """SIGKILL this process at ``step`` (nothing runs after: no cleanup, no atexit)."""
    if injected(step):
        os.kill(os.getpid(), signal.SIGKILL)


def raise_at(step: str) -> None:
    """Raise :class:`InjectedFault` at ``step`` (a crash the caller's cleanup code sees)."""
    if injected(step):
        raise InjectedFault(f"injected fault at {step!r}")
