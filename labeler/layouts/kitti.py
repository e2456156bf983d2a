"""A small reader for single KITTI object-benchmark frames (velodyne .bin, calib, image).

KITTI has no pose stream for the object benchmark, so the frame gets a straight-ahead one
(the vehicle keeps its lane), and the labeler parameters for KITTI's vehicle come back as
an overrides mapping for :func:`labeler.config.from_mapping`.

* Rings: the HDL-64E points are stored in firing order, ring after ring, each ring one turn
  starting at the front; the azimuth measured in [0, 2 pi) therefore wraps once per ring.
  The file's ring order is not lowest-beam-first, so the recovered rings are sorted by their
  median elevation (ring 0 = lowest beam).
* Calibration: a lidar point x projects as P2 . R0_rect . Tr_velo_to_cam . x.  P2 = K [I | t]
  with t != 0 for camera 2, so K = P2[:, :3] and the extrinsics are
  R0_rect(4x4) . Tr_velo_to_cam(4x4) with K^-1 P2[:, 3] added to their translation: then
  K (E x) == P2 R0 Tr x.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..frame import Calibration, Frame, FrameError, OriginPoints, PoseStream, Scan
from ..geometry import latlon_to_utm, utm_to_latlon

__all__ = [
    "KITTI_PARAMS",
    "KITTI_OCCLUSION_RANGE_MARGIN",
    "GNSS2LIDAR",
    "read_velodyne",
    "recover_rings",
    "scan_from_velodyne",
    "read_calib",
    "kitti_calibration",
    "read_objects",
    "straight_ahead_poses",
    "read_kitti_frame",
]

# Labeler parameters for KITTI's vehicle and its HDL-64E (lidar 1.73 m above the ground;
# the seed paper's authors used front-wheel ground points at (1.9, +/-0.8, -1.73) for
# KITTI-360's vehicle):
# * track_width 1.6 m: wheel targets at +/-0.8 m, the origin wheels' spacing;
# * max_center2wheel_distance 1.6 m: twice the half track, the ratio of the authors' 2 m to
#   their 1 m (the default 2 m lets the lowest beams' hood returns pass as wheel points);
# * gradient_label_std 0.05 m: the HDL-64E samples a ring every ~0.09 deg, 2x the points of
#   the authors' VLP-32C at 0.2 deg, so millimetre range noise sums into G twice as fast;
#   0.05 still puts a 10 cm kerb at l_g < 0.02.
KITTI_PARAMS: dict[str, Any] = {
    "center_scan_loc": [1.9, 0.0, -1.73],
    "l_wheel_scan_loc": [1.9, 0.8, -1.73],
    "r_wheel_scan_loc": [1.9, -0.8, -1.73],
    "track_width": 1.6,
    "max_center2wheel_distance": 1.6,
    "gradient_label_std": 0.05,
}

# For labeler.trajectory.fit_trajectory(..., occlusion_range_margin=...): KITTI's lidar sits
# only 8 cm above camera 2, so its low beams see the road under a car ahead while only the
# higher beams hit the car; ranking occluders by ring alone then misses the car.  Points at
# least 10 cm nearer than a wheel point (3-5x the HDL-64E's range noise) count as nearer.
KITTI_OCCLUSION_RANGE_MARGIN = 0.1

# GNSS vehicle frame (x right, y forward) -> lidar frame (x forward, y left)
GNSS2LIDAR = np.array(
    [[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def read_velodyne(path: str | Path) -> np.ndarray:
    """A KITTI velodyne scan: (N, 4) float32 x, y, z, reflectance."""
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except OSError as e:
        raise FrameError(f"velodyne {path}: cannot read ({e.strerror})") from None
    if raw.size % 4:
        raise FrameError(f"velodyne {path}: size {raw.size * 4} bytes is not a multiple of 16")
    return raw.reshape(-1, 4)


def recover_rings(points: np.ndarray) -> tuple[np.ndarray, int]:
    """Ring index per point from the firing order, ring 0 = lowest beam.

    Splits where the azimuth atan2(y, x) mod 2 pi drops by more than pi (one wrap per
    ring), then orders the pieces by their median elevation angle.  Non-finite points are
    assigned to the ring they were fired in (their neighbours decide) and should be dropped
    by the caller.  Returns (ring (N,) int32, n_rings).
    """
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    if n == 0:
        return np.zeros(0, np.int32), 0
    az = np.arctan2(p[:, 1], p[:, 0]) % (2 * np.pi)
    fin = np.isfinite(az)
    # carry the last finite azimuth over non-finite points so they do not split a ring
    idx = np.where(fin, np.arange(n), 0)
    np.maximum.accumulate(idx, out=idx)
    az_f = az[idx] if fin.any() else np.zeros(n)
    piece = np.concatenate([[0], np.cumsum(np.diff(az_f) < -np.pi)])
    n_pieces = int(piece[-1]) + 1
    elev = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    med = np.array(
        [np.nanmedian(e) if np.isfinite(e).any() else np.inf
         for e in np.split(elev, np.flatnonzero(np.diff(piece)) + 1)]
    )
    rank = np.empty(n_pieces, dtype=np.int32)
    rank[np.argsort(med, kind="stable")] = np.arange(n_pieces, dtype=np.int32)
    return rank[piece], n_pieces


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """A KITTI calib file as a dict of flat float arrays (P0-P3, R0_rect, Tr_velo_to_cam, ...)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FrameError(f"calib {path}: cannot read ({e.strerror})") from None
    out: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        if ":" not in line:
            continue
        key, vals = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(x) for x in vals.split()])
        except ValueError:
            raise FrameError(f"calib {path}: {key.strip()}: not a list of numbers") from None
    return out


def _need(calib: dict, key: str, size: int) -> np.ndarray:
    if key not in calib:
        raise FrameError(f"calib: {key}: missing")
    a = np.asarray(calib[key], dtype=np.float64).reshape(-1)
    if a.size != size:
        raise FrameError(f"calib: {key}: expected {size} numbers, got {a.size}")
    return a


def kitti_calibration(calib: dict[str, np.ndarray], camera: int = 2) -> Calibration:
    """Calibration of camera ``camera`` (2 = left colour) with K (E x) == P R0 Tr x."""
    P = _need(calib, f"P{camera}", 12).reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = _need(calib, "R0_rect", 9).reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3, :] = _need(calib, "Tr_velo_to_cam", 12).reshape(3, 4)
    K = P[:, :3].copy()
    E = R0 @ Tr
    E[:3, 3] += np.linalg.solve(K, P[:, 3])
    return Calibration(K, np.zeros(5), E, GNSS2LIDAR)


def read_objects(path: str | Path) -> list[dict[str, Any]]:
    """KITTI object labels: type, bbox (x1, y1, x2, y2), dimensions (h, w, l), location
    (x, y, z) in the rectified camera frame, rotation_y."""
    objs = []
    for line in Path(path).read_text().splitlines():
        f = line.split()
        if len(f) < 15:
            continue
        v = [float(x) for x in f[1:15]]
        objs.append({
            "type": f[0], "truncated": v[0], "occluded": int(v[1]), "alpha": v[2],
            "bbox": tuple(v[3:7]), "dimensions": tuple(v[7:10]), "location": tuple(v[10:13]),
            "rotation_y": v[13],
        })
    return objs


def straight_ahead_poses(
    length: float = 120.0,
    step: float = 0.5,
    lat0: float = 49.0118,
    lon0: float = 8.4245,
    azimuth: float = 0.0,
) -> PoseStream:
    """Poses every ``step`` m for ``length`` m straight ahead (at ``azimuth``, degrees
    clockwise from north) from (lat0, lon0): the vehicle keeping its lane."""
    s = np.arange(0.0, length + 1e-9, step)
    e0, n0 = latlon_to_utm(np.array([lat0]), np.array([lon0]))
    a = np.deg2rad(azimuth)
    lat, lon = utm_to_latlon(e0[0] + s * np.sin(a), n0[0] + s * np.cos(a), lat0, lon0)
    return PoseStream(lat, lon, np.full(len(s), float(azimuth)))


def scan_from_velodyne(raw: np.ndarray, min_z: float | None, max_range: float | None) -> Scan:
    """A Scan of a KITTI velodyne array (N, 4) in firing order: rings from the firing
    order, then points below ``min_z`` or beyond ``max_range`` (3-D, m) dropped.
    Non-finite points stay (the labeler counts and skips them)."""
    ring, n_rings = recover_rings(raw[:, :3])
    pts = raw[:, :3].astype(np.float64)
    keep = np.ones(len(pts), dtype=bool)
    if min_z is not None:
        keep &= ~(pts[:, 2] < min_z)
    if max_range is not None:
        keep &= ~(np.einsum("ij,ij->i", pts, pts) > max_range * max_range)
    return Scan(pts[keep], ring[keep], n_rings)


def read_kitti_frame(
    bin_path: str | Path,
    calib_path: str | Path,
    image_path: str | Path,
    poses: PoseStream | None = None,
    min_z: float | None = -3.0,
    name: str | None = None,
) -> tuple[Frame, dict[str, Any]]:
    """One KITTI frame and the labeler parameter overrides for KITTI's vehicle.

    ``poses`` defaults to :func:`straight_ahead_poses`.  ``min_z`` drops points more than
    that far below the sensor (m; KITTI's lidar is 1.73 m up): the HDL-64E returns
    multipath ghosts mirrored below the road (this scan has one 24.7 m below the sensor,
    and a cluster 5.9 m below, in the lane ahead), which would otherwise pass the centre
    filters (they do not climb) and read as huge gradients.  ``None`` keeps every point.
    """
    import cv2

    scan = scan_from_velodyne(read_velodyne(bin_path), min_z, None)
    img = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if img is None:
        raise FrameError(f"image {image_path}: cannot read")
    calib = kitti_calibration(read_calib(calib_path))
    params = dict(KITTI_PARAMS)
    origin = OriginPoints(
        np.array(params["center_scan_loc"]), np.array(params["l_wheel_scan_loc"]),
        np.array(params["r_wheel_scan_loc"]),
    )
    frame = Frame(
        name or Path(bin_path).stem,
        np.ascontiguousarray(img[:, :, ::-1]),
        scan,
        poses if poses is not None else straight_ahead_poses(),
        calib,
        origin,
    )
    return frame, params
