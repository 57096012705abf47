"""Start-up latency of whole commands: ``tsfreq --version``, ``--help`` and ``query OUT "select 1"``.

Each is a whole process as a user runs it (``python -m tsfreq ...``, the console script's
path), from spawn to reap, paired in every round with ``python -c pass`` (the interpreter's
own start-up, the floor) and, with ``--baseline DIR``, with the same command run from another
checkout's ``tsfreq`` package (``DIR`` on PYTHONPATH; e.g. ``git archive <commit> tsfreq | tar
-x -C DIR``), so that a change is judged against its base on the same machine at the same time.
The order of the sides rotates every round. Figures: the median over rounds of the wall
seconds, of the excess over ``python -c pass`` in the same round, and of the ratio to the
baseline in the same round.

Targets (issue 29; for the idle 2-core machine): ``--help`` and ``--version`` at most
0.15 s, ``query`` at most 0.35 s. On a machine shared with other work the seconds are
loaded (``machine`` records the load average) and only the paired figures are to be read.

The query runs against a manifest folder built here from the bundled PAVE sample (2 and
10 Hz), once, before the rounds.

Run: ``python benchmarks/bench_latency.py [--rounds N] [--baseline DIR]`` (``--quick``: 3 rounds).
Last line: one JSON object, also written to benchmarks/results/latency.json.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, child_env, emit, log_stderr, python_argv, run_process, tsfreq_argv

TARGETS_S = {"version": 0.15, "help": 0.15, "query": 0.35}


def _env(checkout: Path) -> dict[str, str]:
    env = child_env()
    env["PYTHONPATH"] = str(checkout) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("PYTHONUNBUFFERED", None)
    return env


def commands(out: Path) -> dict[str, list[str]]:
    return {"version": tsfreq_argv("--version"), "help": tsfreq_argv("--help"),
            "query": tsfreq_argv("query", str(out), "select 1")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=None, help="paired rounds (default 9; --quick 3)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="a folder holding another tsfreq package to pair each command with")
    args = parser.parse_args()
    rounds = args.rounds or (3 if args.quick else 9)
    with tempfile.TemporaryDirectory(prefix="tsfreq-latency-") as tmp:
        out = Path(tmp) / "out"
        run_process(tsfreq_argv("build-manifest", "--dataset", "pave", "--hz", "2,10", "--out", str(out), "-q"),
                    env=_env(REPO), cwd=Path(tmp))
        sides: dict[str, tuple[list[str], dict[str, str]]] = {"pass": (python_argv("pass"), _env(REPO))}
        for name, argv in commands(out).items():
            sides[name] = (argv, _env(REPO))
            if args.baseline is not None:
                sides[f"{name}@baseline"] = (argv, _env(args.baseline.resolve()))
        for argv, env in sides.values():  # warm the page cache and the bytecode caches, untimed
            run_process(argv, env=env, cwd=Path(tmp))
        seconds: dict[str, list[float]] = {name: [] for name in sides}
        names = list(sides)
        for number in range(rounds):
            order = names[number % len(names):] + names[: number % len(names)]
            for name in order:
                argv, env = sides[name]
                seconds[name].append(run_process(argv, env=env, cwd=Path(tmp)).seconds)
            log_stderr(f"round {number + 1}/{rounds}: " + ", ".join(f"{n} {seconds[n][-1]:.3f}" for n in names))

    def summary(values: list[float]) -> dict[str, Any]:
        quartiles = statistics.quantiles(values, n=4) if len(values) > 1 else [values[0]] * 3
        return {"median": round(statistics.median(values), 4), "iqr": [round(quartiles[0], 4), round(quartiles[2], 4)]}

    figures: dict[str, Any] = {"rounds": rounds, "cpu_count": os.cpu_count(), "targets_s": TARGETS_S,
                               "python_pass_s": summary(seconds["pass"]), "commands": {}}
    print(f"{'command':<10}{'median s':>10}{'over pass s':>13}{'target s':>10}"
          + (f"{'baseline s':>12}{'/ baseline':>12}" if args.baseline else ""))
    for name in commands(Path()):
        row: dict[str, Any] = {
            "seconds": summary(seconds[name]),
            "over_pass_s": summary([c - p for c, p in zip(seconds[name], seconds["pass"], strict=True)]),
            "target_s": TARGETS_S[name],
            "meets_target": statistics.median(seconds[name]) <= TARGETS_S[name],
        }
        line = (f"{name:<10}{row['seconds']['median']:>10.3f}{row['over_pass_s']['median']:>13.3f}"
                f"{TARGETS_S[name]:>10.2f}")
        if args.baseline is not None:
            base = seconds[f"{name}@baseline"]
            row["baseline_seconds"] = summary(base)
            row["ratio_to_baseline"] = summary([c / b for c, b in zip(seconds[name], base, strict=True)])
            row["baseline_over_pass_s"] = summary([b - p for b, p in zip(base, seconds["pass"], strict=True)])
            line += f"{row['baseline_seconds']['median']:>12.3f}{row['ratio_to_baseline']['median']:>12.2f}"
        figures["commands"][name] = row
        print(line)
    print(f"python -c pass: {figures['python_pass_s']['median']:.3f} s (median of {rounds})")
    figures["baseline"] = str(args.baseline) if args.baseline else None
    emit("latency", figures, quick=args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
