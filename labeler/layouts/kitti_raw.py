"""KITTI raw drives, read in place as the dataset publishes them.

```
DATE_DIR/calib_cam_to_cam.txt         S_rect_0c (w h), R_rect_00 (3x3), P_rect_0c (3x4), ...
DATE_DIR/calib_velo_to_cam.txt        R (3x3), T (3): Velodyne -> camera 0 (unrectified)
DATE_DIR/calib_imu_to_velo.txt        R (3x3), T (3): OXTS/IMU -> Velodyne
DATE_DIR/<drive>/velodyne_points/data/<i>.bin    float32 x, y, z, reflectance, firing order
DATE_DIR/<drive>/velodyne_points/timestamps.txt  one "YYYY-MM-DD hh:mm:ss.fffffffff" per frame
DATE_DIR/<drive>/image_02/data/<i>.png           rectified left colour camera (image_03: right)
DATE_DIR/<drive>/image_02/timestamps.txt
DATE_DIR/<drive>/oxts/data/<i>.txt               lat lon alt roll pitch yaw ... (dataformat.txt)
```

Open it as ``DATE_DIR --drive <drive>`` (``--seq`` is the same option); a drive folder given
directly is taken as its parent with ``--drive`` its name.  Frames are the scans present
(``<i>`` = the frame index, 10 digits); each needs its image, and the OXTS records must run
without a gap from frame 0 to the drive's last record (the future path of the last frames
comes from them).

Conversions, each a small pure function below:

* **Projection** (devkit: ``x_img = P_rect_0c R_rect_00 [R|T]_velo_to_cam x_velo``):
  K = P_rect[:, :3]; extrinsics = R_rect_00 (4x4) . [R|T], with K^-1 P_rect[:, 3] (camera c's
  offset from camera 0 in the rectified frame) added to the translation, so that
  K (E x) == P_rect R_rect [R|T] x.  Images whose size differs from ``S_rect_0c`` get K scaled
  to their size (pixel-centre convention, as cv2.resize samples).
* **Poses**: OXTS gives the IMU's lat/lon and its attitude (roll, pitch, yaw; yaw 0 = east,
  counter-clockwise; R = Rz(yaw) Ry(pitch) Rx(roll) maps the IMU frame x forward, y left,
  z up to east-north-up, as the devkit's convertOxtsToPose).  The labeler wants, per sample,
  the position of one point fixed on the vehicle and the vehicle's azimuth clockwise from
  UTM *grid* north (method step 1 rotates UTM offsets by it).  The point is the front-axle
  centre ``center_scan_loc`` (lidar frame): its track is the track the front wheels' midpoint
  drives, so the trajectory polygon that starts at the front wheels follows it.  Through
  ``calib_imu_to_velo.txt`` (the IMU sits 0.81 m behind, 0.32 m left of and 0.80 m below the
  lidar) the point and the lidar's x axis are carried into east-north-up, then rotated by the
  meridian convergence into the UTM grid (0.43 degrees in Karlsruhe: 0.75 m sideways at 100 m
  if ignored).  ``gnss2lidar`` is then the pure axis change of that reference frame
  (x right, y forward, origin at the point) into the lidar frame.
* **Rings**: recovered from the firing order (:func:`labeler.layouts.kitti.recover_rings`).
* **Timestamps**: lidar (``timestamps.txt``: the scan facing forward, when the cameras are
  triggered) and camera stamps of each frame are compared; frames that differ by more than
  ``max_time_offset`` are reported in ``Sequence.checks`` (``roadtrace info`` prints them,
  the autolabel manifest keeps them), never silently dropped.

The recording's labeler parameters (the VW Passat's wheel-contact points, the HDL-64E's
height and range) come from ``labeler/params/kitti_raw.yaml``; a user's params override them.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from ..config import ConfigError, LabelerConfig, from_mapping
from ..frame import Calibration, Frame, FrameError, OriginPoints, PoseStream, Scan, Sequence
from ..geometry import latlon_to_utm, utm_to_latlon
from roadtrace.core import atomic
from .kitti import read_velodyne, scan_from_velodyne
from .native import LayoutError

__all__ = [
    "PARAMS_FILE",
    "MAX_TIME_OFFSET",
    "is_kitti_raw",
    "resolve_drive",
    "list_drives",
    "read_calib_file",
    "rigid",
    "read_timestamps",
    "read_oxts",
    "oxts_rotation",
    "reference_poses",
    "reference_gnss2lidar",
    "rectified_calibration",
    "scan_from_velodyne",
    "frame_stamps",
    "time_checks",
    "recording_config",
    "read_drive",
]

PARAMS_FILE = Path(__file__).resolve().parent.parent / "params" / "kitti_raw.yaml"
MAX_TIME_OFFSET = 0.02  # s: lidar vs camera stamp of one frame (the cameras fire on the lidar)
CALIB_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")
DEFAULT_CAMERA = "image_02"


# --------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------
def read_calib_file(path: str | Path) -> dict[str, np.ndarray | str]:
    """A KITTI calibration text file: ``key: numbers`` per line as float arrays; lines
    whose value is not numeric (``calib_time: 09-Jan-2012 13:57:47``) stay text."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise LayoutError(f"{path}: missing calibration file") from None
    except OSError as e:
        raise LayoutError(f"{path}: cannot read ({e.strerror})") from None
    out: dict[str, np.ndarray | str] = {}
    for line in text.splitlines():
        if ":" not in line:
            continue
        key, vals = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(x) for x in vals.split()], dtype=np.float64)
        except ValueError:
            out[key.strip()] = vals.strip()
    return out


def need(calib: Mapping, key: str, size: int, path: str | Path) -> np.ndarray:
    """``calib[key]`` as ``size`` numbers, or a LayoutError naming the file and the key."""
    if key not in calib:
        raise LayoutError(f"{path}: {key}: missing")
    a = calib[key]
    if isinstance(a, str):
        raise LayoutError(f"{path}: {key}: not a list of numbers")
    if a.size != size:
        raise LayoutError(f"{path}: {key}: expected {size} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise LayoutError(f"{path}: {key}: contains NaN or infinite values")
    return a


def rigid(R: np.ndarray, T: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a rotation (9 or 3x3) and a translation (3)."""
    M = np.eye(4)
    M[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    M[:3, 3] = np.asarray(T, dtype=np.float64).reshape(3)
    return M


def read_timestamps(path: str | Path) -> np.ndarray:
    """Seconds (float64, from the first line's midnight) of a KITTI timestamps file."""
    path = Path(path)
    try:
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    except FileNotFoundError:
        raise LayoutError(f"{path}: missing timestamps file") from None
    try:
        t = np.array(lines, dtype="datetime64[ns]")
    except ValueError as e:
        raise LayoutError(f"{path}: not 'YYYY-MM-DD hh:mm:ss.fffffffff' lines ({e})") from None
    if len(t) == 0:
        return np.zeros(0)
    day = t[0].astype("datetime64[D]")
    return (t - day).astype(np.int64) * 1e-9


OXTS_FIELDS = ("lat", "lon", "alt", "roll", "pitch", "yaw")


def read_oxts(paths: list[Path]) -> np.ndarray:
    """(M, 6) lat, lon, alt, roll, pitch, yaw of OXTS record files (the first six of the 30
    fields of ``dataformat.txt``; the others may be ``nan``)."""
    out = np.empty((len(paths), 6))
    for k, p in enumerate(paths):
        try:
            vals = p.read_text().split()
        except FileNotFoundError:
            raise LayoutError(f"{p}: missing OXTS record") from None
        try:
            rec = np.array([float(x) for x in vals[:6]])
        except ValueError:
            raise LayoutError(f"{p}: not a list of numbers") from None
        if len(rec) < 6:
            raise LayoutError(f"{p}: {len(rec)} fields, expected at least 6 ({', '.join(OXTS_FIELDS)})")
        bad = [OXTS_FIELDS[j] for j in range(6) if not np.isfinite(rec[j])]
        if bad:
            raise LayoutError(f"{p}: {', '.join(bad)}: not finite")
        out[k] = rec
    return out


# --------------------------------------------------------------------------------------
# poses (pure)
# --------------------------------------------------------------------------------------
def oxts_rotation(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(M, 3, 3) R = Rz(yaw) Ry(pitch) Rx(roll): IMU frame (x forward, y left, z up) to
    east-north-up (OXTS RT3000 manual; the KITTI devkit's convertOxtsToPose)."""
    r, p, y = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty((len(r), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def reference_poses(
    lat: np.ndarray,
    lon: np.ndarray,
    R_enu_imu: np.ndarray,
    T_lidar_imu: np.ndarray,
    reference: np.ndarray,
) -> PoseStream:
    """The pose stream of a point fixed on the vehicle, for the labeler.

    ``lat``, ``lon`` (M,) degrees and ``R_enu_imu`` (M, 3, 3) are the IMU's positions and
    attitudes (IMU frame -> east-north-up, true north); ``T_lidar_imu`` (4x4) maps IMU
    coordinates to lidar coordinates; ``reference`` (3,) is the point in the lidar frame.
    Returns its lat/lon and the azimuth of the lidar's x axis, degrees clockwise from UTM
    grid north (the zone of the first sample).
    """
    lat = np.asarray(lat, dtype=np.float64).reshape(-1)
    lon = np.asarray(lon, dtype=np.float64).reshape(-1)
    if len(lat) == 0:
        return PoseStream(np.zeros(0), np.zeros(0), np.zeros(0))
    m = len(lat)
    e, n = latlon_to_utm(np.concatenate([lat, lat + 1e-5]), np.concatenate([lon, lon]))
    beta = np.arctan2(e[m:] - e[:m], n[m:] - n[:m])  # grid convergence: true north in the grid
    c, s = np.cos(-beta), np.sin(-beta)
    Rz = np.zeros((m, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    R_grid_imu = Rz @ np.asarray(R_enu_imu, dtype=np.float64).reshape(m, 3, 3)
    T_imu_lidar = np.linalg.inv(np.asarray(T_lidar_imu, dtype=np.float64))
    p_imu = T_imu_lidar[:3, :3] @ np.asarray(reference, dtype=np.float64).reshape(3) + T_imu_lidar[:3, 3]
    d = R_grid_imu @ p_imu  # (m, 3): IMU -> reference point, grid east-north-up
    x_axis = R_grid_imu @ T_imu_lidar[:3, 0]  # the lidar's x axis, grid east-north-up
    az = np.mod(np.rad2deg(np.arctan2(x_axis[:, 0], x_axis[:, 1])), 360.0)
    lat_r, lon_r = utm_to_latlon(e[:m] + d[:, 0], n[:m] + d[:, 1], lat[0], lon[0])
    return PoseStream(lat_r, lon_r, az)


def reference_gnss2lidar(reference: np.ndarray) -> np.ndarray:
    """gnss2lidar for :func:`reference_poses`: the pose frame (x right, y forward, origin at
    ``reference``, forward = the lidar's x axis) in the lidar frame (x forward, y left)."""
    x, y, z = np.asarray(reference, dtype=np.float64).reshape(3)
    return np.array([[0.0, 1.0, 0.0, x], [-1.0, 0.0, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


def rectified_calibration(
    P_rect: np.ndarray,
    R_rect: np.ndarray,
    T_cam_velo: np.ndarray,
    calib_size: tuple[float, float],
    image_size: tuple[int, int],
    gnss2lidar: np.ndarray,
) -> Calibration:
    """Calibration with K (E x) == P_rect R_rect T_cam_velo x for a rectified image of
    ``calib_size`` (w, h), then K scaled to ``image_size`` (w, h) when they differ."""
    P = np.asarray(P_rect, dtype=np.float64).reshape(3, 4)
    K = P[:, :3].copy()
    R4 = np.eye(4)
    R4[:3, :3] = np.asarray(R_rect, dtype=np.float64).reshape(3, 3)
    E = R4 @ np.asarray(T_cam_velo, dtype=np.float64)
    E[:3, 3] += np.linalg.solve(K, P[:, 3])
    calib = Calibration(K, np.zeros(5), E, gnss2lidar)
    (W, H), (w, h) = calib_size, image_size
    if (int(round(W)), int(round(H))) != (int(w), int(h)):
        calib = calib.resized(w / float(W), h / float(H))
    return calib


def frame_stamps(path: Path, idx: list[int]) -> np.ndarray | None:
    """The stamps of frames ``idx`` from a timestamps file (line = frame index); None when
    the file is absent (reported, not fatal)."""
    if not path.is_file():
        return None
    t = read_timestamps(path)
    if len(t) <= idx[-1]:
        raise LayoutError(f"{path}: {len(t)} lines, frame {idx[-1]} needs {idx[-1] + 1}")
    return t[idx]


def time_checks(
    names: list[str], lidar_t: np.ndarray | None, camera_t: np.ndarray | None, tolerance: float
) -> dict:
    """Per-frame lidar - camera stamp offsets: the worst one and the frames beyond
    ``tolerance`` (s).  ``None`` stamps: reported as missing."""
    out: dict = {"time_tolerance_s": tolerance}
    if lidar_t is None or camera_t is None:
        out["timestamps"] = "missing"
        return out
    dt = np.asarray(lidar_t, dtype=np.float64) - np.asarray(camera_t, dtype=np.float64)
    out["time_offset_max_s"] = round(float(np.max(np.abs(dt))), 6) if len(dt) else 0.0
    out["frames_out_of_sync"] = {n: round(float(d), 6) for n, d in zip(names, dt) if abs(d) > tolerance}
    return out


def recording_config(params_file: Path, overrides: Mapping | None) -> LabelerConfig:
    """The recording's params file (shipped with the package) with a user's params on top."""
    import yaml

    try:
        base = yaml.safe_load(params_file.read_text()) or {}
        base_cfg = from_mapping(base)
    except (OSError, yaml.YAMLError, ConfigError) as e:  # pragma: no cover - shipped file
        raise LayoutError(f"{params_file}: {e}") from None
    return from_mapping(dict(overrides or {}), base=base_cfg)


# --------------------------------------------------------------------------------------
# the drive
# --------------------------------------------------------------------------------------
def _is_drive_dir(p: Path) -> bool:
    return (p / "velodyne_points").is_dir() and (p / "oxts").is_dir()


def is_kitti_raw(path: str | Path) -> bool:
    """A KITTI raw DATE_DIR (its calib files and a drive folder) or a drive folder in one."""
    p = Path(path)
    if _is_drive_dir(p):
        p = p.parent
    return (p / CALIB_FILES[0]).is_file() and (p / CALIB_FILES[1]).is_file()


def list_drives(date_dir: str | Path) -> list[str]:
    p = Path(date_dir)
    return sorted(d.name for d in p.iterdir() if d.is_dir() and _is_drive_dir(d)) if p.is_dir() else []


def resolve_drive(path: str | Path, drive: str | None) -> tuple[Path, str]:
    """(DATE_DIR, drive name) from ``DATE_DIR --drive NAME`` or a drive folder."""
    p = Path(path)
    if _is_drive_dir(p):
        if drive is not None and drive != p.name:
            raise LayoutError(f"{p}: a drive folder; --drive {drive} names another drive")
        return p.parent, p.name
    if drive is None:
        found = ", ".join(list_drives(p)) or "none"
        raise LayoutError(f"{p}: a KITTI raw date folder: name a drive with --drive (found: {found})")
    if not _is_drive_dir(p / drive):
        found = ", ".join(list_drives(p)) or "none"
        raise LayoutError(f"{p}: no drive {drive!r} with velodyne_points/ and oxts/ (found: {found})")
    return p, drive


def _frame_files(folder: Path, suffix: str) -> dict[int, Path]:
    out = {}
    if folder.is_dir():
        for f in folder.iterdir():
            if f.suffix == suffix and f.stem.isdigit():
                out[int(f.stem)] = f
    return out


def check_velodyne_sizes(paths: list[Path]) -> None:
    """Every .bin must hold whole (x, y, z, reflectance) float32 records."""
    for p in paths:
        size = p.stat().st_size
        if size % 16:
            raise LayoutError(f"{p}: size {size} bytes is not a multiple of 16 (float32 x, y, z, reflectance)")


def read_velodyne_checked(path: Path) -> np.ndarray:
    try:
        return read_velodyne(path)
    except FrameError as e:
        raise LayoutError(str(e)) from None


def oxts_stream(oxts_dir: Path) -> tuple[np.ndarray, list[Path]]:
    """(M, 6) OXTS records 0..M-1 of a drive; a gap is an error naming the missing file."""
    files = _frame_files(oxts_dir, ".txt")
    if not files:
        raise LayoutError(f"{oxts_dir}: no OXTS records (<i>.txt)")
    last = max(files)
    paths = [files.get(k, oxts_dir / f"{k:010d}.txt") for k in range(last + 1)]
    return read_oxts(paths), paths


def read_drive(
    path: str | Path,
    drive: str | None = None,
    overrides: Mapping | None = None,
    max_time_offset: float = MAX_TIME_OFFSET,
) -> Sequence:
    """Open a KITTI raw drive lazily (see the module docstring)."""
    date_dir, drive = resolve_drive(path, drive)
    ddir = date_dir / drive
    cfg = recording_config(PARAMS_FILE, overrides)
    camera = cfg.image_stream or DEFAULT_CAMERA
    c = camera[-2:]

    cam_path, velo_path, imu_path = (date_dir / f for f in CALIB_FILES)
    cam = read_calib_file(cam_path)
    velo = read_calib_file(velo_path)
    imu = read_calib_file(imu_path)
    P_rect = need(cam, f"P_rect_{c}", 12, cam_path)
    R_rect = need(cam, "R_rect_00", 9, cam_path)
    S_rect = need(cam, f"S_rect_{c}", 2, cam_path)
    T_cam_velo = rigid(need(velo, "R", 9, velo_path), need(velo, "T", 3, velo_path))
    T_lidar_imu = rigid(need(imu, "R", 9, imu_path), need(imu, "T", 3, imu_path))

    scans = _frame_files(ddir / "velodyne_points" / "data", ".bin")
    if not scans:
        raise LayoutError(f"{ddir / 'velodyne_points' / 'data'}: no scans (<i>.bin)")
    img_dir = ddir / camera / "data"
    images = _frame_files(img_dir, ".png")
    idx = sorted(scans)
    missing = [k for k in idx if k not in images]
    if missing:
        raise LayoutError(f"{img_dir / f'{missing[0]:010d}.png'}: missing image of scan {scans[missing[0]].name}")
    check_velodyne_sizes([scans[k] for k in idx])
    oxts, oxts_paths = oxts_stream(ddir / "oxts" / "data")
    if idx[-1] >= len(oxts):
        raise LayoutError(f"{oxts_paths[-1].parent / f'{idx[-1]:010d}.txt'}: missing OXTS record of frame {idx[-1]}")
    names = [scans[k].stem for k in idx]

    first = atomic.read_png(images[idx[0]], what=f"frame {names[0]} image")
    image_size = (first.shape[1], first.shape[0])
    reference = np.asarray(cfg.center_scan_loc, dtype=np.float64)
    calib = rectified_calibration(P_rect, R_rect, T_cam_velo, tuple(S_rect), image_size,
                                  reference_gnss2lidar(reference))
    R_enu_imu = oxts_rotation(oxts[:, 3], oxts[:, 4], oxts[:, 5])
    origin = OriginPoints.from_config(cfg)

    checks = time_checks(names, frame_stamps(ddir / "velodyne_points" / "timestamps.txt", idx),
                         frame_stamps(ddir / camera / "timestamps.txt", idx), max_time_offset)
    checks.update(layout="kitti-raw", drive=drive, camera=camera, oxts_records=len(oxts))

    # the whole drive once (one UTM zone: the first record's), each frame its own tail of it
    full = reference_poses(oxts[:, 0], oxts[:, 1], R_enu_imu, T_lidar_imu, reference)

    def poses_of(k: int) -> PoseStream:
        return PoseStream(full.lat[k:], full.lon[k:], full.azimuth[k:])

    return _sequence(drive, names, idx, scans, images, poses_of, calib, origin, cfg, checks,
                     first.shape[:2])


def _sequence(name, names, idx, scans, images, poses_of, calib, origin, cfg, checks, size) -> Sequence:
    """The lazily loaded Sequence shared by the KITTI raw and KITTI-360 readers; ``size``
    (h, w): the image size the intrinsics were scaled to."""

    def image_and_gt(i: int):
        image = atomic.read_png(images[idx[i]], what=f"frame {names[i]} image")
        if image.ndim != 3:
            raise LayoutError(f"{images[idx[i]]}: expected a colour image, got shape {image.shape}")
        if image.shape[:2] != tuple(size):
            raise LayoutError(f"{images[idx[i]]}: image size {image.shape[1]}x{image.shape[0]} differs "
                              f"from the drive's {size[1]}x{size[0]} (the intrinsics are scaled once)")
        return image, None

    def load(i: int) -> Frame:
        image, _ = image_and_gt(i)
        raw = read_velodyne_checked(scans[idx[i]])
        scan = scan_from_velodyne(raw, cfg.scan_min_z, cfg.scan_max_range)
        return Frame(names[i], image, scan, poses_of(idx[i]), calib, origin)

    return Sequence(str(name), names, load, cfg, image_loader=image_and_gt, checks=checks)
