"""``roadtrace demo --out DIR``: the main job end to end, on data it generates.

1. synthesize a countryside and a suburb sequence (training) and one held-out sequence of each;
2. autolabel the training sequences (labels, soft labels, overlays);
3. the ablation table (paper Table 1) on them, against their ground truth;
4. train a small embedded segmenter on the autolabels alone;
5. export it to a verified ONNX file;
6. start the segment service, stream the held-out frames through it with the client;
7. the predictor's IoU on the held-out frames against ground truth, and its latency; stop.

Every step is the real command (``roadtrace synth``, ``autolabel``, ``ablation``, ``train``,
``export-onnx``, ``serve segment``), run as a subprocess so its progress shows; every output
lands under DIR.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

SCENES = {  # name -> (scene, seed); seeds not used for tuning anything
    "countryside": ("countryside", 501),
    "suburb": ("suburb", 502),
    "heldout-countryside": ("countryside", 601),
    "heldout-suburb": ("suburb", 602),
}


# The demo's training settings besides arch / epochs / size (TrainConfig fields); the predictor
# report (bench/predictor_report.py) trains with the same ones.
TRAIN_SETTINGS = {"batch_size": 8, "precise_bn": 4}
# The embedded segmenter the demo trains: LR-ASPP on EfficientNet-Lite0, from the ImageNet
# weights its package ships (the MobileNetV3 archs have none here and train from random weights:
# 89.5 against 95.3 on the predictor report's held-out frames, docs/camera-tuning.md).
EMBEDDED_ARCH = "lraspp_efficientnet_lite0"
# Its training and inference size (width, height): 816x272, two thirds of the camera's 1224x400.
# At 612x200 the predictor report's held-out frames gave 94.1 against autolabels at 95.9 (parked
# cars -3.7); at 816x272 95.5 / 95.1 on two seeds (every family within 1.3), for 1.7x the training time
# (docs/camera-tuning.md "The predictor's training size").
EMBEDDED_SIZE = (816, 272)


def backbone_weights_for(arch: str, choice: str) -> str | None:
    """``--backbone-weights`` as TrainConfig takes it: "auto" is "packaged" for an arch whose
    ImageNet weights ship in a package and no weights (random initialisation) otherwise;
    "none" is random initialisation; anything else is passed on (a file, or "packaged")."""
    if choice == "none":
        return None
    if choice != "auto":
        return choice
    from roadtrace.predictor.models import PACKAGED, has_packaged_weights

    return PACKAGED if has_packaged_weights(arch) else None


def synthesize_scenes(data: Path, scenes: dict[str, tuple[str, int, int]], every: float,
                      size: list[str]) -> None:
    """``roadtrace synth`` DATA/NAME for each NAME -> (scene family, seed, frames) not there yet;
    ``size`` is ["--width", W, "--height", H]."""
    for name, (scene, seed, n) in scenes.items():
        if not (data / name / "sequence.json").is_file():
            _run(["synth", str(data / name), "--family", scene, "--frames", str(n), "--seed", str(seed),
                  "--every", str(every), "--name", name, *size])


def autolabel_sequences(data: Path, labels: Path, names: list[str], workers: int,
                        params: Path | None = None) -> None:
    """``roadtrace autolabel`` DATA/NAME into LABELS/NAME (default configuration, or a params
    file's over it; resumes)."""
    extra = ["--params", str(params)] if params is not None else []
    for name in names:
        _run(["autolabel", str(data / name), "--out", str(labels / name), "--workers", str(workers), *extra])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo-out", help="folder for every output (default demo-out)")
    p.add_argument("--frames", type=int, default=16, help="frames per training sequence (default 16)")
    p.add_argument("--heldout-frames", type=int, default=6, help="frames per held-out sequence (default 6)")
    p.add_argument("--every", type=float, default=6.0, help="metres between frames (default 6)")
    p.add_argument("--arch", default=EMBEDDED_ARCH, help=f"segmenter to train (default {EMBEDDED_ARCH})")
    p.add_argument("--backbone-weights", default="auto", metavar="FILE|auto|packaged|none",
                   help="the segmenter's initial backbone weights (default auto: the packaged ImageNet "
                        "weights when the arch has them, else random)")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--height", type=int, default=EMBEDDED_SIZE[1],
                   help=f"training/inference height (default {EMBEDDED_SIZE[1]})")
    p.add_argument("--width", type=int, default=EMBEDDED_SIZE[0],
                   help=f"training/inference width (default {EMBEDDED_SIZE[0]})")
    p.add_argument("--workers", type=int, default=1, help="autolabel worker processes")
    p.add_argument("--small", action="store_true", help="a tiny run (smaller images, fewer frames) for smoke tests")


def _step(n: int, text: str) -> None:
    print(f"\n=== [{n}/7] {text}", flush=True)


def _run(cmd: list[str], log: Path | None = None) -> str:
    """Run a roadtrace command; its progress goes to the terminal; returns its stdout."""
    full = [sys.executable, "-m", "roadtrace.cli", *cmd]
    print("$ roadtrace " + " ".join(cmd), flush=True)
    r = subprocess.run(full, stdout=subprocess.PIPE, text=True, env=_env())
    if log is not None:
        log.write_text(r.stdout)
    if r.returncode != 0:
        sys.stdout.write(r.stdout)
        raise SystemExit(f"demo: `roadtrace {cmd[0]}` failed with exit code {r.returncode}")
    return r.stdout


def _env() -> dict:
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(target: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    deadline = time.time() + timeout
    with grpc.insecure_channel(target) as ch:
        stub = health_pb2_grpc.HealthStub(ch)
        while time.time() < deadline:
            if proc.poll() is not None:
                raise SystemExit(f"demo: the segment service exited with code {proc.returncode}")
            try:
                if stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=1).status == 1:
                    return
            except grpc.RpcError:
                time.sleep(0.3)
    raise SystemExit("demo: the segment service did not become ready in time")


def _stream_heldout(target: str, seqs: list[Path], out: Path) -> dict:
    """Stream held-out frames through SegmentStream; unary Segment for latency."""
    import numpy as np

    from roadtrace.core import atomic
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.metrics import Confusion, confusion
    from roadtrace.service.client import SegmentClient

    total = Confusion(0, 0, 0)
    lat = []
    n = 0
    with SegmentClient(target, timeout=30) as c:
        for sd in seqs:
            seq = open_sequence(sd)
            frames = list(seq)
            pngs = [atomic.encode_png(f.image) for f in frames]
            t0 = time.perf_counter()
            results = list(c.segment_stream(pngs, ids=[f.name for f in frames]))
            stream_s = time.perf_counter() - t0
            for f, res in zip(frames, results):
                if res.error:
                    raise SystemExit(f"demo: frame {f.name}: {res.error}")
                atomic.write_bytes(out / seq.name / f"{f.name}.png", res.response.mask.data)
                mask = atomic.read_mask(out / seq.name / f"{f.name}.png")
                total = total + confusion(mask, f.gt_mask)
                n += 1
            for png in pngs:  # request-response latency, one frame at a time
                t0 = time.perf_counter()
                c.segment(png)
                lat.append(1000 * (time.perf_counter() - t0))
            print(f"  {seq.name}: {len(frames)} frames streamed in {stream_s:.2f} s", flush=True)
    lat = np.asarray(lat)
    return {"frames": n, **total.scores(), "latency_ms_p50": float(np.percentile(lat, 50)),
            "latency_ms_p99": float(np.percentile(lat, 99))}


def run(args) -> int:
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    frames, held, every = args.frames, args.heldout_frames, args.every
    size = ["--width", "1224", "--height", "400"]
    train_hw = ["--height", str(args.height), "--width", str(args.width)]
    epochs = args.epochs
    if args.small:
        frames, held, epochs = 4, 2, 2
        size = ["--width", "408", "--height", "136"]
        train_hw = ["--height", "96", "--width", "288"]
    data, labels = out / "data", out / "labels"

    _step(1, "synthesize winter sequences")
    synthesize_scenes(data, {name: (scene, seed, held if name.startswith("heldout") else frames)
                             for name, (scene, seed) in SCENES.items()}, every, size)
    train_names = [n for n in SCENES if not n.startswith("heldout")]

    held_names = [n for n in SCENES if n.startswith("heldout")]

    _step(2, "autolabel every sequence (no human labels)")
    autolabel_sequences(data, labels, train_names + held_names, args.workers)

    _step(3, "ablation (paper Table 1) against the synthetic ground truth")
    tables = {}
    for name in train_names:
        print(_run(["ablation", str(data / name), "--out", str(out / "ablation" / name), "--quiet"]), flush=True)
        tables[name] = json.loads((out / "ablation" / name / "ablation.json").read_text())
    for name in train_names + held_names:
        _run(["evaluate", str(labels / name), str(data / name), "--json", str(out / "ablation" / f"{name}-autolabel.json")])

    # The predictor learns from the training sequences' autolabels only.  The held-out
    # sequences' autolabels are its validation set, a monitor only: the model served is the
    # last epoch's (last.pt), since best.pt is picked on the held-out ground truth it is scored on.
    _step(4, f"train {args.arch} on the autolabels ({epochs} epochs)")
    run_dir = out / "run"
    if not (run_dir / "last.pt").is_file():
        weights = backbone_weights_for(args.arch, args.backbone_weights)
        _run(["train", "--data", *[str(labels / n) for n in train_names],
              "--val-data", *[str(labels / n) for n in held_names], "--out", str(run_dir),
              "--arch", args.arch, "--epochs", str(epochs), "--batch-size", str(TRAIN_SETTINGS["batch_size"]),
              *train_hw, "--precise-bn", str(TRAIN_SETTINGS["precise_bn"]),
              *(["--backbone-weights", weights] if weights else [])], log=out / "train.log")
    print((out / "train.log").read_text()[-600:] if (out / "train.log").is_file() else "", flush=True)

    _step(5, "export to ONNX (verified against torch)")
    model = out / "model.onnx"
    _run(["export-onnx", str(run_dir / "last.pt"), "--out", str(model),
          "--verify-data", str(data / "heldout-suburb")], log=out / "roadtrace.export.json")

    _step(6, "start the segment service and stream the held-out frames through it")
    port = _free_port()
    target = f"127.0.0.1:{port}"
    log = open(out / "roadtrace.service.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "roadtrace.cli", "serve", "segment", "--model", str(model),
                             "--port", str(port)], stdout=log, stderr=subprocess.STDOUT, env=_env())
    try:
        _wait_ready(target, proc)
        print(f"  service ready on {target}", flush=True)
        result = _stream_heldout(target, [data / n for n in held_names], out / "stream")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()

    _step(7, "results")
    scored = {n: json.loads((out / "ablation" / f"{n}-autolabel.json").read_text()) for n in train_names + held_names}
    from roadtrace.core.metrics import Confusion

    held_auto = sum((Confusion(scored[n]["tp"], scored[n]["fp"], scored[n]["fn"]) for n in held_names),
                    Confusion(0, 0, 0))
    held_auto_iou = held_auto.scores()["iou"]
    summary = {
        "autolabel_iou": {n: scored[n]["iou"] for n in train_names},
        "autolabel_heldout_iou": held_auto_iou,
        "ablation": {n: {row: round(v["iou"], 4) for row, v in t["rows"].items()} for n, t in tables.items()},
        "predictor_heldout": result,
        "service_stopped_cleanly": proc.returncode == 0,
        "minutes": round((time.time() - t_start) / 60, 2),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    for n, v in summary["autolabel_iou"].items():
        print(f"autolabel IoU on {n}: {100 * v:.1f}")
    print(f"predictor ({args.arch}, trained on autolabels only) on {result['frames']} held-out frames: "
          f"IoU {100 * result['iou']:.1f}  PRE {100 * result['precision']:.1f}  REC {100 * result['recall']:.1f}"
          f"  (the autolabels of the same frames: IoU {100 * held_auto_iou:.1f})")
    print(f"service latency per frame: p50 {result['latency_ms_p50']:.1f} ms, p99 {result['latency_ms_p99']:.1f} ms")
    print(f"everything is in {out} (overlays: {labels}/*/overlays/); {summary['minutes']} min")
    return 0 if summary["service_stopped_cleanly"] else 1
