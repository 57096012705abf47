"""Codebook headers are typed records: random JSON in any header field is a named CodebookError."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytest.importorskip("torch")

import pyarrow.parquet as pq

from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.training.autovla import codebook as cb

values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
                      lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner,
                                                                                  max_size=3), max_leaves=8)


@pytest.fixture(scope="module")
def book(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cbm")
    build_manifests(BuildOptions(dataset="pave", hz=[10.0], out=out, models=["autovla"]))
    part = out / "dataset=pave/model=autovla/split=train/hz=10"
    return cb.build_from_partitions([part], cb.BuildOptions(tokens=32)).save(
        tmp_path_factory.mktemp("cb") / "codebook.parquet")


def rewrite(book: Path, target: Path, header: Any) -> None:
    table = pq.read_table(book)
    pq.write_table(table.replace_schema_metadata({b"tsfreq.codebook": json.dumps(header).encode()}), target)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(["format", "tokens", "content_hash", "future_step_s", "sub_step_s", "box_m", "options",
                        "mode"]), values)
def test_any_header_value_is_loaded_or_refused_by_name(book: Path, tmp_path: Path, key: str, value: Any) -> None:
    header = json.loads(pq.read_schema(book).metadata[b"tsfreq.codebook"])
    header[key] = value
    target = tmp_path / "edited.parquet"
    rewrite(book, target, header)
    try:
        cb.load(target)
    except cb.CodebookError as exc:
        assert str(target) in str(exc)


def test_a_deeply_nested_header_is_a_named_error(book: Path, tmp_path: Path) -> None:
    target = tmp_path / "deep.parquet"
    table = pq.read_table(book)
    deep = b'{"options": ' + b"[" * 50_000 + b"]" * 50_000 + b"}"
    pq.write_table(table.replace_schema_metadata({b"tsfreq.codebook": deep}), target)
    with pytest.raises(cb.CodebookError, match="nested deeper"):
        cb.load(target)
