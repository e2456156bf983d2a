"""The error report (bench.error_report): distances beside the trajectory, the road it never
reaches, and counts that are a full labelling's."""
from __future__ import annotations

import json

import numpy as np

from bench import error_report
from bench.error_report import band_counts, distance_beside, frame_errors, reached_road, trajectory_mask


def test_distance_beside_is_in_the_rows_trajectory_widths():
    traj = np.zeros((3, 12), bool)
    traj[0, 4:6] = True  # width 2: columns 4, 5
    traj[1, 2:6] = True  # width 4
    d = distance_beside(traj)
    assert d[0, 4] == 0 and d[0, 5] == 0
    assert d[0, 8] == 1.5 and d[0, 0] == 2.0  # (8 - 5) / 2, (4 - 0) / 2
    assert d[1, 9] == 1.0 and d[1, 1] == 0.25  # (9 - 5) / 4, (2 - 1) / 4
    assert np.isnan(d[2]).all()  # a row the trajectory does not cross


def test_band_counts_place_every_pixel_once():
    dist = np.array([[0.0, 0.5, 0.51, 1.5, 3.0, 3.01, 40.0, np.nan]])
    sel = np.ones_like(dist, bool)
    got = band_counts(dist, sel, bands=(0.0, 0.5, 1.0, 1.5, 2.0, 3.0))
    # inside, (0, 0.5], (0.5, 1], (1, 1.5], (1.5, 2], (2, 3], > 3, no trajectory
    assert got == [1, 1, 1, 1, 0, 1, 2, 1]
    sel[0, 1] = False
    assert band_counts(dist, sel)[1] == 0 and sum(band_counts(dist, sel)) == sel.sum()


def test_reached_road_is_the_ground_truth_the_trajectory_touches():
    gt = np.zeros((6, 10), bool)
    gt[:, 0:4] = True  # the ego carriageway
    gt[4, 4] = True  # touches it diagonally only: 8-connected, so reached
    gt[5, 5] = True
    gt[:, 7:10] = True  # past a median: unreached
    traj = np.zeros_like(gt)
    traj[3:6, 1:3] = True
    reach = reached_road(gt, traj)
    assert reach[:, 0:4].all() and reach[4, 4] and reach[5, 5]
    assert not reach[:, 7:].any() and not (reach & ~gt).any()
    assert not reached_road(gt, np.zeros_like(gt)).any()  # no trajectory: nothing reached

    # a label that is exactly the reached road scores 1 on it and |reached| / |road| in all
    e = frame_errors(reach, gt, traj)
    tp, fp, fn = e["all"]
    assert (fp, fn) == (0, 18) and tp == e["reached_road"] == reach.sum()
    assert e["reached"] == [tp, 0, 0] and e["road"] == gt.sum()
    assert sum(e["fn_bands"]) == 18 and sum(e["road_bands"]) == gt.sum()


def test_trajectory_mask_fills_the_polygon():
    m = trajectory_mask(np.array([[2.0, 1.0], [6.0, 1.0], [6.0, 4.0], [2.0, 4.0]]), (6, 9))
    assert m[1:5, 2:7].all() and m.sum() == 20
    assert not trajectory_mask(None, (6, 9)).any() and not trajectory_mask(np.zeros((2, 2)), (6, 9)).any()


def test_the_report_counts_a_full_labelling_and_a_divided_roads_far_carriageway(tmp_path, capsys):
    from bench.generalization import synthesize
    from roadtrace.core.metrics import confusion
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.pipeline import Autolabeler

    d = synthesize(tmp_path / "divided", "divided", 4, 2, 408, 136)
    js = tmp_path / "errors.json"
    assert error_report.main([str(d), "--threads", "2", "--json", str(js)]) == 0
    frames = json.loads(js.read_text())["frames"]["divided"]
    seq = open_sequence(str(d))
    al = Autolabeler(seq.config)
    for i, f in enumerate(frames):
        c = confusion(al.label(seq[i]).mask, seq[i].gt_mask)
        assert f["all"] == [c.tp, c.fp, c.fn], i
        assert sum(f["fp_bands"]) == c.fp and sum(f["fn_bands"]) == c.fn and sum(f["road_bands"]) == f["road"]
    # the other carriageway lies past the median, unreached: a ceiling below 100, and the IoU
    # without it above the IoU with it
    unreached = sum(f["road"] - f["reached_road"] for f in frames)
    assert unreached > 0.05 * sum(f["road"] for f in frames)
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("divided"))
    iou, without, ceiling = (float(x) for x in row.split()[1:4])
    assert ceiling < 95.0 and without > iou
    assert not list(tmp_path.glob("*.part"))


def test_a_sequence_without_ground_truth_is_refused(tmp_path, capsys):
    from bench.generalization import synthesize

    d = synthesize(tmp_path / "c", "countryside", 1, 3, 204, 68)
    (d / "gt" / "000000.png").unlink()
    assert error_report.main([str(d), "--json", str(tmp_path / "e.json")]) == 2
    assert "no ground truth" in capsys.readouterr().err
    assert not (tmp_path / "e.json").exists()
    assert error_report.main([str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_an_ablation_row_is_reported_as_the_ablation_labels_it(tmp_path, capsys):
    """--components camera --no-crf is the C row (the camera alone, thresholded at 0.5): its
    counts are that labeler's, frame by frame, and not the full label's; a bad component name
    is refused with exit 2."""
    from bench.generalization import synthesize
    from roadtrace.core.metrics import confusion
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.pipeline import Autolabeler

    d = synthesize(tmp_path / "c", "countryside", 2, 3, 204, 68)
    js = tmp_path / "c.json"
    assert error_report.main([str(d), "--components", "camera", "--no-crf", "--threads", "2",
                              "--json", str(js)]) == 0
    got = [f["all"] for f in json.loads(js.read_text())["frames"]["c"]]
    seq = open_sequence(str(d))
    al = Autolabeler(seq.config, components=("camera",), crf=False)
    want = []
    for i in range(len(seq)):
        c = confusion(al.label(seq[i]).mask, seq[i].gt_mask)
        want.append([c.tp, c.fp, c.fn])
    assert got == want
    full = tmp_path / "f.json"
    assert error_report.main([str(d), "--threads", "2", "--json", str(full)]) == 0
    assert got != [f["all"] for f in json.loads(full.read_text())["frames"]["c"]]
    capsys.readouterr()
    assert error_report.main([str(d), "--components", "camera,sonar"]) == 2
    assert "--components" in capsys.readouterr().err
