"""``tsfreq report RESULTS --to DIR``: the study's tables and frequency-response curves from a results file.

For each (dataset, model, schedule) the table lists every training frequency with the
number of seeds, ADE and FDE at each horizon as mean ± std over seeds (sample std,
ddof = 1; "–" with a single seed) and min-over-modes where the model gave modes, in their
own columns. The best frequency is the one with the lowest mean of the *primary*
metric (ADE at 3 s, the study's main comparison, unless ``metric`` is given) and is
marked in the table, in ``best.csv`` and on the curve.

Outputs in DIR: ``report.md``, ``summary.csv`` (one row per group and frequency, the
numbers the Markdown shows, unrounded), ``best.csv`` (the best frequency per group) and
one ``freq_<dataset>_<model>[_<schedule>].png`` per group.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import polars as pl

from tsfreq.errors import InputError, OptionError
from tsfreq.io import atomic_write_bytes
from tsfreq.training.harness import METRIC_COLUMNS, SCHEDULE_EPOCHS

GROUP = ("dataset", "model", "schedule")


@dataclass
class ReportFiles:
    markdown: Path
    summary_csv: Path
    best_csv: Path
    plots: list[Path]


def load_results(path: Path) -> pl.DataFrame:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no results file")
    frame = pl.read_parquet(path)
    missing = [c for c in (*GROUP, "hz", "seed") if c not in frame.columns]
    if missing:
        raise InputError(f"{path}: not a tsfreq results file (missing columns {', '.join(missing)})")
    return frame


def _present_metrics(frame: pl.DataFrame) -> list[str]:
    return [c for c in METRIC_COLUMNS if c in frame.columns and frame[c].null_count() < frame.height]


def summarise(frame: pl.DataFrame) -> pl.DataFrame:
    """Mean, std and count over seeds per (dataset, model, schedule, hz), for every metric present."""
    metrics = _present_metrics(frame)
    aggs: list[pl.Expr] = [pl.col("seed").n_unique().alias("seeds"), pl.col("hz_label").first().alias("hz_label"),
                           pl.col("steps").mean().alias("steps_mean"), pl.col("params").first().alias("params")]
    for m in metrics:
        aggs += [pl.col(m).mean().alias(f"{m}_mean"), pl.col(m).std(ddof=1).alias(f"{m}_std")]
    return frame.group_by([*GROUP, "hz"]).agg(aggs).sort([*GROUP, "hz"])


def primary_metric(group: pl.DataFrame, metric: str | None) -> str:
    """``metric`` if given, else ADE at 3 s (the study's main comparison), else at the shortest horizon
    with a value in every row of ``group``."""
    if metric is not None:
        if f"{metric}_mean" not in group.columns:
            raise OptionError(f"--metric: {metric!r} is not in the results (have: "
                              f"{', '.join(c.removesuffix('_mean') for c in group.columns if c.endswith('_mean'))})")
        return metric
    ades = [c for c in METRIC_COLUMNS if c.startswith("ade_") and f"{c}_mean" in group.columns
            and group[f"{c}_mean"].null_count() == 0]
    if not ades:
        raise InputError("no ADE column with a value for every frequency")
    return "ade_3s" if "ade_3s" in ades else min(ades, key=lambda c: float(c.removeprefix("ade_").removesuffix("s")))


def best_frequencies(summary: pl.DataFrame, metric: str | None = None) -> pl.DataFrame:
    """One row per group: the best frequency, its value of the primary metric and the metric's name."""
    rows = []
    for key, group in summary.group_by(list(GROUP), maintain_order=True):
        m = primary_metric(group, metric)
        best = group.sort(f"{m}_mean").row(0, named=True)
        rows.append({**dict(zip(GROUP, key, strict=True)), "best_hz": best["hz"], "metric": m,
                     "value": best[f"{m}_mean"], "std": best[f"{m}_std"], "seeds": best["seeds"],
                     "params": best["params"]})
    return pl.DataFrame(rows, schema={"dataset": pl.String, "model": pl.String, "schedule": pl.String,
                                      "best_hz": pl.Float64, "metric": pl.String, "value": pl.Float64,
                                      "std": pl.Float64, "seeds": pl.Int64, "params": pl.Int64})


def _fmt(mean: float | None, std: float | None) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "–"
    if std is None or math.isnan(std):
        return f"{mean:.3f}"
    return f"{mean:.3f} ± {std:.3f}"


def _title(metric: str) -> str:
    kind, horizon = metric.rsplit("_", 1)
    name = kind.removeprefix("min_").upper()
    return f"{'min' if kind.startswith('min_') else ''}{name}@{horizon}"


def markdown(summary: pl.DataFrame, best: pl.DataFrame, source: str) -> str:
    """The Markdown report: a best-frequency overview, then one table per (dataset, model, schedule)."""
    lines = [f"# Frequency response: {source}", "",
             "ADE/FDE in metres, mean ± std over seeds; **bold** marks the best frequency "
             "(lowest mean of the primary metric).", "", "## Best frequency", "",
             "| dataset | model | schedule | params | best hz | metric | value | seeds |",
             "|---|---|---|---:|---:|---|---:|---:|"]
    for r in best.iter_rows(named=True):
        lines.append(f"| {r['dataset']} | {r['model']} | {r['schedule']} | {r['params']:,} | {r['hz_label']} | "
                     f"{_title(r['metric'])} | {_fmt(r['value'], r['std'])} | {r['seeds']} |")
    for key, group in summary.group_by(list(GROUP), maintain_order=True):
        dataset, model, schedule = key
        row_best = best.filter((pl.col("dataset") == dataset) & (pl.col("model") == model)
                               & (pl.col("schedule") == schedule)).row(0, named=True)
        metrics = [c.removesuffix("_mean") for c in group.columns
                   if c.endswith("_mean") and c != "steps_mean" and group[c].null_count() < group.height]
        metrics = [m for m in METRIC_COLUMNS if m in metrics]
        lines += ["", f"## {dataset} · {model} · {schedule}", "",
                  f"primary metric: {_title(row_best['metric'])}", "",
                  "| hz | seeds | steps | " + " | ".join(_title(m) for m in metrics) + " |",
                  "|---:|---:|---:|" + "---:|" * len(metrics)]
        for r in group.iter_rows(named=True):
            is_best = abs(r["hz"] - row_best["best_hz"]) < 1e-9
            cells = [_fmt(r[f"{m}_mean"], r[f"{m}_std"]) for m in metrics]
            hz = f"**{r['hz_label']}**" if is_best else r["hz_label"]
            if is_best:
                cells = [f"**{c}**" for c in cells]
            lines.append(f"| {hz} | {r['seeds']} | {r['steps_mean']:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-")


def plot_group(group: pl.DataFrame, best_row: dict[str, Any], path: Path) -> Path:
    """One frequency-response curve: primary metric mean ± std against hz, the best frequency starred."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = best_row["metric"]
    hz = group["hz"].to_list()
    mean = group[f"{m}_mean"].to_list()
    std = [0.0 if s is None or math.isnan(s) else s for s in group[f"{m}_std"].to_list()]
    fig, ax = plt.subplots(figsize=(5.0, 3.4), dpi=120)
    ax.errorbar(hz, mean, yerr=std, marker="o", capsize=3, lw=1.5)
    ax.plot([best_row["best_hz"]], [best_row["value"]], marker="*", ms=16, color="tab:red", ls="none",
            label=f"best: {best_row['hz_label']} Hz")
    ax.set_xlabel("training frequency (Hz)")
    ax.set_ylabel(f"{_title(m)} (m)")
    ax.set_title(f"{best_row['dataset']} · {best_row['model']} · {best_row['schedule']}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path


def write_report(results: Path, to: Path, metric: str | None = None, plots: bool = True) -> ReportFiles:
    """Write report.md, summary.csv, best.csv and the curves for ``results`` into ``to``."""
    frame = load_results(results)
    if frame.height == 0:
        raise InputError(f"{results}: the results file has no rows")
    summary = summarise(frame)
    best = best_frequencies(summary, metric)
    labels = summary.select("hz", "hz_label").unique()
    best = best.join(labels.rename({"hz": "best_hz"}), on="best_hz", how="left")
    to = Path(to)
    to.mkdir(parents=True, exist_ok=True)
    best_hz = summary.join(best.select(*GROUP, "best_hz"), on=list(GROUP), how="left")
    summary_out = best_hz.with_columns(best=(pl.col("hz") - pl.col("best_hz")).abs() < 1e-9).drop("best_hz")
    files = ReportFiles(to / "report.md", to / "summary.csv", to / "best.csv", [])
    atomic_write_bytes(files.markdown, markdown(summary, best, Path(results).name).encode())
    atomic_write_bytes(files.summary_csv, summary_out.write_csv().encode())
    atomic_write_bytes(files.best_csv, best.write_csv().encode())
    if plots:
        for key, group in summary.group_by(list(GROUP), maintain_order=True):
            dataset, model, schedule = (str(k) for k in key)
            row = best.filter((pl.col("dataset") == dataset) & (pl.col("model") == model)
                              & (pl.col("schedule") == schedule)).row(0, named=True)
            suffix = "" if schedule == SCHEDULE_EPOCHS else f"_{_slug(schedule)}"
            files.plots.append(plot_group(group, row, to / f"freq_{_slug(dataset)}_{_slug(model)}{suffix}.png"))
    return files
