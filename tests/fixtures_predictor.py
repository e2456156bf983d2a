"""Small scenes for the predictor and export tests, built in code.

A frame is a snowy scene with a dark trapezoid "road" running from the bottom of the image
to the horizon; its ground truth is that trapezoid, and the fake autolabel is the same
trapezoid (optionally with a few rows of the far end missing, as a real autolabel beyond the
lidar's range).  A tiny model learns it in a few dozen steps.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from roadtrace.labeler.frame import Calibration, PoseStream, Scan
from roadtrace.labeler.layouts.native import SequenceWriter


def road_polygon(h: int, w: int, shift: float, width: float) -> np.ndarray:
    horizon = int(0.42 * h)
    cx_bottom = w / 2 + shift * w
    cx_top = w / 2 + 0.3 * shift * w
    bw, tw = width * w, 0.06 * w
    return np.array([
        [cx_bottom - bw / 2, h - 1], [cx_bottom + bw / 2, h - 1],
        [cx_top + tw / 2, horizon], [cx_top - tw / 2, horizon],
    ], np.int32)


def road_scene(h: int, w: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(image RGB uint8, road mask bool) of one synthetic frame."""
    shift = rng.uniform(-0.12, 0.12)
    width = rng.uniform(0.55, 0.8)
    img = np.empty((h, w, 3), np.float32)
    horizon = int(0.42 * h)
    img[:horizon] = (150, 175, 215)  # sky
    img[horizon:] = (215, 218, 225)  # snow
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [road_polygon(h, w, shift, width)], 1)
    road = mask.astype(bool)
    img[road] = (95, 92, 90)  # asphalt
    img *= rng.uniform(0.8, 1.15)  # exposure
    img += rng.normal(0, 8, size=img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), road


def _calib() -> Calibration:
    K = np.array([[100.0, 0, 80], [0, 100.0, 40], [0, 0, 1]])
    ext = np.array([[0, -1, 0, 0], [0, 0, -1, -0.3], [1, 0, 0, -0.5], [0, 0, 0, 1]], float)
    g2l = np.array([[0, 1, 0, 0.4], [-1, 0, 0, 0.0], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    return Calibration(K, np.zeros(5), ext, g2l)


def make_native_sequence(out: Path, name: str, n_frames: int, h: int = 80, w: int = 200,
                         seed: int = 0, gt: bool = True) -> Path:
    """A native sequence of road scenes (with ground truth unless ``gt`` is False)."""
    rng = np.random.default_rng(seed)
    n_poses = n_frames + 5
    poses = PoseStream(60.18 + np.arange(n_poses) * 1e-5, np.full(n_poses, 24.83), np.zeros(n_poses))
    scan = Scan.from_rings([np.array([[5.0, 0.0, -2.0], [6.0, 0.5, -2.0]]), np.zeros((0, 3))])
    with SequenceWriter(out, name, _calib(), poses, n_rings=2) as wr:
        for i in range(n_frames):
            img, road = road_scene(h, w, rng)
            wr.add(f"{i:06d}", img, scan, pose_id=i, gt_mask=road if gt else None)
    return out


def make_autolabel_dir(out: Path, seq_dir: Path, far_rows_missing: int = 0) -> Path:
    """An autolabel output dir for ``seq_dir``: manifest.json + labels/ (= the ground truth,
    minus the ``far_rows_missing`` rows nearest the horizon)."""
    from roadtrace.labeler.layouts import open_sequence

    seq = open_sequence(seq_dir)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    for f in seq:
        lab = f.gt_mask.copy()
        if far_rows_missing:
            rows = np.nonzero(lab.any(axis=1))[0]
            lab[rows[:far_rows_missing]] = False
        cv2.imwrite(str(out / "labels" / f"{f.name}.png"), lab.astype(np.uint8) * 255)
    manifest = {"source": {"path": str(Path(seq_dir).resolve()), "seq": None},
                "frames": list(seq.frame_names), "params": seq.config.to_dict(),
                "components": ["camera", "height", "gradient"], "crf": True, "versions": {}}
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


def make_dataset(root: Path, n_seqs: int = 2, n_frames: int = 8, seed: int = 0) -> list[Path]:
    """``n_seqs`` native sequences under root/seqs and their autolabel dirs under root/auto."""
    dirs = []
    for s in range(n_seqs):
        seq = make_native_sequence(root / "seqs" / f"drive{s}", f"drive{s}", n_frames, seed=seed + s)
        dirs.append(make_autolabel_dir(root / "auto" / f"drive{s}", seq, far_rows_missing=2))
    return dirs


# --- one tiny trained run, shared by the predictor and export tests ---------------------------

TINY = dict(arch="lraspp_mobilenet_v3_large", height=64, width=160, batch_size=4, lr=1e-3,
            workers=0, seed=0, precise_bn=3)
_RUNS: dict[str, dict] = {}


def trained_run(root: Path, epochs: int = 3) -> dict:
    """Train the tiny model once per test session (cached); returns the train() summary plus
    the data dirs.  ~3 s on two CPU cores."""
    key = "tiny"
    if key not in _RUNS:
        import torch

        from roadtrace.predictor.config import TrainConfig
        from roadtrace.predictor.train import train

        torch.set_num_threads(2)
        dirs = make_dataset(Path(root), n_seqs=2, n_frames=10)
        cfg = TrainConfig(data=tuple(str(d) for d in dirs), out=str(Path(root) / "run"), epochs=epochs, **TINY)
        summary = train(cfg, progress=False, log=lambda m: None)
        _RUNS[key] = dict(summary, data=[str(d) for d in dirs], root=str(root),
                          seqs=[str(Path(root) / "seqs" / f"drive{i}") for i in range(2)])
    return _RUNS[key]
