"""One run: seed, build the model and optimizer, train for a fixed number of updates, evaluate.

Owns: :class:`RunData` (what a run trains on), :class:`RunOutcome`, :class:`RunPlan` (one planned run),
:func:`train_and_evaluate`, :func:`build_optimizer` (per-group lr and weight decay over
the trainable parameters only), :func:`lr_lambda`, :func:`resolve_device`,
:func:`seed_everything` and :func:`deterministic_mode`.

An *update* is one optimizer step over ``accumulate`` micro-batches of ``batch_size``
samples. Each micro-batch's loss is weighted by its share of the update's samples, so
for losses that are means over the samples of a batch the gradient of batch 16 x 1
equals that of batch 4 x 4 (up to float rounding; layers that mix samples, such as
batch norm, break this).

Divergence: a training loss that is not finite or exceeds ``protocol.max_loss`` ends the
run there; its outcome is marked ``diverged`` (with the step and the value), it is not
evaluated, and the report leaves it out of means (the paper's dagger rows).

Early stopping (``protocol.early_stopping`` > 0 with ``eval_every``): every
``eval_every`` updates the model is scored on the data's *holdout* batches (a part of
train, never val); the run stops after ``early_stopping`` evaluations without a new
best, and the best weights are restored before the val evaluation.

Batches: :meth:`~tsfreq.training.harness.config.TrainProtocol.batch_plan` turns the protocol's
global batch into a per-device batch and an accumulation for the devices this run has
(the "Batch semantics" of :mod:`tsfreq.training.harness.config`); the run then trains with
micro-batches of ``per_device x world_size`` samples and that accumulation, and its outcome
records the four numbers.

Distributed (``torchrun``, :mod:`tsfreq.training.harness.distributed`): each rank trains on its
share of every global micro-batch, micro-batch losses are weighted by their share of the
*global* update's samples (times the world size, which DDP's gradient average divides out
again), so the update equals the single-process one up to float summation order. The
training loss, sample counts and every stop decision are reduced across ranks, so all
ranks take the same path. The holdout and val sets are scored sharded (each rank a share
of the batches, the sums combined), so no rank idles under the collective timeout.

Precision: ``bf16`` / ``fp16`` autocast over fp32 parameters (master weights) and fp32
optimizer state; trainable bf16/fp16 parameters are refused unless the protocol names
``bf16-pure`` (:func:`check_precision`). A step the fp16 gradient scaler skips (inf/nan
gradients) does not advance the lr schedule.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, MutableMapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import torch

from tsfreq.errors import InputError, OptionError
from tsfreq.training.harness import distributed, registry
from tsfreq.training.harness import logging as runlog
from tsfreq.training.harness.config import PURE_BF16, BatchPlan, ModelEntry, TrainProtocol
from tsfreq.training.harness.evaluation import autocast, batch_size_of, evaluate, to_device
from tsfreq.training.harness.metrics import DisplacementAccumulator

OPTIMIZERS: dict[str, Callable[..., torch.optim.Optimizer]] = {
    "adamw": torch.optim.AdamW,
    "adam": torch.optim.Adam,
    "sgd": torch.optim.SGD,
}


class RunData(Protocol):
    """What a run trains and evaluates on: batches of a contract's sample dicts and their identity.

    Optional attributes the harness reads with ``getattr``: ``holdout_batches(batch_size,
    num_workers)`` (early stopping), ``val_hz``, ``train_dropped`` and
    ``train_keyframe_fraction`` (report columns).
    """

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


CUBLAS_CONFIG = ":4096:8"
"""cuBLAS's reproducible workspace setting (NVIDIA's docs); read when a handle's workspace is made."""


def prepare_cublas(env: MutableMapping[str, str] | None = None) -> bool:
    """Set ``CUBLAS_WORKSPACE_CONFIG`` unless the user set one; True when it is a reproducible one.

    Called before CUDA is first used (by :func:`resolve_device` and again at the start of every
    deterministic run), because cuBLAS reads the variable when it creates its workspace: set
    after the first CUDA matmul it may not apply, and :func:`deterministic_mode` then says so.
    """
    global _CUBLAS_LATE
    target: MutableMapping[str, str] = os.environ if env is None else env
    if "CUBLAS_WORKSPACE_CONFIG" not in target:
        target["CUBLAS_WORKSPACE_CONFIG"] = CUBLAS_CONFIG
        _CUBLAS_LATE = _CUBLAS_LATE or _cuda_used()
    return target["CUBLAS_WORKSPACE_CONFIG"] in (":4096:8", ":16:8")


_CUBLAS_LATE = False
"""Whether this process set CUBLAS_WORKSPACE_CONFIG only after CUDA was in use (it may not apply)."""


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        if torch.cuda.is_available():
            prepare_cublas()
            return torch.device("cuda")
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise OptionError(f"device: {name!r} is not a torch device") from None
    if device.type == "cuda":
        prepare_cublas()
        if not torch.cuda.is_available():
            raise OptionError(f"device: {name!r} requested but CUDA is not available")
    return device


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, NumPy's global generator and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


WARNING_LIMIT = 64
"""Distinct warnings one run keeps (each with its count); further distinct ones are only counted."""


class WarningRecord:
    """Warnings of one run, de-duplicated by (category, first line) and bounded.

    Replaces ``warnings.catch_warnings(record=True)``, which keeps every warning object
    (on CUDA without a cuBLAS workspace config, one per matmul: host memory grows with the
    run). Memory is O(:data:`WARNING_LIMIT`) whatever the number of warnings.
    """

    def __init__(self, limit: int = WARNING_LIMIT) -> None:
        self.limit = limit
        self.counts: dict[tuple[type[Warning], str], int] = {}
        self.first: dict[tuple[type[Warning], str], tuple[Warning | str, str, int]] = {}
        self.overflow = 0

    def __call__(self, message: Warning | str, category: type[Warning], filename: str, lineno: int,
                 file: Any = None, line: str | None = None) -> None:
        text = str(message).splitlines()[0][:300] if str(message) else ""
        key = (category, text)
        if key in self.counts:
            self.counts[key] += 1
        elif len(self.counts) < self.limit:
            self.counts[key] = 1
            self.first[key] = (message, filename, lineno)
        else:
            self.overflow += 1

    def __len__(self) -> int:
        return len(self.counts)

    def replay(self, notes: list[str]) -> None:
        """Determinism warnings become notes; every other distinct warning is re-issued once."""
        for key, count in self.counts.items():
            category, text = key
            times = f" (x{count})" if count > 1 else ""
            if "determinis" in text.lower():
                note = "nondeterministic op: " + text[:200] + times
                if note not in notes:
                    notes.append(note)
                continue
            message, filename, lineno = self.first[key]
            warnings.warn_explicit(f"{message}{times}", category, filename, lineno)
        if self.overflow:
            notes.append(f"{self.overflow} further warning(s) of other kinds not recorded (limit {self.limit})")


def _cuda_used() -> bool:
    return bool(torch.cuda.is_available() and torch.cuda.is_initialized())


@contextlib.contextmanager
def deterministic_mode(device: torch.device, num_workers: int, deterministic: bool = True
                       ) -> Iterator[list[str]]:
    """Deterministic (or fast) kernels for the block; yields the notes on what is not reproducible.

    ``deterministic=True``: ``torch.use_deterministic_algorithms(True)`` *strictly* (an op
    without a deterministic kernel raises, rather than warning once per process and then
    passing silently in later runs), cudnn deterministic with benchmarking off, TF32 off,
    ``CUBLAS_WORKSPACE_CONFIG`` set (a note when CUDA was already in use, since cuBLAS may
    have made its workspace before). The reference models use deterministic replacements
    for the ops CUDA has no deterministic backward for
    (:mod:`tsfreq.training.models.layers`). ``deterministic=False``: cudnn.benchmark and TF32
    on, and a note that the run is not reproducible. Warnings are recorded de-duplicated and
    bounded (:class:`WarningRecord`).
    """
    notes: list[str] = []
    previous = torch.are_deterministic_algorithms_enabled()
    previous_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    cudnn = torch.backends.cudnn
    matmul = torch.backends.cuda.matmul
    previous_flags = (cudnn.benchmark, cudnn.deterministic, cudnn.allow_tf32, matmul.allow_tf32)
    if device.type == "cuda":
        if deterministic:
            if not prepare_cublas():
                notes.append(f"CUDA without CUBLAS_WORKSPACE_CONFIG={CUBLAS_CONFIG}: cuBLAS matmuls may not be "
                             "reproducible")
            elif _CUBLAS_LATE:
                notes.append(f"CUDA without CUBLAS_WORKSPACE_CONFIG before its first use (set it to {CUBLAS_CONFIG} "
                             "in the environment): cuBLAS matmuls may not be reproducible")
            cudnn.benchmark, cudnn.deterministic = False, True
            cudnn.allow_tf32 = matmul.allow_tf32 = False
        else:
            cudnn.benchmark, cudnn.deterministic = True, False
            cudnn.allow_tf32 = matmul.allow_tf32 = True
    if not deterministic:
        notes.append("not deterministic by request (protocol.deterministic = false: cudnn.benchmark and TF32 on)")
    elif device.type == "cpu":
        notes.append(f"CPU: bitwise reproducible for the same torch build and thread count ({torch.get_num_threads()})")
    if num_workers > 0:
        notes.append(f"{num_workers} DataLoader workers: batch order is fixed by (seed, epoch), worker RNGs are "
                     "seeded from the loader generator; rerun with the same num_workers")
    torch.use_deterministic_algorithms(deterministic)
    record = WarningRecord()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.showwarning = record
            yield notes
        record.replay(notes)
    finally:
        torch.use_deterministic_algorithms(previous, warn_only=previous_warn)
        cudnn.benchmark, cudnn.deterministic, cudnn.allow_tf32, matmul.allow_tf32 = previous_flags


NONDETERMINISTIC_NOTES = ("nondeterministic op", "CUDA without", "not deterministic")
"""A run whose notes start with one of these is recorded ``deterministic = false``."""


def check_precision(model: torch.nn.Module, protocol: TrainProtocol) -> None:
    """Refuse trainable bf16/fp16 parameters (no fp32 master weights) unless ``precision = "bf16-pure"``.

    Why: AdamW at lr 2e-5 changes a weight near 1 by about 2e-5 per step, below bf16's spacing
    there (2**-7), so such weights never move; autocast over fp32 weights keeps the bf16
    speed of the forward pass without that loss.
    """
    low = sorted({str(p.dtype).removeprefix("torch.") for p in model.parameters()
                  if p.requires_grad and p.dtype in (torch.bfloat16, torch.float16)})
    if low and protocol.precision != PURE_BF16:
        raise OptionError(f"the model's trainable parameters are {', '.join(low)}: training them without fp32 "
                          f"master weights loses small updates (protocol.precision = {protocol.precision!r}); build "
                          "the model in float32 (e.g. params dtype = \"float32\") and use precision = \"bf16\" "
                          "(autocast), or ask for pure bf16 training by name with precision = \"bf16-pure\"")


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
    diverged: bool = False
    diverged_reason: str = ""
    eval_counts: dict[str, int] = field(default_factory=dict)
    best_step: int | None = None  # early stopping: the update whose weights were kept
    holdout_loss: float | None = None
    anchors: Any = None  # per-anchor val errors (results.anchor_table), on the rank that evaluated; None if diverged
    resumed_step: int = 0  # a warm start (tsfreq.training.harness.search): the update its checkpoint was taken at
    batch: dict[str, int] = field(default_factory=dict)  # BatchPlan.record(): per_device_batch, world_size, ...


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
    stop_at: int | None = None  # racing: stop after this many updates of the full run's schedule
    checkpoint: str | None = None  # racing: save the training state here at the end (a later rung continues it)
    resume: str | None = None  # racing: continue from this checkpoint (same seed, same data order)


def build_optimizer(model: torch.nn.Module, protocol: TrainProtocol) -> torch.optim.Optimizer:
    """The protocol's optimizer over the parameters with ``requires_grad``, one group per ``param_groups`` entry.

    A parameter joins the first group whose pattern matches its name; the others form
    the default group (``lr``, ``weight_decay``). Empty groups are left out.
    """
    buckets: list[list[torch.nn.Parameter]] = [[] for _ in range(len(protocol.param_groups) + 1)]
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        index = next((i for i, g in enumerate(protocol.param_groups) if g.matches(name)), len(protocol.param_groups))
        buckets[index].append(param)
    groups: list[dict[str, Any]] = []
    for i, params in enumerate(buckets):
        if not params:
            continue
        if i < len(protocol.param_groups):
            g = protocol.param_groups[i]
            wd = protocol.weight_decay if g.weight_decay is None else g.weight_decay
            groups.append({"params": params, "lr": protocol.lr * g.lr_mult, "weight_decay": wd, "name": g.match})
        else:
            groups.append({"params": params, "lr": protocol.lr, "weight_decay": protocol.weight_decay,
                           "name": "default"})
    if not groups:
        raise InputError("the model has no trainable parameter (requires_grad everywhere False)")
    return optimizer_class(protocol.optimizer)(groups, lr=protocol.lr, weight_decay=protocol.weight_decay)


def optimizer_class(name: str) -> Callable[..., torch.optim.Optimizer]:
    """The optimizer named by the protocol; ``adamw8bit`` imports bitsandbytes (the ``lowmem`` extra) only here."""
    if name != "adamw8bit":
        return OPTIMIZERS[name]
    try:
        import bitsandbytes
    except ImportError:
        raise OptionError("protocol.optimizer = 'adamw8bit' needs bitsandbytes: pip install 'tsfreq[lowmem]' "
                          "(8-bit AdamW moments on CUDA; docs/study.md)") from None
    cls: Callable[..., torch.optim.Optimizer] = bitsandbytes.optim.AdamW8bit
    return cls


def lr_lambda(protocol: TrainProtocol, total: int) -> Callable[[int], float]:
    """The lr multiplier after ``step`` updates: linear warm-up, then constant, cosine or linear decay.

    Warm-up: from ``warmup_start`` (default ``1 / (warmup_steps + 1)``) at update 0 linearly
    up to 1 at ``warmup_steps``; the decay schedules end at ``min_lr_ratio`` (default 0).
    """
    warmup = min(protocol.warmup_steps, max(total - 1, 0))
    floor = protocol.min_lr_ratio

    def factor(step: int) -> float:
        if warmup and step < warmup:
            if protocol.warmup_start is None:
                return (step + 1) / (warmup + 1)
            return protocol.warmup_start + (1.0 - protocol.warmup_start) * step / warmup
        if protocol.lr_schedule == "constant":
            return 1.0
        span = max(total - warmup, 1)
        progress = min(max(step - warmup, 0) / span, 1.0)
        if protocol.lr_schedule == "cosine":
            return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))
        return floor + (1.0 - floor) * (1.0 - progress)

    return factor


def _steps_per_epoch(rows: int, protocol: TrainProtocol) -> int:
    return max(1, math.ceil(math.ceil(rows / protocol.batch_size) / protocol.accumulate))


def run_protocol(protocol: TrainProtocol, plan: BatchPlan) -> TrainProtocol:
    """The protocol as the loop runs it: micro-batches of ``plan.micro_global`` samples, ``plan.accumulate`` each."""
    return replace(protocol, batch_size=plan.micro_global, accumulate=plan.accumulate, effective_batch_size=None,
                   global_batch_size=None, devices=None)


def updates_per_epoch(rows: int, protocol: TrainProtocol, world_size: int = 1) -> int:
    """Optimizer updates of one epoch over ``rows`` anchors on ``world_size`` devices (the dry run's column)."""
    return _steps_per_epoch(rows, run_protocol(protocol, protocol.batch_plan(world_size)))


def run_length(rows: int, protocol: TrainProtocol, epochs: float | None, steps: int | None) -> int:
    """Updates of a run: ``steps`` if given, else ``ceil(epochs * updates per epoch)``."""
    if steps is not None:
        return steps
    return math.ceil((epochs or protocol.epochs) * _steps_per_epoch(rows, protocol) - 1e-9)


@contextlib.contextmanager
def frozen_norm_statistics(model: torch.nn.Module, frozen: bool) -> Iterator[None]:
    """While ``frozen``, batch norm layers leave their running statistics unchanged (momentum 0).

    For the zero-weight padding sample of a distributed batch: its forward must run (every
    rank takes part in the collective backward) but must not move the running mean and
    variance that evaluation uses. SyncBatchNorm layers (CUDA) share batch statistics across
    ranks, so there the padding must not enter them at all: their hooks
    (:func:`_pad_aware_sync_bn`) run the collective on zero rows (a count of 0 in torch's
    SyncBatchNorm) and normalise the padding with the running statistics.
    """
    if not frozen:
        yield
        return
    syncs: list[torch.nn.Module] = [m for m in model.modules() if isinstance(m, torch.nn.SyncBatchNorm)]
    for sync in syncs:
        setattr(sync, "_tsfreq_pad", True)  # noqa: B010 (a plain attribute on a module)
    norms: list[torch.nn.modules.batchnorm._BatchNorm] = [
        m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.training
        and m.track_running_stats and not isinstance(m, torch.nn.SyncBatchNorm)]
    saved = [(m.momentum, m.num_batches_tracked.clone() if m.num_batches_tracked is not None else None)
             for m in norms]
    for m in norms:
        m.momentum = 0.0
    try:
        yield
    finally:
        for sync in syncs:
            setattr(sync, "_tsfreq_pad", False)  # noqa: B010
        for m, (momentum, tracked) in zip(norms, saved, strict=True):
            m.momentum = momentum
            if tracked is not None and m.num_batches_tracked is not None:
                m.num_batches_tracked.copy_(tracked)


def accumulate_gradients(model: torch.nn.Module, loss: Callable[[dict[str, Any], dict[str, Any]], torch.Tensor],
                         micro: list[dict[str, Any]], device: torch.device, precision: str = "fp32",
                         scaler: Any = None, weights: list[float] | None = None, grad_scale: float = 1.0,
                         no_sync: Callable[[], Any] | None = None, terms: dict[str, float] | None = None) -> float:
    """Forward and backward over the micro-batches of one update; returns the update's sample-weighted loss.

    Gradients are accumulated into ``.grad`` (the caller zeroes them before and steps after).
    ``weights`` (default: each micro-batch's share of the update's samples) weight the
    losses; the backward pass uses ``weight * grad_scale`` (DDP: the world size, undoing
    its average). ``no_sync`` (DDP's) wraps every backward but the last, so gradients are
    reduced across ranks once per update. The loss is summed on the device and read once
    per update (one host sync, not one per micro-batch). A micro-batch marked as padding
    (:data:`~tsfreq.training.harness.distributed.PAD_KEY`) leaves batch norm statistics alone.
    ``terms``: the weighted sums of the loss terms a combined loss puts into
    ``output["loss_terms"]`` are added to it (training logs; read on the host when asked for).
    """
    if weights is None:
        sizes = [batch_size_of(b) for b in micro]
        total = sum(sizes)
        weights = [n / total for n in sizes]
    value: torch.Tensor | None = None
    for i, (batch, w) in enumerate(zip(micro, weights, strict=True)):
        pad = bool(batch.get(distributed.PAD_KEY))
        batch = to_device(batch, device)
        sync = no_sync() if no_sync is not None and i < len(micro) - 1 else contextlib.nullcontext()
        with sync, frozen_norm_statistics(model, pad):
            with autocast(device, precision):
                output = model(batch)
                part = loss(batch, output)
            weighted = part.float() * (w * grad_scale)
            (scaler.scale(weighted) if scaler is not None else weighted).backward()
        term = part.detach().float() * w
        value = term if value is None else value + term
        if terms is not None:  # training logs: each term of a combined loss
            for name, piece in output.get("loss_terms", {}).items():
                terms[name] = terms.get(name, 0.0) + float(piece.detach()) * w
    return math.nan if value is None else float(value)


def optimizer_step(optimizer: torch.optim.Optimizer, scaler: Any, scheduler: Any) -> bool:
    """Step the optimizer (through the fp16 scaler when there is one); the schedule advances only if it stepped.

    A step the scaler skips (inf/nan gradients, after which it lowers its scale) leaves the
    weights *and* the lr schedule where they were. Returns whether the weights were updated.
    """
    if scaler is None:
        optimizer.step()
        scheduler.step()
        return True
    before = float(scaler.get_scale())
    scaler.step(optimizer)
    scaler.update()
    stepped = float(scaler.get_scale()) >= before
    if stepped:
        scheduler.step()
    return stepped


def _state_on_cpu(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A copy of the weights in host memory (early stopping's best weights must not double GPU memory)."""
    return {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}


def _interleave_samples(accs: list[DisplacementAccumulator]) -> tuple[list[str], dict[str, list[np.ndarray]]]:
    """The kept per-sample records of round-robin shards (rank r scored batches r, r + W, ...) back in
    the one-process val order: batch j is rank j % W's (j // W)-th batch."""
    names = sorted({name for acc in accs for name in acc._kept})
    per_rank = []
    for acc in accs:
        sizes = [len(part) for part in acc._kept[names[0]]] if names and names[0] in acc._kept else []
        bounds = np.cumsum([0, *sizes])
        per_rank.append((sizes, [acc._ids[bounds[k]:bounds[k + 1]] for k in range(len(sizes))]))
    ids: list[str] = []
    kept: dict[str, list[np.ndarray]] = {name: [] for name in names}
    world = len(accs)
    for j in range(sum(len(sizes) for sizes, _ in per_rank)):
        rank, k = j % world, j // world
        ids += per_rank[rank][1][k]
        for name in names:
            kept[name].append(accs[rank]._kept[name][k])
    return ids, kept


def _merge_accumulators(accs: list[DisplacementAccumulator]) -> DisplacementAccumulator:
    """One accumulator holding the sums of ``accs`` (in rank order) and, with ``keep_samples``,
    their per-sample records in the one-process val order."""
    merged = accs[0]
    if merged.keep_samples:
        merged._ids, merged._kept = _interleave_samples(accs)
    for other in accs[1:]:
        merged.samples += other.samples
        merged.has_modes = merged.has_modes or other.has_modes
        for mine, theirs in ((merged._best, other._best), (merged._modes, other._modes)):
            for h, sums in theirs.items():
                target = mine[h]
                target.ade += sums.ade
                target.ade_n += sums.ade_n
                target.fde += sums.fde
                target.fde_n += sums.fde_n
    return merged


def _rank_share(batches: Iterable[dict[str, Any]], ctx: distributed.DistContext) -> Iterator[dict[str, Any]]:
    """Every ``world_size``-th batch, starting at this rank (for data that cannot shard its own evaluation)."""
    for i, batch in enumerate(batches):
        if i % ctx.world_size == ctx.rank:
            yield batch


def evaluate_sharded(spec: registry.ModelSpec, model: torch.nn.Module, data: Any, which: str,
                     protocol: TrainProtocol, device: torch.device, ctx: distributed.DistContext | None,
                     ) -> tuple[float, DisplacementAccumulator, dict[str, int]]:
    """Loss, ADE/FDE sums and counts over the ``which`` set ("val" or "holdout"), each rank scoring a share.

    Without a process group this is :func:`~tsfreq.training.harness.evaluation.evaluate` over all
    batches. Under DDP every rank scores its share of the batches (data with
    ``shards_batches`` loads only that share) and the sums are combined on every rank, so
    the numbers equal one process's up to float summation order and no rank idles.
    """
    method = getattr(data, f"{which}_batches")
    if ctx is None:
        return evaluate(spec.loss, model, data, method(protocol.eval_batch_size, protocol.num_workers), device,
                        protocol.precision)
    if getattr(data, "shards_batches", False):
        try:
            batches = method(protocol.eval_batch_size, protocol.num_workers, rank=ctx.rank,
                             world_size=ctx.world_size)
        except TypeError:  # a holdout / val method without rank arguments
            batches = _rank_share(method(protocol.eval_batch_size, protocol.num_workers), ctx)
    else:
        batches = _rank_share(method(protocol.eval_batch_size, protocol.num_workers), ctx)
    loss, acc, counts = evaluate(spec.loss, model, data, batches, device, protocol.precision)
    parts = distributed.all_gather_object((0.0 if math.isnan(loss) else loss * acc.samples, acc, counts), ctx)
    total = sum(a.samples for _, a, _ in parts)
    merged = _merge_accumulators([a for _, a, _ in parts])
    summed: dict[str, int] = {}
    for _, _, c in parts:
        for key, value in c.items():
            summed[key] = summed.get(key, 0) + value
    return (sum(part for part, _, _ in parts) / total if total else math.nan), merged, summed


def _holdout_loss(spec: registry.ModelSpec, model: torch.nn.Module, data: RunData, protocol: TrainProtocol,
                  device: torch.device, ctx: distributed.DistContext | None = None) -> float:
    """The holdout loss (under DDP: scored sharded, the same value on every rank)."""
    value, _, _ = evaluate_sharded(spec, model, data, "holdout", protocol, device, ctx)
    return value


def _train_batches(data: RunData, epoch: int, protocol: TrainProtocol, seed: int,
                   ctx: distributed.DistContext | None) -> Iterable[dict[str, Any]]:
    """One epoch's batches; under DDP this rank's share of each global batch (one item per global batch)."""
    if ctx is None:
        return data.train_batches(epoch, protocol.batch_size, seed, protocol.num_workers)
    if getattr(data, "shards_batches", False):
        return data.train_batches(epoch, protocol.batch_size, seed, protocol.num_workers,  # type: ignore[call-arg]
                                  rank=ctx.rank, world_size=ctx.world_size)
    return distributed.shard_batches(data.train_batches(epoch, protocol.batch_size, seed, protocol.num_workers), ctx)


def _pad_aware_sync_bn(model: torch.nn.Module) -> None:
    """Hooks on every SyncBatchNorm: while ``_tsfreq_pad`` is set the input joins the collective as zero rows.

    The pre-hook keeps the real input and hands the layer ``input[:0]`` (torch's SyncBatchNorm
    gathers a count of 0 for it, so the other ranks' statistics are theirs alone); the
    forward hook returns the input normalised with the running statistics, tied to the
    empty output so that the backward collective runs on this rank too.
    """
    import torch.nn.functional as F

    def pre(module: torch.nn.Module, args: tuple[Any, ...]) -> Any:
        if not getattr(module, "_tsfreq_pad", False):
            return None
        module._tsfreq_pad_input = args[0]
        return (args[0][:0],)

    def post(module: Any, args: tuple[Any, ...], output: torch.Tensor) -> Any:
        x = getattr(module, "_tsfreq_pad_input", None)
        if x is None:
            return None
        module._tsfreq_pad_input = None
        normed = F.batch_norm(x, module.running_mean, module.running_var, module.weight, module.bias, False, 0.0,
                              module.eps)
        return normed + output.sum() * 0

    for m in model.modules():
        if isinstance(m, torch.nn.SyncBatchNorm):
            m.register_forward_pre_hook(pre)
            m.register_forward_hook(post)


def _sync_batch_norm(model: torch.nn.Module, device: torch.device, notes: list[str]) -> torch.nn.Module:
    """On CUDA, batch norm layers become SyncBatchNorm (statistics over the global batch, as on one process).

    torch has no CPU SyncBatchNorm: under gloo each rank normalises with its own share's
    statistics, and the run's notes say so.
    """
    if not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules()):
        return model
    if device.type == "cuda":
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        _pad_aware_sync_bn(model)
        return model
    notes.append("batch norm on the CPU under DDP: statistics per rank share (batch_size / world_size), "
                 "not per global batch; metrics differ from one process beyond float rounding")
    return model


def _wrap_ddp(model: torch.nn.Module, device: torch.device, seed: int,
              ctx: distributed.DistContext) -> torch.nn.Module:
    """``model`` in DistributedDataParallel; ranks other than 0 get their own stream for training randomness.

    ``gradient_as_bucket_view``: gradients live in DDP's reduction buckets (no second copy).
    """
    from torch.nn.parallel import DistributedDataParallel

    wrapped = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                      gradient_as_bucket_view=True)
    if ctx.rank:  # dropout / augmentation noise must not repeat rank 0's draws
        torch.manual_seed(int(np.random.SeedSequence([int(seed), ctx.rank]).generate_state(1)[0]))
    return wrapped


def _save_state(path: str, model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any, scaler: Any,
                step: int, epoch: int, in_epoch: int, samples: int, compute_s: float, loss_value: float) -> None:
    """A warm-start checkpoint: weights, optimizer, lr schedule, RNG states and the position in the data order."""
    from pathlib import Path

    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
             "scaler": None if scaler is None else scaler.state_dict(), "step": step, "epoch": epoch,
             "in_epoch": in_epoch, "samples": samples, "compute_s": compute_s, "loss": loss_value,
             "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
                     "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}}
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    torch.save(state, tmp)
    tmp.replace(target)


def train_and_evaluate(spec: registry.ModelSpec, params: dict[str, Any], data: RunData, protocol: TrainProtocol,
                       seed: int, device: torch.device, epochs: float | None = None, steps: int | None = None,
                       on_step: Callable[[int, int], None] | None = None,
                       log: runlog.RunLog | None = None, stop_at: int | None = None,
                       checkpoint: str | None = None, resume: str | None = None) -> RunOutcome:
    """Train ``spec``'s model on ``data`` for ``steps`` (or ``epochs``) optimizer updates, then evaluate.

    Length: ``steps`` if given, else ``ceil(epochs * updates_per_epoch)``; a fractional
    epoch count ends inside an epoch. ``on_step(done, total)`` reports progress; ``log``
    receives the training logs (:mod:`tsfreq.training.harness.logging`; default none).

    The protocol's global batch is reached on the devices at hand
    (:meth:`~tsfreq.training.harness.config.TrainProtocol.batch_plan`; refused when it cannot be).
    Under a distributed launch (:mod:`tsfreq.training.harness.distributed`) the model is wrapped in
    DistributedDataParallel, each rank trains on its share of every global micro-batch and
    scores its share of the evaluation sets; every rank returns the same outcome.

    Racing (:mod:`tsfreq.training.harness.search`): ``stop_at`` ends training after that many
    updates of the full run's lr schedule; ``checkpoint`` saves the whole training state at
    the end, and ``resume`` continues from such a state (the consumed batches of its epoch are
    skipped), so a continued run makes the updates the uninterrupted run would have made.
    Neither is allowed with early stopping or a distributed launch.
    """
    if data.train_rows == 0:
        raise InputError("the training partition has no anchors")
    log = runlog.NULL if log is None else log  # training logs
    if protocol.precision == "fp16" and device.type != "cuda":
        raise OptionError("protocol.precision = 'fp16' needs a CUDA device (use bf16 on the CPU)")
    early = protocol.early_stopping > 0 and protocol.eval_every > 0
    if early and not hasattr(data, "holdout_batches"):
        raise OptionError("protocol.early_stopping needs a holdout part of train; this data has none")
    ctx = distributed.active()
    if ctx is None and distributed.launched():
        ctx, device = distributed.init_from_env(device)
    batch_plan = protocol.batch_plan(1 if ctx is None else ctx.world_size)
    protocol = run_protocol(protocol, batch_plan)
    per_epoch = _steps_per_epoch(data.train_rows, protocol)
    total = run_length(data.train_rows, protocol, epochs, steps)
    schedule_total = total
    if stop_at is not None or checkpoint is not None or resume is not None:
        if early or ctx is not None:
            raise OptionError("racing warm starts need a run without early stopping, in one process")
        total = min(total, stop_at) if stop_at is not None else total
    with deterministic_mode(device, protocol.num_workers, protocol.deterministic) as notes:
        seed_everything(seed)
        model = spec.factory(**params).to(device)
        check_precision(model, protocol)
        if ctx is not None:
            model = _sync_batch_norm(model, device, notes)
        n_params = sum(p.numel() for p in model.parameters())
        optimizer = build_optimizer(model, protocol)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(protocol, schedule_total))
        scaler = torch.amp.GradScaler("cuda") if protocol.precision == "fp16" else None
        trainable = [p for p in model.parameters() if p.requires_grad]
        train_model = model if ctx is None else _wrap_ddp(model, device, seed, ctx)
        if ctx is not None:
            notes.append(ctx.note())
        step = samples = epoch = skipped = 0
        compute_s = 0.0
        loss_value = math.nan
        diverged, reason = False, ""
        best: tuple[float, int, dict[str, Any]] | None = None
        holdout_loss: float | None = None
        since_best = 0
        start = time.perf_counter()
        log.begin()
        train_model.train()
        micro: list[dict[str, Any]] = []
        sizes: list[tuple[int, int]] = []  # (this rank's samples, the global batch's samples) per micro-batch
        stop = False
        if early:  # the untrained model is a candidate too: early stopping never keeps worse weights
            best = (_holdout_loss(spec, model, data, protocol, device, ctx), 0, _state_on_cpu(model))
        skip = in_epoch = resumed_step = 0
        if resume is not None:
            state = torch.load(resume, map_location=device, weights_only=False)
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            if scaler is not None and state["scaler"] is not None:
                scaler.load_state_dict(state["scaler"])
            step, epoch, skip, samples = state["step"], state["epoch"], state["in_epoch"], state["samples"]
            compute_s, loss_value, resumed_step, in_epoch = state["compute_s"], state["loss"], state["step"], skip
            torch.set_rng_state(state["rng"]["torch"])
            np.random.set_state(state["rng"]["numpy"])
            random.setstate(state["rng"]["python"])
            if state["rng"]["cuda"] is not None and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(state["rng"]["cuda"])
        while step < total and not stop:
            produced = 0
            exhausted = False
            for batch in _train_batches(data, epoch, protocol, seed, ctx):
                if skip:  # a warm start: this epoch's batches before the checkpoint were already trained on
                    skip -= 1
                    produced += 1
                    continue
                if step >= total or stop:
                    break
                in_epoch += 1
                n = 0 if batch.get(distributed.PAD_KEY) else batch_size_of(batch)
                if ctx is None:
                    n_global = n
                elif distributed.GLOBAL_ROWS_KEY in batch:  # the sampler knows the global batch: no collective
                    n_global = int(batch[distributed.GLOBAL_ROWS_KEY])
                else:
                    n_global = round(distributed.all_reduce_sum([float(n)], ctx)[0])
                if n_global == 0:
                    continue
                produced += 1
                micro.append(batch)
                sizes.append((n, n_global))
                if len(micro) < protocol.accumulate:
                    continue
                tick = time.perf_counter()
                optimizer.zero_grad(set_to_none=True)
                update_samples = sum(g for _, g in sizes)
                terms: dict[str, float] = {}
                if ctx is None:
                    loss_value = accumulate_gradients(model, spec.loss, micro, device, protocol.precision, scaler,
                                                      terms=terms)
                else:
                    local = accumulate_gradients(train_model, spec.loss, micro, device, protocol.precision, scaler,
                                                 [k / update_samples for k, _ in sizes], float(ctx.world_size),
                                                 train_model.no_sync, terms)  # type: ignore[arg-type]
                    loss_value = distributed.all_reduce_sum([local], ctx)[0]
                    if terms:  # training logs: the global update's terms
                        terms = dict(zip(terms, distributed.all_reduce_sum(list(terms.values()), ctx), strict=True))
                samples += update_samples
                micro, sizes = [], []
                if not math.isfinite(loss_value) or loss_value > protocol.max_loss:
                    diverged, reason = True, (f"training loss {loss_value:.6g} at update {step + 1} "
                                              f"(bound {protocol.max_loss:g})")
                    compute_s += time.perf_counter() - tick
                    stop = True
                    break
                if scaler is not None:
                    scaler.unscale_(optimizer)
                grad_norm = None
                if protocol.grad_clip > 0:
                    grad_norm = torch.nn.utils.clip_grad_norm_(trainable, protocol.grad_clip)
                # logged before the step, so the lr is the one this update used
                log.update(step + 1, loss_value, terms, optimizer, grad_norm, trainable, update_samples, tick)
                if not optimizer_step(optimizer, scaler, scheduler):
                    skipped += 1
                compute_s += time.perf_counter() - tick
                step += 1
                if on_step is not None:
                    on_step(step, total)
                if early and step % protocol.eval_every == 0:
                    value = _holdout_loss(spec, model, data, protocol, device, ctx)
                    holdout_loss = value
                    log.evaluation(step, {"loss": value}, "holdout")
                    if best is None or value < best[0]:
                        best = (value, step, _state_on_cpu(model))
                        since_best = 0
                    else:
                        since_best += 1
                        stop = since_best >= protocol.early_stopping
            else:
                exhausted = True
            if produced == 0 and not stop:
                raise InputError("an epoch produced no usable batch (every sample dropped?)")
            if not exhausted:
                break  # stopped inside this epoch: a warm start goes on from its next batch
            epoch += 1
            in_epoch = 0
        train_s = time.perf_counter() - start
        if checkpoint is not None and not diverged:
            _save_state(checkpoint, model, optimizer, scheduler, scaler, step, epoch, in_epoch, samples, compute_s,
                        loss_value)
        if skipped:
            notes.append(f"fp16: {skipped} update(s) skipped by the gradient scaler (lr schedule not advanced)")
        best_step = None
        if early and not diverged:
            if step % protocol.eval_every:  # the last weights were not scored yet
                value = _holdout_loss(spec, model, data, protocol, device, ctx)
                if best is None or value < best[0]:
                    best = (value, step, _state_on_cpu(model))
            assert best is not None
            model.load_state_dict(best[2])
            holdout_loss, best_step = best[0], best[1]
        tick = time.perf_counter()
        metrics: dict[str, float] = {}
        val_loss, val_samples = math.nan, 0
        counts: dict[str, int] = {}
        anchors = None
        if not diverged:
            val_loss, acc, counts = evaluate_sharded(spec, model, data, "val", protocol, device, ctx)
            metrics, val_samples = acc.result(), acc.samples
            if ctx is None or ctx.is_main:
                log.evaluation(step, {"loss": val_loss, **metrics}, "val")
                from tsfreq.training.harness.results import anchor_table

                anchors = anchor_table(*acc.per_sample())
        eval_s = time.perf_counter() - tick
    deterministic = protocol.deterministic and not any(n.startswith(NONDETERMINISTIC_NOTES) for n in notes)
    return RunOutcome(metrics, val_loss, loss_value, step / per_epoch, step, samples, val_samples, n_params,
                      train_s, compute_s, eval_s, deterministic, notes, diverged, reason, counts, best_step,
                      holdout_loss, anchors, resumed_step, batch_plan.record())
