"""``roadtrace autolabel SRC --out DIR``: label a whole sequence."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", help="native sequence directory; winter-layout ROOT, KITTI raw date "
                   "folder or KITTI-360 ROOT with --seq/--drive")
    p.add_argument("--out", required=True, help="output directory (labels/, soft/, overlays/)")
    p.add_argument("--seq", "--drive", dest="seq",
                   help="sequence under a winter ROOT, drive of a KITTI raw date folder or KITTI-360 ROOT")
    p.add_argument("--camera", help="camera folder of a KITTI raw / KITTI-360 drive "
                   "(image_02 | image_03; image_00 | image_01); sets image_stream")
    p.add_argument("--params", help="params file (YAML/JSON, the authors' parameter names)")
    p.add_argument("--features", help="camera backbone (efficientnet-lite0 | efficientnet-lite1 | efficientnet-lite2 | dinov2)")
    p.add_argument("--features-checkpoint", help="local weights file for the backbone (dinov2)")
    p.add_argument("--components", default="camera,height,gradient",
                   help="cues to fuse, comma-separated subset of camera,height,gradient")
    p.add_argument("--no-crf", action="store_true", help="threshold the fused label at 0.5 instead of the CRF")
    p.add_argument("--workers", type=int, default=1, help="processes labelling frames in parallel")
    p.add_argument("--overwrite", action="store_true", help="relabel every frame, even complete ones")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def overrides_from_args(args) -> dict:
    """The params a user gave (--params, --features, --camera, --features-checkpoint), checked."""
    from .config import from_mapping, read_params

    overrides = read_params(args.params) if args.params else {}
    if args.features:
        overrides["features"] = args.features
    if getattr(args, "camera", None):
        overrides["image_stream"] = args.camera
    if args.features_checkpoint:
        overrides["features_checkpoint"] = str(Path(args.features_checkpoint).resolve())
    from_mapping(overrides)
    return overrides


def run(args) -> int:
    from .config import ConfigError
    from .layouts import LayoutError
    from roadtrace.core.components import parse_components

    from .runner import RunnerError, RunSpec, autolabel_sequence

    try:
        if args.workers < 1:
            raise RunnerError(f"--workers: must be >= 1, got {args.workers}")
        overrides = overrides_from_args(args)
        spec = RunSpec(source=str(Path(args.src).resolve()), seq=args.seq, overrides=overrides,
                       components=parse_components(args.components), crf=not args.no_crf)
        summary = autolabel_sequence(spec, args.out, workers=args.workers,
                                     overwrite=args.overwrite, progress=not args.quiet)
    except (ConfigError, LayoutError, RunnerError, FileNotFoundError) as e:
        print(f"roadtrace autolabel: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0
