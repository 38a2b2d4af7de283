"""Test support: a PNG is real when it is valid, of some size and not a single colour."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import image as mpimg


def assert_real_png(path: Path, min_bytes: int = 8000) -> None:
    """A valid PNG of at least ``min_bytes`` whose pixels are not all one colour."""
    assert path.is_file(), path
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    assert path.stat().st_size >= min_bytes, (path, path.stat().st_size)
    pixels = mpimg.imread(path)
    assert pixels.ndim == 3 and np.ptp(pixels[..., :3]) > 0.5, path
