"""Everything a build writes is verified; options are bounded; the query session writes nothing.

Tamper tests change each file of a build (nuScenes: it has poses) and expect ``verify``
to name it; the release bundle's card is covered too. Query tests try every route to a
file write or an outside read that a DuckDB statement offers.
"""

from __future__ import annotations

import io
import json
import math
import shutil
import tarfile
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from tsfreq.errors import ContractError, InputError, OptionError, VerifyError
from tsfreq.io import atomic_write_json, canonical_json, file_sha256, write_parquet
from tsfreq.manifests.builder import (
    MAX_FREQUENCIES,
    MAX_PHASES,
    BuildOptions,
    LowYieldError,
    build_manifests,
    parse_hz,
    yield_warnings,
)
from tsfreq.manifests.contracts import MAX_STEPS, load_contracts
from tsfreq.manifests.release_bundle import extract_bundle, verify_release, write_bundle
from tsfreq.manifests.stats import QueryError, run_query, stats_session

PARTITION = "dataset=nuscenes/model=e2edriver/split=train/hz=2"


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("verify") / "m"
    build_manifests(BuildOptions("nuscenes", [2.0], out, models=["e2edriver"]))
    assert verify_release(out).ok
    return out


@pytest.fixture
def out(built: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "m"
    shutil.copytree(built, copy)
    return copy


def written_files(out: Path) -> list[str]:
    return sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())


def failures(out: Path) -> list[str]:
    report = verify_release(out)
    assert not report.ok, "tampering went unnoticed"
    return report.failures


# ---------------------------------------------------------------------------- tamper: every file


def test_the_build_writes_the_files_the_tamper_tests_cover(built: Path) -> None:
    assert written_files(built) == sorted([
        "release.json",
        *(f"timeline/dataset=nuscenes/{n}" for n in ("build.json", "index.json", "poses.parquet", "timeline.parquet")),
        *(f"dataset=nuscenes/model=e2edriver/split={s}/hz=2/{n}" for s in ("train", "val")
          for n in ("_dropped.parquet", "_manifest.json", "manifest.parquet")),
    ])


@pytest.mark.parametrize("rel", [
    "release.json",
    *(f"timeline/dataset=nuscenes/{n}" for n in ("build.json", "index.json", "poses.parquet", "timeline.parquet")),
    *(f"{PARTITION}/{n}" for n in ("_dropped.parquet", "_manifest.json", "manifest.parquet")),
])
def test_any_changed_byte_of_any_written_file_fails_verify(out: Path, rel: str) -> None:
    path = out / rel
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit, in the middle of the file
    path.write_bytes(bytes(data))
    found = failures(out)
    name = rel.rsplit("/", 1)[-1]
    assert any(name in f or rel.split("/")[0] in f for f in found), found


def _rewrite(path: Path, table: pa.Table) -> None:
    write_parquet(path, table)


def _rehash_everywhere(out: Path, rel: str) -> None:
    """Make every sha256 record agree with the edited file at ``rel`` (a careful forger)."""
    digest = file_sha256(out / rel)
    name = rel.rsplit("/", 1)[-1]
    release = json.loads((out / "release.json").read_text())
    for entry in release["partitions"]:
        if rel.startswith(entry["path"] + "/"):
            entry["files"][name] = digest
            sidecar_path = out / entry["path"] / "_manifest.json"
            sidecar = json.loads(sidecar_path.read_text())
            if name in sidecar["files"]:
                sidecar["files"][name] = digest
                atomic_write_json(sidecar_path, sidecar)
            entry["files"]["_manifest.json"] = file_sha256(sidecar_path)
    for dataset in release["datasets"].values():
        if rel.startswith("timeline/") and name in dataset["files"]:
            dataset["files"][name] = digest
    atomic_write_json(out / "release.json", release)


def test_a_rewritten_timeline_with_every_sha256_updated_fails_verify(out: Path) -> None:
    rel = "timeline/dataset=nuscenes/timeline.parquet"
    table = pq.read_table(out / rel)
    _rewrite(out / rel, table.slice(0, table.num_rows - 1))  # one frame fewer
    _rehash_everywhere(out, rel)
    found = failures(out)
    assert any("frames, index.json says" in f for f in found), found


def test_rewritten_rows_with_every_sha256_updated_fail_verify(out: Path) -> None:
    rel = f"{PARTITION}/manifest.parquet"
    table = pq.read_table(out / rel)
    speed = pc.multiply(table["speed"], 2.0)
    _rewrite(out / rel, table.set_column(table.schema.get_field_index("speed"), "speed", speed))
    _rehash_everywhere(out, rel)
    assert any("content hash does not match" in f for f in failures(out))


def test_rewritten_poses_with_every_sha256_updated_fail_verify(out: Path) -> None:
    rel = "timeline/dataset=nuscenes/poses.parquet"
    table = pq.read_table(out / rel)
    _rewrite(out / rel, table.slice(1))
    _rehash_everywhere(out, rel)
    assert any("poses.parquet rows or content hash" in f for f in failures(out))


@pytest.mark.parametrize("edit", ["rows", "dropped_rows", "by_reason", "hz", "inputs", "model"])
def test_edited_counts_and_keys_in_a_sidecar_fail_verify(out: Path, edit: str) -> None:
    sidecar_path = out / PARTITION / "_manifest.json"
    sidecar = json.loads(sidecar_path.read_text())
    if edit == "rows":
        sidecar["rows"] += 1
    elif edit == "dropped_rows":
        sidecar["dropped_rows"] -= 1
    elif edit == "by_reason":
        sidecar["dropped_by_reason"]["future_short"] = 999
    elif edit == "hz":
        sidecar["options"]["hz"] = ["4"]
    elif edit == "inputs":
        sidecar["inputs"]["timeline_content_hash"] = "0" * 64
    else:
        sidecar["contract"]["name"] = "autovla"
    atomic_write_json(sidecar_path, sidecar)
    release = json.loads((out / "release.json").read_text())
    for entry in release["partitions"]:  # a forger who also fixes the sidecar's sha256 and counts
        if entry["path"] == PARTITION:
            entry["files"]["_manifest.json"] = file_sha256(sidecar_path)
            entry["rows"], entry["dropped_rows"] = sidecar["rows"], sidecar["dropped_rows"]
    atomic_write_json(out / "release.json", release)
    assert failures(out)


@pytest.mark.parametrize("edit", ["rows", "version", "build", "key_order"])
def test_edited_release_json_fails_verify(out: Path, edit: str) -> None:
    release = json.loads((out / "release.json").read_text())
    if edit == "rows":
        release["partitions"][0]["rows"] += 5
    elif edit == "version":
        release["tsfreq_version"] = "9.9.9"
    elif edit == "build":
        release["datasets"]["nuscenes"]["build"]["tolerance_factor"] = 0.9
    if edit == "key_order":
        (out / "release.json").write_text(json.dumps(release))  # same values, other bytes
    else:
        (out / "release.json").write_bytes(canonical_json(release))
    assert any(f.startswith("release.json") or "release.json" in f for f in failures(out))


def test_an_edited_card_in_a_bundle_fails_verify(built: Path, tmp_path: Path) -> None:
    bundle = write_bundle(built, tmp_path / "r.tar.gz").path
    assert verify_release(bundle).ok
    forged = tmp_path / "forged.tar.gz"
    with tarfile.open(bundle, "r:gz") as src, tarfile.open(forged, "w:gz") as dst:
        for member in src.getmembers():
            data = src.extractfile(member).read()  # type: ignore[union-attr]
            if member.name == "CARD.md":
                data = data.replace(b"| e2edriver | train |", b"| e2edriver | train (best) |")
                member.size = len(data)
            dst.addfile(member, io.BytesIO(data))
    report = verify_release(forged)
    assert not report.ok and any(f.startswith("CARD.md") for f in report.failures)


# ---------------------------------------------------------------------------- ManifestDataset


def test_manifest_dataset_refuses_a_changed_file_unless_verify_is_off(out: Path) -> None:
    pytest.importorskip("torch")
    from tsfreq.training.data.datasets import ManifestDataset

    assert len(ManifestDataset(out / PARTITION)) > 0
    table = pq.read_table(out / PARTITION / "manifest.parquet")
    write_parquet(out / PARTITION / "manifest.parquet", table.slice(1))
    with pytest.raises(VerifyError, match=r"differs from .* recorded in its _manifest\.json"):
        ManifestDataset(out / PARTITION)
    assert len(ManifestDataset(out / PARTITION, verify=False)) == table.num_rows - 1


# ---------------------------------------------------------------------------- query guard


def tree(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


@pytest.mark.parametrize("sql", [
    "COPY (SELECT 1) TO '{dir}/x.csv'",
    "EXPLAIN ANALYZE COPY (SELECT 1) TO '{dir}/x.csv'",
    "/* a comment */ explain analyze copy (select 1) to '{dir}/x.csv'",
    "COPY manifests TO '{out}/dataset=nuscenes/model=e2edriver/split=train/hz=2/manifest.parquet' (USE_TMP_FILE false)",
    "EXPORT DATABASE '{dir}/db'",
    "ATTACH '{dir}/x.duckdb' AS x",
    "INSTALL httpfs",
    "LOAD httpfs",
    "SET enable_external_access = true",
    "PRAGMA threads = 1",
    "CALL checkpoint()",
    "CREATE TABLE t AS SELECT 1",
    "SELECT 1; COPY (SELECT 1) TO '{dir}/x.csv'",
    "EXPLAIN (FORMAT json) COPY (SELECT 1) TO '{dir}/x.csv'",
])
def test_query_refuses_every_statement_that_could_write(built: Path, tmp_path: Path, sql: str) -> None:
    before_out, before_dir = tree(built), tree(tmp_path)
    with stats_session(built) as con, pytest.raises(QueryError):
        run_query(con, sql.format(dir=tmp_path, out=built))
    assert tree(built) == before_out and tree(tmp_path) == before_dir


def test_even_a_statement_past_the_filter_cannot_write(built: Path, tmp_path: Path) -> None:
    import duckdb

    with stats_session(built) as con:
        for sql in (f"COPY (SELECT 1) TO '{tmp_path}/x.csv'", f"ATTACH '{tmp_path}/x.duckdb'",
                    "SET lock_configuration = false"):
            with pytest.raises(duckdb.Error):
                con.execute(sql)  # the session itself refuses: external access off, configuration locked
    assert tree(tmp_path) == []


def test_query_reads_outside_out_only_with_allow_files(built: Path, tmp_path: Path) -> None:
    outside = tmp_path / "outside.csv"
    outside.write_text("a\n42\n")
    sql = f"SELECT a FROM read_csv('{outside}')"
    with stats_session(built) as con, pytest.raises(QueryError, match="disabled by configuration"):
        run_query(con, sql)
    with stats_session(built, allow_files=True) as con:
        assert run_query(con, sql).to_pylist() == [{"a": 42}]
        with pytest.raises(QueryError):
            run_query(con, f"COPY (SELECT 1) TO '{tmp_path}/y.csv'")
    assert not (tmp_path / "y.csv").exists()


def test_read_only_queries_still_work(built: Path) -> None:
    with stats_session(built) as con:
        assert run_query(con, "SELECT count(*) AS n FROM manifests").to_pylist()[0]["n"] > 0
        assert run_query(con, "EXPLAIN ANALYZE SELECT count(*) FROM dropped").num_rows >= 1
        assert run_query(con, "SUMMARIZE partitions").num_rows > 0


# ---------------------------------------------------------------------------- bundle extraction


def _tar(path: Path, members: list[tuple[tarfile.TarInfo, bytes]]) -> Path:
    with tarfile.open(path, "w:gz") as tar:
        for info, data in members:
            info.size = len(data) if info.isreg() else 0
            tar.addfile(info, io.BytesIO(data) if info.isreg() else None)
    return path


def _file(name: str) -> tarfile.TarInfo:
    return tarfile.TarInfo(name)


def _link(name: str, target: str, kind: bytes) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, target
    return info


@pytest.mark.parametrize("members, message", [
    ([(_file("release.json"), b"{}"), (_file("/etc/x"), b"x")], "is not part of"),
    ([(_file("release.json"), b"{}"), (_file("../release.json"), b"x")], "is not part of"),
    ([(_file("release.json"), b"{}"), (_link("CARD.md", "/etc/passwd", tarfile.SYMTYPE), b"")], "is not part of"),
    ([(_file("release.json"), b"{}"), (_link("CARD.md", "release.json", tarfile.LNKTYPE), b"")], "is not part of"),
    ([(_file("release.json"), b"{}"), (_file("CARD.md"), b"x"), (_file("timeline/dataset=a/index.json"), b"x")],
     "more than 2 members"),
    ([(_file("release.json"), b"{}"), (_file("CARD.md"), b"x" * 200)], "more than 100 bytes"),
])
def test_extraction_refuses_links_escapes_and_oversized_bundles(
    tmp_path: Path, members: list[tuple[tarfile.TarInfo, bytes]], message: str
) -> None:
    archive = _tar(tmp_path / "b.tar.gz", members)
    dest = tmp_path / "dest"
    dest.mkdir()
    with pytest.raises(InputError, match=message):
        extract_bundle(archive, dest, max_members=2, max_bytes=100)
    assert tree(dest) == []


# ---------------------------------------------------------------------------- bounded options


@pytest.mark.parametrize("text", ["", " , ", "nan", "inf", "-inf", "1e999", "2,4,...,inf", "0.001,0.002,...,1000"])
def test_bad_frequency_lists_are_option_errors(text: str) -> None:
    with pytest.raises(OptionError):
        parse_hz(text)


@pytest.mark.parametrize("field, value", [
    ("phase_s", math.nan), ("phase_s", math.inf), ("tolerance_factor", math.nan), ("tolerance_factor", 0.0),
    ("val_hz", math.nan), ("val_hz", -2.0), ("phases", 0), ("phases", MAX_PHASES + 1), ("hz", []),
    ("hz", [math.inf]), ("hz", [1.0] * (MAX_FREQUENCIES + 1)),
])
def test_bad_build_options_are_refused_before_any_work(tmp_path: Path, field: str, value: object) -> None:
    options = BuildOptions("pave", [10.0], tmp_path / "m")
    setattr(options, field, value)
    with pytest.raises(OptionError):
        build_manifests(options)
    assert not (tmp_path / "m").exists()


def test_a_nan_val_fraction_is_refused(tmp_path: Path) -> None:
    options = BuildOptions("pave", [10.0], tmp_path / "m")
    options.index.val_fraction = math.nan
    with pytest.raises(OptionError, match="--val-fraction"):
        build_manifests(options)


def test_too_many_partitions_are_refused(tmp_path: Path) -> None:
    contracts = tmp_path / "many.toml"
    contracts.write_text("".join(f'[c{i}]\nextends = "e2edriver"\n' for i in range(12)))
    options = BuildOptions("pave", parse_hz("0.1,0.2,...,20"), tmp_path / "m", contracts_file=contracts)
    with pytest.raises(OptionError, match="partitions, at most"):
        build_manifests(options)


@pytest.mark.parametrize("spec, message", [
    ("future_steps = 1_000_000_000", f"between 1 and {MAX_STEPS}"),
    ("history_steps = 0", f"between 1 and {MAX_STEPS}"),
    ("context_offsets_s = [" + ", ".join(["0.0"] * 65) + "]", "at most 64"),
    ('future_fields = ["x", "speed"]', "unknown field"),
    ('ego_fields = ["heading"]', "unknown field"),
])
def test_contract_limits_are_contract_errors(tmp_path: Path, spec: str, message: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text(f'[mine]\nextends = "e2edriver"\n{spec}\n')
    with pytest.raises(ContractError, match=message):
        load_contracts(path)


def test_empty_hz_on_the_command_line_is_refused(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from tsfreq.cli import app

    result = CliRunner().invoke(app, ["build-manifest", "-d", "pave", "--hz", "", "--out", str(tmp_path / "m")])
    assert result.exit_code == 2 and "no frequency given" in result.output
    assert not (tmp_path / "m").exists()


# ---------------------------------------------------------------------------- yields


def test_a_partition_that_keeps_nothing_warns_and_strict_refuses(tmp_path: Path) -> None:
    contracts = tmp_path / "long.toml"
    contracts.write_text('[long]\nextends = "e2edriver"\nfuture_steps = 400\n')  # 100 s: longer than any scene
    options = BuildOptions("pave", [10.0], tmp_path / "m", models=["e2edriver", "long"], contracts_file=contracts)
    report = build_manifests(options)
    long_warnings = [w for w in report.warnings if "model=long" in w]
    assert len(long_warnings) == 2 and all("kept no anchor" in w and "future_short=" in w for w in long_warnings)
    assert not any("model=e2edriver" in w for w in report.warnings)
    before = sorted((tmp_path / "m").rglob("*"))
    options.strict = True
    with pytest.raises(LowYieldError, match="kept no anchor"):
        build_manifests(options)
    assert sorted((tmp_path / "m").rglob("*")) == before  # nothing published


def test_a_low_kept_share_warns_with_the_top_reasons() -> None:
    from tsfreq.manifests.builder import PartitionSummary

    parts = [PartitionSummary("p", "d", "m", "train", "10", 1, 100, "h", {"nonfinite_state": 90, "no_native_frame": 5,
                                                                         "future_short": 5})]
    (warning,) = yield_warnings(parts)
    assert "kept 1 of 96 anchors" in warning and "nonfinite_state=90" in warning
    assert "no_native_frame" not in warning  # Sample_f drops do not count against the data


def test_a_build_with_a_contracts_file_rebuilds_from_its_records(tmp_path: Path) -> None:
    from tsfreq.manifests.verify import verify_rebuild

    contracts = tmp_path / "mine.toml"
    contracts.write_text('[short]\nextends = "e2edriver"\nfuture_steps = 8\n')
    out = tmp_path / "m"
    build_manifests(BuildOptions("pave", [10.0], out, models=["short"], contracts_file=contracts))
    contracts.unlink()  # the file is gone: the sidecars' contract records are enough
    report = verify_rebuild(out)
    assert report.ok and report.checked == 2, report.failures
