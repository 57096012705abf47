"""The sweep harness's public names in one place (the code lives in the modules below).

Owns: nothing but this index, kept so that ``from tsfreq.training.harness import ...``
keeps working. By concern:

* :mod:`tsfreq.training.config`: the sweep config TOML and the training protocol;
* :mod:`tsfreq.training.loop`: one run (train for a fixed number of updates, evaluate);
* :mod:`tsfreq.training.evaluation`: ADE/FDE on the val anchors, the kinematic baselines;
* :mod:`tsfreq.training.results`: the results file and run identities;
* :mod:`tsfreq.training.sweep`: planning and executing a sweep over manifests;
* :mod:`tsfreq.training.iteration`: exact-step matching and the paired iteration-matched table.
"""

from __future__ import annotations

from tsfreq.training.config import (
    HORIZONS_S,
    METRIC_COLUMNS,
    SCHEDULE_EPOCHS,
    DatasetEntry,
    IterationMatched,
    ModelEntry,
    PairedRun,
    ParamGroup,
    SweepConfig,
    TrainProtocol,
    load_config,
    parse_config,
)
from tsfreq.training.evaluation import BASELINES, evaluate
from tsfreq.training.iteration import matched_schedule, paired_table
from tsfreq.training.loop import (
    OPTIMIZERS,
    RunData,
    RunOutcome,
    build_optimizer,
    deterministic_mode,
    resolve_device,
    seed_everything,
    train_and_evaluate,
)
from tsfreq.training.results import RESULTS, config_record, read_results, run_identity, write_results
from tsfreq.training.sweep import (
    ManifestRunData,
    RunPlan,
    SweepSummary,
    ensure_manifests,
    execute,
    plan_sweep,
    run_sweep,
    val_partition,
    with_protocol,
)

__all__ = [
    "BASELINES", "HORIZONS_S", "METRIC_COLUMNS", "OPTIMIZERS", "RESULTS", "SCHEDULE_EPOCHS", "DatasetEntry",
    "IterationMatched", "ManifestRunData", "ModelEntry", "PairedRun", "ParamGroup", "RunData", "RunOutcome",
    "RunPlan", "SweepConfig", "SweepSummary", "TrainProtocol", "build_optimizer", "config_record",
    "deterministic_mode", "ensure_manifests", "evaluate", "execute", "load_config", "matched_schedule",
    "paired_table", "parse_config", "plan_sweep", "read_results", "resolve_device", "run_identity", "run_sweep",
    "seed_everything", "train_and_evaluate", "val_partition", "with_protocol", "write_results",
]
