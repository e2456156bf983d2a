"""Re-fuse cached cues under many fusion and CRF settings (issue 12).

    python -m bench.fusion_sweep OUT SEQ_DIR [SEQ_DIR ...] [--variants default,camera-confidence,...]
        [--group REGEX ...] [--threads 2]

The fusion (step 12) and the CRF (step 13) come after every cue: the lidar and camera pixel
labels do not depend on them.  So a sweep over their settings need not relabel:

1. Every frame of every sequence is labelled once with the sequence's configuration (the
   defaults, ``Autolabeler(seq.config)``), and its lidar and camera pixel labels are cached in
   ``OUT/cache/SEQ.npz`` (written to a ``.part`` file, then renamed; a later run reuses it
   while the configuration's cue fields and the package version are the same, else labels
   again).
2. For each variant (``VARIANTS``: LabelerConfig overrides of fusion and CRF fields only) the
   cached labels are fused (``labeler.fusion.fuse_lidar_camera``) and refined
   (``labeler.crf.binary_label``) exactly as ``Autolabeler`` does, and TP/FP/FN against the
   frame's ground truth are counted (``core.metrics.confusion``).
3. It prints C+H+G+CRF IoU (x 100, TP/FP/FN summed) per sequence and per ``--group`` (a regular
   expression on the sequence's folder name; default: all), and per group how many sequences
   lie below 89; ``OUT/fusion_sweep.json`` holds the per-frame counts.  ``--calibration`` also
   prints, per group, P(ground-truth road | l_lidar, l_cam) in 5 x 5 bins over the pixels
   where both cues are known: how far each cue can be trusted at each value.

A variant equal to a ``bench.generalization`` candidate prints that candidate's C+H+G+CRF
counts (``tests/test_bench_fusion_sweep.py`` checks it against a full labelling).

**Drives without ground truth** (a real drive: a KITTI raw drive folder, a KITTI-360 or
winter-layout sequence) are swept too.  No IoU can be counted there, so for them the sweep
prints what each variant does to the first variant's mask: its road pixels, the pixels it
removes from and adds to the first's (``drift``: per frame [road, removed, added]), and with
``--calibration`` the removed pixels by (l_lidar, l_cam) bin: which cue the variant overrules.
``--overlays DIR`` writes, per variant and frame, the image with the pixels it removes red and
those it adds green (what to look at before a fusion rule becomes a default).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from bench.generalization import CANDIDATES, iou as _iou
from roadtrace.core import atomic

SWEEPABLE_PREFIXES = ("fusion_", "crf")
BELOW = 0.89


def sweepable(name: str) -> bool:
    return name.startswith(SWEEPABLE_PREFIXES)


# LabelerConfig overrides; each may move only sweepable fields.  Every generalization candidate
# that moves only those is a variant of the same name (so their counts agree), then a grid.
VARIANTS = {
    **{n: over for n, over in CANDIDATES.items() if all(sweepable(k) for k in over)},
    "mean": dict(fusion_mode="mean", fusion_lidar_weight=1.0),
    # the paper's mean with the lidar weighing w against the camera's 1
    **{f"lidar-w{w:g}": dict(fusion_mode="mean", fusion_lidar_weight=w)
       for w in (0.25, 0.35, 0.7, 1.4, 2.0)},
    "confidence": dict(fusion_mode="confidence", fusion_lidar_weight=1.0),
    # the camera's sureness against a lidar weighing w (1: the built rule, "camera-confidence")
    **{f"camera-confidence-w{w:g}": dict(fusion_mode="camera-confidence", fusion_lidar_weight=w)
       for w in (0.5, 0.7, 1.4, 2.0)},
    "camera-confidence+crf-sxy40": dict(fusion_mode="camera-confidence", crf_bilateral_sxy=40.0),
    "camera-confidence+crf-sxy60": dict(fusion_mode="camera-confidence", crf_bilateral_sxy=60.0),
    # thresholded at 0.5 instead (the ablation's C+H+G row)
    "no-crf": dict(crf=False),
    "camera-confidence-no-crf": dict(fusion_mode="camera-confidence", crf=False),
}


class SweepError(ValueError):
    """A bad variant or sequence; the message names it."""


def variant_config(base, name: str):
    """``base`` with the variant's overrides; a variant that would move a cue is refused."""
    if name not in VARIANTS:
        raise SweepError(f"variants: unknown {name!r}; known: {', '.join(VARIANTS)}")
    over = VARIANTS[name]
    moved = sorted(k for k in over if not sweepable(k))
    if moved:
        raise SweepError(f"variants: {name!r} moves {', '.join(moved)}, which changes the cached cues")
    return base.replace(**over)


def cue_key(cfg) -> str:
    """What the cached cues depend on: every configuration field but the sweepable ones, and
    the package's version (a cache made under other defaults is not reused)."""
    import roadtrace

    cues = {k: v for k, v in asdict(cfg).items() if not sweepable(k)}
    return json.dumps({"roadtrace": roadtrace.__version__, "config": cues}, sort_keys=True, default=str)


def cache_sequence(seq_dir: Path, cache_dir: Path) -> Path:
    """Label every frame of ``seq_dir`` once and store its lidar and camera pixel labels."""
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.pipeline import Autolabeler

    out = cache_dir / f"{seq_dir.name}.npz"
    seq = open_sequence(str(seq_dir))
    key = cue_key(seq.config)
    if out.exists():
        with np.load(out) as z:
            if "key" in z and str(z["key"]) == key:
                return out
        print(f"{out}: made with another cue configuration; labelling again", file=sys.stderr)
    al = Autolabeler(seq.config)
    lidar, camera = [], []
    for i in range(len(seq)):
        f = seq[i]
        lab = al.label(f)
        shape = (f.height, f.width)
        lidar.append(np.full(shape, np.nan, np.float32) if lab.lidar is None else lab.lidar)
        camera.append(np.full(shape, np.nan, np.float32) if lab.camera is None else lab.camera)
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, lidar=np.stack(lidar), camera=np.stack(camera), key=np.array(key))
    tmp.rename(out)
    return out


def label_bins(ll: np.ndarray, lc: np.ndarray, bins: int) -> np.ndarray:
    """The (l_lidar bin * bins + l_cam bin) cell of every pixel; the caller keeps the known ones."""
    return (np.clip((np.nan_to_num(ll) * bins).astype(np.int64), 0, bins - 1) * bins
            + np.clip((np.nan_to_num(lc) * bins).astype(np.int64), 0, bins - 1))


ERROR_CUES = ("neither", "camera only", "lidar only", "both", "a cue unknown")


def error_cues(ll: np.ndarray, lc: np.ndarray, mask: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(2, 5) int64: the false road (``mask`` & ~``gt``, row 0) and the missed road (~``mask`` &
    ``gt``, row 1) by which cue called the pixel road (label >= 0.5), in ``ERROR_CUES`` order:
    neither, the camera only, the lidar only, both, or a cue unknown (NaN) there."""
    ll, lc = np.asarray(ll, float), np.asarray(lc, float)
    mask, gt = np.asarray(mask, bool), np.asarray(gt, bool)
    if not (ll.shape == lc.shape == mask.shape == gt.shape):
        raise SweepError(f"error_cues: shapes differ: lidar {ll.shape}, camera {lc.shape}, "
                         f"mask {mask.shape}, ground truth {gt.shape}")
    known = np.isfinite(ll) & np.isfinite(lc)
    with np.errstate(invalid="ignore"):
        cell = np.where(known, (ll >= 0.5) * 2 + (lc >= 0.5), 4).astype(np.int64)
    return np.stack([np.bincount(cell[mask & ~gt], minlength=5), np.bincount(cell[~mask & gt], minlength=5)])


def disagreement_ceiling(tp_fp_fn, errors: np.ndarray) -> list[int]:
    """[tp, fp, fn] of a fusion that were right wherever the two cues disagree (the camera only
    or the lidar only calls road) and kept the first variant's mask elsewhere: that variant's
    summed ``tp_fp_fn`` with its disagreeing false road removed and its disagreeing missed road
    made true.  A ceiling for any fusion rule (it reads the ground truth), not a rule."""
    tp, fp, fn = (int(v) for v in tp_fp_fn)
    e = np.asarray(errors, np.int64)
    fix_fp, fix_fn = int(e[0, 1] + e[0, 2]), int(e[1, 1] + e[1, 2])
    if fix_fp > fp or fix_fn > fn:
        raise SweepError(f"error_cues: {fix_fp} disagreeing false / {fix_fn} missed pixels, "
                         f"more than the counts' {fp} / {fn}")
    return [tp + fix_fn, fp - fix_fp, fn - fix_fn]


def drift_counts(first: np.ndarray, mask: np.ndarray) -> list[int]:
    """[road pixels of ``mask``, pixels of ``first``'s road it removes, pixels it adds]."""
    first, mask = first.astype(bool), mask.astype(bool)
    return [int(mask.sum()), int((first & ~mask).sum()), int((mask & ~first).sum())]


def diff_overlay(image: np.ndarray, first: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``image`` (RGB) with the road both masks share tinted cyan (``labeler.overlays.blend``),
    the pixels ``mask`` removes from ``first`` red and those it adds green."""
    from roadtrace.labeler.overlays import blend

    first, mask = first.astype(bool), mask.astype(bool)
    image = np.ascontiguousarray(image, np.uint8)
    out = np.where((first & mask)[..., None], blend(image, np.full_like(image, (0, 255, 255)), 0.4), image)
    out[first & ~mask] = (255, 0, 0)
    out[mask & ~first] = (0, 255, 0)
    return out


def sweep_sequence(seq_dir: Path, cached: Path, names: list[str], calibration: bool = False,
                   bins: int = 5, overlays: Path | None = None) -> dict:
    """Sweep one sequence's cached labels.  Returns ``counts`` (per variant the per-frame [tp,
    fp, fn]; None for a sequence without ground truth), ``drift`` (per variant the per-frame
    ``drift_counts`` against the first variant's mask) and, with ``calibration``,
    ``calibration``: (2, bins, bins) ground-truth road pixels and all pixels per (l_lidar bin,
    l_cam bin) where both labels are known (None without ground truth), ``error_cues`` (with
    ``calibration`` and ground truth: ``error_cues`` of the first variant, summed over the
    frames), and ``removed`` (None
    with ground truth): per variant, (bins, bins) counts of the known pixels it removes from the
    first's mask.  A
    sequence whose frames have ground truth on some frames only is refused."""
    from roadtrace.core.metrics import confusion
    from roadtrace.labeler.crf import binary_label
    from roadtrace.labeler.fusion import fuse_lidar_camera
    from roadtrace.labeler.layouts import open_sequence

    seq = open_sequence(str(seq_dir))
    cfgs = {n: variant_config(seq.config, n) for n in names}
    with np.load(cached) as z:  # each z[key] decompresses the whole array: read them once
        lidar, camera = z["lidar"], z["camera"]
    if len(lidar) != len(seq):
        raise SweepError(f"{cached}: {len(lidar)} cached frames, the sequence has {len(seq)}")
    # images and ground truth only: the scans were read (and labelled) once, by cache_sequence
    frames = [seq.image_and_gt(i) for i in range(len(seq))]
    has_gt = [g is not None for _, g in frames]
    if any(has_gt) and not all(has_gt):
        raise SweepError(f"{seq_dir}: frame {seq.frame_names[has_gt.index(False)]} has no ground truth, "
                         f"frame {seq.frame_names[has_gt.index(True)]} has")
    gt = all(has_gt)
    counts = {n: [] for n in names} if gt else None
    drift = {n: [] for n in names}
    calib = np.zeros(2 * bins * bins, np.int64) if calibration and gt else None
    errors = np.zeros((2, len(ERROR_CUES)), np.int64) if calibration and gt else None
    # without ground truth: which cue bins each variant's removed pixels come from
    removed = {n: np.zeros(bins * bins, np.int64) for n in names} if calibration and not gt else None
    for i, (image, gt_mask) in enumerate(frames):
        name = seq.frame_names[i]
        ll, lc = lidar[i], camera[i]
        if calibration:  # the bins only where they are counted
            known = np.isfinite(ll) & np.isfinite(lc)
            cell = label_bins(ll, lc, bins)
        first = None
        for n, cfg in cfgs.items():
            soft = fuse_lidar_camera(ll, lc, unknown=0.0, mode=cfg.fusion_mode,
                                     lidar_weight=cfg.fusion_lidar_weight)
            mask = binary_label(image, soft, cfg).astype(bool)
            if first is None and errors is not None:
                errors += error_cues(ll, lc, mask, gt_mask)
            first = mask if first is None else first
            drift[n].append(drift_counts(first, mask))
            if gt:
                c = confusion(mask, gt_mask)
                counts[n].append([c.tp, c.fp, c.fn])
            if removed is not None:
                removed[n] += np.bincount(cell[known & first & ~mask], minlength=bins * bins)
            if overlays is not None and n != names[0]:
                atomic.write_png(overlays / n / f"{seq_dir.name}_{name}.png", diff_overlay(image, first, mask))
        if calib is not None:
            calib += np.bincount(cell[known] + bins * bins * gt_mask[known].astype(np.int64),
                                 minlength=2 * bins * bins)
    if calib is not None:  # [road, all]: the second half counted road pixels only
        road = calib[bins * bins:]
        calib = np.stack([road, road + calib[:bins * bins]]).reshape(2, bins, bins)
    return {"counts": counts, "drift": drift, "calibration": calib, "error_cues": errors,
            "removed": None if removed is None else {n: v.reshape(bins, bins) for n, v in removed.items()}}


def bin_table(heading: str, cells: list[list[str]]) -> str:
    """``cells`` (bins x bins strings) as rows l_lidar by columns l_cam, under ``heading``."""
    bins = len(cells)
    edges = [f"{j / bins:.1f}-{(j + 1) / bins:.1f}" for j in range(bins)]
    lines = [heading, "lidar \\ camera".ljust(16) + "".join(f"{e:>9}" for e in edges)]
    lines += [f"{edges[j]:<16}" + "".join(f"{c:>9}" for c in cells[j]) for j in range(bins)]
    return "\n".join(lines)


def calibration_table(title: str, c: np.ndarray) -> str:
    """P(road | l_lidar bin, l_cam bin) as rows (lidar) by columns (camera), '-' where empty."""
    bins = c.shape[1]
    cells = [[f"{c[0, j, k] / c[1, j, k]:.2f}" if c[1, j, k] else "-" for k in range(bins)] for j in range(bins)]
    return bin_table(f"{title}: P(ground-truth road | l_lidar row, l_cam column), pixels where both are known",
                     cells)


def error_cue_table(title: str, errors: dict, counts: dict, first: str) -> str:
    """The first variant's false and missed road (thousand pixels) by which cue called it road,
    summed over the sequences of ``errors`` (name -> ``error_cues``), and the
    ``disagreement_ceiling`` of their ``counts`` (name -> per-frame [tp, fp, fn])."""
    e = sum(errors.values())
    w = max(len(c) for c in ERROR_CUES) + 2
    lines = [f"{title}: {first}'s false and missed road, thousand pixels, by the cue that called it road (>= 0.5)",
             " " * 14 + "".join(f"{c:>{w}}" for c in ERROR_CUES)]
    for label, row in zip(("false road", "missed road"), e):
        lines.append(f"{label:<14}" + "".join(f"{v / 1000:>{w}.1f}" for v in row))
    ceil = {k: disagreement_ceiling(np.sum(np.asarray(counts[k], np.int64).reshape(-1, 3), axis=0), v)
            for k, v in errors.items()}
    below = sum(_iou(c) < BELOW for c in ceil.values())
    lines.append(f"right wherever the cues disagree (a ceiling, it reads the ground truth): "
                 f"IoU {100 * _iou(np.sum(list(ceil.values()), axis=0)):.2f}, {below} of {len(ceil)} "
                 f"sequences below {100 * BELOW:.0f}")
    return "\n".join(lines)


def removed_table(title: str, c: np.ndarray) -> str:
    """Pixels a variant removes from the first variant's mask, rows l_lidar by columns l_cam."""
    return bin_table(f"{title}: pixels removed from the first variant's mask, by l_lidar row and l_cam column",
                     [[str(int(v)) for v in row] for row in c])


def drift_summary(drift: dict, names: list[str]) -> str:
    """Per sequence and variant: road pixels summed over its frames, and the pixels removed from
    and added to the first variant's mask (also as % of the first's road)."""
    lines = [f"{'sequence':<32}{'variant':<30}{'road px':>12}{'removed':>10}{'added':>10}{'moved %':>9}"]
    for seq, per in drift.items():
        base = sum(fr[0] for fr in per[names[0]])
        for n in names:
            road, gone, new = (sum(fr[j] for fr in per[n]) for j in range(3))
            pct = 100 * (gone + new) / base if base else float("nan")
            lines.append(f"{seq:<32}{n:<30}{road:>12}{gone:>10}{new:>10}{pct:>9.2f}")
    return "\n".join(lines)


def iou(frames) -> float:
    """The protocol's IoU (``bench.generalization.iou``) of per-frame counts summed."""
    return float(_iou(np.sum(np.asarray(frames, np.int64).reshape(-1, 3), axis=0)))


def summarize(counts: dict, names: list[str], groups: list[str]) -> str:
    """Per group (regex on the sequence name): IoU x 100 of the summed counts / sequences below 89."""
    seqs = list(counts)
    lines = [f"{'group':<28}{'n':>4}" + "".join(f"{n:>{max(13, len(n) + 1)}}" for n in names)]
    for g in groups:
        pat = re.compile(g)
        member = [s for s in seqs if pat.search(s)]
        if not member:
            raise SweepError(f"--group: {g!r} matches no sequence")
        cells = []
        for n in names:
            frames = [fr for s in member for fr in counts[s][n]]
            below = sum(iou(counts[s][n]) < BELOW for s in member)
            cells.append(f"{100 * iou(frames):.2f}/{below}".rjust(max(13, len(n) + 1)))
        lines.append(f"{g:<28}{len(member):>4}" + "".join(cells))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.fusion_sweep", description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("sequences", type=Path, nargs="+",
                   help="sequence folders: native ones with ground truth, or drives without it")
    p.add_argument("--variants", default="default,camera-confidence")
    p.add_argument("--group", action="append", default=None,
                   help="regex on the names of the sequences with ground truth (repeatable)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--calibration", action="store_true",
                   help="also print P(road | l_lidar, l_cam) per group (5 bins each) and the first "
                        "variant's false and missed road by the cue that called it road, and on drives "
                        "without ground truth the pixels each variant removes per bin")
    p.add_argument("--overlays", type=Path, default=None,
                   help="write OVERLAYS/VARIANT/SEQ_FRAME.png: removed pixels red, added green")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    names = [n for n in a.variants.split(",") if n]
    from roadtrace.labeler.config import LabelerConfig

    try:
        for n in names:
            variant_config(LabelerConfig(), n)
        names_dirs = [d.name for d in a.sequences]
        if len(set(names_dirs)) != len(names_dirs):
            raise SweepError("sequences: two folders share a name (the cache is keyed by it)")
        for d in a.sequences:
            if not d.is_dir():
                raise SweepError(f"sequences: {d} is not a folder")
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    counts, calib, drift, removed, errors = {}, {}, {}, {}, {}
    for d in a.sequences:
        try:
            cached = cache_sequence(d, a.out / "cache")
            res = sweep_sequence(d, cached, names, calibration=a.calibration, overlays=a.overlays)
        except SweepError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        drift[d.name] = res["drift"]
        if res["counts"] is not None:
            counts[d.name] = res["counts"]
            if a.calibration:
                calib[d.name] = res["calibration"]
                errors[d.name] = res["error_cues"]
        elif a.calibration:
            removed[d.name] = res["removed"]
        if not a.quiet:
            if res["counts"] is not None:
                cells = [f"{n} {100 * iou(counts[d.name][n]):.1f}" for n in names]
            else:
                cells = [f"{n} {sum(fr[0] for fr in res['drift'][n])} px" for n in names]
            print(f"[{time.perf_counter() - t0:7.0f} s] {d.name}: " + " ".join(cells), flush=True)
    groups = a.group or [".*"]
    text = ""
    try:
        if counts:
            text = ("fusion sweep: C+H+G+CRF IoU x 100 of TP/FP/FN summed / sequences below 89\n"
                    + summarize(counts, names, groups))
        elif a.group:
            raise SweepError("--group: no sequence has ground truth")
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.calibration and counts:
        for g in groups:
            pat = re.compile(g)
            text += "\n" + calibration_table(g, sum(v for k, v in calib.items() if pat.search(k)))
            text += "\n" + error_cue_table(g, {k: v for k, v in errors.items() if pat.search(k)},
                                            {k: counts[k][names[0]] for k in errors}, names[0])
    no_gt = [k for k in drift if k not in counts]
    if no_gt:
        text += ("\n" if text else "") + (
            f"without ground truth: each variant's final mask against that of {names[0]}, pixels summed over the frames\n"
            + drift_summary({k: drift[k] for k in no_gt}, names))
        if a.calibration:
            for n in names[1:]:
                text += "\n" + removed_table(f"{n}, sequences without ground truth",
                                             sum(removed[k][n] for k in no_gt))
    print(text)
    atomic.write_json(a.out / "fusion_sweep.json", {
        "variants": {n: VARIANTS[n] for n in names}, "groups": groups, "counts": counts, "drift": drift,
        "seconds": time.perf_counter() - t0, "calibration": {k: v.tolist() for k, v in calib.items()},
        "error_cues": {"columns": list(ERROR_CUES), "rows": ["false road", "missed road"],
                       "counts": {k: v.tolist() for k, v in errors.items()}},
        "removed": {k: {n: v.tolist() for n, v in r.items()} for k, r in removed.items()}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
