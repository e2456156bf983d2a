"""Beyond the paper: the road keeps its width along the trajectory; a local widening is not road.

Method steps 7-8 call everything road that is level with the trajectory and reached without
an upward step.  A yard, a driveway or a crossing side street flush with the road is both, so
the lidar label widens there for a stretch of the road and the camera, taught by confident
lidar road, follows it.  A carriageway, a parking lane or a level shoulder runs along the
whole stretch the scan sees.

Per kept ring and side the lidar label is walked outward from the ring's centre (the same
walk as step 8); the ring's *edge* on that side is the lateral offset (across the heading)
of its last road point (label >= 0.5) before a stretch of points that are not road at least
``width_gap`` wide (1 m: on a shaking scan the label dips below 0.5 for a few decimetres on a
road that goes on; a kerb or a bank ends it for good).  The edges of the rings within
``width_window`` metres along the road, each weighted by the stretch of road its ring
stands for, give a *reference width* per ring and side: their ``width_quantile`` (below
the median: a widening only ever pushes edges out, so the reference follows the narrower
stretches; not much below it, since a parked car ends a walk early too, and the open stretches
of a parking lane between cars would read as widenings: 0.25 cost the real KITTI drive's
kerb-to-kerb label 2.3 IoU, 0.35 at most 0.1).  Points of a ring lying more than ``width_margin``
beyond its reference are capped at ``width_cap`` (0.5 by default: neither road nor not road,
so the camera decides there in the fusion and learns neither a positive nor a negative from
them).  The choices and their figures: docs/camera-tuning.md "The road keeps its width".

Over the drive (``width_history`` > 0, metres): a shaking sweep moves every ring at once, so
most of its rings can read narrow together and a quantile over one sweep follows them.  The
edges of the frames labelled before whose pose lies within ``width_history`` m of this frame's,
moved into this frame by their poses (as accumulation moves labelled points), join each ring's
reference where their ring centres lie within ``width_window``/2 of its centre: they were not
shaken where this sweep shakes, and they saw the road before a yard began.  Metres, not frames:
a 10 Hz recording and one frame every 10 m keep the same stretch of road.

Loops run over rings (tens), never over points.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .lidar import kept_ring_points, lateral_offset, ring_walk, with_pixel_label

__all__ = ["ring_edges", "ring_weights", "reference_edges", "widening_mask", "WidthRecord",
           "pose_distance", "past_edges", "apply_width_continuity"]


@dataclass(frozen=True)
class WidthRecord:
    """What one frame's sweep says of the road's width, for the frames after it."""

    pose: np.ndarray  # (3,) latitude, longitude (deg), azimuth (deg): the trajectory's step-1 pose
    centres: np.ndarray  # (R, 2) its ring centres (x, y), its own lidar frame
    edges: np.ndarray  # (R, 2) each ring's left and right edge (m outward; NaN: none)
    weights: np.ndarray  # (R,) the stretch of road each ring stands for (m)


def ring_edges(outward: np.ndarray, key: np.ndarray, label: np.ndarray, n_keys: int,
               gap: float = 0.0, recover: float | None = None) -> np.ndarray:
    """The edge of each walk: ``outward`` (n,) offset across the road, outward positive,
    ``key`` (n,) the walk (ring x side) of each point, ``label`` (n,) the lidar label, points
    in walk order within each key (outward).  Returns (n_keys,) the outward offset of the
    last road point (label >= 0.5) before the first stretch of points that are not road
    reaching at least ``gap`` metres outward to the next road point (or to the walk's end);
    ``gap`` 0: before the first point that is not road.  A shaking scan's label dips below
    0.5 for a few decimetres on a road that goes on; a kerb or a bank ends it for good.
    ``recover``: a stretch after which the walk comes back to a label of at least this (a
    dip of the shake, with both cues back) does not end the road either.  NaN for a walk with
    no points or whose first point is not road."""
    outward, label = np.asarray(outward, float), np.asarray(label, float)
    key = np.asarray(key, np.int64)
    edge = np.full(n_keys, np.nan)
    if len(key) == 0:
        return edge
    if np.any(np.diff(key) < 0):
        raise ValueError("key: points must be grouped by walk (sorted by key)")
    road = label >= 0.5
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(key)) + 1, [len(key)]])
    for a, b in zip(bounds[:-1], bounds[1:]):  # one walk per ring and side
        if not road[a]:
            continue
        r = a + np.flatnonzero(road[a:b])
        between = np.diff(r) > 1  # points that are not road between two road points
        wide = between & (np.diff(outward[r]) >= gap)
        if recover is not None and wide.any():
            later = np.maximum.accumulate(label[a:b][::-1])[::-1]  # the most road from a point on
            wide &= later[r[1:] - a] < recover
        j = np.flatnonzero(wide)
        edge[key[a]] = outward[r[j[0]]] if len(j) else outward[r[-1]]
    return edge


def _weighted_quantile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    o = np.argsort(values)
    v, w = values[o], weights[o]
    c = np.cumsum(w)
    return float(v[np.searchsorted(c, q * c[-1])])


def ring_weights(along: np.ndarray) -> np.ndarray:
    """(R,) the stretch of road each ring stands for: half the gaps to its neighbours along
    the road (``along`` increasing; near rings lie dense, far rings sparse), at least 1 mm."""
    along = np.asarray(along, float)
    w = np.zeros(len(along))
    if len(along) > 1:
        gaps = np.diff(along)
        w[:-1] += gaps / 2
        w[1:] += gaps / 2
    return np.maximum(w, 1e-3)


def reference_edges(edge: np.ndarray, along: np.ndarray, window: float, quantile: float,
                    xy: np.ndarray | None = None, past_xy: np.ndarray | None = None,
                    past_edge: np.ndarray | None = None, past_w: np.ndarray | None = None) -> np.ndarray:
    """Per ring (``edge`` (R,), NaN: none; ``along`` (R,) the ring centre's distance along
    the road, increasing), the ``quantile`` of the edges of the rings within ``window``/2
    before or after it, each weighted by the stretch of road it stands for (``ring_weights``).
    With ``xy`` (R, 2) the ring centres and ``past_xy`` (M, 2) / ``past_edge`` (M,) /
    ``past_w`` (M,) earlier sweeps' rings in the same frame, those whose centre lies within
    ``window``/2 of a ring's centre join its quantile with their own weights.  NaN where no
    ring has an edge."""
    edge, along = np.asarray(edge, float), np.asarray(along, float)
    R = len(edge)
    out = np.full(R, np.nan)
    if R == 0:
        return out
    w = ring_weights(along)
    has = np.isfinite(edge)
    past = past_xy is not None and len(past_xy) > 0
    if past:
        past_xy, past_edge, past_w = (np.asarray(a, float) for a in (past_xy, past_edge, past_w))
        keep = np.isfinite(past_edge)
        past_xy, past_edge, past_w = past_xy[keep], past_edge[keep], past_w[keep]
        d = np.linalg.norm(np.asarray(xy, float)[:, None, :2] - past_xy[None, :, :2], axis=2)  # (R, M)
    for g in range(R):  # over rings
        near = has & (np.abs(along - along[g]) <= window / 2)
        vals, wts = edge[near], w[near]
        if past:
            there = d[g] <= window / 2
            vals, wts = np.concatenate([vals, past_edge[there]]), np.concatenate([wts, past_w[there]])
        if len(vals):
            out[g] = _weighted_quantile(vals, wts, quantile)
    return out


def pose_distance(a: np.ndarray, b: np.ndarray):
    """Planar metres from pose(s) ``a`` ((2+,) or (M, 2+): lat, lon, ...) to the pose ``b``:
    a float for one pose, (M,) for many, in one UTM conversion."""
    from .geometry import latlon_to_utm

    many = np.atleast_2d(np.asarray(a, float))
    e, n = latlon_to_utm(np.append(many[:, 0], float(b[0])), np.append(many[:, 1], float(b[1])))
    d = np.hypot(e[:-1] - e[-1], n[:-1] - n[-1])
    return d if np.ndim(a) == 2 else float(d[0])


def past_edges(records: Sequence[WidthRecord], pose: np.ndarray, gnss2lidar: np.ndarray):
    """Earlier frames' ring centres moved into the frame at ``pose`` (its lidar frame, by
    ``accumulate.relative_pose``), with their edges and weights: (xy (M, 2), edges (M, 2)
    left / right, weights (M,))."""
    from .accumulate import apply_planar_pose, relative_pose

    xy, edges, wts = [np.zeros((0, 2))], [np.zeros((0, 2))], [np.zeros(0)]
    for r in records:
        if len(r.centres) == 0:
            continue
        T = relative_pose(np.asarray(pose, float), r.pose, gnss2lidar)
        c = np.column_stack([r.centres, np.zeros(len(r.centres))])
        xy.append(apply_planar_pose(T, c)[:, :2])
        edges.append(r.edges)
        wts.append(r.weights)
    return np.concatenate(xy), np.concatenate(edges), np.concatenate(wts)


def widening_mask(outward: np.ndarray, key: np.ndarray, reference: np.ndarray,
                  margin: float) -> np.ndarray:
    """(n,) bool: points more than ``margin`` beyond their walk's ``reference`` edge."""
    ref = np.asarray(reference, float)[np.asarray(key, np.int64)]
    return np.isfinite(ref) & (np.asarray(outward, float) > ref + margin)


def apply_width_continuity(frame, traj, ll, cfg, pixel: bool = True,
                           history: Sequence[WidthRecord] = (), info: dict | None = None):
    """``ll`` (labeler.lidar.LidarLabels of ``frame``) with the lidar label capped at
    ``cfg.width_cap`` beyond the reference width (module docstring) and (``pixel``) its pixel
    label redone; unchanged without a trajectory or where nothing widens.  ``pixel`` False
    leaves the pixel label to the caller (``lidar.with_pixel_label``, once after every rule).
    ``history``: the WidthRecords of earlier frames whose edges join the reference (over the
    drive); ``info`` (a dict) receives this frame's as ``"record"``."""
    if traj.empty:
        return ll
    R = len(traj.ring)
    sel, grp = kept_ring_points(frame, traj)
    known = np.isfinite(ll.lidar[sel])
    sel, grp = sel[known], grp[known]
    if len(sel) == 0:
        return ll
    pts = frame.scan.points[sel]
    centre = traj.center
    right, walk = ring_walk(pts, grp, centre)
    lateral = lateral_offset(pts, grp, centre, traj.heading)
    outward = np.where(right, -lateral, lateral)
    key = grp * 2 + right
    order = np.argsort(key * 8.0 + walk, kind="stable")
    lab = ll.lidar[sel]
    edge = ring_edges(outward[order], key[order], lab[order], 2 * R, cfg.width_gap, cfg.width_recover)
    # distance along the road: the arc through the ring centres, near to far
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centre[:, :2], axis=0), axis=1))])
    along = along + float(np.linalg.norm(centre[0, :2]))
    if info is not None:
        info["record"] = WidthRecord(np.asarray(traj.pose, float), np.array(centre[:, :2], float),
                                     edge.reshape(R, 2).copy(), ring_weights(along))
    p_xy, p_edge, p_w = past_edges(history, traj.pose, frame.calib.gnss2lidar) if history else (None,) * 3
    ref = np.empty(2 * R)
    for side in (0, 1):
        ref[side::2] = reference_edges(edge[side::2], along, cfg.width_window, cfg.width_quantile,
                                       centre[:, :2], p_xy, None if p_edge is None else p_edge[:, side], p_w)
    wide = widening_mask(outward, key, ref, cfg.width_margin) & (lab > cfg.width_cap)
    wide &= lab >= cfg.width_min_label
    wide &= np.isfinite(edge)[key]  # a walk with no road at its start is left as it is
    if not wide.any():
        return ll
    lidar = ll.lidar.copy()
    lidar[sel[wide]] = cfg.width_cap
    out = dataclasses.replace(ll, lidar=lidar)
    return with_pixel_label(out, frame, traj, cfg=cfg) if pixel else out
