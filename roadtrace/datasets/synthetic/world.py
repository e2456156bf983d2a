"""The synthetic winter world: a road-aligned heightfield plus solid objects.

The ground is a function of the road centreline's arc length ``s`` and the signed lateral
offset ``d`` (left positive): ``World.surface(s, d) -> (z, class)``.  Cross-section parameters
(edge positions, bank height and shape, ditch, curb, sidewalk, driveways, treeline) are
tables along ``s`` (0.5 m), one per road side, linearly interpolated.  World (x, y) maps to
(s, d) through a KD-tree on the centreline (``project``) or, per frame, through a coarse local
grid (``SDGrid``) that is bilinearly interpolated.  World x is east, y north, z up, metres;
(0, 0) is the road's start.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from . import objects as ob
from .columns import _MID, _MID_LERP, _SIDE, _SIDE_LERP, MI, SI  # noqa: F401  (poses imports MI from here)
from .noise import Smooth1D, Streams, ValueNoise2D, smooth_quantile, smoothstep
from .props import populate  # props needs only the columns, not this module: no cycle

# Surface classes.  Terrain classes come from the heightfield; the others from objects.
SKY, ROAD, BANK, DITCH, FIELD, SIDEWALK, DRIVEWAY, YARD, FOREST = range(9)
VEHICLE, TREE, POLE, HOUSE, ROOF, FENCE = ob.VEHICLE, ob.TREE, ob.POLE, ob.HOUSE, ob.ROOF, ob.FENCE
CLASS_NAMES = {
    SKY: "sky", ROAD: "road", BANK: "bank", DITCH: "ditch", FIELD: "field",
    SIDEWALK: "sidewalk", DRIVEWAY: "driveway", YARD: "yard", FOREST: "forest",
    VEHICLE: "vehicle", TREE: "tree", POLE: "pole", HOUSE: "house", ROOF: "roof",
    FENCE: "fence",
}
SCENES = ("countryside", "suburb")
SHOULDERS = ("bank", "flat", "lower")
SURFACES = ("snowy", "mixed", "slushy", "bare")
# Flush-lot materials (index 0: the default driveway mix of road snow and gravel).
LOT_MATERIALS = ("default", "sand", "gravel", "asphalt", "wet asphalt", "packed snow")


@dataclass(frozen=True)
class SceneConfig:
    """The knobs of the world (docs/sim.md).  ``SceneConfig.for_scene(name)`` gives a scene's
    defaults; any field can be overridden there."""

    scene: str = "countryside"
    road_width: tuple[float, float] = (5.0, 8.0)  # m, total width of the driven surface
    two_lane: bool | None = None  # None: drawn per sequence with two_lane_prob
    two_lane_prob: float = 0.5
    bank_height: tuple[float, float] = (0.2, 1.2)  # m
    indistinct_fraction: float = 0.45  # share of road length with low, smooth, road-coloured banks
    min_radius: float = 130.0  # m, tightest curve
    lead_vehicle_prob: float = 0.25  # per frame: a vehicle ahead in the ego lane
    oncoming_prob: float = 0.3  # per frame (two-lane roads): a vehicle in the other lane
    parked_per_km: float = 2.0  # parked cars on driveways (and 0.3x that on a two-lane road's left edge)
    weather: str | None = None  # overcast | sunny | snowfall; None: drawn per sequence
    surface: str | None = None  # snowy | mixed | slushy road surface; None: drawn per sequence
    vibration_prob: float = 0.1  # per frame: lidar vibration (ring ripple, paper Fig. 7a)
    vibration_deg: tuple[float, float] = (0.04, 0.1)  # its pitch amplitude, degrees (drawn per frame)
    # --- scene families (docs/sim.md "Scene families"); the defaults give the original world
    shoulder: str = "bank"  # bank | flat (0-5 cm step, ditch or level field at the edge) | lower (0-5 cm below)
    flush_lots: bool = False  # yards / parking lots flush with the road, of other materials
    divided: bool = False  # two carriageways with a snowbank between them (two-lane)
    relief: float = 1.0  # scale of the vertical profile (crests) — 1: the original grades
    side_streets_per_km: float = 0.0  # crossing side streets per km and side (ground truth: not road)
    crossroads_prob: float = 0.5  # share of side streets met by one on the other side (an intersection)

    def __post_init__(self):
        if self.scene not in SCENES:
            raise ValueError(f"scene: must be one of {SCENES}, got {self.scene!r}")
        lo, hi = self.road_width
        if not 3.0 <= lo <= hi <= 12.0:
            raise ValueError(f"road_width: need 3 <= min <= max <= 12, got {self.road_width}")
        lo, hi = self.bank_height
        if not 0.0 <= lo <= hi <= 3.0:
            raise ValueError(f"bank_height: need 0 <= min <= max <= 3, got {self.bank_height}")
        for name in ("two_lane_prob", "indistinct_fraction", "lead_vehicle_prob",
                     "oncoming_prob", "vibration_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}: must lie in [0, 1], got {v}")
        if self.min_radius < 30:
            raise ValueError(f"min_radius: must be >= 30 m, got {self.min_radius}")
        if self.parked_per_km < 0:
            raise ValueError(f"parked_per_km: must be >= 0, got {self.parked_per_km}")
        if self.weather not in (None, "overcast", "sunny", "snowfall"):
            raise ValueError(f"weather: must be overcast, sunny or snowfall, got {self.weather!r}")
        if self.surface not in (None,) + SURFACES:
            raise ValueError(f"surface: must be one of {SURFACES}, got {self.surface!r}")
        if self.shoulder not in SHOULDERS:
            raise ValueError(f"shoulder: must be one of {SHOULDERS}, got {self.shoulder!r}")
        lo, hi = self.vibration_deg
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError(f"vibration_deg: need 0 < min <= max <= 1 degree, got {self.vibration_deg}")
        if not 0.0 <= self.side_streets_per_km <= 20.0:
            raise ValueError(f"side_streets_per_km: must lie in [0, 20], got {self.side_streets_per_km}")
        if not 0.0 <= self.crossroads_prob <= 1.0:
            raise ValueError(f"crossroads_prob: must lie in [0, 1], got {self.crossroads_prob}")
        if not 0.0 <= self.relief <= 5.0:
            raise ValueError(f"relief: must lie in [0, 5], got {self.relief}")

    @classmethod
    def for_scene(cls, scene: str, **overrides) -> "SceneConfig":
        base = {
            "countryside": dict(),
            "suburb": dict(two_lane_prob=0.7, indistinct_fraction=0.1, min_radius=90.0,
                           parked_per_km=25.0, road_width=(5.5, 8.0)),
        }
        if scene not in base:
            raise ValueError(f"scene: must be one of {SCENES}, got {scene!r}")
        known = {f.name for f in fields(cls)}
        for k in overrides:
            if k not in known:
                raise ValueError(f"{k}: unknown scene parameter")
        return replace(cls(scene=scene, **base[scene]), **overrides)


# Scene families: (scene, SceneConfig overrides) — docs/sim.md "Scene families".
FAMILIES = {
    "countryside": ("countryside", {}),
    "suburb": ("suburb", {}),
    "flat-shoulder": ("countryside", dict(shoulder="flat", indistinct_fraction=0.0)),
    "low-shoulder": ("countryside", dict(shoulder="lower", indistinct_fraction=0.0)),
    "flush-yards": ("suburb", dict(flush_lots=True)),
    "flush-country": ("countryside", dict(flush_lots=True)),
    "divided": ("countryside", dict(divided=True, road_width=(7.0, 12.0))),
    "parked": ("suburb", dict(two_lane=True, parked_per_km=80.0)),
    "curves-crests": ("countryside", dict(min_radius=45.0, relief=2.5)),
    "bare-road": ("suburb", dict(surface="bare")),
    "side-streets": ("suburb", dict(side_streets_per_km=6.0)),
    "vibration": ("countryside", dict(vibration_prob=0.8, vibration_deg=(0.1, 0.3))),
}


def family_config(family: str, **overrides) -> "SceneConfig":
    """The SceneConfig of a scene family (any field can still be overridden)."""
    if family not in FAMILIES:
        raise ValueError(f"family: must be one of {tuple(FAMILIES)}, got {family!r}")
    scene, base = FAMILIES[family]
    return SceneConfig.for_scene(scene, **dict(base, **overrides))


# The parameter tables' columns (SI, MI, ...) live in .columns, shared with props.

# Linear-RGB albedos.
SNOW = np.array([0.86, 0.88, 0.92], np.float32)
ROAD_SNOW = np.array([0.52, 0.51, 0.50], np.float32)
SLUSH = np.array([0.30, 0.28, 0.255], np.float32)
ASPHALT = np.array([0.085, 0.085, 0.09], np.float32)
GRAVEL = np.array([0.42, 0.38, 0.33], np.float32)
DIRT = np.array([0.40, 0.37, 0.33], np.float32)
SPRUCE = np.array([0.03, 0.055, 0.035], np.float32)
GRIT = np.array([0.22, 0.18, 0.14], np.float32)
SAND = np.array([0.50, 0.42, 0.30], np.float32)
LOT_ALBEDO = np.array([[0, 0, 0], SAND, GRAVEL * 0.9, ASPHALT * 1.6, ASPHALT * 0.55,
                       ROAD_SNOW * 1.12], np.float32)


class SDGrid:
    """World (x, y) -> (s, d) by bilinear interpolation of a coarse grid built with ``World.project``."""

    TILE = 96  # cells per tile side

    def __init__(self, x0: float, y0: float, h: float, S: np.ndarray, D: np.ndarray):
        """Node (i, j) is world (x0 + i h, y0 + j h); S, D are (ny, nx) arc length and offset."""
        if S.shape != D.shape or S.ndim != 2 or min(S.shape) < 2:
            raise ValueError(f"S, D: need two equal (ny, nx) arrays of at least 2 x 2, got {S.shape}, {D.shape}")
        self.x0, self.y0, self.h = float(x0), float(y0), float(h)
        self.ny, self.nx = S.shape
        self.S, self.D = np.ascontiguousarray(S).ravel(), np.ascontiguousarray(D).ravel()

    @classmethod
    def covering(cls, world: "World", xmin, xmax, ymin, ymax, h: float = 1.5) -> "SDGrid":
        """A grid over the box, assembled from globally aligned tiles the world caches."""
        T = cls.TILE
        span = T * h
        tx0, tx1 = int(np.floor(xmin / span)), int(np.floor(xmax / span))
        ty0, ty1 = int(np.floor(ymin / span)), int(np.floor(ymax / span))
        nx, ny = (tx1 - tx0 + 1) * T + 1, (ty1 - ty0 + 1) * T + 1
        S = np.empty((ny, nx))
        D = np.empty((ny, nx))
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                ts, td = world.sd_tile(tx, ty, h)
                r, c = (ty - ty0) * T, (tx - tx0) * T
                S[r:r + T + 1, c:c + T + 1] = ts
                D[r:r + T + 1, c:c + T + 1] = td
        return cls(tx0 * span, ty0 * span, h, S, D)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.clip((x - self.x0) / self.h, 0.0, self.nx - 1.000001)
        v = np.clip((y - self.y0) / self.h, 0.0, self.ny - 1.000001)
        i = u.astype(np.int64)
        j = v.astype(np.int64)
        fu = u - i
        fv = v - j
        k = j * self.nx + i
        k1 = k + self.nx
        w11 = fu * fv
        w10 = fu - w11
        w01 = fv - w11
        w00 = 1.0 - fu - w01
        out = []
        for g in (self.S, self.D):
            out.append(
                (np.take(g, k) * w00 + np.take(g, k + 1) * w10 + np.take(g, k1) * w01 + np.take(g, k1 + 1) * w11)
                .reshape(np.shape(x))
            )
        return out[0], out[1]


class World:
    """Road centreline, cross-section tables, noise and static objects of one sequence."""

    DS = 0.5  # centreline sample spacing, m
    DT = 0.1  # cross-section table spacing, m

    def __init__(self, cfg: SceneConfig, length: float, seed: int, first_frame_s: float = 0.0):
        """``first_frame_s``: arc length of the recording's first frame (the scene's), so that
        what a family is about (a side street) lies where the first frames see it."""
        if length < 50:
            raise ValueError(f"length: world must be at least 50 m long, got {length}")
        if not 0.0 <= first_frame_s < length:
            raise ValueError(f"first_frame_s: must lie in [0, length {length}), got {first_frame_s}")
        self.cfg = cfg
        self.length = float(length)
        self.first_frame_s = float(first_frame_s)
        streams = Streams(seed, 1)
        rng = streams("main")
        self.n = int(np.ceil(length / self.DS)) + 2
        self.s_tab = np.arange(self.n) * self.DS
        self.nt = int(np.ceil(length / self.DT)) + 2
        self.st = np.arange(self.nt) * self.DT
        self.two_lane = bool(rng.random() < cfg.two_lane_prob) if cfg.two_lane is None else cfg.two_lane
        self.divided = bool(cfg.divided)
        if self.divided:
            self.two_lane = True
        self._centreline(rng, streams)
        noise_rng = streams("noise")
        self.noise = [ValueNoise2D(noise_rng) for _ in range(6)]
        self._tables(streams)
        self.lots: list[tuple[int, float, float, float, float]] = []  # side, s0, s1, drive a, b
        self.side_streets: list[tuple[int, float, float]] = []  # side, s from, s to (its width along the road)
        self.parked_on_road: list[float] = []  # s of cars parked on the road (left edge)
        self._tiles: dict = {}
        self._driveways(streams)
        self.objects: list[ob.Prim] = []
        self._populate(streams)
        self._obj_centres = np.array([o.corners().mean(0) for o in self.objects]).reshape(-1, 3)

    # ------------------------------------------------------------------ centreline
    def _centreline(self, rng, streams):
        s = self.s_tab
        kmax = 1.0 / self.cfg.min_radius
        k = kmax * (0.65 * Smooth1D(streams("curve140"), self.length, 140.0)(s)
                    + 0.35 * Smooth1D(streams("curve55"), self.length, 55.0)(s))
        turn = np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * self.DS)])
        self.theta = rng.uniform(0, 2 * np.pi) + 1.2 * np.tanh(turn / 1.2)  # heading, CCW from east
        c, sn = np.cos(self.theta), np.sin(self.theta)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * self.DS)])
        y = np.concatenate([[0.0], np.cumsum(0.5 * (sn[1:] + sn[:-1]) * self.DS)])
        self.xy = np.stack([x, y], axis=1)
        self.T = np.stack([c, sn], axis=1)
        self.N = np.stack([-sn, c], axis=1)
        self.kappa = np.gradient(self.theta, self.DS)
        from scipy.spatial import cKDTree

        self._tree = cKDTree(self.xy)

    def project(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) -> (s, d), exact to the centreline's second order."""
        p = np.stack([np.ravel(x), np.ravel(y)], axis=1)
        _, idx = self._tree.query(p)
        v = p - self.xy[idx]
        s = self.s_tab[idx] + np.einsum("ij,ij->i", v, self.T[idx])
        d = np.einsum("ij,ij->i", v, self.N[idx])
        # one correction step at the tangent point (removes the curvature term)
        i2 = np.clip(np.round(s / self.DS).astype(np.int64), 0, self.n - 1)
        v = p - self.xy[i2]
        d = np.einsum("ij,ij->i", v, self.N[i2])
        scale = np.clip(1.0 - self.kappa[i2] * d, 0.2, 5.0)  # along-track stretch off the centreline
        s = self.s_tab[i2] + np.einsum("ij,ij->i", v, self.T[i2]) / scale
        return s.reshape(np.shape(x)), d.reshape(np.shape(x))

    def sd_tile(self, tx: int, ty: int, h: float):
        """(s, d) on the (TILE + 1)^2 nodes of tile (tx, ty), cached (64 tiles kept)."""
        key = (tx, ty, h)
        cache = self._tiles
        if key not in cache:
            T = SDGrid.TILE
            g = (np.arange(T + 1) + 0.0) * h
            X, Y = np.meshgrid(tx * T * h + g, ty * T * h + g)
            s, d = self.project(X, Y)
            if len(cache) >= 64:
                cache.pop(next(iter(cache)))
            cache[key] = (s, d)
        return cache[key]

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        return np.interp(s, self.s_tab, self.theta)

    def sd_to_xy(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(s, d) -> world (x, y) (..., 2)."""
        s = np.asarray(s, float)
        th = self.heading_at(s)
        x = np.interp(s, self.s_tab, self.xy[:, 0]) - np.asarray(d) * np.sin(th)
        y = np.interp(s, self.s_tab, self.xy[:, 1]) + np.asarray(d) * np.cos(th)
        return np.stack([x, y], axis=-1)

    # ------------------------------------------------------------------ cross-section tables
    def _tables(self, streams):
        cfg, s, L = self.cfg, self.st, self.length
        sub = cfg.scene == "suburb"
        rng = streams("tables")
        count = iter(range(10**6))
        S = lambda scale: Smooth1D(streams(f"smooth{next(count)}"), L, scale)(s)  # noqa: E731
        n = self.nt
        mid = np.zeros((n, len(_MID)), np.float32)
        side = np.zeros((2, n, len(_SIDE)), np.float32)

        amp = (1.2, 0.2) if sub else (2.2, 0.35)
        if cfg.relief != 1.0:  # crests: the short-wave part grows faster than the long one
            amp = (amp[0] * cfg.relief, amp[1] * cfg.relief ** 2)
        mid[:, MI["zc"]] = amp[0] * S(150.0) + amp[1] * S(60.0)
        mid[:, MI["cf"]] = rng.uniform(0.015, 0.03)
        wlo, whi = cfg.road_width
        if self.two_lane:
            wmean = rng.uniform(max(wlo, 6.4), max(whi, 6.6))
        else:
            wmean = rng.uniform(wlo, min(whi, 6.2))
        width = np.clip(wmean + 0.45 * S(90.0), wlo, whi)
        asym = 0.15 * S(70.0)
        half = np.stack([width / 2 + asym, width / 2 - asym])  # left, right
        if self.divided:  # one lane per carriageway, a snowbank (median) between them
            drng = streams("divided")
            cw = np.clip(drng.uniform(3.5, 4.3) + 0.2 * S(90.0), 3.2, 4.6)
            mh = np.clip(drng.uniform(1.0, 2.0) + 0.25 * S(80.0), 0.7, 2.4)
            mid[:, MI["mh"]] = mh
            mid[:, MI["mhb"]] = np.clip(drng.uniform(0.3, 0.9) + 0.15 * S(40.0), 0.2, 1.1)
            half = np.stack([mh + cw, mh + cw])
        self.half_smooth = half  # edge distances without the plough wiggle
        for k in range(2):
            side[k, :, SI["edge"]] = half[k] + 0.09 * S(3.0) + 0.04 * S(1.3)
        if self.divided:
            c_r, c_l = -(mh + cw / 2), mh + cw / 2
            tracks = (c_r - 0.85, c_r + 0.85, c_l - 0.85, c_l + 0.85)
        elif self.two_lane:
            c_r, c_l = -half[1] / 2, half[0] / 2
            tracks = (c_r - 0.85, c_r + 0.85, c_l - 0.85, c_l + 0.85)
        else:
            c_r = np.full(n, -0.35)
            tracks = (c_r - 0.85, c_r + 0.85, np.full(n, 1e3), np.full(n, 1e3))
        self.lane_center_r = c_r
        self.lane_center_l = c_l if self.two_lane else None
        for name, t in zip(("t1", "t2", "t3", "t4"), tracks):
            mid[:, MI[name]] = t
        surface = cfg.surface or rng.choice(["snowy", "mixed", "slushy"], p=[0.4, 0.35, 0.25])
        self.surface_kind = str(surface)
        m0 = {"snowy": 0.08, "mixed": 0.45, "slushy": 0.8, "bare": 1.0}[self.surface_kind]
        mid[:, MI["m"]] = np.clip(m0 + 0.28 * S(45.0) + 0.1 * S(12.0), 0.0, 1.0)
        mid[:, MI["bare"]] = np.clip(mid[:, MI["m"]] - 0.25 + 0.35 * S(25.0), 0.0, 1.0)
        mid[:, MI["rd"]] = np.clip(rng.uniform(0.004, 0.015) * (1 + 0.5 * S(30.0)), 0.002, 0.025)
        if self.surface_kind == "bare":  # bare-road season: asphalt almost everywhere
            mid[:, MI["bare"]] = np.clip(0.85 + 0.3 * S(25.0), 0.0, 1.0)
            mid[:, MI["rd"]] *= 0.3  # no ruts in snow, only wear
        if self.two_lane and rng.random() < 0.35 and not self.divided:  # a low slush ridge between the lanes in places
            mid[:, MI["ridge"]] = np.clip(rng.uniform(0.005, 0.02) * (0.2 + S(60.0)), 0.0, 0.025)
        mid[:, MI["loose"]] = np.clip(0.5 + 0.5 * S(35.0), 0.0, 1.0)
        if self.surface_kind == "bare":
            mid[:, MI["loose"]] *= 0.3
        # sanded stretches: grit speckles the packed snow (Finnish winter maintenance)
        mid[:, MI["grit"]] = np.clip(0.35 + 0.6 * Smooth1D(streams("grit"), L, 40.0)(s), 0.0, 1.0)

        bh_lo, bh_hi = cfg.bank_height
        for k in range(2):
            col = lambda name: side[k, :, SI[name]]  # noqa: E731
            u = S(90.0)
            tau = smooth_quantile(cfg.indistinct_fraction) if cfg.indistinct_fraction > 0 else -2.0
            q = smoothstep((u - tau) / 0.25 + 0.5)
            if cfg.indistinct_fraction >= 1:
                q[:] = 0.0
            low = np.clip(bh_lo + 0.12 * (1 + S(40.0)), bh_lo, min(bh_hi, 0.4))
            high = np.clip(0.8 + 0.4 * S(35.0), max(bh_lo, 0.45), bh_hi)
            side[k, :, SI["q"]] = q
            side[k, :, SI["hb"]] = low + (high - low) * q
            side[k, :, SI["rb"]] = (2.6 - 2.1 * q) * (1 + 0.15 * S(20.0))
            side[k, :, SI["tb"]] = 0.3 + 0.4 * q
            side[k, :, SI["fb"]] = 1.4 - 0.3 * q
            side[k, :, SI["dirt"]] = np.clip(mid[:, MI["m"]] * (0.6 + 0.4 * S(15.0)), 0, 1) * q
            if not sub and cfg.shoulder != "bank":
                self._shoulder(side[k], streams(f"shoulder{k}"), S)
                continue
            if not sub:
                side[k, :, SI["D"]] = rng.uniform(0.3, 0.7) * (0.75 + 0.25 * S(50.0))
                side[k, :, SI["wd"]] = rng.uniform(1.8, 3.0) * (0.85 + 0.15 * S(40.0))
                side[k, :, SI["zfar"]] = rng.uniform(-0.3, 0.3) + 0.25 * S(60.0)
                near = 8.0 + 3.0 * (1 + S(25.0))
                far = 35.0 + 60.0 * (1 + S(80.0))
                side[k, :, SI["etree"]] = np.where(S(160.0) > -0.1, near, far) + side[k, :, SI["rb"]]
                side[k, :, SI["htree"]] = rng.uniform(13.0, 20.0) + 2.0 * S(50.0)
                continue
            # suburb: segments of one layout each
            order = np.zeros(n, np.float32)
            hc = np.zeros(n, np.float32)
            wsw = np.zeros(n, np.float32)
            swcol = np.zeros(n, np.float32)
            seg_rng = streams(f"segments{k}")
            pos = 0.0
            while pos < L + 1:
                seg = seg_rng.uniform(50.0, 160.0)
                sl = (s >= pos) & (s < pos + seg)
                kind = seg_rng.choice(4, p=[0.35, 0.25, 0.25, 0.15])
                # 0 curb+sidewalk then bank, 1 bank then sidewalk, 2 bank only, 3 curb+sidewalk only
                hc[sl] = seg_rng.uniform(0.05, 0.15) if kind in (0, 1, 3) else 0.0
                wsw[sl] = seg_rng.uniform(1.5, 2.5) if kind in (0, 1, 3) else 0.0
                order[sl] = 1.0 if kind == 1 else 0.0
                swcol[sl] = seg_rng.uniform(0, 1)
                if kind == 0:
                    side[k, sl, SI["hb"]] *= 0.7
                if kind == 3:
                    side[k, sl, SI["hb"]] = bh_lo * 0.25
                    side[k, sl, SI["rb"]] = 0.4
                pos += seg
            side[k, :, SI["order"]] = order
            side[k, :, SI["hc"]] = hc
            curb_edge = (hc > 0) & (order < 0.5)  # a kerbstone edge is straight: no plough wiggle
            side[k, curb_edge, SI["edge"]] = half[k][curb_edge]
            side[k, :, SI["wsw"]] = wsw
            side[k, :, SI["swcol"]] = swcol
            side[k, :, SI["zfar"]] = 0.15 + 0.1 * S(40.0)
            side[k, :, SI["etree"]] = 70.0 + 30.0 * S(100.0)
            side[k, :, SI["htree"]] = rng.uniform(12.0, 18.0)
        self.mid = np.ascontiguousarray(mid.T)  # (K_mid, n)
        self.side = np.ascontiguousarray(side.transpose(2, 0, 1).reshape(len(_SIDE), 2 * n))

    def _shoulder(self, side, rng, S):
        """Flat or slightly lower shoulders (countryside): an edge step of 0-5 cm (up for
        ``flat``, down for ``lower``) of untouched snow, then a ditch right at the edge or
        (flat only, on some stretches) an open snowfield level with or below the road."""
        n = side.shape[0]
        step = np.clip(rng.uniform(0.0, 0.05) + 0.015 * S(30.0), 0.0, 0.05)
        side[:, SI["hb"]] = -step if self.cfg.shoulder == "lower" else step
        side[:, SI["q"]] = 1.0  # untouched snow colour, not the road's
        side[:, SI["dirt"]] = 0.0
        side[:, SI["rb"]] = rng.uniform(0.3, 0.8)
        side[:, SI["tb"]] = rng.uniform(0.2, 0.6)
        side[:, SI["fb"]] = rng.uniform(0.2, 0.5)
        ditch = np.ones(n, np.float32) if self.cfg.shoulder == "lower" else (S(120.0) > -0.2).astype(np.float32)
        side[:, SI["D"]] = rng.uniform(0.3, 0.7) * (0.75 + 0.25 * S(50.0)) * ditch
        side[:, SI["wd"]] = rng.uniform(1.8, 3.0) * (0.85 + 0.15 * S(40.0)) * ditch
        side[:, SI["zfar"]] = np.clip(rng.uniform(-0.3, 0.0) + 0.1 * S(60.0), -0.4, 0.03)
        side[:, SI["etree"]] = 35.0 + 60.0 * (1 + S(80.0))
        side[:, SI["htree"]] = rng.uniform(13.0, 20.0) + 2.0 * S(50.0)

    def _driveways(self, streams):
        """Lots along each side (suburb) or field entrances (countryside): drv = 1 on driveways."""
        drv = self.side[SI["drv"]].reshape(2, self.nt)
        s = self.st
        for k in range(2):
            rng = streams(f"lots{k}")
            frng = streams(f"flush{k}") if self.cfg.flush_lots else None
            pos = rng.uniform(0, 20)
            while pos < self.length - 5:
                if self.cfg.scene == "suburb":
                    lot = rng.uniform(20.0, 32.0)
                    has = rng.random() < 0.8
                else:
                    lot = rng.uniform(120.0, 400.0)
                    has = rng.random() < 0.5
                a = b = -1.0
                if has:
                    w = rng.uniform(2.8, 4.2)
                    a = pos + rng.uniform(1.0, max(1.5, lot - w - 1.0))
                    b = a + w
                    if self.cfg.flush_lots:  # a yard / parking lot of another material
                        a, b = self._flush_lot(k, pos, lot, frng)
                    drv[k] = np.maximum(drv[k], np.clip(np.minimum(s - a, b - s) / 0.5 + 0.5, 0, 1))
                self.lots.append((k, pos, pos + lot, a, b))
                pos += lot
        if self.cfg.side_streets_per_km > 0:
            self._side_streets(streams("side_streets"), drv)
        self.side[SI["drv"]] = drv.reshape(-1)

    def _side_streets(self, rng, drv):
        """Crossing side streets: 6-9 m wide, running 40-80 m away from the road, flush with it
        (no curb, bank or ditch), paved like the road itself (``mat`` 0 on a flush lot), the
        trees and forest cleared; with ``crossroads_prob`` one on the other side too.  The
        first one's mouth lies 10-50 m past the first frame (so a short recording of the
        family sees one: before, the first lay 60 m + an exponential gap from the road's
        start, and the generalization protocol's 4-frame sequences showed none), the others
        follow at ``side_streets_per_km``."""
        s = self.st
        gap = 1000.0 / self.cfg.side_streets_per_km
        pos = max(60.0, self.first_frame_s + 10.0) + rng.uniform(0.0, 40.0)
        while pos < self.length - 40.0:
            w = rng.uniform(6.0, 9.0)
            sides = [int(rng.integers(2))]
            if rng.random() < self.cfg.crossroads_prob:
                sides.append(1 - sides[0])
            depth = rng.uniform(40.0, 80.0)
            for k in sides:
                a, b = pos, pos + w
                drv[k] = np.maximum(drv[k], np.clip(np.minimum(s - a, b - s) / 0.5 + 0.5, 0, 1))
                rows = (s >= a - 1.0) & (s <= b + 1.0)
                idx = k * self.nt + np.nonzero(rows)[0]
                self.side[SI["flush"], idx] = 1.0
                self.side[SI["mat"], idx] = 0.0  # paved like the road
                self.side[SI["ddep"], idx] = depth
                clear = (s >= a - 8.0) & (s <= b + 8.0)
                cidx = k * self.nt + np.nonzero(clear)[0]
                self.side[SI["etree"], cidx] = np.maximum(self.side[SI["etree"], cidx], depth + 40.0)
                self.side_streets.append((k, a, b))
            pos += w + 30.0 + rng.exponential(gap)

    def in_side_street(self, s: float, side: int, margin: float = 2.0) -> bool:
        """Whether arc length ``s`` on ``side`` lies within ``margin`` m of a side street's mouth."""
        return any(k == side and a - margin <= s <= b + margin for k, a, b in self.side_streets)

    def _flush_lot(self, k, pos, lot, rng):
        """A lot flush with the road (curb, bank, ditch and yard rise cut): 6-18 m along the road,
        6-14 m deep, of sand, gravel, bare or wet asphalt or packed snow.  Returns (a, b)."""
        w = rng.uniform(6.0, 18.0)
        w = min(w, max(lot - 2.0, 3.0))
        a = pos + rng.uniform(0.5, max(0.6, lot - w - 0.5))
        b = a + w
        rows = (self.st >= a - 1.0) & (self.st <= b + 1.0)
        base = k * self.nt
        idx = base + np.nonzero(rows)[0]
        self.side[SI["flush"], idx] = 1.0
        self.side[SI["mat"], idx] = float(rng.integers(1, len(LOT_MATERIALS)))
        self.side[SI["ddep"], idx] = rng.uniform(6.0, 14.0)
        return a, b

    # ------------------------------------------------------------------ the surface
    def _gather(self, s, d):
        """Table lookup: (K_mid, N) centre and (K_side, N) side parameters at (s, side of d)."""
        u = np.clip(np.asarray(s, np.float64) * (1.0 / self.DT), 0.0, self.nt - 1.001)
        i = u.astype(np.int64)
        f = (u - i).astype(np.float32)
        mid = np.take(self.mid, i, axis=1)
        a = mid[:_MID_LERP]
        a += (np.take(self.mid[:_MID_LERP], i + 1, axis=1) - a) * f
        rows = np.where(d >= 0, i, i + self.nt)
        side = np.take(self.side, rows, axis=1)
        a = side[:_SIDE_LERP]
        a += (np.take(self.side[:_SIDE_LERP], rows + 1, axis=1) - a) * f
        return mid, side

    def layout(self, side_p: np.ndarray):
        """Lateral break points beyond the road edge, from per-side parameters (K, N)."""
        P = lambda k: side_p[SI[k]]  # noqa: E731
        bank_w = P("rb") + P("tb") + P("fb")
        first = P("order") < 0.5  # sidewalk first
        b0 = np.where(first, P("wsw"), 0.0)
        sw0 = np.where(first, 0.0, bank_w)
        ditch0 = np.maximum(b0 + bank_w, sw0 + P("wsw"))
        far0 = ditch0 + P("wd")
        return b0, bank_w, sw0, ditch0, far0

    def surface(self, s: np.ndarray, d: np.ndarray, want_class: bool = True):
        """Ground height z (float64) and surface class (uint8) at road coordinates (s, d)."""
        s = np.asarray(s, np.float64).ravel()
        d = np.asarray(d, np.float64).ravel()
        mid, sp = self._gather(s, d)
        M = lambda k: mid[MI[k]]  # noqa: E731
        P = lambda k: sp[SI[k]]  # noqa: E731
        f32 = np.float32
        s32 = s.astype(f32)
        d32 = d.astype(f32)
        ad = np.abs(d32)
        edge = P("edge")
        e = ad - edge
        cf = M("cf")
        nz = self.noise
        # --- road: crown, ruts (the two tracks of the lane the point is in), roughness, loose snow
        split = f32(0.5) * (M("t2") + M("t3"))
        right = d32 < split
        x1 = (d32 - np.where(right, M("t1"), M("t3"))) * f32(1 / 0.35)
        x2 = (d32 - np.where(right, M("t2"), M("t4"))) * f32(1 / 0.35)
        rut = np.exp(-(x1 * x1)) + np.exp(-(x2 * x2))
        xr = d32 * f32(1 / 0.4)
        rut -= (M("ridge") / np.maximum(M("rd"), f32(1e-4))) * np.exp(-(xr * xr))  # slush ridge between lanes
        n_a = nz[0](s32 * f32(2.0), d32 * f32(2.0))  # 0.5 m lumps
        n_b = nz[1](s32 * f32(6.0), d32 * f32(6.0))  # 0.17 m grain
        rough = f32(0.008) * n_a + f32(0.003) * n_b
        loose = f32(0.02) * M("loose") * smoothstep((e + f32(0.6)) * f32(1 / 0.6))
        z_road = -cf * ad - M("rd") * rut + rough + loose
        if self.divided:  # the median snowbank between the carriageways
            mh = M("mh")
            med = smoothstep((mh - ad) * f32(1 / 0.7))
            z_road = z_road + M("mhb") * med * (f32(1.0) + f32(0.06) * n_a)
        # --- beyond the edge: curb, bank, ditch, far ground (field or yard), forest
        drv = P("drv")
        keep = 1.0 - smoothstep((drv - f32(0.3)) * f32(2.5))
        flat = 1.0 - smoothstep((drv * P("flush") - f32(0.3)) * f32(2.5))  # flush lots: no ditch, no rise
        b0, bank_w, sw0, ditch0, far0 = self.layout(sp)
        xb = e - b0
        rb, tb = P("rb"), P("tb")
        bump = smoothstep(xb / rb) * (1.0 - smoothstep((xb - rb - tb) / P("fb")))
        lumps = (f32(0.03) + f32(0.05) * P("q")) * n_a + f32(0.015) * n_b
        z_bank = (P("hb") * keep) * bump * (1.0 + lumps * np.sqrt(bump))
        z_curb = (P("hc") * keep) * smoothstep((e - sw0) * f32(20.0))
        xd = np.clip((e - ditch0) / np.maximum(P("wd"), f32(1e-3)), 0.0, 1.0)
        sd = np.sin(f32(np.pi) * xd)
        ramp = smoothstep((e - far0) * f32(0.5))
        undul = f32(0.3) * np.sin(s32 * f32(0.041) + f32(1.3) * np.sin(e * f32(0.023))) * np.sin(
            e * f32(0.057) + f32(0.7)) * smoothstep((e - far0) * f32(0.125))
        z_off = (z_curb + z_bank - (P("D") * flat) * sd * sd + (P("zfar") * flat - z_curb) * ramp
                 + undul * flat - cf * edge)
        etree = P("etree")
        in_forest = e >= etree
        if in_forest.any():
            idx = np.nonzero(in_forest)[0]
            z_off[idx] += self._canopy(s32[idx], e[idx] - etree[idx], P("htree")[idx])
        z = M("zc").astype(np.float64) + np.where(e < 0, z_road, z_off)
        if not want_class:
            return z, None
        cls = np.full(len(s), YARD if self.cfg.scene == "suburb" else FIELD, np.uint8)
        cls[(e >= ditch0) & (e < far0) & (P("wd") > 0.05)] = DITCH
        cls[(xb >= 0) & (xb < bank_w)] = BANK
        cls[(e >= sw0) & (e < sw0 + P("wsw")) & (P("wsw") > 0.05)] = SIDEWALK
        depth = np.where(P("flush") > 0.5, P("ddep"), f32(6.0 if self.cfg.scene == "suburb" else 4.0))
        on_drive = (drv > 0.5) & (e < far0 + depth)
        cls[on_drive & ((cls != SIDEWALK) | (P("flush") > 0.5))] = DRIVEWAY  # a flush lot covers its sidewalk
        cls[in_forest] = FOREST
        cls[e < 0] = ROAD
        if self.divided:
            cls[(e < 0) & (ad < M("mh"))] = BANK
        return z, cls

    def height(self, s, d) -> np.ndarray:
        return self.surface(s, d, want_class=False)[0]

    def _canopy(self, s, x, h):
        """Spruce-forest canopy: one cone per jittered 3.2 m cell (heights vary by tree)."""
        sp = 3.2
        u, v = s / sp, np.maximum(x, 0.0) / sp
        iu, iv = np.floor(u), np.floor(v)
        t = self.noise[5].table
        k = ((iu.astype(np.int64) & 255) * 256 + (iv.astype(np.int64) & 255))
        ju = 0.5 + 0.3 * t[k]
        jv = 0.5 + 0.3 * t[(k + 7919) & 65535]
        hh = h * (0.75 + 0.3 * t[(k + 104729) & 65535])
        r = np.hypot(u - iu - ju, v - iv - jv)
        cone = np.clip(1.0 - r / 0.62, 0.0, 1.0)
        return 1.5 + (hh - 1.5) * cone**0.9

    # ------------------------------------------------------------------ appearance
    def albedo(self, s, d, cls, x, y, footprint, z=None):
        """Linear-RGB albedo (N, 3) of terrain points, textured in road coordinates.

        Each class's texture is computed on its own points only."""
        s = np.asarray(s, np.float64)
        d = np.asarray(d, np.float64)
        cls = np.asarray(cls)
        n = len(s)
        fp_all = np.broadcast_to(np.asarray(footprint, np.float32), (n,))
        z_all = np.zeros(n) if z is None else np.asarray(z, np.float64)
        out = np.broadcast_to(SNOW, (n, 3)).astype(np.float32)
        nz = self.noise
        country = self.cfg.scene == "countryside"
        need_base = (cls == ROAD) | (cls == DRIVEWAY) | ((cls == BANK) & country)

        def col(v):
            return np.asarray(v, np.float32)[:, None]

        def snow_at(i):
            ss, dd, fp = s[i], d[i], fp_all[i]
            sparkle = 0.035 * nz[2].fbm(ss / 0.5, dd / 0.5, 3, footprint=fp / 0.5)
            return SNOW * col((1.0 + sparkle) * (0.96 + 0.04 * nz[5](ss / 20.0, dd / 20.0)))

        def road_base(i):
            """Untracked road colour (snow -> slush), streaks along s, fine grain."""
            ss, dd, fp = s[i], d[i], fp_all[i]
            mid, _ = self._gather(ss, dd)
            m = np.clip(mid[MI["m"]] + 0.18 * nz[4].fbm(ss / 9.0, dd / 3.0, 3), 0, 1)
            base = ROAD_SNOW + (SLUSH - ROAD_SNOW) * col(m)
            if self.surface_kind == "bare":  # bare-road season: grey asphalt, a little slush
                base = ASPHALT * 1.5 + (SLUSH - ASPHALT * 1.5) * col(0.25 * (1.0 - m) + 0.1)
            base = base + (GRIT - base) * col(grit_cover(ss, dd, fp, mid[MI["grit"]] * (1.0 - m)))
            streak = 0.22 * nz[0].fbm(ss / 2.5, dd / 0.25, 3, footprint=fp / 0.25)
            grain = 0.05 * nz[1].fbm(ss / 0.3, dd / 0.3, 2, footprint=fp / 0.3)
            return base, col(m), col(streak), col(grain), mid

        def grit_cover(ss, dd, fp, density):
            """Share of grit in a pixel: speckles up close, their mean tint far away."""
            n = nz[5](ss / 0.05, dd / 0.05)
            thr = 1.0 - 0.6 * density
            near = np.clip(1.0 - (fp - 0.01) / 0.03, 0.0, 1.0)
            mean = 0.5 * (1.0 - thr) ** 2 / 0.8  # about the share of noise above thr
            return 0.7 * (near * (n > thr) + (1.0 - near) * mean)

        i = np.nonzero(cls == ROAD)[0]
        if len(i):
            base, m, streak, grain, mid = road_base(i)
            dd = d[i]
            _, sp = self._gather(s[i], dd)
            e = col(np.abs(dd) - sp[SI["edge"]])
            wob = 0.08 * nz[3](s[i] / 3.0, 0.5)
            tr = np.zeros(len(i), np.float32)
            for name in ("t1", "t2", "t3", "t4"):
                q = (dd + wob - mid[MI[name]]) / 0.28
                tr += np.exp(-(q * q)).astype(np.float32)
            tr = col(np.clip(tr, 0, 1)) * (0.35 + 0.5 * np.clip(m + 0.3, 0, 1))
            track = base * 0.72 + (ASPHALT - base * 0.72) * col(mid[MI["bare"]])
            road = (base + (track - base) * tr) * (1.0 + streak + grain)
            snow_w = smoothstep((e + 0.7) / 0.7) * col(mid[MI["loose"]]) * 0.8
            if self.two_lane:  # a lighter slush ridge between the lanes
                snow_w = np.maximum(snow_w, 0.45 * col(np.exp(-((dd + wob) / 0.45) ** 2)) * (1 - m))
            out[i] = road + (SNOW * 0.95 - road) * snow_w
        i = np.nonzero(cls == BANK)[0]
        if len(i):
            mid_b, sp = self._gather(s[i], d[i])
            q = col(sp[SI["q"]])
            e = col(np.abs(d[i]) - sp[SI["edge"]])
            snow = snow_at(i)
            if country:  # low, smooth banks by a snow-covered road take the road's colour
                base, m, streak, grain, _ = road_base(i)
                road_like = base * (1.0 + streak * 0.6 + grain)
                sim = np.clip((1.0 - q) * 1.25, 0, 1) * (1.0 - m)
                bank = snow + (road_like - snow) * sim
            else:
                bank = snow * (1 - 0.12 * (1 - q))
            dirt = col(sp[SI["dirt"]]) * smoothstep(1.0 - e / 0.8) * col(0.6 + 0.4 * nz[3](s[i] / 1.5, d[i] / 0.3))
            out[i] = bank + (DIRT - bank) * np.clip(dirt, 0, 1)
            if self.divided:  # the median: ploughed snow, a little dirt at its feet
                on_med = np.abs(d[i]) < mid_b[MI["mh"]] + 0.05
                if on_med.any():
                    j = i[on_med]
                    foot = col(smoothstep(1.0 - (mid_b[MI["mh"]][on_med] - np.abs(d[j])) / 0.5))
                    out[j] = snow[on_med] + (DIRT - snow[on_med]) * foot * 0.35
        for c in (DITCH, YARD, FIELD):
            i = np.nonzero(cls == c)[0]
            if len(i):
                snow = snow_at(i)
                if c == FIELD:
                    shrub = (nz[5](x[i] / 1.1, y[i] / 1.1) > 0.8)[:, None]
                    snow = np.where(shrub, np.float32(0.35) * SNOW + DIRT * np.float32(0.3), snow)
                out[i] = snow
        i = np.nonzero(cls == SIDEWALK)[0]
        if len(i):
            _, sp = self._gather(s[i], d[i])
            grain = 0.05 * nz[1].fbm(s[i] / 0.3, d[i] / 0.3, 2, footprint=fp_all[i] / 0.3)
            sw = SNOW * 0.9 + (GRAVEL * 1.1 - SNOW * 0.9) * col(sp[SI["swcol"]]) * 0.8
            out[i] = sw * col(1.0 + grain)
        i = np.nonzero(cls == DRIVEWAY)[0]
        if len(i):
            base, m, streak, grain, _ = road_base(i)
            out[i] = (base * 0.7 + GRAVEL * 0.3) * (1.0 + streak + grain)
            _, sp = self._gather(s[i], d[i])
            mat = sp[SI["mat"]].astype(np.int64)
            street = (mat == 0) & (sp[SI["flush"]] > 0.5)
            if street.any():  # side streets: the road's own surface (snow, slush, grit, streaks)
                out[i[street]] = (base * (1.0 + streak + grain))[street]
            lot = (mat > 0) & (sp[SI["flush"]] > 0.5)
            if lot.any():  # flush lots: their own material, grain, no tyre tracks
                j = i[lot]
                g = 0.12 * nz[1].fbm(s[j] / 0.4, d[j] / 0.4, 2, footprint=fp_all[j] / 0.4)
                blot = 0.1 * nz[4].fbm(s[j] / 3.0, d[j] / 3.0, 2)
                out[j] = LOT_ALBEDO[mat[lot]] * col(1.0 + g + blot)
        i = np.nonzero(cls == FOREST)[0]
        if len(i):
            _, sp = self._gather(s[i], d[i])
            e = np.abs(d[i]) - sp[SI["edge"]]
            u = s[i] / 0.9 + e / 1.7
            v = z_all[i] / 0.9 + e / 2.3
            n1 = nz[2].fbm(u, v, 2)
            snowy = (n1 > 0.3)[:, None]
            dark = SPRUCE * col(1.0 + 0.6 * nz[1](u * 3.0, v * 3.0))
            out[i] = np.where(snowy, SNOW * 0.6, dark)
        return np.clip(out, 0.0, 1.0)

    # ------------------------------------------------------------------ helpers for placement
    def side_params(self, s: float, side: int) -> np.ndarray:
        """Cross-section parameters (K, 1) at arc length s on side 0 (left) or 1 (right)."""
        d = 1.0 if side == 0 else -1.0
        return self._gather(np.array([s]), np.array([d]))[1]

    def cross_section(self, s: np.ndarray, side: int) -> dict[str, np.ndarray]:
        """Nominal cross-section at arc lengths ``s`` on side 0 (left) or 1 (right): distances
        (m, from the centreline for ``edge``, beyond the road edge for the others), heights (m)."""
        s = np.atleast_1d(np.asarray(s, float))
        _, sp = self._gather(s, np.full(len(s), 1.0 if side == 0 else -1.0))
        b0, bank_w, sw0, ditch0, far0 = self.layout(sp)
        keep = 1.0 - smoothstep((sp[SI["drv"]] - 0.3) * 2.5)
        return {
            "edge": sp[SI["edge"]], "bank_start": b0, "bank_width": bank_w,
            "bank_height": sp[SI["hb"]] * keep, "distinct": sp[SI["q"]],
            "curb": sp[SI["hc"]] * keep, "sidewalk_start": sw0, "sidewalk_width": sp[SI["wsw"]],
            "ditch_depth": sp[SI["D"]], "far_start": far0, "driveway": sp[SI["drv"]],
            "flush": sp[SI["flush"]], "material": sp[SI["mat"]],
        }

    def place(self, s: float, d: float) -> tuple[np.ndarray, float]:
        """World (x, y, z) on the ground at (s, d) and the road heading there."""
        xy = self.sd_to_xy(np.array([s]), np.array([d]))[0]
        z = self.height(np.array([s]), np.array([d]))[0]
        return np.array([xy[0], xy[1], z]), float(self.heading_at(s))

    def objects_near(self, xy: np.ndarray, radius: float) -> list[ob.Prim]:
        if not len(self.objects):
            return []
        dist = np.hypot(*(self._obj_centres[:, :2] - xy).T)
        return [self.objects[i] for i in np.nonzero(dist < radius)[0]]

    # ------------------------------------------------------------------ static objects
    def _populate(self, streams):
        self.objects.extend(populate(self, streams))
