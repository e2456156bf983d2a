"""roadtrace's native sequence layout: plain files, no pickle anywhere.

```
SEQ_DIR/
  sequence.json          format, version, name, n_rings, frames [{name, pose_id}], params
  calib.json             camera_matrix (3x3), dist_coeffs (5), extrinsics (4x4), gnss2lidar (4x4)
  poses.csv              header "lat,lon,azimuth"; degrees, azimuth clockwise from north
  images/<frame>.png     RGB image (PNG stores colour order itself)
  scans/<frame>.npz      points float32 (N, 3) x, y, z lidar frame; ring uint16 (N,)
  gt/<frame>.png         optional ground truth, 255 road, 0 background
```

``calib.json``'s K is the camera matrix of the stored (already cropped) images.
``sequence.json`` "params" holds labeler parameters (authors' names) that belong to the
recording, e.g. the vehicle origin points; a user's params file overrides them.
Every file is written atomically; ``sequence.json`` is (re)written last, so a reader sees only
complete frames.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from ..config import LabelerConfig, from_mapping
from ..frame import Calibration, Frame, FrameError, OriginPoints, PoseStream, Scan, Sequence
from roadtrace.core import atomic

FORMAT = "roadtrace-native"
VERSION = 1


class LayoutError(ValueError):
    """A sequence on disk is malformed; the message names the file and field."""


def is_native(path: str | Path) -> bool:
    return (Path(path) / "sequence.json").is_file()


def calib_to_dict(calib: Calibration) -> dict:
    return {
        "camera_matrix": calib.K.tolist(),
        "dist_coeffs": calib.dist.tolist(),
        "extrinsics": calib.extrinsics.tolist(),
        "gnss2lidar": calib.gnss2lidar.tolist(),
    }


def calib_from_dict(d: Mapping, where: str = "calib.json") -> Calibration:
    missing = [k for k in ("camera_matrix", "extrinsics", "gnss2lidar") if k not in d]
    if missing:
        raise LayoutError(f"{where}: missing {', '.join(missing)}")
    try:
        return Calibration(
            np.asarray(d["camera_matrix"], float),
            np.asarray(d.get("dist_coeffs", [0, 0, 0, 0, 0]), float),
            np.asarray(d["extrinsics"], float),
            np.asarray(d["gnss2lidar"], float),
        )
    except (FrameError, ValueError, TypeError) as e:
        raise LayoutError(f"{where}: {e}") from None


class SequenceWriter:
    """Write a native sequence frame by frame.

    >>> with SequenceWriter(out, "drive1", calib, poses, n_rings=32) as w:
    ...     w.add("000000", image_rgb, scan, pose_id=0, gt_mask=mask)
    """

    def __init__(
        self,
        out_dir: str | Path,
        name: str,
        calib: Calibration,
        poses: PoseStream,
        n_rings: int,
        params: Mapping | None = None,
    ):
        self.dir = Path(out_dir)
        self.name = str(name)
        self.n_rings = int(n_rings)
        self.params = dict(params or {})
        from_mapping(self.params)  # reject bad params before anything is written
        self.n_poses = len(poses)
        self.frames: list[dict] = []
        self._image_size: tuple[int, int] | None = None
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic.write_json(self.dir / "calib.json", calib_to_dict(calib))
        lines = ["lat,lon,azimuth"] + [
            f"{a:.10f},{b:.10f},{c:.6f}" for a, b, c in poses.as_array()
        ]
        atomic.write_text(self.dir / "poses.csv", "\n".join(lines) + "\n")

    def add(
        self,
        frame_name: str,
        image_rgb: np.ndarray,
        scan: Scan,
        pose_id: int,
        gt_mask: np.ndarray | None = None,
    ) -> None:
        frame_name = str(frame_name)
        if not frame_name or "/" in frame_name or frame_name.startswith("."):
            raise LayoutError(f"frame name {frame_name!r}: must be a plain file name")
        if any(f["name"] == frame_name for f in self.frames):
            raise LayoutError(f"frame name {frame_name!r}: already written")
        if not 0 <= int(pose_id) < self.n_poses:
            raise LayoutError(f"frame {frame_name}: pose_id {pose_id} outside [0, {self.n_poses})")
        if scan.n_rings > self.n_rings:
            raise LayoutError(f"frame {frame_name}: scan has {scan.n_rings} rings > {self.n_rings}")
        img = np.asarray(image_rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise LayoutError(f"frame {frame_name}: image must be (H, W, 3) uint8 RGB")
        size = (img.shape[1], img.shape[0])
        if self._image_size is not None and size != self._image_size:
            raise LayoutError(f"frame {frame_name}: image size {size} differs from {self._image_size}")
        self._image_size = size
        atomic.write_png(self.dir / "images" / f"{frame_name}.png", img)
        atomic.write_npz(
            self.dir / "scans" / f"{frame_name}.npz",
            points=scan.points.astype(np.float32),
            ring=scan.ring.astype(np.uint16),
        )
        if gt_mask is not None:
            gt = np.asarray(gt_mask).astype(bool)
            if gt.shape != img.shape[:2]:
                raise LayoutError(f"frame {frame_name}: gt_mask shape {gt.shape} != image {img.shape[:2]}")
            atomic.write_png(self.dir / "gt" / f"{frame_name}.png", gt.astype(np.uint8) * 255, rgb=False)
        self.frames.append({"name": frame_name, "pose_id": int(pose_id), "gt": gt_mask is not None})
        self._write_index()

    def _write_index(self) -> None:
        atomic.write_json(
            self.dir / "sequence.json",
            {
                "format": FORMAT,
                "version": VERSION,
                "name": self.name,
                "n_rings": self.n_rings,
                "image_size": list(self._image_size) if self._image_size else None,
                "params": self.params,
                "frames": self.frames,
            },
        )

    def close(self) -> None:
        self._write_index()

    def __enter__(self) -> "SequenceWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _read_index(seq_dir: Path) -> dict:
    import json

    p = seq_dir / "sequence.json"
    try:
        idx = json.loads(p.read_text())
    except FileNotFoundError:
        raise LayoutError(f"{seq_dir}: not a native sequence (no sequence.json)") from None
    except json.JSONDecodeError as e:
        raise LayoutError(f"{p}: not valid JSON ({e})") from None
    if idx.get("format") != FORMAT:
        raise LayoutError(f"{p}: format is {idx.get('format')!r}, expected {FORMAT!r}")
    if idx.get("version") != VERSION:
        raise LayoutError(f"{p}: version {idx.get('version')!r} is not supported (expected {VERSION})")
    for key in ("name", "n_rings", "frames"):
        if key not in idx:
            raise LayoutError(f"{p}: missing {key!r}")
    return idx


def read_poses_csv(path: Path, header: bool) -> PoseStream:
    try:
        arr = np.loadtxt(path, delimiter=",", skiprows=1 if header else 0, ndmin=2, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise LayoutError(f"{path}: cannot read poses ({e})") from None
    if arr.size == 0:
        raise LayoutError(f"{path}: no poses")
    if arr.shape[1] < 3:
        raise LayoutError(f"{path}: expected lat,lon,azimuth columns, got {arr.shape[1]}")
    try:
        return PoseStream.from_array(arr[:, :3])
    except FrameError as e:
        raise LayoutError(f"{path}: {e}") from None


def read_scan_npz(path: Path, n_rings: int) -> Scan:
    try:
        with np.load(path, allow_pickle=False) as z:
            points = z["points"].astype(np.float64)
            ring = z["ring"].astype(np.int32)
    except FileNotFoundError:
        raise LayoutError(f"scan: missing file {path}") from None
    except (KeyError, ValueError, OSError) as e:
        raise LayoutError(f"{path}: not a roadtrace scan ({e})") from None
    try:
        return Scan(points, ring, n_rings)
    except FrameError as e:
        raise LayoutError(f"{path}: {e}") from None


def read_sequence(path: str | Path, overrides: Mapping | None = None) -> Sequence:
    """Open a native sequence lazily. ``overrides``: a user's params (authors' names)."""
    seq_dir = Path(path)
    idx = _read_index(seq_dir)
    import json

    try:
        calib = calib_from_dict(json.loads((seq_dir / "calib.json").read_text()), str(seq_dir / "calib.json"))
    except FileNotFoundError:
        raise LayoutError(f"{seq_dir}: missing calib.json") from None
    poses = read_poses_csv(seq_dir / "poses.csv", header=True)
    cfg = from_mapping(dict(overrides or {}), base=from_mapping(idx.get("params") or {}))
    origin = OriginPoints.from_config(cfg)
    frames = idx["frames"]
    names = [str(f["name"]) for f in frames]
    n_rings = int(idx["n_rings"])
    for f in frames:
        if not 0 <= int(f["pose_id"]) < len(poses):
            raise LayoutError(f"{seq_dir / 'sequence.json'}: frame {f['name']} pose_id {f['pose_id']} outside poses.csv")

    def image_and_gt(i: int):
        name = names[i]
        image = atomic.read_png(seq_dir / "images" / f"{name}.png", what=f"frame {name} image")
        gt_path = seq_dir / "gt" / f"{name}.png"
        gt = atomic.read_mask(gt_path, what=f"frame {name} gt") if gt_path.is_file() else None
        return image, gt

    def load(i: int) -> Frame:
        image, gt = image_and_gt(i)
        scan = read_scan_npz(seq_dir / "scans" / f"{names[i]}.npz", n_rings)
        return Frame(names[i], image, scan, poses[int(frames[i]["pose_id"]):], calib, origin, gt)

    return Sequence(str(idx["name"]), names, load, cfg, image_loader=image_and_gt)
