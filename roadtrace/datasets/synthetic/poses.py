"""The ego vehicle's drive along the road and the GNSS/INS stream it records.

Vehicle geometry (the lidar frame is the body frame: x forward, y left, z up):

* the lidar is ``LIDAR_HEIGHT`` (2.1 m; ``LidarModel.height`` sets another) above the ground
  point it drives over, so the front-axle centre (2 m ahead) is at (2, 0, -2.1) on flat
  ground: LabelerConfig's defaults (a sequence with another height records its origin points
  in its ``sequence.json`` params);
* the GNSS antenna is at ``ANTENNA`` in the lidar frame, on the vehicle's centre line, so
  the future antenna positions trace the ground path of the vehicle's centre line;
* ``GNSS2LIDAR`` maps the GNSS vehicle frame (x right, y forward) to the lidar frame:
  x_l = y' + ANTENNA_x, y_l = -x' + ANTENNA_y.

Azimuths are referenced to UTM *grid* north (what method.md step 1 assumes when it rotates
UTM offsets by the azimuth); a true-north INS azimuth differs from it by the meridian
convergence (about -1.9 degrees at 24.8 E in zone 35).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from roadtrace.labeler.frame import PoseStream
from roadtrace.labeler.geometry import latlon_to_utm, utm_to_latlon
from .noise import Smooth1D, Streams
from .world import MI, World

GNSS_RATE = 20.0  # Hz
LIDAR_HEIGHT = 2.1  # m above ground
ANTENNA = np.array([-0.6, 0.0, 0.05])  # antenna position in the lidar frame, m
GNSS2LIDAR = np.array(
    [[0.0, 1.0, 0.0, ANTENNA[0]], [-1.0, 0.0, 0.0, ANTENNA[1]], [0.0, 0.0, 1.0, ANTENNA[2]], [0, 0, 0, 1.0]]
)
ORIGIN_LATLON = (60.18, 24.83)  # Espoo, Finland


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def body_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """World <- body rotation; pitch > 0 nose up, roll > 0 left side up."""
    return rot_z(yaw) @ rot_y(-pitch) @ rot_x(roll)


def ar1(rng: np.random.Generator, n: int, sigma: float, tau_samples: float) -> np.ndarray:
    """A smooth stationary noise (first-order autoregressive) of standard deviation ``sigma``."""
    from scipy.signal import lfilter

    a = np.exp(-1.0 / max(tau_samples, 1e-9))
    x0 = rng.normal(0.0, sigma)
    e = rng.normal(0.0, sigma * np.sqrt(1 - a * a), n)
    return lfilter([1.0], [1.0, -a], e, zi=[a * x0])[0]


@dataclass(frozen=True)
class GnssModel:
    """The errors of the recorded GNSS/INS stream (the truth stays the drive's own).

    ``position_noise``: m, standard deviation of the east and north errors, each a smooth
    AR(1) noise of correlation time ``position_tau`` s; ``heading_noise``: degrees, the
    azimuth's error, smooth with ``heading_tau`` s; ``heading_bias``: degrees added to every
    azimuth (an INS's misalignment; a true-north azimuth read as grid north is about -1.9
    here); ``latency``: s by which the stream lags the sensors (sample k reports the truth of
    time t_k - latency: unsynchronised clocks).  The defaults are the RTK-grade stream every
    earlier sequence was made with (3 cm, 0.15 degree, no bias, no latency): other values
    change only the recorded poses, never the scene, the scans, the images or the ground
    truth.  A bad value raises ValueError naming it."""

    position_noise: float = 0.03
    heading_noise: float = 0.15
    heading_bias: float = 0.0
    position_tau: float = 2.0
    heading_tau: float = 3.0
    latency: float = 0.0

    def __post_init__(self):
        for name in ("position_noise", "heading_noise", "heading_bias", "position_tau", "heading_tau", "latency"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"gnss {name}: must be a finite number, got {v!r}")
        for name, hi in (("position_noise", 5.0), ("heading_noise", 5.0)):
            if not 0.0 <= float(getattr(self, name)) <= hi:
                raise ValueError(f"gnss {name}: must lie in [0, {hi:g}], got {getattr(self, name)}")
        if not abs(float(self.heading_bias)) <= 10.0:
            raise ValueError(f"gnss heading_bias: must lie in [-10, 10] degrees, got {self.heading_bias}")
        for name in ("position_tau", "heading_tau"):
            if not float(getattr(self, name)) > 0.0:
                raise ValueError(f"gnss {name}: must be > 0 s, got {getattr(self, name)}")
        if not abs(float(self.latency)) <= 1.0:
            raise ValueError(f"gnss latency: must lie in [-1, 1] s, got {self.latency}")


def azimuth_from_yaw(yaw: np.ndarray) -> np.ndarray:
    """Degrees clockwise from (grid) north, from a heading in radians counter-clockwise from east."""
    return np.mod(90.0 - np.rad2deg(yaw), 360.0)


@dataclass
class Drive:
    """Per pose sample: true vehicle state, the recorded (noisy) pose stream, frame indices."""

    t: np.ndarray  # s
    s: np.ndarray  # centreline arc length of the lidar's ground point
    d: np.ndarray  # lateral offset of the vehicle's centre line
    ground: np.ndarray  # (M, 3) world ground point under the lidar (the vehicle's centre line)
    lidar_pos: np.ndarray  # (M, 3) world
    R_wl: np.ndarray  # (M, 3, 3) world <- lidar
    antenna: np.ndarray  # (M, 3) true antenna position, world
    poses: PoseStream  # recorded lat, lon, azimuth (noisy)
    frame_ids: np.ndarray  # (F,) pose index of each frame
    origin_en: tuple[float, float]  # UTM easting/northing of world (0, 0)


def drive(world: World, frames: int, every: float, seed: int, s_first: float, tail: float = 125.0,
          lidar_height: float = LIDAR_HEIGHT, gnss: GnssModel | None = None) -> Drive:
    """Drive the ego lane from ``s_first - 20`` to ``tail`` metres past the last frame, the
    lidar ``lidar_height`` metres above the ground under the vehicle, the poses recorded
    with ``gnss``'s errors (default ``GnssModel()``)."""
    gnss = GnssModel() if gnss is None else gnss
    streams = Streams(seed, 2)
    rng = streams("main")
    dt = 1.0 / GNSS_RATE
    sub = world.cfg.scene == "suburb"
    v0 = rng.uniform(8.0, 11.0) if sub else rng.uniform(11.0, 15.0)
    s_end = s_first + (frames - 1) * every + tail
    if s_end > world.length - 1:
        raise ValueError(f"frames/every: drive to {s_end:.0f} m exceeds the world length {world.length:.0f} m")
    s0 = s_first - 20.0
    n_max = int(np.ceil((s_end - s0) / (0.75 * v0) / dt)) + 10
    speed = v0 * (1.0 + 0.12 * Smooth1D(streams("speed"), n_max * dt, 8.0)(np.arange(n_max) * dt))
    s = s0 + np.concatenate([[0.0], np.cumsum(speed[:-1] * dt)])
    n = int(np.searchsorted(s, s_end)) + 1
    s = s[:n]
    t = np.arange(n) * dt
    # lateral position: lane centre plus a slow wander (right-hand traffic)
    wander = Smooth1D(streams("wander"), world.length, 25.0)

    def lateral(x):
        return np.interp(x, world.st, world.lane_center_r) + 0.15 * wander(x)

    d = lateral(s)
    # plan-view path and heading, from a fine resampling of the path (a fixed 0.1 m lattice)
    sf = 0.1 * np.arange(np.floor((s0 - 5.0) / 0.1), np.ceil((s_end + 5.0) / 0.1))
    pf = world.sd_to_xy(sf, lateral(sf))
    yf = np.unwrap(np.arctan2(np.gradient(pf[:, 1]), np.gradient(pf[:, 0])))
    xy = world.sd_to_xy(s, d)
    yaw = np.interp(s, sf, yf)
    # ground under the vehicle: the smooth road (crown and grade, no roughness)
    zc = np.interp(s, world.st, world.mid[MI["zc"]])
    cf = np.interp(s, world.st, world.mid[MI["cf"]])
    # the body rests on its wheels (tracks 1.7 m apart): height and roll from the road under them
    z_left = zc - cf * np.abs(d + 0.85)
    z_right = zc - cf * np.abs(d - 0.85)
    z_ground = 0.5 * (z_left + z_right)
    grade = (np.interp(s + 1.5, world.st, world.mid[MI["zc"]]) - np.interp(s - 1.5, world.st, world.mid[MI["zc"]])) / 3.0
    pitch = np.arctan(grade) + ar1(streams("pitch"), n, np.deg2rad(0.08), 0.5 * GNSS_RATE)
    roll = np.arctan((z_left - z_right) / 1.7) + ar1(streams("roll"), n, np.deg2rad(0.08), 0.5 * GNSS_RATE)
    R = np.stack([body_rotation(a, b, c) for a, b, c in zip(yaw, pitch, roll)])
    ground = np.column_stack([xy, z_ground])
    lidar = ground + R @ np.array([0.0, 0.0, lidar_height])
    antenna = lidar + R @ ANTENNA
    # recorded stream: smooth position and heading noise (GnssModel; by default a few cm and
    # ~0.15 degree), the same random streams whatever their size
    e0, n0 = latlon_to_utm(np.array([ORIGIN_LATLON[0]]), np.array([ORIGIN_LATLON[1]]))
    off = rng.uniform(-1500.0, 1500.0, 2)
    oe, on = float(e0[0] + off[0]), float(n0[0] + off[1])
    ne = ar1(streams("east"), n, gnss.position_noise, gnss.position_tau * GNSS_RATE)
    nn = ar1(streams("north"), n, gnss.position_noise, gnss.position_tau * GNSS_RATE)
    na = ar1(streams("heading"), n, gnss.heading_noise, gnss.heading_tau * GNSS_RATE) + gnss.heading_bias
    rec_xy, rec_yaw = antenna[:, :2], yaw
    if gnss.latency:  # sample k reports the truth of time t_k - latency (held at the ends)
        tr = t - gnss.latency
        rec_xy = np.column_stack([np.interp(tr, t, antenna[:, 0]), np.interp(tr, t, antenna[:, 1])])
        rec_yaw = np.interp(tr, t, yaw)
    lat, lon = utm_to_latlon(oe + rec_xy[:, 0] + ne, on + rec_xy[:, 1] + nn, *ORIGIN_LATLON)
    az = np.mod(azimuth_from_yaw(rec_yaw) + na, 360.0)
    targets = s_first + every * np.arange(frames)
    frame_ids = np.searchsorted(s, targets)
    return Drive(t, s, d, ground, lidar, R, antenna, PoseStream(lat, lon, az), frame_ids, (oe, on))
