"""Beyond the paper: lidar labels accumulated from the following frames (an extended range).

The paper labels from one scan ("consecutive detections could be accumulated for an extended
range").  For frame t, the per-point lidar labels of frames t+1..t+k (their scans reach
farther along the road about to be driven) are

1. moved into frame t's lidar frame with the poses (:func:`relative_pose`: planar, from
   latitude/longitude/azimuth and the planar ``gnss2lidar``, as method step 1);
2. lifted to frame t's road height (:func:`fit_vertical`): the poses carry no altitude or
   pitch, so each future frame's trajectory centres are compared with the road profile
   frame t already knows (its own centres, then those of the future frames aligned before
   it) and a height offset plus a slope along the future frame's range is fitted;
3. projected into frame t's image and interpolated per pixel with the future frame's own
   ring ladder (method step 10; made once per frame in its own azimuth order, see
   :func:`scan_label`), dropping triangles whose shortest edge exceeds
   ``accumulate_max_gap`` (a hole in its scan) or with a hidden corner (4), and cutting
   above that frame's farthest sure road;
4. dropped where frame t's own scan has something in front (:func:`occluded_by`, the
   trajectory's occlusion rule with planar range for "nearer": a point of frame t's scan at
   least ``accumulate_occlusion_margin`` nearer that appears above it within
   ``accumulate_occlusion_pixels`` pixels: 4, not the trajectory's 10, which would hide a
   road edge behind the bank beside it), tested per point before the interpolation
   (hidden points take no part) and per labelled pixel after it, with the range interpolated
   like the label (a triangle can span an obstacle its corners do not see);
5. fused with frame t's own pixel label (:func:`fuse_accumulated`): where it is unknown
   (``accumulate_fusion="unknown"``), or also where a future label is more sure
   (``"confidence"``, sureness |2 l - 1|); nearer future frames first.

Pose error.  A planar error e (m) and a heading error da (rad) of a future frame's pose move
its points in frame t by about e + r da at a distance r from that frame: 0.5 m and 0.5 deg
give ~0.9 m at 50 m, a few pixels at the distances where accumulation adds labels.  Height
and pitch come from the scans themselves (step 2), not from the poses, so they do not drift.
The occlusion margin (1 m) absorbs the range part; the lateral part shifts the far road's
edges by under a metre (tests/test_accumulate.py::test_pose_noise_keeps_far_road).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ACCUMULATE_FUSIONS
from .geometry import latlon_to_utm, project_points
from .lidar import rasterize_triangles, ring_ladder_triangles

__all__ = [
    "ScanLabel",
    "scan_label",
    "relative_pose",
    "fit_vertical",
    "Occluder",
    "occluded_by",
    "gap_triangles",
    "future_pixel_label",
    "fuse_accumulated",
    "accumulate_frame",
]


@dataclass(frozen=True)
class ScanLabel:
    """What one frame gives the frames before it: its labelled points and where it was."""

    points: np.ndarray  # (n, 3) labelled points (finite label), its own lidar frame
    values: np.ndarray  # (n,) l_lidar of each point (the origin wheel points: 1)
    ring: np.ndarray  # (n,) ring of each point, -1 for the two origin wheel points
    centres: np.ndarray  # (R, 3) its trajectory centres, near to far
    pose: np.ndarray  # (3,) latitude, longitude (deg), azimuth (deg clockwise from north)
    triangles: np.ndarray = None  # (T, 3) its ring ladder (own azimuth order), gaps dropped

    @property
    def empty(self) -> bool:
        return len(self.centres) == 0


def scan_label(frame, traj, point_label: np.ndarray, max_gap: float = 2.0) -> ScanLabel:
    """A frame's :class:`ScanLabel` from its trajectory and per-point lidar label (aligned
    with ``frame.scan.points``, NaN unknown).  Its ring ladder is made here once, in its own
    azimuth order (seen from a frame behind, a forward arc keeps that order), without the
    triangles whose shortest edge exceeds ``max_gap`` m (a hole in the scan)."""
    pose = np.asarray(traj.pose, float)  # step 1's: gnss_heading_offset applied
    if traj.empty:
        return ScanLabel(np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)), pose,
                         np.zeros((0, 3), np.int64))
    vals = np.asarray(point_label, float)
    known = np.flatnonzero(np.isfinite(vals))
    pts = np.concatenate([frame.scan.points[known], np.stack([traj.origin_left, traj.origin_right])])
    ring = np.concatenate([frame.scan.ring[known].astype(np.int64), [-1, -1]])
    order_uv = np.stack([-np.arctan2(pts[:, 1], pts[:, 0]), np.zeros(len(pts))], 1)
    tri = gap_triangles(ring_ladder_triangles(order_uv, ring), pts, max_gap)
    return ScanLabel(pts, np.concatenate([vals[known], [1.0, 1.0]]), ring,
                     np.asarray(traj.center, float), pose, tri)


# --------------------------------------------------------------------------------------
# 1. poses
# --------------------------------------------------------------------------------------
def _rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def relative_pose(pose_t: np.ndarray, pose_j: np.ndarray, gnss2lidar: np.ndarray) -> np.ndarray:
    """(3, 3) planar homogeneous transform: frame j's lidar (x, y) -> frame t's lidar (x, y).

    A pose is (lat, lon, azimuth deg).  ENU offsets enter a frame's GNSS vehicle frame by the
    rotation of method step 1 (x' = E cos a - N sin a, y' = E sin a + N cos a), then the planar
    part G of ``gnss2lidar``: T = G V_t V_j^-1 G^-1.
    """
    e, n = latlon_to_utm(np.array([pose_t[0], pose_j[0]]), np.array([pose_t[1], pose_j[1]]))
    G = np.eye(3)
    g = np.asarray(gnss2lidar, float)
    G[:2, :2], G[:2, 2] = g[:2, :2], g[:2, 3]

    def enu_to_vehicle(k, az):
        V = np.eye(3)
        V[:2, :2] = _rot(np.deg2rad(az))
        V[:2, 2] = -V[:2, :2] @ np.array([e[k], n[k]])
        return V

    V_t = enu_to_vehicle(0, pose_t[2])
    V_j = enu_to_vehicle(1, pose_j[2])
    return G @ V_t @ np.linalg.inv(V_j) @ np.linalg.inv(G)


def apply_planar_pose(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n, 3) points with x, y moved by the planar (3, 3) ``T``; z unchanged."""
    p = np.asarray(points, float)
    out = p.copy()
    out[:, :2] = p[:, :2] @ T[:2, :2].T + T[:2, 2]
    return out


# --------------------------------------------------------------------------------------
# 2. height
# --------------------------------------------------------------------------------------
def fit_vertical(ref_r: np.ndarray, ref_z: np.ndarray, r: np.ndarray, z: np.ndarray,
                 s: np.ndarray, min_span: float = 5.0, max_slope: float = 0.1) -> tuple[float, float, int]:
    """Height correction z' = z + a + b s of a future frame's road profile.

    ``ref_r``, ``ref_z``: the reference road profile (planar range in frame t, height), any
    order; ``r``, ``z``: the future frame's centres moved into frame t (planar range there,
    their own height); ``s``: their planar range in their own frame.  Centres inside the
    reference's range span give residuals ref(r) - z; a line in s when they span at least
    ``min_span`` metres (slope clipped to +/- ``max_slope``), else their median.  Returns
    (a, b, number of residuals); (0, 0, 0) without overlap.
    """
    ref_r = np.asarray(ref_r, float)
    ref_z = np.asarray(ref_z, float)
    r, z, s = (np.asarray(x, float) for x in (r, z, s))
    if len(ref_r) < 2 or len(r) == 0:
        return 0.0, 0.0, 0
    o = np.argsort(ref_r, kind="stable")
    ref_r, ref_z = ref_r[o], ref_z[o]
    inside = (r >= ref_r[0]) & (r <= ref_r[-1])
    if not inside.any():
        return 0.0, 0.0, 0
    res = np.interp(r[inside], ref_r, ref_z) - z[inside]
    ss = s[inside]
    b = 0.0
    if len(res) >= 3 and np.ptp(ss) >= min_span:
        b = float(np.clip(np.polyfit(ss, res, 1)[0], -max_slope, max_slope))
    a = float(np.median(res - b * ss))
    return a, b, int(inside.sum())


# --------------------------------------------------------------------------------------
# 3. occlusion
# --------------------------------------------------------------------------------------
class Occluder:
    """Frame t's scan as the occluder of :func:`occluded_by`, sorted once per frame.

    Column bins of half the threshold: per bin, scene points sorted by planar range with a
    running minimum of v; a query reads the five bins around its own (so the window is
    |du| < threshold, widened by up to half the threshold on one side).
    """

    def __init__(self, scene_uv: np.ndarray, scene_rng: np.ndarray, pixel_threshold: float):
        su, sv = np.asarray(scene_uv, float)[:, 0], np.asarray(scene_uv, float)[:, 1]
        sr = np.asarray(scene_rng, float)
        ok = np.isfinite(su) & np.isfinite(sv) & np.isfinite(sr)
        self.thr = float(pixel_threshold)
        self.empty = self.thr <= 0 or not ok.any()
        if self.empty:
            return
        self.w = self.thr / 2.0
        su, sv, sr = su[ok], sv[ok], sr[ok]
        sb = np.floor(su / self.w).astype(np.int64)
        self.b0 = sb.min()
        sb -= self.b0
        self.r0 = sr.min()
        self.big_r = float(np.max(sr) - self.r0) + 1.0
        key = sb * self.big_r + (sr - self.r0)
        order = np.argsort(key, kind="stable")
        self.key, self.sb, sv = key[order], sb[order], sv[order]
        big_v = float(np.max(np.abs(sv))) * 4.0 + 1.0
        self.runmin = np.minimum.accumulate(sv - self.sb * big_v) + self.sb * big_v  # per bin

    def __call__(self, uv: np.ndarray, rng: np.ndarray, margin: float) -> np.ndarray:
        uv = np.asarray(uv, float)
        out = np.zeros(len(uv), dtype=bool)
        q = np.flatnonzero(np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1]))
        if self.empty or len(q) == 0:
            return out
        qb = np.floor(uv[q, 0] / self.w).astype(np.int64) - self.b0
        qr = np.minimum(np.asarray(rng, float)[q] - margin - self.r0, self.big_r - 0.5)
        qv = uv[q, 1]
        hit = np.zeros(len(q), dtype=bool)
        last = self.sb[-1]
        for o in range(-2, 3):
            b = qb + o
            pos = np.searchsorted(self.key, b * self.big_r + qr, side="left") - 1
            pc = np.clip(pos, 0, len(self.key) - 1)
            hit |= (b >= 0) & (b <= last) & (pos >= 0) & (self.sb[pc] == b) & (self.runmin[pc] < qv)
        out[q] = hit
        return out


def occluded_by(uv: np.ndarray, rng: np.ndarray, scene_uv: np.ndarray, scene_rng: np.ndarray,
                pixel_threshold: float, margin: float) -> np.ndarray:
    """(n,) True where a scene point at least ``margin`` nearer (planar range) lies above the
    query point in the image (v smaller) with |u - u_q| < ``pixel_threshold`` (see
    :class:`Occluder` for the window).  The trajectory's step-5 rule with range instead of
    ring order for "nearer".  Queries with NaN uv are not occluded."""
    return Occluder(scene_uv, scene_rng, pixel_threshold)(uv, rng, margin)


# --------------------------------------------------------------------------------------
# 4. per pixel
# --------------------------------------------------------------------------------------
def gap_triangles(triangles: np.ndarray, points: np.ndarray, max_gap: float) -> np.ndarray:
    """The triangles whose shortest edge (3-D) is at most ``max_gap``."""
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(tri) == 0:
        return tri
    p = np.asarray(points, float)
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    e = np.minimum(np.minimum(np.linalg.norm(a - b, axis=1), np.linalg.norm(b - c, axis=1)),
                   np.linalg.norm(c - a, axis=1))
    return tri[e <= max_gap]


def future_pixel_label(points_t: np.ndarray, values: np.ndarray, triangles: np.ndarray,
                       visible: np.ndarray, K: np.ndarray, extrinsics: np.ndarray,
                       shape: tuple[int, int], sure: float = 0.999,
                       occluder: "Occluder | None" = None, margin: float = 1.0,
                       need: np.ndarray | None = None, hidden_out: np.ndarray | None = None,
                       window: bool = False, uv: np.ndarray | None = None):
    """Pixel label in frame t of one future frame's points already moved into frame t
    (``points_t``): its ``triangles`` whose corners are all ``visible`` and in front of the
    camera, rasterized, unknown above its farthest sure row.  ``occluder``: frame t's scan
    (:class:`Occluder`); a labelled pixel is then unknown where it is hidden (nearer by
    ``margin``), its range interpolated like the label (a triangle can span an obstacle
    its corners do not see).  ``need`` (H, W) bool: the pixels the caller will use (others
    are left unknown, unchecked).  ``hidden_out`` (H, W) bool, if given, is set where a
    pixel was found hidden.  Returns (H, W) float32, NaN unknown; with ``window`` only the
    rows its triangles cover, as (label (h, W), first row).  ``uv``: the points' pixels, if
    the caller has already projected them."""
    H, W = shape
    if uv is None:
        uv = project_points(points_t, K, extrinsics)[0]
    ok = np.asarray(visible, bool) & np.isfinite(uv[:, 0]) & np.isfinite(values)
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    tri = tri[ok[tri].all(axis=1)]
    if need is not None and len(tri):  # only triangles with a corner where a label is needed
        c = np.round(np.nan_to_num(uv, nan=-1.0)).astype(np.int64)
        out_img = (c[:, 0] < 0) | (c[:, 0] >= W) | (c[:, 1] < 0) | (c[:, 1] >= H)
        wanted = out_img | need[np.clip(c[:, 1], 0, H - 1), np.clip(c[:, 0], 0, W - 1)]
        tri = tri[wanted[tri].any(axis=1)]
    r0, r1 = 0, 0  # the rows the triangles cover: image-sized work only there
    if len(tri):
        v = uv[tri.reshape(-1), 1]
        r0 = int(np.clip(np.floor(v.min()), 0, H))
        r1 = int(np.clip(np.ceil(v.max()) + 1, r0, H))
    wuv = uv - np.array([0.0, r0])
    wshape = (r1 - r0, W)
    if r1 > r0:
        label = rasterize_triangles(wuv, np.asarray(values, float), tri, wshape)
    else:
        label = np.full(wshape, np.nan, np.float32)
    if need is not None:
        label[~need[r0:r1]] = np.nan
    if occluder is not None and r1 > r0:
        rng = rasterize_triangles(wuv, np.hypot(points_t[:, 0], points_t[:, 1]), tri, wshape)
        px = np.flatnonzero(np.isfinite(label.reshape(-1)) & np.isfinite(rng.reshape(-1)))
        puv = np.stack([px % W, px // W + r0], 1).astype(float)
        hidden = occluder(puv, rng.reshape(-1)[px], margin)
        label.reshape(-1)[px[hidden]] = np.nan
        if hidden_out is not None:
            hidden_out[r0:r1].reshape(-1)[px[hidden]] = True
    rows = np.flatnonzero((label >= sure).any(axis=1))  # beyond_range_cut, in the window
    label[: rows[0] if len(rows) else len(label)] = np.nan
    if window:
        return label, r0
    full = np.full(shape, np.nan, np.float32)
    full[r0:r1] = label
    return full


# --------------------------------------------------------------------------------------
# 5. fusion
# --------------------------------------------------------------------------------------
def fuse_accumulated(own: np.ndarray | None, future: list[np.ndarray], mode: str = "unknown") -> np.ndarray:
    """Frame t's pixel label ``own`` (NaN unknown; None: unknown everywhere) completed by the
    future frames' labels, nearest first: where still unknown; with ``mode="confidence"``
    also where a future label is more sure (|2 l - 1|) than what is there."""
    if mode not in ACCUMULATE_FUSIONS:
        raise ValueError(f"accumulate_fusion: must be 'unknown' or 'confidence', got {mode!r}")
    if own is None:
        if not future:
            raise ValueError("own: None and no future label: nothing to fuse")
        own = np.full(np.shape(future[0]), np.nan, np.float32)
    out = np.array(own, dtype=np.float32, copy=True)
    for a in future:
        a = np.asarray(a, np.float32)
        if a.shape != out.shape:
            raise ValueError(f"future label: shape {a.shape} differs from the frame's {out.shape}")
        _fill(out, a, mode)
    return out


def _fill(out: np.ndarray, a: np.ndarray, mode: str) -> None:
    """In place: ``out`` takes ``a`` where it is unknown (or, "confidence", less sure)."""
    known = np.isfinite(a)
    take = known & np.isnan(out)
    if mode == "confidence":
        take |= known & (np.abs(2 * a - 1) > np.abs(2 * np.nan_to_num(out, nan=0.5) - 1))
    out[take] = a[take]


# --------------------------------------------------------------------------------------
# frame level
# --------------------------------------------------------------------------------------
def accumulate_frame(frame, traj, own_pixel: np.ndarray | None, future: list[ScanLabel], cfg,
                     info: dict | None = None) -> np.ndarray:
    """Frame t's extended lidar pixel label: ``own_pixel`` completed by ``future``
    (:class:`ScanLabel` of frames t+1.., in order) as the module docstring describes.

    ``cfg`` gives accumulate_max_distance, accumulate_fusion, accumulate_occlusion_margin,
    accumulate_occlusion_pixels and accumulate_max_gap.  ``info`` (a dict) receives per
    future frame its vertical fit and how many points it kept.
    """
    if cfg.accumulate_fusion not in ACCUMULATE_FUSIONS:
        raise ValueError(f"accumulate_fusion: must be 'unknown' or 'confidence', got {cfg.accumulate_fusion!r}")
    shape = (frame.height, frame.width)
    K, ext, g2l = frame.calib.K, frame.calib.extrinsics, frame.calib.gnss2lidar
    pose_t = np.asarray(traj.pose, float)  # step 1's: gnss_heading_offset applied
    # frame t's scan as the occluder, its planar range
    sel = np.flatnonzero(traj.fov)
    occluder = Occluder(traj.uv[sel], np.hypot(frame.scan.points[sel, 0], frame.scan.points[sel, 1]),
                        cfg.accumulate_occlusion_pixels)
    margin = cfg.accumulate_occlusion_margin
    H, W = shape
    # the road profile known so far: the front-axle centre and frame t's centres
    oc = np.asarray(frame.origin.center, float)
    ref = [np.array([[np.hypot(oc[0], oc[1]), oc[2]]])]
    if not traj.empty:
        ref.append(np.stack([np.hypot(traj.center[:, 0], traj.center[:, 1]), traj.center[:, 2]], 1))
    out = (np.array(own_pixel, np.float32, copy=True) if own_pixel is not None
           else np.full(shape, np.nan, np.float32))
    hidden = np.zeros(shape, dtype=bool)  # pixels found hidden stay so for farther frames
    used = False
    gnss_t = np.asarray(g2l, float)[:2, 3]
    for k, f in enumerate(future):
        entry = {"kept": 0}
        if info is not None:
            info.setdefault("future", []).append(entry)
        if f.empty:
            continue
        T = relative_pose(pose_t, f.pose, g2l)
        if np.hypot(*(T[:2, :2] @ gnss_t + T[:2, 2] - gnss_t)) > cfg.accumulate_max_distance:
            continue
        cen = apply_planar_pose(T, f.centres)
        rp = np.concatenate(ref)
        a, b, n_fit = fit_vertical(rp[:, 0], rp[:, 1], np.hypot(cen[:, 0], cen[:, 1]), f.centres[:, 2],
                                   np.hypot(f.centres[:, 0], f.centres[:, 1]))
        pts = apply_planar_pose(T, f.points)
        pts[:, 2] += a + b * np.hypot(f.points[:, 0], f.points[:, 1])
        cen[:, 2] += a + b * np.hypot(f.centres[:, 0], f.centres[:, 1])
        ref.append(np.stack([np.hypot(cen[:, 0], cen[:, 1]), cen[:, 2]], 1))
        uv = project_points(pts, K, ext)[0]
        need = None if cfg.accumulate_fusion == "confidence" else np.isnan(out) & ~hidden
        # points are tested where a label is needed; elsewhere (and far outside the image)
        # they are only corners of triangles reaching in, whose pixels are tested one by one
        c = np.round(np.nan_to_num(uv, nan=-1e6)).astype(np.int64)
        in_img = (c[:, 0] >= 0) & (c[:, 0] < W) & (c[:, 1] >= 0) & (c[:, 1] < H)
        test = in_img.copy()
        if need is not None:
            test[in_img] = need[c[in_img, 1], c[in_img, 0]]
        test = np.flatnonzero(test)
        visible = np.ones(len(pts), dtype=bool)
        visible[test] = ~occluder(uv[test], np.hypot(pts[test, 0], pts[test, 1]), margin)
        tri = f.triangles if f.triangles is not None else gap_triangles(
            ring_ladder_triangles(np.stack([-np.arctan2(f.points[:, 1], f.points[:, 0]),
                                            np.zeros(len(f.points))], 1), f.ring), f.points, cfg.accumulate_max_gap)
        label, r0 = future_pixel_label(pts, f.values, tri, visible, K, ext, shape, occluder=occluder,
                                       margin=margin, need=need, hidden_out=hidden, window=True, uv=uv)
        _fill(out[r0:r0 + len(label)], label, cfg.accumulate_fusion)
        used = True
        entry.update(kept=int((visible & np.isfinite(uv[:, 0])).sum()), occluded=int((~visible).sum()), labelled=int(np.isfinite(label).sum()),
                     rows=(r0, r0 + len(label)),
                     dz=a, slope=b, n_fit=n_fit)
    return out if used or own_pixel is None else own_pixel
