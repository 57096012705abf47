"""Golden release cards: the committed counts and content hashes of the bundled samples.

``tsfreq golden`` rebuilds every bundled sample with its dataset's default sweep and all
contracts, and writes ``manifests/<dataset>.card.json``. The test suite runs the same
build and fails when any content hash differs from the committed card, so a change that
alters what a manifest means cannot land unnoticed: either it is a bug, or the card is
regenerated in the same commit with a reason.
"""

from __future__ import annotations

import importlib.util
import json
import tempfile
from pathlib import Path
from typing import Any

from tsfreq.adapters import ADAPTERS, dataset_info
from tsfreq.io import atomic_write_json
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.manifests.sampling import canonical_hz
from tsfreq.sample_data import GENERATORS


def available_datasets() -> list[str]:
    """Datasets whose reader and sample generator are both installed."""
    return [
        d
        for d in sorted(ADAPTERS)
        if d in GENERATORS
        and importlib.util.find_spec(f"tsfreq.adapters.{d}") is not None
    ]


def build_card(dataset: str) -> dict[str, Any]:
    info = dataset_info(dataset)
    with tempfile.TemporaryDirectory(prefix="tsfreq-golden-") as scratch:
        report = build_manifests(BuildOptions(dataset=dataset, hz=list(info.default_sweep_hz), out=Path(scratch)))
    return {
        "dataset": dataset,
        "hz": [canonical_hz(h) for h in info.default_sweep_hz],
        "command": f"tsfreq golden --dataset {dataset}",
        "partitions": {
            p.path: {"rows": p.rows, "dropped_rows": p.dropped_rows, "content_hash": p.content_hash}
            for p in report.partitions
        },
    }


def card_path(folder: Path, dataset: str) -> Path:
    return folder / f"{dataset}.card.json"


def write_cards(folder: Path, datasets: list[str] | None = None) -> list[str]:
    lines = []
    for dataset in datasets or available_datasets():
        card = build_card(dataset)
        atomic_write_json(card_path(folder, dataset), card)
        lines.append(f"wrote {card_path(folder, dataset)} ({len(card['partitions'])} partitions)")
    return lines


def compare_card(committed: dict[str, Any], rebuilt: dict[str, Any]) -> list[str]:
    """Differences between two cards, one line each (empty when equal)."""
    diffs = []
    old, new = committed["partitions"], rebuilt["partitions"]
    for path in sorted(set(old) | set(new)):
        if path not in new:
            diffs.append(f"DIFF {path}: in the committed card, not rebuilt")
        elif path not in old:
            diffs.append(f"DIFF {path}: rebuilt, not in the committed card")
        elif old[path] != new[path]:
            diffs.append(f"DIFF {path}: committed {old[path]} rebuilt {new[path]}")
    return diffs


def check_cards(folder: Path, datasets: list[str] | None = None) -> list[str]:
    lines = []
    for dataset in datasets or available_datasets():
        path = card_path(folder, dataset)
        if not path.is_file():
            lines.append(f"DIFF {dataset}: no committed card at {path}")
            continue
        diffs = compare_card(json.loads(path.read_text()), build_card(dataset))
        lines.extend(diffs or [f"ok {dataset}: {path} matches"])
    return lines
