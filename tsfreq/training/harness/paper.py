"""The paper's table layout, its published numbers, and a reproduction set beside them.

Owns: :func:`layout_table` (per horizon: rows model x frequency, an ADE/FDE column pair
per dataset, the best ADE per model and dataset in bold, diverged runs marked) with its
Markdown, CSV and LaTeX forms; :func:`iteration_table` (the iteration-matched table in
the paper's form); :func:`paper_numbers` (the published figures, shipped as
``paper_numbers.csv``: the 3 s table, the 5 s table and the iteration-matched table of the
study paper, each row citing its table and row) and :func:`compare_paper`.

The LaTeX is a ``tabular`` using booktabs (``\\toprule``) and multirow (``\\multirow``).
"""

from __future__ import annotations

import math
from importlib import resources
from typing import Any

import polars as pl

from tsfreq.training.harness.config import SCHEDULE_EPOCHS

PAPER_FILE = "paper_numbers.csv"
MODEL_NAMES = {"e2edriver": "E2EDriver", "bev-e2edriver": "BEV-E2EDriver", "tiny-ssr": "Tiny-SSR",
               "autovla": "AutoVLA"}
DATASET_NAMES = {"waymo": "Waymo", "nuscenes": "nuScenes", "pave": "PAVE"}

LAYOUT_SCHEMA: dict[str, Any] = {
    "schedule": pl.String, "horizon_s": pl.Float64, "model": pl.String, "hz": pl.Float64, "hz_label": pl.String,
    "dataset": pl.String, "val_hz": pl.Float64, "seeds": pl.Int64, "ade_mean": pl.Float64, "ade_std": pl.Float64,
    "fde_mean": pl.Float64, "best": pl.Boolean, "diverged": pl.Int64,
}


def layout_table(summary: pl.DataFrame, horizon_s: float, schedule: str, val_hz: dict[str, float] | None = None
                 ) -> pl.DataFrame:
    """The long form of one paper-layout table: one row per (model, hz, dataset) of ``schedule``."""
    tag = f"{horizon_s:g}s"
    ade, fde = f"ade_{tag}_mean", f"fde_{tag}_mean"
    part = summary.filter(pl.col("schedule") == schedule)
    if ade not in part.columns or part.height == 0:
        return pl.DataFrame(schema=LAYOUT_SCHEMA)
    rows = []
    for (dataset, model), group in part.group_by(["dataset", "model"], maintain_order=True):
        valid = group.filter(pl.col(ade).is_not_null())
        if valid.height == 0:
            continue
        best_hz = valid.sort(ade)["hz"][0]
        for r in group.iter_rows(named=True):
            rows.append({"schedule": schedule, "horizon_s": horizon_s, "model": model, "hz": r["hz"],
                         "hz_label": r["hz_label"], "dataset": dataset, "val_hz": (val_hz or {}).get(str(dataset)),
                         "seeds": r["seeds"], "ade_mean": r.get(ade), "ade_std": r.get(f"ade_{tag}_std"),
                         "fde_mean": r.get(fde) if fde in group.columns else None,
                         "best": r.get(ade) is not None and abs(r["hz"] - best_hz) < 1e-9,
                         "diverged": r["excluded"]})
    return pl.DataFrame(rows, schema=LAYOUT_SCHEMA)


def _num(value: float | None, digits: int = 3) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _wide(table: pl.DataFrame) -> tuple[list[str], list[tuple[str, str, dict[str, dict[str, Any]]]]]:
    """(datasets in order, [(model, hz label, dataset -> row)]) in model then frequency order."""
    datasets = list(dict.fromkeys(table["dataset"].to_list()))
    out = []
    for model in dict.fromkeys(table["model"].to_list()):
        mine = table.filter(pl.col("model") == model)
        for hz in sorted(set(mine["hz"].to_list())):
            at = mine.filter((pl.col("hz") - hz).abs() < 1e-9)
            out.append((str(model), str(at["hz_label"][0]), {str(r["dataset"]): r for r in at.iter_rows(named=True)}))
    return datasets, out


def _dataset_head(table: pl.DataFrame, dataset: str) -> str:
    hz = table.filter(pl.col("dataset") == dataset)["val_hz"].drop_nulls()
    return dataset if hz.len() == 0 else f"{dataset} ({hz[0]:g} Hz eval.)"


def layout_markdown(table: pl.DataFrame, title: str) -> list[str]:
    """The paper-layout table as Markdown lines (ADE as mean ± std over seeds, FDE as mean)."""
    if table.height == 0:
        return []
    datasets, rows = _wide(table)
    head = "| model | freq. | " + " | ".join(f"{_dataset_head(table, d)} ADE | FDE" for d in datasets) + " |"
    lines = [f"### {title}", "", head, "|---|---:|" + "---:|---:|" * len(datasets)]
    last = None
    for model, hz_label, cells in rows:
        parts = []
        for d in datasets:
            r = cells.get(d)
            if r is None:
                parts += ["—", "—"]
                continue
            a = _num(r["ade_mean"]) + ("" if r["ade_std"] is None or math.isnan(r["ade_std"])
                                       else f" ± {r['ade_std']:.3f}")
            f = _num(r["fde_mean"])
            if r["best"]:
                a, f = f"**{a}**", f"**{f}**"
            if r["diverged"]:
                a += f" †{r['diverged']}"
            parts += [a, f]
        lines.append(f"| {model if model != last else ''} | {hz_label} Hz | " + " | ".join(parts) + " |")
        last = model
    lines += ["", "Bold: the best mean ADE per model and dataset; † n: n diverged runs left out of the means."]
    return lines


def latex_escape(text: str) -> str:
    out = str(text)
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("$", r"\$"), ("#", r"\#"),
                 ("_", r"\_"), ("{", r"\{"), ("}", r"\}"), ("~", r"\textasciitilde{}"), ("^", r"\^{}")):
        out = out.replace(a, b) if a != "\\" else out.replace(a, "\x00")
    return out.replace("\x00", r"\textbackslash{}")


def layout_latex(table: pl.DataFrame, caption: str | None = None) -> str:
    """The paper-layout table as a LaTeX ``tabular`` (booktabs, multirow), ready to ``\\input``."""
    if table.height == 0:
        return ""
    datasets, rows = _wide(table)
    cols = "ll" + "cc" * len(datasets)
    lines = [f"% {latex_escape(caption)}" if caption else "% tsfreq report: paper layout",
             f"\\begin{{tabular}}{{@{{}}{cols}@{{}}}}", "\\toprule",
             "& & " + " & ".join(f"\\multicolumn{{2}}{{c}}{{\\textbf{{{latex_escape(_dataset_head(table, d))}}}}}"
                                 for d in datasets) + " \\\\",
             " ".join(f"\\cmidrule(lr){{{3 + 2 * i}-{4 + 2 * i}}}" for i in range(len(datasets))),
             "\\textbf{Model} & \\textbf{Freq.} & " + " & ".join("ADE$\\downarrow$ & FDE$\\downarrow$"
                                                              for _ in datasets) + " \\\\", "\\midrule"]
    models = list(dict.fromkeys(m for m, _, _ in rows))
    for i, model in enumerate(models):
        mine = [r for r in rows if r[0] == model]
        for j, (_, hz_label, cells) in enumerate(mine):
            parts = []
            for d in datasets:
                r = cells.get(d)
                if r is None or r["ade_mean"] is None:
                    parts += ["---", "---"]
                    continue
                a, f = _num(r["ade_mean"]), _num(r["fde_mean"])
                if r["best"]:
                    a, f = f"\\textbf{{{a}}}", f"\\textbf{{{f}}}"
                if r["ade_std"] is not None and not math.isnan(r["ade_std"]):
                    a += f"$\\pm${r['ade_std']:.3f}"
                if r["diverged"]:
                    a += "$^\\dagger$"
                parts += [a, f]
            head = f"\\multirow{{{len(mine)}}}{{*}}{{{latex_escape(model)}}}" if j == 0 else ""
            lines.append(f"{head} & {latex_escape(hz_label)}\\,Hz & " + " & ".join(parts) + " \\\\")
        if i < len(models) - 1:
            lines.append("\\midrule")
    lines += ["\\bottomrule", "\\end{tabular}", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- iteration-matched, paper form

ITERATION_COLUMNS = ("model", "dataset", "config", "updates", "ade", "fde", "vs_config", "vs_updates", "vs_ade",
                     "vs_fde", "delta_ade_pct")


def iteration_table(paired: pl.DataFrame) -> pl.DataFrame:
    """The paired table (:func:`tsfreq.training.harness.iteration.paired_table`) in the paper's columns."""
    schema = {c: (pl.String if c in ("model", "dataset", "config", "vs_config") else pl.Float64)
              for c in ITERATION_COLUMNS}
    if paired.height == 0:
        return pl.DataFrame(schema=schema)
    return paired.select(pl.col("model"), pl.col("dataset"), pl.col("config"), pl.col("updates"),
                         pl.col("ade_3s").alias("ade"), pl.col("fde_3s").alias("fde"), pl.col("vs_config"),
                         pl.col("vs_updates"), pl.col("vs_ade_3s").alias("vs_ade"), pl.col("vs_fde_3s").alias("vs_fde"),
                         pl.col("delta_ade_3s_pct").alias("delta_ade_pct")).cast(schema)  # type: ignore[arg-type]


def iteration_markdown(table: pl.DataFrame) -> list[str]:
    if table.height == 0:
        return []
    lines = ["### Iteration-matched comparison (3 s)", "",
             "| model | dataset | lower / intermediate config | updates | ADE | FDE | higher-frequency config | "
             "updates | ADE | FDE | Δ ADE |", "|---|---|---|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in table.iter_rows(named=True):
        a, f, va, vf = _num(r["ade"]), _num(r["fde"]), _num(r["vs_ade"]), _num(r["vs_fde"])
        if r["ade"] is not None and r["vs_ade"] is not None:
            if r["ade"] <= r["vs_ade"]:
                a, f = f"**{a}**", f"**{f}**"
            else:
                va, vf = f"**{va}**", f"**{vf}**"
        delta = "–" if r["delta_ade_pct"] is None else f"{r['delta_ade_pct']:+.2f}%"
        lines.append(f"| {r['model']} | {r['dataset']} | {r['config']} | {_num(r['updates'], 0)} | {a} | {f} | "
                     f"{r['vs_config']} | {_num(r['vs_updates'], 0)} | {va} | {vf} | {delta} |")
    return lines


def iteration_latex(table: pl.DataFrame) -> str:
    if table.height == 0:
        return ""
    lines = ["% tsfreq report: iteration-matched comparison", "\\begin{tabular}{@{}llcccccccc@{}}", "\\toprule",
             "\\textbf{Model} & \\textbf{Dataset} & \\textbf{Lower / intermediate config} & \\textbf{Updates} & "
             "\\textbf{ADE} & \\textbf{FDE} & \\textbf{Higher-frequency config} & \\textbf{Updates} & \\textbf{ADE} & "
             "\\textbf{FDE} & \\textbf{$\\Delta$ ADE} \\\\", "\\midrule"]
    lines[1] = "\\begin{tabular}{@{}lllrcclrccr@{}}"
    for r in table.iter_rows(named=True):
        a, f, va, vf = _num(r["ade"]), _num(r["fde"]), _num(r["vs_ade"]), _num(r["vs_fde"])
        if r["ade"] is not None and r["vs_ade"] is not None:
            if r["ade"] <= r["vs_ade"]:
                a, f = f"\\textbf{{{a}}}", f"\\textbf{{{f}}}"
            else:
                va, vf = f"\\textbf{{{va}}}", f"\\textbf{{{vf}}}"
        delta = "---" if r["delta_ade_pct"] is None else f"${r['delta_ade_pct']:+.2f}\\%$"
        cfg = latex_escape(r["config"]).replace(" x ", " $\\times$ ")
        vs_cfg = latex_escape(r["vs_config"]).replace(" x ", " $\\times$ ")
        lines.append(f"{latex_escape(r['model'])} & {latex_escape(r['dataset'])} & {cfg} & {_num(r['updates'], 0)} & "
                     f"{a} & {f} & {vs_cfg} & {_num(r['vs_updates'], 0)} & {va} & {vf} & {delta} \\\\")
    lines += ["\\bottomrule", "\\end{tabular}", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- the published numbers


def paper_numbers() -> pl.DataFrame:
    """The study paper's published numbers (``paper_numbers.csv``; ``source`` cites table and row).

    ``table``: ``future_3s``, ``future_5s`` or ``iteration_matched``; ``hz`` is null for the
    rows the paper compacts into a frequency range (``hz_label`` 18-20), whose values are
    then ranges (``ade_range``/``fde_range``) where the paper gives one.
    """
    text = resources.files("tsfreq.training.harness").joinpath(PAPER_FILE).read_text()
    import io

    return pl.read_csv(io.StringIO(text), schema_overrides={"hz_label": pl.String, "ade_range": pl.String,
                                                            "fde_range": pl.String, "source": pl.String},
                       infer_schema_length=None)


COMPARE_SCHEMA: dict[str, Any] = {
    "table": pl.String, "model": pl.String, "dataset": pl.String, "hz": pl.Float64, "metric": pl.String,
    "paper": pl.Float64, "paper_std": pl.Float64, "ours": pl.Float64, "ours_lo": pl.Float64, "ours_hi": pl.Float64,
    "ours_seeds": pl.Int64, "diff": pl.Float64, "diff_pct": pl.Float64, "paper_in_interval": pl.Boolean,
    "source": pl.String,
}


def compare_paper(summary: pl.DataFrame, intervals: dict[tuple[str, str, float, str], tuple[float, float]] | None = None,
                  schedule: str = SCHEDULE_EPOCHS) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(per-frequency comparison, best-frequency comparison) of the reproduction against the paper.

    Matched on the registry model name (``model_name``, else the label), the dataset and the
    frequency, for the main ``schedule`` runs. ``intervals``: (model name, dataset, hz,
    metric) -> the reproduction mean's 95% interval, where per-anchor files give one.
    """
    paper = paper_numbers().filter(pl.col("table").is_in(["future_3s", "future_5s"]) & pl.col("hz").is_not_null())
    ours = summary.filter(pl.col("schedule") == schedule)
    if "model_name" not in ours.columns:
        ours = ours.with_columns(pl.col("model").alias("model_name"))
    ours = ours.with_columns(pl.coalesce("model_name", "model").alias("model_key"))
    rows = []
    for p in paper.iter_rows(named=True):
        tag = f"{int(p['horizon_s'])}s"
        mine = ours.filter((pl.col("model_key") == p["model"]) & (pl.col("dataset") == p["dataset"])
                           & ((pl.col("hz") - float(p["hz"])).abs() < 1e-9))
        if mine.height == 0:
            continue
        r = mine.row(0, named=True)
        for kind, paper_value, paper_std in (("ade", p["ade"], p["ade_std"]), ("fde", p["fde"], None)):
            metric = f"{kind}_{tag}"
            value = r.get(f"{metric}_mean")
            if paper_value is None or value is None:
                continue
            lo, hi = (intervals or {}).get((p["model"], p["dataset"], float(p["hz"]), metric), (None, None))
            rows.append({"table": p["table"], "model": p["model"], "dataset": p["dataset"], "hz": float(p["hz"]),
                         "metric": metric, "paper": float(paper_value), "paper_std": paper_std, "ours": value,
                         "ours_lo": lo, "ours_hi": hi, "ours_seeds": r["seeds"], "diff": value - float(paper_value),
                         "diff_pct": 100.0 * (value - float(paper_value)) / float(paper_value),
                         "paper_in_interval": None if lo is None or hi is None else bool(lo <= float(paper_value) <= hi),
                         "source": p["source"]})
    per_hz = pl.DataFrame(rows, schema=COMPARE_SCHEMA)
    best_rows = []
    for (table, model, dataset), group in per_hz.filter(pl.col("metric").str.starts_with("ade_")).group_by(
            ["table", "model", "dataset"], maintain_order=True):
        published = paper.filter((pl.col("table") == table) & (pl.col("model") == model)
                                 & (pl.col("dataset") == dataset))
        paper_best = published.sort("ade")["hz"][0]
        ours_best = group.sort("ours")["hz"][0]
        best_rows.append({"table": table, "model": model, "dataset": dataset, "paper_best_hz": float(paper_best),
                          "ours_best_hz": float(ours_best), "same": abs(paper_best - ours_best) < 1e-9,
                          "frequencies_compared": group.height})
    best = pl.DataFrame(best_rows, schema={"table": pl.String, "model": pl.String, "dataset": pl.String,
                                           "paper_best_hz": pl.Float64, "ours_best_hz": pl.Float64,
                                           "same": pl.Boolean, "frequencies_compared": pl.Int64})
    return per_hz, best


def compare_markdown(per_hz: pl.DataFrame, best: pl.DataFrame) -> list[str]:
    lines = ["", "## Beside the paper", ""]
    if per_hz.height == 0:
        return [*lines, "No (model, dataset, frequency) of these results is in the paper's tables (its datasets: " "waymo, nuscenes, pave; its models: " + ", ".join(MODEL_NAMES) + ")."]
    lines += ["Paper: its published mean (± std over its runs where given); ours: the mean over seeds with its 95% "
              "interval (scenes and seeds resampled) where per-anchor files give one; Δ = ours − paper.", "",
              "| table | model | dataset | hz | metric | paper | ours [95%] | Δ | Δ % | paper in interval | source |",
              "|---|---|---|---:|---|---:|---:|---:|---:|---|---|"]
    for r in per_hz.iter_rows(named=True):
        paper = _num(r["paper"]) + ("" if r["paper_std"] is None else f" ± {r['paper_std']:.3f}")
        ours = _num(r["ours"]) + ("" if r["ours_lo"] is None else f" [{r['ours_lo']:.3f}, {r['ours_hi']:.3f}]")
        inside = "–" if r["paper_in_interval"] is None else ("yes" if r["paper_in_interval"] else "no")
        lines.append(f"| {r['table']} | {r['model']} | {r['dataset']} | {r['hz']:g} | {r['metric']} | {paper} | "
                     f"{ours} | {r['diff']:+.3f} | {r['diff_pct']:+.2f}% | {inside} | {r['source']} |")
    lines += ["", "| table | model | dataset | paper's best hz | ours | same | frequencies compared |",
              "|---|---|---|---:|---:|---|---:|"]
    for r in best.iter_rows(named=True):
        lines.append(f"| {r['table']} | {r['model']} | {r['dataset']} | {r['paper_best_hz']:g} | "
                     f"{r['ours_best_hz']:g} | {'yes' if r['same'] else 'no'} | {r['frequencies_compared']} |")
    return lines
