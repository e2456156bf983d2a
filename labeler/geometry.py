"""Projection, UTM and planar transforms: small pure functions, arrays in, arrays out."""
from __future__ import annotations

import numpy as np


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 homogeneous transform to (N, 3) points."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def project_points(
    points_lidar: np.ndarray, K: np.ndarray, extrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project lidar points to pixels.

    Returns ``uv`` (N, 2) float64 pixel coordinates (u right, v down; NaN where the point is
    behind the camera) and ``depth`` (N,) in the camera frame.  Points with depth <= 0 are
    never projected (their uv is NaN).
    """
    pts = np.asarray(points_lidar, dtype=np.float64).reshape(-1, 3)
    E = np.asarray(extrinsics, dtype=np.float64)
    P = np.asarray(K, dtype=np.float64) @ E[:3, :]
    h = pts @ P[:, :3].T  # one 3x4 product (K [R | t]) a point
    h += P[:, 3]
    depth = pts @ E[2, :3] + E[2, 3]
    w = h[:, 2].copy()
    w[~(depth > 0)] = np.nan  # behind the camera (or on its plane): never projected
    uv = h[:, :2] / w[:, None]
    return uv, depth


def latlon_to_utm(lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Latitude/longitude (degrees) to UTM easting/northing (m), all in the first sample's zone.

    Forcing one zone keeps a path that crosses a zone border continuous.
    """
    import utm

    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    if lat.size == 0:
        return np.zeros(0), np.zeros(0)
    _, _, zone, letter = utm.from_latlon(float(lat[0]), float(lon[0]))
    e, n, _, _ = utm.from_latlon(lat, lon, force_zone_number=zone, force_zone_letter=letter)
    return np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64)


def utm_to_latlon(e: np.ndarray, n: np.ndarray, lat0: float, lon0: float):
    """Inverse of :func:`latlon_to_utm`, in the zone of (lat0, lon0)."""
    import utm

    _, _, zone, letter = utm.from_latlon(float(lat0), float(lon0))
    lat, lon = utm.to_latlon(np.asarray(e, float), np.asarray(n, float), zone, letter, strict=False)
    return np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)


def enu_to_gnss_vehicle(e: np.ndarray, n: np.ndarray, a0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate east/north offsets into the GNSS vehicle frame (y forward, x right).

    x' = E cos a0 - N sin a0,  y' = E sin a0 + N cos a0, with a0 the azimuth (clockwise from
    north) of the first pose.
    """
    a0 = np.deg2rad(a0_deg)
    c, s = np.cos(a0), np.sin(a0)
    return e * c - n * s, e * s + n * c


def apply_planar(T: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply the planar part (x, y rows/cols and translation) of a 4x4 transform."""
    xo = T[0, 0] * x + T[0, 1] * y + T[0, 3]
    yo = T[1, 0] * x + T[1, 1] * y + T[1, 3]
    return xo, yo


def azimuth_of(points_xy: np.ndarray) -> np.ndarray:
    """atan2(y, x) of (N, 2+) points, radians."""
    return np.arctan2(points_xy[:, 1], points_xy[:, 0])
