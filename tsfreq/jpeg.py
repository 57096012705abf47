"""JPEG headers: the image size from the start-of-frame marker, without decoding.

The one parser of JPEG marker segments in tsfreq: the PAVE adapter reads image sizes
with it when indexing, the training frame reader checks decoded sizes against it. It
skips fill bytes (``FF FF``) and parameterless markers, and stops at the start of scan.
"""

from __future__ import annotations

import os

SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
"""Start-of-frame markers (baseline, progressive, lossless, ...); C4/C8/CC are DHT, JPG, DAC."""

HEADER_BYTES = 65536
"""How much of a file :func:`jpeg_file_size` reads: a frame header lies past the APP segments."""


def jpeg_size(data: bytes | memoryview) -> tuple[int, int]:
    """(width, height) from a JPEG's start-of-frame marker; ValueError if there is none."""
    view = memoryview(data)
    if len(view) < 4 or view[0] != 0xFF or view[1] != 0xD8:
        raise ValueError("not a JPEG (no start-of-image marker)")
    pos = 2
    while pos + 4 <= len(view):
        if view[pos] != 0xFF:
            raise ValueError(f"corrupt JPEG header at byte {pos}")
        marker = view[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        length = (view[pos + 2] << 8) | view[pos + 3]
        if marker in SOF_MARKERS:
            if pos + 9 > len(view):
                break
            height = (view[pos + 5] << 8) | view[pos + 6]
            width = (view[pos + 7] << 8) | view[pos + 8]
            return width, height
        if marker == 0xDA:  # start of scan before any frame header
            break
        pos += 2 + length
    raise ValueError("corrupt JPEG header (no start-of-frame marker)")


def jpeg_file_size(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """(width, height) of the JPEG file at ``path`` from its first :data:`HEADER_BYTES`;
    None when it cannot be read or carries no frame header there (the caller counts it)."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(HEADER_BYTES)
    except OSError:
        return None
    try:
        return jpeg_size(head)
    except ValueError:
        return None
