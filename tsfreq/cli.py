"""The ``tsfreq`` command line: a thin typer shell over the library functions.

Each command parses options, calls one library function and renders its result (rich
tables for people, ``--json`` for machines). Failures raised as TsfreqError print their
message and exit 2 (bad input) or 1 (a failed check). Further command groups register
themselves from ``tsfreq.commands.<name>`` modules (see :data:`COMMAND_MODULES`).
"""

from __future__ import annotations

import importlib
import sys
from contextlib import nullcontext
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from tsfreq import __version__
from tsfreq.commands.process import _exit_status, guarded_entry, pyarrow_without_pandas, run_process
from tsfreq.commands.shell import (
    ExecutorOpt,
    JsonOpt,
    QuietOpt,
    build_progress,
    check_out_folder,
    console,
    emit_json,
    out_console,
    parse_hz_text,
    progress_enabled,
    run_guarded,
)
from tsfreq.commands.typer_tweaks import install as _install_typer_tweaks
from tsfreq.manifests import DEFAULT_CHUNK_FRAMES

__all__ = ["_exit_status", "app", "main", "pyarrow_without_pandas", "run"]

_install_typer_tweaks()  # plain values without pydantic (start-up time), list types in help: commands.typer_tweaks
app = typer.Typer(add_completion=False, no_args_is_help=True, help="Temporal sampling frequency for E2E driving data.")

COMMAND_MODULES = ("stats", "training", "sweep", "models", "codebook")
"""Optional command modules: each exposes ``register(app)``; absent modules are skipped."""


def parse_adapter_options(items: list[str] | None) -> dict[str, Any]:
    """``KEY=VALUE`` pairs into adapter options; numbers and true/false are converted."""
    from tsfreq.errors import OptionError

    options: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise OptionError(f"--option {item!r}: use KEY=VALUE")
        value: Any = raw
        if raw.lower() in ("true", "false"):
            value = raw.lower() == "true"
        else:
            for cast in (int, float):
                try:
                    value = cast(raw)
                    break
                except ValueError:
                    continue
        options[key.strip()] = value
    return options


def _index_options(split_file: Path | None, val_fraction: float, workers: int | str, on_corrupt: str,
                   gap_s: float | None, crc: str | None, option: list[str] | None) -> Any:
    """IndexOptions from the shared indexing flags; adapter-specific ones go to ``extra``."""
    from tsfreq.adapters import IndexOptions
    from tsfreq.errors import OptionError

    if on_corrupt not in ("error", "skip"):
        raise OptionError(f"--on-corrupt: {on_corrupt!r} must be 'error' or 'skip'")
    if str(workers).strip().lower() == "auto":
        workers = "auto"
    else:
        try:
            workers = int(workers)
        except ValueError:
            raise OptionError(f"--workers: {workers!r} is not a count or auto") from None
        if workers < 1:
            raise OptionError(f"--workers: {workers} must be at least 1")
    extra = {"gap_s": gap_s, "crc": crc, **parse_adapter_options(option)}
    return IndexOptions(split_file=split_file, val_fraction=val_fraction, workers=workers, on_corrupt=on_corrupt,
                        extra={k: v for k, v in extra.items() if v is not None})


def storage_location(path: Path) -> Path | str:
    """``path`` as the user gave it: a URL again where Path folded its ``//`` (see tsfreq.storage)."""
    from tsfreq.storage import location

    return location(path)


DatasetOpt = Annotated[str, typer.Option("--dataset", "-d", help="pave, nuscenes, waymo, or timeline (a user-written timeline)")]
RootOpt = Annotated[Path | None, typer.Option("--root", help="Dataset root (default: the bundled sample)")]
SplitFileOpt = Annotated[Path | None, typer.Option("--split-file", help="JSON/TOML {split: [scene, ...]}")]
ValFractionOpt = Annotated[float, typer.Option("--val-fraction", help="Default split: share of scenes in val")]
WorkersOpt = Annotated[str, typer.Option("--workers", help="Parallel workers for indexing: N, or auto")]
OnCorruptOpt = Annotated[str, typer.Option("--on-corrupt", help="error (default) or skip and count")]
GapOpt = Annotated[float | None, typer.Option("--gap-s", help="PAVE: new drive after a gap longer than this (s)")]
OptionOpt = Annotated[
    list[str] | None,
    typer.Option("--option", "-o", help="Adapter option KEY=VALUE (e.g. nuScenes version=mini, command_horizon_s=3)"),
]
CrcOpt = Annotated[str | None, typer.Option("--crc", help="Waymo: header (default; never reads JPEGs) or full")]
OutOpt = Annotated[Path, typer.Option("--out", help="Output folder (default ./tsfreq-out)")]
DEFAULT_OUT = Path("tsfreq-out")
"""Never the checkout's ``manifests/`` folder, which holds the committed golden cards."""
WideOpt = Annotated[bool, typer.Option("--wide", help="All columns (the default view fits 80 columns)")]
FollowSymlinksOpt = Annotated[
    bool, typer.Option("--follow-symlinks", help="Allow symbolic links below the root that stay inside it")
]
RayCpusOpt = Annotated[
    int | None, typer.Option("--ray-cpus", help="CPUs of a local Ray started for --executor ray (default: all)")
]


def _executor_spec(executor: str, ray_cpus: int | None) -> Any:
    """The ExecutorSpec of ``--executor`` and ``--ray-cpus`` (OptionError for a bad value)."""
    from tsfreq.executors import ExecutorSpec

    return ExecutorSpec(executor.strip().lower(), ray_cpus)


def _executor_chatter_to_stderr(spec: Any) -> Any:
    """While Ray runs, its own console lines (task retries, worker warnings) go to stderr.

    Ray's driver prints them to stdout from a background thread; stdout is for results
    (``--json`` must stay one JSON document), which are printed after the work is done.
    """
    import contextlib

    return contextlib.redirect_stdout(sys.stderr) if spec.kind == "ray" else contextlib.nullcontext()


@app.command()
def index(
    dataset: DatasetOpt,
    out: OutOpt = DEFAULT_OUT,
    root: RootOpt = None,
    split_file: SplitFileOpt = None,
    val_fraction: ValFractionOpt = 0.2,
    workers: WorkersOpt = "1",
    on_corrupt: OnCorruptOpt = "error",
    gap_s: GapOpt = None,
    crc: CrcOpt = None,
    option: OptionOpt = None,
    follow_symlinks: FollowSymlinksOpt = False,
    executor: ExecutorOpt = "local",
    ray_cpus: RayCpusOpt = None,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Read a native dataset into OUT/timeline/dataset=<d>/ (timeline, poses, index.json)."""

    def work() -> Any:
        from tsfreq import storage
        from tsfreq.adapters import index_dataset
        from tsfreq.adapters.base import index_progress
        from tsfreq.executors import open_executor
        from tsfreq.manifests.indexing import index_into
        from tsfreq.sample_data import bundled_root

        check_out_folder(out)
        options = _index_options(split_file, val_fraction, workers, on_corrupt, gap_s, crc, option)
        options.follow_symlinks = follow_symlinks
        spec = _executor_spec(executor, ray_cpus)
        given_root = storage.check_root(dataset, root)  # a URL root: WOD-E2E shards read by byte ranges
        dataset_root = Path(given_root) if given_root is not None else bundled_root(dataset)
        with build_progress(progress_enabled(quiet, as_json)) as shown, index_progress(shown.index_hook), \
                open_executor(spec), _executor_chatter_to_stderr(spec):
            result = index_dataset(dataset, dataset_root, options)
        # a URL OUT: written in a local work folder, then uploaded; the same lock as build-manifest's
        with storage.writable_out(out, "index", [dataset]) as target:
            report = index_into(target.folder, result, options)
            report.notes[:0] = target.notes
        return report

    report = run_guarded(work)
    for note in report.notes:
        console.print(f"[bold]note:[/] {note}", highlight=False, soft_wrap=True)
    record = report.record
    if as_json:
        emit_json(record)
        return
    table = Table(title=f"timeline: {dataset}")
    for key in ("frames", "scenes", "native_rate_hz", "timeline_content_hash"):
        table.add_row(key, str(record[key]))
    for key, value in record["skipped"].items():
        table.add_row(f"skipped: {key}", str(value))
    out_console.print(table)


@app.command("build-manifest")
def build_manifest(
    dataset: DatasetOpt,
    hz: Annotated[str | None, typer.Option("--hz", help="e.g. 2,4,8 or 7.5 or 2,4,...,20 (default: the study's sweep)")] = None,
    model: Annotated[list[str] | None, typer.Option("--model", "-m", help="Contract(s); repeat or comma-separate")] = None,
    out: OutOpt = DEFAULT_OUT,
    root: RootOpt = None,
    phase: Annotated[float, typer.Option("--phase", help="Grid offset in seconds, in [0, 1/f)")] = 0.0,
    phases: Annotated[int, typer.Option("--phases", help="Build N phase-shifted replicas")] = 1,
    val_hz: Annotated[float | None, typer.Option("--val-hz", help="Val split frequency (default: highest --hz)")] = None,
    tolerance: Annotated[float, typer.Option("--tolerance", help="Snap tolerance, x the scene's median gap")] = 0.55,
    contracts: Annotated[Path | None, typer.Option("--contracts", help="TOML file overriding contracts")] = None,
    split_file: SplitFileOpt = None,
    val_fraction: ValFractionOpt = 0.2,
    workers: WorkersOpt = "1",
    on_corrupt: OnCorruptOpt = "error",
    gap_s: GapOpt = None,
    crc: CrcOpt = None,
    option: OptionOpt = None,
    timeline: Annotated[Path | None, typer.Option("--timeline", help="Build from this stored timeline folder (from `tsfreq index`) instead of the inputs")] = None,
    reindex: Annotated[bool, typer.Option("--reindex", help="Index the inputs even when OUT holds a current timeline of them")] = False,
    strict: Annotated[bool, typer.Option("--strict", help="An empty partition or a low kept share is an error")] = False,
    clean: Annotated[bool, typer.Option("--clean", help="Remove this dataset's partitions the build does not produce")] = False,
    executor: ExecutorOpt = "local",
    ray_cpus: RayCpusOpt = None,
    chunk_frames: Annotated[int, typer.Option("--chunk-frames", help="Frames per whole-scene chunk (one Ray task each): bounds the build's memory; never changes the output")] = DEFAULT_CHUNK_FRAMES,
    quiet: QuietOpt = False,
    wide: WideOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Build one verified manifest per (model, split, frequency) under OUT.

    Partitions of other models, frequencies and datasets already in OUT are kept.
    """

    def work() -> Any:
        from tsfreq import storage
        from tsfreq.adapters import dataset_info
        from tsfreq.adapters.base import index_progress
        from tsfreq.manifests.builder import BuildOptions, build_manifests

        check_out_folder(out)
        info = dataset_info(dataset)
        freqs = parse_hz_text(hz) if hz is not None else list(info.default_sweep_hz)
        models = [m.strip() for item in (model or []) for m in item.split(",") if m.strip()] or None
        given_root = storage.check_root(dataset, root)  # a URL root: WOD-E2E shards read by byte ranges
        # a URL OUT (or --timeline) is mirrored into a local work folder, built there, then uploaded
        with storage.writable_out(out, "build-manifest") as target, \
                storage.local_timeline(timeline) if timeline is not None else nullcontext() as stored:
            options = BuildOptions(
                dataset=dataset, hz=[float(f) for f in freqs], out=target.folder,
                root=Path(given_root) if given_root is not None else None, models=models, phase_s=phase,
                phases=phases, val_hz=val_hz, tolerance_factor=tolerance, contracts_file=contracts,
                index=_index_options(split_file, val_fraction, workers, on_corrupt, gap_s, crc, option),
                strict=strict, clean=clean, timeline=stored, reindex=reindex, chunk_frames=chunk_frames,
                executor=_executor_spec(executor, ray_cpus),
            )
            with build_progress(progress_enabled(quiet, as_json)) as shown, index_progress(shown.index_hook), \
                    _executor_chatter_to_stderr(options.executor):
                report = build_manifests(options, progress=shown.partition)
            if isinstance(given_root, str):
                from tsfreq.manifests.publish import locked
                from tsfreq.manifests.roots import record_url_root

                with locked(target.folder):
                    record_url_root(target.folder, dataset, given_root)
            report.notes[:0] = target.notes
            report.out = Path(target.url) if storage.is_url(target.url) else report.out
        return report

    report = run_guarded(work)
    for note in report.notes:
        console.print(f"[bold]note:[/] {note}", highlight=False, soft_wrap=True)
    for warning in report.warnings:
        console.print(f"[bold yellow]warning:[/] {warning}", highlight=False, soft_wrap=True)
    if as_json:
        emit_json({
            "out": str(storage_location(report.out)), "dataset": report.dataset, "native_hz": report.native_hz,
            "frames": report.frames, "scenes": report.scenes, "skipped": report.skipped,
            "partitions": [p.__dict__ for p in report.partitions], "warnings": report.warnings,
            "notes": report.notes,
        })
        return
    table = Table(title=f"{report.dataset}: {report.frames} frames, {report.scenes} scenes, "
                  f"native {report.native_hz:.2f} Hz")
    columns = ["model", "split", "hz", "anchors", "dropped"] + (["dropped by reason", "content hash"] if wide else [])
    for col in columns:
        table.add_column(col, justify="right" if col in ("hz", "anchors", "dropped") else "left",
                         overflow="fold")
    for p in report.partitions:
        cells = [p.model, p.split, p.hz, str(p.rows), str(p.dropped_rows)]
        if wide:
            reasons = ", ".join(f"{k}={v}" for k, v in sorted(p.dropped_by_reason.items())) or "–"
            cells += [reasons, p.content_hash]
        table.add_row(*cells)
    out_console.print(table)
    if report.skipped:
        out_console.print("skipped while indexing: " + ", ".join(f"{k}={v}" for k, v in sorted(report.skipped.items())))
    out_console.print(f"wrote {len(report.partitions)} partitions and release.json to {storage_location(report.out)}")


@app.command()
def verify(
    out: Annotated[Path, typer.Argument(help="Manifest folder or release bundle (.tar.gz)")],
    rebuild: Annotated[bool, typer.Option("--rebuild", help="Also rebuild from the recorded timeline and compare")] = False,
    reindex: Annotated[bool, typer.Option("--reindex", help="With --rebuild: rebuild from the raw inputs instead")] = False,
    root: Annotated[list[str] | None, typer.Option("--root", help="DATASET=DIR to relocate a dataset root (default: the recorded one)")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Re-hash every partition (and with --rebuild, rebuild and compare); exit 1 on any mismatch."""

    def work() -> Any:
        from tsfreq.manifests.release_bundle import verify_release
        from tsfreq.manifests.roots import parse_roots
        from tsfreq.storage import verify_location

        # a manifest folder or a `tsfreq release` bundle (local or a URL); roots default to the recorded ones
        return verify_location(out, lambda folder: verify_release(folder, rebuild, parse_roots(root), reindex))

    report = run_guarded(work)
    for note in report.notes:
        console.print(f"[bold]note:[/] {note}", highlight=False, soft_wrap=True)
    if as_json:
        emit_json({"ok": report.ok, "checked": report.checked, "failures": report.failures, "notes": report.notes})
    else:
        for failure in report.failures:
            console.print(f"[bold red]mismatch:[/] {failure}", highlight=False, soft_wrap=True)
        status = "[green]ok[/]" if report.ok else f"[red]{len(report.failures)} failure(s)[/]"
        out_console.print(f"verified {report.checked} partition checks: {status}")
    if not report.ok:
        raise typer.Exit(1)


@app.command("sample-data")
def sample_data(
    dataset: DatasetOpt,
    out: Annotated[Path, typer.Option("--out", help="Where to write the sample")] = Path("sample-data"),
    as_json: JsonOpt = False,
) -> None:
    """Write the bundled sample of DATASET in its native layout under OUT."""

    def work() -> Path:
        from tsfreq.sample_data import write_sample

        return write_sample(dataset, out)

    path = run_guarded(work)
    if as_json:
        emit_json({"dataset": dataset, "path": str(path)})
        return
    out_console.print(f"wrote the {dataset} sample to {path}", highlight=False, soft_wrap=True)


@app.command()
def golden(
    check: Annotated[bool, typer.Option("--check", help="Compare instead of writing")] = False,
    to: Annotated[Path, typer.Option("--to", help="Folder of the committed cards")] = Path("manifests"),
    dataset: Annotated[list[str] | None, typer.Option("--dataset", "-d")] = None,
) -> None:
    """Write (or --check) the golden release cards of the bundled samples."""

    def work() -> list[str]:
        from tsfreq.manifests.golden import check_cards, write_cards

        return check_cards(to, dataset) if check else write_cards(to, dataset)

    lines = run_guarded(work)
    for line in lines:
        out_console.print(line, highlight=False)
    if check and any(line.startswith("DIFF") for line in lines):
        raise typer.Exit(1)


@app.command()
def contracts(
    file: Annotated[Path | None, typer.Option("--contracts", help="TOML overrides")] = None,
    as_json: JsonOpt = False,
) -> None:
    """List the model contracts (Valid_m requirements)."""
    from tsfreq.manifests.contracts import load_contracts

    found = run_guarded(lambda: load_contracts(file))
    if as_json:
        emit_json({name: c.as_record() for name, c in found.items()})
        return
    table = Table(title="model contracts")
    for col in ("name", "cameras", "context offsets (s)", "history", "future", "calibration", "recon (s)"):
        table.add_column(col)
    for c in found.values():
        table.add_row(
            c.name, c.cameras if isinstance(c.cameras, str) else ", ".join(c.cameras),
            ", ".join(f"{o:g}" for o in c.context_offsets_s), f"{c.history_steps} x {c.history_step_s:g} s",
            f"{c.future_steps} x {c.future_step_s:g} s", "yes" if c.requires_calibration else "no",
            "" if c.recon_offset_s is None else f"{c.recon_offset_s:g}",
        )
    out_console.print(table)


def _print_version(value: bool) -> None:
    if value:
        out_console.print(__version__)
        raise typer.Exit()


@app.callback()
def _options(
    show_version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                               help="Print the tsfreq version and exit")] = False,
) -> None:
    """Temporal sampling frequency for E2E driving data."""


@app.command()
def version() -> None:
    """Print the tsfreq version."""
    out_console.print(__version__)


def _register_optional_commands() -> None:
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"tsfreq.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"tsfreq.commands.{name}":
                continue
            raise
        module.register(app)


_register_optional_commands()


def main() -> None:
    """The ``tsfreq`` entry point: the one error policy of :func:`tsfreq.commands.process.guarded_entry`."""
    guarded_entry(app)


def run() -> None:
    """The console script (``tsfreq``, ``python -m tsfreq``): :func:`main` in a process of its own."""
    run_process(main)
