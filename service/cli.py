"""``roadtrace serve segment|autolabel``: run a gRPC service until SIGTERM / SIGINT.

On the signal the server stops taking calls (health NOT_SERVING), lets in-flight calls finish
for ``--grace`` seconds and exits 0.  ``serve segment`` imports onnxruntime and gRPC only.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from .config import ConfigError, ServiceConfig, read_token

DEFAULT_PORTS = {"segment": 50051, "autolabel": 50052}


def _common(p: argparse.ArgumentParser, kind: str) -> None:
    d = ServiceConfig()
    p.add_argument("--host", default=d.host, help=f"bind address (default {d.host})")
    p.add_argument("--port", type=int, default=DEFAULT_PORTS[kind],
                   help=f"port (default {DEFAULT_PORTS[kind]}; 0 = an ephemeral port, printed on start)")
    p.add_argument("--workers", type=int, default=d.workers, help="gRPC worker threads")
    p.add_argument("--max-message-mb", type=float, default=d.max_message_bytes / 2**20,
                   help="largest message sent or received, MiB")
    p.add_argument("--max-concurrent-rpcs", type=int, default=d.max_concurrent_rpcs)
    p.add_argument("--grace", type=float, default=d.grace_s, help="seconds in-flight calls get on shutdown")
    p.add_argument("--tls-cert", help="PEM certificate chain (with --tls-key: serve TLS)")
    p.add_argument("--tls-key", help="PEM private key")
    p.add_argument("--token-file", help="require 'authorization: Bearer <token>' with the token in this "
                                        "file (else $ROADTRACE_TOKEN if set); health stays open")
    p.add_argument("--no-reflection", action="store_true", help="do not serve gRPC reflection")
    p.add_argument("-v", "--verbose", action="store_true")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="service", metavar="SERVICE", required=True)
    seg = sub.add_parser("segment", help="road segmentation on an ONNX model (roadtrace.v1 + KServe v2)")
    seg.add_argument("--model", required=True, help="ONNX file following the segmenter contract")
    seg.add_argument("--providers", nargs="+", default=list(ServiceConfig().providers),
                     help="onnxruntime execution providers, in order of preference")
    seg.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0: its default)")
    seg.add_argument("--no-kserve", action="store_true", help="do not serve inference.GRPCInferenceService")
    seg.add_argument("--kserve-model-name", default=ServiceConfig().kserve_model_name)
    _common(seg, "segment")
    al = sub.add_parser("autolabel", help="the autolabel pipeline (roadtrace.v1.Autolabel)")
    al.add_argument("--params", help="labeler params file (YAML/JSON, the authors' names)")
    al.add_argument("--features", help="camera backbone (labeler registry name), overrides --params")
    al.add_argument("--components", nargs="+", default=list(ServiceConfig().components),
                    help="label components to fuse")
    al.add_argument("--no-crf", action="store_true", help="threshold the fused label at 0.5 instead of the CRF")
    al.add_argument("--ray", dest="ray_address", metavar="ADDRESS",
                    help="label large batches on Ray: local (start one here), auto or ray://HOST:10001")
    al.add_argument("--ray-min-frames", type=int, default=ServiceConfig().ray_min_frames,
                    help="AutolabelBatch calls with at least this many frames go to Ray")
    al.add_argument("--ray-workers", type=int, default=ServiceConfig().ray_workers, help="label actors on Ray")
    _common(al, "autolabel")


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    kw = dict(
        host=args.host, port=args.port, workers=args.workers, max_concurrent_rpcs=args.max_concurrent_rpcs,
        max_message_bytes=int(args.max_message_mb * 2**20), grace_s=args.grace,
        tls_cert=args.tls_cert, tls_key=args.tls_key, token=read_token(args.token_file),
        reflection=not args.no_reflection,
    )
    if args.service == "segment":
        kw.update(model=args.model, providers=tuple(args.providers), threads=args.threads,
                  kserve=not args.no_kserve, kserve_model_name=args.kserve_model_name)
    else:
        kw.update(params=args.params, features=args.features, components=tuple(args.components),
                  crf=not args.no_crf, ray_address=args.ray_address, ray_min_frames=args.ray_min_frames,
                  ray_workers=args.ray_workers)
    return ServiceConfig(**kw)


def serve_until_signal(running, grace: float) -> int:
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        while not stop.wait(0.5):
            pass
        print(f"stopping: refusing new calls, in-flight calls get {grace:g} s", file=sys.stderr, flush=True)
        running.stop(grace)
        print("stopped", file=sys.stderr, flush=True)
        return 0
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from . import server
    from .model import ModelError

    try:
        cfg = config_from_args(args)
        if args.service == "segment":
            running = server.serve_segment(cfg)
        else:
            running = server.serve_autolabel(cfg)
    except (ConfigError, ModelError) as e:
        print(f"roadtrace serve {args.service}: {e}", file=sys.stderr)
        return 2
    scheme = "TLS" if cfg.tls else "plaintext"
    print(f"roadtrace serve {args.service}: listening on {running.target} ({scheme}; "
          f"{', '.join(running.services)})", flush=True)
    return serve_until_signal(running, cfg.grace_s)
