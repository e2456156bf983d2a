"""Method steps 1-6 on hand-built scans whose answers are known."""
from __future__ import annotations

import numpy as np
import pytest

from roadtrace.labeler.config import LabelerConfig
from roadtrace.labeler.frame import FrameError, PoseStream, Scan
from roadtrace.labeler.geometry import project_points
from roadtrace.labeler.trajectory import (
    RingStatus,
    apply_occlusion_policy,
    fit_trajectory,
    fov_mask,
    future_poses_lidar,
    heading_offsets,
    occluded_rings,
    polygon_mask,
    ring_centres,
    trajectory_polygon,
    wheel_points,
)

try:
    from tests import scans
except ImportError:  # pragma: no cover - run from inside tests/
    import scans

CFG = LabelerConfig()


def ground_el(r):
    """Elevation (deg) of a beam that meets the flat ground at planar range r."""
    return -np.rad2deg(np.arctan2(scans.LIDAR_HEIGHT, np.asarray(r, float)))


@pytest.fixture(scope="module")
def road():
    frame = scans.road_frame()
    return frame, fit_trajectory(frame, CFG)


# ---------------------------------------------------------------------------------- step 1
def test_future_poses_round_trip_positions_and_headings():
    s = np.linspace(0, 60, 121)
    R = 80.0
    xy = np.stack([R * np.sin(s / R), R * (1 - np.cos(s / R))], 1) + scans.GNSS2LIDAR[:2, 3]
    heading = s / R
    ps = scans.poses_at(xy, heading, a0_deg=200.0)
    got_xy, got_h = future_poses_lidar(ps.lat, ps.lon, ps.azimuth, scans.GNSS2LIDAR, 100.0)
    assert got_xy.shape == (121, 2)
    np.testing.assert_allclose(got_xy, xy, atol=2e-3)
    np.testing.assert_allclose(got_h, heading, atol=1e-9)  # heading_k = a0 - a_k


def test_heading_offsets_are_zero_on_an_arc_and_the_bias_of_a_biased_azimuth():
    """The azimuth against the course over ground: on a circular arc the chord leaves at the
    arc's mean heading (not the start's: 3.6 degrees apart over 10 m at R = 80 m), also
    across north (a0 359 degrees); a constant azimuth bias is returned as is."""
    s = np.linspace(0, 60, 241)
    R = 80.0
    xy = np.stack([R * np.sin(s / R), R * (1 - np.cos(s / R))], 1) + scans.GNSS2LIDAR[:2, 3]
    for a0 in (200.0, 359.0):
        ps = scans.poses_at(xy, s / R, a0_deg=a0)
        o = heading_offsets(ps.lat, ps.lon, ps.azimuth, 10.0)
        assert abs(len(o) - 201) <= 1  # the samples with 10 m of path after them (s <= 50 m)
        np.testing.assert_allclose(o, 0.0, atol=0.02)
        biased = heading_offsets(ps.lat, ps.lon, ps.azimuth + 1.5, 10.0)
        np.testing.assert_allclose(biased, 1.5, atol=0.02)
    # a stopped vehicle (no 10 m of path) and a short stream give no estimate
    assert len(heading_offsets(ps.lat[:30], ps.lon[:30], ps.azimuth[:30], 10.0)) == 0
    assert len(heading_offsets(ps.lat[:1], ps.lon[:1], ps.azimuth[:1])) == 0
    with pytest.raises(FrameError, match="lengths differ"):
        heading_offsets(ps.lat, ps.lon[:-1], ps.azimuth)
    with pytest.raises(ValueError, match="window: must be > 0"):
        heading_offsets(ps.lat, ps.lon, ps.azimuth, 0.0)


def test_gnss_heading_offset_undoes_a_biased_azimuth(road):
    """A 2-degree azimuth bias rotates step 1's path (3.5 m sideways at 100 m) and moves the
    trajectory; gnss_heading_offset 2 gives back the unbiased path, trajectory and pose."""
    import dataclasses

    frame, traj = road
    P = frame.poses
    biased = dataclasses.replace(frame, poses=PoseStream(P.lat, P.lon, P.azimuth + 2.0))
    off = fit_trajectory(biased, CFG)
    far = np.hypot(off.poses_xy[:, 0] - traj.poses_xy[:, 0], off.poses_xy[:, 1] - traj.poses_xy[:, 1])
    assert far.max() > 2.0  # the path 60-100 m ahead is metres off
    assert off.poses_xy[-1, 1] - traj.poses_xy[-1, 1] > 2.0  # to the left: azimuths run clockwise
    fixed = fit_trajectory(biased, CFG.replace(gnss_heading_offset=2.0))
    np.testing.assert_allclose(fixed.poses_xy, traj.poses_xy, atol=1e-6)
    np.testing.assert_allclose(fixed.poses_heading, traj.poses_heading, atol=1e-9)
    assert np.array_equal(fixed.ring, traj.ring) and np.array_equal(fixed.mask, traj.mask)
    np.testing.assert_allclose(fixed.pose, [P.lat[0], P.lon[0], P.azimuth[0]], atol=1e-9)
    assert off.pose[2] == pytest.approx(P.azimuth[0] + 2.0)
    from roadtrace.labeler.config import ConfigError

    with pytest.raises(ConfigError, match=r"gnss_heading_offset: must lie in \[-10, 10\] degrees"):
        CFG.replace(gnss_heading_offset=12.0)


def test_future_poses_stop_at_trajectory_length():
    ps = scans.straight_poses(length=120.0, step=0.5)
    xy, h = future_poses_lidar(ps.lat, ps.lon, ps.azimuth, scans.GNSS2LIDAR, 30.2)
    path = np.hypot(*np.diff(xy, axis=0).T).sum()
    assert abs(path - 30.0) < 1e-3
    assert len(xy) == 61  # s = 0, 0.5, ..., 30 kept; 30.5 exceeds 30.2


def test_future_poses_empty_and_mismatched():
    xy, h = future_poses_lidar(np.zeros(0), np.zeros(0), np.zeros(0), np.eye(4), 100.0)
    assert xy.shape == (0, 2) and h.shape == (0,)
    with pytest.raises(FrameError, match="poses"):
        future_poses_lidar(np.zeros(3), np.zeros(2), np.zeros(3), np.eye(4), 100.0)


# ---------------------------------------------------------------------------------- step 2
def test_fov_mask_cuts_at_half_angle():
    az = np.deg2rad([0.0, 44.9, -44.9, 45.1, -45.1, 90.0, 180.0])
    pts = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], 1) * 10
    assert fov_mask(pts, 90.0).tolist() == [True, True, True, False, False, False, False]
    assert fov_mask(pts, 360.0)[:6].all()


def test_project_points_by_hand_and_hides_points_behind():
    cal = scans.calibration()
    pts = np.random.default_rng(0).uniform([-20, -20, -5], [80, 20, 5], (500, 3))
    cam = pts @ cal.extrinsics[:3, :3].T + cal.extrinsics[:3, 3]  # lidar -> camera, then K
    ref = (cam @ cal.K.T)[:, :2] / cam[:, 2:3]
    ref[cam[:, 2] <= 0] = np.nan
    got, depth = project_points(pts, cal.K, cal.extrinsics)
    np.testing.assert_allclose(depth, cam[:, 2], rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    assert np.isnan(got[depth <= 0]).all() and (depth <= 0).any()
    np.testing.assert_allclose(got[depth > 0], ref[depth > 0], rtol=1e-9, atol=1e-6)


def test_trajectory_keeps_only_fov_points(road):
    frame, traj = road
    az = np.rad2deg(np.arctan2(frame.scan.points[:, 1], frame.scan.points[:, 0]))
    np.testing.assert_array_equal(traj.fov, np.abs(az) < 45.0)
    assert np.isnan(traj.uv[~traj.fov]).all()
    for idx in (traj.center_index, traj.left_index, traj.right_index):
        assert traj.fov[idx].all()


# ---------------------------------------------------------------------------------- 3-4
def test_flat_road_centre_on_every_ring_and_wheels_one_metre_out(road):
    frame, traj = road
    n = len(scans.VLP32_GROUND)
    assert traj.ring.tolist() == list(range(n))
    assert (traj.ring_status == RingStatus.KEPT).all()
    expected_x = scans.LIDAR_HEIGHT / np.tan(np.deg2rad(-np.asarray(scans.VLP32_GROUND)))
    np.testing.assert_allclose(traj.center[:, 0], expected_x, rtol=1e-3)
    assert np.abs(traj.center[:, 1]).max() < 0.05  # the pose line is y = 0
    np.testing.assert_allclose(traj.center[:, 2], scans.GROUND_Z, atol=1e-6)
    np.testing.assert_allclose(traj.heading, 0.0, atol=1e-9)
    dl = np.hypot(*(traj.left - traj.center)[:, :2].T)
    dr = np.hypot(*(traj.right - traj.center)[:, :2].T)
    # 0.5 deg azimuth steps: the nearest-azimuth point is within half a step of the target
    tol = 0.6 * np.deg2rad(0.5) * np.hypot(expected_x, 1.0) + 0.02
    assert (np.abs(dl - 1.0) <= tol).all() and (np.abs(dr - 1.0) <= tol).all()
    assert (traj.left[:, 1] > 0.7).all() and (traj.right[:, 1] < -0.7).all()
    # ring order is near to far
    assert (np.diff(traj.center[:, 0]) > 1.0).all()


def test_curved_path_centres_follow_the_arc_and_wheels_are_perpendicular():
    R = 150.0
    s = np.arange(0, 120, 0.25)
    xy = np.stack([R * np.sin(s / R), R * (1 - np.cos(s / R))], 1) + scans.GNSS2LIDAR[:2, 3]
    poses = scans.poses_at(xy, s / R)
    frame = scans.make_frame(scans.cast(), poses)
    traj = fit_trajectory(frame, CFG)
    assert len(traj) >= 15
    # centres on the arc (circle centre at (-0.5, R) in the lidar frame)
    dist_to_arc = np.abs(np.hypot(traj.center[:, 0] + 0.5, traj.center[:, 1] - R) - R)
    assert dist_to_arc.max() < 0.6
    assert traj.center[-1, 1] > 5.0  # it bends left
    # heading of the matched pose ~ arc tangent
    theta = np.arctan2(traj.center[:, 0] + 0.5, R - traj.center[:, 1])
    np.testing.assert_allclose(traj.heading, theta, atol=0.02)
    # wheel points: same ring, azimuth nearest to c +/- 1 m along heading + 90 deg
    side = np.stack([-np.sin(traj.heading), np.cos(traj.heading)], 1)
    for w, t in ((traj.left, traj.center[:, :2] + side), (traj.right, traj.center[:, :2] - side)):
        d_az = np.arctan2(w[:, 1], w[:, 0]) - np.arctan2(t[:, 1], t[:, 0])
        assert np.abs(d_az).max() <= np.deg2rad(0.25) + 1e-9  # half the 0.5 deg step
    np.testing.assert_array_equal(frame.scan.ring[traj.left_index], traj.ring)
    np.testing.assert_array_equal(frame.scan.ring[traj.right_index], traj.ring)


def test_distance_filter_rejects_a_ring_that_does_not_move_outward():
    rings = scans.cast(ground_el([5.0, 5.5, 7.0]))
    frame = scans.make_frame(rings)
    traj = fit_trajectory(frame, CFG)
    assert traj.ring_status.tolist() == [RingStatus.KEPT, RingStatus.NO_CENTRE, RingStatus.KEPT]
    loose = fit_trajectory(frame, CFG.replace(distance_filter_threshold=0.2))
    assert loose.ring.tolist() == [0, 1, 2]


def test_van_ahead_is_rejected_by_the_climb_filter():
    # rings meeting the ground at 4, 6, 20, 30, 45 m; a 2.6 m tall van from 9 m to 14 m
    van = scans.Box((9.0, -1.1, scans.GROUND_Z), (14.0, 1.1, 0.5))
    frame = scans.make_frame(scans.cast(ground_el([4, 6, 20, 30, 45]), boxes=[van]))
    traj = fit_trajectory(frame, CFG)
    assert traj.ring.tolist() == [0, 1]
    assert traj.ring_status[2:].tolist() == [RingStatus.NO_CENTRE] * 3
    assert traj.center[:, 0].max() < 9.0
    # without the climb filter the van's rear face becomes a centre: the filter did it
    loose = fit_trajectory(frame, CFG.replace(height_filter_threshold=10.0))
    c = loose.candidate_center[2]
    assert np.isfinite(c).all() and abs(c[0] - 9.0) < 1e-6 and c[2] > scans.GROUND_Z + 1.0


def test_wheel_point_too_far_drops_the_ring():
    # from 7 m on the road is a 1.2 m wide gap between walls: the rays at the wheel
    # targets' azimuths hit the walls, far (> 2 m) from the centre
    walls = [scans.Box((7.0, 0.6, -5), (200, 30, 5)), scans.Box((7.0, -30, -5), (200, -0.6, 5))]
    frame = scans.make_frame(scans.cast(boxes=walls))
    traj = fit_trajectory(frame, CFG)
    assert traj.ring.tolist() == [0, 1]  # 4.5 m and 7.5 m: the wheel points are in reach
    far = traj.candidate_center[:, 0] > 9.0
    assert far.sum() >= 10
    assert (traj.ring_status[far] == RingStatus.WHEEL_FAR).all()
    loose = fit_trajectory(frame, CFG.replace(max_center2wheel_distance=100.0))
    assert (loose.ring_status[far] != RingStatus.WHEEL_FAR).all()


# ---------------------------------------------------------------------------------- step 5
# a parked truck left of the path, 12-16 m ahead, 3.6 m tall
TRUCK = scans.Box((12.0, 0.5, scans.GROUND_Z - 1), (16.0, 2.5, 1.5))


@pytest.fixture(scope="module")
def occluded_frame():
    return scans.make_frame(scans.cast(boxes=[TRUCK]))


def test_occluder_stop_policy_drops_first_occluded_and_beyond(occluded_frame):
    traj = fit_trajectory(occluded_frame, CFG)  # default policy: stop
    st = traj.ring_status
    occ = np.flatnonzero(st == RingStatus.OCCLUDED)
    assert len(occ) >= 1
    first = occ[0]
    assert traj.ring.tolist() == [r for r in range(first) if st[r] == RingStatus.KEPT]
    assert (st[first:] != RingStatus.KEPT).all()
    assert (st[first:] == RingStatus.BEYOND_STOP).any()
    assert traj.center[:, 0].max() < 16.0  # nothing kept behind the truck


def test_occluder_discard_policy_drops_only_occluded_rings(occluded_frame):
    stop = fit_trajectory(occluded_frame, CFG)
    disc = fit_trajectory(occluded_frame, CFG.replace(occlusion_policy="discard"))
    occ = np.flatnonzero(disc.ring_status == RingStatus.OCCLUDED)
    assert len(occ) >= 2
    np.testing.assert_array_equal(occ, np.flatnonzero(stop.ring_status == RingStatus.OCCLUDED))
    assert set(stop.ring) < set(disc.ring)
    assert not set(occ) & set(disc.ring)
    assert disc.center[:, 0].max() > 50.0  # the far rings' wheels are clear of the truck
    # every occluded ring's left wheel target lies behind the truck in the image
    cal = occluded_frame.calib
    lo, hi = np.array(TRUCK.lo), np.array(TRUCK.hi)
    corners = np.array([[x, y, hi[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    cu, _ = project_points(corners, cal.K, cal.extrinsics)
    wu, _ = project_points(disc.candidate_center[occ] + [0, 1.0, 0], cal.K, cal.extrinsics)
    assert ((wu[:, 0] > cu[:, 0].min() - 10) & (wu[:, 0] < cu[:, 0].max() + 10)).all()
    assert (wu[:, 1] > cu[:, 1].max()).all()  # and below its top edge


def test_no_occluder_no_occlusion(road):
    _, traj = road
    assert not (traj.ring_status == RingStatus.OCCLUDED).any()


def test_occluded_rings_pure():
    # points of ring 0 at u = 100 above (v = 50) the wheel of ring 1 at (105, 80)
    uv = np.array([[100.0, 50.0], [300.0, 200.0], [500.0, 10.0]])
    ring = np.array([0, 0, 2])
    wheel_uv = np.array([[[105.0, 80.0], [400.0, 80.0]], [[495.0, 5.0], [700.0, 5.0]]])
    got = occluded_rings(uv, ring, wheel_uv, np.array([1, 3]), 10.0)
    assert got.tolist() == [True, False]  # ring 3: the point at v=10 is below v=5
    assert occluded_rings(uv, ring, wheel_uv, np.array([1, 3]), 4.0).tolist() == [False, False]
    # wheel exactly 10 px away: strict inequality
    assert not occluded_rings(uv, ring, np.array([[[110.0, 80.0], [900, 80]]]), np.array([1]), 10.0)[0]
    # the range extension: a point of a farther ring, but nearer in range, occludes
    rng = np.array([5.0, 5.0, 9.0])
    got = occluded_rings(uv, np.array([2, 2, 2]), wheel_uv[:1], np.array([1]), 10.0,
                         point_range=rng, wheel_range=np.array([[10.0, 10.0]]), range_margin=0.1)
    assert got.tolist() == [True]
    assert not occluded_rings(uv, np.array([2, 2, 2]), wheel_uv[:1], np.array([1]), 10.0)[0]


def test_apply_occlusion_policy_pure():
    occ = np.array([False, True, False, True, False])
    assert apply_occlusion_policy(occ, "stop").tolist() == [True, False, False, False, False]
    assert apply_occlusion_policy(occ, "discard").tolist() == [True, False, True, False, True]
    with pytest.raises(ValueError, match="occlusion_policy"):
        apply_occlusion_policy(occ, "sometimes")


# ---------------------------------------------------------------------------------- step 6
def test_trajectory_polygon_order():
    L = np.array([[5.0, 1, -2], [10.0, 1, -2]])
    R = np.array([[5.0, -1, -2], [10.0, -1, -2]])
    poly = trajectory_polygon(np.array([2.0, 1, -2]), np.array([2.0, -1, -2]), L, R)
    assert poly[:, :2].tolist() == [[2, 1], [5, 1], [10, 1], [10, -1], [5, -1], [2, -1]]


def test_mask_covers_the_path_between_the_wheels(road):
    frame, traj = road
    cal = frame.calib
    assert traj.mask.shape == (frame.height, frame.width) and traj.mask.dtype == bool
    inside, _ = project_points(np.array([[10.0, 0.0, -2.1], [30.0, 0.3, -2.1], [8.0, -0.6, -2.1]]),
                               cal.K, cal.extrinsics)
    outside, _ = project_points(np.array([[10.0, 2.5, -2.1], [10.0, -2.5, -2.1], [6.0, 3.0, -2.1]]),
                                cal.K, cal.extrinsics)
    for u, v in np.round(inside).astype(int):
        assert traj.mask[v, u]
    for u, v in np.round(outside).astype(int):
        assert not traj.mask[v, u]
    assert traj.mask[: int(cal.K[1, 2]) - 1].sum() == 0  # nothing above the horizon
    # the outline in pixels starts at the left origin wheel and holds every wheel point
    assert len(traj.polygon_uv) == 2 * len(traj) + 2
    lw, _ = project_points(traj.origin_left[None], cal.K, cal.extrinsics)
    np.testing.assert_allclose(traj.polygon_uv[0], lw[0], atol=1e-9)


def test_polygon_mask_clips_vertices_behind_the_camera():
    cal = scans.calibration()
    # a quad on the ground from 1 m behind the lidar (behind the camera) to 10 m ahead
    poly = np.array([[-1.0, 1, -2.1], [10, 1, -2.1], [10, -1, -2.1], [-1.0, -1, -2.1]])
    m = polygon_mask(poly, cal.K, cal.extrinsics, scans.IMAGE_SHAPE)
    uv, _ = project_points(np.array([[10.0, 0, -2.1]]), cal.K, cal.extrinsics)
    u, v = uv[0]
    assert m[int(v) + 5, int(u)] and m[-1, int(u)]  # filled down to the bottom row
    assert not m[-1, 0] and not m[: int(v) - 2].any()


# ----------------------------------------------------------------------------- robustness
def test_nan_and_inf_points_are_dropped_and_counted():
    rings = scans.cast()
    rings[3] = rings[3].copy()
    rings[3][::7] = np.nan
    rings[5] = rings[5].copy()
    rings[5][::11, 2] = np.inf
    rings[5][3, 0] = -np.inf
    frame = scans.make_frame(rings)
    traj = fit_trajectory(frame, CFG)
    bad = ~np.isfinite(frame.scan.points).all(axis=1)
    assert traj.n_nonfinite == int(bad.sum()) > 0
    assert not traj.fov[bad].any() and not traj.finite[bad].any()
    assert len(traj) == len(scans.VLP32_GROUND)
    assert np.isfinite(traj.center).all()


def test_empty_rings_and_fewer_rings_than_expected():
    rings = scans.cast()
    rings[2] = np.zeros((0, 3))
    rings[6] = rings[6][np.abs(np.arctan2(rings[6][:, 1], rings[6][:, 0])) > np.pi / 2]  # none in fov
    frame = scans.make_frame(rings, n_rings=40)  # sensor has 40 rings, 17 present
    traj = fit_trajectory(frame, CFG)
    assert traj.ring_status.shape == (40,)
    assert traj.ring_status[2] == traj.ring_status[6] == RingStatus.NO_CENTRE
    assert (traj.ring_status[17:] == RingStatus.NO_CENTRE).all()
    assert len(traj) == 15


def test_no_pose_near_any_ring_gives_an_empty_trajectory():
    calib = scans.calibration(gnss2lidar=scans.shifted_gnss(300.0))  # far beyond every return
    frame = scans.make_frame(scans.cast(), scans.straight_poses(), calib)
    traj = fit_trajectory(frame, CFG)
    assert traj.empty and len(traj) == 0
    assert not traj.mask.any() and traj.mask.shape == (frame.height, frame.width)
    assert (traj.ring_status == RingStatus.NO_CENTRE).all()
    assert traj.polygon.shape == (0, 3)


def test_pose_stream_shorter_than_trajectory_length():
    frame = scans.make_frame(scans.cast(), scans.straight_poses(length=20.0))
    traj = fit_trajectory(frame, CFG)
    assert len(traj) >= 5
    assert traj.center[:, 0].max() < 20.5  # poses end at x = 19.5: nothing beyond 20.5 m
    assert (traj.ring_status[traj.candidate_center[:, 0] > 21] != RingStatus.KEPT).all()


def test_single_and_no_pose():
    one = scans.make_frame(scans.cast(), scans.straight_poses(length=0.0))
    assert len(one.poses) == 1
    assert fit_trajectory(one, CFG).empty
    none = scans.make_frame(scans.cast(), PoseStream(np.zeros(0), np.zeros(0), np.zeros(0)))
    assert fit_trajectory(none, CFG).empty


def test_empty_scan():
    frame = scans.make_frame(Scan(np.zeros((0, 3)), np.zeros(0, np.int32), 32))
    traj = fit_trajectory(frame, CFG)
    assert traj.empty and traj.n_nonfinite == 0 and traj.ring_status.shape == (32,)


def test_bad_inputs_name_the_field():
    with pytest.raises(TypeError, match="frame"):
        fit_trajectory("not a frame", CFG)
    with pytest.raises(TypeError, match="cfg"):
        fit_trajectory(scans.road_frame(), {"lidar_fov": 90})


def test_ring_centres_and_wheel_points_pure():
    # one ring: points on a circle of radius 10 m, every degree from -40 to 40
    az = np.deg2rad(np.arange(-40, 41, 1.0))
    pts = np.stack([10 * np.cos(az), 10 * np.sin(az), np.full_like(az, -2.0)], 1)
    bounds = np.array([0, len(pts)])
    dist = np.abs(pts[:, 1])  # pose line y = 0
    c = ring_centres(pts, bounds, dist, np.array([2.0, 0, -2.0]), 1.0, 1.0, 1.0)
    assert c.tolist() == [40]  # azimuth 0
    # a climb of 1 m or more relative to the origin centre rejects the ring
    assert ring_centres(pts + [0, 0, 1.0], bounds, dist, np.array([2.0, 0, -2.0]), 1.0, 1.0, 1.0).tolist() == [-1]
    left, right, ok = wheel_points(pts, bounds, c, np.array([0.0]), 2.0, 2.0)
    assert ok.tolist() == [True]
    assert abs(np.rad2deg(az[left[0]]) - np.rad2deg(np.arctan2(1, 10))) <= 0.5
    assert abs(np.rad2deg(az[right[0]]) + np.rad2deg(np.arctan2(1, 10))) <= 0.5
