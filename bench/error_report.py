"""Where a label goes wrong: errors by distance beside the trajectory, and the road it never reaches (issue 12).

    python -m bench.error_report SEQ_DIR [SEQ_DIR ...] [--params FILE] [--threads 2] [--json FILE]
        [--components camera,height,gradient] [--no-crf]

Each sequence (native layout, with ground truth) is labelled with its configuration (the
defaults, or ``--params``) and cues (all three and the CRF, the autolabel; ``--components
camera --no-crf`` is the ablation's C row), and per frame:

* **Road the trajectory's carriageway does not reach.** The ground truth's connected components
  (8-connected) that touch the trajectory region (the image polygon of method steps 1-3) are
  the *reached* road; the rest is *unreached*: the other carriageway of a divided road past its
  median, a stretch cut off by an occluder.  No cue that grows road out from the trajectory
  labels it (the paper's failure case c).  Printed: IoU, the IoU with the unreached road left
  out of the count (neither its misses nor its hits), and the *ceiling*, the IoU of a label that
  were exactly the reached road (|reached| / |road|).
* **Errors beside the trajectory.** In each image row the trajectory crosses, a pixel's
  distance beside it is measured in the row's trajectory widths from the trajectory's span (0
  inside it): the ground truth's road, false road and missed road are counted inside the
  span, per band beside it (``BANDS``), and in the rows the trajectory does not cross.
  Whether road and false road lie at separate distances is what a road-width prior would
  need.

Counts are TP/FP/FN summed (``core.metrics``), IoU x 100.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

__all__ = ["BANDS", "trajectory_mask", "distance_beside", "reached_road", "band_counts", "frame_errors"]

# band edges in trajectory widths beside the trajectory's span (the last band is open)
BANDS = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)


def trajectory_mask(polygon_uv: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the trajectory polygon (pixel coordinates (n, 2) u, v) filled
    (``labeler.trajectory.fill_polygon``); None or fewer than 3 vertices: empty."""
    from roadtrace.labeler.trajectory import fill_polygon

    return fill_polygon(np.zeros((0, 2)) if polygon_uv is None else polygon_uv, shape)


def distance_beside(traj: np.ndarray) -> np.ndarray:
    """(H, W) float32: in every row ``traj`` (bool) crosses, the distance of each pixel from the
    row's trajectory span [leftmost, rightmost], in the span's widths (0 inside it); NaN in the
    rows it does not cross."""
    traj = np.asarray(traj, bool)
    h, w = traj.shape
    rows = traj.any(axis=1)
    left = traj.argmax(axis=1)
    right = w - 1 - traj[:, ::-1].argmax(axis=1)
    width = (right - left + 1).astype(np.float32)
    x = np.arange(w, dtype=np.float32)[None]
    d = np.maximum(left[:, None] - x, x - right[:, None]) / width[:, None]
    d = np.maximum(d, 0.0).astype(np.float32)
    d[~rows] = np.nan
    return d


def reached_road(gt: np.ndarray, traj: np.ndarray) -> np.ndarray:
    """(H, W) bool: the ground truth's 8-connected components that touch ``traj``."""
    gt = np.asarray(gt, bool)
    n, comp = cv2.connectedComponents(gt.astype(np.uint8), connectivity=8)
    touched = np.unique(comp[gt & np.asarray(traj, bool)])
    return np.isin(comp, touched[touched > 0])


def band_counts(dist: np.ndarray, sel: np.ndarray, bands=BANDS) -> list[int]:
    """Pixel counts of ``sel``: inside the trajectory's span (``dist`` 0), per band of ``dist``
    beside it ((b_0, b_1], then (b_i, b_i+1], the last open), then in the rows without a
    distance (NaN): len(bands) + 2 counts summing to sel.sum()."""
    sel = np.asarray(sel, bool)
    d = dist[sel]
    known = np.isfinite(d)
    inside = known & (d <= 0)
    beside = d[known & ~inside]
    idx = np.searchsorted(np.asarray(bands, float), beside, side="left") - 1
    out = np.bincount(np.clip(idx, 0, None), minlength=len(bands)).tolist()
    return [int(inside.sum())] + [int(v) for v in out] + [int((~known).sum())]


def frame_errors(mask: np.ndarray, gt: np.ndarray, traj: np.ndarray, bands=BANDS) -> dict:
    """One frame's counts: ``all`` [tp, fp, fn]; ``reached`` [tp, fp, fn] with the unreached road
    left out; ``road`` / ``reached_road`` pixel counts; ``road_bands`` / ``fp_bands`` / ``fn_bands`` (the
    ground truth's road, false road, missed road; see ``band_counts``)."""
    from roadtrace.core.metrics import confusion

    m, g = np.asarray(mask, bool), np.asarray(gt, bool)
    reach = reached_road(g, traj)
    c = confusion(m, g)
    keep = ~(g & ~reach)  # the unreached road counts neither way
    cr = confusion(m[keep], g[keep])
    dist = distance_beside(traj)
    return {"all": [c.tp, c.fp, c.fn], "reached": [cr.tp, cr.fp, cr.fn],
            "road": int(g.sum()), "reached_road": int(reach.sum()),
            "road_bands": band_counts(dist, g, bands), "fp_bands": band_counts(dist, m & ~g, bands),
            "fn_bands": band_counts(dist, ~m & g, bands)}


def _sum(frames: list[dict]) -> dict:
    out = {}
    for k in frames[0]:
        v = [f[k] for f in frames]
        out[k] = [int(x) for x in np.sum(v, axis=0)] if isinstance(v[0], list) else int(sum(v))
    return out


def _iou(c) -> float:
    from roadtrace.core.metrics import scores
    return 100.0 * scores(*c)["iou"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.error_report", description=__doc__.split("\n")[0])
    p.add_argument("sequences", nargs="+", help="native sequence folders with ground truth")
    p.add_argument("--params", default=None, help="a labeler parameter file (YAML), as roadtrace autolabel --params")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=None, help="write the per-frame counts here")
    p.add_argument("--components", default="camera,height,gradient",
                   help="the cues of the label (an ablation row: camera alone is the C row)")
    p.add_argument("--no-crf", action="store_true", help="threshold the fused label at 0.5 (the rows without CRF)")
    a = p.parse_args(argv)
    from roadtrace.core.components import parse_components
    from roadtrace.core.errors import RoadtraceError
    from roadtrace.labeler.config import ConfigError, read_params

    try:
        overrides = read_params(a.params) if a.params else None
    except (ConfigError, FileNotFoundError) as e:
        print(f"--params: {e}", file=sys.stderr)
        return 2
    try:
        components = parse_components(a.components, field="--components")
    except ConfigError as e:
        print(f"{e}", file=sys.stderr)
        return 2
    import torch

    from roadtrace.labeler.layouts import LayoutError, open_sequence
    from roadtrace.labeler.pipeline import Autolabeler

    torch.set_num_threads(a.threads)
    res = {}
    for d in a.sequences:
        try:
            seq = open_sequence(d, overrides=overrides)
        except (RoadtraceError, LayoutError, OSError) as e:
            print(f"{d}: {e}", file=sys.stderr)
            return 2
        al = Autolabeler(seq.config, components=components, crf=not a.no_crf)
        frames = []
        for i in range(len(seq)):
            fr = seq[i]
            if fr.gt_mask is None:
                print(f"{d}: frame {i} has no ground truth", file=sys.stderr)
                return 2
            lab = al.label(fr)
            frames.append(frame_errors(lab.mask, fr.gt_mask, trajectory_mask(lab.trajectory_polygon_uv,
                                                                            lab.mask.shape)))
        res[Path(d).name] = frames
        print(f"{Path(d).name}: {len(frames)} frames labelled", file=sys.stderr, flush=True)
    names = (["inside"] + [f"{BANDS[i]:g}-{BANDS[i + 1]:g}" for i in range(len(BANDS) - 1)]
             + [f">{BANDS[-1]:g}", "no traj"])
    print("error report: IoU x 100 (TP/FP/FN summed); reached: the unreached road left out; ceiling: "
          "|reached road| / |road|; the ground truth's road, false and missed road in thousands of "
          "pixels by distance beside the trajectory, in its widths per row")
    print(f"{'sequence':34s} {'IoU':>6s} {'reached':>7s} {'ceiling':>7s}  {'':6s}" + "".join(f"{n:>8s}" for n in names))
    for name, frames in res.items():
        s = _sum(frames)
        ceil = 100.0 * s["reached_road"] / s["road"] if s["road"] else 100.0  # no road: nothing to miss
        for k, lab in (("road_bands", "road"), ("fp_bands", "false"), ("fn_bands", "missed")):
            head = (f"{name:34s} {_iou(s['all']):6.1f} {_iou(s['reached']):7.1f} {ceil:7.1f}  " if k == "road_bands"
                    else " " * 58)
            print(head + f"{lab:6s}" + "".join(f"{v / 1000:8.1f}" for v in s[k]))
    if a.json:
        tmp = Path(a.json + ".part")
        tmp.write_text(json.dumps({"bands": list(BANDS), "frames": res}, indent=1))
        tmp.replace(a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
