"""``roadtrace serve segment|autolabel``: run a gRPC service until SIGTERM / SIGINT.

On the signal the server stops taking calls (health NOT_SERVING), lets in-flight calls finish
for ``--grace`` seconds and exits 0.  ``serve segment`` imports onnxruntime and gRPC only.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading

from .config import ConfigError, ServiceConfig, read_config_file, read_token

DEFAULT_PORTS = {"segment": 50051, "autolabel": 50052}
# ServiceConfig fields whose flag has another name (the rest: the same name, dashes for underscores).
_FLAG_OF = {"max_message_bytes": "max_message_mb", "grace_s": "grace", "token": "token_file",
            "reflection": "no_reflection", "kserve": "no_kserve", "crf": "no_crf"}


class _Default:
    """An option left at its default (so a --config file may set it; flags win)."""

    def __init__(self, value):
        self.value = value

    def __repr__(self) -> str:
        return repr(self.value)


def _mark_defaults(parser: argparse.ArgumentParser) -> None:
    for action in parser._actions:
        if action.option_strings and action.dest != "help" and not isinstance(action.default, _Default):
            action.default = _Default(action.default)


def _plain(args: argparse.Namespace) -> tuple[argparse.Namespace, set[str]]:
    """(args with defaults unwrapped, the dests given on the command line)."""
    out, given = argparse.Namespace(), set()
    for k, v in vars(args).items():
        if isinstance(v, _Default):
            setattr(out, k, v.value)
        else:
            setattr(out, k, v)
            given.add(k)
    return out, given


def _common(p: argparse.ArgumentParser, kind: str) -> None:
    d = ServiceConfig()
    p.add_argument("--host", default=d.host, help=f"bind address (default {d.host})")
    p.add_argument("--port", type=int, default=DEFAULT_PORTS[kind],
                   help=f"port (default {DEFAULT_PORTS[kind]}; 0 = an ephemeral port, printed on start)")
    p.add_argument("--unix-socket", default=None, metavar="PATH",
                   help="also listen on this Unix domain socket (clients on this host connect to unix:PATH)")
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
    p.add_argument("--max-streams", type=int, default=None,
                   help="open streams at once (default workers // 2; always < --workers)")
    p.add_argument("--stream-idle-s", type=float, default=d.stream_idle_s,
                   help="end a stream that neither sends nor reads for this long, s")
    p.add_argument("--metrics-port", type=int, default=None,
                   help="serve Prometheus /metrics on this port of --host (default: off)")
    p.add_argument("--config", help="a server config file (YAML/JSON, ServiceConfig setting names); "
                                    "flags given on the command line win")
    p.add_argument("--log-json", action="store_true", help="log one JSON object per line")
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
    al.add_argument("--label-workers", type=int, default=ServiceConfig().label_workers,
                    help="worker processes labelling frames (each loads the backbone once)")
    al.add_argument("--ray", dest="ray_address", metavar="ADDRESS",
                    help="label large batches on Ray: local (start one here), auto or ray://HOST:10001")
    al.add_argument("--ray-min-frames", type=int, default=ServiceConfig().ray_min_frames,
                    help="AutolabelBatch calls with at least this many frames go to Ray")
    al.add_argument("--ray-workers", type=int, default=ServiceConfig().ray_workers, help="label actors on Ray")
    _common(al, "autolabel")
    _mark_defaults(seg)
    _mark_defaults(al)


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    """Defaults, then the --config file, then the flags given on the command line."""
    args, given = _plain(args)
    g = lambda name, default=None: getattr(args, name, default)  # noqa: E731
    kw = dict(
        host=args.host, port=args.port, workers=args.workers, max_concurrent_rpcs=args.max_concurrent_rpcs,
        max_message_bytes=int(args.max_message_mb * 2**20), grace_s=args.grace,
        tls_cert=args.tls_cert, tls_key=args.tls_key,
        reflection=not args.no_reflection, max_streams=g("max_streams"),
        stream_idle_s=g("stream_idle_s", ServiceConfig().stream_idle_s), metrics_port=g("metrics_port"),
        log_json=bool(g("log_json", False)), unix_socket=g("unix_socket"),
    )
    if args.service == "segment":
        kw.update(model=args.model, providers=tuple(args.providers), threads=args.threads,
                  kserve=not args.no_kserve, kserve_model_name=args.kserve_model_name)
    else:
        kw.update(params=args.params, features=args.features, components=tuple(args.components),
                  crf=not args.no_crf, label_workers=g("label_workers", ServiceConfig().label_workers),
                  ray_address=g("ray_address"), ray_min_frames=g("ray_min_frames", ServiceConfig().ray_min_frames),
                  ray_workers=g("ray_workers", ServiceConfig().ray_workers))
    token_file = args.token_file
    if g("config"):
        for key, value in read_config_file(args.config).items():
            if _FLAG_OF.get(key, key) in given:
                continue  # the command line wins
            if key == "token_file":
                token_file = value if "token_file" not in given else token_file
            elif key in ("providers", "components") and isinstance(value, list):
                kw[key] = tuple(value)
            else:
                kw[key] = value
    kw["token"] = read_token(token_file)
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
    from . import logs, server
    from .model import ModelError

    plain, _ = _plain(args)
    try:
        cfg = config_from_args(args)
        logs.configure(bool(plain.verbose), cfg.log_json)
        if plain.service == "segment":
            running = server.serve_segment(cfg)
        else:
            running = server.serve_autolabel(cfg)
    except (ConfigError, ModelError) as e:
        print(f"roadtrace serve {plain.service}: {e}", file=sys.stderr)
        return 2
    scheme = "TLS" if cfg.tls else "plaintext"
    metrics = f"; metrics on port {running.metrics_port}" if running.metrics_port is not None else ""
    uds = f" and unix:{running.unix_socket}" if running.unix_socket else ""
    print(f"roadtrace serve {plain.service}: listening on {running.address}{uds} ({scheme}; "
          f"{', '.join(running.services)}{metrics})", flush=True)
    return serve_until_signal(running, cfg.grace_s)
