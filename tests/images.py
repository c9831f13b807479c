"""Reading the shared data sets' images in tests."""

from __future__ import annotations

import cv2
import numpy as np


def read_image(path: str, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """The image at `path` (BGR, or as stored with IMREAD_UNCHANGED); fails the test if it cannot be read."""
    image = cv2.imread(path, flags)
    assert image is not None, path
    return image
