"""The KITTI reader and the lidar labeler on one real scan (KITTI object frame 000114).

Regions below were read off the image (1242x375): the ego lane's asphalt in front of the
car ahead, the raised paved median island left of the lane (the one with the blue "keep
right" sign), and the sidewalk right of the crossing street.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from roadtrace.labeler.config import from_mapping
from roadtrace.labeler.frame import FrameError
from roadtrace.labeler.layouts import kitti
from roadtrace.labeler.lidar import lidar_labels
from roadtrace.labeler.trajectory import RingStatus, fit_trajectory

from scans import region

DATA = Path(__file__).resolve().parent / "data" / "kitti-object-000114"

LANE = (560, 680, 265, 330)  # u0, u1, v0, v1
ISLAND = (150, 400, 272, 290)
SIDEWALK = (1050, 1240, 250, 268)


@pytest.fixture(scope="module")
def kit():
    frame, params = kitti.read_kitti_frame(
        DATA / "000114.bin", DATA / "000114_calib.txt", DATA / "000114_image.png"
    )
    return frame, from_mapping(params)


@pytest.fixture(scope="module")
def car_ahead(kit):
    """The car in the ego lane: its image box and its rear and front (lidar x, m)."""
    frame, _ = kit
    cars = [o for o in kitti.read_objects(DATA / "000114_label.txt")
            if o["type"] == "Car" and abs(o["location"][0]) < 1.5]
    car = min(cars, key=lambda o: o["location"][2])
    calib = kitti.read_calib(DATA / "000114_calib.txt")
    R0 = np.eye(4)
    R0[:3, :3] = calib["R0_rect"].reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3] = calib["Tr_velo_to_cam"].reshape(3, 4)
    rect_to_velo = np.linalg.inv(R0 @ Tr)
    x, y, z = car["location"]
    h, w, length = car["dimensions"]
    ends = np.array([[x, y, z - length / 2, 1.0], [x, y, z + length / 2, 1.0]]) @ rect_to_velo.T
    return {"bbox": car["bbox"], "rear": ends[0, 0], "front": ends[1, 0]}


# ----------------------------------------------------------------------------- the reader
def test_rings_recovered_lowest_first(kit):
    frame, _ = kit
    scan = frame.scan
    assert scan.n_rings == 64
    p = scan.points
    elev = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    med = np.array([np.median(elev[scan.ring == r]) for r in range(64)])
    assert (np.diff(med) > 0).all()
    assert np.rad2deg(med[0]) < -22 and np.rad2deg(med[-1]) > 1.5
    # within a ring the azimuth runs once around: each ring spans most of the circle
    for r in (10, 40, 60):
        az = np.unwrap(np.arctan2(p[scan.ring == r, 1], p[scan.ring == r, 0]))
        assert np.ptp(az) > np.deg2rad(250)


def test_recover_rings_splits_at_the_wrap_and_sorts_by_elevation():
    az = np.deg2rad(np.arange(0.5, 360, 1.0))
    rings = []
    for el in (2.0, -5.0, -15.0):  # fired top beam first
        e = np.deg2rad(el)
        rings.append(np.stack([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.full_like(az, np.sin(e))], 1) * 20)
    pts = np.concatenate(rings)
    ring, n = kitti.recover_rings(pts)
    assert n == 3
    np.testing.assert_array_equal(ring, np.repeat([2, 1, 0], len(az)))


def test_calibration_reproduces_the_kitti_projection(kit):
    frame, _ = kit
    c = kitti.read_calib(DATA / "000114_calib.txt")
    P2 = c["P2"].reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = c["R0_rect"].reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3] = c["Tr_velo_to_cam"].reshape(3, 4)
    x = np.array([[10.0, 1.0, -1.5, 1.0], [25.0, -4.0, 0.5, 1.0], [6.0, 2.0, -1.7, 1.0]])
    ref = (P2 @ R0 @ Tr @ x.T).T
    ref = ref[:, :2] / ref[:, 2:]
    K, E = frame.calib.K, frame.calib.extrinsics
    got = (K @ (E @ x.T)[:3]).T
    np.testing.assert_allclose(got[:, :2] / got[:, 2:], ref, atol=1e-9)
    assert np.abs(E[:3, 3] - (R0 @ Tr)[:3, 3]).max() > 0.05  # P2's translation was folded in


def test_reader_drops_ghosts_below_the_road(kit):
    frame, _ = kit
    raw = kitti.read_velodyne(DATA / "000114.bin")
    assert raw.shape == (120002, 4)
    assert len(frame.scan) == int((raw[:, 2] >= -3.0).sum()) < len(raw)
    assert frame.scan.points[:, 2].min() >= -3.0 and raw[:, 2].min() < -24  # the 24.7 m ghost
    every, _ = kitti.read_kitti_frame(DATA / "000114.bin", DATA / "000114_calib.txt",
                                      DATA / "000114_image.png", min_z=None)
    assert len(every.scan) == len(raw)


def test_reader_errors_name_the_field(tmp_path):
    bad = tmp_path / "calib.txt"
    bad.write_text("P2: 1 2 3\n")
    with pytest.raises(FrameError, match="P2"):
        kitti.kitti_calibration(kitti.read_calib(bad))
    bad.write_text("P2: " + " ".join(["1"] * 12) + "\nTr_velo_to_cam: " + " ".join(["0"] * 12) + "\n")
    with pytest.raises(FrameError, match="R0_rect"):
        kitti.kitti_calibration(kitti.read_calib(bad))
    (tmp_path / "x.bin").write_bytes(b"\0" * 10)
    with pytest.raises(FrameError, match="x.bin"):
        kitti.read_velodyne(tmp_path / "x.bin")


# ----------------------------------------------------------------------- the trajectory
def test_trajectory_ends_at_the_car_ahead(kit, car_ahead):
    """The method as specified: occluders ranked by ring.  The HDL-64E's low beams see the
    road beside and under the car's rear (16-18 m), so the trajectory runs to the car, and
    its image outline ends at the car's lower edge."""
    frame, cfg = kit
    traj = fit_trajectory(frame, cfg)
    assert len(traj) >= 8
    rxy = np.hypot(traj.center[:, 0], traj.center[:, 1])
    assert (np.diff(rxy) > cfg.distance_filter_threshold).all()  # step 3's outward filter
    assert traj.center[0, 0] < 6.0
    assert traj.center[:, 0].max() < car_ahead["front"]
    assert (traj.ring_status == RingStatus.WHEEL_FAR).sum() >= 3  # rings whose wheel hit the car
    u0, v0, u1, v1 = car_ahead["bbox"]
    in_car = traj.mask[int(v0):int(v1) + 1, int(u0):int(u1) + 1]
    rows = np.flatnonzero(in_car.any(axis=1))
    assert len(rows) == 0 or rows.min() > 0.85 * (v1 - v0)  # the bottom 15 % of the box at most


def test_trajectory_stops_before_the_car_with_range_occlusion(kit, car_ahead):
    """With the occlusion extension (points nearer in range count too) the car's rear,
    hit only by higher beams, hides the wheel points behind it: the trajectory stops
    before the car (~15 m), and the mask stays off it."""
    frame, cfg = kit
    traj = fit_trajectory(frame, cfg, occlusion_range_margin=kitti.KITTI_OCCLUSION_RANGE_MARGIN)
    assert len(traj) >= 8
    assert traj.center[:, 0].max() < car_ahead["rear"]
    assert traj.center[:, 0].max() > car_ahead["rear"] - 2.0
    assert (traj.ring_status == RingStatus.OCCLUDED).any()
    u0, v0, u1, v1 = car_ahead["bbox"]
    assert not traj.mask[int(v0):int(v1) + 1, int(u0):int(u1) + 1].any()
    # the lane in front of the car is in the mask
    assert traj.mask[300, 610] and traj.mask[270, 620]


# --------------------------------------------------------------------------- the labels
@pytest.mark.parametrize("margin", [None, kitti.KITTI_OCCLUSION_RANGE_MARGIN])
def test_lidar_label_marks_the_lane_not_the_island(kit, margin):
    frame, cfg = kit
    traj = fit_trajectory(frame, cfg, occlusion_range_margin=margin)
    lab = lidar_labels(frame, traj, cfg)
    lane, island = region(lab.pixel, LANE), region(lab.pixel, ISLAND)
    assert np.isfinite(lane).all()
    assert np.isfinite(island).mean() > 0.8
    assert np.nanmean(lane) > 0.9 and np.nanmin(lane) > 0.6
    assert np.nanmean(island) < 0.5
    assert np.nanmean(lane) - np.nanmean(island) > 0.5
    assert np.isnan(lab.pixel[:200]).all()  # far beyond the lidar range: unknown


def test_lidar_label_low_on_the_sidewalk(kit):
    frame, cfg = kit
    traj = fit_trajectory(frame, cfg)
    lab = lidar_labels(frame, traj, cfg)
    walk = region(lab.pixel, SIDEWALK)
    assert np.isfinite(walk).mean() > 0.5
    assert np.nanmean(walk) < 0.6
    assert np.nanmean(region(lab.pixel, LANE)) - np.nanmean(walk) > 0.35
    # per point: the kerb's step makes the gradient label ~0 on the sidewalk points
    p = frame.scan.points
    on_walk = np.isfinite(lab.lidar) & (p[:, 1] < -8.5) & (p[:, 0] > 12) & (p[:, 2] > -1.75)
    assert on_walk.sum() > 20 and np.median(lab.gradient[on_walk]) < 0.1
