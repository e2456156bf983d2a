"""``roadtrace ablation SRC --out DIR``: the paper's Table 1 on a sequence with ground truth.

Every cue is computed once per frame (trajectory, l_h, l_g with and without the adaptive
threshold, l_cam with its prototype memory), then each row fuses its subset:

C, H, G (no threshold), G, H+G, C+H, C+G, C+H+G, C+H+G+CRF — and H+G+CRF, the lidar-only
label with the same refinement, which the camera cue has to beat to earn its place.
Rows without CRF threshold the fused label at 0.5; unknown pixels count as background.
Rows with C fuse exactly as ``roadtrace autolabel --components ...`` does
(``fuse_lidar_camera`` with the config's ``fusion_mode``). The camera learns only from the
lidar cues of its own row (its "teacher"): C alone from the trajectory and the top rows, C+H
from H, C+G from G, C+H+G from H+G; so no row sees a cue it does not name, and C+H+G (+CRF) is
the autolabel's own output.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .config import LabelerConfig
from .crf import binary_label, threshold_label
from .fusion import fuse_lidar_camera
from .lidar import lidar_labels, point_pixel_label
from roadtrace.core.metrics import Confusion, confusion
from .trajectory import fit_trajectory

# "C" is the camera taught by no lidar cue; "C|X" the camera taught by lidar cue X.
ROWS = (
    ("C", ("C",), False),
    ("H", ("H",), False),
    ("G without threshold", ("Gn",), False),
    ("G", ("G",), False),
    ("H+G", ("HG",), False),
    ("C+H", ("C|H", "H"), False),
    ("C+G", ("C|G", "G"), False),
    ("C+H+G", ("C|HG", "HG"), False),
    ("H+G+CRF", ("HG",), True),
    ("C+H+G+CRF", ("C|HG", "HG"), True),
)


def _camera_part(part: str) -> bool:
    return part == "C" or part.startswith("C|")


def camera_teachers(rows=ROWS) -> list[str | None]:
    """The lidar cues the rows' cameras learn from (None: the camera alone)."""
    out: list[str | None] = []
    for _, parts, _ in rows:
        for p in parts:
            if _camera_part(p):
                t = p[2:] if p.startswith("C|") else None
                if t not in out:
                    out.append(t)
    return out


def frame_cues(frame, cfg: LabelerConfig, cameras: dict, feats=None) -> dict[str, np.ndarray]:
    """Pixel labels of every cue for one frame: H, G, Gn (no threshold), HG, and the camera
    label of each teacher in ``cameras`` ({None | "H" | "G" | "HG": CameraLabeler}) as "C" or
    "C|teacher"."""
    traj = fit_trajectory(frame, cfg)
    shape = (frame.height, frame.width)
    K, ext = frame.calib.K, frame.calib.extrinsics
    ll = lidar_labels(frame, traj, cfg, components=("height", "gradient"))
    ll_n = lidar_labels(frame, traj, cfg.replace(gradient_threshold=False), components=("gradient",))
    ring = frame.scan.ring
    cues = {
        "HG": ll.pixel,
        "H": point_pixel_label(traj, ll.height, ring, shape, K, ext),
        "G": point_pixel_label(traj, ll.gradient, ring, shape, K, ext),
        "Gn": ll_n.pixel,
    }
    for teacher, camera in cameras.items():
        if feats is None:
            feats = camera.backbone.features(frame.image[None])[0]
        lidar = cues[teacher] if (teacher is not None and camera.needs_lidar) else None
        key = "C" if teacher is None else f"C|{teacher}"
        cues[key] = camera.label_from_features(feats, traj.mask, shape, lidar=lidar).label
    return cues


def row_soft(cues: dict, parts: tuple[str, ...], cfg: LabelerConfig) -> np.ndarray:
    """The fused label of one row: at most one lidar cue (H, G, Gn or HG) and/or C, fused as
    the pipeline fuses its lidar and camera labels."""
    lidar = [p for p in parts if not _camera_part(p)]
    cam = [p for p in parts if _camera_part(p)]
    if len(lidar) > 1 or len(cam) > 1:
        raise ValueError(f"parts: at most one lidar and one camera cue per row, got {parts}")
    l_lidar = cues[lidar[0]] if lidar else None
    l_cam = cues[cam[0]] if cam else None
    return fuse_lidar_camera(l_lidar, l_cam, unknown=0.0, mode=cfg.fusion_mode)


def row_mask(image, cues: dict, parts: tuple[str, ...], crf: bool, cfg: LabelerConfig) -> np.ndarray:
    soft = row_soft(cues, parts, cfg)
    return binary_label(image, soft, cfg, crf=True) if crf else threshold_label(soft)


def run_ablation(seq, cfg: LabelerConfig | None = None, backbone=None, rows=ROWS,
                 progress: bool = True, batch: int = 4) -> dict:
    """Confusion counts summed over frames with ground truth, and the scores, per row."""
    from .camera.label import CameraLabeler

    cfg = cfg or seq.config
    cameras: dict = {}
    for teacher in camera_teachers(rows):
        cameras[teacher] = CameraLabeler(backbone, cfg)
        backbone = cameras[teacher].backbone  # one backbone for every camera
    camera = next(iter(cameras.values()), None)
    counts = {name: Confusion(0, 0, 0) for name, _, _ in rows}
    n = 0
    bar = _bar(len(seq), progress)
    t0 = time.perf_counter()
    idx = list(range(len(seq)))
    for start in range(0, len(idx), batch):
        frames = [seq[i] for i in idx[start:start + batch]]
        feats = camera.backbone.features(np.stack([f.image for f in frames])) if camera else [None] * len(frames)
        for frame, f in zip(frames, feats):
            cues = frame_cues(frame, cfg, cameras, f)
            bar.update(1)
            if frame.gt_mask is None:
                continue
            n += 1
            for name, parts, crf in rows:
                counts[name] = counts[name] + confusion(row_mask(frame.image, cues, parts, crf, cfg), frame.gt_mask)
    bar.close()
    table = {name: dict(c.scores(), tp=c.tp, fp=c.fp, fn=c.fn) for name, c in counts.items()}
    return {"sequence": seq.name, "frames": n, "seconds": time.perf_counter() - t0, "rows": table}


def format_table(result: dict) -> str:
    lines = [f"{'configuration':<22} {'IoU':>6} {'PRE':>6} {'REC':>6} {'F1':>6}"]
    for name, s in result["rows"].items():
        lines.append(f"{name:<22} " + " ".join(f"{100 * s[k]:6.1f}" for k in ("iou", "precision", "recall", "f1")))
    return "\n".join(lines)


def _bar(total: int, enabled: bool):
    from .runner import _progress

    return _progress(total, 0, enabled)


# ------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", help="native sequence directory, or winter-layout ROOT with --seq")
    p.add_argument("--seq", help="sequence name under a winter ROOT")
    p.add_argument("--out", required=True, help="directory for ablation.json and ablation.txt")
    p.add_argument("--params", help="params file (authors' parameter names)")
    p.add_argument("--features", help="camera backbone name")
    p.add_argument("--quiet", action="store_true")


def run(args) -> int:
    from .config import ConfigError, from_mapping, read_params
    from roadtrace.core import atomic
    from .layouts import LayoutError, open_sequence

    try:
        overrides = read_params(args.params) if args.params else {}
        if args.features:
            overrides["features"] = args.features
        from_mapping(overrides)
        seq = open_sequence(args.src, args.seq, overrides)
        if not any(seq.frame_names):
            raise LayoutError(f"{args.src}: no frames")
        result = run_ablation(seq, progress=not args.quiet)
    except (ConfigError, LayoutError, FileNotFoundError) as e:
        print(f"roadtrace ablation: {e}", file=sys.stderr)
        return 2
    if result["frames"] == 0:
        print(f"roadtrace ablation: {args.src}: no frame has ground truth", file=sys.stderr)
        return 2
    text = format_table(result)
    out = Path(args.out)
    atomic.write_json(out / "ablation.json", dict(result, params=seq.config.to_dict()))
    atomic.write_text(out / "ablation.txt", text + "\n")
    print(f"{seq.name}: {result['frames']} frames")
    print(text)
    return 0
