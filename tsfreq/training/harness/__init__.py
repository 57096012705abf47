"""The sweep harness: train, evaluate and sweep any registered model over manifests.

Modules, one concern each (the layer above :mod:`tsfreq.training.data`, below the
models, AutoVLA and the toy study, which register themselves here):

* :mod:`~tsfreq.training.harness.registry`: named models and their presets;
* :mod:`~tsfreq.training.harness.config`: the sweep config TOML and the training protocol;
* :mod:`~tsfreq.training.harness.loop`: one run (train for a fixed number of updates, evaluate)
  and the records of a run (``RunPlan``, ``RunData``, ``RunOutcome``);
* :mod:`~tsfreq.training.harness.distributed`: torchrun (DDP, global-batch shards);
* :mod:`~tsfreq.training.harness.evaluation` and :mod:`~tsfreq.training.harness.metrics`:
  ADE/FDE on the val anchors, the kinematic baselines;
* :mod:`~tsfreq.training.harness.results`: the results file and run identities;
* :mod:`~tsfreq.training.harness.sweep`: planning and executing a sweep over manifests;
* :mod:`~tsfreq.training.harness.iteration`: exact-step matching and the paired table;
* :mod:`~tsfreq.training.harness.report`: tables and figures from a results file.

The names below are resolved lazily, so importing one module (say the config, to check
a sweep file) does not import torch.
"""

from __future__ import annotations

from tsfreq.lazy import lazy_names

_EXPORTS = {
    "HORIZONS_S": "tsfreq.training.harness.config",
    "METRIC_COLUMNS": "tsfreq.training.harness.config",
    "SCHEDULE_EPOCHS": "tsfreq.training.harness.config",
    "DatasetEntry": "tsfreq.training.harness.config",
    "IterationMatched": "tsfreq.training.harness.config",
    "ModelEntry": "tsfreq.training.harness.config",
    "PairedRun": "tsfreq.training.harness.config",
    "ParamGroup": "tsfreq.training.harness.config",
    "SweepConfig": "tsfreq.training.harness.config",
    "TrainProtocol": "tsfreq.training.harness.config",
    "load_config": "tsfreq.training.harness.config",
    "parse_config": "tsfreq.training.harness.config",
    "BASELINES": "tsfreq.training.harness.evaluation",
    "evaluate": "tsfreq.training.harness.evaluation",
    "matched_schedule": "tsfreq.training.harness.iteration",
    "paired_table": "tsfreq.training.harness.iteration",
    "OPTIMIZERS": "tsfreq.training.harness.loop",
    "RunData": "tsfreq.training.harness.loop",
    "RunOutcome": "tsfreq.training.harness.loop",
    "build_optimizer": "tsfreq.training.harness.loop",
    "deterministic_mode": "tsfreq.training.harness.loop",
    "resolve_device": "tsfreq.training.harness.loop",
    "seed_everything": "tsfreq.training.harness.loop",
    "train_and_evaluate": "tsfreq.training.harness.loop",
    "RESULTS": "tsfreq.training.harness.results",
    "config_record": "tsfreq.training.harness.results",
    "read_results": "tsfreq.training.harness.results",
    "run_identity": "tsfreq.training.harness.results",
    "write_results": "tsfreq.training.harness.results",
    "ManifestRunData": "tsfreq.training.harness.sweep",
    "RunPlan": "tsfreq.training.harness.loop",
    "SweepSummary": "tsfreq.training.harness.sweep",
    "ensure_manifests": "tsfreq.training.harness.sweep",
    "execute": "tsfreq.training.harness.sweep",
    "plan_sweep": "tsfreq.training.harness.sweep",
    "run_sweep": "tsfreq.training.harness.sweep",
    "val_partition": "tsfreq.training.harness.sweep",
    "with_protocol": "tsfreq.training.harness.sweep",
}

__all__ = sorted(_EXPORTS)

__getattr__ = lazy_names(__name__, _EXPORTS)
