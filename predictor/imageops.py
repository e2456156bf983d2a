"""Resizing shared by training, prediction and export (numpy + OpenCV only, no torch).

The image rule is the ONNX contract's (``roadtrace.core.contract.resize_image``), so a model
is trained on frames resized exactly as the service and ``roadtrace predict`` resize them.
"""
from __future__ import annotations

import cv2
import numpy as np

from roadtrace.core.contract import resize_image  # noqa: F401  (the one resize rule)


def resize_mask(mask: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an (H, W) mask (bool or uint8) to (height, width), nearest neighbour, as uint8."""
    m = np.asarray(mask).astype(np.uint8)
    if m.shape == (height, width):
        return m
    return cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST)


def resize_soft(soft: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an (H, W) uint8 soft label (0..255) to (height, width): area when shrinking in
    both dimensions, else bilinear (the image rule, so a soft label stays a local average)."""
    s = np.asarray(soft, np.uint8)
    h, w = s.shape[:2]
    if (h, w) == (height, width):
        return s
    interp = cv2.INTER_AREA if h >= height and w >= width else cv2.INTER_LINEAR
    return cv2.resize(s, (width, height), interpolation=interp)
