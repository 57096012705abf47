"""The racing search against the full sweep: does its answer lie in the full sweep's set, and at what share
of the full sweep's optimizer updates?

For each case (a sweep config): the full sweep runs (or is resumed: finished runs are
skipped), ``tsfreq report``'s paired evidence gives the full sweep's *set* per model (the
frequencies not detectably different from its best), then the racing search runs on the
same results file (its rung runs are new rows; a full-budget rung would reuse the sweep's).
Per model: ``update_share`` = the search's optimizer updates / the full sweep's (exact
counts), ``answer_in_full_set``, the answer and the search's own set.

    python benchmarks/bench_search.py [--config configs/quick.toml] [--quick]

Cases: ``configs/quick.toml`` (3 models x 3 frequencies x 2 seeds on the bundled PAVE
sample, 5 epochs). The toy study's full configuration is another helper's change and not
on this branch: that case is left. ``--quick`` (a smoke run: one model, the rungs at 10%
and 20%) writes ``results/search.quick.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import polars as pl

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import REPO, emit

from tsfreq.training.harness.config import load_config
from tsfreq.training.harness.report import write_report
from tsfreq.training.harness.search import SearchOptions, run_search
from tsfreq.training.harness.sweep import run_sweep


def case(config_path: Path, options: SearchOptions, quick: bool) -> list[dict[str, object]]:
    config = load_config(config_path)
    if quick:
        config = replace(config, models=config.models[:1])
    tick = time.perf_counter()
    run_sweep(config, show_progress=False)
    sweep_s = time.perf_counter() - tick
    report = write_report(config.results, config.results.parent / "report", plots=False)
    best = pl.read_csv(report.best_csv, schema_overrides={"best_set": pl.String, "hz_label": pl.String})
    tick = time.perf_counter()
    result = run_search(config, options, show_progress=False)
    search_s = time.perf_counter() - tick
    out = []
    for g in result.groups:
        row = best.filter((pl.col("dataset") == g.dataset) & (pl.col("model") == g.model)
                          & (pl.col("schedule") == "epochs")).row(0, named=True)
        full_set = [float(h) for h in str(row["best_set"]).split()]
        out.append({"name": f"{config_path.name} · {g.dataset} · {g.model}", "update_share": round(g.update_share, 4),
                    "updates": g.updates, "full_updates": g.full_updates, "answer_in_full_set": g.answer in full_set,
                    "answer": g.answer, "set": g.answer_set, "full_best": row["best_hz"], "full_set": full_set,
                    "full_tie_rule": row["tie_rule"], "rungs": g.rungs_run, "stopped": g.stopped,
                    "warm_starts": g.warm_starts, "search_wall_s": round(search_s, 1),
                    "sweep_wall_s_this_call": round(sweep_s, 1)})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--config", default=str(REPO / "configs" / "quick.toml"))
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    options = SearchOptions(fractions=(0.1, 0.2), seeds=(1, 2)) if args.quick else SearchOptions()
    cases = case(Path(args.config), options, args.quick)
    for c in cases:
        print(f"{c['name']}: answer {c['answer']} (set {c['set']}), full sweep best {c['full_best']} "
              f"(set {c['full_set']}), in set: {c['answer_in_full_set']}, updates {c['updates']:,} of "
              f"{c['full_updates']:,} ({c['update_share']:.1%})")
    total = sum(int(c["updates"]) for c in cases)  # type: ignore[call-overload]
    full = sum(int(c["full_updates"]) for c in cases)  # type: ignore[call-overload]
    emit("search", {"cases": cases, "options": {"fractions": list(options.fractions), "seeds": list(options.seeds),
                                                "confidence": options.confidence, "protocol": options.protocol,
                                                "warm_start": options.warm_start},
                    "update_share_total": round(total / full, 4),
                    "left": "the toy study's full configuration (helper toy's change, not on this branch)"},
         quick=args.quick)


if __name__ == "__main__":
    main()
