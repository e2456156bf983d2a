"""Accumulated lidar labels: the far road only later scans see (labeler.accumulate)."""
from __future__ import annotations

import numpy as np
import pytest

from roadtrace.labeler.accumulate import (
    ScanLabel, accumulate_frame, fit_vertical, fuse_accumulated, gap_triangles, occluded_by,
    relative_pose,
)
from roadtrace.datasets.synthetic.lidar import VLP32C_ELEVATIONS
from roadtrace.labeler.config import ConfigError, LabelerConfig
from roadtrace.labeler.frame import PoseStream, Sequence
from roadtrace.labeler.geometry import latlon_to_utm, utm_to_latlon
from roadtrace.labeler.pipeline import Autolabeler
from roadtrace.labeler.trajectory import polygon_mask

from scans import (
    GNSS2LIDAR, GROUND_Z, ROAD_HALF_WIDTH, Box, banks, cast, make_frame, poses_at,
    straight_poses,
)

STEP = 0.5  # m between pose samples of straight_poses
REACH = 28.0  # m: a short-range lidar (the single scan's label stops about here)
LIDAR = ("height", "gradient")


def _poses_from(dx: float, dy: float = 0.0, dyaw_deg: float = 0.0) -> PoseStream:
    """The straight pose stream of the drive from the sample dx metres on; with a pose error
    on that first sample (the frame's own pose): dy metres to the left, dyaw degrees."""
    p = straight_poses(length=200.0)[int(round(dx / STEP)):]
    if not (dy or dyaw_deg):
        return p
    e, n = latlon_to_utm(p.lat[:1], p.lon[:1])
    a = np.deg2rad(p.azimuth[0])
    lat0, lon0 = utm_to_latlon(e - dy * np.cos(a), n + dy * np.sin(a), p.lat[0], p.lon[0])
    lat, lon, az = p.lat.copy(), p.lon.copy(), p.azimuth.copy()
    lat[0], lon[0], az[0] = lat0[0], lon0[0], az[0] - dyaw_deg  # azimuth clockwise: - is left
    return PoseStream(lat, lon, az)


def _frame(dx: float, boxes=(), reach: float = REACH, name: str = "f", **pose_err):
    """The road between banks seen from dx metres along it (boxes given in world x)."""
    shifted = [Box((b.lo[0] - dx, b.lo[1], b.lo[2]), (b.hi[0] - dx, b.hi[1], b.hi[2])) for b in boxes]
    rings = cast(boxes=banks() + shifted, max_range=reach)
    return make_frame(rings, poses=_poses_from(dx, **pose_err), name=name)


def _road_band(frame, x0: float, x1: float, inset: float = 0.3) -> np.ndarray:
    """Pixels of the road surface between x0 and x1 m ahead (frame t's lidar frame)."""
    hw = ROAD_HALF_WIDTH - inset
    poly = np.array([[x0, hw, GROUND_Z], [x1, hw, GROUND_Z], [x1, -hw, GROUND_Z], [x0, -hw, GROUND_Z]])
    return polygon_mask(poly, frame.calib.K, frame.calib.extrinsics, (frame.height, frame.width))


def _bank_band(frame, x0, x1):
    z = GROUND_Z + 0.4
    out = np.zeros((frame.height, frame.width), bool)
    for y0, y1 in ((ROAD_HALF_WIDTH + 0.5, 9.0), (-9.0, -ROAD_HALF_WIDTH - 0.5)):
        poly = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
        out |= polygon_mask(poly, frame.calib.K, frame.calib.extrinsics, (frame.height, frame.width))
    return out


def _label(frame, future, k, **cfg):
    lab = Autolabeler(LabelerConfig(accumulate_frames=k, **cfg), components=LIDAR, crf=False)
    return lab.label(frame, future=future)


@pytest.fixture(scope="module")
def drive():
    return _frame(0.0, name="t"), [_frame(10.0 * j, name=f"t+{j}") for j in (1, 2, 3)]


# ------------------------------------------------------------------------------ pure
def test_relative_pose_moves_a_later_frame_into_this_one():
    # frame j: its GNSS point 12 m ahead and 2 m left, turned 10 degrees left
    h = np.deg2rad(10.0)
    g_j = np.array([11.5, 2.0])
    stream = poses_at(np.array([[-0.5, 0.0], g_j]), np.array([0.0, h]))
    pose_t = np.array([stream.lat[0], stream.lon[0], stream.azimuth[0]])
    pose_j = np.array([stream.lat[1], stream.lon[1], stream.azimuth[1]])
    T = relative_pose(pose_t, pose_j, GNSS2LIDAR)
    R = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
    lidar_j = g_j + R @ np.array([0.5, 0.0])  # GNSS 0.5 m behind the lidar
    np.testing.assert_allclose(T[:2, 2], lidar_j, atol=2e-3)
    np.testing.assert_allclose(T[:2, :2], R, atol=1e-6)
    # identity for the same pose
    np.testing.assert_allclose(relative_pose(pose_t, pose_t, GNSS2LIDAR), np.eye(3), atol=1e-9)


def test_fit_vertical_recovers_offset_and_pitch():
    ref_r = np.linspace(2, 40, 20)
    ref_z = -2.1 + 0.03 * ref_r  # frame t sees the road climbing
    s = np.linspace(3, 30, 12)  # the future frame's own ranges
    r = s + 15.0  # it stands 15 m ahead
    z = np.interp(r, ref_r, ref_z) - 0.4 - 0.02 * s  # its profile: lower and pitched
    a, b, n = fit_vertical(ref_r, ref_z, r, z, s)
    assert n == int((r <= 40).sum()) and abs(a - 0.4) < 1e-6 and abs(b - 0.02) < 1e-6
    assert fit_vertical(ref_r, ref_z, r + 100, z, s) == (0.0, 0.0, 0)  # no overlap: no change


def test_occluded_by_is_the_trajectory_rule_with_range():
    scene_uv = np.array([[100.0, 50.0], [300.0, 80.0]])
    scene_r = np.array([20.0, 20.0])
    q_uv = np.array([[104.0, 60.0],   # below a nearer point, in its column: hidden
                     [104.0, 40.0],   # above it: visible
                     [130.0, 60.0],   # outside the pixel window: visible
                     [300.0, 90.0],   # below the second, but not nearer by the margin: visible
                     [np.nan, np.nan]])
    q_r = np.array([40.0, 40.0, 40.0, 20.5, 40.0])
    occ = occluded_by(q_uv, q_r, scene_uv, scene_r, pixel_threshold=10.0, margin=1.0)
    assert occ.tolist() == [True, False, False, False, False]


def test_fuse_accumulated_fills_unknown_nearest_first_or_by_confidence():
    own = np.array([[np.nan, 0.6, np.nan, 0.95]], np.float32)
    near = np.array([[0.2, 0.0, np.nan, 0.1]], np.float32)
    far = np.array([[0.8, 1.0, 0.7, np.nan]], np.float32)
    out = fuse_accumulated(own, [near, far], "unknown")
    np.testing.assert_allclose(out, [[0.2, 0.6, 0.7, 0.95]])
    out = fuse_accumulated(own, [near, far], "confidence")
    np.testing.assert_allclose(out, [[0.2, 0.0, 0.7, 0.95]])  # 0.0 is surer than 0.6, 0.95 than 0.1
    with pytest.raises(ValueError, match="accumulate_fusion"):
        fuse_accumulated(own, [near], "mean")


def test_gap_triangles_drop_a_bridge_over_a_hole():
    pts = np.array([[0, 0, 0], [0.3, 0, 0], [0, 5, 0], [6, 0, 0], [6, 5, 0]], float)
    tri = np.array([[0, 1, 2], [0, 3, 4]])
    assert gap_triangles(tri, pts, 2.0).tolist() == [[0, 1, 2]]


def test_config_names_the_bad_field():
    with pytest.raises(ConfigError, match="accumulate_frames"):
        LabelerConfig(accumulate_frames=-1)
    with pytest.raises(ConfigError, match="accumulate_fusion"):
        LabelerConfig(accumulate_fusion="mean")
    assert LabelerConfig().accumulate_frames == 0 and not LabelerConfig().second_segment


# ------------------------------------------------------------------------------ frames
def test_far_road_only_later_scans_see_is_recovered(drive):
    t, fut = drive
    own = _label(t, fut, 0)
    acc = _label(t, fut, 3)
    band = _road_band(t, REACH + 4, REACH + 25)  # beyond this scan's reach, within theirs
    assert band.sum() > 200
    assert np.isnan(own.lidar[band]).all()  # today: unknown there
    assert (acc.lidar[band] > 0.9).mean() > 0.9  # recovered as road
    banks_far = _bank_band(t, REACH + 4, REACH + 25)
    known = np.isfinite(acc.lidar[banks_far])
    assert known.mean() > 0.3 and (acc.lidar[banks_far][known] < 0.5).mean() > 0.95  # banks not road
    near = np.isfinite(own.lidar)
    np.testing.assert_array_equal(acc.lidar[near], own.lidar[near])  # own label kept ("unknown")
    # more frames see farther: k = 1 stops short of k = 3
    one = _label(t, fut, 1)
    far = _road_band(t, REACH + 14, REACH + 25)
    assert (one.lidar[far] > 0.9).mean() < (acc.lidar[far] > 0.9).mean() - 0.3


def test_off_and_no_future_give_todays_label(drive):
    t, fut = drive
    base = Autolabeler(LabelerConfig(), components=LIDAR, crf=False).label(t)
    for out in (_label(t, fut, 0), _label(t, None, 3), _label(t, [], 3)):
        np.testing.assert_array_equal(out.lidar, base.lidar)
        np.testing.assert_array_equal(out.mask, base.mask)


def test_nothing_behind_an_obstacle_in_this_frames_view():
    # a van stands 34 m ahead when frame t is taken and has gone when the later scans are
    van = Box((34.0, -0.9, GROUND_Z), (38.5, 0.9, GROUND_Z + 2.4))
    # every beam of a VLP-32C, so the van's face is scanned up to its roof
    t = make_frame(cast(VLP32C_ELEVATIONS, boxes=banks() + [van], max_range=45.0),
                   poses=_poses_from(0.0), name="t")
    fut = [_frame(10.0 * j, name=f"t+{j}", reach=45.0) for j in (1, 2)]
    acc = _label(t, fut, 2)
    sil = polygon_mask(np.array([[34.0, 0.8, GROUND_Z + 0.2], [34.0, 0.8, GROUND_Z + 2.2],
                                 [34.0, -0.8, GROUND_Z + 2.2], [34.0, -0.8, GROUND_Z + 0.2]]),
                       t.calib.K, t.calib.extrinsics, (t.height, t.width))
    assert sil.sum() > 200
    assert not (acc.lidar[sil] > 0.5).any()  # the van's face is not labelled road
    # while the road beside the van's shadow (its outer lane parts, 40-52 m on), farther
    # than frame t reached, is
    side = np.zeros_like(sil)
    for y0, y1 in ((2.5, 3.2), (-3.2, -2.5)):
        side |= polygon_mask(np.array([[40.0, y0, GROUND_Z], [52.0, y0, GROUND_Z], [52.0, y1, GROUND_Z],
                                       [40.0, y1, GROUND_Z]]), t.calib.K, t.calib.extrinsics, sil.shape)
    assert side.sum() > 50 and (acc.lidar[side] > 0.5).mean() > 0.6


@pytest.mark.parametrize("dy,dyaw", [(0.1, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5), (-0.5, -0.5)])
def test_pose_noise_keeps_far_road(drive, dy, dyaw):
    """A pose error of 0.1-0.5 m and 0.5 degrees in every later frame's own pose: the far
    road is still recovered and the banks stay background, away from a metre-wide edge."""
    t, _ = drive
    fut = [_frame(10.0 * j, name=f"t+{j}", dy=dy * (-1) ** j, dyaw_deg=dyaw) for j in (1, 2, 3)]
    acc = _label(t, fut, 3)
    band = _road_band(t, REACH + 4, REACH + 25, inset=1.0)
    assert (acc.lidar[band] > 0.5).mean() > 0.9
    banks_far = _bank_band(t, REACH + 4, REACH + 25)
    known = np.isfinite(acc.lidar[banks_far])
    assert (acc.lidar[banks_far][known] < 0.5).mean() > 0.9


def test_scan_label_carries_the_labelled_points_and_the_pose(drive):
    t, _ = drive
    lab = Autolabeler(LabelerConfig(accumulate_frames=1), components=LIDAR, crf=False)
    traj, ll, rec = lab._cue(t)
    assert isinstance(rec, ScanLabel) and not rec.empty
    assert len(rec.points) == int(np.isfinite(ll.lidar).sum()) + 2 and (rec.ring[-2:] == -1).all()
    assert rec.pose[2] == pytest.approx(t.poses.azimuth[0])
    # a frame without a trajectory gives an empty record, which leaves the label alone
    blind = make_frame(cast(boxes=banks(), max_range=0.5), poses=_poses_from(10.0), name="blind")
    btraj, bll, brec = lab._cue(blind)
    assert btraj.empty and brec.empty and len(brec.points) == 0
    out = accumulate_frame(t, traj, ll.pixel, [brec], lab.config)
    np.testing.assert_array_equal(out, ll.pixel)


def test_runner_chunks_read_past_their_end_and_match_a_sequential_run(drive):
    t, fut = drive
    frames = [t, *fut, _frame(40.0, name="t+4"), _frame(50.0, name="t+5")]
    seq = Sequence("drive", [f.name for f in frames], lambda i: frames[i], LabelerConfig())
    cfg = LabelerConfig(accumulate_frames=2)
    whole = Autolabeler(cfg, components=LIDAR, crf=False)
    seq_out = [whole.label_at(seq, i).lidar for i in range(len(frames))]
    chunk = Autolabeler(cfg, components=LIDAR, crf=False)
    chunk.reset()
    chunk.warm_up(seq, 2)
    part = [chunk.label_at(seq, i).lidar for i in (2, 3)]  # a chunk [2, 3] reads 4 and 5
    for a, b in zip(part, seq_out[2:4]):
        np.testing.assert_array_equal(a, b)
    # the accumulation did something on this drive (so the equality is not trivial)
    assert np.isfinite(seq_out[2]).sum() > np.isfinite(
        Autolabeler(LabelerConfig(), components=LIDAR, crf=False).label(frames[2]).lidar).sum()


def test_accumulate_frame_respects_max_distance(drive):
    t, fut = drive
    lab = Autolabeler(LabelerConfig(accumulate_frames=3), components=LIDAR, crf=False)
    traj, ll, _ = lab._cue(t)
    recs = [lab._cue(f)[2] for f in fut]
    cfg = LabelerConfig(accumulate_frames=3, accumulate_max_distance=15.0)
    info = {}
    out = accumulate_frame(t, traj, ll.pixel, recs, cfg, info)
    # only t+1 (10 m on) is near enough
    assert info["future"][0]["kept"] > 0 and all(e["kept"] == 0 for e in info["future"][1:])
    far = _road_band(t, REACH + 14, REACH + 25)
    assert np.isnan(out[far]).mean() > 0.9


class _SpyCamera:
    """Stands in for the camera cue: records the lidar label it is taught with."""

    needs_lidar = True

    class backbone:  # noqa: N801 - the attribute the pipeline reads
        @staticmethod
        def features(images):
            return [None] * len(images)

    def __init__(self):
        self.taught = []

    def label_from_features(self, feats, traj_mask, shape, lidar=None, height=None, hidden=None):
        from types import SimpleNamespace

        self.taught.append(None if lidar is None else lidar.copy())
        return SimpleNamespace(label=np.full(shape, 0.5, np.float32), source="current")

    def reset(self):
        pass


def test_the_camera_learns_from_the_extended_lidar_label(drive):
    t, fut = drive
    lab = Autolabeler(LabelerConfig(accumulate_frames=3), components=LIDAR, crf=False)
    lab.camera = spy = _SpyCamera()
    out = lab.label(t, future=fut)
    band = _road_band(t, REACH + 4, REACH + 25)
    assert len(spy.taught) == 1
    np.testing.assert_array_equal(spy.taught[0], out.lidar)  # the extended label, not the own
    assert (spy.taught[0][band] > 0.9).mean() > 0.9


def test_ablation_beyond_rows_are_the_autolabel_with_the_option(small_countryside):
    """The ablation's accumulation / second-segment rows are the Autolabeler run with that
    option (frames read past each frame as the runner does), not a copy of the method."""
    from roadtrace.core.metrics import Confusion, confusion
    from roadtrace.labeler.ablation import BEYOND_ROWS, Row, run_ablation
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.pipeline import Autolabeler

    seq = open_sequence(small_countryside)
    rows = tuple(r for r in BEYOND_ROWS if "camera" not in r.components) + (
        Row(("height", "gradient"), crf=True),)
    assert [r.key for r in rows] == ["height+gradient+crf+accumulate5", "height+gradient+crf+second-segment",
                                     "height+gradient+crf"]
    assert rows[0].label == "H+G+CRF +acc5" and "accumulate_frames: 5" in rows[0].autolabel_args
    got = run_ablation(seq, seq.config, rows=rows, progress=False)["rows"]
    for row in rows:
        lab = Autolabeler(row.config(seq.config), components=row.components, crf=row.crf)
        want = Confusion(0, 0, 0)
        for i in range(len(seq)):
            frame = lab.frame_at(seq, i)
            want = want + confusion(lab.label_at(seq, i, frame).mask, frame.gt_mask)
        assert (got[row.key]["tp"], got[row.key]["fp"], got[row.key]["fn"]) == (want.tp, want.fp, want.fn), row.key
    # and the option is really on in its row: later scans fill pixels this frame's lidar leaves unknown
    acc = Autolabeler(rows[0].config(seq.config), components=rows[0].components, crf=True)
    base = Autolabeler(seq.config, components=rows[0].components, crf=True)
    known_acc = sum(int(np.isfinite(acc.label_at(seq, i).lidar).sum()) for i in range(len(seq) - 1))
    known_base = sum(int(np.isfinite(base.label_at(seq, i).lidar).sum()) for i in range(len(seq) - 1))
    assert known_acc > known_base


def test_a_chunk_with_the_camera_warms_up_while_accumulating(small_suburb):
    """A resumed / chunked run with the camera on and accumulation on: the warm-up reads the
    frames after each frame it walks back to, and the chunk repeats the sequential labels."""
    from roadtrace.labeler.layouts import open_sequence

    seq = open_sequence(small_suburb)
    cfg = seq.config.replace(accumulate_frames=2)
    whole = Autolabeler(cfg)
    want = [whole.label_at(seq, i) for i in range(4)]
    chunk = Autolabeler(cfg, backbone=whole.camera.backbone)
    assert chunk.warm_up(seq, 2) is True
    got = chunk.label_at(seq, 2)
    np.testing.assert_array_equal(got.lidar, want[2].lidar)
    np.testing.assert_allclose(got.soft, want[2].soft, atol=1e-6)


def test_futures_must_match_the_frames(drive):
    t, fut = drive
    lab = Autolabeler(LabelerConfig(accumulate_frames=1), components=LIDAR, crf=False)
    with pytest.raises(ConfigError, match="futures") as ei:
        lab.label_batch([t], futures=[[fut[0]], [fut[1]]])
    assert ei.value.field == "futures"
