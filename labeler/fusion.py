"""Method step 12: fusing pixel labels, NaN meaning "unknown".

The paper: where the lidar label is known, l = mean(l_lidar, l_cam); beyond it, l_cam alone.
Generalised for the ablation (paper Table 1: C, H, G, H+G, C+H, C+G, C+H+G): ``fuse_labels``
takes any list of (H, W) pixel labels and returns, per pixel, the mean over the labels known
there.  Where none is known the rule is ``unknown`` (default 0.0: no evidence of road is
background, which is what thresholding and the CRF need; pass ``np.nan`` to keep it unknown).

``fusion_mode`` (config) chooses how a lidar and a camera label meet where both are known:
``"mean"`` (the paper, the default) or ``"confidence"``: a weighted mean in which the lidar
weighs |2 l_lidar - 1| (0 at 0.5, 1 at 0 or 1) and the camera a constant
``CONFIDENCE_CAMERA_WEIGHT`` (0.5), so a sure lidar label dominates and an unsure one defers
to the camera.  On the tuning seeds the two gave the same C+H+G+CRF IoU within 0.3 points
(docs/camera-tuning.md), so the paper's mean stays the default.  ``"camera-confidence"`` is
the mirror: the camera weighs ``CAMERA_CONFIDENCE_SCALE`` |2 l_cam - 1| +
``CAMERA_CONFIDENCE_FLOOR`` (0.1 where it is unsure, 2.1 where it is sure) against the
lidar's ``fusion_lidar_weight`` (1): a camera sure that a patch is not road outvotes a lidar
that calls a level shoulder road, and an unsure camera defers to the lidar
(docs/camera-tuning.md "Where the camera is sure").

How the components combine (the pipeline's job; this module gives the pieces):
* H, G, H+G are lidar-only: their per-point labels (H+G: mean(l_h, l_g) per point, step 9)
  are interpolated to one lidar pixel label (step 10), which is the only input here;
* C+H, C+G, C+H+G: ``fuse_labels([l_lidar, l_cam])`` with l_lidar from the chosen lidar
  components; note that C+H+G is mean(l_cam, mean(l_h, l_g)), not a mean of three.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .config import FUSION_MODES
CONFIDENCE_CAMERA_WEIGHT = 0.5
# "camera-confidence": the camera's weight a |2 l_cam - 1| + b against the lidar's w
CAMERA_CONFIDENCE_SCALE = 2.0
CAMERA_CONFIDENCE_FLOOR = 0.1


class FusionError(ValueError):
    """Bad labels or component names; the message names the input."""


def fuse_labels(labels: Sequence[np.ndarray | None], unknown: float = 0.0) -> np.ndarray:
    """Per-pixel mean of the known (non-NaN) labels; ``unknown`` where none is known.

    ``None`` entries (a component that produced nothing for this frame) are skipped.
    """
    arrs = [np.asarray(l, np.float32) for l in labels if l is not None]
    if not arrs:
        raise FusionError("labels: nothing to fuse (every label is None)")
    shape = arrs[0].shape
    if len(shape) != 2:
        raise FusionError(f"labels[0]: expected an (H, W) label, got shape {shape}")
    for i, a in enumerate(arrs[1:], 1):
        if a.shape != shape:
            raise FusionError(f"labels[{i}]: shape {a.shape} differs from labels[0] {shape}")
    stack = np.stack(arrs)
    known = ~np.isnan(stack)
    n = known.sum(axis=0)
    total = np.where(known, stack, 0.0).sum(axis=0, dtype=np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        fused = total / n
    return np.where(n > 0, fused, np.float32(unknown)).astype(np.float32)


def confidence_fusion(l_lidar: np.ndarray, l_cam: np.ndarray,
                      camera_weight: float = CONFIDENCE_CAMERA_WEIGHT,
                      unknown: float = 0.0) -> np.ndarray:
    """Where both are known: (w l_lidar + c l_cam) / (w + c), w = |2 l_lidar - 1|, c =
    ``camera_weight``; either one alone where only it is known; ``unknown`` where neither."""
    if not camera_weight > 0:
        raise FusionError(f"camera_weight: must be > 0, got {camera_weight}")

    def both(l0, c0):
        wl = np.abs(2.0 * l0 - 1.0)
        return (wl * l0 + np.float32(camera_weight) * c0) / (wl + np.float32(camera_weight))
    return _pairwise(l_lidar, l_cam, both, unknown)


def _pairwise(l_lidar, l_cam, both, unknown: float) -> np.ndarray:
    """``both(l_lidar, l_cam)`` where both are known (NaN read as 0.5 before masking), either
    one alone where only it is known, ``unknown`` where neither: the frame of a two-label rule."""
    ll = np.asarray(l_lidar, np.float32)
    lc = np.asarray(l_cam, np.float32)
    if ll.ndim != 2 or ll.shape != lc.shape:
        raise FusionError(f"labels: expected two (H, W) labels of one shape, got {ll.shape} and {lc.shape}")
    kl, kc = np.isfinite(ll), np.isfinite(lc)
    l0, c0 = np.where(kl, ll, 0.5), np.where(kc, lc, 0.5)
    out = np.where(kl & kc, both(l0, c0), np.where(kl, l0, np.where(kc, c0, np.float32(unknown))))
    return out.astype(np.float32)


def _lidar_weight(lidar_weight: float) -> np.float32:
    if not (np.isfinite(lidar_weight) and lidar_weight > 0):
        raise FusionError(f"fusion_lidar_weight: must be > 0, got {lidar_weight}")
    return np.float32(lidar_weight)


def weighted_fusion(l_lidar: np.ndarray, l_cam: np.ndarray, lidar_weight: float,
                    unknown: float = 0.0) -> np.ndarray:
    """Where both are known: (w l_lidar + l_cam) / (w + 1), w = ``lidar_weight`` (1: the
    paper's mean); either one alone where only it is known; ``unknown`` where neither."""
    w = _lidar_weight(lidar_weight)
    return _pairwise(l_lidar, l_cam, lambda l0, c0: (w * l0 + c0) / (w + 1), unknown)


def camera_confidence_fusion(l_lidar: np.ndarray, l_cam: np.ndarray, lidar_weight: float = 1.0,
                             unknown: float = 0.0) -> np.ndarray:
    """Where both are known: (w l_lidar + c l_cam) / (w + c), c = ``CAMERA_CONFIDENCE_SCALE``
    |2 l_cam - 1| + ``CAMERA_CONFIDENCE_FLOOR``, w = ``lidar_weight``; either one alone where
    only it is known; ``unknown`` where neither."""
    w = _lidar_weight(lidar_weight)

    def both(l0, c0):
        wc = np.float32(CAMERA_CONFIDENCE_SCALE) * np.abs(2.0 * c0 - 1.0) + np.float32(CAMERA_CONFIDENCE_FLOOR)
        return (w * l0 + wc * c0) / (w + wc)
    return _pairwise(l_lidar, l_cam, both, unknown)


def fuse_lidar_camera(l_lidar: np.ndarray | None, l_cam: np.ndarray | None,
                      unknown: float = 0.0, mode: str = "mean", lidar_weight: float = 1.0) -> np.ndarray:
    """Step 12 by ``mode``: ``"mean"`` (the paper: mean where both are known, either one
    alone where only it is: ``weighted_fusion``, at ``lidar_weight`` 1 the mean to the bit)
    or ``"confidence"`` (``confidence_fusion``) or ``"camera-confidence"``
    (``camera_confidence_fusion``, with ``lidar_weight``).  A ``None`` label (a component
    that is off or produced nothing) leaves the other alone."""
    if mode not in FUSION_MODES:
        raise FusionError(f"fusion_mode: must be one of {FUSION_MODES}, got {mode!r}")
    if l_lidar is None or l_cam is None:
        return fuse_labels([l_lidar, l_cam], unknown=unknown)
    if mode == "mean":  # at weight 1 the paper's mean, equal to fuse_labels to the bit
        return weighted_fusion(l_lidar, l_cam, lidar_weight, unknown=unknown)
    if mode == "camera-confidence":
        return camera_confidence_fusion(l_lidar, l_cam, lidar_weight, unknown=unknown)
    return confidence_fusion(l_lidar, l_cam, unknown=unknown)

