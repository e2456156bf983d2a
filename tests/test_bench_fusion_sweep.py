"""The fusion sweep (bench.fusion_sweep) re-fuses cached cues: its counts are a full
labelling's, its cache is reused, and a variant that would move a cue is refused."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench import fusion_sweep
from bench.fusion_sweep import SweepError, VARIANTS, iou, summarize, variant_config


def _full_counts(seq_dir, cfg):
    from roadtrace.core.metrics import confusion
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.pipeline import Autolabeler

    seq = open_sequence(str(seq_dir))
    al = Autolabeler(cfg)
    out = []
    for i in range(len(seq)):
        c = confusion(al.label(seq[i]).mask, seq[i].gt_mask)
        out.append([c.tp, c.fp, c.fn])
    return out


def test_the_sweep_counts_are_a_full_labelling_and_its_cache_is_reused(small_suburb, tmp_path, monkeypatch, capsys):
    from roadtrace.labeler.layouts import open_sequence

    out = tmp_path / "sweep"
    names = ["default", "camera-confidence", "lidar-w0.5"]
    assert fusion_sweep.main([str(out), str(small_suburb), "--variants", ",".join(names), "--threads", "2",
                              "--quiet"]) == 0
    got = json.loads((out / "fusion_sweep.json").read_text())["counts"][small_suburb.name]
    base = open_sequence(str(small_suburb)).config
    for n in names:  # what Autolabeler gives with the variant's configuration, frame by frame
        assert got[n] == _full_counts(small_suburb, variant_config(base, n)), n
    assert got["default"] != got["camera-confidence"]  # the variant moved the mask
    assert "below 89" in capsys.readouterr().out
    # a second run reads the cache and labels nothing
    assert (out / "cache" / f"{small_suburb.name}.npz").exists()

    def no_labelling(*a, **k):
        raise AssertionError("relabelled although the cache exists")
    monkeypatch.setattr("roadtrace.labeler.pipeline.Autolabeler.label", no_labelling)
    assert fusion_sweep.main([str(out), str(small_suburb), "--variants", "default", "--quiet",
                              "--calibration"]) == 0
    res = json.loads((out / "fusion_sweep.json").read_text())
    assert res["counts"][small_suburb.name]["default"] == got["default"]
    assert not list((out / "cache").glob("*.part"))
    # the calibration counts: every pixel where both cues are known, binned by both labels
    z = np.load(out / "cache" / f"{small_suburb.name}.npz")
    seq = open_sequence(str(small_suburb))
    both = np.isfinite(z["lidar"]) & np.isfinite(z["camera"])
    gt = np.stack([seq[i].gt_mask for i in range(len(seq))])
    cal = np.asarray(res["calibration"][small_suburb.name])
    assert cal.shape == (2, 5, 5) and cal[1].sum() == both.sum() and cal[0].sum() == (both & gt).sum()
    sure = both & (z["lidar"] >= 0.8) & (z["camera"] >= 0.8)
    assert cal[1, 4, 4] == sure.sum() and cal[0, 4, 4] == (sure & gt).sum()
    printed = capsys.readouterr().out
    assert "P(ground-truth road | l_lidar row, l_cam column)" in printed
    # the false and missed road by the cue that called it road: every FP and FN of the first
    # variant, once each
    err = np.asarray(res["error_cues"]["counts"][small_suburb.name])
    fp, fn = (sum(fr[j] for fr in got["default"]) for j in (1, 2))
    assert err.shape == (2, 5) and err[0].sum() == fp and err[1].sum() == fn
    assert "default's false and missed road" in printed
    ceiling = fusion_sweep.disagreement_ceiling([sum(fr[j] for fr in got["default"]) for j in range(3)], err)
    # the disagreeing missed road becomes road, the disagreeing false road goes
    assert ceiling[0] == sum(fr[0] for fr in got["default"]) + err[1, 1] + err[1, 2]
    assert ceiling[1] == fp - err[0, 1] - err[0, 2] and ceiling[2] == fn - err[1, 1] - err[1, 2]
    assert f"IoU {100 * ceiling[0] / sum(ceiling):.2f}, " in printed
    # a cache made under another cue configuration is not reused
    from bench.fusion_sweep import cache_sequence, cue_key

    assert cue_key(base) != cue_key(base.replace(camera_side_negatives=2.0))
    assert cue_key(base) == cue_key(base.replace(fusion_mode="camera-confidence", crf_bilateral_sxy=40.0))
    stale = out / "cache" / f"{small_suburb.name}.npz"
    with np.load(stale) as zz:
        np.savez_compressed(stale, lidar=zz["lidar"], camera=zz["camera"], key=np.array("other"))
    with pytest.raises(AssertionError, match="relabelled although the cache exists"):
        cache_sequence(small_suburb, out / "cache")
    assert "made with another cue configuration" in capsys.readouterr().err


def test_errors_are_put_on_the_cue_that_called_the_pixel_road():
    from bench.fusion_sweep import ERROR_CUES, error_cues

    nan = np.nan
    ll = np.array([[0.9, 0.9, 0.1, 0.1, nan, 0.5],
                   [0.9, 0.2, 0.8, 0.3, 0.7, 0.49]])
    lc = np.array([[0.1, 0.9, 0.9, 0.2, 0.9, 0.5],
                   [0.9, 0.2, 0.1, 0.6, nan, 0.49]])
    mask = np.array([[1, 1, 1, 1, 1, 1],
                     [0, 0, 0, 0, 0, 0]], bool)
    gt = np.array([[0, 0, 0, 0, 0, 1],
                   [1, 1, 1, 1, 1, 1]], bool)
    e = error_cues(ll, lc, mask, gt)
    assert ERROR_CUES == ("neither", "camera only", "lidar only", "both", "a cue unknown")
    # false road: lidar only, both, camera only, neither, unknown; the last pixel is true road
    assert e[0].tolist() == [1, 1, 1, 1, 1]
    # missed road: both, neither, lidar only, camera only, unknown, neither (0.49 < 0.5)
    assert e[1].tolist() == [2, 1, 1, 1, 1]
    with pytest.raises(SweepError, match="shapes differ"):
        error_cues(ll, lc[:, :3], mask, gt)


def test_the_disagreement_ceiling_fixes_only_the_pixels_where_the_cues_disagree():
    from bench.fusion_sweep import disagreement_ceiling

    # false road: 5 neither, 7 camera only, 11 lidar only, 13 both, 2 unknown (38 in all);
    # missed road: 17 neither, 3 camera only, 19 lidar only, 1 both, 4 unknown (44)
    e = np.array([[5, 7, 11, 13, 2], [17, 3, 19, 1, 4]])
    assert disagreement_ceiling([100, 38, 44], e) == [122, 20, 22]
    # the agreeing and unknown errors stay; a table with more than the counts is refused
    with pytest.raises(SweepError, match="more than the counts"):
        disagreement_ceiling([100, 10, 44], e)


def test_variants_move_only_the_fusion_and_the_crf():
    from roadtrace.labeler.config import LabelerConfig

    base = LabelerConfig()
    for n, over in VARIANTS.items():
        assert all(k.startswith(("fusion_", "crf")) for k in over), n
        variant_config(base, n)  # every variant is a valid configuration
    with pytest.raises(SweepError, match="variants: unknown 'max'"):
        variant_config(base, "max")
    VARIANTS["_bad"] = dict(camera_side_negatives=2.0)
    try:
        with pytest.raises(SweepError, match="'_bad' moves camera_side_negatives, which changes the cached cues"):
            variant_config(base, "_bad")
    finally:
        del VARIANTS["_bad"]
    # the built rule is the generalization candidate of the same name
    from bench.generalization import CANDIDATES
    assert variant_config(base, "camera-confidence") == base.replace(**CANDIDATES["camera-confidence"])


def test_summary_sums_counts_and_counts_sequences_below_89(capsys):
    counts = {"a-s1": {"v": [[90, 5, 5], [90, 5, 5]]}, "b-s1": {"v": [[80, 10, 10]]}, "a-s2": {"v": [[50, 0, 0]]}}
    text = summarize(counts, ["v"], [".*", "-s1$"])
    rows = text.splitlines()
    assert rows[1].split()[1:] == ["3", f"{100 * 310 / 350:.2f}/1"]  # b-s1 (80 %) below 89
    assert rows[2].split()[1:] == ["2", f"{100 * 260 / 300:.2f}/1"]
    assert iou([[1, 1, 0], [1, 0, 1]]) == pytest.approx(0.5)
    with pytest.raises(SweepError, match="--group: 'zzz' matches no sequence"):
        summarize(counts, ["v"], ["zzz"])
    assert fusion_sweep.main(["/tmp/x", "/nonexistent-seq", "--variants", "default"]) == 2
    assert "sequences: /nonexistent-seq is not a folder" in capsys.readouterr().err


KITTI_DRIVE = (Path(__file__).resolve().parent / "data" / "kitti-raw-2011_09_26_drive_0001" / "2011_09_26"
               / "2011_09_26_drive_0001_sync")


def test_a_drive_without_ground_truth_is_swept_by_what_each_variant_moves(tmp_path, capsys):
    """The real KITTI drive has no ground truth: the sweep prints each variant's mask against the
    first's (road, removed, added), equal to full labellings; the removed pixels by cue bin; and
    overlays whose red pixels are the removed ones."""
    import cv2
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.pipeline import Autolabeler

    out = tmp_path / "sweep"
    names = ["default", "camera-confidence", "lidar-w0.5"]
    assert fusion_sweep.main([str(out), str(KITTI_DRIVE), "--variants", ",".join(names), "--threads", "2",
                              "--quiet", "--calibration", "--overlays", str(tmp_path / "ov")]) == 0
    text = capsys.readouterr().out
    assert "without ground truth" in text and "below 89" not in text
    res = json.loads((out / "fusion_sweep.json").read_text())
    assert res["counts"] == {} and res["calibration"] == {}
    drift = res["drift"][KITTI_DRIVE.name]
    seq = open_sequence(str(KITTI_DRIVE))
    masks = {n: [Autolabeler(variant_config(seq.config, n)).label(seq[i]).mask.astype(bool)
                 for i in range(len(seq))] for n in names}
    for n in names:
        want = [[int(m.sum()), int((b & ~m).sum()), int((m & ~b).sum())]
                for b, m in zip(masks["default"], masks[n])]
        assert drift[n] == want, n
    assert drift["default"] == [[int(m.sum()), 0, 0] for m in masks["default"]]
    gone = sum(fr[1] for fr in drift["camera-confidence"])
    assert gone > 0
    # the removed pixels, binned by the cues, are at most the removed ones (some may lack a cue)
    rem = np.asarray(res["removed"][KITTI_DRIVE.name]["camera-confidence"])
    assert rem.shape == (5, 5) and 0 < rem.sum() <= gone
    # overlays: red exactly where the variant removes road, none for the first variant
    assert not (tmp_path / "ov" / "default").exists()
    f = seq[0]
    ov = cv2.cvtColor(cv2.imread(str(tmp_path / "ov" / "camera-confidence" / f"{KITTI_DRIVE.name}_{f.name}.png")),
                      cv2.COLOR_BGR2RGB)
    red = np.all(ov == (255, 0, 0), axis=-1)
    np.testing.assert_array_equal(red, masks["default"][0] & ~masks["camera-confidence"][0])
    assert "--group: no sequence has ground truth" in _err(fusion_sweep.main(
        [str(out), str(KITTI_DRIVE), "--variants", "default", "--group", "x"]), capsys)


def _err(rc, capsys):
    assert rc == 2
    return capsys.readouterr().err


def test_a_sequence_with_ground_truth_on_some_frames_only_is_refused(small_suburb, tmp_path, capsys):
    import shutil

    seq = tmp_path / small_suburb.name
    shutil.copytree(small_suburb, seq)
    (seq / "gt" / "000002.png").unlink()
    out = tmp_path / "sweep"
    err = _err(fusion_sweep.main([str(out), str(seq), "--variants", "default", "--quiet"]), capsys)
    assert "frame 000002 has no ground truth, frame 000000 has" in err
    assert not (out / "fusion_sweep.json").exists()
