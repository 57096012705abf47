"""``tsfreq sweep CONFIG --search racing``: successive halving over the training frequencies.

The question a full sweep answers ("which training frequency is best for this model?")
costs every frequency x every seed x the full run. Racing answers it with less:

* **rung 0** trains every frequency of the config with ``seeds[0]`` seed(s) for
  ``fractions[0]`` of that frequency's own full run (the epoch protocol: a higher
  frequency has more updates per epoch, so its rung budget is larger too), or, with
  ``protocol = "iteration_matched"``, for ``fractions[0]`` of the highest frequency's full
  run at every frequency (equal updates per rung);
* after each rung, every frequency whose paired difference against the rung's best
  (the scene- and seed-resampling bootstrap of :mod:`tsfreq.training.harness.evidence`, on the
  per-anchor val errors) is **worse** at ``confidence`` is dropped; a difference whose
  interval contains zero never drops a frequency;
* the survivors are promoted to the next rung (more seeds, a larger fraction); a run that
  continues (same frequency, same seed) starts from its previous rung's checkpoint, so it
  makes exactly the updates the uninterrupted run would have made (weights, optimizer, lr
  schedule position, RNG states and the position in the (seed, epoch) data order are
  restored; its row records ``warm_start_step``);
* it stops when one frequency is left (the answer), after the last rung (the answer is the
  best; the *set* is every survivor with no detectable difference from it), or when the
  next rung would exceed ``max_updates`` / ``max_share`` of the full sweep's updates.

Budget is counted in optimizer updates, exactly: a run's updates are its row's ``steps``
minus the update its warm start began at. The full sweep's cost is the sum over
frequencies and seeds of each full run's update count (:func:`tsfreq.training.harness.loop.run_length`).

Every run is an ordinary sweep run (:func:`tsfreq.training.harness.sweep.execute`): its row and
per-anchor file go to the config's results file, a killed search resumes where it stopped
(the decisions are recomputed from the rows, seeded, so they come out the same), a rung's
runs fan out with ``--executor ray``, and ``tsfreq report`` reads them (a rung is the
schedule ``racing@<fraction>``; a fraction of 1 is the sweep's own ``epochs`` schedule, so
extending the search into the full sweep re-uses those runs).

Assumption: a rung's ranking predicts the final one. When it does not (the curves cross
late in training) the search can drop the frequency the full sweep would choose; the
search report shows each rung's evidence so a reader can judge.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from tsfreq.errors import OptionError
from tsfreq.io import atomic_write_bytes
from tsfreq.manifests.sampling import canonical_hz
from tsfreq.training.harness.config import SCHEDULE_EPOCHS, SweepConfig, TrainProtocol, load_config
from tsfreq.training.harness.evidence import (
    DEFAULT_SEED,
    WORSE,
    Interval,
    RunErrors,
    anchor_errors,
    compare_runs,
    rng_for,
    verdict,
)
from tsfreq.training.harness.loop import RunPlan, run_length

PROTOCOLS = ("epochs", "iteration_matched")


@dataclass(frozen=True)
class SearchOptions:
    """The ``[search]`` table of a sweep config (every key optional)."""

    method: str = "racing"
    fractions: tuple[float, ...] = (0.2, 0.4)
    seeds: tuple[int, ...] = (1, 2)  # seeds per rung (the config's first n seeds)
    confidence: float = 0.95
    resamples: int = 1000
    bootstrap_seed: int = DEFAULT_SEED
    protocol: str = "epochs"
    warm_start: bool = True
    metric: str = "ade_3s"
    max_updates: int | None = None
    max_share: float | None = None

    @classmethod
    def parse(cls, table: dict[str, Any] | None, source: object = "config") -> SearchOptions:
        table = dict(table or {})
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(table) - known)
        if unknown:
            raise OptionError(f"{source}: search: unknown keys {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        for key in ("fractions", "seeds"):
            if key in table:
                if not isinstance(table[key], list) or not table[key]:
                    raise OptionError(f"{source}: search.{key}: expected a non-empty list")
                table[key] = tuple(table[key])
        options = cls(**table)
        options.check(source)
        return options

    def check(self, source: object = "config") -> None:
        if self.method != "racing":
            raise OptionError(f"{source}: search.method: {self.method!r} (only 'racing')")
        if self.protocol not in PROTOCOLS:
            raise OptionError(f"{source}: search.protocol: {self.protocol!r} is not one of {', '.join(PROTOCOLS)}")
        if len(self.fractions) != len(self.seeds):
            raise OptionError(f"{source}: search: fractions and seeds need one entry per rung "
                              f"({len(self.fractions)} vs {len(self.seeds)})")
        if any(not 0 < f <= 1 for f in self.fractions) or list(self.fractions) != sorted(self.fractions):
            raise OptionError(f"{source}: search.fractions: increasing values in (0, 1], got {list(self.fractions)}")
        if any(int(s) < 1 for s in self.seeds) or list(self.seeds) != sorted(self.seeds):
            raise OptionError(f"{source}: search.seeds: non-decreasing positive counts, got {list(self.seeds)}")
        if not 0.5 < self.confidence < 1:
            raise OptionError(f"{source}: search.confidence: {self.confidence} (between 0.5 and 1)")
        if self.resamples < 100:
            raise OptionError(f"{source}: search.resamples: {self.resamples} (at least 100)")


def schedule_name(fraction: float, protocol: str) -> str:
    """The rung's schedule: ``racing@<f>`` (``racing-im@<f>`` iteration-matched); a full epoch-protocol run is
    the sweep's own ``epochs`` schedule."""
    if protocol == "epochs" and fraction >= 1:
        return SCHEDULE_EPOCHS
    return f"racing{'-im' if protocol == 'iteration_matched' else ''}@{fraction:g}"


@dataclass
class Decision:
    """One frequency at one rung: its evidence against the rung's best and what the search did."""

    rung: int
    hz: float
    vs_hz: float
    seeds: int
    mean: float
    diff_pct: float | None
    lo_pct: float | None
    hi_pct: float | None
    verdict: str
    action: str  # "best", "promoted", "dropped", "answer", "kept"


@dataclass
class GroupSearch:
    """The search of one (dataset, model)."""

    dataset: str
    model: str
    answer: float | None = None
    answer_set: list[float] = field(default_factory=list)
    stopped: str = ""
    rungs_run: int = 0
    updates: int = 0
    full_updates: int = 0
    vs_highest: dict[str, Any] | None = None
    decisions: list[Decision] = field(default_factory=list)
    warm_starts: int = 0

    @property
    def update_share(self) -> float:
        return self.updates / self.full_updates if self.full_updates else math.nan


@dataclass
class SearchResult:
    results: Path
    groups: list[GroupSearch]
    options: SearchOptions
    ran: int = 0
    skipped: int = 0
    report_md: Path | None = None
    report_json: Path | None = None

    @property
    def updates(self) -> int:
        return sum(g.updates for g in self.groups)

    @property
    def full_updates(self) -> int:
        return sum(g.full_updates for g in self.groups)


Runner = Callable[[list[RunPlan], TrainProtocol, Path], Any]
"""Executes plans and writes their rows and per-anchor files (default: :func:`tsfreq.training.harness.sweep.execute`)."""


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-")


def checkpoint_path(results: Path, plan: RunPlan) -> str:
    """Where a racing run keeps its training state (beside the results file, one file per run)."""
    stem = Path(results).name.removesuffix(".parquet")
    name = _slug(f"{plan.dataset}_{plan.model.display}_{canonical_hz(plan.hz)}Hz_seed{plan.seed}_{plan.schedule}")
    return str(Path(results).parent / "checkpoints" / stem / f"{name}.pt")


def _row_key(plan: RunPlan) -> tuple[Any, ...]:
    return (plan.dataset, plan.model.display, plan.schedule, canonical_hz(plan.hz), plan.seed)


def _rows_by_key(results: Path) -> dict[tuple[Any, ...], dict[str, Any]]:
    from tsfreq.training.harness.results import read_results

    return {(r["dataset"], r["model"], r["schedule"], canonical_hz(float(r["hz"])), int(r["seed"])): r
            for r in read_results(results) if r["schedule"] != "baseline"}


def _run_updates(row: dict[str, Any]) -> int:
    return int(row.get("steps") or 0) - int(row.get("warm_start_step") or 0)


def _interval_record(res: Interval) -> dict[str, Any]:
    return {"diff_pct": res.pct, "lo_pct": res.pct_lo, "hi_pct": res.pct_hi, "verdict": res.verdict,
            "seeds": res.seeds, "anchors": res.anchors, "scenes": res.scenes}


def run_search(config: SweepConfig | Path, options: SearchOptions | None = None, console: Any = None,
               show_progress: bool = True, executor: str = "local", resources: dict[str, float] | None = None,
               runner: Runner | None = None, plans: list[RunPlan] | None = None) -> SearchResult:
    """Race the config's frequencies per (dataset, model); write ``<results>.search.md`` and ``.search.json``.

    ``runner`` and ``plans`` (the full sweep's epoch-protocol plans, default :func:`plan_sweep`'s)
    let a test drive the search with a fake trainer.
    """
    from tsfreq.training.harness import distributed
    from tsfreq.training.harness.sweep import execute, plan_sweep

    if distributed.launched():
        raise OptionError("--search racing runs in one process (or fans rungs out with --executor ray); "
                          "do not launch it under torchrun")
    if not isinstance(config, SweepConfig):
        config = load_config(Path(config))
    options = options or SearchOptions.parse(config.search, config.source or "config")
    if options.warm_start and (config.protocol.early_stopping > 0 or executor != "local"):
        options = replace(options, warm_start=False)  # warm starts need one process and no early stopping
    if config.threads is not None:
        import torch

        torch.set_num_threads(config.threads)
    results = Path(config.results)
    protocol = config.protocol
    def sweep_runner(plans: list[RunPlan], protocol: TrainProtocol, results: Path) -> Any:
        return execute(plans, protocol, results, config.device, console, show_progress, config.rerun_diverged,
                       executor, config.threads, resources)

    if plans is None:
        plans = plan_sweep(replace(config, iteration_matched=None))
    base = [p for p in plans if p.schedule == SCHEDULE_EPOCHS]
    groups: dict[tuple[str, str], list[RunPlan]] = {}
    for p in base:
        groups.setdefault((p.dataset, p.model.display), []).append(p)
    outcome = SearchResult(results, [], options)
    for (dataset, model), members in groups.items():
        outcome.groups.append(_race(dataset, model, members, config, options, protocol, results,
                                    runner or sweep_runner, outcome))
    write_search_report(outcome, config)
    return outcome


def _full_updates(plan: RunPlan, protocol: TrainProtocol) -> int:
    data = plan.data()
    return run_length(data.train_rows, protocol, plan.epochs, plan.steps)


def _race(dataset: str, model: str, plans: list[RunPlan], config: SweepConfig, options: SearchOptions,
          protocol: TrainProtocol, results: Path, runner: Runner, outcome: SearchResult) -> GroupSearch:
    group = GroupSearch(dataset, model)
    by = {(canonical_hz(p.hz), p.seed): p for p in plans}
    freqs = sorted({p.hz for p in plans})
    seeds = list(config.seeds)
    full = {hz: _full_updates(by[(canonical_hz(hz), seeds[0])], protocol) for hz in freqs}
    group.full_updates = sum(full[hz] * len(seeds) for hz in freqs)
    reference = max(full.values())  # iteration matching: every frequency gets the highest one's updates
    alive = list(freqs)
    history: list[dict[float, list[RunErrors]]] = []  # per rung: hz -> its runs' errors
    previous: dict[tuple[str, int], str] = {}  # (hz, seed) -> checkpoint of its last rung
    spent = 0
    for rung, (fraction, n_seeds) in enumerate(zip(options.fractions, options.seeds, strict=True)):
        use = seeds[:min(n_seeds, len(seeds))]
        schedule = schedule_name(fraction, options.protocol)
        rung_plans = []
        for hz in alive:
            for seed in use:
                plan = by[(canonical_hz(hz), seed)]
                if options.protocol == "iteration_matched":
                    stop = math.ceil(fraction * reference - 1e-9)
                    plan = replace(plan, schedule=schedule, epochs=None, steps=reference,
                                   stop_at=stop if stop < reference else None, pairs=())
                elif fraction < 1:
                    plan = replace(plan, schedule=schedule, stop_at=math.ceil(fraction * full[hz] - 1e-9), pairs=())
                else:
                    plan = replace(plan, pairs=())
                if options.warm_start:
                    ckpt = checkpoint_path(results, plan)
                    resume = previous.get((canonical_hz(hz), seed))
                    plan = replace(plan, checkpoint=ckpt if rung < len(options.fractions) - 1 else None,
                                   resume=resume if resume and Path(resume).is_file() else None)
                rung_plans.append(plan)
        planned = _planned_updates(rung_plans, full, reference, options, _rows_by_key(results))
        budget = options.max_updates
        if options.max_share is not None:
            share_cap = int(options.max_share * group.full_updates)
            budget = share_cap if budget is None else min(budget, share_cap)
        if budget is not None and rung > 0 and spent + planned > budget:
            group.stopped = f"budget: rung {rung} would bring the updates to {spent + planned} of {budget}"
            break
        summary = runner(rung_plans, protocol, results)
        outcome.ran += len(getattr(summary, "ran", []))
        outcome.skipped += len(getattr(summary, "skipped", []))
        rows = _rows_by_key(results)
        errors: dict[float, list[RunErrors]] = {}
        for plan in rung_plans:
            row = rows[_row_key(plan)]
            spent += _run_updates(row)
            group.warm_starts += int(row.get("warm_start_step") is not None)
            if plan.checkpoint:
                previous[(canonical_hz(plan.hz), plan.seed)] = plan.checkpoint
            if row.get("diverged"):
                continue
            anchors, scenes, cols = anchor_errors(results, row)
            errors.setdefault(plan.hz, []).append(RunErrors(plan.hz, plan.seed, anchors, scenes,
                                                            cols[options.metric], str(results)))
        group.rungs_run = rung + 1
        group.updates = spent
        if not errors:
            group.stopped = f"rung {rung}: every run diverged"
            break
        history.append(errors)
        means = {hz: float(sum(float(e.values[~_nan(e.values)].mean()) for e in errs) / len(errs))
                 for hz, errs in errors.items()}
        best = min(means, key=lambda h: means[h])
        survivors = []
        final = rung == len(options.fractions) - 1
        for hz in sorted(errors):
            if hz == best:
                group.decisions.append(Decision(rung, hz, best, len(errors[hz]), means[hz], None, None, None,
                                                "best", "best"))
                survivors.append(hz)
                continue
            res = compare_runs(errors[hz], errors[best], options.resamples,
                               rng_for(options.bootstrap_seed, dataset, model, rung, f"{hz:g}", f"{best:g}"),
                               options.confidence)
            word = verdict(res.lo, res.hi)
            dropped = word == WORSE
            if not dropped:
                survivors.append(hz)
            group.decisions.append(Decision(rung, hz, best, res.seeds, means[hz], res.pct, res.pct_lo, res.pct_hi,
                                            word, "dropped" if dropped else ("kept" if final else "promoted")))
        alive = [h for h in alive if h in survivors]
        group.answer, group.answer_set = best, sorted(survivors)
        if len(alive) == 1:
            group.stopped = f"rung {rung}: one frequency left"
            break
        if final:
            group.stopped = f"rung {rung}: last rung; {len(alive)} frequencies not detectably different"
    group.vs_highest = _vs_highest(group, history, options, dataset, model)
    for path in previous.values():  # the search is decided: its warm-start checkpoints are not needed again
        Path(path).unlink(missing_ok=True)
    return group


def _nan(values: Any) -> Any:
    import numpy as np

    return ~np.isfinite(values)


def _planned_updates(plans: list[RunPlan], full: dict[float, int], reference: int, options: SearchOptions,
                     rows: dict[tuple[Any, ...], dict[str, Any]]) -> int:
    """The updates a rung's plans will cost (already finished runs count what they cost)."""
    total = 0
    for plan in plans:
        row = rows.get(_row_key(plan))
        if row is not None:
            total += _run_updates(row)
            continue
        end = plan.stop_at or (reference if options.protocol == "iteration_matched" else full[plan.hz])
        start = 0
        if plan.resume:
            import torch

            start = int(torch.load(plan.resume, map_location="cpu", weights_only=False)["step"])
        total += end - start
    return total


def _vs_highest(group: GroupSearch, history: list[dict[float, list[RunErrors]]], options: SearchOptions,
                dataset: str, model: str) -> dict[str, Any] | None:
    """The answer against the highest frequency, at the last rung where both ran."""
    if group.answer is None or not history:
        return None
    highest = max(hz for rung in history for hz in rung)
    if highest == group.answer:
        return {"hz": highest, "verdict": "reference"}
    both = [i for i, rung in enumerate(history) if highest in rung and group.answer in rung]
    if not both:
        return {"hz": highest, "verdict": None}
    rung = both[-1]
    res = compare_runs(history[rung][group.answer], history[rung][highest], options.resamples,
                       rng_for(options.bootstrap_seed, dataset, model, "highest", rung), options.confidence)
    return {"hz": highest, "rung": rung, **_interval_record(res)}


def write_search_report(result: SearchResult, config: SweepConfig) -> None:
    """``search.md`` and ``search.json`` beside the results file."""
    folder = Path(result.results).parent
    stem = Path(result.results).name.removesuffix(".parquet")
    lines = [f"# Racing search: {config.source or result.results}", "",
             f"Rungs: fractions {list(result.options.fractions)} of each frequency's full run "
             f"({result.options.protocol} protocol), seeds {list(result.options.seeds)}; a frequency is dropped when "
             f"its paired {result.options.confidence:.0%} interval against the rung's best is entirely worse "
             f"({result.options.resamples} resamples, seed {result.options.bootstrap_seed}); warm starts "
             f"{'on' if result.options.warm_start else 'off'}.", "",
             "| dataset | model | answer | set | vs highest | rungs | stopped | updates | full sweep | share | "
             "warm starts |", "|---|---|---:|---|---|---:|---|---:|---:|---:|---:|"]
    for g in result.groups:
        vs = g.vs_highest or {}
        vs_text = "–" if not vs else (vs.get("verdict") or "–") if "diff_pct" not in vs else (
            f"{vs['diff_pct']:+.2f}% [{vs['lo_pct']:+.2f}%, {vs['hi_pct']:+.2f}%] {vs['verdict']} vs {vs['hz']:g} Hz")
        lines.append(f"| {g.dataset} | {g.model} | {'–' if g.answer is None else f'{g.answer:g} Hz'} | "
                     f"{', '.join(f'{h:g}' for h in g.answer_set)} | {vs_text} | {g.rungs_run} | {g.stopped} | "
                     f"{g.updates:,} | {g.full_updates:,} | {g.update_share:.1%} | {g.warm_starts} |")
    lines += ["", f"Total: {result.updates:,} optimizer updates against {result.full_updates:,} for the full sweep "
              f"({result.updates / max(result.full_updates, 1):.1%})."]
    for g in result.groups:
        lines += ["", f"## {g.dataset} · {g.model}: rung decisions", "",
                  "| rung | hz | seeds | mean | vs | Δ [CI] | verdict | action |", "|---:|---:|---:|---:|---:|---|---|---|"]
        for d in g.decisions:
            ci = "–" if d.diff_pct is None else f"{d.diff_pct:+.2f}% [{d.lo_pct:+.2f}%, {d.hi_pct:+.2f}%]"
            lines.append(f"| {d.rung} | {d.hz:g} | {d.seeds} | {d.mean:.3f} | {d.vs_hz:g} | {ci} | {d.verdict} | "
                         f"{d.action} |")
    result.report_md = folder / f"{stem}.search.md"
    result.report_json = folder / f"{stem}.search.json"
    atomic_write_bytes(result.report_md, ("\n".join(lines) + "\n").encode())
    record = {"results": str(result.results), "options": asdict(result.options), "updates": result.updates,
              "full_updates": result.full_updates, "ran": result.ran, "skipped": result.skipped,
              "groups": [{**{k: v for k, v in asdict(g).items() if k != "decisions"}, "update_share": g.update_share,
                          "decisions": [asdict(d) for d in g.decisions]} for g in result.groups]}
    atomic_write_bytes(result.report_json, json.dumps(record, indent=2, default=str).encode())
