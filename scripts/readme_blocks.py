#!/usr/bin/env python3
"""The runnable fenced blocks of README.md, for the README test and the fresh-clone check.

A block runs unless the line before it is ``<!-- not-run: REASON -->``. With no
arguments, prints every runnable ``bash`` block; ``--section TITLE`` keeps the blocks
under the ``## TITLE`` heading only. No dependencies beyond the standard library, so a
fresh clone can use it before anything is installed.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

FENCE = re.compile(r"^```(\w+)\s*$")
SKIP = re.compile(r"^<!--\s*not-run:.*-->$")


def readme_blocks(text: str) -> list[tuple[str, str, int, str]]:
    """(language, code, first line number, section title) of each runnable ``bash``/``python`` block."""
    blocks: list[tuple[str, str, int, str]] = []
    lines = text.splitlines()
    section = ""
    previous = ""
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("## "):
            section = line[3:].strip()
        match = FENCE.match(line)
        if not match:
            if line.strip():
                previous = line.strip()
            i += 1
            continue
        language, start = match.group(1), i + 1
        end = start
        while end < len(lines) and lines[end].strip() != "```":
            end += 1
        if language in ("bash", "python") and not SKIP.match(previous):
            blocks.append((language, "\n".join(lines[start:end]) + "\n", start + 1, section))
        previous = "```"
        i = end + 1
    return blocks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", type=Path, default=Path(__file__).resolve().parents[1] / "README.md")
    parser.add_argument("--section", help="keep only the blocks under this '## ' heading")
    args = parser.parse_args()
    for language, code, _, section in readme_blocks(args.readme.read_text()):
        if language == "bash" and (args.section is None or section == args.section):
            sys.stdout.write(code)


if __name__ == "__main__":
    main()
