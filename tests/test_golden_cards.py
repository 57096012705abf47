"""The committed release cards of the bundled samples still describe what we build."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tsfreq.manifests.golden import available_datasets, build_card, card_path, compare_card

CARDS = Path(__file__).resolve().parents[1] / "manifests"


@pytest.mark.parametrize("dataset", available_datasets())
def test_bundled_sample_matches_its_committed_card(dataset: str) -> None:
    path = card_path(CARDS, dataset)
    if not path.is_file():
        pytest.fail(f"no committed card for {dataset}: run `tsfreq golden --dataset {dataset}` and commit {path}")
    diffs = compare_card(json.loads(path.read_text()), build_card(dataset))
    assert not diffs, "\n".join(diffs) + "\nIf the change is intended, regenerate with `tsfreq golden` and say why."
