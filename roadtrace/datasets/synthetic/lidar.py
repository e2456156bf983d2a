"""A Velodyne VLP-32C-like spinning lidar cast against the synthetic world (other beam layouts:
``LIDARS``: vlp16, vlp32c, hdl64e, os128)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roadtrace.labeler.frame import Scan
from .raycast import cast, terrain_normals, wrap_angle
from .world import BANK, DITCH, DRIVEWAY, FIELD, FOREST, ROAD, SIDEWALK, SKY, YARD, SDGrid, World

# VLP-32C beam elevations (degrees), lowest first: dense around the horizon.
VLP32C_ELEVATIONS = (
    -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0,
    -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333,
    1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0,
)

# Other sensors (beam elevations, degrees, lowest first); mounted like the VLP-32C (2.1 m up)
# unless ``LidarModel.height`` says otherwise (KITTI's HDL-64E: ``MOUNT_HEIGHTS``).
VLP16_ELEVATIONS = tuple(float(x) for x in np.arange(-15.0, 15.1, 2.0))
# HDL-64E (KITTI's): an upper block of 32 beams from +2 to -8.33 deg, a lower one to -24.8.
HDL64E_ELEVATIONS = tuple(sorted(
    [round(2.0 - i * (10.33 / 31), 3) for i in range(32)]
    + [round(-8.83 - i * (15.97 / 31), 3) for i in range(32)]))
OS128_ELEVATIONS = tuple(round(float(x), 3) for x in np.linspace(-22.5, 22.5, 128))
# Where each sensor is mounted by default (m above the ground): KITTI's HDL-64E at 1.73 m,
# the others on a roof rack like the paper's car.
MOUNT_HEIGHTS = {"vlp16": 2.1, "vlp32c": 2.1, "hdl64e": 1.73, "os128": 2.1}
LIDARS = {"vlp16": VLP16_ELEVATIONS, "vlp32c": VLP32C_ELEVATIONS, "hdl64e": HDL64E_ELEVATIONS,
          "os128": OS128_ELEVATIONS}

# Lidar reflectivity of terrain classes (roads use their albedo instead).
_REFLECTIVITY = {BANK: 0.8, DITCH: 0.8, FIELD: 0.8, YARD: 0.8, SIDEWALK: 0.6, DRIVEWAY: 0.5, FOREST: 0.25}


@dataclass(frozen=True)
class LidarModel:
    elevations: tuple[float, ...] = VLP32C_ELEVATIONS
    azimuth_step: float = 0.2  # degrees
    range_noise: float = 0.012  # m, 1 sigma, independent per return
    beam_bias: float = 0.015  # m, 1 sigma, a constant range offset per beam (calibration)
    dropout: float = 0.02  # random loss of returns
    max_range: float = 160.0  # m, for a bright target at normal incidence
    min_range: float = 1.0  # m
    height: float = 2.1  # m, the sensor's origin above the ground under the vehicle (KITTI's HDL-64E: 1.73)

    def __post_init__(self):
        el = np.asarray(self.elevations, float)
        if el.ndim != 1 or len(el) < 2 or np.any(np.diff(el) <= 0):
            raise ValueError("elevations: need at least two strictly increasing beam angles")
        if not 0.01 <= self.azimuth_step <= 5.0:
            raise ValueError(f"azimuth_step: must lie in [0.01, 5] degrees, got {self.azimuth_step}")
        if self.range_noise < 0 or self.beam_bias < 0 or not 0 <= self.dropout < 1:
            raise ValueError("range_noise/beam_bias/dropout: need noise >= 0 and 0 <= dropout < 1")
        if not 0.5 <= self.height <= 4.0:
            raise ValueError(f"height: the lidar's mounting height must lie in [0.5, 4] m, got {self.height}")
        if not 0 < self.min_range < self.max_range:
            raise ValueError(f"max_range: must exceed min_range ({self.min_range}), got {self.max_range}")

    @property
    def n_rings(self) -> int:
        return len(self.elevations)

    def directions(self) -> np.ndarray:
        """Nominal unit ray directions (rings, azimuths, 3) in the lidar frame."""
        el = np.deg2rad(np.asarray(self.elevations))[:, None]
        az = np.deg2rad(np.arange(0.0, 360.0, self.azimuth_step))[None, :]
        return np.stack(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), (el.shape[0], az.shape[1]))],
            axis=-1,
        )


@dataclass
class LidarReturns:
    """A simulated scan and what each of its points hit (for tests and tuning)."""

    scan: Scan
    cls: np.ndarray  # (N,) surface class of each return (world.CLASS_NAMES); SKY for snowflakes
    prim: np.ndarray  # (N,) object index, -1 for terrain
    world_points: np.ndarray  # (N, 3) true hit points in the world frame


def return_probability(t: np.ndarray, reflectivity: np.ndarray, cos_incidence: np.ndarray,
                       max_range: float, dropout: float) -> np.ndarray:
    """Chance of a return at range t: the effective range max_range (rho cos i)^0.2 shrinks
    for dark targets and grazing incidence; a soft edge around it; ``dropout`` lost anyway."""
    r_eff = max_range * np.clip(reflectivity * np.maximum(cos_incidence, 0.02), 1e-4, 1.0) ** 0.2
    with np.errstate(over="ignore", invalid="ignore"):
        p = (1.0 - dropout) / (1.0 + np.exp((t - r_eff) / (0.06 * r_eff)))
    return np.where(np.isfinite(t), p, 0.0)


def vibration_offsets(azimuth: np.ndarray, amplitude_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Elevation offsets (radians) of a sensor shaking during one sweep: two sinusoids in azimuth
    (i.e. in time), 8-40 cycles per revolution."""
    k1, k2 = rng.integers(8, 40, 2)
    p1, p2 = rng.uniform(0, 2 * np.pi, 2)
    return np.deg2rad(amplitude_deg) * (np.sin(k1 * azimuth + p1) + 0.5 * np.sin(k2 * azimuth + p2))


def lidar_blocks(model: LidarModel, R_wl: np.ndarray, origin: np.ndarray):
    """Rays (flattened rings x azimuths) that may meet a primitive, from its box corners."""
    el = np.deg2rad(np.asarray(model.elevations))
    n_az = int(round(360.0 / model.azimuth_step))
    step = np.deg2rad(model.azimuth_step)

    def blocks(prim):
        c = (prim.corners() - origin) @ R_wl  # lidar frame
        if c[:, 0].min() < 0 < c[:, 0].max() and c[:, 1].min() < 0 < c[:, 1].max():
            cols = np.arange(n_az)
        else:
            az = np.arctan2(c[:, 1], c[:, 0])
            mid = np.arctan2(np.sin(az).mean(), np.cos(az).mean())
            rel = wrap_angle(az - mid)
            c0 = int(np.floor((mid + rel.min()) / step)) - 1
            c1 = int(np.ceil((mid + rel.max()) / step)) + 1
            cols = np.arange(c0, c1 + 1) % n_az
        rng_xy = np.hypot(c[:, 0], c[:, 1])
        e = np.arctan2(c[:, 2], np.maximum(rng_xy, 1e-6))
        lo, hi = e.min() - np.deg2rad(1.0), e.max() + np.deg2rad(1.0)
        if rng_xy.min() < 2.0:
            lo, hi = -np.pi / 2, np.pi / 2
        rows = np.nonzero((el >= lo) & (el <= hi))[0]
        if not len(rows):
            return None
        return (rows[:, None] * n_az + cols[None, :]).ravel()

    return blocks


def simulate_scan(
    world: World,
    grid: SDGrid,
    prims,
    origin: np.ndarray,
    R_wl: np.ndarray,
    model: LidarModel,
    rng: np.random.Generator,
    vibration: float = 0.0,
    snowfall: bool = False,
    bias_seed: int = 0,
) -> LidarReturns:
    """Cast every beam x azimuth ray; keep returns with realistic noise and dropouts.

    ``bias_seed`` fixes the per-beam range offsets (one sensor per sequence).
    ``vibration`` (degrees) is the amplitude of a sensor pitch oscillation during the sweep:
    the rays go where the shaken sensor points, the points are reported along the nominal
    beams, so rings ripple (paper Fig. 7a).
    """
    nominal = model.directions()
    R_, A_ = nominal.shape[:2]
    d_cast = nominal
    if vibration > 0:
        az = np.deg2rad(np.arange(A_) * model.azimuth_step)
        el = np.deg2rad(np.asarray(model.elevations))[:, None] + vibration_offsets(az, vibration, rng)[None, :]
        azg = az[None, :]
        d_cast = np.stack([np.cos(el) * np.cos(azg), np.cos(el) * np.sin(azg), np.sin(el)], axis=-1)
    dirs = d_cast.reshape(-1, 3) @ R_wl.T
    hits = cast(world, grid, prims, origin, dirs, model.max_range, lidar_blocks(model, R_wl, origin),
                r0=0.8, r_step=0.02, dphi=np.deg2rad(model.azimuth_step), iters=10, tol=2e-4)
    n = len(dirs)
    t = hits.t
    finite = np.isfinite(t)
    # reflectivity x incidence -> effective range
    refl = np.full(n, 0.5)
    for c, r in _REFLECTIVITY.items():
        refl[hits.cls == c] = r
    road = finite & (hits.cls == ROAD)
    if road.any():
        alb = world.albedo(hits.s[road], hits.d[road], hits.cls[road], hits.point[road, 0], hits.point[road, 1], 0.05)
        refl[road] = alb.mean(axis=1) * 1.1
    objs = hits.prim >= 0
    if objs.any():
        col = np.array([p.color for p in prims])[hits.prim[objs]]
        refl[objs] = np.maximum(col.mean(axis=1), 0.15)
    normal = hits.normal.astype(np.float64)
    ter = finite & ~objs
    if ter.any():
        normal[ter] = terrain_normals(world, grid, hits.point[ter], 0.05)
    cos_inc = np.abs(np.einsum("ij,ij->i", normal, dirs))
    p_keep = return_probability(t, refl, cos_inc, model.max_range, model.dropout)
    keep = finite & (t >= model.min_range) & (rng.random(n) < p_keep)
    bias = np.random.default_rng([int(bias_seed), 7]).normal(0.0, model.beam_bias, R_)
    rng_meas = np.where(finite, t, 0.0) + rng.normal(0.0, model.range_noise, n) + np.repeat(bias, A_)
    cls = hits.cls.copy()
    prim = hits.prim.copy()
    wpts = hits.point.copy()
    if snowfall:
        drawn = rng.random(n) < 0.0015
        flake_range = rng.uniform(1.5, 12.0, n)
        # a flake echoes only in front of what the beam hits (behind the ground it would read
        # as a point under the road: on a 64-beam scan, a ring's only centre candidate)
        flakes = drawn & (flake_range < np.where(finite, t, np.inf))
        rng_meas = np.where(flakes, flake_range, rng_meas)
        cls[flakes] = SKY
        prim[flakes] = -1
        keep = keep | flakes
    pts = nominal.reshape(-1, 3) * rng_meas[:, None]
    ring = np.repeat(np.arange(R_, dtype=np.int32), A_)
    wpts[cls == SKY] = origin + dirs[cls == SKY] * rng_meas[cls == SKY, None]
    return LidarReturns(Scan(pts[keep], ring[keep], R_), cls[keep], prim[keep], wpts[keep])
