"""The generalization protocol's bookkeeping (bench.generalization): a family never chooses
its own candidate, and IoU is of summed counts."""
from __future__ import annotations

import math

from bench.generalization import iou, leave_one_family_out


def _c(tune, report):
    return {"tune": {"C+H+G+CRF": tune, "C": tune}, "report": {"C+H+G+CRF": report, "C": report}}


def test_leave_one_family_out_picks_on_the_other_families_only():
    # candidate "a" is best on family x's tuning seeds only, "b" on y and z
    counts = {
        "a": {"x": _c([100, 0, 0], [50, 50, 0]), "y": _c([50, 50, 0], [1, 0, 0]), "z": _c([50, 50, 0], [1, 0, 0])},
        "b": {"x": _c([10, 90, 0], [90, 10, 0]), "y": _c([90, 10, 0], [2, 0, 0]), "z": _c([90, 10, 0], [3, 0, 0])},
    }
    picks, held = leave_one_family_out(counts, ["x", "y", "z"], ["a", "b"], ["C+H+G+CRF", "C"])
    # x held out: y + z tuning give a 100/200, b 180/200 -> b, although a wins on x itself;
    # y held out: x + z give a 150/200, b 100/200 -> a (likewise z)
    assert picks == {"x": "b", "y": "a", "z": "a"}
    assert held["x"]["C"] == [90, 10, 0]  # b's report counts on x, not its tuning counts
    assert held["y"]["C+H+G+CRF"] == [1, 0, 0]
    # a tie goes to the earlier candidate (the baseline)
    tie = {k: {f: _c([1, 1, 0], [1, 0, 0]) for f in "xy"} for k in "ab"}
    assert leave_one_family_out(tie, ["x", "y"], ["b", "a"], ["C"])[0] == {"x": "b", "y": "b"}


def test_iou_of_summed_counts():
    assert iou([3, 1, 1]) == 0.6
    assert math.isnan(iou([0, 0, 0]))


def test_ablation_rows_are_summed_under_the_paper_names_the_tables_use():
    """run_ablation keys rows by what they run (camera+height+gradient+crf); the protocol's
    tables, pairings and leave-one-out criterion use the paper's names (C+H+G+CRF)."""
    from bench.generalization import PAIRINGS, add
    from roadtrace.labeler.ablation import ROWS

    acc = {}
    for _ in range(2):
        add(acc, {r.key: {"tp": 3, "fp": 1, "fn": 2, "label": r.label} for r in ROWS})
    assert set(acc) == {r.label for r in ROWS} and acc["C+H+G+CRF"] == [6, 2, 4]
    assert all(cam in acc and lid in acc for cam, lid in PAIRINGS)


def test_candidates_keep_their_figures_when_the_defaults_move():
    """The tables of docs/camera-tuning.md name candidates; since the appearance filter and the
    side negatives with a lidar teacher are defaults, `filter-m05+side3` is the default and
    `unfiltered` the defaults before it (three fields apart), and every older candidate pins
    the filter and the side negatives off unless it sets them."""
    from dataclasses import asdict

    from bench.generalization import CANDIDATES
    from roadtrace.labeler.config import LabelerConfig

    base = LabelerConfig()
    # the trajectory check, not a default: `check` is the defaults with it (one field apart)
    check = base.replace(**CANDIDATES["check"])
    moved = {k for k, v in asdict(base).items() if asdict(check)[k] != v}
    assert moved == {"camera_trajectory_check"}
    # (older candidates pin the gradient-only teacher's margin off: it moves only C+G)
    assert base.replace(**CANDIDATES["filter-m05+side3"]) == base.replace(camera_gradient_negative_margin=None)
    assert base.camera_gradient_negative_margin == -1.0
    assert base.replace(**CANDIDATES["gmargin-1"]) == base
    # the CRF and fusion-weight candidates are the defaults with one field moved
    for name, field in (("crf-sxy40", "crf_bilateral_sxy"), ("crf-sxy60", "crf_bilateral_sxy"),
                        ("crf-sxy80", "crf_bilateral_sxy"), ("crf-srgb13", "crf_bilateral_srgb"),
                        ("lidar-w0.75", "fusion_lidar_weight"), ("lidar-w0.5", "fusion_lidar_weight"),
                        ("camera-confidence", "fusion_mode"), ("own-size", "features_min_height"),
                        ("lite1", "features"), ("lite2", "features")):
        cfg = asdict(base.replace(**CANDIDATES[name]))
        assert {k for k, v in asdict(base).items() if cfg[k] != v} == {field}, name
    # the lidar-negative margins at any distance: the defaults with the margin and its reach moved
    for name, m, within in (("margin-all", 0.1, 0.0), ("margin0.3-all", 0.3, 0.0),
                            ("margin0.5-all", 0.5, 0.0), ("margin-in4", 0.1, 4.0)):
        cfg = base.replace(**CANDIDATES[name])
        assert (cfg.camera_negative_margin, cfg.camera_negative_margin_within) == (m, within), name
        assert cfg.replace(camera_negative_margin=None, camera_negative_margin_within=2.0) == base, name
    below = base.replace(**CANDIDATES["check-below0.5"])
    assert {k for k, v in asdict(check).items() if asdict(below)[k] != v} == {"camera_trajectory_check_below"}
    for name, over in CANDIDATES.items():  # every other candidate pins it off
        if not name.startswith("check") and name != "default":
            assert base.replace(**over).camera_trajectory_check is False, name
    unf = asdict(base.replace(**CANDIDATES["unfiltered"]))
    moved = {k for k, v in asdict(base).items() if unf[k] != v}
    assert moved == {"camera_positive_filter", "camera_filter_margin", "camera_side_negatives",
                     "camera_gradient_negative_margin"}
    for name in ("before", "filter-m05", "margin0.1-in2", "margin-off", "height0", "side2"):
        cfg = base.replace(**CANDIDATES[name])
        assert cfg.camera_side_negatives == (2.0 if name == "side2" else 0.0), name
        assert cfg.camera_positive_filter == ("appearance" if name == "filter-m05" else "none"), name


def test_a_candidate_that_changes_the_backbone_gets_its_own(tmp_path):
    """The protocol shares one backbone between candidates only where their backbone
    configuration is the same: a shade-normalised candidate is labelled with its own input (it
    once silently reused the first candidate's backbone and printed the default's figures)."""
    from bench import generalization
    from bench.generalization import CANDIDATES
    from roadtrace.labeler.camera.label import backbone_key
    from roadtrace.labeler.config import LabelerConfig

    base = LabelerConfig()
    assert backbone_key(base) == backbone_key(base.replace(**CANDIDATES["camera-confidence"]))
    assert backbone_key(base) != backbone_key(base.replace(**CANDIDATES["shade0.1"]))
    out = tmp_path / "g"
    assert generalization.main(["--out", str(out), "--families", "countryside", "--frames", "1",
                                "--width", "204", "--height", "68", "--candidates", "default,shade0.1",
                                "--all-candidates", "--threads", "1"]) == 0
    import json

    counts = json.loads((out / "generalization.json").read_text())["counts"]
    assert counts["default"]["countryside"]["report"]["C"] != counts["shade0.1"]["countryside"]["report"]["C"]
