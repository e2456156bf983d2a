"""The whole autolabel per 1224x400 frame on one core: ms per stage, and the CRF full vs fast.

    python -m bench.bench_autolabel [--frames 2] [--json FILE]

Frames come from ``roadtrace.datasets.synthetic`` (countryside and suburb, seeds not used for tuning). Each
frame is labelled by the real ``Autolabeler``; the stages are its own timings. The target is
the whole autolabel *except the backbone forward* in at most 0.5 s. The CRF is then run on the
same fused labels at full resolution and in the fast mode; the IoU of each against ground
truth and their difference are printed (the fast mode must stay within 0.2 IoU points).
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

TARGET_S = 0.5


def frames(n: int):
    from roadtrace.datasets.synthetic.scene import Synthesizer

    out = []
    for scene, seed in (("countryside", 901), ("suburb", 902)):
        syn = Synthesizer(scene, frames=n, seed=seed)
        seq_frames = [syn.frame(i) for i in range(n)]
        out.extend((scene, f) for f in seq_frames)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2, help="frames per scene (default 2)")
    ap.add_argument("--json", dest="json_file")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from roadtrace.labeler.config import LabelerConfig
    from roadtrace.labeler.crf import binary_label
    from roadtrace.labeler.metrics import Confusion, confusion
    from roadtrace.labeler.pipeline import Autolabeler

    cfg = LabelerConfig()
    lab = Autolabeler(cfg)
    data = frames(args.frames)
    lab.label(data[0][1])  # warm-up: backbone weights, pydensecrf import
    lab.reset()
    stages: dict[str, list[float]] = {}
    excl = []
    crf = {"full": [], "fast": []}
    conf = {"full": Confusion(0, 0, 0), "fast": Confusion(0, 0, 0)}
    prev_scene = None
    for scene, f in data:
        if scene != prev_scene:
            lab.reset()
            prev_scene = scene
        out = lab.label(f)
        for k, v in out.timings.items():
            stages.setdefault(k, []).append(1000 * v)
        excl.append(sum(v for k, v in out.timings.items() if k != "backbone"))
        for mode in ("full", "fast"):
            t0 = time.perf_counter()
            m = binary_label(f.image, out.soft, cfg, crf=True, mode=mode)
            crf[mode].append(1000 * (time.perf_counter() - t0))
            conf[mode] = conf[mode] + confusion(m, f.gt_mask)
    med = {k: statistics.median(v) for k, v in stages.items()}
    total = statistics.median(excl)
    iou = {m: conf[m].scores()["iou"] for m in conf}
    print(f"autolabel per frame, 1224x400, one thread, median of {len(data)} synthetic frames")
    for k, v in med.items():
        print(f"  {k:<12s} {v:8.1f} ms")
    print(f"  {'total excl. backbone':<12s} {1000 * total:8.1f} ms  = {total / TARGET_S:.2f} x the 0.5 s target")
    fm, ff = statistics.median(crf["full"]), statistics.median(crf["fast"])
    print(f"CRF full {fm:.0f} ms, IoU {100 * iou['full']:.2f};  fast {ff:.0f} ms, IoU {100 * iou['fast']:.2f};  "
          f"fast/full time {ff / fm:.3f}, IoU difference {100 * (iou['fast'] - iou['full']):+.2f} points")
    if args.json_file:
        with open(args.json_file, "w") as fh:
            json.dump({"bench": "autolabel", "threads": 1, "frames": len(data), "stages_ms": med,
                       "total_excl_backbone_ms": 1000 * total, "ratio_to_target": total / TARGET_S,
                       "crf_full_ms": fm, "crf_fast_ms": ff, "crf_fast_over_full": ff / fm,
                       "crf_iou_full": iou["full"], "crf_iou_fast": iou["fast"]}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
