"""Statistics of a manifest folder, computed by DuckDB straight from the Parquet partitions.

:func:`open_stats` opens an in-memory DuckDB over a manifest folder with four base
relations: the views ``manifests``, ``dropped`` and ``timeline`` over the Parquet files
(hive partitioning, so ``dataset``, ``model``, ``split`` and ``hz`` come from the partition
path), and a small ``partitions`` table built from ``release.json`` and each partition's
``_manifest.json`` (paths, counts, hashes, the contract's window lengths). It then runs
``stats.sql``, which defines every statistic as one named view, so the numbers a user
reads in ``tsfreq stats`` and the ones their own ``tsfreq query`` sees are the same SQL.

The session is sealed before any user SQL runs (:func:`seal_session`): it reads only the
folder's own files (unless ``allow_files``) and writes nothing, by any statement.

Before any query the partition files are checked against the sha256 recorded in their
sidecars and in ``release.json`` (a changed file raises :class:`VerifyError`). Only the
file hashes are checked, not the content hashes that ``tsfreq verify`` recomputes from
the rows: equal file bytes imply equal content, and reading every table into memory to
re-hash it would cost more than the statistics themselves.
"""

from __future__ import annotations

import contextlib
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa

from tsfreq.errors import InputError, OptionError, VerifyError
from tsfreq.io import file_sha256
from tsfreq.manifests.layout import (
    DROPPED_FILE,
    KEYS,
    MANIFEST_FILE,
    PARQUET_FILES,
    SIDECAR_FILE,
    list_partitions,
)
from tsfreq.manifests.verify import load_release
from tsfreq.records import SidecarRecord, read_record
from tsfreq.schema import DROPPED, MANIFEST, TIMELINE
from tsfreq.timeline import timeline_dir


class QueryError(OptionError):
    """A user's SQL statement failed to parse, bind or run (exit 2)."""


STATS_VIEW = "stats"
PARTITION_KEYS = KEYS
PARTITION_TYPES = {"dataset": "VARCHAR", "model": "VARCHAR", "split": "VARCHAR", "hz": "DOUBLE"}
"""Types of the partition-path keys: ``hz`` is DOUBLE so that 7.5 Hz and 10 Hz share a column."""

PARTITIONS = pa.schema(
    [
        pa.field("path", pa.string()),
        pa.field("dataset", pa.string()),
        pa.field("model", pa.string()),
        pa.field("split", pa.string()),
        pa.field("hz", pa.float64()),
        pa.field("hz_label", pa.string()),  # the partition folder's canonical spelling, e.g. "7.5"
        pa.field("rows", pa.int64()),
        pa.field("dropped_rows", pa.int64()),
        pa.field("content_hash", pa.string()),
        pa.field("dropped_content_hash", pa.string()),
        pa.field("history_s", pa.float64()),  # (history_steps - 1) * history_step_s
        pa.field("future_s", pa.float64()),  # future_steps * future_step_s
    ]
)
"""The ``partitions`` table: one row per partition listed in ``release.json``."""


@dataclass(frozen=True)
class ManifestFolder:
    """A verified manifest folder: its release record and the sidecar of every partition."""

    out: Path
    release: dict[str, Any]
    sidecars: dict[str, dict[str, Any]]  # partition path -> its _manifest.json

    @property
    def datasets(self) -> list[str]:
        return sorted({s["partition"]["dataset"] for s in self.sidecars.values()})


def load_folder(out: Path) -> ManifestFolder:
    """Read ``release.json`` and every sidecar; refuse an empty folder or changed files."""
    out = Path(out)
    release = load_release(out)
    listed = [p["path"] for p in release.get("partitions", [])]
    if not listed:
        raise InputError(f"{out}: release.json lists no partitions (build some with `tsfreq build-manifest`)")
    failures = check_partition_files(out, release)
    if failures:
        shown = "; ".join(failures[:5]) + (f"; and {len(failures) - 5} more" if len(failures) > 5 else "")
        raise VerifyError(f"{out}: {len(failures)} partition file check(s) failed: {shown} (run `tsfreq verify`)")
    sidecars = {rel: read_record(out / rel / SIDECAR_FILE, SidecarRecord) for rel in listed}
    return ManifestFolder(out, release, sidecars)


def check_partition_files(out: Path, release: dict[str, Any]) -> list[str]:
    """File-level hash checks of every listed partition (the cheap half of ``verify``).

    Each Parquet file's sha256 against its sidecar and ``release.json``, each sidecar's
    sha256 against ``release.json``, and partitions on disk but not listed. Returns one
    message per failure, naming the partition.
    """
    failures = []
    listed = {p["path"]: p for p in release.get("partitions", [])}
    for rel in sorted(set(list_partitions(out)) - set(listed)):
        failures.append(f"{rel}: partition on disk but not in release.json")
    for rel, entry in sorted(listed.items()):
        folder = out / rel
        sidecar_path = folder / SIDECAR_FILE
        if not sidecar_path.is_file():
            failures.append(f"{rel}: listed in release.json but missing")
            continue
        if file_sha256(sidecar_path) != entry["files"].get(SIDECAR_FILE):
            failures.append(f"{rel}: _manifest.json differs from the sha256 in release.json")
            continue
        try:
            sidecar = read_record(sidecar_path, SidecarRecord)
        except InputError as exc:
            failures.append(f"{rel}: {exc}")
            continue
        for name in PARQUET_FILES:
            path = folder / name
            if not path.is_file():
                failures.append(f"{rel}: {name} missing")
                continue
            digest = file_sha256(path)
            if digest != sidecar["files"].get(name) or digest != entry["files"].get(name):
                failures.append(f"{rel}: {name} sha256 does not match its sidecar / release.json")
    return failures


def partitions_table(folder: ManifestFolder) -> pa.Table:
    """The ``partitions`` table (see :data:`PARTITIONS`) from the release and sidecars."""
    columns: dict[str, list[Any]] = {name: [] for name in PARTITIONS.names}
    for entry in folder.release["partitions"]:
        contract = folder.sidecars[entry["path"]]["contract"]
        columns["path"].append(entry["path"])
        for key in ("dataset", "model", "split", "rows", "dropped_rows", "content_hash", "dropped_content_hash"):
            columns[key].append(entry[key])
        columns["hz"].append(float(entry["hz"]))
        columns["hz_label"].append(entry["hz"])
        columns["history_s"].append((contract["history_steps"] - 1) * contract["history_step_s"])
        columns["future_s"].append(contract["future_steps"] * contract["future_step_s"])
    return pa.table(columns, schema=PARTITIONS)


def _sql_string(value: str) -> str:
    return "'" + value.replace("'", "''") + "'"


def _parquet_view(name: str, files: list[Path], columns: list[str], keys: tuple[str, ...]) -> str:
    """A view over ``files`` with hive partitioning and exactly ``columns``.

    Selecting the schema's columns by name keeps out any ``key=value`` folder above the
    manifest folder, which hive partitioning would otherwise add as a column.
    """
    listed = ", ".join(_sql_string(str(f)) for f in files)
    selected = ", ".join(f'"{c}"' for c in columns)
    types = ", ".join(f"{_sql_string(k)}: {PARTITION_TYPES[k]}" for k in keys)
    return (
        f"CREATE VIEW {name} AS SELECT {selected} FROM read_parquet([{listed}], "
        f"hive_partitioning = true, hive_types = {{{types}}})"
    )


def _empty_view(con: duckdb.DuckDBPyConnection, name: str, schema: pa.Schema) -> None:
    con.register(f"_empty_{name}", schema.empty_table())
    con.execute(f"CREATE VIEW {name} AS SELECT * FROM _empty_{name}")


def stats_sql() -> str:
    """The text of ``stats.sql`` (shipped as package data)."""
    return resources.files("tsfreq.manifests").joinpath("stats.sql").read_text()


def open_stats(out: Path, threads: int | None = None, allow_files: bool = False) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB over ``out`` with the base relations and every statistic view, locked down.

    Once the views exist the session is sealed (:func:`seal_session`): it can read the
    manifest folder's own Parquet files and nothing else (``allow_files``: any file), it
    cannot write a file by any statement, and its configuration cannot be changed.
    """
    folder = load_folder(Path(out))
    # user SQL must not fetch or load extensions behind the user's back
    con = duckdb.connect(":memory:", config={"autoinstall_known_extensions": False,
                                             "autoload_known_extensions": False})
    try:
        if threads is not None:
            con.execute(f"SET threads = {int(threads)}")
        files = _create_relations(con, folder)
        con.execute(stats_sql())
        seal_session(con, files, allow_files)
    except BaseException:
        con.close()
        raise
    return con


def seal_session(con: duckdb.DuckDBPyConnection, readable: list[Path], allow_files: bool = False) -> None:
    """Make ``con`` read-only for whatever SQL comes next.

    DuckDB's own guards: external access off with only ``readable`` allowed (so COPY,
    EXPORT DATABASE, ATTACH, INSTALL and reads elsewhere fail whatever the statement),
    no spilling to a temp directory, no Python replacement scans, and the configuration
    locked (no SET or PRAGMA can undo any of it). :func:`run_query` adds a statement
    filter on top, so a write to one of the readable files is refused too. With
    ``allow_files`` any file can be read; writes are then refused by the filter alone.
    """
    con.execute("SET temp_directory = ''")
    con.execute("SET python_enable_replacements = false")
    con.execute("SET allowed_paths = " + "[" + ", ".join(_sql_string(str(p)) for p in readable) + "]")
    if not allow_files:
        con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")


def _create_relations(con: duckdb.DuckDBPyConnection, folder: ManifestFolder) -> list[Path]:
    """The base relations stats.sql builds on: manifests, dropped, timeline, partitions; returns the files read."""
    base = folder.out.resolve()
    rels = sorted(folder.sidecars)
    con.execute(_parquet_view("manifests", [base / r / MANIFEST_FILE for r in rels], MANIFEST.names, PARTITION_KEYS))
    con.execute(_parquet_view("dropped", [base / r / DROPPED_FILE for r in rels], DROPPED.names, PARTITION_KEYS))
    timelines = [timeline_dir(base, d) / "timeline.parquet" for d in folder.datasets]
    timelines = [t for t in timelines if t.is_file()]
    if timelines:
        con.execute(_parquet_view("timeline", timelines, TIMELINE.names, ("dataset",)))
    else:  # a folder copied without its timelines (a release bundle): the view exists, empty
        _empty_view(con, "timeline", TIMELINE)
    con.register("_partitions", partitions_table(folder))
    con.execute("CREATE TABLE partitions AS SELECT * FROM _partitions")
    con.unregister("_partitions")
    return [*(base / r / f for r in rels for f in PARQUET_FILES), *timelines]


def view_names(con: duckdb.DuckDBPyConnection) -> list[str]:
    """Every relation a user's query can name (base relations and statistic views)."""
    rows = con.execute(
        "SELECT view_name FROM duckdb_views() WHERE NOT internal AND NOT starts_with(view_name, '_') "
        "UNION SELECT table_name FROM duckdb_tables() WHERE NOT internal ORDER BY 1"
    ).fetchall()
    return [r[0] for r in rows]


def compute_stats(con: duckdb.DuckDBPyConnection) -> pa.Table:
    """The ``stats`` view: one row per partition, every statistic as a column."""
    return con.sql(f"SELECT * FROM {STATS_VIEW}").to_arrow_table()


def run_query(con: duckdb.DuckDBPyConnection, sql: str) -> pa.Table:
    """Run one read-only statement (SELECT, WITH, DESCRIBE, SUMMARIZE, ...) of a user's SQL.

    Anything that would change the database or write files is refused: the views are a
    window onto the manifests, not a place to keep state.
    """
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryError(f"query: {_first_line(exc)}") from None
    if len(statements) != 1:
        raise QueryError(f"query: expected one SQL statement, got {len(statements)}")
    kind = statements[0].type
    if kind == duckdb.StatementType.EXPLAIN:
        kind = _explained_kind(con, statements[0].query)
    if kind != duckdb.StatementType.SELECT:
        raise QueryError(f"query: only read-only statements (SELECT ..., EXPLAIN [ANALYZE] SELECT ...) are "
                         f"allowed, got {kind.name}")
    try:
        return con.sql(sql).to_arrow_table()
    except duckdb.PermissionException as exc:
        raise QueryError(f"query: {_first_line(exc)} (the query reads only the manifest folder's own files; "
                         "pass --allow-files to read others)") from None
    except duckdb.Error as exc:
        raise QueryError(f"query: {_first_line(exc)}; relations: {', '.join(view_names(con))}") from None


_EXPLAIN = re.compile(r"^(?:\s+|--[^\n]*(?:\n|$)|/\*.*?\*/)*explain\s+(?:analy[sz]e\s+)?", re.I | re.S)


def _explained_kind(con: duckdb.DuckDBPyConnection, sql: str) -> duckdb.StatementType:
    """The type of the statement an EXPLAIN [ANALYZE] wraps (EXPLAIN ANALYZE runs it)."""
    match = _EXPLAIN.match(sql)
    if match is None:  # EXPLAIN (options) ...: not worth parsing, refuse
        raise QueryError("query: EXPLAIN with options is not supported; use EXPLAIN [ANALYZE] SELECT ...")
    try:
        inner = con.extract_statements(sql[match.end():])
    except duckdb.Error as exc:
        raise QueryError(f"query: {_first_line(exc)}") from None
    if len(inner) != 1:
        raise QueryError("query: EXPLAIN must wrap exactly one statement")
    return inner[0].type


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def plan_iterations(
    con: duckdb.DuckDBPyConnection, reference_hz: float, epochs: int, batch_size: int
) -> pa.Table:
    """Iteration-matched epochs per training frequency (the ``plan_iterations`` macro)."""
    if not math.isfinite(reference_hz) or reference_hz <= 0:
        raise OptionError(f"--reference-hz: {reference_hz:g} is not a positive frequency")
    if epochs < 1:
        raise OptionError(f"--epochs: {epochs} must be at least 1")
    if batch_size < 1:
        raise OptionError(f"--batch-size: {batch_size} must be at least 1")
    built = con.sql(
        "SELECT dataset, model, list(hz_label ORDER BY hz), bool_or(abs(hz - $ref) < 1e-6) "
        "FROM partitions WHERE split = 'train' GROUP BY ALL ORDER BY ALL",
        params={"ref": float(reference_hz)},
    ).fetchall()
    if not built:
        raise InputError("plan-iterations: no train partitions in this manifest folder")
    missing = [f"{d}/{m} (built: {', '.join(hz)} Hz)" for d, m, hz, has_ref in built if not has_ref]
    if missing:
        raise OptionError(f"--reference-hz: {reference_hz:g} Hz has no train partition for {'; '.join(missing)}")
    return con.sql(
        "SELECT * FROM plan_iterations($ref::DOUBLE, $epochs::BIGINT, $batch::BIGINT)",
        params={"ref": float(reference_hz), "epochs": int(epochs), "batch": int(batch_size)},
    ).to_arrow_table()


def gap_samples(con: duckdb.DuckDBPyConnection) -> pa.Table:
    """Every consecutive-anchor gap (s) with its partition key, for histograms."""
    return con.sql("SELECT dataset, model, split, hz, gap_s FROM anchor_pairs ORDER BY ALL").to_arrow_table()


@contextlib.contextmanager
def stats_session(path: Path, threads: int | None = None,
                  allow_files: bool = False) -> Iterator[duckdb.DuckDBPyConnection]:
    """:func:`open_stats` over a manifest folder or a release bundle, closed on exit."""
    from tsfreq.manifests.release_bundle import opened_release

    with opened_release(Path(path)) as folder:
        con = open_stats(folder, threads, allow_files)
        try:
            yield con
        finally:
            con.close()


def write_csv(con: duckdb.DuckDBPyConnection | None, table: pa.Table, path: Path) -> None:
    """Write ``table`` as CSV with a header; nested values (lists, structs, maps) as JSON text.

    The statistics session is sealed against writes, so the CSV is written by a fresh
    connection that sees only ``table`` (``con`` is accepted for compatibility, unused).
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise OptionError(f"--csv {path}: folder {path.parent} does not exist")
    con = duckdb.connect(":memory:", config={"autoinstall_known_extensions": False,
                                             "autoload_known_extensions": False})
    columns = []
    for field in table.schema:
        quoted = '"' + field.name.replace('"', '""') + '"'
        nested = pa.types.is_nested(field.type)
        columns.append(f"to_json({quoted})::VARCHAR AS {quoted}" if nested else quoted)
    con.register("_csv_rows", table)
    try:
        con.execute(f"COPY (SELECT {', '.join(columns)} FROM _csv_rows) TO {_sql_string(str(path))} (HEADER, FORMAT csv)")
    except duckdb.IOException as exc:
        raise OptionError(f"--csv {path}: cannot write ({_first_line(exc)})") from None
    finally:
        con.close()


def _file_name(*parts: str) -> str:
    return "_".join(re.sub(r"[^A-Za-z0-9.-]+", "-", p) for p in parts) + ".png"


MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">", "h", "p")
LINESTYLES = ("-", "--", "-.", ":")


def series_style(i: int) -> dict[str, Any]:
    """A distinct colour and marker for series ``i`` (27 colours, 12 markers; line style beyond 27)."""
    from matplotlib import colormaps

    colours = [c for name in ("tab10", "Dark2", "Set1") for c in getattr(colormaps[name], "colors", ())]
    return {"color": colours[i % len(colours)], "marker": MARKERS[i % len(MARKERS)],
            "linestyle": LINESTYLES[(i // len(colours)) % len(LINESTYLES)], "markersize": 6}


def clip_outliers(values: np.ndarray, period_ms: float) -> tuple[np.ndarray, float, int]:
    """Gap values for a histogram: a few long gaps set apart so the bulk stays readable.

    Returns ``(values, upper, beyond)``: the values at most ``upper`` (the axis limit), and how
    many were above it (0: nothing set apart; the plot draws them as one red bar at the edge). A gap counts as an outlier above ``max(4 x median, 2 x 1/f)``; they
    are folded only when they are few (at most 5 % of the gaps, at least one allowed), e.g. the
    nuScenes sweeps' occasional multi-second holes.
    """
    upper = max(4.0 * float(np.median(values)), 2.0 * period_ms)
    beyond = int(np.count_nonzero(values > upper))
    if beyond == 0 or beyond > max(1, 0.05 * len(values)):
        return values, float(values.max()), 0
    return values[values <= upper], upper, beyond


def plot_stats(con: duckdb.DuckDBPyConnection, to: Path) -> list[Path]:
    """PNG plots of the train split against frequency, one line per dataset and model.

    ``anchors_vs_hz.png``, ``overlap_vs_hz.png`` (future and history windows),
    ``displacement_vs_hz.png`` and, per dataset and model, ``gaps_<dataset>_<model>.png``
    with one gap histogram per frequency (the nominal period 1/f dashed).
    """
    try:
        from matplotlib.figure import Figure
        from matplotlib.ticker import FuncFormatter, NullFormatter
    except ModuleNotFoundError:
        raise OptionError("plot: needs the 'plot' extra (matplotlib is not installed): pip install 'tsfreq[plot]'") from None
    import polars as pl

    to = Path(to)
    to.mkdir(parents=True, exist_ok=True)
    stats = pl.from_arrow(compute_stats(con))
    gaps = pl.from_arrow(gap_samples(con))
    assert isinstance(stats, pl.DataFrame) and isinstance(gaps, pl.DataFrame)
    train = stats.filter(pl.col("split") == "train").sort("dataset", "model", "hz")
    if train.is_empty():
        raise InputError("plot: no train partitions to plot")
    curves = train.partition_by("dataset", "model", maintain_order=True, as_dict=True)
    written = []

    def save(fig: Any, name: str) -> None:
        fig.savefig(to / name, dpi=110)
        written.append(to / name)

    styles = {key: series_style(i) for i, key in enumerate(curves)}

    def line_plot(ax: Any, column: str, ylabel: str, title: str) -> None:
        for (dataset, model), part in curves.items():
            if part[column].null_count() == part.height:  # e.g. no history window in the contract
                continue
            ax.plot(part["hz"].to_numpy(), part[column].to_numpy(), label=f"{dataset} / {model}",
                    **styles[(dataset, model)])
        ax.set_xlabel("sampling frequency (Hz)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # outside the data, to the right
            ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)

    fig = Figure(figsize=(9, 4.5), layout="constrained")
    line_plot(fig.add_subplot(), "anchors", "kept anchors (count)", "Training anchors per frequency (train split)")
    save(fig, "anchors_vs_hz.png")

    fig = Figure(figsize=(15, 4.5), layout="constrained")
    line_plot(fig.add_subplot(1, 2, 1), "future_overlap", "shared fraction of the future window",
              "Future-window overlap of consecutive anchors")
    line_plot(fig.add_subplot(1, 2, 2), "history_overlap", "shared fraction of the history window",
              "History-window overlap of consecutive anchors")
    save(fig, "overlap_vs_hz.png")

    fig = Figure(figsize=(9, 4.5), layout="constrained")
    line_plot(fig.add_subplot(), "displacement_mean_m", "mean ego displacement (m)",
              "Ego displacement between consecutive anchors (train split)")
    save(fig, "displacement_vs_hz.png")

    train_gaps = gaps.filter(pl.col("split") == "train")
    for (dataset, model), part in curves.items():
        freqs = part["hz"].to_list()
        cols = min(4, len(freqs))
        rows = -(-len(freqs) // cols)
        fig = Figure(figsize=(3.2 * cols, 2.6 * rows), layout="constrained")
        for i, hz in enumerate(freqs):
            ax = fig.add_subplot(rows, cols, i + 1)
            sel = train_gaps.filter((pl.col("dataset") == dataset) & (pl.col("model") == model) & (pl.col("hz") == hz))
            values_ms = sel["gap_s"].to_numpy() * 1e3
            title = f"{hz:g} Hz ({len(values_ms)} gaps)"
            if len(values_ms):
                shown, upper, beyond = clip_outliers(values_ms, 1e3 / hz)
                lo = min(float(shown.min()), 1e3 / hz) * 0.9
                hi = upper if beyond else max(float(shown.max()), 1e3 / hz) * 1.05
                bins: Any = np.linspace(lo, hi, 41) if hi > lo else 40
                _, edges, _ = ax.hist(shown, bins=bins, color="tab:blue")
                if beyond:  # a few long gaps (holes in the data) would squash the bulk: one red bar, log counts
                    width = float(edges[1] - edges[0]) or upper * 0.02
                    ax.bar([upper + width], [beyond], width=width, color="tab:red")
                    ax.set_yscale("log")
                    ax.set_ylim(bottom=0.7)
                    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
                    ax.yaxis.set_minor_formatter(NullFormatter())
                    ax.annotate(f"{beyond} > {upper:.0f} ms\n(max {values_ms.max():.0f} ms)", (0.98, 0.95),
                                xycoords="axes fraction", ha="right", va="top", fontsize="small", color="tab:red")
            ax.axvline(1e3 / hz, color="tab:red", linestyle="--", linewidth=1)
            ax.set_title(title, fontsize="medium")
            ax.set_xlabel("gap (ms)")
            ax.set_ylabel("pairs (count)")
        fig.suptitle(f"{dataset} / {model}: gaps between consecutive anchors (train split; dashed: 1/f)")
        save(fig, _file_name("gaps", str(dataset), str(model)))
    return written
