"""Layouts: the authors' winter layout as published, the native round trip, params files."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from roadtrace.labeler.config import ConfigError, LabelerConfig, from_mapping, load_params, read_params
from roadtrace.labeler.frame import Calibration, FrameError, PoseStream, Scan
from roadtrace.labeler.layouts import LayoutError, open_sequence
from roadtrace.labeler.layouts.native import SequenceWriter

REPO = Path(__file__).resolve().parents[1]


def _calib(cy=60.0):
    K = np.array([[100.0, 0, 80], [0, 100.0, cy], [0, 0, 1]])
    ext = np.array([[0, -1, 0, 0], [0, 0, -1, -0.3], [1, 0, 0, -0.5], [0, 0, 0, 1]], float)
    g2l = np.array([[0, 1, 0, 0.4], [-1, 0, 0, 0.0], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    return Calibration(K, np.zeros(5), ext, g2l)


def _scan(rng, n_rings=4, per_ring=50):
    rings = [rng.normal(size=(per_ring + r, 3)) for r in range(n_rings)]
    rings[2] = np.zeros((0, 3))  # an empty ring survives the round trip
    return Scan.from_rings(rings)


def _poses(n=30):
    lat = 60.18 + np.arange(n) * 1e-5
    return PoseStream(lat, np.full(n, 24.83), np.linspace(0, 3, n))


# --------------------------------------------------------------------------- native


def test_native_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    calib, poses = _calib(), _poses()
    frames = []
    with SequenceWriter(tmp_path / "seq", "drive", calib, poses, n_rings=4,
                        params={"height_label_std": 0.2}) as w:
        for i in range(3):
            img = rng.integers(0, 256, size=(40, 64, 3), dtype=np.uint8)
            gt = rng.random((40, 64)) > 0.5 if i != 1 else None
            scan = _scan(rng)
            w.add(f"{i:06d}", img, scan, pose_id=5 * i, gt_mask=gt)
            frames.append((img, gt, scan))
    seq = open_sequence(tmp_path / "seq")
    assert seq.name == "drive" and len(seq) == 3
    assert seq.frame_names == ["000000", "000001", "000002"]
    assert seq.config.height_label_std == 0.2  # the sequence's own params
    for i, fr in enumerate(seq):
        img, gt, scan = frames[i]
        np.testing.assert_array_equal(fr.image, img)  # RGB kept, lossless
        if gt is None:
            assert fr.gt_mask is None
        else:
            np.testing.assert_array_equal(fr.gt_mask, gt)
        np.testing.assert_allclose(fr.scan.points, scan.points.astype(np.float32))
        np.testing.assert_array_equal(fr.scan.ring, scan.ring)
        assert fr.scan.n_rings == 4 and len(fr.scan.rings()[2]) == 0
        assert len(fr.poses) == 30 - 5 * i
        np.testing.assert_allclose(fr.poses.lat[0], poses.lat[5 * i], atol=1e-9)
        np.testing.assert_allclose(fr.calib.K, calib.K)
        np.testing.assert_allclose(fr.calib.gnss2lidar, calib.gnss2lidar)
    # a user's params override the sequence's, which override the defaults
    seq2 = open_sequence(tmp_path / "seq", overrides={"height_label_std": 0.05, "lidar_fov": 60})
    assert seq2.config.height_label_std == 0.05 and seq2.config.lidar_fov == 60.0
    # no pickle anywhere: every scan file loads with allow_pickle=False
    for f in (tmp_path / "seq" / "scans").iterdir():
        with np.load(f, allow_pickle=False) as z:
            assert z["points"].dtype == np.float32


def test_native_rejects_bad_frames_and_keeps_what_was_written(tmp_path):
    rng = np.random.default_rng(1)
    w = SequenceWriter(tmp_path / "s", "s", _calib(), _poses(5), n_rings=4)
    w.add("a", np.zeros((8, 8, 3), np.uint8), _scan(rng), 0)
    with pytest.raises(LayoutError, match="pose_id"):
        w.add("b", np.zeros((8, 8, 3), np.uint8), _scan(rng), 99)
    with pytest.raises(LayoutError, match="already written"):
        w.add("a", np.zeros((8, 8, 3), np.uint8), _scan(rng), 0)
    with pytest.raises(LayoutError, match="image size"):
        w.add("c", np.zeros((9, 8, 3), np.uint8), _scan(rng), 0)
    w.close()
    seq = open_sequence(tmp_path / "s")
    assert seq.frame_names == ["a"]
    assert not list((tmp_path / "s").rglob("*.tmp"))


def test_native_errors_name_the_problem(tmp_path):
    rng = np.random.default_rng(2)
    with SequenceWriter(tmp_path / "s", "s", _calib(), _poses(5), n_rings=4) as w:
        w.add("a", np.zeros((8, 8, 3), np.uint8), _scan(rng), 0)
    idx = json.loads((tmp_path / "s" / "sequence.json").read_text())
    idx["version"] = 99
    (tmp_path / "s" / "sequence.json").write_text(json.dumps(idx))
    with pytest.raises(LayoutError, match="version 99"):
        open_sequence(tmp_path / "s")
    idx["version"] = 1
    (tmp_path / "s" / "sequence.json").write_text(json.dumps(idx))
    (tmp_path / "s" / "scans" / "a.npz").unlink()
    seq = open_sequence(tmp_path / "s")  # lazy: opening works, loading the frame names the file
    with pytest.raises(LayoutError, match=r"a\.npz"):
        seq[0]
    with pytest.raises(LayoutError, match="not a sequence"):
        open_sequence(tmp_path)
    with pytest.raises(ConfigError, match="bogus: unknown parameter"):
        open_sequence(tmp_path / "s", overrides={"bogus": 1})


# --------------------------------------------------------------------------- winter


def _write_winter(root: Path, seq: str, n: int, rows: int = 40, opencv_yaml: bool = False):
    """Write files exactly as winter-layout.md describes (object-array scans, BGR PNGs)."""
    rng = np.random.default_rng(3)
    data = root / "processed" / seq / "data"
    (data / "imgs").mkdir(parents=True)
    (data / "scans").mkdir()
    (root / "processed" / seq / "labels").mkdir()
    K = [100.0, 0, 80, 0, 100.0, 60, 0, 0, 1]
    ext = np.eye(4)[[1, 2, 0, 3]].reshape(-1).tolist()
    g2l = [0, 1, 0, 0.4, -1, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    if opencv_yaml:
        def m(name, r, c, d):
            return f"{name}: !!opencv-matrix\n   rows: {r}\n   cols: {c}\n   dt: d\n   data: {d}\n"
        text = "%YAML:1.0\n---\n" + m("camera_matrix", 3, 3, K) + m("dist_coeffs", 1, 5, [0.1, 0, 0, 0, 0]) \
            + m("extrinsics", 4, 4, ext) + m("gnss2lidar", 4, 4, g2l) + "image_width: 160\n"
    else:
        import yaml
        text = yaml.safe_dump({
            "camera_matrix": {"rows": 3, "cols": 3, "data": K},
            "dist_coeffs": {"rows": 1, "cols": 5, "data": [0.1, 0, 0, 0, 0]},
            "extrinsics": {"rows": 4, "cols": 4, "data": ext},
            "gnss2lidar": {"rows": 4, "cols": 4, "data": g2l},
            "notes": "ignored",
        })
    (root / "calib.yaml").write_text(text)
    poses = np.stack([60.18 + np.arange(50) * 1e-5, np.full(50, 24.83), np.full(50, 12.5)], 1)
    np.savetxt(data / "poses.csv", poses, delimiter=",", fmt="%.10f")
    (data / "pose_ids.txt").write_text("\n".join(str(3 * i) for i in range(n)) + "\n")
    truth = []
    for i in range(n):
        rgb = rng.integers(0, 256, size=(rows, 160, 3), dtype=np.uint8)
        cv2.imwrite(str(data / "imgs" / f"{i}.png"), rgb[:, :, ::-1])  # BGR on disk
        rings = np.empty(3, dtype=object)
        for r in range(3):
            rings[r] = rng.normal(size=(10 + r, 3))
        np.save(data / "scans" / f"{i}.npy", rings, allow_pickle=True)
        gt = (rng.random((rows, 160)) > 0.5).astype(np.uint8) * 255
        cv2.imwrite(str(root / "processed" / seq / "labels" / f"{i}.png"), gt)
        truth.append((rgb, rings, gt > 0))
    return truth, poses


@pytest.mark.parametrize("opencv_yaml", [False, True])
def test_winter_reader(tmp_path, opencv_yaml):
    truth, poses = _write_winter(tmp_path, "countryside_test", 3, opencv_yaml=opencv_yaml)
    seq = open_sequence(tmp_path, "countryside_test")
    assert seq.frame_names == ["0", "1", "2"]
    for i, fr in enumerate(seq):
        rgb, rings, gt = truth[i]
        np.testing.assert_array_equal(fr.image, rgb)  # BGR file -> RGB frame
        np.testing.assert_array_equal(fr.gt_mask, gt)
        assert fr.scan.n_rings == 3
        for r in range(3):
            np.testing.assert_allclose(fr.scan.rings()[r], rings[r])
        assert len(fr.poses) == 50 - 3 * i
        np.testing.assert_allclose(fr.poses.azimuth[0], 12.5)
        np.testing.assert_allclose(fr.calib.K[1, 2], 60.0)
        np.testing.assert_allclose(fr.calib.dist[0], 0.1)


def test_winter_crop_shifts_cy_and_crops_full_images(tmp_path):
    truth, _ = _write_winter(tmp_path, "s", 1, rows=60)
    # full-height images are cropped at load
    seq = open_sequence(tmp_path, "s", overrides={"crop_start": 10, "crop_end": 50})
    fr = seq[0]
    assert fr.image.shape[0] == 40
    np.testing.assert_array_equal(fr.image, truth[0][0][10:50])
    np.testing.assert_array_equal(fr.gt_mask, truth[0][2][10:50])
    np.testing.assert_allclose(fr.calib.K[1, 2], 50.0)
    # already-cropped images (as published) are taken as they are, cy still shifted
    seq = open_sequence(tmp_path, "s", overrides={"crop_start": 20, "crop_end": 80})
    assert seq[0].image.shape[0] == 60 and seq[0].calib.K[1, 2] == pytest.approx(40.0)
    seq = open_sequence(tmp_path, "s", overrides={"crop_start": 0, "crop_end": 30})
    with pytest.raises(LayoutError, match="crop_end|crop_start"):
        open_sequence(tmp_path, "s", overrides={"crop_start": 5, "crop_end": 70})[0]
    assert seq[0].image.shape[0] == 30


def test_winter_errors(tmp_path):
    _write_winter(tmp_path, "s", 2)
    with pytest.raises(LayoutError, match="name a sequence"):
        open_sequence(tmp_path)
    with pytest.raises(LayoutError, match="no sequence 'nope'.*found: s"):
        open_sequence(tmp_path, "nope")
    (tmp_path / "processed" / "s" / "data" / "pose_ids.txt").write_text("0\n77\n")
    with pytest.raises(LayoutError, match="line 2 names pose 77"):
        open_sequence(tmp_path, "s")
    (tmp_path / "calib.yaml").write_text("camera_matrix: {rows: 3, cols: 3, data: [1, 2]}\n")
    with pytest.raises(LayoutError, match="camera_matrix has 2 values"):
        open_sequence(tmp_path, "s")


def test_winter_to_native_and_back(tmp_path):
    from roadtrace.labeler.layouts import winter

    _write_winter(tmp_path / "w", "s", 2)
    seq = open_sequence(tmp_path / "w", "s")
    winter.write_sequence(tmp_path / "w2", "s", seq)
    again = open_sequence(tmp_path / "w2", "s")
    for a, b in zip(seq, again):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_allclose(a.scan.points, b.scan.points)
        assert len(a.poses) == len(b.poses)


# --------------------------------------------------------------------------- params


def test_defaults_are_the_papers():
    c = LabelerConfig()
    assert (c.trajectory_length, c.lidar_fov, c.max_pcd2gnss_distance) == (100, 90, 1)
    assert (c.height_label_std, c.gradient_label_std, c.camera_label_std) == (0.1, 0.02, 0.6)
    assert c.min_refrence_feats == 200 and c.occlusion_filter_pixel_threshold == 10
    assert c.center_scan_loc == (2.0, 0.0, -2.1) and c.l_wheel_scan_loc == (2.0, 1.0, -2.1)
    assert c.occlusion_policy == "stop" and c.crf_iterations == 10


def test_params_file_overrides(tmp_path):
    p = tmp_path / "params.yaml"
    p.write_text("height_label_std: 0.15\nl_wheel_scan_loc: [1.9, 0.8, -1.73]\nmin_refrence_feats: 150\n")
    c = load_params(p)
    assert c.height_label_std == 0.15 and c.l_wheel_scan_loc == (1.9, 0.8, -1.73)
    assert c.min_refrence_feats == 150 and c.gradient_label_std == 0.02
    assert read_params(p) == {"height_label_std": 0.15, "l_wheel_scan_loc": [1.9, 0.8, -1.73],
                              "min_refrence_feats": 150}
    j = tmp_path / "params.json"
    j.write_text(json.dumps({"occlusion_policy": "discard", "trajectory_length": 80}))
    assert load_params(j).occlusion_policy == "discard"


@pytest.mark.parametrize("text, match", [
    ("heigth_label_std: 0.1\n", "heigth_label_std: unknown parameter"),
    ("height_label_std: fast\n", "height_label_std: expected a number"),
    ("min_refrence_feats: 2.5\n", "min_refrence_feats: expected an integer"),
    ("gradient_threshold: 1\n", "gradient_threshold: expected true/false"),
    ("center_scan_loc: [1, 2]\n", "center_scan_loc: expected a list of 3 numbers"),
    ("height_label_std: -1\n", "height_label_std: must be > 0"),
    ("occlusion_policy: sometimes\n", "occlusion_policy: must be one of"),
    ("crop_start: 100\ncrop_end: 50\n", "crop_end: must be greater"),
    ("- a\n- b\n", "expected a mapping"),
    ("a: [\n", "not valid"),
])
def test_bad_params_name_the_key(tmp_path, text, match):
    p = tmp_path / "params.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_params(p)


@pytest.mark.parametrize("kwargs, match", [
    (dict(crf="yes"), "crf: expected true/false, got 'yes'"),
    (dict(camera_trajectory_check=1), "camera_trajectory_check: expected true/false"),
    (dict(min_refrence_feats=2.5), "min_refrence_feats: expected an integer"),
    (dict(height_label_std="0.1"), "height_label_std: expected a number"),
    (dict(camera_height_positives="0.2"), "camera_height_positives: expected a number"),
    (dict(occlusion_policy=None), "occlusion_policy: may not be null"),
    (dict(center_scan_loc=(1.0, 2.0)), "center_scan_loc: expected a list of 3 numbers"),
])
def test_a_config_built_in_code_is_type_checked_by_name(kwargs, match):
    # The same checks as a params file's: before, LabelerConfig(crf="yes") was accepted and
    # "yes" read as true wherever the code tested it.
    with pytest.raises(ConfigError, match=match):
        LabelerConfig(**kwargs)


def test_a_config_built_in_code_takes_what_a_params_file_takes():
    c = LabelerConfig(min_refrence_feats=150.0, height_label_std=1, features_layers=["stage3"],
                      l_wheel_scan_loc=[1.9, 0.8, -1.73])
    assert type(c.min_refrence_feats) is int and c.min_refrence_feats == 150
    assert type(c.height_label_std) is float
    assert c.features_layers == ("stage3",) and c.l_wheel_scan_loc == (1.9, 0.8, -1.73)
    assert c == LabelerConfig().replace(min_refrence_feats=150, height_label_std=1.0,
                                        features_layers=["stage3"], l_wheel_scan_loc=[1.9, 0.8, -1.73])


def test_bad_frame_parts_name_the_field():
    with pytest.raises(FrameError, match="scan.ring: length"):
        Scan(np.zeros((3, 3)), np.zeros(2), 1)
    with pytest.raises(FrameError, match="poses.lat: contains NaN"):
        PoseStream([np.nan], [0.0], [0.0])
    with pytest.raises(FrameError, match="calibration.extrinsics"):
        Calibration(np.eye(3), np.zeros(5), np.eye(3), np.eye(4))


def test_cli_help_lists_commands_and_info_reads(tmp_path):
    rng = np.random.default_rng(4)
    with SequenceWriter(tmp_path / "s", "s", _calib(), _poses(5), n_rings=4) as w:
        w.add("a", np.zeros((8, 8, 3), np.uint8), _scan(rng), 0, gt_mask=np.ones((8, 8), bool))
    exe = [sys.executable, "-m", "roadtrace.cli"]
    out = subprocess.run(exe + ["--help"], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0
    for cmd in ("synth", "autolabel", "evaluate", "ablation", "train", "predict", "serve", "client"):
        assert cmd in out.stdout
    out = subprocess.run(exe + ["info", str(tmp_path / "s"), "--json"], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["frames"] == 1 and rep["checked"][0]["road_fraction"] == 1.0
    assert rep["checked"][0]["empty_rings"] == 1
    out = subprocess.run(exe + ["info", str(tmp_path)], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 2 and "not a sequence" in out.stderr


def test_image_and_gt_skip_the_scan(tmp_path):
    """Training reads images and ground truth only: it must not need (or read) the scans."""
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, size=(8, 8, 3), dtype=np.uint8)
    gt = rng.random((8, 8)) > 0.5
    with SequenceWriter(tmp_path / "n", "n", _calib(), _poses(5), n_rings=4) as w:
        w.add("a", img, _scan(rng), 0, gt_mask=gt)
    truth, _ = _write_winter(tmp_path / "w", "s", 2, rows=60)
    (tmp_path / "n" / "scans" / "a.npz").unlink()
    (tmp_path / "w" / "processed" / "s" / "data" / "scans" / "1.npy").unlink()
    im, g = open_sequence(tmp_path / "n").image_and_gt(0)
    np.testing.assert_array_equal(im, img)
    np.testing.assert_array_equal(g, gt)
    seq = open_sequence(tmp_path / "w", "s", overrides={"crop_start": 10, "crop_end": 50})
    im, g = seq.image_and_gt(1)
    np.testing.assert_array_equal(im, truth[1][0][10:50])
    np.testing.assert_array_equal(g, truth[1][2][10:50])
    np.testing.assert_array_equal(seq[0].image, seq.image_and_gt(0)[0])  # same as the full frame
    with pytest.raises(LayoutError, match=r"1\.npy"):
        seq[1]
    with pytest.raises(IndexError):
        seq.image_and_gt(2)


def test_opencv_calib_yaml_is_read_by_opencv(tmp_path):
    """OpenCV's own FileStorage output (what cv2 writes) reads back exactly; a broken
    OpenCV file and a wrong-sized matrix are LayoutErrors naming the file and the key."""
    from roadtrace.labeler.layouts.winter import read_calib_yaml

    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    ext = np.eye(4)[[1, 2, 0, 3]]
    g2l = np.eye(4)
    g2l[0, 3] = 0.4
    p = tmp_path / "calib.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    for name, m in (("camera_matrix", K), ("dist_coeffs", np.array([[0.1, 0.01, 0, 0, 0.001]])),
                    ("extrinsics", ext), ("gnss2lidar", g2l)):
        fs.write(name, m)
    fs.write("image_width", 160)
    fs.release()
    assert p.read_text().startswith("%YAML")
    cal = read_calib_yaml(p)
    np.testing.assert_array_equal(cal.K, K)
    np.testing.assert_array_equal(cal.extrinsics, ext)
    np.testing.assert_allclose(cal.dist, [0.1, 0.01, 0, 0, 0.001])
    text = p.read_text()
    p.write_text(text.replace("camera_matrix: !!opencv-matrix\n   rows: 3", "camera_matrix: !!opencv-matrix\n   rows: 2"))
    with pytest.raises(LayoutError, match="calib.yaml: camera_matrix: its data does not hold rows"):
        read_calib_yaml(p)
    p.write_text("%YAML:1.0\n---\ncamera_matrix: [1, 2\n")
    with pytest.raises(LayoutError, match="calib.yaml: not valid OpenCV YAML"):
        read_calib_yaml(p)
