"""One model's tree opens as one table, with its partition columns, in the ecosystem's readers.

The partition keys live in the path only (not in the files), and the drops and the
sidecar start with ``_``, so a reader pointed at ``OUT/dataset=D/model=M/`` sees the
manifest rows once, with ``split`` and ``hz`` from the path. Readers that list every file
of a folder (Polars, DuckDB, Hugging Face ``datasets``) take the glob of the manifest files.
Hugging Face ``datasets`` (5.2 here) reads no partition columns from paths and does not
skip ``_`` files in ``data_dir``: map its splits with ``data_files`` (one glob per split,
or per frequency).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tsfreq.manifests.builder import BuildOptions, build_manifests

MODEL_TREE = "dataset=pave/model=e2edriver"


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("readers") / "m"
    build_manifests(BuildOptions("pave", [2.0, 7.5, 10.0], out, models=["e2edriver", "autovla"]))
    build_manifests(BuildOptions("nuscenes", [2.0], out, models=["e2edriver"]))
    return out


@pytest.fixture(scope="module")
def expected(out: Path) -> dict[tuple[str, float], int]:
    """Rows per (split, hz) of the model tree, from the sidecars."""
    import json

    counts = {}
    for sidecar in (out / MODEL_TREE).glob("split=*/hz=*/_manifest.json"):
        record = json.loads(sidecar.read_text())
        counts[(record["partition"]["split"], float(record["partition"]["hz"]))] = record["rows"]
    assert len(counts) == 4 and all(counts.values())
    return counts


def counts_of(rows: list[tuple[str, float]]) -> dict[tuple[str, float], int]:
    found: dict[tuple[str, float], int] = {}
    for split, hz in rows:
        found[(str(split), float(hz))] = found.get((str(split), float(hz)), 0) + 1
    return found


def test_pyarrow_dataset_reads_the_model_tree(out: Path, expected: dict[tuple[str, float], int]) -> None:
    import pyarrow.dataset as ds

    table = ds.dataset(out / MODEL_TREE, format="parquet", partitioning="hive").to_table()
    assert table.column_names.count("hz") == 1 and table.column_names.count("split") == 1
    assert counts_of(list(zip(table["split"].to_pylist(), table["hz"].to_pylist(), strict=True))) == expected
    assert "reason" not in table.column_names  # the drops are not part of the table


def test_pandas_reads_the_model_tree_the_dataset_tree_and_a_leaf(out: Path,
                                                                 expected: dict[tuple[str, float], int]) -> None:
    import pandas as pd

    frame = pd.read_parquet(out / MODEL_TREE)
    assert counts_of(list(zip(frame["split"], frame["hz"].astype(float), strict=True))) == expected
    whole = pd.read_parquet(out / "dataset=pave")
    assert set(whole["model"].astype(str)) == {"e2edriver", "autovla"}
    leaf = pd.read_parquet(out / MODEL_TREE / "split=train/hz=10")
    assert len(leaf) == expected[("train", 10.0)]


def test_polars_reads_the_model_tree(out: Path, expected: dict[tuple[str, float], int]) -> None:
    import polars as pl

    frame = pl.read_parquet(f"{out / MODEL_TREE}/**/manifest.parquet", hive_partitioning=True)
    assert counts_of(list(zip(frame["split"], frame["hz"], strict=True))) == expected


def test_duckdb_reads_the_model_tree(out: Path, expected: dict[tuple[str, float], int]) -> None:
    import duckdb

    rows = duckdb.sql(f"SELECT split, hz FROM read_parquet('{out / MODEL_TREE}/**/manifest.parquet', "
                      "hive_partitioning = true)").fetchall()
    assert counts_of(rows) == expected


def test_hugging_face_datasets_reads_the_model_tree(out: Path, expected: dict[tuple[str, float], int],
                                                    tmp_path: Path) -> None:
    datasets = pytest.importorskip("datasets")

    tree = out / MODEL_TREE
    loaded = datasets.load_dataset(
        "parquet", cache_dir=str(tmp_path / "hf"),
        data_files={"train": f"{tree}/split=train/*/manifest.parquet", "val": f"{tree}/split=val/*/manifest.parquet"},
    )
    assert loaded["train"].num_rows == sum(n for (split, _), n in expected.items() if split == "train")
    assert loaded["val"].num_rows == expected[("val", 10.0)]
    one = datasets.load_dataset("parquet", cache_dir=str(tmp_path / "hf"),
                                data_files=str(tree / "split=train/hz=10/manifest.parquet"))
    assert one["train"].num_rows == expected[("train", 10.0)]


def test_hugging_face_data_dir_fails_on_the_underscore_files_as_the_readme_says(out: Path, tmp_path: Path) -> None:
    """README: ``load_dataset("parquet", data_dir=TREE)`` fails (``datasets`` reads ``_`` files); the
    ``data_files`` call above is the one to use. Should a ``datasets`` release skip them, this fails
    and the README's note is to be changed."""
    datasets = pytest.importorskip("datasets")

    with pytest.raises(Exception) as caught:
        datasets.load_dataset("parquet", cache_dir=str(tmp_path / "hf"), data_dir=str(out / MODEL_TREE))
    chain = []
    error: BaseException | None = caught.value
    while error is not None:
        chain.append(f"{type(error).__name__}: {error}")
        error = error.__cause__ or error.__context__
    assert type(caught.value).__name__ == "DatasetGenerationError", chain
    assert any("_manifest.json" in c or "_dropped.parquet" in c or "magic bytes" in c or "schema" in c.lower()
               for c in chain), chain
