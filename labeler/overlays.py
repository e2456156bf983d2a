"""Pictures a person judges a label by.

One overlay per frame, two panels stacked:

* top: the image with the fused label as a heat map (blue = background, red = road), the final
  mask's outline in white, and the trajectory polygon (wheel points, green);
* bottom: the image with the lidar points coloured by their lidar label (red = road,
  blue = not road, grey = unknown), the pixel lidar label's known region dimmed outside.
"""
from __future__ import annotations

import cv2
import numpy as np


def heat(values: np.ndarray) -> np.ndarray:
    """Map [0, 1] values to RGB (blue -> red); NaN -> black."""
    v = np.nan_to_num(np.clip(values, 0, 1), nan=0.0)
    bgr = cv2.applyColorMap(np.round(v * 255).astype(np.uint8), cv2.COLORMAP_JET)
    rgb = bgr[..., ::-1].copy()
    rgb[np.isnan(values)] = 0
    return rgb


def blend(image: np.ndarray, colour: np.ndarray, alpha: float) -> np.ndarray:
    return cv2.addWeighted(image, 1 - alpha, colour, alpha, 0)


def draw_points(img: np.ndarray, uv: np.ndarray, values: np.ndarray, radius: int = 2) -> np.ndarray:
    """Dots at pixel positions ``uv`` coloured by ``values`` in [0, 1] (NaN grey)."""
    out = img.copy()
    h, w = out.shape[:2]
    ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    uv, values = uv[ok], values[ok]
    colours = heat(values.reshape(-1, 1)).reshape(-1, 3)
    colours[~np.isfinite(values)] = (150, 150, 150)
    if radius <= 1:
        out[uv[:, 1].astype(int), uv[:, 0].astype(int)] = colours
        return out
    # cv2.circle per point would be a Python loop; stamp a disc with a dilation instead.
    layer = np.zeros_like(out)
    hit = np.zeros((h, w), np.uint8)
    iu, iv = uv[:, 0].astype(int), uv[:, 1].astype(int)
    layer[iv, iu] = colours
    hit[iv, iu] = 255
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius - 1, 2 * radius - 1))
    layer = cv2.dilate(layer, k)
    hit = cv2.dilate(hit, k)
    out[hit > 0] = layer[hit > 0]
    return out


def draw_polyline(img: np.ndarray, pts: np.ndarray, colour, closed=False, thickness=2) -> np.ndarray:
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 2:
        return img
    return cv2.polylines(img, [np.round(pts).astype(np.int32)], closed, colour, thickness, cv2.LINE_AA)


def mask_outline(mask: np.ndarray) -> np.ndarray:
    m = mask.astype(np.uint8)
    return (cv2.dilate(m, np.ones((3, 3), np.uint8)) - m) > 0


def render_overlay(frame, labels) -> np.ndarray:
    """(2H, W, 3) RGB overlay of a frame's labels (see the module docstring)."""
    img = frame.image
    top = blend(img, heat(labels.soft), 0.45)
    top[mask_outline(labels.mask)] = (255, 255, 255)
    if labels.trajectory_polygon_uv is not None and len(labels.trajectory_polygon_uv) >= 3:
        top = draw_polyline(top, labels.trajectory_polygon_uv, (0, 255, 0), closed=True)
    bottom = img.copy()
    if labels.lidar is not None:
        unknown = np.isnan(labels.lidar)
        bottom[unknown] = (bottom[unknown] * 0.55).astype(np.uint8)
    if labels.points_uv is not None and len(labels.points_uv):
        bottom = draw_points(bottom, labels.points_uv, labels.points_label)
    if labels.wheel_uv is not None:
        for side in labels.wheel_uv:
            bottom = draw_polyline(bottom, side, (0, 255, 0), thickness=2)
    return np.concatenate([top, bottom], axis=0)
