"""The one JPEG header parser (tsfreq.jpeg): sizes, fill bytes, and its two failure forms."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from tsfreq.jpeg import jpeg_file_size, jpeg_size


def _jpeg(width: int, height: int) -> bytes:
    ok, data = cv2.imencode(".jpg", np.zeros((height, width, 3), np.uint8))
    assert ok
    return bytes(data)


def test_size_from_the_frame_header() -> None:
    assert jpeg_size(_jpeg(320, 200)) == (320, 200)
    assert jpeg_size(memoryview(_jpeg(17, 9))) == (17, 9)


def test_fill_bytes_before_a_marker_are_skipped() -> None:
    data = _jpeg(64, 48)
    padded = data[:2] + b"\xff\xff\xff" + data[2:]  # FF fill bytes before the next marker
    assert jpeg_size(padded) == (64, 48)


@pytest.mark.parametrize("data", [b"", b"\x00\x01\x02\x03", b"\xff\xd8\x00\x00\x00", b"\xff\xd8\xff\xda\x00\x02"])
def test_bytes_without_a_frame_header_raise(data: bytes) -> None:
    with pytest.raises(ValueError):
        jpeg_size(data)


def test_file_form_returns_none_for_what_it_cannot_read(tmp_path: Path) -> None:
    good = tmp_path / "a.jpg"
    good.write_bytes(_jpeg(40, 30))
    assert jpeg_file_size(good) == (40, 30)
    bad = tmp_path / "b.jpg"
    bad.write_bytes(b"not a jpeg")
    assert jpeg_file_size(bad) is None
    assert jpeg_file_size(tmp_path / "missing.jpg") is None
    truncated = tmp_path / "c.jpg"
    truncated.write_bytes(_jpeg(40, 30)[:10])
    assert jpeg_file_size(truncated) is None
