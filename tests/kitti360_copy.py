"""Build a KITTI-360-layout copy of a KITTI raw drive: the same frames, KITTI-360's file names
and calibration formats (as the devkit ``kitti360scripts`` reads them).

KITTI-360's image_00 is a rectified camera whose P_rect_00 has no translation column and
whose calib_cam_to_velo.txt is camera 0 -> Velodyne.  KITTI raw's image_02 is rectified into
camera 0's rectified frame with an offset t2 = K^-1 P_rect_02[:, 3], so the copy's "camera 0"
is KITTI raw's camera 2: x_rect = R_rect_00 (R x + T + R_rect_00^T t2), i.e.
cam_to_velo = inv([R | T + R_rect_00^T t2]), P_rect_00 = [K_02 | 0].  image_01 is KITTI raw's
camera 3 likewise.  calib_cam_to_pose.txt is camera -> IMU (KITTI raw's calib_imu_to_velo
inverted); the devkit's loader needs all four cameras, and KITTI raw has no fisheyes, so
image_02 and image_03 repeat image_00's line.  poses.txt holds the IMU poses in the devkit's
world frame (convertOxtsToPose: Mercator at the Karlsruhe lake origin), written "%.10f" like
the dataset's; the OXTS records go to data_poses/SEQ/oxts/ (data_poses_oxts).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from roadtrace.labeler.layouts import kitti360, kitti_raw


def _line(key: str, a: np.ndarray) -> str:
    return f"{key}: " + " ".join(f"{x:.9e}" for x in np.asarray(a).reshape(-1))


def build(date_dir: Path, drive: str, root: Path, seq: str) -> Path:
    ddir = date_dir / drive
    cam = kitti_raw.read_calib_file(date_dir / "calib_cam_to_cam.txt")
    velo = kitti_raw.read_calib_file(date_dir / "calib_velo_to_cam.txt")
    imu = kitti_raw.read_calib_file(date_dir / "calib_imu_to_velo.txt")
    R_rect = cam["R_rect_00"].reshape(3, 3)
    T_cam0_velo = kitti_raw.rigid(velo["R"], velo["T"])
    T_velo_imu = kitti_raw.rigid(imu["R"], imu["T"])

    def cam_from_raw(c: str):
        P = cam[f"P_rect_{c}"].reshape(3, 4)
        K = P[:, :3]
        t = np.linalg.solve(K, P[:, 3])
        T = T_cam0_velo.copy()
        T[:3, 3] += R_rect.T @ t
        return K, np.linalg.inv(T)  # cam -> velo

    K0, cam0_to_velo = cam_from_raw("02")
    K1, cam1_to_velo = cam_from_raw("03")
    imu_from_velo = np.linalg.inv(T_velo_imu)
    cal = root / "calibration"
    cal.mkdir(parents=True, exist_ok=True)
    (cal / "calib_cam_to_velo.txt").write_text(
        " ".join(f"{x:.9e}" for x in cam0_to_velo[:3].reshape(-1)) + "\n")
    c2p0 = imu_from_velo @ cam0_to_velo
    c2p1 = imu_from_velo @ cam1_to_velo
    (cal / "calib_cam_to_pose.txt").write_text("\n".join(
        _line(f"image_0{k}", m[:3]) for k, m in enumerate((c2p0, c2p1, c2p0, c2p0))) + "\n")
    lines = []
    for c, K, raw_c in (("00", K0, "02"), ("01", K1, "03")):
        lines += [_line(f"S_rect_{c}", cam[f"S_rect_{raw_c}"]), _line(f"R_rect_{c}", R_rect),
                  _line(f"P_rect_{c}", np.hstack([K, np.zeros((3, 1))]))]
    (cal / "perspective.txt").write_text("\n".join(lines) + "\n")

    v = root / "data_3d_raw" / seq / "velodyne_points"
    (v / "data").mkdir(parents=True, exist_ok=True)
    for f in sorted((ddir / "velodyne_points" / "data").glob("*.bin")):
        shutil.copyfile(f, v / "data" / f.name)
    shutil.copyfile(ddir / "velodyne_points" / "timestamps.txt", v / "timestamps.txt")
    im = root / "data_2d_raw" / seq / "image_00"
    (im / "data_rect").mkdir(parents=True, exist_ok=True)
    for f in sorted((ddir / "image_02" / "data").glob("*.png")):
        shutil.copyfile(f, im / "data_rect" / f.name)
    shutil.copyfile(ddir / "image_02" / "timestamps.txt", im / "timestamps.txt")

    oxts, paths = kitti_raw.oxts_stream(ddir / "oxts" / "data")
    pd = root / "data_poses" / seq
    (pd / "oxts" / "data").mkdir(parents=True, exist_ok=True)
    for p in paths:
        shutil.copyfile(p, pd / "oxts" / "data" / p.name)
    # devkit convertOxtsToPose
    mx, my = kitti360.latlon_to_mercator(oxts[:, 0], oxts[:, 1])
    ox, oy = kitti360.latlon_to_mercator(np.array(kitti360.MERCATOR_ORIGIN[0]),
                                         np.array(kitti360.MERCATOR_ORIGIN[1]))
    t = np.stack([mx - ox, my - oy, oxts[:, 2]], axis=1)
    R = kitti_raw.oxts_rotation(oxts[:, 3], oxts[:, 4], oxts[:, 5])
    rows = [f"{k} " + " ".join(f"{x:.10f}" for x in np.hstack([R[k], t[k][:, None]]).reshape(-1))
            for k in range(len(oxts))]
    (pd / "poses.txt").write_text("\n".join(rows) + "\n")
    return root
