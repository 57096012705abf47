"""Valid_m checks exactly the trajectory and ego fields a contract consumes.

Real WOD-E2E shards ship future positions only (pos_x/pos_y/pos_z, no velocities or
accelerations); every default contract reads future positions (and heading) only, so
such shards must keep their anchors, and the absent values must be nulls, not zeros.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.manifests.contracts import load_contracts
from tsfreq.sample_data.waymo import generate


@pytest.fixture(scope="module")
def positions_only(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate(tmp_path_factory.mktemp("wod"), sequences=2, seconds=12.0, future_states="positions")


def test_default_contracts_declare_what_their_models_read() -> None:
    contracts = load_contracts()
    assert contracts["e2edriver"].future_fields == ("x", "y")
    assert contracts["e2edriver"].history_fields == ("x", "y", "vx", "vy", "ax", "ay")
    assert contracts["autovla"].future_fields == ("x", "y", "heading")
    assert contracts["autovla"].ego_fields == ("speed", "ax")
    assert contracts["tiny-ssr"].history_fields == ()


def test_positions_only_futures_keep_their_anchors(positions_only: Path, tmp_path: Path) -> None:
    report = build_manifests(BuildOptions("waymo", [10.0], tmp_path / "m", root=positions_only))
    assert len(report.partitions) == 8 and not report.warnings
    for part in report.partitions:
        assert part.rows > 0, part
        assert "nonfinite_state" not in part.dropped_by_reason, part
    table = pq.read_table(tmp_path / "m" / "dataset=waymo/model=e2edriver/split=train/hz=10/manifest.parquet")
    future = pc.list_flatten(table["future"])
    assert pc.all(pc.is_null(pc.struct_field(future, "vx"))).as_py()  # not shipped: null, never a made-up 0
    assert pc.all(pc.is_valid(pc.struct_field(future, "x"))).as_py()
    history = pc.list_flatten(table["history"])
    assert pc.all(pc.is_valid(pc.struct_field(history, "vx"))).as_py()  # past states do carry velocities


def test_a_contract_that_reads_future_velocities_drops_them_and_warns(positions_only: Path, tmp_path: Path) -> None:
    contracts = tmp_path / "c.toml"
    contracts.write_text('[vel]\nextends = "e2edriver"\nfuture_fields = ["x", "y", "vx"]\n')
    report = build_manifests(BuildOptions("waymo", [10.0], tmp_path / "m", root=positions_only, models=["vel"],
                                          contracts_file=contracts))
    assert all(p.rows == 0 for p in report.partitions)
    assert any("kept no anchor" in w and "nonfinite_state=" in w for w in report.warnings)
    dropped = pq.read_table(tmp_path / "m" / "dataset=waymo/model=vel/split=train/hz=10/_dropped.parquet")
    details = set(dropped.filter(pc.equal(dropped["reason"], "nonfinite_state"))["detail"].to_pylist())
    assert details == {"NaN or infinite future vx"}


def test_the_full_states_fixture_is_the_default(tmp_path: Path) -> None:
    a, b = generate(tmp_path / "a", sequences=1, seconds=6.0), generate(tmp_path / "b", sequences=1, seconds=6.0,
                                                                         future_states="full")
    assert [p.read_bytes() for p in sorted(a.iterdir())] == [p.read_bytes() for p in sorted(b.iterdir())]
    c = generate(tmp_path / "c", sequences=1, seconds=6.0, future_states="positions")
    assert sum(p.stat().st_size for p in c.iterdir()) < sum(p.stat().st_size for p in a.iterdir())
