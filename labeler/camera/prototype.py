"""Method step 11, first half: the road reference from the trajectory, kept across frames.

* ``trajectory_patches``: the trajectory mask (H, W) reduced to the backbone's patch grid.
  Rule: a patch counts as trajectory when at least ``min_fraction`` (default 0.5, "at least
  half") of its area lies inside the mask.  The fraction is the exact area average of the
  mask over the patch (``cv2.resize`` INTER_AREA, the grid convention of
  ``labeler.camera.registry``), so it also holds for non-integer patch sizes
  (1224 px / 87 patches).
* ``mean_prototype`` is the paper's f_proto: the mean of the trajectory patches' features.
  Alternatives the lead can measure (``scoring`` in ``labeler.camera.label``):
  ``kmeans_prototypes`` (several prototypes, spherical k-means) and ``knn_reference`` (the
  trajectory patches themselves, for a k-nearest-neighbour score).
* ``prototype_update`` is the paper's 200-patch rule as a pure function: the current frame's
  reference if it has at least ``min_feats`` trajectory patches, else the previous one (the
  last frame that had enough), else none.  ``PrototypeMemory`` carries the previous one
  along a sequence.
* ``min_feats_for_grid``: ``min_refrence_feats`` counts DINOv2 14-px patches of a 1224x400
  image (a 28 x 87 grid).  With another grid (efficientnet at stride 8 has ~8000 cells) the
  same *fraction of the image* is ``ceil(min_refrence_feats * h * w / (28 * 87))``; rule
  ``"count"`` keeps the raw number instead.
* ``reference_need``: the 200-rule as a *fallback*, not a switch (the paper: a frame with too
  few trajectory patches reuses the earlier reference).  A frame gives a fresh reference when
  it has at least ``min(need_200, max(min_patches, ceil(fraction * n_memory)))`` patches,
  ``n_memory`` being what the remembered reference was built from: the paper's scaled 200, or
  where the camera's grid or a narrow trajectory never reaches it, a good share of what this
  sequence's last reference had.  With nothing remembered (the first frame of a sequence)
  ``min_patches`` (a statistical floor, 16 by default) is enough, so whenever a trajectory
  covers a few patches the camera gives a label.  Rule ``"paper"`` keeps the old switch
  (need_200 always, else memory, else nothing).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..config import CAMERA_REFERENCE_RULES as REFERENCE_RULES, PROTOTYPE_SCORINGS as SCORINGS  # listed once, in config

PAPER_GRID = (28, 87)  # DINOv2 patch grid of the paper's 1224x400 input (14-px patches)
MIN_FEATS_RULES = ("fraction", "count")


class CameraLabelError(ValueError):
    """Bad input to the camera label: the message names the field."""


def patch_fraction(trajectory_mask: np.ndarray, grid_shape: tuple[int, int]) -> np.ndarray:
    """(h, w) float32: fraction of each patch's area inside the (H, W) mask."""
    m = np.asarray(trajectory_mask)
    if m.ndim != 2:
        raise CameraLabelError(f"trajectory_mask: expected (H, W), got shape {m.shape}")
    h, w = int(grid_shape[0]), int(grid_shape[1])
    if h < 1 or w < 1:
        raise CameraLabelError(f"grid_shape: expected positive (h, w), got {grid_shape}")
    if h > m.shape[0] or w > m.shape[1]:
        raise CameraLabelError(
            f"trajectory_mask: {m.shape} is smaller than the patch grid {(h, w)}"
        )
    return cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)


def trajectory_patches(
    trajectory_mask: np.ndarray, grid_shape: tuple[int, int], min_fraction: float = 0.5
) -> np.ndarray:
    """(h, w) bool: patches with at least ``min_fraction`` of their area in the mask."""
    if not 0 < min_fraction <= 1:
        raise CameraLabelError(f"min_fraction: must be in (0, 1], got {min_fraction}")
    return patch_fraction(trajectory_mask, grid_shape) >= min_fraction - 1e-6


def min_feats_for_grid(
    min_refrence_feats: int, grid_shape: tuple[int, int], rule: str = "fraction"
) -> int:
    """The trajectory-patch count that plays the role of the paper's 200 on this grid."""
    if rule not in MIN_FEATS_RULES:
        raise CameraLabelError(f"min_feats_rule: must be one of {MIN_FEATS_RULES}, got {rule!r}")
    if rule == "count":
        return int(min_refrence_feats)
    h, w = grid_shape
    return int(math.ceil(min_refrence_feats * (h * w) / (PAPER_GRID[0] * PAPER_GRID[1]) - 1e-9))


def reference_need(need_200: int, n_memory: int, rule: str = "relative", min_patches: int = 16,
                   fraction: float = 0.5) -> int:
    """Patches a frame needs for a fresh reference (``reference_need`` in the module doc).

    ``need_200``: the 200-rule on this grid (``min_feats_for_grid``); ``n_memory``: the patch
    count of the remembered reference (0: none yet).
    """
    if rule not in REFERENCE_RULES:
        raise CameraLabelError(f"camera_reference_rule: must be one of {REFERENCE_RULES}, got {rule!r}")
    if min_patches < 1:
        raise CameraLabelError(f"camera_min_patches: must be >= 1, got {min_patches}")
    if not 0 < fraction <= 1:
        raise CameraLabelError(f"camera_reference_fraction: must be in (0, 1], got {fraction}")
    need_200 = max(int(need_200), 1)
    if rule == "paper":
        return need_200
    if n_memory <= 0:
        return min(need_200, int(min_patches))
    return min(need_200, max(int(min_patches), int(math.ceil(fraction * n_memory - 1e-9))))


def _unit(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), eps)


def mean_prototype(traj_feats: np.ndarray) -> np.ndarray:
    """f_proto = mean of the trajectory features (N, D) -> (1, D)."""
    return traj_feats.mean(axis=0, keepdims=True, dtype=np.float64).astype(np.float32)


def kmeans_prototypes(traj_feats: np.ndarray, k: int = 4, iterations: int = 10) -> np.ndarray:
    """Spherical k-means over the unit trajectory features -> (k', D) unit centroids, k' <= k.

    Deterministic: farthest-point initialisation from the feature closest to the mean.
    Empty clusters are dropped.
    """
    x = _unit(np.asarray(traj_feats, np.float32))
    n = len(x)
    k = max(1, min(int(k), n))
    centres = [int(np.argmax(x @ _unit(x.mean(0))))]
    best = x @ x[centres[0]]
    for _ in range(1, k):
        nxt = int(np.argmin(best))
        centres.append(nxt)
        best = np.maximum(best, x @ x[nxt])
    c = x[centres].copy()
    for _ in range(iterations):
        assign = np.argmax(x @ c.T, axis=1)
        sums = np.zeros_like(c)
        np.add.at(sums, assign, x)
        counts = np.bincount(assign, minlength=len(c))
        keep = counts > 0
        c = _unit(sums[keep])
    return c.astype(np.float32)


def knn_reference(traj_feats: np.ndarray, max_reference: int = 4096) -> np.ndarray:
    """The unit trajectory features themselves (an even subsample of at most max_reference)."""
    x = _unit(np.asarray(traj_feats, np.float32))
    if len(x) > max_reference:
        idx = np.linspace(0, len(x) - 1, max_reference).round().astype(np.int64)
        x = x[idx]
    return x


def build_reference(traj_feats: np.ndarray, scoring: str = "prototype", kmeans_k: int = 4,
                    max_reference: int = 4096) -> np.ndarray:
    """The (K, D) reference the ``scoring`` compares every patch with."""
    if scoring == "prototype":
        return mean_prototype(traj_feats)
    if scoring == "kmeans":
        return kmeans_prototypes(traj_feats, k=kmeans_k)
    if scoring == "knn":
        return knn_reference(traj_feats, max_reference=max_reference)
    raise CameraLabelError(f"scoring: must be one of {SCORINGS}, got {scoring!r}")


def prototype_update(
    features: np.ndarray,
    patch_mask: np.ndarray,
    min_feats: int,
    previous: np.ndarray | None,
    scoring: str = "prototype",
    **reference_kw,
) -> tuple[np.ndarray | None, str, int]:
    """The 200-patch rule.

    features (h, w, D), patch_mask (h, w) bool.  Returns (reference (K, D) | None, source,
    n): source ``"current"`` (this frame has n >= min_feats trajectory patches), ``"memory"``
    (too few: the previous reference) or ``"none"`` (too few and nothing before).
    """
    f = np.asarray(features)
    pm = np.asarray(patch_mask, bool)
    if f.ndim != 3:
        raise CameraLabelError(f"features: expected (h, w, D), got shape {f.shape}")
    if pm.shape != f.shape[:2]:
        raise CameraLabelError(
            f"patch_mask: shape {pm.shape} differs from the feature grid {f.shape[:2]}"
        )
    n = int(pm.sum())
    if n >= max(int(min_feats), 1):
        return build_reference(f[pm], scoring, **reference_kw), "current", n
    if previous is not None:
        return previous, "memory", n
    return None, "none", n


@dataclass
class PrototypeMemory:
    """The reference of the last frame with enough trajectory patches, along a sequence."""

    min_feats: int = 200
    scoring: str = "prototype"
    kmeans_k: int = 4
    max_reference: int = 4096
    reference: np.ndarray | None = None
    n_reference: int = 0  # trajectory patches the remembered reference was built from

    def __post_init__(self):
        if self.scoring not in SCORINGS:
            raise CameraLabelError(f"scoring: must be one of {SCORINGS}, got {self.scoring!r}")
        if int(self.min_feats) < 0:
            raise CameraLabelError(f"min_refrence_feats: must be >= 0, got {self.min_feats}")

    def update(self, features: np.ndarray, patch_mask: np.ndarray,
               min_feats: int | None = None) -> tuple[np.ndarray | None, str, int]:
        """Feed one frame; returns what ``prototype_update`` does and remembers the result."""
        ref, source, n = prototype_update(
            features, patch_mask, self.min_feats if min_feats is None else min_feats,
            self.reference, self.scoring, **self._kw(),
        )
        if source == "current":
            self.reference = ref
            self.n_reference = n
        return ref, source, n

    def _kw(self) -> dict:
        if self.scoring == "kmeans":
            return {"kmeans_k": self.kmeans_k}
        if self.scoring == "knn":
            return {"max_reference": self.max_reference}
        return {}

    def reset(self) -> None:
        self.reference = None
        self.n_reference = 0
