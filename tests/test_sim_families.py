"""Scene families of the synthetic world (docs/sim.md "Scene families"): each family's ground
truth and geometry, and the sensors as parameters."""
from __future__ import annotations

import numpy as np
import pytest

from roadtrace.datasets.synthetic import LidarModel, Synthesizer
from roadtrace.datasets.synthetic.lidar import HDL64E_ELEVATIONS, LIDARS, OS128_ELEVATIONS
from roadtrace.datasets.synthetic.world import (
    BANK, DITCH, DRIVEWAY, FAMILIES, LOT_ALBEDO, LOT_MATERIALS, ROAD, SIDEWALK, SKY, World, family_config,
)

S = np.arange(20.0, 1180.0, 1.0)


def _world(family, seed=3, length=1200.0):
    return World(family_config(family), length, seed)


def _edge_heights(w, side, off=0.3):
    """Road height just inside the edge, ground height ``off`` beyond it, and its class."""
    cs = w.cross_section(S, side)
    sign = 1.0 if side == 0 else -1.0
    z_in, c_in = w.surface(S, sign * (cs["edge"] - 0.05))
    z_out, c_out = w.surface(S, sign * (cs["edge"] + off))
    return cs, z_in, c_in, z_out, c_out


@pytest.mark.parametrize("family,lo,hi", [("flat-shoulder", -0.02, 0.08), ("low-shoulder", -0.08, 0.02)])
def test_flat_and_lower_shoulders_have_a_step_of_at_most_5_cm(family, lo, hi):
    w = _world(family)
    ditch_near = 0
    for side in (0, 1):
        cs, z_in, c_in, z_out, c_out = _edge_heights(w, side)
        free = cs["driveway"] < 0.01
        assert np.all(c_in == ROAD) and np.all(c_out[free] != ROAD)
        step = (z_out - z_in)[free]  # 0-5 cm, plus road roughness and loose snow (a few mm)
        assert step.min() > lo and step.max() < hi
        if family == "low-shoulder":
            assert np.median(step) < 0.0  # lower than the road beside it
        # a ditch right at the edge: within 2 m of the carriageway
        assert np.all(cs["far_start"][free] - cs["bank_start"][free] < 5.0)
        sign = 1.0 if side == 0 else -1.0
        _, c2 = w.surface(S, sign * (cs["edge"] + cs["bank_width"] + 0.5))
        ditch_near += int((c2[free] == DITCH).sum())
    assert ditch_near > 500
    # the ordinary countryside keeps its banks: the shoulder family is a different world
    cs, z_in, _, z_out, _ = _edge_heights(_world("countryside"), 1, off=1.5)
    assert np.percentile(z_out - z_in, 90) > 0.3


def test_flat_shoulder_fields_lie_level_with_or_below_the_road():
    w = _world("flat-shoulder", seed=5)
    for side in (0, 1):
        cs = w.cross_section(S, side)
        sign = 1.0 if side == 0 else -1.0
        z_in, _ = w.surface(S, sign * (cs["edge"] - 0.05))
        z_far, _ = w.surface(S, sign * (cs["edge"] + cs["far_start"] + 3.0))
        assert np.percentile(z_far - z_in, 95) < 0.12


S_LONG = np.arange(20.0, 2980.0, 1.0)


def test_flush_lots_are_driveway_not_road_level_with_it_and_of_other_materials():
    w = _world("flush-yards", seed=4, length=3000.0)
    mats, n = set(), 0
    for side in (0, 1):
        cs = w.cross_section(S_LONG, side)
        sign = 1.0 if side == 0 else -1.0
        lot = (cs["flush"] > 0.5) & (cs["driveway"] > 0.99)
        z_in, _ = w.surface(S_LONG[lot], sign * (cs["edge"][lot] - 0.05))
        for off in (0.5, 3.0, 5.5):
            d = sign * (cs["edge"][lot] + off)
            z, cls = w.surface(S_LONG[lot], d)
            # ground truth: not road (a sidewalk may cross the lot, flush too)
            assert np.isin(cls, (DRIVEWAY, SIDEWALK)).all() and (cls == DRIVEWAY).mean() > 0.6
            assert np.abs(z - z_in).max() < 0.05  # flush: no curb, bank, ditch or rise
            dr = cls == DRIVEWAY
            alb = w.albedo(S_LONG[lot][dr], d[dr], cls[dr], S_LONG[lot][dr], d[dr], 0.01)
            want = LOT_ALBEDO[cs["material"][lot][dr].astype(int)]
            assert np.median(alb.mean(1) / want.mean(1)) == pytest.approx(1.0, abs=0.15)  # its material
        mats |= set(cs["material"][lot].astype(int).tolist())
        n += int(lot.sum())
    assert n > 100 and len(mats) >= 3 and 0 not in mats and max(mats) < len(LOT_MATERIALS)
    # the suburb's ordinary driveways are unchanged (no flush lots)
    assert np.all(World(family_config("suburb"), 600.0, 4).cross_section(S[:500], 0)["flush"] == 0)


def test_divided_road_two_carriageways_with_a_snowbank_between():
    w = _world("divided", seed=6)
    assert w.two_lane and w.divided
    z_r, c_r = w.surface(S, np.interp(S, w.st, w.lane_center_r))
    z_l, c_l = w.surface(S, np.interp(S, w.st, w.lane_center_l))
    z_m, c_m = w.surface(S, np.zeros_like(S))
    assert np.all(c_r == ROAD) and np.all(c_l == ROAD)  # the other carriageway counts as road
    assert np.all(c_m == BANK)  # the median does not
    assert (z_m - np.maximum(z_r, z_l)).min() > 0.15
    assert np.all(np.interp(S, w.st, w.lane_center_l) - np.interp(S, w.st, w.lane_center_r) > 4.5)
    # rendered: the ego carriageway is ground truth, the median is not
    syn = Synthesizer(frames=1, seed=6, width=306, height=100, config=family_config("divided"),
                      lidar=LidarModel(azimuth_step=2.0))
    f = syn.render(0)
    assert np.array_equal(f.gt_mask, f.view.cls == ROAD)
    assert f.gt_mask[-1, 102:204].mean() > 0.9
    # somewhere a row reads road (the other carriageway), then the median bank, then road
    seen = 0
    for row in f.view.cls:
        road = np.nonzero(row == ROAD)[0]
        if len(road) and ((row[road.min():road.max()] == BANK).any()):
            seen += 1
    assert seen > 3


def test_bare_road_is_asphalt_dark():
    bare, snowy = _world("bare-road", seed=2), World(family_config("suburb", surface="snowy"), 1200.0, 2)
    d = np.interp(S, bare.st, bare.lane_center_r)
    a_bare = bare.albedo(S, d + 0.5, np.full(len(S), ROAD), S, d, 0.01)
    a_snow = snowy.albedo(S, d + 0.5, np.full(len(S), ROAD), S, d, 0.01)
    assert a_bare.mean() < 0.2 < a_snow.mean()


def test_curves_and_crests_are_tighter_and_steeper():
    base, cc = _world("countryside", seed=8), _world("curves-crests", seed=8)
    assert np.abs(cc.kappa).max() > 1.8 * np.abs(base.kappa).max()
    grade = lambda w: np.abs(np.diff(w.mid[0]) / w.DT)  # noqa: E731
    assert grade(cc).max() > 2.0 * grade(base).max()


def test_family_configs_apply_their_overrides_and_reject_unknown_names():
    for fam in FAMILIES:
        cfg = family_config(fam)
        assert cfg.scene in ("countryside", "suburb")
        scene, over = FAMILIES[fam]
        assert cfg.scene == scene and all(getattr(cfg, k) == v for k, v in over.items()), fam
    with pytest.raises(ValueError, match="family"):
        family_config("desert")
    with pytest.raises(ValueError, match="shoulder"):
        family_config("countryside", shoulder="cliff")


def test_lidar_layouts_and_camera_field_of_view_are_parameters(tmp_path, capsys):
    assert {k: len(v) for k, v in LIDARS.items()} == {"vlp16": 16, "vlp32c": 32, "hdl64e": 64, "os128": 128}
    for el in LIDARS.values():
        assert np.all(np.diff(el) > 0)
    assert HDL64E_ELEVATIONS[0] == pytest.approx(-24.8, abs=0.05) and HDL64E_ELEVATIONS[-1] == 2.0
    assert OS128_ELEVATIONS[0] == -22.5
    from roadtrace.cli import main
    from roadtrace.labeler.layouts import open_sequence

    out = tmp_path / "v16"
    assert main(["synth", str(out), "--family", "flat-shoulder", "--frames", "1", "--seed", "2",
                 "--width", "200", "--height", "61", "--lidar", "vlp16", "--fov", "60", "--quiet"]) == 0
    seq = open_sequence(out)
    fr = seq[0]
    assert fr.image.shape == (61, 200, 3) and fr.scan.ring.max() == 15
    # 60 degrees across: f = (W / 2) / tan(30 deg)
    assert fr.calib.K[0, 0] == pytest.approx(100.0 / np.tan(np.radians(30.0)), rel=1e-6)
    assert seq.name == "flat-shoulder-2"
    capsys.readouterr()
    assert main(["synth", str(tmp_path / "bad"), "--fov", "10", "--frames", "1", "--quiet"]) == 2
    assert "fov: must lie in [30, 120] degrees, got 10" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_lidar_mounting_height_is_a_parameter_the_sequence_records(tmp_path):
    """KITTI's HDL-64E sits 1.73 m up: the ground near the car reads 1.73 m below the sensor,
    the sequence records matching wheel points, and the labeler reading it follows them (with
    the 2.1 m defaults the trajectory points would float 0.37 m under the road)."""
    from roadtrace.cli import main
    from roadtrace.core.metrics import confusion
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.pipeline import Autolabeler

    out = tmp_path / "h173"
    assert main(["synth", str(out), "--family", "countryside", "--frames", "1", "--seed", "3",
                 "--width", "306", "--height", "100", "--lidar", "hdl64e", "--quiet"]) == 0
    fr = open_sequence(out)[0]
    assert fr.origin.center[2] == pytest.approx(-1.73) and fr.origin.left_wheel[1] == 1.0
    p = fr.scan.points
    near = (np.hypot(p[:, 0], p[:, 1]) < 8.0) & (np.abs(p[:, 1]) < 1.5) & (p[:, 0] > 3.0)
    assert near.sum() > 50 and np.median(p[near, 2]) == pytest.approx(-1.73, abs=0.08)
    # seed 3 snows: flakes echo in front of the ground, never under it (one under the road
    # was a 64-beam ring's only centre candidate and cut the trajectory to one ring)
    syn = Synthesizer(frames=1, seed=3, width=306, height=100, config=family_config("countryside"),
                      lidar=LidarModel(elevations=LIDARS["hdl64e"], height=1.73))
    sim = syn.render(0)
    q, sky = sim.scan.points, sim.lidar.cls == SKY
    assert syn.look.weather == "snowfall" and sky.sum() > 20
    assert not np.any((np.hypot(q[:, 0], q[:, 1]) < 20.0) & (q[:, 2] < -1.73 - 0.6))
    labels = Autolabeler(components=("height", "gradient"), crf=False).label(fr)
    assert len(labels.trajectory.ring) > 10  # the 64 rings walk out (one ring before the flake fix)
    assert labels.trajectory.origin_left[2] == pytest.approx(-1.73)  # the polygon starts on the ground
    assert confusion(labels.mask, fr.gt_mask).scores()["iou"] > 0.8
    # the default height is unchanged and records nothing (earlier sequences stay byte-identical)
    syn = Synthesizer(frames=1, seed=3, width=306, height=100)
    assert syn.params == {} and syn.lidar_model.height == 2.1
    with pytest.raises(ValueError, match="height"):
        LidarModel(height=0.1)


def test_side_streets_are_flush_paved_like_the_road_cleared_and_not_ground_truth():
    """A crossing side street: flush with the road, its surface the road's own, no trees,
    houses or signs on it, and beyond the main road's edge line not road (docs/sim.md)."""
    w = _world("side-streets", seed=4, length=3000.0)
    assert len(w.side_streets) >= 8
    by_s = {}
    for k, a, b in w.side_streets:
        by_s.setdefault(a, set()).add(k)
    assert any(v == {0, 1} for v in by_s.values())  # intersections: streets on both sides
    assert any(len(v) == 1 for v in by_s.values())  # T junctions
    road_alb, street_alb = [], []
    for k, a, b in w.side_streets[:6]:
        sg = 1.0 if k == 0 else -1.0
        sm = np.linspace(a + 1.0, b - 1.0, 9)
        cs = w.cross_section(sm, k)
        z_in, c_in = w.surface(sm, sg * (cs["edge"] - 0.05))
        assert np.all(c_in == ROAD)
        for off in (1.0, 5.0, 20.0, 35.0):
            z, cls = w.surface(sm, sg * (cs["edge"] + off))
            assert np.all(cls == DRIVEWAY), (k, a, off)  # not road: beyond the edge line
            if off <= 5.0:
                assert np.abs(z - z_in).max() < 0.06  # flush: no curb, bank or ditch
        d_st = sg * (cs["edge"] + 5.0)
        street_alb.append(w.albedo(sm, d_st, np.full(len(sm), DRIVEWAY), sm, d_st, 0.01).mean())
        # the road beside it, past its lighter loose-snow edge band (0.7 m) and outside the
        # tyre tracks (0.3 m inside the edge, the band, matched the first streets by chance)
        d_rd = sg * (cs["edge"] - 2.0)
        road_alb.append(w.albedo(sm, d_rd, np.full(len(sm), ROAD), sm, d_rd, 0.01).mean())
    # paved like the road: the street's albedo is the untracked road's, not a lot material's
    assert np.median(street_alb) == pytest.approx(np.median(road_alb), rel=0.25)
    # nothing stands on a street (houses, trees, signs, fences) within its first 30 m
    k, a, b = w.side_streets[0]
    sm = np.linspace(a + 0.5, b - 0.5, 6)
    cs = w.cross_section(sm, k)
    sg = 1.0 if k == 0 else -1.0
    pts = np.concatenate([w.sd_to_xy(sm, sg * (cs["edge"] + off)) for off in (2.0, 10.0, 20.0, 30.0)])
    dist = np.min(np.linalg.norm(w._obj_centres[None, :, :2] - pts[:, None, :], axis=2), axis=1)
    assert dist.min() > 1.0
    # the original suburb has no side streets
    assert World(family_config("suburb"), 600.0, 4).side_streets == []


def test_a_short_side_streets_recording_sees_a_side_street():
    """The family is about side streets, so its first frames see one: the first street's mouth
    lies 10-50 m past the first frame.  (It lay 60 m plus an exponential gap from the road's
    start, and the protocol's 4-frame sequences of seeds 1 and 2 rendered, pixel for pixel, the
    suburb of the same seed.)  Its flush mouth beyond the edge line is not ground truth, so the
    image differs from the suburb's while the ground truth is the carriageway only."""
    from roadtrace.datasets.synthetic.scene import S_FIRST

    for seed in (1, 2, 3):
        syn = Synthesizer(frames=4, every=6.0, seed=seed, width=408, height=136,
                          config=family_config("side-streets"))
        first = min(a for _, a, _ in syn.world.side_streets)
        assert S_FIRST + 10.0 <= first <= S_FIRST + 50.0, seed
        ref = Synthesizer(frames=4, every=6.0, seed=seed, width=408, height=136, config=family_config("suburb"))
        a, b = syn.render(3), ref.render(3)  # the protocol's last frame
        changed = np.abs(a.image.astype(int) - b.image.astype(int)).max(axis=2) > 30
        assert changed.mean() > 0.01, seed  # the street (and the houses cleared beside it) show
        # the side street is not road: what is road in the side-streets frame is road in the
        # suburb's, wherever the image did not change (the street's mouth changes nothing in it)
        assert not (a.gt_mask & ~b.gt_mask & ~changed).any(), seed


def test_vibration_family_shakes_most_sweeps():
    """The `vibration` family: most sweeps oscillate in pitch by 0.1-0.3 degrees (rings ripple,
    paper Fig. 7a), the same world without it does not; the ground truth is unchanged."""
    def ripple(cfg):
        quiet = LidarModel(azimuth_step=0.5, range_noise=0.0, beam_bias=0.0, dropout=0.0)
        syn = Synthesizer(frames=4, seed=5, width=153, height=50, config=cfg, lidar=quiet)
        out = []
        for i in range(4):
            f = syn.render(i)
            p, r = f.scan.points, f.scan.ring
            az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
            m = (r == 4) & (np.abs(az) < 25.0) & (f.lidar.cls == ROAD)  # ring 4 on the road ahead
            rr = np.hypot(p[m, 0], p[m, 1])
            out.append(np.std(rr - np.polyval(np.polyfit(az[m], rr, 4), az[m])))  # minus the road's shape
        return np.array(out), f.gt_mask

    shaken, gt_a = ripple(family_config("vibration"))
    calm, gt_b = ripple(family_config("vibration", vibration_prob=0.0))
    assert (shaken > 2 * calm).sum() >= 2, (shaken, calm)
    assert np.array_equal(gt_a, gt_b)
    with pytest.raises(ValueError, match="vibration_deg"):
        family_config("vibration", vibration_deg=(0.3, 0.1))
