"""``roadtrace train``: train a road segmenter on autolabel directories.

Defaults are the paper's (deeplabv3_resnet50, Adam, batch 32, 60 epochs, lr 1e-3, 1224x400).
With ``--resume`` the run continues from RUN_DIR/last.pt with the config stored there; any
option given on the command line overrides it (e.g. ``--epochs 80`` to train longer).
"""
from __future__ import annotations

import argparse
import json
import sys

# CLI flag -> TrainConfig field
_FIELDS = {
    "data": "data", "out": "out", "val_data": "val_data", "arch": "arch", "epochs": "epochs",
    "batch_size": "batch_size", "lr": "lr", "lr_schedule": "lr_schedule", "height": "height", "width": "width",
    "backbone_weights": "backbone_weights", "device": "device", "max_steps": "max_steps",
    "workers": "workers", "seed": "seed", "dice_weight": "dice_weight",
    "val_fraction": "val_fraction", "val_gap": "val_gap", "weight_decay": "weight_decay",
    "threshold": "threshold", "precise_bn": "precise_bn", "label_target": "label_target",
    "ignore_soft": "ignore_soft", "ema_decay": "ema_decay",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dataclasses import fields
    from types import SimpleNamespace

    from .config import TrainConfig
    from .models import ARCHS

    d = SimpleNamespace(**{f.name: f.default for f in fields(TrainConfig)})
    a = parser.add_argument
    a("--data", nargs="+", metavar="DIR", help="autolabel output dirs, one per sequence (required unless --resume)")
    a("--out", required=True, metavar="RUN_DIR", help="run directory: best.pt, last.pt, history.json")
    a("--val-data", nargs="+", metavar="DIR",
      help="held-out autolabel dirs for validation (default: the last --data DIR; a single DIR is "
           "split into contiguous train / gap / validation blocks)")
    a("--arch", choices=list(ARCHS), help=f"architecture (default {d.arch})")
    a("--epochs", type=int, help=f"epochs (default {d.epochs})")
    a("--batch-size", type=int, help=f"batch size (default {d.batch_size})")
    a("--lr", type=float, help=f"Adam learning rate (default {d.lr})")
    a("--lr-schedule", choices=("constant", "cosine"),
      help="constant (default, the paper) or cosine: the rate falls to 5 %% of --lr by the last epoch")
    a("--height", type=int, help=f"input height (default {d.height})")
    a("--width", type=int, help=f"input width (default {d.width})")
    a("--backbone-weights", metavar="FILE",
      help="local weights: a torchvision resnet50 / mobilenet_v3_large or an efficientnet-lite0 ImageNet "
           "state_dict, or a segmentation checkpoint; 'packaged': the ImageNet file an installed package "
           "ships (efficientnet_lite0 archs)")
    a("--device", help="auto | cpu | cuda | cuda:N (default auto)")
    a("--max-steps", type=int, help="stop after this many optimiser steps in all")
    a("--workers", type=int, help=f"data-loader processes (default {d.workers})")
    a("--seed", type=int, help=f"random seed (default {d.seed})")
    a("--dice-weight", type=float, help="add this weight x soft dice to the BCE loss (default 0)")
    a("--val-fraction", type=float, help=f"single DIR: fraction held out at its end (default {d.val_fraction})")
    a("--val-gap", type=int, help=f"single DIR: frames dropped between train and val (default {d.val_gap})")
    a("--weight-decay", type=float, help="Adam weight decay (default 0)")
    a("--threshold", type=float, help="road probability threshold (default 0.5)")
    a("--precise-bn", type=int, metavar="N",
      help="after each epoch re-estimate BatchNorm statistics on N training batches (default 0: off)")
    a("--ema-decay", type=float, metavar="D",
      help="validate and save an exponential moving average of the weights (D per step, e.g. 0.9; default off)")
    a("--label-target", choices=("hard", "soft"),
      help="BCE target: the binary autolabel (hard, default) or the fused soft label (soft/)")
    a("--ignore-soft", type=float, nargs=2, metavar=("LO", "HI"),
      help="no loss on pixels whose fused soft label lies strictly between LO and HI (e.g. 0.3 0.7)")
    a("--confidence-weight", action="store_true", help="weight each pixel's loss by |2 x soft label - 1|")
    a("--no-augment", action="store_true", help="train without augmentation")
    a("--resume", action="store_true", help="continue RUN_DIR/last.pt")
    a("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from roadtrace.core.errors import ConfigError

    from .checkpoint import CheckpointError
    from .data import DataError
    from .models import WeightsError

    try:
        summary = _run(args)
    except (ConfigError, DataError, CheckpointError, WeightsError) as e:
        print(f"roadtrace train: error: {e}", file=sys.stderr)
        return 2
    best = summary["best_val_iou"]
    print(json.dumps({k: v for k, v in summary.items() if k != "history"}
                     | {"best_val_iou": None if best == float("-inf") else best}, indent=2))
    return 0


def _run(args: argparse.Namespace) -> dict:
    from roadtrace.core.errors import ConfigError

    from .config import from_mapping
    from .train import config_for_resume, train

    overrides = {f: getattr(args, k) for k, f in _FIELDS.items() if getattr(args, k, None) is not None}
    if getattr(args, "no_augment", False):
        overrides["augment"] = False
    if getattr(args, "confidence_weight", False):
        overrides["confidence_weight"] = True
    if args.resume:
        overrides.pop("out", None)
        config = config_for_resume(args.out, **overrides)
    else:
        if not overrides.get("data"):
            raise ConfigError("data: --data DIR [DIR ...] is required (unless --resume)")
        config = from_mapping(overrides)
    return train(config, progress=not getattr(args, "quiet", False))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="roadtrace train", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
