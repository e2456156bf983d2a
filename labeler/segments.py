"""Beyond the paper: a second road segment past a raised barrier (a median snowbank).

The gradient label (method step 8) sums the upward steps walking out from the trajectory
centre, so everything past a snowbank between two carriageways keeps the bank's climb and
gets l_g ~ 0: "the gradient-based autolabeling can't handle two separate road segments".

Here, per kept ring and side, the walk is read on past the point where the gradient label
fell below 0.5 (the end of the first segment).  A *run* of consecutive points is a second
segment when

* it lies past a barrier: between the first segment's end and the run the ground rose at
  least ``segment_min_barrier`` above the ring's centre, and the run starts within
  ``segment_max_barrier_width`` metres (across the road) of the first segment's end;
* it is at road height: every point at most ``segment_height_tolerance`` above the centre's
  z and at most that + ``segment_height_slope`` x its distance out below it (the far
  carriageway past a crowned median reads lower, see ``ring_runs``), and a plane: cut to
  its longest stretch within ``segment_flatness`` of a line (cross slope at most
  ``segment_max_slope``);
* it is wide enough and not open ground: its width across the road lies in
  [``segment_min_width``, ``segment_max_width``], and it ends inside the ring's points (at an
  edge; a run cut by the field of view could be a field behind a roadside bank);
* it is continuous along the road: runs on at least ``segment_min_rings`` consecutive kept
  rings on the same side whose lateral offsets (from the centre, across the heading) overlap.

The run's points get a height label measured from the run's own line (a least-squares
z(lateral) of the run) and a gradient label restarted at the run: G' = the sum of the ring's
thresholded upward steps (same eps as step 8) from the run's first point, l_g = exp(-G'^2 /
sigma_G^2).  The barrier itself and everything past the run keep their label.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .lidar import kept_ring_points, lateral_offset, ring_walk

__all__ = ["ring_runs", "continuous_runs", "second_segment_gradient", "apply_second_segment"]


def ring_runs(lateral: np.ndarray, z_rel: np.ndarray, l_g: np.ndarray, height_tolerance: float,
              min_barrier: float, max_barrier_width: float, min_width: float,
              max_width: float, height_slope: float = 0.0, max_slope: float = np.inf,
              flatness: float = np.inf) -> tuple[int, int] | None:
    """The second segment of one walk (points ordered outward from the centre): ``lateral``
    (n,) distance across the road from the centre (along the heading's normal, outward),
    ``z_rel`` (n,) height above the centre, ``l_g`` (n,) the gradient label.  Widths are
    measured across the road: along the ring a cone climbing a bank's face runs metres
    forward.  ``height_slope`` (m per m across the road) widens the height band downward
    with the distance out: the scan is in the sensor's frame, which rolls with the ego
    lane's crossfall (down, away from a crowned median), and the far carriageway falls away
    from the median too, so past a median it reads lower the farther out it lies, never
    higher (measured on the synthetic ``divided`` family: -0.1 m at 5 m out to -0.33 m at
    9 m, where a band of +-0.1 m took none of it).
    A run is then cut to where it is a plane: the longest stretch within ``flatness`` of a
    line z(lateral) fitted robustly to it (slope at most ``max_slope``), so the median's far
    face and the foot of the far bank, climbing through the band, are left out.
    Returns (first, last) indices (inclusive) or None."""
    lateral, z_rel, l_g = (np.asarray(x, float) for x in (lateral, z_rel, l_g))
    n = len(lateral)
    stop = np.flatnonzero(~(l_g >= 0.5))
    if n == 0 or len(stop) == 0:
        return None
    b = int(stop[0])
    rise = np.maximum.accumulate(np.where(np.arange(n) >= b, z_rel, -np.inf))
    below = height_tolerance + height_slope * np.maximum(lateral, 0.0)
    cand = (np.arange(n) > b) & (z_rel > -below) & (z_rel < height_tolerance) & (rise >= min_barrier)
    if not cand.any():
        return None
    d = np.diff(np.concatenate([[0], cand.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    for s, e in zip(starts, ends):
        if lateral[s] - lateral[b] > max_barrier_width:
            return None  # runs farther out are past more than a median
        span = _planar_span(lateral, z_rel, s, e, max_slope, flatness)
        if span is None:
            continue  # not a plane (a ditch, a bank's face)
        s, e = span
        if lateral[s] - lateral[b] > max_barrier_width:
            return None  # the plane lies farther out than past a median
        width = lateral[e] - lateral[s]
        if e == n - 1:
            return None  # open: the scan (field of view) ends before the run does
        if min_width <= width <= max_width:
            return int(s), int(e)
        if width > max_width:
            return None  # open ground past a roadside bank
    return None


def _planar_span(lateral: np.ndarray, z_rel: np.ndarray, s: int, e: int, max_slope: float,
                 flatness: float) -> tuple[int, int] | None:
    """The longest stretch of the run s..e on one line z(lateral): the line fitted to the run,
    refitted to the points within 3, 2, then 1 x ``flatness`` of it (a bank's face or foot
    in the height band drops out); None where the line is steeper than ``max_slope``.  No
    test when both are infinite."""
    if not (np.isfinite(max_slope) or np.isfinite(flatness)):
        return s, e
    x, z = lateral[s:e + 1], z_rel[s:e + 1]
    inl = np.ones(len(x), dtype=bool)
    for k in (3.0, 2.0, 1.0):
        if inl.sum() < 2 or np.ptp(x[inl]) < 1e-6:
            return None
        m, c = np.polyfit(x[inl], z[inl], 1)
        inl = np.abs(z - (c + m * x)) <= k * flatness
    if abs(m) > max_slope or not inl.any():
        return None
    d = np.diff(np.concatenate([[0], inl.astype(np.int8), [0]]))
    a, b = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    j = int(np.argmax(b - a))
    return s + int(a[j]), s + int(b[j])


def continuous_runs(lat_lo: np.ndarray, lat_hi: np.ndarray, min_rings: int, slack: float = 1.0) -> np.ndarray:
    """Which rings' runs (lateral intervals [lo, hi] per consecutive ring, NaN: no run) belong
    to a chain of at least ``min_rings`` consecutive rings with overlapping intervals."""
    lo, hi = np.asarray(lat_lo, float), np.asarray(lat_hi, float)
    has = np.isfinite(lo) & np.isfinite(hi)
    link = has[1:] & has[:-1] & (lo[1:] <= hi[:-1] + slack) & (lo[:-1] <= hi[1:] + slack)
    keep = np.zeros(len(lo), dtype=bool)
    i = 0
    while i < len(lo):  # over rings (a few dozen), not points
        if not has[i]:
            i += 1
            continue
        j = i
        while j < len(link) and link[j]:
            j += 1
        if j - i + 1 >= min_rings:
            keep[i:j + 1] = True
        i = j + 1
    return keep


def second_segment_gradient(points: np.ndarray, group: np.ndarray, centre: np.ndarray,
                            heading: np.ndarray, l_g: np.ndarray, eps: np.ndarray,
                            gradient_label_std: float, height_tolerance: float = 0.1,
                            min_barrier: float = 0.2, max_barrier_width: float = 6.0,
                            min_width: float = 2.5, max_width: float = 12.0,
                            min_rings: int = 3, height_slope: float = 0.0,
                            max_slope: float = np.inf,
                            flatness: float = np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gradient label with second segments restarted (module docstring); the rule
    arguments are ``LabelerConfig.segment_*`` (the defaults here: issue 15's rule).

    ``points`` (n, 3), ``group`` (n,) kept-ring position (0 = nearest) of each point,
    ``centre`` (R, 3), ``heading`` (R,) radians, ``l_g`` (n,) the step-8 label, ``eps`` (R,)
    its thresholds.  Returns (new l_g (n,), (n,) bool: in a second segment, (n,) the road
    height of each second-segment point (the line fitted to its run; NaN elsewhere): the
    height label is measured from it there, as from the ring's centre on the first segment
    (the far carriageway reads lower than the centre, which ``height_downward_tolerance``
    would count against it)).
    """
    pts = np.asarray(points, float)
    grp = np.asarray(group, np.int64)
    centre = np.asarray(centre, float).reshape(-1, 3)
    out = np.array(l_g, dtype=float, copy=True)
    seg = np.zeros(len(pts), dtype=bool)
    z_ref = np.full(len(pts), np.nan)
    R = len(centre)
    if len(pts) == 0 or R == 0:
        return out, seg, z_ref
    right, walk = ring_walk(pts, grp, centre)
    lateral = lateral_offset(pts, grp, centre, heading)
    order = np.argsort(grp * 8.0 + right * 4.0 + walk, kind="stable")
    key = grp[order] * 2 + right[order]
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(key)) + 1, [len(order)]])
    runs = {}  # (side, ring) -> indices into pts, outward order
    lo = np.full((2, R), np.nan)
    hi = np.full((2, R), np.nan)
    for a, b in zip(bounds[:-1], bounds[1:]):  # one walk per ring and side
        idx = order[a:b]
        g, side = int(grp[idx[0]]), int(right[idx[0]])
        p = pts[idx]
        outward = -lateral[idx] if side else lateral[idx]  # the right walk goes to -lateral
        r = ring_runs(outward, p[:, 2] - centre[g, 2], out[idx], height_tolerance,
                      min_barrier, max_barrier_width, min_width, max_width, height_slope,
                      max_slope, flatness)
        if r is None:
            continue
        run = idx[r[0]:r[1] + 1]
        runs[(side, g)] = run
        lo[side, g], hi[side, g] = lateral[run].min(), lateral[run].max()
    for side in (0, 1):
        keep = continuous_runs(lo[side], hi[side], min_rings)
        for g in np.flatnonzero(keep):
            run = runs[(side, int(g))]
            dz = np.diff(pts[run, 2], prepend=pts[run[0], 2])
            G = np.cumsum(np.where(dz >= eps[g], dz, 0.0))
            out[run] = np.exp(-(G * G) / (gradient_label_std * gradient_label_std))
            seg[run] = True
            x = lateral[run]
            if len(run) >= 2 and np.ptp(x) > 1e-6:  # the run's own road height: its line
                m, c = np.polyfit(x, pts[run, 2], 1)
                z_ref[run] = c + m * x
            else:
                z_ref[run] = pts[run, 2]
    return out, seg, z_ref


def apply_second_segment(frame, traj, ll, cfg, pixel: bool = True):
    """``ll`` (labeler.lidar.LidarLabels of ``frame``) with second segments in its gradient
    label, its lidar label and (``pixel``) its pixel label redone; unchanged without a
    gradient component or a trajectory.  ``pixel`` False leaves the pixel label to the
    caller (``lidar.with_pixel_label``, once after every rule)."""
    from .lidar import combine_labels, height_label, with_pixel_label

    if "gradient" not in ll.components or traj.empty:
        return ll
    sel, grp = kept_ring_points(frame, traj)
    new, seg, z_ref = second_segment_gradient(
        frame.scan.points[sel], grp, traj.center, traj.heading, ll.gradient[sel], ll.eps,
        cfg.gradient_label_std, cfg.segment_height_tolerance, cfg.segment_min_barrier,
        cfg.segment_max_barrier_width, cfg.segment_min_width, cfg.segment_max_width,
        cfg.segment_min_rings, cfg.segment_height_slope, cfg.segment_max_slope,
        cfg.segment_flatness)
    if not seg.any():
        return ll
    l_g = ll.gradient.copy()
    l_g[sel] = new
    l_h = ll.height
    if "height" in ll.components and l_h is not None:
        l_h = l_h.copy()
        on = sel[seg]
        l_h[on] = height_label(frame.scan.points[on, 2], 0.0, z_ref[seg], 0.0, cfg.height_label_std,
                               np.inf, cfg.height_downward_tolerance)
    chosen = [{"height": l_h, "gradient": l_g}[k] for k in ll.components]
    out = dataclasses.replace(ll, height=l_h, gradient=l_g, lidar=combine_labels(chosen))
    return with_pixel_label(out, frame, traj, cfg=cfg) if pixel else out
