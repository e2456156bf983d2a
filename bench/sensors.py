"""Sensors and cameras as parameters (issue 12): the default labeler on other lidars, fields of
view, mounting heights and image sizes.

    python -m bench.sensors [--out DIR] [--data DIR] [--setups vlp32c,vlp16,...]
        [--families countryside,suburb] [--seeds 2] [--frames 4] [--threads 2]

Each setup (``SETUPS``) is a set of ``sensor_models`` arguments (what ``roadtrace synth
--lidar --lidar-height --fov --camera-z --width --height`` takes) and of ``GnssModel``'s (the
recorded poses' errors: ``--gnss-position-noise --gnss-heading-noise --gnss-heading-bias``);
the first, ``vlp32c``, is the generalization protocol's sensor (VLP-32C at 2.1 m, 87-degree
camera at 1224x400, RTK-grade poses).  ``DEFAULT_SETUPS`` are the sensor and camera setups;
the ``GNSS_SETUPS`` (worse poses, the same scans and images) run when named; a ``-fixed``
setup labels each sequence with the ``gnss_heading_offset`` that ``roadtrace info`` estimates
for it (``labeler.trajectory.heading_check``); the ``CALIB_SETUPS`` record a lidar-camera
calibration off the mounting that renders the images (``roadtrace synth --calib-error``).  For
every setup it synthesizes each (family, seed) sequence once (cached under ``--data``), runs
every Table-1 row with the *default* configuration (nothing is tuned here: the seeds default
to the protocol's report seed) and prints, per setup,

* every row's IoU of TP/FP/FN summed over the families' frames, and C+H+G+CRF per family;
* ``silent``: frames on which the camera alone (row C) labels no pixel road, the failure of
  issue 12's independent world (a rule tied to the patch grid's size turned the camera off);
* ``worst``: the lowest C+H+G+CRF IoU of a single frame;
* whether the camera adds in every pairing (C+H > H, C+G > G, C+H+G > H+G, summed).

Everything (per-frame counts included) goes to ``OUT/sensors.json``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bench import generalization
from bench.generalization import PAIRINGS, add, iou

# per setup: sensor_models arguments, and "gnss" (GnssModel arguments), "fix_heading" (label
# with the estimated gnss_heading_offset), "calib" (Synthesizer's calibration_error); the first
# is the baseline (the protocol's sensors)
SETUPS = {
    "vlp32c": {},
    "vlp16": dict(lidar="vlp16"),  # 16 beams 2 degrees apart: few rings on the road
    "hdl64e": dict(lidar="hdl64e"),  # KITTI's, 1.73 m up
    "os128": dict(lidar="os128"),
    "lidar-3.0": dict(lidar_height=3.0),  # a truck's roof
    "camera-low": dict(camera_z=-0.9),  # the camera 1.2 m over the road
    "fov60": dict(fov=60.0),
    "fov100": dict(fov=100.0),
    "397x120": dict(width=397, height=120),  # KITTI raw's copy in this repository
    "612x200": dict(width=612, height=200),
    "1920x1200": dict(width=1920, height=1200),
    # the poses' errors (GnssModel; the protocol's: 3 cm, 0.15 degree, no bias)
    "gnss-0.3m": dict(gnss=dict(position_noise=0.3)),  # a float / DGPS-grade fix, 2 s correlation
    "gnss-1m": dict(gnss=dict(position_noise=1.0)),  # a single-frequency fix, 2 s correlation
    "heading-0.5": dict(gnss=dict(heading_noise=0.5)),  # a single-antenna INS's azimuth
    "heading-bias1": dict(gnss=dict(heading_bias=1.0)),  # a 1-degree INS misalignment
    "heading-bias+2": dict(gnss=dict(heading_bias=2.0)),
    "heading-bias-2": dict(gnss=dict(heading_bias=-2.0)),  # about a true-north azimuth read as grid here
    "latency-0.1": dict(gnss=dict(latency=0.1)),  # the stream 100 ms behind the sensors
    "latency-0.3": dict(gnss=dict(latency=0.3)),
    # the same poses, labelled with the gnss_heading_offset `roadtrace info` estimates per sequence
    "heading-bias+2-fixed": dict(gnss=dict(heading_bias=2.0), fix_heading=True),
    "heading-bias-2-fixed": dict(gnss=dict(heading_bias=-2.0), fix_heading=True),
    # the recorded lidar-camera calibration off the true mounting by (yaw, pitch, roll) degrees
    "extr-yaw0.5": dict(calib=(0.5, 0.0, 0.0)),
    "extr-yaw1": dict(calib=(1.0, 0.0, 0.0)),
    "extr-pitch0.5": dict(calib=(0.0, 0.5, 0.0)),
    "extr-pitch1": dict(calib=(0.0, 1.0, 0.0)),
    "extr-roll1": dict(calib=(0.0, 0.0, 1.0)),
}
GNSS_SETUPS = ("gnss-0.3m", "gnss-1m", "heading-0.5", "heading-bias1", "heading-bias+2", "heading-bias-2",
               "latency-0.1", "latency-0.3", "heading-bias+2-fixed", "heading-bias-2-fixed")
CALIB_SETUPS = ("extr-yaw0.5", "extr-yaw1", "extr-pitch0.5", "extr-pitch1", "extr-roll1")
DEFAULT_SETUPS = tuple(s for s in SETUPS if s not in GNSS_SETUPS + CALIB_SETUPS)
_NOT_SENSOR_MODELS = ("gnss", "fix_heading", "calib")  # setup keys that are not sensor_models arguments
SUMMARY_ROWS = ("C", "H", "G", "H+G", "C+H", "C+G", "C+H+G", "H+G+CRF", "C+H+G+CRF")


def setup_arguments(name: str) -> dict:
    """The full ``sensor_models`` keyword arguments of setup ``name`` (defaults filled in)."""
    if name not in SETUPS:
        raise KeyError(f"setup: unknown {name!r} (known: {', '.join(SETUPS)})")
    kw = {k: v for k, v in SETUPS[name].items() if k not in _NOT_SENSOR_MODELS}
    return dict(dict(lidar="vlp32c", lidar_height=None, fov=None, camera_z=-0.3, width=1224, height=400),
                **kw)


def gnss_arguments(name: str) -> dict:
    """The full ``GnssModel`` keyword arguments of setup ``name`` (defaults filled in)."""
    import dataclasses

    from roadtrace.datasets.synthetic import GnssModel

    if name not in SETUPS:
        raise KeyError(f"setup: unknown {name!r} (known: {', '.join(SETUPS)})")
    return dataclasses.asdict(GnssModel(**SETUPS[name].get("gnss", {})))


def synthesize(d: Path, family: str, seed: int, frames: int, setup: str) -> Path:
    """Write (once) the sequence of ``family``/``seed`` seen by ``setup``'s sensors into ``d``."""
    from roadtrace.datasets.synthetic import GnssModel
    from roadtrace.datasets.synthetic.scene import sensor_models

    kw = setup_arguments(setup)
    lidar, camera = sensor_models(**kw)
    return generalization.synthesize(d, family, seed, frames, kw["width"], kw["height"], lidar, camera,
                                     GnssModel(**gnss_arguments(setup)), SETUPS[setup].get("calib", (0.0, 0.0, 0.0)))


def summarize(per_family: dict, frames: dict) -> dict:
    """One setup's figures from ``per_family`` ({family: {row: [tp, fp, fn]}}, summed over its
    sequences) and ``frames`` ({row: [[tp, fp, fn], ...]}, every frame of every family):
    IoU per row summed over the families, C+H+G+CRF per family, the frames on which C labels
    nothing road (tp + fp == 0), the worst frame's C+H+G+CRF IoU, and each pairing's margin."""
    fams = list(per_family)
    total = {r: [sum(per_family[f][r][i] for f in fams) for i in range(3)] for r in SUMMARY_ROWS}
    return {
        "iou": {r: iou(total[r]) for r in SUMMARY_ROWS},
        "family": {f: iou(per_family[f]["C+H+G+CRF"]) for f in fams},
        "silent": sum(1 for tp, fp, _ in frames["C"] if tp + fp == 0),
        "frames": len(frames["C"]),
        "worst": min((iou(c) for c in frames["C+H+G+CRF"] if sum(c)), default=float("nan")),
        "pairings": {f"{cam} - {lid}": iou(total[cam]) - iou(total[lid]) for cam, lid in PAIRINGS},
    }


def format_summary(summaries: dict) -> str:
    fams = list(next(iter(summaries.values()))["family"])
    w = max(11, max(len(n) for n in summaries) + 1)
    head = (f"{'setup':<{w}}" + "".join(f"{r:>10}" for r in SUMMARY_ROWS)
            + "".join(f"{f[:10]:>11}" for f in fams) + f"{'silent':>8}{'worst':>7}  camera adds")
    lines = [head]
    for name, s in summaries.items():
        adds = [k for k, v in s["pairings"].items() if not v > 0]
        lines.append(f"{name:<{w}}" + "".join(f"{100 * s['iou'][r]:10.1f}" for r in SUMMARY_ROWS)
                     + "".join(f"{100 * s['family'][f]:11.1f}" for f in fams)
                     + f"{s['silent']:>4}/{s['frames']:<3}{100 * s['worst']:7.1f}  "
                     + ("in every pairing" if not adds else "not in " + ", ".join(adds)))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.sensors", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="/tmp/roadtrace-sensors")
    p.add_argument("--data", default=None, help="sequence cache (default OUT/data)")
    p.add_argument("--setups", default=",".join(DEFAULT_SETUPS), help=f"comma-separated ({', '.join(SETUPS)})")
    p.add_argument("--families", default="countryside,suburb")
    p.add_argument("--seeds", default="2", help="sequence seeds (default 2, the protocol's report seed)")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    setups = [s for s in a.setups.split(",") if s]
    bad = [s for s in setups if s not in SETUPS]
    if bad:
        print(f"--setups: unknown {bad[0]!r} (known: {', '.join(SETUPS)})", file=sys.stderr)
        return 2
    fams = [f for f in a.families.split(",") if f]
    seeds = [int(s) for s in a.seeds.split(",") if s]
    if not fams or not seeds or a.frames < 1:
        print("--families, --seeds: at least one each; --frames: >= 1", file=sys.stderr)
        return 2
    import torch

    from roadtrace.core import atomic
    from roadtrace.labeler.ablation import run_ablation
    from roadtrace.labeler.camera.label import CameraLabeler
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.trajectory import heading_check

    torch.set_num_threads(a.threads)
    out = Path(a.out)
    data = Path(a.data) if a.data else out / "data"
    data.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    counts, per_frame, summaries, offsets = {}, {}, {}, {}
    backbone = None
    for setup in setups:
        fam_counts, frames = {}, {}
        for fam in fams:
            for seed in seeds:
                d = synthesize(data / f"{fam}-s{seed}-{setup}-f{a.frames}", fam, seed, a.frames, setup)
                seq = open_sequence(d)
                cfg = seq.config  # the defaults (and the wheel points the sequence records)
                if SETUPS[setup].get("fix_heading"):  # what `roadtrace info` tells the user to set
                    h = heading_check(seq[0].poses, 0.0)
                    cfg = cfg.replace(gnss_heading_offset=h["median_deg"])
                    offsets.setdefault(setup, {})[d.name] = h["median_deg"]
                if backbone is None:
                    backbone = CameraLabeler(None, cfg).backbone
                res = run_ablation(seq, cfg, backbone=backbone, progress=False)
                add(fam_counts.setdefault(fam, {}), res["rows"])
                for v in res["rows"].values():
                    frames.setdefault(v["label"], []).extend(v["frames"])
                print(f"[{time.time() - t0:6.0f} s] {setup}: {fam} seed {seed} done", file=sys.stderr, flush=True)
        counts[setup], per_frame[setup] = fam_counts, frames
        summaries[setup] = summarize(fam_counts, frames)
    text = (f"sensors: the default labeler on families {', '.join(fams)}, seeds {seeds}, {a.frames} frames "
            f"each; IoU x 100 of TP/FP/FN summed (C+H+G+CRF also per family); silent: frames on which "
            f"C labels nothing; worst: the lowest C+H+G+CRF frame\n" + format_summary(summaries))
    print(text)
    atomic.write_json(out / "sensors.json", {
        "families": fams, "seeds": seeds, "frames": a.frames,
        "setups": {s: dict(setup_arguments(s), gnss=gnss_arguments(s),
                           calibration_error=list(SETUPS[s].get("calib", (0.0, 0.0, 0.0)))) for s in setups},
        "counts": counts, "per_frame": per_frame,
        "summary": summaries, "gnss_heading_offset": offsets, "seconds": time.time() - t0})
    atomic.write_text(out / "sensors.txt", text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
