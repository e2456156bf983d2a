"""``roadtrace client segment|autolabel``: call a running service and write what it returns.

* ``segment IMAGE ... --target HOST:PORT --out DIR`` streams the images (as their file bytes)
  and writes ``DIR/<stem>.png`` masks (0 / 255).
* ``autolabel SRC [--seq NAME] --target HOST:PORT --out DIR`` reads the sequence with
  ``roadtrace.labeler.layouts.open_sequence``, streams its frames and writes ``DIR/labels/<frame>.png``
  (0 / 255) and ``DIR/soft/<frame>.png`` (0..255).
Exit status: 0 all done, 1 some item or the call failed, 2 bad arguments.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .config import ConfigError, read_token


def _common(p: argparse.ArgumentParser, port: int, timeout: float | None) -> None:
    p.add_argument("--target", default=f"127.0.0.1:{port}", help=f"HOST:PORT (default 127.0.0.1:{port})")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--timeout", type=float, default=timeout,
                   help=f"deadline of the whole call, seconds (default {timeout or 'none'})")
    p.add_argument("--token-file", help="bearer token file (else $ROADTRACE_TOKEN if set)")
    p.add_argument("--tls-ca", help="PEM root certificate of the server (enables TLS)")
    p.add_argument("--tls", action="store_true", help="TLS with the system's root certificates")
    p.add_argument("--server-name", help="TLS name to verify instead of the target's host")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="service", metavar="SERVICE", required=True)
    seg = sub.add_parser("segment", help="segment images with a running segment service")
    seg.add_argument("images", nargs="+", type=Path, help="JPEG/PNG files")
    _common(seg, 50051, 600.0)
    al = sub.add_parser("autolabel", help="autolabel a sequence with a running autolabel service")
    al.add_argument("src", type=Path, help="native sequence directory or winter ROOT")
    al.add_argument("--seq", help="sequence name (winter ROOT)")
    al.add_argument("--params", type=Path, help="params file (YAML/JSON) overriding the sequence's")
    _common(al, 50052, None)


def _check_out(out: Path) -> str | None:
    """Why ``--out`` cannot take the results (one line), or None; made before anything is sent."""
    if out.exists() and not out.is_dir():
        return f"--out {out}: exists and is not a directory"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return f"--out {out}: cannot create the directory ({e.strerror})"
    if not os.access(out, os.W_OK | os.X_OK):
        return f"--out {out}: directory is not writable"
    return None


def _write(path: Path, data: bytes) -> None:
    from roadtrace.core.atomic import write_bytes

    write_bytes(path, data)


def _client_kw(args) -> dict:
    return dict(token=read_token(args.token_file), tls_ca=args.tls_ca, tls=args.tls,
                timeout=args.timeout, server_name=args.server_name)


def _segment(args) -> int:
    import grpc

    from .client import SegmentClient

    stems: dict[str, Path] = {}
    for p in args.images:
        if not p.is_file():
            print(f"error: {p}: no such file", file=sys.stderr)
            return 2
        if p.stem in stems:
            print(f"error: {p} and {stems[p.stem]} would both write {p.stem}.png", file=sys.stderr)
            return 2
        stems[p.stem] = p
    if (why := _check_out(args.out)) is not None:
        print(f"error: {why}", file=sys.stderr)
        return 2
    failed = 0
    try:
        with SegmentClient(args.target, **_client_kw(args)) as c:
            for path, res in zip(args.images, c.segment_stream(args.images, ids=[str(p) for p in args.images])):
                if res.error:
                    failed += 1
                    print(f"{path}: {res.error}", file=sys.stderr)
                    continue
                _write(args.out / f"{path.stem}.png", res.response.mask.data)
    except grpc.RpcError as e:
        print(f"error: {e.code().name}: {e.details()}", file=sys.stderr)
        return 1
    except OSError as e:  # --out became unwritable while masks arrived
        print(f"error: --out {args.out}: cannot write {e.filename or ''} ({e.strerror})", file=sys.stderr)
        return 1
    print(f"{len(args.images) - failed} masks written to {args.out}" + (f", {failed} failed" if failed else ""))
    return 1 if failed else 0


def _read_params(path: Path | None) -> dict | None:
    if path is None:
        return None
    from roadtrace.labeler.config import from_mapping

    text = path.read_text()
    if path.suffix.lower() == ".json":
        data = json.loads(text)
    else:
        import yaml

        data = yaml.safe_load(text)
    data = data or {}
    from_mapping(data)  # a bad key or value is named here, before anything is sent
    return data


def _autolabel(args) -> int:
    import grpc

    from roadtrace.core.errors import ConfigError as LabelerConfigError
    from roadtrace.labeler.layouts import open_sequence

    from . import codec
    from .client import AutolabelClient, params_of

    try:
        seq = open_sequence(args.src, args.seq, overrides=_read_params(args.params))
    except (OSError, ValueError) as e:  # LayoutError, ConfigError, JSON/YAML errors are ValueErrors
        print(f"error: {e}", file=sys.stderr)
        return 2
    if seq.config is None:
        print(f"error: {args.src}: the sequence carries no labeler config", file=sys.stderr)
        return 2
    if (why := _check_out(args.out)) is not None:
        print(f"error: {why}", file=sys.stderr)
        return 2
    ok = failed = 0
    sent: list[str] = []
    try:
        with AutolabelClient(args.target, **_client_kw(args)) as c:
            for res in c.label_stream(seq, params=params_of(seq.config), sent=sent):
                name = sent[res.index]  # file names come from what was sent, never from the server
                if res.status != c.pb.FRAME_STATUS_OK:
                    failed += 1
                    print(f"{name}: {c.pb.FrameStatus.Name(res.status)}: {res.message}", file=sys.stderr)
                    continue
                _write(args.out / "labels" / f"{name}.png", codec.png_bytes_of_mask(res.mask))
                _write(args.out / "soft" / f"{name}.png", codec.png_bytes_of_soft(res.soft))
                ok += 1
    except grpc.RpcError as e:
        print(f"error: {e.code().name}: {e.details()}", file=sys.stderr)
        return 1
    except (LabelerConfigError, ValueError, OSError) as e:  # a frame that cannot be read
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{ok} frames labelled into {args.out}" + (f", {failed} failed" if failed else ""))
    return 1 if failed else 0


def run(args: argparse.Namespace) -> int:
    try:
        return _segment(args) if args.service == "segment" else _autolabel(args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
