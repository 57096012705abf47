"""Typed records: every JSON record tsfreq reads back is bounded and validated, never a traceback.

For each record kind (release.json, a sidecar, index.json, build.json, the lock), random
JSON values of random types and depths are put at random places of a real record, and the
reader must either accept the record or refuse it with one named error (``FILE: field X:
expected ..., got ...``). Deep nesting and oversized records are named errors too.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tsfreq.errors import InputError, OptionError, TsfreqError
from tsfreq.manifests.builder import BuildOptions, TimelineSource, build_manifests
from tsfreq.manifests.publish import LOCK_NAME, acquire_lock, lock_holder
from tsfreq.manifests.roots import recorded_build
from tsfreq.manifests.stats import load_folder
from tsfreq.manifests.verify import verify_hashes
from tsfreq.records import (
    MAX_DEPTH,
    IndexRecord,
    ReleaseRecord,
    SidecarRecord,
    check_record,
    load_json,
    read_record,
)

REPO = Path(__file__).resolve().parents[1]
TRAIN = "dataset=pave/model=e2edriver/split=train/hz=10"
PROFILE = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                          HealthCheck.too_slow])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**70), max_value=2**70) | st.floats(allow_nan=False)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("records") / "out"
    build_manifests(BuildOptions("pave", [10.0], out, models=["e2edriver"]))
    return out


def places(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key path inside a JSON value (the root excluded)."""
    found: list[tuple[Any, ...]] = []
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else []
    for key, child in items:
        found.append((*prefix, key))
        found += places(child, (*prefix, key))
    return found


def put(value: Any, where: tuple[Any, ...], new: Any) -> Any:
    copy = json.loads(json.dumps(value))
    target = copy
    for key in where[:-1]:
        target = target[key]
    target[where[-1]] = new
    return copy


def mutated(data: st.DataObject, record: Any) -> Any:
    where = data.draw(st.sampled_from(places(record)))
    return put(record, where, data.draw(json_values))


def fresh(built: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(built, out)
    return out


# ---------------------------------------------------------------------------- reader bounds


def test_deep_nesting_is_a_named_error_not_a_recursion_error(tmp_path: Path) -> None:
    for depth in (MAX_DEPTH + 1, 5000, 200_000):
        path = tmp_path / "deep.json"
        path.write_text("[" * depth + "]" * depth)
        with pytest.raises(InputError, match="nested deeper"):
            load_json(path)


def test_an_oversized_record_is_refused_before_parsing(tmp_path: Path) -> None:
    path = tmp_path / "big.json"
    path.write_text(json.dumps({"notes": ["x" * 1000] * 100}))
    with pytest.raises(InputError, match="larger than"):
        load_json(path, max_bytes=10_000)


def test_messages_name_the_file_the_field_and_what_was_expected(built: Path, tmp_path: Path) -> None:
    sidecar = json.loads((built / TRAIN / "_manifest.json").read_text())
    sidecar["rows"] = "170"
    with pytest.raises(InputError) as caught:
        check_record(SidecarRecord, sidecar, "x/_manifest.json")
    assert str(caught.value).startswith("x/_manifest.json: field rows: expected a valid integer, got str '170'")
    index = json.loads((built / "timeline/dataset=pave/index.json").read_text())
    del index["frames"]
    with pytest.raises(InputError, match=r"index.json: field frames: expected a value, got nothing"):
        check_record(IndexRecord, index, "index.json")
    with pytest.raises(InputError, match="expected a JSON object, got list"):
        check_record(ReleaseRecord, [], "release.json")


@settings(max_examples=200, deadline=None)
@given(json_values)
def test_any_json_value_is_a_record_or_a_named_error(value: Any) -> None:
    for model in (ReleaseRecord, SidecarRecord, IndexRecord):
        try:
            check_record(model, value, "r.json")
        except InputError as exc:
            assert str(exc).startswith("r.json: ")


# ---------------------------------------------------------------------------- each record kind, in use


@PROFILE
@given(st.data())
def test_a_mutated_release_json_fails_verify_by_name(built: Path, tmp_path: Path, data: st.DataObject) -> None:
    out = fresh(built, tmp_path)
    record = json.loads((out / "release.json").read_text())
    (out / "release.json").write_text(json.dumps(mutated(data, record)))
    report = verify_hashes(out)  # never a traceback: failures (or, for a valid change, a byte mismatch)
    assert not report.ok


@PROFILE
@given(st.data())
def test_a_mutated_sidecar_fails_verify_and_stats_by_name(built: Path, tmp_path: Path, data: st.DataObject) -> None:
    out = fresh(built, tmp_path)
    path = out / TRAIN / "_manifest.json"
    path.write_text(json.dumps(mutated(data, json.loads(path.read_text()))))
    assert not verify_hashes(out).ok
    with pytest.raises(TsfreqError):
        load_folder(out)  # the sidecar's sha256 no longer matches: a named VerifyError


@PROFILE
@given(st.data())
def test_a_mutated_sidecar_with_its_sha256_updated_is_still_named(built: Path, tmp_path: Path,
                                                                  data: st.DataObject) -> None:
    out = fresh(built, tmp_path)
    path = out / TRAIN / "_manifest.json"
    path.write_text(json.dumps(mutated(data, json.loads(path.read_text()))))
    release = json.loads((out / "release.json").read_text())
    for entry in release["partitions"]:
        if entry["path"] == TRAIN:
            entry["files"]["_manifest.json"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (out / "release.json").write_text(json.dumps(release))
    with contextlib.suppress(TsfreqError):  # a named error, or a folder whose sidecar reads
        load_folder(out)
    assert not verify_hashes(out).ok


@PROFILE
@given(st.data())
def test_a_mutated_index_json_is_refused_as_a_stored_timeline(built: Path, tmp_path: Path,
                                                              data: st.DataObject) -> None:
    out = fresh(built, tmp_path)
    folder = out / "timeline/dataset=pave"
    record = json.loads((folder / "index.json").read_text())
    (folder / "index.json").write_text(json.dumps(mutated(data, record)))
    options = BuildOptions("pave", [10.0], tmp_path / "o2", models=["e2edriver"], timeline=folder)
    with contextlib.suppress(InputError, OptionError):  # only named errors may come out
        TimelineSource.stored(folder, options)
    assert not verify_hashes(out).ok


@PROFILE
@given(st.data())
def test_a_mutated_build_json_is_named(built: Path, tmp_path: Path, data: st.DataObject) -> None:
    out = fresh(built, tmp_path)
    path = out / "timeline/dataset=pave/build.json"
    path.write_text(json.dumps(mutated(data, json.loads(path.read_text()))))
    try:
        recorded_build(out, "pave")
    except InputError as exc:
        assert "build.json" in str(exc)
    assert not verify_hashes(out).ok


@PROFILE
@given(st.data())
def test_a_mutated_lock_never_crashes_the_next_writer(tmp_path: Path, data: st.DataObject) -> None:
    out = tmp_path / "lock-out"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    record = {"pid": 999_999_999, "host": "elsewhere", "started": "now", "command": "index", "token": "t",
              "argv": ["tsfreq"]}
    (out / LOCK_NAME).write_text(json.dumps(mutated(data, record)))
    holder = lock_holder(out)
    assert holder is None or isinstance(holder, dict)
    try:
        acquire_lock(out).release()
    except TsfreqError as exc:
        assert str(out) in str(exc)


def test_the_cli_names_a_malformed_record(built: Path, tmp_path: Path) -> None:
    out = fresh(built, tmp_path)
    path = out / TRAIN / "_manifest.json"
    sidecar = json.loads(path.read_text())
    sidecar["dropped_by_reason"] = {"x": [[[[]]]]}
    path.write_text(json.dumps(sidecar))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for args, code in ((["verify", str(out)], 1), (["stats", str(out)], 1),
                       (["build-manifest", "-d", "pave", "--hz", "10", "-m", "autovla", "--out", str(out),
                         "--quiet"], 2)):
        result = subprocess.run([sys.executable, "-m", "tsfreq", *args], capture_output=True, text=True, env=env,
                                cwd=tmp_path, timeout=300)
        assert result.returncode == code, (args, result.stderr)
        assert "Traceback" not in result.stderr and "internal error" not in result.stderr
        assert "_manifest.json" in result.stderr + result.stdout


def test_read_record_returns_the_plain_value(built: Path) -> None:
    value = read_record(built / "release.json", ReleaseRecord)
    assert value == json.loads((built / "release.json").read_text())
