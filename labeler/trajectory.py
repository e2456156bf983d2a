"""Method steps 1-6: future poses -> centre and wheel points per ring -> trajectory mask.

Small pure functions (arrays in, arrays out) carry the maths; :func:`fit_trajectory` is the
frame-level entry point and keeps every intermediate a later stage or an overlay needs.

Working representation: the finite, in-field-of-view points of a scan sorted by ring
(stable), with ``bounds`` (n_rings + 1,) so that ring r is ``[bounds[r], bounds[r + 1])``.
The ring loops of steps 3-4 slice these contiguous blocks (a loop over rings, never over
points).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .config import OCCLUSION_POLICIES, LabelerConfig
from .frame import Frame, FrameError
from .geometry import (
    apply_planar,
    enu_to_gnss_vehicle,
    latlon_to_utm,
    project_points,
    transform_points,
)

__all__ = [
    "RingStatus",
    "Trajectory",
    "finite_mask",
    "future_poses_lidar",
    "future_path_length",
    "heading_offsets",
    "heading_check",
    "fov_mask",
    "ring_bounds",
    "nearest_pose",
    "ring_centres",
    "wheel_targets",
    "wheel_points",
    "occluded_rings",
    "apply_occlusion_policy",
    "trajectory_polygon",
    "project_polygon",
    "polygon_mask",
    "fill_polygon",
    "fit_trajectory",
]

_TWO_PI = 2.0 * np.pi


class _Stopwatch:
    """Accumulates wall time per stage into ``timings`` (seconds) when one is given."""

    def __init__(self, timings: dict | None):
        import time

        self._now = time.perf_counter
        self.timings = timings
        self.t = self._now() if timings is not None else 0.0

    def lap(self, stage: str) -> None:
        if self.timings is not None:
            t = self._now()
            self.timings[stage] = self.timings.get(stage, 0.0) + t - self.t
            self.t = t


class RingStatus(IntEnum):
    """Why a ring is, or is not, part of the trajectory (``Trajectory.ring_status``)."""

    KEPT = 0
    NO_CENTRE = 1  # step 3: no candidate within max_pcd2gnss_distance of a pose
    WHEEL_FAR = 2  # step 4: a wheel point farther than max_center2wheel_distance
    OCCLUDED = 3  # step 5: a wheel point hidden by a nearer ring
    BEYOND_STOP = 4  # step 5, policy "stop": farther than the first occluded ring


# --------------------------------------------------------------------------------------
# 1. future trajectory
# --------------------------------------------------------------------------------------
def future_poses_lidar(
    lat: np.ndarray,
    lon: np.ndarray,
    azimuth_deg: np.ndarray,
    gnss2lidar: np.ndarray,
    trajectory_length: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Future poses in the lidar frame (method step 1).

    UTM, minus the first pose; kept while the driven path length s_k <= trajectory_length;
    (E, N) rotated by the first azimuth a0 into the GNSS vehicle frame, then the planar part
    of ``gnss2lidar``.  Returns ``xy`` (M, 2) and ``heading`` (M,) radians, counter-clockwise
    from +x of the lidar frame: heading_k = a0 - a_k (wrapped to [-pi, pi)).
    """
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    az = np.asarray(azimuth_deg, dtype=np.float64)
    if not (lat.shape == lon.shape == az.shape) or lat.ndim != 1:
        raise FrameError(
            f"poses: lat/lon/azimuth must be 1-D of one length, got {lat.shape}, {lon.shape}, {az.shape}"
        )
    if lat.size == 0:
        return np.zeros((0, 2)), np.zeros(0)
    e, n = latlon_to_utm(lat, lon)
    e = e - e[0]
    n = n - n[0]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(e), np.diff(n)))])
    keep = s <= trajectory_length  # s is monotone: a prefix
    e, n, az = e[keep], n[keep], az[keep]
    xg, yg = enu_to_gnss_vehicle(e, n, az[0])
    xl, yl = apply_planar(np.asarray(gnss2lidar, dtype=np.float64), xg, yg)
    heading = np.deg2rad(az[0] - az)
    heading = (heading + np.pi) % _TWO_PI - np.pi
    return np.stack([xl, yl], axis=1), heading


def heading_offsets(lat: np.ndarray, lon: np.ndarray, azimuth_deg: np.ndarray,
                    window: float = 10.0) -> np.ndarray:
    """The azimuth's offset from the course over ground, one estimate per pose sample (degrees;
    what ``gnss_heading_offset`` corrects).

    From sample i the path runs on ``window`` metres to sample j (the first with s_j - s_i >=
    window).  A vehicle that does not crab leaves along its heading, so the chord i -> j points
    along the mean of the azimuth over the arc (exactly so on a circular arc, whose chord
    bisects its heading change): the offset is that arc-length mean (trapezoids of the
    unwrapped azimuth) minus the chord's direction.  A constant misalignment of the INS
    gives that constant; position noise of sigma m scatters the estimates by about
    sigma / window radians, so use their median over a drive.  Samples with fewer than
    ``window`` metres of path after them (and a stopped vehicle's) give none: the result has
    one value per sample i that has a j."""
    lat, lon, az = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (lat, lon, azimuth_deg))
    if not (lat.shape == lon.shape == az.shape):
        raise FrameError(f"poses: lat/lon/azimuth lengths differ ({len(lat)}, {len(lon)}, {len(az)})")
    if not window > 0:
        raise ValueError(f"window: must be > 0 m, got {window}")
    if lat.size < 2:
        return np.zeros(0)
    e, n = latlon_to_utm(lat, lon)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(e), np.diff(n)))])
    j = np.searchsorted(s, s + window)  # first sample at least `window` on
    i = np.flatnonzero(j < len(s))
    j = j[i]
    if not len(i):
        return np.zeros(0)
    a = np.rad2deg(np.unwrap(np.deg2rad(az)))
    area = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * np.diff(s))])
    mean_az = (area[j] - area[i]) / (s[j] - s[i])
    chord = np.rad2deg(np.arctan2(e[j] - e[i], n[j] - n[i]))
    return (mean_az - chord + 180.0) % 360.0 - 180.0


HEADING_WINDOW = 10.0  # m of path per course-over-ground estimate
HEADING_HINT = 0.5  # degrees of residual offset worth a hint ...
HEADING_SHARP = 1.5  # ... when the estimates' interquartile range is below this (degrees)


def heading_check(poses, configured: float = 0.0, window: float = HEADING_WINDOW) -> dict | None:
    """The recorded azimuth against the course over ground (:func:`heading_offsets`) over a
    drive's ``poses`` (a PoseStream): the estimates' median and interquartile range in
    degrees, the residual after ``configured`` (the config's gnss_heading_offset) and a
    ``hint`` (None unless the residual exceeds ``HEADING_HINT`` with an IQR below
    ``HEADING_SHARP``: a misalignment, not position noise).  None with fewer than 10
    estimates (a stop, a short stream)."""
    o = heading_offsets(poses.lat, poses.lon, poses.azimuth, window)
    if len(o) < 10:
        return None
    q1, med, q3 = (float(x) for x in np.percentile(o, [25, 50, 75]))
    residual = med - float(configured)
    hint = None
    if abs(residual) > HEADING_HINT and q3 - q1 < HEADING_SHARP:
        hint = (f"unless the vehicle crabs, the INS or gnss2lidar's yaw is off by {residual:+.2f} deg: "
                f"set gnss_heading_offset: {med:.2f} in a --params file")
    return {"window_m": window, "estimates": int(len(o)), "median_deg": round(med, 3),
            "iqr_deg": round(q3 - q1, 3), "configured_deg": float(configured),
            "residual_deg": round(residual, 3), "hint": hint}


def future_path_length(lat: np.ndarray, lon: np.ndarray, trajectory_length: float) -> float:
    """Driven path length (m) of the future poses step 1 keeps: s_k of the last pose with
    s_k <= trajectory_length (less than trajectory_length near the end of a recording; 0 for
    fewer than two poses)."""
    lat = np.asarray(lat, dtype=np.float64).reshape(-1)
    lon = np.asarray(lon, dtype=np.float64).reshape(-1)
    if lat.size < 2:
        return 0.0
    e, n = latlon_to_utm(lat, lon)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(e), np.diff(n)))])
    return float(s[s <= trajectory_length][-1])


# --------------------------------------------------------------------------------------
# 2. field of view, finite points, ring layout
# --------------------------------------------------------------------------------------
def finite_mask(points: np.ndarray) -> np.ndarray:
    """(N,) True where x, y and z are all finite."""
    p = np.asarray(points, dtype=np.float64)
    return np.isfinite(p[:, 0]) & np.isfinite(p[:, 1]) & np.isfinite(p[:, 2])


def fov_mask(points: np.ndarray, lidar_fov: float) -> np.ndarray:
    """(N,) True where |atan2(y, x)| < lidar_fov / 2 (degrees) (method step 2); NaN
    coordinates give False."""
    p = np.asarray(points, dtype=np.float64)
    return np.abs(np.arctan2(p[:, 1], p[:, 0])) < np.deg2rad(lidar_fov) / 2.0


def ring_bounds(ring_sorted: np.ndarray, n_rings: int) -> np.ndarray:
    """Offsets (n_rings + 1,) of each ring's block in a ring-sorted index array."""
    counts = np.bincount(np.asarray(ring_sorted, dtype=np.int64), minlength=n_rings)
    return np.concatenate([[0], np.cumsum(counts[:n_rings])]).astype(np.int64)


# --------------------------------------------------------------------------------------
# 3. centre point per ring
# --------------------------------------------------------------------------------------
def nearest_pose(
    points_xy: np.ndarray, poses_xy: np.ndarray, max_distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Planar distance from each point to its nearest pose, and that pose's index.

    Only pairs closer than ``max_distance`` matter to step 3, so farther points get
    ``inf`` and index -1 (a bounding-box prefilter and a bounded KD-tree query keep this
    cheap).
    """
    pts = np.asarray(points_xy, dtype=np.float64)
    dist = np.full(len(pts), np.inf)
    idx = np.full(len(pts), -1, dtype=np.int64)
    poses = np.asarray(poses_xy, dtype=np.float64)
    if len(pts) == 0 or len(poses) == 0:
        return dist, idx
    lo = poses.min(axis=0) - max_distance
    hi = poses.max(axis=0) + max_distance
    near = np.flatnonzero(
        (pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1]) & (pts[:, 1] <= hi[1])
    )
    if len(near) == 0:
        return dist, idx
    d, i = cKDTree(poses).query(pts[near], k=1, distance_upper_bound=max_distance)
    found = np.isfinite(d)
    dist[near[found]] = d[found]
    idx[near[found]] = i[found]
    return dist, idx


def ring_centres(
    points: np.ndarray,
    bounds: np.ndarray,
    pose_dist: np.ndarray,
    origin_center: np.ndarray,
    height_filter_threshold: float,
    distance_filter_threshold: float,
    max_pcd2gnss_distance: float,
) -> np.ndarray:
    """Centre point index per ring (method step 3), -1 where the ring has none.

    ``points`` (n, 3) are sorted by ring (``bounds`` gives the blocks) and ``pose_dist`` (n,)
    is each point's planar distance to its nearest future pose.  ``prev`` starts at the
    front-axle centre; a ring's candidates satisfy z - prev.z < height_filter_threshold and
    |p.xy| - |prev.xy| > distance_filter_threshold; the candidate nearest to a pose is the
    centre if that distance is below max_pcd2gnss_distance, and becomes ``prev``.
    """
    pts = np.asarray(points, dtype=np.float64)
    n_rings = len(bounds) - 1
    centre = np.full(n_rings, -1, dtype=np.int64)
    if len(pts) == 0:
        return centre
    rxy = np.hypot(pts[:, 0], pts[:, 1])
    prev_z = float(origin_center[2])
    prev_r = float(np.hypot(origin_center[0], origin_center[1]))
    # Only points that can ever be a centre take part in the loop.
    close = np.asarray(pose_dist) < max_pcd2gnss_distance
    for r in range(n_rings):
        a, b = int(bounds[r]), int(bounds[r + 1])
        if a == b:
            continue
        sl = slice(a, b)
        cand = close[sl] & (pts[sl, 2] - prev_z < height_filter_threshold) & (
            rxy[sl] - prev_r > distance_filter_threshold
        )
        if not cand.any():
            continue
        j = a + int(np.argmin(np.where(cand, pose_dist[sl], np.inf)))
        centre[r] = j
        prev_z, prev_r = pts[j, 2], rxy[j]
    return centre


# --------------------------------------------------------------------------------------
# 4. wheel points
# --------------------------------------------------------------------------------------
def wheel_targets(
    centre_xy: np.ndarray, heading: np.ndarray, track_width: float
) -> tuple[np.ndarray, np.ndarray]:
    """Wheel targets c +/- (track_width / 2) along h + 90 degrees: (left (R,2), right (R,2))."""
    c = np.asarray(centre_xy, dtype=np.float64).reshape(-1, 2)
    h = np.asarray(heading, dtype=np.float64).reshape(-1)
    side = (track_width / 2.0) * np.stack([np.cos(h + np.pi / 2), np.sin(h + np.pi / 2)], axis=1)
    return c + side, c - side


def wheel_points(
    points: np.ndarray,
    bounds: np.ndarray,
    centre: np.ndarray,
    heading: np.ndarray,
    track_width: float,
    max_center2wheel_distance: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left and right wheel point index per ring (method step 4).

    For each ring with a centre (``centre`` >= 0, ``heading`` in radians per ring), the
    point of the same ring whose azimuth is closest to each target's azimuth.  Returns
    ``left``, ``right`` (n_rings,) indices (-1: none) and ``ok`` (n_rings,): both wheel
    points within max_center2wheel_distance (planar) of the centre.
    """
    pts = np.asarray(points, dtype=np.float64)
    n_rings = len(bounds) - 1
    left = np.full(n_rings, -1, dtype=np.int64)
    right = np.full(n_rings, -1, dtype=np.int64)
    ok = np.zeros(n_rings, dtype=bool)
    rings = np.flatnonzero(centre >= 0)
    if len(rings) == 0:
        return left, right, ok
    c = pts[centre[rings]]
    tl, tr = wheel_targets(c[:, :2], heading[rings], track_width)
    az_l = np.arctan2(tl[:, 1], tl[:, 0])
    az_r = np.arctan2(tr[:, 1], tr[:, 0])
    az = np.arctan2(pts[:, 1], pts[:, 0])
    for k, r in enumerate(rings):
        a, b = int(bounds[r]), int(bounds[r + 1])
        d = az[a:b]
        left[r] = a + int(np.argmin(np.abs((d - az_l[k] + np.pi) % _TWO_PI - np.pi)))
        right[r] = a + int(np.argmin(np.abs((d - az_r[k] + np.pi) % _TWO_PI - np.pi)))
    dl = np.hypot(*(pts[left[rings], :2] - c[:, :2]).T)
    dr = np.hypot(*(pts[right[rings], :2] - c[:, :2]).T)
    ok[rings] = (dl < max_center2wheel_distance) & (dr < max_center2wheel_distance)
    return left, right, ok


# --------------------------------------------------------------------------------------
# 5. occlusion
# --------------------------------------------------------------------------------------
def occluded_rings(
    uv: np.ndarray,
    point_ring: np.ndarray,
    wheel_uv: np.ndarray,
    wheel_ring: np.ndarray,
    occlusion_filter_pixel_threshold: float,
    point_range: np.ndarray | None = None,
    wheel_range: np.ndarray | None = None,
    range_margin: float | None = None,
) -> np.ndarray:
    """Whether each queried ring has an occluded wheel point (method step 5).

    ``uv`` (n, 2) pixels of the scan's points (NaN: not projected) and ``point_ring`` (n,)
    their rings; ``wheel_uv`` (R, 2, 2) the left and right wheel pixels of the queried
    rings ``wheel_ring`` (R,).  A wheel point w of ring r is occluded when a point of a
    nearer ring (index < r) has |u - u_w| < threshold and v < v_w.  A wheel point that is
    not projected (behind the camera) cannot be judged and counts as not occluded.

    Extension (off unless ``range_margin`` is given, with ``point_range`` (n,) and
    ``wheel_range`` (R, 2) planar ranges): a point whose planar range is more than
    ``range_margin`` below the wheel point's also counts as nearer, whatever its ring.
    The ring index stands for "nearer" only while every beam reaches the ground in ring
    order; a dense lidar mounted barely above the camera (KITTI's HDL-64E) sees the road
    under a car ahead with low beams and hits the car's rear only with higher ones.
    Returns (R,) bool.
    """
    uv = np.asarray(uv, dtype=np.float64)
    wheel_uv = np.asarray(wheel_uv, dtype=np.float64).reshape(-1, 2, 2)
    wheel_ring = np.asarray(wheel_ring, dtype=np.int64)
    out = np.zeros(len(wheel_ring), dtype=bool)
    thr = float(occlusion_filter_pixel_threshold)
    if len(wheel_ring) == 0 or thr <= 0:
        return out
    by_range = range_margin is not None
    if by_range and (point_range is None or wheel_range is None):
        raise ValueError("point_range, wheel_range: required with range_margin")
    good = np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1])
    if not by_range:
        good &= point_ring < wheel_ring.max()
    wu = wheel_uv[..., 0]
    umin, umax = np.nanmin(wu, initial=np.inf), np.nanmax(wu, initial=-np.inf)
    good &= (uv[:, 0] > umin - thr) & (uv[:, 0] < umax + thr)
    sel = np.flatnonzero(good)
    order = np.argsort(uv[sel, 0], kind="stable")
    su = uv[sel[order], 0]
    sv = uv[sel[order], 1]
    sr = np.asarray(point_ring)[sel[order]]
    q_u = wheel_uv[..., 0].reshape(-1)
    q_v = wheel_uv[..., 1].reshape(-1)
    q_r = np.repeat(wheel_ring, 2)
    if by_range:
        sd = np.asarray(point_range, dtype=np.float64)[sel[order]]
        q_d = np.asarray(wheel_range, dtype=np.float64).reshape(-1) - float(range_margin)
    lo = np.searchsorted(su, q_u - thr, side="right")  # strict |u - u_w| < thr
    hi = np.searchsorted(su, q_u + thr, side="left")
    hit = np.zeros(len(q_u), dtype=bool)
    for q in np.flatnonzero(np.isfinite(q_u) & np.isfinite(q_v) & (hi > lo)):
        a, b = lo[q], hi[q]
        nearer = sr[a:b] < q_r[q]
        if by_range:
            nearer |= sd[a:b] < q_d[q]
        hit[q] = bool(np.any(nearer & (sv[a:b] < q_v[q])))
    return hit.reshape(-1, 2).any(axis=1)


def apply_occlusion_policy(occluded: np.ndarray, policy: str) -> np.ndarray:
    """Which of the (near-to-far ordered) candidate rings survive step 5.

    ``"stop"``: stop at the first occluded ring, dropping it and every farther ring (the
    released implementation).  ``"discard"``: drop only the occluded rings (the paper).
    """
    occ = np.asarray(occluded, dtype=bool)
    if policy == "discard":
        return ~occ
    if policy == "stop":
        keep = np.ones(len(occ), dtype=bool)
        first = np.flatnonzero(occ)
        if len(first):
            keep[first[0]:] = False
        return keep
    raise ValueError(f"occlusion_policy: must be one of {OCCLUSION_POLICIES}, got {policy!r}")


# --------------------------------------------------------------------------------------
# 6. trajectory mask
# --------------------------------------------------------------------------------------
def trajectory_polygon(
    left_origin: np.ndarray,
    right_origin: np.ndarray,
    left_points: np.ndarray,
    right_points: np.ndarray,
) -> np.ndarray:
    """Polygon (P, 3) in the lidar frame: left origin wheel, left wheel points near->far,
    right wheel points far->near, right origin wheel."""
    lp = np.asarray(left_points, dtype=np.float64).reshape(-1, 3)
    rp = np.asarray(right_points, dtype=np.float64).reshape(-1, 3)
    return np.concatenate(
        [np.reshape(left_origin, (1, 3)), lp, rp[::-1], np.reshape(right_origin, (1, 3))], axis=0
    )


def _clip_near(cam: np.ndarray, near: float) -> np.ndarray:
    """Clip a closed polygon (camera frame, (P, 3)) to depth >= near (Sutherland-Hodgman)."""
    inside = cam[:, 2] >= near
    if inside.all():
        return cam
    nxt = np.roll(cam, -1, axis=0)
    nxt_in = np.roll(inside, -1)
    denom = nxt[:, 2] - cam[:, 2]
    t = np.where(denom != 0, (near - cam[:, 2]) / np.where(denom != 0, denom, 1.0), 0.0)
    cross = cam + t[:, None] * (nxt - cam)
    pts = np.stack([cam, cross], axis=1).reshape(-1, 3)
    emit = np.stack([inside, inside != nxt_in], axis=1).reshape(-1)
    return pts[emit]


def project_polygon(polygon: np.ndarray, K: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Pixels (P', 2) of a closed lidar-frame polygon, clipped at 5 cm in front of the
    camera first, so that a vertex behind the camera bends the outline correctly instead of
    being dropped.  Fewer than 3 vertices left: (0, 2)."""
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 3)
    if len(poly) < 3:
        return np.zeros((0, 2))
    cam = _clip_near(transform_points(extrinsics, poly), 0.05)
    if len(cam) < 3:
        return np.zeros((0, 2))
    p = cam @ np.asarray(K, dtype=np.float64).T
    return p[:, :2] / p[:, 2:3]


def polygon_mask(
    polygon: np.ndarray, K: np.ndarray, extrinsics: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """Project a lidar-frame polygon (see :func:`project_polygon`) and fill it: (H, W) bool."""
    return fill_polygon(project_polygon(polygon, K, extrinsics), shape)


def fill_polygon(uv: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Fill a pixel polygon (P, 2) with cv2.fillPoly: (H, W) bool."""
    h, w = int(shape[0]), int(shape[1])
    mask = np.zeros((h, w), dtype=np.uint8)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(uv) >= 3:
        lim = 4.0 * max(h, w) + 1e4  # keep cv2's fixed-point arithmetic in range
        cv2.fillPoly(mask, [np.round(np.clip(uv, -lim, lim)).astype(np.int32)], 1)
    return mask.astype(bool)


# --------------------------------------------------------------------------------------
# frame level
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trajectory:
    """Steps 1-6 of one frame.  Per-point arrays are aligned with ``frame.scan.points``;
    per-ring arrays ``ring`` .. ``right_index`` hold the kept rings, near to far."""

    pose: np.ndarray  # (3,) the frame's lat, lon (deg), azimuth (deg, gnss_heading_offset applied)
    poses_xy: np.ndarray  # (M, 2) future poses, lidar frame
    poses_heading: np.ndarray  # (M,) radians, CCW from lidar +x
    ring: np.ndarray  # (R,) int kept ring indices, near -> far
    center: np.ndarray  # (R, 3)
    left: np.ndarray  # (R, 3) left wheel points
    right: np.ndarray  # (R, 3) right wheel points
    heading: np.ndarray  # (R,) radians, heading of the pose matched to each centre
    center_index: np.ndarray  # (R,) indices into frame.scan.points
    left_index: np.ndarray
    right_index: np.ndarray
    ring_status: np.ndarray  # (n_rings,) RingStatus codes
    candidate_center: np.ndarray  # (n_rings, 3) step-3 centre of every ring, NaN: none
    polygon: np.ndarray  # (P, 3) trajectory polygon, lidar frame ((0, 3) when empty)
    polygon_uv: np.ndarray  # (P', 2) its outline in pixels (near-clipped; (0, 2) when empty)
    mask: np.ndarray  # (H, W) bool trajectory mask
    finite: np.ndarray  # (N,) bool: x, y, z finite
    fov: np.ndarray  # (N,) bool: finite and inside lidar_fov
    uv: np.ndarray  # (N, 2) pixels of fov points (NaN: outside fov / behind camera)
    origin_left: np.ndarray  # (3,) left origin wheel
    origin_right: np.ndarray  # (3,) right origin wheel
    n_nonfinite: int  # points dropped for NaN / inf coordinates

    @property
    def empty(self) -> bool:
        return len(self.ring) == 0

    def __len__(self) -> int:
        return len(self.ring)


def _check_inputs(frame: Frame, cfg: LabelerConfig) -> None:
    if not isinstance(frame, Frame):
        raise TypeError(f"frame: expected labeler.frame.Frame, got {type(frame).__name__}")
    if not isinstance(cfg, LabelerConfig):
        raise TypeError(f"cfg: expected labeler.config.LabelerConfig, got {type(cfg).__name__}")


def fit_trajectory(
    frame: Frame,
    cfg: LabelerConfig,
    occlusion_range_margin: float | None = None,
    timings: dict | None = None,
) -> Trajectory:
    """Method steps 1-6 for one frame.  An empty trajectory (no ring kept) gives an empty
    mask; it is never an error.

    ``occlusion_range_margin`` (m, default off = the method): also count points more than
    this much nearer (planar range) than a wheel point as possible occluders, whatever
    their ring (see :func:`occluded_rings`).  ``timings``: a dict that receives seconds per
    stage ("1 poses", "2 fov", ...), for benchmarks.
    """
    _check_inputs(frame, cfg)
    sw = _Stopwatch(timings)
    scan, calib = frame.scan, frame.calib
    n, n_rings = len(scan.points), scan.n_rings
    shape = (frame.height, frame.width)

    azimuth = frame.poses.azimuth - cfg.gnss_heading_offset
    poses_xy, poses_heading = future_poses_lidar(
        frame.poses.lat, frame.poses.lon, azimuth, calib.gnss2lidar, cfg.trajectory_length,
    )
    sw.lap("1 poses")

    finite = finite_mask(scan.points)
    fov = finite & fov_mask(scan.points, cfg.lidar_fov)
    sel = np.flatnonzero(fov)
    ring_sel = scan.ring[sel]
    if len(sel) and np.any(ring_sel[1:] < ring_sel[:-1]):
        sel = sel[np.argsort(ring_sel, kind="stable")]  # ring-sorted working set
    pts = scan.points[sel]
    ring_w = scan.ring[sel].astype(np.int64)
    bounds = ring_bounds(ring_w, n_rings)

    uv_w, _ = project_points(pts, calib.K, calib.extrinsics)
    uv = np.full((n, 2), np.nan)
    uv[sel] = uv_w
    sw.lap("2 fov+project")

    # 3. centres
    pose_dist, pose_idx = nearest_pose(pts[:, :2], poses_xy, cfg.max_pcd2gnss_distance)
    centre = ring_centres(
        pts, bounds, pose_dist, frame.origin.center, cfg.height_filter_threshold,
        cfg.distance_filter_threshold, cfg.max_pcd2gnss_distance,
    )
    has_c = centre >= 0
    heading = np.full(n_rings, np.nan)
    heading[has_c] = poses_heading[pose_idx[centre[has_c]]]
    candidate = np.full((n_rings, 3), np.nan)
    candidate[has_c] = pts[centre[has_c]]
    sw.lap("3 centres")

    # 4. wheels
    left, right, wheel_ok = wheel_points(
        pts, bounds, centre, heading, cfg.track_width, cfg.max_center2wheel_distance
    )
    status = np.full(n_rings, RingStatus.NO_CENTRE, dtype=np.int8)
    status[has_c & ~wheel_ok] = RingStatus.WHEEL_FAR
    sw.lap("4 wheels")

    # 5. occlusion (candidate rings near -> far)
    cand_rings = np.flatnonzero(wheel_ok)
    wheel_uv = np.stack([uv_w[left[cand_rings]], uv_w[right[cand_rings]]], axis=1)
    if occlusion_range_margin is None:
        occlusion_range_margin = cfg.occlusion_range_margin
    if occlusion_range_margin is None:
        occ = occluded_rings(
            uv_w, ring_w, wheel_uv, cand_rings, cfg.occlusion_filter_pixel_threshold
        )
    else:
        rxy = np.hypot(pts[:, 0], pts[:, 1])
        occ = occluded_rings(
            uv_w, ring_w, wheel_uv, cand_rings, cfg.occlusion_filter_pixel_threshold,
            point_range=rxy,
            wheel_range=np.stack([rxy[left[cand_rings]], rxy[right[cand_rings]]], axis=1),
            range_margin=float(occlusion_range_margin),
        )
    keep = apply_occlusion_policy(occ, cfg.occlusion_policy)
    status[cand_rings[occ]] = RingStatus.OCCLUDED
    status[cand_rings[~keep & ~occ]] = RingStatus.BEYOND_STOP
    kept = cand_rings[keep]
    status[kept] = RingStatus.KEPT
    sw.lap("5 occlusion")

    # 6. mask
    origin_l = np.asarray(frame.origin.left_wheel, dtype=np.float64)
    origin_r = np.asarray(frame.origin.right_wheel, dtype=np.float64)
    if len(kept):
        polygon = trajectory_polygon(origin_l, origin_r, pts[left[kept]], pts[right[kept]])
        polygon_uv = project_polygon(polygon, calib.K, calib.extrinsics)
        mask = fill_polygon(polygon_uv, shape)
    else:
        polygon = np.zeros((0, 3))
        polygon_uv = np.zeros((0, 2))
        mask = np.zeros(shape, dtype=bool)
    sw.lap("6 mask")

    pose = (np.array([frame.poses.lat[0], frame.poses.lon[0], azimuth[0]], float) if len(azimuth)
            else np.full(3, np.nan))
    return Trajectory(
        pose=pose,
        poses_xy=poses_xy,
        poses_heading=poses_heading,
        ring=kept.astype(np.int64),
        center=pts[centre[kept]],
        left=pts[left[kept]],
        right=pts[right[kept]],
        heading=heading[kept],
        center_index=sel[centre[kept]],
        left_index=sel[left[kept]],
        right_index=sel[right[kept]],
        ring_status=status,
        candidate_center=candidate,
        polygon=polygon,
        polygon_uv=polygon_uv,
        mask=mask,
        finite=finite,
        fov=fov,
        uv=uv,
        origin_left=origin_l,
        origin_right=origin_r,
        n_nonfinite=int(n - finite.sum()),
    )
