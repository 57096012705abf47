"""``stats``, ``query``, ``plan-iterations``, ``plot`` and ``release``: reading a manifest folder.

Each command takes a manifest folder or a release bundle, calls one function of
:mod:`tsfreq.manifests.stats` or :mod:`tsfreq.manifests.release_bundle` and renders the
result (rich tables for people, ``--json`` / ``--csv`` for machines) through the shared
:mod:`tsfreq.commands.shell`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from tsfreq.commands.shell import JsonOpt
from tsfreq.lazy import lazy_module

if TYPE_CHECKING:
    import pyarrow as pa
else:
    pa = lazy_module("pyarrow")  # imported on first use: --help and --version never need it

OutArg = Annotated[Path, typer.Argument(help="Manifest folder (or a release bundle .tar.gz)")]
CsvOpt = Annotated[Path | None, typer.Option("--csv", help="Also write the table to this CSV file")]


def readable_out(out: Path) -> Path:
    """OUT as a local folder: itself, or the cached mirror of a URL (see tsfreq.storage)."""
    from tsfreq.storage import readable_out as mirrored

    return mirrored(out)


def _shown(given: Path, written: Path) -> Path | str:
    """Where a file went, as the user named it: the URL for a URL (the local file was a temp copy)."""
    from tsfreq.storage import location

    where = location(given)
    return where if isinstance(where, str) else written


def json_rows(table: pa.Table) -> list[dict[str, Any]]:
    """Rows as JSON-ready dicts: maps become objects, NaN becomes null."""
    maps = [f.name for f in table.schema if pa.types.is_map(f.type)]
    rows = table.to_pylist()
    for row in rows:
        for name in maps:
            if row[name] is not None:
                row[name] = dict(row[name])
        for key, value in row.items():
            if isinstance(value, float) and not math.isfinite(value):
                row[key] = None
    return rows


def fmt(value: Any, digits: int = 4) -> str:
    """A table cell: floats to ``digits`` significant figures, null as an en dash."""
    if value is None:
        return "–"
    if isinstance(value, float):
        return "–" if math.isnan(value) else f"{value:.{digits}g}"
    if isinstance(value, list) and value and isinstance(value[0], tuple):  # a map
        return ", ".join(f"{k}={v}" for k, v in value)
    return str(value)


def _ms(seconds: float | None) -> str:
    return "–" if seconds is None else f"{seconds * 1e3:.4g}"


def _with_window(fraction: float | None, window_s: float | None) -> str:
    return f"{fmt(fraction, 3)} ({fmt(window_s, 3)} s)"


def _source(source: str | None) -> str:
    short = {"global_pose": "pose", "future_trajectory": "trajectory"}
    return "–" if source is None else "+".join(short.get(s, s) for s in source.split(","))


StatsColumn = tuple[str, Any]
STATS_TABLES: tuple[tuple[str, tuple[StatsColumn, ...]], ...] = (
    ("anchors, gaps between consecutive anchors, snap error", (
        ("anchors", lambda r: fmt(r["anchors"])),
        ("scenes", lambda r: fmt(r["scenes"])),
        ("realised Hz", lambda r: fmt(r["realised_hz"])),
        ("gap mean ± std (ms)", lambda r: f"{_ms(r['gap_mean_s'])} ± {_ms(r['gap_std_s'])}"),
        ("gap min – max (ms)", lambda r: f"{_ms(r['gap_min_s'])} – {_ms(r['gap_max_s'])}"),
        ("|snap| mean / max (ms)", lambda r: f"{fmt(r['snap_abs_mean_ms'], 3)} / {fmt(r['snap_abs_max_ms'], 3)}"),
    )),
    ("window overlap of consecutive anchors, context-frame reuse, ego motion", (
        ("future overlap (window)", lambda r: _with_window(r["future_overlap"], r["future_window_s"])),
        ("history overlap (window)", lambda r: _with_window(r["history_overlap"], r["history_window_s"])),
        ("context reuse mean / max", lambda r: f"{fmt(r['context_reuse_mean'], 3)} / {fmt(r['context_reuse_max'])}"),
        ("frames used", lambda r: fmt(r["native_frames_used"])),
        ("speed (m/s)", lambda r: fmt(r["speed_mean_mps"], 3)),
        ("displacement (m)", lambda r: fmt(r["displacement_mean_m"], 3)),
        ("from", lambda r: _source(r["displacement_source"])),
    )),
    ("dropped grid points and anchors", (
        ("anchors", lambda r: fmt(r["anchors"])),
        ("dropped", lambda r: fmt(r["dropped"])),
        ("by reason", lambda r: fmt(r["dropped_by_reason"]) or "–"),
    )),
)
"""The ``stats`` tables: (title, ((header, cell), ...)); every table starts with the partition key."""


NARROW_STATS: tuple[StatsColumn, ...] = (
    ("anchors", lambda r: fmt(r["anchors"])),
    ("dropped", lambda r: fmt(r["dropped"])),
    ("gap ms", lambda r: _ms(r["gap_mean_s"])),
    ("overlap", lambda r: fmt(r["future_overlap"], 3)),
    ("disp m", lambda r: fmt(r["displacement_mean_m"], 3)),
)
"""The default ``stats`` view: one table that fits 80 columns (``--wide`` for the three full tables)."""
NARROW_CAPTION = ("gap ms: mean gap between consecutive anchors; overlap: shared share of the future window; "
                  "disp m: mean ego displacement between anchors. --wide for all columns.")


def _narrow_stats_table(table: pa.Table) -> Table:
    rich_table = Table(title="partitions (train at every f; val at the highest)", caption=NARROW_CAPTION,
                       show_edge=False)
    rich_table.add_column("partition", overflow="fold")
    rich_table.add_column("hz", justify="right")
    for header, _ in NARROW_STATS:
        rich_table.add_column(header, justify="right", no_wrap=True)
    for row in table.to_pylist():
        key = f"{row['dataset']}/{row['model']}/{row['split']}"
        rich_table.add_row(key, fmt(row["hz"]), *(cell(row) for _, cell in NARROW_STATS))
    return rich_table


def _stats_tables(table: pa.Table) -> list[Table]:
    rows = table.to_pylist()
    tables = []
    for title, columns in STATS_TABLES:
        rich_table = Table(title=title)
        rich_table.add_column("partition", overflow="fold")
        rich_table.add_column("hz", justify="right")
        for header, _ in columns:
            rich_table.add_column(header, justify="left" if header in ("from", "by reason") else "right")
        for row in rows:
            key = f"{row['dataset']}/{row['model']}/{row['split']}"
            rich_table.add_row(key, fmt(row["hz"]), *(cell(row) for _, cell in columns))
        tables.append(rich_table)
    return tables


def _session_table(out: Path, compute: Callable[[Any], pa.Table], csv: Path | None,
                   allow_files: bool = False) -> pa.Table:
    """``compute`` over a DuckDB session on the manifests at ``out`` (errors reported by the CLI), also to CSV."""
    from tsfreq.commands import shell
    from tsfreq.manifests.stats import stats_session, write_csv

    def work() -> pa.Table:
        with stats_session(readable_out(out), allow_files=allow_files) as con:  # a URL: its cached mirror
            table = compute(con)
            if csv is not None:
                write_csv(con, table, csv)
            return table

    table: pa.Table = shell.run_guarded(work)
    return table


WideOpt = Annotated[bool, typer.Option("--wide", help="All columns in three tables (the default fits 80 columns)")]


def stats_command(out: OutArg, as_json: JsonOpt = False, csv: CsvOpt = None, wide: WideOpt = False) -> None:
    """Per partition: anchors, gaps, snap error, window overlap, frame reuse, ego motion, drops."""
    from tsfreq.commands import shell
    from tsfreq.manifests.stats import compute_stats

    table = _session_table(out, compute_stats, csv)
    if as_json:
        shell.emit_json(json_rows(table))
        return
    for rich_table in _stats_tables(table) if wide else [_narrow_stats_table(table)]:
        shell.out_console.print(rich_table)
    if csv is not None:
        shell.out_console.print(f"wrote {table.num_rows} rows to {csv}")


def render_rows(title: str, table: pa.Table, max_rows: int) -> Table:
    """Any Arrow table as a rich table, at most ``max_rows`` rows."""
    rich_table = Table(title=title)
    for field in table.schema:
        numeric = pa.types.is_integer(field.type) or pa.types.is_floating(field.type) or pa.types.is_decimal(field.type)
        rich_table.add_column(field.name, justify="right" if numeric else "left")
    for row in table.slice(0, max_rows).to_pylist():
        rich_table.add_row(*(fmt(v, 6) for v in row.values()))
    return rich_table


def query_command(
    out: OutArg,
    sql: Annotated[str, typer.Argument(help="One SELECT over manifests, dropped, timeline, partitions, stat_* views")],
    as_json: JsonOpt = False,
    csv: CsvOpt = None,
    max_rows: Annotated[int, typer.Option("--max-rows", min=0, max=1_000_000,
                                          help="Rows shown in the table (JSON/CSV get all)")] = 100,
    allow_files: Annotated[bool, typer.Option("--allow-files", help="Let the SQL read files outside OUT")] = False,
) -> None:
    """Run your own read-only SQL against the manifest views and print the result.

    The statement cannot write any file; it reads only OUT's own files unless --allow-files.
    """
    from tsfreq.commands import shell
    from tsfreq.manifests.stats import run_query

    table = _session_table(out, lambda con: run_query(con, sql), csv, allow_files)
    if as_json:
        shell.emit_json(json_rows(table))
        return
    shell.out_console.print(render_rows("query", table, max_rows))
    if table.num_rows > max_rows:
        shell.out_console.print(f"… {table.num_rows - max_rows} more rows (use --json or --csv for all)")
    if csv is not None:
        shell.out_console.print(f"wrote {table.num_rows} rows to {csv}")


PLAN_COLUMNS = (
    ("dataset", "dataset"), ("model", "model"), ("hz", "hz"), ("anchors", "anchors"),
    ("steps_per_epoch", "steps/epoch"), ("reference_steps", "reference steps"),
    ("matched_epochs", "matched epochs"), ("approx_epochs", "f x epochs approx."),
    ("approx_steps", "approx. steps"), ("approx_step_error", "approx. step error"),
)


def plan_iterations_command(
    out: OutArg,
    reference_hz: Annotated[float, typer.Option("--reference-hz", help="Frequency whose step count is matched")],
    epochs: Annotated[int, typer.Option("--epochs", help="Epochs at the reference frequency")],
    batch_size: Annotated[int, typer.Option("--batch-size", help="Anchors per optimizer step")],
    as_json: JsonOpt = False,
    csv: CsvOpt = None,
) -> None:
    """Epochs per training frequency that match the reference's optimizer-step count."""
    from tsfreq.commands import shell
    from tsfreq.manifests.stats import plan_iterations, stats_session, write_csv

    def work() -> pa.Table:
        with stats_session(readable_out(out)) as con:  # a URL: its cached mirror
            table = plan_iterations(con, reference_hz, epochs, batch_size)
            if csv is not None:
                write_csv(con, table, csv)
            return table

    table = shell.run_guarded(work)
    if as_json:
        shell.emit_json(json_rows(table))
        return
    rich_table = Table(
        title=f"iteration-matched epochs: {reference_hz:g} Hz x {epochs} epochs, batch {batch_size} (train split)",
        caption="steps/epoch = ceil(anchors / batch); matched epochs = reference steps / steps per epoch; "
        "approx. = the study's epochs x reference Hz / hz, its step error relative to the reference",
    )
    for name, header in PLAN_COLUMNS:
        rich_table.add_column(header, justify="left" if name in ("dataset", "model") else "right")
    for row in table.to_pylist():
        row["approx_step_error"] = None if row["approx_step_error"] is None else f"{row['approx_step_error']:+.1%}"
        rich_table.add_row(*(fmt(row[name]) for name, _ in PLAN_COLUMNS))
    shell.out_console.print(rich_table)


def plot_command(
    out: OutArg,
    to: Annotated[Path, typer.Option("--to", help="Folder for the PNG files")] = Path("plots"),
    as_json: JsonOpt = False,
) -> None:
    """PNG plots: anchors, overlap and displacement against frequency; gap histograms."""
    from tsfreq.commands import shell
    from tsfreq.manifests.stats import plot_stats, stats_session

    def work() -> list[Path]:
        with stats_session(readable_out(out)) as con:  # a URL: its cached mirror
            return plot_stats(con, to)

    paths = shell.run_guarded(work)
    if as_json:
        shell.emit_json({"plots": [str(p) for p in paths]})
        return
    for path in paths:
        shell.out_console.print(f"wrote {path}", highlight=False)


def release_command(
    out: Annotated[Path, typer.Argument(help="Manifest folder")],
    to: Annotated[Path, typer.Option("--to", help="The bundle to write (.tar.gz)")],
    as_json: JsonOpt = False,
) -> None:
    """Verify OUT and write one deterministic tar.gz: manifests, release.json and a card."""
    from tsfreq.commands import shell
    from tsfreq.manifests.release_bundle import write_bundle

    def bundle() -> Any:
        from tsfreq.storage import local_file_for

        with local_file_for(to) as target:  # --to a URL: written here, then uploaded in one PUT
            return write_bundle(readable_out(out), target)

    summary = shell.run_guarded(bundle)
    if as_json:
        shell.emit_json({"path": str(_shown(to, summary.path)), "members": summary.members, "partitions": summary.partitions,
                       "bytes": summary.bytes, "sha256": summary.sha256})
        return
    shell.out_console.print(
        f"wrote {_shown(to, summary.path)}: {summary.partitions} partitions, {summary.members} files, "
        f"{summary.bytes / 1e6:.1f} MB, sha256 {summary.sha256}",
        highlight=False,
    )


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``tsfreq`` app (called by tsfreq.cli)."""
    app.command("stats")(stats_command)
    app.command("query")(query_command)
    app.command("plan-iterations")(plan_iterations_command)
    app.command("plot")(plot_command)
    app.command("release")(release_command)
