"""KITTI raw and KITTI-360 readers on a real drive (KITTI raw 2011_09_26_drive_0001).

tests/data/kitti-raw-2011_09_26_drive_0001/ holds frames 0 and 19 of the drive in KITTI raw's
own layout (scans cropped to x > 0, the half the labeler looks at; all 108 OXTS records).
Image regions below were read off image 0 (397x120) by hand: the ego lane runs between the
dashed centre line (u 157 at the bottom, v 115, to u 193 at v 70) and the right kerb (u 250 to
u 218); left of it a parking lane with parked cars (the dark SUV at u 102-130, v 60-70); right
of the kerb the tram tracks' ballast.  In the lidar frame the lane is bounded by the dashed
line at y = +1.2..1.5 m (its high-reflectance returns) and a 12 cm kerb step at y = -1.7 m
(x = 8-12 m).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from roadtrace.labeler.config import ConfigError, from_mapping
from roadtrace.labeler.layouts import LayoutError, kitti, kitti360, kitti_raw, open_sequence
from roadtrace.labeler.geometry import project_points
from roadtrace.labeler.trajectory import fit_trajectory, future_path_length
from scans import region

try:
    from tests import kitti360_copy
except ImportError:  # pragma: no cover - tests/ run as the rootdir
    import kitti360_copy

DATE = Path(__file__).resolve().parent / "data" / "kitti-raw-2011_09_26_drive_0001" / "2011_09_26"
OUTLINES = DATE.parent / "road_outlines" / "road_outlines.json"  # hand-drawn road outlines
DRIVE = "2011_09_26_drive_0001_sync"

EGO_LANE_PX = np.array([(157, 115), (181, 80), (193, 70), (198, 65), (214, 65), (218, 70),
                        (225, 80), (250, 115)], np.float32)
LANE_NEAR = (180, 225, 95, 115)  # u0, u1, v0, v1
LANE_FAR = (190, 215, 75, 85)
PARKED_SUV = (102, 130, 60, 70)
PARKED_CARS_FAR = (133, 150, 58, 66)
BALLAST = (265, 300, 98, 118)  # beside the kerb
# the parking lane's asphalt left of the solid edge line, in the houses' shade (read off image 0)
PARKING_LANE = ((60, 95, 88, 94), (35, 60, 98, 104))
TRACKS = (300, 397, 70, 115)


@pytest.fixture(scope="module")
def seq():
    return open_sequence(DATE, DRIVE)


@pytest.fixture(scope="module")
def frame0(seq):
    return seq[0]


@pytest.fixture(scope="module")
def traj0(seq, frame0):
    return fit_trajectory(frame0, seq.config)


@pytest.fixture(scope="module")
def labels(seq):
    """Full labels (camera + height + gradient, CRF) of both frames, in order."""
    from roadtrace.labeler.pipeline import Autolabeler

    lab = Autolabeler(seq.config)
    return [lab.label(seq[i]) for i in range(len(seq))]


# ----------------------------------------------------------------------------- reader
def test_layout_detected_with_the_recordings_params(seq):
    assert seq.frame_names == ["0000000000", "0000000019"]
    cfg = seq.config
    assert cfg.center_scan_loc == (1.9, 0.0, -1.73) and cfg.track_width == 1.6
    assert cfg.scan_max_range == 120.0 and cfg.min_trajectory_length == 30.0
    assert cfg.features == "efficientnet-lite1"  # the KITTI params' camera backbone
    # a user's params still win, and the drive folder itself opens the same drive
    s2 = open_sequence(DATE / DRIVE, None, {"track_width": 1.5})
    assert s2.config.track_width == 1.5 and s2.frame_names == seq.frame_names
    with pytest.raises(LayoutError, match="--drive"):
        open_sequence(DATE)


def test_intrinsics_scaled_from_s_rect_to_the_image(frame0):
    cam = kitti_raw.read_calib_file(DATE / "calib_cam_to_cam.txt")
    P = cam["P_rect_02"].reshape(3, 4)
    sx, sy = 397 / 1242, 120 / 375
    K = frame0.calib.K
    assert frame0.image.shape == (120, 397, 3)
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [P[0, 0] * sx, P[1, 1] * sy], rtol=1e-12)
    np.testing.assert_allclose([K[0, 2], K[1, 2]], [(P[0, 2] + 0.5) * sx - 0.5, (P[1, 2] + 0.5) * sy - 0.5])
    # the whole chain equals the devkit's P_rect_02 R_rect_00 [R|T] for a lidar point
    velo = kitti_raw.read_calib_file(DATE / "calib_velo_to_cam.txt")
    R0 = np.eye(4)
    R0[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    x = np.array([12.0, 1.5, -1.6, 1.0])
    h = P @ R0 @ kitti_raw.rigid(velo["R"], velo["T"]) @ x
    uv_full = h[:2] / h[2]
    uv = project_points(x[None, :3], frame0.calib.K, frame0.calib.extrinsics)[0][0]
    np.testing.assert_allclose(uv, (uv_full + 0.5) * [sx, sy] - 0.5, atol=1e-9)


def test_rings_recovered_from_the_firing_order(seq):
    for i in range(len(seq)):
        scan = seq[i].scan
        assert 63 <= scan.n_rings <= 64
        counts = np.bincount(scan.ring, minlength=scan.n_rings)
        assert counts.min() > 400  # the x > 0 half of every ring
        p = scan.points
        elev = np.rad2deg(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
        med = np.array([np.median(elev[scan.ring == r]) for r in range(scan.n_rings)])
        assert np.all(np.diff(med) > 0)  # ring 0 lowest, strictly upward
        assert -25.5 < med[0] < -23.5 and 1.0 < med[-1] < 3.0


def test_oxts_yaw_becomes_an_azimuth_from_utm_grid_north(frame0):
    """yaw 0 = east, counter-clockwise -> degrees clockwise from north, then rotated by the
    meridian convergence (Karlsruhe is 0.57 deg west of zone 32's central meridian), then
    by the IMU's 0.045 deg yaw against the lidar (calib_imu_to_velo.txt)."""
    rec = np.loadtxt(DATE / DRIVE / "oxts" / "data" / "0000000000.txt")
    lat, lon, yaw = rec[0], rec[1], rec[5]
    gamma = np.rad2deg(np.arctan(np.tan(np.deg2rad(lon - 9.0)) * np.sin(np.deg2rad(lat))))
    R = kitti_raw.read_calib_file(DATE / "calib_imu_to_velo.txt")["R"].reshape(3, 3)
    imu_yaw_in_lidar = np.rad2deg(np.arctan2(R[1, 0], R[0, 0]))
    want = 90.0 - np.rad2deg(yaw) - gamma + imu_yaw_in_lidar
    assert gamma == pytest.approx(-0.427, abs=0.002)
    assert frame0.poses.azimuth[0] == pytest.approx(want % 360, abs=0.003)


def test_pose_reference_is_the_front_axle_centre_through_calib_imu_to_velo(frame0):
    """The OXTS unit is 0.81 m behind and 0.32 m left of the lidar: the pose stream is
    carried to the front-axle centre (1.9, 0) with that transform, not with a guess."""
    rec = np.loadtxt(DATE / DRIVE / "oxts" / "data" / "0000000000.txt")
    from roadtrace.labeler.geometry import latlon_to_utm

    e, n = latlon_to_utm(np.array([rec[0], frame0.poses.lat[0]]), np.array([rec[1], frame0.poses.lon[0]]))
    d = np.hypot(e[1] - e[0], n[1] - n[0])
    imu = kitti_raw.read_calib_file(DATE / "calib_imu_to_velo.txt")["T"]
    assert d == pytest.approx(np.hypot(1.9 - imu[0], 0.0 - imu[1]), abs=0.05)  # ~2.73 m, tilt aside
    np.testing.assert_allclose(frame0.calib.gnss2lidar[:2, 3], [1.9, 0.0])


def test_reference_poses_carry_the_lever_arm_and_heading():
    """On zone 32's central meridian (no convergence), heading east (yaw 0) and level: the
    front-axle point 1.9 m ahead of the lidar is 2.71 m east and 0.32 m south of an IMU that
    sits 0.81 m behind and 0.32 m left of the lidar; heading north (yaw 90 deg) it is 2.71 m
    north and 0.32 m east.  Azimuths 90 and 0 degrees."""
    from roadtrace.labeler.geometry import latlon_to_utm

    T = kitti_raw.rigid(np.eye(3), [-0.81, 0.32, -0.80])  # IMU -> lidar
    for yaw, want_en, want_az in ((0.0, (2.71, -0.32), 90.0), (np.pi / 2, (0.32, 2.71), 0.0)):
        R = kitti_raw.oxts_rotation([0.0], [0.0], [yaw])
        ps = kitti_raw.reference_poses(np.array([49.0]), np.array([9.0]), R, T, np.array([1.9, 0.0, -1.73]))
        e, n = latlon_to_utm(np.array([49.0, ps.lat[0]]), np.array([9.0, ps.lon[0]]))
        np.testing.assert_allclose([e[1] - e[0], n[1] - n[0]], want_en, atol=2e-3)
        assert ps.azimuth[0] == pytest.approx(want_az, abs=1e-6)


# ----------------------------------------------------------------------------- trajectory
def test_fitted_trajectory_of_frame0_lies_on_the_driven_lane(traj0):
    t = traj0
    assert len(t) >= 15 and t.center[-1, 0] > 35  # wheel tracks found out to 35+ m
    # wheel points are road returns: low, and flat across the lane
    for side in (t.left, t.right):
        assert np.all(side[:, 2] < -1.25) and np.all(side[:, 2] > -1.8)
        assert np.all(np.abs(side[:, 2] - t.center[:, 2]) < 0.05)
    assert np.all(np.abs(np.diff(t.center[:, 2])) < 0.1)  # no step along the track
    # straight ahead within the lane for the first tens of metres: between the dashed
    # centre line (y >= +1.2) and the kerb (y <= -1.6).  Below 5 m the lowest beams' rings are
    # cut by the car's own bonnet (rings 3-6 have no return at |y| < 1 m); ring 6's centre
    # (4.4 m) sits on the shadow's edge, 0.8 m left of the path, out of the camera's view
    # (the ground enters the image at 6 m), so the lane check starts at 5 m.
    near = (t.center[:, 0] > 5) & (t.center[:, 0] < 20)
    assert near.sum() >= 10
    assert np.all(np.abs(t.center[near, 1]) < 0.5)
    assert np.all(t.left[near, 1] < 1.2) and np.all(t.left[near, 1] > 0.3)
    assert np.all(t.right[near, 1] > -1.45) and np.all(t.right[near, 1] < -0.3)


def test_kerb_step_is_right_of_the_right_wheel_track(frame0, traj0):
    """For the near rings the first point 8 cm above the road, going right from the right
    wheel point along its ring, is the kerb: 0.4-1.2 m right of the wheel."""
    p, ring = frame0.scan.points, frame0.scan.ring
    gaps = []
    for r, w, c in zip(traj0.ring, traj0.right, traj0.center):
        if c[0] > 13:
            continue
        q = p[(ring == r) & (p[:, 1] < w[1]) & (p[:, 1] > w[1] - 2.0) & (p[:, 0] > 0)]
        q = q[np.argsort(-q[:, 1])]
        up = np.flatnonzero(q[:, 2] > c[2] + 0.08)
        assert len(up), f"ring {r}: no kerb within 2 m right of the wheel"
        gaps.append(w[1] - q[up[0], 1])
    assert len(gaps) >= 6
    assert 0.4 < np.median(gaps) < 1.2


def test_future_positions_project_into_the_ego_lane_in_the_lower_half(frame0, traj0):
    xy = traj0.poses_xy
    sel = (xy[:, 0] > 6) & (xy[:, 0] < 40)
    assert sel.sum() >= 20
    pts = np.c_[xy[sel], np.full(sel.sum(), -1.73)]  # on the ground under the front axle
    uv = project_points(pts, frame0.calib.K, frame0.calib.extrinsics)[0]
    assert np.all(uv[:, 1] > 60) and np.all(uv[:, 1] < 125)  # lower half (and the bottom edge)
    assert np.all((uv[:, 0] > 190) & (uv[:, 0] < 212))
    inside = [cv2.pointPolygonTest(EGO_LANE_PX, (float(u), float(v)), False) >= 0
              for u, v in uv if v <= 115]
    assert len(inside) >= 15 and all(inside)


# ----------------------------------------------------------------------------- projection
def _paint_lift(frame, raw, K, E) -> float:
    """How much likelier a road return of high reflectance (1.8x its ring's median) is on a
    painted-marking pixel (8-bit grey > 35 above its 9x9 median) than off one."""
    ring, _ = kitti.recover_rings(raw[:, :3])
    p, refl = raw[:, :3].astype(np.float64), raw[:, 3]
    g = (p[:, 2] < -1.3) & (p[:, 0] > 4) & (p[:, 0] < 25) & (np.abs(p[:, 1]) < 7)
    med = np.array([np.median(refl[g & (ring == k)]) if (g & (ring == k)).any() else 1.0
                    for k in range(ring.max() + 1)])
    high = (refl / np.maximum(med[ring], 1e-3) > 1.8)[g]
    gray = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
    paint = gray.astype(np.int16) - cv2.medianBlur(gray, 9).astype(np.int16) > 35
    ui = np.round(project_points(p[g], K, E)[0]).astype(int)
    ok = (ui[:, 0] >= 0) & (ui[:, 0] < frame.width) & (ui[:, 1] >= 0) & (ui[:, 1] < frame.height)
    on = paint[ui[ok, 1], ui[ok, 0]]
    h = high[ok]
    assert on.sum() > 300
    return float(h[on].mean() / h[~on].mean())


@pytest.mark.parametrize("i", [0, 1])
def test_lane_markings_coincide_with_high_reflectance_returns(seq, i):
    f = seq[i]
    raw = kitti.read_velodyne(DATE / DRIVE / "velodyne_points" / "data" / f"{f.name}.bin")
    lift = _paint_lift(f, raw, f.calib.K, f.calib.extrinsics)
    assert lift > 1.8
    # the check is sensitive: 1 degree of yaw or 4 px of cy and the markings miss
    a = np.deg2rad(1.0)
    E = f.calib.extrinsics.copy()
    E[:3, :3] = E[:3, :3] @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    K = f.calib.K.copy()
    K[1, 2] += 4
    assert _paint_lift(f, raw, f.calib.K, E) < 0.6 * lift
    assert _paint_lift(f, raw, K, f.calib.extrinsics) < 0.6 * lift


# ----------------------------------------------------------------------------- labels
@pytest.mark.slow
def test_label_of_frame0_driven_lane_road_parked_cars_and_verge_not(labels):
    lab = labels[0]
    for b in (LANE_NEAR, LANE_FAR):
        assert region(lab.mask, b).mean() > 0.97
        assert region(lab.soft, b).mean() > 0.85  # high confidence
    for b in (PARKED_SUV, PARKED_CARS_FAR, BALLAST, TRACKS):
        assert region(lab.mask, b).mean() < 0.05
    assert region(lab.soft, PARKED_SUV).mean() < 0.3 and region(lab.soft, TRACKS).mean() < 0.3
    assert lab.mask[:40].mean() < 0.01  # nothing above the horizon


@pytest.mark.slow
def test_label_of_frame0_keeps_the_shaded_parking_lane(seq, labels):
    """The parking lane lies more than 3 trajectory widths left of the trajectory and in the
    shade, while the driven lane is in the sun: the camera's side negatives made it background
    for the camera, and the mean with the lidar kept about half of it.  Side negatives spare
    the patches the lidar calls road (camera_side_negatives_lidar_below 0.8): it is road."""
    from roadtrace.labeler.pipeline import Autolabeler

    assert seq.config.camera_side_negatives_lidar_below == 0.8
    for b in PARKING_LANE:
        assert region(labels[0].mask, b).mean() > 0.9, b
    before = Autolabeler(seq.config.replace(camera_side_negatives_lidar_below=None)).label(seq[0])
    assert min(region(before.mask, b).mean() for b in PARKING_LANE) < 0.6
    # the camera calls the lane road almost twice as much (0.18 against 0.10 with the KITTI
    # params' Lite1; 0.29 against 0.11 with Lite0)
    assert region(labels[0].camera, PARKING_LANE[0]).mean() > 1.5 * region(before.camera, PARKING_LANE[0]).mean()
    # against the hand-drawn outlines (road_outlines/, kerb to kerb): 92.7 against 86.0
    from roadtrace.core.metrics import confusion
    from roadtrace.labeler.road_outlines import frame_masks, read_outlines

    road, void = frame_masks(read_outlines(OUTLINES), seq[0].name, labels[0].mask.shape)
    iou = {k: confusion(m, road, void=void).scores()["iou"] for k, m in (("kept", labels[0].mask), ("before", before.mask))}
    assert iou["kept"] > 0.9 and iou["kept"] > iou["before"] + 0.04, iou


def test_the_azimuth_agrees_with_the_course_over_ground(seq):
    """The reader turns OXTS's true-north yaw into a UTM grid azimuth (the meridian convergence
    is 0.43 degrees here): on the real drive the azimuth then reads within 0.2 degrees of the
    course over ground (labeler.trajectory.heading_check; 0.07), where a convergence applied
    with the wrong sign or twice would read about -0.36 or +0.50."""
    from roadtrace.labeler.trajectory import heading_check

    h = heading_check(seq[0].poses)
    assert h["estimates"] > 80 and h["iqr_deg"] < 0.5
    assert abs(h["median_deg"]) < 0.2 and h["hint"] is None


def test_future_path_length_and_minimum(seq):
    cfg = seq.config
    lengths = [future_path_length(seq[i].poses.lat, seq[i].poses.lon, 1e9) for i in range(2)]
    assert lengths[0] == pytest.approx(107.0, abs=0.6) and lengths[1] == pytest.approx(82.5, abs=0.6)
    assert future_path_length(seq[0].poses.lat, seq[0].poses.lon, cfg.trajectory_length) <= 100.0
    with pytest.raises(ConfigError, match="min_trajectory_length"):
        from_mapping({"min_trajectory_length": 120.0})


@pytest.mark.slow
def test_autolabel_manifest_records_trajectory_length_and_skips_short_futures(tmp_path):
    from roadtrace.labeler.runner import RunSpec, autolabel_sequence

    spec = RunSpec(source=str(DATE), seq=DRIVE, overrides={}, components=("height", "gradient"), crf=False)
    out = tmp_path / "out"
    summary = autolabel_sequence(spec, out, progress=False)
    m = json.loads((out / "manifest.json").read_text())
    assert summary["labelled"] == 2 and m["status"] == "complete"
    assert m["frame_info"]["0000000000"]["trajectory_m"] == pytest.approx(99.6, abs=0.5)
    assert m["frame_info"]["0000000019"]["trajectory_m"] == pytest.approx(82.5, abs=0.5)
    assert m["frame_info"]["0000000019"]["trajectory_rings"] >= 15
    assert m["source_checks"]["frames_out_of_sync"] == {}
    # above the shortest future: frame 19 is skipped with its reason, never extrapolated
    spec = RunSpec(source=str(DATE), seq=DRIVE, overrides={"min_trajectory_length": 90.0},
                   components=("height", "gradient"), crf=False)
    out2 = tmp_path / "out2"
    summary = autolabel_sequence(spec, out2, progress=False)
    m = json.loads((out2 / "manifest.json").read_text())
    assert summary["labelled"] == 1 and summary["too_short"] == 1 and m["status"] == "complete"
    assert "82.5 m < min_trajectory_length 90 m" in m["skipped"]["0000000019"]
    assert (out2 / "labels" / "0000000000.png").is_file()
    assert not (out2 / "labels" / "0000000019.png").exists()


# ----------------------------------------------------------------------------- bad input
@pytest.fixture()
def drive_copy(tmp_path):
    dst = tmp_path / "2011_09_26"
    shutil.copytree(DATE, dst)
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return dst


def _info(capsys, *argv) -> tuple[int, str, str]:
    import argparse

    from roadtrace.labeler.layouts import cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    rc = cli.run(p.parse_args([str(a) for a in argv]))
    cap = capsys.readouterr()
    return rc, cap.err.strip(), cap.out


def test_missing_oxts_record_is_a_one_line_error_naming_the_file(drive_copy, capsys):
    gone = drive_copy / DRIVE / "oxts" / "data" / "0000000050.txt"
    gone.unlink()
    rc, err, _ = _info(capsys, drive_copy, "--drive", DRIVE)
    assert rc == 2 and "\n" not in err and str(gone) in err and "missing OXTS record" in err


def test_calib_without_p_rect_02_is_a_one_line_error(drive_copy, capsys):
    p = drive_copy / "calib_cam_to_cam.txt"
    p.write_text("\n".join(ln for ln in p.read_text().splitlines() if not ln.startswith("P_rect_02")))
    rc, err, _ = _info(capsys, drive_copy, "--drive", DRIVE)
    assert rc == 2 and "\n" not in err and str(p) in err and "P_rect_02: missing" in err


def test_truncated_velodyne_file_is_a_one_line_error(drive_copy, capsys):
    p = drive_copy / DRIVE / "velodyne_points" / "data" / "0000000019.bin"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) - 6])
    rc, err, _ = _info(capsys, drive_copy, "--drive", DRIVE)
    assert rc == 2 and "\n" not in err and str(p) in err and "not a multiple of 16" in err


def test_out_of_sync_frames_are_reported(drive_copy, capsys):
    ts = drive_copy / DRIVE / "image_02" / "timestamps.txt"
    lines = ts.read_text().splitlines()
    lines[19] = lines[19][:-9] + "999999999"  # frame 19: camera 27.920 s -> 28.000 s, lidar 27.910 s
    ts.write_text("\n".join(lines) + "\n")
    s = open_sequence(drive_copy, DRIVE)
    assert list(s.checks["frames_out_of_sync"]) == ["0000000019"]
    rc, _, out = _info(capsys, drive_copy, "--drive", DRIVE, "--frames", "0")
    assert rc == 0 and "frames_out_of_sync={'0000000019': -0.09" in out


def test_camera_flag_selects_image_03(drive_copy, capsys):
    rc, err, _ = _info(capsys, drive_copy, "--drive", DRIVE, "--camera", "image_03")
    assert rc == 2 and "image_03" in err and "missing image" in err


# ----------------------------------------------------------------------------- KITTI-360
@pytest.fixture(scope="module")
def k360_root(tmp_path_factory):
    return kitti360_copy.build(DATE, DRIVE, tmp_path_factory.mktemp("kitti360"), DRIVE)


def test_kitti360_copy_reads_with_the_devkit(k360_root):
    """The copy's calibration files are what kitti360scripts' loaders expect."""
    lc = pytest.importorskip("kitti360scripts.devkits.commons.loadCalibration")
    cal = k360_root / "calibration"
    per = lc.loadPerspectiveIntrinsic(str(cal / "perspective.txt"))
    c2p = lc.loadCalibrationCameraToPose(str(cal / "calib_cam_to_pose.txt"))
    c2v = lc.loadCalibrationRigid(str(cal / "calib_cam_to_velo.txt"))
    assert per["P_rect_00"].shape == (4, 4) and np.all(per["P_rect_00"][:3, 3] == 0)
    # camera 0 -> pose -> velo is KITTI raw's IMU -> Velodyne transform
    imu = kitti_raw.read_calib_file(DATE / "calib_imu_to_velo.txt")
    T = c2v @ np.linalg.inv(c2p["image_00"])
    np.testing.assert_allclose(T, kitti_raw.rigid(imu["R"], imu["T"]), atol=1e-6)


@pytest.mark.parametrize("poses", ["poses", "oxts"])
def test_kitti360_reader_gives_the_same_frames(seq, k360_root, poses):
    s = kitti360.read_sequence(k360_root, DRIVE, poses=poses)
    assert s.frame_names == seq.frame_names and s.checks["layout"] == "kitti-360"
    for i in range(len(seq)):
        a, b = seq[i], s[i]
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.scan.points, b.scan.points)
        np.testing.assert_array_equal(a.scan.ring, b.scan.ring)
        np.testing.assert_allclose(b.calib.K, a.calib.K, atol=1e-9)
        np.testing.assert_allclose(b.calib.extrinsics, a.calib.extrinsics, atol=1e-7)
        np.testing.assert_allclose(b.poses.lat, a.poses.lat, atol=1e-10)  # ~10 um
        np.testing.assert_allclose(b.poses.azimuth, a.poses.azimuth, atol=1e-6)


@pytest.mark.slow
def test_kitti360_layout_gives_the_same_labels(k360_root, labels):
    from roadtrace.labeler.pipeline import Autolabeler

    s = open_sequence(k360_root, DRIVE)
    assert s.checks["poses"].endswith("poses.txt")
    lab = Autolabeler(s.config)
    for i in range(len(s)):
        other = lab.label(s[i])
        np.testing.assert_array_equal(other.trajectory.ring, labels[i].trajectory.ring)
        np.testing.assert_array_equal(other.mask, labels[i].mask)
        np.testing.assert_allclose(other.soft, labels[i].soft, atol=1e-4)


def test_kitti360_bad_calibration_names_the_file(k360_root, tmp_path):
    root = tmp_path / "k360"
    shutil.copytree(k360_root / "calibration", root / "calibration")
    (root / "data_3d_raw").mkdir()
    shutil.copytree(k360_root / "data_3d_raw" / DRIVE, root / "data_3d_raw" / DRIVE)
    p = root / "calibration" / "perspective.txt"
    p.write_text("\n".join(ln for ln in p.read_text().splitlines() if not ln.startswith("P_rect_00")))
    with pytest.raises(LayoutError, match="perspective.txt: P_rect_00: missing"):
        open_sequence(root, DRIVE)
    (root / "calibration" / "calib_cam_to_velo.txt").write_text("1 2 3\n")
    with pytest.raises(LayoutError, match="calib_cam_to_velo.txt: expected 12"):
        kitti360.read_rigid_3x4(root / "calibration" / "calib_cam_to_velo.txt")
