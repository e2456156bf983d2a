"""Metrics (method step 14) and ``roadtrace evaluate``."""
from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

from roadtrace.labeler import metrics_cli
from roadtrace.labeler.metrics import Confusion, MetricsError, confusion, scores, total_confusion


def test_confusion_and_scores_by_hand():
    gt = np.zeros((4, 4), bool)
    gt[:, :2] = True  # 8 road pixels
    pred = np.zeros((4, 4), bool)
    pred[:, 1:3] = True  # 4 right, 4 on background
    c = confusion(pred, gt)
    assert c == Confusion(tp=4, fp=4, fn=4)
    s = scores(c.tp, c.fp, c.fn)
    assert s == pytest.approx({"iou": 4 / 12, "precision": 0.5, "recall": 0.5, "f1": 0.5})
    with pytest.raises(MetricsError, match="shape"):
        confusion(pred, gt[:3])


def test_scores_are_summed_over_frames_not_averaged():
    a_gt = np.ones((2, 2), bool)  # frame a: perfect
    b_gt = np.zeros((2, 8), bool)
    b_gt[0] = True
    b_pred = np.zeros((2, 8), bool)  # frame b: every road pixel missed
    total = total_confusion([(a_gt, a_gt), (b_pred, b_gt)])
    assert total == Confusion(4, 0, 8)
    assert scores(*(total.tp, total.fp, total.fn))["iou"] == pytest.approx(4 / 12)  # mean would be 0.5


def test_zero_denominators():
    assert scores(0, 0, 0) == {"iou": 1.0, "precision": 1.0, "recall": 1.0, "f1": 1.0}
    assert scores(0, 0, 5) == {"iou": 0.0, "precision": 0.0, "recall": 0.0, "f1": 0.0}
    assert scores(0, 5, 0) == {"iou": 0.0, "precision": 0.0, "recall": 0.0, "f1": 0.0}
    with pytest.raises(MetricsError, match="fp"):
        scores(1, -1, 0)


# --------------------------------------------------------------------------- CLI
def _png(path, mask):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.asarray(mask, np.uint8) * 255)


def _args(pred, gt, json_file=None, strict=False):
    p = argparse.ArgumentParser()
    metrics_cli.add_arguments(p)
    argv = [str(pred), str(gt)] + (["--json", str(json_file)] if json_file else [])
    return p.parse_args(argv + (["--strict"] if strict else []))


@pytest.fixture
def dirs(tmp_path):
    gt_dir, out = tmp_path / "gt", tmp_path / "out"
    g1 = np.zeros((10, 20), bool)
    g1[5:] = True
    g2 = np.zeros((10, 20), bool)
    g2[:, 10:] = True
    p1 = np.zeros((10, 20), bool)
    p1[4:] = True  # 100 TP, 20 FP
    p2 = np.zeros((10, 20), bool)
    p2[:, 15:] = True  # 50 TP, 50 FN
    _png(gt_dir / "000001.png", g1)
    _png(gt_dir / "000002.png", g2)
    _png(out / "labels" / "000001.png", p1)
    _png(out / "labels" / "000002.png", p2)
    _png(out / "labels" / "000003.png", p2)  # no ground truth: not scored
    return out, gt_dir


def test_evaluate_cli_prints_and_writes_json(dirs, tmp_path, capsys):
    out, gt_dir = dirs
    jf = tmp_path / "scores.json"
    assert metrics_cli.run(_args(out, gt_dir, jf)) == 0
    printed = capsys.readouterr()
    assert "IoU 68.18" in printed.out and "REC 75.00" in printed.out and "frames 2" in printed.out
    assert "1 predicted frame(s) have no ground truth" in printed.err
    data = json.loads(jf.read_text())
    assert {"iou", "precision", "recall", "f1", "frames"} <= set(data)
    assert data["frames"] == 2 and isinstance(data["frames"], int)
    assert (data["tp"], data["fp"], data["fn"]) == (150, 20, 50)
    assert data["iou"] == pytest.approx(150 / 220)
    assert data["precision"] == pytest.approx(150 / 170) and data["recall"] == pytest.approx(0.75)
    assert all(0 <= data[k] <= 1 for k in ("iou", "precision", "recall", "f1"))
    assert data["per_frame"]["000002"]["recall"] == pytest.approx(0.5)


def test_evaluate_through_the_roadtrace_dispatcher(dirs, tmp_path):
    from roadtrace.cli import main

    out, gt_dir = dirs
    jf = tmp_path / "s.json"
    assert main(["evaluate", str(out / "labels"), str(gt_dir), "--json", str(jf)]) == 0
    assert json.loads(jf.read_text())["frames"] == 2


def test_evaluate_missing_frame_is_an_error_naming_it(dirs, capsys):
    out, gt_dir = dirs
    (out / "labels" / "000002.png").unlink()
    assert metrics_cli.run(_args(out, gt_dir)) == 2
    err = capsys.readouterr().err
    assert "frame 000002" in err and "no prediction" in err


def test_evaluate_strict_rejects_unscored_predictions(dirs, capsys):
    out, gt_dir = dirs
    assert metrics_cli.run(_args(out, gt_dir, strict=True)) == 2
    assert "frame 000003" in capsys.readouterr().err


def test_evaluate_size_mismatch_is_an_error_naming_the_frame(dirs, capsys):
    out, gt_dir = dirs
    _png(out / "labels" / "000001.png", np.zeros((10, 21), bool))
    assert metrics_cli.run(_args(out, gt_dir)) == 2
    err = capsys.readouterr().err
    assert "frame 000001" in err and "21x10" in err and "20x10" in err


def test_evaluate_against_a_native_sequence(dirs, tmp_path):
    out, gt_dir = dirs
    seq = tmp_path / "seq"
    frames = [{"name": "000001", "pose_id": 0, "gt": True},
              {"name": "000002", "pose_id": 3, "gt": False}]
    seq.mkdir()
    (seq / "sequence.json").write_text(json.dumps({"format": "roadtrace-native", "frames": frames}))
    (seq / "gt").mkdir()
    (seq / "gt" / "000001.png").write_bytes((gt_dir / "000001.png").read_bytes())
    res = metrics_cli.evaluate_directories(out, seq)
    assert res["frames"] == 1 and (res["tp"], res["fp"], res["fn"]) == (100, 20, 0)
    (seq / "gt" / "000001.png").unlink()
    with pytest.raises(MetricsError, match="frame 000001: ground truth .* is missing"):
        metrics_cli.evaluate_directories(out, seq)


def test_evaluate_bad_directories(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert metrics_cli.run(_args(tmp_path / "absent", empty)) == 2
    assert "PRED_DIR" in capsys.readouterr().err
    _png(tmp_path / "p" / "a.png", np.ones((2, 2), bool))
    assert metrics_cli.run(_args(tmp_path / "p", empty)) == 2
    assert "GT_DIR" in capsys.readouterr().err
