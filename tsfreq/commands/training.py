"""``tsfreq export ...``: hand manifests to other tools' input formats (registered by tsfreq.cli)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from tsfreq.commands.shell import JsonOpt


def register(app: typer.Typer) -> None:
    """Add the ``export`` command group to ``app``."""
    export_app = typer.Typer(no_args_is_help=True, help="Export manifests to other tools' input formats.")

    @export_app.command("autovla")
    def autovla(
        out: Annotated[Path, typer.Argument(help="Manifest folder (or one autovla partition folder)")],
        to: Annotated[Path, typer.Option("--to", help="Folder to write the per-sample JSON files into")],
        template: Annotated[Path | None, typer.Option("--template", help="TOML prompt template")] = None,
        root: Annotated[list[str] | None, typer.Option(
            "--root", help="DATASET=DIR (repeatable) or DIR: relocate dataset roots (default: the recorded ones)")] = None,
        as_json: JsonOpt = False,
    ) -> None:
        """One JSON per sample in the AutoVLA input contract, plus a chat-message form."""
        from tsfreq.commands.shell import emit_json, out_console, run_guarded

        def work() -> list[dict[str, Any]]:
            from tsfreq.errors import InputError
            from tsfreq.manifests.layout import MANIFEST_FILE, list_partitions, parse_partition
            from tsfreq.manifests.roots import parse_roots
            from tsfreq.storage import location, readable_out, readable_partition
            from tsfreq.training.autovla.export import export_autovla

            where = location(out)  # a URL: its cached mirror (a partition URL: that partition's)
            folder = where if isinstance(where, Path) else readable_partition(where) if (
                where.rstrip("/").rsplit("/", 1)[-1] in (MANIFEST_FILE,) or "/hz=" in where) else readable_out(where)
            if (folder / MANIFEST_FILE).is_file():
                targets = [(folder, to)]
            else:
                if not folder.is_dir():
                    raise InputError(f"{out}: not a manifest folder")
                rels = [r for r in list_partitions(folder) if parse_partition(r).model == "autovla"]
                if not rels:
                    raise InputError(f"{out}: no autovla partitions (build them with --model autovla)")
                targets = [(folder / r, to / r) for r in rels]
            done = []
            roots = parse_roots(root)
            for partition, target in targets:
                report = export_autovla(partition, roots or None, target, template)
                done.append({"partition": str(partition), "to": str(target), "samples": report.samples,
                             "images_extracted": report.images_extracted})
            return done

        done = run_guarded(work)
        if as_json:
            emit_json(done)
            return
        for item in done:
            out_console.print(f"{item['samples']} samples from {item['partition']} -> {item['to']}", highlight=False,
                              soft_wrap=True)

    app.add_typer(export_app, name="export")
