"""The adapter base: one shared tail (splits, skips, fingerprint) behind every adapter."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from tsfreq.adapters import IndexOptions, index_dataset, input_fingerprint
from tsfreq.adapters.base import Adapter
from tsfreq.adapters.nuscenes_splits import MINI_TRAIN, MINI_VAL, devkit_split_lists, official_splits
from tsfreq.errors import InputError, OptionError
from tsfreq.sample_data import bundled_root
from tsfreq.sample_data import nuscenes as nuscenes_fixture
from tsfreq.sample_data import waymo as waymo_fixture

DATASETS = ("pave", "nuscenes", "waymo")


@pytest.fixture(scope="module")
def roots() -> dict[str, Path]:
    return {name: bundled_root(name) for name in DATASETS}


@pytest.mark.parametrize("dataset", DATASETS)
def test_every_adapter_is_an_adapter_with_a_typed_options_class(dataset: str) -> None:
    from tsfreq.adapters import adapter_module

    adapter = adapter_module(dataset).ADAPTER
    assert isinstance(adapter, Adapter) and adapter.name == dataset
    assert adapter.options_class.dataset == dataset and adapter.options_class.keys()


@pytest.mark.parametrize("dataset", DATASETS)
def test_input_fingerprint_is_the_one_the_index_records(dataset: str, roots: dict[str, Path]) -> None:
    result = index_dataset(dataset, roots[dataset])
    assert input_fingerprint(dataset, roots[dataset]) == result.fingerprint


def test_input_fingerprint_sees_an_edited_input(roots: dict[str, Path], tmp_path: Path) -> None:
    root = tmp_path / "pave"
    shutil.copytree(roots["pave"], root)
    before = input_fingerprint("pave", root)
    data = json.loads((root / "data.json").read_text())
    data[0]["driver_intent"] = 3
    (root / "data.json").write_text(json.dumps(data))
    assert input_fingerprint("pave", root)["data.json"] != before["data.json"]


# --------------------------------------------------------------------------- split files


def _scenes(dataset: str, root: Path) -> list[str]:
    return sorted(set(index_dataset(dataset, root).timeline["scene_id"].to_pylist()))


@pytest.mark.parametrize("dataset", DATASETS)
def test_split_file_unknown_split_name_is_named(dataset: str, roots: dict[str, Path], tmp_path: Path) -> None:
    scenes = _scenes(dataset, roots[dataset])
    path = tmp_path / "splits.json"
    path.write_text(json.dumps({"trian": scenes[1:], "val": scenes[:1]}))
    with pytest.raises(InputError, match=r"splits\.json: unknown split 'trian' \(did you mean 'train'\?\)"):
        index_dataset(dataset, roots[dataset], IndexOptions(split_file=path))


@pytest.mark.parametrize("dataset", DATASETS)
def test_split_file_without_a_present_scene_is_refused(dataset: str, roots: dict[str, Path], tmp_path: Path) -> None:
    path = tmp_path / "splits.toml"
    path.write_text('train = ["nope-1", "nope-2"]\nval = ["nope-3"]\n')
    with pytest.raises(InputError, match=r"splits\.toml: none of its 3 scenes is in this dataset"):
        index_dataset(dataset, roots[dataset], IndexOptions(split_file=path))


def test_split_file_with_an_empty_split_is_refused(roots: dict[str, Path], tmp_path: Path) -> None:
    scenes = _scenes("pave", roots["pave"])
    path = tmp_path / "splits.json"
    path.write_text(json.dumps({"train": scenes, "val": ["missing-scene"]}))
    with pytest.raises(InputError, match=r"split 'val' is empty for this dataset \(the file lists 1 scene"):
        index_dataset("pave", roots["pave"], IndexOptions(split_file=path))


def test_split_file_scenes_missing_from_the_dataset_are_a_counted_warning(
    roots: dict[str, Path], tmp_path: Path
) -> None:
    scenes = _scenes("waymo", roots["waymo"])
    path = tmp_path / "splits.json"
    path.write_text(json.dumps({"train": [*scenes[1:], "ghost-a", "ghost-b"], "val": scenes[:1]}))
    result = index_dataset("waymo", roots["waymo"], IndexOptions(split_file=path))
    assert any("2 listed scene(s) are not in this dataset" in note for note in result.notes)
    assert "scenes_not_in_split_file" not in result.skipped


# --------------------------------------------------------------------------- official splits


def test_nuscenes_mini_official_split(tmp_path: Path) -> None:
    root = nuscenes_fixture.generate(tmp_path / "nu", scenes=3, scene_seconds=2.0, images=False)
    path = root / "v1.0-mini" / "scene.json"
    scenes = json.loads(path.read_text())
    for record, name in zip(scenes, (MINI_TRAIN[0], MINI_VAL[0], "scene-9999"), strict=True):
        record["name"] = name
    path.write_text(json.dumps(scenes))
    result = index_dataset("nuscenes", root, IndexOptions(extra={"split": "official"}))
    splits = dict(zip(result.timeline["scene_id"].to_pylist(), result.timeline["split"].to_pylist(), strict=True))
    assert splits == {MINI_TRAIN[0]: "train", MINI_VAL[0]: "val"}
    assert result.skipped["scenes_not_in_split_file"] == 1
    assert set(result.poses["scene_id"].to_pylist()) == set(splits)  # type: ignore[index]
    default = index_dataset("nuscenes", root)  # the hash split stays the default
    assert default.timeline.num_rows > result.timeline.num_rows


def test_official_split_refusals(roots: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(OptionError, match=r"none of the 4 scenes .* is in the dataset's official split"):
        index_dataset("nuscenes", roots["nuscenes"], IndexOptions(extra={"split": "official"}))
    with pytest.raises(OptionError, match=r"official split leaves 'val' empty"):  # every shard is training*
        index_dataset("waymo", roots["waymo"], IndexOptions(extra={"split": "official"}))
    with pytest.raises(OptionError, match=r"--option split: 'mine' is not one of hash, official, auto"):
        index_dataset("waymo", roots["waymo"], IndexOptions(extra={"split": "mine"}))
    with pytest.raises(OptionError, match=r"--option split: not an option to the pave adapter"):
        index_dataset("pave", roots["pave"], IndexOptions(extra={"split": "official"}))
    root = waymo_fixture.generate(tmp_path / "w", sequences=1, seconds=2.0, shards=2)
    shard = sorted(root.glob("*.tfrecord*"))[1]
    shard.rename(shard.with_name(shard.name.replace("training", "validation")))
    with pytest.raises(InputError, match=r"has records in both training and validation shards"):
        index_dataset("waymo", root, IndexOptions(extra={"split": "official"}))


def test_trainval_lists_come_from_the_devkit_file_as_text(tmp_path: Path) -> None:
    module = tmp_path / "nuscenes" / "utils" / "splits.py"
    module.parent.mkdir(parents=True)
    module.write_text('import os  # never run\ntrain = ["scene-0001", "scene-0002"]\nval = \\\n    ["scene-0003"]\n')
    assert devkit_split_lists([str(tmp_path)]) == {"train": ["scene-0001", "scene-0002"], "val": ["scene-0003"]}
    found = official_splits("v1.0-trainval", [], [str(tmp_path)])
    assert found == {"scene-0001": "train", "scene-0002": "train", "scene-0003": "val"}
    shipped = official_splits("v1.0-trainval", [], [str(tmp_path / "empty")])  # no devkit: the shipped lists
    assert shipped is not None and len(shipped) == 850
    assert sum(v == "train" for v in shipped.values()) == 700 and shipped["scene-0003"] == "val"
    assert shipped["scene-0001"] == "train"
    module.write_text('train_detect = ["scene-0001"]\ntrain_track = ["scene-0002", "scene-0001"]\nval = ["scene-0003"]\n')
    assert devkit_split_lists([str(tmp_path)])["train"] == ["scene-0001", "scene-0002"]  # the devkit's own union
    assert official_splits("v1.0-test", []) is None


def test_auto_split_is_official_where_it_covers_the_inputs_and_says_so_otherwise(roots: dict[str, Path]) -> None:
    result = index_dataset("nuscenes", roots["nuscenes"], IndexOptions(extra={"split": "auto"}))
    assert any("official split does not cover" in n for n in result.notes)
    waymo = index_dataset("waymo", roots["waymo"], IndexOptions(extra={"split": "auto"}))
    assert any("official split does not cover" in n for n in waymo.notes)
