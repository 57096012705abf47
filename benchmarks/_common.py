"""Shared helpers of the benchmarks: whole-process timing, paired rounds, summaries, result output.

What a user waits for is a whole command, from interpreter start to exit, so the benchmarks
run every measured side as its own process (:func:`run_process`): wall time from spawn to
reap, CPU time and peak memory of the process tree. Sides are compared in *paired rounds*
(:func:`paired_rounds`): every round runs each side once, in an order that rotates from round
to round, and a ratio is the median of the per-round ratios with their range, so load or clock
changes on a shared machine hit both sides alike. Results follow the house convention
(:func:`emit`): a readable table, then one JSON line, also written to ``results/NAME.json``.
"""

from __future__ import annotations

import importlib
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parent.parent
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def peak_rss_mib() -> float:
    """Peak resident set size of this process, MiB.

    Reads VmHWM from /proc: ``ru_maxrss`` survives exec on Linux, so a child started by a
    benchmark would otherwise report its parent's peak when that was higher.
    """
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def median(values: list[float]) -> float:
    return float(statistics.median(values))


def spread(values: Sequence[float], digits: int = 3) -> dict[str, Any]:
    """Median, min and max of repeated measurements (the range is what a reader should trust)."""
    if not values:
        return {"median": None, "min": None, "max": None, "n": 0}
    return {
        "median": round(float(statistics.median(values)), digits),
        "min": round(float(min(values)), digits),
        "max": round(float(max(values)), digits),
        "n": len(values),
    }


def fmt_spread(summary: dict[str, Any], unit: str = "", digits: int = 2) -> str:
    """``median [min-max]`` for a table cell."""
    if not summary.get("n"):
        return "-"
    return f"{summary['median']:.{digits}f}{unit} [{summary['min']:.{digits}f}-{summary['max']:.{digits}f}]"


def machine_label() -> str:
    """What the figures were measured on: ``$TSFREQ_BENCH_MACHINE`` if set, else CPUs, OS and load."""
    label = os.environ.get("TSFREQ_BENCH_MACHINE")
    if label:
        return label
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"{os.cpu_count()}-core {platform.machine()} {platform.system()}, load average {load:.1f} at the end, "
        f"{time.strftime('%Y-%m-%d', time.gmtime())}"
    )


def emit(name: str, figures: dict[str, Any], *, quick: bool = False, machine: str | None = None) -> None:
    """Write benchmarks/results/NAME.json and print the figures as the last line.

    ``machine`` (default :func:`machine_label`) is recorded with the figures. A ``quick`` run
    (a smoke run, too short to quote) goes to ``results/NAME.quick.json`` instead, so it never
    replaces a full run's file.
    """
    record = {"benchmark": name, **figures}
    record.setdefault("machine", machine or machine_label())
    if quick:
        record["quick"] = True
    RESULTS.mkdir(parents=True, exist_ok=True)
    target = RESULTS / (f"{name}.quick.json" if quick else f"{name}.json")
    target.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    print(json.dumps(record, sort_keys=True))


# --------------------------------------------------------------------------- whole processes


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment for measured children: this checkout first on PYTHONPATH (no install needed)."""
    env = dict(os.environ)
    path = env.get("PYTHONPATH", "")
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + path if path else "")
    env.setdefault("MPLBACKEND", "Agg")
    env.update(extra or {})
    return env


def tsfreq_argv(*args: str) -> list[str]:
    """``tsfreq ARGS`` as a user runs it: the console script is ``python -m tsfreq`` plus a stub."""
    return [sys.executable, "-m", "tsfreq", *args]


def python_argv(code: str) -> list[str]:
    return [sys.executable, "-c", code]


@dataclass
class ProcessRun:
    """One whole process: wall seconds from spawn to reap, CPU and peak memory of its tree.

    ``own_peak_rss_mib`` is ``ru_maxrss`` of the process from ``wait4`` (the largest process of
    the tree, exact) or None where it cannot be told from the parent's: Linux carries the
    parent's high-water mark into a child over fork + exec, so a value not above the parent's
    own peak at spawn is not the child's. ``tree_peak_rss_mib`` is the largest sum of RSS over
    the process and all its descendants, polled every ``poll_s`` (shared pages of forked
    workers count in each; a peak shorter than the poll interval can be missed).
    ``peak_rss_mib`` is the larger of the two.
    """

    argv: list[str]
    seconds: float
    cpu_seconds: float
    own_peak_rss_mib: float | None
    tree_peak_rss_mib: float
    returncode: int
    stdout: str
    stderr: str
    max_processes: int = 1
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def peak_rss_mib(self) -> float:
        return max(self.own_peak_rss_mib or 0.0, self.tree_peak_rss_mib)

    def last_json(self) -> dict[str, Any]:
        """The JSON object on the last line of stdout (how measured children report)."""
        lines = [line for line in self.stdout.strip().splitlines() if line.strip()]
        if not lines:
            raise RuntimeError(f"{' '.join(self.argv)}: no output")
        value: dict[str, Any] = json.loads(lines[-1])
        return value

    def record(self) -> dict[str, Any]:
        return {
            "process_seconds": round(self.seconds, 3),
            "cpu_seconds": round(self.cpu_seconds, 3),
            "peak_rss_mib": round(self.peak_rss_mib, 1),
            "own_peak_rss_mib": None if self.own_peak_rss_mib is None else round(self.own_peak_rss_mib, 1),
            "tree_peak_rss_mib": round(self.tree_peak_rss_mib, 1),
            "max_processes": self.max_processes,
            **self.extra,
        }


def _children(pid: int) -> list[int]:
    found: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return found
    for task in tasks:
        try:
            with open(f"/proc/{pid}/task/{task}/children") as handle:
                found.extend(int(c) for c in handle.read().split())
        except OSError:
            continue
    return found


def _tree_rss_bytes(root: int) -> tuple[int, int]:
    """(sum of RSS bytes, number of processes) over ``root`` and its descendants, now."""
    total, count, stack = 0, 0, [root]
    while stack:
        pid = stack.pop()
        try:
            with open(f"/proc/{pid}/statm") as handle:
                total += int(handle.read().split()[1]) * _PAGE
            count += 1
        except (OSError, IndexError, ValueError):
            continue
        stack.extend(_children(pid))
    return total, count


def run_process(
    argv: Sequence[str],
    *,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
    poll_s: float = 0.05,
    check: bool = True,
    timeout_s: float | None = None,
) -> ProcessRun:
    """Run ``argv`` to completion and measure it as a whole (see :class:`ProcessRun`).

    stdout and stderr go to temporary files (no pipe can fill up and stall the child); the
    process is reaped with ``wait4`` so that its rusage is its own and its children's.
    """
    parent_peak = peak_rss_mib()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        process = subprocess.Popen(list(argv), stdout=out, stderr=err, env=env or child_env(), cwd=cwd)
        peaks = {"rss": 0, "processes": 1}
        done = threading.Event()

        def poll() -> None:  # beside the blocking wait, so the exit time is exact
            while not done.wait(poll_s):
                rss, count = _tree_rss_bytes(process.pid)
                peaks["rss"], peaks["processes"] = max(peaks["rss"], rss), max(peaks["processes"], count)

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        timer = threading.Timer(timeout_s, process.kill) if timeout_s is not None else None
        if timer is not None:
            timer.start()
        try:
            _, status, usage = os.wait4(process.pid, 0)
            seconds = time.perf_counter() - start
        finally:
            done.set()
            if timer is not None:
                timer.cancel()
        poller.join()
        tree_peak, most = peaks["rss"], peaks["processes"]
        process.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read().decode(errors="replace"), err.read().decode(errors="replace")
    own = usage.ru_maxrss / 1024  # Linux reports KiB
    run = ProcessRun(
        argv=list(argv),
        seconds=seconds,
        cpu_seconds=usage.ru_utime + usage.ru_stime,
        own_peak_rss_mib=own if own > parent_peak else None,
        tree_peak_rss_mib=tree_peak / 2**20,
        returncode=process.returncode,
        stdout=stdout,
        stderr=stderr,
        max_processes=most,
    )
    if check and run.returncode != 0:
        raise RuntimeError(
            f"{' '.join(map(str, argv))} exited with {run.returncode}:\n{stderr[-4000:]}"
        )
    return run


def paired_rounds(
    sides: dict[str, Callable[[], dict[str, Any]]],
    rounds: int,
    log: Callable[[str], None] | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """Run every side once per round, the order rotating by one each round; records per side.

    Each side returns a flat dict of figures (e.g. :meth:`ProcessRun.record` plus its own).
    """
    names = list(sides)
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
    for number in range(rounds):
        order = names[number % len(names):] + names[: number % len(names)]
        for name in order:
            figures = sides[name]()
            results[name].append(figures)
            if log is not None:
                seconds = figures.get("process_seconds", figures.get("seconds"))
                log(f"round {number + 1}/{rounds} {name}: {seconds:.2f} s" if seconds is not None
                    else f"round {number + 1}/{rounds} {name}")
    return results


def paired_ratios(
    numerator: list[dict[str, Any]], denominator: list[dict[str, Any]], key: str
) -> dict[str, Any]:
    """Per-round ``numerator[key] / denominator[key]``, summarised (median and range)."""
    ratios = [n[key] / d[key] for n, d in zip(numerator, denominator, strict=True) if d[key]]
    summary = spread(ratios)
    summary["per_round"] = [round(r, 3) for r in ratios]
    return summary


def field_spread(records: list[dict[str, Any]], key: str, digits: int = 3) -> dict[str, Any]:
    return spread([r[key] for r in records if r.get(key) is not None], digits)


def log_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- in-process breakdowns


class CallTimer:
    """Wall seconds spent inside named library functions, by wrapping them where they are looked up.

    ``wrap("tsfreq.timeline", "write_parquet", "timeline write")`` replaces the module attribute
    for the duration of the ``with`` block, so calls from inside the library are timed without a
    library hook. Calls from several threads add up (a label can exceed the wall time when the
    function runs beside others); a function that is not there (renamed by a later change) is
    listed in ``missing`` and its label left out, never guessed.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.missing: list[str] = []
        self._targets: list[tuple[str, str, str]] = []
        self._lock = threading.Lock()

    def wrap(self, module: str, attr: str, label: str) -> CallTimer:
        """Time ``module.attr`` (``attr`` may be ``Class.method``) under ``label``."""
        self._targets.append((module, attr, label))
        return self

    @contextmanager
    def active(self) -> Iterator[CallTimer]:
        restore: list[tuple[Any, str, Any]] = []
        try:
            for module_name, attr, label in self._targets:
                try:
                    module = importlib.import_module(module_name)
                except ImportError:
                    self.missing.append(f"{module_name}.{attr}")
                    continue
                owner: Any = module
                *path, name = attr.split(".")  # "Class.method" wraps a method on its class
                for part in path:
                    owner = getattr(owner, part, None)
                original = getattr(owner, name, None) if owner is not None else None
                if original is None or not callable(original):
                    self.missing.append(f"{module_name}.{attr}")
                    continue
                setattr(owner, name, self._timed(original, label))
                restore.append((owner, name, original))
            yield self
        finally:
            for module, attr, original in reversed(restore):
                setattr(module, attr, original)

    def _timed(self, function: Callable[..., Any], label: str) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                with self._lock:
                    self.seconds[label] += elapsed
                    self.calls[label] += 1

        return timed

    def record(self) -> dict[str, Any]:
        """Seconds and calls per label, in the order the labels were wrapped.

        ``uncalled_hooks`` names the functions that were wrapped but never called: a function
        the library still defines but no longer calls (or calls through another name, such as
        a module that imported it by name) times nothing, which would otherwise pass unseen.
        """
        order = [label for _, _, label in self._targets if label in self.seconds]
        missing = set(self.missing)
        return {
            "seconds": {label: round(self.seconds[label], 3) for label in order},
            "calls": {label: self.calls[label] for label in order},
            "missing_hooks": self.missing,
            "uncalled_hooks": [f"{module}.{attr}" for module, attr, label in self._targets
                               if label not in self.calls and f"{module}.{attr}" not in missing],
        }
