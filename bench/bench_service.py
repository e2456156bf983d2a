"""Segment service cost: gRPC Segment vs a direct onnxruntime session.run, throughput, memory.

    python -m bench.bench_service [--model FILE] [--threads 1] [--latency-n 300]
                                  [--throughput-s 3] [--memory-n 2000] [--json FILE]

Without ``--model`` a contract model (docs/CONTRACTS.md; a per-pixel weighted channel sum, so
the model itself costs little and the service's own overhead shows) is generated at the
paper's input size, 400x1224.  The server runs as ``roadtrace serve segment`` in a child
process on an ephemeral localhost port, with the same onnxruntime thread count as the direct
session in this process.  Reported, in one run on one image:

* latency, p50 / p99 ms: direct ``session.run``; Segment with a raw RGB8 image in and a raw
  mask out; Segment with PNG in and PNG out (what ``roadtrace client segment`` sends);
  and the ratios Segment / direct;
* throughput, requests/s, with 1, 2 and 4 concurrent clients (each its own channel; raw);
* the server's resident memory (psutil if present, else /proc/PID/status VmRSS) before and
  after ``--memory-n`` more requests.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def contract_model(path: Path, h: int = 400, w: int = 1224, threshold: float = 0.5) -> Path:
    """A torch-free model that follows the ONNX contract (uint8 NHWC in, probability + mask out)."""
    from roadtrace.export.contract import reference_model

    return reference_model(path, h, w, threshold, arch="bench-weighted-sum",
                           props={"roadtrace.version": "bench"})


def rss_kib(pid: int) -> int:
    try:
        import psutil

        return int(psutil.Process(pid).memory_info().rss // 1024)
    except ImportError:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError(f"cannot read the resident memory of process {pid}")


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def _timed(fn, n: int, warmup: int = 10) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _start_server(model: Path, threads: int, workers: int):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-m", "roadtrace.cli", "serve", "segment", "--model", str(model), "--port", "0",
         "--threads", str(threads), "--workers", str(workers), "--grace", "2"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    line = proc.stdout.readline()
    if "listening on " not in line:
        proc.kill()
        raise RuntimeError(f"server did not start: {line}{proc.stderr.read()}")
    return proc, line.split("listening on ")[1].split()[0]


def _throughput(target: str, img: np.ndarray, clients: int, seconds: float) -> float:
    from roadtrace.service.client import SegmentClient

    counts = [0] * clients
    errors: list[str] = []
    stop = time.perf_counter() + seconds

    def worker(k: int) -> None:
        with SegmentClient(target, timeout=30) as c:
            c.segment(img, raw_mask=True)  # connect before the clock matters
            for _ in range(100_000):  # bounded
                if time.perf_counter() >= stop:
                    return
                c.segment(img, raw_mask=True)
                counts[k] += 1

    def guarded(k: int) -> None:
        try:
            worker(k)
        except Exception as e:  # reported, not hidden
            errors.append(repr(e))

    threads = [threading.Thread(target=guarded, args=(k,)) for k in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise RuntimeError(f"{len(errors)} client errors, first: {errors[0]}")
    return sum(counts) / (time.perf_counter() - t0)


def run(model: Path | None, threads: int, latency_n: int, throughput_s: float, memory_n: int) -> dict:
    import cv2
    import onnxruntime as ort

    from roadtrace.service.client import SegmentClient, segment_request

    tmp = None
    if model is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-service-")
        model = contract_model(Path(tmp.name) / "contract_400x1224.onnx")
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    sess = ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
    props = sess.get_modelmeta().custom_metadata_map
    h, w = int(props["roadtrace.input_height"]), int(props["roadtrace.input_width"])
    rng = np.random.default_rng(0)
    img = cv2.resize(rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8), (w, h))
    png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
    proc, target = _start_server(model, threads, workers=8)
    try:
        with SegmentClient(target, timeout=30) as c:
            direct_mask = sess.run(["mask"], {"image": img[None]})[0][0] != 0
            if not np.array_equal(c.segment(img, raw_mask=True).mask, direct_mask):
                raise RuntimeError("the service's mask differs from the direct run")
            raw_req = segment_request(img, raw_mask=True)
            png_req = segment_request(png)
            feed = {"image": img[None]}
            lat = {
                "direct_session_run": _timed(lambda: sess.run(["probability", "mask"], feed), latency_n),
                "segment_raw": _timed(lambda: c.stub.Segment(raw_req, timeout=30), latency_n),
                "segment_png": _timed(lambda: c.stub.Segment(png_req, timeout=30), latency_n),
            }
            tput = {str(k): _throughput(target, img, k, throughput_s) for k in (1, 2, 4)}
            rss_before = rss_kib(proc.pid)
            for _ in range(memory_n):
                c.stub.Segment(raw_req, timeout=30)
            rss_after = rss_kib(proc.pid)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
        if tmp is not None:
            tmp.cleanup()
    summary = {k: {"p50_ms": _pct(v, 50), "p99_ms": _pct(v, 99), "n": len(v)} for k, v in lat.items()}
    d50, d99 = summary["direct_session_run"]["p50_ms"], summary["direct_session_run"]["p99_ms"]
    for k in ("segment_raw", "segment_png"):
        summary[k]["ratio_p50"] = summary[k]["p50_ms"] / d50
        summary[k]["ratio_p99"] = summary[k]["p99_ms"] / d99
    return {
        "model": str(model) if tmp is None else f"generated contract model {h}x{w}",
        "input": [h, w], "onnxruntime_threads": threads, "cpu_count": os.cpu_count(),
        "platform": platform.platform(), "onnxruntime": ort.__version__,
        "latency": summary, "throughput_rps": tput,
        "server_rss_kib": {"before": rss_before, "after": rss_after, "requests": memory_n,
                           "growth": rss_after - rss_before},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_service", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, help="ONNX contract model (default: generated 400x1224)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads, server and direct")
    p.add_argument("--latency-n", type=int, default=300)
    p.add_argument("--throughput-s", type=float, default=3.0, help="seconds per client count")
    p.add_argument("--memory-n", type=int, default=2000)
    p.add_argument("--json", type=Path, help="also write the results here")
    a = p.parse_args(argv)
    r = run(a.model, a.threads, a.latency_n, a.throughput_s, a.memory_n)
    print(f"model: {r['model']}  ({r['cpu_count']} CPUs, onnxruntime {r['onnxruntime']}, "
          f"{r['onnxruntime_threads']} intra-op thread(s))")
    print(f"{'latency':<22}{'p50 ms':>9}{'p99 ms':>9}{'x p50':>8}{'x p99':>8}")
    for k, v in r["latency"].items():
        ratio = f"{v.get('ratio_p50', 1):>8.2f}{v.get('ratio_p99', 1):>8.2f}"
        print(f"{k:<22}{v['p50_ms']:>9.2f}{v['p99_ms']:>9.2f}{ratio}")
    print("throughput (raw RGB8 in, raw mask out): " +
          ", ".join(f"{k} client(s) {v:.0f} req/s" for k, v in r["throughput_rps"].items()))
    m = r["server_rss_kib"]
    print(f"server RSS: {m['before'] / 1024:.1f} MiB before, {m['after'] / 1024:.1f} MiB after "
          f"{m['requests']} more requests ({m['growth'] / 1024:+.1f} MiB)")
    if a.json:
        a.json.write_text(json.dumps(r, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
