"""The results file: one row per finished run (and per baseline on each val set), written atomically.

Owns: :data:`RESULTS` (the schema), :func:`read_results`, :func:`write_results`,
:func:`config_record`, :func:`run_identity`, :func:`result_row`, :func:`baseline_rows`
and :func:`row_key`.

Resumption: a run is identified by ``run_id``, a hash of what determines its result
(dataset, model, frequency, seed, the train and val manifests' content hashes and the
config hash). A row with the same :func:`row_key` but another ``run_id`` (the manifest
or the config changed) is replaced when the run is redone. Baseline rows have
``schedule = "baseline"`` and ``model_name = "baseline"``; a diverged run has
``diverged = true``, null metrics and the reason in ``diverged_reason``.

Per-anchor errors: every evaluated run (and every baseline) also writes its val errors
anchor by anchor (:data:`ANCHORS`: the manifest's ``sample_id``, its scene, ADE/FDE at each
horizon and min-over-modes) to ``anchors/<results stem>/<run_id>.parquet`` beside the results file, before
its row; the row records the relative path (``anchors_path``) and the file's sha256
(``anchors_sha256``), and :func:`tsfreq.training.harness.evidence.read_anchor_file` checks that
hash when a report reads it. A row written before per-anchor
files existed has both null.
"""

from __future__ import annotations

import hashlib
import json
import math
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq
import torch

from tsfreq import __version__
from tsfreq.errors import InputError
from tsfreq.io import canonical_json, file_lock, write_parquet
from tsfreq.manifests.sampling import canonical_hz
from tsfreq.storage import exists as storage_exists
from tsfreq.storage import is_url, local_file_for, read_bytes, url_join
from tsfreq.storage import write_bytes as storage_write_bytes
from tsfreq.training.harness.config import HORIZONS_S, METRIC_COLUMNS, TrainProtocol
from tsfreq.training.harness.evidence import ANCHORS, anchor_rel, scene_of

if TYPE_CHECKING:
    from tsfreq.training.harness.loop import RunData, RunOutcome, RunPlan

SCHEDULE_BASELINE = "baseline"

RESULTS = pa.schema(
    [
        pa.field("run_id", pa.string()),
        pa.field("dataset", pa.string()),
        pa.field("model", pa.string()),  # the config's label (a baseline's name for baseline rows)
        pa.field("model_name", pa.string()),  # the registry name ("baseline" for baseline rows)
        pa.field("preset", pa.string()),
        pa.field("contract", pa.string()),
        pa.field("schedule", pa.string()),  # "epochs", "epochs@<E>", "iteration_matched@<ref>Hz" or "baseline"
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
        pa.field("diverged", pa.bool_()),
        pa.field("diverged_reason", pa.string()),
        pa.field("eval_counts", pa.string()),  # JSON object of the model's summed counts ("{}" if none)
        pa.field("pairs", pa.string()),  # JSON list of the iteration-matched pair labels the run belongs to
        pa.field("best_step", pa.int64()),  # early stopping: the update whose weights were evaluated
        pa.field("holdout_loss", pa.float64()),
        pa.field("train_dropped", pa.int64()),  # anchors Valid_m dropped from the train partition
        pa.field("train_keyframe_fraction", pa.float64()),  # nuScenes: share of train anchors on keyframes
        pa.field("val_hz", pa.float64()),
        pa.field("anchors_path", pa.string()),  # per-anchor val errors, relative to the results file's folder
        pa.field("anchors_sha256", pa.string()),
        pa.field("warm_start_step", pa.int64()),  # racing: continued from a checkpoint taken at this update
        pa.field("per_device_batch", pa.int64()),  # TrainProtocol.batch_plan: samples per device per forward
        pa.field("world_size", pa.int64()),  # devices the run trained on
        pa.field("accumulate", pa.int64()),  # micro-batches per update on those devices
        pa.field("global_batch", pa.int64()),  # samples per optimizer update (the paper's global batch)
        pa.field("split", pa.string()),  # how train/val were assigned (the build's split record), where known
    ]
)
"""One row per finished run (``min_*`` columns are null for models without modes)."""


REQUIRED_COLUMNS = ("dataset", "model", "schedule", "hz", "seed", "run_id")
"""Columns without which a file is not a results file (row_key and the run identity need them)."""


def _table(source: Any, path: Path | str) -> pa.Table:
    """A results table read from ``source``, or a named InputError (truncated, not Parquet, foreign)."""
    try:
        table = pq.read_table(source)
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{path}: not a readable results file ({exc}); move it away or pass another "
                         "--results") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
    if missing:
        raise InputError(f"{path}: not a tsfreq results file (no column(s) {missing}); move it away or pass "
                         "another --results")
    return table


def read_results(path: Path) -> list[dict[str, Any]]:
    """The rows of a results file (empty if it does not exist); a broken or foreign file is an InputError."""
    if is_url(path):  # a results file in object storage (tsfreq.storage)
        if not storage_exists(path):
            return []
        remote: list[dict[str, Any]] = _table(pa.BufferReader(read_bytes(path)), path).to_pylist()
        return remote
    path = Path(path)
    if not path.is_file():
        return []
    rows: list[dict[str, Any]] = _table(path, path).to_pylist()
    return rows


def row_key(row: dict[str, Any]) -> tuple[Any, ...]:
    """What a row stands for: a redone run with this key replaces the old row."""
    return (row["dataset"], row["model"], row.get("contract"), row["schedule"], canonical_hz(float(row["hz"])),
            int(row["seed"]))


def write_results(path: Path, rows: list[dict[str, Any]]) -> None:
    """Merge ``rows`` into the results file, atomically, with the :data:`RESULTS` schema, sorted for a stable file.

    A local file is read again and rewritten under an exclusive lock (:func:`tsfreq.io.file_lock`),
    so two sweeps writing one file at once never lose a run: rows of ``rows`` replace the rows
    on disk with the same :func:`row_key`, every other row on disk is kept. (A file in object
    storage has no lock: there the last writer wins.)
    """
    def merged(on_disk: list[dict[str, Any]]) -> pa.Table:
        by_key = {row_key(r): r for r in on_disk}
        by_key.update((row_key(r), r) for r in rows)
        ordered = sorted(by_key.values(), key=lambda r: (r["dataset"], r["model"], str(r.get("contract")),
                                                          r["schedule"], r["hz"], r["seed"]))
        return pa.Table.from_pylist([{f.name: r.get(f.name) for f in RESULTS} for r in ordered], schema=RESULTS)

    if is_url(path):
        with local_file_for(path) as target:  # written locally, then uploaded in one PUT (old or new, never part)
            write_parquet(Path(target), merged(read_results(path)))
        return
    with file_lock(Path(path)):
        write_parquet(Path(path), merged(read_results(Path(path))))


def anchor_table(ids: list[str], columns: dict[str, Any]) -> pa.Table:
    """The :data:`ANCHORS` table of one evaluation (``ids`` and per-sample error arrays, NaN: not counted)."""
    import numpy as np

    data: dict[str, Any] = {"anchor": ids, "scene": [scene_of(i) for i in ids]}
    for c in METRIC_COLUMNS:
        values = columns.get(c)
        if values is None or len(values) != len(ids):
            data[c] = pa.nulls(len(ids), pa.float64())
        else:
            array = np.asarray(values, dtype=np.float64)
            data[c] = pa.array(array, mask=np.isnan(array))
    return pa.table(data, schema=ANCHORS)


def anchor_bytes(table: pa.Table) -> bytes:
    """``table`` as Parquet bytes (deterministic: no timestamps or writer-dependent metadata)."""
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd", write_statistics=False)
    return bytes(sink.getvalue().to_pybytes())


def write_anchor_file(results: Path, run_id: str, data: bytes) -> dict[str, str]:
    """Write one run's per-anchor bytes beside ``results``; the row columns that point to them."""
    rel = anchor_rel(str(results), run_id)
    if is_url(results):
        base = str(results).rstrip("/").rsplit("/", 1)[0]
        storage_write_bytes(url_join(base, *rel.split("/")), data)
    else:
        from tsfreq.io import atomic_write_bytes

        target = Path(results).parent / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(target, data)
    return {"anchors_path": rel, "anchors_sha256": hashlib.sha256(data).hexdigest()}


def config_record(plan: RunPlan, protocol: TrainProtocol, device: torch.device) -> dict[str, Any]:
    """Everything besides the data that decides a run's result (its hash is the config hash)."""
    record = {
        "model": plan.model.name,
        "params": plan.model.resolved_params(),
        "protocol": protocol.as_record(),
        "schedule": {"name": plan.schedule, "epochs": plan.epochs, "steps": plan.steps,
                     **({"stop_at": plan.stop_at} if getattr(plan, "stop_at", None) is not None else {})},
        "device": device.type,
        "horizons_s": list(HORIZONS_S),
    }
    if plan.model.contract is not None:
        record["contract"] = plan.model.contract
    return record


def sha256(value: Any) -> str:
    return hashlib.sha256(canonical_json(value)).hexdigest()


def run_identity(plan: RunPlan, train_hash: str, val_hash: str, config_hash: str) -> str:
    return sha256({
        "dataset": plan.dataset, "model": plan.model.display, "hz": canonical_hz(plan.hz), "seed": plan.seed,
        "train_hash": train_hash, "val_hash": val_hash, "config_hash": config_hash,
    })[:20]


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _data_columns(data: RunData) -> dict[str, Any]:
    return {"train_dropped": getattr(data, "train_dropped", None),
            "train_keyframe_fraction": getattr(data, "train_keyframe_fraction", None),
            "val_hz": getattr(data, "val_hz", None), "split": getattr(data, "split", None)}


def result_row(plan: RunPlan, contract: str, data: RunData, outcome: RunOutcome, run_id: str, config_hash: str,
               record: dict[str, Any], device: torch.device, wall_s: float) -> dict[str, Any]:
    row: dict[str, Any] = {
        "run_id": run_id, "dataset": plan.dataset, "model": plan.model.display, "model_name": plan.model.name,
        "preset": plan.model.preset, "contract": contract, "schedule": plan.schedule, "hz": float(plan.hz),
        "hz_label": canonical_hz(plan.hz), "seed": plan.seed,
        **{c: None for c in METRIC_COLUMNS},
        "val_loss": None if math.isnan(outcome.val_loss) else outcome.val_loss,
        "final_train_loss": outcome.final_train_loss if math.isfinite(outcome.final_train_loss) else None,
        "epochs": outcome.epochs,
        "steps": outcome.steps, "samples_seen": outcome.samples_seen, "train_rows": data.train_rows,
        "val_rows": data.val_rows, "val_samples": outcome.val_samples, "params": outcome.params, "wall_s": wall_s,
        "train_s": outcome.train_s, "compute_s": outcome.compute_s, "eval_s": outcome.eval_s,
        "train_hash": data.train_hash, "val_hash": data.val_hash, "config_hash": config_hash,
        "config": canonical_json(record).decode(), "device": str(device), "deterministic": outcome.deterministic,
        "determinism_notes": "; ".join(outcome.notes), "torch_version": torch.__version__,
        "tsfreq_version": __version__, "finished_at": _now(),
        "diverged": outcome.diverged, "diverged_reason": outcome.diverged_reason or None,
        "eval_counts": json.dumps(dict(sorted(outcome.eval_counts.items()))),
        "pairs": json.dumps(list(plan.pairs)), "best_step": outcome.best_step, "holdout_loss": outcome.holdout_loss,
        "warm_start_step": outcome.resumed_step if getattr(plan, "resume", None) else None,
        **_data_columns(data), **outcome.batch,
    }
    for key, value in outcome.metrics.items():
        if key in row:
            row[key] = None if math.isnan(value) else value
    return row


def baseline_run_id(dataset: str, contract: str, val_hash: str, name: str) -> str:
    return sha256({"baseline": name, "dataset": dataset, "contract": contract, "val_hash": val_hash})[:20]


def baseline_rows(dataset: str, contract: str, data: RunData, metrics: dict[str, dict[str, float]],
                  anchors: dict[str, dict[str, str]] | None = None) -> list[dict[str, Any]]:
    """One results row per baseline on ``data``'s val set (hz: the val frequency where known, else 0).

    ``anchors``: baseline name -> its per-anchor columns (:func:`write_anchor_file`).
    """
    val_hz = getattr(data, "val_hz", None)
    hz = float(val_hz) if val_hz else 0.0
    rows = []
    for name, values in metrics.items():
        row: dict[str, Any] = {
            "run_id": baseline_run_id(dataset, contract, data.val_hash, name), "dataset": dataset, "model": name,
            "model_name": "baseline", "preset": None, "contract": contract, "schedule": SCHEDULE_BASELINE,
            "hz": hz, "hz_label": canonical_hz(hz), "seed": 0, "val_rows": data.val_rows, "val_hash": data.val_hash,
            "params": 0, "steps": 0, "diverged": False, "eval_counts": "{}", "pairs": "[]",
            "torch_version": torch.__version__, "tsfreq_version": __version__, "finished_at": _now(),
            "val_hz": val_hz, "split": getattr(data, "split", None), **(anchors or {}).get(name, {}),
        }
        for key, value in values.items():
            row[key] = None if math.isnan(value) else value
        rows.append(row)
    return rows
