"""The beyond-the-paper measure's bookkeeping (bench.bench_beyond): what counts as the other
carriageway and the median, and the README tables it prints from a result."""
from __future__ import annotations

import json

import numpy as np

from bench.bench_beyond import main, other_segment, tables


def test_other_segment_and_median_of_a_divided_road():
    gt = np.zeros((6, 20), dtype=bool)
    gt[:, 2:8] = True  # ego carriageway
    gt[:, 11:16] = True  # oncoming carriageway, cols 8-10 the median
    gt[5, 17:19] = True  # a stray road blob the trajectory does not touch either
    traj = np.zeros_like(gt)
    traj[3:, 4:6] = True
    other, median = other_segment(gt, traj)
    want = np.zeros_like(gt)
    want[:, 11:16] = True
    want[5, 17:19] = True
    np.testing.assert_array_equal(other, want)
    # the median: non-road pixels between the ego road and the other segment, row by row
    # (the nearest other pixel: on row 5 the carriageway, not the blob past it)
    want_med = np.zeros_like(gt)
    want_med[:, 8:11] = True
    np.testing.assert_array_equal(median, want_med)
    # the other segment on the left of the ego road: the median is found the other way
    other_l, median_l = other_segment(gt[:, ::-1], traj[:, ::-1])
    np.testing.assert_array_equal(other_l, want[:, ::-1])
    np.testing.assert_array_equal(median_l, want_med[:, ::-1])
    # a trajectory touching both carriageways: both are ego road, only the stray blob is
    # other, and the median is the gap between it and the nearer carriageway
    traj[0, 12] = True
    other2, median2 = other_segment(gt, traj)
    assert np.argwhere(other2).tolist() == [[5, 17], [5, 18]]
    assert np.argwhere(median2).tolist() == [[5, 16]]


def _acc(iou0, iou5, ms):
    s = lambda rec, pre: {"recall": rec, "precision": pre, "iou": 0.0, "f1": 0.0}  # noqa: E731
    return {"0": {"beyond_mask": s(0.295, 0.62), "beyond_lidar": s(0, 0), "frame": {"iou": iou0},
                  "accumulate_ms": 0.0, "lidar_steps_ms": 14.4},
            "5": {"beyond_mask": s(0.301, 0.624), "beyond_lidar": s(0.071, 0.978), "frame": {"iou": iou5},
                  "accumulate_ms": ms, "lidar_steps_ms": 13.0}}


def _seg(o, n, **extra):
    base = {"other_segment_recall": 0.0, "other_segment_pixels": 25344, "median_false_road": 0.009,
            "median_pixels": 76049}
    return {"off": dict(base, false_road_pixels=o[0], frame={"iou": o[1]}),
            "on": dict(base, false_road_pixels=n[0], frame={"iou": n[1]}, **extra)}


def test_tables_print_the_readme_figures(tmp_path, capsys):
    result = {"accumulation": {"divided": _acc(0.8246, 0.8248, 25.9)},
              "second_segment": {"divided": _seg((1297, 0.8246), (1283, 0.8255),
                                                 other_segment_lidar_recall=0.147,
                                                 other_segment_fused_recall=0.094)}}
    text = tables(result)
    acc_row = next(line for line in text.splitlines() if line.startswith("divided") and "/" in line)
    # beyond reach (mask k=0, mask k=5, lidar k=5), IoU k=0 and k=5, ms k=5, steps at k=0
    assert acc_row.split() == ["divided", "29.5", "/", "62.0", "30.1", "/", "62.4", "7.1", "/", "97.8",
                               "82.46", "82.48", "25.9", "14.4"]
    seg_row = next(line for line in text.splitlines() if line.startswith("divided") and "->" in line)
    assert "[lidar 14.7, fused 9.4]" in seg_row and "1297 -> 1283" in seg_row and seg_row.endswith("82.46 -> 82.55")
    # a result of the bench before those fields: the row without them
    old = tables({"second_segment": {"divided": _seg((1, 0.5), (2, 0.4))}})
    assert "[lidar" not in old and old.splitlines()[-1].endswith("50.00 -> 40.00")
    # --show prints the same tables from a saved --json, without running anything
    p = tmp_path / "r.json"
    p.write_text(json.dumps(result))
    assert main(["--show", str(p)]) == 0
    assert capsys.readouterr().out.strip() == text
