"""KITTI-360 sequences, read in place as the dataset publishes them.

```
ROOT/calibration/calib_cam_to_velo.txt     12 numbers (3x4): camera 0 (unrectified) -> Velodyne
ROOT/calibration/calib_cam_to_pose.txt     image_00: .. image_03: 12 numbers each, camera -> pose
                                           (the GPS/IMU "system pose" frame)
ROOT/calibration/perspective.txt           S_rect_0c (w h), R_rect_0c (3x3), P_rect_0c (3x4), ...
ROOT/data_3d_raw/SEQ/velodyne_points/data/<i>.bin        float32 x, y, z, reflectance, firing order
ROOT/data_3d_raw/SEQ/velodyne_points/timestamps.txt
ROOT/data_2d_raw/SEQ/image_00/data_rect/<i>.png          rectified perspective camera (image_01: right)
ROOT/data_2d_raw/SEQ/image_00/timestamps.txt
ROOT/data_poses/SEQ/poses.txt              "frame r11 r12 r13 t1 r21 .. t3": pose -> world, frames
                                           without a pose are absent
ROOT/data_poses/SEQ/oxts/data/<i>.txt      (data_poses_oxts; also ROOT/data_poses_oxts/data_poses/SEQ/
                                           oxts/data/) the KITTI raw OXTS format
```

Open it as ``ROOT --seq SEQ`` (``--drive`` is the same option).  The formats are those of the
dataset's devkit (``kitti360scripts``):

* ``devkits/commons/loadCalibration.py``: ``calib_cam_to_velo.txt`` is one 3x4 rigid transform
  (``loadCalibrationRigid``); ``calib_cam_to_pose.txt`` one 3x4 per camera
  (``loadCalibrationCameraToPose``); ``perspective.txt`` holds ``P_rect_00``, ``R_rect_00``,
  ``P_rect_01``, ``R_rect_01`` (``loadPerspectiveIntrinsic``) and ``S_rect_0c``.
* ``helpers/project.py`` (``CameraPerspective``): camera c's rectified frame is
  ``R_rect_0c . inv(cam_to_pose[c])`` of the pose frame, pixels are
  ``P_rect_0c[:3, :3] . x`` (the devkit projects with the 3x3 part only).  A Velodyne point
  therefore projects with K = P_rect_0c[:3, :3] and extrinsics
  ``R_rect_0c . inv(cam_to_pose[c]) . cam_to_pose[0] . inv(cam_to_velo)``.
* ``poses.txt`` rows are the system pose (GPS/IMU -> world).  The world frame is the
  devkit's ``convertOxtsToPose``: Mercator with the scale cos(48.9843445 deg), minus the
  Mercator position of its origin (48.9843445 N, 8.4295857 E, "a lake in Karlsruhe");
  east-north-up, so the rotation is the IMU's attitude against true north.  Its inverse
  (``convertPoseToOxts``) gives the IMU's lat/lon.

From there everything is KITTI raw's (:mod:`labeler.layouts.kitti_raw`): the reference-point
poses in the UTM grid, ``gnss2lidar``, the rings from the firing order, the timestamp check
and the recording's params (``labeler/params/kitti_raw.yaml``: the same VW Passat and
HDL-64E).  With ``poses="auto"`` (the default) ``poses.txt`` is used when present (KITTI-360's
fused poses), else the OXTS records.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from ..frame import OriginPoints, PoseStream, Sequence
from roadtrace.core import atomic
from .kitti_raw import (
    MAX_TIME_OFFSET,
    PARAMS_FILE,
    _frame_files,
    _sequence,
    check_velodyne_sizes,
    frame_stamps,
    need,
    oxts_rotation,
    oxts_stream,
    read_calib_file,
    recording_config,
    reference_gnss2lidar,
    reference_poses,
    rectified_calibration,
    time_checks,
)
from .native import LayoutError

__all__ = [
    "MERCATOR_ORIGIN",
    "EARTH_RADIUS",
    "is_kitti360_root",
    "list_sequences",
    "read_rigid_3x4",
    "read_cam_to_pose",
    "read_poses_txt",
    "mercator_to_latlon",
    "latlon_to_mercator",
    "world_to_latlon",
    "kitti360_extrinsics",
    "read_sequence",
]

MERCATOR_ORIGIN = (48.9843445, 8.4295857)  # devkit convertOxtsToPose: "lake in Karlsruhe"
EARTH_RADIUS = 6378137.0  # devkit utils.py: er
DEFAULT_CAMERA = "image_00"


def is_kitti360_root(path: str | Path) -> bool:
    p = Path(path)
    return (p / "calibration" / "perspective.txt").is_file() and (p / "data_3d_raw").is_dir()


def list_sequences(root: str | Path) -> list[str]:
    d = Path(root) / "data_3d_raw"
    return sorted(s.name for s in d.iterdir() if (s / "velodyne_points").is_dir()) if d.is_dir() else []


# --------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------
def read_rigid_3x4(path: str | Path) -> np.ndarray:
    """``calib_cam_to_velo.txt``: 12 numbers, a 3x4 rigid transform, as 4x4."""
    path = Path(path)
    try:
        vals = path.read_text().split()
    except FileNotFoundError:
        raise LayoutError(f"{path}: missing calibration file") from None
    try:
        a = np.array([float(x) for x in vals])
    except ValueError:
        raise LayoutError(f"{path}: not a list of numbers") from None
    if a.size != 12 or not np.all(np.isfinite(a)):
        raise LayoutError(f"{path}: expected 12 finite numbers (a 3x4 transform), got {a.size}")
    return np.vstack([a.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])


def read_cam_to_pose(path: str | Path, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """``calib_cam_to_pose.txt``: (image_00 -> pose, ``camera`` -> pose), 4x4 each."""
    calib = read_calib_file(path)
    out = []
    for cam in ("image_00", camera):
        out.append(np.vstack([need(calib, cam, 12, path).reshape(3, 4), [0.0, 0.0, 0.0, 1.0]]))
    return out[0], out[1]


def read_poses_txt(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``poses.txt``: (frame indices (M,) int, poses (M, 4, 4) pose -> world), by frame."""
    path = Path(path)
    rows = []
    for k, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            v = [float(x) for x in line.split()]
        except ValueError:
            raise LayoutError(f"{path}: line {k + 1}: not a list of numbers") from None
        if len(v) != 13 or not np.all(np.isfinite(v)):
            raise LayoutError(f"{path}: line {k + 1}: expected frame + 12 finite numbers, got {len(v)}")
        rows.append(v)
    if not rows:
        raise LayoutError(f"{path}: no poses")
    a = np.array(rows)
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    frames = a[:, 0].astype(np.int64)
    if np.any(np.diff(frames) <= 0):
        raise LayoutError(f"{path}: frame {frames[np.flatnonzero(np.diff(frames) <= 0)[0]]} listed twice")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :] = a[:, 1:].reshape(-1, 3, 4)
    return frames, T


# --------------------------------------------------------------------------------------
# the devkit's world frame (pure)
# --------------------------------------------------------------------------------------
def _scale() -> float:
    return float(np.cos(np.deg2rad(MERCATOR_ORIGIN[0])))


def latlon_to_mercator(lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """devkit latlonToMercator with the world frame's scale."""
    s = _scale()
    mx = s * np.asarray(lon, dtype=np.float64) * np.pi * EARTH_RADIUS / 180.0
    my = s * EARTH_RADIUS * np.log(np.tan((90.0 + np.asarray(lat, dtype=np.float64)) * np.pi / 360.0))
    return mx, my


def mercator_to_latlon(mx: np.ndarray, my: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """devkit mercatorToLatlon with the world frame's scale."""
    s = _scale()
    lon = np.asarray(mx, dtype=np.float64) * 180.0 / (s * np.pi * EARTH_RADIUS)
    lat = 360.0 / np.pi * np.arctan(np.exp(np.asarray(my, dtype=np.float64) / (s * EARTH_RADIUS))) - 90.0
    return lat, lon


def world_to_latlon(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lat/lon of world positions (M, 2+) (devkit convertPoseToOxts)."""
    ox, oy = latlon_to_mercator(np.array(MERCATOR_ORIGIN[0]), np.array(MERCATOR_ORIGIN[1]))
    t = np.asarray(t, dtype=np.float64)
    return mercator_to_latlon(t[:, 0] + ox, t[:, 1] + oy)


def kitti360_extrinsics(cam_to_velo: np.ndarray, cam0_to_pose: np.ndarray, cam_to_pose: np.ndarray,
                        R_rect: np.ndarray) -> np.ndarray:
    """Velodyne -> camera c's unrectified frame (4x4); rectification is applied by the caller:
    inv(cam_to_pose[c]) . cam_to_pose[0] . inv(cam_to_velo)."""
    return np.linalg.inv(cam_to_pose) @ cam0_to_pose @ np.linalg.inv(cam_to_velo)


# --------------------------------------------------------------------------------------
# the sequence
# --------------------------------------------------------------------------------------
def _oxts_dir(root: Path, seq: str) -> Path | None:
    for d in (root / "data_poses" / seq / "oxts" / "data",
              root / "data_poses_oxts" / "data_poses" / seq / "oxts" / "data"):
        if d.is_dir():
            return d
    return None


def read_sequence(
    root: str | Path,
    seq: str | None,
    overrides: Mapping | None = None,
    poses: str = "auto",
    max_time_offset: float = MAX_TIME_OFFSET,
) -> Sequence:
    """Open a KITTI-360 sequence lazily (see the module docstring).  ``poses``: "auto",
    "poses" (``data_poses/SEQ/poses.txt``) or "oxts"."""
    root = Path(root)
    if seq is None:
        raise LayoutError(f"{root}: a KITTI-360 ROOT: name a sequence with --seq "
                          f"(found: {', '.join(list_sequences(root)) or 'none'})")
    if poses not in ("auto", "poses", "oxts"):
        raise ValueError(f"poses: must be 'auto', 'poses' or 'oxts', got {poses!r}")
    velo_dir = root / "data_3d_raw" / seq / "velodyne_points"
    if not velo_dir.is_dir():
        raise LayoutError(f"{root}: no sequence {seq!r} under data_3d_raw/ "
                          f"(found: {', '.join(list_sequences(root)) or 'none'})")
    cfg = recording_config(PARAMS_FILE, overrides)
    camera = cfg.image_stream or DEFAULT_CAMERA
    c = camera[-2:]
    cal = root / "calibration"
    persp_path = cal / "perspective.txt"
    persp = read_calib_file(persp_path)
    P_rect = need(persp, f"P_rect_{c}", 12, persp_path).reshape(3, 4)
    R_rect = need(persp, f"R_rect_{c}", 9, persp_path)
    S_rect = need(persp, f"S_rect_{c}", 2, persp_path)
    cam_to_velo = read_rigid_3x4(cal / "calib_cam_to_velo.txt")
    cam0_to_pose, cam_to_pose = read_cam_to_pose(cal / "calib_cam_to_pose.txt", camera)
    T_cam_velo = kitti360_extrinsics(cam_to_velo, cam0_to_pose, cam_to_pose, R_rect)
    T_lidar_imu = cam_to_velo @ np.linalg.inv(cam0_to_pose)

    scans = _frame_files(velo_dir / "data", ".bin")
    if not scans:
        raise LayoutError(f"{velo_dir / 'data'}: no scans (<i>.bin)")
    img_dir = root / "data_2d_raw" / seq / camera / "data_rect"
    images = _frame_files(img_dir, ".png")

    poses_txt = root / "data_poses" / seq / "poses.txt"
    oxts_dir = _oxts_dir(root, seq)
    use = poses
    if use == "auto":
        use = "poses" if poses_txt.is_file() else "oxts"
    if use == "poses":
        if not poses_txt.is_file():
            raise LayoutError(f"{poses_txt}: missing poses file")
        pose_frames, T_world_imu = read_poses_txt(poses_txt)
        lat, lon = world_to_latlon(T_world_imu[:, :3, 3])
        R_enu_imu = T_world_imu[:, :3, :3]
        source = str(poses_txt.relative_to(root))
    else:
        if oxts_dir is None:
            raise LayoutError(f"{root / 'data_poses' / seq / 'oxts' / 'data'}: missing OXTS records "
                              f"(and no {poses_txt.relative_to(root)})")
        oxts, _ = oxts_stream(oxts_dir)
        pose_frames = np.arange(len(oxts))
        lat, lon = oxts[:, 0], oxts[:, 1]
        R_enu_imu = oxts_rotation(oxts[:, 3], oxts[:, 4], oxts[:, 5])
        source = str(oxts_dir.relative_to(root))
    row_of = {int(f): k for k, f in enumerate(pose_frames)}

    idx_all = sorted(scans)
    no_pose = [k for k in idx_all if k not in row_of]
    idx = [k for k in idx_all if k in row_of]
    if not idx:
        raise LayoutError(f"{root / source}: no pose for any scan of {seq}")
    missing = [k for k in idx if k not in images]
    if missing:
        raise LayoutError(f"{img_dir / f'{missing[0]:010d}.png'}: missing image of scan {scans[missing[0]].name}")
    check_velodyne_sizes([scans[k] for k in idx])
    names = [scans[k].stem for k in idx]

    first = atomic.read_png(images[idx[0]], what=f"frame {names[0]} image")
    image_size = (first.shape[1], first.shape[0])
    reference = np.asarray(cfg.center_scan_loc, dtype=np.float64)
    P3 = np.hstack([P_rect[:, :3], np.zeros((3, 1))])  # the devkit projects with P[:3, :3]
    calib = rectified_calibration(P3, R_rect, T_cam_velo, tuple(S_rect), image_size,
                                  reference_gnss2lidar(reference))
    origin = OriginPoints.from_config(cfg)

    checks = time_checks(names, frame_stamps(velo_dir / "timestamps.txt", idx),
                         frame_stamps(root / "data_2d_raw" / seq / camera / "timestamps.txt", idx),
                         max_time_offset)
    checks.update(layout="kitti-360", sequence=seq, camera=camera, poses=source,
                  pose_records=len(pose_frames))
    if no_pose:
        checks["frames_without_pose"] = [scans[k].stem for k in no_pose]

    # the whole sequence once (one UTM zone: the first record's), each frame its own tail of it
    full = reference_poses(lat, lon, R_enu_imu, T_lidar_imu, reference)

    def poses_of(k: int) -> PoseStream:
        r = row_of[k]
        return PoseStream(full.lat[r:], full.lon[r:], full.azimuth[r:])

    return _sequence(seq, names, idx, scans, images, poses_of, calib, origin, cfg, checks,
                     first.shape[:2])
