"""Automatic reuse: a build without --timeline reads the timeline already in OUT when it is current.

Current means: same dataset, schema and tsfreq version, same index options (and split-file
sha256), timeline files unchanged since indexing, and the cheap input fingerprint of the
root equal to the recorded one. Otherwise the build indexes the inputs and says why.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import tsfreq.manifests.builder as builder
from tsfreq.errors import OptionError
from tsfreq.manifests.builder import BuildOptions, build_manifests, fingerprint_changes
from tsfreq.sample_data import bundled_root


def files_of(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


class IndexCounter:
    """Counts calls of the builder's ``index_dataset`` (the raw-input path)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls = 0
        real = builder.index_dataset

        def counting(*args: object, **kwargs: object) -> object:
            self.calls += 1
            return real(*args, **kwargs)  # type: ignore[arg-type]

        monkeypatch.setattr(builder, "index_dataset", counting)


def copy_root(dataset: str, tmp_path: Path) -> Path:
    root = tmp_path / "data"
    shutil.copytree(bundled_root(dataset), root)
    return root


@pytest.mark.parametrize("dataset, hz", [("pave", [2.0, 10.0]), ("nuscenes", [2.0, 4.0]), ("waymo", [2.0, 10.0])])
def test_a_second_build_reuses_the_timeline_and_is_byte_identical(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, dataset: str, hz: list[float]) -> None:
    root = copy_root(dataset, tmp_path)
    out = tmp_path / "m"
    counter = IndexCounter(monkeypatch)
    first = build_manifests(BuildOptions(dataset, hz, out, root=root))
    assert counter.calls == 1 and not any("re-indexing" in n or "reusing" in n for n in first.notes)
    before = files_of(out)
    second = build_manifests(BuildOptions(dataset, hz, out, root=root))
    assert counter.calls == 1, "the second build indexed the inputs again"
    assert any(n.startswith(f"reusing timeline/dataset={dataset}") for n in second.notes), second.notes
    assert files_of(out) == before  # every file, release.json and the timeline included
    assert second.frames == first.frames and second.skipped == first.skipped
    forced = build_manifests(BuildOptions(dataset, hz, out, root=root, reindex=True))
    assert counter.calls == 2 and "re-indexing: --reindex" in forced.notes
    assert files_of(out) == before


def test_a_changed_pave_input_is_named_and_reindexed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = copy_root("pave", tmp_path)
    out = tmp_path / "m"
    build_manifests(BuildOptions("pave", [2.0], out, root=root, models=["autovla"]))
    data = next(root.rglob("data.json"))
    groups = json.loads(data.read_text())
    data.write_text(json.dumps(groups[:-1]))  # one frame group fewer
    counter = IndexCounter(monkeypatch)
    report = build_manifests(BuildOptions("pave", [2.0], out, root=root, models=["autovla"], clean=True))
    assert counter.calls == 1
    assert "re-indexing: inputs changed since indexing: data.json" in report.notes, report.notes
    # the timeline in OUT is now the new one: the next build reuses it
    again = build_manifests(BuildOptions("pave", [2.0], out, root=root, models=["autovla"]))
    assert counter.calls == 1 and any(n.startswith("reusing") for n in again.notes)


def test_a_removed_pave_image_is_named(tmp_path: Path) -> None:
    root = copy_root("pave", tmp_path)
    out = tmp_path / "m"
    build_manifests(BuildOptions("pave", [2.0], out, root=root, models=["autovla"]))
    next(p for p in sorted(root.rglob("*")) if p.suffix.lower() in (".jpg", ".jpeg", ".png")).unlink()
    report = build_manifests(BuildOptions("pave", [2.0], out, root=root, models=["autovla"], clean=True))
    assert "re-indexing: inputs changed since indexing: images" in report.notes, report.notes


def test_a_changed_nuscenes_table_is_named(tmp_path: Path) -> None:
    root = copy_root("nuscenes", tmp_path)
    out = tmp_path / "m"
    build_manifests(BuildOptions("nuscenes", [2.0], out, root=root, models=["autovla"]))
    table = next(root.rglob("ego_pose.json"))
    records = json.loads(table.read_text())
    records[0]["translation"][0] += 0.5
    table.write_text(json.dumps(records))
    report = build_manifests(BuildOptions("nuscenes", [2.0], out, root=root, models=["autovla"], clean=True))
    name = f"{table.parent.name}/{table.name}"
    assert f"re-indexing: inputs changed since indexing: tables: {name}" in report.notes, report.notes


def test_a_changed_waymo_shard_is_named(tmp_path: Path) -> None:
    root = copy_root("waymo", tmp_path)
    out = tmp_path / "m"
    build_manifests(BuildOptions("waymo", [2.0], out, root=root, models=["autovla"]))
    shard = sorted(p for p in root.rglob("*") if p.is_file() and "tfrecord" in p.name)[-1]
    shard.unlink()
    report = build_manifests(BuildOptions("waymo", [2.0], out, root=root, models=["autovla"], clean=True))
    note = next(n for n in report.notes if n.startswith("re-indexing"))
    assert "inputs changed since indexing: shards: " in note and f"{shard.name} (gone)" in note, note


def test_other_index_options_an_edited_timeline_or_split_file_reindex(tmp_path: Path) -> None:
    out = tmp_path / "m"
    build_manifests(BuildOptions("pave", [2.0], out, models=["autovla"]))
    options = BuildOptions("pave", [2.0], out, models=["autovla"], clean=True)
    options.index.val_fraction = 0.5
    report = build_manifests(options)
    assert "re-indexing: index options changed (val_fraction: 0.2 -> 0.5)" in report.notes, report.notes
    timeline = out / "timeline/dataset=pave/timeline.parquet"
    data = bytearray(timeline.read_bytes())
    data[len(data) // 2] ^= 1
    timeline.write_bytes(bytes(data))
    options.clean = False
    report = build_manifests(options)
    assert "re-indexing: timeline/dataset=pave/timeline.parquet changed since it was indexed" in report.notes


def test_an_edited_split_file_reindexes(tmp_path: Path) -> None:
    from tsfreq.adapters import index_dataset

    scenes = sorted(set(index_dataset("pave", bundled_root("pave")).timeline["scene_id"].to_pylist()))
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": scenes[1:], "val": scenes[:1]}))
    out = tmp_path / "m"
    options = BuildOptions("pave", [2.0], out, models=["autovla"])
    options.index.split_file = split
    build_manifests(options)
    assert any(n.startswith("reusing") for n in build_manifests(options).notes)
    split.write_text(json.dumps({"train": scenes[:-1], "val": scenes[-1:]}))
    options.clean = True
    report = build_manifests(options)
    assert "re-indexing: split file split.json changed (or its sha256 was not recorded)" in report.notes


def test_reindex_and_timeline_exclude_each_other(tmp_path: Path) -> None:
    with pytest.raises(OptionError, match="--reindex and --timeline"):
        build_manifests(BuildOptions("pave", [2.0], tmp_path / "m", reindex=True, timeline=tmp_path))


def test_the_cli_reuses_and_reindexes(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from tsfreq.cli import app

    runner = CliRunner()
    args = ["build-manifest", "-d", "pave", "--hz", "2", "--model", "autovla", "--out", str(tmp_path / "m"), "--json"]
    assert runner.invoke(app, args).exit_code == 0
    reused = runner.invoke(app, args)
    assert reused.exit_code == 0, reused.output
    assert "reusing timeline/dataset=pave" in reused.output
    forced = runner.invoke(app, [*args, "--reindex"])
    assert forced.exit_code == 0 and "re-indexing: --reindex" in forced.output


def test_fingerprint_changes_names_inputs() -> None:
    old = {"dataset": "nuscenes", "tables": {"v/a.json": {"bytes": 1, "sha256": "x"}, "v/b.json": {"bytes": 2}},
           "can_bus": {"files": 1, "sha256": "c"}}
    new = {"dataset": "nuscenes", "tables": {"v/a.json": {"bytes": 1, "sha256": "y"}, "v/c.json": {"bytes": 2}},
           "can_bus": {"files": 1, "sha256": "c"}}
    assert fingerprint_changes(old, new) == ["tables: v/a.json", "tables: v/b.json (gone)", "tables: v/c.json (new)"]
    shards = {"method": "m", "shards": [{"name": "s0", "size": 1}, {"name": "s1", "size": 2}], "sha256": "a"}
    edited = {"method": "m", "shards": [{"name": "s0", "size": 1}, {"name": "s1", "size": 3}], "sha256": "b"}
    assert fingerprint_changes(shards, edited) == ["shards: s1"]
    assert fingerprint_changes({"a": 1}, {"a": 1}) == []
    assert fingerprint_changes(None, {"a": 1}) == ["the fingerprint"]


def test_pose_interpolation_does_not_depend_on_which_scenes_share_a_chunk() -> None:
    """Epoch-second times over hundreds of scenes: a scene's values are the same alone or in a big chunk.

    (The per-segment search once offset times by segment for one float searchsorted, which
    lost sub-millisecond precision at high segment numbers, so a build's trajectories
    depended on ``chunk_frames``; the segmented cumulative sum had the same flaw.)
    """
    import numpy as np

    from tsfreq.manifests.validity import _segment_interp, _segmented_cumsum

    rng = np.random.default_rng(0)
    scenes, per_scene = 900, 60
    t = np.concatenate([1.53e9 + i * 0.7 + np.cumsum(rng.uniform(0.019, 0.021, per_scene)) for i in range(scenes)])
    values = rng.normal(size=(len(t), 3))
    starts = np.arange(scenes + 1) * per_scene
    q_scene = scenes - 1
    q = t[q_scene * per_scene + 5: q_scene * per_scene + 50] + 0.0123
    big, _ = _segment_interp(t, values.copy(), starts, np.full(len(q), q_scene), q)
    own = slice(q_scene * per_scene, (q_scene + 1) * per_scene)
    alone, _ = _segment_interp(t[own], values[own].copy(), np.array([0, per_scene]), np.zeros(len(q), np.int64), q)
    assert np.array_equal(big, alone)
    sums = _segmented_cumsum(values[:, 0], starts)
    assert np.array_equal(sums[own], np.cumsum(values[own, 0]))


def test_a_user_timeline_is_reused_with_its_own_rig(tmp_path: Path) -> None:
    """A user timeline's rig (not in the registry) is recorded in index.json, so a reused build sees it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tsfreq.adapters import index_dataset
    from tsfreq.timeline import write_index

    export = tmp_path / "export"
    write_index(index_dataset("pave", bundled_root("pave")), export, {})
    table = pq.read_table(export / "timeline.parquet")
    index = table.schema.get_field_index("dataset")
    table = table.set_column(index, table.schema.field(index), pa.array(["mydata"] * table.num_rows, pa.string()))
    user = tmp_path / "user"
    user.mkdir()
    pq.write_table(table, user / "timeline.parquet")
    out = tmp_path / "m"
    first = build_manifests(BuildOptions("timeline", [2.0], out, root=user))
    record = json.loads((out / "timeline/dataset=timeline/index.json").read_text())
    assert record["camera_roles"] == ["front", "front_left", "front_right", "front_tele"]
    before = files_of(out)
    second = build_manifests(BuildOptions("timeline", [2.0], out, root=user))
    assert any(n.startswith("reusing timeline/dataset=timeline") for n in second.notes), second.notes
    assert files_of(out) == before
    assert [p.content_hash for p in first.partitions] == [p.content_hash for p in second.partitions]
