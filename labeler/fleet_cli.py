"""``roadtrace fleet SRC [SRC ...] --out DIR [--ray [ADDRESS]]``: many sequences on Ray.

Each sequence is labelled into ``DIR/<name>/`` as ``roadtrace autolabel`` would (same files,
same manifest, resumable); ``DIR/fleet.json`` holds the summary.  Without an address a local
Ray instance is started; ``--ray auto`` / ``--ray ray://HOST:10001`` join a cluster.
"""
from __future__ import annotations

import argparse
import json
import sys

from .runner_cli import add_arguments as _autolabel_arguments
from .runner_cli import overrides_from_args

# the settings of `roadtrace autolabel` that determine the labels, shared as they are
_SHARED = ("--params", "--features", "--camera", "--features-checkpoint", "--components", "--no-crf",
           "--overwrite", "--quiet")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", nargs="*", help="sequences: native directories, winter ROOTs (every sequence, "
                                          "or those of --seq), PATH::SEQ for a sequence under any root")
    p.add_argument("--list", dest="list_file", help="a file with one SRC per line (as well as / instead of SRC)")
    p.add_argument("--out", required=True, help="output root: one folder per sequence + fleet.json")
    p.add_argument("--seq", action="append", help="sequence name under winter ROOTs (repeatable)")
    p.add_argument("--ray", nargs="?", const="local", default="local", metavar="ADDRESS",
                   help="Ray to run on: local (default, a local instance), auto, HOST:6379 or ray://HOST:10001")
    p.add_argument("--workers", type=int, help="label actors (default: the cluster's CPUs / --cpus-per-worker)")
    p.add_argument("--cpus-per-worker", type=float, default=1.0, help="CPUs per label actor (its torch threads)")
    p.add_argument("--gpus-per-worker", type=float, default=0.0, help="GPU share of each label actor's own backbone")
    p.add_argument("--backbone-actors", type=int, default=0,
                   help="> 0: the backbone in this many shared actors that batch frames (with --gpus-per-backbone)")
    p.add_argument("--gpus-per-backbone", type=float, default=0.0, help="GPUs per backbone actor")
    p.add_argument("--chunk-frames", type=int, help="frames per chunk (default: about 4 chunks per worker, at most 100)")
    p.add_argument("--retries", type=int, default=3, help="restarts of a dead worker and retries of its chunk")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray instance (default: all)")
    p.add_argument("--object-store-mb", type=int, default=200, help="object store of the local instance (>= 75)")
    p.add_argument("--report-s", type=float, default=5.0, help="seconds between progress lines")
    shared = argparse.ArgumentParser(add_help=False)
    _autolabel_arguments(shared)
    for action in shared._actions:  # the label settings exactly as `roadtrace autolabel` has them
        if action.option_strings and action.option_strings[0] in _SHARED:
            p._add_action(action)


def run(args) -> int:
    from .config import ConfigError
    from .fleet import FleetOptions, expand_sources, output_names, read_source_list, run_fleet
    from .layouts import LayoutError
    from .runner import RunnerError, RunSpec, parse_components

    try:
        srcs = list(args.src) + (read_source_list(args.list_file) if args.list_file else [])
        overrides = overrides_from_args(args)
        components = parse_components(args.components)
        sources = expand_sources(srcs, args.seq)
        names = output_names(sources)
        specs = [RunSpec(source=path, seq=seq, overrides=overrides, components=components, crf=not args.no_crf)
                 for path, seq in sources]
        opt = FleetOptions(address=args.ray, workers=args.workers, cpus_per_worker=args.cpus_per_worker,
                           gpus_per_worker=args.gpus_per_worker, backbone_actors=args.backbone_actors,
                           gpus_per_backbone=args.gpus_per_backbone, chunk_frames=args.chunk_frames,
                           retries=args.retries, overwrite=args.overwrite, progress=not args.quiet,
                           report_s=args.report_s, num_cpus=args.num_cpus, object_store_mb=args.object_store_mb)
        summary = run_fleet(specs, args.out, names, opt)
    except (ConfigError, LayoutError, RunnerError, FileNotFoundError) as e:
        print(f"roadtrace fleet: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 1 if summary["failed"] else 0
