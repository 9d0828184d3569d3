"""What a plot test accepts as a picture."""

from __future__ import annotations

import struct
from pathlib import Path


def assert_png(path: Path) -> None:
    """A decodable PNG with some content (not one flat colour)."""
    from matplotlib.image import imread

    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    width, height = struct.unpack(">II", data[16:24])
    assert width > 100 and height > 100
    pixels = imread(path)
    assert pixels.shape[:2] == (height, width)
    assert pixels.std() > 0.01
