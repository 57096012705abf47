"""Split membership: from a user's split file, or deterministically from a hash of the scene id.

The default is a pure function of the scene id, so adding or removing scenes never moves
another scene between splits: a scene goes to ``val`` when the first 8 bytes of
sha256(scene_id), read as a fraction of 2**64, fall below ``val_fraction``. Only when that
rule would leave ``val`` empty (tiny datasets) does the scene with the smallest hash go to
``val`` instead, so that a validation set always exists.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import sys
from collections.abc import Iterable
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from tsfreq.errors import InputError, OptionError

SPLITS = ("train", "val")
"""The split names the operators build (a split file may use only these)."""


def scene_hash_fraction(scene_id: str) -> float:
    digest = hashlib.sha256(scene_id.encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def default_splits(scene_ids: Iterable[str], val_fraction: float = 0.2) -> dict[str, str]:
    if not 0.0 <= val_fraction < 1.0:
        raise OptionError(f"--val-fraction: {val_fraction} is not in [0, 1)")
    scenes = sorted(set(scene_ids))
    fractions = {s: scene_hash_fraction(s) for s in scenes}
    splits = {s: ("val" if fractions[s] < val_fraction else "train") for s in scenes}
    if val_fraction > 0 and len(scenes) >= 2 and "val" not in splits.values():
        splits[min(scenes, key=lambda s: fractions[s])] = "val"
    return splits


def read_split_file(path: Path) -> dict[str, str]:
    """Read ``{split: [scene, ...]}`` from a JSON or TOML file into ``{scene: split}``."""
    if not path.is_file():
        raise InputError(f"{path}: split file not found")
    try:
        text = path.read_text()
        raw = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{path}: not a valid split file ({exc})") from exc
    if not isinstance(raw, dict):
        raise InputError(f"{path}: expected a mapping of split name to a list of scene names")
    membership: dict[str, str] = {}
    for split, scenes in raw.items():
        if split not in SPLITS:
            close = difflib.get_close_matches(str(split), SPLITS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"{path}: unknown split {split!r}{hint}; split names are {', '.join(SPLITS)}")
        if not isinstance(scenes, list) or not all(isinstance(s, str) for s in scenes):
            raise InputError(f"{path}: split {split!r} must be a list of scene names")
        for scene in scenes:
            if scene in membership and membership[scene] != split:
                raise InputError(f"{path}: scene {scene!r} is listed in both {membership[scene]!r} and {split!r}")
            membership[scene] = split
    return membership


def assign_splits(
    scene_ids: Iterable[str], split_file: Path | None = None, val_fraction: float = 0.2
) -> tuple[dict[str, str], list[str]]:
    """Return ({scene: split}, scenes that the split file does not list).

    Scenes missing from a split file are returned separately so that the adapter can
    count and report them rather than silently dropping or guessing.
    """
    scenes = sorted(set(scene_ids))
    if split_file is None:
        return default_splits(scenes, val_fraction), []
    listed = read_split_file(split_file)
    assigned = {s: listed[s] for s in scenes if s in listed}
    return assigned, [s for s in scenes if s not in listed]


def check_split_assignment(path: Path, scenes: list[str], membership: dict[str, str]) -> list[str]:
    """Refuse a split file that leaves train or val empty for these scenes; warn about unknown scenes.

    Returns notes (warnings with counts) for scenes the file lists that the dataset lacks.
    """
    listed = read_split_file(path)
    present = set(scenes)
    missing = sorted(s for s in listed if s not in present)
    if listed and len(missing) == len(listed):
        raise InputError(
            f"{path}: none of its {len(listed)} scenes is in this dataset (first: {missing[:3]}); "
            f"the dataset's scenes look like {sorted(present)[:3]}"
        )
    for split in SPLITS:
        if split not in membership.values():
            named = sum(1 for s in listed.values() if s == split)
            raise InputError(
                f"{path}: split {split!r} is empty for this dataset "
                f"(the file lists {named} scene(s) for it, none of them present)"
            )
    if missing:
        return [f"split file {path.name}: {len(missing)} listed scene(s) are not in this dataset "
                f"(first: {missing[:3]})"]
    return []
