"""``tsfreq report RESULTS --to DIR``: the study's tables and frequency-response curves from a results file.

For each (dataset, model, schedule) the table lists every training frequency with the
number of seeds, ADE and FDE at each horizon as mean ± std over seeds (sample std,
ddof = 1; "–" with a single seed) and min-over-modes where the model gave modes, in their
own columns. The best frequency is the one with the lowest mean of the *primary*
metric (ADE at 3 s, the study's main comparison, unless ``metric`` is given) and is
marked in the table, in ``best.csv`` and on the curve.

Also in every report: the kinematic baselines (standing still, constant velocity,
constant acceleration) on the same val anchors, and a flag on every model and frequency
whose mean ADE at 3 s is not below constant velocity's; runs that diverged are left out
of the means and counted (a dagger in the tables, like the paper's); a tie note where
the best and second-best frequencies are within one standard deviation; the validity
pass rate of every train partition (anchors kept by Valid_m over kept + dropped) and, on
nuScenes, the share of train anchors that sit on keyframes (the 2 Hz grid lands on
keyframes only); the paired iteration-matched table (:func:`tsfreq.training.harness.iteration.paired_table`)
and models' summed evaluation counts where any.

Outputs in DIR: ``report.md``, ``summary.csv`` (one row per group and frequency, the
numbers the Markdown shows, unrounded), ``best.csv`` (the best frequency per group),
``baselines.csv``, ``paired.csv`` (when there are pairs), one
``freq_<dataset>_<model>[_<schedule>].png`` per group and one
``best_vs_params_<dataset>[_<schedule>].png`` per (dataset, schedule) with several models.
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
from tsfreq.training.harness.config import METRIC_COLUMNS, SCHEDULE_EPOCHS
from tsfreq.training.harness.iteration import paired_table

GROUP = ("dataset", "model", "schedule")


@dataclass
class ReportFiles:
    markdown: Path
    summary_csv: Path
    best_csv: Path
    plots: list[Path]
    baselines_csv: Path | None = None
    paired_csv: Path | None = None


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


def _col(frame: pl.DataFrame, name: str, default: object, dtype: Any) -> pl.Expr:
    return pl.col(name) if name in frame.columns else pl.lit(default, dtype=dtype).alias(name)


def split_rows(frame: pl.DataFrame) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(model runs, baseline rows) of a results frame."""
    is_baseline = pl.col("schedule") == "baseline"
    return frame.filter(~is_baseline), frame.filter(is_baseline)


def summarise(frame: pl.DataFrame) -> pl.DataFrame:
    """Mean, std and count over seeds per (dataset, model, schedule, hz), for every metric present.

    Diverged runs are left out of every mean and counted in ``excluded``.
    """
    frame = frame.with_columns(_col(frame, "diverged", False, pl.Boolean).fill_null(False),
                               _col(frame, "val_hash", None, pl.String),
                               _col(frame, "train_dropped", None, pl.Int64),
                               _col(frame, "train_keyframe_fraction", None, pl.Float64),
                               _col(frame, "contract", None, pl.String))
    metrics = _present_metrics(frame)
    ok = ~pl.col("diverged")
    aggs: list[pl.Expr] = [pl.col("seed").filter(ok).n_unique().alias("seeds"),
                           pl.col("diverged").sum().cast(pl.Int64).alias("excluded"),
                           pl.col("hz_label").first().alias("hz_label"),
                           pl.col("steps").filter(ok).mean().alias("steps_mean"),
                           pl.col("params").first().alias("params"), pl.col("contract").first().alias("contract"),
                           pl.col("val_hash").first().alias("val_hash"),
                           pl.col("train_rows").first().alias("train_rows"),
                           pl.col("train_dropped").first().alias("train_dropped"),
                           pl.col("train_keyframe_fraction").first().alias("train_keyframe_fraction")]
    for m in metrics:
        aggs += [pl.col(m).filter(ok).mean().alias(f"{m}_mean"), pl.col(m).filter(ok).std(ddof=1).alias(f"{m}_std")]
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


def best_frequencies(summary: pl.DataFrame, metric: str | None = None,
                     baselines: pl.DataFrame | None = None) -> pl.DataFrame:
    """One row per group: the best frequency, its value and std, the runner-up and whether the two tie.

    ``tie`` is true when the runner-up's mean is within one standard deviation (the larger
    of the two frequencies' seed std) of the best's: the data do not single out the best.
    ``cv_ade_3s`` is constant velocity's ADE at 3 s on the group's val anchors (if known)
    and ``beats_cv`` whether the best mean ADE at 3 s is below it.
    """
    rows = []
    for key, group in summary.group_by(list(GROUP), maintain_order=True):
        m = primary_metric(group, metric)
        ranked = group.filter(pl.col(f"{m}_mean").is_not_null()).sort(f"{m}_mean")
        best = ranked.row(0, named=True)
        second = ranked.row(1, named=True) if ranked.height > 1 else None
        spread = max((x for x in (best[f"{m}_std"], second[f"{m}_std"] if second else None)
                      if x is not None and not math.isnan(x)), default=None)
        tie = (second is not None and spread is not None
               and second[f"{m}_mean"] - best[f"{m}_mean"] <= spread)
        cv = _baseline_value(baselines, best, "constant-velocity", "ade_3s")
        best_ade3 = best.get("ade_3s_mean")
        rows.append({**dict(zip(GROUP, key, strict=True)), "best_hz": best["hz"], "metric": m,
                     "value": best[f"{m}_mean"], "std": best[f"{m}_std"], "seeds": best["seeds"],
                     "params": best["params"], "second_hz": second["hz"] if second else None,
                     "second_value": second[f"{m}_mean"] if second else None, "tie": tie,
                     "cv_ade_3s": cv, "beats_cv": None if cv is None or best_ade3 is None else best_ade3 < cv})
    return pl.DataFrame(rows, schema={"dataset": pl.String, "model": pl.String, "schedule": pl.String,
                                      "best_hz": pl.Float64, "metric": pl.String, "value": pl.Float64,
                                      "std": pl.Float64, "seeds": pl.Int64, "params": pl.Int64,
                                      "second_hz": pl.Float64, "second_value": pl.Float64, "tie": pl.Boolean,
                                      "cv_ade_3s": pl.Float64, "beats_cv": pl.Boolean})


def _baseline_value(baselines: pl.DataFrame | None, row: dict[str, Any], name: str, metric: str) -> float | None:
    """A baseline's metric on the val set of ``row`` (matched by val hash, else dataset and contract)."""
    if baselines is None or baselines.height == 0 or metric not in baselines.columns:
        return None
    pick = baselines.filter(pl.col("model") == name)
    if row.get("val_hash") is not None and "val_hash" in pick.columns:
        pick = pick.filter(pl.col("val_hash") == row["val_hash"])
    else:
        pick = pick.filter((pl.col("dataset") == row["dataset"]) & (pl.col("contract") == row.get("contract")))
    if pick.height == 0 or pick[metric][0] is None:
        return None
    return float(pick[metric][0])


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


def markdown(summary: pl.DataFrame, best: pl.DataFrame, source: str, baselines: pl.DataFrame | None = None,
             paired: pl.DataFrame | None = None, counts: dict[str, dict[str, int]] | None = None) -> str:
    """The Markdown report: best frequencies, baselines, one table per group, validity, pairs, counts."""
    lines = [f"# Frequency response: {source}", "",
             "ADE/FDE in metres, mean ± std over seeds; **bold** marks the best frequency "
             "(lowest mean of the primary metric); † marks a frequency with diverged runs left out of the means; "
             "⚠ marks a mean ADE@3s that does not beat constant velocity on the same val anchors.", "",
             "## Best frequency", "",
             "| dataset | model | schedule | params | best hz | metric | value | seeds | runner-up | CV ADE@3s | note |",
             "|---|---|---|---:|---:|---|---:|---:|---|---:|---|"]
    for r in best.iter_rows(named=True):
        second = "–" if r["second_hz"] is None else f"{r['second_hz']:g} Hz ({r['second_value']:.3f})"
        notes = []
        if r["tie"]:
            notes.append("tie: runner-up within one std")
        if r["beats_cv"] is False:
            notes.append("⚠ does not beat constant velocity")
        cv = "–" if r["cv_ade_3s"] is None else f"{r['cv_ade_3s']:.3f}"
        lines.append(f"| {r['dataset']} | {r['model']} | {r['schedule']} | {r['params']:,} | {r['hz_label']} | "
                     f"{_title(r['metric'])} | {_fmt(r['value'], r['std'])} | {r['seeds']} | {second} | {cv} | "
                     f"{'; '.join(notes)} |")
    if baselines is not None and baselines.height:
        metrics = [m for m in METRIC_COLUMNS if m in baselines.columns and baselines[m].null_count() < baselines.height]
        lines += ["", "## Baselines (same val anchors)", "",
                  "| dataset | contract | val hz | baseline | " + " | ".join(_title(m) for m in metrics) + " |",
                  "|---|---|---:|---|" + "---:|" * len(metrics)]
        for r in baselines.sort("dataset", "contract", "model").iter_rows(named=True):
            lines.append(f"| {r['dataset']} | {r['contract']} | {r['hz_label']} | {r['model']} | "
                         + " | ".join(_fmt(r[m], None) for m in metrics) + " |")
    for key, group in summary.group_by(list(GROUP), maintain_order=True):
        dataset, model, schedule = key
        row_best = best.filter((pl.col("dataset") == dataset) & (pl.col("model") == model)
                               & (pl.col("schedule") == schedule)).row(0, named=True)
        metrics = [c.removesuffix("_mean") for c in group.columns
                   if c.endswith("_mean") and c != "steps_mean" and group[c].null_count() < group.height]
        metrics = [m for m in METRIC_COLUMNS if m in metrics]
        cv = row_best["cv_ade_3s"]
        lines += ["", f"## {dataset} · {model} · {schedule}", "",
                  f"primary metric: {_title(row_best['metric'])}"
                  + ("" if cv is None else f"; constant velocity ADE@3s {cv:.3f}"), "",
                  "| hz | seeds | steps | " + " | ".join(_title(m) for m in metrics) + " |",
                  "|---:|---:|---:|" + "---:|" * len(metrics)]
        for r in group.iter_rows(named=True):
            is_best = abs(r["hz"] - row_best["best_hz"]) < 1e-9
            cells = [_fmt(r[f"{m}_mean"], r[f"{m}_std"]) for m in metrics]
            hz = f"**{r['hz_label']}**" if is_best else r["hz_label"]
            if is_best:
                cells = [f"**{c}**" for c in cells]
            if r["excluded"]:
                hz += f" †{r['excluded']}"
            ade3 = r.get("ade_3s_mean")
            if cv is not None and ade3 is not None and ade3 >= cv and "ade_3s" in metrics:
                cells[metrics.index("ade_3s")] += " ⚠"
            steps = "–" if r["steps_mean"] is None else f"{r['steps_mean']:.0f}"
            lines.append(f"| {hz} | {r['seeds']} | {steps} | " + " | ".join(cells) + " |")
    lines += _validity_lines(summary)
    if paired is not None and paired.height:
        lines += ["", "## Iteration-matched pairs", "",
                  "Training volume matched as frequency x epochs; Δ is the first configuration against the second, "
                  "in percent (negative: the first is better).", "",
                  "| dataset | model | config | updates | ADE@3s | FDE@3s | ADE@5s | FDE@5s | vs config | updates | "
                  "ADE@3s | FDE@3s | ADE@5s | FDE@5s | Δ ADE@3s | Δ FDE@3s | Δ ADE@5s | Δ FDE@5s |",
                  "|---|---|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in paired.iter_rows(named=True):
            first_cells = [_fmt(r[m], None) for m in ("ade_3s", "fde_3s", "ade_5s", "fde_5s")]
            second_cells = [_fmt(r[f"vs_{m}"], None) for m in ("ade_3s", "fde_3s", "ade_5s", "fde_5s")]
            deltas = ["–" if r[f"delta_{m}_pct"] is None else f"{r[f'delta_{m}_pct']:+.2f}%"
                      for m in ("ade_3s", "fde_3s", "ade_5s", "fde_5s")]
            upd = "–" if r["updates"] is None else f"{r['updates']:.0f}"
            vs_upd = "–" if r["vs_updates"] is None else f"{r['vs_updates']:.0f}"
            lines.append(f"| {r['dataset']} | {r['model']} | {r['config']} | {upd} | " + " | ".join(first_cells)
                         + f" | {r['vs_config']} | {vs_upd} | " + " | ".join(second_cells) + " | " + " | ".join(deltas)
                         + " |")
    if counts:
        lines += ["", "## Evaluation counts (summed over the val set)", "", "| run | counts |", "|---|---|"]
        for run, values in sorted(counts.items()):
            lines.append(f"| {run} | {', '.join(f'{k}: {v}' for k, v in sorted(values.items()))} |")
    return "\n".join(lines) + "\n"


def _validity_lines(summary: pl.DataFrame) -> list[str]:
    """Per (dataset, contract, hz): anchors kept and dropped by Valid_m, the pass rate, keyframe share."""
    known = summary.filter(pl.col("train_rows").is_not_null())
    if known.height == 0:
        return []
    table = (known.group_by("dataset", "contract", "hz").agg(
        pl.col("hz_label").first(), pl.col("train_rows").first(), pl.col("train_dropped").first(),
        pl.col("train_keyframe_fraction").first()).sort("dataset", "contract", "hz"))
    lines = ["", "## Train partitions: validity and grid alignment", "",
             "pass rate = anchors kept by Valid_m / (kept + dropped); keyframes = share of kept anchors whose "
             "cameras at t are all keyframes (nuScenes; on its 2 Hz grid every anchor is a keyframe).", "",
             "| dataset | contract | hz | kept | dropped | pass rate | keyframes |", "|---|---|---:|---:|---:|---:|---:|"]
    for r in table.iter_rows(named=True):
        dropped = r["train_dropped"]
        rate = "–" if dropped is None else f"{r['train_rows'] / max(r['train_rows'] + dropped, 1):.1%}"
        key = "–" if r["train_keyframe_fraction"] is None else f"{r['train_keyframe_fraction']:.1%}"
        lines.append(f"| {r['dataset']} | {r['contract']} | {r['hz_label']} | {r['train_rows']} | "
                     f"{'–' if dropped is None else dropped} | {rate} | {key} |")
    return lines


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
    seeds = group["seeds"].to_list() if "seeds" in group.columns else None
    fig, ax = plt.subplots(figsize=(6.6, 3.4), dpi=120)
    label = f"mean ± std over seeds{f' (n={max(seeds)})' if seeds else ''}"
    ax.errorbar(hz, mean, yerr=std, marker="o", color="tab:blue", capsize=3, lw=1.5, label=label)
    ax.plot([best_row["best_hz"]], [best_row["value"]], marker="*", ms=16, color="tab:red", ls="none",
            label=f"best: {best_row['hz_label']} Hz ({best_row['value']:.3g} m)", zorder=5)
    ax.axvline(best_row["best_hz"], color="tab:red", lw=0.8, ls=":", alpha=0.7)
    cv = best_row.get("cv_ade_3s")
    if m == "ade_3s" and cv is not None and math.isfinite(cv):
        ax.axhline(cv, color="tab:gray", ls="--", lw=1, label=f"constant velocity ({cv:.3g} m)")
    ax.set_xlabel("training frequency (Hz)")
    ax.set_ylabel(f"{_title(m)} (m)")
    ax.set_title(f"{best_row['dataset']} · {best_row['model']} · {best_row['schedule']}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)  # outside the data
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path


def plot_capacity(best: pl.DataFrame, path: Path, title: str) -> Path:
    """Best frequency against parameter count (one point per model, error bar: the runner-up when tied)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ordered = best.sort("params")
    fig, ax = plt.subplots(figsize=(6.6, 3.4), dpi=120)
    ax.plot(ordered["params"].to_list(), ordered["best_hz"].to_list(), marker="o", color="tab:blue", lw=1.5,
            label="best f")
    for r in ordered.iter_rows(named=True):
        ax.annotate(r["model"], (r["params"], r["best_hz"]), textcoords="offset points", xytext=(4, 4), fontsize=7)
        if r["tie"] and r["second_hz"] is not None:
            ax.plot([r["params"], r["params"]], [r["best_hz"], r["second_hz"]], color="tab:gray", lw=4, alpha=0.4)
    ax.set_xscale("log")
    ax.minorticks_off()
    params = ordered["params"].to_list()
    ax.set_xticks(params, [f"{p / 1e6:.2f}M" for p in params])
    if ordered["tie"].any():
        ax.plot([], [], color="tab:gray", lw=4, alpha=0.4, label="tied runner-up")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    ax.set_xlabel("parameters")
    ax.set_ylabel("best training frequency (Hz)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path


def _eval_counts(runs: pl.DataFrame) -> dict[str, dict[str, int]]:
    import json

    out: dict[str, dict[str, int]] = {}
    if "eval_counts" not in runs.columns:
        return out
    for r in runs.select("dataset", "model", "schedule", "hz_label", "seed", "eval_counts").iter_rows(named=True):
        values = json.loads(r["eval_counts"] or "{}")
        if values:
            out[f"{r['dataset']} {r['model']} {r['schedule']} {r['hz_label']} Hz seed {r['seed']}"] = values
    return out


def write_report(results: Path, to: Path, metric: str | None = None, plots: bool = True) -> ReportFiles:
    """Write report.md, the CSVs and the curves for ``results`` into ``to``."""
    frame = load_results(results)
    runs, baselines = split_rows(frame)
    if runs.height == 0:
        raise InputError(f"{results}: the results file has no runs")
    summary = summarise(runs)
    best = best_frequencies(summary, metric, baselines)
    labels = summary.select("hz", "hz_label").unique(subset="hz")
    best = best.join(labels.rename({"hz": "best_hz"}), on="best_hz", how="left")
    paired = paired_table(runs)
    to = Path(to)
    to.mkdir(parents=True, exist_ok=True)
    best_hz = summary.join(best.select(*GROUP, "best_hz", "cv_ade_3s"), on=list(GROUP), how="left")
    summary_out = best_hz.with_columns(
        best=(pl.col("hz") - pl.col("best_hz")).abs() < 1e-9,
        beats_cv=pl.col("ade_3s_mean") < pl.col("cv_ade_3s") if "ade_3s_mean" in best_hz.columns else pl.lit(None),
    ).drop("best_hz")
    files = ReportFiles(to / "report.md", to / "summary.csv", to / "best.csv", [])
    atomic_write_bytes(files.markdown, markdown(summary, best, Path(results).name, baselines, paired,
                                                _eval_counts(runs)).encode())
    atomic_write_bytes(files.summary_csv, summary_out.write_csv().encode())
    atomic_write_bytes(files.best_csv, best.write_csv().encode())
    if baselines.height:
        files.baselines_csv = to / "baselines.csv"
        keep = [c for c in ("dataset", "contract", "model", "hz", "val_hash", *METRIC_COLUMNS) if c in baselines.columns]
        atomic_write_bytes(files.baselines_csv, baselines.select(keep).sort("dataset", "contract", "model")
                           .write_csv().encode())
    if paired.height:
        files.paired_csv = to / "paired.csv"
        atomic_write_bytes(files.paired_csv, paired.write_csv().encode())
    if plots:
        for key, group in summary.group_by(list(GROUP), maintain_order=True):
            dataset, model, schedule = (str(k) for k in key)
            row = best.filter((pl.col("dataset") == dataset) & (pl.col("model") == model)
                              & (pl.col("schedule") == schedule)).row(0, named=True)
            suffix = "" if schedule == SCHEDULE_EPOCHS else f"_{_slug(schedule)}"
            files.plots.append(plot_group(group, row, to / f"freq_{_slug(dataset)}_{_slug(model)}{suffix}.png"))
        for key, group in best.group_by(["dataset", "schedule"], maintain_order=True):
            dataset, schedule = (str(k) for k in key)
            if group["model"].n_unique() > 1 and group["params"].n_unique() > 1:
                suffix = "" if schedule == SCHEDULE_EPOCHS else f"_{_slug(schedule)}"
                files.plots.append(plot_capacity(group, to / f"best_vs_params_{_slug(dataset)}{suffix}.png",
                                                 f"{dataset} · {schedule}: best frequency vs capacity"))
    return files
