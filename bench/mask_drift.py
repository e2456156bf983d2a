"""What one labelling changes against another on a drive without ground truth (issue 12).

    python -m bench.mask_drift A_DIR B_DIR [--json FILE]

A_DIR and B_DIR are two ``roadtrace autolabel`` outputs of the same frames (``labels/<frame>.png``)
or two folders of 0/255 mask PNGs, e.g. the default labeler and the same with one option
changed (``--params``).  Per frame and summed it prints A's and B's road pixels, the pixels B
removes from A's road and those it adds, and each split at A's mask middle (per image row,
the mean column of A's road there; rows without it at the image's middle): which side of the
road a change lands on (a parking lane left of the driven lane, a kerb and ballast right of
it).  The frames must be the same in both (else exit 2, naming them); a frame of another size
is an error too.  No ground truth is read: it says what moved, an overlay or a hand-read region
says whether that was road (``bench.fusion_sweep --overlays`` for fusion variants).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from roadtrace.core import atomic
from roadtrace.core.metrics import MetricsError
from roadtrace.labeler.metrics_cli import prediction_frames, read_mask_png

from bench.fusion_sweep import drift_counts

FIELDS = ("road_a", "road_b", "removed", "added", "removed_left", "removed_right", "added_left",
          "added_right")


def road_middle(mask: np.ndarray) -> np.ndarray:
    """(H, 1) float: per row the mean column of ``mask``'s road, the image's middle where none."""
    m = np.asarray(mask, bool)
    cols = np.arange(m.shape[1], dtype=np.float64)[None, :]
    n = m.sum(axis=1)
    mid = np.where(n > 0, (m * cols).sum(axis=1) / np.maximum(n, 1), (m.shape[1] - 1) / 2)
    return mid[:, None]


def frame_drift(a: np.ndarray, b: np.ndarray) -> dict[str, int]:
    """``FIELDS`` of one frame: B against A, each change split left / right of A's road middle."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise MetricsError(f"masks: B's shape {b.shape} differs from A's {a.shape}")
    road_b, removed, added = drift_counts(a, b)
    left = np.arange(a.shape[1])[None, :] < road_middle(a)
    gone, new = a & ~b, b & ~a
    return {"road_a": int(a.sum()), "road_b": road_b, "removed": removed, "added": added,
            "removed_left": int((gone & left).sum()), "removed_right": int((gone & ~left).sum()),
            "added_left": int((new & left).sum()), "added_right": int((new & ~left).sum())}


def drift(a_dir: str | Path, b_dir: str | Path) -> dict[str, dict[str, int]]:
    """Per frame ``frame_drift`` of B_DIR's masks against A_DIR's (the same frames in both)."""
    fa, fb = prediction_frames(a_dir), prediction_frames(b_dir)
    if set(fa) != set(fb):
        only_a, only_b = sorted(set(fa) - set(fb)), sorted(set(fb) - set(fa))
        raise MetricsError(f"frames: A and B differ (only in A: {', '.join(only_a) or '-'}; "
                           f"only in B: {', '.join(only_b) or '-'})")
    out = {}
    for name in sorted(fa):
        try:
            out[name] = frame_drift(read_mask_png(fa[name], name), read_mask_png(fb[name], name))
        except MetricsError as e:
            raise MetricsError(f"frame {name}: {e}") from None
    return out


def table(per_frame: dict[str, dict[str, int]]) -> str:
    total = {k: sum(f[k] for f in per_frame.values()) for k in FIELDS}
    lines = [f"{'frame':<14}" + "".join(f"{k:>14}" for k in FIELDS) + f"{'moved %':>9}"]
    for name, f in list(per_frame.items()) + [("all", total)]:
        pct = 100 * (f["removed"] + f["added"]) / f["road_a"] if f["road_a"] else float("nan")
        lines.append(f"{name:<14}" + "".join(f"{f[k]:>14}" for k in FIELDS) + f"{pct:>9.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.mask_drift", description=__doc__.split("\n")[0])
    p.add_argument("a_dir", metavar="A_DIR", help="the first labelling (autolabel output or mask PNGs)")
    p.add_argument("b_dir", metavar="B_DIR", help="the second, against the first")
    p.add_argument("--json", metavar="FILE", dest="json_file", default=None)
    a = p.parse_args(argv)
    try:
        per_frame = drift(a.a_dir, a.b_dir)
    except MetricsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"B ({a.b_dir}) against A ({a.a_dir}): road pixels, what B removes from A's road and adds, "
          "left / right of A's road middle")
    print(table(per_frame))
    if a.json_file:
        atomic.write_json(Path(a.json_file), {"a": str(a.a_dir), "b": str(a.b_dir), "frames": per_frame})
    return 0


if __name__ == "__main__":
    sys.exit(main())
