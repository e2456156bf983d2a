"""The authors' published dataset layout ("winter" layout), read exactly as published.

```
ROOT/calib.yaml
ROOT/processed/SEQ/data/imgs/<i>.png      BGR images, already cropped
ROOT/processed/SEQ/data/scans/<i>.npy     object array of rings (pickled!)
ROOT/processed/SEQ/data/poses.csv         lat,lon,azimuth, no header
ROOT/processed/SEQ/data/pose_ids.txt      row of poses.csv per frame
ROOT/processed/SEQ/labels/<i>.png         optional ground truth (255 road)
```

``scans/*.npy`` can only be read with ``allow_pickle=True``, which can run code from the file:
acceptable for a user's own files on disk, which is the only place this reader is used; the
network services never call it.

Crop: ``calib.yaml``'s camera matrix is that of the uncropped sensor image.  With params
``crop_start``/``crop_end`` the reader shifts cy by ``crop_start``; images taller than the crop
are cropped at load, images already of the cropped height (as published) are taken as they are.
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Mapping

import numpy as np

from ..config import LabelerConfig, from_mapping
from ..frame import Calibration, Frame, FrameError, OriginPoints, PoseStream, Scan, Sequence
from roadtrace.core import atomic
from .native import LayoutError, read_poses_csv

_MATRICES = {"camera_matrix": (3, 3), "dist_coeffs": None, "extrinsics": (4, 4), "gnss2lidar": (4, 4)}


def _opencv_load(path: Path, where: str) -> dict:
    """An OpenCV FileStorage file (``%YAML:1.0``, ``!!opencv-matrix``) read by OpenCV itself:
    the four matrices as {rows, cols, data} (the other keys are ignored)."""
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # a parse error comes as SystemError wrapping cv2.error
        why = str(e.__cause__ or e).strip().splitlines()[-1]
        raise LayoutError(f"{where}: not valid OpenCV YAML ({why})") from None
    try:
        if not fs.isOpened():
            raise LayoutError(f"{where}: OpenCV cannot open it")
        data = {}
        for key in _MATRICES:
            node = fs.getNode(key)
            if node.empty():
                continue
            try:
                m = node.mat()
            except cv2.error:
                raise LayoutError(f"{where}: {key}: its data does not hold rows*cols values") from None
            if m is None:  # a plain {rows, cols, data} mapping, not !!opencv-matrix
                if not node.isMap():
                    raise LayoutError(f"{where}: {key} must be {{rows, cols, data}}")
                d = node.getNode("data")
                data[key] = {"rows": node.getNode("rows").real(), "cols": node.getNode("cols").real(),
                             "data": [d.at(i).real() for i in range(d.size())] if d.isSeq() else None}
            else:
                m = np.atleast_2d(m)
                data[key] = {"rows": m.shape[0], "cols": m.shape[1], "data": m.reshape(-1).tolist()}
        return data
    finally:
        fs.release()


def _yaml_load(path: Path, text: str, where: str) -> dict:
    """calib.yaml: OpenCV FileStorage style (a ``%YAML`` directive -- OpenCV writes ``%YAML:1.0``
    or ``%YAML 1.2`` -- or ``!!opencv-matrix`` tags) by cv2.FileStorage, plain YAML by PyYAML."""
    if text.lstrip().startswith("%YAML") or "!!opencv-" in text:
        return _opencv_load(path, where)
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise LayoutError(f"{where}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise LayoutError(f"{where}: expected a mapping of matrices")
    return data


def _matrix(data: dict, key: str, where: str) -> np.ndarray:
    if key not in data:
        raise LayoutError(f"{where}: missing {key}")
    m = data[key]
    if not isinstance(m, dict) or not {"rows", "cols", "data"} <= set(m):
        raise LayoutError(f"{where}: {key} must be {{rows, cols, data}}")
    try:
        arr = np.asarray(m["data"], dtype=np.float64)
        rows, cols = int(m["rows"]), int(m["cols"])
    except (TypeError, ValueError):
        raise LayoutError(f"{where}: {key}.data must be numbers") from None
    if arr.size != rows * cols:
        raise LayoutError(f"{where}: {key} has {arr.size} values, expected rows*cols = {rows * cols}")
    want = _MATRICES[key]
    if want is not None and (rows, cols) != want:
        raise LayoutError(f"{where}: {key} must be {want[0]}x{want[1]}, got {rows}x{cols}")
    return arr.reshape(rows, cols)


def read_calib_yaml(path: str | Path) -> Calibration:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise LayoutError(f"{path}: missing calib.yaml") from None
    data = _yaml_load(path, text, str(path))
    mats = {k: _matrix(data, k, str(path)) for k in _MATRICES}
    try:
        return Calibration(mats["camera_matrix"], mats["dist_coeffs"].reshape(-1),
                           mats["extrinsics"], mats["gnss2lidar"])
    except FrameError as e:
        raise LayoutError(f"{path}: {e}") from None


def read_winter_scan(path: Path) -> Scan:
    """Read an object array of (n, 3) rings. Uses pickle: local, trusted files only."""
    try:
        arr = np.load(path, allow_pickle=True)
    except FileNotFoundError:
        raise LayoutError(f"scan: missing file {path}") from None
    except (ValueError, OSError) as e:
        raise LayoutError(f"{path}: not a NumPy file ({e})") from None
    if arr.dtype != object:
        # Also accept a plain (R, n, 3) array of equal-length rings.
        if arr.ndim != 3 or arr.shape[2] < 3:
            raise LayoutError(f"{path}: expected an object array of (n, 3) rings, got {arr.dtype} {arr.shape}")
    try:
        return Scan.from_rings(list(arr))
    except FrameError as e:
        raise LayoutError(f"{path}: {e}") from None


def list_sequences(root: str | Path) -> list[str]:
    proc = Path(root) / "processed"
    if not proc.is_dir():
        return []
    return sorted(p.name for p in proc.iterdir() if (p / "data").is_dir())


def is_winter_root(path: str | Path) -> bool:
    p = Path(path)
    return (p / "calib.yaml").is_file() and (p / "processed").is_dir()


def _crop_rows(n_rows: int, cfg: LabelerConfig, where: str) -> slice | None:
    """The rows to cut from an image of ``n_rows`` rows, None if it is already cropped."""
    end = cfg.crop_end
    if end is None:
        return None if cfg.crop_start == 0 else slice(cfg.crop_start, None)
    if n_rows == end - cfg.crop_start:
        return None
    if n_rows >= end:
        return slice(cfg.crop_start, end)
    raise LayoutError(
        f"{where}: {n_rows} image rows fit neither crop_start..crop_end "
        f"({cfg.crop_start}..{end}) nor the cropped height {end - cfg.crop_start}"
    )


def read_sequence(root: str | Path, seq: str, overrides: Mapping | None = None) -> Sequence:
    root = Path(root)
    seq_dir = root / "processed" / str(seq)
    data = seq_dir / "data"
    if not data.is_dir():
        known = ", ".join(list_sequences(root)) or "none"
        raise LayoutError(f"{root}: no sequence {seq!r} under processed/ (found: {known})")
    cfg = from_mapping(dict(overrides or {}))
    calib = read_calib_yaml(root / "calib.yaml")
    if cfg.crop_start:
        calib = calib.cropped(cfg.crop_start)
    poses = read_poses_csv(data / "poses.csv", header=False)
    try:
        pose_ids = np.loadtxt(data / "pose_ids.txt", dtype=np.int64, ndmin=1)
    except (OSError, ValueError) as e:
        raise LayoutError(f"{data / 'pose_ids.txt'}: cannot read ({e})") from None
    bad = np.flatnonzero((pose_ids < 0) | (pose_ids >= len(poses)))
    if len(bad):
        raise LayoutError(
            f"{data / 'pose_ids.txt'}: line {bad[0] + 1} names pose {pose_ids[bad[0]]}, "
            f"poses.csv has {len(poses)} rows"
        )
    names = [str(i) for i in range(len(pose_ids))]
    origin = OriginPoints.from_config(cfg)
    labels = seq_dir / "labels"

    def image_and_gt(i: int):
        name = names[i]
        bgr = atomic.read_png(data / "imgs" / f"{name}.png", rgb=False, what=f"frame {name} image")
        if bgr.ndim != 3:
            raise LayoutError(f"frame {name}: image must have 3 channels")
        rows = _crop_rows(bgr.shape[0], cfg, f"frame {name} image")
        image = np.ascontiguousarray(bgr[rows, :, ::-1] if rows else bgr[:, :, ::-1])
        gt = None
        gt_path = labels / f"{name}.png"
        if gt_path.is_file():
            gt = atomic.read_mask(gt_path, what=f"frame {name} label")
            if rows and gt.shape[0] == bgr.shape[0]:
                gt = gt[rows]
        return image, gt

    def load(i: int) -> Frame:
        image, gt = image_and_gt(i)
        scan = read_winter_scan(data / "scans" / f"{names[i]}.npy")
        return Frame(names[i], image, scan, poses[int(pose_ids[i]):], calib, origin, gt)

    return Sequence(str(seq), names, load, cfg, image_loader=image_and_gt)


def write_sequence(root: str | Path, seq: str, sequence: Sequence) -> None:
    """Write a sequence in the authors' layout (for their scripts). Uses pickle for scans."""
    root = Path(root)
    data = root / "processed" / str(seq) / "data"
    first = sequence[0]
    c = first.calib

    def mat(a):
        a = np.atleast_2d(a)
        return {"rows": a.shape[0], "cols": a.shape[1], "data": [float(x) for x in a.reshape(-1)]}

    import yaml

    atomic.write_text(root / "calib.yaml", yaml.safe_dump({
        "camera_matrix": mat(c.K), "dist_coeffs": mat(c.dist.reshape(1, -1)),
        "extrinsics": mat(c.extrinsics), "gnss2lidar": mat(c.gnss2lidar),
    }, sort_keys=False))
    # Every frame's poses are a suffix of the sequence's stream: the longest is the first's.
    full = first.poses
    rows = [f"{a:.10f},{b:.10f},{z:.6f}" for a, b, z in full.as_array()]
    atomic.write_text(data / "poses.csv", "\n".join(rows) + "\n")
    ids = []
    for i, fr in enumerate(sequence):
        ids.append(len(full) - len(fr.poses))
        atomic.write_png(data / "imgs" / f"{i}.png", fr.image)
        rings = np.empty(fr.scan.n_rings, dtype=object)
        for r, pts in enumerate(fr.scan.rings()):
            rings[r] = pts
        buf = io.BytesIO()
        np.save(buf, rings, allow_pickle=True)
        atomic.write_bytes(data / "scans" / f"{i}.npy", buf.getvalue())
        if fr.gt_mask is not None:
            atomic.write_png(root / "processed" / str(seq) / "labels" / f"{i}.png",
                             fr.gt_mask.astype(np.uint8) * 255, rgb=False)
    atomic.write_text(data / "pose_ids.txt", "\n".join(str(i) for i in ids) + "\n")
