"""Where independent pieces of work run: inline in this process, or as Ray tasks on a cluster.

Owns the executor seam of ``index`` (one task per WOD-E2E shard) and ``build-manifest``
(one task per whole-scene chunk). An :class:`Executor` maps a module-level function over
argument tuples and yields the results **in submission order**, so the caller writes them
exactly as the inline loop would: the files, their bytes and content hashes do not depend
on the executor, and nothing about the executor is recorded in any output.

* ``local`` (default) runs each call inline, lazily: a generator result is consumed by
  the caller before the next item is started, so memory is what it always was.
* ``ray`` submits each call as a Ray task, keeping at most :data:`IN_FLIGHT_PER_CPU` x the
  cluster's CPUs in flight (the input iterator is pulled only as results are taken, so a
  dataset of any size never sits in the object store whole). Arrow tables travel as Arrow
  IPC streams: a pickled table *slice* would carry its whole parent buffer.

Failures: Ray retries a task lost to a system failure (a worker or node died) up to
:data:`MAX_RETRIES` times, and one that raised ``OSError`` (a transient read failure) as
often; a tsfreq error (bad input) is never retried. A task that still fails re-raises the
task's own exception here, type and message intact (not a ``RayTaskError`` traceback), so
the CLI prints the same line and exit code as for an inline failure, and the build's
staging/publish machinery publishes nothing. Outstanding tasks are cancelled.

Which executor is in use is a context (:func:`open_executor`, :func:`current_executor`),
like the indexing progress hook, so adapters reach it without a new recorded option.
Ray is imported only inside :class:`RayExecutor` (the optional ``scale`` extra).
"""

from __future__ import annotations

import inspect
import logging
import os
import socket
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from tsfreq.errors import ExecutorError, InputError, OptionError, TsfreqError

EXECUTORS = ("local", "ray")
"""Accepted values of ``--executor``."""
MAX_RETRIES = 3
"""Ray retries of a task lost to a system failure, or one that raised OSError."""
IN_FLIGHT_PER_CPU = 2
"""Tasks kept in flight per cluster CPU: enough to hide the round trip, few enough to bound memory."""
FAULT_TASK_ENV = "TSFREQ_FAULT_TASK"
"""Fault tests only: ``<kind>:<n>`` makes task ``n`` (0-based) of that kind (``chunk``, ``shard``)
raise an InputError on every attempt; ``<kind>:<n>:oserror`` raises OSError instead (retried),
on every attempt, or only until the file named in :data:`FAULT_MARK_ENV` exists when that is set
(the first attempt creates it), so the retry path is exercised. Both variables are read in the
driver and shipped with the task, so Ray workers started before they were set still see them."""
FAULT_MARK_ENV = "TSFREQ_FAULT_MARK"
"""The marker file of an ``oserror`` fault that fails once (on a filesystem every worker sees)."""

Fault = tuple[str, str | None] | None
"""A fault setting as read in the driver: (TSFREQ_FAULT_TASK, TSFREQ_FAULT_MARK), or None."""


def fault_setting() -> Fault:
    """The driver's fault-injection variables (None when no fault is asked for: the normal case)."""
    task = os.environ.get(FAULT_TASK_ENV)
    return (task, os.environ.get(FAULT_MARK_ENV) or None) if task else None


@dataclass(frozen=True)
class ExecutorSpec:
    """Which executor to use: ``kind`` local or ray; ``cpus`` sizes a Ray started here.

    ``cpus`` applies only when this process starts Ray (``RAY_ADDRESS`` unset, Ray not
    already initialised); None uses what the machine has.
    """

    kind: str = "local"
    cpus: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise OptionError(f"--executor: {self.kind!r} is not one of {', '.join(EXECUTORS)}")
        if self.cpus is not None:
            if isinstance(self.cpus, bool) or not isinstance(self.cpus, int) or self.cpus < 1:
                raise OptionError(f"--ray-cpus: {self.cpus!r} must be a whole number of at least 1")
            if self.kind != "ray":
                raise OptionError("--ray-cpus applies to --executor ray only")


# --------------------------------------------------------------------------- task body


def fault_task(kind: str, number: int, fault: Fault) -> None:
    """Raise the fault ``fault`` (see :data:`FAULT_TASK_ENV`) names for task ``number`` of ``kind``."""
    if fault is None:
        return
    setting, mark = fault
    parts = setting.split(":")
    if len(parts) < 2 or parts[0] != kind or parts[1] != str(number):
        return
    if parts[2:] == ["oserror"]:
        if mark is not None:
            if Path(mark).exists():
                return
            Path(mark).write_text("failed once\n")
        raise OSError(f"injected OSError in {kind} task {number} ({FAULT_TASK_ENV}={setting})")
    raise InputError(f"injected fault in {kind} task {number} ({FAULT_TASK_ENV}={setting})")


@dataclass(frozen=True)
class _ArrowIPC:
    """An Arrow table as an IPC stream: only the rows it holds, not a slice's parent buffers."""

    data: bytes

    @classmethod
    def of(cls, table: pa.Table) -> _ArrowIPC:
        sink = pa.BufferOutputStream()
        with pa.ipc.new_stream(sink, table.schema) as writer:
            writer.write_table(table)
        return cls(sink.getvalue().to_pybytes())

    def table(self) -> pa.Table:
        return pa.ipc.open_stream(pa.py_buffer(self.data)).read_all()


def _pack(value: Any) -> Any:
    """Arrow tables (also inside tuples, lists and dict values) as IPC streams, for shipping."""
    if isinstance(value, pa.Table):
        return _ArrowIPC.of(value)
    if isinstance(value, tuple):
        return tuple(_pack(v) for v in value)
    if isinstance(value, list):
        return [_pack(v) for v in value]
    if isinstance(value, dict):
        return {k: _pack(v) for k, v in value.items()}
    return value


def _unpack(value: Any) -> Any:
    if isinstance(value, _ArrowIPC):
        return value.table()
    if isinstance(value, tuple):
        return tuple(_unpack(v) for v in value)
    if isinstance(value, list):
        return [_unpack(v) for v in value]
    if isinstance(value, dict):
        return {k: _unpack(v) for k, v in value.items()}
    return value


def _remote_body(fn: Callable[..., Any], kind: str, number: int, fault: Fault, *args: Any) -> Any:
    """What a Ray task runs: the fault hook, ``fn`` on the unpacked arguments, a packed result."""
    fault_task(kind, number, fault)
    result = fn(*(_unpack(a) for a in args))
    if inspect.isgenerator(result):
        result = list(result)
    return _pack(result)


def _hello() -> str:
    """A Ray worker's tsfreq version (checked against the driver's on connect; an empty round trip)."""
    from tsfreq import __version__

    return __version__


# --------------------------------------------------------------------------- executors


class Executor:
    """The local executor: every call inline, in order, lazily (see the module docstring)."""

    name = "local"
    distributed = False

    def put(self, value: Any) -> Any:
        """A handle to ``value`` that tasks take as an argument (shipped once, however many use it)."""
        return value

    def map_ordered(self, fn: Callable[..., Any], items: Iterable[tuple[Any, ...]], kind: str) -> Iterator[Any]:
        """``fn(*item)`` for each item, results in item order; ``kind`` names the tasks (faults, errors).

        ``fn`` must be a module-level function (Ray workers import it by name). A generator
        result is handed over as is here (the caller consumes it before the next item) and
        as a list from a remote task.
        """
        fault = fault_setting()
        for number, args in enumerate(items):
            fault_task(kind, number, fault)
            yield fn(*args)

    @property
    def cpus(self) -> int:
        return 1


class RayExecutor(Executor):
    """Ray tasks on the cluster at ``RAY_ADDRESS``, else on a local Ray started on first use.

    Ray is imported when the executor is made (a missing ``scale`` extra fails before any
    work) and connected on the first task, so ``--executor ray`` costs nothing for the
    adapters that index in-process. A Ray this executor started is shut down on close; one
    already initialised in this process (a test's, a notebook's) is used and left running.
    """

    name = "ray"
    distributed = True

    def __init__(self, spec: ExecutorSpec) -> None:
        import ray  # the scale extra; ModuleNotFoundError names it for the CLI's one-line advice

        self._ray = ray
        self._spec = spec
        self._started = False
        self._connected = False
        self._cpus = 1
        self._task: Any = None

    def _connect(self) -> None:
        if self._connected:
            return
        ray = self._ray
        address = os.environ.get("RAY_ADDRESS") or None
        if not ray.is_initialized():
            if address is not None and self._spec.cpus is not None:
                raise OptionError(f"--ray-cpus sizes a Ray started here; RAY_ADDRESS={address} names a running "
                                  "cluster, whose size applies (unset one of them)")
            if address is not None:
                _check_reachable(address)
            settings: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
            if address is None:  # sizing a Ray of our own; a running cluster refuses these
                settings.update(num_cpus=self._spec.cpus, include_dashboard=False)
            try:
                ray.init(address=address, **settings)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = f"the Ray cluster at RAY_ADDRESS={address}" if address else "a local Ray"
                raise ExecutorError(f"--executor ray: could not start or reach {where}: {exc}") from None
            self._started = True
        self._connected = True
        self._cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._task = ray.remote(max_retries=MAX_RETRIES, retry_exceptions=[OSError])(_remote_body)
        from tsfreq import __version__

        try:
            remote = self._get(ray.remote(max_retries=MAX_RETRIES)(_hello).remote(), "hello", 0)
        except ExecutorError as exc:
            raise ExecutorError(f"{exc} (is tsfreq, with its 'scale' extra, installed on every Ray node?)") from None
        if remote != __version__:
            raise ExecutorError(f"--executor ray: the Ray workers import tsfreq {remote}, this driver is {__version__}; "
                                "install the same tsfreq on every node")

    @property
    def cpus(self) -> int:
        self._connect()
        return self._cpus

    def put(self, value: Any) -> Any:
        self._connect()
        return self._ray.put(_pack(value))

    def map_ordered(self, fn: Callable[..., Any], items: Iterable[tuple[Any, ...]], kind: str) -> Iterator[Any]:
        self._connect()
        fault = fault_setting()
        window = IN_FLIGHT_PER_CPU * self._cpus
        pending: deque[tuple[int, Any]] = deque()
        try:
            for number, args in enumerate(items):
                shipped = [a if isinstance(a, self._ray.ObjectRef) else _pack(a) for a in args]
                pending.append((number, self._task.remote(fn, kind, number, fault, *shipped)))
                if len(pending) >= window:
                    number_done, ref = pending.popleft()
                    yield _unpack(self._get(ref, kind, number_done))
            while pending:
                number_done, ref = pending.popleft()
                yield _unpack(self._get(ref, kind, number_done))
        finally:
            for _, ref in pending:  # a failure or an abandoned iteration: stop the rest
                self._ray.cancel(ref, force=False)

    def _get(self, ref: Any, kind: str, number: int) -> Any:
        """One task's result, or the task's own exception (see the module docstring)."""
        exceptions = self._ray.exceptions
        try:
            return self._ray.get(ref)
        except exceptions.RayTaskError as exc:
            cause = exc.cause
            if isinstance(cause, TsfreqError):
                raise cause from None
            if isinstance(cause, BaseException) and not isinstance(cause, exceptions.RayError):
                raise cause from exc  # a bug or an OSError after its retries: keep the remote traceback
            raise ExecutorError(f"{kind} task {number} failed on Ray: {_first_line(cause)}") from None
        except exceptions.RayError as exc:  # a worker or node lost more often than MAX_RETRIES
            raise ExecutorError(f"{kind} task {number} failed on Ray after {MAX_RETRIES} retries: "
                                f"{type(exc).__name__}: {_first_line(exc)}") from None

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = self._connected = False


CONNECT_TIMEOUT_S = 10.0
"""How long a ``host:port`` RAY_ADDRESS may take to accept a TCP connection (Ray itself retries for minutes)."""


def _check_reachable(address: str) -> None:
    """Fail fast when a ``host:port`` RAY_ADDRESS accepts no connection (other forms go to Ray as given)."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in address or not host:
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ExecutorError(f"--executor ray: RAY_ADDRESS={address}: no Ray cluster answers there ({exc}); "
                            "start one (`ray start --head`) or unset RAY_ADDRESS to start a local Ray") from None


def _first_line(exc: Any) -> str:
    """A Ray error's first line (its message; the rest is a traceback)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


_CURRENT: ContextVar[Executor | None] = ContextVar("tsfreq_executor", default=None)


def current_executor() -> Executor:
    """The executor of the innermost :func:`open_executor` block; the local one outside any."""
    return _CURRENT.get() or Executor()


@contextmanager
def open_executor(spec: ExecutorSpec | None = None) -> Iterator[Executor]:
    """Make ``spec``'s executor current while the block runs (and close a Ray it started).

    Inside an open Ray executor, asking for Ray again reuses it (a build's index step and
    its chunks share one connection).
    """
    spec = spec or ExecutorSpec()
    outer = _CURRENT.get()
    if spec.kind == "ray" and isinstance(outer, RayExecutor):
        yield outer
        return
    executor: Executor = RayExecutor(spec) if spec.kind == "ray" else Executor()
    token = _CURRENT.set(executor)
    try:
        yield executor
    finally:
        _CURRENT.reset(token)
        if isinstance(executor, RayExecutor):
            executor.close()


# --------------------------------------------------------------------------- local worker processes

WORKERS_ENV = "TSFREQ_BUILD_WORKERS"
"""Environment variable: worker processes of a local build (0 or 1: the build runs in this process)."""
MAX_LOCAL_WORKERS = 8
"""Most worker processes :func:`local_workers` chooses by itself (each holds a chunk of every partition it writes)."""


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def local_workers(units: int) -> int:
    """Worker processes for ``units`` independent pieces: ``$TSFREQ_BUILD_WORKERS``, else the CPUs (at most 8).

    Never more than ``units``; 1 means "run in this process". A value that is not a whole
    number >= 0 is an :class:`OptionError`.
    """
    value = os.environ.get(WORKERS_ENV, "").strip()
    if value:
        try:
            workers = int(value)
        except ValueError:
            workers = -1
        if workers < 0:
            raise OptionError(f"${WORKERS_ENV}={value!r}: expected a whole number >= 0 (0 or 1: no worker processes)")
    else:
        workers = min(available_cpus(), MAX_LOCAL_WORKERS)
    return max(1, min(workers, units))


def _hide_pandas_from_pyarrow() -> None:
    """Run pyarrow's one-time pandas check with pandas hidden (as the console script does for itself).

    A worker of a console-script command would otherwise import pandas (0.25-0.4 s) the
    first time it builds an array from NumPy; the parent asks for this only when it has
    not imported pandas itself, so a library user's process tree is left as it was.
    """
    import importlib.abc
    import sys

    if "pandas" in sys.modules:
        return

    class HidePandas(importlib.abc.MetaPathFinder):
        def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
            if name == "pandas" or name.startswith("pandas."):
                raise ModuleNotFoundError("hidden while pyarrow checks for it", name=name)

    finder = HidePandas()
    sys.meta_path.insert(0, finder)
    try:
        pa.array([0])
    finally:
        sys.meta_path.remove(finder)


def _worker_main(result_fd: int, hide_pandas: bool) -> None:
    """A worker process's loop: pickled ``(fn, args)`` on stdin, ``(ok, value)`` pickled to ``result_fd``.

    Runs until stdin closes. An exception is sent back as itself when it pickles (tsfreq's
    errors do), else as an :class:`ExecutorError` carrying the worker's traceback.
    """
    import pickle
    import sys
    import traceback

    if hide_pandas:
        _hide_pandas_from_pyarrow()
    inbox = sys.stdin.buffer
    with os.fdopen(result_fd, "wb") as outbox:
        while True:
            try:
                fn, args = pickle.load(inbox)
            except EOFError:
                return
            try:
                reply: tuple[bool, Any] = (True, fn(*args))
            except BaseException as exc:  # handed to the parent, which raises it
                text = traceback.format_exc()
                try:
                    pickle.dumps(exc)
                    reply = (False, (exc, text))
                except Exception:
                    reply = (False, (ExecutorError(f"build worker failed: {type(exc).__name__}: {exc}"), text))
            pickle.dump(reply, outbox, protocol=pickle.HIGHEST_PROTOCOL)
            outbox.flush()


class WorkerProcesses:
    """Persistent worker processes (fresh interpreters) that run module-level functions for this one.

    Started at once, so their imports overlap whatever the caller does next; each takes one
    task at a time (:meth:`map_unordered`). Fresh interpreters, not forks: a fork would copy
    a parent that may already hold a whole index, and Polars' and pyarrow's thread pools do
    not survive a fork. A worker's stdout goes to this process's stderr, so a command's
    ``--json`` output stays clean. :meth:`close` ends them (a context manager does it).
    """

    def __init__(self, workers: int) -> None:
        import subprocess
        import sys

        hide = "pandas" not in sys.modules
        self._processes: list[tuple[Any, Any]] = []
        try:
            stdout: Any = sys.stderr.fileno()
        except (AttributeError, OSError, ValueError):  # a captured stderr (tests): inherit
            stdout = None
        try:
            for _ in range(workers):
                read_fd, write_fd = os.pipe()
                code = f"from tsfreq.executors import _worker_main; _worker_main({write_fd}, {hide})"
                try:
                    process = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=stdout,
                                               pass_fds=(write_fd,))
                finally:
                    os.close(write_fd)
                self._processes.append((process, os.fdopen(read_fd, "rb")))
        except BaseException:
            self.close(kill=True)
            raise

    @property
    def workers(self) -> int:
        return len(self._processes)

    def map_unordered(self, fn: Callable[..., Any], items: list[tuple[Any, ...]]) -> Iterator[tuple[int, Any]]:
        """``(position, fn(*item))`` for every item, as the workers finish them.

        The first failure stops handing out items; the items already running finish, then
        the failure is raised here as the worker raised it (a worker that died is an
        :class:`ExecutorError` naming its exit status).
        """
        import pickle
        import queue
        import threading

        todo = deque(enumerate(items))
        lock = threading.Lock()
        done: queue.Queue[tuple[int, bool, Any]] = queue.Queue()
        stop = threading.Event()

        def serve(process: Any, results: Any) -> None:
            while not stop.is_set():
                with lock:
                    if not todo:
                        return
                    number, args = todo.popleft()
                try:
                    pickle.dump((fn, args), process.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                    process.stdin.flush()
                    ok, value = pickle.load(results)
                except (EOFError, OSError, pickle.UnpicklingError):
                    code = process.wait()
                    ok, value = False, (ExecutorError(f"a build worker process exited with status {code} "
                                                      f"(task {number}); nothing was published"), "")
                if not ok:
                    stop.set()
                done.put((number, ok, value))

        threads = [threading.Thread(target=serve, args=pair, daemon=True) for pair in self._processes]
        for thread in threads:
            thread.start()
        failure: tuple[BaseException, str] | None = None
        try:
            for _ in range(len(items)):
                while True:
                    try:
                        number, ok, value = done.get(timeout=0.5)
                        break
                    except queue.Empty:
                        if not any(t.is_alive() for t in threads) and done.empty():
                            number, ok, value = -1, False, None
                            break
                if number < 0:
                    break  # every worker stopped (a failure was reported first)
                if ok:
                    yield number, value
                elif failure is None:
                    failure = value
                    stop.set()
        finally:
            stop.set()
            for thread in threads:
                thread.join()
        while not done.empty():
            number, ok, value = done.get()
            if not ok and failure is None:
                failure = value
        if failure is not None:
            exc, text = failure
            if text and not isinstance(exc, TsfreqError):
                exc.add_note(f"in a build worker process:\n{text}")
            raise exc

    def close(self, kill: bool = False) -> None:
        """End the workers: close their input and wait, or kill them (``kill``, or one that does not end in 30 s)."""
        import subprocess

        for process, _ in self._processes:
            try:
                if kill:
                    process.kill()
                elif process.stdin is not None:
                    process.stdin.close()
            except OSError:
                pass
        for process, results in self._processes:
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            results.close()
            if process.stdin is not None and not process.stdin.closed:
                with suppress(OSError):
                    process.stdin.close()
        self._processes = []

    def __enter__(self) -> WorkerProcesses:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close(kill=exc[0] is not None)
