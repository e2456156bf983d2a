"""``python -m bench`` (``make bench``): every benchmark, one table.

Each benchmark runs in its own process (so its thread settings hold) and writes JSON; this
collects them into one table: labeler ms per stage, the whole autolabel, CRF full vs fast,
backbone forward per backbone, torch vs onnxruntime per arch, the service's overhead ratio.
Times are comparable only within one run on one machine: read the ratios.

    python -m bench [--quick] [--only lidar,autolabel,camera,predictor,kitti,service,fleet] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BENCHES = {
    # name -> (module, full args, quick args)
    "lidar": ("bench.bench_lidar", ["--repeat", "15", "--sim-frames", "2"], ["--repeat", "3", "--sim-frames", "1"]),
    "autolabel": ("bench.bench_autolabel", ["--frames", "2"], ["--frames", "1"]),
    "camera": ("bench.bench_camera", ["--repeat", "3"], ["--repeat", "1"]),
    "predictor": ("bench.bench_predictor", ["--iters", "3"], ["--iters", "1", "--archs", "lraspp_mobilenet_v3_large",
                                                             "deeplabv3_mobilenet_v3_large"]),
    "kitti": ("bench.bench_kitti_raw", ["--repeat", "3"], ["--repeat", "1"]),
    "service": ("bench.bench_service", [], ["--latency-n", "60", "--throughput-s", "1", "--memory-n", "300"]),
    "fleet": ("bench.bench_fleet", ["--frames", "12"], ["--frames", "4", "--repeat", "1", "--width", "612", "--height", "200"]),
}


def run_one(name: str, quick: bool, tmp: Path) -> dict | None:
    module, full, fast = BENCHES[name]
    out = tmp / f"{name}.json"
    cmd = [sys.executable, "-m", module, *(fast if quick else full), "--json", str(out)]
    print(f"$ {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    t0 = time.time()
    r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                       env=dict(os.environ, PYTHONUNBUFFERED="1"))
    (tmp / f"{name}.log").write_text(r.stdout)
    if r.returncode != 0 or not out.is_file():
        print(f"bench {name} failed (exit {r.returncode}):\n{r.stdout[-2000:]}", file=sys.stderr)
        return None
    data = json.loads(out.read_text())
    data["_seconds"] = time.time() - t0
    return data


def rows(results: dict) -> list[tuple[str, str, str]]:
    """(what, figure, ratio) rows for the table."""
    out: list[tuple[str, str, str]] = []
    lid = results.get("lidar")
    if lid:
        for fname, r in lid["frames"].items():
            out.append((f"lidar steps 1-10, {fname}", f"{r['total_ms']:.1f} ms", f"{r['ratio_to_target']:.2f} x 30 ms target"))
    al = results.get("autolabel")
    if al:
        for k, v in al["stages_ms"].items():
            out.append((f"autolabel stage: {k}", f"{v:.1f} ms", ""))
        out.append(("autolabel excl. backbone", f"{al['total_excl_backbone_ms']:.0f} ms",
                    f"{al['ratio_to_target']:.2f} x 0.5 s target"))
        out.append(("CRF full vs fast (synthetic)", f"{al['crf_full_ms']:.0f} / {al['crf_fast_ms']:.0f} ms",
                    f"{al['crf_fast_over_full']:.3f}; IoU {100 * al['crf_iou_full']:.2f} / {100 * al['crf_iou_fast']:.2f}"))
    kit = results.get("kitti")
    if kit:
        out.append((f"real drive (KITTI raw, {kit['frames']} frames): read frame", f"{kit['read_ms']:.0f} ms", ""))
        out.append(("real drive: lidar steps 1-10", f"{kit['lidar_total_ms']:.0f} ms",
                    f"{kit['lidar_over_baseline']:.2f} x synthetic VLP-32C frame"))
        out.append(("real drive: whole label", f"{kit['whole_label_ms']:.0f} ms", ""))
    cam = results.get("camera")
    if cam:
        for k, v in _flat(cam).items():
            if k.startswith("backbone_") and k.endswith("_ms"):
                out.append((f"backbone forward {k[9:-3]}", f"{v:.0f} ms", ""))
    pred = results.get("predictor")
    if pred:
        for r in pred["results"]:
            out.append((f"{r['arch']} torch / onnxruntime", f"{r['torch_ms']:.0f} / {r['onnxruntime_ms']:.0f} ms",
                        f"torch {r['ratio_torch_over_ort']:.2f} x onnxruntime"))
    svc = results.get("service")
    if svc:
        lat = svc["latency"]
        d = lat["direct_session_run"]
        for k in ("segment_raw", "segment_shm", "segment_png", "bare_grpc_raw", "segment_raw_unix",
                  "segment_shm_unix"):
            if k not in lat:
                continue
            v = lat[k]
            out.append((f"service {k} p50 / p99 vs session.run", f"{v['p50_ms']:.1f} / {v['p99_ms']:.1f} ms",
                        f"{v['ratio_p50']:.2f} / {v['ratio_p99']:.2f} x ({d['p50_ms']:.1f} / {d['p99_ms']:.1f} ms)"))
        for c, rps in svc["throughput_rps"].items():
            out.append((f"service throughput, {c} client(s)", f"{rps:.0f} req/s", ""))
        for k, v in svc.get("server_side_overhead_ms", {}).items():
            out.append((f"service {k}: in the server, outside session.run", f"{v:.2f} ms", "(ModelStatistics)"))
        if "direct_8_threads_rps" in svc:
            out.append(("session.run throughput, 8 threads", f"{svc['direct_8_threads_rps']:.0f} req/s", ""))
        for k, t in svc.get("targets", {}).items():
            out.append((f"service target {k}", f"{t['value']:.2f}", t["target"]))
        for k, v in svc.get("floor", {}).items():
            out.append((f"service floor {k}", f"{v:.2f}", "(bench.bare_server)"))
        m = svc["server_rss_kib"]
        out.append((f"service RSS before / after {m['requests']} requests",
                    f"{m['before'] / 1024:.0f} / {m['after'] / 1024:.0f} MiB", f"{m['after'] / m['before']:.3f}"))
    fl = results.get("fleet")
    if fl:
        for w, r in fl["ratios"].items():
            out.append((f"fleet: ray / local runner, {w} worker(s)",
                        f"{fl['runs'][f'ray, {w} worker(s)']['steady_fps']:.2f} frames/s",
                        f"{r['steady']:.3f} (wall {r['wall']:.3f})"))
        e = fl["estimate"]
        out.append(("fleet: 100k frames/hour", f"{e['cpu_nodes']} CPU / {e['gpu_nodes']} GPU nodes",
                    f"nodes of {e['node_cores']} cores; GPU backbone assumed {1000 * e['assumed_gpu_backbone_s']:.0f} ms"))
    return out


def _flat(d, prefix="") -> dict:
    out = {}
    for k, v in d.items():
        if k.startswith("_"):
            continue
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[key] = v
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and archs (a few minutes)")
    ap.add_argument("--only", help="comma-separated subset of " + ",".join(BENCHES))
    ap.add_argument("--json", dest="json_file", help="write every benchmark's figures here")
    args = ap.parse_args(argv)
    names = list(BENCHES) if not args.only else [n.strip() for n in args.only.split(",")]
    bad = [n for n in names if n not in BENCHES]
    if bad:
        ap.error(f"--only: unknown benchmark(s) {', '.join(bad)}; known: {', '.join(BENCHES)}")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in names:
            r = run_one(n, args.quick, Path(tmp))
            if r is not None:
                results[n] = r
    table = rows(results)
    w = max((len(r[0]) for r in table), default=10)
    print(f"\n{'what':<{w}}  {'figure':>22}  ratio")
    for what, fig, ratio in table:
        print(f"{what:<{w}}  {fig:>22}  {ratio}")
    if args.json_file:
        Path(args.json_file).write_text(json.dumps(results, indent=2))
    return 0 if len(results) == len(names) else 1


if __name__ == "__main__":
    raise SystemExit(main())
