"""The synthetic winter world (roadtrace.datasets.synthetic): determinism, geometry, ground truth, poses, I/O."""
from __future__ import annotations

import numpy as np
import pytest

from roadtrace.labeler.geometry import (apply_planar, enu_to_gnss_vehicle, latlon_to_utm, project_points,
                              transform_points)
from roadtrace.datasets.synthetic import GNSS_RATE, LidarModel, SceneConfig, Synthesizer
from roadtrace.datasets.synthetic import objects as ob
from roadtrace.datasets.synthetic.world import BANK, DRIVEWAY, HOUSE, ROAD, SIDEWALK, SKY, VEHICLE, SDGrid, World

W, H = 612, 200  # half the paper's 1224 x 400: same field of view, a quarter of the rays
FAST_LIDAR = LidarModel(azimuth_step=1.0)


@pytest.fixture(scope="module")
def country():
    syn = Synthesizer("countryside", frames=3, seed=11, width=W, height=H,
                      config=SceneConfig.for_scene("countryside", two_lane=False))
    return syn, [syn.render(i) for i in (0, 2)]


@pytest.fixture(scope="module")
def suburb():
    cfg = SceneConfig.for_scene("suburb", two_lane=True, lead_vehicle_prob=1.0)
    syn = Synthesizer("suburb", frames=2, seed=12, width=W, height=H, config=cfg)
    return syn, [syn.render(i) for i in (0, 1)]


def _pixels(uv, shape):
    """Integer pixels of projected points and the mask of those inside the image."""
    h, w = shape
    ok = np.isfinite(uv[:, 0]) & (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < h - 0.5)
    px = np.zeros((len(uv), 2), int)
    px[ok] = np.round(uv[ok]).astype(int)
    return px, ok


# --------------------------------------------------------------------------- determinism
def test_same_seed_gives_identical_bytes_in_any_order_and_length():
    a = Synthesizer("suburb", frames=2, seed=5, width=160, height=52, lidar=FAST_LIDAR)
    b = Synthesizer("suburb", frames=2, seed=5, width=160, height=52, lidar=FAST_LIDAR)
    fb1 = b.render(1)  # b renders frame 1 first, a renders 0 then 1
    a.render(0)
    fa1 = a.render(1)
    assert fa1.image.tobytes() == fb1.image.tobytes()
    assert np.array_equal(fa1.scan.points, fb1.scan.points)
    assert np.array_equal(fa1.scan.ring, fb1.scan.ring)
    assert np.array_equal(fa1.gt_mask, fb1.gt_mask)
    assert np.array_equal(a.poses.as_array(), b.poses.as_array())
    # a longer sequence of the same seed starts with the same frames and poses
    longer = Synthesizer("suburb", frames=9, seed=5, width=160, height=52, lidar=FAST_LIDAR)
    fl1 = longer.render(1)
    assert fl1.image.tobytes() == fa1.image.tobytes() and np.array_equal(fl1.scan.points, fa1.scan.points)
    assert np.array_equal(longer.poses.as_array()[: len(a.poses)], a.poses.as_array())
    c = Synthesizer("suburb", frames=2, seed=6, width=160, height=52, lidar=FAST_LIDAR)
    fc1 = c.render(1)
    assert fc1.image.tobytes() != fa1.image.tobytes()
    assert not np.array_equal(c.poses.as_array(), a.poses.as_array())
    assert len(fc1.scan) != len(fa1.scan) or not np.array_equal(fc1.scan.points, fa1.scan.points)


# --------------------------------------------------------------------------- ground truth
@pytest.mark.parametrize("which", ["country", "suburb"])
def test_lidar_returns_agree_with_ground_truth(which, request):
    syn, frames = request.getfixturevalue(which)
    for f in frames:
        uv, _ = project_points(f.scan.points, syn.calib.K, syn.calib.extrinsics)
        px, ok = _pixels(uv, f.gt_mask.shape)
        # seen by the camera too: not hidden behind something nearer (the camera sits lower)
        dist = np.linalg.norm(transform_points(syn.calib.extrinsics, f.scan.points), axis=1)
        ok &= dist < f.view.depth[px[:, 1], px[:, 0]] * 1.03 + 0.3
        on_road = f.gt_mask[px[:, 1], px[:, 0]] & ok
        road = ok & (f.lidar.cls == ROAD)
        assert road.sum() > 150
        assert on_road[road].mean() >= 0.97
        for c in (BANK, SIDEWALK, HOUSE):
            m = ok & (f.lidar.cls == c)
            if m.sum() > 20:
                assert on_road[m].mean() < 0.1, c
        # the pixels' own class map says the same as the returns' classes (both sensors, one world)
        m = ok & (f.lidar.cls == BANK)
        assert (f.view.cls[px[m, 1], px[m, 0]] == BANK).mean() > 0.9


@pytest.mark.parametrize("which", ["country", "suburb"])
def test_wheels_and_driven_path_lie_on_road_pixels(which, request):
    syn, frames = request.getfixturevalue(which)
    K, ext = syn.calib.K, syn.calib.extrinsics
    for i, f in zip((0, 2) if which == "country" else (0, 1), frames):
        # origin points of LabelerConfig: on the ground under the front axle, below the image
        origin = np.array([[2.0, 0.0, -2.1], [2.0, 1.0, -2.1], [2.0, -1.0, -2.1]])
        T = syn.sensor_pose(i)
        world_pts = transform_points(T, origin)
        s, d = syn.world.project(world_pts[:, 0], world_pts[:, 1])
        z, cls = syn.world.surface(s, d)
        assert np.all(cls == ROAD)
        assert np.all(np.abs(syn.to_lidar(i, np.column_stack([world_pts[:, :2], z]))[:, 2] + 2.1) < 0.05)
        uv, _ = project_points(origin, K, ext)
        assert np.all(uv[:, 1] > f.gt_mask.shape[0])  # below the image, as in the paper's images
        # the wheels' ground points moved forward into view (the nearest visible ground)
        ahead = (origin[1:, None, :] + np.array([1.0, 0.0, 0.0]) * np.arange(2.5, 7.0, 0.25)[:, None]).reshape(-1, 3)
        uva, _ = project_points(ahead, K, ext)
        px, ok = _pixels(uva, f.gt_mask.shape)
        assert ok.sum() >= 10
        assert f.gt_mask[px[ok, 1], px[ok, 0]].all()
        # the true path of the vehicle's centre line and its wheel tracks, 5-30 m ahead
        path = syn.path_ahead(i, 40.0)
        path = path[(path[:, 0] > 5.0) & (path[:, 0] < 30.0)]
        assert len(path) > 10
        for off in (0.0, 0.9, -0.9):
            p = path + np.array([0.0, off, 0.0])
            uvp, _ = project_points(p, K, ext)
            px, ok = _pixels(uvp, f.gt_mask.shape)
            assert ok.mean() > 0.8
            hit_road = f.gt_mask[px[ok, 1], px[ok, 0]].mean()
            blocked = (f.view.cls[px[ok, 1], px[ok, 0]] == VEHICLE).mean()  # a lead vehicle
            assert hit_road + blocked > 0.97


def test_lead_vehicle_occludes_the_ego_lane(suburb):
    syn, frames = suburb
    for f in frames:
        veh = f.lidar.cls == VEHICLE
        p = f.scan.points[veh]
        ahead = p[(p[:, 0] > 8) & (p[:, 0] < 50) & (np.abs(p[:, 1]) < 1.5)]
        assert len(ahead) > 30, "a vehicle ahead in the ego lane"
        assert ahead[:, 2].min() > -2.2 and ahead[:, 2].max() > -1.0  # on the road, over 1 m tall
        vpix = f.view.cls == VEHICLE
        assert vpix.sum() > 50 and not (vpix & f.gt_mask).any()


def test_two_lane_road_is_road_on_both_sides_of_the_centre_line(suburb):
    syn, frames = suburb
    w = syn.world
    k = int(syn.drive.frame_ids[0])
    s = syn.drive.s[k] + np.arange(8.0, 30.0, 2.0)
    ego_lane = np.interp(s, w.st, w.lane_center_r)
    assert np.all(ego_lane < -1.2)  # right-hand traffic, right lane
    for d in (ego_lane, -ego_lane):  # the driven lane and the oncoming lane
        z, cls = w.surface(s, d)
        assert np.all(cls == ROAD)
        pts = np.column_stack([w.sd_to_xy(s, d), z])
        uv, _ = project_points(syn.to_lidar(0, pts), syn.calib.K, syn.calib.extrinsics)
        px, ok = _pixels(uv, frames[0].gt_mask.shape)
        assert ok.all()
        seen = frames[0].view.cls[px[:, 1], px[:, 0]]
        assert (frames[0].gt_mask[px[:, 1], px[:, 0]] | (seen == VEHICLE)).mean() > 0.95
    # lidar road returns on both sides of the centreline
    f = frames[0]
    road = f.lidar.cls == ROAD
    wp = f.lidar.world_points[road]
    _, d = w.project(wp[:, 0], wp[:, 1])
    assert (d > 0.5).sum() > 100 and (d < -0.5).sum() > 100


# --------------------------------------------------------------------------- world model
def _bank_stats(w, s):
    """Bank crest heights over the road edge and |albedo(bank) - albedo(road)| along s."""
    heights, sims = [], []
    for side in (0, 1):
        cs = w.cross_section(s, side)
        sign = 1.0 if side == 0 else -1.0
        x = np.linspace(0.0, 1.0, 40)
        e = cs["bank_start"][:, None] + cs["bank_width"][:, None] * x[None]
        d = sign * (cs["edge"][:, None] + e)
        z, cls = w.surface(np.repeat(s, 40), d.ravel())
        z_edge, _ = w.surface(s, sign * (cs["edge"] - 0.01))
        plain = cs["driveway"] < 0.01  # field entrances cut the banks
        crest = (z.reshape(-1, 40).max(1) - z_edge)[plain]
        heights.append(crest)
        assert (cls.reshape(-1, 40)[plain, 1:-1] == BANK).mean() > 0.95
        # colour of the bank slope vs the untracked road next to it
        sb, db = s, sign * (cs["edge"] + cs["bank_start"] + 0.3 * cs["bank_width"])
        sr, dr = s, np.interp(s, w.st, w.lane_center_r)  # between the wheel tracks
        zb, cb = w.surface(sb, db)
        zr, cr = w.surface(sr, dr)
        ab = w.albedo(sb, db, cb, *w.sd_to_xy(sb, db).T, 0.05).mean(1)
        ar = w.albedo(sr, dr, cr, *w.sd_to_xy(sr, dr).T, 0.05).mean(1)
        sims.append(np.abs(ab - ar)[plain])
    return np.concatenate(heights), np.concatenate(sims)


def test_banks_heights_and_the_cues_ambiguity():
    s = np.arange(20.0, 1480.0, 2.0)
    snowy = World(SceneConfig.for_scene("countryside", surface="snowy"), 1500.0, seed=3)
    slushy = World(SceneConfig.for_scene("countryside", surface="slushy"), 1500.0, seed=3)
    h, sim = _bank_stats(snowy, s)
    h2, sim2 = _bank_stats(slushy, s)
    for hh in (h, h2):
        assert hh.min() > 0.12 and hh.max() < 1.45  # 0.2-1.2 m banks, plus lumps
        assert (hh < 0.4).mean() > 0.15 and (hh > 0.6).mean() > 0.15  # indistinct and distinct
    # colour alone does not separate road from bank everywhere, nor height alone:
    assert ((sim < 0.06) & (h < 0.4)).mean() > 0.1  # low banks the colour of a snowy road: neither
    assert ((sim > 0.1) & (h > 0.6)).mean() > 0.1  # high white banks: both cues see them
    assert ((sim2 > 0.15) & (h2 < 0.4)).mean() > 0.1  # low banks by a slushy road: the camera's


def test_suburb_sidewalks_are_raised_and_driveways_meet_the_road_at_its_level():
    w = World(SceneConfig.for_scene("suburb"), 1200.0, seed=4)
    s = np.arange(10.0, 1190.0, 0.5)
    found_sw = found_dr = 0
    for side in (0, 1):
        cs = w.cross_section(s, side)
        sign = 1.0 if side == 0 else -1.0
        z_edge, c_edge = w.surface(s, sign * (cs["edge"] - 0.05))
        assert np.all(c_edge == ROAD)
        sw = (cs["sidewalk_width"] > 0.5) & (cs["driveway"] < 0.01)
        d_sw = sign * (cs["edge"] + cs["sidewalk_start"] + 0.5 * cs["sidewalk_width"])
        z, cls = w.surface(s[sw], d_sw[sw])
        first = cs["sidewalk_start"][sw] < 0.01  # curb at the road edge (not behind a bank)
        assert np.all(cls == SIDEWALK)
        curb = cs["curb"][sw][first]
        assert curb.min() >= 0.05 and curb.max() <= 0.15  # a 5-15 cm curb
        rise = (z - z_edge[sw])[first]
        assert rise.min() > 0.02 and rise.max() < 0.19  # measured: curb + road roughness
        found_sw += first.sum()
        dr = cs["driveway"] > 0.99
        z, cls = w.surface(s[dr], sign * (cs["edge"][dr] + 0.3))
        assert np.isin(cls, (DRIVEWAY, SIDEWALK)).all() and (cls == DRIVEWAY).mean() > 0.3
        assert np.abs(z - z_edge[dr]).max() < 0.05  # at road level: the curb drops
        found_dr += dr.sum()
    assert found_sw > 100 and found_dr > 100


def test_project_inverts_sd_to_xy_and_the_grid_agrees():
    w = World(SceneConfig.for_scene("countryside"), 600.0, seed=1)
    rng = np.random.default_rng(0)
    s = rng.uniform(50, 550, 2000)
    d = rng.uniform(-40, 40, 2000)
    xy = w.sd_to_xy(s, d)
    s2, d2 = w.project(xy[:, 0], xy[:, 1])
    assert np.abs(s2 - s).max() < 0.01 and np.abs(d2 - d).max() < 0.01
    g = SDGrid.covering(w, xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max())
    s3, d3 = g(xy[:, 0], xy[:, 1])
    assert np.abs(s3 - s).max() < 0.02 and np.abs(d3 - d).max() < 0.02


def test_scene_config_rejects_bad_values_by_name():
    with pytest.raises(ValueError, match="scene"):
        SceneConfig.for_scene("desert")
    with pytest.raises(ValueError, match="bank_height"):
        SceneConfig(bank_height=(1.0, 0.5))
    with pytest.raises(ValueError, match="lead_vehicle_prob"):
        SceneConfig(lead_vehicle_prob=1.5)
    with pytest.raises(ValueError, match="nonsense"):
        SceneConfig.for_scene("suburb", nonsense=1)
    with pytest.raises(ValueError, match="frames"):
        Synthesizer(frames=0)
    with pytest.raises(ValueError, match="elevations"):
        LidarModel(elevations=(1.0, 0.0))


# --------------------------------------------------------------------------- sensors
def test_lidar_is_a_vlp32c_on_a_2_1_m_roof(country):
    syn, frames = country
    f = frames[0]
    pts, ring = f.scan.points, f.scan.ring
    assert f.scan.n_rings == 32
    el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    mean_el = np.array([el[ring == r].mean() for r in range(32) if (ring == r).sum() > 50])
    assert np.all(np.diff(mean_el) > 0)  # ring 0 is the lowest beam, then upwards
    assert mean_el[0] < -24 and mean_el[-1] > 10
    assert np.bincount(ring, minlength=32).max() <= 1800
    az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    assert az.min() < -170 and az.max() > 170  # the full circle; the labeler cuts its fov
    near = (ring == 0) & (f.lidar.cls == ROAD) & (np.abs(pts[:, 1]) < 1.0) & (pts[:, 0] > 0)
    assert abs(np.median(pts[near, 0]) - 2.1 / np.tan(np.radians(25))) < 0.3
    assert abs(np.median(pts[near, 2]) + 2.1) < 0.04
    # the returns are the true hits plus range noise (cm), nothing systematic beyond it
    true = syn.to_lidar(0, f.lidar.world_points)
    road = f.lidar.cls == ROAD
    err = np.linalg.norm(pts[road] - true[road], axis=1)
    assert 0.003 < np.median(err) < 0.04 and np.percentile(err, 99) < 0.1
    # dropouts: fewer returns than rays, none beyond the maximum range
    assert len(pts) < 32 * 1800 and np.linalg.norm(pts, axis=1).max() < 170


def test_returns_fade_with_range_darkness_and_grazing_and_vibration_ripples_rings():
    from roadtrace.datasets.synthetic.lidar import return_probability

    t = np.array([10.0, 60.0, 150.0, np.inf])
    p = return_probability(t, np.full(4, 0.8), np.full(4, 0.5), 160.0, 0.02)
    assert p[0] > 0.95 and p[0] > p[1] > p[2] and p[3] == 0
    dark = return_probability(np.full(2, 60.0), np.array([0.8, 0.1]), np.array([0.05, 0.05]), 160.0, 0.0)
    graze = return_probability(np.full(2, 60.0), np.array([0.8, 0.8]), np.array([0.5, 0.02]), 160.0, 0.0)
    assert dark[1] < dark[0] and graze[1] < graze[0]
    # a shaking sensor: rays go where it points, points are reported along the nominal beams,
    # so reported heights wander from the true hits by range x shake (cm at 20 m)
    wander = []
    for prob in (0.0, 1.0):
        cfg = SceneConfig.for_scene("countryside", vibration_prob=prob, lead_vehicle_prob=0.0)
        syn = Synthesizer("countryside", frames=1, seed=8, width=160, height=52, config=cfg, lidar=FAST_LIDAR)
        f = syn.render(0)
        m = f.lidar.cls == ROAD
        true = syn.to_lidar(0, f.lidar.world_points[m])
        wander.append(np.median(np.abs(f.scan.points[m, 2] - true[:, 2])))
    assert wander[0] < 0.004 and wander[1] > 3 * wander[0]


def test_terrain_hits_lie_on_the_surface(country):
    syn, frames = country
    f = frames[0]
    for c, p99, worst in ((ROAD, 0.001, 0.003), (BANK, 0.01, 0.15)):  # banks have steep faces
        wp = f.lidar.world_points[f.lidar.cls == c]
        s, d = syn.world.project(wp[:, 0], wp[:, 1])
        err = np.abs(wp[:, 2] - syn.world.height(s, d))
        assert len(err) > 500 and np.percentile(err, 99) < p99 and err.max() < worst


def test_camera_calibration_is_realistic(country):
    syn, frames = country
    K, T = syn.calib.K, syn.calib.extrinsics
    assert frames[0].image.shape == (H, W, 3)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    centre = -T[:3, :3].T @ T[:3, 3]  # camera centre in the lidar frame
    assert np.allclose(centre, [0.5, 0.0, -0.3])
    axis = T[2, :3]  # optical axis in the lidar frame: forward, slightly down
    assert axis[0] > 0.99 and -0.06 < axis[2] < 0
    # the horizon (a far point straight ahead at lidar height) sits in the top half
    uv, _ = project_points(np.array([[1000.0, 0.0, 0.0]]), K, T)
    assert 0.2 * H < uv[0, 1] < 0.45 * H
    # sky above, ground below
    img = frames[0].image.astype(float)
    top = frames[0].view.cls[: H // 3]
    assert (top == SKY).mean() > 0.05 and not frames[0].gt_mask[: H // 4].any()
    assert frames[0].gt_mask[-20:].mean() > 0.3
    assert img.std() > 10


# --------------------------------------------------------------------------- poses
def test_pose_stream_rate_extent_noise_and_step1_geometry(country):
    syn, frames = country
    P = syn.poses
    assert GNSS_RATE >= 10
    assert np.abs(np.diff(syn.drive.t) - 1.0 / GNSS_RATE).max() < 1e-9
    assert abs(P.lat.mean() - 60.18) < 0.1 and abs(P.lon.mean() - 24.83) < 0.1
    E, N = latlon_to_utm(P.lat, P.lon)
    step = np.hypot(np.diff(E), np.diff(N))
    assert step.max() < 20.0 / GNSS_RATE  # < 20 m/s
    last = int(syn.drive.frame_ids[-1])
    assert step[last:].sum() >= 100.0
    # noise: a few cm of position, a few tenths of a degree of heading, smooth
    true_en = syn.drive.antenna[:, :2] + np.array(syn.drive.origin_en)
    pos_err = np.hypot(E - true_en[:, 0], N - true_en[:, 1])
    assert 0.005 < np.median(pos_err) < 0.1 and pos_err.max() < 0.2
    yaw = np.arctan2(syn.drive.R_wl[:, 1, 0], syn.drive.R_wl[:, 0, 0])
    az_err = (P.azimuth - (90.0 - np.degrees(yaw)) + 180.0) % 360.0 - 180.0
    assert 0.03 < az_err.std() < 0.4 and np.abs(np.diff(az_err)).max() < 0.12
    # method step 1: future poses in the lidar frame trace the driven path, near road ring points
    for i, f in zip((0, 2), frames):
        k = int(syn.drive.frame_ids[i])
        e, n = E[k:] - E[k], N[k:] - N[k]
        xp, yp = enu_to_gnss_vehicle(e, n, P.azimuth[k])
        xl, yl = apply_planar(syn.calib.gnss2lidar, xp, yp)
        seg = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xl), np.diff(yl)))])
        xl, yl = xl[seg <= 100], yl[seg <= 100]
        path = syn.path_ahead(i, 110.0)
        gap = np.hypot(xl[:, None] - path[None, :, 0], yl[:, None] - path[None, :, 1]).min(1)
        gap = gap[xl > 0.5]  # the path is taken from the lidar's ground point on
        assert gap[: int(30 * GNSS_RATE / 15)].max() < 0.3 and gap.max() < 0.8
        fov = np.abs(np.arctan2(f.scan.points[:, 1], f.scan.points[:, 0])) < np.radians(45)
        def near_path(m):
            p = f.scan.points[m]
            if not len(p):
                return np.inf
            return np.hypot(p[:, 0, None] - xl[None], p[:, 1, None] - yl[None]).min()

        for r in range(8):
            if near_path(fov & (f.scan.ring == r) & (f.lidar.cls == VEHICLE)) < 1.5:
                break  # a vehicle ahead in the lane: the trajectory stops here
            assert near_path(fov & (f.scan.ring == r) & (f.lidar.cls == ROAD)) < 1.0, r


# --------------------------------------------------------------------------- objects
def test_analytic_primitives():
    rng = np.random.default_rng(1)
    o = np.array([-6.0, -2.0, 1.2])
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = ob.box([1.0, 0.5, 0.0], 0.3, (4.0, 2.0, 1.5), VEHICLE, (1, 1, 1))
    generic = ob.Poly(VEHICLE, b.color, "plain", (), b.center, b.yaw, b.normals, b.offsets,
                      b.extent_lo, b.extent_hi, False)
    t1, n1, _, f1 = b.intersect(o, d)
    t2, n2, _, f2 = generic.intersect(o, d)
    hit = np.isfinite(t2)
    assert hit.sum() > 20 and np.array_equal(np.isfinite(t1), hit)
    assert np.allclose(t1[hit], t2[hit]) and np.array_equal(f1[hit], f2[hit])
    p = o + d[hit] * t1[hit, None]
    local = (p - b.center) @ ob.rot_z(b.yaw)
    assert np.abs(np.abs(local) - b.extent_hi).min(axis=1).max() < 1e-9  # on a face
    # a ray straight at a cylinder and at a cone from the side
    cyl = ob.Cylinder(ob.POLE, np.ones(3), "plain", (), np.array([5.0, 0.0]), 0.5, 0.0, 9.0)
    t, n, _, _ = cyl.intersect(np.array([0.0, 0.0, 1.0]), np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    assert np.isclose(t[0], 4.5) and np.allclose(n[0], [-1, 0, 0]) and np.isinf(t[1])
    cone = ob.Cone(ob.TREE, np.ones(3), "spruce", (), np.array([5.0, 0.0]), 2.0, 0.0, 8.0)
    t, _, _, _ = cone.intersect(np.array([0.0, 0.0, 4.0]), np.array([[1.0, 0.0, 0.0]]))
    assert np.isclose(t[0], 4.0)  # radius 1 m at half height


# --------------------------------------------------------------------------- writing
def test_written_sequence_loads_back_with_the_same_arrays(tmp_path):
    from roadtrace.labeler.layouts import open_sequence

    syn = Synthesizer("countryside", frames=2, seed=21, width=160, height=52, lidar=FAST_LIDAR)
    out = syn.write(tmp_path / "seq")
    seq = open_sequence(out)
    assert len(seq) == 2 and seq.frame_names == syn.frame_names
    for i in range(2):
        ref = syn.render(i)
        fr = seq[i]
        assert np.array_equal(fr.image, ref.image)
        assert np.array_equal(fr.gt_mask, ref.gt_mask)
        assert np.array_equal(fr.scan.points, ref.scan.points.astype(np.float32).astype(np.float64))
        assert np.array_equal(fr.scan.ring, ref.scan.ring) and fr.scan.n_rings == 32
        assert np.allclose(fr.poses.as_array(), syn.poses[ref.pose_id:].as_array(), atol=1e-6)
        assert np.allclose(fr.calib.K, syn.calib.K) and np.allclose(fr.calib.gnss2lidar, syn.calib.gnss2lidar)
        assert np.allclose(fr.origin.center, [2.0, 0.0, -2.1])


def test_cli_writes_a_sequence(tmp_path, capsys):
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.cli import main

    out = tmp_path / "synth"
    rc = main(["synth", str(out), "--scene", "suburb", "--frames", "1", "--seed", "3", "--width", "160",
               "--height", "52", "--weather", "sunny", "--quiet"])
    assert rc == 0
    seq = open_sequence(out)
    assert len(seq) == 1 and seq[0].image.shape == (52, 160, 3) and seq[0].gt_mask.any()
    assert main(["synth", str(tmp_path / "bad"), "--frames", "0", "--quiet"]) == 2
    assert "frames" in capsys.readouterr().err


def test_gnss_model_changes_only_the_recorded_poses_by_its_errors(tmp_path, capsys):
    """GnssModel (roadtrace synth --gnss-*): the recorded stream's errors have the asked sizes
    (east/north std, azimuth bias and std against the true antenna and heading), while the
    scene, scan, image and ground truth are those of the default stream; bad values are
    refused by name."""
    from roadtrace.cli import main
    from roadtrace.datasets.synthetic import GnssModel
    from roadtrace.labeler.layouts import open_sequence

    cfg = SceneConfig.for_scene("countryside", two_lane=False)
    base = Synthesizer("countryside", frames=30, seed=21, width=160, height=52, config=cfg,
                       lidar=FAST_LIDAR)
    assert base.gnss_model == GnssModel()  # the stream every earlier sequence was made with
    noisy = Synthesizer("countryside", frames=30, seed=21, width=160, height=52, config=cfg,
                        lidar=FAST_LIDAR, gnss=GnssModel(position_noise=0.5, heading_noise=0.6,
                                                         heading_bias=1.5))

    def errors(syn):
        E, N = latlon_to_utm(syn.poses.lat, syn.poses.lon)
        true_en = syn.drive.antenna[:, :2] + np.array(syn.drive.origin_en)
        yaw = np.arctan2(syn.drive.R_wl[:, 1, 0], syn.drive.R_wl[:, 0, 0])
        az = (syn.poses.azimuth - (90.0 - np.degrees(yaw)) + 180.0) % 360.0 - 180.0
        return E - true_en[:, 0], N - true_en[:, 1], az

    e0, n0, a0 = errors(base)
    e1, n1, a1 = errors(noisy)
    # the same random streams, scaled: the errors are the default's times 0.5 / 0.03 (up to the
    # projection round trip's constant millimetres) ...
    for a, b in ((e0, e1), (n0, n1)):
        slope, icpt = np.polyfit(a, b, 1)
        assert slope == pytest.approx(0.5 / 0.03, rel=1e-3)
        assert np.abs(b - (slope * a + icpt)).max() < 1e-3
    # ... and the azimuth's the default's times 0.6 / 0.15 plus the bias
    np.testing.assert_allclose(a1, a0 * (0.6 / 0.15) + 1.5, atol=1e-6)
    # over a 425 m drive (some 15 correlation times of the 2 s noise) the size is near the asked
    assert 0.25 < np.std(np.concatenate([e1, n1])) < 0.8
    # nothing but the poses moved
    assert np.array_equal(base.drive.lidar_pos, noisy.drive.lidar_pos)
    f0, f1 = base.render(3), noisy.render(3)
    assert np.array_equal(f0.image, f1.image) and np.array_equal(f0.gt_mask, f1.gt_mask)
    assert np.array_equal(f0.scan.points, f1.scan.points) and f0.pose_id == f1.pose_id
    for bad, match in ((dict(position_noise=-0.1), r"gnss position_noise: must lie in \[0, 5\]"),
                       (dict(heading_bias=30.0), r"gnss heading_bias: must lie in \[-10, 10\]"),
                       (dict(heading_tau=0.0), "gnss heading_tau: must be > 0 s"),
                       (dict(heading_noise=float("nan")), "gnss heading_noise: must be a finite number")):
        with pytest.raises(ValueError, match=match):
            GnssModel(**bad)
    # the CLI: the flags reach the recorded poses; a bad value is exit 2 naming it
    out = tmp_path / "biased"
    assert main(["synth", str(out), "--frames", "1", "--seed", "21", "--width", "160", "--height", "52",
                 "--gnss-heading-bias", "2.5", "--quiet"]) == 0
    ref = Synthesizer("countryside", frames=1, seed=21, width=160, height=52)
    seq = open_sequence(out)
    got = (seq[0].poses.azimuth - ref.poses.azimuth[ref.drive.frame_ids[0]:] + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(got, 2.5, atol=1e-6)
    # roadtrace info reads the bias off the recording (the azimuth against the course over
    # ground) and says what to set; with it set, the residual is gone and so is the hint
    from roadtrace.labeler.layouts.cli import report
    from roadtrace.labeler.trajectory import heading_offsets

    h = report(seq, 0)["heading"]
    assert h["iqr_deg"] < 1.0
    # the same noise streams without the bias read their own noise's mean (+0.36 here), the
    # recording with it 2.5 more; without any noise the estimate is within 0.2 of 0
    k = int(ref.drive.frame_ids[0])
    base_med = float(np.median(heading_offsets(ref.poses.lat[k:], ref.poses.lon[k:], ref.poses.azimuth[k:])))
    assert h["median_deg"] == pytest.approx(base_med + 2.5, abs=2e-3) and abs(base_med) < 0.5
    clean = Synthesizer("countryside", frames=1, seed=21, width=160, height=52,
                        gnss=GnssModel(position_noise=0.0, heading_noise=0.0)).poses
    assert np.abs(heading_offsets(clean.lat[k:], clean.lon[k:], clean.azimuth[k:])).max() < 0.25
    capsys.readouterr()
    assert main(["info", str(out), "--frames", "0"]) == 0
    said = capsys.readouterr().out
    assert f"set gnss_heading_offset: {h['median_deg']:.2f}" in said
    params = tmp_path / "p.yaml"
    params.write_text(f"gnss_heading_offset: {h['median_deg']}\n")
    assert main(["info", str(out), "--frames", "0", "--params", str(params)]) == 0
    said = capsys.readouterr().out
    assert f"gnss_heading_offset is {h['median_deg']:g}" in said and "hint" not in said
    assert main(["synth", str(tmp_path / "bad"), "--frames", "1", "--gnss-position-noise", "-1",
                 "--quiet"]) == 2
    assert "gnss position_noise" in capsys.readouterr().err


def test_calibration_error_changes_only_the_recorded_extrinsics(tmp_path, capsys):
    """Synthesizer(calibration_error=(yaw, pitch, roll)) / roadtrace synth --calib-error: the
    images, scans and ground truth are the true camera's, the recorded extrinsics are turned
    by the error (a 1-degree yaw moves projected points f tan(1 deg) sideways, not up)."""
    from roadtrace.cli import main
    from roadtrace.labeler.layouts import open_sequence

    cfg = SceneConfig.for_scene("countryside", two_lane=False)
    kw = dict(frames=1, seed=23, width=320, height=104, config=cfg, lidar=FAST_LIDAR)
    base = Synthesizer("countryside", **kw)
    off = Synthesizer("countryside", calibration_error=(1.0, 0.0, 0.0), **kw)
    f0, f1 = base.render(0), off.render(0)
    assert np.array_equal(f0.image, f1.image) and np.array_equal(f0.gt_mask, f1.gt_mask)
    assert np.array_equal(f0.scan.points, f1.scan.points)
    R0, R1 = base.calib.extrinsics[:3, :3], off.calib.extrinsics[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(R1 @ R0.T) - 1) / 2, -1, 1)))
    assert angle == pytest.approx(1.0, abs=1e-6)
    # the camera centre stays: only the rotation is off
    np.testing.assert_allclose(np.linalg.inv(off.calib.extrinsics)[:3, 3],
                               np.linalg.inv(base.calib.extrinsics)[:3, 3], atol=1e-9)
    ahead = f0.scan.points[(f0.scan.points[:, 0] > 10) & (np.abs(f0.scan.points[:, 1]) < 5)]
    uv0, _ = project_points(ahead, base.calib.K, base.calib.extrinsics)
    uv1, _ = project_points(ahead, off.calib.K, off.calib.extrinsics)
    du, dv = np.nanmedian(uv1 - uv0, axis=0)
    f = base.calib.K[0, 0]
    assert abs(du) == pytest.approx(f * np.tan(np.radians(1.0)), rel=0.05) and abs(dv) < 0.1 * abs(du)
    for bad in ((6.0, 0.0, 0.0), (0.0, float("nan"), 0.0), (1.0, 2.0)):
        with pytest.raises(ValueError, match="calibration_error"):
            Synthesizer("countryside", calibration_error=bad, **kw)
    # the CLI writes the turned extrinsics; a malformed value is exit 2 naming it
    out = tmp_path / "off"
    assert main(["synth", str(out), "--frames", "1", "--seed", "23", "--width", "320", "--height", "104",
                 "--calib-error", "0,1,0", "--quiet"]) == 0
    rec = open_sequence(out)[0].calib.extrinsics
    ref = Synthesizer("countryside", frames=1, seed=23, width=320, height=104, calibration_error=(0, 1, 0))
    np.testing.assert_allclose(rec, ref.calib.extrinsics, atol=1e-9)
    assert not np.allclose(rec, base.calib.extrinsics)
    assert main(["synth", str(tmp_path / "bad"), "--frames", "1", "--calib-error", "1,x,0", "--quiet"]) == 2
    assert "calibration_error" in capsys.readouterr().err


def test_gnss_latency_reports_the_truth_of_an_earlier_time():
    """GnssModel(latency=L): sample k of the recorded stream holds the antenna position and
    heading of time t_k - L (without noise: exactly, up to the projection round trip)."""
    from roadtrace.datasets.synthetic import GnssModel

    cfg = SceneConfig.for_scene("countryside", two_lane=False)
    kw = dict(frames=2, seed=24, width=160, height=52, config=cfg, lidar=FAST_LIDAR)
    quiet = dict(position_noise=0.0, heading_noise=0.0)
    now = Synthesizer("countryside", gnss=GnssModel(**quiet), **kw)
    late = Synthesizer("countryside", gnss=GnssModel(latency=0.2, **quiet), **kw)
    d = now.drive
    assert np.array_equal(d.antenna, late.drive.antenna) and np.array_equal(d.frame_ids, late.drive.frame_ids)
    E, N = latlon_to_utm(late.poses.lat, late.poses.lon)
    k = np.arange(10, len(d.t))  # samples whose t - 0.2 s lies inside the drive
    want_e = np.interp(d.t[k] - 0.2, d.t, d.antenna[:, 0]) + d.origin_en[0]
    want_n = np.interp(d.t[k] - 0.2, d.t, d.antenna[:, 1]) + d.origin_en[1]
    np.testing.assert_allclose(E[k], want_e, atol=0.01)
    np.testing.assert_allclose(N[k], want_n, atol=0.01)
    # 0.2 s at the drive's speed is metres along the road, not centimetres
    E0, N0 = latlon_to_utm(now.poses.lat, now.poses.lon)
    assert np.median(np.hypot(E[k] - E0[k], N[k] - N0[k])) > 1.5
    with pytest.raises(ValueError, match=r"gnss latency: must lie in \[-1, 1\] s"):
        GnssModel(latency=2.0)
