"""Sweep configuration: the TOML file ``tsfreq sweep`` reads, parsed into frozen dataclasses.

Owns: :class:`TrainProtocol` (with its parameter groups), :class:`ModelEntry`,
:class:`DatasetEntry`, :class:`IterationMatched`, :class:`PairedRun`, :class:`SweepConfig`,
:func:`parse_config` / :func:`load_config`, the optimizer names and the metric columns.
Every error names the config file and the key. No torch here: the report reads results
with this module alone.

Config (TOML; relative paths are relative to the config file)::

    results = "results.parquet"        # default: beside the config
    device = "cpu"                     # cpu, cuda, cuda:1 or auto
    threads = 1                        # optional: torch intra-op threads (CPU runs on busy cores)
    hz = [2, 4, 10]                    # training frequencies
    seeds = [0, 1, 2]
    rerun_diverged = false             # a resume skips diverged runs unless this is true
    # [logging]                        # training logs: TensorBoard by default when installed,
    # backends = ["tensorboard", "wandb", "mlflow"]  # see tsfreq.training.harness.logging

    [[dataset]]
    name = "pave"
    root = "bundled"                   # or a dataset root folder
    manifests = "manifests"            # built with build_manifests if a partition is missing
    # val_hz = 10                      # default: the highest hz
    # contracts = "my-contracts.toml"  # user contracts (``[mine] extends = "e2edriver"``)
    # options = { split = "official" }  # adapter options for manifests the sweep builds (as --option
                                       # KEY=VALUE; val_fraction and split_file are the shared ones)

    [[model]]
    name = "e2edriver"                 # a name in tsfreq.training.harness.registry
    preset = "cpu"                     # one of the spec's presets (optional)
    label = "e2edriver-cpu"            # how results and reports name it (default: name@preset)
    params = { width = 32 }            # overrides of the preset's factory arguments
    # contract = "mine"                # a contract of the model's family (default: the spec's)

    [protocol]
    optimizer = "adamw"                # adamw, adam, sgd or adamw8bit (bitsandbytes, the lowmem extra)
    lr = 1e-4
    weight_decay = 0.0
    batch_size = 16                    # per forward pass (micro-batch; per device once global_batch_size/devices is set)
    accumulate = 1                     # micro-batches per optimizer update
    # effective_batch_size = 64        # or: this many samples per update (batch_size x accumulate)
    # global_batch_size = 128          # the paper's global batch: batch_size is then per device and the
    # devices = 8                      # accumulation is derived for the devices a run has (or give devices:
                                       # global = batch_size x devices x accumulate); see "Batch semantics" below
    epochs = 5                         # or: steps = 2000 optimizer updates (steps wins when both are given)
    grad_clip = 0.0                    # 0: off
    precision = "fp32"                 # fp32, bf16 or fp16 (autocast over fp32 master weights and optimizer state;
                                       # fp16 with a gradient scaler, CUDA only); "bf16-pure" trains bf16 weights
                                       # without master weights (asked for by name only: see below)
    deterministic = true               # bit-reproducible kernels; false allows cudnn.benchmark and TF32
    lr_schedule = "constant"           # constant, cosine or linear (decay to 0 over the run)
    warmup_steps = 0
    # warmup_start = 0.333             # lr factor at the first update of the warm-up (default: 1 / (warmup_steps + 1))
    # min_lr_ratio = 1e-3              # cosine / linear decay ends at lr x this (default 0)
    max_loss = 1e4                     # a training loss above this (or not finite) marks the run diverged
    num_workers = 0
    eval_batch_size = 64
    [[protocol.param_groups]]          # optional, first match wins; the rest use lr / weight_decay
    match = "backbone.*"               # fnmatch pattern over parameter names
    lr_mult = 0.1
    # weight_decay = 0.01

    [iteration_matched]                # optional: iteration-matched controls
    reference_hz = 10                  # exact-step matching: every hz gets the optimizer steps of
    epochs = 5                         # `epochs` epochs at reference_hz
    pairs = [[6, 8, 10, 5]]            # the paper's paired form: 6 Hz x 8 epochs vs 10 Hz x 5 epochs

Batch semantics (stated once, here). Two modes:

* *per-device* (``global_batch_size`` or ``devices`` given): ``batch_size`` is the micro-batch
  of one device (the most that device takes), and the global batch of an update is
  ``global_batch_size`` (or ``batch_size x devices x accumulate``: the paper's Tiny-SSR
  16 x 8 = 128, AutoVLA 1 x 4 x 8 = 32, E2EDriver 64 x 1). A run on ``W`` devices takes the
  largest per-device batch up to ``batch_size`` that divides ``global / W`` and accumulates
  the rest (:meth:`TrainProtocol.batch_plan`), so the global batch is the paper's on 1 GPU
  (Tiny-SSR 16 x 8 accumulation), on 8 under torchrun (E2EDriver 8 per device) or on the
  CPU; a global batch that does not divide by ``W`` is refused.
* *global* (neither given, the older form): ``batch_size x accumulate`` is the global batch,
  and ``W`` ranks split each micro-batch of ``batch_size``.

Every results row records ``per_device_batch``, ``world_size``, ``accumulate`` and
``global_batch``.

Precision: ``bf16`` / ``fp16`` autocast the forward pass while parameters, gradients and
the optimizer state stay fp32 (AdamW's 2e-5 updates of weights near 1 are below bf16's
resolution, so bf16 weights would not move). A model whose trainable parameters are
themselves bf16/fp16 is refused unless ``precision = "bf16-pure"`` asks for it.
"""

from __future__ import annotations

import fnmatch
import math
import re
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictInt,
    StrictStr,
    ValidationError,
)

from tsfreq.errors import InputError, OptionError
from tsfreq.manifests.sampling import canonical_hz
from tsfreq.records import describe_validation
from tsfreq.storage import is_url
from tsfreq.training.harness import registry
from tsfreq.training.harness.logging import LogSettings, parse_settings

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

SCHEDULE_EPOCHS = "epochs"
PRECISIONS = ("fp32", "bf16", "fp16", "bf16-pure")
PURE_BF16 = "bf16-pure"
"""Training bf16 parameters without fp32 master weights: only when a config names it."""
LR_SCHEDULES = ("constant", "cosine", "linear")
DEFAULT_MAX_LOSS = 1e4
"""A training loss above this bound marks a run diverged (the study's losses are O(1)-O(100))."""

OPTIMIZERS = ("adamw", "adam", "sgd", "adamw8bit")
"""torch.optim.AdamW, Adam and SGD (:func:`tsfreq.training.harness.loop.build_optimizer`); ``adamw8bit`` is
bitsandbytes' AdamW with 8-bit moments (the ``lowmem`` extra, CUDA): the documented fallback when fp32 AdamW
state does not fit (docs/study.md)."""
HORIZONS_S = (3.0, 5.0)
METRIC_COLUMNS = tuple(
    f"{prefix}{kind}_{h:g}s" for prefix in ("", "min_") for h in HORIZONS_S for kind in ("ade", "fde")
)


def _finite(value: float) -> float:
    if isinstance(value, bool) or not math.isfinite(value):
        raise ValueError("a finite number")
    return value


_Real = Annotated[float, AfterValidator(_finite)]  # strict: an int is a number, a bool or a string is not
_Positive = Annotated[_Real, Field(gt=0, le=1e9)]
_NonNegative = Annotated[_Real, Field(ge=0, le=1e9)]
_Count = Annotated[StrictInt, Field(ge=1, le=10_000_000)]
_Zero = Annotated[StrictInt, Field(ge=0, le=10_000_000)]


class _GroupSpec(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)
    match: Annotated[StrictStr, Field(min_length=1, max_length=256)]
    lr_mult: _Positive = 1.0
    weight_decay: _NonNegative | None = None


class _ProtocolSpec(BaseModel):
    """The types and bounds of the ``[protocol]`` table, checked before a :class:`TrainProtocol` is made.

    Nothing is coerced: ``batch_size = 1.5`` or ``lr_mult = "abc"`` is refused by name, never
    rounded or left to fail later; every number is finite (``epochs = inf`` is refused).
    """

    model_config = ConfigDict(extra="allow", strict=True)
    optimizer: StrictStr = "adamw"
    lr: _Positive = 1e-3
    weight_decay: _NonNegative = 0.0
    batch_size: _Count = 32
    epochs: _Positive = 1.0
    steps: _Count | None = None
    grad_clip: _NonNegative = 0.0
    num_workers: Annotated[StrictInt, Field(ge=0, le=256)] = 0
    eval_batch_size: _Count = 64
    accumulate: _Count = 1
    effective_batch_size: _Count | None = None
    param_groups: Annotated[list[_GroupSpec], Field(max_length=256)] = []
    precision: StrictStr = "fp32"
    lr_schedule: StrictStr = "constant"
    warmup_steps: _Zero = 0
    max_loss: _Positive = DEFAULT_MAX_LOSS
    early_stopping: _Zero = 0
    eval_every: _Zero = 0


DEVICE_PATTERN = re.compile(r"^(cpu|auto|cuda(:\d{1,3})?)$")
"""The devices a sweep runs on: ``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (others, such as ``mps``, are refused)."""


def _check_protocol(proto: dict[str, Any], source: Path) -> None:
    try:
        _ProtocolSpec.model_validate(proto)
    except ValidationError as exc:
        message = describe_validation(str(source), exc).replace(": field ", ": field protocol.", 1)
        raise OptionError(message) from None


@dataclass(frozen=True)
class ParamGroup:
    """Parameters whose name matches ``match`` (fnmatch) train at ``lr * lr_mult`` with their own weight decay."""

    match: str
    lr_mult: float = 1.0
    weight_decay: float | None = None  # None: the protocol's

    def matches(self, name: str) -> bool:
        return fnmatch.fnmatchcase(name, self.match)


@dataclass(frozen=True)
class TrainProtocol:
    """The fixed training protocol every run of a sweep shares (see the module docstring for each field)."""

    optimizer: str = "adamw"
    lr: float = 1e-3
    weight_decay: float = 0.0
    batch_size: int = 32
    epochs: float = 1.0
    steps: int | None = None  # if set, the run length in optimizer updates (wins over epochs)
    grad_clip: float = 0.0
    num_workers: int = 0
    eval_batch_size: int = 64
    accumulate: int = 1
    effective_batch_size: int | None = None
    param_groups: tuple[ParamGroup, ...] = ()
    precision: str = "fp32"
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    max_loss: float = DEFAULT_MAX_LOSS
    early_stopping: int = 0  # patience in holdout evaluations (0: off; needs data with a holdout set)
    eval_every: int = 0  # holdout evaluation every this many updates (0: off)
    warmup_start: float | None = None  # lr factor at update 0 of a linear warm-up (None: 1 / (warmup_steps + 1))
    min_lr_ratio: float = 0.0  # the decay schedules end at lr x min_lr_ratio
    global_batch_size: int | None = None  # per-device mode: the global batch of every update
    devices: int | None = None  # per-device mode: the devices the protocol was stated for
    deterministic: bool = True  # False: cudnn.benchmark and TF32 allowed, the run is recorded non-deterministic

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
        if self.accumulate < 1:
            raise OptionError(f"protocol.accumulate: {self.accumulate} must be at least 1")
        if self.effective_batch_size is not None:
            eff = self.effective_batch_size
            if eff < self.batch_size or eff % self.batch_size:
                raise OptionError(f"protocol.effective_batch_size: {eff} must be a multiple of batch_size "
                                  f"({self.batch_size})")
            wanted = eff // self.batch_size
            if self.accumulate not in (1, wanted):
                raise OptionError(f"protocol.accumulate = {self.accumulate} contradicts effective_batch_size "
                                  f"{eff} / batch_size {self.batch_size} = {wanted}")
            object.__setattr__(self, "accumulate", wanted)
        if self.precision not in PRECISIONS:
            raise OptionError(f"protocol.precision: {self.precision!r} is not one of {', '.join(PRECISIONS)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise OptionError(f"protocol.lr_schedule: {self.lr_schedule!r} is not one of {', '.join(LR_SCHEDULES)}")
        if self.warmup_steps < 0 or self.early_stopping < 0 or self.eval_every < 0:
            raise OptionError("protocol.warmup_steps, early_stopping and eval_every must be >= 0")
        if self.early_stopping and not self.eval_every:
            raise OptionError("protocol.early_stopping needs protocol.eval_every (updates between holdout evaluations)")
        if not self.max_loss > 0:
            raise OptionError(f"protocol.max_loss: {self.max_loss} must be positive")
        if self.devices is not None and (isinstance(self.devices, bool) or not isinstance(self.devices, int)
                                         or self.devices < 1):
            raise OptionError(f"protocol.devices: {self.devices!r} must be a positive integer")
        if self.global_batch_size is not None:
            g = self.global_batch_size
            if isinstance(g, bool) or not isinstance(g, int) or g < 1:
                raise OptionError(f"protocol.global_batch_size: {g!r} must be a positive integer")
            if self.effective_batch_size is not None:
                raise OptionError("protocol.global_batch_size and effective_batch_size exclude each other "
                                  "(effective_batch_size is the older global-mode form)")
            if self.devices is not None and g != self.batch_size * self.devices * self.accumulate:
                raise OptionError(f"protocol.global_batch_size = {g} contradicts batch_size {self.batch_size} x "
                                  f"devices {self.devices} x accumulate {self.accumulate} = "
                                  f"{self.batch_size * self.devices * self.accumulate}")
            if g % self.batch_size:
                raise OptionError(f"protocol.global_batch_size = {g} is not a multiple of the per-device "
                                  f"batch_size {self.batch_size}")
        if self.warmup_start is not None and not 0.0 <= self.warmup_start <= 1.0:
            raise OptionError(f"protocol.warmup_start: {self.warmup_start} must be in [0, 1]")
        if not 0.0 <= self.min_lr_ratio < 1.0:
            raise OptionError(f"protocol.min_lr_ratio: {self.min_lr_ratio} must be in [0, 1)")
        if not isinstance(self.deterministic, bool):
            raise OptionError(f"protocol.deterministic: {self.deterministic!r} must be true or false")
        groups = tuple(g if isinstance(g, ParamGroup) else _param_group(g) for g in self.param_groups)
        object.__setattr__(self, "param_groups", groups)

    @property
    def per_device_mode(self) -> bool:
        """Whether ``batch_size`` is per device (``global_batch_size`` or ``devices`` given)."""
        return self.global_batch_size is not None or self.devices is not None

    @property
    def global_batch(self) -> int:
        """The samples of every optimizer update, whatever the devices (see "Batch semantics")."""
        if self.global_batch_size is not None:
            return self.global_batch_size
        if self.devices is not None:
            return self.batch_size * self.devices * self.accumulate
        return self.batch_size * self.accumulate

    @property
    def samples_per_update(self) -> int:
        return self.global_batch

    def batch_plan(self, world_size: int = 1) -> BatchPlan:
        """Per-device batch and accumulation that give :attr:`global_batch` on ``world_size`` devices.

        The per-device batch is the largest divisor of ``global / world_size`` that is at most the
        per-device ``batch_size`` (per-device mode) or ``batch_size / world_size`` (global mode,
        where the ranks split each micro-batch), and the accumulation makes up the rest. Refused,
        naming the numbers, when the global batch does not divide by the device count.
        """
        if world_size < 1:
            raise OptionError(f"world size {world_size} must be at least 1")
        g = self.global_batch
        if g % world_size:
            if self.per_device_mode:
                raise OptionError(f"protocol: the global batch {g} cannot be split over {world_size} devices "
                                  f"(use a device count that divides {g})")
            raise OptionError(f"protocol.batch_size = {self.batch_size} is the global batch and must be divisible "
                              f"by the {world_size} ranks (global batch {g} = batch_size x accumulate cannot be "
                              "split evenly; or state the per-device batch with protocol.global_batch_size / "
                              "devices)")
        share = g // world_size
        cap = self.batch_size if self.per_device_mode else max(1, self.batch_size // world_size)
        b = next(d for d in range(min(cap, share), 0, -1) if share % d == 0)
        return BatchPlan(b, world_size, share // b, g)

    def as_record(self) -> dict[str, Any]:
        """What defines the result (``num_workers`` and ``eval_batch_size`` do not change it).

        Fields added after the first release appear only when they differ from their
        default, so results of older sweeps keep their config hashes and resume cleanly.
        """
        record = asdict(self)
        record.pop("num_workers")
        record.pop("eval_batch_size")
        record.pop("effective_batch_size")  # folded into accumulate
        for f in fields(self):
            if f.name in _LATER_FIELDS and record.get(f.name) == _DEFAULTS[f.name]:
                record.pop(f.name)
        if "param_groups" in record:
            record["param_groups"] = [asdict(g) for g in self.param_groups]
        return record


_LATER_FIELDS = ("accumulate", "param_groups", "precision", "lr_schedule", "warmup_steps", "max_loss",
                 "early_stopping", "eval_every", "global_batch_size", "devices", "deterministic", "warmup_start",
                 "min_lr_ratio")
_DEFAULTS: dict[str, Any] = {"accumulate": 1, "param_groups": (), "precision": "fp32", "lr_schedule": "constant",
                             "warmup_steps": 0, "max_loss": DEFAULT_MAX_LOSS, "early_stopping": 0, "eval_every": 0,
                             "global_batch_size": None, "devices": None, "deterministic": True, "warmup_start": None,
                             "min_lr_ratio": 0.0}


@dataclass(frozen=True)
class BatchPlan:
    """How one run reaches the protocol's global batch on the devices it has."""

    per_device: int  # samples per device per forward pass
    world_size: int
    accumulate: int  # micro-batches per optimizer update
    global_batch: int  # per_device x world_size x accumulate

    @property
    def micro_global(self) -> int:
        """The samples of one micro-batch over all devices."""
        return self.per_device * self.world_size

    def record(self) -> dict[str, int]:
        return {"per_device_batch": self.per_device, "world_size": self.world_size, "accumulate": self.accumulate,
                "global_batch": self.global_batch}


def _param_group(item: Any) -> ParamGroup:
    if not isinstance(item, dict) or "match" not in item:
        raise OptionError(f"protocol.param_groups: each group is a table with a `match` pattern, got {item!r}")
    unknown = sorted(set(item) - {"match", "lr_mult", "weight_decay"})
    if unknown:
        raise OptionError(f"protocol.param_groups: unknown keys {', '.join(unknown)} (known: lr_mult, match, "
                          "weight_decay)")
    group = ParamGroup(str(item["match"]), float(item.get("lr_mult", 1.0)),
                       None if item.get("weight_decay") is None else float(item["weight_decay"]))
    if not group.lr_mult > 0:
        raise OptionError(f"protocol.param_groups: lr_mult {group.lr_mult} must be positive")
    return group


@dataclass(frozen=True)
class ModelEntry:
    """A registered model, a preset and overrides, under the label results use."""

    name: str
    preset: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    label: str = ""
    contract: str | None = None  # a user contract of the spec's family; None: the spec's own

    @property
    def display(self) -> str:
        return self.label or (f"{self.name}@{self.preset}" if self.preset else self.name)

    def spec(self) -> registry.ModelSpec:
        return registry.get(self.name)

    @property
    def partition_contract(self) -> str:
        """The manifest contract whose partitions this model trains on."""
        return self.contract or self.spec().contract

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
    contracts: Path | None = None  # a user contracts TOML (built with --contracts)
    options: dict[str, Any] = field(default_factory=dict)  # adapter options for the manifests a sweep builds


@dataclass(frozen=True)
class PairedRun:
    """One matched pair of the paper's iteration-matched table: ``hz`` x ``epochs`` against ``vs_hz`` x ``vs_epochs``."""

    hz: float
    epochs: float
    vs_hz: float
    vs_epochs: float

    @property
    def label(self) -> str:
        return (f"{canonical_hz(self.hz)}Hz x {self.epochs:g}ep vs "
                f"{canonical_hz(self.vs_hz)}Hz x {self.vs_epochs:g}ep")


@dataclass(frozen=True)
class IterationMatched:
    """Exact-step matching (every hz gets the optimizer steps of ``epochs`` epochs at ``reference_hz``) and pairs."""

    reference_hz: float | None
    epochs: int | None
    pairs: tuple[PairedRun, ...] = ()

    @property
    def schedule(self) -> str:
        return f"iteration_matched@{canonical_hz(self.reference_hz or 0.0)}Hz"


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
    rerun_diverged: bool = False
    source: Path | None = None  # the config file, for error messages
    logging: LogSettings = field(default_factory=LogSettings)  # [logging]: training logs (harness.logging)
    search: dict[str, Any] | None = None  # the [search] table, read by tsfreq.training.harness.search


def _path(value: Any, base: Path, key: str, source: Path) -> Path:
    if not isinstance(value, str) or not value:
        raise OptionError(f"{source}: {key}: expected a path string, got {value!r}")
    if is_url(value):  # e.g. results = "s3://bucket/runs/results.parquet" (tsfreq.storage reads it as the URL)
        return Path(value)
    path = Path(value).expanduser()
    return path if path.is_absolute() else base / path


def _table_list(data: dict[str, Any], key: str, source: Path) -> list[dict[str, Any]]:
    value = data.get(key)
    if isinstance(value, dict):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, dict) for v in value):
        raise OptionError(f"{source}: {key}: needs at least one {key} table (an array of tables)")
    return value


def _check_keys(item: dict[str, Any], known: set[str], where: str, source: Path) -> None:
    """Unknown keys are an error naming each as a dotted config key (``protocol.lr_mul``)."""
    unknown = sorted(set(item) - known)
    if unknown:
        prefix = "" if where == "top level" else f"{where}."
        raise OptionError(f"{source}: unknown keys {', '.join(prefix + k for k in unknown)} "
                          f"(known: {', '.join(sorted(known))})")


def contract_family(name: str, contracts_file: Path | None) -> str:
    """The built-in contract ``name`` descends from (through ``extends`` in ``contracts_file``), or ``name``."""
    if contracts_file is None or not Path(contracts_file).is_file():
        return name
    try:
        user = tomllib.loads(Path(contracts_file).read_text())
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{contracts_file}: not valid TOML ({exc})") from None
    seen: set[str] = set()
    while isinstance(user.get(name), dict) and "extends" in user[name] and name not in seen:
        seen.add(name)
        name = str(user[name]["extends"])
    return name


def parse_config(data: dict[str, Any], base: Path, source: Path | str = "config") -> SweepConfig:
    """A :class:`SweepConfig` from parsed TOML (see the module docstring); paths relative to ``base``."""
    source = Path(source)
    known = {"results", "device", "hz", "seeds", "dataset", "model", "protocol", "iteration_matched", "threads",
             "rerun_diverged", "logging", "search"}
    _check_keys(data, known, "top level", source)
    datasets = []
    for item in _table_list(data, "dataset", source):
        _check_keys(item, {"name", "root", "manifests", "val_hz", "contracts", "options"}, "dataset", source)
        options = item.get("options", {})
        if not isinstance(options, dict) or not all(isinstance(v, str | int | float | bool) for v in options.values()):
            raise OptionError(f"{source}: dataset.options must be a table of adapter options (KEY = value), "
                              f"got {options!r}")
        if "name" not in item:
            raise OptionError(f"{source}: dataset.name: a dataset table has no name")
        root = item.get("root", "bundled")
        datasets.append(DatasetEntry(
            name=str(item["name"]),
            root=None if root == "bundled" else _path(root, base, "dataset.root", source),
            manifests=_path(item.get("manifests", "manifests"), base, "dataset.manifests", source),
            val_hz=_number(item, "val_hz", "dataset.val_hz", source),
            contracts=_path(item["contracts"], base, "dataset.contracts", source) if "contracts" in item else None,
            options={k: (str(_path(v, base, "dataset.options.split_file", source)) if k == "split_file" else v)
                     for k, v in options.items()},
        ))
    models = []
    for item in _table_list(data, "model", source):
        _check_keys(item, {"name", "preset", "label", "params", "contract"}, "model", source)
        if "name" not in item:
            raise OptionError(f"{source}: model.name: a model table has no name")
        params = item.get("params", {})
        if not isinstance(params, dict):
            raise OptionError(f"{source}: model.params must be a table")
        models.append(ModelEntry(str(item["name"]), item.get("preset"), dict(params), str(item.get("label", "")),
                                 None if item.get("contract") is None else str(item["contract"])))
    hz = data.get("hz")
    if (not isinstance(hz, list) or not hz or len(hz) > 256
            or not all(isinstance(h, int | float) and not isinstance(h, bool) and math.isfinite(h) and h > 0
                       for h in hz)):
        raise OptionError(f"{source}: hz must be a non-empty list of at most 256 positive, finite frequencies")
    seeds = data.get("seeds", [0])
    if (not isinstance(seeds, list) or not seeds or len(seeds) > 10_000
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**32 for s in seeds)):
        raise OptionError(f"{source}: seeds must be a non-empty list of integers in [0, 2**32)")
    device = data.get("device", "cpu")
    if not isinstance(device, str) or not DEVICE_PATTERN.match(device):
        raise OptionError(f"{source}: device: expected cpu, cuda, cuda:N or auto, got {device!r}")
    proto = data.get("protocol", {})
    if not isinstance(proto, dict):
        raise OptionError(f"{source}: protocol must be a table")
    _check_keys(proto, {f.name for f in fields(TrainProtocol)}, "protocol", source)
    _check_protocol(proto, source)
    try:
        values: dict[str, Any] = {k: tuple(v) if k == "param_groups" else v for k, v in proto.items()}
        protocol = TrainProtocol(**values)
    except OptionError as exc:
        raise OptionError(f"{source}: {exc}") from None
    except TypeError as exc:
        raise OptionError(f"{source}: protocol: {exc}") from None
    for model in models:
        _check_model(model, datasets, source)
    rerun = data.get("rerun_diverged", False)
    if not isinstance(rerun, bool):
        raise OptionError(f"{source}: rerun_diverged must be true or false")
    return SweepConfig(
        datasets=tuple(datasets), models=tuple(models), hz=tuple(sorted({float(h) for h in hz})),
        seeds=tuple(dict.fromkeys(int(s) for s in seeds)), protocol=protocol,
        results=_path(data.get("results", "results.parquet"), base, "results", source),
        device=str(data.get("device", "cpu")), iteration_matched=_matched(data, source),
        threads=_threads(data, source), rerun_diverged=rerun, source=source,
        logging=parse_settings(data.get("logging"), base, source),
        search=dict(data["search"]) if isinstance(data.get("search"), dict) else None,
    )


def _check_model(model: ModelEntry, datasets: list[DatasetEntry], source: Path) -> None:
    """The model is registered, its preset exists and a user contract is of its family."""
    try:
        spec = model.spec()
        model.resolved_params()
    except OptionError as exc:
        raise OptionError(f"{source}: model {model.name!r}: {exc}") from None
    if model.contract is not None:
        families = {contract_family(model.contract, d.contracts) for d in datasets}
        if families != {spec.contract}:
            raise OptionError(f"{source}: model.contract: {model.contract!r} is not of {spec.name}'s family "
                              f"{spec.contract!r} (it extends {', '.join(sorted(families))}; give the "
                              "contracts file as dataset.contracts)")


def _number(item: dict[str, Any], key: str, name: str, source: Path) -> float | None:
    if key not in item:
        return None
    value = item[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise OptionError(f"{source}: {name}: expected a positive number, got {value!r}")
    return float(value)


def _matched(data: dict[str, Any], source: Path) -> IterationMatched | None:
    if "iteration_matched" not in data:
        return None
    im = data["iteration_matched"]
    if not isinstance(im, dict):
        raise OptionError(f"{source}: iteration_matched must be a table")
    _check_keys(im, {"reference_hz", "epochs", "pairs"}, "iteration_matched", source)
    if ("reference_hz" in im) != ("epochs" in im):
        raise OptionError(f"{source}: iteration_matched needs both reference_hz and epochs (or only pairs)")
    reference = _number(im, "reference_hz", "iteration_matched.reference_hz", source)
    epochs = _number(im, "epochs", "iteration_matched.epochs", source)
    pairs = []
    for pair in im.get("pairs", []):
        if (not isinstance(pair, list) or len(pair) != 4
                or not all(isinstance(v, int | float) and not isinstance(v, bool) and v > 0 for v in pair)):
            raise OptionError(f"{source}: iteration_matched.pairs: each pair is [hz, epochs, vs_hz, vs_epochs] "
                              f"of positive numbers, got {pair!r}")
        pairs.append(PairedRun(*(float(v) for v in pair)))
    if reference is None and not pairs:
        raise OptionError(f"{source}: iteration_matched needs reference_hz and epochs, or pairs")
    return IterationMatched(reference, None if epochs is None else int(epochs), tuple(pairs))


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
