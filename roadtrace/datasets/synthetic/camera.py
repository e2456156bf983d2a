"""A pinhole camera cast against the synthetic world, with winter lighting and sensor effects."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .objects import Cone, Cylinder
from .raycast import cast
from .world import ROAD, SDGrid, World

BASE_W, BASE_H = 1224, 400


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics for a ``width`` x ``height`` image and the mounting in the lidar frame.

    The defaults stand for a 2448 x 2048 sensor binned to 1224 x 1024 and cropped to rows
    382..781 (the paper's 1224 x 400 input): f = 640 px, the horizon about a quarter down.
    """

    width: int = BASE_W
    height: int = BASE_H
    focal: float = 640.0  # px at 1224 wide
    cy_frac: float = 130.0 / 400.0  # principal point row as a fraction of the height
    position: tuple[float, float, float] = (0.5, 0.0, -0.3)  # camera centre in the lidar frame, m
    pitch: float = 2.0  # degrees, optical axis below the lidar's horizontal
    yaw: float = 0.3  # degrees, to the left
    roll: float = 0.2  # degrees

    def __post_init__(self):
        if not (16 <= self.width <= 8192 and 16 <= self.height <= 8192):
            raise ValueError(f"width/height: must lie in [16, 8192], got {self.width}x{self.height}")
        if self.focal <= 0:
            raise ValueError(f"focal: must be > 0, got {self.focal}")

    @property
    def K(self) -> np.ndarray:
        f = self.focal * self.width / BASE_W
        return np.array([[f, 0.0, self.width / 2 - 0.5], [0.0, f, self.cy_frac * self.height], [0.0, 0.0, 1.0]])

    @property
    def extrinsics(self) -> np.ndarray:
        """Lidar -> camera 4x4 (camera x right, y down, z forward)."""
        p, y, r = np.deg2rad([self.pitch, self.yaw, self.roll])
        z_c = np.array([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), -np.sin(p)])
        x_c = np.cross(z_c, [0.0, 0.0, 1.0])
        x_c /= np.linalg.norm(x_c)
        y_c = np.cross(z_c, x_c)
        # roll about the optical axis
        xr = np.cos(r) * x_c + np.sin(r) * y_c
        yr = -np.sin(r) * x_c + np.cos(r) * y_c
        R = np.stack([xr, yr, z_c])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ np.asarray(self.position)
        return T


@dataclass(frozen=True)
class Look:
    """Per-sequence lighting and sensor character."""

    weather: str
    sun_dir: np.ndarray  # unit vector towards the sun (world)
    sun: np.ndarray  # linear RGB irradiance of the sun
    ambient: np.ndarray  # linear RGB sky irradiance
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    fog: float  # m, extinction distance
    exposure: float
    vignetting: float
    noise: float  # DN, 1 sigma
    blur: float  # px, Gaussian sigma

    @classmethod
    def draw(cls, rng: np.random.Generator, weather: str | None) -> "Look":
        weather = weather or str(rng.choice(["overcast", "sunny", "snowfall"], p=[0.5, 0.3, 0.2]))
        el = np.deg2rad(rng.uniform(6.0, 22.0))
        az = rng.uniform(0, 2 * np.pi)
        sun_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        if weather == "sunny":
            sun = np.array([1.0, 0.9, 0.75]) * rng.uniform(1.6, 2.2)
            amb = np.array([0.62, 0.72, 0.9]) * rng.uniform(0.5, 0.65)
            zen, hor = np.array([0.16, 0.3, 0.72]), np.array([0.62, 0.72, 0.86])
            fog, exposure = rng.uniform(2000, 5000), rng.uniform(0.6, 0.72)
        elif weather == "snowfall":
            sun = np.array([1.0, 1.0, 1.0]) * 0.05
            amb = np.array([0.9, 0.93, 1.0]) * rng.uniform(0.85, 1.0)
            zen = hor = np.array([0.78, 0.8, 0.84])
            fog, exposure = rng.uniform(180, 450), rng.uniform(0.9, 1.0)
        else:
            sun = np.array([1.0, 0.97, 0.92]) * rng.uniform(0.1, 0.3)
            amb = np.array([0.9, 0.93, 1.0]) * rng.uniform(0.85, 1.0)
            zen, hor = np.array([0.66, 0.69, 0.74]), np.array([0.84, 0.86, 0.9])
            fog, exposure = rng.uniform(600, 1500), rng.uniform(0.88, 1.0)
        return cls(weather, sun_dir, sun, amb, zen, hor, float(fog), float(exposure),
                   float(rng.uniform(0.15, 0.35)), float(rng.uniform(1.0, 2.2)), float(rng.uniform(0.45, 0.75)))


@dataclass
class CameraView:
    """A rendered frame: the image and what each pixel's ray hit."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    cls: np.ndarray  # (H, W) uint8 surface class
    depth: np.ndarray  # (H, W) float32 ray length, inf for sky
    gt: np.ndarray  # (H, W) bool, True where the first hit is road


def camera_blocks(K: np.ndarray, R_wc: np.ndarray, C: np.ndarray, W: int, H: int):
    """Pixels (flat indices) that may see a primitive, from its projected box corners."""

    def blocks(prim):
        c = (prim.corners() - C) @ R_wc  # camera frame
        z = c[:, 2]
        if z.max() <= 0.05:
            return None
        if z.min() <= 0.05:
            u0, u1, v0, v1 = 0, W - 1, 0, H - 1
        else:
            u = K[0, 0] * c[:, 0] / z + K[0, 2]
            v = K[1, 1] * c[:, 1] / z + K[1, 2]
            u0, u1 = int(np.floor(u.min())) - 1, int(np.ceil(u.max())) + 1
            v0, v1 = int(np.floor(v.min())) - 1, int(np.ceil(v.max())) + 1
            u0, v0 = max(u0, 0), max(v0, 0)
            u1, v1 = min(u1, W - 1), min(v1, H - 1)
            if u0 > u1 or v0 > v1:
                return None
        rows = np.arange(v0, v1 + 1)
        cols = np.arange(u0, u1 + 1)
        return (rows[:, None] * W + cols[None, :]).ravel()

    return blocks


def pixel_rays(K: np.ndarray, W: int, H: int) -> np.ndarray:
    """Unit ray directions (H*W, 3) in the camera frame, pixel centres at integer (u, v)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def screen_normals(P: np.ndarray, valid: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Surface normals (H*W, 3) from neighbouring pixels' hit points (H, W, 3), facing the camera.

    Of the forward and backward differences along each image axis the shorter is used, so a
    normal does not straddle a depth edge; pixels without a valid neighbour get the up vector.
    """
    Pm = np.where(valid[..., None], P, np.nan)

    def diff(axis):
        fwd = np.diff(Pm, axis=axis, append=np.nan)
        bwd = np.diff(Pm, axis=axis, prepend=np.nan)
        nf = np.linalg.norm(fwd, axis=-1)
        nb = np.linalg.norm(bwd, axis=-1)
        use_b = ~(nf <= nb)  # also where fwd is NaN
        return np.where(use_b[..., None], bwd, fwd)

    du = diff(1)
    dv = diff(0)
    n = np.cross(dv, du)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = np.isfinite(norm[..., 0]) & (norm[..., 0] > 1e-12)
    n = np.where(ok[..., None], n / np.where(ok[..., None], norm, 1.0), np.array([0.0, 0.0, 1.0]))
    flip = np.einsum("hwc,hwc->hw", n, dirs) > 0
    n[flip] *= -1
    return n.reshape(-1, 3).astype(np.float32)


def _silhouette(prim) -> np.ndarray:
    """Points (M, 3) whose convex hull bounds the primitive."""
    if isinstance(prim, (Cylinder, Cone)):
        a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        ring = np.stack([prim.xy[0] + prim.radius * np.cos(a), prim.xy[1] + prim.radius * np.sin(a)], 1)
        lo = np.column_stack([ring, np.full(12, prim.z0)])
        if isinstance(prim, Cone):
            return np.vstack([lo, [[prim.xy[0], prim.xy[1], prim.z1]]])
        return np.vstack([lo, np.column_stack([ring, np.full(12, prim.z1)])])
    return prim.corners()


def object_shadows(prims, sun_dir: np.ndarray, points: np.ndarray, max_cells: int = 16_000_000) -> np.ndarray:
    """(N,) float in [0, 1]: how much each ground point lies in an object's sun shadow.

    Shadows are cast onto each object's base plane and rasterised (anti-aliased, sub-pixel
    vertices) on a world-xy grid over the points, then sampled bilinearly."""
    import cv2

    n = len(points)
    out = np.zeros(n, np.float32)
    if n == 0 or sun_dir[2] <= 0.02 or not prims:
        return out
    lo = points[:, :2].min(0) - 1.0
    hi = points[:, :2].max(0) + 1.0
    cell = max(0.03, float(np.sqrt((hi - lo).prod() / max_cells)))
    size = np.ceil((hi - lo) / cell).astype(int) + 2
    mask = np.zeros((size[1], size[0]), np.uint8)
    shift = 4
    for p in prims:
        v = _silhouette(p)
        zg = v[:, 2].min()
        foot = v[:, :2] - sun_dir[None, :2] * ((v[:, 2] - zg) / sun_dir[2])[:, None]
        if (foot.max(0) < lo).any() or (foot.min(0) > hi).any():
            continue
        pix = np.round((foot - lo) / cell * (1 << shift)).astype(np.int32)
        cv2.fillConvexPoly(mask, cv2.convexHull(pix), 255, lineType=cv2.LINE_AA, shift=shift)
    uv = (points[:, :2] - lo) / cell
    i = np.clip(uv.astype(np.int64), 0, size - 2)
    f = np.clip(uv - i, 0.0, 1.0).astype(np.float32)
    m = mask.astype(np.float32) * (1.0 / 255.0)
    a, b = m[i[:, 1], i[:, 0]], m[i[:, 1], i[:, 0] + 1]
    c, d = m[i[:, 1] + 1, i[:, 0]], m[i[:, 1] + 1, i[:, 0] + 1]
    top = a + (b - a) * f[:, 0]
    return top + (c + (d - c) * f[:, 0] - top) * f[:, 1]


def _object_albedo(world: World, prims, hits, idx, footprint: np.ndarray) -> np.ndarray:
    """Linear-RGB albedo of object hits: base colours with windows, slats, snow patches.

    ``footprint`` (m per pixel) fades fine periodic patterns (boards, slats) to their mean
    before they alias."""
    pr = hits.prim[idx]
    fine = np.clip(1.0 - (np.asarray(footprint, np.float32) - 0.02) / 0.04, 0.0, 1.0)
    face = hits.face[idx]
    a, b = hits.ab[idx, 0], hits.ab[idx, 1]
    nz = hits.normal[idx, 2]
    colors = np.array([p.color for p in prims], np.float32)
    pattern = np.array([p.pattern for p in prims])[pr]
    out = colors[pr].copy()
    noise = world.noise
    snow = np.array([0.82, 0.84, 0.88], np.float32)
    frac = lambda x: x - np.floor(x)  # noqa: E731
    m = pattern == "house"
    if m.any():
        wall_h = np.array([p.params[0] if p.params else 3.0 for p in prims])[pr[m]]
        aa, bb = a[m], b[m] - 0.3
        fa = frac(aa / 3.2 + 0.5)
        win = (face[m] < 4) & (np.abs(fa - 0.5) < 0.19) & (
            ((bb > 0.9) & (bb < 2.1)) | ((wall_h > 4.6) & (bb > wall_h - 1.9) & (bb < wall_h - 0.7)))
        frame = (face[m] < 4) & (np.abs(fa - 0.5) < 0.215) & ~win & (
            ((bb > 0.82) & (bb < 2.18)) | ((wall_h > 4.6) & (bb > wall_h - 1.98) & (bb < wall_h - 0.62)))
        boards = (1.0 - 0.18 * fine[m] * (frac(bb / 0.18) < 0.12) - 0.022 * (1 - fine[m]))[:, None]
        c = out[m] * boards
        c[win] = (0.025, 0.03, 0.04)
        c[frame] = (0.75, 0.74, 0.7)
        c[bb < 0.15] = snow
        out[m] = c
    m = pattern == "roof"
    if m.any():
        c = out[m]
        c[face[m] == 4] *= 0.35  # eave underside
        streak = np.abs(noise[1](a[m] * 2.0, b[m] * 0.5))[:, None] * 0.15
        out[m] = c * (1 - streak)
    for name in ("car", "van", "cabin"):
        m = pattern == name
        if not m.any():
            continue
        c = out[m]
        f, aa, bb = face[m], a[m], b[m]
        if name == "cabin":
            glass = f < 4
            c[glass] = (0.03, 0.035, 0.045)
            c[(f == 4)] = c[(f == 4)] * 0.6 + snow * 0.4 * (noise[2](aa * 3, bb * 3)[f == 4, None] > 0)
        else:
            c[bb < 0.12] = (0.03, 0.03, 0.03)  # bumpers / sills
            if name == "van":
                ws = ((f == 0) & (bb > 1.1)) | ((f < 4) & (f >= 2) & (aa > 1.2) & (bb > 1.0) & (bb < 1.75))
                c[ws] = (0.03, 0.035, 0.045)
            lights = (f == 0) & (bb > 0.35) & (bb < 0.5) & (np.abs(np.abs(aa) - 0.65) < 0.2)
            c[lights] = (0.8, 0.8, 0.75)
            tail = (f == 1) & (bb > 0.35) & (bb < 0.55) & (np.abs(np.abs(aa) - 0.7) < 0.12)
            c[tail] = (0.5, 0.02, 0.02)
            top = f == 4
            c[top] = c[top] * 0.5 + snow * 0.5
        out[m] = c
    m = pattern == "fence"
    if m.any():
        c = out[m]
        slat = (frac(a[m] / 0.13) < 0.28).astype(np.float32)
        w = fine[m]
        c *= (1.0 - 0.65 * (w * slat + (1 - w) * 0.28))[:, None]
        c[(b[m] > 1.18) | (face[m] == 4)] = snow
        out[m] = c
    m = pattern == "hedge"
    if m.any():
        c = out[m]
        n = noise[3](a[m] * 7.0, b[m] * 7.0) + 0.5 * noise[4](a[m] * 19.0, b[m] * 19.0)
        sn = (n > 0.55 + 0.3 * (1.5 - b[m])) | (nz[m] > 0.7)  # snow caught on top, flecks below
        c[sn] = snow * 0.85
        out[m] = c * (0.7 + 0.6 * np.abs(noise[1](a[m] * 11, b[m] * 11)))[:, None]
    m = pattern == "spruce"
    if m.any():
        c = out[m]
        # snow lying on the branch tiers: bands that break up, thicker low down
        tier = np.abs(np.sin(b[m] * 4.2 + 1.5 * noise[4](a[m] * 1.3, b[m] * 0.8)))
        n = noise[5](a[m] * 4.0, b[m] * 5.0)
        sn = (tier > 0.78) & (n > -0.1) | (n > 0.55)
        c[sn] = snow * 0.72
        out[m] = c * (0.75 + 0.5 * np.abs(noise[1](a[m] * 9, b[m] * 9)))[:, None]
    m = pattern == "snowpole"
    if m.any():
        c = out[m]
        c[b[m] < 1.35] = (0.03, 0.03, 0.03)
        out[m] = c
    return out


def sky_radiance(dirs: np.ndarray, look: Look, noise) -> np.ndarray:
    """Linear-RGB sky (N, 3): horizon-to-zenith gradient with a faint cloud texture; rays below
    the horizon that met nothing (beyond the raster) see distant snowfield haze."""
    el = np.clip(dirs[:, 2], -0.2, 1.0)
    g = np.clip(el * 4.0, 0, 1)[:, None].astype(np.float32)
    elp = np.maximum(el, 0.0) + 0.15
    cloud = noise.fbm(dirs[:, 0] / elp * 3.0, dirs[:, 1] / elp * 3.0, 3)
    sky = (look.sky_horizon + (look.sky_zenith - look.sky_horizon) * g) * (1.0 + 0.06 * cloud[:, None])
    return np.where((dirs[:, 2] < 0)[:, None], look.sky_horizon * 0.93, sky).astype(np.float32)


def shade(albedo: np.ndarray, normal: np.ndarray, look: Look, shadow: np.ndarray | float = 0.0) -> np.ndarray:
    """Lambert: sky light weighted by how much the normal faces up, plus the sun (dimmed in
    shadow, 0..1)."""
    lam = np.clip(normal @ look.sun_dir, 0.0, None) * (1.0 - 0.92 * np.asarray(shadow))
    amb = 0.62 + 0.38 * np.clip(normal[:, 2], -1, 1)
    return (albedo * (look.ambient * amb[:, None] + look.sun * lam[:, None])).astype(np.float32)


def fog(radiance: np.ndarray, distance: np.ndarray, look: Look) -> np.ndarray:
    trans = np.exp(-distance / look.fog)[:, None].astype(np.float32)
    return radiance * trans + look.sky_horizon * (1 - trans)


def sensor(radiance: np.ndarray, K: np.ndarray, look: Look, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) linear radiance -> uint8 RGB: exposure, vignetting, blur, gamma, noise."""
    import cv2

    H, W = radiance.shape[:2]
    img = radiance * look.exposure * np.float32(rng.uniform(0.96, 1.04))
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    rr = ((xx - K[0, 2]) / (W / 2)) ** 2 + ((yy - H / 2) / (W / 2)) ** 2
    img = img * (1.0 - look.vignetting * rr / 2.0)[..., None]
    img = cv2.GaussianBlur(img, (0, 0), look.blur * max(W / BASE_W, 0.25))
    srgb = np.clip(img, 0, 1) ** (1 / 2.2) * 255.0
    srgb += rng.normal(0.0, 1.0, srgb.shape).astype(np.float32) * (look.noise * (0.6 + 0.4 * srgb / 255.0))
    return np.clip(srgb + 0.5, 0, 255).astype(np.uint8)


def render(
    world: World,
    grid: SDGrid,
    prims,
    R_wc: np.ndarray,
    C: np.ndarray,
    model: CameraModel,
    look: Look,
    rng: np.random.Generator,
    r_max: float = 320.0,
) -> CameraView:
    """Cast one ray per pixel, shade, add lens and sensor effects."""
    W, H = model.width, model.height
    K = model.K
    dirs = pixel_rays(K, W, H) @ R_wc.T
    hits = cast(world, grid, prims, C, dirs, r_max, camera_blocks(K, R_wc, C, W, H),
                r0=2.0, r_step=0.014, dphi=np.deg2rad(0.1), iters=8, tol=5e-4)
    n = W * H
    finite = np.isfinite(hits.t)
    rad = sky_radiance(dirs, look, world.noise[0])
    ter = finite & (hits.prim < 0)
    ti = np.nonzero(ter)[0]
    oi = np.nonzero(finite & (hits.prim >= 0))[0]
    normal = hits.normal.copy()
    alb = np.zeros((n, 3), np.float32)
    shadow = np.zeros(n, np.float32)
    if len(ti):
        p = hits.point[ti]
        footprint = (hits.t[ti] / K[0, 0]).astype(np.float32)  # m per pixel
        normal[ti] = screen_normals(hits.point.reshape(H, W, 3), ter.reshape(H, W), dirs.reshape(H, W, 3))[ti]
        alb[ti] = world.albedo(hits.s[ti], hits.d[ti], hits.cls[ti], p[:, 0], p[:, 1], footprint, p[:, 2])
        if look.weather == "sunny":
            near = ti[hits.t[ti] < 150.0]
            shadow[near] = object_shadows(prims, look.sun_dir, hits.point[near])
    if len(oi):
        facing = np.abs(np.einsum("ij,ij->i", hits.normal[oi], dirs[oi]))
        alb[oi] = _object_albedo(world, prims, hits, oi, hits.t[oi] / K[0, 0] / np.maximum(facing, 0.1))
    hi = np.nonzero(finite)[0]
    rad[hi] = fog(shade(alb[hi], normal[hi], look, shadow[hi]), hits.t[hi], look)
    image = sensor(rad.reshape(H, W, 3), K, look, rng)
    cls = hits.cls.reshape(H, W)
    depth = np.where(finite, hits.t, np.inf).astype(np.float32).reshape(H, W)
    return CameraView(image, cls, depth, cls == ROAD)
