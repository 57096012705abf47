"""``tsfreq report --html``: the whole report as one self-contained HTML page.

The page needs no server and no network: styles are inline, every figure is embedded as a
``data:`` PNG, and nothing is fetched. It holds the best frequencies with their verdicts,
the paired evidence, the paper-layout tables (and the paper comparison when asked), the
baselines, every figure, the configs the runs were trained with, and the provenance
(tsfreq and torch versions, train/val manifest hashes, config hashes, codebook hashes where
a config names one). A short inline script records, on load, how many figures decoded
(``data-figures-rendered`` of ``<body>``) and any script error (``data-errors``), so a
headless browser can check the page.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path
from typing import Any

import polars as pl

from tsfreq import __version__
from tsfreq.io import atomic_write_bytes

STYLE = """
body{font:14px/1.45 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#1d232a;background:#fff}
main{max-width:1180px;margin:0 auto;padding:24px}
h1{font-size:24px;margin:0 0 4px}h2{font-size:19px;margin:28px 0 8px;border-bottom:1px solid #dde3ea;padding-bottom:4px}
h3{font-size:15px;margin:18px 0 6px}
table{border-collapse:collapse;margin:6px 0 14px;font-size:13px}
th,td{border:1px solid #dde3ea;padding:3px 8px;text-align:right;white-space:nowrap}
th{background:#f3f6f9}td.l,th.l{text-align:left}
.better{color:#0a7a32;font-weight:600}.worse{color:#b3261e;font-weight:600}.same{color:#5f6b76}
.best{font-weight:700;background:#fff6d6}
figure{display:inline-block;margin:8px 12px 8px 0;vertical-align:top}
figure img{max-width:560px;border:1px solid #dde3ea}figcaption{font-size:12px;color:#5f6b76}
pre{background:#f6f8fa;padding:8px;overflow:auto;font-size:12px;max-height:420px}
.muted{color:#5f6b76}details{margin:6px 0}
"""

CHECK = """
window.__errors=[];window.addEventListener('error',function(e){window.__errors.push(String(e.message||e));
document.body.dataset.errors=window.__errors.join(' | ');});
window.addEventListener('load',function(){var imgs=document.querySelectorAll('img');var ok=0;
for(var i=0;i<imgs.length;i++){if(imgs[i].complete&&imgs[i].naturalWidth>0){ok++;}}
document.body.dataset.figures=String(imgs.length);document.body.dataset.figuresRendered=String(ok);
document.body.dataset.errors=window.__errors.join(' | ');});
"""


def _e(value: Any) -> str:
    return html.escape("" if value is None else str(value))


def _num(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return _e(value)


def _verdict(word: Any) -> str:
    if word is None:
        return "–"
    cls = {"better": "better", "worse": "worse"}.get(str(word), "same")
    return f'<span class="{cls}">{_e(word)}</span>'


def _table(head: list[str], rows: list[list[str]], left: int = 0) -> str:
    """An HTML table; cells are already escaped HTML; the first ``left`` columns align left."""
    th = "".join(f'<th class="{"l" if i < left else ""}">{h}</th>' for i, h in enumerate(head))
    body = "".join("<tr>" + "".join(f'<td class="{"l" if i < left else ""}">{c}</td>' for i, c in enumerate(r))
                   + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _pct(value: Any) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:+.2f}%"


def _best_section(best: pl.DataFrame) -> str:
    rows = []
    for r in best.iter_rows(named=True):
        rule = r.get("tie_rule")
        best_set = ", ".join(str(r.get("best_set") or "").split()) + " Hz" if rule == "paired bootstrap" else "–"
        rows.append([_e(r["dataset"]), _e(r["model"]), _e(r["schedule"]), _e(f"{r['params']:,}"),
                     f"<b>{_e(r.get('hz_label') or r['best_hz'])}</b>", _e(r["metric"]), _num(r["value"]),
                     _num(r["std"]), _e(r["seeds"]), _e(best_set), _verdict(r.get("vs_highest")),
                     _num(r.get("cv_ade_3s")), _e(rule)])
    return "<h2>Best frequency</h2>" + _table(
        ["dataset", "model", "schedule", "params", "best hz", "metric", "mean", "std", "seeds", "best set",
         "vs highest", "CV ADE@3s", "tie rule"], rows, 3)


def _evidence_section(evidence: pl.DataFrame, notes: list[str]) -> str:
    if evidence.height == 0 and not notes:
        return ""
    out = ["<h2>Paired evidence on the shared val anchors</h2>",
           '<p class="muted">Δ: mean error at f minus at the reference, in percent of the reference, with a 95% '
           "interval from a paired bootstrap over scenes and seeds. <b>better</b> / <b>worse</b>: the whole "
           "interval on one side of zero.</p>"]
    for key, group in evidence.group_by(["dataset", "model", "schedule"], maintain_order=True):
        rows = []
        for hz in sorted(set(group["hz"].to_list())):
            cells = [_e(f"{hz:g}")]
            for vs in ("highest", "best"):
                pick = group.filter(((pl.col("hz") - hz).abs() < 1e-9) & (pl.col("vs") == vs))
                if pick.height == 0:
                    cells += ["–", "–"]
                    continue
                r = pick.row(0, named=True)
                if r["verdict"] in ("reference", "best"):
                    cells += ["–", _e(r["verdict"])]
                else:
                    cells += [f"{_pct(r['diff_pct'])} [{_pct(r['lo_pct'])}, {_pct(r['hi_pct'])}]",
                              _verdict(r["verdict"])]
            first = group.filter((pl.col("hz") - hz).abs() < 1e-9).row(0, named=True)
            cells.insert(1, _e(first["seeds"]))
            cells.insert(2, _e(f"{first['anchors']} ({first['scenes'] if first['scenes'] is not None else '–'})"))
            rows.append(cells)
        out.append(f"<h3>{_e(' · '.join(str(k) for k in key))}</h3>")
        out.append(_table(["hz", "seeds", "anchors (scenes)", "Δ vs highest [95%]", "verdict", "Δ vs best [95%]",
                           "verdict"], rows))
    out += [f'<p class="muted">{_e(n)}</p>' for n in notes]
    return "".join(out)


def _layout_section(layouts: list[tuple[str, float, pl.DataFrame]]) -> str:
    from tsfreq.training.harness.paper import _dataset_head, _wide

    if not layouts:
        return ""
    out = ["<h2>Paper layout</h2>"]
    for schedule, h, table in layouts:
        datasets, rows = _wide(table)
        head = ["model", "freq."] + [x for d in datasets for x in (f"{_e(_dataset_head(table, d))} ADE", "FDE")]
        body = []
        for model, hz_label, cells in rows:
            line = [_e(model), _e(f"{hz_label} Hz")]
            for d in datasets:
                r = cells.get(d)
                if r is None:
                    line += ["—", "—"]
                    continue
                a = _num(r["ade_mean"]) + ("" if r["ade_std"] is None or math.isnan(r["ade_std"])
                                           else f" ± {r['ade_std']:.3f}")
                f = _num(r["fde_mean"])
                if r["diverged"]:
                    a += f" †{r['diverged']}"
                if r["best"]:
                    a, f = f'<span class="best">{a}</span>', f'<span class="best">{f}</span>'
                line += [a, f]
            body.append(line)
        out.append(f"<h3>{h:g}-second prediction · {_e(schedule)}</h3>" + _table(head, body, 2))
    return "".join(out)


def _frame_section(title: str, frame: pl.DataFrame | None, left: int = 3) -> str:
    if frame is None or frame.height == 0:
        return ""
    rows = [[_num(v) for v in r] for r in frame.iter_rows()]
    return f"<h2>{_e(title)}</h2>" + _table([_e(c) for c in frame.columns], rows, left)


def _figures(plots: list[Path]) -> str:
    if not plots:
        return ""
    out = ["<h2>Figures</h2>"]
    for path in plots:
        data = base64.b64encode(Path(path).read_bytes()).decode()
        out.append(f'<figure><img alt="{_e(path.name)}" src="data:image/png;base64,{data}">'
                   f"<figcaption>{_e(path.name)}</figcaption></figure>")
    return "".join(out)


def _codebooks(value: Any, found: dict[str, str], key: str = "") -> None:
    """Collect ``codebook``-named entries (paths and hashes) anywhere in a config record."""
    if isinstance(value, dict):
        for k, v in value.items():
            _codebooks(v, found, f"{key}.{k}" if key else str(k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _codebooks(v, found, f"{key}[{i}]")
    elif "codebook" in key.lower() and value is not None:
        found[key] = str(value)


def _provenance(runs: pl.DataFrame, sources: list[str]) -> str:
    out = ["<h2>Config and provenance</h2>", "<h3>Results files</h3><ul>"]
    out += [f"<li><code>{_e(s)}</code></li>" for s in sources]
    out.append("</ul>")
    versions = []
    for col in ("tsfreq_version", "torch_version", "device"):
        if col in runs.columns:
            versions.append(f"{col}: {', '.join(sorted(str(v) for v in runs[col].drop_nulls().unique()))}")
    out.append(f"<p>report written by tsfreq {_e(__version__)}; runs: {_e('; '.join(versions))}</p>")
    cols: list[str] = [c for c in ("dataset", "model", "schedule", "hz_label", "seed", "run_id", "train_hash", "val_hash",
                        "config_hash", "anchors_sha256") if c in runs.columns]
    rows = [[_e(v if not isinstance(v, str) or len(v) < 20 else v[:16] + "…") for v in r]
            for r in runs.select(cols).sort(cols[:5]).iter_rows()]
    out.append("<details><summary>every run: manifest, config and per-anchor hashes</summary>"
               + _table(cols, rows, len(cols)) + "</details>")
    codebooks: dict[str, str] = {}
    if "config" in runs.columns:
        out.append("<h3>Configs</h3>")
        for (model, config_hash), group in runs.group_by(["model", "config_hash"], maintain_order=True):
            text = group["config"].drop_nulls()
            if text.len() == 0:
                continue
            record = json.loads(text[0])
            _codebooks(record, codebooks)
            out.append(f"<details><summary>{_e(model)} · config {_e(str(config_hash)[:16])}</summary>"
                       f"<pre>{_e(json.dumps(record, indent=2, sort_keys=True))}</pre></details>")
    if codebooks:
        out.append("<h3>Codebooks</h3>" + _table(["config key", "value"],
                                                 [[_e(k), f"<code>{_e(v)}</code>"] for k, v in codebooks.items()], 2))
    return "".join(out)


def write_page(path: Path, *, source: list[str], runs: pl.DataFrame, best: pl.DataFrame, evidence: pl.DataFrame,
               notes: list[str], markdown_text: str, plots: list[Path],
               layouts: list[tuple[str, float, pl.DataFrame]], iteration: pl.DataFrame | None,
               compared: tuple[pl.DataFrame, pl.DataFrame] | None, baselines: pl.DataFrame | None) -> Path:
    """Write the report page to ``path`` (atomically) and return it."""
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             "<title>tsfreq report</title>", f"<style>{STYLE}</style>", f"<script>{CHECK}</script>",
             "</head><body><main>",
             "<h1>Frequency response</h1>",
             f'<p class="muted">{_e(len(source))} results file(s), {runs.height} run(s); '
             f"tsfreq {_e(__version__)}.</p>",
             _best_section(best), _evidence_section(evidence, notes), _figures(plots), _layout_section(layouts),
             _frame_section("Iteration-matched comparison (3 s)", iteration, 3)]
    if compared is not None:
        parts.append(_frame_section("Beside the paper: per frequency", compared[0].drop("source"), 3))
        parts.append(_frame_section("Beside the paper: best frequency", compared[1], 3))
    if baselines is not None and baselines.height:
        keep = [c for c in ("dataset", "contract", "model", "ade_3s", "fde_3s", "ade_5s", "fde_5s")
                if c in baselines.columns]
        parts.append(_frame_section("Baselines (same val anchors)", baselines.select(keep).sort(keep[:3]), 3))
    parts.append(_provenance(runs, source))
    parts.append(f"<details><summary>the Markdown report</summary><pre>{_e(markdown_text)}</pre></details>")
    parts.append("</main></body></html>")
    atomic_write_bytes(path, "\n".join(parts).encode())
    return path
