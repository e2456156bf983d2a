"""The camera cue inside the pipeline: what it learns from, how it is fused, that the
ablation's rows are the autolabel's own output, and that the paper's method stays available."""
from __future__ import annotations

import numpy as np
import pytest

from roadtrace.labeler.ablation import ROWS, run_ablation
from roadtrace.labeler.camera import create_backbone
from roadtrace.labeler.config import LabelerConfig
from roadtrace.labeler.fusion import confidence_fusion
from roadtrace.labeler.layouts import open_sequence
from roadtrace.labeler.metrics import Confusion, confusion
from roadtrace.labeler.pipeline import Autolabeler

# measured: +0.0195 (0.809 vs 0.789; +0.023, 0.812, before the appearance filter and the side
# negatives with a lidar teacher became defaults, docs/camera-tuning.md "At 1224x400"), +0.36
MARGIN = {"small_suburb": 0.015, "full_countryside": 0.2}
UNCHECKED = {"camera_trajectory_check": False}
CHECK = {"camera_trajectory_check": True}
PAPER = {"camera_scoring": "prototype", "features_layers": ["stage4", "stage6"],
         "features_normalization": "imagenet"}


@pytest.fixture(scope="module")
def seq(small_suburb):
    return open_sequence(small_suburb)


@pytest.fixture(scope="module")
def backbone(seq):
    c = seq.config
    return create_backbone(c.features, device="cpu", layers=c.features_layers,
                           stride=c.features_stride, normalization=c.features_normalization)


def _chunks(seq, n=4):
    frames = [seq[i] for i in range(len(seq))]
    return [frames[i:i + n] for i in range(0, len(frames), n)]


def test_ablation_camera_rows_are_the_autolabel_output(seq, backbone):
    rows = tuple(r for r in ROWS if r.label in ("C", "C+H+G", "C+H+G+CRF"))
    abl = {v["label"]: v for v in run_ablation(seq, seq.config, backbone=backbone, rows=rows,
                                                progress=False)["rows"].values()}
    got = {}
    for name, crf, comps in (("C", False, ("camera",)), ("C+H+G", False, None),
                             ("C+H+G+CRF", True, None)):
        lab = Autolabeler(seq.config, components=comps or ("camera", "height", "gradient"),
                          crf=crf, backbone=backbone)
        total, frames = Confusion(0, 0, 0), []
        for chunk in _chunks(seq):
            for f, out in zip(chunk, lab.label_batch(chunk)):
                c = confusion(out.mask, f.gt_mask)
                total = total + c
                frames.append([c.tp, c.fp, c.fn])
        got[name] = total, frames
    for name, (c, frames) in got.items():
        assert (abl[name]["tp"], abl[name]["fp"], abl[name]["fn"]) == (c.tp, c.fp, c.fn), name
        # and frame by frame, in order (what bench.sensors reads its silent and worst frames from)
        assert abl[name]["frames"] == frames and len(frames) == len(seq), name
    assert len({tuple(f) for f in got["C"][1]}) > 1  # the frames differ: the order is checked


def test_the_camera_taught_by_the_gradient_cue_adds_to_it_on_the_coarse_suburb(seq, backbone):
    """The paper's Table 1 pairing C+G > G, on the 408x136 suburb (a coarse patch grid): G's
    steps on the road (ruts, the oncoming lane's tracks) were the camera's negatives and the
    mean with G lost road G alone had (C+G 69.7 against G 76.1).  The gradient-only teacher's
    margin (the default) keeps the camera from learning them: C+G above G; without it, below."""
    rows = tuple(r for r in ROWS if r.label in ("G", "C+G"))

    def iou(cfg):
        out = run_ablation(seq, cfg, backbone=backbone, rows=rows, progress=False)["rows"]
        return {v["label"]: v["iou"] for v in out.values()}

    on = iou(seq.config)
    assert seq.config.camera_gradient_negative_margin == -1.0
    assert on["C+G"] > on["G"] + 0.005
    off = iou(seq.config.replace(camera_gradient_negative_margin=None))
    assert off["G"] == on["G"] and off["C+G"] < off["G"] - 0.03


def test_camera_learns_only_from_the_lidar_cues_it_is_fused_with(seq, backbone):
    from roadtrace.labeler.camera.label import CameraLabeler
    from roadtrace.labeler.lidar import lidar_labels
    from roadtrace.labeler.trajectory import fit_trajectory

    f = seq[0]
    cfg = seq.config
    full = Autolabeler(cfg, backbone=backbone).label(f)
    cam_only = Autolabeler(cfg, components=("camera",), crf=False, backbone=backbone).label(f)
    cam_h = Autolabeler(cfg, components=("camera", "height"), crf=False, backbone=backbone).label(f)
    assert full.prototype_source == "current"
    traj = fit_trajectory(f, cfg)
    feats = backbone.features(f.image[None])[0]
    shape = (f.height, f.width)

    def taught_by(lidar):
        return CameraLabeler(backbone, cfg).label_from_features(feats, traj.mask, shape, lidar=lidar).label

    # camera alone: no lidar at all (trajectory positives, top-row negatives)
    np.testing.assert_allclose(cam_only.camera, taught_by(None), atol=1e-3)
    # C+H: taught by the height label only; C+H+G: by the H+G label
    h_pixel = lidar_labels(f, traj, cfg, components=("height",)).pixel
    np.testing.assert_allclose(cam_h.camera, taught_by(h_pixel), atol=1e-3)
    np.testing.assert_allclose(full.camera, taught_by(full.lidar), atol=1e-3)
    # the teacher matters far more than float noise
    assert np.abs(cam_only.camera - full.camera).max() > 0.1
    assert np.abs(cam_h.camera - full.camera).max() > 0.1
    # the camera is not the lidar label: it labels beyond the lidar's reach too
    beyond = np.isnan(full.lidar)
    assert np.isfinite(full.camera[beyond]).all()
    assert (full.camera[beyond & f.gt_mask] > 0.5).mean() > 0.5
    assert (full.camera[beyond & ~f.gt_mask] < 0.5).mean() > 0.9


@pytest.fixture(scope="module")
def full_countryside(tmp_path_factory):
    """3 frames at the camera's own 1224x400: snowbanks and fields as white as the road."""
    from conftest import synthesize

    return synthesize(tmp_path_factory.mktemp("full") / "c", "countryside", 3, seed=31,
                      width=1224, height=400)


def _camera_alone_iou(path, overrides=None, backbone=None) -> float:
    """IoU of the camera label as the autolabel makes it (taught by H+G), scored on its own."""
    s = open_sequence(path, overrides=overrides)
    lab = Autolabeler(s.config, crf=False, backbone=backbone)
    total = Confusion(0, 0, 0)
    for f in s:
        total = total + confusion(np.nan_to_num(lab.label(f).camera, nan=0.0) > 0.5, f.gt_mask)
    return total.scores()["iou"]


@pytest.mark.parametrize("scene", ["small_suburb", "full_countryside"])
def test_the_discriminant_beats_the_papers_prototype(scene, request, backbone):
    path = request.getfixturevalue(scene)
    # the scorings compared as such: the trajectory check (an option, not part of either
    # scoring) pinned off; with it, see test_the_trajectory_check_on_the_coarse_suburb
    ious = {"discriminant": _camera_alone_iou(path, UNCHECKED, backbone),
            "prototype": _camera_alone_iou(path, PAPER)}
    assert ious["discriminant"] > 0.75 and ious["discriminant"] > ious["prototype"] + MARGIN[scene], ious


@pytest.mark.xfail(strict=True, reason="known cost of the trajectory check on a coarse grid "
                   "(docs/camera-tuning.md 'A second opinion'): at 408x136 the model taught by the "
                   "trajectory alone is weak (C 68.3) and halves the camera where it disagrees")
def test_the_trajectory_check_on_the_coarse_suburb(small_suburb, backbone):
    """With the check (an option, off by default), the camera label taught by H+G and scored
    alone on the 408x136 suburb falls from 0.81 to 0.76, below the paper's prototype (0.79),
    and the final label C+H+G+CRF from 89.4 to 86.8 (`roadtrace ablation`).  Strict: when a
    change mends this, the xfail fails and the option's cost here is to be measured again."""
    checked = _camera_alone_iou(small_suburb, CHECK, backbone)
    assert checked > _camera_alone_iou(small_suburb, PAPER) + MARGIN["small_suburb"]


def test_papers_method_is_available_by_config(small_suburb):
    paper_seq = open_sequence(small_suburb, overrides=PAPER)
    lab = Autolabeler(paper_seq.config)
    assert lab.camera.scoring == "prototype" and lab.camera.backbone.dim == 80 + 192
    assert lab.camera.backbone.normalization == "imagenet"
    out = lab.label(paper_seq[0])
    assert out.prototype_source == "current"
    assert np.nanmax(out.camera) == pytest.approx(1.0, abs=1e-3)  # C / max(C): the best patch is 1


def test_confidence_fusion_flows_through_the_pipeline(seq, backbone):
    cfg = seq.config.replace(fusion_mode="confidence")
    out = Autolabeler(cfg, crf=False, backbone=backbone).label(seq[1])
    np.testing.assert_allclose(out.soft, confidence_fusion(out.lidar, out.camera), atol=1e-6)
    np.testing.assert_array_equal(out.mask, out.soft > 0.5)
    mean = Autolabeler(seq.config, crf=False, backbone=backbone).label(seq[1])
    assert not np.allclose(mean.soft, out.soft)


def test_warm_up_reproduces_the_camera_with_other_lidar_cues(seq, backbone):
    comps = ("camera", "height")
    lab = Autolabeler(seq.config, components=comps, crf=False, backbone=backbone)
    sequential = [lab.label(f) for f in seq]
    lab.reset()
    assert lab.camera.model is None
    assert lab.warm_up(seq, 3)
    resumed = lab.label(seq[3])
    np.testing.assert_array_equal(resumed.camera, sequential[3].camera)
    np.testing.assert_array_equal(resumed.soft, sequential[3].soft)


def test_ablation_rows_explain_themselves():
    from roadtrace.labeler.ablation import Row

    keys = [r.key for r in ROWS]
    assert keys == ["camera", "height", "gradient-no-threshold", "gradient", "height+gradient",
                    "camera+height", "camera+gradient", "camera+height+gradient", "height+gradient+crf",
                    "camera+height+gradient+crf"]
    assert [r.label for r in ROWS] == ["C", "H", "G without threshold", "G", "H+G", "C+H", "C+G",
                                       "C+H+G", "H+G+CRF", "C+H+G+CRF"]
    # each row is an autolabel run: its flags, and the config it runs with
    assert ROWS[-1].autolabel_args == "--components camera,height,gradient"
    assert ROWS[1].autolabel_args == "--components height --no-crf"
    assert ROWS[2].config(LabelerConfig()).gradient_threshold is False
    assert Row(("gradient", "camera")).components == ("camera", "gradient")
    with pytest.raises(ValueError, match="listed twice"):
        run_ablation([], LabelerConfig(), rows=(ROWS[0], ROWS[0]), progress=False)
