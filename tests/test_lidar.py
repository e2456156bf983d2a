"""Method steps 7-10 on hand-built scans and hand-computed rings."""
from __future__ import annotations

import numpy as np
import pytest

from roadtrace.labeler.config import LabelerConfig
from roadtrace.labeler.geometry import project_points
from roadtrace.labeler.lidar import (
    beyond_range_cut,
    combine_labels,
    delaunay_triangles,
    gradient_label,
    height_label,
    lidar_labels,
    pixel_label,
    point_pixel_label,
    rasterize_triangles,
    ring_ladder_triangles,
    with_pixel_label,
)
from roadtrace.labeler.trajectory import fit_trajectory

try:
    from tests import scans
except ImportError:  # pragma: no cover
    import scans

CFG = LabelerConfig()


@pytest.fixture(scope="module")
def road():
    frame = scans.road_frame()
    traj = fit_trajectory(frame, CFG)
    return frame, traj, lidar_labels(frame, traj, CFG)


def pixel_of(frame, xyz):
    uv, _ = project_points(np.atleast_2d(np.asarray(xyz, float)), frame.calib.K, frame.calib.extrinsics)
    return tuple(np.round(uv[0, ::-1]).astype(int))  # (row, col)


# ---------------------------------------------------------------------------------- step 7
def test_height_label_pure():
    z = np.array([-2.0, -2.1, -2.2, -1.9, -1.0, -2.0])
    rng = np.array([10.0, 10.0, 10.0, 10.0, 10.0, 16.0])
    l_h = height_label(z, rng, -2.0, 10.0, 0.1, 5.0)
    np.testing.assert_allclose(l_h[:3], 1.0)  # at or below the centre: H = 0
    assert l_h[3] == pytest.approx(np.exp(-1.0))  # 0.1 m above: H = sigma_H
    assert l_h[4] == pytest.approx(np.exp(-100.0))
    assert l_h[5] == 0.0  # radial distance 6 m > max_radial_dist


# ---------------------------------------------------------------------------------- step 8
def _ring(z_by_az: dict, radius=10.0):
    az = np.array(sorted(z_by_az), float)
    z = np.array([z_by_az[a] for a in sorted(z_by_az)])
    a = np.deg2rad(az)
    return az, np.stack([radius * np.cos(a), radius * np.sin(a), z], 1)


# centre at azimuth 0, wheels at +/-2 deg; steps between the wheels: +4, -1 mm (left),
# +1, -1 mm (right) -> eps = 4 mm
Z = {0: 0.0, 1: 0.004, 2: 0.003, 3: 0.006, 4: 0.010, 5: 0.010, 6: 0.060, 7: 0.06, 8: 0.06,
     -1: 0.001, -2: 0.0, -3: 0.030, -4: 0.030, -5: 0.020, -6: 0.025, -7: 0.025, -8: 0.025}
G_ADAPTIVE = {0: 0, 1: 0.004, 2: 0.004, 3: 0.004, 4: 0.008, 5: 0.008, 6: 0.058, 7: 0.058,
              8: 0.058, -1: 0, -2: 0, -3: 0.030, -4: 0.030, -5: 0.030, -6: 0.035, -7: 0.035,
              -8: 0.035}
G_NO_THRESHOLD = {0: 0, 1: 0.004, 2: 0.004, 3: 0.007, 4: 0.011, 5: 0.011, 6: 0.061, 7: 0.061,
                  8: 0.061, -1: 0.001, -2: 0.001, -3: 0.031, -4: 0.031, -5: 0.031, -6: 0.036,
                  -7: 0.036, -8: 0.036}


def _expected(G, az):
    return np.exp(-(np.array([G[a] for a in az]) / 0.02) ** 2)


def test_gradient_label_walks_out_from_the_centre_with_adaptive_threshold():
    az, pts = _ring(Z)
    # a second ring (group 1) that only descends outward: eps clamps at 0, G stays 0
    az2, pts2 = _ring({a: -0.01 * abs(a) for a in range(-8, 9)}, radius=20.0)
    allp = np.concatenate([pts, pts2])
    grp = np.repeat([0, 1], [len(pts), len(pts2)])
    perm = np.random.default_rng(0).permutation(len(allp))  # any point order
    c = np.array([pts[az == 0][0], pts2[az2 == 0][0]])
    left = np.array([pts[az == 2][0], pts2[az2 == 2][0]])
    right = np.array([pts[az == -2][0], pts2[az2 == -2][0]])
    l_g, eps = gradient_label(allp[perm], grp[perm], c, left, right, 0.02, threshold=True)
    inv = np.argsort(perm)
    np.testing.assert_allclose(eps, [0.004, 0.0], atol=1e-12)
    np.testing.assert_allclose(l_g[inv][: len(pts)], _expected(G_ADAPTIVE, az), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(l_g[inv][len(pts):], 1.0)


def test_gradient_label_without_threshold_sums_every_upward_step():
    az, pts = _ring(Z)
    one = np.zeros(len(pts), int)
    c, l, r = pts[az == 0], pts[az == 2], pts[az == -2]
    l_g, eps = gradient_label(pts, one, c, l, r, 0.02, threshold=False)
    assert eps.tolist() == [0.0]
    np.testing.assert_allclose(l_g, _expected(G_NO_THRESHOLD, az), rtol=1e-9, atol=1e-12)


def test_gradient_walk_direction_is_relative_to_the_centre_azimuth():
    # the same ring rotated so the centre sits at azimuth 179 deg: the walk wraps through
    # +-180 deg and must give the same labels
    az, pts = _ring(Z)
    a = np.deg2rad(az + 179.0)
    rot = np.stack([10 * np.cos(a), 10 * np.sin(a), pts[:, 2]], 1)
    one = np.zeros(len(pts), int)
    l_g, _ = gradient_label(rot, one, rot[az == 0], rot[az == 2], rot[az == -2], 0.02)
    np.testing.assert_allclose(l_g, _expected(G_ADAPTIVE, az), rtol=1e-9, atol=1e-12)


def test_combine_labels_mean_where_all_known():
    a = np.array([1.0, 0.5, np.nan, 0.2])
    b = np.array([0.0, 0.5, 1.0, np.nan])
    out = combine_labels([a, b])
    np.testing.assert_allclose(out[:2], [0.5, 0.5])
    assert np.isnan(out[2:]).all()


# ---------------------------------------------------------------- flat road between banks
def test_flat_road_height_and_gradient_labels(road):
    frame, traj, lab = road
    p = frame.scan.points
    known = np.isfinite(lab.lidar)
    on_kept = np.isin(frame.scan.ring, traj.ring) & traj.fov
    np.testing.assert_array_equal(known, on_kept)
    road_pts = known & (np.abs(p[:, 1]) < scans.ROAD_HALF_WIDTH - 0.05)
    bank_pts = known & (np.abs(p[:, 1]) > scans.ROAD_HALF_WIDTH + 0.05) & (p[:, 2] > scans.GROUND_Z + 0.3)
    assert road_pts.sum() > 500 and bank_pts.sum() > 500
    np.testing.assert_allclose(lab.height[road_pts], 1.0)
    np.testing.assert_allclose(lab.gradient[road_pts], 1.0)
    np.testing.assert_allclose(lab.lidar[road_pts], 1.0)
    assert lab.height[bank_pts].max() < 1e-4  # 0.4 m up: exp(-16)
    assert lab.gradient[bank_pts].max() < 1e-4  # past the bank's step
    np.testing.assert_allclose(lab.eps, 0.0, atol=1e-9)
    # on every ring the gradient label falls at the bank, on both sides
    checked = 0
    for r in traj.ring:
        m = known & (frame.scan.ring == r)
        y, g = p[m, 1], lab.gradient[m]
        if (y > 3.6).any() and (y < -3.6).any():  # the field of view reaches both banks
            assert g[np.abs(y) < 3.0].min() > 0.99
            assert g[np.abs(y) > 3.6].max() < 0.01
            checked += 1
    assert checked >= 12


def test_flat_road_pixel_label(road):
    frame, traj, lab = road
    pix = lab.pixel
    assert pix.shape == (frame.height, frame.width) and pix.dtype == np.float32
    assert pix[pixel_of(frame, [10.0, 0.0, scans.GROUND_Z])] == pytest.approx(1.0, abs=1e-4)
    assert pix[pixel_of(frame, [30.0, -1.5, scans.GROUND_Z])] == pytest.approx(1.0, abs=1e-4)
    top = scans.GROUND_Z + scans.BANK_HEIGHT
    assert pix[pixel_of(frame, [10.0, 6.0, top])] < 0.01
    assert pix[pixel_of(frame, [12.0, -8.0, top])] < 0.01
    # unknown (NaN) stays distinct from 0: both occur
    assert np.isnan(pix).any() and (pix[np.isfinite(pix)] < 0.01).sum() > 1000
    # beyond lidar range: nothing known above the farthest centre's row
    far_row = pixel_of(frame, traj.center[-1])[0]
    assert np.isnan(pix[: far_row]).all()
    assert np.isfinite(pix[far_row:]).any()
    known = pix[np.isfinite(pix)]
    assert known.min() >= -1e-6 and known.max() <= 1 + 1e-6
    # the bottom rows between the origin wheels and the first ring are known and 1
    assert pix[-1, frame.width // 2] == pytest.approx(1.0, abs=1e-4)


def test_h_only_and_g_only_ablation(road):
    frame, traj, lab = road
    h = lidar_labels(frame, traj, CFG, components=("height",))
    g = lidar_labels(frame, traj, CFG, components=("gradient",))
    np.testing.assert_array_equal(h.lidar, lab.height)
    np.testing.assert_array_equal(g.lidar, lab.gradient)
    assert np.isnan(h.gradient).all() and np.isnan(g.height).all()
    # the same pixels are known; a generic per-point label gives the same pixel label
    np.testing.assert_array_equal(np.isfinite(h.pixel), np.isfinite(lab.pixel))
    again = point_pixel_label(traj, lab.height, frame.scan.ring, (frame.height, frame.width),
                              frame.calib.K, frame.calib.extrinsics)
    np.testing.assert_array_equal(again, h.pixel)
    with pytest.raises(ValueError, match="components"):
        lidar_labels(frame, traj, CFG, components=("camera",))


def test_stage_timings_are_reported(road):
    frame, _, _ = road
    t = {}
    traj = fit_trajectory(frame, CFG, timings=t)
    lidar_labels(frame, traj, CFG, timings=t)
    for stage in ("1 poses", "2 fov+project", "3 centres", "4 wheels", "5 occlusion", "6 mask",
                  "7 height", "8 gradient", "9-10 pixel"):
        assert t[stage] >= 0.0
    assert sum(t.values()) > 0


def test_point_labels_alone_then_one_rasterisation_equal_the_whole(road):
    frame, traj, lab = road
    points = lidar_labels(frame, traj, CFG, pixel=False)
    assert points.pixel is None  # steps 7-8 only: rules change point labels before 9-10
    np.testing.assert_array_equal(points.lidar, lab.lidar)
    whole = with_pixel_label(points, frame, traj)
    np.testing.assert_array_equal(whole.pixel, lab.pixel)
    # the pixel label follows the point labels it is given, not those lidar_labels made
    x = frame.scan.points[:, 0]
    band = np.isfinite(points.lidar) & (x > 12.0) & (x < 16.0)
    assert band.sum() > 50
    lowered = points.__class__(**{**points.__dict__, "lidar": np.where(band, np.minimum(points.lidar, 0.25), points.lidar)})
    px = with_pixel_label(lowered, frame, traj).pixel
    both = np.isfinite(px) & np.isfinite(lab.pixel)
    assert (px[both] <= lab.pixel[both] + 1e-6).all()
    assert (px[both] < lab.pixel[both] - 0.3).sum() > 100


def test_delaunay_and_ring_ladder_agree_inside(road):
    frame, traj, lab = road
    dl = lidar_labels(frame, traj, CFG, method="delaunay")
    both = np.isfinite(dl.pixel) & np.isfinite(lab.pixel)
    either = np.isfinite(dl.pixel) | np.isfinite(lab.pixel)
    assert both.sum() / either.sum() > 0.9
    diff = np.abs(dl.pixel[both] - lab.pixel[both])
    assert np.mean(diff) < 0.03


# ------------------------------------------------------------------ no-threshold collapse
def test_no_threshold_gradient_collapses_on_a_rough_road():
    # the paper's lidar: 0.2 deg azimuth steps (only the front third is cast, for speed)
    rng = np.random.default_rng(3)
    rings = scans.cast(boxes=scans.banks(), azimuth_step_deg=0.2, azimuth_range_deg=(-60, 60))
    rough = []
    for r in rings:
        r = r.copy()
        on_road = np.abs(r[:, 1]) < scans.ROAD_HALF_WIDTH
        r[on_road, 2] += rng.uniform(-0.004, 0.004, on_road.sum())  # +-4 mm roughness
        rough.append(r)
    frame = scans.make_frame(rough)
    traj = fit_trajectory(frame, CFG)
    assert len(traj) == len(scans.VLP32_GROUND)
    adaptive = lidar_labels(frame, traj, CFG)
    none = lidar_labels(frame, traj, CFG.replace(gradient_threshold=False))
    assert (adaptive.eps > 0.002).all() and (none.eps == 0).all()
    p = frame.scan.points
    road = np.isfinite(adaptive.lidar) & (np.abs(p[:, 1]) < 3.0) & (np.abs(p[:, 1]) > 1.5)
    frac_adaptive = (adaptive.gradient[road] > 0.5).mean()
    frac_none = (none.gradient[road] > 0.5).mean()
    assert frac_adaptive > 0.8
    assert frac_none < 0.15  # "mostly 0 away from the centre"
    assert np.median(none.gradient[road]) < 0.05
    # the bank stays 0 for both
    bank = np.isfinite(adaptive.lidar) & (np.abs(p[:, 1]) > 3.6)
    assert adaptive.gradient[bank].max() < 0.01


# ------------------------------------------------------------------------ 9-10 pure parts
def test_rasterize_matches_linear_nd_interpolator():
    from scipy.interpolate import LinearNDInterpolator

    rng = np.random.default_rng(1)
    uv = rng.uniform([-20, -10], [140, 90], (60, 2))
    vals = rng.uniform(0, 1, 60)
    tri = delaunay_triangles(uv)
    got = rasterize_triangles(uv, vals, tri, (80, 120))
    yy, xx = np.mgrid[0:80, 0:120]
    ref = LinearNDInterpolator(uv, vals)(xx, yy)
    both = np.isfinite(got) & np.isfinite(ref)
    assert both.sum() > 0.9 * np.isfinite(ref).sum()
    np.testing.assert_allclose(got[both], ref[both], atol=2e-6)
    assert (np.isfinite(got) != np.isfinite(ref)).sum() < 0.01 * got.size  # edge pixels only


def test_ring_ladder_reproduces_an_affine_label_exactly():
    # three wavy rings; the label is an affine function of (u, v): any triangulation
    # interpolates it exactly
    u = [np.sort(np.random.default_rng(s).uniform(-30, 230, n)) for s, n in ((0, 50), (1, 70), (2, 40))]
    uv = np.concatenate([np.stack([ui, 150 - 40 * k + 5 * np.sin(ui / 17)], 1) for k, ui in enumerate(u)])
    ring = np.repeat([0, 1, 2], [50, 70, 40])
    f = 0.3 + 0.002 * uv[:, 0] - 0.004 * uv[:, 1]
    tri = ring_ladder_triangles(uv, ring)
    assert len(tri) == (50 - 1) + 2 * (70 - 1) + (40 - 1)
    assert all(len(set(ring[t])) == 2 for t in tri)  # every triangle spans two neighbouring rings
    got = rasterize_triangles(uv, f, tri, (200, 200))
    yy, xx = np.mgrid[0:200, 0:200]
    known = np.isfinite(got)
    np.testing.assert_allclose(got[known], (0.3 + 0.002 * xx - 0.004 * yy)[known], atol=1e-5)
    # the band between the lowest and highest ring is covered, nothing outside it
    assert known[100, :].all() and not known[160:].any() and not known[:60].any()


def test_beyond_range_cut():
    lab = np.full((6, 4), np.nan, np.float32)
    lab[2, 1] = 0.2
    lab[3, :] = [0.5, 0.9995, 0.3, 0.1]
    lab[5, :] = 1.0
    out = beyond_range_cut(lab)
    assert np.isnan(out[:3]).all() and out[3, 1] == pytest.approx(0.9995)
    assert np.isnan(lab[2, 1]) == False  # noqa: E712 - the input is not modified
    none = beyond_range_cut(np.full((3, 3), 0.5, np.float32))
    assert np.isnan(none).all()  # no sure road in the image: all unknown


def test_pixel_label_ignores_points_behind_the_camera_and_unknown_values():
    uv = np.array([[10.0, 10], [50, 10], [10, 50], [50, 50], [np.nan, np.nan], [30, 30]])
    vals = np.array([1.0, 1.0, 1.0, 1.0, 0.0, np.nan])
    out = pixel_label(uv, vals, (60, 60), method="delaunay")
    assert np.nanmin(out) == pytest.approx(1.0) and np.isfinite(out[10:51, 10:51]).all()
    assert np.isnan(out[:10]).all() and np.isnan(out[:, 51:]).all()
    with pytest.raises(ValueError, match="values"):
        pixel_label(uv, vals[:3], (60, 60))
    with pytest.raises(ValueError, match="ring"):
        pixel_label(uv, vals, (60, 60))
    with pytest.raises(ValueError, match="method"):
        pixel_label(uv, vals, (60, 60), ring=np.zeros(6), method="nearest")
    with pytest.raises(ValueError, match="uv"):
        pixel_label(uv[:, :1], vals, (60, 60))


# ------------------------------------------------------------------------------ robustness
def test_empty_trajectory_means_unknown_everywhere():
    calib = scans.calibration(gnss2lidar=scans.shifted_gnss(300.0))
    frame = scans.make_frame(scans.cast(boxes=scans.banks()), scans.straight_poses(), calib)
    traj = fit_trajectory(frame, CFG)
    assert traj.empty
    lab = lidar_labels(frame, traj, CFG)
    assert np.isnan(lab.pixel).all() and lab.pixel.shape == (frame.height, frame.width)
    assert np.isnan(lab.lidar).all() and np.isnan(lab.height).all() and np.isnan(lab.gradient).all()
    assert lab.eps.shape == (0,)


def test_nan_points_have_unknown_labels_and_are_counted():
    rings = scans.cast(boxes=scans.banks())
    rings[4] = rings[4].copy()
    rings[4][::5] = np.nan
    rings[7] = rings[7].copy()
    rings[7][::9, 1] = np.inf
    frame = scans.make_frame(rings)
    traj = fit_trajectory(frame, CFG)
    lab = lidar_labels(frame, traj, CFG)
    bad = ~np.isfinite(frame.scan.points).all(axis=1)
    assert lab.n_nonfinite == bad.sum() > 0
    assert np.isnan(lab.lidar[bad]).all()
    assert np.isfinite(lab.lidar[traj.fov & np.isin(frame.scan.ring, traj.ring)]).all()
    assert np.isfinite(lab.pixel).sum() > 10000


def test_full_circle_fov_labels_points_behind_but_never_projects_them():
    frame = scans.road_frame()
    cfg = CFG.replace(lidar_fov=360.0)
    traj = fit_trajectory(frame, cfg)
    lab = lidar_labels(frame, traj, cfg)
    behind = frame.scan.points[:, 0] < 0
    assert np.isfinite(lab.lidar[behind]).any()  # labelled per point ...
    assert np.isnan(traj.uv[behind]).all()  # ... never projected
    ref = lidar_labels(frame, fit_trajectory(frame, CFG), CFG)
    both = np.isfinite(lab.pixel) & np.isfinite(ref.pixel)
    assert both.sum() > 0.9 * np.isfinite(ref.pixel).sum()


def test_fewer_rings_than_expected_and_a_mismatched_trajectory(road):
    rings = scans.cast(scans.VLP32_GROUND[:6], boxes=scans.banks())
    frame = scans.make_frame(rings, n_rings=32)
    traj = fit_trajectory(frame, CFG)
    lab = lidar_labels(frame, traj, CFG)
    assert len(traj) == 6 and np.isfinite(lab.pixel).any()
    _, other_traj, _ = road
    with pytest.raises(ValueError, match="traj"):
        lidar_labels(frame, other_traj, CFG)


def test_downward_tolerance_makes_points_below_the_road_lose_height_label():
    from roadtrace.labeler.lidar import height_label

    z = np.array([0.0, 0.05, -0.1, -0.4, -0.6])
    rng = np.full(5, 10.0)
    up_only = height_label(z, rng, 0.0, 10.0, 0.1, 5.0)
    np.testing.assert_allclose(up_only[[2, 3, 4]], 1.0)  # the method: lower is road
    down = height_label(z, rng, 0.0, 10.0, 0.1, 5.0, downward_tolerance=0.15)
    np.testing.assert_allclose(down[:3], up_only[:3])  # within the tolerance: unchanged
    np.testing.assert_allclose(down[3:], np.exp(-np.array([0.25, 0.45]) ** 2 / 0.01))
    from roadtrace.labeler.config import ConfigError, LabelerConfig
    with pytest.raises(ConfigError, match="height_downward_tolerance"):
        LabelerConfig(height_downward_tolerance=-1.0)
