"""``tsfreq models``: the registered models, their presets and parameter counts (registered by tsfreq.cli)."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from tsfreq.commands.shell import JsonOpt


def model_rows(preset: str | None = None) -> list[dict[str, Any]]:
    """One row per (model, preset): contract, parameter count, and the study's figure where there is one.

    Counts are taken on the meta device, so listing the study's sizes allocates nothing.
    """
    from tsfreq.errors import OptionError
    from tsfreq.training.harness import registry
    from tsfreq.training.models import STUDY_PARAMETERS, parameter_count

    rows = []
    for name in registry.names():
        spec = registry.get(name)
        presets = spec.presets or {"default": {}}
        for preset_name, options in presets.items():
            if preset is not None and preset_name != preset:
                continue
            count = parameter_count(spec.factory, options)
            target = STUDY_PARAMETERS.get(name) if preset_name.split("-")[0] == "study" else None
            rows.append({
                "model": name, "contract": spec.contract, "preset": preset_name, "parameters": count,
                "study_parameters": target,
                "deviation": None if target is None else round(count / target - 1.0, 4),
                "options": options, "description": spec.description,
            })
    if preset is not None and not rows:
        raise OptionError(f"--preset {preset!r}: no registered model has it")
    return rows


def register(app: typer.Typer) -> None:
    """Add the ``models`` command to ``app``."""

    @app.command("models")
    def models(
        preset: Annotated[str | None, typer.Option("--preset", help="Only this preset (e.g. study, cpu)")] = None,
        as_json: JsonOpt = False,
        wide: Annotated[bool, typer.Option("--wide", help="Also each model's contract, options and description")] = False,
    ) -> None:
        """List the registered models with each preset's parameter count (and the study's figure)."""
        from rich.table import Table

        from tsfreq.commands.shell import emit_json, out_console, run_guarded

        rows = run_guarded(lambda: model_rows(preset))
        if as_json:
            emit_json(rows)
            return
        table = Table(title="models")
        columns = ["model", "preset", "parameters", "study", "deviation"] + (["options"] if wide else [])
        for col in columns:
            table.add_column(col, justify="right" if col in ("parameters", "study", "deviation") else "left",
                             no_wrap=col != "options")
        for row in rows:
            target, dev = row["study_parameters"], row["deviation"]
            cells = [row["model"], row["preset"], f"{row['parameters'] / 1e6:.2f} M",
                     "" if target is None else f"{target / 1e6:.0f} M", "" if dev is None else f"{dev * 100:+.1f} %"]
            if wide:
                cells.append(", ".join(f"{k}={v}" for k, v in sorted(row["options"].items())) or "–")
            table.add_row(*cells)
        out_console.print(table)
        if not wide:
            out_console.print("study: the study's parameter count; --wide: options, contracts, descriptions",
                              highlight=False)
            return
        described = {r["model"]: (r["contract"], r["description"]) for r in rows}
        for name, (contract, description) in described.items():
            out_console.print(f"[bold]{name}[/] (contract {contract}): {description}", highlight=False,
                              soft_wrap=True)
