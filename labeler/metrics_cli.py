"""``roadtrace evaluate PRED_DIR GT_DIR [--json FILE]``: score predicted masks (method step 14).

PRED_DIR: an autolabel output (``labels/<frame>.png``) or a directory of mask PNGs.
GT_DIR:   a directory of 0/255 mask PNGs, a directory with a ``gt/`` (or ``labels/``)
          subfolder, a native sequence directory (``sequence.json``; ground truth in
          ``gt/<frame>.png``, the frames whose entry says ``"gt": true``), or a file of
          hand-drawn road outlines (``labeler.road_outlines``: a real drive's ground truth;
          their edge bands and void polygons are not scored, and ``--void-region NAME`` leaves
          a named part of the road unscored too).

The frames scored are the ground-truth frames; each needs a prediction of the same size
(otherwise exit code 2, naming the frame, on stderr).  Predicted frames without ground truth
are not scored (``--strict`` makes them an error too).  A pixel is road when its value is
> 127, or > 0 in a 0/1 mask.  TP, FP, FN are summed over all frames, then IoU, PRE, REC, F1.
The JSON has iou, precision, recall, f1 (in [0, 1]), frames (int), tp, fp, fn and
per_frame {frame: {iou, precision, recall, f1}}.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from roadtrace.core import atomic
from roadtrace.core.metrics import Confusion, MetricsError, confusion, scores

from .road_outlines import OutlineError, frame_masks, read_outlines


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("pred_dir", metavar="PRED_DIR",
                        help="predicted masks: a dir with labels/<frame>.png, or PNGs directly")
    parser.add_argument("gt_dir", metavar="GT_DIR",
                        help="ground truth: a dir of 0/255 PNGs, one with gt/, or a native sequence")
    parser.add_argument("--json", metavar="FILE", dest="json_file", default=None,
                        help="also write the scores as JSON to FILE")
    parser.add_argument("--strict", action="store_true",
                        help="predicted frames without ground truth are an error too")
    parser.add_argument("--void-region", metavar="NAME", action="append", default=[],
                        help="with an outlines file as GT: leave its region NAME unscored (repeatable)")


def read_mask_png(path: Path, frame: str) -> np.ndarray:
    """A 0/255 (or 0/1) single-channel PNG -> (H, W) bool (``core.atomic.read_mask``)."""
    try:
        return atomic.read_mask(path, what=f"frame {frame}")
    except (ValueError, FileNotFoundError) as e:
        raise MetricsError(str(e)) from None


def _pngs(d: Path) -> dict[str, Path]:
    return {p.stem: p for p in sorted(d.glob("*.png")) if p.is_file()}


def prediction_frames(pred_dir: str | Path) -> dict[str, Path]:
    d = Path(pred_dir)
    if not d.is_dir():
        raise MetricsError(f"PRED_DIR {d}: not a directory")
    if (d / "labels").is_dir():
        d = d / "labels"
    frames = _pngs(d)
    if not frames:
        raise MetricsError(f"PRED_DIR {d}: no PNG masks found")
    return frames


def ground_truth_frames(gt_dir: str | Path) -> dict[str, Path]:
    d = Path(gt_dir)
    if not d.is_dir():
        raise MetricsError(f"GT_DIR {d}: not a directory")
    seq_json = d / "sequence.json"
    if seq_json.is_file():
        gt = d / "gt"
        try:
            meta = json.loads(seq_json.read_text())
        except (OSError, ValueError) as e:
            raise MetricsError(f"GT_DIR {seq_json}: unreadable ({e})") from None
        entries = meta.get("frames") if isinstance(meta, dict) else None
        if isinstance(entries, list) and entries and all(isinstance(f, dict) and "gt" in f for f in entries):
            names = [str(f["name"]) for f in entries if f.get("gt")]
            frames = {n: gt / f"{n}.png" for n in names}
            for n, p in frames.items():
                if not p.is_file():
                    raise MetricsError(f"frame {n}: ground truth {p} is missing")
        else:
            frames = _pngs(gt) if gt.is_dir() else {}
        if not frames:
            raise MetricsError(f"GT_DIR {d}: the sequence has no ground-truth frames (gt/)")
        return frames
    for sub in ("gt", "labels"):
        if (d / sub).is_dir():
            d = d / sub
            break
    frames = _pngs(d)
    if not frames:
        raise MetricsError(f"GT_DIR {d}: no PNG masks found")
    return frames


def evaluate_directories(pred_dir, gt_dir, strict: bool = False, void_regions=()) -> dict:
    """Score PRED_DIR against GT_DIR (see module doc); raises MetricsError naming the frame."""
    preds = prediction_frames(pred_dir)
    outlines = None
    if Path(gt_dir).is_file() and Path(gt_dir).suffix == ".json":
        try:
            outlines = read_outlines(gt_dir)
            outlines.check_regions(void_regions, "--void-region")
        except OutlineError as e:
            raise MetricsError(str(e)) from None
    elif void_regions:
        raise MetricsError("--void-region: needs a road outlines file (.json) as GT_DIR")
    gts = ground_truth_frames(gt_dir) if outlines is None else outlines.frames
    missing = [n for n in gts if n not in preds]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise MetricsError(f"frame {missing[0]}: no prediction in {pred_dir}{more}")
    extra = sorted(n for n in preds if n not in gts)
    if strict and extra:
        raise MetricsError(f"frame {extra[0]}: predicted but has no ground truth in {gt_dir}")
    total = Confusion(0, 0, 0)
    per_frame = {}
    for name in sorted(gts):
        p = read_mask_png(preds[name], name)
        if outlines is None:
            g, void = read_mask_png(gts[name], name), None
        else:
            try:
                g, void = frame_masks(outlines, name, p.shape, void_regions)
            except OutlineError as e:
                raise MetricsError(f"frame {name}: {e}") from None
        if p.shape != g.shape:
            raise MetricsError(
                f"frame {name}: prediction size {p.shape[1]}x{p.shape[0]} differs from the "
                f"ground truth's {g.shape[1]}x{g.shape[0]}"
            )
        c = confusion(p, g, name=f"frame {name}", void=void)
        per_frame[name] = c.scores()
        total = total + c
    out = dict(scores(total.tp, total.fp, total.fn))
    out.update(frames=len(per_frame), tp=total.tp, fp=total.fp, fn=total.fn,
               unscored_predictions=len(extra), per_frame=per_frame)
    return out


def run(args: argparse.Namespace) -> int:
    try:
        result = evaluate_directories(args.pred_dir, args.gt_dir, strict=getattr(args, "strict", False),
                                      void_regions=getattr(args, "void_region", []))
    except MetricsError as e:
        print(f"roadtrace evaluate: {e}", file=sys.stderr)
        return 2
    print(f"IoU {result['iou'] * 100:.2f}  PRE {result['precision'] * 100:.2f}  "
          f"REC {result['recall'] * 100:.2f}  F1 {result['f1'] * 100:.2f}  "
          f"frames {result['frames']}")
    if result["unscored_predictions"]:
        print(f"note: {result['unscored_predictions']} predicted frame(s) have no ground truth "
              "and were not scored", file=sys.stderr)
    if args.json_file:
        try:
            Path(args.json_file).write_text(json.dumps(result, indent=2) + "\n")
        except OSError as e:
            print(f"roadtrace evaluate: --json {args.json_file}: cannot write ({e.strerror})",
                  file=sys.stderr)
            return 2
    return 0
