"""``tsfreq codebook build|eval``: AutoVLA's action codebook from manifest futures (registered by tsfreq.cli)."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from tsfreq.commands.shell import JsonOpt


def build_codebook(manifests: list[Path], to: Path, tokens: int, seed: int, iterations: int, hz: str,
                   max_primitives: int) -> dict[str, Any]:
    """Build from the train partitions under ``manifests``, write ``to``; the summary the command prints."""
    from tsfreq.errors import InputError
    from tsfreq.training.autovla import codebook as cb

    if to.is_dir():  # before the build, not after it
        raise InputError(f"--to {to}: is a folder; give the codebook file to write (e.g. {to / 'codebook.parquet'})")
    partitions = cb.find_partitions(manifests, "train", hz)
    started = time.perf_counter()
    book = cb.build_from_partitions(partitions, cb.BuildOptions(tokens, seed, iterations, max_primitives))
    build_s = time.perf_counter() - started
    book.save(to)
    header = book.header
    return {"codebook": str(to), "content_hash": book.content_hash, "tokens": header["tokens"],
            "tokens_requested": header["tokens_requested"], "mode": header["mode"],
            "primitives": header["primitives"], "distinct_primitives": header["distinct_primitives"],
            "build_s": round(build_s, 3), "partitions": [s["partition"] for s in header["sources"]]}


def evaluate_codebook(path: Path, manifests: list[Path], split: str, hz: str) -> list[dict[str, Any]]:
    """Reconstruction ADE/FDE at 3 s and 5 s per dataset (partition) of ``split``."""
    from tsfreq.training.autovla import codebook as cb

    book = cb.load(path)
    rows = cb.evaluate_partitions(book, cb.find_partitions(manifests, split, hz))
    for row in rows:
        row["codebook_hash"] = book.content_hash
        for key, value in row.items():  # a partition with no futures has no errors: null in JSON, not NaN
            if isinstance(value, float) and math.isnan(value):
                row[key] = None
    return rows


def register(app: typer.Typer) -> None:
    """Add the ``codebook`` command group to ``app``."""
    group = typer.Typer(no_args_is_help=True, help="AutoVLA's action codebook: build it, measure its error.")

    @group.command("build")
    def build(
        manifests: Annotated[list[Path], typer.Argument(help="Manifest folders (or autovla train partitions)")],
        to: Annotated[Path, typer.Option("--to", help="Codebook file to write (Parquet)")],
        tokens: Annotated[int, typer.Option("--tokens", help="Tokens wanted (fewer if the data has fewer)")] = 2048,
        seed: Annotated[int, typer.Option("--seed", help="k-means seed")] = 0,
        iterations: Annotated[int, typer.Option("--iterations", help="Lloyd iterations at most")] = 50,
        hz: Annotated[str, typer.Option("--hz", help="'max': each dataset's densest train partition; 'all'")] = "max",
        max_primitives: Annotated[int, typer.Option("--max-primitives", help="Fit on a seeded subsample "
                                                                             "beyond this")] = 200_000,
        as_json: JsonOpt = False,
    ) -> None:
        """Cluster 0.5 s motion primitives of the train futures into action tokens."""
        from tsfreq.commands.shell import emit_json, out_console, run_guarded

        summary = run_guarded(lambda: build_codebook(manifests, to, tokens, seed, iterations, hz, max_primitives))
        if as_json:
            emit_json(summary)
            return
        out_console.print(f"{summary['tokens']} tokens ({summary['tokens_requested']} requested; {summary['mode']}) "
                          f"from {summary['distinct_primitives']} distinct of {summary['primitives']} primitives "
                          f"in {summary['build_s']:.2f} s -> {summary['codebook']}", highlight=False, soft_wrap=True)
        out_console.print("in a sweep config's [[model]] params:", highlight=False, markup=False)
        out_console.print(f'params = {{ codebook = "{Path(summary["codebook"]).resolve()}", '
                          f'codebook_hash = "{summary["content_hash"][:16]}" }}', highlight=False, soft_wrap=True,
                          markup=False)

    @group.command("eval")
    def evaluate(
        codebook: Annotated[Path, typer.Argument(help="Codebook file")],
        manifests: Annotated[list[Path], typer.Argument(help="Manifest folders (or autovla partitions)")],
        split: Annotated[str, typer.Option("--split", help="Partitions of this split")] = "val",
        hz: Annotated[str, typer.Option("--hz", help="'max' (per dataset) or 'all'")] = "max",
        as_json: JsonOpt = False,
    ) -> None:
        """Encode then decode every future: reconstruction ADE/FDE at 3 s and 5 s per dataset."""
        from rich.table import Table

        from tsfreq.commands.shell import emit_json, out_console, run_guarded

        rows = run_guarded(lambda: evaluate_codebook(codebook, manifests, split, hz))
        if as_json:
            emit_json(rows)
            return
        table = Table(title=f"codebook {rows[0]['codebook_hash'][:12] if rows else ''} reconstruction (m)")
        for col in ("dataset", "split", "hz", "samples", "ade_3s", "fde_3s", "ade_5s", "fde_5s", "max_fde_5s"):
            table.add_column(col, justify="left" if col in ("dataset", "split") else "right")
        for r in rows:
            table.add_row(r["dataset"], r["split"], "-" if r["hz"] is None else f"{r['hz']:g}", f"{int(r['samples'])}",
                          *("-" if r.get(c) is None else f"{r[c]:.3f}" for c in ("ade_3s", "fde_3s", "ade_5s",
                                                                                  "fde_5s", "max_fde_5s")))
        out_console.print(table)

    app.add_typer(group, name="codebook")
