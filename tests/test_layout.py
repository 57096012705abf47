"""The partition layout is formatted and parsed in one module, and the two agree."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tsfreq.errors import OptionError
from tsfreq.manifests.layout import (
    PARTITION_FILES,
    list_partitions,
    parse_partition,
    partition_out,
    partition_path,
    sort_key,
    timeline_rel,
)
from tsfreq.paths import SAFE_NAME

names = st.from_regex(SAFE_NAME, fullmatch=True)
"""Names that may become path parts (tsfreq.paths.SAFE_NAME: every other one is refused where it enters)."""
any_names = st.text(st.characters(blacklist_characters="/\n\r", blacklist_categories=("Cs",)), min_size=1, max_size=12)


@given(names, names, names, st.floats(min_value=0.01, max_value=1000, allow_nan=False))
def test_a_formatted_path_parses_back_to_its_keys(dataset: str, model: str, split: str, hz: float) -> None:
    rel = partition_path(dataset, model, split, hz)
    key = parse_partition(rel)
    assert (key.dataset, key.model, key.split) == (dataset, model, split)
    assert key.path == rel and abs(key.hz_value - hz) <= 1e-6 * max(1.0, hz)


@given(any_names, st.floats(min_value=0.01, max_value=1000, allow_nan=False))
def test_a_name_that_is_not_safe_never_becomes_a_partition_path(split: str, hz: float) -> None:
    if SAFE_NAME.match(split):
        assert parse_partition(partition_path("pave", "e2edriver", split, hz)).split == split
    else:
        with pytest.raises(OptionError, match="not a safe name"):
            partition_path("pave", "e2edriver", split, hz)


@pytest.mark.parametrize("rel", ["dataset=a/model=b/split=c", "dataset=a/model=b/split=c/hz=1/x", "a/b/c/d",
                                 "dataset=a/model=b/split=c/hz="])
def test_other_paths_are_not_partitions(rel: str) -> None:
    with pytest.raises(ValueError):
        parse_partition(rel)


def test_frequencies_sort_numerically_and_listing_needs_a_sidecar(tmp_path: Path) -> None:
    rels = [partition_path("d", "m", "train", hz) for hz in (20.0, 2.0, 7.5, 10.0)]
    for rel in rels:
        (tmp_path / rel).mkdir(parents=True)
        (tmp_path / rel / PARTITION_FILES[-1]).write_text("{}")
    (tmp_path / partition_path("d", "m", "val", 5.0)).mkdir(parents=True)  # no sidecar: not a partition
    assert list_partitions(tmp_path) == sorted(rels, key=sort_key)
    assert [r.rsplit("=", 1)[1] for r in list_partitions(tmp_path)] == ["2", "7.5", "10", "20"]
    assert partition_out(tmp_path / rels[0]) == tmp_path
    assert timeline_rel("pave") == "timeline/dataset=pave"
