"""Method step 14: IoU, precision, recall, F1 from TP, FP, FN summed over all frames.

The one home of the scores: ``roadtrace evaluate`` (labeler.metrics_cli), the ablation and
training's validation (predictor.train) all count and score here, so they agree on 0/0.

    IoU = TP / (TP + FP + FN)    PRE = TP / (TP + FP)    REC = TP / (TP + FN)
    F1  = 2 TP / (2 TP + FP + FN)

Zero denominators: a ratio 0/0 means there was nothing to get wrong on that side, so it is
1.0 when the other error count is zero too and 0.0 otherwise -- precision with no predicted
road is 1.0 only if there was no road to find (FN == 0); recall with no road in the ground
truth is 1.0 only if none was predicted (FP == 0).  IoU and F1 have 0/0 only when
TP = FP = FN = 0 (both masks empty: perfect agreement, 1.0).  Every value lies in [0, 1].
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from .errors import RoadtraceError


class MetricsError(RoadtraceError):
    """Masks that cannot be compared; the message names the frame or input."""


@dataclass(frozen=True)
class Confusion:
    tp: int
    fp: int
    fn: int

    def __add__(self, other: "Confusion") -> "Confusion":
        return Confusion(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn)

    def scores(self) -> dict[str, float]:
        return scores(self.tp, self.fp, self.fn)


def confusion(pred: np.ndarray, gt: np.ndarray, name: str = "pred",
              void: np.ndarray | None = None) -> Confusion:
    """TP, FP, FN of a predicted road mask against the ground truth (both (H, W), truthy = road).

    ``void`` (optional, (H, W), truthy = not scored): pixels the ground truth leaves undecided
    (a hand-drawn outline's edge band, a region its annotator could not call) count nowhere."""
    p = np.asarray(pred).astype(bool)
    g = np.asarray(gt).astype(bool)
    if p.shape != g.shape:
        raise MetricsError(f"{name}: shape {p.shape} differs from the ground truth {g.shape}")
    if void is not None:
        v = np.asarray(void).astype(bool)
        if v.shape != g.shape:
            raise MetricsError(f"{name}: void mask shape {v.shape} differs from the ground truth {g.shape}")
        p, g = p & ~v, g & ~v
    tp = int(np.count_nonzero(p & g))
    return Confusion(tp, int(np.count_nonzero(p)) - tp, int(np.count_nonzero(g)) - tp)


def _ratio(num: int, den: int, other_error: int) -> float:
    if den == 0:
        return 1.0 if other_error == 0 else 0.0
    return num / den


def scores(tp: int, fp: int, fn: int) -> dict[str, float]:
    """{"iou", "precision", "recall", "f1"} from summed counts (zero denominators: see module doc)."""
    for n, v in (("tp", tp), ("fp", fp), ("fn", fn)):
        if isinstance(v, bool) or int(v) != v or v < 0:
            raise MetricsError(f"{n}: must be a non-negative integer, got {v!r}")
    tp, fp, fn = int(tp), int(fp), int(fn)
    return {
        "iou": _ratio(tp, tp + fp + fn, 0),
        "precision": _ratio(tp, tp + fp, fn),
        "recall": _ratio(tp, tp + fn, fp),
        "f1": _ratio(2 * tp, 2 * tp + fp + fn, 0),
    }


def total_confusion(pairs: Iterable[tuple[np.ndarray, np.ndarray]]) -> Confusion:
    """Sum of the confusion of (pred, gt) pairs: the paper's way of scoring a split."""
    total = Confusion(0, 0, 0)
    for i, (p, g) in enumerate(pairs):
        total = total + confusion(p, g, name=f"pred[{i}]")
    return total
