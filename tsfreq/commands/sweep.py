"""``tsfreq sweep``, ``tsfreq report`` and ``tsfreq toy`` (registered by tsfreq.cli)."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path
from typing import Annotated, Any

import typer

from tsfreq.commands.shell import ExecutorOpt, JsonOpt, QuietOpt


def _floats(text: str) -> tuple[float, ...]:
    from tsfreq.commands.shell import parse_hz_text

    return tuple(parse_hz_text(text))


def csv_rows(path: Path) -> list[dict[str, Any]]:
    """A report CSV (best.csv) as JSON-ready rows, typed as Polars reads it (labels stay text)."""
    import math

    import polars as pl

    frame = pl.read_csv(path, schema_overrides={"hz_label": pl.String}, infer_schema_length=None)
    rows = frame.to_dicts()
    for row in rows:
        for key, value in row.items():
            if isinstance(value, float) and not math.isfinite(value):
                row[key] = None
    return rows


def report_record(files: Any) -> dict[str, Any]:
    """What ``report --json`` prints: every file written and the best-frequency rows."""
    record: dict[str, Any] = {key: (None if value is None else [str(p) for p in value] if isinstance(value, list) else str(value))
              for key, value in asdict(files).items()}
    record["best"] = csv_rows(files.best_csv)
    return record


def _ints(text: str, option: str) -> tuple[int, ...]:
    from tsfreq.errors import OptionError

    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise OptionError(f"{option} {text!r}: expected comma-separated integers") from None
    if not values:
        raise OptionError(f"{option}: no value given")
    return values


def _with_anchors(url: Any, local: Path) -> Path:
    """Download the per-anchor files a results file at ``url`` points to, beside its local copy ``local``."""
    from tsfreq.storage import read_bytes, url_join
    from tsfreq.training.harness.evidence import anchor_path
    from tsfreq.training.harness.results import read_results

    base = str(url).rstrip("/").rsplit("/", 1)[0]
    for row in read_results(local):
        rel = row.get("anchors_path")
        if not rel:
            continue
        target = anchor_path(local, row)  # refuses a path that leaves the anchors folder
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(read_bytes(url_join(base, *str(rel).split("/"))))
    return local


def _print_search(result: Any, as_json: bool) -> None:
    from tsfreq.commands.shell import emit_json, out_console

    if as_json:
        emit_json(json.loads(result.report_json.read_text()))
        return
    for g in result.groups:
        answer = "–" if g.answer is None else f"{g.answer:g} Hz"
        out_console.print(f"{g.dataset} {g.model}: {answer} (set {', '.join(f'{h:g}' for h in g.answer_set)}); "
                          f"{g.updates:,} of the full sweep's {g.full_updates:,} updates ({g.update_share:.1%}); "
                          f"{g.stopped}", highlight=False, soft_wrap=True)
    out_console.print(f"{result.ran} run(s) done, {result.skipped} already finished; search report: "
                      f"{result.report_md}", highlight=False, soft_wrap=True)


def register(app: typer.Typer) -> None:
    """Add ``sweep``, ``report`` and ``toy`` to ``app``."""

    @app.command()
    def sweep(
        config: Annotated[Path, typer.Argument(help="Sweep config TOML (see tsfreq.training.harness.config)")],
        quiet: QuietOpt = False,
        rerun_diverged: Annotated[bool, typer.Option(
            "--rerun-diverged", help="Run again the runs a previous call marked diverged")] = False,
        executor: ExecutorOpt = "local",
        cpus_per_run: Annotated[float | None, typer.Option(
            "--cpus-per-run", help="Ray: CPUs each run requests (default: the config's threads, else 1)")] = None,
        gpus_per_run: Annotated[float | None, typer.Option(
            "--gpus-per-run", help="Ray: GPUs each run requests (default: 1 on a CUDA device, else 0)")] = None,
        search: Annotated[str | None, typer.Option(
            "--search", help="racing: successive halving over the frequencies (the config's [search] table "
                             "tunes it); full: the whole sweep even when the config has a [search] table")] = None,
        dry_run: Annotated[bool, typer.Option(
            "--dry-run", help="Print the plan (runs, global batch, accumulation, updates per epoch per frequency, "
                              "iteration-matched pairs) and train nothing")] = False,
        world_size: Annotated[int | None, typer.Option(
            "--world-size", help="--dry-run: plan for this many devices (default: this launch's)")] = None,
        as_json: JsonOpt = False,
    ) -> None:
        """Train every (dataset, model, hz, seed) of CONFIG and append one row per run to its results file.

        Under ``torchrun --nproc_per_node N -m tsfreq sweep CONFIG`` every run is trained
        data-parallel over the N processes and rank 0 writes the results (docs/scale.md).
        """
        from tsfreq.commands.shell import console, emit_json, out_console, run_guarded

        if dry_run:
            def plan_only() -> Any:
                from tsfreq.training.harness import load_config
                from tsfreq.training.harness.plan import dry_run as make_plan

                return make_plan(load_config(config), world_size)

            plan = run_guarded(plan_only)
            if as_json:
                emit_json(plan)
            else:
                from tsfreq.training.harness.plan import format_plan

                out_console.print(format_plan(plan), highlight=False, soft_wrap=True, markup=False)
            return

        def work():
            from tsfreq.errors import OptionError
            from tsfreq.training.harness.config import load_config
            from tsfreq.training.harness.sweep import run_sweep

            resources = {k: v for k, v in (("num_cpus", cpus_per_run), ("num_gpus", gpus_per_run)) if v is not None}
            if search not in (None, "racing", "full"):
                raise OptionError(f"--search: {search!r} is not one of racing, full")
            loaded = load_config(config)
            if search == "racing" or (search is None and loaded.search is not None):
                from tsfreq.training.harness.search import run_search

                return run_search(loaded, console=console, show_progress=not quiet and not as_json,
                                  executor=executor, resources=resources or None)
            return run_sweep(loaded, console=console, show_progress=not quiet and not as_json,
                             rerun_diverged=True if rerun_diverged else None, executor=executor,
                             resources=resources or None)

        summary = run_guarded(work)
        if not hasattr(summary, "rank"):  # a racing search
            _print_search(summary, as_json)
            return
        if summary.rank:  # torchrun: rank 0 reports for all
            return
        if as_json:
            emit_json({**asdict(summary), "results": str(summary.results)})
            return
        out_console.print(f"{len(summary.ran)} run(s) done ({len(summary.diverged)} diverged), "
                          f"{len(summary.skipped)} already finished; "
                          f"{summary.rows} row(s) in {summary.results}", highlight=False, soft_wrap=True)

    @app.command()
    def report(
        results: Annotated[list[Path], typer.Argument(
            help="results.parquet file(s) written by tsfreq sweep or tsfreq toy, or folder(s) of them")],
        to: Annotated[Path, typer.Option("--to", help="Folder for report.md, CSVs, LaTeX tables and PNG curves")],
        metric: Annotated[str | None, typer.Option("--metric", help="Primary metric, e.g. ade_5s (default ade_3s)")] = None,
        resamples: Annotated[int, typer.Option(
            "--resamples", help="Paired bootstrap resamples (scenes and seeds)")] = 2000,
        bootstrap_seed: Annotated[int, typer.Option(
            "--bootstrap-seed", help="Seed of the paired bootstrap (the same seed gives the same intervals)")] = 0,
        compare: Annotated[str | None, typer.Option(
            "--compare", help="paper: the study paper's published numbers beside the reproduction")] = None,
        html: Annotated[bool, typer.Option(
            "--html", help="Also write report.html: one self-contained page (tables, figures, provenance)")] = False,
        as_json: JsonOpt = False,
    ) -> None:
        """Tables (Markdown, CSV, LaTeX), paired verdicts and frequency-response curves, the best frequency marked."""
        from tsfreq.commands.shell import emit_json, out_console, run_guarded
        from tsfreq.training.harness.report import write_report

        def work() -> Any:
            import contextlib

            from tsfreq.storage import is_url, local_copy

            with contextlib.ExitStack() as stack:  # a URL: a temporary download, with its per-anchor files
                local = [_with_anchors(r, stack.enter_context(local_copy(r))) if is_url(r) else r for r in results]
                return write_report(local, to, metric, resamples=resamples, seed=bootstrap_seed, compare=compare,
                                    html=html)

        files = run_guarded(work)
        if as_json:
            emit_json(report_record(files))
            return
        extra = f" and {files.html.name}" if files.html else ""
        out_console.print(f"wrote {files.markdown}, {files.summary_csv.name}, {files.best_csv.name}{extra} and "
                          f"{len(files.plots)} curve(s) to {to}", highlight=False, soft_wrap=True)

    @app.command()
    def toy(
        out: Annotated[Path, typer.Option("--out", help="Output folder (results.parquet, report/)")] = Path("toy-study"),
        scenarios: Annotated[list[Path] | None, typer.Option(
            "--scenarios", help="Real Waymo Motion TFRecord shard(s) instead of the synthetic scenarios")] = None,
        config: Annotated[str | None, typer.Option(
            "--config", help="Named study: quick (smoke), pilot (calibration) or full (the default study)")] = None,
        quick: Annotated[bool, typer.Option("--quick", help="Same as --config quick (a smoke run, a few minutes)")] = False,
        widths: Annotated[str | None, typer.Option("--widths", help="Model widths W (default 16,48,64)")] = None,
        hz: Annotated[str | None, typer.Option("--hz", help="Training frequencies (default 2,4,6,7,8,9,10)")] = None,
        seeds: Annotated[str | None, typer.Option("--seeds", help="Seeds (default 0,1,2)")] = None,
        noise: Annotated[float | None, typer.Option(
            "--noise", help="Render-noise level (1: background std 0.5, jitter 1 m / 0.05 rad)")] = None,
        raster: Annotated[int | None, typer.Option("--raster", help="BEV raster size in pixels (default 64)")] = None,
        m_per_px: Annotated[float | None, typer.Option("--m-per-px", help="Metres per pixel (default 1)")] = None,
        scenario_count: Annotated[int | None, typer.Option(
            "--synthetic-scenarios", help="How many synthetic scenarios (default 130)")] = None,
        max_egos: Annotated[int | None, typer.Option(
            "--max-egos", help="Egos per scenario, the SDC first (default 6; 0: every moving vehicle)")] = None,
        schedule: Annotated[str | None, typer.Option(
            "--schedule", help="epochs: the same epochs at every f (default, the paper's); steps: the same "
                               "update budget (the iteration-matched control)")] = None,
        early_stopping: Annotated[bool, typer.Option(
            "--early-stopping", help="Stop on a holdout part of train (0.15 of the scenarios unless "
                                     "--holdout-fraction); off unless given")] = False,
        holdout_fraction: Annotated[float | None, typer.Option(
            "--holdout-fraction", help="Share of scenarios held out of train for early stopping")] = None,
        head: Annotated[str | None, typer.Option(
            "--head", help="plain: regress positions (default); residual: correct constant velocity")] = None,
        reference: Annotated[list[Path] | None, typer.Option(
            "--reference", help="Real Waymo Motion shard(s) whose statistics the report compares with")] = None,
        steps: Annotated[int | None, typer.Option("--steps", help="Update budget per run (steps schedule)")] = None,
        epochs: Annotated[float | None, typer.Option("--epochs", help="Epochs per run (epochs schedule)")] = None,
        lr: Annotated[float | None, typer.Option("--lr", help="Peak learning rate (default 5e-3)")] = None,
        threads: Annotated[int | None, typer.Option("--threads", help="torch threads (default 1; --config full: 2)")] = None,
        device: Annotated[str, typer.Option("--device", help="cpu, cuda or auto")] = "cpu",
        quiet: QuietOpt = False,
        as_json: JsonOpt = False,
    ) -> None:
        """The toy capacity study: noisy BEV, widths x frequencies x seeds, through the sweep harness."""
        from tsfreq.commands.shell import console, emit_json, out_console, run_guarded

        def work():
            from tsfreq.errors import OptionError
            from tsfreq.training.toy.raster import RasterSpec
            from tsfreq.training.toy.study import config_options, run_toy

            if quick and config not in (None, "quick"):
                raise OptionError(f"--quick contradicts --config {config}")
            options = config_options("quick" if quick else config or "full", out)
            changes: dict[str, object] = {"device": device}
            if max_egos is not None:
                changes["max_egos"] = max_egos or None
            if early_stopping:
                changes["early_stopping"] = True
                changes["holdout_fraction"] = holdout_fraction if holdout_fraction is not None else 0.15
            elif holdout_fraction is not None:
                changes["holdout_fraction"] = holdout_fraction
            if head is not None:
                if head not in ("plain", "residual"):
                    raise OptionError(f"--head {head!r}: expected plain or residual")
                changes["residual"] = head == "residual"
            if reference:
                changes["reference"] = tuple(reference)
            if scenarios:
                changes["scenarios"] = tuple(scenarios)
            if widths:
                changes["widths"] = _ints(widths, "--widths")
            if hz:
                changes["hz"] = _floats(hz)
            if seeds:
                changes["seeds"] = _ints(seeds, "--seeds")
            if noise is not None:
                changes["noise"] = noise
            if raster is not None or m_per_px is not None:
                size = raster or options.raster.size
                scale = m_per_px if m_per_px is not None else options.raster.m_per_px * options.raster.size / size
                changes["raster"] = RasterSpec(size=size, m_per_px=scale, ego_row=0.75 * size)
            if scenario_count is not None:
                changes["synthetic_count"] = scenario_count
            if schedule is not None:
                changes["schedule"] = schedule
            if epochs is not None:
                changes["epochs"] = epochs
            if threads is not None:
                changes["threads"] = threads
            protocol = options.protocol
            if steps is not None:
                protocol = replace(protocol, steps=steps)
            if lr is not None:
                protocol = replace(protocol, lr=lr)
            changes["protocol"] = protocol
            options = replace(options, **changes)  # type: ignore[arg-type]
            summary, data = run_toy(options, console=console, show_progress=not quiet and not as_json)
            return summary, data

        summary, data = run_guarded(work)
        if summary.rank:  # torchrun: rank 0 reports for all
            return
        if as_json:
            emit_json({"dataset": data.dataset, "scenarios": dict(data.scenarios), "sequences": dict(data.sequences),
                       "val_anchors": len(data.val),
                       "sweep": {**asdict(summary), "results": str(summary.results)},
                       "best": csv_rows(out / "report" / "best.csv"), "report": str(out / "report" / "report.md")})
            return
        best = (out / "report" / "best.csv").read_text().strip().splitlines()
        out_console.print(f"{data.dataset}: {data.scenarios['train']} train / {data.scenarios['val']} val scenarios, "
                          f"{data.sequences['train']} / {data.sequences['val']} ego sequences, {len(data.val)} val "
                          f"anchors at {data.val_hz:g} Hz; {len(summary.ran)} run(s) done, "
                          f"{len(summary.skipped)} skipped, {len(summary.diverged)} diverged", highlight=False,
                          soft_wrap=True)
        out_console.print("best frequency per width (best.csv):\n" + "\n".join(best), highlight=False)
        out_console.print(f"report: {out / 'report' / 'report.md'}", highlight=False, soft_wrap=True)
