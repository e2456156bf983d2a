"""Segment service cost: gRPC Segment vs a direct onnxruntime session.run, throughput, memory.

    python -m bench.bench_service [--model FILE] [--threads 1] [--latency-n 300]
                                  [--throughput-s 3] [--memory-n 2000] [--lraspp FILE | --no-lraspp]
                                  [--json FILE]

Without ``--model`` a contract model (docs/CONTRACTS.md; a per-pixel weighted channel sum, so
the model itself costs little and the service's own overhead shows) is generated at the
paper's input size, 400x1224.  The server runs as ``roadtrace serve segment`` in a child
process on an ephemeral localhost port, with the same onnxruntime thread count as the direct
session in this process.  Reported, in one run on one image, the calls interleaved (one
direct, one of each served kind, repeated) so that a loaded machine weighs on all alike:

* latency, p50 / p99 ms: direct ``session.run``; Segment with a raw RGB8 image in and a raw
  mask out; Segment through shared memory (image, mask: ``SegmentClient.shared_memory``);
  Segment with PNG in and PNG out (what ``roadtrace client segment`` sends); raw and shared
  memory again over the server's Unix domain socket (``--unix-socket``); and the same raw call
  to ``bench.bare_server`` (grpcio + protobuf + session.run and nothing else: the floor);
* the issue's targets: raw overhead p50 (ms over ``session.run``), shared-memory overhead,
  PNG ratio, the demo's LRASPP-MobileNetV3 model served vs its ``session.run`` (exported here
  with random weights when torch is installed, or ``--lraspp FILE``), and the throughput of
  8 concurrent clients vs 8 threads calling ``session.run`` directly;
* throughput, requests/s, with 1, 2, 4 and 8 concurrent clients (each its own channel; raw);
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


def _start_server(model: Path, threads: int, workers: int, bare: bool = False, extra: tuple = ()):
    """``roadtrace serve segment`` in a child process, or (``bare``) ``bench.bare_server``: the
    least a gRPC server can do for the same call, the floor roadtrace's server is measured on."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = (["-m", "bench.bare_server", str(model)] if bare else
           ["-m", "roadtrace.cli", "serve", "segment", "--model", str(model), "--port", "0", "--grace", "2"])
    proc = subprocess.Popen(
        [sys.executable, *cmd, "--threads", str(threads), "--workers", str(workers), *extra],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    line = proc.stdout.readline()
    if "listening on " not in line:
        proc.kill()
        raise RuntimeError(f"server did not start: {line}{proc.stderr.read()}")
    return proc, line.split("listening on ")[1].split()[0]


def _throughput(target: str, img: np.ndarray, clients: int, seconds: float, shm: bool = False) -> float:
    """Requests/s of ``clients`` concurrent clients (each its own channel): raw RGB8 in and raw
    mask out, or (``shm``) each through its own shared-memory region."""
    from roadtrace.service.client import SegmentClient, segment_request

    counts = [0] * clients
    errors: list[str] = []
    barrier = threading.Barrier(clients + 1)
    box = {}

    def worker(k: int) -> None:
        with SegmentClient(target, timeout=30) as c:
            if shm:
                session = c.shared_memory(*img.shape[:2])
                session.image[...] = img
                req = session.request
            else:
                req = segment_request(img, raw_mask=True)
            try:
                c.stub.Segment(req)  # connect before the clock matters
                barrier.wait()
                box["go"].wait()
                stop = box["stop"]
                while time.perf_counter() < stop:
                    c.stub.Segment(req)
                    counts[k] += 1
            finally:
                if shm:
                    session.close()

    return _run_threads(worker, clients, seconds, counts, errors, barrier, box)


def _direct_throughput(sess, img: np.ndarray, threads: int, seconds: float) -> float:
    counts = [0] * threads
    errors: list[str] = []
    feed = {"image": img[None]}
    barrier = threading.Barrier(threads + 1)
    box = {}

    def worker(k: int) -> None:
        sess.run(["probability", "mask"], feed)
        barrier.wait()
        box["go"].wait()
        stop = box["stop"]
        while time.perf_counter() < stop:
            sess.run(["probability", "mask"], feed)
            counts[k] += 1

    return _run_threads(worker, threads, seconds, counts, errors, barrier, box)


def _run_threads(worker, n, seconds, counts, errors, barrier, box) -> float:
    def guarded(k: int) -> None:
        try:
            worker(k)
        except Exception as e:  # reported, not hidden
            errors.append(repr(e))
            barrier.abort()

    box["go"] = threading.Event()
    threads = [threading.Thread(target=guarded, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    try:
        barrier.wait(timeout=60)
    except threading.BrokenBarrierError:
        pass
    t0 = time.perf_counter()
    box["stop"] = t0 + seconds
    box["go"].set()
    for t in threads:
        t.join()
    if errors:
        raise RuntimeError(f"{len(errors)} errors, first: {errors[0]}")
    return sum(counts) / (time.perf_counter() - t0)


def _server_overhead(target: str, call, n: int = 20) -> float:
    """Mean ms per request the server spends outside session.run, from its own ModelStatistics
    (KServe, as Triton reports them): what the request path costs inside the server, apart
    from the transport and the scheduling of a loaded machine."""
    import tritonclient.grpc as tc

    def snap(t):
        s = t.get_inference_statistics("road_segmentation", as_json=True)["model_stats"][0]["inference_stats"]
        ns = {k: int(s.get(k, {}).get("ns", 0)) for k in ("success", "compute_infer")}
        return ns, int(s.get("success", {}).get("count", 0))

    with tc.InferenceServerClient(target) as t:
        a, na = snap(t)
        for _ in range(n):
            call()
        b, nb = snap(t)
    return ((b["success"] - a["success"]) - (b["compute_infer"] - a["compute_infer"])) / max(1, nb - na) / 1e6


def lraspp_model(path: Path, h: int = 400, w: int = 1224) -> Path | None:
    """The demo's LRASPP-MobileNetV3-Large (random weights) exported under the contract; None
    without torch."""
    try:
        import torch  # noqa: F401
    except ImportError:
        return None
    from roadtrace.export.onnx_export import finalize, torch_to_onnx
    from roadtrace.predictor.models import ContractSegmenter, build_segmenter

    module = ContractSegmenter(build_segmenter("lraspp_mobilenet_v3_large"), 0.5).eval()
    torch_to_onnx(module, path, h, w, True, 17)
    finalize(path, {"roadtrace.input_height": str(h), "roadtrace.input_width": str(w),
                    "roadtrace.threshold": "0.5", "roadtrace.arch": "lraspp_mobilenet_v3_large",
                    "roadtrace.version": "bench"}, h, w, True)
    return path


def _session(model: Path, threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    return ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])


def _image(h: int, w: int) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(0)
    return cv2.resize(rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8), (w, h))


def _interleaved(fns: dict, n: int, warmup: int = 5) -> dict[str, list[float]]:
    """Each fn once per round, the order rotating, n rounds: noise falls on all alike."""
    names = list(fns)
    for _ in range(warmup):
        for k in names:
            fns[k]()
    out = {k: [] for k in names}
    for r in range(n):
        for j in range(len(names)):
            k = names[(r + j) % len(names)]
            t0 = time.perf_counter()
            fns[k]()
            out[k].append((time.perf_counter() - t0) * 1e3)
    return out


def _stop(proc) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()


def run(model: Path | None, threads: int, latency_n: int, throughput_s: float, memory_n: int,
        lraspp: Path | None | bool = True) -> dict:
    import cv2
    import onnxruntime as ort

    from roadtrace.service.client import SegmentClient, segment_request

    tmp = tempfile.TemporaryDirectory(prefix="bench-service-")
    generated = model is None
    if model is None:
        model = contract_model(Path(tmp.name) / "contract_400x1224.onnx")
    sess = _session(model, threads)
    props = sess.get_modelmeta().custom_metadata_map
    h, w = int(props["roadtrace.input_height"]), int(props["roadtrace.input_width"])
    img = _image(h, w)
    png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
    sock = Path(tmp.name) / "segment.sock"
    proc, target = _start_server(model, threads, workers=9, extra=("--unix-socket", str(sock)))
    bare_proc, bare_target = _start_server(model, threads, workers=9, bare=True)
    try:
        with SegmentClient(target, timeout=30) as c, c.shared_memory(h, w) as shm, \
                SegmentClient(bare_target, timeout=30) as bare, SegmentClient(f"unix:{sock}", timeout=30) as uc, \
                uc.shared_memory(h, w) as ushm:
            direct_mask = sess.run(["mask"], {"image": img[None]})[0][0] != 0
            if not np.array_equal(c.segment(img, raw_mask=True).mask, direct_mask):
                raise RuntimeError("the service's mask differs from the direct run")
            if not np.array_equal(shm.segment(img).mask, direct_mask):
                raise RuntimeError("the service's shared-memory mask differs from the direct run")
            if not np.array_equal(bare.segment(img, raw_mask=True).mask, direct_mask):
                raise RuntimeError("the bare server's mask differs from the direct run")
            raw_req = segment_request(img, raw_mask=True)
            png_req = segment_request(png)
            feed = {"image": img[None]}

            def via_shm():
                shm.image[...] = img  # the client's copy of a new frame into the region
                c.stub.Segment(shm.request, timeout=30)
                return shm.mask.copy()

            def via_shm_unix():
                ushm.image[...] = img
                uc.stub.Segment(ushm.request, timeout=30)
                return ushm.mask.copy()

            lat = _interleaved({
                "direct_session_run": lambda: sess.run(["probability", "mask"], feed),
                "segment_raw": lambda: c.stub.Segment(raw_req, timeout=30),
                "segment_shm": via_shm,
                "segment_png": lambda: c.stub.Segment(png_req, timeout=30),
                "bare_grpc_raw": lambda: bare.stub.Segment(raw_req, timeout=30),
                "segment_raw_unix": lambda: uc.stub.Segment(raw_req, timeout=30),
                "segment_shm_unix": via_shm_unix,
            }, latency_n)
            server_side = {"segment_raw": _server_overhead(target, lambda: c.stub.Segment(raw_req, timeout=30)),
                           "segment_shm": _server_overhead(target, via_shm),
                           "segment_png": _server_overhead(target, lambda: c.stub.Segment(png_req, timeout=30))}
            direct8 = _direct_throughput(sess, img, 8, throughput_s)
            tput = {str(k): _throughput(target, img, k, throughput_s) for k in (1, 2, 4, 8)}
            tput["8 shm"] = _throughput(target, img, 8, throughput_s, shm=True)
            tput["8 bare"] = _throughput(bare_target, img, 8, throughput_s)
            rss_before = rss_kib(proc.pid)
            for _ in range(memory_n):
                c.stub.Segment(raw_req, timeout=30)
            rss_after = rss_kib(proc.pid)
    finally:
        _stop(proc)
        _stop(bare_proc)
    summary = {k: {"p50_ms": _pct(v, 50), "p99_ms": _pct(v, 99), "min_ms": min(v), "n": len(v)}
               for k, v in lat.items()}
    d50, d99 = summary["direct_session_run"]["p50_ms"], summary["direct_session_run"]["p99_ms"]
    for k in ("segment_raw", "segment_shm", "segment_png", "bare_grpc_raw", "segment_raw_unix", "segment_shm_unix"):
        summary[k]["ratio_p50"] = summary[k]["p50_ms"] / d50
        summary[k]["ratio_p99"] = summary[k]["p99_ms"] / d99
    targets = {
        "raw_overhead_p50_ms": (summary["segment_raw"]["p50_ms"] - d50, "<= 2 ms"),
        "shm_overhead_p50_ms": (summary["segment_shm"]["p50_ms"] - d50, "<= 1 ms"),
        "raw_unix_overhead_p50_ms": (summary["segment_raw_unix"]["p50_ms"] - d50, "<= 2 ms"),
        "shm_unix_overhead_p50_ms": (summary["segment_shm_unix"]["p50_ms"] - d50, "<= 1 ms"),
        # best of n: what the path costs when no other process takes the cores in between
        "raw_overhead_min_ms": (summary["segment_raw"]["min_ms"] - summary["direct_session_run"]["min_ms"], "<= 2 ms"),
        "shm_overhead_min_ms": (summary["segment_shm"]["min_ms"] - summary["direct_session_run"]["min_ms"], "<= 1 ms"),
        "png_ratio_min": (summary["segment_png"]["min_ms"] / summary["direct_session_run"]["min_ms"], "<= 1.3x"),
        "png_ratio_p50": (summary["segment_png"]["ratio_p50"], "<= 1.3x"),
        "clients8_vs_direct8_threads": (tput["8"] / direct8, ">= 0.90"),
        "clients8_shm_vs_direct8_threads": (tput["8 shm"] / direct8, ">= 0.90"),
    }
    b50 = summary["bare_grpc_raw"]["p50_ms"]
    # the floor: what the transport alone adds on this machine, and roadtrace above it
    floor = {
        "bare_grpc_overhead_p50_ms": b50 - d50,
        "raw_above_bare_p50_ms": summary["segment_raw"]["p50_ms"] - b50,
        "shm_vs_bare_p50_ms": summary["segment_shm"]["p50_ms"] - b50,
        "clients8_bare_vs_direct8_threads": tput["8 bare"] / direct8,
        "clients8_vs_bare8": tput["8"] / tput["8 bare"],
        "clients8_shm_vs_bare8": tput["8 shm"] / tput["8 bare"],
    }
    lr = None
    if lraspp:
        lr_path = lraspp if isinstance(lraspp, Path) else lraspp_model(Path(tmp.name) / "lraspp.onnx", h, w)
        if lr_path is not None:
            lr = _lraspp(lr_path, threads, max(10, latency_n // 4))
            targets["lraspp_ratio_p50"] = (lr["ratio_p50"], "<= 1.05x")
            targets["lraspp_ratio_min"] = (lr["ratio_min"], "<= 1.05x")
    tmp.cleanup()
    return {
        "model": f"generated contract model {h}x{w}" if generated else str(model),
        "input": [h, w], "onnxruntime_threads": threads, "cpu_count": os.cpu_count(),
        "platform": platform.platform(), "onnxruntime": ort.__version__,
        "latency": summary, "server_side_overhead_ms": server_side, "floor": floor, "throughput_rps": tput,
        "direct_8_threads_rps": direct8, "lraspp": lr,
        "targets": {k: {"value": v, "target": t} for k, (v, t) in targets.items()},
        "server_rss_kib": {"before": rss_before, "after": rss_after, "requests": memory_n,
                           "growth": rss_after - rss_before},
    }


def _lraspp(model: Path, threads: int, n: int) -> dict:
    """LRASPP served (raw in / raw out) vs its own session.run, interleaved."""
    from roadtrace.service.client import SegmentClient, segment_request

    sess = _session(model, threads)
    props = sess.get_modelmeta().custom_metadata_map
    img = _image(int(props["roadtrace.input_height"]), int(props["roadtrace.input_width"]))
    proc, target = _start_server(model, threads, workers=9)
    try:
        with SegmentClient(target, timeout=120) as c:
            req = segment_request(img, raw_mask=True)
            feed = {"image": img[None]}
            lat = _interleaved({"direct_session_run": lambda: sess.run(["probability", "mask"], feed),
                                "segment_raw": lambda: c.stub.Segment(req, timeout=120)}, n, warmup=2)
    finally:
        _stop(proc)
    d, s = _pct(lat["direct_session_run"], 50), _pct(lat["segment_raw"], 50)
    return {"model": str(model), "direct_p50_ms": d, "segment_raw_p50_ms": s, "ratio_p50": s / d, "n": n,
            "ratio_min": min(lat["segment_raw"]) / min(lat["direct_session_run"])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_service", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, help="ONNX contract model (default: generated 400x1224)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads, server and direct")
    p.add_argument("--latency-n", type=int, default=300)
    p.add_argument("--throughput-s", type=float, default=3.0, help="seconds per client count")
    p.add_argument("--memory-n", type=int, default=2000)
    p.add_argument("--lraspp", type=Path, help="LRASPP contract model (default: exported here if torch is installed)")
    p.add_argument("--no-lraspp", action="store_true", help="skip the LRASPP comparison")
    p.add_argument("--json", type=Path, help="also write the results here")
    a = p.parse_args(argv)
    r = run(a.model, a.threads, a.latency_n, a.throughput_s, a.memory_n,
            lraspp=False if a.no_lraspp else (a.lraspp or True))
    print(f"model: {r['model']}  ({r['cpu_count']} CPUs, onnxruntime {r['onnxruntime']}, "
          f"{r['onnxruntime_threads']} intra-op thread(s))")
    print(f"{'latency':<22}{'min ms':>9}{'p50 ms':>9}{'p99 ms':>9}{'x p50':>8}{'x p99':>8}")
    for k, v in r["latency"].items():
        ratio = f"{v.get('ratio_p50', 1):>8.2f}{v.get('ratio_p99', 1):>8.2f}"
        print(f"{k:<22}{v['min_ms']:>9.2f}{v['p50_ms']:>9.2f}{v['p99_ms']:>9.2f}{ratio}")
    print("inside the server, outside session.run (its ModelStatistics), mean ms per request: " +
          ", ".join(f"{k} {v:.2f}" for k, v in r["server_side_overhead_ms"].items()))
    print("throughput (raw RGB8 in, raw mask out; '8 shm': through shared memory): " +
          ", ".join(f"{k} client(s) {v:.0f} req/s" for k, v in r["throughput_rps"].items()) +
          f"; 8 threads calling session.run: {r['direct_8_threads_rps']:.0f} req/s")
    if r["lraspp"]:
        lr = r["lraspp"]
        print(f"LRASPP-MobileNetV3 (random weights): session.run p50 {lr['direct_p50_ms']:.1f} ms, "
              f"Segment raw p50 {lr['segment_raw_p50_ms']:.1f} ms")
    print("against a bare gRPC + onnxruntime server (bench.bare_server; the transport's floor here): " +
          ", ".join(f"{k} {v:.2f}" for k, v in r["floor"].items()))
    print(f"{'target':<30}{'value':>9}  target")
    for k, v in r["targets"].items():
        print(f"{k:<30}{v['value']:>9.2f}  {v['target']}")
    m = r["server_rss_kib"]
    print(f"server RSS: {m['before'] / 1024:.1f} MiB before, {m['after'] / 1024:.1f} MiB after "
          f"{m['requests']} more requests ({m['growth'] / 1024:+.1f} MiB)")
    if a.json:
        a.json.write_text(json.dumps(r, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
