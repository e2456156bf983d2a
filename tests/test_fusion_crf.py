"""Fusion (method step 12) and the dense CRF (step 13)."""
from __future__ import annotations

import numpy as np
import pytest

from roadtrace.labeler.config import LabelerConfig
from roadtrace.labeler.crf import (
    CRFError,
    CRFParams,
    binary_label,
    crf_marginal,
    crf_refine,
    scaled_params,
    threshold_label,
    unary_from_label,
)
from roadtrace.labeler.fusion import (
    FusionError,
    confidence_fusion,
    fuse_labels,
    fuse_lidar_camera,
)
from roadtrace.labeler.metrics import confusion

NAN = np.nan


# --------------------------------------------------------------------------- fusion
def test_fusion_rules_of_the_paper():
    lidar = np.array([[0.2, NAN], [1.0, NAN]], np.float32)
    cam = np.array([[0.6, 0.7], [NAN, NAN]], np.float32)
    fused = fuse_lidar_camera(lidar, cam)
    # both known: mean; beyond lidar: camera; camera unknown: lidar; neither: background 0
    np.testing.assert_allclose(fused, [[0.4, 0.7], [1.0, 0.0]], rtol=1e-6)
    kept = fuse_lidar_camera(lidar, cam, unknown=np.nan)
    assert np.isnan(kept[1, 1]) and kept[0, 0] == pytest.approx(0.4)
    # a camera that produced nothing (no prototype yet): the lidar label alone
    np.testing.assert_allclose(fuse_lidar_camera(lidar, None), [[0.2, 0], [1, 0]])


def test_fusion_of_any_subset_is_the_mean_of_the_known():
    a = np.array([[1.0, NAN, 0.0]], np.float32)
    b = np.array([[0.0, 0.5, NAN]], np.float32)
    c = np.array([[0.5, NAN, NAN]], np.float32)
    np.testing.assert_allclose(fuse_labels([a, b, c]), [[0.5, 0.5, 0.0]], rtol=1e-6)
    np.testing.assert_allclose(fuse_labels([b]), [[0.0, 0.5, 0.0]])
    with pytest.raises(FusionError, match=r"labels\[1\]: shape"):
        fuse_labels([a, np.zeros((2, 3))])
    with pytest.raises(FusionError, match="nothing to fuse"):
        fuse_labels([None, None])


def test_confidence_fusion_by_hand():
    lidar = np.array([[1.0, 0.5, 0.0, 0.75], [NAN, 0.9, NAN, 0.0]], np.float32)
    cam = np.array([[0.0, 0.2, 1.0, 1.0], [0.3, NAN, NAN, 0.0]], np.float32)
    f = confidence_fusion(lidar, cam)
    # w = |2l - 1|, camera weight 0.5: (1*1 + .5*0)/1.5; lidar unsure (w 0) -> the camera;
    # (1*0 + .5*1)/1.5; (.5*.75 + .5*1)/1; camera alone; lidar alone; neither -> 0; agree.
    np.testing.assert_allclose(f, [[2 / 3, 0.2, 1 / 3, 0.875], [0.3, 0.9, 0.0, 0.0]], rtol=1e-6)
    # against the paper's mean: a sure lidar label outvotes a sure camera
    assert f[0, 0] > 0.5 and fuse_lidar_camera(lidar, cam)[0, 0] == pytest.approx(0.5)
    np.testing.assert_allclose(fuse_lidar_camera(lidar, cam, mode="confidence"), f)
    assert np.isnan(confidence_fusion(lidar, cam, unknown=np.nan)[1, 2])
    # a component that is off: the other alone, in both modes
    np.testing.assert_allclose(fuse_lidar_camera(None, cam, mode="confidence"), np.nan_to_num(cam, nan=0))
    with pytest.raises(FusionError, match="fusion_mode"):
        fuse_lidar_camera(lidar, cam, mode="max")
    with pytest.raises(FusionError, match="camera_weight"):
        confidence_fusion(lidar, cam, camera_weight=0.0)


def test_weighted_fusion_by_hand_and_its_config():
    """fusion_lidar_weight w: (w l_lidar + l_cam) / (w + 1) where both are known; 1 is the
    paper's mean to the bit; 0.5 lets a camera that disagrees with a sure lidar win."""
    from roadtrace.labeler.config import ConfigError, LabelerConfig
    from roadtrace.labeler.fusion import weighted_fusion

    lidar = np.array([[0.9, NAN, 0.2], [NAN, 1.0, 0.6]], np.float32)
    cam = np.array([[0.2, 0.7, 0.2], [NAN, 0.1, 0.0]], np.float32)
    f = weighted_fusion(lidar, cam, 0.5)
    np.testing.assert_allclose(f, [[(0.45 + 0.2) / 1.5, 0.7, 0.2], [0.0, 0.6 / 1.5, 0.3 / 1.5]], rtol=1e-6)
    # the flat shoulder's pixel: lidar 0.9, camera 0.2 -> road in the mean, not at w = 0.5
    assert fuse_lidar_camera(lidar, cam)[0, 0] > 0.5 > fuse_lidar_camera(lidar, cam, lidar_weight=0.5)[0, 0]
    np.testing.assert_array_equal(weighted_fusion(lidar, cam, 1.0), fuse_lidar_camera(lidar, cam))
    np.testing.assert_array_equal(fuse_lidar_camera(lidar, None, lidar_weight=0.5),
                                  fuse_lidar_camera(lidar, None))
    assert np.isnan(weighted_fusion(lidar, cam, 2.0, unknown=np.nan)[1, 0])
    with pytest.raises(FusionError, match="fusion_lidar_weight: must be > 0"):
        weighted_fusion(lidar, cam, 0.0)
    assert LabelerConfig().fusion_lidar_weight == 1.0
    with pytest.raises(ConfigError, match="fusion_lidar_weight: must be > 0"):
        LabelerConfig(fusion_lidar_weight=-1.0)
    with pytest.raises(ConfigError, match="fusion_lidar_weight: weighs the lidar in fusion_mode 'mean' or 'camera-confidence' only"):
        LabelerConfig(fusion_mode="confidence", fusion_lidar_weight=0.5)


def test_the_two_label_mean_is_fuse_labels_to_the_bit():
    """fuse_lidar_camera's mean of two labels (weighted_fusion at weight 1) equals fuse_labels,
    NaN patterns and the unknown value included."""
    rng = np.random.default_rng(3)
    lidar = rng.random((37, 53)).astype(np.float32)
    cam = rng.random((37, 53)).astype(np.float32)
    lidar[rng.random(lidar.shape) < 0.3] = NAN
    cam[rng.random(cam.shape) < 0.2] = NAN
    lidar[:3] = NAN  # some pixels where neither is known
    cam[:2] = NAN
    for unknown in (0.0, NAN):
        np.testing.assert_array_equal(fuse_lidar_camera(lidar, cam, unknown=unknown),
                                      fuse_labels([lidar, cam], unknown=unknown))
    assert fuse_lidar_camera(lidar, cam).dtype == np.float32


def test_camera_confidence_fusion_by_hand_and_its_config():
    """fusion_mode "camera-confidence": the camera weighs 2 |2 l_cam - 1| + 0.1 against the
    lidar's fusion_lidar_weight; a sure camera outvotes a sure lidar, an unsure one defers."""
    from roadtrace.labeler.config import ConfigError, LabelerConfig
    from roadtrace.labeler.fusion import camera_confidence_fusion

    lidar = np.array([[0.95, 0.7, 0.2, NAN], [0.8, 1.0, NAN, 0.6]], np.float32)
    cam = np.array([[0.05, 0.5, 0.9, 0.3], [0.3, NAN, NAN, 0.6]], np.float32)
    f = camera_confidence_fusion(lidar, cam)
    # camera weights: 1.9, 0.1, 1.7, -, 0.9, -, -, 0.5; the lidar weighs 1
    want = [[(0.95 + 1.9 * 0.05) / 2.9, (0.7 + 0.05) / 1.1, (0.2 + 1.7 * 0.9) / 2.7, 0.3],
            [(0.8 + 0.9 * 0.3) / 1.9, 1.0, 0.0, 0.6]]
    np.testing.assert_allclose(f, want, rtol=1e-6)
    # the level shoulder: a sure lidar (0.95) and a sure camera (0.05) -> not road, where the
    # paper's mean keeps it on the fence (0.5) and the CRF decides; an unsure camera -> the lidar
    assert f[0, 0] < 0.4 and fuse_lidar_camera(lidar, cam)[0, 0] == pytest.approx(0.5)
    assert f[0, 1] > 0.65
    np.testing.assert_allclose(fuse_lidar_camera(lidar, cam, mode="camera-confidence"), f)
    # the lidar's weight scales its side: 2 -> (2 l + c l_cam) / (2 + c)
    np.testing.assert_allclose(camera_confidence_fusion(lidar, cam, 2.0)[0, 0], (1.9 + 1.9 * 0.05) / 3.9, rtol=1e-6)
    np.testing.assert_allclose(fuse_lidar_camera(lidar, cam, mode="camera-confidence", lidar_weight=2.0),
                               camera_confidence_fusion(lidar, cam, 2.0))
    assert np.isnan(camera_confidence_fusion(lidar, cam, unknown=np.nan)[1, 2])
    np.testing.assert_array_equal(fuse_lidar_camera(None, cam, mode="camera-confidence"),
                                  fuse_lidar_camera(None, cam))
    with pytest.raises(FusionError, match="fusion_lidar_weight: must be > 0"):
        camera_confidence_fusion(lidar, cam, np.nan)
    LabelerConfig(fusion_mode="camera-confidence", fusion_lidar_weight=0.5)  # a weight is allowed
    with pytest.raises(ConfigError, match="fusion_mode"):
        LabelerConfig(fusion_mode="camera_confidence")


# --------------------------------------------------------------------------- CRF
def _iou(a, b):
    c = confusion(a, b)
    return c.tp / (c.tp + c.fp + c.fn)


def _edge_scene(seed=0, h=120, w=240):
    """A dark field and a bright road meeting at a clean vertical edge, plus a noisy label."""
    rng = np.random.default_rng(seed)
    gt = np.zeros((h, w), bool)
    gt[:, 130:] = True
    img = np.where(gt[..., None], 170, 70) + rng.normal(0, 2, (h, w, 3))
    img = np.clip(img, 0, 255).astype(np.uint8)
    # soft label: right on average but wrong in a blurred band and in speckles
    l = np.where(gt, 0.7, 0.3) + rng.normal(0, 0.3, (h, w))
    l[:, 110:130] = 0.6  # the label leaks 20 px past the edge
    return img, np.clip(l, 0, 1).astype(np.float32), gt


def test_unary_is_negative_log_probability_clipped():
    u = unary_from_label(np.array([[0.0, 0.25, 1.0, np.nan]], np.float32))
    assert u.shape == (2, 4) and u.dtype == np.float32 and np.isfinite(u).all()
    np.testing.assert_allclose(u[:, 1], [-np.log(0.75), -np.log(0.25)], rtol=1e-5)
    np.testing.assert_allclose(u[:, 3], [np.log(2), np.log(2)], rtol=1e-5)  # unknown = 0.5
    assert u[1, 0] == pytest.approx(-np.log(1e-5), rel=1e-4)


def test_crf_cleans_a_noisy_label_at_a_clean_edge():
    img, l, gt = _edge_scene()
    before = _iou(threshold_label(l), gt)
    full = crf_refine(img, l, CRFParams(), mode="full")
    after = _iou(full, gt)
    assert before < 0.8 and after > before + 0.1 and after > 0.95, (before, after)
    for scale in (None, 0.5):  # the default FAST_SCALE, and half resolution
        fast = crf_refine(img, l, CRFParams(), mode="fast", scale=scale)
        assert fast.shape == gt.shape and fast.dtype == bool
        # not worse than the full CRF beyond the tolerance, and close to its mask
        assert _iou(fast, gt) >= after - 0.005, (scale, _iou(fast, gt), after)
        assert _iou(fast, full) > 0.97


def test_crf_parameters_from_config_and_threshold_path():
    cfg = LabelerConfig(crf_iterations=3, crf_bilateral_srgb=5.0)
    p = CRFParams.from_config(cfg)
    assert (p.iterations, p.bilateral_srgb, p.gaussian_sxy) == (3, 5.0, 5.0)
    s = scaled_params(p, 0.5)
    assert (s.gaussian_sxy, s.bilateral_sxy, s.bilateral_srgb) == (2.5, 12.5, 5.0)
    img, l, gt = _edge_scene(1)
    np.testing.assert_array_equal(binary_label(img, l, LabelerConfig(crf=False)), l > 0.5)
    with_crf = binary_label(img, l, cfg, mode="full")
    assert _iou(with_crf, gt) > _iou(l > 0.5, gt)
    q = crf_marginal(img, l, p, mode="fast", scale=0.5)
    assert q.shape == l.shape and q.min() >= 0 and q.max() <= 1


def test_crf_rejects_bad_input_by_name():
    img, l, _ = _edge_scene()
    with pytest.raises(CRFError, match="label: shape"):
        crf_refine(img, l[:-1])
    with pytest.raises(CRFError, match="image: expected"):
        crf_refine(img.astype(np.float32), l)
    with pytest.raises(CRFError, match="crf_mode"):
        crf_refine(img, l, mode="quick")
    with pytest.raises(CRFError, match="crf_scale"):
        crf_refine(img, l, mode="fast", scale=1.5)
