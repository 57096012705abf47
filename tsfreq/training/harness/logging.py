"""Training logs: one interface the loop calls, written to TensorBoard, Weights & Biases and/or MLflow.

Owns: :class:`LogSettings` (the sweep config's ``[logging]`` table), :class:`RunLog` (what
the training loop calls; :data:`NULL` does nothing), :func:`open_run` (one run's log over
its backends), :func:`resolve_settings` and :func:`run_folder`.

Why: a sweep writes one results row per run; the curves behind it (is the loss still
falling, did warm-up end, is the loader the bottleneck) are what a user looks at while it
runs. Every trainer the study's users know writes TensorBoard event files, so that is the
default whenever the ``tensorboard`` package is installed (the ``logs`` extra); W&B and
MLflow are written through their own libraries when the config selects them.

Config (all keys optional)::

    [logging]
    backends = ["tensorboard"]        # default: ["tensorboard"] if installed, else none; [] turns logs off;
                                      # "wandb" and "mlflow" add those (extras 'wandb', 'mlflow')
    dir = "logs"                      # default: a folder "logs" beside the results file
    every = 1                         # per-update scalars every this many updates
    wandb = { project = "tsfreq", mode = "offline" }    # passed to wandb.init (dir: the run folder;
                                      # settings: silent unless given)
    mlflow = { experiment = "tsfreq", tracking_uri = "sqlite:///mlflow.db" }  # default: a file store in
                                      # dir/mlruns (MLflow 3 wants MLFLOW_ALLOW_FILE_STORE=true for it: set)

Layout: one run folder per (dataset, model, hz, seed) under ``dir``:
``<dataset>/<model label>/<hz>Hz_seed<seed>`` (``_<schedule>`` appended for a schedule
other than plain epochs), so ``tensorboard --logdir DIR`` shows every run of a sweep. A run
that is trained again replaces its event files, as it replaces its results row.

What is logged (the step is the optimizer update):

* every ``every`` updates: ``train/loss`` (the update's sample-weighted loss), one
  ``train/loss_<term>`` per term of a combined loss (a loss puts its weighted terms, which
  sum to the loss, into ``output["loss_terms"]``), ``train/lr/<group>`` per parameter
  group, ``train/grad_norm`` (the global L2 norm before clipping), ``train/samples_per_s``
  and ``train/data_wait_share`` (the share of the update's wall time spent waiting for
  batches rather than computing);
* per evaluation: ``holdout/loss`` (early stopping), ``val/loss`` and ``val/<metric>``;
* at the end: the run's config as hyperparameters with its final metrics (TensorBoard's
  HPARAMS tab, W&B's config and summary, MLflow's params and metrics).

Under torchrun only rank 0 writes (the other ranks get :data:`NULL`). No torch is
imported here until a TensorBoard writer or a gradient norm needs it.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tsfreq.errors import OptionError

BACKENDS = ("tensorboard", "wandb", "mlflow")
EXTRAS = {"tensorboard": "logs", "wandb": "wandb", "mlflow": "mlflow"}
"""Backend -> the tsfreq extra that installs its library."""
_MODULES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def installed(backend: str) -> bool:
    """Whether ``backend``'s library can be imported here (without importing it)."""
    return importlib.util.find_spec(_MODULES[backend]) is not None


def extra_hint(backend: str) -> str:
    """The one line a user gets when a selected backend's library is missing."""
    extra = EXTRAS[backend]
    return (f"logging.backends: {backend!r} needs the '{extra}' extra ({_MODULES[backend]} is not installed): "
            f"pip install 'tsfreq[{extra}]'  (in a checkout: pip install -e '.[{extra}]')")


@dataclass(frozen=True)
class LogSettings:
    """The ``[logging]`` table (see the module docstring). ``backends`` None: TensorBoard when installed."""

    backends: tuple[str, ...] | None = None
    dir: Path | None = None
    every: int = 1
    wandb: dict[str, Any] = field(default_factory=dict)
    mlflow: dict[str, Any] = field(default_factory=dict)

    def chosen(self) -> tuple[str, ...]:
        """The backends to write: the configured ones (each must be installed) or the default."""
        if self.backends is None:
            return ("tensorboard",) if installed("tensorboard") else ()
        for backend in self.backends:
            if not installed(backend):
                raise OptionError(extra_hint(backend))
        return self.backends


def parse_settings(data: Any, base: Path, source: Path) -> LogSettings:
    """``[logging]`` from parsed TOML; errors name the config file and the key."""
    if data is None:
        return LogSettings()
    if not isinstance(data, dict):
        raise OptionError(f"{source}: logging must be a table")
    known = {"backends", "dir", "every", "wandb", "mlflow"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise OptionError(f"{source}: unknown keys {', '.join('logging.' + k for k in unknown)} "
                          f"(known: {', '.join(sorted(known))})")
    backends = data.get("backends")
    if backends is not None:
        if not isinstance(backends, list) or not all(isinstance(b, str) for b in backends):
            raise OptionError(f"{source}: logging.backends must be a list of names ({', '.join(BACKENDS)})")
        bad = [b for b in backends if b not in BACKENDS]
        if bad:
            raise OptionError(f"{source}: logging.backends: {', '.join(map(repr, bad))} not one of "
                              f"{', '.join(BACKENDS)}")
        backends = tuple(dict.fromkeys(backends))
    every = data.get("every", 1)
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise OptionError(f"{source}: logging.every must be a positive integer, got {every!r}")
    folder = data.get("dir")
    if folder is not None:
        if not isinstance(folder, str) or not folder:
            raise OptionError(f"{source}: logging.dir: expected a path string, got {folder!r}")
        folder = Path(folder).expanduser()
        folder = folder if folder.is_absolute() else base / folder
    tables = {}
    for key in ("wandb", "mlflow"):
        value = data.get(key, {})
        if not isinstance(value, dict):
            raise OptionError(f"{source}: logging.{key} must be a table")
        tables[key] = dict(value)
    return LogSettings(backends, folder, every, tables["wandb"], tables["mlflow"])


def resolve_settings(settings: LogSettings, results: Path, config_dir: Path | None = None) -> LogSettings:
    """``settings`` with ``dir`` filled in: ``logs`` beside a local results file (else beside the config)."""
    if settings.dir is not None:
        return settings
    from tsfreq.storage import is_url

    base = (config_dir or Path.cwd()) if is_url(str(results)) else Path(results).parent
    return LogSettings(settings.backends, base / "logs", settings.every, settings.wandb, settings.mlflow)


_UNSAFE = re.compile(r"[^A-Za-z0-9._@+=-]")


def _component(text: str) -> str:
    name = _UNSAFE.sub("_", text).strip(".") or "_"
    return name


def run_folder(root: Path, dataset: str, model: str, hz: str, seed: int, schedule: str = "epochs") -> Path:
    """The run's folder under ``root``; every part is made a plain name, so the folder never leaves ``root``."""
    leaf = f"{hz}Hz_seed{seed}" + ("" if schedule == "epochs" else f"_{schedule}")
    folder = Path(root) / _component(dataset) / _component(model) / _component(leaf)
    if Path(root).resolve() not in folder.resolve().parents:
        raise OptionError(f"run folder {folder} would leave {root}")
    return folder


def _flat(record: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested config -> one level of ``a/b`` keys with int, float, bool or str values (lists as JSON)."""
    out: dict[str, Any] = {}
    for key, value in record.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flat(value, name + "/"))
        elif value is None:
            out[name] = "none"
        elif isinstance(value, bool | int | float | str):
            out[name] = value
        else:
            out[name] = json.dumps(value, sort_keys=True, default=str)
    return out


class _Backend:
    def scalars(self, values: dict[str, float], step: int) -> None:
        raise NotImplementedError

    def hparams(self, params: dict[str, Any], metrics: dict[str, float], step: int) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _TensorBoard(_Backend):
    def __init__(self, folder: Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        for old in folder.glob("events.out.tfevents.*"):  # a rerun replaces the run's curves
            old.unlink()
        self.writer = SummaryWriter(log_dir=str(folder), flush_secs=10)

    def scalars(self, values: dict[str, float], step: int) -> None:
        for tag, value in values.items():
            self.writer.add_scalar(tag, value, step)

    def hparams(self, params: dict[str, Any], metrics: dict[str, float], step: int) -> None:
        from torch.utils.tensorboard.summary import hparams

        # Written into the run's own event file (SummaryWriter.add_hparams would open a sub-run).
        writer: Any = self.writer.file_writer
        for summary in hparams(params, metrics):
            writer.add_summary(summary)
        for tag, value in metrics.items():
            self.writer.add_scalar(tag, value, step)

    def close(self) -> None:
        self.writer.close()


class _WandB(_Backend):
    def __init__(self, folder: Path, name: str, group: str, options: dict[str, Any]) -> None:
        import wandb

        folder.mkdir(parents=True, exist_ok=True)
        kwargs: dict[str, Any] = {"project": "tsfreq", "name": name, "group": group, "dir": str(folder),
                                  "reinit": "create_new", "settings": {"silent": True}, **options}
        self.run = wandb.init(**kwargs)

    def scalars(self, values: dict[str, float], step: int) -> None:
        self.run.log(values, step=step)

    def hparams(self, params: dict[str, Any], metrics: dict[str, float], step: int) -> None:
        self.run.config.update(params, allow_val_change=True)
        self.run.summary.update(metrics)

    def close(self) -> None:
        self.run.finish()


class _MLflow(_Backend):
    """Through ``MlflowClient`` (no global active run); metrics are sent in batches."""

    BATCH = 500

    def __init__(self, root: Path, name: str, options: dict[str, Any]) -> None:
        from mlflow.tracking import MlflowClient

        uri = options.get("tracking_uri") or (Path(root) / "mlruns").resolve().as_uri()
        if str(uri).startswith("file:"):  # MLflow 3 refuses its file store unless told that it is wanted
            os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
        experiment = str(options.get("experiment", "tsfreq"))
        self.client = MlflowClient(tracking_uri=str(uri))
        found = self.client.get_experiment_by_name(experiment)
        experiment_id = found.experiment_id if found is not None else self.client.create_experiment(experiment)
        self.run_id = self.client.create_run(experiment_id, run_name=name).info.run_id
        self.pending: list[Any] = []

    def scalars(self, values: dict[str, float], step: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        self.pending += [Metric(_mlflow_key(k), float(v), now, step) for k, v in values.items()]
        if len(self.pending) >= self.BATCH:
            self._flush()

    def _flush(self) -> None:
        while self.pending:
            self.client.log_batch(self.run_id, metrics=self.pending[:1000])
            self.pending = self.pending[1000:]

    def hparams(self, params: dict[str, Any], metrics: dict[str, float], step: int) -> None:
        from mlflow.entities import Param

        self._flush()
        items = [Param(_mlflow_key(k), str(v)[:6000]) for k, v in params.items()]
        for i in range(0, len(items), 100):
            self.client.log_batch(self.run_id, params=items[i : i + 100])
        self.scalars(metrics, step)
        self._flush()

    def close(self) -> None:
        self._flush()
        self.client.set_terminated(self.run_id)


def _mlflow_key(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-. /]", "_", key)


class RunLog:
    """One run's log: the loop reports updates and evaluations, the sweep the final hparams.

    ``begin()`` marks the start of training (the first update's data wait counts from
    there); ``update()`` is called once per optimizer update, after the optimizer step and
    before the scheduler's; ``evaluation()`` after each evaluation.
    """

    def __init__(self, backends: Iterable[_Backend] = (), every: int = 1, folder: Path | None = None,
                 params: dict[str, Any] | None = None) -> None:
        self.backends = list(backends)
        self.every = every
        self.folder = folder
        self.params = params or {}
        self._mark: float | None = None

    @property
    def active(self) -> bool:
        return bool(self.backends)

    def due(self, step: int) -> bool:
        return self.active and step % self.every == 0

    def begin(self) -> None:
        self._mark = time.perf_counter()

    def scalars(self, values: Mapping[str, float], step: int) -> None:
        if not self.backends:
            return
        clean = {k: float(v) for k, v in values.items() if v is not None}
        for backend in self.backends:
            backend.scalars(clean, step)

    def update(self, step: int, loss: float, terms: Mapping[str, float], optimizer: Any, grad_norm: Any,
               parameters: Iterable[Any], samples: int, compute_start: float) -> None:
        """Update ``step`` (1-based) is done: ``compute_start`` is when its forward began, after its batches came."""
        now = time.perf_counter()
        mark, self._mark = self._mark, now
        if not self.due(step):
            return
        values: dict[str, float] = {"train/loss": loss}
        values.update({f"train/loss_{name}": value for name, value in terms.items()})
        for i, group in enumerate(optimizer.param_groups):
            values[f"train/lr/{group.get('name', i)}"] = float(group["lr"])
        if grad_norm is None:
            grad_norm = _grad_norm(parameters)
        values["train/grad_norm"] = float(grad_norm)
        if mark is not None and now > mark:
            values["train/samples_per_s"] = samples / (now - mark)
            values["train/data_wait_share"] = max(0.0, compute_start - mark) / (now - mark)
        self.scalars(values, step)

    def evaluation(self, step: int, values: Mapping[str, float], prefix: str) -> None:
        """Scalars of one evaluation (``prefix`` ``val`` or ``holdout``); the wait after it is not data wait."""
        self.scalars({f"{prefix}/{k}": v for k, v in values.items() if _finite(v)}, step)
        self._mark = time.perf_counter()

    def finish(self, outcome: Any) -> None:
        """The run's config as hyperparameters, with its final metrics (a diverged run: its step and loss)."""
        if not self.backends:
            return
        metrics = {f"final/{k}": float(v) for k, v in getattr(outcome, "metrics", {}).items() if _finite(v)}
        for key in ("val_loss", "final_train_loss"):
            value: Any = getattr(outcome, key, None)
            if _finite(value):
                metrics[f"final/{key}"] = float(value)
        metrics["final/steps"] = float(getattr(outcome, "steps", 0))
        metrics["final/diverged"] = float(bool(getattr(outcome, "diverged", False)))
        step = int(getattr(outcome, "steps", 0))
        for backend in self.backends:
            backend.hparams(self.params, metrics, step)

    def close(self) -> None:
        backends, self.backends = self.backends, []
        for backend in backends:
            backend.close()


NULL = RunLog()
"""Writes nothing (logging off, or a rank other than 0)."""


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _grad_norm(parameters: Iterable[Any]) -> float:
    import torch

    grads = [p.grad for p in parameters if getattr(p, "grad", None) is not None]
    if not grads:
        return 0.0
    return float(torch.nn.utils.get_total_norm(grads))


def open_run(settings: LogSettings | None, *, dataset: str, model: str, hz: str, seed: int, schedule: str,
             run_id: str, record: Mapping[str, Any]) -> RunLog:
    """The log of one run over ``settings``' backends (:data:`NULL` when none); ``record`` becomes its hparams.

    ``settings.dir`` must be resolved (:func:`resolve_settings`).
    """
    if settings is None:
        return NULL
    chosen = settings.chosen()
    if not chosen:
        return NULL
    assert settings.dir is not None
    folder = run_folder(settings.dir, dataset, model, hz, seed, schedule)
    folder.mkdir(parents=True, exist_ok=True)
    label = f"{dataset}/{model}/{folder.name}"
    params = {"dataset": dataset, "model_label": model, "hz": hz, "seed": seed, "run_id": run_id,
              **_flat(record)}
    backends: list[_Backend] = []
    try:
        for backend in chosen:
            if backend == "tensorboard":
                backends.append(_TensorBoard(folder))
            elif backend == "wandb":
                backends.append(_WandB(folder, label, f"{dataset}/{model}", settings.wandb))
            else:
                backends.append(_MLflow(settings.dir, label, settings.mlflow))
    except BaseException:
        for opened in backends:
            opened.close()
        raise
    return RunLog(backends, settings.every, folder, params)


def logs_line(settings: LogSettings | None) -> str | None:
    """What ``tsfreq sweep`` prints about its logs (None: nothing to say)."""
    if settings is None:
        return None
    chosen = settings.chosen()
    if not chosen:
        if settings.backends is None:
            return ("training logs: off (TensorBoard is not installed: pip install 'tsfreq[logs]', "
                    "or set [logging] backends)")
        return None
    assert settings.dir is not None
    line = f"training logs ({', '.join(chosen)}): {settings.dir}"
    if "tensorboard" in chosen:
        line += f"\n  view them: tensorboard --logdir {settings.dir}"
    if "mlflow" in chosen and not settings.mlflow.get("tracking_uri"):
        line += f"\n  mlflow ui --backend-store-uri {(settings.dir / 'mlruns').resolve().as_uri()}"
    return line
