"""``export-onnx`` / ``roadtrace export-onnx``: a checkpoint to a verified ONNX file.

    export-onnx RUN_DIR/best.pt --out model.onnx [--height H --width W] [--dynamic-batch]
                [--fp16 | --int8 --calibration DIR] [--verify-data DIR]

The fp32 graph is checked against torch on real frames (--verify-data, else the calibration
frames, else synthetic road-like frames): max |probability difference| <= 1e-4 and >= 99.9 %
of mask pixels equal.  fp16 / int8 models report their mask IoU against the fp32 mask and
fail below --min-iou.  Any failure exits non-zero and leaves no file at --out.
"""
from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("checkpoint", metavar="CHECKPOINT", help="a roadtrace checkpoint (RUN_DIR/best.pt)")
    a("--out", required=True, metavar="FILE", help="the ONNX file to write")
    a("--height", type=int, help="input height (default: the checkpoint's)")
    a("--width", type=int, help="input width (default: the checkpoint's)")
    a("--dynamic-batch", action="store_true", help="a symbolic batch dimension N (default N = 1)")
    prec = parser.add_mutually_exclusive_group()
    prec.add_argument("--fp16", action="store_true", help="half-precision weights and compute")
    prec.add_argument("--int8", action="store_true", help="static int8 quantization (needs --calibration)")
    a("--calibration", metavar="DIR",
      help="frames for int8 calibration: a native sequence, winter ROOT (+ --calibration-seq), "
           "autolabel dir or directory of images")
    a("--calibration-seq", metavar="NAME", help="sequence inside a winter ROOT given as --calibration")
    a("--calibration-frames", type=int, default=32, help="frames used for calibration (default 32)")
    a("--verify-data", metavar="DIR", help="frames for the parity check (default: --calibration, else synthetic)")
    a("--verify-seq", metavar="NAME", help="sequence inside a winter ROOT given as --verify-data")
    a("--verify-frames", type=int, default=8, help="frames used for verification (default 8)")
    a("--threshold", type=float, help="mask threshold (default: the checkpoint's, 0.5)")
    a("--opset", type=int, default=17, help="ONNX opset (default 17)")
    a("--min-iou", type=float, default=0.9,
      help="fp16/int8: fail when the mask IoU against fp32 is below this (default 0.9; 0 = report only)")
    a("--threads", type=int, default=0, help="onnxruntime threads during verification (default: its own)")
    a("--report", metavar="FILE", help="also write the verification report (JSON) here")


def config_from_args(args: argparse.Namespace):
    from .config import ExportConfig

    precision = "fp16" if args.fp16 else ("int8" if args.int8 else "fp32")
    return ExportConfig(
        checkpoint=args.checkpoint, out=args.out, height=args.height, width=args.width,
        dynamic_batch=bool(args.dynamic_batch), precision=precision, threshold=args.threshold,
        opset=args.opset, calibration=args.calibration, calibration_seq=args.calibration_seq,
        calibration_frames=args.calibration_frames, verify_data=args.verify_data,
        verify_seq=args.verify_seq, verify_frames=args.verify_frames, min_iou=args.min_iou,
        threads=args.threads,
    )


def run(args: argparse.Namespace) -> int:
    from roadtrace.core.errors import ConfigError
    from roadtrace.predictor.checkpoint import CheckpointError

    from .onnx_export import export_checkpoint
    from .quantize import QuantizationError
    from .verify import VerificationError

    try:
        report = export_checkpoint(config_from_args(args))
    except (ConfigError, CheckpointError) as e:
        print(f"export-onnx: error: {e}", file=sys.stderr)
        return 2
    except (VerificationError, QuantizationError) as e:
        print(f"export-onnx: verification failed, nothing written to {args.out}: {e}", file=sys.stderr)
        return 1
    text = json.dumps(report, indent=2)
    if args.report:
        from roadtrace.core import atomic

        atomic.write_text(args.report, text + "\n")
    print(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="export-onnx", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
