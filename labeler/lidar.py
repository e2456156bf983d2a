"""Method steps 7-10: height label, gradient label, lidar label per point and per pixel.

Pure functions underneath (arrays in, arrays out, the paper's names); :func:`lidar_labels`
is the frame-level entry point.  Unknown is NaN everywhere, kept distinct from 0.

Per-pixel interpolation (steps 9-10) is linear inside the triangles of a triangulation of
the projected points.  Two triangulations are offered:

* ``"rings"`` (default): the ring ladder.  A scan's rings are curves across the image;
  consecutive labelled rings, each ordered by u, are zipped into a strip of triangles (and
  the two origin wheel points form the strip below the nearest ring).  It is O(n) after a
  sort and follows the scan's own structure, so it never bridges non-neighbouring rings.
* ``"delaunay"``: scipy's Delaunay triangulation; its outline is the convex hull.  It costs
  tens of milliseconds for the ~10^4 points of a frame, too slow for the per-frame budget;
  kept for comparison and for points without rings.

Either way the triangles are rasterized here, vectorized (no loop over triangles or
pixels): each triangle's scanlines (rows, or columns for tall thin triangles), each
scanline's span of pixel centres, and the label as the triangle's affine function of
(u, v), which is its barycentric interpolation.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable

import cv2
import numpy as np

from roadtrace.core.components import LIDAR_COMPONENTS, parse_components

from .config import LabelerConfig
from .frame import Frame
from .trajectory import Trajectory, _Stopwatch

__all__ = [
    "LidarLabels",
    "height_label",
    "gradient_label",
    "ring_walk",
    "lateral_offset",
    "combine_labels",
    "ring_ladder_triangles",
    "delaunay_triangles",
    "rasterize_triangles",
    "beyond_range_cut",
    "obstacle_points",
    "upright_points",
    "pixel_label",
    "point_pixel_label",
    "kept_ring_points",
    "lidar_labels",
    "with_pixel_label",
]

_TWO_PI = 2.0 * np.pi


# --------------------------------------------------------------------------------------
# 7. height label
# --------------------------------------------------------------------------------------
def height_label(
    z: np.ndarray,
    rng: np.ndarray,
    z_c: np.ndarray,
    rng_c: np.ndarray,
    height_label_std: float,
    max_radial_dist: float,
    downward_tolerance: float | None = None,
) -> np.ndarray:
    """l_h = exp(-H^2 / sigma_H^2), H = max(z - z_c, 0); 0 where |range - range_c| > max.

    All arguments broadcast per point: ``z``, ``rng`` (3-D range) of the point and
    ``z_c``, ``rng_c`` of its ring's centre.

    ``downward_tolerance`` t (an extension, the paper's off-road future work; None = the
    method): points more than t below their ring's centre count too, H = max(z - z_c, 0) +
    max(z_c - z - t, 0), so ditches and fields lower than the road stop looking like road
    (t absorbs the crossfall and the ruts).
    """
    dz = np.asarray(z, float) - z_c
    H = np.maximum(dz, 0.0)
    if downward_tolerance is not None:
        H = H + np.maximum(-dz - downward_tolerance, 0.0)
    l_h = np.exp(-(H * H) / (height_label_std * height_label_std))
    return np.where(np.abs(np.asarray(rng, float) - rng_c) > max_radial_dist, 0.0, l_h)


# --------------------------------------------------------------------------------------
# 8. gradient label
# --------------------------------------------------------------------------------------
def ring_walk(points: np.ndarray, group: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 8's walks out from each ring's centre: ``points`` (n, 3), ``group`` (n,) the ring of
    each point, ``centre`` (R, 3).  phi = (atan2(y, x) - atan2(y_c, x_c)) mod 2 pi; returns
    (right (n,) bool: phi > pi, the right walk; walk (n,) the distance along its walk from the
    centre, radians in [0, pi])."""
    pts = np.asarray(points, dtype=np.float64)
    centre = np.asarray(centre, dtype=np.float64).reshape(-1, 3)
    az_c = np.arctan2(centre[:, 1], centre[:, 0])
    phi = (np.arctan2(pts[:, 1], pts[:, 0]) - az_c[np.asarray(group, np.int64)]) % _TWO_PI
    right = phi > np.pi
    return right, np.where(right, _TWO_PI - phi, phi)


def lateral_offset(points: np.ndarray, group: np.ndarray, centre: np.ndarray,
                   heading: np.ndarray) -> np.ndarray:
    """(n,) each point's offset from its ring's centre across the road: along the normal of
    the heading (radians, (R,)) matched to that centre, positive to the left."""
    pts = np.asarray(points, dtype=np.float64)
    grp = np.asarray(group, np.int64)
    centre = np.asarray(centre, dtype=np.float64).reshape(-1, 3)
    heading = np.asarray(heading, dtype=np.float64)
    normal = np.stack([np.cos(heading + np.pi / 2), np.sin(heading + np.pi / 2)], 1)
    return np.einsum("ij,ij->i", pts[:, :2] - centre[grp, :2], normal[grp])


def gradient_label(
    points: np.ndarray,
    group: np.ndarray,
    centre: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    gradient_label_std: float,
    threshold: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Sum of thresholded gradients G and l_g = exp(-G^2 / sigma_G^2) (method step 8).

    ``points`` (n, 3) of the labelled rings, ``group`` (n,) in [0, R) the ring each point
    belongs to; ``centre``, ``left``, ``right`` (R, 3) its trajectory points.  Per ring,
    phi = (atan2(y, x) - atan2(y_c, x_c)) mod 2 pi; the left walk goes out from the centre
    with increasing phi over phi in [0, pi], the right walk with decreasing phi over
    (pi, 2 pi).  dz_j is the step into point j from its predecessor on the walk (the centre
    for the first).  eps = max(0, largest dz between the right and left wheel points) (0
    with ``threshold=False``); g_j = dz_j if dz_j >= eps else 0; G_i = cumulative g from the
    centre out to i.  Returns (l_g (n,), eps (R,)).
    """
    pts = np.asarray(points, dtype=np.float64)
    g_idx = np.asarray(group, dtype=np.int64)
    centre = np.asarray(centre, dtype=np.float64).reshape(-1, 3)
    R = len(centre)
    eps = np.zeros(R)
    if len(pts) == 0:
        return np.zeros(0), eps
    az_c = np.arctan2(centre[:, 1], centre[:, 0])

    def rel(p):  # signed azimuth of each ring's point p relative to its centre, [-pi, pi)
        return (np.arctan2(p[:, 1], p[:, 0]) - az_c + np.pi) % _TWO_PI - np.pi

    right_side, walk = ring_walk(pts, g_idx, centre)  # walk: distance along it, [0, pi]
    order = np.argsort(g_idx * 8.0 + right_side * 4.0 + walk, kind="stable")
    z = pts[order, 2]
    grp = g_idx[order]
    run = grp * 2 + right_side[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = run[1:] != run[:-1]
    z_prev = np.empty_like(z)
    z_prev[1:] = z[:-1]
    z_prev[first] = centre[grp[first], 2]
    dz = z - z_prev

    if threshold:
        delta = np.where(right_side[order], -walk[order], walk[order])  # signed, (-pi, pi]
        d_l = rel(np.asarray(left, float).reshape(-1, 3))
        d_r = rel(np.asarray(right, float).reshape(-1, 3))
        lo = np.minimum(np.minimum(d_l, d_r), 0.0)
        hi = np.maximum(np.maximum(d_l, d_r), 0.0)
        between = (delta >= lo[grp] - 1e-12) & (delta <= hi[grp] + 1e-12)
        np.maximum.at(eps, grp[between], dz[between])  # eps starts at 0: the clamp
    g = np.where(dz >= eps[grp], dz, 0.0)
    cs = np.cumsum(g)
    start = np.flatnonzero(first)
    base = np.repeat(cs[start] - g[start], np.diff(np.append(start, len(g))))
    G = cs - base
    l_g = np.empty(len(pts))
    l_g[order] = np.exp(-(G * G) / (gradient_label_std * gradient_label_std))
    return l_g, eps


def combine_labels(labels: Iterable[np.ndarray]) -> np.ndarray:
    """Mean of the given per-point labels where all are known (NaN otherwise)."""
    stack = np.stack([np.asarray(a, dtype=np.float64) for a in labels], axis=0)
    return stack.mean(axis=0)  # NaN propagates: known only where every label is known


# --------------------------------------------------------------------------------------
# 9-10. per pixel
# --------------------------------------------------------------------------------------
def ring_ladder_triangles(uv: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Triangulate projected points ring by ring: (T, 3) indices into ``uv``.

    Consecutive distinct ring values (ascending) are zipped: both rings' points ordered by
    u are merged; each step along the merged order advances one ring and makes the triangle
    (previous point of that ring, the new point, the latest point of the other ring); a
    leading run before the other ring's first point fans to that first point.  Every
    consecutive pair of a ring is an edge of one triangle per neighbouring strip.
    """
    uv = np.asarray(uv, dtype=np.float64)
    ring = np.asarray(ring)
    ok = np.flatnonzero(np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1]))
    if len(ok) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    levels, rank = np.unique(ring[ok], return_inverse=True)
    K = len(levels)
    if K < 2:
        return np.zeros((0, 3), dtype=np.int64)
    a_sel = ok[rank < K - 1]
    b_sel = ok[rank > 0]
    member = np.concatenate([a_sel, b_sel])
    pair = np.concatenate([rank[rank < K - 1], rank[rank > 0] - 1])
    is_b = np.concatenate([np.zeros(len(a_sel), bool), np.ones(len(b_sel), bool)])
    u = np.clip(uv[member, 0], -1e6, 1e6)
    order = np.argsort(pair * 4e6 + (u + 2e6), kind="stable")
    member, pair, is_b = member[order], pair[order], is_b[order]
    n = len(member)
    pos = np.arange(n)
    last_a = np.maximum.accumulate(np.where(~is_b, pos, -1))
    last_b = np.maximum.accumulate(np.where(is_b, pos, -1))
    nxt_a = np.minimum.accumulate(np.where(~is_b, pos, n)[::-1])[::-1]
    nxt_b = np.minimum.accumulate(np.where(is_b, pos, n)[::-1])[::-1]
    start = np.ones(n, dtype=bool)
    start[1:] = pair[1:] != pair[:-1]
    gstart = np.maximum.accumulate(np.where(start, pos, 0))
    first_a = nxt_a[gstart]
    first_b = nxt_b[gstart]

    i = pos[~start]  # every step after a strip's first element
    prev_same = np.where(is_b[i], last_b[i - 1], last_a[i - 1])
    other_last = np.where(is_b[i], last_a[i - 1], last_b[i - 1])
    other_first = np.where(is_b[i], first_a[i], first_b[i])
    same_ok = (prev_same >= 0) & (prev_same >= gstart[i])
    other = np.where((other_last >= 0) & (other_last >= gstart[i]), other_last, other_first)
    other_ok = (other < n) & (pair[np.minimum(other, n - 1)] == pair[i])
    use = same_ok & other_ok
    tri = np.stack([prev_same[use], i[use], other[use]], axis=1)
    return member[tri]


def delaunay_triangles(uv: np.ndarray) -> np.ndarray:
    """Delaunay triangulation of the finite projected points: (T, 3) indices into ``uv``."""
    from scipy.spatial import Delaunay, QhullError

    uv = np.asarray(uv, dtype=np.float64)
    ok = np.flatnonzero(np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1]))
    if len(ok) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    try:
        tri = Delaunay(uv[ok]).simplices
    except QhullError:  # all points collinear or coincident
        return np.zeros((0, 3), dtype=np.int64)
    return ok[tri]


def _spans(x0, x1, x2, y0, y1, y2, ax, ay, c0, n_lines: int, n_along: int):
    """Scanline spans of triangles given as 1-D vertex arrays (x along the scanline, y the
    scanline coordinate) whose value is c0 + ax * x + ay * y.

    Scanlines are the integers y in [0, n_lines); spans are clipped to [0, n_along).
    Returns per span: line y, first index xl, pixel count, value at xl, slope along x.
    """
    # sort each triangle's vertices by y (a three-element sorting network)
    for (xa, ya, xb, yb) in ((0, 0, 1, 1), (1, 1, 2, 2), (0, 0, 1, 1)):
        X, Y = [x0, x1, x2], [y0, y1, y2]
        m = Y[yb] < Y[ya]
        X[xa], X[xb] = np.where(m, X[xb], X[xa]), np.where(m, X[xa], X[xb])
        Y[ya], Y[yb] = np.where(m, Y[yb], Y[ya]), np.where(m, Y[ya], Y[yb])
        x0, x1, x2 = X
        y0, y1, y2 = Y
    y_lo = np.maximum(np.ceil(y0), 0).astype(np.int64)
    y_hi = np.minimum(np.floor(y2), n_lines - 1).astype(np.int64)
    nrow = np.maximum(y_hi - y_lo + 1, 0)

    def line(xa, ya, xb, yb):  # x = A + s * y along an edge (s = 0 for a flat edge)
        dy = yb - ya
        s = np.where(dy != 0, (xb - xa) / np.where(dy != 0, dy, 1.0), 0.0)
        return xa - s * ya, s

    A02, s02 = line(x0, y0, x2, y2)
    A01, s01 = line(x0, y0, x1, y1)
    A12, s12 = line(x1, y1, x2, y2)
    t1 = np.where(y2 == y1, np.inf, y1)  # short edge 0-1 below this y, 1-2 from it on
    tr = np.repeat(np.arange(len(x0)), nrow)
    yi = np.arange(len(tr)) - np.repeat(np.cumsum(nrow) - nrow - y_lo, nrow)
    y = yi.astype(np.float64)
    xa = A02[tr] + s02[tr] * y
    upper = y < t1[tr]
    xb = np.where(upper, A01[tr] + s01[tr] * y, A12[tr] + s12[tr] * y)
    lo = np.minimum(xa, xb)
    lo -= 1e-9
    np.ceil(lo, out=lo)
    np.maximum(xb, xa, out=xb)
    xb += 1e-9
    np.floor(xb, out=xb)
    np.minimum(xb, n_along - 1, out=xb)
    np.maximum(lo, 0, out=lo)
    xl = lo.astype(np.int64)
    cnt = xb.astype(np.int64) - xl + 1
    np.maximum(cnt, 0, out=cnt)
    ax_t = ax[tr]
    start_val = c0[tr] + ay[tr] * y + ax_t * lo
    return yi, xl, cnt, start_val, ax_t


_ARANGE = np.arange(0, dtype=np.int32)


def _arange32(n: int) -> np.ndarray:
    """A read-only view of 0..n-1 (int32) from a cached buffer (no allocation per call)."""
    global _ARANGE
    if len(_ARANGE) < n:
        _ARANGE = np.arange(max(n, 2 * len(_ARANGE)), dtype=np.int32)
        _ARANGE.flags.writeable = False
    return _ARANGE[:n]


def rasterize_triangles(
    uv: np.ndarray, values: np.ndarray, triangles: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """Linear (barycentric) interpolation of ``values`` inside ``triangles``, per pixel.

    Pixel (row y, column x) has its centre at (u, v) = (x, y); a pixel centre inside or on
    a triangle takes the triangle's affine interpolant (the barycentric combination of its
    vertex values).  Each triangle is scanned along rows or along columns, whichever gives
    it fewer spans (the ring ladder's near strips are tall and thin, its far strips flat
    and wide).  Returns (H, W) float32, NaN where no triangle covers the pixel centre.
    """
    H, W = int(shape[0]), int(shape[1])
    out = np.full(H * W, np.nan, dtype=np.float32)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(tri) == 0:
        return out.reshape(H, W)
    uv = np.asarray(uv, dtype=np.float64)
    vals = np.asarray(values, dtype=np.float64)
    i0, i1, i2 = tri[:, 0], tri[:, 1], tri[:, 2]
    u0, u1, u2 = uv[i0, 0], uv[i1, 0], uv[i2, 0]
    v0, v1, v2 = uv[i0, 1], uv[i1, 1], uv[i2, 1]
    f0, f1, f2 = vals[i0], vals[i1], vals[i2]
    umin, umax = np.minimum(np.minimum(u0, u1), u2), np.maximum(np.maximum(u0, u1), u2)
    vmin, vmax = np.minimum(np.minimum(v0, v1), v2), np.maximum(np.maximum(v0, v1), v2)
    det = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
    # scanlines crossing each triangle along rows / along columns (pixel centres inside its box)
    rows = np.minimum(np.floor(vmax), H - 1) - np.maximum(np.ceil(vmin), 0)
    cols = np.minimum(np.floor(umax), W - 1) - np.maximum(np.ceil(umin), 0)
    ok = (np.abs(det) > 1e-9) & (rows >= 0) & (cols >= 0) & np.isfinite(f0 + f1 + f2)
    # the interpolant on each triangle: f = c0 + a * u + b * v
    with np.errstate(divide="ignore", invalid="ignore"):
        a = ((f1 - f0) * (v2 - v0) - (f2 - f0) * (v1 - v0)) / det
        b = ((u1 - u0) * (f2 - f0) - (u2 - u0) * (f1 - f0)) / det
    c0 = f0 - a * u0 - b * v0
    by_cols = cols < rows  # per triangle: scanlines across its shorter extent
    for along_cols in (False, True):
        sel = np.flatnonzero(ok & (by_cols == along_cols))
        if len(sel) == 0:
            continue
        U = (u0[sel], u1[sel], u2[sel])
        V = (v0[sel], v1[sel], v2[sel])
        if along_cols:  # scanlines are columns: u is the line coordinate, v runs along it
            line_i, xl, cnt, start, slope = _spans(*V, *U, b[sel], a[sel], c0[sel], W, H)
            base, step = xl * W + line_i, W
        else:
            line_i, xl, cnt, start, slope = _spans(*U, *V, a[sel], b[sel], c0[sel], H, W)
            base, step = line_i * W + xl, 1
        nz = cnt > 0
        cnt, base, start, slope = cnt[nz], base[nz], start[nz], slope[nz]
        if len(cnt) == 0:
            continue
        offs = np.cumsum(cnt) - cnt
        # per pixel: k = index within its span; value start + slope * k; index base + step * k
        k = np.repeat(offs.astype(np.int32), cnt)
        np.subtract(_arange32(len(k)), k, out=k)
        val = np.repeat(slope.astype(np.float32), cnt)
        np.multiply(val, k, out=val, casting="unsafe")
        val += np.repeat(start.astype(np.float32), cnt)
        idx = np.repeat(base.astype(np.int32), cnt)
        if step != 1:
            k *= np.int32(step)
        idx += k
        out[idx] = val
    return out.reshape(H, W)


def beyond_range_cut(label: np.ndarray, sure: float = 0.999) -> np.ndarray:
    """Unknown (NaN) above the highest row holding a value >= ``sure`` (the farthest sure
    road); everything unknown when no row holds one.  Returns a new array."""
    out = np.array(label, dtype=np.float32, copy=True)
    rows = np.flatnonzero((out >= sure).any(axis=1))
    top = rows[0] if len(rows) else out.shape[0]
    out[:top] = np.nan
    return out


def road_height(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The road's height (n,) under ``points`` (n, 3): the kept rings' centres ``centre``
    (R, 3, near to far), linear in planar range between them (held past the nearest and the
    farthest).  NaN without centres."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(centre, dtype=np.float64).reshape(-1, 3)
    if len(c) == 0:
        return np.full(len(pts), np.nan)
    cr = np.hypot(c[:, 0], c[:, 1])
    order = np.argsort(cr, kind="stable")
    return np.interp(np.hypot(pts[:, 0], pts[:, 1]), cr[order], c[order, 2])


def road_feet(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``points`` (n, 3) dropped onto the road: the same x, y at :func:`road_height`."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.column_stack([pts[:, :2], road_height(pts, centre)])


def _longest_edges(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Each triangle's longest edge in 3-D: (T,) for ``triangles`` (T, 3) into ``points``."""
    p = points[triangles]
    return np.linalg.norm(p - p[:, [1, 2, 0]], axis=2).max(axis=1)


def obstacle_points(points: np.ndarray, centre: np.ndarray, height: float) -> np.ndarray:
    """Which ``points`` (n, 3) stand more than ``height`` m above the road
    (:func:`road_height` of the kept rings' centres ``centre``).  Returns (n,) bool; all
    False without centres."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        return pts[:, 2] - road_height(pts, centre) > height


def upright_points(points: np.ndarray, uv: np.ndarray, ring: np.ndarray, max_edge: float) -> np.ndarray:
    """Which of ``points`` (n, 3; pixels ``uv`` (n, 2), scan ``ring`` (n,)) belong to an
    upright surface: a vertex of a ring-ladder triangle whose three edges are all at most
    ``max_edge`` m long in 3-D.  An upright face's rings lie centimetres to decimetres apart,
    the ground's metres apart, so road at a crest that stands above the kept rings' line is
    not taken for a wall.  Returns (n,) bool."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(pts), dtype=bool)
    tri = ring_ladder_triangles(np.asarray(uv, dtype=np.float64).reshape(-1, 2), np.asarray(ring))
    if len(tri):
        out[tri[_longest_edges(pts, tri) <= max_edge].ravel()] = True
    return out


def obstacle_face(points: np.ndarray, ring: np.ndarray, centre: np.ndarray, max_edge: float,
                  K: np.ndarray, extrinsics: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the pixels an upright obstacle covers, from the ground up.

    ``points`` (n, 3) on scan rings ``ring`` (n,) are the obstacle's points (see
    :func:`obstacle_points`); each gets a foot, the road under it (:func:`road_height` of the
    kept centres ``centre``), as one more ring below the lowest, so the strip from the ground
    to the lowest ring on the obstacle is covered too.  Their ring ladder's triangles whose
    3-D edges are all at most ``max_edge`` m are filled: an upright face (its rings lie
    centimetres to decimetres apart), and a foot only under a point at most ``max_edge``
    above the road (a car's back, not a bridge deck).  Fewer than three points: no pixel."""
    from .geometry import project_points

    H, W = int(shape[0]), int(shape[1])
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 3 or len(centre) == 0:
        return np.zeros((H, W), dtype=bool)
    r = np.asarray(ring, dtype=np.int64).reshape(-1)
    p = np.concatenate([pts, road_feet(pts, centre)])
    q, _ = project_points(p, K, extrinsics)
    tri = ring_ladder_triangles(q, np.concatenate([r, np.full(len(r), r.min() - 1)]))
    if len(tri) == 0:
        return np.zeros((H, W), dtype=bool)
    face = rasterize_triangles(q, np.ones(len(q)), tri[_longest_edges(p, tri) <= max_edge], (H, W))
    return np.isfinite(face)


def pixel_label(
    uv: np.ndarray,
    values: np.ndarray,
    shape: tuple[int, int],
    ring: np.ndarray | None = None,
    method: str = "rings",
    sure: float = 0.999,
) -> np.ndarray:
    """Per-pixel label from per-point ``values`` at pixels ``uv`` (method steps 9-10).

    Points with NaN ``uv`` (behind the camera) or NaN ``values`` (unknown) take no part.
    ``method="rings"`` needs ``ring`` (n,) (any ordered level per point, e.g. the scan ring,
    with -1 for the origin wheel points); ``"delaunay"`` ignores it.  Linear inside the
    triangles, NaN outside them, and NaN above the farthest sure row (``sure``).
    Returns (H, W) float32.
    """
    uv = np.asarray(uv, dtype=np.float64)
    vals = np.asarray(values, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv: expected (n, 2) pixel coordinates, got {uv.shape}")
    if vals.shape != (len(uv),):
        raise ValueError(f"values: expected shape ({len(uv)},) to match uv, got {vals.shape}")
    if len(shape) != 2 or min(shape) <= 0:
        raise ValueError(f"shape: expected (H, W) with positive sizes, got {shape}")
    use = np.flatnonzero(np.isfinite(vals) & np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1]))
    if method == "rings":
        if ring is None:
            raise ValueError("ring: required by method='rings' (or use method='delaunay')")
        ring = np.asarray(ring)
        if ring.shape != (len(uv),):
            raise ValueError(f"ring: expected shape ({len(uv)},) to match uv, got {ring.shape}")
        tri = ring_ladder_triangles(uv[use], ring[use])
    elif method == "delaunay":
        tri = delaunay_triangles(uv[use])
    else:
        raise ValueError(f"method: must be 'rings' or 'delaunay', got {method!r}")
    label = rasterize_triangles(uv[use], vals[use], tri, shape)
    return beyond_range_cut(label, sure)


def point_pixel_label(
    traj: Trajectory,
    values: np.ndarray,
    ring: np.ndarray,
    shape: tuple[int, int],
    K: np.ndarray,
    extrinsics: np.ndarray,
    method: str = "rings",
) -> np.ndarray:
    """Pixel label of any per-point label (aligned with the scan: the lidar label, or
    l_h / l_g alone for an ablation): adds the two origin wheel points with label 1.
    Unknown everywhere for an empty trajectory."""
    if traj.empty:
        return np.full(shape, np.nan, dtype=np.float32)
    _, uv, v, r = _ladder_points(traj, values, ring, K, extrinsics)
    return pixel_label(uv, v, shape, ring=r, method=method)


def _ladder_points(traj: Trajectory, values: np.ndarray, ring: np.ndarray, K: np.ndarray,
                   extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What steps 9-10 triangulate: the scan's points with a known value and a pixel, then the
    two origin wheel points (label 1, level -1).  Returns (their scan indices, pixels, values,
    ring levels)."""
    from .geometry import project_points

    vals = np.asarray(values, dtype=np.float64)
    if vals.shape != (len(traj.uv),):
        raise ValueError(f"values: expected shape ({len(traj.uv)},) aligned with the scan, got {vals.shape}")
    known = np.flatnonzero(np.isfinite(vals) & np.isfinite(traj.uv[:, 0]))
    o_uv, _ = project_points(np.stack([traj.origin_left, traj.origin_right]), K, extrinsics)
    uv = np.concatenate([traj.uv[known], o_uv])
    v = np.concatenate([vals[known], [1.0, 1.0]])
    r = np.concatenate([np.asarray(ring)[known].astype(np.int64), [-1, -1]])
    return known, uv, v, r


# --------------------------------------------------------------------------------------
# frame level
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LidarLabels:
    """Steps 7-10 of one frame.  Per-point arrays are aligned with ``frame.scan.points``;
    NaN = unknown (outside the field of view, a dropped point, or a ring not kept)."""

    height: np.ndarray  # (N,) l_h
    gradient: np.ndarray  # (N,) l_g
    lidar: np.ndarray  # (N,) l_lidar: mean of the chosen components
    eps: np.ndarray  # (R,) adaptive gradient threshold per kept ring (traj.ring order)
    pixel: np.ndarray | None  # (H, W) float32 pixel lidar label, NaN = unknown; None: not made yet
    fov: np.ndarray  # (N,) bool, finite and inside lidar_fov
    components: tuple[str, ...]
    n_nonfinite: int

    @property
    def known(self) -> np.ndarray:
        """(H, W) bool: where the pixel label is known."""
        return np.isfinite(self.pixel)




def kept_ring_points(frame: Frame, traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """The points steps 7-8 label: in the field of view, on a kept ring.  Returns (indices
    into ``frame.scan.points``, each one's kept-ring position in ``traj.ring``, 0 = nearest)."""
    ring_pos = np.full(frame.scan.n_rings, -1, dtype=np.int64)
    ring_pos[traj.ring] = np.arange(len(traj.ring))
    sel = np.flatnonzero(traj.fov)
    grp = ring_pos[frame.scan.ring[sel]]
    return sel[grp >= 0], grp[grp >= 0]


def lidar_labels(
    frame: Frame,
    traj: Trajectory,
    cfg: LabelerConfig,
    components: Iterable[str] = LIDAR_COMPONENTS,
    method: str = "rings",
    timings: dict | None = None,
    pixel: bool = True,
) -> LidarLabels:
    """Method steps 7-10 for a frame whose trajectory is ``traj`` (from fit_trajectory).

    ``components`` picks what the lidar label averages: ("height", "gradient") is the
    paper's l_lidar; one of them alone gives the H-only / G-only ablation.  ``method``: the
    triangulation of steps 9-10 ("rings" or "delaunay").  ``timings``: a dict that receives
    seconds per stage, for benchmarks.  ``pixel`` False: steps 7-8 only (``pixel`` None), for
    rules that change the point labels before the one rasterisation, ``with_pixel_label``.
    """
    sw = _Stopwatch(timings)
    comps = parse_components(components, allowed=LIDAR_COMPONENTS)
    if not isinstance(traj, Trajectory):
        raise TypeError(f"traj: expected labeler.trajectory.Trajectory, got {type(traj).__name__}")
    pts = frame.scan.points
    n = len(pts)
    if len(traj.fov) != n:
        raise ValueError(f"traj: made for a scan of {len(traj.fov)} points, frame has {n}")
    l_h = np.full(n, np.nan)
    l_g = np.full(n, np.nan)
    eps = np.zeros(len(traj.ring))
    if not traj.empty:
        sel, grp = kept_ring_points(frame, traj)
        p = pts[sel]
        c = traj.center
        sw.lap("7-8 select")
        if "height" in comps:
            l_h[sel] = height_label(
                p[:, 2], np.linalg.norm(p, axis=1), c[grp, 2], np.linalg.norm(c, axis=1)[grp],
                cfg.height_label_std, cfg.max_radial_dist, cfg.height_downward_tolerance,
            )
        sw.lap("7 height")
        if "gradient" in comps:
            l_g[sel], eps = gradient_label(
                p, grp, c, traj.left, traj.right, cfg.gradient_label_std, cfg.gradient_threshold
            )
        sw.lap("8 gradient")
    chosen = [{"height": l_h, "gradient": l_g}[k] for k in comps]
    l_lidar = combine_labels(chosen)
    ll = LidarLabels(
        height=l_h,
        gradient=l_g,
        lidar=l_lidar,
        eps=eps,
        pixel=None,
        fov=traj.fov,
        components=comps,
        n_nonfinite=traj.n_nonfinite,
    )
    if not pixel:
        return ll
    ll = with_pixel_label(ll, frame, traj, method, cfg)
    sw.lap("9-10 pixel")
    return ll


def _off_kept_points(frame: Frame, traj: Trajectory) -> np.ndarray:
    """Indices of the field of view's points with a pixel that lie on no kept ring."""
    kept = np.zeros(frame.scan.n_rings, dtype=bool)
    kept[traj.ring] = True
    return np.flatnonzero(traj.fov & np.isfinite(traj.uv[:, 0]) & np.isfinite(traj.uv[:, 1])
                          & ~kept[frame.scan.ring])


def occluded_trajectory(frame: Frame, traj: Trajectory, cfg: LabelerConfig, margin: int = 3) -> np.ndarray:
    """(H, W) bool: the pixels of the trajectory mask that an upright obstacle hides.

    The trajectory polygon is drawn from the wheels to the farthest kept ring; a car ahead
    in the lane between them stands inside it in the image, and the camera would learn its
    patches as the driven surface.  The field of view's points off the kept rings that stand
    more than ``cfg.lidar_obstacle_height`` above the road (:func:`obstacle_points`) with
    their foot (the road under them) within ``margin`` pixels of the mask, i.e. standing on
    the trajectory, give :func:`obstacle_face`; the mask's pixels within ``margin`` of it
    are returned.  Off (``lidar_obstacle_height`` null), or an empty trajectory: none."""
    from .geometry import project_points

    shape = (frame.height, frame.width)
    none = np.zeros(shape, dtype=bool)
    if cfg.lidar_obstacle_height is None or traj.empty or not traj.mask.any():
        return none
    ring = frame.scan.ring
    idx = _off_kept_points(frame, traj)
    pts = frame.scan.points[idx]
    up = obstacle_points(pts, traj.center, cfg.lidar_obstacle_height)
    idx, pts = idx[up], pts[up]
    if len(idx) < 3:
        return none
    fuv, _ = project_points(road_feet(pts, traj.center), frame.calib.K, frame.calib.extrinsics)
    k = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    near = cv2.dilate(traj.mask.astype(np.uint8), k).astype(bool)
    col, row = np.rint(np.nan_to_num(fuv[:, 0], nan=-1)), np.rint(np.nan_to_num(fuv[:, 1], nan=-1))
    inside = (col >= 0) & (col < shape[1]) & (row >= 0) & (row < shape[0])
    on = np.zeros(len(idx), dtype=bool)
    on[inside] = near[row[inside].astype(np.int64), col[inside].astype(np.int64)]
    idx = idx[on]
    face = obstacle_face(frame.scan.points[idx], ring[idx], traj.center, cfg.lidar_obstacle_max_edge,
                         frame.calib.K, frame.calib.extrinsics, shape)
    if not face.any():
        return none
    return traj.mask & cv2.dilate(face.astype(np.uint8), k).astype(bool)


def with_pixel_label(ll: LidarLabels, frame: Frame, traj: Trajectory, method: str = "rings",
                     cfg: LabelerConfig | None = None) -> LidarLabels:
    """``ll`` with its pixel label (steps 9-10) made from its lidar label ``ll.lidar``.

    With ``cfg.lidar_obstacle_height`` set (off by default), upright obstacles are not road.
    A car ahead whose rear rings lost their centre lies inside one ring-ladder strip, from the
    road under its bumper (1) to a kept ring beyond it, and its face is interpolated as
    road-ish.  The field of view's points that stand that high above the road
    (:func:`obstacle_points`) on an upright surface (:func:`upright_points`) and on no kept
    ring bring their rings into the ladder: those points at 0, the rings' other points at the
    label interpolated where they project, and the label is rasterised again; the pixels of
    the new triangles that have an obstacle point among their corners take it, the others
    keep theirs.  Only points that project where the label is known take part, nothing
    becomes known that was not, and a frame without such points keeps its label exactly.
    The ring ladder only: with ``method="delaunay"`` the label is as without."""
    shape = (frame.height, frame.width)
    pixel = point_pixel_label(traj, ll.lidar, frame.scan.ring, shape,
                              frame.calib.K, frame.calib.extrinsics, method)
    if cfg is None or cfg.lidar_obstacle_height is None or traj.empty or method != "rings":
        return dataclasses.replace(ll, pixel=pixel)
    ring = frame.scan.ring
    # the points off the kept rings that project where the label is known: only they can
    # change it (the rest would take no part in the ladder)
    idx = _off_kept_points(frame, traj)
    H, W = shape
    col = np.rint(traj.uv[idx, 0]).astype(np.int64)
    row = np.rint(traj.uv[idx, 1]).astype(np.int64)
    inside = np.flatnonzero((col >= 0) & (col < W) & (row >= 0) & (row < H))
    val = pixel[row[inside], col[inside]].astype(np.float64)
    known = np.isfinite(val)
    idx, val = idx[inside[known]], val[known]
    up = np.flatnonzero(obstacle_points(frame.scan.points[idx], traj.center, cfg.lidar_obstacle_height))
    up = up[upright_points(frame.scan.points[idx[up]], traj.uv[idx[up]], ring[idx[up]],
                           cfg.lidar_obstacle_max_edge)]
    if len(up) == 0:
        return dataclasses.replace(ll, pixel=pixel)
    val[up] = 0.0
    join = np.isin(ring[idx], np.unique(ring[idx[up]]))
    vals = np.array(ll.lidar, dtype=np.float64, copy=True)
    vals[idx[join]] = val[join]
    obstacle = np.zeros(len(vals), dtype=bool)
    obstacle[idx[up]] = True
    known, uv, v, r = _ladder_points(traj, vals, ring, frame.calib.K, frame.calib.extrinsics)
    # only the triangles with an obstacle point among their corners take the new label: the
    # rest of the new rungs would only re-approximate the same interpolation
    corner = np.concatenate([obstacle[known], [False, False]])
    tri = ring_ladder_triangles(uv, r)
    again = rasterize_triangles(uv, v, tri[corner[tri].any(axis=1)], shape)
    take = np.isfinite(pixel) & np.isfinite(again)
    out = pixel.copy()
    out[take] = again[take]
    return dataclasses.replace(ll, pixel=out)
