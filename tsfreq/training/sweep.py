"""The frequency sweep: plan every (dataset, model, schedule, hz, seed) run, execute the unfinished ones.

Owns: :class:`RunPlan`, :class:`ManifestRunData`, :func:`plan_sweep`, :func:`execute`,
:func:`run_sweep`, :func:`ensure_manifests`, :func:`val_partition` and :class:`SweepSummary`.

What makes the numbers comparable across frequencies is that only the training
partition changes: the model, its preset, the optimizer, lr, batch size, schedule and
the validation anchors (one partition per dataset and contract, built at the highest
frequency) are the same for every run. Each finished run appends one row to
``results.parquet`` (written atomically after every run, so an interrupted sweep loses at
most the run in progress); before the first run on a val set, the kinematic baselines
(:mod:`tsfreq.training.evaluation`) are scored on it and written as rows too.

A diverged run (:mod:`tsfreq.training.loop`) is written with ``diverged = true`` and the
sweep goes on; a resume skips it like any finished run unless ``rerun_diverged`` is set.

Determinism: every run seeds Python, NumPy and torch, orders each epoch by
(seed, epoch) alone (:func:`tsfreq.training.sharding.epoch_order`), seeds the loader's
generator and workers, and runs with ``torch.use_deterministic_algorithms(True,
warn_only=True)``; what still cannot be reproduced bit for bit is recorded in the row's
``deterministic`` and ``determinism_notes`` columns.
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tsfreq.errors import InputError
from tsfreq.manifests.sampling import canonical_hz
from tsfreq.training.config import (
    SCHEDULE_EPOCHS,
    DatasetEntry,
    ModelEntry,
    SweepConfig,
    TrainProtocol,
    contract_family,
    load_config,
)
from tsfreq.training.evaluation import baseline_metrics
from tsfreq.training.iteration import matched_schedule, pair_schedule
from tsfreq.training.loop import RunData, resolve_device, train_and_evaluate
from tsfreq.training.results import (
    baseline_rows,
    config_record,
    read_results,
    result_row,
    row_key,
    run_identity,
    sha256,
    write_results,
)


@dataclass(frozen=True)
class RunPlan:
    """One run: which model on which data, for how long, with which seed."""

    dataset: str
    model: ModelEntry
    hz: float
    seed: int
    schedule: str  # SCHEDULE_EPOCHS, "epochs@<E>" (a paired run) or IterationMatched.schedule
    epochs: float | None  # None: ``steps`` alone sets the length
    steps: int | None
    data: Callable[[], RunData]  # built lazily, so skipped runs read nothing
    pairs: tuple[str, ...] = ()  # labels of the iteration-matched pairs this run belongs to


def _seed_worker(worker_id: int) -> None:
    """Seed NumPy and ``random`` in a DataLoader worker from torch's per-worker seed."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def _sidecar(partition: Path) -> dict[str, Any]:
    from tsfreq.manifests.layout import SIDECAR_FILE

    path = Path(partition) / SIDECAR_FILE
    try:
        record: dict[str, Any] = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no manifest sidecar (build the manifests first)") from None
    return record


def keyframe_fraction(partition: Path) -> float | None:
    """nuScenes: the share of anchors whose cameras at t are all keyframes (``samples/``); None elsewhere."""
    import polars as pl

    from tsfreq.manifests.layout import MANIFEST_FILE, parse_partition, partition_out

    folder = Path(partition).resolve()
    path = folder / MANIFEST_FILE
    dataset: str | None
    try:  # the dataset is a partition key: in the path (or, in a file outside the layout, a column)
        dataset = parse_partition(folder.relative_to(partition_out(folder)).as_posix()).dataset
    except (ValueError, IndexError):
        names = pl.read_parquet_schema(path)
        dataset = pl.read_parquet(path, columns=["dataset"])["dataset"][0] if "dataset" in names else None
    if dataset != "nuscenes":
        return None
    frame = pl.read_parquet(path, columns=["context_frames"])
    if frame.height == 0:
        return None
    context = pl.col("context_frames")
    at_t = (frame.with_row_index("row").explode("context_frames")
            .select("row", context.struct.field("offset_s").alias("offset_s"),
                    context.struct.field("cameras").alias("cameras"))
            .filter(pl.col("offset_s") == 0.0).explode("cameras")
            .select("row", pl.col("cameras").struct.field("uri").alias("uri")).drop_nulls("uri"))
    if at_t.height == 0:
        return None
    per_anchor = at_t.group_by("row").agg(pl.col("uri").str.starts_with("samples/").all().alias("key"))
    return float(per_anchor["key"].mean())  # type: ignore[arg-type]


class ManifestRunData:
    """Train and val manifest partitions read through :class:`~tsfreq.training.datasets.ManifestDataset`.

    Hashes, row and drop counts come from the partitions' sidecars; the datasets
    themselves are opened on first use, so a run the sweep skips reads no manifest rows.
    ``collate`` is the loader's collate_fn (default :func:`tsfreq.training.datasets.collate`);
    ``builder`` the sample builder's family for a user contract.
    """

    def __init__(self, train_partition: Path, val_partition: Path, root: Path | None,
                 collate: Callable[[Any], dict[str, Any]] | None = None, builder: str | None = None) -> None:
        self.paths = (Path(train_partition), Path(val_partition))
        self.root = root
        self.collate = collate
        self.builder = builder
        train_meta = _sidecar(train_partition)
        val_meta = _sidecar(val_partition)
        self.train_rows, self.val_rows = int(train_meta["rows"]), int(val_meta["rows"])
        self.train_dropped = int(train_meta.get("dropped_rows", 0))
        self.train_hash, self.val_hash = str(train_meta["content_hash"]), str(val_meta["content_hash"])
        self.val_hz = float(val_meta["partition"]["hz"]) if "partition" in val_meta else None
        contract = val_meta["contract"]
        self.future_step_s = float(contract["future_step_s"])
        self.future_steps = int(contract["future_steps"])
        self._datasets: tuple[Any, Any] | None = None
        self._keyframes: float | bool | None = False

    @property
    def train_keyframe_fraction(self) -> float | None:
        if self._keyframes is False:
            self._keyframes = keyframe_fraction(self.paths[0]) if self.train_rows else None
        return None if isinstance(self._keyframes, bool) else self._keyframes

    def datasets(self) -> tuple[Any, Any]:
        """(train, val) :class:`~tsfreq.training.datasets.ManifestDataset`, opened once."""
        if self._datasets is None:
            from tsfreq.training.datasets import ManifestDataset

            self._datasets = (ManifestDataset(self.paths[0], self.root, builder=self.builder),
                              ManifestDataset(self.paths[1], self.root, builder=self.builder))
        return self._datasets

    def _loader(self, dataset: Any, sampler: Any, batch_size: int, seed: int, num_workers: int) -> Any:
        from torch.utils.data import DataLoader

        from tsfreq.training.datasets import collate

        return DataLoader(dataset, batch_size=batch_size, sampler=sampler, collate_fn=self.collate or collate,
                          num_workers=num_workers, worker_init_fn=_seed_worker,
                          generator=torch.Generator().manual_seed(seed))

    def train_batches(self, epoch: int, batch_size: int, seed: int, num_workers: int) -> Iterable[dict[str, Any]]:
        train = self.datasets()[0]
        sampler = train.sampler(rank=0, world_size=1, seed=seed)
        sampler.set_epoch(epoch)
        return self._loader(train, sampler, batch_size, seed, num_workers)

    def val_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]:
        val = self.datasets()[1]
        sampler = val.sampler(rank=0, world_size=1, shuffle=False)
        return self._loader(val, sampler, batch_size, 0, num_workers)


@dataclass
class SweepSummary:
    results: Path
    ran: list[str] = field(default_factory=list)  # run ids
    skipped: list[str] = field(default_factory=list)
    diverged: list[str] = field(default_factory=list)
    baselines: int = 0  # baseline rows written by this call
    rows: int = 0


def _collate_for(model: ModelEntry) -> Callable[[Any], dict[str, Any]] | None:
    """The model's custom collate_fn (``ModelSpec.collate``, interfaces.md 1), or None for the default."""
    make = getattr(model.spec(), "collate", None)
    return None if make is None else make(model.resolved_params())


def execute(plans: list[RunPlan], protocol: TrainProtocol, results: Path, device_name: str = "cpu",
            console: Any = None, show_progress: bool = True, rerun_diverged: bool = False) -> SweepSummary:
    """Run every plan not already finished in ``results``, appending one row per run (see module docstring)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    device = resolve_device(device_name)
    results = Path(results)
    rows = read_results(results)
    diverged_ids = {r["run_id"] for r in rows if r.get("diverged")}
    done = {r["run_id"] for r in rows} - (diverged_ids if rerun_diverged else set())
    summary = SweepSummary(results)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, disable=not show_progress, transient=False) as progress:
        runs_task = progress.add_task("sweep", total=len(plans))
        steps_task = progress.add_task("", total=None, visible=False)
        for plan in plans:
            data = plan.data()
            record = config_record(plan, protocol, device)
            config_hash = sha256(record)
            run_id = run_identity(plan, data.train_hash, data.val_hash, config_hash)
            spec = plan.model.spec()
            contract = plan.model.partition_contract
            rows, added = _ensure_baselines(rows, plan.dataset, contract, data, protocol)
            if added:
                summary.baselines += added
                write_results(results, rows)
            label = f"{plan.dataset} {plan.model.display} {canonical_hz(plan.hz)} Hz seed {plan.seed}"
            if run_id in done:
                rows = _update_pairs(rows, run_id, plan.pairs, results)
                summary.skipped.append(run_id)
                progress.advance(runs_task)
                continue
            progress.update(steps_task, description=f"  {label}", completed=0, total=None, visible=True)

            def on_step(step: int, total: int) -> None:
                progress.update(steps_task, completed=step, total=total)

            wall = time.perf_counter()
            outcome = train_and_evaluate(spec, plan.model.resolved_params(), data, protocol, plan.seed, device,
                                         plan.epochs, plan.steps, on_step)
            row = result_row(plan, contract, data, outcome, run_id, config_hash, record, device,
                             time.perf_counter() - wall)
            rows = [r for r in rows if row_key(r) != row_key(row)] + [row]
            write_results(results, rows)
            done.add(run_id)
            summary.ran.append(run_id)
            if outcome.diverged:
                summary.diverged.append(run_id)
            progress.advance(runs_task)
        progress.update(steps_task, visible=False)
    summary.rows = len(rows)
    return summary


def _ensure_baselines(rows: list[dict[str, Any]], dataset: str, contract: str, data: RunData,
                      protocol: TrainProtocol) -> tuple[list[dict[str, Any]], int]:
    """Add the baseline rows of ``data``'s val set unless the results already have them."""
    have = any(r["schedule"] == "baseline" and r.get("val_hash") == data.val_hash and r.get("contract") == contract
               and r["dataset"] == dataset for r in rows)
    if have:
        return rows, 0
    metrics = baseline_metrics(contract, data, protocol.eval_batch_size, protocol.num_workers)
    if metrics is None:
        return rows, 0
    new = baseline_rows(dataset, contract, data, metrics)
    keys = {row_key(r) for r in new}
    return [r for r in rows if row_key(r) not in keys] + new, len(new)


def _update_pairs(rows: list[dict[str, Any]], run_id: str, pairs: tuple[str, ...], results: Path
                  ) -> list[dict[str, Any]]:
    """A finished run that joins a pair later gets the pair label without being rerun."""
    changed = False
    for r in rows:
        if r["run_id"] == run_id:
            have = json.loads(r.get("pairs") or "[]")
            merged = sorted({*have, *pairs})
            if merged != sorted(have):
                r["pairs"] = json.dumps(merged)
                changed = True
    if changed:
        write_results(results, rows)
    return rows


def ensure_manifests(entry: DatasetEntry, contracts: list[str], hz: tuple[float, ...]) -> None:
    """Build ``entry``'s manifests with build_manifests unless every needed partition is there.

    A rebuild keeps the contracts and train frequencies already present (build_manifests
    replaces the dataset's whole folder).
    """
    from tsfreq.manifests.builder import BuildOptions, build_manifests
    from tsfreq.manifests.layout import list_partitions, parse_partition, partition_path

    out = entry.manifests
    present = list_partitions(out) if out.is_dir() else []
    keys = [k for k in map(parse_partition, present) if k.dataset == entry.name]
    needed = [partition_path(entry.name, c, "train", h) for c in contracts for h in hz]
    has_val = {c: any(k.model == c and k.split == "val" for k in keys) for c in contracts}
    if all(p in present for p in needed) and all(has_val.values()):
        return
    models = sorted({*contracts, *(k.model for k in keys)})
    freqs = sorted({*hz, *(k.hz_value for k in keys if k.split == "train")})
    build_manifests(BuildOptions(entry.name, freqs, out, root=entry.root, models=models, val_hz=entry.val_hz,
                                 contracts_file=entry.contracts))


def val_partition(out: Path, dataset: str, contract: str) -> Path:
    """The one val partition of (dataset, contract): every training frequency is evaluated on it."""
    from tsfreq.manifests.layout import list_partitions, parse_partition

    found = [p for p in list_partitions(out)
             if (k := parse_partition(p)).dataset == dataset and k.model == contract and k.split == "val"]
    if not found:
        raise InputError(f"{out}: no val partition for {dataset}/{contract}")
    if len(found) > 1:
        raise InputError(f"{out}: several val partitions for {dataset}/{contract} ({', '.join(found)}); "
                         "the sweep needs exactly one shared val set")
    return out / found[0]


def plan_sweep(config: SweepConfig) -> list[RunPlan]:
    """Every run of ``config`` in sweep order (dataset, model, schedule, hz, seed); builds missing manifests."""
    plans: list[RunPlan] = []
    cache: dict[tuple[str, str, str], ManifestRunData] = {}

    def loader(entry: DatasetEntry, model: ModelEntry, hz: float) -> Callable[[], RunData]:
        def load() -> RunData:
            from tsfreq.manifests.builder import partition_path

            contract = model.partition_contract
            key = (entry.name, partition_path(entry.name, contract, "train", hz), model.display)
            if key not in cache:
                cache.clear()  # one train partition held at a time; the val set is re-read per hz
                family = contract_family(contract, entry.contracts)
                cache[key] = ManifestRunData(entry.manifests / key[1],
                                             val_partition(entry.manifests, entry.name, contract), entry.root,
                                             _collate_for(model), family if family != contract else None)
            return cache[key]

        return load

    protocol = config.protocol
    im = config.iteration_matched
    for entry in config.datasets:
        contracts = sorted({m.partition_contract for m in config.models})
        hz = set(config.hz)
        if im is not None and im.reference_hz is not None:
            hz.add(im.reference_hz)
        if im is not None:
            hz.update(f for p in im.pairs for f in (p.hz, p.vs_hz))
        ensure_manifests(entry, contracts, tuple(sorted(hz)))
        matched = (matched_schedule(entry.manifests, im, protocol.samples_per_update)
                   if im is not None and im.reference_hz is not None else {})
        for model in config.models:
            contract = model.partition_contract
            mine: dict[tuple[str, str, int], RunPlan] = {}

            def add(plan: RunPlan, mine: dict[tuple[str, str, int], RunPlan] = mine) -> None:
                key = (plan.schedule, canonical_hz(plan.hz), plan.seed)
                if key in mine:
                    plan = replace(mine[key], pairs=tuple(sorted({*mine[key].pairs, *plan.pairs})))
                mine[key] = plan

            for f in config.hz:
                for seed in config.seeds:
                    add(RunPlan(entry.name, model, f, seed, SCHEDULE_EPOCHS, None if protocol.steps else protocol.epochs,
                                protocol.steps, loader(entry, model, f)))
            if im is not None and im.reference_hz is not None:
                for f in config.hz:
                    epochs, steps = matched[(entry.name, contract, canonical_hz(f))]
                    for seed in config.seeds:
                        add(RunPlan(entry.name, model, f, seed, im.schedule, epochs, steps, loader(entry, model, f)))
            if im is not None:
                for pair in im.pairs:
                    for f, e in ((pair.hz, pair.epochs), (pair.vs_hz, pair.vs_epochs)):
                        schedule, epochs = pair_schedule(e, protocol)
                        for seed in config.seeds:
                            add(RunPlan(entry.name, model, f, seed, schedule, epochs, None, loader(entry, model, f),
                                        (pair.label,)))
            plans += list(mine.values())
    return plans


def run_sweep(config: SweepConfig | Path, console: Any = None, show_progress: bool = True,
              rerun_diverged: bool | None = None) -> SweepSummary:
    """``tsfreq sweep``: plan every run of the config, skip finished ones, train and evaluate the rest."""
    if not isinstance(config, SweepConfig):
        config = load_config(Path(config))
    if config.threads is not None:
        torch.set_num_threads(config.threads)  # spinning thread pools are slow on shared cores
    plans = plan_sweep(config)
    rerun = config.rerun_diverged if rerun_diverged is None else rerun_diverged
    return execute(plans, config.protocol, config.results, config.device, console, show_progress, rerun)


def with_protocol(config: SweepConfig, **changes: Any) -> SweepConfig:
    """``config`` with protocol fields changed (a convenience for scripts and tests)."""
    return replace(config, protocol=replace(config.protocol, **changes))
