"""The sensor sweep (bench.sensors): its setups are the synth CLI's sensors, its summary counts
silent camera frames and sums counts, and at KITTI raw's 397x120 the camera is not silent."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench.sensors import (CALIB_SETUPS, DEFAULT_SETUPS, GNSS_SETUPS, SETUPS, SUMMARY_ROWS, gnss_arguments,
                           setup_arguments, summarize, synthesize)


def test_every_setup_is_the_baseline_but_for_what_it_names():
    base = setup_arguments("vlp32c")
    assert base == dict(lidar="vlp32c", lidar_height=None, fov=None, camera_z=-0.3, width=1224, height=400)
    gbase = gnss_arguments("vlp32c")
    assert gbase == dict(position_noise=0.03, heading_noise=0.15, heading_bias=0.0, position_tau=2.0,
                         heading_tau=3.0, latency=0.0)
    for name, over in SETUPS.items():
        got, gnss = setup_arguments(name), gnss_arguments(name)
        assert {k for k in got if got[k] != base[k]} == set(over) - {"gnss", "fix_heading", "calib"}, name
        assert {k for k in gnss if gnss[k] != gbase[k]} == set(over.get("gnss", {})), name
        # the GNSS setups change the poses only (and a -fixed one the heading offset labelled
        # with), the calibration ones the recorded extrinsics only; both run only when named
        assert (name in GNSS_SETUPS) == ("gnss" in over and set(over) <= {"gnss", "fix_heading"}), name
        assert (name in CALIB_SETUPS) == (set(over) == {"calib"}), name
        assert (name in GNSS_SETUPS + CALIB_SETUPS) == (name not in DEFAULT_SETUPS), name
        assert over.get("fix_heading", False) == name.endswith("-fixed"), name
    with pytest.raises(KeyError, match="setup: unknown 'vlp8'"):
        setup_arguments("vlp8")
    with pytest.raises(KeyError, match="setup: unknown 'vlp8'"):
        gnss_arguments("vlp8")


def test_sensor_models_are_the_synth_cli_sensors_and_reject_bad_values():
    from roadtrace.datasets.synthetic.lidar import LIDARS
    from roadtrace.datasets.synthetic.scene import sensor_models

    lidar, cam = sensor_models("hdl64e", fov=60.0, width=200, height=61)
    assert lidar.height == 1.73 and tuple(lidar.elevations) == LIDARS["hdl64e"]
    assert cam.K[0, 0] == pytest.approx(100.0 / np.tan(np.radians(30.0)))
    lidar, cam = sensor_models(lidar_height=3.0, camera_z=-0.9)
    assert lidar.height == 3.0 and cam.position[2] == -0.9 and cam.K[0, 0] == 640.0
    with pytest.raises(ValueError, match=r"fov: must lie in \[30, 120\] degrees, got 10"):
        sensor_models(fov=10.0)
    with pytest.raises(ValueError, match="lidar: unknown beam layout 'vlp8'"):
        sensor_models("vlp8")


def _rows(c):
    return {r: list(c) for r in SUMMARY_ROWS}


def test_summary_sums_counts_and_counts_the_frames_the_camera_leaves_empty():
    per_family = {"a": _rows([90, 10, 0]), "b": _rows([10, 0, 90])}
    per_family["a"]["H"] = [50, 50, 0]
    frames = {r: [[90, 10, 0], [10, 0, 90]] for r in SUMMARY_ROWS}
    frames["C"] = [[90, 10, 0], [0, 0, 100], [0, 0, 5]]  # two frames with no road pixel at all
    s = summarize(per_family, frames)
    assert s["iou"]["C"] == pytest.approx(100 / 200)  # of the summed counts, not a mean of IoUs
    assert s["family"] == {"a": pytest.approx(0.9), "b": pytest.approx(0.1)}
    assert s["silent"] == 2 and s["frames"] == 3
    assert s["worst"] == pytest.approx(0.1)
    # C+H (the same counts as C) against H ([60, 50, 90]): 0.5 - 0.3
    assert s["pairings"]["C+H - H"] == pytest.approx(0.5 - 60 / 200)
    assert s["pairings"]["C+G - G"] == 0.0  # equal is not "adds"
    empty = summarize(per_family, dict(frames, **{"C+H+G+CRF": [[0, 0, 0]]}))
    assert math.isnan(empty["worst"])


def test_a_setup_synthesizes_its_sensors_and_the_camera_labels_road_at_kitti_raw_size(tmp_path):
    """397x120 (the size of this repository's KITTI raw copy): a 50x15 patch grid, the
    trajectory a few patches wide; the camera must not go silent there (issue 12)."""
    from bench.sensors import main
    from roadtrace.labeler.layouts import open_sequence

    d = synthesize(tmp_path / "c", "countryside", 2, 1, "lidar-3.0")
    seq = open_sequence(d)
    assert seq[0].image.shape == (400, 1224, 3)
    # the 3 m mount is recorded, so the labeler's wheel points sit on the road
    assert seq.config.center_scan_loc[2] == pytest.approx(-3.0)
    out = tmp_path / "run"
    assert main(["--out", str(out), "--setups", "397x120", "--families", "countryside",
                 "--frames", "2", "--threads", "1"]) == 0
    res = json.loads((out / "sensors.json").read_text())
    frames = res["per_frame"]["397x120"]
    assert len(frames["C"]) == 2
    s = res["summary"]["397x120"]
    assert s["silent"] == 0 and s["iou"]["C"] > 0.5
    # the per-frame counts are the summed ones, frame by frame
    total = res["counts"]["397x120"]["countryside"]["C+H+G+CRF"]
    assert [sum(f[i] for f in frames["C+H+G+CRF"]) for i in range(3)] == total
    assert s["iou"]["C+H+G+CRF"] > 0.85
    assert main(["--out", str(out), "--setups", "vlp8"]) == 2
