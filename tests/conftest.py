"""Shared fixtures: the bundled PAVE sample, generated once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("tsfreq-cache")


@pytest.fixture(autouse=True)
def _isolated_cache(cache_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TSFREQ_CACHE_DIR", str(cache_dir))


@pytest.fixture(scope="session")
def pave_root(cache_dir: Path) -> Path:
    import os

    os.environ["TSFREQ_CACHE_DIR"] = str(cache_dir)
    from tsfreq.sample_data import bundled_root

    return bundled_root("pave")


@pytest.fixture(scope="session")
def pave_build(pave_root: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """The study's PAVE sweep (2..20 Hz in steps of 2) for all four contracts."""
    from tsfreq.manifests.builder import BuildOptions, build_manifests, parse_hz

    out = tmp_path_factory.mktemp("pave-manifests")
    return build_manifests(BuildOptions("pave", parse_hz("2,4,...,20"), out, root=pave_root))
