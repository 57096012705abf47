"""The fast paths of nuScenes indexing give exactly what the plain ones give.

Covered: the input digest (BLAKE3 where installed, SHA-256 otherwise, named in the
fingerprint, so reuse never mistakes one for the other); the index writer, which writes and
hashes the timeline and the poses on two threads.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tsfreq.adapters import IndexOptions, input_fingerprint
from tsfreq.adapters import base as adapter_base
from tsfreq.adapters.nuscenes import index_dataset
from tsfreq.hashing import content_hash
from tsfreq.io import file_sha256
from tsfreq.sample_data import nuscenes as nuscenes_fixture
from tsfreq.timeline import write_index


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return nuscenes_fixture.generate(tmp_path_factory.mktemp("nuscenes"), scenes=3, scene_seconds=4.0)


def test_file_digest_is_blake3_where_installed_else_sha256(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "data.bin"
    data = bytes(range(256)) * 40_000  # several 4 MiB blocks
    path.write_bytes(data)
    try:
        import blake3
    except ImportError:
        assert adapter_base.digest_name() == "sha256"
    else:
        assert adapter_base.digest_name() == "blake3"
        assert adapter_base.file_digest(path) == blake3.blake3(data).hexdigest()
        empty = tmp_path / "empty"
        empty.write_bytes(b"")
        assert adapter_base.file_digest(empty) == blake3.blake3(b"").hexdigest()
    monkeypatch.setitem(sys.modules, "blake3", None)  # as if not installed
    assert adapter_base.digest_name() == "sha256"
    assert adapter_base.file_digest(path) == hashlib.sha256(data).hexdigest()


def test_fingerprint_names_its_hash_and_matches_the_cheap_one(root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    result = index_dataset(root, IndexOptions())
    assert result.fingerprint == input_fingerprint("nuscenes", root, IndexOptions())
    algorithm = adapter_base.digest_name()
    for entry in [*result.fingerprint["tables"].values(), result.fingerprint["can_bus"]]:
        assert algorithm in entry and len(entry[algorithm]) == 64
    monkeypatch.setitem(sys.modules, "blake3", None)
    fallback = input_fingerprint("nuscenes", root, IndexOptions())
    assert all("sha256" in entry for entry in fallback["tables"].values())
    if algorithm != "sha256":  # a fingerprint taken with the other hash never compares equal
        assert fallback != result.fingerprint


def test_index_writer_records_what_it_wrote(root: Path, tmp_path: Path) -> None:
    result = index_dataset(root, IndexOptions())
    record = write_index(result, tmp_path / "timeline", {"index": {}})
    folder = tmp_path / "timeline"
    assert record == json.loads((folder / "index.json").read_text())
    assert record["timeline_content_hash"] == content_hash(result.timeline)
    assert record["timeline_content_hash"] == content_hash(pq.read_table(folder / "timeline.parquet"))
    assert result.poses is not None
    assert record["poses_content_hash"] == content_hash(pq.read_table(folder / "poses.parquet"))
    assert record["files"] == {name: file_sha256(folder / name) for name in ("timeline.parquet", "poses.parquet")}
    again = write_index(result, tmp_path / "again", {"index": {}})
    assert again == record
    for name in ("timeline.parquet", "poses.parquet", "index.json"):
        assert (folder / name).read_bytes() == (tmp_path / "again" / name).read_bytes()
