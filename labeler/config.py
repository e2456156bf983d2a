"""The labeler's configuration: the paper's defaults under the authors' parameter names.

A params file (YAML or JSON, a flat mapping) overrides any subset of the fields.  An unknown
key, a wrong type or an out-of-range value is rejected with an error that names the key.
"""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping


from roadtrace.core.device import check_device
from roadtrace.core.settings import read_mapping_file
from roadtrace.core.errors import ConfigError  # noqa: F401  (defined once, in core; .field names the key)


def _vec3(x, y, z):
    return field(default_factory=lambda: (float(x), float(y), float(z)))


@dataclass(frozen=True)
class LabelerConfig:
    # --- 1. trajectory -------------------------------------------------------------------
    trajectory_length: float = 100.0  # m of driven path kept from the frame's pose on
    # Near the end of a recording less than trajectory_length remains: a frame is labelled
    # with the future path there is (never extrapolated) down to this length, and skipped,
    # with the reason in the manifest, below it.  0: label whatever remains.
    min_trajectory_length: float = 0.0
    # Degrees subtracted from every GNSS/INS azimuth before step 1 (and the accumulated labels'
    # relative poses): an INS misaligned with the vehicle, or a gnss2lidar whose yaw is off,
    # rotates the whole future path about the vehicle (2 degrees: 3.5 m sideways at 100 m).
    # `roadtrace info` estimates it from the recording (the azimuth against the course over
    # ground).  0: the azimuth as recorded (the method).
    gnss_heading_offset: float = 0.0
    # --- 2. field of view ------------------------------------------------------------------
    lidar_fov: float = 90.0  # degrees, |atan2(y, x)| < lidar_fov / 2 kept
    # --- 3. centre point per ring ----------------------------------------------------------
    height_filter_threshold: float = 1.0  # m, max climb between consecutive centres
    distance_filter_threshold: float = 1.0  # m, min outward step between consecutive centres
    max_pcd2gnss_distance: float = 1.0  # m, max planar distance ring point <-> pose
    # --- 4. wheel points ---------------------------------------------------------------------
    track_width: float = 2.0  # m, wheel targets at +/- track_width / 2 from the centre
    max_center2wheel_distance: float = 2.0  # m, planar
    # --- 5. occlusion ------------------------------------------------------------------------
    occlusion_filter_pixel_threshold: float = 10.0  # px
    occlusion_policy: str = "stop"  # "stop" (released code) or "discard" (paper text)
    # Extension (off = the method): points at least this much nearer in planar range than a
    # wheel point also occlude it, whatever their ring (low beams that pass under a car).
    occlusion_range_margin: float | None = None
    # --- 7. height label ---------------------------------------------------------------------
    height_label_std: float = 0.1  # sigma_H, m
    max_radial_dist: float = 5.0  # m
    # Extension (None = the method): points more than this far below their ring's centre
    # also lose height label (ditches, fields and shoulders lower than the road), in m.
    # On by default: it never lowered H+G+CRF or C+H+G+CRF on any scene family
    # (docs/camera-tuning.md "Scene families").
    height_downward_tolerance: float | None = 0.15
    # --- 8. gradient label -------------------------------------------------------------------
    gradient_label_std: float = 0.02  # sigma_G, m
    gradient_threshold: bool = True  # False: eps forced to 0 (ablation "no thresholding")
    # --- 11. camera label --------------------------------------------------------------------
    min_refrence_feats: int = 200  # (sic, the authors' spelling) trajectory patches needed
    # The 200-rule as a fallback (labeler.camera.prototype.reference_need): "relative" refits
    # on a frame with the scaled 200, or camera_reference_fraction of the remembered
    # reference's patches, or (nothing remembered) camera_min_patches; "paper": the scaled
    # 200 or memory or no label (the old switch that could silence the camera).
    camera_reference_rule: str = "relative"
    camera_min_patches: int = 16
    camera_reference_fraction: float = 0.5
    camera_label_std: float = 0.6  # sigma_C
    features: str = "efficientnet-lite0"  # backbone registry name (efficientnet-lite0/1/2, dinov2)
    features_checkpoint: str | None = None  # local weights file (dinov2: required)
    features_device: str = "auto"  # auto | cpu | cuda | cuda:N
    features_batch_size: int = 4
    # efficientnet-lite* only (docs/camera-tuning.md): stages concatenated on one grid of
    # output stride features_stride, each L2-normalised; input normalisation "tf" ((x - 127)
    # / 128, what the TF-trained Lite weights expect) or "imagenet" (mean/std).  The old
    # default (the paper-like setup) was stage4 + stage6, imagenet.
    features_layers: tuple[str, ...] = ("stage3", "stage4", "stage5")
    features_stride: int = 8
    features_normalization: str = "tf"
    # efficientnet-lite* only: an image that would give the backbone fewer rows than this is
    # scaled up (aspect kept, to the nearest multiple of 32) so that it gives this many, so a
    # small image gets the patch grid a camera-sized one gets.  The paper's DINOv2 sees every
    # image at 392 rows; 384 leaves KITTI's 1242x375 (1248x384) and the protocol's 1224x400 as
    # they were.  0: the image's own size (the behaviour before).  docs/camera-tuning.md "The
    # patch grid of small images".
    features_min_height: int = 384
    # Shade normalisation of the backbone's input (None: off, the method): each pixel's colour
    # is scaled by the image's mean luminance over its neighbourhood's (a Gaussian of this many
    # image widths), so a lane in a building's shade looks more like the same asphalt in the
    # sun (docs/camera-tuning.md "Shade-normalised camera input").  Every backbone.
    features_shade_sigma: float | None = None
    # "discriminant" (default): per-frame ridge regression, trajectory + confident lidar road
    # vs confident lidar background + top rows (labeler.camera.discriminant);
    # "prototype" (paper): cosine to the mean trajectory feature; "kmeans" | "knn".
    camera_scoring: str = "discriminant"
    camera_negatives: str = "lidar+top"  # "lidar+top" | "lidar" | "top" (discriminant)
    camera_positive_threshold: float = 0.97  # l_lidar >= this: a positive patch
    camera_negative_threshold: float = 0.2  # l_lidar <= this: a negative patch
    camera_negative_top_rows: float = 0.15  # share of the patch rows, from the top, negative
    camera_ridge: float = 0.01  # ridge penalty, relative to the mean feature variance
    # --- beyond the paper (README "Beyond the paper"); defaults = off = the method --------
    # Accumulated lidar labels (labeler.accumulate): the lidar labels of the next
    # accumulate_frames frames, moved into this frame with the poses, fill this frame's lidar
    # label where it is unknown ("unknown") or also where they are more sure ("confidence").
    accumulate_frames: int = 0  # k; 0 = off
    accumulate_max_distance: float = 100.0  # m of look-ahead: farther future frames are skipped
    accumulate_fusion: str = "unknown"  # "unknown" | "confidence"
    accumulate_occlusion_margin: float = 1.0  # m: a point of this scan nearer by this occludes
    accumulate_occlusion_pixels: float = 4.0  # px window of that rule (the trajectory's 10 px
    # hides a road edge behind the bank beside it)
    accumulate_max_gap: float = 2.0  # m: triangles whose shortest edge is longer are dropped
    # A second road segment (labeler.segments): beyond a raised barrier, a flat run of a ring
    # at road height restarts the gradient label.
    second_segment: bool = False
    segment_height_tolerance: float = 0.1  # m, |z - z_centre| of the run's points
    segment_min_barrier: float = 0.2  # m, the barrier rises at least this above the centre
    segment_max_barrier_width: float = 6.0  # m, from the first segment's end to the run
    segment_min_width: float = 2.5  # m, planar length of the run
    segment_max_width: float = 7.5  # m, wider runs are open ground (a yard), not a carriageway
    # (two lanes are ~7 m; 12 m took yards and fields on the synthetic seed-1 scenes)
    segment_min_rings: int = 3  # consecutive kept rings with overlapping runs
    segment_height_slope: float = 0.04  # m per m outward added to the height tolerance (roll)
    segment_max_slope: float = 0.08  # m per m, the run's fitted cross slope at most
    segment_flatness: float = 0.08  # m, the run ends before a point this far off its line
    # The road keeps its width (labeler.widening): lidar road more than width_margin beyond
    # the reference edge (the width_quantile of the edges within width_window m along the
    # road) is capped at width_cap, so a flush yard or side street is left to the camera.
    width_continuity: bool = False
    width_window: float = 30.0  # m along the road
    width_quantile: float = 0.35  # of the edges in the window, weighted by road length
    width_margin: float = 0.5  # m beyond the reference edge
    width_cap: float = 0.5  # the lidar label there at most (0.5: neither road nor not)
    width_gap: float = 1.0  # m: a walk's road ends at a stretch of not-road at least this wide
    width_min_label: float = 0.5  # only points the lidar calls road at least this surely are capped
    width_history: float = 0.0  # m back: earlier frames within it lend their ring edges (0: this sweep only)
    width_recover: float | None = None  # a not-road stretch the walk comes back from to this label is a dip
    # Upright obstacles (labeler.lidar.with_pixel_label): points on rings without a centre that
    # stand more than lidar_obstacle_height m above the road (the kept rings' centres, by
    # range), on an upright surface (ring-ladder triangles with no edge over
    # lidar_obstacle_max_edge m), join the ring ladder as not road (a car ahead's face); those
    # standing on the trajectory hide its pixels from the camera, which does not learn them as
    # road (labeler.lidar.occluded_trajectory).
    lidar_obstacle_height: float | None = None  # m; null = off
    lidar_obstacle_max_edge: float = 1.5  # m, in 3-D
    # Against copying the lidar's mistakes (labeler.camera.discriminant; off = as before):
    # "appearance": lidar positives only where a trajectory-vs-negatives model calls them road
    # (score > camera_filter_margin); "both": also drop lidar negatives that look like the
    # trajectory.  camera_side_negatives k > 0: patches more than k trajectory widths beside
    # the trajectory (in its rows) are negatives too.
    # Measured with bench.generalization (docs/camera-tuning.md "Scene families" and "At
    # 1224x400").  Default since the 1224x400 runs: the filter at margin -0.5 with side
    # negatives at k = 3 ("filter-m05+side3"): chosen on all eleven leave-one-family-out folds
    # at 1224x400, C+H+G+CRF 90.9 -> 92.7 on the held-out report seeds, lower on no family
    # there nor at 612x200 (88.1 -> 89.5); the README's 40-frame table 94.1 -> 94.4.  k = 2
    # wins more at 1224x400 but loses at 612x200 (countryside -3.4) and on the 408x136 suburb
    # test sequence (89.6 -> 81.9); "none" / 0 / 0 is the method before.  Side negatives for
    # the camera alone (no lidar teacher: the C row, `--components camera`), k = 3: C 57.8 ->
    # 73.6 on the held-out report seeds, better on every family there.
    camera_positive_filter: str = "appearance"
    camera_filter_margin: float = -0.5
    camera_side_negatives: float = 3.0
    camera_side_negatives_alone: float = 3.0  # k for the camera taught by no lidar cue (KITTI params: 8)
    # Side negatives only where the lidar's patch label is below this (or unknown); None: every
    # side patch.  The side rule is a prior for where the lidar has no say; where a lidar label
    # with the gradient cue is sure of road far beside the trajectory (a wide street's parking
    # lane) the prior does not overrule it.  A teacher without the gradient cue (C+H) keeps
    # every side negative (the height cue calls any level field road).  Off by default: on the
    # synthetic winter families it costs flush yards (seed 6 -0.6: a yard the gradient calls
    # road far out); on for the KITTI recordings (params/kitti_raw.yaml: 0.8), whose shaded
    # parking lane it makes road (docs/camera-tuning.md "Side negatives where the lidar says road").
    camera_side_negatives_lidar_below: float | None = None
    # Lidar-given negatives the camera should not learn (issue 12: the G cue calls ruts, the
    # oncoming lane's tracks and the lane ridge non-road with confidence).
    # camera_negative_margin m (None: off): a model of the trajectory against the negatives
    # no lidar cue gave (top rows, patches camera_side_negatives_alone widths beside it)
    # scores every patch; lidar negatives scoring above m, i.e. that look like the driven
    # surface, are dropped -- only within camera_negative_margin_within trajectory widths
    # beside the trajectory, in its rows (0: everywhere).  camera_negative_corridor k > 0:
    # every lidar negative within k widths is dropped (measured, not a default: it lost on
    # flat and lower shoulders).  docs/camera-tuning.md "C+G below G": m = 0.1 within 2
    # widths lifts C+G from 69.0 to 75.2 on the scene families' report seeds (above G on
    # every family) and C+H+G+CRF 87.8 -> 88.8, but on the 1224x400 report sequences
    # (40 frames) C+H+G+CRF falls 94.1 -> 93.5 (both scene kinds): off by default.
    camera_negative_margin: float | None = None
    camera_negative_margin_within: float = 2.0
    # The margin for a camera taught by the gradient cue alone (`--components camera,gradient`,
    # the C+G row), used where camera_negative_margin is unset: there every lidar negative is a
    # G step, and G steps on the road itself (ruts, the oncoming lane's tracks, the lane
    # ridge).  With the height cue in the teacher a negative needs H to agree, so this does
    # not apply (camera.label.CameraLabeler.negative_margin).  -1 (within 2 widths: a G
    # negative near the trajectory is kept only where it looks at least as unlike the
    # trajectory as the top rows and far sides do), chosen on the tuning seeds at both protocol
    # sizes (docs/camera-tuning.md "C+G above G"): C+G 74.1 -> 84.9 at 1224x400, 69.3 -> 79.5
    # at 612x200, above G on every family; no other row moves.  None: off.
    camera_gradient_negative_margin: float | None = -1.0
    camera_negative_corridor: float = 0.0
    # Height-confident camera positives (issue 12, off: None).  With the H+G teacher a patch
    # where the height cue alone calls road (l_h >= camera_positive_threshold) but the
    # gradient cue does not (the oncoming lane's tracks, the lane ridge, the edge bands: l_lidar
    # ~0.5) is no positive; camera_height_positives m makes it one where a model of the
    # trajectory against the frame's negatives scores it above m (it looks like the driven
    # surface), within camera_height_positives_within trajectory widths beside the trajectory
    # (0: everywhere).  docs/camera-tuning.md "At 1224x400 (issue 12)".
    camera_height_positives: float | None = None
    camera_height_positives_within: float = 2.0
    # A second opinion from the trajectory (labeler.camera.discriminant.trajectory_check):
    # where a model taught by the trajectory alone (the C row's samples) calls a patch less
    # road-like than the lidar-taught model, the camera label falls halfway to it.  Off by
    # default (docs/camera-tuning.md "A second opinion"): it raises C+H+G+CRF in sum on both
    # protocol sizes and splits, but the labels lose recall and the predictor trained on them
    # loses more (the predictor report 94.1 -> 92.7, gap to its autolabels -1.7 -> -2.8).
    camera_trajectory_check: bool = False
    # The check lowers only where the trajectory-taught label is below this (1: wherever it is
    # lower than the lidar-taught one; 0.5: only where it calls the patch non-road).
    camera_trajectory_check_below: float = 1.0
    # The camera's memory (labeler.camera.label, the discriminant; beyond the paper, 0 = each
    # frame's model from its own samples): the model also learns from the samples of the
    # camera_memory frames it was last fitted on, a frame k fits back weighted
    # camera_memory_weight ** k, each class balanced over the weights.  One frame's odd
    # samples (a car in the trajectory, a lidar positive that is shoulder) weigh less.
    camera_memory: int = 0
    camera_memory_weight: float = 1.0
    # With the memory: the earlier frames' positives only where most of their
    # camera_memory_gate (k) nearest samples of this frame (in feature space) are road; null =
    # all kept.  An earlier frame's lidar road that looks like what this frame calls background
    # (a level shoulder the lidar called road there) is not learnt again; the earlier frames'
    # trajectory patches are road by definition and kept without a vote.
    camera_memory_gate: int | None = None
    # --- 12. fusion --------------------------------------------------------------------------
    # "mean" (paper) | "confidence" (the lidar weighs |2 l - 1| against the camera's 0.5) |
    # "camera-confidence" (the camera weighs 2 |2 l_cam - 1| + 0.1 against the lidar's
    # fusion_lidar_weight; measured, not a default: above the mean on every synthetic protocol
    # seed, but on the real KITTI drive it removes the shaded parking lane: 6.2 % of the mask with
    # every side patch a camera negative, 2.9 % with the KITTI params' camera_side_negatives_lidar_below:
    # docs/camera-tuning.md "Where the camera is sure", "On the real drive")
    fusion_mode: str = "mean"
    # The lidar label's weight where both are known: against the camera's 1 in "mean" (1 is the
    # paper's mean) and against 2 |2 l_cam - 1| + 0.1 in "camera-confidence".  0.5 in "mean" (the
    # camera twice the lidar) was measured on the four protocol seeds: the tuning seeds +1.5 /
    # +0.6, the report seeds +0.4 / -0.2, parked -0.7 / -1.5 and at 612x200 the report seeds -1.2
    # (docs/camera-tuning.md "The lidar's weight in the fusion"): not a default.
    fusion_lidar_weight: float = 1.0
    # --- 13. dense CRF -----------------------------------------------------------------------
    crf: bool = True
    crf_iterations: int = 10
    crf_gaussian_sxy: float = 5.0
    crf_gaussian_compat: float = 3.0
    crf_bilateral_sxy: float = 25.0
    crf_bilateral_srgb: float = 3.0
    crf_bilateral_compat: float = 4.0
    crf_mode: str = "fast"  # "full": at image resolution; "fast": on a grid reduced by crf_scale
    crf_scale: float = 0.4  # fast mode: CRF grid / image size (sxy scaled alike); see README
    # --- vehicle origin points (lidar frame, m) and image crop -------------------------------
    center_scan_loc: tuple[float, float, float] = _vec3(2.0, 0.0, -2.1)
    l_wheel_scan_loc: tuple[float, float, float] = _vec3(2.0, 1.0, -2.1)
    r_wheel_scan_loc: tuple[float, float, float] = _vec3(2.0, -1.0, -2.1)
    crop_start: int = 0  # first image row kept at load
    crop_end: int | None = None  # one past the last row kept (None: to the bottom)
    # --- raw sensor recordings (applied at load by the KITTI raw / KITTI-360 readers) --------
    image_stream: str | None = None  # camera folder, e.g. image_02 | image_03 (None: the layout's default)
    scan_min_z: float | None = None  # m: drop points farther than this below the lidar (multipath ghosts)
    scan_max_range: float | None = None  # m: drop returns beyond the sensor's range

    def __post_init__(self):
        # Built in code or from a params file, every field is checked against its declared
        # type (a list for a tuple, an integral float for an int are taken as such), so
        # LabelerConfig(crf="yes") fails by name as a params file's crf: "yes" does.
        for f in fields(self):
            object.__setattr__(self, f.name, _coerce(f.name, str(f.type), getattr(self, f.name)))
        _validate(self)

    # -----------------------------------------------------------------------------------
    def replace(self, **overrides) -> "LabelerConfig":
        return from_mapping(overrides, base=self)

    def to_dict(self) -> dict[str, Any]:
        return plain_dict(self)


def plain_dict(config) -> dict[str, Any]:
    """A config dataclass as plain JSON-able values (lists, not tuples)."""
    d = dataclasses.asdict(config)
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = list(v)
    return d


_POSITIVE = {
    "trajectory_length", "lidar_fov", "max_pcd2gnss_distance", "track_width",
    "max_center2wheel_distance", "height_label_std", "max_radial_dist",
    "gradient_label_std", "camera_label_std", "crf_gaussian_sxy", "camera_min_patches",
    "camera_reference_fraction", "crf_bilateral_sxy", "crf_bilateral_srgb", "features_batch_size",
    "accumulate_max_distance", "accumulate_max_gap", "segment_min_width", "segment_max_width",
    "segment_height_tolerance", "fusion_lidar_weight", "width_window", "lidar_obstacle_max_edge",
    "camera_memory_weight",
}
_UNIT_INTERVAL = {"camera_positive_threshold", "camera_negative_threshold",
                  "camera_reference_fraction", "camera_trajectory_check_below",
                  "width_quantile", "width_cap", "width_min_label"}
_NON_NEGATIVE = {
    "height_filter_threshold", "distance_filter_threshold", "occlusion_filter_pixel_threshold",
    "min_refrence_feats", "crf_iterations", "crf_gaussian_compat", "crf_bilateral_compat",
    "crop_start", "camera_ridge", "min_trajectory_length", "accumulate_frames", "camera_memory",
    "accumulate_occlusion_margin", "accumulate_occlusion_pixels",
    "segment_min_barrier", "segment_max_barrier_width", "segment_min_rings",
    "segment_height_slope", "segment_max_slope", "segment_flatness",
    "camera_side_negatives", "camera_side_negatives_alone", "camera_negative_corridor",
    "camera_negative_margin_within", "camera_height_positives_within", "width_margin",
    "width_gap", "width_history",
}
# The choices of the string settings, listed once: the modules that act on them import them.
OCCLUSION_POLICIES = ("stop", "discard")  # trajectory
CRF_MODES = ("full", "fast")  # crf
PROTOTYPE_SCORINGS = ("prototype", "kmeans", "knn")  # camera.prototype
CAMERA_SCORINGS = ("discriminant",) + PROTOTYPE_SCORINGS  # camera.label
NEGATIVE_SOURCES = ("lidar+top", "lidar", "top")  # camera.discriminant
FEATURE_NORMALIZATIONS = ("tf", "imagenet")  # camera.efficientnet
FUSION_MODES = ("mean", "confidence", "camera-confidence")  # fusion
ACCUMULATE_FUSIONS = ("unknown", "confidence")  # accumulate
CAMERA_REFERENCE_RULES = ("relative", "paper")  # camera.label: the 200-patch rule
CAMERA_POSITIVE_FILTERS = ("none", "appearance", "both")  # camera.discriminant
EFFICIENTNET_LITE_VARIANTS = ("efficientnet-lite0", "efficientnet-lite1", "efficientnet-lite2")  # camera.efficientnet
STAGE_NAMES = ("stem", "stage1", "stage2", "stage3", "stage4", "stage5", "stage6", "stage7",
               "head")  # camera.efficientnet: the stages features_layers may name
_CHOICES = {
    "occlusion_policy": OCCLUSION_POLICIES,
    "crf_mode": CRF_MODES,
    "camera_scoring": CAMERA_SCORINGS,
    "camera_negatives": NEGATIVE_SOURCES,
    "features_normalization": FEATURE_NORMALIZATIONS,
    "fusion_mode": FUSION_MODES,
    "accumulate_fusion": ACCUMULATE_FUSIONS,
    "camera_reference_rule": CAMERA_REFERENCE_RULES,
    "camera_positive_filter": CAMERA_POSITIVE_FILTERS,
}
FEATURE_STRIDES = (2, 4, 8, 16, 32)


def _validate(cfg: LabelerConfig) -> None:
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{f.name}: must be finite, got {v}")
        if f.name in _POSITIVE and not v > 0:
            raise ConfigError(f"{f.name}: must be > 0, got {v}")
        if f.name in _NON_NEGATIVE and v < 0:
            raise ConfigError(f"{f.name}: must be >= 0, got {v}")
        if f.name in _CHOICES and v not in _CHOICES[f.name]:
            raise ConfigError(f"{f.name}: must be one of {_CHOICES[f.name]}, got {v!r}")
        if f.name in _UNIT_INTERVAL and not 0 <= v <= 1:
            raise ConfigError(f"{f.name}: must be in [0, 1], got {v}")
    _validate_camera(cfg)
    check_device(cfg.features_device, "features_device")
    if cfg.camera_height_positives is not None and not -1 <= cfg.camera_height_positives <= 1:
        raise ConfigError("camera_height_positives: must be in [-1, 1] (the trajectory model scores "
                          f"about +1 on the trajectory, -1 on the negatives) or null, got {cfg.camera_height_positives}")
    if cfg.features_shade_sigma is not None and not 0 < cfg.features_shade_sigma <= 1:
        raise ConfigError(f"features_shade_sigma: must be in (0, 1] (image widths) or null, got {cfg.features_shade_sigma}")
    if cfg.width_recover is not None and not 0.5 < cfg.width_recover <= 1:
        raise ConfigError(f"width_recover: must be in (0.5, 1] (above the road's 0.5) or null, got {cfg.width_recover}")
    if cfg.camera_memory_weight > 1:
        raise ConfigError(f"camera_memory_weight: must be in (0, 1] (a frame fitted before weighs no more than this one), got {cfg.camera_memory_weight}")
    if cfg.camera_memory_gate is not None and not cfg.camera_memory_gate >= 1:
        raise ConfigError("camera_memory_gate: must be >= 1 (the nearest samples that vote) or null, "
                          f"got {cfg.camera_memory_gate}")
    if cfg.lidar_obstacle_height is not None and not cfg.lidar_obstacle_height > 0:
        raise ConfigError(f"lidar_obstacle_height: must be > 0 (m above the road) or null, got {cfg.lidar_obstacle_height}")
    below = cfg.camera_side_negatives_lidar_below
    if below is not None and not 0 < below <= 1:
        raise ConfigError(f"camera_side_negatives_lidar_below: must be in (0, 1] or null, got {below}")
    if cfg.height_downward_tolerance is not None and cfg.height_downward_tolerance < 0:
        raise ConfigError(f"height_downward_tolerance: must be >= 0 or null, got {cfg.height_downward_tolerance}")
    if cfg.occlusion_range_margin is not None and cfg.occlusion_range_margin < 0:
        raise ConfigError(f"occlusion_range_margin: must be >= 0 or null, got {cfg.occlusion_range_margin}")
    if cfg.min_trajectory_length > cfg.trajectory_length:
        raise ConfigError(
            f"min_trajectory_length: must not exceed trajectory_length ({cfg.trajectory_length}), "
            f"got {cfg.min_trajectory_length}"
        )
    if cfg.scan_max_range is not None and not cfg.scan_max_range > 0:
        raise ConfigError(f"scan_max_range: must be > 0 or null, got {cfg.scan_max_range}")
    if cfg.image_stream is not None and not re.fullmatch(r"image_\d\d", cfg.image_stream):
        raise ConfigError(f"image_stream: expected a camera folder like image_02, got {cfg.image_stream!r}")
    if cfg.segment_max_width < cfg.segment_min_width:
        raise ConfigError(
            f"segment_max_width: must be >= segment_min_width ({cfg.segment_min_width}), "
            f"got {cfg.segment_max_width}")
    if not 0 < cfg.crf_scale <= 1:
        raise ConfigError(f"crf_scale: must be in (0, 1], got {cfg.crf_scale}")
    if cfg.fusion_lidar_weight != 1.0 and cfg.fusion_mode == "confidence":
        raise ConfigError(f"fusion_lidar_weight: weighs the lidar in fusion_mode 'mean' or "
                          f"'camera-confidence' only; with "
                          f"fusion_mode {cfg.fusion_mode!r} it must stay 1, got {cfg.fusion_lidar_weight}")
    if not abs(cfg.gnss_heading_offset) <= 10:
        raise ConfigError(f"gnss_heading_offset: must lie in [-10, 10] degrees, got {cfg.gnss_heading_offset}")
    if cfg.lidar_fov > 360:
        raise ConfigError(f"lidar_fov: must be <= 360 degrees, got {cfg.lidar_fov}")
    if cfg.crop_end is not None and cfg.crop_end <= cfg.crop_start:
        raise ConfigError(
            f"crop_end: must be greater than crop_start ({cfg.crop_start}), got {cfg.crop_end}"
        )


def _validate_camera(cfg: LabelerConfig) -> None:
    layers = cfg.features_layers
    if (not isinstance(layers, tuple) or not layers
            or not all(isinstance(x, str) and x for x in layers)):
        raise ConfigError(f"features_layers: expected a non-empty list of stage names, got {layers!r}")
    if len(set(layers)) != len(layers):
        raise ConfigError(f"features_layers: a stage is named twice in {list(layers)}")
    if cfg.features in EFFICIENTNET_LITE_VARIANTS:
        bad = [x for x in layers if x not in STAGE_NAMES]
        if bad:
            raise ConfigError(f"features_layers: unknown stage {bad[0]!r} (known: {', '.join(STAGE_NAMES)})")
    if not 0 <= cfg.features_min_height <= 2048:
        raise ConfigError(f"features_min_height: must be in [0, 2048] rows, got {cfg.features_min_height}")
    if cfg.features_stride not in FEATURE_STRIDES:
        raise ConfigError(f"features_stride: must be one of {FEATURE_STRIDES}, got {cfg.features_stride}")
    if not 0 <= cfg.camera_negative_top_rows < 1:
        raise ConfigError(f"camera_negative_top_rows: must be in [0, 1), got {cfg.camera_negative_top_rows}")
    if cfg.camera_negative_threshold >= cfg.camera_positive_threshold:
        raise ConfigError(
            f"camera_negative_threshold: must be below camera_positive_threshold "
            f"({cfg.camera_positive_threshold}), got {cfg.camera_negative_threshold}"
        )


def _coerce(name: str, annotation: str, value: Any) -> Any:
    """Check a params-file value against the field's declared type; return the typed value."""
    ann = annotation.replace(" ", "")
    if ann.startswith("tuple[str"):
        if isinstance(value, str):  # "stage3+stage4" or "stage3,stage4"
            value = [p.strip() for p in value.replace(",", "+").split("+") if p.strip()]
        if not isinstance(value, (list, tuple)) or not all(isinstance(x, str) for x in value):
            raise ConfigError(f"{name}: expected a list of names, got {value!r}")
        return tuple(value)
    if ann.startswith("tuple[float"):
        if (
            not isinstance(value, (list, tuple))
            or len(value) != 3
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
        ):
            raise ConfigError(f"{name}: expected a list of 3 numbers, got {value!r}")
        return tuple(float(x) for x in value)
    optional = ann.endswith("|None")
    base = ann[: -len("|None")] if optional else ann
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{name}: may not be null")
    if base == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true/false, got {value!r}")
        return value
    if base == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if base == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if base == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{name}: unsupported type {annotation}")  # pragma: no cover


def from_mapping(params: Mapping[str, Any], base: LabelerConfig | None = None) -> LabelerConfig:
    """Override ``base`` (default: the paper's values) with a flat mapping of params."""
    if not isinstance(params, Mapping):
        raise ConfigError(f"params: expected a mapping of names to values, got {type(params).__name__}")
    base = base or LabelerConfig()
    known = {f.name for f in fields(LabelerConfig)}
    for key in params:
        if key not in known:
            raise ConfigError(f"{key}: unknown parameter (known: {', '.join(sorted(known))})")
    return dataclasses.replace(base, **params)  # __post_init__ type-checks every value, by name


def read_params(path: str | Path) -> dict[str, Any]:
    """Read a YAML or JSON params file (authors' parameter names) and validate it.

    Returns the mapping as written (only the keys the file sets), so it can be layered over
    a sequence's own params; every key and value has been checked.
    """
    path = Path(path)
    data = read_mapping_file(path, "params file")
    try:
        from_mapping(data)
    except ConfigError as e:
        raise ConfigError(f"params file {path}: {e}") from None
    return dict(data)


def load_params(path: str | Path, base: LabelerConfig | None = None) -> LabelerConfig:
    """The config of a params file laid over ``base`` (default: the paper's values)."""
    return from_mapping(read_params(path), base=base)
