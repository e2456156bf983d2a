"""Ray fleet vs the local ``--workers`` runner: frames/s with 1 and 2 workers on the same frames.

    python -m bench.bench_fleet [--frames 12] [--repeat 2] [--width 1224 --height 400] [--json FILE]

Two synthetic sequences (suburb, countryside), labelled four times in one run: the local
runner (``autolabel_sequence``, workers 1 and 2) and ``run_fleet`` on a local Ray (2 CPUs,
workers 1 and 2, the local runner's chunks: one per sequence with 1 worker, four per worker
and sequence with 2), every worker on one torch
thread.  Two rates per run: *wall* (start-up included: process pool spawn / Ray start, torch
import, backbone weights) and *steady* (frames after the first / the time from the first label
file written to the last, per sequence for the local runner, whose pool restarts per sequence,
across the fleet for Ray): the per-frame overhead Ray adds.  Every run must write the same
bytes.  From Ray's per-stage times, the estimate of the cluster size that labels 100,000 frames
an hour on CPU nodes and on GPU nodes (the GPU backbone time is an assumption, printed).
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

TARGET_FRAMES, TARGET_S = 100_000, 3600.0
NODE_CORES = 16  # a CPU node and a GPU node's host cores (e.g. a 16-vCPU instance)
# ASSUMPTION, not measured here (no GPU on this machine): EfficientNet-Lite0 forward at
# 1224x400 on one data-centre GPU (T4 / A10 class), batched.  Published EfficientNet-B0
# throughput is ~2,000-3,000 images/s at 224x224 on such GPUs; 1224x400 has 9.8x the pixels,
# so ~200-300 frames/s: 5 ms per frame.
GPU_BACKBONE_S = 0.005


def _frames_per_s(n: int, seconds: float) -> float:
    return n / seconds if seconds > 0 else float("nan")


def _label_times(out: Path) -> list[float]:
    return sorted(p.stat().st_mtime for p in out.glob("labels/*.png"))


def _steady(outs: list[Path]) -> tuple[int, float]:
    """(frames after the first, seconds from the first label file to the last) over ``outs``."""
    n, span = 0, 0.0
    for o in outs:
        t = _label_times(o)
        n += len(t) - 1
        span += t[-1] - t[0]
    return n, span


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.glob("*/*/*.png"))}


def estimate(per_stage: dict[str, float], overhead: float) -> dict:
    """Cores / nodes for TARGET_FRAMES in TARGET_S from one core's seconds per frame per stage."""
    cpu_s = sum(per_stage.values())
    cpu_cores = TARGET_FRAMES * cpu_s * overhead / TARGET_S
    host_s = cpu_s - per_stage.get("backbone", 0.0)
    gpu_host_cores = TARGET_FRAMES * host_s * overhead / TARGET_S
    gpus = TARGET_FRAMES * GPU_BACKBONE_S / TARGET_S
    return {"cpu_seconds_per_frame": cpu_s, "cpu_cores": cpu_cores,
            "cpu_nodes": math.ceil(cpu_cores / NODE_CORES),
            "host_seconds_per_frame_without_backbone": host_s, "gpu_node_host_cores": gpu_host_cores,
            "gpus_busy": gpus, "gpu_nodes": max(math.ceil(gpus), math.ceil(gpu_host_cores / NODE_CORES)),
            "node_cores": NODE_CORES, "assumed_gpu_backbone_s": GPU_BACKBONE_S, "overhead_factor": overhead}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12, help="frames per sequence (default 12)")
    ap.add_argument("--width", type=int, default=1224)
    ap.add_argument("--height", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=2, help="runs of each configuration, best kept (default 2)")
    ap.add_argument("--json", dest="json_file")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from roadtrace.datasets.synthetic.scene import Synthesizer
    from roadtrace.labeler.fleet import MAX_AUTO_CHUNK, FleetOptions, connect, run_fleet
    from roadtrace.labeler.runner import RunSpec, autolabel_sequence

    tmp = Path(tempfile.mkdtemp(prefix="bench-fleet-"))
    try:
        srcs = []
        for scene, seed in (("suburb", 903), ("countryside", 904)):
            Synthesizer(scene, frames=args.frames, seed=seed, width=args.width, height=args.height).write(str(tmp / scene))
            srcs.append(tmp / scene)
        specs = [RunSpec(source=str(s), seq=None, overrides={}) for s in srcs]
        n = len(specs) * args.frames
        t0 = time.perf_counter()
        connect(None, num_cpus=2, object_store_mb=200)
        ray_start = time.perf_counter() - t0
        runs: dict[str, dict] = {}
        summaries = {}

        def keep(name, wall, out):  # the best of the repeats (the box is shared)
            r = {"wall_s": wall, "out": out, "steady": _steady([out / Path(s.source).name for s in specs])}
            old = runs.get(name)
            if old is None or r["steady"][1] < old["steady"][1]:
                runs[name] = r

        for rep in range(args.repeat):  # local and Ray alternate, so load drifts hit both
            for w in (1, 2):
                out = tmp / f"local{w}-{rep}"
                t0 = time.perf_counter()
                for s in specs:
                    autolabel_sequence(s, out / Path(s.source).name, workers=w, progress=False)
                keep(f"local, {w} worker(s)", time.perf_counter() - t0, out)
                out = tmp / f"ray{w}-{rep}"
                # the local runner's chunks: none with 1 worker, 4 per worker and sequence with 2
                chunk = args.frames if w == 1 else math.ceil(args.frames / (4 * w))
                t0 = time.perf_counter()
                summaries[w] = run_fleet(specs, out, options=FleetOptions(workers=w, chunk_frames=chunk, progress=False))
                keep(f"ray, {w} worker(s)", time.perf_counter() - t0 + ray_start, out)
        import ray

        ray.shutdown()
        ref = _files(runs["local, 1 worker(s)"]["out"])
        identical = all(_files(r["out"]) == ref for r in runs.values())
        table = {}
        for name, r in runs.items():
            k, span = r["steady"]
            table[name] = {"wall_fps": _frames_per_s(n, r["wall_s"]), "steady_fps": _frames_per_s(k, span)}
        ratios = {w: {"wall": table[f"ray, {w} worker(s)"]["wall_fps"] / table[f"local, {w} worker(s)"]["wall_fps"],
                      "steady": table[f"ray, {w} worker(s)"]["steady_fps"] / table[f"local, {w} worker(s)"]["steady_fps"]}
                  for w in (1, 2)}
        s1 = summaries[1]
        per_stage = {k: v for k, v in s1["seconds_per_frame"].items() if k != "warm_up (per frame)"}
        # one warm-up per chunk, measured where chunks start mid-sequence (2 workers); a fleet's
        # chunks are MAX_AUTO_CHUNK frames
        s2 = summaries[2]
        warm_each = s2["seconds_per_frame"].get("warm_up (per frame)", 0.0) * s2["labelled"] / max(1, s2["warm_ups"])
        per_stage["warm_up"] = warm_each / MAX_AUTO_CHUNK
        est = estimate(per_stage, overhead=max(1.0, 1.0 / ratios[1]["steady"]))
        print(f"fleet bench: {len(specs)} sequences x {args.frames} frames at {args.width}x{args.height}, "
              f"one torch thread per worker, 2 cores (Ray start {ray_start:.1f} s)")
        print(f"  {'runner':<22s} {'wall frames/s':>14s} {'steady frames/s':>16s}")
        for name, t in table.items():
            print(f"  {name:<22s} {t['wall_fps']:14.3f} {t['steady_fps']:16.3f}")
        for w, r in ratios.items():
            print(f"  ray / local, {w} worker(s): steady {r['steady']:.3f} (overhead {100 * (1 / r['steady'] - 1):+.1f} %), "
                  f"wall {r['wall']:.3f}")
        s2 = summaries[2]
        dispatch = s2["worker_idle_between_chunks_s"] / max(1e-9, s2["worker_busy_s"])
        print(f"  Ray's own time between chunks on a worker (2 workers, {s2['chunks']} chunks): "
              f"{s2['worker_idle_between_chunks_s']:.3f} s against {s2['worker_busy_s']:.1f} s labelling "
              f"= {100 * dispatch:.2f} %")
        print(f"  same bytes in all four runs: {'yes' if identical else 'NO'}")
        print(f"  warm-up {1000 * warm_each:.0f} ms per chunk, counted as {1000 * per_stage['warm_up']:.1f} ms per frame "
              f"at {MAX_AUTO_CHUNK}-frame chunks")
        print("  seconds per frame per stage (ray, 1 worker, one core): "
              + ", ".join(f"{k} {1000 * v:.0f} ms" for k, v in per_stage.items()))
        print(f"  100,000 frames in an hour, CPU nodes: {est['cpu_seconds_per_frame']:.3f} s/frame x overhead "
              f"{est['overhead_factor']:.3f} -> {est['cpu_cores']:.0f} cores = {est['cpu_nodes']} nodes of {NODE_CORES} cores")
        print(f"  GPU nodes (ASSUMED backbone {1000 * GPU_BACKBONE_S:.0f} ms/frame on the GPU, not measured): "
              f"{est['gpus_busy']:.2f} GPU busy; host stages {est['host_seconds_per_frame_without_backbone']:.3f} s/frame "
              f"-> {est['gpu_node_host_cores']:.0f} host cores = {est['gpu_nodes']} nodes of 1 GPU + {NODE_CORES} cores")
        if args.json_file:
            Path(args.json_file).write_text(json.dumps(
                {"bench": "fleet", "frames": n, "size": [args.width, args.height], "ray_start_s": ray_start,
                 "repeat": args.repeat, "runs": table, "ratios": {str(k): v for k, v in ratios.items()}, "identical": identical, "dispatch_share": dispatch,
                 "seconds_per_frame": per_stage, "estimate": est}, indent=2))
        return 0 if identical else 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
