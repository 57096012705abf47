#!/usr/bin/env python3
"""Refresh tests/durations.json from a full run's JUnit XML (the fast lane's ``slow`` marks).

Usage: ``.venv/bin/python -m pytest -m "" --junitxml=/tmp/junit.xml`` then
``python3 scripts/test_durations.py /tmp/junit.xml``. Only tests of at least 0.5 s are
kept (rounded to 0.1 s), so the file stays small and its diff readable; a test missing
from it counts as fast.
"""

from __future__ import annotations

import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

KEEP_S = 0.5


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    tree = ET.parse(argv[1])
    durations: dict[str, float] = {}
    for case in tree.iter("testcase"):
        seconds = float(case.get("time", "0"))
        if seconds >= KEEP_S:
            durations[f"{case.get('classname')}::{case.get('name')}"] = round(seconds, 1)
    target = Path(__file__).resolve().parents[1] / "tests" / "durations.json"
    target.write_text(json.dumps(dict(sorted(durations.items())), indent=1) + "\n")
    print(f"{target}: {len(durations)} tests of >= {KEEP_S} s, {sum(durations.values()):.0f} s in all")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
