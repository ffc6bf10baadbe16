"""Frame resizing shared by training and the edge, so a policy sees the same pixels in both."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from PIL import Image


def resize_frame(image: NDArray[np.uint8], width_px: int, height_px: int) -> NDArray[np.uint8]:
    """``image`` (H, W, 3) uint8 resized to (height_px, width_px, 3) with Pillow's bilinear filter
    (antialiased when shrinking); returned as is when it already has that size."""
    if image.shape[0] == height_px and image.shape[1] == width_px:
        return image
    resized = Image.fromarray(image).resize((width_px, height_px), Image.Resampling.BILINEAR)
    return np.asarray(resized, dtype=np.uint8)
