"""Predictor speed: torch eager on the CPU vs onnxruntime on the CPU, per architecture.

    python -m bench.bench_predictor [--archs A B] [--height 400 --width 1224] [--iters 3]
                                    [--threads 2] [--json FILE]

Both run the same contract graph (uint8 NHWC frame in, normalisation, network, sigmoid,
threshold; batch 1, 1224x400 by default, the paper's input) with random-init weights (speed
does not depend on the weights) and the same number of threads: ``torch.set_num_threads``
and onnxruntime's ``intra_op_num_threads`` (inter-op 1).  Reported: median ms per frame of
each, and the ratio torch / onnxruntime (> 1: onnxruntime is faster).  The two outputs are
also compared, to show that the timed graphs compute the same thing.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _time(fn, warmup: int, iters: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def bench_arch(arch: str, height: int, width: int, iters: int, warmup: int, threads: int) -> dict:
    import onnxruntime as ort
    import torch

    from roadtrace.core import contract
    from roadtrace.export.onnx_export import torch_to_onnx
    from roadtrace.export.verify import synthetic_frames
    from roadtrace.predictor.models import ContractSegmenter, build_segmenter

    torch.manual_seed(0)
    module = ContractSegmenter(build_segmenter(arch)).eval()
    frame = synthetic_frames(1, height, width)
    x = torch.from_numpy(frame)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{arch}.onnx"
        t0 = time.perf_counter()
        torch_to_onnx(module, path, height, width, dynamic_batch=False, opset=17)
        export_s = time.perf_counter() - t0
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    with torch.inference_mode():
        ref = module(x)[0].numpy()
        prob = sess.run([contract.PROBABILITY], {contract.INPUT: frame})[0]
        # interleaved, so that load from other processes falls on both alike
        torch_ms, ort_ms = [], []
        for i in range(warmup + iters):
            a = _time(lambda: module(x), 0, 1)[0]
            b = _time(lambda: sess.run(None, {contract.INPUT: frame}), 0, 1)[0]
            if i >= warmup:
                torch_ms.append(a)
                ort_ms.append(b)
    t, o = statistics.median(torch_ms), statistics.median(ort_ms)
    return {
        "arch": arch, "height": height, "width": width, "batch": 1, "threads": threads,
        "iters": iters, "warmup": warmup,
        "torch_ms": round(t, 1), "onnxruntime_ms": round(o, 1), "ratio_torch_over_ort": round(t / o, 2),
        "torch_ms_all": [round(v, 1) for v in torch_ms], "onnxruntime_ms_all": [round(v, 1) for v in ort_ms],
        "max_prob_diff": float(np.abs(prob - ref).max()), "export_s": round(export_s, 1),
    }


def main(argv: list[str] | None = None) -> int:
    import onnxruntime as ort
    import torch

    from roadtrace.predictor.models import ARCHS

    ap = argparse.ArgumentParser(prog="python -m bench.bench_predictor", description=__doc__.splitlines()[0])
    ap.add_argument("--archs", nargs="+", default=list(ARCHS), choices=list(ARCHS))
    ap.add_argument("--height", type=int, default=400)
    ap.add_argument("--width", type=int, default=1224)
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", metavar="FILE", help="also write the results here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__} eager CPU ({args.threads} threads) vs onnxruntime "
          f"{ort.__version__} CPUExecutionProvider (intra-op {args.threads}, inter-op 1); "
          f"{args.width}x{args.height}, batch 1, median of {args.iters} interleaved runs after {args.warmup} warm-up; "
          f"{platform.processor() or platform.machine()}")
    rows = []
    for arch in args.archs:
        r = bench_arch(arch, args.height, args.width, args.iters, args.warmup, args.threads)
        rows.append(r)
        print(f"{arch:30s} torch {r['torch_ms']:9.1f} ms   onnxruntime {r['onnxruntime_ms']:9.1f} ms   "
              f"torch/ort {r['ratio_torch_over_ort']:5.2f}   (max |dp| {r['max_prob_diff']:.1e})", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"bench": "predictor", "results": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
