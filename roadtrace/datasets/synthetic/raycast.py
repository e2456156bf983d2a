"""Vectorized ray casting against the heightfield and the objects.

Terrain: every ray from one origin O projects, in plan view, onto a radial line from O.  A
polar raster of terrain heights Z[j, k] (azimuth column j, geometric range row r_k) is built
once per origin; with A = (Z - O_z) / r and its running maximum M along k, the first terrain
sample above a ray of slope m is ``searchsorted(M[j], m)`` (M is sorted).  That brackets the
hit between two range rows; a few regula-falsi (Illinois) steps with the exact surface
function along the ray's own line refine it.  Objects are intersected analytically, each only
with the rays in its screen-space (or azimuth/elevation) block.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .world import SDGrid, SKY, World


@dataclass
class Hits:
    """First hits of N rays: t (inf: none), point (N, 3), cls (uint8), prim (-1: terrain or none),
    face, ab (pattern coordinates), normal (objects only; terrain normals are computed on demand),
    s, d (terrain only, NaN elsewhere)."""

    t: np.ndarray
    point: np.ndarray
    cls: np.ndarray
    prim: np.ndarray
    face: np.ndarray
    ab: np.ndarray
    normal: np.ndarray
    s: np.ndarray
    d: np.ndarray


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def polar_rows(r0: float, r_max: float, step: float) -> np.ndarray:
    """Geometric range rows r_k = r0 (1 + step)^k up to r_max."""
    k = int(np.ceil(np.log(r_max / r0) / np.log1p(step))) + 1
    return r0 * (1.0 + step) ** np.arange(k)


def terrain_first_hit(
    world: World,
    grid: SDGrid,
    origin: np.ndarray,
    dirs: np.ndarray,
    r_max: float,
    r0: float = 1.0,
    r_step: float = 0.012,
    dphi: float = np.deg2rad(0.1),
    iters: int = 8,
    tol: float = 5e-4,
    repair: int = 6,
    stats: dict | None = None,
    depth: int = 0,
) -> np.ndarray:
    """Horizontal distance r of each ray's first terrain hit (inf: none within r_max).

    ``iters``/``tol``: regula-falsi steps at most, until the ray is within tol (m, vertically)
    of the surface.  ``repair``: rows the bracket may move to hold the exact crossing; ``stats`` (a dict)
    receives counts of rays and of rays left unbracketed (reported as no hit)."""
    n = len(dirs)
    h = np.hypot(dirs[:, 0], dirs[:, 1])
    m = dirs[:, 2] / np.maximum(h, 1e-9)
    phi = np.arctan2(dirs[:, 1], dirs[:, 0])
    ref = float(np.arctan2(np.sin(phi).mean(), np.cos(phi).mean())) if n else 0.0
    rel = wrap_angle(phi - ref)
    lo = rel.min() if n else 0.0
    ncol = int(np.ceil((rel.max() - lo) / dphi)) + 1 if n else 1
    col = np.clip(np.round((rel - lo) / dphi).astype(np.int64), 0, ncol - 1)
    rk = polar_rows(r0, r_max, r_step)
    K = len(rk)
    cphi = ref + lo + dphi * np.arange(ncol)
    X = origin[0] + np.cos(cphi)[:, None] * rk[None, :]
    Y = origin[1] + np.sin(cphi)[:, None] * rk[None, :]
    S, D = grid(X.ravel(), Y.ravel())
    Z = world.height(S, D).reshape(ncol, K)
    A = (Z - origin[2]) / rk[None, :]
    Mx = np.maximum.accumulate(np.clip(A, -40.0, 40.0), axis=1)
    key = (Mx + 100.0 * np.arange(ncol)[:, None]).ravel()
    k = np.searchsorted(key, m + 100.0 * col, side="right") - col * K
    hit = (k < K) & (h > 1e-9)
    r_out = np.full(n, np.inf)
    idx = np.nonzero(hit)[0]
    if not len(idx):
        return r_out
    k = k[idx]
    mm = m[idx]
    ux = dirs[idx, 0] / h[idx]
    uy = dirs[idx, 1] / h[idx]
    oz = origin[2]

    def f_exact(r, sel=slice(None)):
        s, d = grid(origin[0] + r * ux[sel], origin[1] + r * uy[sel])
        return oz + mm[sel] * r - world.height(s, d)

    def r_row(kk):
        return np.where(kk >= 0, rk[np.clip(kk, 0, K - 1)], 0.5 * rk[0])

    # exact values at the bracket's ends.  The raster column is only the nearest one, so where
    # the exact ray is already below (still above) the ground, move the bracket back (forward)
    # row by row until it holds the crossing.
    k_lo, k_hi = k - 1, k.copy()
    r_lo, r_hi = r_row(k_lo), r_row(k_hi)
    f_lo, f_hi = f_exact(r_lo), f_exact(r_hi)
    for _ in range(repair):
        back = (f_lo <= 0) & (k_lo >= 0)
        fwd = ~back & (f_lo > 0) & (f_hi >= 0) & (k_hi + 1 < K)
        if not (back.any() or fwd.any()):
            break
        j = np.nonzero(back)[0]
        k_hi[j], r_hi[j], f_hi[j] = k_lo[j], r_lo[j], f_lo[j]
        k_lo[j] -= 1
        r_lo[j] = r_row(k_lo[j])
        f_lo[j] = f_exact(r_lo[j], j)
        j = np.nonzero(fwd)[0]
        k_lo[j], r_lo[j], f_lo[j] = k_hi[j], r_hi[j], f_hi[j]
        k_hi[j] += 1
        r_hi[j] = r_row(k_hi[j])
        f_hi[j] = f_exact(r_hi[j], j)
    bracketed = (f_lo > 0) & (f_hi < 0)
    if stats is not None:
        stats["rays"] = stats.get("rays", 0) + len(idx)
        stats["unbracketed"] = stats.get("unbracketed", 0) + int((~bracketed).sum())
    f_lo = np.maximum(f_lo, 1e-9)
    f_hi = np.minimum(f_hi, -1e-9)
    # Illinois regula falsi on the rays not yet within ``tol`` of the surface
    side = np.zeros(len(idx), np.int8)
    r_fin = np.full(len(idx), np.nan)
    act = np.nonzero(bracketed)[0]
    for _ in range(iters):
        if not len(act):
            break
        a_lo, a_hi, fl, fh = r_lo[act], r_hi[act], f_lo[act], f_hi[act]
        r = a_lo - fl * (a_hi - a_lo) / (fh - fl)
        f = f_exact(r, act)
        above = f > 0
        sd = side[act]
        fh = np.where(above & (sd == 1), 0.5 * fh, fh)  # halve the stale end's value
        fl = np.where(~above & (sd == -1), 0.5 * fl, fl)
        r_lo[act] = np.where(above, r, a_lo)
        f_lo[act] = np.where(above, np.maximum(f, 1e-9), fl)
        r_hi[act] = np.where(above, a_hi, r)
        f_hi[act] = np.where(above, fh, np.minimum(f, -1e-9))
        side[act] = np.where(above, 1, -1)
        done = np.abs(f) < tol
        r_fin[act[done]] = r[done]
        act = act[~done]
    rest = np.isnan(r_fin)
    r_fin[rest] = (r_lo - f_lo * (r_hi - r_lo) / (f_hi - f_lo))[rest]
    r_out[idx] = np.where(bracketed, r_fin, np.inf)
    # rays that skim past the feature the nearest column saw: search again beyond it
    again = np.nonzero(~bracketed & (f_hi > 0) & (k_hi + 1 < K))[0]
    if len(again) and depth < 1:
        sub = idx[again]
        r_out[sub] = terrain_first_hit(world, grid, origin, dirs[sub], r_max, r0=float(r_row(k_hi[again]).min()),
                                       r_step=r_step, dphi=dphi, iters=iters, tol=tol, repair=repair,
                                       stats=stats, depth=depth + 1)
    return r_out


def cast(world: World, grid: SDGrid, prims, origin, dirs, r_max, blocks, **terrain_kw) -> Hits:
    """First hits of rays ``dirs`` (N, 3, unit, world frame) from ``origin``: terrain and objects.

    ``blocks(prim) -> index array | None`` names the rays that may meet a primitive.
    """
    n = len(dirs)
    h = np.hypot(dirs[:, 0], dirs[:, 1])
    r = terrain_first_hit(world, grid, origin, dirs, r_max, **terrain_kw)
    t = r / np.maximum(h, 1e-9)
    t[~np.isfinite(r)] = np.inf
    prim = np.full(n, -1, np.int32)
    face = np.zeros(n, np.int16)
    ab = np.zeros((n, 2), np.float32)
    normal = np.zeros((n, 3), np.float32)
    spheres = [p.bounding_sphere() for p in prims]
    near = np.array([max(np.linalg.norm(c - origin) - r, 0.0) for c, r in spheres])
    for pi in np.argsort(near, kind="stable"):
        p = prims[pi]
        idx = blocks(p)
        if idx is None or not len(idx):
            continue
        idx = idx[t[idx] > near[pi]]  # rays already stopped before the object cannot meet it
        if not len(idx):
            continue
        tp, npw, abp, fp = p.intersect(origin, dirs[idx])
        better = tp < t[idx]
        if not better.any():
            continue
        j = idx[better]
        t[j] = tp[better]
        prim[j] = pi
        face[j] = fp[better]
        ab[j] = abp[better]
        normal[j] = npw[better]
    t[t > r_max / np.maximum(h, 1e-3) + 1e-9] = np.inf
    point = origin + dirs * np.where(np.isfinite(t), t, 0.0)[:, None]
    cls = np.zeros(n, np.uint8)
    s = np.full(n, np.nan)
    d = np.full(n, np.nan)
    ter = np.isfinite(t) & (prim < 0)
    if ter.any():
        ss, dd = grid(point[ter, 0], point[ter, 1])
        _, c = world.surface(ss, dd)
        cls[ter] = c
        s[ter], d[ter] = ss, dd
    obj = prim >= 0
    if obj.any():
        cls[obj] = np.array([p.cls for p in prims], np.uint8)[prim[obj]]
    cls[~np.isfinite(t)] = SKY
    return Hits(t, point, cls, prim, face, ab, normal, s, d)


def terrain_normals(world: World, grid: SDGrid, points: np.ndarray, delta: np.ndarray | float) -> np.ndarray:
    """Unit surface normals (N, 3) by central differences of the heightfield (step ``delta``)."""
    delta = np.broadcast_to(np.asarray(delta, np.float64), (len(points),))
    x, y = points[:, 0], points[:, 1]
    xs = np.concatenate([x + delta, x - delta, x, x])
    ys = np.concatenate([y, y, y + delta, y - delta])
    s, d = grid(xs, ys)
    z = world.height(s, d).reshape(4, -1)
    gx = (z[0] - z[1]) / (2 * delta)
    gy = (z[2] - z[3]) / (2 * delta)
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=1)
    return (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)
