"""scripts/gpu_check.sh: without CUDA it says so and exits 0; its CPU dry run walks every step."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "gpu_check.sh"


def _run(*args: str) -> dict:
    env = {**os.environ, "PYTHON": sys.executable, "CUDA_VISIBLE_DEVICES": ""}
    done = subprocess.run([str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1, done.stdout  # one JSON line
    return json.loads(lines[0])


def test_without_cuda_the_check_says_so_and_exits_0() -> None:
    record = _run()
    assert record["cuda"] is False and record["checked"] is False and "no CUDA device" in record["message"]


def test_the_cpu_dry_run_walks_every_step_and_reports_every_number() -> None:
    record = _run("--dry-run")
    assert record["dry_run"] and record["ok"]
    assert [m["model"] for m in record["models"]] == ["e2edriver", "bev-e2edriver", "tiny-ssr", "autovla"]
    for m in record["models"]:
        assert m["updates"] == 2 and m["global_batch"] == m["per_device_batch"] * m["accumulate"] == 4
        assert m["updates_per_s"] > 0 and m["samples_per_s"] > 0 and 0 <= m["data_wait_share"] <= 1
        assert m["loss_start"] is not None and m["loss_end"] is not None and m["weights_moved_l1"] > 0
        assert m["deterministic"] is True
    assert {m["model"]: m["precision"] for m in record["models"]} == {
        "e2edriver": "bf16", "bev-e2edriver": "bf16", "tiny-ssr": "fp32", "autovla": "bf16"}
    assert record["determinism"]["bitwise_equal"] is True
    assert record["loader"]["workers_0_equal"] and record["loader"]["workers_2_equal"]
    assert record["ddp"] is None
