"""nuScenes' official scene splits (``--option split=official``), without the devkit at run time.

* ``v1.0-mini``: the devkit's ``mini_train`` (8 scenes) and ``mini_val`` (2 scenes), encoded
  here (they are facts of the release).
* ``v1.0-trainval``: the devkit's ``train`` (700 scenes: its ``train_detect`` and
  ``train_track``) and ``val`` (150 scenes), shipped with tsfreq as
  ``nuscenes_trainval_splits.json`` (facts of the release, taken from nuscenes-devkit 1.2.0),
  so no devkit is needed; when the devkit's ``nuscenes/utils/splits.py`` is on ``sys.path``
  its lists are read *as text* (parsed with :mod:`ast`, never imported) and used instead.
* other versions (``v1.0-test``): no train/val split.
"""

from __future__ import annotations

import ast
import json
import sys
from pathlib import Path

SHIPPED = Path(__file__).with_name("nuscenes_trainval_splits.json")
"""The release's trainval scene lists (``{"train": [...], "val": [...]}``)."""

MINI_TRAIN = (
    "scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094",
    "scene-1100",
)  # fmt: skip
MINI_VAL = ("scene-0103", "scene-0916")


def devkit_split_lists(search: list[str] | None = None) -> dict[str, list[str]] | None:
    """The list literals of the devkit's ``nuscenes/utils/splits.py``, found on ``sys.path``, or None."""
    for entry in search if search is not None else sys.path:
        path = Path(entry or ".") / "nuscenes" / "utils" / "splits.py"
        if not path.is_file():
            continue
        try:
            tree = ast.parse(path.read_text())
        except (OSError, SyntaxError, ValueError):
            return None
        lists: dict[str, list[str]] = {}
        for node in tree.body:
            if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
                try:
                    value = ast.literal_eval(node.value)
                except ValueError:
                    continue
                if isinstance(value, list) and all(isinstance(v, str) for v in value):
                    lists[node.targets[0].id] = value
        if "train" not in lists and "train_detect" in lists and "train_track" in lists:
            # the devkit computes train as sorted(set(train_detect + train_track)), which is not a literal
            lists["train"] = sorted(set(lists["train_detect"] + lists["train_track"]))
        return lists
    return None


def shipped_trainval() -> dict[str, list[str]]:
    """The trainval lists shipped with tsfreq."""
    data = json.loads(SHIPPED.read_text())
    return {"train": list(data["train"]), "val": list(data["val"])}


def official_splits(version: str, scene_names: list[str], search: list[str] | None = None) -> dict[str, str] | None:
    """scene name -> "train" / "val" for ``version`` (a ``v1.0-*`` folder name), or None if undefined."""
    del scene_names  # the lists are the release's; scenes absent from them are counted by the tail
    if version == "v1.0-mini":
        return {**dict.fromkeys(MINI_TRAIN, "train"), **dict.fromkeys(MINI_VAL, "val")}
    if version == "v1.0-trainval":
        lists = devkit_split_lists(search)
        if not lists or "train" not in lists or "val" not in lists:
            lists = shipped_trainval()
        return {**dict.fromkeys(lists["train"], "train"), **dict.fromkeys(lists["val"], "val")}
    return None
