"""The road keeps its width along the trajectory: a flush yard is left to the camera
(labeler.widening)."""
from __future__ import annotations

import numpy as np
import pytest

from roadtrace.labeler.config import ConfigError, LabelerConfig
from roadtrace.labeler.pipeline import Autolabeler
from roadtrace.labeler.widening import (WidthRecord, past_edges, pose_distance, reference_edges,
                                        ring_edges, ring_weights, widening_mask)

from scans import BANK_HEIGHT, GROUND_Z, ROAD_HALF_WIDTH, Box, cast, make_frame

LIDAR = ("height", "gradient")
YARD_X = (14.0, 24.0)  # m ahead: a yard left of the road, flush with it
YARD_Y = 12.0  # m left: the yard's far side, a bank behind it


def yard_boxes(yard: bool = True, half_width: float = ROAD_HALF_WIDTH) -> list[Box]:
    z0, z1 = GROUND_Z - 1.0, GROUND_Z + BANK_HEIGHT
    right = Box((-200, -60, z0), (200, -half_width, z1))
    if not yard:
        return [right, Box((-200, half_width, z0), (200, 60, z1))]
    return [right,
            Box((-200, half_width, z0), (YARD_X[0], 60, z1)),  # the bank before the yard
            Box((YARD_X[1], half_width, z0), (200, 60, z1)),  # and after it
            Box((YARD_X[0], YARD_Y, z0), (YARD_X[1], 60, z1))]  # behind it


def _label(frame, on: bool, **cfg):
    return Autolabeler(LabelerConfig(width_continuity=on, **cfg), components=LIDAR, crf=False).label(frame)


def _ground(frame, x0, x1, y0, y1):
    p = frame.scan.points
    return ((p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1)
            & (np.abs(p[:, 2] - GROUND_Z) < 0.05))


# --- pure functions -------------------------------------------------------------------
def test_ring_edges_stop_before_the_first_point_that_is_not_road():
    # walk 0: road, road, not road, road (past a kerb); walk 1: road all the way;
    # walk 2: no points; walk 3: its first point is not road already
    outward = np.array([0.5, 1.0, 2.0, 3.0, 0.4, 1.4, 2.4, 0.3, 0.9])
    key = np.array([0, 0, 0, 0, 1, 1, 1, 3, 3])
    label = np.array([1.0, 0.9, 0.2, 1.0, 1.0, 0.6, 0.5, 0.1, 1.0])
    edge = ring_edges(outward, key, label, 4)
    np.testing.assert_allclose(edge[[0, 1]], [1.0, 2.4])
    assert np.isnan(edge[2]) and np.isnan(edge[3])
    # NaN labels are not road either
    e = ring_edges(np.array([0.5, 1.0, 2.0]), np.zeros(3, int), np.array([1.0, np.nan, 1.0]), 1)
    np.testing.assert_allclose(e, [0.5])


def test_a_short_dip_below_half_does_not_end_the_road_with_a_gap():
    # a shaking scan: the label dips below 0.5 for 0.6 m on the other lane, then a bank
    outward = np.arange(0.0, 9.01, 0.2)
    label = np.where((outward > 0.55) & (outward < 1.15), 0.45, 0.7)
    label[outward > 6.3] = 0.05
    key = np.zeros(len(outward), int)
    np.testing.assert_allclose(ring_edges(outward, key, label, 1), [0.4])  # gap 0: the dip
    np.testing.assert_allclose(ring_edges(outward, key, label, 1, gap=1.0), [6.2])
    # a dip as wide as the gap ends it; so does one that runs to the walk's end
    label2 = np.where((outward > 0.55) & (outward < 1.75), 0.45, 0.7)
    np.testing.assert_allclose(ring_edges(outward, key, label2, 1, gap=1.0), [0.4])
    with pytest.raises(ValueError, match="key"):
        ring_edges(outward[:3], np.array([1, 0, 1]), label[:3], 2)


def test_a_wide_dip_the_walk_comes_back_from_does_not_end_the_road_with_recover():
    # a shaken ring: 1.6 m below 0.5 on the other lane, back to 0.65 before the bank at 5.3 m;
    # past the bank the field reads 0.5 (level, stepped): that is no way back
    outward = np.arange(0.0, 12.01, 0.1)
    label = np.full(len(outward), 0.65)
    label[outward < 0.9] = 1.0
    label[(outward > 1.45) & (outward < 3.05)] = 0.1
    label[(outward > 5.35) & (outward < 9.0)] = 0.0
    label[outward >= 9.0] = 0.5
    key = np.zeros(len(outward), int)
    np.testing.assert_allclose(ring_edges(outward, key, label, 1, gap=1.0), [1.4])
    np.testing.assert_allclose(ring_edges(outward, key, label, 1, gap=1.0, recover=0.6), [5.3])
    np.testing.assert_allclose(ring_edges(outward, key, label, 1, gap=1.0, recover=0.7), [1.4])
    # a kerb: the walk never comes back above the field's 0.5, so the road ends there
    kerb = np.where(outward < 3.5, 1.0, np.where(outward < 6.0, 0.1, 0.5))
    np.testing.assert_allclose(ring_edges(outward, key, kerb, 1, gap=1.0, recover=0.6), [3.4])
    with pytest.raises(ConfigError, match="width_recover"):
        LabelerConfig(width_recover=0.5)


def test_reference_follows_the_narrow_road_past_a_yard_and_a_wide_road_everywhere():
    along = np.arange(0.0, 60.0, 1.0)
    edge = np.full(len(along), 3.5)
    edge[20:30] = 12.0  # a yard 10 m long
    ref = reference_edges(edge, along, window=30.0, quantile=0.25)
    np.testing.assert_allclose(ref, 3.5)
    wide = reference_edges(np.full(len(along), 8.0), along, window=30.0, quantile=0.25)
    np.testing.assert_allclose(wide, 8.0)
    # rings without an edge take no part; a window with none gives NaN
    edge2 = edge.copy()
    edge2[:40] = np.nan
    ref2 = reference_edges(edge2, along, window=10.0, quantile=0.25)
    assert np.isnan(ref2[:35]).all() and np.allclose(ref2[40:], 3.5)


def test_reference_weighs_rings_by_the_road_they_stand_for_not_by_their_count():
    # near rings lie dense (41 of them over a 10 m yard), far ones sparse (7 over 18 m of
    # narrow road): counted per ring the yard would be the road's width
    along = np.concatenate([np.arange(5.0, 15.01, 0.25), np.arange(17.0, 35.1, 3.0)])
    edge = np.where(along <= 15.0, 12.0, 3.5)
    ref = reference_edges(edge, along, window=60.0, quantile=0.25)
    np.testing.assert_allclose(ref, 3.5)
    unweighted = np.quantile(edge, 0.25)
    assert unweighted == 12.0  # what a count of rings would have said


def test_widening_mask_flags_points_past_reference_plus_margin():
    outward = np.array([1.0, 4.4, 4.6, 9.0, 9.0])
    key = np.array([0, 0, 0, 0, 1])
    ref = np.array([3.5, np.nan])
    np.testing.assert_array_equal(widening_mask(outward, key, ref, 1.0), [False, False, True, True, False])


# --- on a scan ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def yard():
    f = make_frame(cast(boxes=yard_boxes()))
    return f, _label(f, False), _label(f, True)


def test_a_flush_yard_is_road_to_the_lidar_and_capped_with_the_rule(yard):
    f, off, on = yard
    pts = _ground(f, YARD_X[0] + 0.5, YARD_X[1] - 0.5, ROAD_HALF_WIDTH + 1.5, YARD_Y - 0.5)
    known = pts & np.isfinite(off.point_labels.lidar)
    assert known.sum() > 20
    assert (off.point_labels.lidar[known] > 0.9).mean() > 0.9  # flush: steps 7-8 call it road
    assert (on.point_labels.lidar[known] <= 0.5 + 1e-9).all()
    # the pixel label follows: the yard's pixels are no longer sure road
    yard_px = off.lidar > 0.9
    gone = yard_px & ~(on.lidar > 0.9)
    assert gone.sum() > 200


def test_the_pixel_label_is_made_once_from_the_capped_points(yard):
    from roadtrace.labeler.lidar import lidar_labels, point_pixel_label
    from roadtrace.labeler.trajectory import fit_trajectory
    from roadtrace.labeler.widening import apply_width_continuity

    f, off, on = yard
    traj = fit_trajectory(f, LabelerConfig())
    np.testing.assert_array_equal(on.lidar, point_pixel_label(
        traj, on.point_labels.lidar, f.scan.ring, (f.height, f.width), f.calib.K, f.calib.extrinsics))
    cfg = LabelerConfig(width_continuity=True)
    points = lidar_labels(f, traj, cfg, components=LIDAR, pixel=False)
    capped = apply_width_continuity(f, traj, points, cfg, pixel=False)
    assert capped.pixel is None  # left to the caller's one rasterisation
    np.testing.assert_array_equal(capped.lidar, on.point_labels.lidar)
    whole = apply_width_continuity(f, traj, lidar_labels(f, traj, cfg, components=LIDAR), cfg)
    np.testing.assert_array_equal(whole.pixel, on.lidar)


def test_only_points_called_road_surely_enough_are_capped(yard):
    f, off, on = yard
    lo, cut = off.point_labels.lidar, 0.97
    capped = np.isfinite(lo) & (on.point_labels.lidar < lo)
    unsure = capped & (lo < cut)
    assert unsure.sum() > 5 and (capped & (lo >= cut)).sum() > 20  # the yard has both
    sure = _label(f, True, width_min_label=cut).point_labels.lidar
    np.testing.assert_array_equal(sure[unsure], lo[unsure])  # below the threshold: kept
    np.testing.assert_array_equal(sure[capped & (lo >= cut)], on.point_labels.lidar[capped & (lo >= cut)])


def test_the_road_itself_keeps_its_label(yard):
    f, off, on = yard
    road = _ground(f, 0.0, 100.0, -ROAD_HALF_WIDTH + 0.3, ROAD_HALF_WIDTH - 0.3)
    assert road.sum() > 200
    np.testing.assert_array_equal(on.point_labels.lidar[road], off.point_labels.lidar[road])


@pytest.mark.parametrize("half_width", [ROAD_HALF_WIDTH, 7.0])
def test_a_road_of_constant_width_is_left_as_it_is(half_width):
    f = make_frame(cast(boxes=yard_boxes(yard=False, half_width=half_width)))
    off, on = _label(f, False), _label(f, True)
    np.testing.assert_array_equal(on.point_labels.lidar, off.point_labels.lidar)
    np.testing.assert_array_equal(on.lidar, off.lidar)


def test_width_settings_are_checked():
    for name, bad in (("width_window", 0.0), ("width_quantile", 1.5), ("width_cap", -0.1),
                      ("width_margin", -1.0), ("width_min_label", 1.2), ("width_gap", -0.5), ("width_history", -1)):
        with pytest.raises(ConfigError, match=name):
            LabelerConfig(**{name: bad})


# --- over the drive (width_history) ----------------------------------------------------
def test_earlier_sweeps_join_the_reference_within_half_a_window():
    edge = np.array([1.0, 1.0, 1.0, 1.0])  # this sweep: every ring reads narrow (a shake)
    along = np.array([5.0, 10.0, 15.0, 20.0])
    xy = np.column_stack([along, np.zeros(4)])
    np.testing.assert_allclose(reference_edges(edge, along, 30.0, 0.35), 1.0)
    # two earlier sweeps saw 5 m edges over the same stretch (weight 2.5 per 1.25 m: 26 % of
    # the pooled weight is this sweep's, below the 0.35 quantile)
    past_xy = np.column_stack([np.arange(0.0, 25.0, 1.25), np.zeros(20)])
    past_w, past_edge = np.full(20, 2.5), np.full(20, 5.0)
    np.testing.assert_allclose(reference_edges(edge, along, 30.0, 0.35, xy, past_xy, past_edge, past_w), 5.0)
    # past rings farther than window / 2 from a ring's centre do not count
    np.testing.assert_allclose(
        reference_edges(edge, along, 30.0, 0.35, xy, past_xy + [60.0, 0.0], past_edge, past_w), 1.0)
    # NaN past edges are ignored; a ring with no edge of its own takes the past's
    lone = reference_edges(np.array([np.nan]), np.array([5.0]), 30.0, 0.35, np.array([[5.0, 0.0]]),
                           np.array([[6.0, 0.0], [7.0, 0.0]]), np.array([np.nan, 4.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(lone, 4.0)


def test_ring_weights_are_half_the_gaps_to_the_neighbours():
    np.testing.assert_allclose(ring_weights(np.array([4.0, 6.0, 10.0, 20.0])), [1.0, 3.0, 7.0, 5.0])
    np.testing.assert_allclose(ring_weights(np.array([7.0])), [1e-3])


def test_past_edges_move_into_this_frame_by_the_poses():
    from scans import GNSS2LIDAR, straight_poses

    p = straight_poses()  # 0.5 m apart along lidar +x
    pose = lambda k: np.array([p.lat[k], p.lon[k], p.azimuth[k]])  # noqa: E731
    rec = WidthRecord(pose(0), np.array([[5.0, 0.0], [12.0, 1.0]]), np.array([[3.0, 2.0], [np.nan, 2.5]]),
                      np.array([3.5, 7.0]))
    xy, edges, w = past_edges([rec], pose(20), GNSS2LIDAR)  # this frame 10 m further on
    np.testing.assert_allclose(xy, [[-5.0, 0.0], [2.0, 1.0]], atol=0.02)
    np.testing.assert_array_equal(edges, rec.edges)
    np.testing.assert_array_equal(w, rec.weights)
    empty = past_edges([WidthRecord(pose(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))], pose(20), GNSS2LIDAR)
    assert [len(a) for a in empty] == [0, 0, 0]


def _drive(frames, **cfg):
    lab = Autolabeler(LabelerConfig(width_continuity=True, **cfg), components=LIDAR, crf=False)
    return lab, [lab.label(f) for f in frames]


def test_the_same_sweep_twice_in_the_history_changes_nothing(yard):
    f, _, on = yard
    lab, out = _drive([f, f, f], width_history=30.0)
    for o in out:  # a weighted quantile of copies is the quantile of one
        np.testing.assert_array_equal(o.point_labels.lidar, on.point_labels.lidar)
    assert len(lab._width_past) == 3  # all three lie within 30 m (the same place)
    lab.reset()
    assert len(lab._width_past) == 0


class _Seq(list):
    config = LabelerConfig(width_continuity=True, width_history=30.0)


def test_warm_up_loads_the_history_a_sequential_run_holds(yard):
    f, _, _ = yard
    g = make_frame(cast(boxes=yard_boxes(yard=False)), name="plain")
    seq = _Seq([f, g, f, g])
    lab, _ = _drive(list(seq[:3]), width_history=30.0)
    warm = Autolabeler(seq.config, components=LIDAR, crf=False)
    warm.warm_up(seq, 3)
    assert len(warm._width_past) == 3
    for a, b in zip(warm._width_past, lab._width_past):  # frames 0, 1 and 2, in order
        np.testing.assert_array_equal(a.edges, b.edges)
        np.testing.assert_array_equal(a.centres, b.centres)
    np.testing.assert_array_equal(warm.label(g).point_labels.lidar, lab.label(g).point_labels.lidar)


def test_the_history_reaches_width_history_metres_back_and_lets_go_past_it():
    from scans import straight_poses

    p = straight_poses()  # 0.5 m apart along lidar +x

    def rec(metres):
        k = int(metres / 0.5)
        return WidthRecord(np.array([p.lat[k], p.lon[k], p.azimuth[k]]), np.zeros((1, 2)),
                           np.full((1, 2), 2.0), np.ones(1))

    lab = Autolabeler(LabelerConfig(width_continuity=True, width_history=25.0), components=LIDAR, crf=False)
    old = [rec(0.0), rec(20.0), rec(40.0)]
    lab._width_past.extend(old)
    here = lab._width_history_at(rec(40.0).pose)  # 20 m and 0 m away; the first 40 m
    assert [r is o for r, o in zip(here, old[1:])] == [True, True] and len(here) == 2
    frame = make_frame(cast(boxes=yard_boxes(yard=False)))
    lab._width_records[lab._key(frame)] = rec(60.0)
    lab._remember_width(frame)  # kept while within 25 + 5 m of the newest sweep
    assert [round(pose_distance(r.pose, rec(60.0).pose)) for r in lab._width_past] == [20, 0]
    assert Autolabeler(LabelerConfig(width_continuity=False, width_history=25.0),
                       components=LIDAR)._width_history_at(rec(0.0).pose) == ()
