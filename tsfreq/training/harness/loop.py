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

Distributed (``torchrun``, :mod:`tsfreq.training.harness.distributed`): ``batch_size`` stays the
global micro-batch; each rank trains on its share of every global batch, micro-batch
losses are weighted by their share of the *global* update's samples (times the world size,
which DDP's gradient average divides out again), so the update equals the single-process
one up to float summation order. The training loss, sample counts and every stop decision
are reduced across ranks, so all ranks take the same path. Rank 0 alone scores the holdout
and val sets and broadcasts the numbers.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import random
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from tsfreq.errors import InputError, OptionError
from tsfreq.training.harness import distributed, registry
from tsfreq.training.harness.config import ModelEntry, TrainProtocol
from tsfreq.training.harness.evaluation import autocast, batch_size_of, evaluate, to_device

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
    return OPTIMIZERS[protocol.optimizer](groups, lr=protocol.lr, weight_decay=protocol.weight_decay)


def lr_lambda(protocol: TrainProtocol, total: int) -> Callable[[int], float]:
    """The lr multiplier after ``step`` updates: linear warm-up, then constant, cosine or linear decay to 0."""
    warmup = min(protocol.warmup_steps, max(total - 1, 0))

    def factor(step: int) -> float:
        if warmup and step < warmup:
            return (step + 1) / (warmup + 1)
        if protocol.lr_schedule == "constant":
            return 1.0
        span = max(total - warmup, 1)
        progress = min(max(step - warmup, 0) / span, 1.0)
        if protocol.lr_schedule == "cosine":
            return 0.5 * (1.0 + math.cos(math.pi * progress))
        return 1.0 - progress

    return factor


def _steps_per_epoch(rows: int, protocol: TrainProtocol) -> int:
    return max(1, math.ceil(math.ceil(rows / protocol.batch_size) / protocol.accumulate))


def run_length(rows: int, protocol: TrainProtocol, epochs: float | None, steps: int | None) -> int:
    """Updates of a run: ``steps`` if given, else ``ceil(epochs * updates per epoch)``."""
    if steps is not None:
        return steps
    return math.ceil((epochs or protocol.epochs) * _steps_per_epoch(rows, protocol) - 1e-9)


def accumulate_gradients(model: torch.nn.Module, loss: Callable[[dict[str, Any], dict[str, Any]], torch.Tensor],
                         micro: list[dict[str, Any]], device: torch.device, precision: str = "fp32",
                         scaler: Any = None, weights: list[float] | None = None, grad_scale: float = 1.0,
                         no_sync: Callable[[], Any] | None = None) -> float:
    """Forward and backward over the micro-batches of one update; returns the update's sample-weighted loss.

    Gradients are accumulated into ``.grad`` (the caller zeroes them before and steps after).
    ``weights`` (default: each micro-batch's share of the update's samples) weight the
    losses; the backward pass uses ``weight * grad_scale`` (DDP: the world size, undoing
    its average). ``no_sync`` (DDP's) wraps every backward but the last, so gradients are
    reduced across ranks once per update.
    """
    if weights is None:
        sizes = [batch_size_of(b) for b in micro]
        total = sum(sizes)
        weights = [n / total for n in sizes]
    value = 0.0
    for i, (batch, w) in enumerate(zip(micro, weights, strict=True)):
        batch = to_device(batch, device)
        sync = no_sync() if no_sync is not None and i < len(micro) - 1 else contextlib.nullcontext()
        with sync:
            with autocast(device, precision):
                output = model(batch)
                part = loss(batch, output)
            weighted = part.float() * (w * grad_scale)
            (scaler.scale(weighted) if scaler is not None else weighted).backward()
        value += float(part.detach()) * w
    return value


def _holdout_loss(spec: registry.ModelSpec, model: torch.nn.Module, data: RunData, protocol: TrainProtocol,
                  device: torch.device, ctx: distributed.DistContext | None = None) -> float:
    """The holdout loss (under DDP: computed by rank 0, the same value returned on every rank)."""
    value = math.nan
    if ctx is None or ctx.is_main:
        batches = data.holdout_batches(protocol.eval_batch_size, protocol.num_workers)  # type: ignore[attr-defined]
        value, _, _ = evaluate(spec.loss, model, data, batches, device, protocol.precision)
    return value if ctx is None else float(distributed.broadcast(value, ctx))


def _train_batches(data: RunData, epoch: int, protocol: TrainProtocol, seed: int,
                   ctx: distributed.DistContext | None) -> Iterable[dict[str, Any]]:
    """One epoch's batches; under DDP this rank's share of each global batch (one item per global batch)."""
    if ctx is None:
        return data.train_batches(epoch, protocol.batch_size, seed, protocol.num_workers)
    if getattr(data, "shards_batches", False):
        return data.train_batches(epoch, protocol.batch_size, seed, protocol.num_workers,  # type: ignore[call-arg]
                                  rank=ctx.rank, world_size=ctx.world_size)
    return distributed.shard_batches(data.train_batches(epoch, protocol.batch_size, seed, protocol.num_workers), ctx)


def _sync_batch_norm(model: torch.nn.Module, device: torch.device, notes: list[str]) -> torch.nn.Module:
    """On CUDA, batch norm layers become SyncBatchNorm (statistics over the global batch, as on one process).

    torch has no CPU SyncBatchNorm: under gloo each rank normalises with its own share's
    statistics, and the run's notes say so.
    """
    if not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules()):
        return model
    if device.type == "cuda":
        return torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    notes.append("batch norm on the CPU under DDP: statistics per rank share (batch_size / world_size), "
                 "not per global batch; metrics differ from one process beyond float rounding")
    return model


def _wrap_ddp(model: torch.nn.Module, device: torch.device, seed: int,
              ctx: distributed.DistContext) -> torch.nn.Module:
    """``model`` in DistributedDataParallel; ranks other than 0 get their own stream for training randomness."""
    from torch.nn.parallel import DistributedDataParallel

    wrapped = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if ctx.rank:  # dropout / augmentation noise must not repeat rank 0's draws
        torch.manual_seed(int(np.random.SeedSequence([int(seed), ctx.rank]).generate_state(1)[0]))
    return wrapped


def train_and_evaluate(spec: registry.ModelSpec, params: dict[str, Any], data: RunData, protocol: TrainProtocol,
                       seed: int, device: torch.device, epochs: float | None = None, steps: int | None = None,
                       on_step: Callable[[int, int], None] | None = None) -> RunOutcome:
    """Train ``spec``'s model on ``data`` for ``steps`` (or ``epochs``) optimizer updates, then evaluate.

    Length: ``steps`` if given, else ``ceil(epochs * updates_per_epoch)``; a fractional
    epoch count ends inside an epoch. ``on_step(done, total)`` reports progress.

    Under a distributed launch (:mod:`tsfreq.training.harness.distributed`) the model is wrapped in
    DistributedDataParallel, each rank trains on its share of every global batch of
    ``protocol.batch_size`` (which must divide by the world size), and rank 0 evaluates;
    every rank returns the same outcome.
    """
    if data.train_rows == 0:
        raise InputError("the training partition has no anchors")
    if protocol.precision == "fp16" and device.type != "cuda":
        raise OptionError("protocol.precision = 'fp16' needs a CUDA device (use bf16 on the CPU)")
    early = protocol.early_stopping > 0 and protocol.eval_every > 0
    if early and not hasattr(data, "holdout_batches"):
        raise OptionError("protocol.early_stopping needs a holdout part of train; this data has none")
    ctx = distributed.active()
    if ctx is None and distributed.launched():
        ctx, device = distributed.init_from_env(device)
    if ctx is not None:
        distributed.per_rank_batch(protocol.batch_size, ctx.world_size)
    per_epoch = _steps_per_epoch(data.train_rows, protocol)
    total = run_length(data.train_rows, protocol, epochs, steps)
    with deterministic_mode(device, protocol.num_workers) as notes:
        seed_everything(seed)
        model = spec.factory(**params).to(device)
        if ctx is not None:
            model = _sync_batch_norm(model, device, notes)
        n_params = sum(p.numel() for p in model.parameters())
        optimizer = build_optimizer(model, protocol)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(protocol, total))
        scaler = torch.amp.GradScaler("cuda") if protocol.precision == "fp16" else None
        trainable = [p for p in model.parameters() if p.requires_grad]
        train_model = model if ctx is None else _wrap_ddp(model, device, seed, ctx)
        if ctx is not None:
            notes.append(ctx.note())
        step = samples = epoch = 0
        compute_s = 0.0
        loss_value = math.nan
        diverged, reason = False, ""
        best: tuple[float, int, dict[str, Any]] | None = None
        holdout_loss: float | None = None
        since_best = 0
        start = time.perf_counter()
        train_model.train()
        micro: list[dict[str, Any]] = []
        sizes: list[tuple[int, int]] = []  # (this rank's samples, the global batch's samples) per micro-batch
        stop = False
        if early:  # the untrained model is a candidate too: early stopping never keeps worse weights
            best = (_holdout_loss(spec, model, data, protocol, device, ctx), 0, copy.deepcopy(model.state_dict()))
        while step < total and not stop:
            produced = 0
            for batch in _train_batches(data, epoch, protocol, seed, ctx):
                if step >= total or stop:
                    break
                n = 0 if batch.get(distributed.PAD_KEY) else batch_size_of(batch)
                n_global = n if ctx is None else round(distributed.all_reduce_sum([float(n)], ctx)[0])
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
                if ctx is None:
                    loss_value = accumulate_gradients(model, spec.loss, micro, device, protocol.precision, scaler)
                else:
                    local = accumulate_gradients(train_model, spec.loss, micro, device, protocol.precision, scaler,
                                                 [k / update_samples for k, _ in sizes], float(ctx.world_size),
                                                 train_model.no_sync)  # type: ignore[arg-type]
                    loss_value = distributed.all_reduce_sum([local], ctx)[0]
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
                if protocol.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(trainable, protocol.grad_clip)
                if scaler is not None:
                    scaler.step(optimizer)
                    scaler.update()
                else:
                    optimizer.step()
                scheduler.step()
                compute_s += time.perf_counter() - tick
                step += 1
                if on_step is not None:
                    on_step(step, total)
                if early and step % protocol.eval_every == 0:
                    value = _holdout_loss(spec, model, data, protocol, device, ctx)
                    holdout_loss = value
                    if best is None or value < best[0]:
                        best = (value, step, copy.deepcopy(model.state_dict()))
                        since_best = 0
                    else:
                        since_best += 1
                        stop = since_best >= protocol.early_stopping
            if produced == 0 and not stop:
                raise InputError("an epoch produced no usable batch (every sample dropped?)")
            epoch += 1
        train_s = time.perf_counter() - start
        best_step = None
        if early and not diverged:
            if step % protocol.eval_every:  # the last weights were not scored yet
                value = _holdout_loss(spec, model, data, protocol, device, ctx)
                if best is None or value < best[0]:
                    best = (value, step, copy.deepcopy(model.state_dict()))
            assert best is not None
            model.load_state_dict(best[2])
            holdout_loss, best_step = best[0], best[1]
        tick = time.perf_counter()
        metrics: dict[str, float] = {}
        val_loss, val_samples = math.nan, 0
        counts: dict[str, int] = {}
        if not diverged and (ctx is None or ctx.is_main):
            val_loss, acc, counts = evaluate(spec.loss, model, data,
                                             data.val_batches(protocol.eval_batch_size, protocol.num_workers),
                                             device, protocol.precision)
            metrics, val_samples = acc.result(), acc.samples
        if ctx is not None and not diverged:  # rank 0 evaluated: every rank returns its numbers
            val_loss, metrics, val_samples, counts = distributed.broadcast((val_loss, metrics, val_samples, counts),
                                                                          ctx)
        eval_s = time.perf_counter() - tick
    deterministic = not any(n.startswith(("nondeterministic op", "CUDA without")) for n in notes)
    return RunOutcome(metrics, val_loss, loss_value, step / per_epoch, step, samples, val_samples, n_params,
                      train_s, compute_s, eval_s, deterministic, notes, diverged, reason, counts, best_step,
                      holdout_loss)
