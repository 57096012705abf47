"""The racing search: a planted frequency response found in the expected rungs, drops only outside the
interval, resume after a kill mid-rung, extension into the full sweep, and warm starts that equal a cold run.

Most tests drive the search with a fake trainer: a runner that writes, for each plan, a results row
and a per-anchor file whose errors are a known function of (frequency, budget, seed), and that
skips plans whose row exists, as the sweep's executor does.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tsfreq.manifests.sampling import canonical_hz  # noqa: E402
from tsfreq.training.harness.config import ModelEntry, TrainProtocol, parse_config  # noqa: E402
from tsfreq.training.harness.evidence import WORSE  # noqa: E402
from tsfreq.training.harness.loop import RunPlan, run_length  # noqa: E402
from tsfreq.training.harness.results import (  # noqa: E402
    anchor_bytes,
    anchor_table,
    read_results,
    write_anchor_file,
    write_results,
)
from tsfreq.training.harness.search import SearchOptions, run_search  # noqa: E402

HZ = (2.0, 4.0, 6.0, 8.0, 10.0)
PLANTED = {2.0: 1.40, 4.0: 1.20, 6.0: 1.08, 8.0: 1.00, 10.0: 1.03}  # 8 Hz best, 10 Hz 3% worse
SCENES = [f"s{i // 10}" for i in range(200)]


class FakeData:
    def __init__(self, hz: float) -> None:
        self.train_rows = int(hz * 40)
        self.val_rows = len(SCENES)
        self.train_hash = f"train-{hz:g}"
        self.val_hash = "val"
        self.future_step_s, self.future_steps = 0.25, 20


class FakeTrainer:
    """Per-anchor error = base x planted(hz) x (1 + noise); the noise shrinks as a run gets more of its budget."""

    def __init__(self, response: dict[float, float], kill_after: int | None = None) -> None:
        self.response = response
        self.kill_after = kill_after
        self.ran: list[tuple[str, float, int]] = []
        self.base = np.random.default_rng(0).gamma(4.0, 0.3, len(SCENES))

    def __call__(self, plans: list[RunPlan], protocol: TrainProtocol, results: Path) -> Any:
        rows = read_results(results)
        have = {(r["schedule"], canonical_hz(r["hz"]), r["seed"]) for r in rows}
        for plan in plans:
            key = (plan.schedule, canonical_hz(plan.hz), plan.seed)
            if key in have:
                continue
            if self.kill_after is not None and len(self.ran) >= self.kill_after:
                raise KeyboardInterrupt("killed mid-rung")
            full = run_length(plan.data().train_rows, protocol, plan.epochs, plan.steps)
            steps = plan.stop_at or full
            fraction = steps / full
            rng = np.random.default_rng([int(plan.hz * 10), plan.seed, int(fraction * 1000)])
            noise = rng.normal(0.0, 0.3 * (1 - fraction) + 0.01, len(SCENES))
            errors = self.base * self.response[plan.hz] * (1 + noise)
            run_id = f"fake-{plan.schedule.replace('@', '-')}-{plan.hz:g}-{plan.seed}"
            ids = [f"pave/{s}/{i}" for i, s in enumerate(SCENES)]
            files = write_anchor_file(results, run_id, anchor_bytes(anchor_table(ids, {"ade_3s": errors})))
            rows.append({"run_id": run_id, "dataset": plan.dataset, "model": plan.model.display,
                         "model_name": plan.model.name, "contract": "e2edriver", "schedule": plan.schedule,
                         "hz": plan.hz, "hz_label": canonical_hz(plan.hz), "seed": plan.seed,
                         "ade_3s": float(errors.mean()), "steps": steps, "diverged": False, "val_hash": "val",
                         "pairs": "[]", "eval_counts": "{}", **files})
            write_results(results, rows)
            have.add(key)
            self.ran.append(key)
        return None


def _config(tmp_path: Path, hz: tuple[float, ...] = HZ, seeds: tuple[int, ...] = (0, 1, 2)) -> Any:
    return parse_config({"results": str(tmp_path / "results.parquet"), "hz": list(hz), "seeds": list(seeds),
                         "dataset": [{"name": "pave", "manifests": "m"}],
                         "model": [{"name": "e2edriver", "preset": "cpu"}],
                         "protocol": {"batch_size": 8, "epochs": 4}}, tmp_path)


def _plans(config: Any) -> list[RunPlan]:
    model = ModelEntry("e2edriver", "cpu")
    return [RunPlan("pave", model, hz, seed, "epochs", config.protocol.epochs, None, lambda hz=hz: FakeData(hz))
            for hz in config.hz for seed in config.seeds]


OPTIONS = SearchOptions(fractions=(0.25, 0.5, 1.0), seeds=(1, 2, 3), warm_start=False, resamples=1000)


def test_a_planted_frequency_response_is_found_in_the_expected_rungs(tmp_path: Path) -> None:
    config = _config(tmp_path)
    trainer = FakeTrainer(PLANTED)
    result = run_search(config, OPTIONS, runner=trainer, plans=_plans(config))
    (g,) = result.groups
    assert g.answer == 8.0 and g.answer_set == [8.0]
    # rung 0 (one seed, a quarter of each run) drops the clearly worse 2, 4 and 6 Hz; 10 Hz (3% worse) is
    # inside the interval at rung 0 and rung 1 (two seeds, half runs) and resolved only at the full rung
    assert g.rungs_run == 3 and g.stopped == "rung 2: one frequency left"
    dropped = {(d.rung, d.hz) for d in g.decisions if d.action == "dropped"}
    assert dropped == {(0, 2.0), (0, 4.0), (0, 6.0), (2, 10.0)}
    # exact update accounting: a quarter of every run, then half and whole runs of 8 and 10 Hz with 2 and 3 seeds
    full = {hz: run_length(FakeData(hz).train_rows, config.protocol, 4, None) for hz in HZ}
    want = (sum(math.ceil(0.25 * full[h]) for h in HZ) + 2 * sum(math.ceil(0.5 * full[h]) for h in (8.0, 10.0))
            + 3 * sum(full[h] for h in (8.0, 10.0)))
    assert g.updates == want and g.full_updates == 3 * sum(full.values())
    assert g.vs_highest is not None and g.vs_highest["verdict"] == "better"
    assert result.report_md is not None and "| pave | e2edriver@cpu | 8 Hz | 8 |" in result.report_md.read_text()
    assert len(trainer.ran) == 5 + 4 + 6


def test_a_frequency_is_dropped_only_when_its_whole_interval_is_worse(tmp_path: Path) -> None:
    flat = {hz: 1.0 for hz in HZ}
    for k, response in enumerate((PLANTED, flat, {**flat, 4.0: 1.01})):
        folder = tmp_path / str(k)
        folder.mkdir()
        config = _config(folder)
        (g,) = run_search(config, OPTIONS, runner=FakeTrainer(response), plans=_plans(config)).groups
        for d in g.decisions:
            if d.action == "dropped":
                assert d.verdict == WORSE and d.lo_pct is not None and d.lo_pct > 0
            elif d.lo_pct is not None:
                assert d.lo_pct <= 0 <= d.hi_pct or d.hi_pct < 0  # inside (or below) the interval: kept
        if response is flat:  # nothing to find: every frequency runs to the last rung, reported as a set
            assert g.rungs_run == 3 and g.answer_set == list(HZ)


def test_a_search_killed_mid_rung_resumes_without_rerunning_finished_runs(tmp_path: Path) -> None:
    config = _config(tmp_path)
    killed = FakeTrainer(PLANTED, kill_after=5 + 2)  # rung 0 done, rung 1 half done (2 of its 4 runs)
    with pytest.raises(KeyboardInterrupt):
        run_search(config, OPTIONS, runner=killed, plans=_plans(config))
    assert len(killed.ran) == 7
    again = FakeTrainer(PLANTED)
    result = run_search(config, OPTIONS, runner=again, plans=_plans(config))
    assert len(again.ran) == 2 + 6 and not set(again.ran) & set(killed.ran)  # rung 1's missing two, then rung 2
    reference = tmp_path / "ref"
    reference.mkdir()
    ref_config = _config(reference)
    uninterrupted = run_search(ref_config, OPTIONS, runner=FakeTrainer(PLANTED), plans=_plans(ref_config))
    assert result.groups[0].answer == uninterrupted.groups[0].answer
    assert result.groups[0].updates == uninterrupted.groups[0].updates
    assert [d.action for d in result.groups[0].decisions] == [d.action for d in uninterrupted.groups[0].decisions]


def test_extending_a_search_into_the_full_sweep_reuses_its_full_runs(tmp_path: Path) -> None:
    config = _config(tmp_path, seeds=(0, 1))
    trainer = FakeTrainer(PLANTED)
    options = SearchOptions(fractions=(0.5, 1.0), seeds=(1, 2), warm_start=False, resamples=1000)
    (g,) = run_search(config, options, runner=trainer, plans=_plans(config)).groups
    final = [k for k in trainer.ran if k[0] == "epochs"]  # the last rung is the sweep's own schedule
    assert final and all(k[1] in {canonical_hz(h) for h in g.answer_set} | {canonical_hz(d.hz) for d in g.decisions
                                                                            if d.rung == 1} for k in final)
    full = FakeTrainer(PLANTED)
    full(_plans(config), config.protocol, config.results)  # the full sweep on the same results file
    assert len(full.ran) == len(_plans(config)) - len(final) and not set(full.ran) & set(final)


def test_search_options_are_checked() -> None:
    from tsfreq.errors import OptionError

    with pytest.raises(OptionError, match="search: unknown keys nope"):
        SearchOptions.parse({"nope": 1})
    with pytest.raises(OptionError, match="one entry per rung"):
        SearchOptions.parse({"fractions": [0.5], "seeds": [1, 2]})
    with pytest.raises(OptionError, match="increasing"):
        SearchOptions.parse({"fractions": [0.5, 0.2], "seeds": [1, 2]})
    assert SearchOptions.parse({"fractions": [0.3, 1.0], "seeds": [1, 3]}).fractions == (0.3, 1.0)


# --------------------------------------------------------------------------- a real trainer: warm starts


def test_a_warm_started_run_equals_the_uninterrupted_run(pave_root: Path, tmp_path: Path) -> None:
    """Through the CLI and a [search] table: the promoted runs continue from their 40% checkpoints."""
    import json

    from test_harness import HistoryMLP, mse  # noqa: F401  (registers test-history-mlp)
    from typer.testing import CliRunner

    from tsfreq.cli import app
    from tsfreq.training.harness.sweep import run_sweep

    common = f"""hz = [2, 10]
seeds = [0]
threads = 1
[[dataset]]
name = "pave"
root = "{pave_root}"
manifests = "{tmp_path / 'manifests'}"
[[model]]
name = "test-history-mlp"
preset = "tiny"
[protocol]
lr = 1e-2
batch_size = 16
epochs = 3
lr_schedule = "cosine"
"""
    (tmp_path / "cold.toml").write_text(f'results = "{tmp_path / "cold.parquet"}"\n' + common)
    (tmp_path / "race.toml").write_text(f'results = "{tmp_path / "race.parquet"}"\n' + common
                                        + "[search]\nfractions = [0.4, 1.0]\nseeds = [1, 1]\nresamples = 200\n")
    threads = torch.get_num_threads()
    try:
        run_sweep(tmp_path / "cold.toml", show_progress=False)
        done = CliRunner().invoke(app, ["sweep", str(tmp_path / "race.toml"), "--json"])  # the table starts it
    finally:
        torch.set_num_threads(threads)
    assert done.exit_code == 0, done.output
    record = json.loads(done.stdout)
    (g,) = record["groups"]
    race = {(r["schedule"], r["hz"]): r for r in read_results(tmp_path / "race.parquet") if r["schedule"] != "baseline"}
    ref = {r["hz"]: r for r in read_results(tmp_path / "cold.parquet") if r["schedule"] == "epochs"}
    finals = [r for (s, _), r in race.items() if s == "epochs"]
    assert len(finals) == 2, race.keys()  # one val scene, one seed: rung 0 has no interval and drops nothing
    for row in finals:  # continued from the 40% checkpoint: the same updates, the same weights
        partial = race[("racing@0.4", row["hz"])]
        assert row["warm_start_step"] == partial["steps"] > 0
        assert row["steps"] == ref[row["hz"]]["steps"] and row["run_id"] == ref[row["hz"]]["run_id"]
        for m in ("ade_3s", "fde_3s", "val_loss", "final_train_loss"):
            assert row[m] == ref[row["hz"]][m], m
    assert g["warm_starts"] == len(finals)
    assert g["updates"] == sum(r["steps"] for r in race.values() if r["schedule"] == "racing@0.4") + sum(
        r["steps"] - r["warm_start_step"] for r in finals)
    assert not list((tmp_path / "checkpoints").rglob("*.pt"))  # removed once the search is decided
    # extending into the full sweep re-uses both full runs
    again = CliRunner().invoke(app, ["sweep", str(tmp_path / "race.toml"), "--search", "full", "--json"])
    assert again.exit_code == 0 and json.loads(again.stdout)["ran"] == []
    bad = CliRunner().invoke(app, ["sweep", str(tmp_path / "race.toml"), "--search", "nope"])
    assert bad.exit_code == 2 and "--search" in bad.output


def test_iteration_matched_racing_gives_every_frequency_the_same_updates_per_rung(tmp_path: Path) -> None:
    config = _config(tmp_path)
    trainer = FakeTrainer(PLANTED)
    options = replace(OPTIONS, protocol="iteration_matched")
    (g,) = run_search(config, options, runner=trainer, plans=_plans(config)).groups
    rows = [r for r in read_results(config.results)]
    reference = run_length(FakeData(10.0).train_rows, config.protocol, 4, None)
    for schedule, fraction in (("racing-im@0.25", 0.25), ("racing-im@0.5", 0.5)):
        steps = {r["steps"] for r in rows if r["schedule"] == schedule}
        assert steps == {math.ceil(fraction * reference)}, schedule
    assert {r["steps"] for r in rows if r["schedule"] == "racing-im@1"} <= {reference}
    assert g.answer == 8.0
