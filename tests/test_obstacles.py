"""Upright obstacles in the lidar pixel label (``lidar_obstacle_height``, off by default).

A car ahead in the lane whose rear rings lost their centre (step 4: a wheel target misses the
car and lands on the ground far behind it) lies inside one ring-ladder strip, from the road
under its bumper (label 1) to a kept ring beyond it, and its face is interpolated road-ish.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from roadtrace.labeler.config import ConfigError, LabelerConfig
from roadtrace.labeler.geometry import project_points
from roadtrace.labeler.lidar import lidar_labels, obstacle_points, upright_points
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
