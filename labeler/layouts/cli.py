"""``roadtrace info SRC [--seq NAME]``: load a sequence and report what it holds."""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", help="native sequence directory; winter-layout ROOT, KITTI raw date "
                   "folder or KITTI-360 ROOT with --seq/--drive")
    p.add_argument("--seq", "--drive", dest="seq",
                   help="sequence under a winter ROOT's processed/, drive of a KITTI raw date folder or KITTI-360 ROOT")
    p.add_argument("--camera", help="camera folder of a KITTI raw / KITTI-360 drive (sets image_stream)")
    p.add_argument("--params", help="params file (YAML/JSON, authors' parameter names)")
    p.add_argument("--frames", type=int, default=3, help="frames to load and check (default 3)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def report(seq, n_check: int) -> dict:
    from ..trajectory import heading_check

    out = {"name": seq.name, "frames": len(seq), "checks": dict(seq.checks), "checked": []}
    if len(seq):
        out["heading"] = heading_check(seq[0].poses, seq.config.gnss_heading_offset)
    for i in range(min(n_check, len(seq))):
        f = seq[i]
        pts = f.scan.points
        counts = np.bincount(f.scan.ring, minlength=f.scan.n_rings)
        out["checked"].append({
            "frame": f.name,
            "image": [f.height, f.width],
            "points": int(len(pts)),
            "rings": int(f.scan.n_rings),
            "empty_rings": int((counts == 0).sum()),
            "non_finite_points": int((~np.isfinite(pts).all(axis=1)).sum()),
            "poses_ahead": int(len(f.poses)),
            "ground_truth": f.gt_mask is not None,
            "road_fraction": None if f.gt_mask is None else round(float(f.gt_mask.mean()), 4),
        })
    return out


def run(args) -> int:
    from ..config import ConfigError, read_params
    from . import LayoutError, open_sequence

    try:
        overrides = read_params(args.params) if args.params else {}
        if args.camera:
            overrides["image_stream"] = args.camera
        seq = open_sequence(args.src, args.seq, overrides)
        rep = report(seq, args.frames)
    except (LayoutError, ConfigError, FileNotFoundError, ValueError) as e:
        print(f"roadtrace info: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(f"sequence {rep['name']}: {rep['frames']} frames")
        if rep["checks"]:
            print("  checks: " + ", ".join(f"{k}={v}" for k, v in rep["checks"].items()))
        for c in rep["checked"]:
            print("  " + ", ".join(f"{k}={v}" for k, v in c.items()))
        h = rep.get("heading")
        if h is not None:
            print(f"  heading: the azimuth reads {h['median_deg']:+.2f} deg off the course over ground "
                  f"(median of {h['estimates']} estimates over {h['window_m']:g} m of path, IQR "
                  f"{h['iqr_deg']:.2f}); gnss_heading_offset is {h['configured_deg']:g}")
            if h["hint"]:
                print(f"  hint: {h['hint']}")
    return 0
