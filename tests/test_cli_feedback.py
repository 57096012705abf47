"""A newcomer's CLI: progress, --json everywhere, 80-column tables, forgiving inputs, readable plots."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

from tsfreq.cli import app
from tsfreq.commands import shell

runner = CliRunner()


def invoke(*args: str):  # type: ignore[no-untyped-def]
    return runner.invoke(app, list(args))


# --------------------------------------------------------------------------- inputs


@pytest.mark.parametrize(("text", "hint"), [("2-20", "2,4,...,20"), ("2-7", "2,3,...,7"), ("1:10", "1,2,...,10"),
                                            ("5-10", "5,10")])
def test_a_dash_range_suggests_the_list_form(text: str, hint: str) -> None:
    from tsfreq.errors import OptionError

    with pytest.raises(OptionError, match=f"try --hz {hint.replace('.', '[.]')}$"):
        shell.parse_hz_text(text)
    assert shell.parse_hz_text("2,4,...,8") == [2.0, 4.0, 6.0, 8.0]


def test_build_manifest_with_a_dash_range_is_one_line_and_writes_nothing(tmp_path: Path) -> None:
    result = invoke("build-manifest", "-d", "pave", "--hz", "2-20", "--out", str(tmp_path / "m"))
    assert result.exit_code == 2
    assert "try --hz 2,4,...,20" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "m").exists()


def test_the_golden_card_folder_is_refused_as_out(tmp_path: Path) -> None:
    cards = tmp_path / "manifests"
    cards.mkdir()
    (cards / "pave.card.json").write_text("{}")
    for command in (["index", "-d", "pave"], ["build-manifest", "-d", "pave", "--hz", "4"]):
        result = invoke(*command, "--out", str(cards))
        assert result.exit_code == 2, result.output
        assert "golden cards" in result.output
    assert sorted(p.name for p in cards.iterdir()) == ["pave.card.json"]


def test_the_default_out_is_tsfreq_out(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    result = invoke("index", "-d", "pave", "--json")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "tsfreq-out" / "timeline").is_dir()
    assert not (tmp_path / "manifests").exists()


# --------------------------------------------------------------------------- progress


def test_adapters_report_indexing_progress_per_shard_and_stage() -> None:
    from tsfreq.adapters import index_dataset
    from tsfreq.adapters.base import index_progress
    from tsfreq.sample_data import bundled_root

    seen: list[tuple[str, int, int | None, int]] = []
    with index_progress(lambda *event: seen.append(event)):
        result = index_dataset("waymo", bundled_root("waymo"))
    shards = [e for e in seen if e[0] == "reading shards"]
    assert shards[0][1:3] == (0, shards[0][2]) and shards[-1][1] == shards[-1][2] >= 1
    assert [e[1] for e in shards] == list(range(len(shards)))  # one report per shard, no per-row calls
    assert seen[-1] == ("indexed", 0, None, result.timeline.num_rows)
    seen.clear()
    with index_progress(lambda *event: seen.append(event)):
        index_dataset("pave", bundled_root("pave"))  # the shared tail reports stages for every adapter
    assert seen[0][0] == "finding inputs" and seen[-1][0] == "indexed"


def test_no_hook_no_progress_and_the_manifest_bytes_do_not_depend_on_it(tmp_path: Path) -> None:
    from tsfreq.adapters.base import index_progress, report_progress

    report_progress("nobody listens")  # no hook set: a no-op
    a = invoke("build-manifest", "-d", "pave", "--hz", "4", "-m", "e2edriver", "--out", str(tmp_path / "a"),
               "--quiet")
    with index_progress(lambda *event: None):
        b = invoke("build-manifest", "-d", "pave", "--hz", "4", "-m", "e2edriver", "--out", str(tmp_path / "b"))
    assert a.exit_code == b.exit_code == 0
    rel = "dataset=pave/model=e2edriver/split=train/hz=4/manifest.parquet"
    assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()


def test_the_progress_display_shows_stage_counts_and_eta(monkeypatch: pytest.MonkeyPatch) -> None:
    from tsfreq.manifests.builder import PartitionSummary

    sink = io.StringIO()
    monkeypatch.setattr(shell, "console", Console(file=sink, force_terminal=True, width=120))
    assert shell.progress_enabled(quiet=False) and not shell.progress_enabled(quiet=True)
    assert not shell.progress_enabled(quiet=False, as_json=True)
    with shell.build_progress(True) as shown:
        shown.index_hook("reading shards", 2, 4, 300)
        shown.progress.refresh()
        shown.partition(PartitionSummary("dataset=x/model=m/split=train/hz=2", "x", "m", "train", "2", 7, 1, "h", {}))
        shown.progress.refresh()
    text = sink.getvalue()
    assert "indexing: reading shards, 300 frames" in text and "2/4" in text and "eta" in text
    assert "writing: 1 partitions (7 anchors)" in text
    assert shown.frames == 300 and shown.partitions == 1


def test_progress_is_off_when_stderr_is_not_a_terminal(tmp_path: Path) -> None:
    result = invoke("index", "-d", "pave", "--out", str(tmp_path))
    assert result.exit_code == 0
    assert "indexing:" not in result.output


# --------------------------------------------------------------------------- --json


def _one_json(result: Any) -> Any:
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)  # the whole of stdout is one document


def test_json_on_sample_data_plot_and_report(tmp_path: Path, pave_build: Any) -> None:
    pytest.importorskip("matplotlib")
    doc = _one_json(invoke("sample-data", "-d", "pave", "--out", str(tmp_path / "s"), "--json"))
    assert doc == {"dataset": "pave", "path": doc["path"]} and Path(doc["path"]).is_dir()
    doc = _one_json(invoke("plot", str(pave_build.out), "--to", str(tmp_path / "p"), "--json"))
    assert doc["plots"] and all(Path(p).is_file() for p in doc["plots"])
    results = _results_file(tmp_path / "results.parquet")
    doc = _one_json(invoke("report", str(results), "--to", str(tmp_path / "r"), "--json"))
    assert Path(doc["markdown"]).is_file() and len(doc["plots"]) == 3 + 1  # + the per-dataset response figure
    assert len(doc["response_plots"]) == 1
    best = {row["model"]: row for row in doc["best"]}
    assert best["toy-w64"]["best_hz"] == 6.0 and best["toy-w64"]["hz_label"] == "6"
    assert best["toy-w64"]["tie"] is False and best["toy-w64"]["beats_cv"] is True


def test_every_result_printing_command_has_json() -> None:
    import typer.main

    click_app = typer.main.get_command(app)
    ctx = click_app.make_context("tsfreq", ["--help"], resilient_parsing=True)  # type: ignore[attr-defined]
    missing = []
    for name in ("index", "build-manifest", "verify", "sample-data", "contracts", "stats", "query", "plan-iterations",
                 "plot", "release", "sweep", "report", "toy", "models"):
        command = click_app.get_command(ctx, name)  # type: ignore[attr-defined]
        assert command is not None, name
        if "--json" not in {o for p in command.params for o in p.opts}:
            missing.append(name)
    assert missing == []


def _results_file(path: Path) -> Path:
    """A small sweep results file: two widths, five frequencies, three seeds, a constant-velocity row."""
    import polars as pl

    rows = []
    for model, params, base in (("toy-w16", 290_000, 2.0), ("toy-w64", 4_570_000, 1.6)):
        for hz in (2.0, 4.0, 6.0, 8.0, 10.0):
            for seed in (0, 1, 2):
                ade = base + 0.02 * (hz - 6.0) ** 2 + 0.05 * seed
                rows.append({"dataset": "toy", "model": model, "schedule": "steps", "hz": hz, "hz_label": f"{hz:g}",
                             "seed": seed, "steps": 100, "params": params, "train_rows": int(40 * hz),
                             "ade_3s": ade, "fde_3s": 2 * ade, "diverged": False, "contract": "toy-bev",
                             "val_hash": "v"})
    rows.append({"dataset": "toy", "model": "constant-velocity", "schedule": "baseline", "hz": 10.0,
                 "hz_label": "10", "seed": 0, "steps": 0, "params": 0, "train_rows": 0, "ade_3s": 2.4,
                 "fde_3s": 4.9, "diverged": False, "contract": "toy-bev", "val_hash": "v"})
    pl.DataFrame(rows).write_parquet(path)
    return path


# --------------------------------------------------------------------------- 80 columns


def _lines_at(monkeypatch: pytest.MonkeyPatch, width: int, *args: str) -> list[str]:
    monkeypatch.setenv("COLUMNS", str(width))
    monkeypatch.setattr(shell.out_console, "width", width)
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    return result.stdout.splitlines()


@pytest.mark.parametrize("width", [80, 200])
def test_default_tables_fit_80_columns(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, pave_build: Any,
                                       width: int) -> None:
    """At 80 columns nothing is wider; on a 200-column terminal the default views still need no more than 80."""
    out = str(pave_build.out)
    monkeypatch.chdir(tmp_path)  # short output paths: the check is about tables, not about where tmp lives
    views = [("stats", out), ("verify", out), ("build-manifest", "-d", "pave", "--hz", "2,4", "--out", f"m{width}")]
    for view in views:
        lines = _lines_at(monkeypatch, width, *view)
        assert lines and max(len(line) for line in lines) <= 80, (view, max(lines, key=len))
    wide = _lines_at(monkeypatch, 200, "stats", out, "--wide")
    assert max(len(line) for line in wide) > 80 and any("snap" in line for line in wide)
    built = _lines_at(monkeypatch, 200, "build-manifest", "-d", "pave", "--hz", "2", "--out", "w", "--wide")
    assert any("content hash" in line for line in built)


@pytest.mark.parametrize("width", [80, 200])
def test_models_fits_80_columns(monkeypatch: pytest.MonkeyPatch, width: int) -> None:
    pytest.importorskip("torch")
    lines = _lines_at(monkeypatch, width, "models")
    assert max(len(line) for line in lines) <= 80, max(lines, key=len)
    assert any("tiny-ssr" in line for line in lines) and not any("(contract " in line for line in lines)
    wide = _lines_at(monkeypatch, 200, "models", "--wide")
    assert any("(contract tiny-ssr)" in line for line in wide)


# --------------------------------------------------------------------------- plots


def test_a_few_long_gaps_are_set_apart_and_many_are_kept() -> None:
    from tsfreq.manifests.stats import clip_outliers

    gaps = np.array([100.0] * 50 + [4400.0])
    shown, upper, beyond = clip_outliers(gaps, 100.0)
    assert beyond == 1 and upper == 400.0 and shown.max() == 100.0 and len(shown) == 50
    bimodal = np.array([100.0] * 10 + [1000.0] * 10)  # not outliers: half the gaps
    shown, upper, beyond = clip_outliers(bimodal, 100.0)
    assert beyond == 0 and len(shown) == 20 and upper == 1000.0


def test_every_series_gets_its_own_colour_and_marker() -> None:
    pytest.importorskip("matplotlib")
    from tsfreq.manifests.stats import series_style

    styles = [series_style(i) for i in range(12)]
    assert len({s["color"] for s in styles}) == 12 and len({s["marker"] for s in styles}) == 12
    assert len({(s["color"], s["marker"], s["linestyle"]) for s in map(series_style, range(60))}) == 60


def test_the_plots_put_the_legend_outside_and_mark_the_optimum(tmp_path: Path, pave_build: Any,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from tsfreq.manifests.stats import plot_stats, stats_session
    from tsfreq.training.harness.report import write_report

    legends: list[Any] = []
    saved = Figure.savefig

    def spy(self: Figure, *args: Any, **kwargs: Any) -> None:
        for ax in self.axes:
            legend = ax.get_legend()
            if legend is not None:
                legends.append((ax, legend))
        saved(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    with stats_session(pave_build.out) as con:
        plot_stats(con, tmp_path / "p")
    results = _results_file(tmp_path / "results.parquet")
    write_report(results, tmp_path / "r")
    assert len(legends) >= 5
    for ax, legend in legends:
        anchor = legend.get_bbox_to_anchor().transformed(ax.transAxes.inverted())
        assert anchor.x0 > 1.0, "the legend sits right of the axes, outside the data"
    labels = [t.get_text() for _, legend in legends for t in legend.get_texts()]
    assert any(label.startswith("best: 6 Hz") for label in labels)
    assert any("constant velocity" in label for label in labels)


def test_toy_and_its_json(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    doc = _one_json(invoke("toy", "--out", str(tmp_path / "toy"), "--quick", "--widths", "16", "--hz", "2,5",
                           "--seeds", "0", "--schedule", "steps", "--steps", "4", "--synthetic-scenarios", "2", "--json"))
    assert doc["sweep"]["ran"] and Path(doc["report"]).is_file() and doc["val_anchors"] > 0
    assert [row["model"] for row in doc["best"]] == ["toy-bev@w16"] and doc["best"][0]["best_hz"] in (2.0, 5.0)
    result = invoke("toy", "--out", str(tmp_path / "toy"), "--quick", "--hz", "2-10")
    assert result.exit_code == 2 and "try --hz 2,4,...,10" in result.output
