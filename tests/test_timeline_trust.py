"""User and stored timelines are validated as strictly as raw data.

User timelines (``--dataset timeline``): camera uris confined to the root, no null uris,
positive sizes and byte ranges, calibration shapes, trajectory time signs, a safe dataset
name. Stored timelines (``--timeline DIR``): index.json is not trusted: the file list,
hashes, counts, dataset and native rate are recomputed from the rows.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tsfreq.adapters import index_dataset
from tsfreq.errors import InputError, OptionError
from tsfreq.hashing import content_hash
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.sample_data import bundled_root
from tsfreq.timeline import write_index


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("export") / "timeline"
    write_index(index_dataset("pave", bundled_root("pave")), folder, {})
    return folder


@pytest.fixture(scope="module")
def stored_nuscenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("stored") / "out"
    build_manifests(BuildOptions("nuscenes", [2.0], out, models=["e2edriver"]))
    return out / "timeline/dataset=nuscenes"


def edit_rows(table: pa.Table, column: str, change: Any) -> pa.Table:
    rows = table[column].to_pylist()
    change(rows)
    index = table.schema.get_field_index(column)
    return table.set_column(index, table.schema.field(column), pa.array(rows, table.schema.field(column).type))


def first_camera(field: str, value: Any) -> Any:
    def change(rows: list[Any]) -> None:
        row = next(r for r in rows if r)
        row[0][field] = value
    return change


def first_calibration(field: str, value: Any) -> Any:
    def change(rows: list[Any]) -> None:
        row = next(r for r in rows if r)
        row[0][field] = value
    return change


def first_point(field: str, value: Any) -> Any:
    def change(rows: list[Any]) -> None:
        row = next(r for r in rows if r)
        row[-1][field] = value
    return change


CASES = {
    "uri climbs out": ("cameras", first_camera("uri", "../../../../etc/passwd"), "relative path inside"),
    "uri absolute": ("cameras", first_camera("uri", "/etc/passwd"), "relative path inside"),
    "uri with a backslash": ("cameras", first_camera("uri", "images\\..\\x.jpg"), "relative path inside"),
    "uri null": ("cameras", first_camera("uri", None), "without a uri"),
    "uri empty": ("cameras", first_camera("uri", ""), "relative path inside"),
    "negative width": ("cameras", first_camera("width", -5), "non-positive width"),
    "zero height": ("cameras", first_camera("height", 0), "non-positive height"),
    "negative byte offset": ("cameras", lambda rows: (first_camera("byte_offset", -1)(rows),
                                                      first_camera("byte_length", 10)(rows)), "negative byte_offset"),
    "half a byte range": ("cameras", first_camera("byte_offset", 10), "only one of"),
    "zero byte length": ("cameras", lambda rows: (first_camera("byte_offset", 0)(rows),
                                                  first_camera("byte_length", 0)(rows)), "non-positive byte_length"),
    "unknown role": ("cameras", first_camera("role", "roof"), "a role not in"),
    "2-value intrinsic": ("calibrations", first_calibration("intrinsic", [1.0, 2.0]), "intrinsic of other than 9"),
    "15-value extrinsic": ("calibrations", first_calibration("extrinsic", [0.0] * 15), "extrinsic of other than 16"),
    "past dt_s positive": ("past", first_point("dt_s", 0.5), "dt_s > 0"),
    "future dt_s negative": ("future", first_point("dt_s", -0.5), "dt_s <= 0"),
    "dataset climbs out": ("dataset", lambda rows: rows.__setitem__(slice(None), ["../x"] * len(rows)),
                           "not a safe name"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_user_timeline_is_held_to_the_native_rules(exported: Path, tmp_path: Path, case: str) -> None:
    column, change, words = CASES[case]
    table = pq.read_table(exported / "timeline.parquet")
    if column not in table.column_names or not any(table[column].to_pylist()):
        pytest.skip(f"the PAVE export has no {column}")
    path = tmp_path / "user" / "timeline.parquet"
    path.parent.mkdir()
    pq.write_table(edit_rows(table, column, change), path)
    with pytest.raises(InputError, match=words) as caught:
        index_dataset("timeline", path)
    assert (str(path) in str(caught.value) and "row " in str(caught.value)) or "dataset" in str(caught.value)


def test_the_export_itself_passes(exported: Path) -> None:
    assert index_dataset("timeline", exported / "timeline.parquet").timeline.num_rows > 0


# ---------------------------------------------------------------------------- stored timelines


def copy_of(folder: Path, tmp_path: Path) -> Path:
    target = tmp_path / "stored"
    shutil.copytree(folder, target)
    return target


def rewrite_index(folder: Path, change: Any) -> None:
    record = json.loads((folder / "index.json").read_text())
    change(record)
    (folder / "index.json").write_text(json.dumps(record))


def build_from(folder: Path, tmp_path: Path, dataset: str = "nuscenes", hz: float = 2.0) -> Any:
    return build_manifests(BuildOptions(dataset, [hz], tmp_path / "m", models=["e2edriver"], timeline=folder))


def test_files_removed_from_index_json_are_refused(stored_nuscenes: Path, tmp_path: Path) -> None:
    folder = copy_of(stored_nuscenes, tmp_path)
    rewrite_index(folder, lambda r: r.pop("files"))
    with pytest.raises(InputError, match="not listed with its sha256"):
        build_from(folder, tmp_path)
    assert not (tmp_path / "m" / "release.json").exists()


def test_rewritten_rows_with_the_sha256_updated_are_refused(stored_nuscenes: Path, tmp_path: Path) -> None:
    folder = copy_of(stored_nuscenes, tmp_path)
    table = pq.read_table(folder / "timeline.parquet")
    speed = table["speed"].to_pylist()
    speed[0] = (speed[0] or 0.0) + 1.0
    table = table.set_column(table.schema.get_field_index("speed"), table.schema.field("speed"),
                             pa.array(speed, table.schema.field("speed").type))
    pq.write_table(table, folder / "timeline.parquet")
    digest = hashlib.sha256((folder / "timeline.parquet").read_bytes()).hexdigest()
    rewrite_index(folder, lambda r: r["files"].__setitem__("timeline.parquet", digest))
    with pytest.raises(InputError, match="timeline_content_hash"):
        build_from(folder, tmp_path)


def test_a_relabelled_timeline_is_refused(stored_nuscenes: Path, tmp_path: Path) -> None:
    folder = copy_of(stored_nuscenes, tmp_path)
    rewrite_index(folder, lambda r: r.__setitem__("dataset", "pave"))
    with pytest.raises(InputError, match="relabelled"):
        build_from(folder, tmp_path, dataset="pave")


def test_a_forged_native_rate_is_refused(stored_nuscenes: Path, tmp_path: Path) -> None:
    folder = copy_of(stored_nuscenes, tmp_path)
    rewrite_index(folder, lambda r: r.__setitem__("native_rate_hz", 1000.0))
    with pytest.raises(InputError, match="native_rate_hz"):
        build_from(folder, tmp_path, hz=100.0)


@pytest.mark.parametrize("change", [
    lambda r: r.__setitem__("frames", "many"), lambda r: r.__setitem__("files", []),
    lambda r: r.__setitem__("options", {"index": 3}), lambda r: r.__setitem__("skipped", {"x": -1}),
    lambda r: r.__setitem__("native_rate_hz", None), lambda r: r.__setitem__("dataset", {"a": [[[]]]}),
])
def test_malformed_index_json_is_one_named_error(stored_nuscenes: Path, tmp_path: Path, change: Any) -> None:
    folder = copy_of(stored_nuscenes, tmp_path)
    rewrite_index(folder, change)
    with pytest.raises((InputError, OptionError), match=r"index\.json: field "):
        build_from(folder, tmp_path)


def test_deeply_nested_index_json_is_one_named_error(stored_nuscenes: Path, tmp_path: Path) -> None:
    folder = copy_of(stored_nuscenes, tmp_path)
    (folder / "index.json").write_text('{"fingerprint": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(InputError, match="nested deeper"):
        build_from(folder, tmp_path)


def test_the_untouched_stored_timeline_still_builds(stored_nuscenes: Path, tmp_path: Path) -> None:
    report = build_from(copy_of(stored_nuscenes, tmp_path), tmp_path)
    assert report.partitions and report.native_hz == pytest.approx(
        json.loads((stored_nuscenes / "index.json").read_text())["native_rate_hz"], rel=1e-5)
    assert content_hash(pq.read_table(stored_nuscenes / "timeline.parquet")) == json.loads(
        (stored_nuscenes / "index.json").read_text())["timeline_content_hash"]
