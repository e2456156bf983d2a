"""Upright obstacles in the lidar pixel label (``lidar_obstacle_height``, off by default).

A car ahead in the lane whose rear rings lost their centre (step 4: a wheel target misses the
car and lands on the ground far behind it) lies inside one ring-ladder strip, from the road
under its bumper (label 1) to a kept ring beyond it, and its face is interpolated road-ish.
The trajectory polygon, drawn from the wheels to that kept ring, covers the car in the image
too; the option keeps the camera from learning the car's patches as the driven surface.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from roadtrace.labeler.config import ConfigError, LabelerConfig
from roadtrace.labeler.geometry import project_points
from roadtrace.labeler.camera import CameraLabeler
from roadtrace.labeler.camera.prototype import trajectory_patches
from roadtrace.labeler.lidar import (lidar_labels, obstacle_face, obstacle_points, occluded_trajectory,
                                     road_height, upright_points)
from roadtrace.labeler.trajectory import RingStatus, fit_trajectory

try:
    from tests import scans
except ImportError:  # pragma: no cover
    import scans

CFG = LabelerConfig()
ON = dataclasses.replace(CFG, lidar_obstacle_height=0.3)


def ground_el(d):
    return np.rad2deg(np.arctan2(-scans.LIDAR_HEIGHT, np.asarray(d, float)))


def test_obstacle_points_stand_above_the_road_line_of_the_kept_centres():
    centre = np.array([[15.0, 0.0, -1.0], [5.0, 0.0, -2.0]])  # a climb, given far first
    pts = np.array([
        [10.0, 0.0, -1.0],   # the road there is at -1.5: 0.5 above
        [0.0, 10.0, -1.3],   # the same range to the side: 0.2 above
        [30.0, 0.0, -0.5],   # past the farthest centre the road stays at -1.0: 0.5 above
        [2.0, 0.0, -1.8],    # before the nearest it stays at -2.0: 0.2 above
        [10.0, 0.0, np.nan],
    ])
    assert obstacle_points(pts, centre, 0.3).tolist() == [True, False, True, False, False]
    assert obstacle_points(pts, centre, 0.1).tolist() == [True, True, True, True, False]
    assert not obstacle_points(pts, np.zeros((0, 3)), 0.3).any()
    np.testing.assert_allclose(road_height(pts[:4], centre), [-1.5, -1.5, -1.0, -2.0])
    assert np.isnan(road_height(pts, np.zeros((0, 3)))).all()


def test_an_obstacle_face_reaches_the_ground_a_bridge_deck_does_not():
    """A face 10 m ahead, 2 m wide, seen by four rings; its feet (the road under its points)
    join it when it stands at most max_edge above the road."""
    K = np.array([[600.0, 0, 300], [0, 600.0, 100], [0, 0, 1]])
    ext = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)  # x ahead
    centre = np.array([[5.0, 0, -2.0], [30.0, 0, -2.0]])  # the road at z -2 (2 m below the camera)
    y = np.arange(-1.0, 1.01, 0.1)

    def face(z0):
        pts = np.concatenate([np.stack([np.full_like(y, 10.0), y, np.full_like(y, z)], 1)
                              for z in z0 + np.array([0.0, 0.15, 0.3, 0.45])])
        return pts, np.repeat(np.arange(3, 7), len(y))

    def rows(pts):  # the image rows of heights z at 10 m ahead: v = 100 - 600 z / 10
        return 100 - 60 * pts

    car, car_ring = face(-2.0 + 0.5)  # a car's back, 0.5-0.95 m above the road
    m = obstacle_face(car, car_ring, centre, 1.5, K, ext, (300, 600))
    r, c = np.nonzero(m)
    assert abs(r.max() - rows(-2.0)) <= 1  # down to the road under it
    assert abs(r.min() - rows(-2.0 + 0.95)) <= 1
    assert 240 <= c.min() <= 241 and 359 <= c.max() <= 360  # y -1..1 at 10 m: u 240..360
    deck, deck_ring = face(-2.0 + 2.0)  # a sign gantry's face, 2-2.45 m up: no foot
    m = obstacle_face(deck, deck_ring, centre, 1.5, K, ext, (300, 600))
    r, _ = np.nonzero(m)
    assert abs(r.min() - rows(0.45)) <= 1 and abs(r.max() - rows(0.0)) <= 1
    assert not m[int(rows(0.0)) + 2:].any()  # the road under the gantry stays visible
    # one point short of a triangle, or no centres: nothing
    assert not obstacle_face(car[:2], car_ring[:2], centre, 1.5, K, ext, (300, 600)).any()
    assert not obstacle_face(car, car_ring, np.zeros((0, 3)), 1.5, K, ext, (300, 600)).any()


def test_upright_points_are_a_face_not_the_ground():
    # a face 10 m ahead: four rings 0.2 m apart in height, points 0.1 m apart across
    y = np.arange(-1.0, 1.01, 0.1)
    face = np.concatenate([np.stack([np.full_like(y, 10.0), y, np.full_like(y, z)], 1)
                           for z in (-1.5, -1.3, -1.1, -0.9)])
    # the ground seen by four rings 4-6 m apart in range (a crest standing above the line)
    ground = np.concatenate([np.stack([np.full_like(y, x), y * x / 10, np.full_like(y, -1.0)], 1)
                             for x in (20.0, 25.0, 31.0, 37.0)])
    for pts in (face, ground):
        ring = np.repeat(np.arange(4), len(y))
        uv = np.stack([-pts[:, 1] / pts[:, 0], ring.astype(float)], 1)  # only the order matters
        up = upright_points(pts, uv, ring, 1.5)
        assert up.all() if pts is face else not up.any()
    # one ring alone makes no triangle: nothing is upright
    assert not upright_points(face[: len(y)], np.stack([y, np.zeros_like(y)], 1), np.zeros(len(y), int), 1.5).any()


@pytest.fixture(scope="module")
def van_ahead():
    """A 2.6 m tall van 10-14 m ahead, offset 0.4 m left in the lane, and a road that bends
    right behind it, so that a ring 45 m ahead is kept beside the van."""
    x = np.arange(0.0, 120.0, 0.5) + scans.GNSS2LIDAR[0, 3]
    k = 9.0 / 31.0 ** 2
    y = np.where(x > 14, -k * (x - 14) ** 2, 0.0)
    poses = scans.poses_at(np.stack([x, y], 1), np.arctan(np.where(x > 14, -2 * k * (x - 14), 0.0)))
    van = scans.Box((10.0, -0.6, scans.GROUND_Z), (14.0, 1.4, 0.5))
    rings = scans.cast(ground_el([4, 6, 8.5, 16, 20, 25, 30, 45, 60]), boxes=scans.banks(6.0) + [van],
                       azimuth_step_deg=0.25)
    frame = scans.make_frame(rings, poses=poses)
    traj = fit_trajectory(frame, CFG)
    yy, zz = np.meshgrid(np.linspace(-0.5, 1.3, 41), np.linspace(scans.GROUND_Z + 0.05, 0.45, 40))
    face = np.stack([np.full(yy.size, 10.0), yy.ravel(), zz.ravel()], 1)
    uv, _ = project_points(face, frame.calib.K, frame.calib.extrinsics)
    g = np.stack([np.repeat(np.linspace(5.0, 8.0, 7), 9), np.tile(np.linspace(-2.0, 2.0, 9), 7),
                  np.full(63, scans.GROUND_Z)], 1)
    guv, _ = project_points(g, frame.calib.K, frame.calib.extrinsics)
    return frame, traj, np.round(uv).astype(int), np.round(guv).astype(int)


def test_a_van_ahead_whose_rings_lost_their_centre_is_not_road(van_ahead):
    frame, traj, face, road = van_ahead
    # the defect's shape: the rings on the van have no centre, one beyond it is kept
    assert traj.ring.tolist() == [0, 1, 2, 8]
    assert all(s == RingStatus.WHEEL_FAR for s in traj.ring_status[3:8])
    off = lidar_labels(frame, traj, CFG).pixel
    on = lidar_labels(frame, traj, ON).pixel
    f_off, f_on = off[face[:, 1], face[:, 0]], on[face[:, 1], face[:, 0]]
    known = np.isfinite(f_off)
    assert known.mean() > 0.5 and np.array_equal(known, np.isfinite(f_on))
    assert not (np.isfinite(on) & ~np.isfinite(off)).any()  # no pixel is made known
    assert (f_off[known] >= 0.5).mean() > 0.4  # without: nearly half the face is road
    # with: only the band between the ground under the bumper (1) and the lowest ring on the
    # van (0, 0.8 m up) crosses 0.5
    assert (f_on[known] >= 0.5).mean() < 0.15
    assert np.nanmax(f_on) < 0.7 < np.nanmax(f_off)
    # the label changes only where the new rungs' triangles touch the van: in its columns
    changed = np.nonzero(np.nan_to_num(on, nan=-1) != np.nan_to_num(off, nan=-1))[1]
    assert len(changed) > 100
    assert face[:, 0].min() - 10 <= changed.min() and changed.max() <= face[:, 0].max() + 10
    # the road before the van stays road
    r_on = on[road[:, 1], road[:, 0]]
    assert np.isfinite(r_on).all() and r_on.min() > 0.75 and r_on.mean() > 0.97
    # the point labels themselves do not change: only the rasterisation
    assert np.array_equal(lidar_labels(frame, traj, ON, pixel=False).lidar,
                          lidar_labels(frame, traj, CFG, pixel=False).lidar, equal_nan=True)


def test_a_frame_without_upright_points_off_its_kept_rings_keeps_its_label_exactly(van_ahead):
    frame = scans.road_frame()  # banks beside a straight road, every ring kept
    traj = fit_trajectory(frame, CFG)
    assert np.array_equal(lidar_labels(frame, traj, ON).pixel, lidar_labels(frame, traj, CFG).pixel,
                          equal_nan=True)
    # and the van's frame does change: the same call is not a no-op
    f, t, _, _ = van_ahead
    assert not np.array_equal(lidar_labels(f, t, ON).pixel, lidar_labels(f, t, CFG).pixel, equal_nan=True)


def test_the_settings_are_checked_by_name():
    for key, bad in (("lidar_obstacle_height", 0.0), ("lidar_obstacle_height", -0.3),
                     ("lidar_obstacle_max_edge", 0.0)):
        with pytest.raises(ConfigError, match=key):
            LabelerConfig(**{key: bad})


@pytest.mark.slow
def test_the_truck_ahead_of_a_flush_yard_scene_loses_its_false_road():
    """The synthetic world's case (flush yards seed 2, frame 10, 1224x400): the truck 10 m
    ahead had 4.6 thousand pixels of lidar road on its lower face."""
    from roadtrace.datasets.synthetic import Synthesizer
    from roadtrace.datasets.synthetic.world import VEHICLE, family_config

    syn = Synthesizer(frames=11, seed=2, width=1224, height=400, config=family_config("flush-yards"))
    sim = syn.render(10)
    frame = syn.frame(10, sim)
    traj = fit_trajectory(frame, CFG)
    truck, gt = sim.view.cls == VEHICLE, sim.gt_mask
    off = lidar_labels(frame, traj, CFG).pixel
    on = lidar_labels(frame, traj, ON).pixel
    assert ((off >= 0.5) & truck).sum() > 3000
    assert ((on >= 0.5) & truck).sum() < 0.2 * ((off >= 0.5) & truck).sum()
    assert ((on >= 0.5) & gt).sum() > 0.99 * ((off >= 0.5) & gt).sum()
    assert ((on >= 0.5) & ~gt).sum() < ((off >= 0.5) & ~gt).sum() - 3000
    # the trajectory polygon reaches past the truck to a ring 47 m ahead: 2.7 thousand of its
    # pixels lie on the truck, and the camera learnt them as road
    hid = occluded_trajectory(frame, traj, ON)
    on_truck = traj.mask & truck
    assert on_truck.sum() > 2000 and hid[on_truck].mean() > 0.99
    cols = np.nonzero(truck.any(axis=0))[0]
    hc = np.nonzero(hid.any(axis=0))[0]
    assert cols.min() - 10 <= hc.min() and hc.max() <= cols.max() + 10  # the truck's columns only
    from roadtrace.labeler.camera import create_backbone
    from roadtrace.labeler.pipeline import Autolabeler

    c = CFG
    bb = create_backbone(c.features, device="cpu", layers=c.features_layers, stride=c.features_stride,
                         normalization=c.features_normalization)
    cam_off = Autolabeler(CFG, crf=False, backbone=bb).label(frame).camera
    cam_on = Autolabeler(ON, crf=False, backbone=bb).label(frame).camera
    assert ((cam_off >= 0.5) & truck).sum() > 2000
    assert ((cam_on >= 0.5) & truck).sum() < 0.1 * ((cam_off >= 0.5) & truck).sum()


def test_the_trajectory_hidden_by_the_van_is_its_face_from_the_ground_up(van_ahead):
    frame, traj, face, road = van_ahead
    hid = occluded_trajectory(frame, traj, ON)
    assert not (hid & ~traj.mask).any()  # only trajectory pixels
    u0, u1, v0, v1 = face[:, 0].min(), face[:, 0].max(), face[:, 1].min(), face[:, 1].max()
    box = np.zeros_like(hid)
    box[v0:v1 + 1, u0:u1 + 1] = True  # the van's face, 5 cm above the ground to its roof
    assert (traj.mask & box).sum() > 1000
    assert hid[traj.mask & box].all()  # all of the trajectory on the van, its lowest band too
    rr, cc = np.nonzero(hid)
    assert rr.max() <= v1 + 6 and u0 - 2 <= cc.min() and cc.max() <= u1 + 10  # and little else
    assert not hid[road[:, 1], road[:, 0]].any()  # the road before the van is not hidden
    assert not occluded_trajectory(frame, traj, CFG).any()  # off by default
    plain = scans.road_frame()
    assert not occluded_trajectory(plain, fit_trajectory(plain, CFG), ON).any()


def _car_in_the_lane():
    """Patch features: sky rows 0-4, road columns 10-19 below, snowbanks beside; a dark car
    stands in the ego lane, patch rows 8-11, columns 12-17, inside the trajectory's mask."""
    rng = np.random.default_rng(0)
    d = 6
    white, side, sky, dark = np.eye(d)[0], np.eye(d)[1], np.eye(d)[2], np.eye(d)[3]
    f = np.empty((20, 30, d))
    f[:] = white - 0.15 * side
    f[:, 10:20] = white + 0.15 * side
    f[:5] = sky
    f[8:12, 12:18] = dark
    f += 0.03 * rng.normal(size=f.shape)
    traj = np.zeros((40, 60), bool)  # 2 x 2 pixels per patch
    traj[16:, 24:36] = True  # the trajectory polygon, from the wheels past the car
    lidar = np.full((40, 60), np.nan, np.float32)
    lidar[28:] = 0.0  # the near banks known as background
    lidar[28:, 20:40] = 1.0
    hidden = np.zeros((40, 60), bool)
    hidden[16:24, 24:36] = True  # the car's pixels inside the trajectory
    return f.astype(np.float32), traj, lidar, hidden


def test_the_camera_does_not_learn_a_hidden_trajectory_as_road():
    f, traj, lidar, hidden = _car_in_the_lane()
    cfg = LabelerConfig(min_refrence_feats=10)
    car = np.zeros((20, 30), bool)
    car[8:12, 12:18] = True
    road = np.zeros((20, 30), bool)
    road[5:, 10:20] = True
    road &= ~car
    plain = CameraLabeler(backbone=object(), config=cfg, min_feats_rule="count").label_from_features(
        f, traj, lidar=lidar)
    assert plain.patch_label[car].mean() > 0.9  # taught the car as the driven surface
    nothing = CameraLabeler(backbone=object(), config=cfg, min_feats_rule="count").label_from_features(
        f, traj, lidar=lidar, hidden=np.zeros_like(hidden))
    np.testing.assert_array_equal(nothing.patch_label, plain.patch_label)  # nothing hidden: as without
    cam = CameraLabeler(backbone=object(), config=cfg, min_feats_rule="count")
    res = cam.label_from_features(f, traj, lidar=lidar, hidden=hidden)
    assert res.source == "current"
    assert res.patch_label[car].max() < 0.5 and res.patch_label[road].mean() > 0.9
    assert res.n_trajectory_patches == plain.n_trajectory_patches  # the trajectory is all there
    assert res.n_reference_patches == plain.n_reference_patches - car.sum()  # minus the car's
    # the trajectory's extent still places the side negatives: a hidden stretch of a row does
    # not narrow the trajectory there
    grid = f.shape[:2]
    tp = trajectory_patches(traj, grid)
    wide = LabelerConfig(min_refrence_feats=10, camera_side_negatives=0.5)
    c2 = CameraLabeler(backbone=object(), config=wide, min_feats_rule="count")
    part = np.zeros((40, 60), bool)
    part[16:24, 24:32] = True  # four of the six patches of rows 8-11
    hid = c2._hidden(part, grid, (40, 60))
    pos_h, neg_h = c2._samples(tp, grid, None, hidden=hid)
    pos, neg = c2._samples(tp, grid, None)
    assert np.array_equal(pos_h, pos & ~hid) and np.array_equal(neg_h & ~hid, neg & ~hid)
    assert not (neg_h & hid).any()  # no lidar label calls them background: not learnt at all
    assert not neg_h[8:12, 9:21].any()  # 0.5 widths of six patches beside it: no negative there
    # where the lidar calls the hidden patches background (the car's face with the lidar half),
    # they are negatives like any other patch: the camera learns the car as not road
    lid0 = lidar.copy()
    lid0[16:24, 24:36] = 0.0
    pos0, neg0 = cam._samples(tp, grid, lid0, hidden=cam._hidden(hidden, grid, (40, 60)))
    assert neg0[car].all() and not pos0[car].any()
    with pytest.raises(Exception, match="hidden"):
        cam.label_from_features(f, traj, lidar=lidar, hidden=np.zeros((4, 4), bool))
