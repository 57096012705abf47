"""The committed release cards of the bundled samples still describe what we build."""

from __future__ import annotations

import json
import os
import subprocess
import sys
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


def test_cards_rebuild_from_samples_generated_into_a_fresh_cache(tmp_path: Path) -> None:
    """As CI (or a new user) runs it: a fresh interpreter, no sample cache, never the user's cache."""
    home = tmp_path / "home"
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if not k.startswith("TSFREQ_")}
    env.update(HOME=str(home), TSFREQ_CACHE_DIR=str(cache))
    code = (
        "import json, sys\n"
        "from tsfreq.manifests.golden import build_card\n"
        "print(json.dumps({d: build_card(d) for d in sys.argv[1:]}))\n"
    )
    datasets = available_datasets()
    done = subprocess.run([sys.executable, "-c", code, *datasets], env=env, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr[-4000:]
    for dataset in datasets:  # generated here, by this run
        assert list((cache / "samples").glob(f"{dataset}-v*/.complete")), f"{dataset}: no sample generated in {cache}"
    assert not (home / ".cache").exists()
    rebuilt = json.loads(done.stdout)
    diffs = [line for d in datasets for line in compare_card(json.loads(card_path(CARDS, d).read_text()), rebuilt[d])]
    assert not diffs, "\n".join(diffs)
