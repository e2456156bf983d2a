"""Hand-built scans and frames whose answers are known.

A tiny analytic ray caster: a ground plane, solid axis-aligned boxes (banks, a van, an
occluder) and rings of rays at given elevations.  Poses are placed at known lidar-frame
positions by inverting method step 1 (lidar -> GNSS vehicle -> ENU -> UTM -> lat/lon).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roadtrace.labeler.config import LabelerConfig
from roadtrace.labeler.frame import Calibration, Frame, OriginPoints, PoseStream, Scan
from roadtrace.labeler.geometry import latlon_to_utm, utm_to_latlon

LAT0, LON0 = 60.18, 24.83
LIDAR_HEIGHT = 2.1
GROUND_Z = -LIDAR_HEIGHT
# VLP-32C beams that hit flat ground within 100 m from 2.1 m up (17 rings, lowest first)
VLP32_GROUND = (-25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0,
                -3.667, -3.333, -3.0, -2.667, -2.333, -2.0, -1.667, -1.333)
IMAGE_SHAPE = (400, 1224)
ROAD_HALF_WIDTH = 3.5
BANK_HEIGHT = 0.4

# GNSS vehicle frame (x right, y forward) -> lidar (x forward, y left), GNSS 0.5 m behind
GNSS2LIDAR = np.array([[0.0, 1.0, 0.0, -0.5],
                       [-1.0, 0.0, 0.0, 0.0],
                       [0.0, 0.0, 1.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Box:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


def banks(half_width: float = ROAD_HALF_WIDTH, height: float = BANK_HEIGHT) -> list[Box]:
    """Two banks (steps up to a flat top) beside a road of the given half width."""
    z0, z1 = GROUND_Z - 1.0, GROUND_Z + height
    return [Box((-200, half_width, z0), (200, 60, z1)), Box((-200, -60, z0), (200, -half_width, z1))]


def cast(
    elevations_deg=VLP32_GROUND,
    azimuth_step_deg: float = 0.5,
    boxes: list[Box] = (),
    ground_z: float = GROUND_Z,
    max_range: float = 150.0,
    azimuth_range_deg: tuple[float, float] = (-180.0, 180.0),
) -> list[np.ndarray]:
    """Cast one ring of rays per elevation; returns the rings' (n_i, 3) hit points."""
    az = np.deg2rad(np.arange(azimuth_range_deg[0], azimuth_range_deg[1], azimuth_step_deg))
    rings = []
    for el in np.deg2rad(np.asarray(elevations_deg, float)):
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full_like(az, np.sin(el))], 1)
        t = np.full(len(az), np.inf)
        if d[0, 2] < 0:
            t = np.minimum(t, ground_z / d[:, 2])
        for b in boxes:
            lo, hi = np.asarray(b.lo, float), np.asarray(b.hi, float)
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = lo / d, hi / d
            tn = np.nanmax(np.minimum(t1, t2), axis=1)
            tf = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tn <= tf) & (tn > 0)
            t = np.where(hit, np.minimum(t, tn), t)
        ok = t <= max_range
        rings.append(d[ok] * t[ok, None])
    return rings


def calibration(f: float = 600.0, cy: float = 80.0, cam_z: float = -0.3, cam_x: float = 0.3,
                shape=IMAGE_SHAPE, gnss2lidar: np.ndarray = GNSS2LIDAR) -> Calibration:
    """A forward camera slightly ahead of and below the lidar; horizon at row ``cy``."""
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # lidar -> camera axes
    ext = np.eye(4)
    ext[:3, :3] = R
    ext[:3, 3] = -R @ np.array([cam_x, 0.0, cam_z])
    K = np.array([[f, 0, (shape[1] - 1) / 2.0], [0, f, cy], [0, 0, 1.0]])
    return Calibration(K, np.zeros(5), ext, gnss2lidar)


def poses_at(xy_lidar: np.ndarray, heading_rad: np.ndarray, a0_deg: float = 30.0,
             gnss2lidar: np.ndarray = GNSS2LIDAR) -> PoseStream:
    """A pose stream whose step-1 image in the lidar frame is ``xy_lidar`` with the given
    headings (heading_k = a0 - a_k).  The first pose's azimuth is a0."""
    xy = np.asarray(xy_lidar, float).reshape(-1, 2)
    A = gnss2lidar[:2, :2]
    if not np.allclose(xy[0], gnss2lidar[:2, 3]):
        raise ValueError("xy_lidar[0]: the first pose must be the GNSS point (gnss2lidar translation)")
    g = np.linalg.solve(A, (xy - gnss2lidar[:2, 3]).T).T  # GNSS vehicle frame (x', y')
    a0 = np.deg2rad(a0_deg)
    c, s = np.cos(a0), np.sin(a0)
    e = c * g[:, 0] + s * g[:, 1]
    n = -s * g[:, 0] + c * g[:, 1]
    e0, n0 = latlon_to_utm(np.array([LAT0]), np.array([LON0]))
    lat, lon = utm_to_latlon(e0[0] + e, n0[0] + n, LAT0, LON0)
    az = a0_deg - np.rad2deg(np.asarray(heading_rad, float))
    return PoseStream(lat, lon, az)


def straight_poses(length: float = 120.0, step: float = 0.5, a0_deg: float = 30.0) -> PoseStream:
    """Poses straight along lidar +x from the GNSS point (x = -0.5 with GNSS2LIDAR); with a
    calibration whose gnss2lidar moves the GNSS point, the same stream moves with it."""
    x = np.arange(0.0, length + 1e-9, step) + GNSS2LIDAR[0, 3]
    return poses_at(np.stack([x, np.full_like(x, GNSS2LIDAR[1, 3])], 1), np.zeros(len(x)), a0_deg)


def shifted_gnss(dy: float) -> np.ndarray:
    """GNSS2LIDAR with the GNSS point moved ``dy`` m to the left."""
    g = GNSS2LIDAR.copy()
    g[1, 3] += dy
    return g


def origin() -> OriginPoints:
    return OriginPoints.from_config(LabelerConfig())


def make_frame(rings, poses: PoseStream | None = None, calib: Calibration | None = None,
               n_rings: int | None = None, name: str = "synthetic") -> Frame:
    """A frame from a list of rings (lowest first) or a Scan."""
    if isinstance(rings, Scan):
        scan = rings
    else:
        scan = Scan.from_rings(rings)
        if n_rings is not None and n_rings != scan.n_rings:
            scan = Scan(scan.points, scan.ring, n_rings)
    calib = calib or calibration()
    h, w = IMAGE_SHAPE
    img = np.full((h, w, 3), 128, np.uint8)
    return Frame(name, img, scan, poses if poses is not None else straight_poses(), calib, origin())


def road_frame(**kw) -> Frame:
    """Flat road between two banks, the default fixture."""
    return make_frame(cast(boxes=banks(), **kw))


def region(img, box):
    """The pixels of a hand-picked image box ``(u0, u1, v0, v1)`` (u right, v down)."""
    u0, u1, v0, v1 = box
    return img[v0:v1, u0:u1]
