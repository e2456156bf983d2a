"""Solid objects of the synthetic world and their analytic ray intersection.

Three primitives cover vehicles, houses, fences, poles and trees:

* ``Poly``: a convex polyhedron (half-spaces n . x <= h in its own frame, placed with a
  centre and a yaw), e.g. a box or a gable roof.
* ``Cylinder``: a vertical capped cylinder (poles, trunks).
* ``Cone``: a vertical cone, apex up (spruces).

Every intersection works on many rays at once: ``intersect(o, d)`` takes one origin (3,) and
directions (N, 3) and returns the ray parameter t (inf where missed), the world normal and
two pattern coordinates (a, b) in metres on the surface (for windows, slats, snow patches).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Surface classes (terrain ones live in world.py; the ids are shared).
VEHICLE, TREE, POLE, HOUSE, ROOF, FENCE = 9, 10, 11, 12, 13, 14


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_planes(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The six half-spaces of an axis-aligned box with half sizes ``half`` (3,)."""
    n = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    h = np.array([half[0], half[0], half[1], half[1], half[2], half[2]], float)
    return n, h


def gable_planes(half_len: float, half_w: float, rise: float) -> tuple[np.ndarray, np.ndarray]:
    """A gable roof prism: base z = 0 (local), ridge along x at height ``rise``."""
    k = np.hypot(rise, half_w)
    n = np.array(
        [[1, 0, 0], [-1, 0, 0], [0, rise / k, half_w / k], [0, -rise / k, half_w / k], [0, 0, -1]],
        float,
    )
    h = np.array([half_len, half_len, rise * half_w / k, rise * half_w / k, 0.0])
    return n, h


@dataclass
class Prim:
    """Common fields: surface class, linear-RGB colour, pattern name, pattern parameters.

    Each subclass has ``corners() -> (8, 3)`` (world bounding box) and
    ``intersect(o, d) -> (t, normal, ab, face)``."""

    cls: int
    color: np.ndarray
    pattern: str = "plain"
    params: tuple = ()


@dataclass
class Poly(Prim):
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    offsets: np.ndarray = field(default_factory=lambda: np.zeros(0))
    extent_lo: np.ndarray = field(default_factory=lambda: np.zeros(3))  # local bbox
    extent_hi: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def corners(self) -> np.ndarray:
        lo, hi = self.extent_lo, self.extent_hi
        c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return c @ rot_z(self.yaw).T + self.center

    is_box: bool = False

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        c = self.corners()
        m = c.mean(0)
        return m, float(np.linalg.norm(c - m, axis=1).max())

    def intersect(self, o: np.ndarray, d: np.ndarray):
        R = rot_z(self.yaw)
        ol = R.T @ (o - self.center)
        dl = d @ R  # rows: R^T d
        if self.is_box:
            return self._intersect_box(ol, dl, R)
        # a slab test against the local bounding box first: most rays of a block miss
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = 1.0 / dl
            t1 = (self.extent_lo - ol) * inv
            t2 = (self.extent_hi - ol) * inv
        near = np.nanmax(np.fmin(t1, t2), axis=1)
        far = np.nanmin(np.fmax(t1, t2), axis=1)
        cand = np.nonzero((near <= far) & (far > 0))[0]
        n = len(dl)
        t = np.full(n, np.inf)
        n_world = np.zeros((n, 3))
        ab = np.zeros((n, 2))
        face = np.zeros(n, np.int64)
        if len(cand):
            tc, nc, abc, fc = self._intersect_planes(ol, dl[cand], R)
            t[cand], n_world[cand], ab[cand], face[cand] = tc, nc, abc, fc
        return t, n_world, ab, face

    def _intersect_planes(self, ol, dl, R):
        d = dl
        nd = dl @ self.normals.T  # (N, P)
        dist = self.offsets - self.normals @ ol  # (P,) > 0: origin on the inner side
        with np.errstate(divide="ignore", invalid="ignore"):
            tp = dist / nd
        entering = nd < -1e-12
        leaving = nd > 1e-12
        t_in_all = np.where(entering, tp, -np.inf)
        face = np.argmax(t_in_all, axis=1)
        t_in = t_in_all[np.arange(len(d)), face]
        t_out = np.where(leaving, tp, np.inf).min(axis=1)
        parallel_out = ((~entering & ~leaving) & (dist < 0)).any(axis=1)
        hit = (t_in <= t_out) & (t_in > 0) & ~parallel_out
        t = np.where(hit, t_in, np.inf)
        n_world = self.normals[face] @ R.T
        pl = ol + dl * np.where(hit, t, 0.0)[:, None]  # local hit point
        # pattern coords: along the face (horizontal) and height above the local bottom
        along = np.where(np.abs(self.normals[face, 0]) > 0.5, pl[:, 1], pl[:, 0])
        ab = np.stack([along, pl[:, 2] - self.extent_lo[2]], axis=1)
        return t, n_world, ab, face

    def _intersect_box(self, ol, dl, R):
        """Slab method for a box (planes +x, -x, +y, -y, +z, -z at +/- extent_hi)."""
        half = self.extent_hi
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = 1.0 / dl
            t1 = (-half - ol) * inv
            t2 = (half - ol) * inv
        tmin = np.fmin(t1, t2)
        tmax = np.fmax(t1, t2)
        axis = np.argmax(tmin, axis=1)
        rows = np.arange(len(dl))
        t_in = tmin[rows, axis]
        t_out = np.min(tmax, axis=1)
        hit = (t_in <= t_out) & (t_in > 0)
        t = np.where(hit, t_in, np.inf)
        face = 2 * axis + (dl[rows, axis] > 0)  # entering the + face when moving in -axis direction
        n_world = self.normals[face] @ R.T
        pl = ol + dl * np.where(hit, t, 0.0)[:, None]
        along = np.where(axis == 0, pl[:, 1], pl[:, 0])
        ab = np.stack([along, pl[:, 2] - self.extent_lo[2]], axis=1)
        return t, n_world, ab, face


class _Upright:
    """Bounds of a solid standing on the disc (xy, radius) between heights z0 and z1."""

    def corners(self) -> np.ndarray:
        r = self.radius
        return np.array(
            [[self.xy[0] + a, self.xy[1] + b, z] for a in (-r, r) for b in (-r, r) for z in (self.z0, self.z1)]
        )

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        c = self.corners()
        m = c.mean(0)
        return m, float(np.linalg.norm(c - m, axis=1).max())


@dataclass
class Cylinder(_Upright, Prim):
    xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    radius: float = 0.1
    z0: float = 0.0
    z1: float = 1.0

    def intersect(self, o: np.ndarray, d: np.ndarray):
        ox, oy = o[0] - self.xy[0], o[1] - self.xy[1]
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        a = dx * dx + dy * dy
        b = 2.0 * (ox * dx + oy * dy)
        c = ox * ox + oy * oy - self.radius**2
        disc = b * b - 4.0 * a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
            zs = o[2] + ts * dz
            side = (disc >= 0) & (ts > 0) & (zs >= self.z0) & (zs <= self.z1) & (a > 1e-12)
            tt = (self.z1 - o[2]) / dz
            px = ox + tt * dx
            py = oy + tt * dy
            top = (tt > 0) & (px * px + py * py <= self.radius**2) & (o[2] > self.z1)
        t = np.where(side, ts, np.inf)
        t = np.where(top & (tt < t), tt, t)
        is_top = top & (t == tt)
        tf = np.where(np.isfinite(t), t, 0.0)
        hx, hy = ox + tf * dx, oy + tf * dy
        n = np.stack([hx / self.radius, hy / self.radius, np.zeros_like(hx)], axis=1)
        n[is_top] = (0.0, 0.0, 1.0)
        ab = np.stack([np.arctan2(hy, hx) * self.radius, o[2] + tf * dz - self.z0], axis=1)
        return t, n, ab, is_top.astype(np.int64)


@dataclass
class Cone(_Upright, Prim):
    xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    radius: float = 1.0  # at z0
    z0: float = 0.0
    z1: float = 5.0  # apex

    def intersect(self, o: np.ndarray, d: np.ndarray):
        k2 = (self.radius / (self.z1 - self.z0)) ** 2
        ox, oy, oz = o[0] - self.xy[0], o[1] - self.xy[1], o[2] - self.z1
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        a = dx * dx + dy * dy - k2 * dz * dz
        b = 2.0 * (ox * dx + oy * dy - k2 * oz * dz)
        c = ox * ox + oy * oy - k2 * oz * oz
        disc = b * b - 4.0 * a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r1 = (-b - sq) / (2.0 * a)
            r2 = (-b + sq) / (2.0 * a)
        t = np.full(len(d), np.inf)
        for r in (r2, r1):  # r1 wins where both are valid and r1 is nearer
            z = o[2] + r * dz
            ok = (disc >= 0) & (r > 0) & (z >= self.z0) & (z <= self.z1) & np.isfinite(r)
            t = np.where(ok & (r < t), r, t)
        tf = np.where(np.isfinite(t), t, 0.0)
        hx, hy, hz = ox + tf * dx, oy + tf * dy, o[2] + tf * dz
        rad = np.maximum(np.hypot(hx, hy), 1e-9)
        slope = np.sqrt(k2)
        n = np.stack([hx / rad, hy / rad, np.full_like(hx, slope)], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        ab = np.stack([np.arctan2(hy, hx) * self.radius, hz - self.z0], axis=1)
        return t, n, ab, np.zeros(len(d), np.int64)


def box(center, yaw, size, cls, color, pattern="plain", params=()) -> Poly:
    """An oriented box; ``center`` is the centre of its *bottom* face, size = (length, width, height)."""
    size = np.asarray(size, float)
    half = size / 2.0
    n, h = box_planes(half)
    c = np.asarray(center, float) + np.array([0.0, 0.0, half[2]])
    return Poly(cls, np.asarray(color, float), pattern, tuple(params), c, float(yaw), n, h, -half, half, True)


def gable_roof(center, yaw, half_len, half_w, rise, cls, color, pattern="plain") -> Poly:
    """A gable roof whose eave plane passes through ``center`` (3,)."""
    n, h = gable_planes(half_len, half_w, rise)
    lo = np.array([-half_len, -half_w, 0.0])
    hi = np.array([half_len, half_w, rise])
    return Poly(cls, np.asarray(color, float), pattern, (), np.asarray(center, float), float(yaw), n, h, lo, hi)
