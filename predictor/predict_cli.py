"""``roadtrace predict``: road masks for a sequence from a checkpoint (.pt) or ONNX file (.onnx).

Writes DIR/labels/<frame>.png (0/255), DIR/soft/<frame>.png and DIR/manifest.json, the layout
of an autolabel directory, so ``roadtrace evaluate`` scores predictions like autolabels.
"""
from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("src", metavar="SRC", help="a native sequence directory or a winter-layout ROOT (with --seq)")
    a("--model", required=True, metavar="FILE", help="a roadtrace checkpoint (.pt) or ONNX file (.onnx)")
    a("--out", required=True, metavar="DIR", help="output directory (labels/, soft/, manifest.json)")
    a("--seq", metavar="NAME", help="sequence name inside a winter-layout ROOT")
    a("--params", metavar="FILE", help="labeler params file (e.g. crop_start / crop_end of the images)")
    a("--batch-size", type=int, default=4, help="frames per forward pass (default 4)")
    a("--device", default="auto", help="torch checkpoints: auto | cpu | cuda | cuda:N (default auto)")
    a("--threshold", type=float, help="road probability threshold (default: the model's, 0.5)")
    a("--no-soft", action="store_true", help="do not write soft/ probabilities")
    a("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from roadtrace.core.errors import ConfigError
    from roadtrace.labeler.config import read_params
    from roadtrace.labeler.layouts import LayoutError

    from .predict import PredictError, predict_sequence

    errors: tuple[type[Exception], ...] = (PredictError, ConfigError, LayoutError)
    if not args.model.lower().endswith(".onnx"):
        from .checkpoint import CheckpointError

        errors += (CheckpointError,)
    try:
        overrides = read_params(args.params) if args.params else None
        summary = predict_sequence(
            args.src, args.model, args.out, args.seq, batch_size=args.batch_size, device=args.device,
            threshold=args.threshold, soft=not args.no_soft, overrides=overrides, progress=not args.quiet,
        )
    except errors as e:
        print(f"roadtrace predict: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="roadtrace predict", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
