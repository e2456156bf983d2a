"""The real drive (KITTI raw 2011_09_26_drive_0001): milliseconds per frame per stage, one thread.

    python -m bench.bench_kitti_raw [--src DATE_DIR] [--drive NAME] [--repeat 3] [--json FILE]

Default source: the 20-frame drive in a ``shared/`` folder beside the checkout, if there is one (shared/data/kitti-raw-2011_09_26_drive_0001/2011_09_26,
20 frames, HDL-64E ~121k points per scan, 397x120 images); without it, the two frames in
tests/data.  Per frame: reading it from disk (scan, rings, image, poses), the lidar stages
(method steps 1-10, median of ``--repeat`` runs per frame), and the whole label
(Autolabeler: trajectory, backbone, lidar, camera, fusion, CRF; frames in order so the camera
prototype is carried), and the same at the image's own size (``features_min_height: 0``, the
behaviour before the backbone saw small images at 384 rows), and with the default backbone
(EfficientNet-Lite0; the KITTI params' is Lite1), and with the road-width rule
(``width_continuity``, over one sweep and with ``width_history``), whose cost on steps
7-10 is also timed alone, as is that of ``lidar_obstacle_height``.  The baseline, in the same
process: the same lidar stages on bench_lidar's synthetic VLP-32C frame (0.2 deg, 1224x400),
so the ratio says what the HDL-64E's twice-as-dense scan costs whatever the machine's load.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared" / "data" / "kitti-raw-2011_09_26_drive_0001" / "2011_09_26"
TESTS = REPO / "tests" / "data" / "kitti-raw-2011_09_26_drive_0001" / "2011_09_26"
DRIVE = "2011_09_26_drive_0001_sync"


def lidar_stages(frame, cfg, repeat: int) -> tuple[dict, float]:
    """Median ms per lidar stage and of their total over ``repeat`` runs."""
    from roadtrace.labeler.lidar import lidar_labels
    from roadtrace.labeler.trajectory import fit_trajectory

    stages: dict[str, list[float]] = {}
    totals = []
    for _ in range(repeat):
        t: dict = {}
        t0 = time.perf_counter()
        traj = fit_trajectory(frame, cfg, timings=t)
        lidar_labels(frame, traj, cfg, timings=t)
        totals.append(1e3 * (time.perf_counter() - t0))
        for k, v in t.items():
            stages.setdefault(k, []).append(1e3 * v)
    return {k: statistics.median(v) for k, v in stages.items()}, statistics.median(totals)


def width_rule_cost(frames, cfg, repeat: int) -> dict:
    """Method steps 7-10 alone (trajectories fitted once), median ms over frames x
    ``repeat`` interleaved runs: without the road-width rule, with it as the pipeline runs it
    (point labels capped, then one rasterisation) and with it called on its own
    (``apply_width_continuity`` on a finished LidarLabels: the pixel label made twice)."""
    from roadtrace.labeler.lidar import lidar_labels, with_pixel_label
    from roadtrace.labeler.widening import apply_width_continuity

    cfg = cfg.replace(width_continuity=True)
    runs = {
        "without": lambda f, t: lidar_labels(f, t, cfg),
        "once": lambda f, t: with_pixel_label(apply_width_continuity(
            f, t, lidar_labels(f, t, cfg, pixel=False), cfg, pixel=False), f, t),
        "twice": lambda f, t: apply_width_continuity(f, t, lidar_labels(f, t, cfg), cfg),
    }
    return interleaved(frames, cfg, runs, repeat)


def obstacle_cost(frames, cfg, repeat: int) -> dict:
    """Method steps 7-10 alone, median ms over frames x ``repeat`` interleaved runs: without
    and with ``lidar_obstacle_height`` 0.3 (upright obstacles' rings join the ring ladder and
    the label is rasterised again on the frames that have them), and with it plus the
    trajectory pixels the obstacles hide from the camera (``occluded_trajectory``); how many
    frames had any of either."""
    from roadtrace.labeler.lidar import lidar_labels, occluded_trajectory

    on = cfg.replace(lidar_obstacle_height=0.3)
    runs = {"without": lambda f, t: lidar_labels(f, t, cfg), "with": lambda f, t: lidar_labels(f, t, on),
            "with_hidden": lambda f, t: (lidar_labels(f, t, on), occluded_trajectory(f, t, on))}
    out = interleaved(frames, cfg, runs, repeat)
    from roadtrace.labeler.trajectory import fit_trajectory

    changed = hidden = 0
    for f in frames:
        t = fit_trajectory(f, cfg)
        a, b = lidar_labels(f, t, cfg).pixel, lidar_labels(f, t, on).pixel
        changed += not np.array_equal(a, b, equal_nan=True)
        hidden += bool(occluded_trajectory(f, t, on).any())
    out["frames_changed"] = changed
    out["frames_hidden"] = hidden
    return out


def interleaved(frames, cfg, runs: dict, repeat: int) -> dict:
    """Median ms of each of ``runs`` (name -> fn(frame, trajectory)) over frames x ``repeat``,
    the runs interleaved so that the machine's load falls on all alike."""
    from roadtrace.labeler.trajectory import fit_trajectory

    ms: dict[str, list[float]] = {k: [] for k in runs}
    for f in frames:
        t = fit_trajectory(f, cfg)
        for _ in range(repeat):
            for k, fn in runs.items():
                t0 = time.perf_counter()
                fn(f, t)
                ms[k].append(1e3 * (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in ms.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", help="KITTI raw date folder (default: the shared drive, else tests/data)")
    ap.add_argument("--drive", default=DRIVE)
    ap.add_argument("--repeat", type=int, default=3, help="lidar-stage runs per frame (median)")
    ap.add_argument("--json", dest="json_file")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from roadtrace.labeler.config import LabelerConfig
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.pipeline import Autolabeler

    from bench.bench_lidar import synthetic_frame

    src = Path(args.src) if args.src else (SHARED if SHARED.is_dir() else TESTS)
    seq = open_sequence(src, args.drive)
    cfg = seq.config

    read_ms, lidar_ms, stage_ms = [], [], {}
    frames = []
    for i in range(len(seq)):
        t0 = time.perf_counter()
        f = seq[i]
        read_ms.append(1e3 * (time.perf_counter() - t0))
        frames.append(f)
        st, tot = lidar_stages(f, cfg, args.repeat)
        lidar_ms.append(tot)
        for k, v in st.items():
            stage_ms.setdefault(k, []).append(v)
    base = synthetic_frame(0.2)
    base_stages, base_ms = lidar_stages(base, LabelerConfig(), max(3, args.repeat))

    def whole_label(config) -> tuple[list, dict]:
        lab = Autolabeler(config)
        lab.label(frames[0])  # warm-up: backbone weights, first-call costs
        lab.reset()
        whole, stages = [], {}
        for f in frames:
            t0 = time.perf_counter()
            out = lab.label(f)
            whole.append(1e3 * (time.perf_counter() - t0))
            for k, v in out.timings.items():
                stages.setdefault(k, []).append(1e3 * v)
        return whole, stages

    whole_ms, label_stage = whole_label(cfg)
    # the baseline of features_min_height, same process: the backbone at the image's own size
    own_ms, own_stage = whole_label(cfg.replace(features_min_height=0))
    # the KITTI params' backbone (Lite1) against the default's (Lite0), same process
    lite0_ms, lite0_stage = whole_label(cfg.replace(features="efficientnet-lite0"))
    # the road-width rule (labeler.widening, off by default) against the params', same process
    width_ms, width_stage = whole_label(cfg.replace(width_continuity=True))
    # and over the drive: the edges of the frames within 65 m before (labeler.widening)
    hist_ms, hist_stage = whole_label(cfg.replace(width_continuity=True, width_history=65.0))
    # the camera's memory (off by default): three frames' samples more in the ridge fit
    memory_ms, memory_stage = whole_label(cfg.replace(camera_memory=3, camera_memory_weight=0.5))
    # and its gate: the earlier lidar-given positives most of whose 5 nearest samples of this frame are road
    gate_ms, gate_stage = whole_label(cfg.replace(camera_memory=3, camera_memory_weight=0.5,
                                                  camera_memory_gate=5))
    rule_ms = width_rule_cost(frames, cfg, max(5, args.repeat))
    obstacle_ms = obstacle_cost(frames, cfg, max(5, args.repeat))

    med = statistics.median

    def without_backbone(whole, stages) -> float:
        """Median over frames of each frame's whole label less its own backbone time (the
        difference of two medians mixes frames: the backbone's spread swamps the rest)."""
        return med([w - b for w, b in zip(whole, stages["backbone"])])

    res = {
        "bench": "kitti_raw", "source": str(src), "drive": args.drive, "frames": len(frames),
        "threads": 1, "points_per_scan": med([len(f.scan) for f in frames]),
        "image": [frames[0].height, frames[0].width],
        "read_ms": med(read_ms),
        "lidar_stages_ms": {k: med(v) for k, v in stage_ms.items()},
        "lidar_total_ms": med(lidar_ms),
        "baseline_synthetic_vlp32c_lidar_ms": base_ms,
        "lidar_over_baseline": med(lidar_ms) / base_ms,
        "label_stages_ms": {k: med(v) for k, v in label_stage.items()},
        "whole_label_ms": med(whole_ms),
        "own_size_label_stages_ms": {k: med(v) for k, v in own_stage.items()},
        "own_size_whole_label_ms": med(own_ms),
        "features": cfg.features,
        "lite0_label_stages_ms": {k: med(v) for k, v in lite0_stage.items()},
        "lite0_whole_label_ms": med(lite0_ms),
        "width_label_stages_ms": {k: med(v) for k, v in width_stage.items()},
        "width_whole_label_ms": med(width_ms),
        "width_rule_steps_7_10_ms": rule_ms,
        "obstacle_steps_7_10_ms": obstacle_ms,
        "width_history_label_stages_ms": {k: med(v) for k, v in hist_stage.items()},
        "width_history_whole_label_without_backbone_ms": without_backbone(hist_ms, hist_stage),
        "whole_label_without_backbone_ms": without_backbone(whole_ms, label_stage),
        "width_whole_label_without_backbone_ms": without_backbone(width_ms, width_stage),
        "memory_label_stages_ms": {k: med(v) for k, v in memory_stage.items()},
        "memory_whole_label_without_backbone_ms": without_backbone(memory_ms, memory_stage),
        "memory_gate_label_stages_ms": {k: med(v) for k, v in gate_stage.items()},
        "memory_gate_whole_label_without_backbone_ms": without_backbone(gate_ms, gate_stage),
    }
    print(f"KITTI raw {args.drive}: {len(frames)} frames from {src}, one thread, medians per frame")
    print(f"  scan {res['points_per_scan']:.0f} points, image {res['image'][1]}x{res['image'][0]}")
    print(f"  read frame (scan + rings + image + poses) {res['read_ms']:8.1f} ms")
    for k, v in res["lidar_stages_ms"].items():
        print(f"  lidar {k:<22s} {v:8.1f} ms")
    print(f"  lidar steps 1-10 total          {res['lidar_total_ms']:8.1f} ms  "
          f"= {res['lidar_over_baseline']:.2f} x the synthetic VLP-32C frame ({base_ms:.1f} ms, same process)")
    for k, v in res["label_stages_ms"].items():
        print(f"  label {k:<22s} {v:8.1f} ms")
    print(f"  whole label                     {res['whole_label_ms']:8.1f} ms")
    own = res["own_size_label_stages_ms"]
    print(f"  at the image's own size (features_min_height 0, same process): whole label "
          f"{res['own_size_whole_label_ms']:.1f} ms, backbone {own['backbone']:.1f} ms, camera {own['camera']:.1f} ms; "
          f"the default's backbone {res['label_stages_ms']['backbone'] / own['backbone']:.1f} x, "
          f"its label without the backbone {(res['whole_label_ms'] - res['label_stages_ms']['backbone']) / (res['own_size_whole_label_ms'] - own['backbone']):.2f} x")
    l0 = res["lite0_label_stages_ms"]
    print(f"  with efficientnet-lite0 (the default; the KITTI params' is {cfg.features}, same process): whole label "
          f"{res['lite0_whole_label_ms']:.1f} ms, backbone {l0['backbone']:.1f} ms; {cfg.features}'s backbone "
          f"{res['label_stages_ms']['backbone'] / l0['backbone']:.2f} x, its whole label "
          f"{res['whole_label_ms'] / res['lite0_whole_label_ms']:.2f} x")
    w = res["width_label_stages_ms"]
    ls = res["label_stages_ms"]
    print(f"  with width_continuity (same process): lidar stage {w['lidar']:.1f} ms against {ls['lidar']:.1f} ms "
          f"({w['lidar'] / ls['lidar']:.2f} x), whole label without the backbone "
          f"{res['width_whole_label_without_backbone_ms']:.1f} ms against {res['whole_label_without_backbone_ms']:.1f} ms "
          f"({res['width_whole_label_without_backbone_ms'] / res['whole_label_without_backbone_ms']:.2f} x; per frame, medians)")
    h = res["width_history_label_stages_ms"]
    print(f"  with width_history 65 m as well (same process): lidar stage {h['lidar']:.1f} ms "
          f"({h['lidar'] / w['lidar']:.2f} x the rule over one sweep), whole label without the backbone "
          f"{res['width_history_whole_label_without_backbone_ms']:.1f} ms")
    r = rule_ms
    print(f"  width_continuity on steps 7-10 alone (same process, interleaved): {r['without']:.1f} ms without, "
          f"{r['once']:.1f} ms with it ({r['once'] / r['without']:.2f} x; one rasterisation, as the pipeline runs it), "
          f"{r['twice']:.1f} ms called on a finished label ({r['twice'] / r['without']:.2f} x: the pixel label made twice)")
    m = res["memory_label_stages_ms"]
    print(f"  with camera_memory 3, weight 0.5 (same process): camera stage {m['camera']:.1f} ms against {ls['camera']:.1f} ms "
          f"({m['camera'] / ls['camera']:.2f} x), whole label without the backbone "
          f"{res['memory_whole_label_without_backbone_ms']:.1f} ms against {res['whole_label_without_backbone_ms']:.1f} ms "
          f"({res['memory_whole_label_without_backbone_ms'] / res['whole_label_without_backbone_ms']:.2f} x)")
    g = res["memory_gate_label_stages_ms"]
    print(f"  with camera_memory_gate 5 as well (same process): camera stage {g['camera']:.1f} ms "
          f"({g['camera'] / m['camera']:.2f} x the memory's, {g['camera'] / ls['camera']:.2f} x without memory), "
          f"whole label without the backbone {res['memory_gate_whole_label_without_backbone_ms']:.1f} ms "
          f"({res['memory_gate_whole_label_without_backbone_ms'] / res['whole_label_without_backbone_ms']:.2f} x)")
    o = obstacle_ms
    print(f"  lidar_obstacle_height 0.3 on steps 7-10 alone (same process, interleaved): {o['without']:.1f} ms "
          f"without, {o['with']:.1f} ms with it ({o['with'] / o['without']:.2f} x); it changed the pixel label "
          f"of {o['frames_changed']} of {len(frames)} frames; with the trajectory it hides from the camera "
          f"{o['with_hidden']:.1f} ms ({o['with_hidden'] / o['without']:.2f} x; {o['frames_hidden']} frames hid any)")
    if args.json_file:
        Path(args.json_file).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
