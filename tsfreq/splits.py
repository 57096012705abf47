"""Split membership: from a user's split file, or deterministically from a hash of the scene id.

The default is a pure function of the scene id, so adding or removing scenes never moves
another scene between splits: a scene goes to ``val`` when the first 8 bytes of
sha256(scene_id), read as a fraction of 2**64, fall below ``val_fraction``. Only when that
rule would leave ``val`` empty (tiny datasets) does the scene with the smallest hash go to
``val`` instead, so that a validation set always exists.
"""

from __future__ import annotations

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
