"""The frequency sweep: plan every (dataset, model, schedule, hz, seed) run, execute the unfinished ones.

Owns: :class:`ManifestRunData`, :func:`plan_sweep`, :func:`execute`,
:func:`run_sweep`, :func:`ensure_manifests`, :func:`val_partition` and :class:`SweepSummary`.

What makes the numbers comparable across frequencies is that only the training
partition changes: the model, its preset, the optimizer, lr, batch size, schedule and
the validation anchors (one partition per dataset and contract, built at the highest
frequency) are the same for every run. Each finished run appends one row to
``results.parquet`` (written atomically after every run, so an interrupted sweep loses at
most the run in progress); before the first run on a val set, the kinematic baselines
(:mod:`tsfreq.training.harness.evaluation`) are scored on it and written as rows too.

A diverged run (:mod:`tsfreq.training.harness.loop`) is written with ``diverged = true`` and the
sweep goes on; a resume skips it like any finished run unless ``rerun_diverged`` is set.

Determinism: every run seeds Python, NumPy and torch, orders each epoch by
(seed, epoch) alone (:func:`tsfreq.training.data.sharding.epoch_order`), seeds the loader's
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

from tsfreq.errors import InputError, OptionError
from tsfreq.manifests.sampling import canonical_hz
from tsfreq.training.harness.config import (
    SCHEDULE_EPOCHS,
    DatasetEntry,
    ModelEntry,
    SweepConfig,
    TrainProtocol,
    contract_family,
    load_config,
)
from tsfreq.training.harness.evaluation import baseline_metrics
from tsfreq.training.harness.iteration import matched_schedule, pair_schedule
from tsfreq.training.harness.loop import RunData, RunPlan, resolve_device, train_and_evaluate
from tsfreq.training.harness.results import (
    baseline_rows,
    config_record,
    read_results,
    result_row,
    row_key,
    run_identity,
    sha256,
    write_results,
)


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
    """Train and val manifest partitions read through :class:`~tsfreq.training.data.datasets.ManifestDataset`.

    Hashes, row and drop counts come from the partitions' sidecars; the datasets
    themselves are opened on first use, so a run the sweep skips reads no manifest rows.
    ``collate`` is the loader's collate_fn (default :func:`tsfreq.training.data.datasets.collate`);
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
        """(train, val) :class:`~tsfreq.training.data.datasets.ManifestDataset`, opened once."""
        if self._datasets is None:
            from tsfreq.training.data.datasets import ManifestDataset

            self._datasets = (ManifestDataset(self.paths[0], self.root, builder=self.builder),
                              ManifestDataset(self.paths[1], self.root, builder=self.builder))
        return self._datasets

    def _loader(self, dataset: Any, sampler: Any, batch_size: int, seed: int, num_workers: int) -> Any:
        from torch.utils.data import DataLoader

        from tsfreq.training.data.datasets import collate

        return DataLoader(dataset, batch_size=batch_size, sampler=sampler, collate_fn=self.collate or collate,
                          num_workers=num_workers, worker_init_fn=_seed_worker,
                          generator=torch.Generator().manual_seed(seed))

    shards_batches = True
    """``train_batches`` takes ``rank`` / ``world_size`` and loads only that rank's share of each batch."""

    def train_batches(self, epoch: int, batch_size: int, seed: int, num_workers: int, rank: int = 0,
                      world_size: int = 1) -> Iterable[dict[str, Any]]:
        """The epoch's batches of ``batch_size``; with ``world_size > 1``, ``rank``'s share of each
        (:class:`~tsfreq.training.harness.distributed.GlobalBatchShards`, one item per global batch)."""
        train = self.datasets()[0]
        if world_size == 1:
            sampler = train.sampler(rank=0, world_size=1, seed=seed)
            sampler.set_epoch(epoch)
            return self._loader(train, sampler, batch_size, seed, num_workers)
        from torch.utils.data import DataLoader

        from tsfreq.training.data.datasets import collate
        from tsfreq.training.harness.distributed import GlobalBatchShards, mark_padding

        shards = GlobalBatchShards(len(train), batch_size, rank, world_size, seed, epoch)
        loader = DataLoader(train, batch_sampler=shards, collate_fn=self.collate or collate, num_workers=num_workers,
                            worker_init_fn=_seed_worker, generator=torch.Generator().manual_seed(seed + rank))
        return mark_padding(loader, shards.padded)

    def val_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]:
        val = self.datasets()[1]
        sampler = val.sampler(rank=0, world_size=1, shuffle=False)
        return self._loader(val, sampler, batch_size, 0, num_workers)


class PartitionLoader:
    """A run's data, opened on first call: (dataset, model, hz) -> :class:`ManifestRunData`.

    Loaders of one sweep share a one-entry cache (one train partition held at a time; the
    val set is re-read per hz). Picklable without the cache, so a plan travels to a Ray
    task without any data in it.
    """

    def __init__(self, entry: DatasetEntry, model: ModelEntry, hz: float,
                 cache: dict[tuple[str, str, str], ManifestRunData] | None = None) -> None:
        self.entry, self.model, self.hz = entry, model, hz
        self.cache: dict[tuple[str, str, str], ManifestRunData] = {} if cache is None else cache

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "cache": {}}

    def __call__(self) -> RunData:
        from tsfreq.manifests.builder import partition_path

        entry, model = self.entry, self.model
        contract = model.partition_contract
        key = (entry.name, partition_path(entry.name, contract, "train", self.hz), model.display)
        if key not in self.cache:
            self.cache.clear()
            family = contract_family(contract, entry.contracts)
            self.cache[key] = ManifestRunData(entry.manifests / key[1],
                                              val_partition(entry.manifests, entry.name, contract), entry.root,
                                              _collate_for(model), family if family != contract else None)
        return self.cache[key]


@dataclass
class SweepSummary:
    results: Path
    ran: list[str] = field(default_factory=list)  # run ids
    skipped: list[str] = field(default_factory=list)
    diverged: list[str] = field(default_factory=list)
    baselines: int = 0  # baseline rows written by this call
    rows: int = 0
    rank: int = 0  # under torchrun: this process's rank (only rank 0 writes results)


EXECUTORS = ("local", "ray")
"""``local``: runs one after the other in this process (or, under torchrun, data-parallel across its ranks);
``ray``: one Ray task per run, results written by this driver as tasks finish."""


def _collate_for(model: ModelEntry) -> Callable[[Any], dict[str, Any]] | None:
    """The model's custom collate_fn (``ModelSpec.collate``, interfaces.md 1), or None for the default."""
    make = getattr(model.spec(), "collate", None)
    return None if make is None else make(model.resolved_params())


def _plan_label(plan: RunPlan) -> str:
    return f"{plan.dataset} {plan.model.display} {canonical_hz(plan.hz)} Hz seed {plan.seed}"


def execute(plans: list[RunPlan], protocol: TrainProtocol, results: Path, device_name: str = "cpu",
            console: Any = None, show_progress: bool = True, rerun_diverged: bool = False,
            executor: str = "local", threads: int | None = None,
            resources: dict[str, float] | None = None) -> SweepSummary:
    """Run every plan not already finished in ``results``, appending one row per run (see module docstring).

    ``executor``: see :data:`EXECUTORS`; ``threads`` and ``resources`` (``num_cpus``,
    ``num_gpus`` per run) matter to the Ray executor only. Under torchrun (the local
    executor) every rank executes the same plans in step; rank 0 alone writes the results.
    """
    if executor not in EXECUTORS:
        raise OptionError(f"executor: {executor!r} is not one of {', '.join(EXECUTORS)}")
    if executor == "ray":
        return _execute_ray(plans, protocol, Path(results), device_name, console, show_progress, rerun_diverged,
                            threads, resources)
    from tsfreq.training.harness import distributed

    ctx, device = distributed.init_from_env(resolve_device(device_name))
    ok = False
    try:
        summary = _execute_local(plans, protocol, Path(results), device, console, show_progress, rerun_diverged, ctx)
        ok = True
    finally:
        distributed.finish(ctx, ok)
    return summary


def _execute_local(plans: list[RunPlan], protocol: TrainProtocol, results: Path, device: torch.device,
                   console: Any, show_progress: bool, rerun_diverged: bool, ctx: Any) -> SweepSummary:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from tsfreq.training.harness import distributed

    main = ctx is None or ctx.is_main
    if ctx is not None:  # refused before anything is written
        distributed.per_rank_batch(protocol.batch_size, ctx.world_size)
    rows = read_results(results) if main else []
    diverged_ids = {r["run_id"] for r in rows if r.get("diverged")}
    done = {r["run_id"] for r in rows} - (diverged_ids if rerun_diverged else set())
    if ctx is not None:  # every rank must run the same plans: rank 0's view of the results decides
        done = distributed.broadcast(done, ctx)
    summary = SweepSummary(results, rank=0 if ctx is None else ctx.rank)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, disable=not (show_progress and main), transient=False) as progress:
        runs_task = progress.add_task("sweep", total=len(plans))
        steps_task = progress.add_task("", total=None, visible=False)
        for plan in plans:
            data = plan.data()
            record = config_record(plan, protocol, device)
            config_hash = sha256(record)
            run_id = run_identity(plan, data.train_hash, data.val_hash, config_hash)
            spec = plan.model.spec()
            contract = plan.model.partition_contract
            if main:
                rows, added = _ensure_baselines(rows, plan.dataset, contract, data, protocol)
                if added:
                    summary.baselines += added
                    write_results(results, rows)
            if run_id in done:
                if main:
                    rows = _update_pairs(rows, run_id, plan.pairs, results)
                summary.skipped.append(run_id)
                progress.advance(runs_task)
                continue
            progress.update(steps_task, description=f"  {_plan_label(plan)}", completed=0, total=None, visible=True)

            def on_step(step: int, total: int) -> None:
                progress.update(steps_task, completed=step, total=total)

            wall = time.perf_counter()
            outcome = train_and_evaluate(spec, plan.model.resolved_params(), data, protocol, plan.seed, device,
                                         plan.epochs, plan.steps, on_step)
            if main:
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
    summary.rows = len(rows) if main else 0
    return summary


# --------------------------------------------------------------------------- the Ray executor


def run_plan(plan: RunPlan, protocol: TrainProtocol, device_name: str, spec: Any = None,
             threads: int | None = None) -> dict[str, Any]:
    """One run from its plan to its results row (what a Ray task executes; writes nothing).

    ``spec``: the model spec, registered here when this process does not know the name
    (a model registered in the driver only).
    """
    from tsfreq.training.harness import registry

    if spec is not None:
        try:
            registry.get(spec.name)
        except OptionError:
            registry.register(spec)
    if threads is not None:
        torch.set_num_threads(threads)
    device = resolve_device(device_name)
    data = plan.data()
    record = config_record(plan, protocol, device)
    config_hash = sha256(record)
    run_id = run_identity(plan, data.train_hash, data.val_hash, config_hash)
    wall = time.perf_counter()
    outcome = train_and_evaluate(plan.model.spec(), plan.model.resolved_params(), data, protocol, plan.seed, device,
                                 plan.epochs, plan.steps)
    return result_row(plan, plan.model.partition_contract, data, outcome, run_id, config_hash, record, device,
                      time.perf_counter() - wall)


def _ray_device(device_name: str, cluster_gpus: float) -> tuple[str, torch.device]:
    """(the device name a task resolves, the device the run identity records) for a Ray run.

    A task sees only the GPU Ray gave it, so any CUDA device is ``cuda`` there; ``auto`` is
    CUDA when the cluster has GPUs. The driver itself needs no GPU.
    """
    name = device_name.strip().lower()
    if name == "auto":
        name = "cuda" if cluster_gpus > 0 else "cpu"
    if name.startswith("cuda"):
        if cluster_gpus <= 0:
            raise OptionError(f"device: {device_name!r} but the Ray cluster has no GPU")
        return "cuda", torch.device("cuda")
    return name, resolve_device(name)


def _start_ray() -> tuple[Any, bool]:
    """The ray module, connected to RAY_ADDRESS when set, else to a local Ray started here (owned: True)."""
    import os

    import ray

    if ray.is_initialized():
        return ray, False
    address = os.environ.get("RAY_ADDRESS")
    if address:  # an existing cluster (or a ray:// client address): connect only
        ray.init(address=address)
    else:
        ray.init(include_dashboard=False)
    return ray, True


def _execute_ray(plans: list[RunPlan], protocol: TrainProtocol, results: Path, device_name: str, console: Any,
                 show_progress: bool, rerun_diverged: bool, threads: int | None,
                 resources: dict[str, float] | None) -> SweepSummary:
    """Every unfinished plan as one Ray task; each finished task's row is written at once, by this driver."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from tsfreq.errors import RunError
    from tsfreq.training.harness import distributed

    if distributed.launched():
        raise OptionError("--executor ray fans runs out as Ray tasks: do not launch it under torchrun")
    ray, owned = _start_ray()
    pending: dict[Any, tuple[RunPlan, str]] = {}
    try:
        gpus = float(ray.cluster_resources().get("GPU", 0))
        task_device, device = _ray_device(device_name, gpus)
        wanted = {"num_cpus": float(threads or 1), "num_gpus": 1.0 if device.type == "cuda" else 0.0,
                  **(resources or {})}
        remote = ray.remote(run_plan).options(max_retries=2, retry_exceptions=False, **wanted)
        rows = read_results(results)
        diverged_ids = {r["run_id"] for r in rows if r.get("diverged")}
        done = {r["run_id"] for r in rows} - (diverged_ids if rerun_diverged else set())
        summary = SweepSummary(results)
        failures: list[tuple[str, BaseException]] = []
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, console=console, disable=not show_progress, transient=False) as progress:
            runs_task = progress.add_task("sweep (ray)", total=len(plans))
            submitted: set[str] = set()
            for plan in plans:
                data = plan.data()
                run_id = run_identity(plan, data.train_hash, data.val_hash,
                                      sha256(config_record(plan, protocol, device)))
                rows, added = _ensure_baselines(rows, plan.dataset, plan.model.partition_contract, data, protocol)
                if added:
                    summary.baselines += added
                    write_results(results, rows)
                if run_id in done or run_id in submitted:
                    rows = _update_pairs(rows, run_id, plan.pairs, results)
                    summary.skipped.append(run_id)
                    progress.advance(runs_task)
                    continue
                submitted.add(run_id)
                ref = remote.remote(plan, protocol, task_device, plan.model.spec(), threads)
                pending[ref] = (plan, run_id)
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                plan, run_id = pending.pop(ready[0])
                progress.advance(runs_task)
                try:
                    row: dict[str, Any] = ray.get(ready[0])
                except Exception as exc:  # the task's own error (RayTaskError wraps the cause)
                    failures.append((_plan_label(plan), exc))
                    continue
                rows = [r for r in rows if row_key(r) != row_key(row)] + [row]
                write_results(results, rows)
                summary.ran.append(run_id)
                if row.get("diverged"):
                    summary.diverged.append(run_id)
        summary.rows = len(rows)
        if failures:
            label, first = failures[0]
            cause = getattr(first, "cause", None) or first
            raise RunError(f"{len(failures)} of {len(failures) + len(summary.ran)} sweep run(s) failed "
                           f"({summary.rows} row(s) in {results}; run the sweep again to redo only the failed "
                           f"ones); first: {label}: {type(cause).__name__}: {(str(cause).splitlines() or [''])[0][:300]}"
                           ) from first
        return summary
    finally:
        for ref in pending:  # interrupted: in-flight runs are lost, finished ones are already written
            ray.cancel(ref, force=True)
        if owned:
            ray.shutdown()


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
        return PartitionLoader(entry, model, hz, cache)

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
              rerun_diverged: bool | None = None, executor: str = "local",
              resources: dict[str, float] | None = None) -> SweepSummary:
    """``tsfreq sweep``: plan every run of the config, skip finished ones, train and evaluate the rest.

    ``executor`` and ``resources``: see :func:`execute`.
    """
    if not isinstance(config, SweepConfig):
        config = load_config(Path(config))
    if config.threads is not None:
        torch.set_num_threads(config.threads)  # spinning thread pools are slow on shared cores
    rerun = config.rerun_diverged if rerun_diverged is None else rerun_diverged
    if executor not in EXECUTORS:
        raise OptionError(f"executor: {executor!r} is not one of {', '.join(EXECUTORS)}")
    if executor == "ray":
        import ray  # noqa: F401  (a missing 'scale' extra fails here, before any manifest is built)
    if executor != "local":
        return execute(plan_sweep(config), config.protocol, config.results, config.device, console, show_progress,
                       rerun, executor, config.threads, resources)
    from tsfreq.training.harness import distributed

    ctx, _ = distributed.init_from_env(resolve_device(config.device))
    ok = False
    try:
        if ctx is not None and not ctx.is_main:
            distributed.barrier(ctx)  # rank 0 builds missing manifests first; the others then find them
        plans = plan_sweep(config)
        if ctx is not None and ctx.is_main:
            distributed.barrier(ctx)
        summary = execute(plans, config.protocol, config.results, config.device, console, show_progress, rerun)
        ok = True
    finally:
        distributed.finish(ctx, ok)
    return summary


def with_protocol(config: SweepConfig, **changes: Any) -> SweepConfig:
    """``config`` with protocol fields changed (a convenience for scripts and tests)."""
    return replace(config, protocol=replace(config.protocol, **changes))
