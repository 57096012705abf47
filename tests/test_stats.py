"""Manifest statistics: every SQL view against an independent NumPy computation, and the
commands built on them (stats, query, plan-iterations, plot, release).

Two kinds of fixtures: small manifest folders written by hand with the library's schemas
(irregular gaps, two phase replicas, dropped anchors, a scene with global poses and one
without, a gap beyond the future horizon, an empty partition), whose answers are also
worked out by hand; and a build of the bundled PAVE sample (30 Hz native, 33/34 ms gaps).
"""

from __future__ import annotations

import gzip
import io
import json
import math
import tarfile
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lanes import examples
from typer.testing import CliRunner

from tsfreq.cli import app
from tsfreq.errors import InputError, OptionError, VerifyError
from tsfreq.hashing import HASH_VERSION, content_hash
from tsfreq.io import atomic_write_json, file_sha256, write_parquet
from tsfreq.manifests.builder import BuildOptions, build_manifests, partition_path, write_release
from tsfreq.manifests.release_bundle import extract_bundle, opened_release, write_bundle
from tsfreq.manifests.stats import QueryError, compute_stats, open_stats, plan_iterations, run_query
from tsfreq.manifests.verify import verify_hashes
from tsfreq.schema import DROPPED, MANIFEST, TIMELINE

runner = CliRunner()

NATIVE_HZ = 20  # hand fixtures: frame = round(t * 20)
CONTEXT_OFFSETS_S = (-0.5, 0.0)
CONTRACT: dict[str, Any] = {
    "name": "toy", "description": "hand fixture", "cameras": "all", "context_offsets_s": list(CONTEXT_OFFSETS_S),
    "history_steps": 3, "history_step_s": 0.5, "future_steps": 4, "future_step_s": 0.5,
    "requires_calibration": False, "recon_offset_s": None,
}  # history window 1.0 s, future window 2.0 s


# --------------------------------------------------------------------------- hand fixtures


def _points(dts: list[float], speed: float, curve: float) -> list[dict[str, float]]:
    """Trajectory points: x = speed dt + curve dt^2, y = curve dt^2 (curve 0: a straight line)."""
    keys = ("dt_s", "x", "y", "heading", "vx", "vy", "ax", "ay")
    return [dict(zip(keys, (dt, speed * dt + curve * dt * dt, curve * dt * dt, 0.0, speed, 0.0, 0.0, 0.0),
                     strict=True)) for dt in dts]


def anchor(scene: str, t: float, *, replica: int = 0, snap_ms: int = 0, speed: float = 10.0,
           pose: bool = True, curve: float = 0.0) -> dict[str, Any]:
    """One manifest row at t seconds, moving along x at ``speed``, with or without a global pose.

    split and hz are filled in by :func:`write_partition`.
    """
    t_us = round(t * 1e6)
    frame = round(t * NATIVE_HZ)
    context = [
        {"offset_s": o, "frame": round((t + o) * NATIVE_HZ), "t_us": round((t + o) * 1e6), "cameras": []}
        for o in CONTEXT_OFFSETS_S
    ]
    return {
        "sample_id": f"toy/{scene}/{t_us}", "dataset": "toy", "split": "train", "scene_id": scene, "model": "toy",
        "hz": 0.0, "replica": replica, "phase_s": 0.0, "grid_t_us": t_us - snap_ms * 1000, "snap_error_us": snap_ms * 1000,
        "frame": frame, "t_us": t_us, "source_id": None, "context_frames": context, "recon_frame": None,
        "calibrations": [], "history": _points([-1.0, -0.5, 0.0], speed, curve),
        "future": _points([0.5, 1.0, 1.5, 2.0], speed, curve),
        "command": "straight", "command_source": "test", "speed": speed, "vx": speed, "vy": 0.0, "ax": 0.0, "ay": 0.0,
        "x": speed * t if pose else None, "y": 0.0 if pose else None, "yaw": 0.0 if pose else None,
    }


def drop(scene: str, t: float, reason: str) -> dict[str, Any]:
    t_us = round(t * 1e6)
    return {"dataset": "toy", "split": "train", "scene_id": scene, "model": "toy", "hz": 0.0, "replica": 0,
            "phase_s": 0.0, "grid_t_us": t_us, "frame": None, "t_us": None, "reason": reason, "detail": "test"}


def write_partition(out: Path, split: str, hz: float, anchors: list[dict[str, Any]],
                    dropped: list[dict[str, Any]]) -> None:
    """A partition as build-manifest writes it: both Parquet files and the sidecar."""
    rel = partition_path("toy", "toy", split, hz)
    folder = out / rel
    for row in [*anchors, *dropped]:
        row["split"], row["hz"] = split, hz
    manifest = pa.Table.from_pylist(anchors, schema=MANIFEST)
    dropped_table = pa.Table.from_pylist(dropped, schema=DROPPED)
    write_parquet(folder / "manifest.parquet", manifest)
    write_parquet(folder / "_dropped.parquet", dropped_table)
    atomic_write_json(folder / "_manifest.json", {
        "partition": {"dataset": "toy", "model": "toy", "split": split, "hz": rel.rsplit("=", 1)[1]},
        "rows": manifest.num_rows, "dropped_rows": dropped_table.num_rows,
        "dropped_by_reason": dict(Counter(d["reason"] for d in dropped)),
        "content_hash_version": HASH_VERSION,
        "content_hash": content_hash(manifest), "dropped_content_hash": content_hash(dropped_table),
        "files": {name: file_sha256(folder / name) for name in ("manifest.parquet", "_dropped.parquet")},
        "contract": CONTRACT, "inputs": {"dataset": "toy", "fingerprint": {"toy": "hand-made"}},
    })


def write_toy_timeline(out: Path) -> None:
    rows = [{"dataset": "toy", "split": "train", "scene_id": "A", "frame": i, "t_us": i * 50_000} for i in range(3)]
    write_parquet(out / "timeline/dataset=toy/timeline.parquet", pa.Table.from_pylist(rows, schema=TIMELINE))


def build_toy(out: Path) -> Path:
    """Three partitions with hand-checked answers (see the test below for the numbers)."""
    a4 = [
        # scene A: global pose; gaps 0.25, 0.5 (the anchor at 1.5 s was dropped), 0.25
        anchor("A", 1.0), anchor("A", 1.25, snap_ms=10), anchor("A", 1.75, snap_ms=-20), anchor("A", 2.0),
        # scene B: no pose; gaps 0.25 and 2.25 (beyond the 2 s future horizon)
        anchor("B", 10.0, speed=8.0, pose=False), anchor("B", 10.25, speed=8.0, pose=False),
        anchor("B", 12.5, speed=8.0, pose=False),
    ]
    d4 = [drop("A", 1.5, "future_short"), drop("B", 10.5, "no_native_frame"), drop("B", 10.75, "no_native_frame")]
    write_partition(out, "train", 4.0, a4, d4)
    # 7.5 Hz, two phase replicas interleaved in time: gaps are taken within a replica
    a75 = [anchor("A", 1.0), anchor("A", 1.25), anchor("A", 1.5),
           anchor("A", 1.125, replica=1), anchor("A", 1.375, replica=1)]
    write_partition(out, "train", 7.5, a75, [])
    write_partition(out, "val", 7.5, [], [drop("C", 5.0, "missing_camera")])  # nothing kept
    # curved trajectories, gaps that land on a future point (0.5 s) and on the horizon (2 s)
    a2 = [anchor("D", t, speed=5.0, pose=False, curve=1.5) for t in (1.0, 1.5, 3.5)]
    write_partition(out, "train", 2.0, a2, [])
    write_toy_timeline(out)
    write_release(out)
    return out


@pytest.fixture()
def toy(tmp_path: Path) -> Path:
    return build_toy(tmp_path / "toy")


def stats_rows(out: Path) -> dict[tuple[str, str, str, float], dict[str, Any]]:
    con = open_stats(out)
    try:
        table = compute_stats(con)
    finally:
        con.close()
    return {(r["dataset"], r["model"], r["split"], r["hz"]): r for r in table.to_pylist()}


# --------------------------------------------------------------- independent NumPy statistics


def numpy_stats(manifest: pa.Table, dropped: pa.Table) -> dict[str, Any]:
    """Every statistic of one partition, from its two tables, with NumPy (not SQL).

    Window lengths come from the rows' own history / future points (the SQL takes them
    from the sidecar's contract), so the two also cross-check each other.
    """
    n = manifest.num_rows
    result: dict[str, Any] = {"anchors": n, "dropped": dropped.num_rows,
                              "dropped_by_reason": dict(Counter(dropped["reason"].to_pylist()))}
    if n == 0:
        return result
    scene = np.unique(manifest["scene_id"].to_numpy(zero_copy_only=False), return_inverse=True)[1]
    replica = manifest["replica"].to_numpy()
    t_us = manifest["t_us"].to_numpy()
    order = np.lexsort((t_us, replica, scene))
    scene, replica, t_us = scene[order], replica[order], t_us[order]
    same = (scene[1:] == scene[:-1]) & (replica[1:] == replica[:-1])
    first = np.flatnonzero(same)  # index of the earlier anchor of each consecutive pair
    gaps = (t_us[1:] - t_us[:-1])[same] / 1e6
    result.update(scenes=len(np.unique(scene)), replicas=len(np.unique(replica)))
    snap = np.abs(manifest["snap_error_us"].to_numpy()) / 1e3
    result.update(snap_abs_mean_ms=snap.mean(), snap_abs_max_ms=snap.max())
    result["speed_mean_mps"] = manifest["speed"].to_numpy(zero_copy_only=False).astype(float).mean()

    future = manifest["future"].to_pylist()
    history = manifest["history"].to_pylist()
    future_s = max(f[-1]["dt_s"] for f in future)
    history_s = max(-h[0]["dt_s"] for h in history)
    result.update(future_window_s=future_s, history_window_s=history_s)
    if len(gaps):
        result.update(
            pairs=len(gaps), realised_hz=len(gaps) / gaps.sum(), gap_mean_s=gaps.mean(), gap_std_s=gaps.std(),
            gap_min_s=gaps.min(), gap_max_s=gaps.max(),
            future_overlap=np.mean(np.maximum(0.0, future_s - gaps) / future_s),
            history_overlap=np.mean(np.maximum(0.0, history_s - gaps) / history_s) if history_s > 0 else None,
        )
        x = manifest["x"].to_numpy(zero_copy_only=False).astype(float)[order]
        y = manifest["y"].to_numpy(zero_copy_only=False).astype(float)[order]
        has_pose = ~np.isnan(x[first]) & ~np.isnan(x[first + 1]) & ~np.isnan(y[first]) & ~np.isnan(y[first + 1])
        pose_d = np.hypot(x[first + 1] - x[first], y[first + 1] - y[first])
        traj_d = np.full(len(gaps), np.nan)
        for k, (i, gap) in enumerate(zip(first, gaps, strict=True)):
            points = future[order[i]]
            dts = np.array([0.0] + [p["dt_s"] for p in points])
            if gap <= dts[-1]:
                px = np.interp(gap, dts, [0.0] + [p["x"] for p in points])
                py = np.interp(gap, dts, [0.0] + [p["y"] for p in points])
                traj_d[k] = math.hypot(px, py)
        displacement = np.where(has_pose, pose_d, traj_d)
        sources = {"global_pose"} if has_pose.any() else set()
        if (~has_pose & ~np.isnan(traj_d)).any():
            sources.add("future_trajectory")
        result.update(
            displacement_mean_m=np.nanmean(displacement) if (~np.isnan(displacement)).any() else None,
            displacement_source=",".join(sorted(sources)) or None,
            displacement_beyond_horizon=int(np.isnan(displacement).sum()),
        )

    ctx = manifest["context_frames"].combine_chunks()
    parent = pc.list_parent_indices(ctx).to_numpy()
    ctx_frame = pc.struct_field(ctx.flatten(), "frame").to_numpy()
    scene_all = manifest["scene_id"].to_numpy(zero_copy_only=False)
    uses = {(scene_all[p], f, manifest["replica"][p].as_py(), manifest["t_us"][p].as_py())
            for p, f in zip(parent, ctx_frame, strict=True)}
    per_frame = Counter((s, f) for s, f, _, _ in uses)
    result.update(context_reuse_mean=np.mean(list(per_frame.values())), context_reuse_max=max(per_frame.values()))
    anchor_frames = set(zip(scene_all, manifest["frame"].to_numpy(), strict=True))
    result["native_frames_used"] = len(anchor_frames | set(per_frame))
    return result


def assert_matches(sql_row: dict[str, Any], expected: dict[str, Any]) -> None:
    for key, value in expected.items():
        if key == "pairs":
            continue
        got = sql_row[key]
        if key == "dropped_by_reason":
            assert dict(got) == value, key
        elif isinstance(value, float):
            assert got == pytest.approx(value, rel=1e-9, abs=1e-12), key
        else:
            assert got == value, key


# ------------------------------------------------------------------------------ statistics


def test_hand_fixture_statistics_have_the_worked_out_values(toy: Path) -> None:
    rows = stats_rows(toy)
    r = rows[("toy", "toy", "train", 4.0)]
    gaps = np.array([0.25, 0.5, 0.25, 0.25, 2.25])
    assert r["anchors"] == 7 and r["scenes"] == 2 and r["replicas"] == 1
    assert r["gap_mean_s"] == pytest.approx(gaps.mean()) and r["gap_std_s"] == pytest.approx(gaps.std())
    assert (r["gap_min_s"], r["gap_max_s"]) == (0.25, 2.25)
    assert r["realised_hz"] == pytest.approx(5 / 3.5)
    assert r["snap_abs_mean_ms"] == pytest.approx(30 / 7) and r["snap_abs_max_ms"] == 20
    assert (r["future_window_s"], r["history_window_s"]) == (2.0, 1.0)
    assert r["future_overlap"] == pytest.approx((0.875 + 0.75 + 0.875 + 0.875 + 0.0) / 5)
    assert r["history_overlap"] == pytest.approx((0.75 + 0.5 + 0.75 + 0.75 + 0.0) / 5)
    # A by pose at 10 m/s: 2.5, 5, 2.5 m; B by trajectory at 8 m/s: 2 m, then beyond the horizon
    assert r["displacement_mean_m"] == pytest.approx((2.5 + 5 + 2.5 + 2) / 4)
    assert r["displacement_source"] == "future_trajectory,global_pose"
    assert r["displacement_beyond_horizon"] == 1
    # context frames (20 Hz): A 10,20 | 15,25 | 25,35 | 30,40  B 190,200 | 195,205 | 240,250
    assert r["context_reuse_mean"] == pytest.approx(14 / 13) and r["context_reuse_max"] == 2
    assert r["native_frames_used"] == 13
    assert r["speed_mean_mps"] == pytest.approx((4 * 10 + 3 * 8) / 7)
    assert r["dropped"] == 3 and dict(r["dropped_by_reason"]) == {"future_short": 1, "no_native_frame": 2}


def test_gaps_are_taken_within_a_replica_and_frames_shared_across_replicas_count_as_reuse(toy: Path) -> None:
    r = stats_rows(toy)[("toy", "toy", "train", 7.5)]
    assert r["replicas"] == 2
    assert (r["gap_min_s"], r["gap_max_s"], r["gap_std_s"]) == (0.25, 0.25, 0.0)  # never 0.125
    # replica 0's context frames 10,20 | 15,25 | 20,30: frame 20 serves two anchors
    assert r["context_reuse_max"] == 2
    assert r["displacement_source"] == "global_pose"
    assert r["dropped"] == 0 and dict(r["dropped_by_reason"]) == {}


def test_trajectory_displacement_is_exact_on_future_points_and_at_the_horizon(toy: Path) -> None:
    r = stats_rows(toy)[("toy", "toy", "train", 2.0)]
    at = [math.hypot(5.0 * dt + 1.5 * dt * dt, 1.5 * dt * dt) for dt in (0.5, 2.0)]
    assert r["displacement_beyond_horizon"] == 0 and r["displacement_mean_m"] == pytest.approx(sum(at) / 2)


def test_a_partition_with_no_anchor_still_has_a_row_with_zero_counts(toy: Path) -> None:
    r = stats_rows(toy)[("toy", "toy", "val", 7.5)]
    assert (r["anchors"], r["scenes"], r["native_frames_used"], r["dropped"]) == (0, 0, 0, 1)
    assert r["gap_mean_s"] is None and r["future_overlap"] is None and r["future_window_s"] == 2.0


def _compare_all(out: Path) -> int:
    rows = stats_rows(out)
    release = json.loads((out / "release.json").read_text())
    for entry in release["partitions"]:
        folder = out / entry["path"]
        expected = numpy_stats(pq.read_table(folder / "manifest.parquet"), pq.read_table(folder / "_dropped.parquet"))
        key = (entry["dataset"], entry["model"], entry["split"], float(entry["hz"]))
        if expected["anchors"] == 0:
            expected.pop("future_window_s", None)
        assert_matches(rows[key], expected)
    return len(release["partitions"])


def test_every_sql_statistic_matches_numpy_on_the_hand_fixture(toy: Path) -> None:
    assert _compare_all(toy) == 4


@st.composite
def toy_partition(draw: st.DrawFn) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Anchors of 1-3 scenes on a 20 Hz frame grid with arbitrary gaps, two replicas, drops."""
    anchors, dropped = [], []
    for s_idx in range(draw(st.integers(1, 3))):
        scene, pose = f"S{s_idx}", draw(st.booleans())
        speed, curve = draw(st.floats(0.0, 30.0)), draw(st.floats(-2.0, 2.0))
        for replica in range(draw(st.integers(1, 2))):
            frames = draw(st.lists(st.integers(10, 200), min_size=1, max_size=12, unique=True))
            anchors += [anchor(scene, f / NATIVE_HZ, replica=replica, speed=speed, pose=pose, curve=curve,
                               snap_ms=draw(st.integers(-20, 20))) for f in sorted(frames)]
        reasons = draw(st.lists(st.sampled_from(["no_native_frame", "future_short", "missing_camera"]), max_size=4))
        dropped += [drop(scene, 99.0 + i, r) for i, r in enumerate(reasons)]
    return anchors, dropped


@settings(max_examples=examples(8), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(toy_partition())
def test_sql_statistics_match_numpy_for_any_gaps_replicas_and_drops(
    partition: tuple[list[dict[str, Any]], list[dict[str, Any]]],
) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch)
        write_partition(out, "train", 4.0, *partition)
        write_release(out)
        assert _compare_all(out) == 1


@pytest.fixture(scope="module")
def pave_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bundled PAVE sample at 4 and 10 Hz (two phase replicas), three contracts."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("TSFREQ_CACHE_DIR", str(tmp_path_factory.mktemp("stats-cache")))
        out = tmp_path_factory.mktemp("stats-pave")
        build_manifests(BuildOptions("pave", [4.0, 10.0], out, models=["e2edriver", "tiny-ssr", "autovla"], phases=2))
    return out


def test_every_sql_statistic_matches_numpy_on_the_pave_sample(pave_out: Path) -> None:
    assert _compare_all(pave_out) == 9
    rows = stats_rows(pave_out)
    r = rows[("pave", "e2edriver", "train", 10.0)]
    assert r["replicas"] == 2 and r["displacement_source"] == "future_trajectory"  # PAVE has no global pose
    assert r["history_window_s"] == 3.75 and r["future_window_s"] == 5.0
    assert rows[("pave", "tiny-ssr", "train", 10.0)]["history_overlap"] is None  # history is the current state
    assert r["context_reuse_mean"] == 1.0  # context offset 0 only: every frame its own anchor's
    assert rows[("pave", "autovla", "train", 4.0)]["context_reuse_max"] > 1
    # the 30 Hz clock's 33/34 ms frames make 4 Hz gaps irregular around 250 ms
    gaps = rows[("pave", "e2edriver", "train", 4.0)]
    assert gaps["gap_min_s"] < 0.25 < gaps["gap_max_s"] and gaps["dropped"] > 0


def test_views_read_the_partition_key_from_the_path_even_under_a_key_value_folder(tmp_path: Path) -> None:
    out = build_toy(tmp_path / "site=lab" / "toy")
    con = open_stats(out)
    try:
        columns = [r[0] for r in con.execute("DESCRIBE manifests").fetchall()]
        assert "site" not in columns and columns == MANIFEST.names
        assert con.execute("SELECT typeof(hz) FROM manifests LIMIT 1").fetchone() == ("DOUBLE",)
    finally:
        con.close()


# --------------------------------------------------------------------------------- queries


def test_query_runs_user_sql_against_the_views(toy: Path) -> None:
    con = open_stats(toy)
    try:
        table = run_query(con, "SELECT hz, count(*) AS n FROM manifests GROUP BY hz ORDER BY hz")
        assert table.to_pylist() == [{"hz": 2.0, "n": 3}, {"hz": 4.0, "n": 7}, {"hz": 7.5, "n": 5}]
        assert run_query(con, "SELECT count(*) AS n FROM timeline").to_pylist() == [{"n": 3}]
        for bad, message in [("SELEC 1", "Parser Error"), ("SELECT * FROM nope", "nope"),
                             ("DROP VIEW stats", "read-only"), ("SELECT 1; SELECT 2", "one SQL statement")]:
            with pytest.raises(QueryError, match=message):
                run_query(con, bad)
    finally:
        con.close()


def test_query_cli_prints_json_and_writes_csv(toy: Path, tmp_path: Path) -> None:
    sql = "SELECT split, hz, anchors, dropped_by_reason FROM stats ORDER BY split, hz"
    result = runner.invoke(app, ["query", str(toy), sql, "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert rows[1] == {"split": "train", "hz": 4.0, "anchors": 7,
                       "dropped_by_reason": {"future_short": 1, "no_native_frame": 2}}
    csv = tmp_path / "q.csv"
    assert runner.invoke(app, ["query", str(toy), sql, "--csv", str(csv)]).exit_code == 0
    lines = csv.read_text().splitlines()
    assert lines[0] == "split,hz,anchors,dropped_by_reason" and len(lines) == 5
    bad = runner.invoke(app, ["query", str(toy), "SELECT FROM WHERE"])
    assert bad.exit_code == 2 and "query:" in bad.output


def test_stats_cli_table_json_and_csv(toy: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["stats", str(toy), "--csv", str(tmp_path / "s.csv"), "--wide"])
    assert result.exit_code == 0, result.output
    for title in ("anchors, gaps", "window overlap", "dropped grid points"):
        assert title in result.stdout
    narrow = runner.invoke(app, ["stats", str(toy)])  # the default: one table that fits 80 columns
    assert narrow.exit_code == 0 and "partitions (train" in narrow.stdout and "anchors, gaps" not in narrow.stdout
    assert (tmp_path / "s.csv").read_text().startswith("dataset,model,split,hz,anchors")
    rows = json.loads(runner.invoke(app, ["stats", str(toy), "--json"]).stdout)
    assert [r["anchors"] for r in rows] == [3, 7, 5, 0]


# ------------------------------------------------------------------------- input errors


def test_missing_empty_and_partitionless_folders_exit_2(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "none_listed").mkdir()
    (tmp_path / "none_listed" / "release.json").write_text(json.dumps({"datasets": {}, "partitions": []}))
    for folder, message in [("missing", "not found"), ("empty", "no release.json"), ("none_listed", "no partitions")]:
        out = str(tmp_path / folder)
        for args in (["stats", out], ["query", out, "SELECT 1"], ["plot", out, "--to", str(tmp_path / "p")],
                     ["plan-iterations", out, "--reference-hz", "4", "--epochs", "1", "--batch-size", "1"]):
            result = runner.invoke(app, args)
            assert result.exit_code == 2, (args, result.output)
            assert message in result.output
    with pytest.raises(InputError):
        open_stats(tmp_path / "empty")


def test_a_partition_whose_hash_does_not_match_exits_1_naming_it(toy: Path, tmp_path: Path) -> None:
    victim = toy / "dataset=toy/model=toy/split=train/hz=7.5/manifest.parquet"
    victim.write_bytes(victim.read_bytes()[:-9] + b"tampered!")
    with pytest.raises(VerifyError, match=r"split=train/hz=7\.5: manifest\.parquet sha256"):
        open_stats(toy)
    for args in (["stats", str(toy)], ["query", str(toy), "SELECT 1"], ["release", str(toy), "--to", str(tmp_path / "r.tgz")]):
        result = runner.invoke(app, args)
        assert result.exit_code == 1, (args, result.output)
        assert "hz=7.5" in result.output
    assert not (tmp_path / "r.tgz").exists()


# --------------------------------------------------------------------------- plan-iterations


def test_plan_iterations_matches_the_reference_step_count(toy: Path) -> None:
    con = open_stats(toy)
    try:
        rows = plan_iterations(con, reference_hz=7.5, epochs=3, batch_size=2).to_pylist()
        with pytest.raises(OptionError, match="5 Hz has no train partition for toy/toy"):
            plan_iterations(con, reference_hz=5, epochs=3, batch_size=2)
    finally:
        con.close()
    by_hz = {r["hz"]: r for r in rows}
    reference_steps = 3 * math.ceil(5 / 2)  # 7.5 Hz: 5 anchors
    assert by_hz[7.5]["reference_steps"] == reference_steps and by_hz[7.5]["matched_epochs"] == 3
    assert by_hz[4.0]["steps_per_epoch"] == math.ceil(7 / 2)
    assert by_hz[4.0]["matched_epochs"] == pytest.approx(reference_steps / math.ceil(7 / 2))
    assert by_hz[4.0]["approx_epochs"] == pytest.approx(3 * 7.5 / 4)
    assert by_hz[4.0]["approx_step_error"] == pytest.approx(3 * 7.5 / 4 * 4 / reference_steps - 1)


def test_plan_iterations_cli(pave_out: Path) -> None:
    result = runner.invoke(app, ["plan-iterations", str(pave_out), "--reference-hz", "10", "--epochs", "5",
                                 "--batch-size", "64", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    anchors = {(r["model"], r["hz"]): r["anchors"] for r in rows}
    for r in rows:
        reference = 5 * math.ceil(anchors[(r["model"], 10.0)] / 64)
        assert r["reference_steps"] == reference
        assert r["matched_epochs"] == pytest.approx(reference / math.ceil(r["anchors"] / 64))
    bad = runner.invoke(app, ["plan-iterations", str(pave_out), "--reference-hz", "8", "--epochs", "5",
                              "--batch-size", "64"])
    assert bad.exit_code == 2 and "8 Hz has no train partition" in bad.output
    assert runner.invoke(app, ["plan-iterations", str(pave_out), "--reference-hz", "10", "--epochs", "0",
                               "--batch-size", "64"]).exit_code == 2


# ------------------------------------------------------------------------------------ plots


def test_plot_writes_labelled_pngs(toy: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    result = runner.invoke(app, ["plot", str(toy), "--to", str(tmp_path / "plots")])
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["anchors_vs_hz.png", "displacement_vs_hz.png", "gaps_toy_toy.png", "overlap_vs_hz.png"]
    assert all((tmp_path / "plots" / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)


# ---------------------------------------------------------------------------------- release


def test_release_is_deterministic_and_verifies_after_extraction(pave_out: Path, tmp_path: Path) -> None:
    first = write_bundle(pave_out, tmp_path / "a.tar.gz")
    second = write_bundle(pave_out, tmp_path / "b.tar.gz")
    assert first.sha256 == second.sha256 and first.partitions == 9
    with tarfile.open(first.path) as tar:
        names = tar.getnames()
        assert names == sorted(names) and {m.mtime for m in tar.getmembers()} == {0}
        card = tar.extractfile("CARD.md").read().decode()  # type: ignore[union-attr]
    assert "timeline/dataset=pave/timeline.parquet" not in names
    release = json.loads((pave_out / "release.json").read_text())
    assert release["datasets"]["pave"]["inputs"]["fingerprint"]["data.json"]["sha256"] in card
    assert all(p["content_hash"] in card for p in release["partitions"])
    with opened_release(first.path) as folder:
        report = verify_hashes(folder)
        assert report.ok and report.checked == 9
        assert compute_stats(open_stats(folder)).num_rows == 9
    result = runner.invoke(app, ["stats", str(first.path), "--json"])  # commands take the bundle too
    assert result.exit_code == 0 and len(json.loads(result.stdout)) == 9


def _retar(source: Path, target: Path, edit: Any) -> None:
    """Copy a bundle member by member through ``edit(info, data) -> (info, data) | None``."""
    with tarfile.open(source) as old, tarfile.open(target, "w:gz") as new:
        for member in old.getmembers():
            data = old.extractfile(member).read()  # type: ignore[union-attr]
            edited = edit(member, data)
            if edited is not None:
                new.addfile(edited[0], io.BytesIO(edited[1]))


def test_a_tampered_bundle_fails_verify(toy: Path, tmp_path: Path) -> None:
    bundle = write_bundle(toy, tmp_path / "r.tar.gz").path

    def flip(info: tarfile.TarInfo, data: bytes) -> tuple[tarfile.TarInfo, bytes]:
        if info.name.endswith("hz=4/_dropped.parquet"):
            data = data[:100] + bytes([data[100] ^ 0xFF]) + data[101:]
        return info, data

    _retar(bundle, tmp_path / "bad.tar.gz", flip)
    with opened_release(tmp_path / "bad.tar.gz") as folder:
        report = verify_hashes(folder)
    assert not report.ok and "hz=4: _dropped.parquet" in report.failures[0]


@pytest.mark.parametrize("kind", ["traversal", "symlink", "stray", "no_release", "not_gzip"])
def test_a_malformed_bundle_is_refused_before_anything_is_written(toy: Path, tmp_path: Path, kind: str) -> None:
    bundle = write_bundle(toy, tmp_path / "r.tar.gz").path
    bad = tmp_path / "bad.tar.gz"
    if kind == "not_gzip":
        bad.write_bytes(b"not an archive")
    elif kind == "no_release":
        _retar(bundle, bad, lambda i, d: None if i.name == "release.json" else (i, d))
    else:
        def add(info: tarfile.TarInfo, data: bytes) -> tuple[tarfile.TarInfo, bytes]:
            if info.name == "release.json":
                if kind == "traversal":
                    info.name = "../release.json"
                elif kind == "stray":
                    info.name = "notes/readme.txt"
                else:
                    info = tarfile.TarInfo("dataset=toy/model=toy/split=train/hz=4/_manifest.json")
                    info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
                    return info, b""
            return info, data

        _retar(bundle, bad, add)
    dest = tmp_path / "dest"
    dest.mkdir()
    with pytest.raises(InputError, match=r"bad\.tar\.gz"):
        extract_bundle(bad, dest)
    assert not any(dest.iterdir()) and not (tmp_path / "release.json").exists()


def test_release_refuses_an_empty_folder(tmp_path: Path) -> None:
    result = runner.invoke(app, ["release", str(tmp_path / "none"), "--to", str(tmp_path / "r.tar.gz")])
    assert result.exit_code == 2 and "not found" in result.output


def test_bundle_gzip_header_has_no_name_or_time(toy: Path, tmp_path: Path) -> None:
    path = write_bundle(toy, tmp_path / "r.tar.gz").path
    header = path.read_bytes()[:10]
    assert header[4:8] == b"\x00\x00\x00\x00" and not header[3] & 0x08  # MTIME 0, no FNAME flag
    with gzip.open(path) as handle:
        assert handle.read(1)
