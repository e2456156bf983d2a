"""Segmenter checkpoints: plain data only, so ``torch.load(weights_only=True)`` reads them.

A checkpoint is a dict::

    {"format": "roadtrace-segmenter", "version": 1, "arch": str,
     "config": TrainConfig.to_dict(), "state_dict": {name: tensor} (torchvision model keys),
     "epoch": int (0-based, the last finished epoch), "metrics": {name: float | str | None},
     "trained_on": [{"dir", "source", "seq", "frames"}], "input_size": {"height", "width"}}

``last.pt`` adds ``optimizer`` (Adam's state_dict), ``history`` (the per-epoch log),
``best_metric`` and ``global_step`` for resuming.  No custom class is pickled.
"""
from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any, Mapping

import torch

from roadtrace.core import atomic

from .models import ARCHS, RoadSegmenter, build_segmenter

FORMAT = "roadtrace-segmenter"
VERSION = 1
REQUIRED = ("format", "version", "arch", "config", "state_dict", "epoch", "metrics", "trained_on", "input_size")


class CheckpointError(ValueError):
    """A file is not a (usable) roadtrace segmenter checkpoint; the message says why."""


def _plain_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        if isinstance(v, bool) or v is None or isinstance(v, str):
            out[str(k)] = v
        elif isinstance(v, (int, float)):
            out[str(k)] = float(v) if isinstance(v, float) or not float(v).is_integer() else int(v)
        elif isinstance(v, torch.Tensor) and v.numel() == 1:
            out[str(k)] = float(v)
        elif hasattr(v, "item"):  # numpy scalars
            out[str(k)] = v.item()
        else:
            raise CheckpointError(f"metrics.{k}: not a plain number or string ({type(v).__name__})")
    return out


def make_checkpoint(
    seg: RoadSegmenter,
    *,
    config: Mapping[str, Any],
    epoch: int,
    metrics: Mapping[str, Any],
    trained_on: list[Mapping[str, Any]],
    input_size: tuple[int, int],
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    ckpt = {
        "format": FORMAT,
        "version": VERSION,
        "arch": seg.arch,
        "config": dict(config),
        "state_dict": {k: v.detach().cpu().clone() for k, v in seg.net.state_dict().items()},
        "epoch": int(epoch),
        "metrics": _plain_metrics(metrics),
        "trained_on": [dict(t) for t in trained_on],
        "input_size": {"height": int(input_size[0]), "width": int(input_size[1])},
    }
    if extra:
        ckpt.update(extra)
    return ckpt


def save_checkpoint(path: str | Path, ckpt: Mapping[str, Any]) -> Path:
    """Write atomically (temp file + rename): a crash never leaves a half checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(dict(ckpt), buf)
    atomic.write_bytes(path, buf.getvalue())
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and validate a checkpoint; anything else raises CheckpointError naming the problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(
            f"checkpoint {path}: not a readable torch checkpoint ({type(e).__name__}: {str(e)[:200]})"
        ) from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"checkpoint {path}: holds a {type(ckpt).__name__}, not a roadtrace checkpoint")
    if ckpt.get("format") != FORMAT:
        raise CheckpointError(
            f"checkpoint {path}: format is {ckpt.get('format')!r}, expected {FORMAT!r} "
            "(a bare state_dict can be used as --backbone-weights, not here)"
        )
    if ckpt.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {path}: version {ckpt.get('version')!r} is not supported (expected {VERSION})")
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise CheckpointError(f"checkpoint {path}: missing {', '.join(missing)}")
    if ckpt["arch"] not in ARCHS:
        raise CheckpointError(f"checkpoint {path}: unknown arch {ckpt['arch']!r} (known: {', '.join(ARCHS)})")
    size = ckpt["input_size"]
    if not (
        isinstance(size, dict)
        and all(isinstance(size.get(k), int) and size[k] > 0 for k in ("height", "width"))
    ):
        raise CheckpointError(f"checkpoint {path}: input_size must be {{'height': int, 'width': int}}, got {size!r}")
    sd = ckpt["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise CheckpointError(f"checkpoint {path}: state_dict is not a mapping of tensors")
    if not isinstance(ckpt["config"], dict) or not isinstance(ckpt["metrics"], dict):
        raise CheckpointError(f"checkpoint {path}: config and metrics must be dicts")
    ckpt["path"] = str(path)
    return ckpt


def model_from_checkpoint(ckpt: Mapping[str, Any]) -> RoadSegmenter:
    """The segmenter a checkpoint holds, in eval mode on the CPU."""
    seg = build_segmenter(ckpt["arch"])
    try:
        seg.net.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        raise CheckpointError(
            f"checkpoint {ckpt.get('path', '')}: weights do not fit {ckpt['arch']}: "
            + " ".join(line.strip() for line in first[:3])[:400]
        ) from None
    return seg.eval()


def threshold_of(ckpt: Mapping[str, Any]) -> float:
    t = ckpt.get("config", {}).get("threshold", 0.5)
    return float(t) if isinstance(t, (int, float)) and 0 < t < 1 and math.isfinite(t) else 0.5


def trained_on_names(ckpt: Mapping[str, Any]) -> list[str]:
    """The training data as strings (autolabel dirs): what ONNX metadata records."""
    out = []
    for t in ckpt.get("trained_on") or []:
        if isinstance(t, Mapping):
            out.append(str(t.get("dir") or t.get("seq") or t))
        else:
            out.append(str(t))
    return out
