"""Iteration plans: exact-step matching, the paper's paired iteration-matched runs and their table.

Owns: :func:`matched_schedule` (every hz gets the optimizer updates of ``epochs`` epochs
at ``reference_hz``, from :func:`tsfreq.manifests.stats.plan_iterations`),
:func:`pair_schedule` (the schedule name of one side of a pair) and
:func:`paired_table` (the paper's Table 2 form).

A *pair* is ``[hz, epochs, vs_hz, vs_epochs]``: a lower or intermediate frequency trained
for more epochs against a higher one trained for fewer, so that training volume
(frequency x epochs) is about equal. The table gives, per (dataset, model, pair), both
configurations, their mean update counts, ADE/FDE at 3 s and 5 s (means over the seeds
that did not diverge) and the difference of the first against the second in percent,
``100 * (first - vs) / vs`` (negative: the first configuration is better).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import polars as pl

from tsfreq.manifests.sampling import canonical_hz
from tsfreq.training.harness.config import SCHEDULE_EPOCHS, IterationMatched, TrainProtocol

PAIR_METRICS = ("ade_3s", "fde_3s", "ade_5s", "fde_5s")
_LABEL = re.compile(r"^(?P<hz>[0-9.]+)Hz x (?P<ep>[0-9.e+-]+)ep vs (?P<vs_hz>[0-9.]+)Hz x (?P<vs_ep>[0-9.e+-]+)ep$")


def matched_schedule(out: Path, matched: IterationMatched, samples_per_update: int
                     ) -> dict[tuple[str, str, str], tuple[float, int]]:
    """(dataset, contract, hz label) -> (matched epochs, reference updates), from ``plan_iterations``."""
    from tsfreq.manifests.stats import plan_iterations, stats_session

    assert matched.reference_hz is not None and matched.epochs is not None
    with stats_session(out) as con:
        table = plan_iterations(con, matched.reference_hz, matched.epochs, samples_per_update)
    plan: dict[tuple[str, str, str], tuple[float, int]] = {}
    for row in table.to_pylist():
        plan[(row["dataset"], row["model"], canonical_hz(row["hz"]))] = (
            float(row["matched_epochs"] or 0.0), int(row["reference_steps"]))
    return plan


def pair_schedule(epochs: float, protocol: TrainProtocol) -> tuple[str, float]:
    """(schedule name, epochs) of a pair side: the main ``epochs`` schedule when it has the protocol's length."""
    if protocol.steps is None and math.isclose(epochs, protocol.epochs):
        return SCHEDULE_EPOCHS, protocol.epochs
    return f"epochs@{epochs:g}", float(epochs)


def _side_rows(group: pl.DataFrame, hz: float, epochs: float, other_epochs: float, same_hz: bool) -> pl.DataFrame:
    side = group.filter((pl.col("hz") - hz).abs() < 1e-9)
    if same_hz and side.height:  # both sides at one frequency: split by the epochs actually trained
        side = side.filter((pl.col("epochs") - epochs).abs() < (pl.col("epochs") - other_epochs).abs())
    return side


def _mean(frame: pl.DataFrame, column: str) -> float | None:
    if column not in frame.columns or frame.height == 0:
        return None
    value = frame[column].drop_nulls().mean()
    return None if value is None else float(value)  # type: ignore[arg-type]


def paired_table(frame: pl.DataFrame) -> pl.DataFrame:
    """The paired iteration-matched table of a results frame (empty when no run belongs to a pair)."""
    schema: dict[str, Any] = {"dataset": pl.String, "model": pl.String, "pair": pl.String, "config": pl.String,
                              "seeds": pl.Int64, "updates": pl.Float64}
    schema.update({m: pl.Float64 for m in PAIR_METRICS})
    schema.update({"vs_config": pl.String, "vs_seeds": pl.Int64, "vs_updates": pl.Float64})
    schema.update({f"vs_{m}": pl.Float64 for m in PAIR_METRICS})
    schema.update({f"delta_{m}_pct": pl.Float64 for m in PAIR_METRICS})
    if "pairs" not in frame.columns or frame.height == 0:
        return pl.DataFrame(schema=schema)
    runs = frame.filter(pl.col("pairs").is_not_null() & (pl.col("pairs") != "[]"))
    if "diverged" in runs.columns:
        runs = runs.filter(~pl.col("diverged").fill_null(False))
    exploded = runs.with_columns(pl.col("pairs").str.json_decode(pl.List(pl.String))
                                 .alias("pair")).explode("pair")
    out = []
    for (dataset, model, pair), group in exploded.group_by(["dataset", "model", "pair"], maintain_order=True):
        match = _LABEL.match(str(pair))
        if match is None:
            continue
        hz, ep, vs_hz, vs_ep = (float(match[k]) for k in ("hz", "ep", "vs_hz", "vs_ep"))
        same = abs(hz - vs_hz) < 1e-9
        a = _side_rows(group, hz, ep, vs_ep, same)
        b = _side_rows(group, vs_hz, vs_ep, ep, same)
        row: dict[str, Any] = {"dataset": dataset, "model": model, "pair": pair,
                               "config": f"{canonical_hz(hz)} Hz x {ep:g} ep", "seeds": a.height,
                               "updates": _mean(a, "steps"),
                               "vs_config": f"{canonical_hz(vs_hz)} Hz x {vs_ep:g} ep", "vs_seeds": b.height,
                               "vs_updates": _mean(b, "steps")}
        for m in PAIR_METRICS:
            first, second = _mean(a, m), _mean(b, m)
            row[m], row[f"vs_{m}"] = first, second
            row[f"delta_{m}_pct"] = (100.0 * (first - second) / second
                                     if first is not None and second not in (None, 0.0) else None)
        out.append(row)
    return pl.DataFrame(out, schema=schema)
