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


ALL_CONTRACTS = ("e2edriver", "bev-e2edriver", "tiny-ssr", "autovla")


@pytest.fixture(scope="session")
def build_factory(pave_root: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """Memoised builds for the whole session: ``build_factory("pave", [10.0])`` -> OUT.

    Each distinct (dataset, hz, options) is built once and shared by every test that asks
    for it, so modules stop rebuilding the same manifests. The OUT is read-only for tests:
    copy it (``shutil.copytree``) before changing anything in it. ``models`` defaults to
    all four contracts, so the usual requests coincide.
    """
    from tsfreq.manifests.builder import BuildOptions, build_manifests

    built: dict[tuple[object, ...], Path] = {}

    def build(dataset: str = "pave", hz: list[float] | tuple[float, ...] = (10.0,), **options: object) -> Path:
        options.setdefault("models", list(ALL_CONTRACTS))
        if dataset == "pave":
            options.setdefault("root", pave_root)
        key = (dataset, tuple(float(h) for h in hz),
               tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in options.items())))
        if key not in built:
            out = tmp_path_factory.mktemp(f"{dataset}-build")
            build_manifests(BuildOptions(dataset, [float(h) for h in hz], out, **options))  # type: ignore[arg-type]
            built[key] = out
        return built[key]

    return build


@pytest.fixture(scope="session")
def pave_build(pave_root: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """The study's PAVE sweep (2..20 Hz in steps of 2) for all four contracts."""
    from tsfreq.manifests.builder import BuildOptions, build_manifests, parse_hz

    out = tmp_path_factory.mktemp("pave-manifests")
    return build_manifests(BuildOptions("pave", parse_hz("2,4,...,20"), out, root=pave_root))


# --------------------------------------------------------------------------- lanes and markers
# Plain `pytest` is the fast lane (pyproject addopts deselect slow, ray, distributed and e2e
# tests); scripts/test.sh passes -m "" and runs everything. Markers are set here, by need and
# by measured cost, so no test file has to remember them.

DURATIONS = Path(__file__).with_name("durations.json")
SLOW_S = 1.0
"""A test whose recorded duration (tests/durations.json, refreshed by
scripts/test_durations.py from a full run's JUnit XML) is at least this is marked ``slow``."""

NEEDS_BY_FILE: dict[str, tuple[str, ...]] = {
    "test_executor_ray.py": ("ray", "slow"),
    "test_sweep_ray.py": ("ray", "slow"),
    "test_distributed.py": ("distributed", "slow"),
    "test_autovla.py": ("vla",),
    "test_readme.py": ("e2e", "subprocess", "slow"),
    "test_entry_point.py": ("subprocess",),
    "test_layers_adapter.py": ("subprocess",),
}
"""Markers by need, per test file (a file whose every test needs the same thing)."""

_SPAWNS = ("subprocess.", "sys.executable", "Popen(", "torchrun")


def pytest_configure(config: pytest.Config) -> None:
    import os

    from hypothesis import settings

    markexpr = (config.getoption("markexpr", default="") or "").strip()
    if "TSFREQ_TEST_LANE" not in os.environ:
        os.environ["TSFREQ_TEST_LANE"] = "full" if not markexpr else "quick"
    settings.register_profile("full", deadline=None)
    settings.register_profile("quick", max_examples=10, deadline=None)
    settings.load_profile(os.environ["TSFREQ_TEST_LANE"])


def _junit_key(nodeid: str) -> str:
    """A node id in JUnit XML's form (``classname::name``), the key of tests/durations.json."""
    parts = nodeid.split("::")
    module = parts[0].removesuffix(".py").replace("/", ".")
    return ".".join([module, *parts[1:-1]]) + "::" + parts[-1]


def _spawns_a_process(item: pytest.Item) -> bool:
    import inspect

    function = getattr(item, "function", None)
    if function is None:
        return False
    try:
        source = inspect.getsource(function)
    except (OSError, TypeError):
        return False
    return any(token in source for token in _SPAWNS)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    import json

    durations: dict[str, float] = json.loads(DURATIONS.read_text()) if DURATIONS.is_file() else {}
    for item in items:
        for name in NEEDS_BY_FILE.get(item.path.name, ()):
            item.add_marker(name)
        if _spawns_a_process(item):
            item.add_marker("subprocess")
        if durations.get(_junit_key(item.nodeid), 0.0) >= SLOW_S:
            item.add_marker("slow")
