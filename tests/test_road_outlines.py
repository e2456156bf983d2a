"""Hand-drawn road outlines (labeler.road_outlines): a real drive's ground truth, and scoring
against it with ``roadtrace evaluate`` and ``roadtrace ablation --gt-outlines``."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from roadtrace.core.metrics import Confusion, MetricsError, confusion
from roadtrace.labeler import metrics_cli
from roadtrace.labeler.road_outlines import (
    OutlineError,
    frame_masks,
    outline_masks,
    parse_outlines,
    read_outlines,
)

DATA = Path(__file__).resolve().parent / "data" / "kitti-raw-2011_09_26_drive_0001"
OUTLINES = DATA / "road_outlines" / "road_outlines.json"
DRIVE = DATA / "2011_09_26" / "2011_09_26_drive_0001_sync"


def _doc(**frames):
    return {"format": "roadtrace-road-outlines", "version": 1, "image_size": [40, 20],
            "void_band_px": 1, "frames": frames or {"a": {"road": [[[10, 5], [30, 5], [30, 15], [10, 15]]]}}}


def test_confusion_leaves_void_pixels_out_on_both_sides():
    gt = np.zeros((4, 4), bool)
    gt[:, :2] = True
    pred = np.zeros((4, 4), bool)
    pred[:, 1:3] = True
    void = np.zeros((4, 4), bool)
    void[0] = True  # one row: 1 TP, 1 FP, 1 FN not counted
    assert confusion(pred, gt) == Confusion(4, 4, 4)
    assert confusion(pred, gt, void=void) == Confusion(3, 3, 3)
    with pytest.raises(MetricsError, match="void mask shape"):
        confusion(pred, gt, void=void[:3])


def test_outline_masks_fill_the_polygon_cut_holes_and_band_only_inner_edges():
    o = parse_outlines(_doc(a={"road": [[[0, 0], [39, 0], [39, 19], [0, 19]]],  # the whole image
                               "holes": [[[10, 5], [20, 5], [20, 12], [10, 12]]],
                               "regions": {"lane": [[[25, 0], [39, 0], [39, 19], [25, 19]]]}}))
    road, void = frame_masks(o, "a", (20, 40))
    assert road.sum() == 40 * 20 - 11 * 8  # the hole: x 10-20, y 5-12 inclusive
    assert not road[8, 15] and road[8, 5]
    # the image border is the picture's end: no band there; the hole's edges are banded
    assert not void[0].any() and not void[:, 0].any() and not void[-1].any()
    assert void[5, 15] and void[4, 15] and void[6, 15] and not void[8, 15] and not void[2, 15]
    _, void_lane = frame_masks(o, "a", (20, 40), void_regions=("lane",))
    assert void_lane[:, 25:].all() and not void_lane[10, 22]
    with pytest.raises(OutlineError, match="void_regions 'lanes': no such region"):
        frame_masks(o, "a", (20, 40), void_regions=("lanes",))
    with pytest.raises(OutlineError, match="image_size 40x20 differs from frame a's 41x20"):
        frame_masks(o, "a", (20, 41))


def test_overlapping_polygons_fill_their_union():
    """Two road polygons drawn overlapping (a lane and the road it belongs to) are road in
    their overlap too; one fill of both at once would cut it out (even-odd), and so for holes,
    void polygons and regions."""
    sq = [[2, 2], [20, 2], [20, 14], [2, 14]]
    shifted = [[10, 6], [30, 6], [30, 18], [10, 18]]
    o = parse_outlines(_doc(a={"road": [sq, shifted], "void": [sq, shifted]},
                            b={"road": [[[0, 0], [39, 0], [39, 19], [0, 19]]], "holes": [sq, shifted],
                               "regions": {"r": [sq, shifted]}}))
    road, void = frame_masks(o, "a", (20, 40))
    assert road[10, 15] and road[4, 5] and road[16, 25]  # the overlap and each polygon's own part
    assert void[10, 15]
    road_b, void_b = frame_masks(o, "b", (20, 40), void_regions=("r",))
    assert not road_b[10, 15] and not road_b[4, 5] and road_b[1, 35]
    road_b, void_b = outline_masks(o.frames["b"] | {"holes": []}, (20, 40), 0, ("r",))
    assert void_b[10, 15] and void_b[4, 5] and not void_b[1, 35]


@pytest.mark.parametrize("change, message", [
    (dict(format="x"), "format: must be 'roadtrace-road-outlines'"),
    (dict(version=2), "version: must be 1"),
    (dict(image_size=[40]), "image_size: must be"),
    (dict(void_band_px=-1), "void_band_px"),
    (dict(frames={}), "frames: must name"),
    (dict(frames={"a": {"road": []}}), r"frames.a.road: must hold"),
    (dict(frames={"a": {"road": [[[0, 0], [1, 1]]]}}), r"frames.a.road\[0\]: must be 3 or more"),
    (dict(frames={"a": {"road": [[[0, 0], [1, 1], [2, "x"]]]}}), r"frames.a.road\[0\]"),
    (dict(frames={"a": {"road": [[[0, 0], [1, 1], [0, 2]]], "cars": []}}), "unknown field 'cars'"),
])
def test_bad_outlines_are_refused_naming_the_field(change, message):
    with pytest.raises(OutlineError, match=message):
        parse_outlines({**_doc(), **change}, "f.json")


def test_read_outlines_names_the_file(tmp_path):
    p = tmp_path / "o.json"
    p.write_text("{not json")
    with pytest.raises(OutlineError, match="o.json: not JSON"):
        read_outlines(p)
    with pytest.raises(OutlineError, match="cannot read"):
        read_outlines(tmp_path / "absent.json")


def test_the_drive_outlines_cover_the_test_frames_and_the_lane_ahead():
    o = read_outlines(OUTLINES)
    assert {"0000000000", "0000000019"} <= set(o.frames) and o.regions == ["parking-lane"]
    for name in ("0000000000", "0000000019"):
        road, void = frame_masks(o, name, (120, 397))
        assert road[100:119, 120:200].all()  # the driven lane, the bottom of the image
        assert not road[:55].any() and not road[90:, 300:].any()  # sky, the tram tracks
        assert 0.2 < road.mean() < 0.35 and void.mean() < 0.1
        _, void_lanes = frame_masks(o, name, (120, 397), void_regions=("parking-lane",))
        assert void_lanes[95:105, 20:40].all() and not void_lanes[105:, 150:200].any()


def _mask_png(path, mask):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), mask.astype(np.uint8) * 255)


def test_evaluate_scores_against_outlines_and_leaves_void_out(tmp_path, capsys):
    o = read_outlines(OUTLINES)
    road, void = frame_masks(o, "0000000000", (120, 397))
    pred = road.copy()
    pred[110:, 300:] = True  # false road on the tracks: 10 x 97 pixels
    _mask_png(tmp_path / "labels" / "0000000000.png", pred)
    _mask_png(tmp_path / "labels" / "0000000019.png", frame_masks(o, "0000000019", (120, 397))[0])
    with pytest.raises(MetricsError, match="frame 0000000003: no prediction"):
        metrics_cli.evaluate_directories(tmp_path, OUTLINES)
    for name in ("0000000003", "0000000006", "0000000012", "0000000015"):
        _mask_png(tmp_path / "labels" / f"{name}.png", frame_masks(o, name, (120, 397))[0])
    res = metrics_cli.evaluate_directories(tmp_path, OUTLINES)
    assert res["frames"] == 6 and res["fn"] == 0 and res["fp"] == int((pred & ~road & ~void).sum()) == 970
    lanes = metrics_cli.evaluate_directories(tmp_path, OUTLINES, void_regions=["parking-lane"])
    assert lanes["fp"] == 970 and lanes["tp"] < res["tp"]
    with pytest.raises(MetricsError, match="--void-region 'parking': no such region"):
        metrics_cli.evaluate_directories(tmp_path, OUTLINES, void_regions=["parking"])
    with pytest.raises(MetricsError, match="--void-region: needs a road outlines file"):
        metrics_cli.evaluate_directories(tmp_path, tmp_path / "labels", void_regions=["parking-lane"])
    _mask_png(tmp_path / "labels" / "0000000012.png", np.zeros((60, 200), bool))
    with pytest.raises(MetricsError, match="frame 0000000012: .*image_size 397x120 differs"):
        metrics_cli.evaluate_directories(tmp_path, OUTLINES)


def test_evaluate_cli_with_outlines_and_a_bad_file(tmp_path, capsys):
    from roadtrace.cli import main

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**_doc(), "version": 3}))
    _mask_png(tmp_path / "p" / "a.png", np.zeros((20, 40), bool))
    assert main(["evaluate", str(tmp_path / "p"), str(bad)]) == 2
    assert "version: must be 1" in capsys.readouterr().err
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_doc()))
    assert main(["evaluate", str(tmp_path / "p"), str(good)]) == 0
    assert "IoU 0.00" in capsys.readouterr().out


@pytest.fixture(scope="module")
def drive_table(tmp_path_factory):
    """``roadtrace ablation`` of the drive's two test frames against the outlines."""
    from roadtrace.cli import main

    out = tmp_path_factory.mktemp("ablation")
    assert main(["ablation", str(DRIVE), "--out", str(out), "--gt-outlines", str(OUTLINES), "--quiet"]) == 0
    return json.loads((out / "ablation.json").read_text())


@pytest.mark.slow
def test_ablation_on_the_real_drive_against_its_outlines(drive_table, tmp_path, capsys):
    """Table 1 on the real drive's two test frames, scored against the hand-drawn outlines.
    A kerb-lined city street: the gradient cue finds the kerbs, and the lidar-only label is
    the better one (docs/camera-tuning.md "A real drive with hand-drawn ground truth")."""
    from roadtrace.cli import main

    rows = drive_table["rows"]
    assert drive_table["frames"] == 2
    iou = {k: v["iou"] for k, v in rows.items()}
    assert iou["gradient"] > 0.9 and iou["height+gradient+crf"] > 0.9
    assert iou["camera+height+gradient+crf"] > 0.83
    # the camera alone takes its side negatives beyond the street (the KITTI params'
    # camera_side_negatives_alone 8): 3 widths lay on its far lanes (55.7 on these two frames)
    assert iou["camera"] > 0.65
    # the scored pixels exclude each frame's void band
    o = read_outlines(OUTLINES)
    scored = sum(int((~frame_masks(o, n, (120, 397))[1]).sum()) for n in ("0000000000", "0000000019"))
    r = rows["camera+height+gradient+crf"]
    assert r["tp"] + r["fp"] + r["fn"] < scored
    assert main(["ablation", str(DRIVE), "--out", str(tmp_path / "x"), "--void-region", "parking-lane",
                 "--quiet"]) == 2
    assert "--void-region: needs --gt-outlines" in capsys.readouterr().err
    assert main(["ablation", str(DRIVE), "--out", str(tmp_path / "x"), "--gt-outlines", str(OUTLINES),
                 "--void-region", "kerb", "--quiet"]) == 2
    assert "--void-region 'kerb': no such region" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="on the kerb-lined real street the camera costs the lidar's "
                   "label: C+H+G+CRF below H+G+CRF, C+G below G (docs/camera-tuning.md)")
def test_the_camera_adds_on_the_real_drive(drive_table):
    iou = {k: v["iou"] for k, v in drive_table["rows"].items()}
    assert iou["camera+height+gradient+crf"] > iou["height+gradient+crf"]
    assert iou["camera+gradient"] > iou["gradient"]
