"""A second road segment past a median snowbank (labeler.segments)."""
from __future__ import annotations

import numpy as np
import pytest

from roadtrace.labeler.config import ConfigError, LabelerConfig
from roadtrace.labeler.pipeline import Autolabeler
from roadtrace.labeler.segments import continuous_runs, ring_runs
from roadtrace.labeler.trajectory import polygon_mask

from scans import GROUND_Z, Box, cast, make_frame

LIDAR = ("height", "gradient")
MEDIAN = (3.5, 5.5)  # m left of the centre line: a snowbank 0.6 m high
ONCOMING = (5.5, 12.5)  # the oncoming carriageway, flat, at road height


def divided_boxes(median_height: float = 0.6, far_bank: bool = True) -> list[Box]:
    z0 = GROUND_Z - 1.0
    boxes = [Box((-200, MEDIAN[0], z0), (200, MEDIAN[1], GROUND_Z + median_height)),
             Box((-200, -60, z0), (200, -3.5, GROUND_Z + 0.4))]
    if far_bank:
        boxes.append(Box((-200, ONCOMING[1], z0), (200, 60, GROUND_Z + 0.4)))
    return boxes


def divided_road(median_height: float = 0.6, far_bank: bool = True):
    return make_frame(cast(boxes=divided_boxes(median_height, far_bank)))


def _label(frame, on: bool, **cfg):
    return Autolabeler(LabelerConfig(second_segment=on, **cfg), components=LIDAR, crf=False).label(frame)


def _points(frame, y0, y1, z=GROUND_Z):
    p = frame.scan.points
    return (p[:, 1] > y0) & (p[:, 1] < y1) & (np.abs(p[:, 2] - z) < 0.05)


def _band(frame, y0, y1, x0=8.0, x1=40.0, z=GROUND_Z):
    poly = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    return polygon_mask(poly, frame.calib.K, frame.calib.extrinsics, (frame.height, frame.width))


@pytest.fixture(scope="module")
def divided():
    f = divided_road()
    return f, _label(f, False), _label(f, True)


def test_oncoming_carriageway_is_cut_off_today_and_recovered_as_a_second_segment(divided):
    f, off, on = divided
    lane = _points(f, ONCOMING[0] + 0.3, ONCOMING[1] - 0.3)
    known = lane & np.isfinite(off.point_labels.lidar)
    assert known.sum() > 100
    assert (off.point_labels.lidar[known] <= 0.5 + 1e-6).all()  # the bank's climb kills l_g
    # where the field of view spans the whole carriageway (x >= 18 m), all of it; nearer,
    # the field of view cuts the lane before its far edge, and an open run is not taken
    whole = known & (f.scan.points[:, 0] >= 18.0)
    assert whole.sum() > 100 and (on.point_labels.lidar[whole] > 0.9).mean() > 0.95
    assert (on.point_labels.lidar[known] > 0.9).mean() > 0.7
    # pixels: past the median's lidar shadow (to ~8 m), where the view spans the lane
    px = _band(f, 8.0, ONCOMING[1] - 0.5, x0=20.0, x1=45.0)
    assert px.sum() > 300
    assert off.mask[px].mean() < 0.1 and on.mask[px].mean() > 0.8


def test_the_median_stays_background_and_the_ego_road_unchanged(divided):
    f, off, on = divided
    top = _points(f, MEDIAN[0] + 0.2, MEDIAN[1] - 0.2, z=GROUND_Z + 0.6)
    assert top.sum() > 50
    assert (np.nan_to_num(on.point_labels.lidar[top], nan=0) < 0.1).all()
    med = _band(f, MEDIAN[0] + 0.3, MEDIAN[1] - 0.3, x0=12.0, x1=45.0, z=GROUND_Z + 0.6)
    assert on.mask[med].mean() < 0.05
    ego = _points(f, -3.2, 3.2)
    np.testing.assert_array_equal(on.point_labels.lidar[ego], off.point_labels.lidar[ego])


def test_a_field_behind_a_roadside_bank_is_not_a_second_segment():
    f = divided_road(far_bank=False)  # flat ground past the bank up to the field of view
    on = _label(f, True)
    field = _points(f, MEDIAN[1] + 0.3, 60.0) & np.isfinite(on.point_labels.lidar)
    assert field.sum() > 100
    assert (on.point_labels.lidar[field] <= 0.5 + 1e-6).all()


def test_a_low_ridge_is_not_a_barrier():
    f = divided_road(median_height=0.12)
    on, off = _label(f, True), _label(f, False)
    np.testing.assert_array_equal(on.point_labels.lidar, off.point_labels.lidar)


def test_ring_runs_rules():
    lat = np.arange(20) * 0.5  # 0 .. 9.5 m across the road
    z = np.zeros(20)
    z[4:8] = 0.5  # a barrier at 2-3.5 m
    lg = np.where(np.arange(20) < 4, 1.0, 0.0)
    args = dict(height_tolerance=0.1, min_barrier=0.2, max_barrier_width=6.0, min_width=2.5, max_width=12.0)
    z2 = z.copy()
    z2[17:] = 0.4  # the far edge
    assert ring_runs(lat, z2, lg, **args) == (8, 16)
    assert ring_runs(lat, z, lg, **args) is None  # open to the end of the ring
    assert ring_runs(lat, z2, lg, **dict(args, min_width=5.0)) is None  # too narrow
    assert ring_runs(lat, z2, lg, **dict(args, min_barrier=0.6)) is None  # barrier too low
    assert ring_runs(lat, z2, np.ones(20), **args) is None  # the gradient never stopped


def test_continuous_runs_need_overlapping_neighbours():
    lo = np.array([6.0, 6.2, np.nan, 6.1, 6.0, 5.9, 20.0])
    hi = np.array([9.0, 9.5, np.nan, 9.0, 9.1, 9.3, 25.0])
    assert continuous_runs(lo, hi, 3).tolist() == [False, False, False, True, True, True, False]
    assert continuous_runs(lo, hi, 2).tolist() == [True, True, False, True, True, True, False]


def test_segment_config_is_validated_by_name():
    with pytest.raises(ConfigError, match="segment_max_width"):
        LabelerConfig(segment_min_width=5.0, segment_max_width=4.0)
    with pytest.raises(ConfigError, match="segment_min_rings"):
        LabelerConfig(segment_min_rings=-1)


def tilted_divided_road(drop: float = 0.08, slope: float = 0.035):
    """The divided road as the synthetic ``divided`` family's lidar sees it: past a crowned
    median, in the frame of a sensor rolled with the ego lane's crossfall, the far
    carriageway reads lower the farther out it lies (there: -0.1 m 5 m out, -0.33 m 9 m out).
    Its ground points are lowered by ``drop`` + ``slope`` x the distance past the median."""
    rings = cast(boxes=divided_boxes())
    out = []
    for r in rings:
        r = r.copy()
        far = (r[:, 1] > MEDIAN[1]) & (r[:, 1] < ONCOMING[1]) & (np.abs(r[:, 2] - GROUND_Z) < 1e-6)
        r[far, 2] -= drop + slope * (r[far, 1] - MEDIAN[1])
        out.append(r)
    return make_frame(out)


def test_a_far_carriageway_reading_lower_past_the_median_is_recovered():
    f = tilted_divided_road()
    off, on = _label(f, False), _label(f, True)
    p = f.scan.points
    lane = ((p[:, 1] > ONCOMING[0] + 0.3) & (p[:, 1] < ONCOMING[1] - 0.3) & (p[:, 2] < GROUND_Z - 0.05)
            & np.isfinite(off.point_labels.lidar))
    whole = lane & (p[:, 0] >= 18.0)  # where the field of view spans the carriageway
    assert whole.sum() > 100
    assert (off.point_labels.lidar[whole] <= 0.5 + 1e-6).all()
    # a band of +-0.1 m around the centre's height took none of it (issue 15's rule)
    assert (on.point_labels.lidar[whole] > 0.9).mean() > 0.9
    px = _band(f, 8.0, ONCOMING[1] - 0.5, x0=20.0, x1=45.0, z=GROUND_Z - 0.3)
    assert off.mask[px].mean() < 0.1 and on.mask[px].mean() > 0.7
    # the median and the bank behind the far carriageway stay background
    top = _points(f, MEDIAN[0] + 0.2, MEDIAN[1] - 0.2, z=GROUND_Z + 0.6)
    bank = _points(f, ONCOMING[1] + 0.5, 60.0, z=GROUND_Z + 0.4) & np.isfinite(on.point_labels.lidar)
    assert top.sum() > 50 and bank.sum() > 50
    assert (np.nan_to_num(on.point_labels.lidar[top | bank], nan=0) < 0.1).all()


def test_ring_runs_take_a_run_falling_away_and_cut_it_at_the_far_bank():
    lat = np.arange(30) * 0.5  # 0 .. 14.5 m
    z = np.zeros(30)
    z[4:8] = 0.5  # the median at 2-3.5 m
    z[8:20] = -0.1 - 0.04 * (lat[8:20] - 4.0)  # 4-9.5 m: falls to -0.32 m
    z[20:24] = -0.3 + 0.1 * np.arange(4)  # the far bank's foot climbs through the band
    z[24:] = 0.5
    lg = np.where(np.arange(30) < 4, 1.0, 0.0)
    args = dict(height_tolerance=0.1, min_barrier=0.2, max_barrier_width=6.0, min_width=2.5, max_width=12.0)
    assert ring_runs(lat, z, lg, **args) is None  # +-0.1 m: only its first points
    got = ring_runs(lat, z, lg, **args, height_slope=0.04, max_slope=0.08, flatness=0.08)
    assert got is not None and got[0] == 8 and 19 <= got[1] <= 21  # at the foot, not up it
    steep = z.copy()
    steep[8:20] = -0.1 - 0.15 * (lat[8:20] - 4.0)  # a ditch's side, not a carriageway
    assert ring_runs(lat, steep, lg, **args, height_slope=0.2, max_slope=0.08, flatness=0.08) is None
