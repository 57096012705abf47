"""``tsfreq report RESULTS... --to DIR``: the study's tables, paired verdicts and frequency-response curves.

RESULTS is one results file, several, or folders of them (:func:`load_results`: a run found
in two files counts once; every (dataset, model, schedule) must have one val set).

For each (dataset, model, schedule) the table lists every training frequency with the
number of seeds, ADE and FDE at each horizon as mean ± std over seeds (sample std,
ddof = 1; "–" with a single seed) and min-over-modes where the model gave modes, in their
own columns. The best frequency is the one with the lowest mean of the *primary*
metric (ADE at 3 s, the study's main comparison, unless ``metric`` is given) and is
marked in the table, in ``best.csv`` and on the curve.

Paired evidence (:mod:`tsfreq.training.harness.evidence`): from the runs' per-anchor files,
each frequency against the highest and against the best, a scene- and seed-resampling
paired bootstrap with a 95% interval and a verdict (``better``, ``worse``, ``no detectable
difference``); ``best.csv`` gets the *best set* (frequencies not detectably different
from the best) and decides ties with it. Results without per-anchor files fall back to
the old one-std rule, and the report says so.

Also in every report: the kinematic baselines (standing still, constant velocity,
constant acceleration) on the same val anchors, and a flag on every model and frequency
whose mean ADE at 3 s is not below constant velocity's; runs that diverged are left out
of the means and counted (a dagger in the tables, like the paper's); the validity
pass rate of every train partition (anchors kept by Valid_m over kept + dropped) and, on
nuScenes, the share of train anchors that sit on keyframes (the 2 Hz grid lands on
keyframes only); the paired iteration-matched table (:func:`tsfreq.training.harness.iteration.paired_table`)
and models' summed evaluation counts where any; the paper's layout
(:mod:`tsfreq.training.harness.paper`: per horizon, rows model x frequency, an ADE/FDE pair per
dataset) and, with ``compare="paper"``, the paper's published numbers beside the reproduction.

Outputs in DIR: ``report.md``, ``summary.csv`` (one row per group and frequency, the
numbers the Markdown shows, unrounded), ``best.csv`` (the best frequency per group),
``evidence.csv`` (the paired comparisons), ``baselines.csv``, ``paired.csv`` and
``iteration_matched.csv`` (when there are pairs), ``layout.csv`` and ``table_<h>s[_<schedule>].tex``
(the paper layout; ``table_iteration_matched.tex``), ``compare_paper.csv`` and
``compare_paper_best.csv`` (``--compare paper``), ``report.html`` (``--html``), one
``freq_<dataset>_<model>[_<schedule>].png`` per group, one ``response_<dataset>[_<schedule>].png``
per dataset with every model on it, and one ``best_vs_params_<dataset>[_<schedule>].png`` per
(dataset, schedule) with several models.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl

from tsfreq.errors import InputError, OptionError
from tsfreq.io import atomic_write_bytes
from tsfreq.training.harness.config import METRIC_COLUMNS, SCHEDULE_EPOCHS
from tsfreq.training.harness.evidence import (
    DEFAULT_RESAMPLES,
    DEFAULT_SEED,
    anchor_errors,
    evidence_frame,
    group_errors,
    group_evidence,
    one_std_tie,
)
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
    evidence_csv: Path | None = None
    layout_csv: Path | None = None
    iteration_csv: Path | None = None
    compare_csv: Path | None = None
    compare_best_csv: Path | None = None
    html: Path | None = None
    latex: list[Path] = field(default_factory=list)
    response_plots: list[Path] = field(default_factory=list)


SOURCE = "_source"
"""Column of a loaded frame: the results file each row came from (its per-anchor files lie beside it)."""


def results_files(paths: Path | list[Path] | tuple[Path, ...]) -> list[Path]:
    """The results files named by ``paths``: files as given, folders searched for ``*.parquet`` results files.

    In a folder, Parquet files that are not results files (per-anchor files, manifests) are
    skipped; a folder without any results file is an error.
    """
    import pyarrow.parquet as pq

    items = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    if not items:
        raise InputError("no results file given")
    found: list[Path] = []
    for item in items:
        if item.is_dir():
            inside = []
            for candidate in sorted(item.rglob("*.parquet")):
                if "anchors" in candidate.relative_to(item).parts[:-1] or any(
                        part.startswith(("hz=", "split=", ".")) for part in candidate.relative_to(item).parts):
                    continue
                try:
                    names = set(pq.read_schema(candidate).names)
                except Exception:  # not readable as Parquet: not a results file
                    continue
                if {*GROUP, "hz", "seed", "run_id"} <= names:
                    inside.append(candidate)
            if not inside:
                raise InputError(f"{item}: no results file (*.parquet with the results columns) in this folder")
            found += inside
        elif item.is_file():
            found.append(item)
        else:
            raise InputError(f"{item}: no results file")
    unique: list[Path] = []
    for f in found:
        if f.resolve() not in {u.resolve() for u in unique}:
            unique.append(f)
    return unique


def load_results(paths: Path | list[Path] | tuple[Path, ...]) -> pl.DataFrame:
    """The rows of one or several results files (a folder: every results file inside), with their source.

    A run found in two files (same ``run_id``) counts once; two different runs of the same
    (dataset, model, contract, schedule, hz, seed) are an error naming both files.
    """
    frames = []
    for path in results_files(paths):
        try:
            frame = pl.read_parquet(path)
        except Exception as exc:
            raise InputError(f"{path}: not a readable Parquet file ({exc})") from None
        missing = [c for c in (*GROUP, "hz", "seed") if c not in frame.columns]
        if missing:
            raise InputError(f"{path}: not a tsfreq results file (missing columns {', '.join(missing)})")
        frames.append(frame.with_columns(pl.lit(str(path)).alias(SOURCE)))
    frame = pl.concat(frames, how="diagonal_relaxed") if len(frames) > 1 else frames[0]
    if "run_id" in frame.columns and len(frames) > 1:
        frame = frame.unique(subset=["run_id"], keep="first", maintain_order=True)
        key = [c for c in ("dataset", "model", "contract", "schedule", "hz", "seed") if c in frame.columns]
        clash = frame.group_by(key).agg(pl.col(SOURCE).unique(), pl.len().alias("n")).filter(pl.col("n") > 1)
        if clash.height:
            r = clash.row(0, named=True)
            raise InputError(f"{' and '.join(r[SOURCE])}: both hold a different run of {r['dataset']} {r['model']} "
                             f"{r['schedule']} {r['hz']:g} Hz seed {r['seed']} (other manifests or config); "
                             "report them separately")
    return frame


def check_val_sets(runs: pl.DataFrame) -> None:
    """Every (dataset, model, schedule) compares frequencies on one val set: refuse a group with several."""
    if "val_hash" not in runs.columns:
        return
    mixed = (runs.filter(pl.col("val_hash").is_not_null()).group_by(list(GROUP))
             .agg(pl.col("val_hash").unique(), pl.col(SOURCE).unique()).filter(pl.col("val_hash").list.len() > 1))
    if mixed.height:
        r = mixed.row(0, named=True)
        raise InputError(f"{', '.join(r[SOURCE])}: {r['dataset']} {r['model']} {r['schedule']} was scored on "
                         f"{len(r['val_hash'])} different val sets ({', '.join(h[:12] for h in r['val_hash'])}); "
                         "frequencies are only compared on one shared val set")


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
                               _col(frame, "contract", None, pl.String),
                               _col(frame, "model_name", None, pl.String))
    metrics = _present_metrics(frame)
    ok = ~pl.col("diverged")
    aggs: list[pl.Expr] = [pl.col("seed").filter(ok).n_unique().alias("seeds"),
                           pl.col("diverged").sum().cast(pl.Int64).alias("excluded"),
                           pl.col("hz_label").first().alias("hz_label"),
                           pl.col("steps").filter(ok).mean().alias("steps_mean"),
                           pl.col("params").first().alias("params"), pl.col("contract").first().alias("contract"),
                           pl.col("model_name").first().alias("model_name"),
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
                     baselines: pl.DataFrame | None = None, evidence: pl.DataFrame | None = None) -> pl.DataFrame:
    """One row per group: the best frequency, its value and std, the runner-up and whether the two tie.

    With per-anchor evidence (:mod:`tsfreq.training.harness.evidence`), ``tie`` is true when the
    paired bootstrap finds no detectable difference between the runner-up and the best
    (``tie_rule = "paired bootstrap"``), ``best_set`` lists every frequency with no detectable
    difference from the best and ``vs_highest`` is the best's verdict against the highest
    frequency. Without it (results written before per-anchor files) the old rule decides:
    the runner-up's mean within one seed std of the best's (``tie_rule = "one std"``).
    ``cv_ade_3s`` is constant velocity's ADE at 3 s on the group's val anchors (if known)
    and ``beats_cv`` whether the best mean ADE at 3 s is below it.
    """
    rows = []
    for key, group in summary.group_by(list(GROUP), maintain_order=True):
        m = primary_metric(group, metric)
        ranked = group.filter(pl.col(f"{m}_mean").is_not_null()).sort(f"{m}_mean")
        best = ranked.row(0, named=True)
        second = ranked.row(1, named=True) if ranked.height > 1 else None
        mine = None
        if evidence is not None and evidence.height:
            mine = evidence.filter((pl.col("dataset") == key[0]) & (pl.col("model") == key[1])
                                   & (pl.col("schedule") == key[2]))
            mine = mine if mine.height else None
        best_set: list[float] = [best["hz"]]
        vs_highest = None
        if mine is not None:
            versus_best = mine.filter(pl.col("vs") == "best")
            same = versus_best.filter(pl.col("verdict").is_in(["best", "no detectable difference"]))
            best_set = sorted(same["hz"].to_list())
            tie = second is not None and second["hz"] in best_set
            rule = "paired bootstrap"
            top = mine.filter((pl.col("vs") == "highest") & ((pl.col("hz") - best["hz"]).abs() < 1e-9))
            vs_highest = top["verdict"][0] if top.height else None
        else:
            tie = second is not None and one_std_tie(best[f"{m}_mean"], best[f"{m}_std"], second[f"{m}_mean"],
                                                     second[f"{m}_std"])
            rule = "one std"
        cv = _baseline_value(baselines, best, "constant-velocity", "ade_3s")
        best_ade3 = best.get("ade_3s_mean")
        rows.append({**dict(zip(GROUP, key, strict=True)), "best_hz": best["hz"], "metric": m,
                     "value": best[f"{m}_mean"], "std": best[f"{m}_std"], "seeds": best["seeds"],
                     "params": best["params"], "second_hz": second["hz"] if second else None,
                     "second_value": second[f"{m}_mean"] if second else None, "tie": tie, "tie_rule": rule,
                     "best_set": " ".join(f"{h:g}" for h in best_set), "vs_highest": vs_highest,
                     "cv_ade_3s": cv, "beats_cv": None if cv is None or best_ade3 is None else best_ade3 < cv})
    return pl.DataFrame(rows, schema={"dataset": pl.String, "model": pl.String, "schedule": pl.String,
                                      "best_hz": pl.Float64, "metric": pl.String, "value": pl.Float64,
                                      "std": pl.Float64, "seeds": pl.Int64, "params": pl.Int64,
                                      "second_hz": pl.Float64, "second_value": pl.Float64, "tie": pl.Boolean,
                                      "tie_rule": pl.String, "best_set": pl.String, "vs_highest": pl.String,
                                      "cv_ade_3s": pl.Float64, "beats_cv": pl.Boolean})


def primary_metrics(summary: pl.DataFrame, metric: str | None) -> dict[tuple[str, str, str], str]:
    return {tuple(str(k) for k in key): primary_metric(group, metric)  # type: ignore[misc]
            for key, group in summary.group_by(list(GROUP), maintain_order=True)}


def evidence_table(runs: pl.DataFrame, summary: pl.DataFrame, metric: str | None = None,
                   resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED) -> tuple[pl.DataFrame, list[str]]:
    """The paired evidence of every group with per-anchor files, and notes on the groups without them.

    The best frequency here is the lowest mean of the group's primary metric (as in
    :func:`best_frequencies`); diverged runs are left out.
    """
    ok = runs.filter(~_col(runs, "diverged", False, pl.Boolean).fill_null(False))
    if "anchors_path" not in ok.columns:
        ok = ok.with_columns(pl.lit(None, dtype=pl.String).alias("anchors_path"))
    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    cache: dict[tuple[str, str], Any] = {}

    def load(row: dict[str, Any]) -> Any:
        if not row.get("anchors_path"):
            return None
        key = (row[SOURCE], row["run_id"])
        if key not in cache:
            cache[key] = anchor_errors(Path(row[SOURCE]), row)
        return cache[key]

    metrics = primary_metrics(summary, metric)
    for key, group in summary.group_by(list(GROUP), maintain_order=True):
        k = tuple(str(x) for x in key)
        m = metrics[k]  # type: ignore[index]
        ranked = group.filter(pl.col(f"{m}_mean").is_not_null()).sort(f"{m}_mean")
        members = ok.filter((pl.col("dataset") == k[0]) & (pl.col("model") == k[1]) & (pl.col("schedule") == k[2]))
        errors = group_errors(members.to_dicts(), m, load)
        if errors is None:
            notes.append(f"{' · '.join(k)}: no per-anchor errors (results written before they existed); "
                         "the one-std rule decides ties")
            continue
        rows += group_evidence(k, errors, float(ranked["hz"][0]), m, resamples, seed)  # type: ignore[arg-type]
    return evidence_frame(rows), notes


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


def _pct(value: float | None) -> str:
    return "–" if value is None or math.isnan(value) else f"{value:+.2f}%"


def evidence_cells(r: dict[str, Any] | None) -> tuple[str, str]:
    """(difference in percent with its 95% interval, verdict) of one evidence row, for tables."""
    if r is None:
        return "–", "–"
    if r["verdict"] in ("reference", "best"):
        return "–", r["verdict"]
    return f"{_pct(r['diff_pct'])} [{_pct(r['lo_pct'])}, {_pct(r['hi_pct'])}]", r["verdict"]


def _evidence_lines(evidence: pl.DataFrame, notes: list[str]) -> list[str]:
    if evidence.height == 0 and not notes:
        return []
    lines = ["", "## Paired evidence on the shared val anchors", ""]
    if evidence.height:
        r0 = evidence.row(0, named=True)
        lines += [f"Each frequency against the highest and against the best (lowest mean), anchor by anchor: "
                  f"Δ = mean error at f minus at the reference, in percent of the reference's, with a 95% "
                  f"interval from a paired bootstrap that resamples scenes (all anchors of a scene together) "
                  f"and seeds ({r0['resamples']} resamples, seed {r0['bootstrap_seed']}). Verdict: **better** or "
                  f"**worse** when the whole interval is on one side of zero, else *no detectable difference*.", ""]
    for key, group in evidence.group_by(["dataset", "model", "schedule"], maintain_order=True):
        first = group.row(0, named=True)
        scene_note = []
        if first["scenes"] is not None and first["scenes"] == first["anchors"] and first["anchors"] > 1:
            scene_note = ["The anchors carry no scene id (the data gave no `sample_id`): each anchor is its own "
                          "cluster, so correlated anchors of one scene narrow these intervals.", ""]
        elif first["scenes"] == 1:
            scene_note = ["The val set has one scene: the intervals come from resampling the seeds alone.", ""]
        lines += [f"### {' · '.join(str(k) for k in key)} ({_title(first['metric'])})", "", *scene_note,
                  "| hz | seeds | anchors (scenes) | Δ vs highest [95%] | verdict | Δ vs best [95%] | verdict |",
                  "|---:|---:|---:|---:|---|---:|---|"]
        for hz in sorted(set(group["hz"].to_list())):
            at = group.filter((pl.col("hz") - hz).abs() < 1e-9)
            high = at.filter(pl.col("vs") == "highest")
            best = at.filter(pl.col("vs") == "best")
            h = high.row(0, named=True) if high.height else None
            b = best.row(0, named=True) if best.height else None
            any_row = h or b
            assert any_row is not None
            scenes = any_row.get("scenes")
            count = f"{any_row['anchors']}" + ("" if scenes is None else f" ({scenes})")
            hc, hv = evidence_cells(h)
            bc, bv = evidence_cells(b)
            lines.append(f"| {hz:g} | {any_row['seeds']} | {count} | {hc} | {hv} | {bc} | {bv} |")
        lines.append("")
    lines += [f"- {n}" for n in notes]
    return lines


def markdown(summary: pl.DataFrame, best: pl.DataFrame, source: str, baselines: pl.DataFrame | None = None,
             paired: pl.DataFrame | None = None, counts: dict[str, dict[str, int]] | None = None,
             evidence: pl.DataFrame | None = None, notes: list[str] | None = None,
             extra: list[str] | None = None) -> str:
    """The Markdown report: best frequencies, evidence, baselines, one table per group, validity, pairs, counts.

    ``extra``: further Markdown lines (the paper-layout tables, the paper comparison) before the per-group tables.
    """
    lines = [f"# Frequency response: {source}", "",
             "ADE/FDE in metres, mean ± std over seeds; **bold** marks the best frequency "
             "(lowest mean of the primary metric); † marks a frequency with diverged runs left out of the means; "
             "⚠ marks a mean ADE@3s that does not beat constant velocity on the same val anchors. "
             "*best set*: the frequencies the paired bootstrap cannot tell from the best; "
             "*vs highest*: the best frequency's verdict against the highest one.", "",
             "## Best frequency", "",
             "| dataset | model | schedule | params | best hz | metric | value | seeds | runner-up | best set | "
             "vs highest | CV ADE@3s | note |",
             "|---|---|---|---:|---:|---|---:|---:|---|---|---|---:|---|"]
    for r in best.iter_rows(named=True):
        second = "–" if r["second_hz"] is None else f"{r['second_hz']:g} Hz ({r['second_value']:.3f})"
        row_notes = []
        if r["tie"]:
            row_notes.append("tie: runner-up not detectably different" if r["tie_rule"] == "paired bootstrap"
                             else "tie: runner-up within one std (no per-anchor errors)")
        if r["beats_cv"] is False:
            row_notes.append("⚠ does not beat constant velocity")
        cv = "–" if r["cv_ade_3s"] is None else f"{r['cv_ade_3s']:.3f}"
        best_set = "–" if r["tie_rule"] != "paired bootstrap" else ", ".join(r["best_set"].split()) + " Hz"
        lines.append(f"| {r['dataset']} | {r['model']} | {r['schedule']} | {r['params']:,} | {r['hz_label']} | "
                     f"{_title(r['metric'])} | {_fmt(r['value'], r['std'])} | {r['seeds']} | {second} | {best_set} | "
                     f"{r['vs_highest'] or '–'} | {cv} | {'; '.join(row_notes)} |")
    if evidence is not None:
        lines += _evidence_lines(evidence, notes or [])
    lines += extra or []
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
    _save_figure(fig, path)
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
    _save_figure(fig, path)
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


def plot_dataset(summary: pl.DataFrame, best: pl.DataFrame, dataset: str, schedule: str, path: Path,
                 metric: str = "ade_3s") -> Path | None:
    """The paper's frequency-response figure for one dataset: ``metric`` against f, one line per model,
    a band of ± one seed std, the best frequency of each model starred."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    part = summary.filter((pl.col("dataset") == dataset) & (pl.col("schedule") == schedule))
    if f"{metric}_mean" not in part.columns or part.height == 0:
        return None
    fig, ax = plt.subplots(figsize=(6.6, 3.6), dpi=120)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (model, group) in enumerate(part.sort("hz").group_by("model", maintain_order=True)):
        group = group.filter(pl.col(f"{metric}_mean").is_not_null())
        if group.height == 0:
            continue
        color = colors[i % len(colors)]
        hz = group["hz"].to_numpy()
        mean = group[f"{metric}_mean"].to_numpy()
        std = group[f"{metric}_std"].fill_null(0.0).fill_nan(0.0).to_numpy()
        ax.plot(hz, mean, marker="o", ms=4, lw=1.5, color=color, label=str(model[0]))
        ax.fill_between(hz, mean - std, mean + std, color=color, alpha=0.18, lw=0)
        top = best.filter((pl.col("dataset") == dataset) & (pl.col("model") == model[0])
                          & (pl.col("schedule") == schedule))
        if top.height and top["metric"][0] == metric:
            ax.plot([top["best_hz"][0]], [top["value"][0]], marker="*", ms=14, color=color, ls="none", zorder=5,
                    markeredgecolor="black", markeredgewidth=0.5)
    ax.plot([], [], marker="*", ms=10, color="gray", ls="none", label="best f (lowest mean)")
    ax.set_xlabel("training frequency (Hz)")
    ax.set_ylabel(f"{_title(metric)} (m)")
    ax.set_title(f"{dataset} · {schedule}: frequency response (band: ± one seed std)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    _save_figure(fig, path)
    return path


COMPARE = ("paper",)
"""What ``--compare`` accepts: ``paper``, the study paper's published numbers."""


def _intervals(runs: pl.DataFrame, summary: pl.DataFrame, resamples: int, seed: int
               ) -> dict[tuple[str, str, float, str], tuple[float, float]]:
    """(model name, dataset, hz, metric) -> 95% interval of the reproduction's mean, from per-anchor files."""
    from tsfreq.training.harness.evidence import mean_interval, rng_for

    out: dict[tuple[str, str, float, str], tuple[float, float]] = {}
    ok = runs.filter(~_col(runs, "diverged", False, pl.Boolean).fill_null(False)
                     & (pl.col("schedule") == SCHEDULE_EPOCHS))
    if "anchors_path" not in ok.columns:
        return out
    ok = ok.filter(pl.col("anchors_path").is_not_null())
    name = "model_name" if "model_name" in ok.columns else "model"
    for (model, dataset, hz), group in ok.group_by([name, "dataset", "hz"], maintain_order=True):
        loaded = [anchor_errors(Path(r[SOURCE]), r) for r in group.to_dicts()]
        for metric in ("ade_3s", "fde_3s", "ade_5s", "fde_5s"):
            import numpy as np

            x = np.stack([cols[metric] for _, _, cols in loaded])
            if not np.isfinite(x).any():
                continue
            _, lo, hi = mean_interval(x, loaded[0][1], resamples, rng_for(seed, model, dataset, hz, metric))
            out[(str(model), str(dataset), float(hz), metric)] = (lo, hi)
    return out


def write_report(results: Path | list[Path], to: Path, metric: str | None = None, plots: bool = True,
                 resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED, compare: str | None = None,
                 html: bool = False) -> ReportFiles:
    """Write report.md, the CSVs, the paper-layout tables and the curves for ``results`` into ``to``.

    ``results``: one results file, several, or a folder of them (:func:`load_results`).
    ``resamples`` and ``seed``: the paired bootstrap's (:mod:`tsfreq.training.harness.evidence`).
    ``compare = "paper"``: the paper's published numbers beside the reproduction.
    ``html``: also ``report.html``, one self-contained page (:mod:`tsfreq.training.harness.page`).
    """
    from tsfreq.training.harness import paper as paper_layout

    if compare is not None and compare not in COMPARE:
        raise OptionError(f"--compare: {compare!r} is not one of {', '.join(COMPARE)}")
    if resamples < 1:
        raise OptionError(f"--resamples: {resamples} (at least 1)")
    sources = results_files(results)
    frame = load_results(sources)
    runs, baselines = split_rows(frame)
    if runs.height == 0:
        raise InputError(f"{', '.join(map(str, sources))}: the results have no runs")
    check_val_sets(runs)
    summary = summarise(runs)
    evidence, notes = evidence_table(runs, summary, metric, resamples, seed)
    best = best_frequencies(summary, metric, baselines, evidence)
    labels = summary.select("hz", "hz_label").unique(subset="hz")
    best = best.join(labels.rename({"hz": "best_hz"}), on="best_hz", how="left")
    paired = paired_table(runs)
    compared: tuple[pl.DataFrame, pl.DataFrame] | None = None
    if compare == "paper":  # every input is read (and checked) before anything is written
        compared = paper_layout.compare_paper(summary, _intervals(runs, summary, resamples, seed))
    to = Path(to)
    to.mkdir(parents=True, exist_ok=True)
    best_hz = summary.join(best.select(*GROUP, "best_hz", "cv_ade_3s"), on=list(GROUP), how="left")
    summary_out = best_hz.with_columns(
        best=(pl.col("hz") - pl.col("best_hz")).abs() < 1e-9,
        beats_cv=pl.col("ade_3s_mean") < pl.col("cv_ade_3s") if "ade_3s_mean" in best_hz.columns else pl.lit(None),
    ).drop("best_hz")
    files = ReportFiles(to / "report.md", to / "summary.csv", to / "best.csv", [])
    val_hz = {}
    if "val_hz" in runs.columns:
        val_hz = {str(d): float(v) for d, v in runs.group_by("dataset").agg(pl.col("val_hz").drop_nulls().first())
                  .iter_rows() if v is not None}
    extra: list[str] = []
    layouts = []
    for schedule in summary["schedule"].unique(maintain_order=True).to_list():
        for h in (3.0, 5.0):
            table = paper_layout.layout_table(summary, h, schedule, val_hz)
            if table.height:
                layouts.append((schedule, h, table))
    if layouts:
        extra += ["", "## Paper layout", ""]
        long = pl.concat([t for _, _, t in layouts])
        files.layout_csv = to / "layout.csv"
        atomic_write_bytes(files.layout_csv, long.write_csv().encode())
        for schedule, h, table in layouts:
            suffix = "" if schedule == SCHEDULE_EPOCHS else f"_{_slug(schedule)}"
            extra += [*paper_layout.layout_markdown(table, f"{h:g}-second prediction · {schedule}"), ""]
            tex = to / f"table_{h:g}s{suffix}.tex"
            atomic_write_bytes(tex, paper_layout.layout_latex(
                table, f"{h:g}-second prediction, schedule {schedule}").encode())
            files.latex.append(tex)
    iteration = paper_layout.iteration_table(paired)
    if iteration.height:
        extra += [*paper_layout.iteration_markdown(iteration), ""]
        files.iteration_csv = to / "iteration_matched.csv"
        atomic_write_bytes(files.iteration_csv, iteration.write_csv().encode())
        tex = to / "table_iteration_matched.tex"
        atomic_write_bytes(tex, paper_layout.iteration_latex(iteration).encode())
        files.latex.append(tex)
    if compared is not None:
        extra += paper_layout.compare_markdown(*compared)
        files.compare_csv = to / "compare_paper.csv"
        atomic_write_bytes(files.compare_csv, compared[0].write_csv().encode())
        files.compare_best_csv = to / "compare_paper_best.csv"
        atomic_write_bytes(files.compare_best_csv, compared[1].write_csv().encode())
    source = sources[0].name if len(sources) == 1 else f"{len(sources)} results files"
    text = markdown(summary, best, source, baselines, paired, _eval_counts(runs), evidence, notes, extra)
    atomic_write_bytes(files.markdown, text.encode())
    atomic_write_bytes(files.summary_csv, summary_out.write_csv().encode())
    atomic_write_bytes(files.best_csv, best.write_csv().encode())
    if evidence.height:
        files.evidence_csv = to / "evidence.csv"
        atomic_write_bytes(files.evidence_csv, evidence.write_csv().encode())
    if baselines.height:
        files.baselines_csv = to / "baselines.csv"
        keep = [c for c in ("dataset", "contract", "model", "hz", "val_hash", *METRIC_COLUMNS) if c in baselines.columns]
        atomic_write_bytes(files.baselines_csv, baselines.select(keep).sort("dataset", "contract", "model")
                           .write_csv().encode())
    if paired.height:
        files.paired_csv = to / "paired.csv"
        atomic_write_bytes(files.paired_csv, paired.write_csv().encode())
    if plots or html:
        for key, group in summary.group_by(list(GROUP), maintain_order=True):
            dataset, model, schedule = (str(k) for k in key)
            row = best.filter((pl.col("dataset") == dataset) & (pl.col("model") == model)
                              & (pl.col("schedule") == schedule)).row(0, named=True)
            suffix = "" if schedule == SCHEDULE_EPOCHS else f"_{_slug(schedule)}"
            files.plots.append(plot_group(group, row, to / f"freq_{_slug(dataset)}_{_slug(model)}{suffix}.png"))
        for key, group in best.group_by(["dataset", "schedule"], maintain_order=True):
            dataset, schedule = (str(k) for k in key)
            suffix = "" if schedule == SCHEDULE_EPOCHS else f"_{_slug(schedule)}"
            figure = plot_dataset(summary, best, dataset, schedule, to / f"response_{_slug(dataset)}{suffix}.png")
            if figure is not None:
                files.plots.append(figure)
                files.response_plots.append(figure)
            if group["model"].n_unique() > 1 and group["params"].n_unique() > 1:
                files.plots.append(plot_capacity(group, to / f"best_vs_params_{_slug(dataset)}{suffix}.png",
                                                 f"{dataset} · {schedule}: best frequency vs capacity"))
    if html:
        from tsfreq.training.harness.page import write_page

        files.html = write_page(to / "report.html", source=[str(p) for p in sources], runs=runs, best=best,
                                evidence=evidence, notes=notes, markdown_text=text, plots=files.plots,
                                layouts=layouts, iteration=iteration, compared=compared, baselines=baselines)
    return files


def _save_figure(fig: Any, path: Path) -> None:
    """Lay out ``fig``, write it to ``path`` through a temporary name (never a half-written PNG), close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
