"""The camera side of the labeler (method step 11).

Backbones behind one registry (``create_backbone``, ``list_backbones``,
``register_backbone``), the trajectory prototype with its memory across frames
(``PrototypeMemory``), the per-frame discriminant between trajectory/lidar road and lidar
background (``labeler.camera.discriminant``, the default scoring), and the camera label l_cam (``CameraLabeler`` and the pure functions
of ``labeler.camera.label``).  torch is imported only when a backbone is built.
"""
from .discriminant import (
    NEGATIVE_SOURCES,
    discriminant_label,
    fit_discriminant,
    fit_ridge,
    patch_label,
    ridge_score,
    training_patches,
)
from .label import (
    CAMERA_SCORINGS,
    CameraLabel,
    CameraLabeler,
    backbone_options,
    camera_label_from_similarity,
    camera_patch_label,
    cosine_similarity,
    normalised_similarity,
    similarity,
    upsample_patch_label,
)
from .prototype import (
    SCORINGS,
    CameraLabelError,
    PrototypeMemory,
    build_reference,
    mean_prototype,
    min_feats_for_grid,
    patch_fraction,
    prototype_update,
    reference_need,
    trajectory_patches,
)
from .registry import Backbone, BackboneError, create_backbone, list_backbones, register_backbone

__all__ = [
    "Backbone", "BackboneError", "create_backbone", "list_backbones", "register_backbone",
    "CameraLabel", "CameraLabeler", "CameraLabelError", "PrototypeMemory", "SCORINGS",
    "build_reference", "mean_prototype", "min_feats_for_grid", "patch_fraction",
    "prototype_update", "reference_need", "trajectory_patches", "camera_label_from_similarity",
    "camera_patch_label", "cosine_similarity", "normalised_similarity", "similarity",
    "upsample_patch_label", "CAMERA_SCORINGS", "NEGATIVE_SOURCES", "backbone_options",
    "discriminant_label", "fit_discriminant", "fit_ridge", "patch_label", "ridge_score",
    "training_patches",
]
