"""The Autolabeler on whole frames: cues, fusion, CRF, prototype memory, hard cases."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from roadtrace.labeler.frame import PoseStream
from roadtrace.labeler.layouts import open_sequence
from roadtrace.labeler.metrics import confusion
from roadtrace.core.errors import ConfigError
from roadtrace.labeler.pipeline import Autolabeler


@pytest.fixture(scope="module")
def seq(small_suburb):
    return open_sequence(small_suburb)


def test_labels_every_intermediate(seq):
    lab = Autolabeler(seq.config)
    f = seq[0]
    out = lab.label(f)
    H, W = f.height, f.width
    assert out.mask.shape == out.soft.shape == out.lidar.shape == out.camera.shape == (H, W)
    assert out.mask.dtype == bool and 0 <= out.soft.min() and out.soft.max() <= 1
    assert out.n_trajectory_rings > 5 and out.prototype_source == "current"
    assert np.isnan(out.lidar).any() and np.isfinite(out.lidar).any()  # unknown kept apart
    # the trajectory region is road in the final mask and in the ground truth
    traj = out.trajectory.mask
    assert out.mask[traj].mean() > 0.95 and f.gt_mask[traj].mean() > 0.95
    for k in ("trajectory", "backbone", "lidar", "camera", "fusion", "crf"):
        assert out.timings[k] >= 0


def test_components_and_no_crf(seq):
    f = seq[1]
    lidar_only = Autolabeler(seq.config, components=("height", "gradient"), crf=False).label(f)
    assert lidar_only.camera is None and lidar_only.prototype_source == "off"
    np.testing.assert_array_equal(lidar_only.mask, np.nan_to_num(lidar_only.lidar, nan=0) > 0.5)
    cam_only = Autolabeler(seq.config, components=("camera",), crf=False).label(f)
    assert cam_only.lidar is None and cam_only.point_labels is None
    with pytest.raises(ConfigError, match="components: unknown component 'sonar'"):
        Autolabeler(seq.config, components=("camera", "sonar"))


def test_the_lidar_weight_reaches_the_fused_label(seq):
    """fusion_lidar_weight (default 1, the paper's mean) is what the pipeline fuses with: the
    same lidar and camera labels, the soft label their weighted mean where both are known."""
    from roadtrace.labeler.fusion import weighted_fusion

    f = seq[0]
    base = Autolabeler(seq.config).label(f)
    half = Autolabeler(seq.config.replace(fusion_lidar_weight=0.5)).label(f)
    np.testing.assert_array_equal(half.lidar, base.lidar)
    np.testing.assert_array_equal(half.camera, base.camera)
    np.testing.assert_allclose(half.soft, weighted_fusion(base.lidar, base.camera, 0.5), atol=1e-6)
    both = np.isfinite(base.lidar)
    assert np.abs(half.soft - base.soft)[both].max() > 0.05  # the weight moved the label


def test_the_camera_confidence_fusion_reaches_the_fused_label(seq):
    """fusion_mode "camera-confidence" is what the pipeline fuses with (the same lidar and
    camera labels), and it differs from the paper's mean where both are known."""
    from roadtrace.labeler.fusion import camera_confidence_fusion

    f = seq[0]
    base = Autolabeler(seq.config.replace(fusion_mode="mean")).label(f)
    cc = Autolabeler(seq.config.replace(fusion_mode="camera-confidence")).label(f)
    np.testing.assert_array_equal(cc.lidar, base.lidar)
    np.testing.assert_array_equal(cc.camera, base.camera)
    np.testing.assert_allclose(cc.soft, camera_confidence_fusion(base.lidar, base.camera), atol=1e-6)
    both = np.isfinite(base.lidar)
    assert np.abs(cc.soft - base.soft)[both].max() > 0.05


def test_frame_without_trajectory_uses_the_remembered_prototype(seq):
    lab = Autolabeler(seq.config)
    lab.label(seq[0])
    f = seq[1]
    # a heading off by 180 degrees: the future path lies behind the vehicle, out of view
    far = PoseStream(f.poses.lat, f.poses.lon, (f.poses.azimuth + 180.0) % 360.0)
    lost = dataclasses.replace(f, poses=far)
    out = lab.label(lost)
    assert out.n_trajectory_rings == 0 and not out.trajectory.mask.any()
    assert np.isnan(out.lidar).all()
    assert out.prototype_source == "memory"  # the camera still labels from frame 0's prototype
    c = confusion(out.mask, f.gt_mask)
    assert c.tp > 0.3 * f.gt_mask.sum()
    # with no prototype at all: nothing is known, nothing is called road, no crash
    fresh = Autolabeler(seq.config).label(lost)
    assert fresh.prototype_source == "none" and not fresh.mask.any()


@pytest.mark.parametrize("check,memory,gate", [(False, 0, None), (True, 0, None), (False, 2, None),
                                              (False, 2, 5)])
def test_warm_up_reproduces_a_sequential_run(seq, check, memory, gate):
    lab = Autolabeler(seq.config.replace(camera_trajectory_check=check, camera_memory=memory,
                                         camera_memory_gate=gate))
    sequential = [lab.label(f) for f in seq]
    lab.reset()
    assert lab.warm_up(seq, 3)
    resumed = lab.label(seq[3])
    np.testing.assert_array_equal(resumed.soft, sequential[3].soft)
    np.testing.assert_array_equal(resumed.mask, sequential[3].mask)
    if memory:  # the frames the memory holds are part of it too: two, fitted before frame 3
        assert len(lab.camera.earlier) == memory
        once = Autolabeler(seq.config.replace(camera_memory=memory, camera_memory_gate=gate))
        for f in (seq[2], seq[3]):  # a warm-up from frame 2 alone holds one frame less
            out = once.label(f)
        assert np.abs(out.soft - resumed.soft).max() > 0
    if check:  # the check's model is part of what the warm-up rebuilds: it moves the label
        assert lab.camera.check_model is not None
        plain = Autolabeler(seq.config.replace(camera_trajectory_check=False))
        plain.warm_up(seq, 3)
        assert np.abs(plain.label(seq[3]).soft - resumed.soft).max() > 0.05


def test_batch_equals_one_by_one(seq):
    frames = [seq[i] for i in range(3)]
    a = Autolabeler(seq.config).label_batch(frames)
    lab = Autolabeler(seq.config)
    b = [lab.label(f) for f in frames]
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.soft, y.soft, atol=1e-4)
