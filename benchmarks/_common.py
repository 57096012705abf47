"""Shared helpers of the benchmarks: result output in the house convention."""

from __future__ import annotations

import json
import resource
import statistics
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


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


def emit(name: str, figures: dict[str, Any]) -> None:
    """Write benchmarks/results/NAME.json and print the figures as the last line."""
    record = {"benchmark": name, **figures}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    print(json.dumps(record, sort_keys=True))
