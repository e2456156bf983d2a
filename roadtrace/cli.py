"""The ``roadtrace`` command line.

Each subcommand lives in the package that owns it and is imported only when that subcommand
runs (architecture invariant 2: ``roadtrace serve segment`` must never import torch).  A
subcommand module provides ``add_arguments(parser)`` and ``run(args) -> int``.  A command whose
extra is not installed (``train`` in a ``[serve]``-only install) says which one in one line and
exits 1 (roadtrace.extras), for ``--help`` too.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable

from . import __version__, extras

# name -> (module, one-line help).  Order is the order of ``roadtrace --help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("roadtrace.datasets.synthetic.cli", "write a synthetic winter sequence with ground truth"),
    "info": ("roadtrace.labeler.layouts.cli", "load a sequence (native, winter or KITTI) and report on it"),
    "autolabel": ("roadtrace.labeler.runner_cli", "autolabel a sequence: labels, soft labels, overlays"),
    "fleet": ("roadtrace.labeler.fleet_cli", "autolabel many sequences on a Ray cluster (local by default)"),
    "evaluate": ("roadtrace.labeler.metrics_cli", "score predicted masks against ground truth"),
    "ablation": ("roadtrace.labeler.ablation", "the paper's Table 1 on a sequence"),
    "train": ("roadtrace.predictor.train_cli", "train a road segmenter on autolabels"),
    "predict": ("roadtrace.predictor.predict_cli", "predict road masks with a checkpoint or ONNX file"),
    "export-onnx": ("roadtrace.export.cli", "export a trained checkpoint to a verified ONNX file"),
    "serve": ("roadtrace.service.cli", "run a gRPC service (segment | autolabel)"),
    "client": ("roadtrace.service.client_cli", "call a running service (segment | autolabel)"),
    "demo": ("roadtrace.demo", "the main job end to end on generated data"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="roadtrace",
        description="Label roads from lidar + camera + GNSS recordings, train and serve a segmenter.",
    )
    parser.add_argument("--version", action="version", version=f"roadtrace {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == only:
            importlib.import_module(module).add_arguments(p)
    return parser


def _guarded(command: str | None, body: Callable[[list[str]], int]) -> int:
    """Run ``body``; a missing extra is one line on stderr and exit status 1, not a traceback.

    ``body`` appends the full command name (``serve autolabel``) to its argument once known.
    """
    name = [command] if command else []
    try:
        if command:
            extras.require(command)  # before the command's module is imported (--help too)
        return body(name)
    except extras.MissingExtra as e:
        print(e, file=sys.stderr)
        return 1
    except ModuleNotFoundError as e:
        text = extras.missing_for_error(name[-1] if name else "", e)
        if text is None:
            raise
        print(text, file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Find the subcommand without importing every module: only its own module is loaded.
    command = next((a for a in argv if not a.startswith("-")), None)
    if command not in COMMANDS:
        command = None

    def body(name: list[str]) -> int:
        parser = build_parser(only=command)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        sub = getattr(args, "service", None)
        if sub and f"{args.command} {sub}" in extras.COMMAND_EXTRAS:
            name.append(f"{args.command} {sub}")
            extras.require(name[-1])
        module = importlib.import_module(COMMANDS[args.command][0])
        return int(module.run(args) or 0)

    return _guarded(command, body)


def export_onnx_main(argv: list[str] | None = None) -> int:
    """The ``export-onnx`` console script: ``roadtrace export-onnx`` under its own name."""
    return _guarded("export-onnx", lambda _name: importlib.import_module("roadtrace.export.cli").main(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
