"""The frequency sweep: train each (dataset, model, hz, seed) under one protocol, evaluate on shared val anchors.

``tsfreq sweep CONFIG.toml`` as a library call (:func:`run_sweep`). What makes the numbers
comparable across frequencies is that only the training partition changes: the model,
its preset, the optimizer, lr, batch size, schedule and the validation anchors (one
partition per dataset and contract, built at the highest frequency) are the same for
every run. Each finished run appends one row to ``results.parquet`` (written atomically
after every run, so an interrupted sweep loses at most the run in progress).

Resumption: a run is identified by ``run_id``, a hash of what determines its result
(dataset, model, frequency, seed, the train and val manifests' content hashes and the
config hash). A run whose ``run_id`` is already in the results file is skipped; a row with
the same (dataset, model, schedule, hz, seed) but another ``run_id`` (the manifest or the
config changed) is replaced when the run is redone.

Determinism: every run seeds Python, NumPy and torch, orders each epoch by
(seed, epoch) alone (:func:`tsfreq.training.sharding.epoch_order`), seeds the loader's
generator and workers, and runs with ``torch.use_deterministic_algorithms(True,
warn_only=True)``. Whatever still cannot be reproduced bit for bit (an op without a
deterministic kernel, a CUDA device without ``CUBLAS_WORKSPACE_CONFIG``) is recorded in
the row's ``deterministic`` and ``determinism_notes`` columns rather than hidden.

Config (TOML; relative paths are relative to the config file)::

    results = "results.parquet"        # default: beside the config
    device = "cpu"                     # cpu, cuda, cuda:1 or auto
    threads = 1                        # optional: torch intra-op threads (CPU runs on busy cores)
    hz = [2, 4, 10]                    # training frequencies
    seeds = [0, 1, 2]

    [[dataset]]
    name = "pave"
    root = "bundled"                   # or a dataset root folder
    manifests = "manifests"            # built with build_manifests if a partition is missing
    # val_hz = 10                      # default: the highest hz

    [[model]]
    name = "e2edriver"                 # a name in tsfreq.training.registry
    preset = "cpu"                     # one of the spec's presets (optional)
    label = "e2edriver-cpu"            # how results and reports name it (default: name@preset)
    params = { width = 32 }            # overrides of the preset's factory arguments

    [protocol]
    optimizer = "adamw"                # adamw, adam or sgd
    lr = 1e-4
    weight_decay = 0.0
    batch_size = 16
    epochs = 5                         # or: steps = 2000 (steps wins when both are given)
    grad_clip = 0.0                    # 0: off
    num_workers = 0
    eval_batch_size = 64

    [iteration_matched]                # optional: also run iteration-matched controls
    reference_hz = 10                  # every hz gets the optimizer steps of `epochs` epochs at 10 Hz
    epochs = 5
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import random
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from tsfreq import __version__
from tsfreq.errors import InputError, OptionError
from tsfreq.io import canonical_json, write_parquet
from tsfreq.manifests.sampling import canonical_hz
from tsfreq.training import registry
from tsfreq.training.metrics import DisplacementAccumulator

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

HORIZONS_S = (3.0, 5.0)
METRIC_COLUMNS = tuple(
    f"{prefix}{kind}_{h:g}s" for prefix in ("", "min_") for h in HORIZONS_S for kind in ("ade", "fde")
)
SCHEDULE_EPOCHS = "epochs"

RESULTS = pa.schema(
    [
        pa.field("run_id", pa.string()),
        pa.field("dataset", pa.string()),
        pa.field("model", pa.string()),  # the config's label
        pa.field("model_name", pa.string()),  # the registry name
        pa.field("preset", pa.string()),
        pa.field("contract", pa.string()),
        pa.field("schedule", pa.string()),  # "epochs" or "iteration_matched@<ref>Hz"
        pa.field("hz", pa.float64()),
        pa.field("hz_label", pa.string()),
        pa.field("seed", pa.int64()),
        *[pa.field(c, pa.float64()) for c in METRIC_COLUMNS],
        pa.field("val_loss", pa.float64()),
        pa.field("final_train_loss", pa.float64()),
        pa.field("epochs", pa.float64()),
        pa.field("steps", pa.int64()),
        pa.field("samples_seen", pa.int64()),
        pa.field("train_rows", pa.int64()),
        pa.field("val_rows", pa.int64()),
        pa.field("val_samples", pa.int64()),
        pa.field("params", pa.int64()),
        pa.field("wall_s", pa.float64()),
        pa.field("train_s", pa.float64()),
        pa.field("compute_s", pa.float64()),  # forward + loss + backward + optimizer step
        pa.field("eval_s", pa.float64()),
        pa.field("train_hash", pa.string()),
        pa.field("val_hash", pa.string()),
        pa.field("config_hash", pa.string()),
        pa.field("config", pa.string()),  # the canonical JSON the config hash is taken over
        pa.field("device", pa.string()),
        pa.field("deterministic", pa.bool_()),
        pa.field("determinism_notes", pa.string()),
        pa.field("torch_version", pa.string()),
        pa.field("tsfreq_version", pa.string()),
        pa.field("finished_at", pa.string()),
    ]
)
"""One row per finished run (``min_*`` columns are null for models without modes)."""


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class TrainProtocol:
    """The fixed training protocol every run of a sweep shares."""

    optimizer: str = "adamw"
    lr: float = 1e-3
    weight_decay: float = 0.0
    batch_size: int = 32
    epochs: float = 1.0
    steps: int | None = None  # if set, the run length in optimizer steps (wins over epochs)
    grad_clip: float = 0.0
    num_workers: int = 0
    eval_batch_size: int = 64

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise OptionError(f"protocol.optimizer: {self.optimizer!r} is not one of {', '.join(OPTIMIZERS)}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise OptionError(f"protocol.lr: {self.lr} must be a positive number")
        if self.batch_size < 1 or self.eval_batch_size < 1:
            raise OptionError("protocol.batch_size and eval_batch_size must be at least 1")
        if self.steps is None and not self.epochs > 0:
            raise OptionError(f"protocol.epochs: {self.epochs} must be positive (or give protocol.steps)")
        if self.steps is not None and self.steps < 1:
            raise OptionError(f"protocol.steps: {self.steps} must be at least 1")
        if self.num_workers < 0:
            raise OptionError("protocol.num_workers must be >= 0")

    def as_record(self) -> dict[str, Any]:
        """What defines the result (``num_workers`` and ``eval_batch_size`` do not change it)."""
        record = asdict(self)
        record.pop("num_workers")
        record.pop("eval_batch_size")
        return record


OPTIMIZERS: dict[str, Callable[..., torch.optim.Optimizer]] = {
    "adamw": torch.optim.AdamW,
    "adam": torch.optim.Adam,
    "sgd": torch.optim.SGD,
}


@dataclass(frozen=True)
class ModelEntry:
    """A registered model, a preset and overrides, under the label results use."""

    name: str
    preset: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    label: str = ""

    @property
    def display(self) -> str:
        return self.label or (f"{self.name}@{self.preset}" if self.preset else self.name)

    def spec(self) -> registry.ModelSpec:
        return registry.get(self.name)

    def resolved_params(self) -> dict[str, Any]:
        """The preset's factory arguments updated with ``params``."""
        spec = self.spec()
        base: dict[str, Any] = {}
        if self.preset is not None:
            if self.preset not in spec.presets:
                known = ", ".join(sorted(spec.presets)) or "none"
                raise OptionError(f"model {self.name!r}: unknown preset {self.preset!r} (presets: {known})")
            base = dict(spec.presets[self.preset])
        return {**base, **self.params}


@dataclass(frozen=True)
class DatasetEntry:
    name: str
    root: Path | None  # None: the bundled sample
    manifests: Path
    val_hz: float | None = None


@dataclass(frozen=True)
class IterationMatched:
    """Every frequency trains for the optimizer steps of ``epochs`` epochs at ``reference_hz``."""

    reference_hz: float
    epochs: int

    @property
    def schedule(self) -> str:
        return f"iteration_matched@{canonical_hz(self.reference_hz)}Hz"


@dataclass(frozen=True)
class SweepConfig:
    datasets: tuple[DatasetEntry, ...]
    models: tuple[ModelEntry, ...]
    hz: tuple[float, ...]
    seeds: tuple[int, ...]
    protocol: TrainProtocol
    results: Path
    device: str = "cpu"
    iteration_matched: IterationMatched | None = None
    threads: int | None = None  # torch intra-op threads; None: torch's default


def _path(value: Any, base: Path, key: str) -> Path:
    if not isinstance(value, str) or not value:
        raise OptionError(f"{key}: expected a path string, got {value!r}")
    path = Path(value).expanduser()
    return path if path.is_absolute() else base / path


def _table_list(data: dict[str, Any], key: str, source: Path) -> list[dict[str, Any]]:
    value = data.get(key)
    if isinstance(value, dict):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, dict) for v in value):
        raise OptionError(f"{source}: needs at least one [[{key}]] table")
    return value


def parse_config(data: dict[str, Any], base: Path, source: Path | str = "config") -> SweepConfig:
    """A :class:`SweepConfig` from parsed TOML (see the module docstring); paths relative to ``base``."""
    source = Path(source)
    known = {"results", "device", "hz", "seeds", "dataset", "model", "protocol", "iteration_matched", "threads"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise OptionError(f"{source}: unknown keys {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    datasets = []
    for item in _table_list(data, "dataset", source):
        if "name" not in item:
            raise OptionError(f"{source}: a [[dataset]] table has no name")
        root = item.get("root", "bundled")
        datasets.append(DatasetEntry(
            name=str(item["name"]),
            root=None if root == "bundled" else _path(root, base, "dataset.root"),
            manifests=_path(item.get("manifests", "manifests"), base, "dataset.manifests"),
            val_hz=float(item["val_hz"]) if "val_hz" in item else None,
        ))
    models = []
    for item in _table_list(data, "model", source):
        if "name" not in item:
            raise OptionError(f"{source}: a [[model]] table has no name")
        params = item.get("params", {})
        if not isinstance(params, dict):
            raise OptionError(f"{source}: model.params must be a table")
        models.append(ModelEntry(str(item["name"]), item.get("preset"), dict(params), str(item.get("label", ""))))
    hz = data.get("hz")
    if not isinstance(hz, list) or not hz or not all(isinstance(h, int | float) and h > 0 for h in hz):
        raise OptionError(f"{source}: hz must be a non-empty list of positive frequencies")
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
        raise OptionError(f"{source}: seeds must be a non-empty list of integers")
    proto = data.get("protocol", {})
    try:
        protocol = TrainProtocol(**proto)
    except TypeError as exc:
        raise OptionError(f"{source}: [protocol]: {exc}") from None
    matched = None
    if "iteration_matched" in data:
        im = data["iteration_matched"]
        try:
            matched = IterationMatched(float(im["reference_hz"]), int(im["epochs"]))
        except (KeyError, TypeError, ValueError):
            raise OptionError(f"{source}: [iteration_matched] needs reference_hz and epochs") from None
    return SweepConfig(
        datasets=tuple(datasets), models=tuple(models), hz=tuple(sorted({float(h) for h in hz})),
        seeds=tuple(dict.fromkeys(int(s) for s in seeds)), protocol=protocol,
        results=_path(data.get("results", "results.parquet"), base, "results"),
        device=str(data.get("device", "cpu")), iteration_matched=matched, threads=_threads(data, source),
    )


def _threads(data: dict[str, Any], source: Path) -> int | None:
    value = data.get("threads")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise OptionError(f"{source}: threads must be a positive integer, got {value!r}")
    return value


def load_config(path: Path) -> SweepConfig:
    """Read a sweep config TOML file (relative paths resolve against its folder)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    return parse_config(data, path.resolve().parent, path)


# --------------------------------------------------------------------------- run inputs


class RunData(Protocol):
    """What a run trains and evaluates on: batches of a contract's sample dicts and their identity."""

    train_rows: int
    val_rows: int
    train_hash: str
    val_hash: str
    future_step_s: float
    future_steps: int

    def train_batches(self, epoch: int, batch_size: int, seed: int, num_workers: int) -> Iterable[dict[str, Any]]:
        """One epoch of training batches, in an order that is a function of (seed, epoch) alone."""
        ...

    def val_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]:
        """The validation set, in a fixed order."""
        ...


def _seed_worker(worker_id: int) -> None:
    """Seed NumPy and ``random`` in a DataLoader worker from torch's per-worker seed."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


class ManifestRunData:
    """Train and val manifest partitions read through :class:`~tsfreq.training.datasets.ManifestDataset`.

    Hashes and row counts come from the partitions' sidecars; the datasets themselves are
    opened on first use, so a run the sweep skips reads no manifest rows.
    """

    def __init__(self, train_partition: Path, val_partition: Path, root: Path | None) -> None:
        self.paths = (Path(train_partition), Path(val_partition))
        self.root = root
        train_meta = _sidecar(train_partition)
        val_meta = _sidecar(val_partition)
        self.train_rows, self.val_rows = int(train_meta["rows"]), int(val_meta["rows"])
        self.train_hash, self.val_hash = str(train_meta["content_hash"]), str(val_meta["content_hash"])
        contract = val_meta["contract"]
        self.future_step_s = float(contract["future_step_s"])
        self.future_steps = int(contract["future_steps"])
        self._datasets: tuple[Any, Any] | None = None

    def datasets(self) -> tuple[Any, Any]:
        """(train, val) :class:`~tsfreq.training.datasets.ManifestDataset`, opened once."""
        if self._datasets is None:
            from tsfreq.training.datasets import ManifestDataset

            self._datasets = (ManifestDataset(self.paths[0], self.root), ManifestDataset(self.paths[1], self.root))
        return self._datasets

    def _loader(self, dataset: Any, sampler: Any, batch_size: int, seed: int, num_workers: int) -> Any:
        from torch.utils.data import DataLoader

        from tsfreq.training.datasets import collate

        return DataLoader(dataset, batch_size=batch_size, sampler=sampler, collate_fn=collate,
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


def _sidecar(partition: Path) -> dict[str, Any]:
    from tsfreq.manifests.layout import SIDECAR_FILE  # the partition layout has one owner (h/rel)

    path = Path(partition) / SIDECAR_FILE
    try:
        record: dict[str, Any] = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no manifest sidecar (build the manifests first)") from None
    return record


# --------------------------------------------------------------------------- one run


@dataclass(frozen=True)
class RunPlan:
    """One run: which model on which data, for how long, with which seed."""

    dataset: str
    model: ModelEntry
    hz: float
    seed: int
    schedule: str  # SCHEDULE_EPOCHS or IterationMatched.schedule
    epochs: float | None  # None: ``steps`` alone sets the length
    steps: int | None
    data: Callable[[], RunData]  # built lazily, so skipped runs read nothing


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise OptionError(f"device: {name!r} is not a torch device") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise OptionError(f"device: {name!r} requested but CUDA is not available")
    return device


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, NumPy's global generator and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@contextlib.contextmanager
def deterministic_mode(device: torch.device, num_workers: int) -> Iterator[list[str]]:
    """Deterministic algorithms on for the block; yields the notes on what still is not reproducible.

    Ops without a deterministic kernel warn (``warn_only``) instead of failing the run;
    each such warning becomes a note, and the run is then marked non-deterministic.
    """
    notes: list[str] = []
    previous = torch.are_deterministic_algorithms_enabled()
    previous_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    cudnn = torch.backends.cudnn
    previous_cudnn = (cudnn.benchmark, cudnn.deterministic)
    if device.type == "cuda":
        cudnn.benchmark, cudnn.deterministic = False, True
        if os.environ.get("CUBLAS_WORKSPACE_CONFIG") not in (":4096:8", ":16:8"):
            notes.append("CUDA without CUBLAS_WORKSPACE_CONFIG=:4096:8: cuBLAS matmuls may not be reproducible")
    if device.type == "cpu":
        notes.append(f"CPU: bitwise reproducible for the same torch build and thread count ({torch.get_num_threads()})")
    if num_workers > 0:
        notes.append(f"{num_workers} DataLoader workers: batch order is fixed by (seed, epoch), worker RNGs are "
                     "seeded from the loader generator; rerun with the same num_workers")
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield notes
        for w in caught:
            text = str(w.message)
            if "determinis" in text.lower():
                note = "nondeterministic op: " + text.splitlines()[0][:200]
                if note not in notes:
                    notes.append(note)
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    finally:
        torch.use_deterministic_algorithms(previous, warn_only=previous_warn)
        cudnn.benchmark, cudnn.deterministic = previous_cudnn


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _batch_size(batch: dict[str, Any]) -> int:
    future = batch.get("future")
    if isinstance(future, torch.Tensor):
        return int(future.shape[0])
    return len(batch.get("sample_id", []))


@dataclass
class RunOutcome:
    """What one run measured (the metric and timing columns of its results row)."""

    metrics: dict[str, float]
    val_loss: float
    final_train_loss: float
    epochs: float
    steps: int
    samples_seen: int
    val_samples: int
    params: int
    train_s: float
    compute_s: float
    eval_s: float
    deterministic: bool
    notes: list[str]


def _steps_per_epoch(rows: int, batch_size: int) -> int:
    return max(1, math.ceil(rows / batch_size))


def train_and_evaluate(spec: registry.ModelSpec, params: dict[str, Any], data: RunData, protocol: TrainProtocol,
                       seed: int, device: torch.device, epochs: float | None = None, steps: int | None = None,
                       on_step: Callable[[int, int], None] | None = None) -> RunOutcome:
    """Train ``spec``'s model on ``data`` for ``steps`` (or ``epochs``) optimizer steps, then evaluate.

    Length: ``steps`` if given, else ``ceil(epochs * steps_per_epoch)``; a fractional
    epoch count ends inside an epoch. ``on_step(done, total)`` reports progress.
    """
    if data.train_rows == 0:
        raise InputError("the training partition has no anchors")
    per_epoch = _steps_per_epoch(data.train_rows, protocol.batch_size)
    total = steps if steps is not None else math.ceil((epochs or protocol.epochs) * per_epoch - 1e-9)
    with deterministic_mode(device, protocol.num_workers) as notes:
        seed_everything(seed)
        model = spec.factory(**params).to(device)
        n_params = sum(p.numel() for p in model.parameters())
        optimizer = OPTIMIZERS[protocol.optimizer](model.parameters(), lr=protocol.lr,
                                                   weight_decay=protocol.weight_decay)
        step = samples = epoch = 0
        compute_s = 0.0
        loss_value = math.nan
        start = time.perf_counter()
        model.train()
        while step < total:
            produced = 0
            for batch in data.train_batches(epoch, protocol.batch_size, seed, protocol.num_workers):
                if step >= total:
                    break
                n = _batch_size(batch)
                if n == 0:
                    continue
                produced += 1
                tick = time.perf_counter()
                batch = _to_device(batch, device)
                output = model(batch)
                loss = spec.loss(batch, output)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if protocol.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), protocol.grad_clip)
                optimizer.step()
                loss_value = float(loss.detach())
                compute_s += time.perf_counter() - tick
                if not math.isfinite(loss_value):
                    raise InputError(f"training diverged: loss is {loss_value} at step {step}")
                step += 1
                samples += n
                if on_step is not None:
                    on_step(step, total)
            if produced == 0:
                raise InputError("an epoch produced no usable batch (every sample dropped?)")
            epoch += 1
        train_s = time.perf_counter() - start
        tick = time.perf_counter()
        val_loss, acc = evaluate(spec, model, data, protocol, device)
        eval_s = time.perf_counter() - tick
    deterministic = not any(n.startswith(("nondeterministic op", "CUDA without")) for n in notes)
    return RunOutcome(acc.result(), val_loss, loss_value, step / per_epoch, step, samples, acc.samples, n_params,
                      train_s, compute_s, eval_s, deterministic, notes)


def evaluate(spec: registry.ModelSpec, model: torch.nn.Module, data: RunData, protocol: TrainProtocol,
             device: torch.device) -> tuple[float, DisplacementAccumulator]:
    """Mean val loss and the ADE/FDE accumulator over ``data``'s val batches."""
    acc = DisplacementAccumulator(data.future_step_s, data.future_steps, HORIZONS_S)
    model.eval()
    loss_sum, loss_n = 0.0, 0
    with torch.no_grad():
        for batch in data.val_batches(protocol.eval_batch_size, protocol.num_workers):
            n = _batch_size(batch)
            if n == 0:
                continue
            batch = _to_device(batch, device)
            output = model(batch)
            loss_sum += float(spec.loss(batch, output)) * n
            loss_n += n
            acc.update(output["trajectory"], batch["future"], batch.get("future_mask"), output.get("modes"))
    model.train()
    return (loss_sum / loss_n if loss_n else math.nan), acc


# --------------------------------------------------------------------------- results file


def read_results(path: Path) -> list[dict[str, Any]]:
    """The rows of a results file (empty if it does not exist)."""
    path = Path(path)
    if not path.is_file():
        return []
    rows: list[dict[str, Any]] = pq.read_table(path).to_pylist()
    return rows


def write_results(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write ``rows`` atomically with the :data:`RESULTS` schema, sorted for a stable file."""
    ordered = sorted(rows, key=lambda r: (r["dataset"], r["model"], r["schedule"], r["hz"], r["seed"]))
    table = pa.Table.from_pylist([{f.name: r.get(f.name) for f in RESULTS} for r in ordered], schema=RESULTS)
    write_parquet(Path(path), table)


def config_record(plan: RunPlan, protocol: TrainProtocol, device: torch.device) -> dict[str, Any]:
    """Everything besides the data that decides a run's result (its hash is the config hash)."""
    return {
        "model": plan.model.name,
        "params": plan.model.resolved_params(),
        "protocol": protocol.as_record(),
        "schedule": {"name": plan.schedule, "epochs": plan.epochs, "steps": plan.steps},
        "device": device.type,
        "horizons_s": list(HORIZONS_S),
    }


def _sha256(value: Any) -> str:
    return hashlib.sha256(canonical_json(value)).hexdigest()


def run_identity(plan: RunPlan, train_hash: str, val_hash: str, config_hash: str) -> str:
    return _sha256({
        "dataset": plan.dataset, "model": plan.model.display, "hz": canonical_hz(plan.hz), "seed": plan.seed,
        "train_hash": train_hash, "val_hash": val_hash, "config_hash": config_hash,
    })[:20]


# --------------------------------------------------------------------------- the sweep


@dataclass
class SweepSummary:
    results: Path
    ran: list[str] = field(default_factory=list)  # run ids
    skipped: list[str] = field(default_factory=list)
    rows: int = 0


def _row_key(row: dict[str, Any]) -> tuple[Any, ...]:
    return (row["dataset"], row["model"], row["schedule"], canonical_hz(float(row["hz"])), int(row["seed"]))


def execute(plans: list[RunPlan], protocol: TrainProtocol, results: Path, device_name: str = "cpu",
            console: Any = None, show_progress: bool = True) -> SweepSummary:
    """Run every plan not already finished in ``results``, appending one row per run (see module docstring)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    device = resolve_device(device_name)
    results = Path(results)
    rows = read_results(results)
    done = {r["run_id"] for r in rows}
    summary = SweepSummary(results)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, disable=not show_progress, transient=False) as progress:
        runs_task = progress.add_task("sweep", total=len(plans))
        steps_task = progress.add_task("", total=None, visible=False)
        for plan in plans:
            data = plan.data()
            record = config_record(plan, protocol, device)
            config_hash = _sha256(record)
            run_id = run_identity(plan, data.train_hash, data.val_hash, config_hash)
            label = f"{plan.dataset} {plan.model.display} {canonical_hz(plan.hz)} Hz seed {plan.seed}"
            if run_id in done:
                summary.skipped.append(run_id)
                progress.advance(runs_task)
                continue
            progress.update(steps_task, description=f"  {label}", completed=0, total=None, visible=True)

            def on_step(step: int, total: int) -> None:
                progress.update(steps_task, completed=step, total=total)

            spec = plan.model.spec()
            wall = time.perf_counter()
            outcome = train_and_evaluate(spec, plan.model.resolved_params(), data, protocol, plan.seed, device,
                                         plan.epochs, plan.steps, on_step)
            row = _result_row(plan, spec, data, outcome, run_id, config_hash, record, device,
                              time.perf_counter() - wall)
            rows = [r for r in rows if _row_key(r) != _row_key(row)] + [row]
            write_results(results, rows)
            done.add(run_id)
            summary.ran.append(run_id)
            progress.advance(runs_task)
        progress.update(steps_task, visible=False)
    summary.rows = len(rows)
    return summary


def _result_row(plan: RunPlan, spec: registry.ModelSpec, data: RunData, outcome: RunOutcome, run_id: str,
                config_hash: str, record: dict[str, Any], device: torch.device, wall_s: float) -> dict[str, Any]:
    row: dict[str, Any] = {
        "run_id": run_id, "dataset": plan.dataset, "model": plan.model.display, "model_name": plan.model.name,
        "preset": plan.model.preset, "contract": spec.contract, "schedule": plan.schedule, "hz": float(plan.hz),
        "hz_label": canonical_hz(plan.hz), "seed": plan.seed,
        **{c: None for c in METRIC_COLUMNS},
        "val_loss": outcome.val_loss, "final_train_loss": outcome.final_train_loss, "epochs": outcome.epochs,
        "steps": outcome.steps, "samples_seen": outcome.samples_seen, "train_rows": data.train_rows,
        "val_rows": data.val_rows, "val_samples": outcome.val_samples, "params": outcome.params, "wall_s": wall_s,
        "train_s": outcome.train_s, "compute_s": outcome.compute_s, "eval_s": outcome.eval_s,
        "train_hash": data.train_hash, "val_hash": data.val_hash, "config_hash": config_hash,
        "config": canonical_json(record).decode(), "device": str(device), "deterministic": outcome.deterministic,
        "determinism_notes": "; ".join(outcome.notes), "torch_version": torch.__version__,
        "tsfreq_version": __version__, "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    for key, value in outcome.metrics.items():
        if key in row:
            row[key] = None if math.isnan(value) else value
    return row


# --------------------------------------------------------------------------- manifests -> plans


def ensure_manifests(entry: DatasetEntry, contracts: list[str], hz: tuple[float, ...]) -> None:
    """Build ``entry``'s manifests with build_manifests unless every needed partition is there.

    A rebuild keeps the contracts and train frequencies already present (build_manifests
    replaces the dataset's whole folder).
    """
    from tsfreq.manifests.builder import BuildOptions, build_manifests, list_partitions, partition_path

    out = entry.manifests
    present = list_partitions(out) if out.is_dir() else []
    prefix = f"dataset={entry.name}/"
    needed = [partition_path(entry.name, c, "train", h) for c in contracts for h in hz]
    has_val = {c: any(p.startswith(f"{prefix}model={c}/split=val/") for p in present) for c in contracts}
    if all(p in present for p in needed) and all(has_val.values()):
        return
    mine = [p.split("/") for p in present if p.startswith(prefix)]
    models = sorted({*contracts, *(p[1].removeprefix("model=") for p in mine)})
    freqs = sorted({*hz, *(float(p[3].removeprefix("hz=")) for p in mine if p[2] == "split=train")})
    build_manifests(BuildOptions(entry.name, freqs, out, root=entry.root, models=models, val_hz=entry.val_hz))


def val_partition(out: Path, dataset: str, contract: str) -> Path:
    """The one val partition of (dataset, contract): every training frequency is evaluated on it."""
    from tsfreq.manifests.builder import list_partitions

    found = [p for p in list_partitions(out) if p.startswith(f"dataset={dataset}/model={contract}/split=val/")]
    if not found:
        raise InputError(f"{out}: no val partition for {dataset}/{contract}")
    if len(found) > 1:
        raise InputError(f"{out}: several val partitions for {dataset}/{contract} ({', '.join(found)}); "
                         "the sweep needs exactly one shared val set")
    return out / found[0]


def matched_schedule(out: Path, matched: IterationMatched, batch_size: int) -> dict[tuple[str, str, str], tuple[float, int]]:
    """(dataset, contract, hz label) -> (matched epochs, reference steps), from ``plan_iterations``."""
    from tsfreq.manifests.stats import plan_iterations, stats_session

    with stats_session(out) as con:
        table = plan_iterations(con, matched.reference_hz, matched.epochs, batch_size)
    plan: dict[tuple[str, str, str], tuple[float, int]] = {}
    for row in table.to_pylist():
        plan[(row["dataset"], row["model"], canonical_hz(row["hz"]))] = (
            float(row["matched_epochs"] or 0.0), int(row["reference_steps"]))
    return plan


def plan_sweep(config: SweepConfig) -> list[RunPlan]:
    """Every run of ``config`` in sweep order (dataset, model, schedule, hz, seed); builds missing manifests."""
    plans: list[RunPlan] = []
    cache: dict[tuple[str, str], ManifestRunData] = {}

    def loader(entry: DatasetEntry, contract: str, hz: float) -> Callable[[], RunData]:
        def load() -> RunData:
            from tsfreq.manifests.builder import partition_path

            key = (entry.name, partition_path(entry.name, contract, "train", hz))
            if key not in cache:
                cache.clear()  # one train partition held at a time; the val set is re-read per hz
                train = entry.manifests / key[1]
                cache[key] = ManifestRunData(train, val_partition(entry.manifests, entry.name, contract), entry.root)
            return cache[key]

        return load

    for entry in config.datasets:
        contracts = sorted({m.spec().contract for m in config.models})
        hz = config.hz
        if config.iteration_matched is not None:
            hz = tuple(sorted({*hz, config.iteration_matched.reference_hz}))
        ensure_manifests(entry, contracts, hz)
        matched = (matched_schedule(entry.manifests, config.iteration_matched, config.protocol.batch_size)
                   if config.iteration_matched is not None else {})
        for model in config.models:
            contract = model.spec().contract
            model.resolved_params()  # fail early on an unknown preset
            for f in config.hz:
                for seed in config.seeds:
                    plans.append(RunPlan(entry.name, model, f, seed, SCHEDULE_EPOCHS,
                                         None if config.protocol.steps else config.protocol.epochs,
                                         config.protocol.steps, loader(entry, contract, f)))
            if config.iteration_matched is not None:
                im = config.iteration_matched
                for f in config.hz:
                    epochs, steps = matched[(entry.name, contract, canonical_hz(f))]
                    for seed in config.seeds:
                        plans.append(RunPlan(entry.name, model, f, seed, im.schedule, epochs, steps,
                                             loader(entry, contract, f)))
    return plans


def run_sweep(config: SweepConfig | Path, console: Any = None, show_progress: bool = True) -> SweepSummary:
    """``tsfreq sweep``: plan every run of the config, skip finished ones, train and evaluate the rest."""
    if not isinstance(config, SweepConfig):
        config = load_config(Path(config))
    if config.threads is not None:
        torch.set_num_threads(config.threads)  # spinning thread pools are slow on shared cores
    plans = plan_sweep(config)
    return execute(plans, config.protocol, config.results, config.device, console, show_progress)


def with_protocol(config: SweepConfig, **changes: Any) -> SweepConfig:
    """``config`` with protocol fields changed (a convenience for scripts and tests)."""
    return replace(config, protocol=replace(config.protocol, **changes))
