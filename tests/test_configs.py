"""Every shipped sweep config parses and names registered models with known presets."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("torch")

from tsfreq.training.harness import load_config, registry

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_shipped_config_parses(path: Path) -> None:
    config = load_config(path)
    for model in config.models:
        spec = registry.get(model.name)
        assert model.preset is None or model.preset in spec.presets
