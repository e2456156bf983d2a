"""bench.mask_drift: what a second labelling of the same frames moves against a first, with no
ground truth, counted by hand on small masks; mismatched frames and sizes are refused."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from bench import mask_drift
from bench.mask_drift import frame_drift, road_middle
from roadtrace.core.metrics import MetricsError


def _write(d, masks):
    (d / "labels").mkdir(parents=True)
    for name, m in masks.items():
        cv2.imwrite(str(d / "labels" / f"{name}.png"), np.where(m, 255, 0).astype(np.uint8))


def test_counts_and_sides_by_hand():
    a = np.zeros((3, 10), bool)
    a[1:, 4:8] = True  # road middle 5.5 in rows 1-2; row 0 has no road: the image's middle 4.5
    b = a.copy()
    b[1, 7] = False  # removed right of the middle
    b[2, 1:4] = True  # a lane added on the left: 3 pixels
    b[0, 9] = True  # added right of the image's middle in a row without A's road
    np.testing.assert_allclose(road_middle(a)[:, 0], [4.5, 5.5, 5.5])
    got = frame_drift(a, b)
    assert got == {"road_a": 8, "road_b": 11, "removed": 1, "added": 4, "removed_left": 0,
                   "removed_right": 1, "added_left": 3, "added_right": 1}
    assert frame_drift(a, a)["removed"] == frame_drift(a, a)["added"] == 0
    with pytest.raises(MetricsError, match=r"B's shape \(3, 9\) differs from A's \(3, 10\)"):
        frame_drift(a, b[:, :9])


def test_cli_sums_frames_and_refuses_other_frame_sets(tmp_path, capsys):
    a0 = np.zeros((4, 6), bool)
    a0[2:, 1:5] = True
    b0 = a0.copy()
    b0[2:, 0] = True  # 2 added left
    a1 = np.zeros((4, 6), bool)
    b1 = np.zeros((4, 6), bool)
    _write(tmp_path / "a", {"000000": a0, "000001": a1})
    _write(tmp_path / "b", {"000000": b0, "000001": b1})
    out = tmp_path / "d.json"
    assert mask_drift.main([str(tmp_path / "a"), str(tmp_path / "b"), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.splitlines()[-1].split() == ["all", "8", "10", "0", "2", "0", "0", "2", "0", "25.00"]
    res = json.loads(out.read_text())
    assert res["frames"]["000000"]["added_left"] == 2 and res["frames"]["000001"]["road_a"] == 0
    _write(tmp_path / "c", {"000000": b0, "000002": b1})
    assert mask_drift.main([str(tmp_path / "a"), str(tmp_path / "c")]) == 2
    assert "frames: A and B differ (only in A: 000001; only in B: 000002)" in capsys.readouterr().err
    _write(tmp_path / "e", {"000000": b0[:, :5], "000001": b1})
    assert mask_drift.main([str(tmp_path / "a"), str(tmp_path / "e")]) == 2
    assert "frame 000000: masks: B's shape (4, 5) differs from A's (4, 6)" in capsys.readouterr().err
    assert mask_drift.main([str(tmp_path / "a"), str(tmp_path / "nothing")]) == 2
    assert "not a directory" in capsys.readouterr().err
