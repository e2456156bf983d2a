"""Generalization protocol (issue 12): tune on some scene families and seeds, report on others.

    python -m bench.generalization [--out DIR] [--data DIR] [--frames 4] [--width 612 --height 200]
        [--tune-seeds 1] [--report-seeds 2] [--families a,b,...] [--candidates default,paper-rule,...]

1. Synthesizes every (family, seed) sequence once (``roadtrace synth --family``), cached under
   ``--data`` by family, seed, size and frame count.
2. Runs the ablation (every Table-1 row, ``labeler.ablation.run_ablation``) of every candidate
   configuration (``CANDIDATES``: LabelerConfig overrides) on every sequence, and keeps the
   TP/FP/FN of each row.
3. Prints
   * **per family** (report seeds): every row's IoU of the TP/FP/FN summed over the family's
     frames, for the default configuration (and each candidate with ``--all-candidates``);
   * **leave one family out**: for each family F, the candidate with the best C+H+G+CRF IoU
     summed over the *other* families' *tuning* seeds is chosen, and its rows are reported on
     F's *report* seeds; the last line sums TP/FP/FN over all held-out families.
   * the pairings the camera has to win (C+H > H, C+G > G, C+H+G > H+G) per family.
A choice that wins on one family and loses on another shows up as a different pick per row of
the leave-one-family-out table; only a candidate picked everywhere is a default.
Everything (counts included) is written to ``OUT/generalization.json``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

DEFAULT_FAMILIES = ("countryside", "suburb", "flat-shoulder", "low-shoulder", "flush-yards",
                    "divided", "parked", "curves-crests", "bare-road", "side-streets", "vibration")
# LabelerConfig overrides per candidate (the first is the baseline: the current defaults).
# The defaults since this protocol's first run: height_downward_tolerance 0.15 (it was None)
# and camera_side_negatives_alone 3 (it was 0); "before" is what they were.  Since the
# 1224x400 runs also the appearance filter at margin -0.5 and side negatives at 3 widths with a
# lidar teacher ("filter-m05+side3"); "unfiltered" is the defaults before that.  Every other name
# reproduces the configuration of that name in the tables of docs/camera-tuning.md.
# camera_negative_margin stays off by default (None); candidates named before it pin it off
# (so they keep their figures if it ever becomes a default), the margin* candidates set it.
# NOFILTER pins the appearance filter and the side negatives with a lidar teacher off (as
# they were before the 1224x400 runs), so every candidate named before them keeps its figures
# whatever the defaults of those options.
# UNCHECKED pins the camera's trajectory check off (measured in issue 12's last runs and not a
# default, docs/camera-tuning.md "A second opinion"; "check" turns it on), so every candidate
# named before it keeps its figures whatever its default.
# It pins the gradient-only teacher's margin off too (camera_gradient_negative_margin, a
# default since; it moves only the C+G row): "gmargin*" set it.
UNCHECKED = dict(camera_trajectory_check=False, camera_gradient_negative_margin=None)
NOFILTER = dict(UNCHECKED, camera_positive_filter="none", camera_filter_margin=0.0,
                camera_side_negatives=0.0)
OFF = dict(NOFILTER, camera_negative_margin=None)
BEFORE = dict(OFF, height_downward_tolerance=None, camera_side_negatives_alone=0.0)
CANDIDATES = {
    "default": {},
    # the defaults without the gradient-only teacher's margin (the C+G row before it)
    "gmargin-off": dict(camera_gradient_negative_margin=None),
    "check": dict(camera_trajectory_check=True),
    # the check only where the trajectory-taught model calls the patch non-road (l_traj < 0.5)
    "check-below0.5": dict(camera_trajectory_check=True, camera_trajectory_check_below=0.5),
    "check-below0.3": dict(camera_trajectory_check=True, camera_trajectory_check_below=0.3),
    # the lidar-negative margin of "margin0.1-in2" on today's defaults (its C+G row is what the
    # margin gives a camera taught by the gradient cue alone)
    "margin-now": dict(camera_negative_margin=0.1, camera_negative_margin_within=2.0),
    # the same margin only for a camera taught by the gradient cue alone (the C+G row)
    "gmargin0.1": dict(camera_gradient_negative_margin=0.1),
    "gmargin0": dict(camera_gradient_negative_margin=0.0),
    "gmargin-0.25": dict(camera_gradient_negative_margin=-0.25),
    "gmargin-0.5": dict(camera_gradient_negative_margin=-0.5),
    "gmargin-1": dict(camera_gradient_negative_margin=-1.0),
    # the second road segment past a median (labeler.segments, off by default) with today's camera
    "segment": dict(second_segment=True),
    # the defaults before the 1224x400 runs (no appearance filter, no side negatives with a
    # lidar teacher): what "default" was in every table before docs/camera-tuning.md "At 1224x400"
    "unfiltered": dict(NOFILTER),
    "before": dict(BEFORE),
    "paper-rule": dict(BEFORE, camera_reference_rule="paper"),
    "filter": dict(BEFORE, camera_positive_filter="appearance"),
    "filter-both": dict(BEFORE, camera_positive_filter="both"),
    "side2": dict(BEFORE, camera_side_negatives=2.0),
    "filter+side2": dict(BEFORE, camera_positive_filter="appearance", camera_side_negatives=2.0),
    "down0.15": dict(BEFORE, height_downward_tolerance=0.15),
    "filter+down0.15": dict(BEFORE, camera_positive_filter="appearance", height_downward_tolerance=0.15),
    "filter+side2+down0.15": dict(BEFORE, camera_positive_filter="appearance", camera_side_negatives=2.0,
                                  height_downward_tolerance=0.15),
    "both+side2+down0.15": dict(BEFORE, camera_positive_filter="both", camera_side_negatives=2.0,
                                height_downward_tolerance=0.15),
    "alone0": dict(OFF, camera_side_negatives_alone=0.0),
    "alone2": dict(OFF, camera_side_negatives_alone=2.0),
    "filter-m05": dict(OFF, camera_positive_filter="appearance", camera_filter_margin=-0.5),
    "filter-m05+side2": dict(OFF, camera_positive_filter="appearance", camera_filter_margin=-0.5,
                             camera_side_negatives=2.0),
    "down0.3": dict(OFF, height_downward_tolerance=0.3),
    # lidar negatives the camera does not learn (docs/camera-tuning.md "C+G below G")
    "margin-off": dict(OFF),
    "corridor1": dict(OFF, camera_negative_corridor=1.0),
    "corridor2": dict(OFF, camera_negative_corridor=2.0),
    "margin0.1-in2": dict(NOFILTER, camera_negative_margin=0.1, camera_negative_margin_within=2.0),
    "margin0.1-in1": dict(NOFILTER, camera_negative_margin=0.1, camera_negative_margin_within=1.0),
    "margin0": dict(NOFILTER, camera_negative_margin=0.0, camera_negative_margin_within=0.0),
    "margin0.25": dict(NOFILTER, camera_negative_margin=0.25, camera_negative_margin_within=0.0),
    "margin0-in2": dict(NOFILTER, camera_negative_margin=0.0, camera_negative_margin_within=2.0),
    "filter-m05+side2+margin": dict(UNCHECKED, camera_positive_filter="appearance",
                                    camera_filter_margin=-0.5, camera_side_negatives=2.0,
                                    camera_negative_margin=0.1, camera_negative_margin_within=2.0),
    # side negatives 3 widths beside (2 put the far side of a wide road among the negatives on
    # coarse grids: the 408x136 suburb test sequence)
    "filter-m05+side3": dict(OFF, camera_positive_filter="appearance", camera_filter_margin=-0.5,
                             camera_side_negatives=3.0),
    # positives where the height cue alone calls road and the patch looks like the trajectory
    # (docs/camera-tuning.md "At 1224x400 (issue 12)")
    "height0": dict(OFF, camera_height_positives=0.0),
    "height-m05": dict(OFF, camera_height_positives=-0.5),
    "filter-m05+side2+height0": dict(OFF, camera_positive_filter="appearance", camera_filter_margin=-0.5,
                                     camera_side_negatives=2.0, camera_height_positives=0.0),
    "filter-m05+side3+height0": dict(OFF, camera_positive_filter="appearance", camera_filter_margin=-0.5,
                                     camera_side_negatives=3.0, camera_height_positives=0.0),
    # the dense CRF's bilateral kernel wider in space or colour than the released
    # implementation's (sxy 25, srgb 3; docs/camera-tuning.md "The CRF's bilateral kernel")
    "crf-sxy40": dict(crf_bilateral_sxy=40.0),
    "crf-sxy60": dict(crf_bilateral_sxy=60.0),
    "crf-sxy80": dict(crf_bilateral_sxy=80.0),
    "crf-srgb13": dict(crf_bilateral_srgb=13.0),
    # the lidar label's weight in the fusion against the camera's 1 (docs/camera-tuning.md "The
    # lidar's weight in the fusion")
    "lidar-w0.75": dict(fusion_lidar_weight=0.75),
    "lidar-w0.5": dict(fusion_lidar_weight=0.5),
    # the camera weighs 2 |2 l_cam - 1| + 0.1 against the lidar's 1 (docs/camera-tuning.md
    # "Where the camera is sure")
    "camera-confidence": dict(fusion_mode="camera-confidence"),
    # side negatives only where the lidar label (with the gradient cue) is below 0.5 / 0.8 (a
    # lidar sure of road far beside the trajectory, a wide street's parking lane, is not
    # overruled by the prior; 0.8 is params/kitti_raw.yaml's; docs/camera-tuning.md "Side
    # negatives where the lidar says road")
    "side-spare0.5": dict(camera_side_negatives_lidar_below=0.5),
    "side-spare0.8": dict(camera_side_negatives_lidar_below=0.8),
    # the backbone's input shade-normalised over a Gaussian of 0.05 / 0.1 image widths
    # (docs/camera-tuning.md "Shade-normalised camera input")
    "shade0.05": dict(features_shade_sigma=0.05),
    "shade0.1": dict(features_shade_sigma=0.1),
    # ring centres may climb 0.3 m from the previous one instead of the method's 1 m (method
    # step 3; README "Poses as parameters": a 1 m GNSS error put a centre up a snowbank)
    "hfilter0.3": dict(height_filter_threshold=0.3),
    # the backbone at the image's own size, as before features_min_height (docs/camera-tuning.md
    # "The patch grid of small images"): the same as default at 1224x400
    "own-size": dict(features_min_height=0),
    # the lidar-negative margin at any distance beside the trajectory (camera_negative_margin_within
    # 0), on today's defaults: lidar negatives that look like the trajectory dropped everywhere
    # (docs/camera-tuning.md "The far carriageway and the real drive").  Setting the margin also
    # replaces the gradient-only teacher's (-1 within 2), so these candidates' C+G rows are not
    # the default's; C+H+G+CRF is what they were measured on.
    "margin-all": dict(camera_negative_margin=0.1, camera_negative_margin_within=0.0),
    "margin-all+cc": dict(camera_negative_margin=0.1, camera_negative_margin_within=0.0,
                          fusion_mode="camera-confidence"),
    "margin0.3-all": dict(camera_negative_margin=0.3, camera_negative_margin_within=0.0),
    "margin0.5-all": dict(camera_negative_margin=0.5, camera_negative_margin_within=0.0),
    "margin-in4": dict(camera_negative_margin=0.1, camera_negative_margin_within=4.0),
    # The deeper EfficientNet-Lite backbones (weights: Lite1 in [label], Lite2 in [backbones]), the camera's
    # settings as tuned on Lite0 (docs/camera-tuning.md "A deeper backbone").
    "lite1": dict(features="efficientnet-lite1"),
    "lite2": dict(features="efficientnet-lite2"),
    # The road keeps its width (labeler.widening; docs/camera-tuning.md "The road keeps its width").
    "width": dict(width_continuity=True),
}
PAIRINGS = (("C+H", "H"), ("C+G", "G"), ("C+H+G", "H+G"), ("C+H+G+CRF", "H+G+CRF"))


def iou(c) -> float:
    tp, fp, fn = c
    return tp / (tp + fp + fn) if tp + fp + fn else float("nan")


def add(acc: dict, rows: dict) -> None:
    """Sum run_ablation's per-row counts into ``acc``, keyed by the paper's row names (C+H+G+CRF)."""
    for key, v in rows.items():
        a = acc.setdefault(v.get("label", key), [0, 0, 0])
        a[0] += v["tp"]; a[1] += v["fp"]; a[2] += v["fn"]


def sequence_dir(data: Path, family: str, seed: int, frames: int, width: int, height: int) -> Path:
    return data / f"{family}-s{seed}-{width}x{height}-f{frames}"


def synthesize(d: Path, family: str, seed: int, frames: int, width: int, height: int,
               lidar=None, camera=None, gnss=None, calibration_error=(0.0, 0.0, 0.0)) -> Path:
    """Write (once) ``family``/``seed`` into ``d``; ``lidar``/``camera``/``gnss`` (LidarModel,
    CameraModel, GnssModel; default the synthesizer's: VLP-32C, the 1224x400 camera scaled to
    the size, RTK-grade poses); ``calibration_error``: degrees the recorded lidar-camera
    calibration is off (Synthesizer's)."""
    if (d / "sequence.json").exists():
        return d
    from roadtrace.datasets.synthetic import Synthesizer
    from roadtrace.datasets.synthetic.world import family_config

    tmp = d.with_name(d.name + ".part")
    syn = Synthesizer(frames=frames, seed=seed, width=width, height=height, config=family_config(family),
                      lidar=lidar, camera=camera, gnss=gnss, calibration_error=calibration_error)
    syn.write(tmp, name=f"{family}-{seed}")
    tmp.rename(d)
    return d


def table(title: str, cols: list[str], rows: list[str], cell) -> str:
    w = max(12, max(len(c) for c in cols) + 1)
    out = [title, f"{'configuration':<21}" + "".join(f"{c:>{w}}" for c in cols)]
    for r in rows:
        out.append(f"{r:<21}" + "".join(f"{cell(r, c):>{w}}" for c in cols))
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.generalization", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="/tmp/roadtrace-generalization")
    p.add_argument("--data", default=None, help="sequence cache (default OUT/data)")
    p.add_argument("--frames", type=int, default=4, help="frames per sequence (default 4)")
    p.add_argument("--width", type=int, default=612)
    p.add_argument("--height", type=int, default=200)
    p.add_argument("--tune-seeds", default="1")
    p.add_argument("--report-seeds", default="2")
    p.add_argument("--families", default=",".join(DEFAULT_FAMILIES))
    p.add_argument("--candidates", default=",".join(CANDIDATES),
                   help=f"comma-separated names of CANDIDATES ({', '.join(CANDIDATES)})")
    p.add_argument("--all-candidates", action="store_true", help="a per-family table for every candidate")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    import torch

    from roadtrace.labeler.ablation import ROWS, run_ablation
    from roadtrace.labeler.camera.label import CameraLabeler, backbone_key
    from roadtrace.labeler.layouts import open_sequence

    torch.set_num_threads(a.threads)
    out = Path(a.out)
    data = Path(a.data) if a.data else out / "data"
    data.mkdir(parents=True, exist_ok=True)
    fams = [f for f in a.families.split(",") if f]
    cands = [c for c in a.candidates.split(",") if c]
    bad = [c for c in cands if c not in CANDIDATES]
    if bad:
        print(f"--candidates: unknown {bad[0]!r} (known: {', '.join(CANDIDATES)})", file=sys.stderr)
        return 2
    tune = [int(s) for s in a.tune_seeds.split(",") if s]
    report = [int(s) for s in a.report_seeds.split(",") if s]
    if set(tune) & set(report):
        print("--tune-seeds and --report-seeds must not overlap", file=sys.stderr)
        return 2
    t0 = time.time()
    counts: dict = {}  # cand -> family -> "tune"/"report" -> row -> [tp, fp, fn]
    backbones: dict = {}  # one per backbone configuration: a candidate may change the backbone's input
    for fam in fams:
        for split, seeds in (("tune", tune), ("report", report)):
            for seed in seeds:
                d = synthesize(sequence_dir(data, fam, seed, a.frames, a.width, a.height), fam, seed,
                               a.frames, a.width, a.height)
                seq = open_sequence(d)
                for cand in cands:
                    cfg = seq.config.replace(**CANDIDATES[cand])
                    key = backbone_key(cfg)
                    if key not in backbones:
                        backbones[key] = CameraLabeler(None, cfg).backbone
                    res = run_ablation(seq, cfg, backbone=backbones[key], progress=False)
                    add(counts.setdefault(cand, {}).setdefault(fam, {}).setdefault(split, {}), res["rows"])
                print(f"[{time.time() - t0:6.0f} s] {fam} seed {seed} ({split}) done", file=sys.stderr, flush=True)
    rows = [r.label for r in ROWS]
    lines = [f"generalization: families {', '.join(fams)}; tune seeds {tune}, report seeds {report}; "
             f"{a.frames} frames each at {a.width}x{a.height}; IoU x 100 of TP/FP/FN summed per family"]
    for cand in (cands if a.all_candidates else cands[:1]):
        c = counts[cand]
        lines.append("")
        lines.append(table(f"Per family, report seeds, candidate {cand!r}", fams + ["all"], rows,
                           lambda r, f: f"{100 * iou(_sum(c, fams if f == 'all' else [f], 'report', r)):.1f}"))
    picks, held = leave_one_family_out(counts, fams, cands, rows)
    total = {r: [sum(held[f][r][i] for f in fams) for i in range(3)] for r in rows}
    lines.append("")
    lines.append(table("Leave one family out: the candidate best on the other families' tuning seeds, "
                       "reported on the held-out family's report seeds", fams + ["all"], ["picked"] + rows,
                       lambda r, f: ((picks[f] if f != "all" else "")[:11] if r == "picked" else
                                     f"{100 * iou(total[r] if f == 'all' else held[f][r]):.1f}")))
    lines.append("")
    lines.append("Camera pairings on the held-out families (camera row minus its lidar row, IoU points):")
    for cam, lid in PAIRINGS:
        d = [100 * (iou(held[f][cam]) - iou(held[f][lid])) for f in fams]
        lines.append(f"  {cam:>10} - {lid:<8}" + "".join(f"{x:+7.1f}" for x in d)
                     + f"   all {100 * (iou(total[cam]) - iou(total[lid])):+.1f}   "
                     + ("camera adds everywhere" if min(d) > 0 else f"loses on {sum(x <= 0 for x in d)} families"))
    text = "\n".join(lines)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    from roadtrace.core import atomic

    atomic.write_json(out / "generalization.json", {
        "families": fams, "tune_seeds": tune, "report_seeds": report, "frames": a.frames,
        "size": [a.width, a.height], "candidates": {c: CANDIDATES[c] for c in cands},
        "counts": counts, "leave_one_out_picks": picks, "seconds": time.time() - t0})
    atomic.write_text(out / "generalization.txt", text + "\n")
    return 0


def leave_one_family_out(counts: dict, fams: list[str], cands: list[str], rows: list[str],
                         criterion: str = "C+H+G+CRF") -> tuple[dict, dict]:
    """For each family F: the candidate with the best ``criterion`` IoU (TP/FP/FN summed over
    the other families' tuning seeds; ties: the earlier candidate) and its report-seed counts
    on F.  Returns ({F: candidate}, {F: {row: [tp, fp, fn]}})."""
    picks, held = {}, {}
    for fam in fams:
        others = [f for f in fams if f != fam]
        score = {cand: iou(_sum(counts[cand], others, "tune", criterion)) for cand in cands}
        best = max(cands, key=lambda k: (score[k], -cands.index(k)))
        picks[fam] = best
        held[fam] = {r: counts[best][fam]["report"][r] for r in rows}
    return picks, held


def _sum(c: dict, fams: list[str], split: str, row: str) -> list[int]:
    acc = [0, 0, 0]
    for f in fams:
        v = c[f][split][row]
        for i in range(3):
            acc[i] += v[i]
    return acc


if __name__ == "__main__":
    raise SystemExit(main())
