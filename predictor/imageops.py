"""Resizing shared by training, prediction and export (numpy + OpenCV only, no torch)."""
from __future__ import annotations

import cv2
import numpy as np


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an (H, W, 3) uint8 image to (height, width): area when shrinking, else bilinear."""
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    interp = cv2.INTER_AREA if h >= height and w >= width else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interp)


def resize_mask(mask: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an (H, W) mask (bool or uint8) to (height, width), nearest neighbour, as uint8."""
    m = np.asarray(mask).astype(np.uint8)
    if m.shape == (height, width):
        return m
    return cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST)
