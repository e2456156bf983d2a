"""Lidar side of the labeler (method steps 1-10): milliseconds per stage per frame, one core.

    python -m bench.bench_lidar [--repeat 15] [--sim-frames 2] [--no-sim] [--malloc-tuned]

Frames: a flat road between snow banks seen by a VLP-32C-like lidar (32 rings, the VLP-32C
elevations, a full turn of returns per ring: ground, banks, buildings and sky dome) at
0.2 deg azimuth steps (1800 points per ring) and at 0.1 deg (3600 points per ring, ~900
per ring after the 90-degree field of view), with a 1224x400 camera; plus ``roadtrace.datasets.synthetic``
scenes when that package is importable.  Target: trajectory + both labels + pixel label
<= 30 ms per frame on one core.

``--malloc-tuned`` reruns the benchmark with glibc told to keep freed memory
(MALLOC_MMAP_THRESHOLD_, MALLOC_TRIM_THRESHOLD_, MALLOC_TOP_PAD_): the labeler's NumPy
temporaries are 0.1-3 MB each, and by default glibc maps and unmaps most of them, so their
pages fault in again on every frame: 4-5 ms per frame here (CPU time), mostly in the pixel
stage.  A labelling worker can set the same (environment or mallopt) for the same gain.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from roadtrace.labeler.config import LabelerConfig  # noqa: E402
from roadtrace.labeler.frame import Calibration, Frame, OriginPoints, PoseStream, Scan  # noqa: E402
from roadtrace.labeler.geometry import latlon_to_utm, utm_to_latlon  # noqa: E402
from roadtrace.labeler.lidar import lidar_labels  # noqa: E402
from roadtrace.labeler.trajectory import fit_trajectory  # noqa: E402

TARGET_MS = 30.0
VLP32C = (-25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667,
          -3.333, -3.0, -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0,
          0.333, 0.667, 1.0, 1.333, 1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0)
GNSS2LIDAR = np.array([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0]])


def _cast(az_step: float, rng: np.random.Generator) -> list[np.ndarray]:
    """Rays from 2.1 m up: road |y| < 3.5 m, 0.6 m banks, buildings at |y| = 20 m and 40 m
    high, a far wall at x = 160 m and a sky dome at 60 m; 2 cm range noise."""
    az = np.deg2rad(np.arange(-180.0, 180.0, az_step))
    boxes = [((-300, 3.5, -5), (300, 20, -1.5)), ((-300, -20, -5), (300, -3.5, -1.5)),
             ((-300, 20, -5), (300, 30, 40)), ((-300, -30, -5), (300, -20, 40)),
             ((160, -300, -5), (170, 300, 40)), ((-170, -300, -5), (-160, 300, 40))]
    rings = []
    for el in np.deg2rad(VLP32C):
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full_like(az, np.sin(el))], 1)
        t = np.full(len(az), 60.0 / max(np.sin(el), 1e-3) if el > 0 else np.inf)
        if el < 0:
            t = np.minimum(t, -2.1 / d[:, 2])
        for lo, hi in boxes:
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = np.asarray(lo, float) / d, np.asarray(hi, float) / d
            tn = np.nanmax(np.minimum(t1, t2), axis=1)
            tf = np.nanmin(np.maximum(t1, t2), axis=1)
            t = np.where((tn <= tf) & (tn > 0), np.minimum(t, tn), t)
        t = np.minimum(t, 200.0) + rng.normal(0.0, 0.02, len(t))
        rings.append(d * t[:, None])
    return rings


def synthetic_frame(az_step: float = 0.2, seed: int = 0) -> Frame:
    rng = np.random.default_rng(seed)
    scan = Scan.from_rings(_cast(az_step, rng))
    H, W, f = 400, 1224, 700.0
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    ext = np.eye(4)
    ext[:3, :3] = R
    ext[:3, 3] = -R @ np.array([0.3, 0.0, -0.3])
    K = np.array([[f, 0, (W - 1) / 2], [0, f, 100.0], [0, 0, 1]])
    calib = Calibration(K, np.zeros(5), ext, GNSS2LIDAR)
    lat0, lon0, a0 = 60.18, 24.83, 30.0
    s = np.arange(0.0, 150.0, 0.1)  # a 10 Hz-ish pose stream at 1 m/s steps of 0.1 m
    e0, n0 = latlon_to_utm(np.array([lat0]), np.array([lon0]))
    lat, lon = utm_to_latlon(e0[0] + s * np.sin(np.deg2rad(a0)), n0[0] + s * np.cos(np.deg2rad(a0)), lat0, lon0)
    poses = PoseStream(lat, lon, np.full(len(s), a0))
    img = np.full((H, W, 3), 120, np.uint8)
    cv2.rectangle(img, (0, 100), (W, H), (90, 90, 90), -1)
    return Frame(f"road-{az_step:g}deg", img, scan, poses, calib, OriginPoints.from_config(LabelerConfig()))


def sim_frames(n: int) -> list[Frame]:
    try:
        from roadtrace.datasets.synthetic.scene import Synthesizer
    except ImportError:
        return []
    out = []
    for scene in ("countryside", "suburb"):
        syn = Synthesizer(scene=scene, frames=max(n, 1), seed=1)
        for i in range(n):
            fr = syn.frame(i)
            out.append(Frame(f"sim-{scene}-{i}", fr.image, fr.scan, fr.poses, fr.calib, fr.origin))
    return out


def bench_frame(frame: Frame, cfg: LabelerConfig, repeat: int) -> tuple[dict, tuple, dict]:
    fit_trajectory(frame, cfg)  # warm-up
    stages: dict[str, list[float]] = {}
    totals = []
    for _ in range(repeat):
        t = {}
        t0 = time.perf_counter()
        traj = fit_trajectory(frame, cfg, timings=t)
        labels = lidar_labels(frame, traj, cfg, timings=t)
        totals.append((time.perf_counter() - t0) * 1e3)
        for k, v in t.items():
            stages.setdefault(k, []).append(v * 1e3)
    info = {
        "points": len(frame.scan), "fov": int(traj.fov.sum()), "rings kept": len(traj),
        "known px": int(np.isfinite(labels.pixel).sum()),
    }
    return {k: statistics.median(v) for k, v in stages.items()}, (statistics.median(totals), min(totals)), info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--sim-frames", type=int, default=2)
    ap.add_argument("--no-sim", action="store_true")
    ap.add_argument("--malloc-tuned", action="store_true",
                    help="rerun with glibc keeping freed memory (see the module docstring)")
    ap.add_argument("--json", dest="json_file", help="also write the figures as JSON")
    args = ap.parse_args(argv)
    if args.malloc_tuned and os.environ.get("MALLOC_TRIM_THRESHOLD_") is None:
        env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="268435456",
                   MALLOC_TRIM_THRESHOLD_="1073741824", MALLOC_TOP_PAD_="67108864")
        rest = [a for a in (sys.argv[1:] if argv is None else argv) if a != "--malloc-tuned"]
        os.execve(sys.executable, [sys.executable, "-m", "bench.bench_lidar", *rest, "--malloc-tuned"], env)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass
    cv2.setNumThreads(1)
    cfg = LabelerConfig()
    frames = [synthetic_frame(0.2), synthetic_frame(0.1)]
    if not args.no_sim:
        frames += sim_frames(args.sim_frames)
    alloc = "glibc tuned to keep freed memory" if args.malloc_tuned else "default allocator"
    print(f"lidar labeler, steps 1-10, one thread, {alloc}, median (min) of {args.repeat} runs, "
          f"target {TARGET_MS:g} ms")
    results = {}
    for fr in frames:
        stages, total, info = bench_frame(fr, cfg, args.repeat)
        results[fr.name] = {"stages_ms": stages, "total_ms": total[0], "min_ms": total[1],
                            "target_ms": TARGET_MS, "ratio_to_target": total[0] / TARGET_MS, **info}
        desc = ", ".join(f"{k} {v}" for k, v in info.items())
        print(f"\n{fr.name} ({fr.width}x{fr.height}; {desc})")
        for k in sorted(stages, key=lambda s: (int(s.split()[0].split("-")[0]), s)):
            print(f"  {k:<16s} {stages[k]:7.2f} ms")
        med, best = total
        print(f"  {'total':<16s} {med:7.2f} ms ({best:.2f})   = {med / TARGET_MS:.2f} x target")
    if args.json_file:
        import json

        with open(args.json_file, "w") as f:
            json.dump({"bench": "lidar", "threads": 1, "frames": results}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
