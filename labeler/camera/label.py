"""Method step 11, second half: the camera label l_cam.

    C_i      = cos(f_i, f_proto)
    C_norm_i = C_i / max_j C_j                         (max over the frame's patches)
    l_cam_i  = exp(-(1 - C_norm_i)^2 / sigma_C^2)       sigma_C = camera_label_std (0.6)

then bilinear upsampling of the patch label to the image (``cv2.resize`` INTER_LINEAR: patch
centres land on ((c + 0.5) W / w - 0.5, (r + 0.5) H / h - 0.5), borders clamp).

``scoring`` chooses C_i: ``"prototype"`` (the paper: cosine to the mean trajectory feature),
``"kmeans"`` (max cosine to k spherical k-means prototypes of the trajectory patches) or
``"knn"`` (mean cosine to the ``knn_k`` most similar trajectory patches).  The normalisation
and the exponential are the same for all three.

``"discriminant"`` (the default, ``labeler.camera.discriminant``) replaces both: a per-frame
ridge regression between positive patches (trajectory + confident lidar road) and negative
ones (confident lidar background + the top rows), l_cam = sigmoid(4 s).  It needs the frame's
lidar pixel label (``lidar=`` of ``label_from_features``); without one only the trajectory is
positive and the top rows negative.  Its 200-rule counts the positive patches; the model of
the last frame that had enough is remembered like the prototype.

The 200-rule is a fallback, not a switch (``prototype.reference_need``, config
``camera_reference_rule``): a frame refits when it has the paper's scaled 200 positives, or at
least ``camera_reference_fraction`` of what the remembered reference was built from, or, with
nothing remembered yet, ``camera_min_patches``.  So the first frame of a sequence, a narrow
trajectory, a small image or a coarse grid still give a label whenever the trajectory covers a
few patches.

If the frame's maximum similarity is not positive (possible only with a remembered
reference) C is left unnormalised, so nothing looks like road.  A frame without any
reference (too few trajectory patches and none before) gets an all-NaN label: unknown.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from roadtrace.core.components import GRADIENT

from ..config import CAMERA_SCORINGS, EFFICIENTNET_LITE_VARIANTS  # listed once, in config
from .discriminant import (
    appearance_filter,
    discriminant_label,
    height_positives,
    side_negatives,
    fit_discriminant,
    lidar_negative_filter,
    patch_label as lidar_patch_label,
    fit_samples,
    patch_samples,
    ridge_score,
    training_patches,
    trajectory_check,
    trajectory_corridor,
)
from .prototype import (
    MIN_FEATS_RULES,
    SCORINGS,
    CameraLabelError,
    PrototypeMemory,
    min_feats_for_grid,
    patch_fraction,
    reference_need,
    trajectory_patches,
)



def cosine_similarity(features: np.ndarray, reference: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """features (..., D), reference (K, D) -> (..., K) cosines."""
    f = np.asarray(features, np.float32)
    r = np.asarray(reference, np.float32)
    if r.ndim == 1:
        r = r[None]
    if f.shape[-1] != r.shape[-1]:
        raise CameraLabelError(
            f"reference: feature dimension {r.shape[-1]} differs from the features' {f.shape[-1]}"
        )
    fn = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), eps)
    rn = r / np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), eps)
    return fn @ rn.T


def similarity(features: np.ndarray, reference: np.ndarray, scoring: str = "prototype",
               knn_k: int = 10) -> np.ndarray:
    """C (h, w): each patch's similarity to the road reference, by ``scoring``."""
    cos = cosine_similarity(features, reference)
    if scoring == "prototype":
        return cos[..., 0]
    if scoring == "kmeans":
        return cos.max(axis=-1)
    if scoring == "knn":
        k = max(1, min(int(knn_k), cos.shape[-1]))
        top = np.partition(cos, cos.shape[-1] - k, axis=-1)[..., -k:]
        return top.mean(axis=-1)
    raise CameraLabelError(f"scoring: must be one of {SCORINGS}, got {scoring!r}")


def normalised_similarity(C: np.ndarray) -> np.ndarray:
    """C_norm = C / max(C) over the frame (left as is when max(C) <= 0)."""
    C = np.asarray(C, np.float32)
    cmax = float(np.max(C)) if C.size else 0.0
    return C / cmax if cmax > 0 else C.copy()


def camera_label_from_similarity(C_norm: np.ndarray, sigma_C: float) -> np.ndarray:
    """l_cam = exp(-(1 - C_norm)^2 / sigma_C^2)."""
    if not sigma_C > 0:
        raise CameraLabelError(f"camera_label_std: must be > 0, got {sigma_C}")
    C_norm = np.asarray(C_norm, np.float32)
    return np.exp(-np.square(1.0 - C_norm) / np.float32(sigma_C) ** 2).astype(np.float32)


def upsample_patch_label(patch_label: np.ndarray, image_shape: tuple[int, int]) -> np.ndarray:
    """(h, w) -> (H, W) float32, bilinear with patch centres aligned (cv2 INTER_LINEAR)."""
    p = np.asarray(patch_label, np.float32)
    H, W = int(image_shape[0]), int(image_shape[1])
    if p.ndim != 2:
        raise CameraLabelError(f"patch_label: expected (h, w), got shape {p.shape}")
    if np.isnan(p).all():
        return np.full((H, W), np.nan, np.float32)
    return cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR)


def camera_patch_label(features: np.ndarray, reference: np.ndarray, sigma_C: float,
                       scoring: str = "prototype", knn_k: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """(C, l_cam) on the patch grid for features (h, w, D) and a (K, D) reference."""
    C = similarity(features, reference, scoring, knn_k)
    return C, camera_label_from_similarity(normalised_similarity(C), sigma_C)


@dataclass
class CameraLabel:
    """The camera label of one frame and what it was made from."""

    label: np.ndarray  # (H, W) float32 in [0, 1]; all NaN = unknown
    patch_label: np.ndarray  # (h, w) float32 (NaN = unknown)
    similarity: np.ndarray  # (h, w) float32 C, or the score s of the discriminant (NaN = unknown)
    trajectory_patches: np.ndarray  # (h, w) bool
    source: str  # "current" | "memory" | "none"
    n_trajectory_patches: int
    min_feats: int  # the threshold used on this grid
    n_reference_patches: int = -1  # what the 200-rule counted (discriminant: the positives)

    def __post_init__(self):
        if self.n_reference_patches < 0:
            self.n_reference_patches = self.n_trajectory_patches

    @property
    def known(self) -> bool:
        return self.source != "none"


def backbone_options(config) -> dict:
    """Constructor arguments a config gives its backbone beyond name/checkpoint/device/batch."""
    shade = {} if config.features_shade_sigma is None else {"shade_sigma": config.features_shade_sigma}
    if config.features in EFFICIENTNET_LITE_VARIANTS:
        return {"layers": tuple(config.features_layers), "stride": int(config.features_stride),
                "normalization": config.features_normalization,
                "min_height": int(config.features_min_height), **shade}
    return shade


def backbone_key(config) -> tuple:
    """What a config's backbone depends on: two configs with the same key can share one
    (``create_backbone`` gives the same features for both)."""
    c = config
    return (c.features, c.features_checkpoint, c.features_device, c.features_batch_size,
            tuple(sorted(backbone_options(c).items())))


class CameraLabeler:
    """Backbone + reference memory + l_cam for the frames of one sequence, in order.

    ``backbone``: a ``Backbone`` (default: ``create_backbone(config.features, ...)`` with
    ``backbone_options(config)``).
    ``scoring``: ``discriminant`` | ``prototype`` (paper) | ``kmeans`` | ``knn`` (default:
    ``config.camera_scoring``).
    ``min_patch_fraction``: share of a patch's area in the trajectory mask for it to count.
    ``min_feats_rule``: ``fraction`` (scale min_refrence_feats from the paper's 28x87 grid to
    this grid) | ``count`` (use the number as is).
    """

    def __init__(self, backbone=None, config=None, scoring: str | None = None,
                 min_patch_fraction: float = 0.5, min_feats_rule: str = "fraction",
                 kmeans_k: int = 4, knn_k: int = 10, max_reference: int = 1024,
                 teacher: tuple[str, ...] | None = None):
        if config is None:
            from roadtrace.labeler.config import LabelerConfig

            config = LabelerConfig()
        scoring = config.camera_scoring if scoring is None else scoring
        if scoring not in CAMERA_SCORINGS:
            raise CameraLabelError(f"scoring: must be one of {CAMERA_SCORINGS}, got {scoring!r}")
        if min_feats_rule not in MIN_FEATS_RULES:
            raise CameraLabelError(
                f"min_feats_rule: must be one of {MIN_FEATS_RULES}, got {min_feats_rule!r}"
            )
        if not 0 < min_patch_fraction <= 1:
            raise CameraLabelError(f"min_patch_fraction: must be in (0, 1], got {min_patch_fraction}")
        self.config = config
        # the lidar cues whose label is passed as ``lidar=`` (the pipeline's lidar components;
        # None: not said, so no teacher-specific rule applies)
        self.teacher = None if teacher is None else tuple(teacher)
        self._backbone = backbone
        self.scoring = scoring
        self.min_patch_fraction = float(min_patch_fraction)
        self.min_feats_rule = min_feats_rule
        self.knn_k = int(knn_k)
        self.memory = PrototypeMemory(
            min_feats=config.min_refrence_feats,
            scoring="prototype" if scoring == "discriminant" else scoring,
            kmeans_k=kmeans_k, max_reference=max_reference,
        )
        self.model: np.ndarray | None = None  # discriminant: (D + 1,) of the last good frame
        self.model_n = 0  # positive patches the remembered model was fitted on
        # camera_trajectory_check: the model taught by the trajectory alone on the frame the
        # main model was fitted on (None: that frame had too few samples for it)
        self.check_model: np.ndarray | None = None
        # camera_memory: the samples of the frames the model was last fitted on, latest first
        self.earlier: deque = deque(maxlen=max(int(config.camera_memory), 0))

    @property
    def needs_lidar(self) -> bool:
        """Whether the scoring learns from the frame's lidar label (pass it as ``lidar=``)."""
        return self.scoring == "discriminant" and self.config.camera_negatives != "top"

    @property
    def backbone(self):
        if self._backbone is None:
            from .registry import create_backbone

            c = self.config
            self._backbone = create_backbone(
                c.features, checkpoint=c.features_checkpoint, device=c.features_device,
                batch_size=c.features_batch_size, **backbone_options(c),
            )
        return self._backbone

    @property
    def negative_margin(self) -> float | None:
        """The lidar-negative margin in force: ``camera_negative_margin`` where set, else
        ``camera_gradient_negative_margin`` for a camera taught by the gradient cue alone."""
        c = self.config
        if c.camera_negative_margin is not None:
            return c.camera_negative_margin
        if self.teacher == (GRADIENT,):
            return c.camera_gradient_negative_margin
        return None

    @property
    def side_lidar_below(self) -> float | None:
        """``camera_side_negatives_lidar_below`` where the teacher has the gradient cue (or is
        not said): the gradient label walks out from the trajectory and stops at the first
        step, so it calls a far patch road only with no step between; the height cue alone
        calls any level ground road (a field at road height), so with it every side patch
        stays a negative."""
        below = self.config.camera_side_negatives_lidar_below
        if below is None or (self.teacher is not None and GRADIENT not in self.teacher):
            return None
        return below

    def reset(self) -> None:
        """Forget the remembered reference (a new sequence starts)."""
        self.memory.reset()
        self.model = None
        self.model_n = 0
        self.check_model = None
        self.earlier.clear()

    def _need(self, grid) -> int:
        """The patch count a frame on ``grid`` needs for a fresh reference, given the memory."""
        c = self.config
        need_200 = min_feats_for_grid(c.min_refrence_feats, grid, self.min_feats_rule)
        n_mem = self.model_n if self.scoring == "discriminant" else self.memory.n_reference
        return reference_need(need_200, n_mem, c.camera_reference_rule, c.camera_min_patches,
                              c.camera_reference_fraction)

    def label_from_features(self, features: np.ndarray, trajectory_mask: np.ndarray,
                            image_shape: tuple[int, int] | None = None,
                            lidar: np.ndarray | None = None,
                            height: np.ndarray | None = None,
                            hidden: np.ndarray | None = None) -> CameraLabel:
        """One frame from its (h, w, D) features; updates the reference memory.

        ``lidar``: the frame's (H, W) lidar pixel label (NaN = unknown), used by the
        ``discriminant`` scoring (ignored by the others).  ``height``: the (H, W) pixel label
        of the height cue alone, used only with ``camera_height_positives``.  ``hidden``:
        (H, W) bool, the trajectory's pixels an obstacle hides (a car ahead in the lane): the
        patches touching them are not learnt as the driven surface, while the trajectory's
        extent (where the side negatives and the corridor lie) stays the whole mask's.
        """
        f = np.asarray(features, np.float32)
        if f.ndim != 3:
            raise CameraLabelError(f"features: expected (h, w, D), got shape {f.shape}")
        mask = np.asarray(trajectory_mask)
        if mask.ndim != 2:
            raise CameraLabelError(f"trajectory_mask: expected (H, W), got shape {mask.shape}")
        shape = tuple(mask.shape) if image_shape is None else tuple(image_shape)
        if shape != mask.shape:
            raise CameraLabelError(
                f"trajectory_mask: shape {mask.shape} differs from the image {shape}"
            )
        if lidar is not None and np.shape(lidar) != shape:
            raise CameraLabelError(f"lidar: shape {np.shape(lidar)} differs from the image {shape}")
        if height is not None and np.shape(height) != shape:
            raise CameraLabelError(f"height: shape {np.shape(height)} differs from the image {shape}")
        grid = f.shape[:2]
        traj = trajectory_patches(mask.astype(bool), grid, self.min_patch_fraction)
        hid = self._hidden(hidden, grid, shape)
        need = self._need(grid)
        if self.scoring == "discriminant":
            return self._discriminant(f, traj, need, shape, lidar, height, hid)
        ref, source, n = self.memory.update(f, traj if hid is None else traj & ~hid, min_feats=need)
        if ref is None:
            return self._unknown(grid, shape, traj, source, n, need)
        C, lp = camera_patch_label(f, ref, self.config.camera_label_std, self.scoring, self.knn_k)
        return CameraLabel(upsample_patch_label(lp, shape), lp, C.astype(np.float32), traj,
                           source, n, need)

    def enough_reference(self, trajectory_mask: np.ndarray, grid: tuple[int, int],
                         lidar: np.ndarray | None = None, hidden: np.ndarray | None = None) -> bool:
        """Whether a frame would give a new reference (the 200-rule), without its features."""
        mask = np.asarray(trajectory_mask, bool)
        traj = trajectory_patches(mask, grid, self.min_patch_fraction)
        hid = self._hidden(hidden, grid, mask.shape)
        need = max(self._need(grid), 1)
        if self.scoring != "discriminant":
            return int((traj if hid is None else traj & ~hid).sum()) >= need
        pos, neg = self._samples(traj, grid, lidar, hidden=hid)
        return int(pos.sum()) >= need and int(neg.sum()) >= need

    @staticmethod
    def _hidden(hidden, grid, shape) -> np.ndarray | None:
        """(h, w) bool: the patches touching a hidden trajectory pixel; None when none is."""
        if hidden is None:
            return None
        if np.shape(hidden) != tuple(shape):
            raise CameraLabelError(f"hidden: shape {np.shape(hidden)} differs from the image {tuple(shape)}")
        h = np.asarray(hidden, bool)
        return patch_fraction(h, grid) > 0 if h.any() else None

    def _samples(self, traj, grid, lidar, features=None, height=None,
                 hidden=None) -> tuple[np.ndarray, np.ndarray]:
        """(positive, negative) patch masks of one frame (``features``: for the filters;
        ``height``: the (H, W) pixel label of the height cue alone, for
        ``camera_height_positives``; ``hidden``: (h, w) bool patches not learnt as road, the
        trajectory's extent kept for the side negatives and the corridor)."""
        c = self.config
        lp = None if lidar is None or c.camera_negatives == "top" else lidar_patch_label(lidar, grid)
        extent = traj
        if hidden is not None:
            traj = traj & ~hidden
        pos, neg = training_patches(traj, lp, c.camera_positive_threshold, c.camera_negative_threshold,
                                    c.camera_negative_top_rows, c.camera_negatives)
        if hidden is not None:
            pos &= ~hidden
        k = c.camera_side_negatives if lp is not None else max(c.camera_side_negatives,
                                                                c.camera_side_negatives_alone)
        side = side_negatives(extent, k)
        below = self.side_lidar_below
        if lp is not None and below is not None:
            with np.errstate(invalid="ignore"):  # NaN (unknown) compares False: stays a side negative
                side &= ~(lp >= below)
        neg = (neg | side) & ~pos
        if lp is None:
            return pos, neg
        if features is not None and height is not None and c.camera_height_positives is not None:
            extra = height_positives(features, traj, lidar_patch_label(height, grid), neg,
                                     c.camera_positive_threshold, c.camera_height_positives,
                                     c.camera_height_positives_within, c.camera_ridge,
                                     c.camera_min_patches)
            pos, neg = pos | extra, neg & ~extra
        if features is not None and c.camera_positive_filter != "none":
            pos, neg = appearance_filter(features, traj, pos, neg, c.camera_ridge,
                                         c.camera_filter_margin, c.camera_positive_filter,
                                         c.camera_min_patches)
        margin = self.negative_margin
        if c.camera_negative_corridor <= 0 and margin is None:
            return pos, neg
        # the negatives no lidar cue gave: the top rows and the far sides
        top = training_patches(traj, None, top_rows=c.camera_negative_top_rows)[1]
        if c.camera_negatives == "lidar":
            top[:] = False
        given = (top | side) & ~pos  # in neg already, whatever the lidar says
        by_lidar = neg & ~given
        kept = by_lidar
        if c.camera_negative_corridor > 0:
            kept = kept & ~trajectory_corridor(extent, c.camera_negative_corridor)
        if features is not None and margin is not None:
            clean = (top | side_negatives(extent, max(k, c.camera_side_negatives_alone))) & ~pos
            within = (trajectory_corridor(extent, c.camera_negative_margin_within)
                      if c.camera_negative_margin_within > 0 else np.ones_like(kept))
            kept = (kept & ~within) | lidar_negative_filter(
                features, traj, kept & within, clean, c.camera_ridge, margin,
                c.camera_min_patches)
        neg = (neg & ~by_lidar) | kept
        return pos, neg

    def _discriminant(self, f, traj, need, shape, lidar, height=None, hidden=None) -> CameraLabel:
        grid = f.shape[:2]
        pos, neg = self._samples(traj, grid, lidar, f, height, hidden)
        n = int(pos.sum())
        check = lidar is not None and self.config.camera_trajectory_check
        if n >= max(need, 1) and int(neg.sum()) >= max(need, 1):
            # the trajectory's own positives are sure: the memory's gate votes on the lidar's only
            now = patch_samples(f, pos, neg, sure=traj & pos)
            self.model = fit_samples(now, self.config.camera_ridge, tuple(self.earlier),
                                     self.config.camera_memory_weight, self.config.camera_memory_gate)
            if self.earlier.maxlen:
                self.earlier.appendleft(now)
            self.model_n = n
            self.check_model = self._fit_trajectory_alone(f, traj, hidden) if check else None
            source = "current"
        elif self.model is not None:
            source = "memory"
        else:
            return self._unknown(grid, shape, traj, "none", int(traj.sum()), need, n)
        s = ridge_score(f, self.model)
        lp_cam = discriminant_label(s)
        if check and self.check_model is not None:
            lp_cam = trajectory_check(lp_cam, discriminant_label(ridge_score(f, self.check_model)),
                                      self.config.camera_trajectory_check_below)
        return CameraLabel(upsample_patch_label(lp_cam, shape), lp_cam, s.astype(np.float32),
                           traj, source, int(traj.sum()), need, n)

    def _fit_trajectory_alone(self, f, traj, hidden=None) -> np.ndarray | None:
        """The model taught by the trajectory alone (the C row's samples: the trajectory
        against the top rows and the far sides) on the frame the main model is fitted on, or
        None when it has fewer than ``camera_min_patches`` of either.  Fitted and remembered
        with the main model, never on its own: what a chunk's warm-up reloads (the main
        model's frame) is then all the check needs."""
        pos, neg = self._samples(traj, f.shape[:2], None, hidden=hidden)
        need = max(self.config.camera_min_patches, 1)
        if int(pos.sum()) < need or int(neg.sum()) < need:
            return None
        return fit_discriminant(f, pos, neg, self.config.camera_ridge)

    @staticmethod
    def _unknown(grid, shape, traj, source, n, need, n_ref=-1) -> CameraLabel:
        nan = np.full(grid, np.nan, np.float32)
        return CameraLabel(np.full(shape, np.nan, np.float32), nan, nan.copy(), traj, source, n,
                           need, n_ref)

    def label(self, image: np.ndarray, trajectory_mask: np.ndarray,
              lidar: np.ndarray | None = None) -> CameraLabel:
        """One frame: (H, W, 3) uint8 RGB image, its (H, W) trajectory mask (and lidar label)."""
        return self.label_batch([image], [trajectory_mask], None if lidar is None else [lidar])[0]

    def label_batch(self, images, trajectory_masks, lidars=None) -> list[CameraLabel]:
        """Frames of one sequence in order (features batched; memory carried in order)."""
        images = list(images)
        masks = list(trajectory_masks)
        lids = [None] * len(images) if lidars is None else list(lidars)
        if len(images) != len(masks):
            raise CameraLabelError(
                f"trajectory_masks: {len(masks)} masks for {len(images)} images"
            )
        if len(lids) != len(images):
            raise CameraLabelError(f"lidars: {len(lids)} lidar labels for {len(images)} images")
        if not images:
            return []
        shapes = {np.asarray(im).shape for im in images}
        if len(shapes) != 1:
            raise CameraLabelError(f"images: a batch must share one size, got {sorted(shapes)}")
        feats = self.backbone.features(np.stack([np.asarray(im) for im in images]))
        H, W = np.asarray(images[0]).shape[:2]
        return [self.label_from_features(f, m, (H, W), l) for f, m, l in zip(feats, masks, lids)]
