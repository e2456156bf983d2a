"""The predictor's training configuration: the paper's values as defaults.

The paper (Sec. IV, "OURS") trains DeepLabv3 with a ResNet50 backbone on the autolabels only:
Adam, batch size 32, 60 epochs, learning rate 1e-3, input 1224x400 (width x height).  Every
other field is this implementation's choice and says so.  A bad value is rejected by name
(``labeler.config.ConfigError``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from roadtrace.core.device import check_device as _check_device
from roadtrace.core.errors import ConfigError
from roadtrace.core.settings import check_overrides
from roadtrace.labeler.config import plain_dict

def check_device(name: str, value: str) -> str:
    return _check_device(value, name)


@dataclass(frozen=True)
class TrainConfig:
    # --- data -------------------------------------------------------------------------------
    data: tuple[str, ...] = ()  # autolabel output dirs (one per sequence) to train on
    out: str = "run"  # RUN_DIR: best.pt, last.pt, history.json, config.json
    val_data: tuple[str, ...] = ()  # held-out autolabel dirs; empty: the last of `data`
    val_fraction: float = 0.2  # single DIR only: the last block of frames held out
    val_gap: int = 10  # single DIR only: frames dropped between the train and val blocks
    # --- model (paper) ----------------------------------------------------------------------
    arch: str = "deeplabv3_resnet50"
    backbone_weights: str | None = None  # local ImageNet backbone or segmentation weights, or "packaged"
    # --- optimisation (paper: Adam, batch 32, 60 epochs, lr 1e-3) ---------------------------
    epochs: int = 60
    batch_size: int = 32
    lr: float = 1e-3
    lr_schedule: str = "constant"  # constant (the paper) | cosine: down to 5 % of lr over the run's epochs
    weight_decay: float = 0.0
    dice_weight: float = 0.0  # loss = BCE + dice_weight * soft dice (paper: not stated)
    max_steps: int | None = None  # stop after this many optimiser steps in all
    # --- what each pixel teaches (this implementation's; the paper trains on the binary label) -
    label_target: str = "hard"  # hard: the binary autolabel | soft: the fused soft label (soft/)
    ignore_soft: tuple[float, float] | None = None  # (lo, hi): no loss where lo < soft label < hi
    confidence_weight: bool = False  # weight each pixel's loss by |2 x soft label - 1|
    precise_bn: int = 0  # >0: re-estimate BatchNorm statistics on this many batches per epoch
    # None: the weights of the last step are the model.  d in (0, 1): an exponential moving
    # average of the weights (w_ema <- d_t w_ema + (1 - d_t) w after step t, d_t = min(d,
    # (1 + t) / (10 + t)): a warm-up, so a short run is not averaged towards its initial weights)
    # is what is validated and saved (best.pt, last.pt); the raw weights go on training
    # (last.pt keeps both).
    ema_decay: float | None = None
    # --- input (paper: 1224x400) ------------------------------------------------------------
    height: int = 400
    width: int = 1224
    augment: bool = True
    threshold: float = 0.5  # probability above which a pixel is road
    # --- running ----------------------------------------------------------------------------
    device: str = "auto"  # auto | cpu | cuda | cuda:N (core.device)
    workers: int = 2  # data-loader processes (0: load in the main process)
    seed: int = 0
    resume: bool = False  # continue from RUN_DIR/last.pt

    def __post_init__(self):
        for name in ("data", "val_data"):
            v = getattr(self, name)
            if isinstance(v, str):
                v = (v,)
            v = tuple(str(x) for x in v)
            object.__setattr__(self, name, v)
        if isinstance(self.ignore_soft, list):
            object.__setattr__(self, "ignore_soft", tuple(self.ignore_soft))
        _validate(self)

    @property
    def uses_soft(self) -> bool:
        """Whether training reads the fused soft labels (soft/<frame>.png)."""
        return self.label_target == "soft" or self.ignore_soft is not None or self.confidence_weight

    def replace(self, **overrides) -> "TrainConfig":
        return from_mapping(overrides, base=self)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (lists, not tuples): what a checkpoint stores."""
        return plain_dict(self)


LR_SCHEDULES = ("constant", "cosine")
LABEL_TARGETS = ("hard", "soft")
_POSITIVE_INT = ("epochs", "batch_size", "height", "width")
_NON_NEGATIVE_INT = ("val_gap", "workers", "seed", "precise_bn")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _validate(cfg: TrainConfig) -> None:
    from .models import ARCHS, PACKAGED, has_packaged_weights  # local import: models imports torch

    if not cfg.data:
        raise ConfigError("data: at least one autolabel directory is required")
    if cfg.arch not in ARCHS:
        raise ConfigError(f"arch: unknown architecture {cfg.arch!r} (known: {', '.join(ARCHS)})")
    if cfg.backbone_weights == PACKAGED and not has_packaged_weights(cfg.arch):
        raise ConfigError(f"backbone_weights: 'packaged' needs an arch whose backbone weights ship in a "
                          f"package (efficientnet_lite0 archs), not {cfg.arch}; pass a local file")
    for name in _POSITIVE_INT:
        v = getattr(cfg, name)
        if not _is_int(v) or v <= 0:
            raise ConfigError(f"{name}: must be a positive integer, got {v!r}")
    for name in _NON_NEGATIVE_INT:
        v = getattr(cfg, name)
        if not _is_int(v) or v < 0:
            raise ConfigError(f"{name}: must be a non-negative integer, got {v!r}")
    if cfg.height < 32 or cfg.width < 32:
        raise ConfigError(f"height/width: must be at least 32 pixels, got {cfg.height}x{cfg.width}")
    if cfg.max_steps is not None and (not _is_int(cfg.max_steps) or cfg.max_steps <= 0):
        raise ConfigError(f"max_steps: must be a positive integer or None, got {cfg.max_steps!r}")
    for name in ("lr", "weight_decay", "dice_weight", "val_fraction", "threshold"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{name}: must be a finite number, got {v!r}")
    if not cfg.lr > 0:
        raise ConfigError(f"lr: must be > 0, got {cfg.lr}")
    if cfg.weight_decay < 0:
        raise ConfigError(f"weight_decay: must be >= 0, got {cfg.weight_decay}")
    if cfg.dice_weight < 0:
        raise ConfigError(f"dice_weight: must be >= 0, got {cfg.dice_weight}")
    if not 0 < cfg.val_fraction < 1:
        raise ConfigError(f"val_fraction: must lie in (0, 1), got {cfg.val_fraction}")
    if not 0 < cfg.threshold < 1:
        raise ConfigError(f"threshold: must lie in (0, 1), got {cfg.threshold}")
    check_device("device", cfg.device)
    if cfg.ema_decay is not None and (isinstance(cfg.ema_decay, bool) or not isinstance(cfg.ema_decay, (int, float))
                                      or not 0 < cfg.ema_decay < 1):
        raise ConfigError(f"ema_decay: must lie in (0, 1) or be null, got {cfg.ema_decay!r}")
    if cfg.lr_schedule not in LR_SCHEDULES:
        raise ConfigError(f"lr_schedule: must be one of {', '.join(LR_SCHEDULES)}, got {cfg.lr_schedule!r}")
    if cfg.label_target not in LABEL_TARGETS:
        raise ConfigError(f"label_target: must be one of {', '.join(LABEL_TARGETS)}, got {cfg.label_target!r}")
    if cfg.ignore_soft is not None:
        band = cfg.ignore_soft
        if (not isinstance(band, tuple) or len(band) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in band)
                or not 0 <= band[0] < band[1] <= 1):
            raise ConfigError(f"ignore_soft: must be (lo, hi) with 0 <= lo < hi <= 1, or None; got {band!r}")
    for name in ("augment", "resume", "confidence_weight"):
        if not isinstance(getattr(cfg, name), bool):
            raise ConfigError(f"{name}: expected true/false, got {getattr(cfg, name)!r}")
    overlap = set(cfg.data) & set(cfg.val_data)
    if overlap:
        raise ConfigError(f"val_data: {sorted(overlap)[0]} is also in data (validation is by sequence)")


def from_mapping(params: Mapping[str, Any], base: TrainConfig | None = None) -> TrainConfig:
    """Override ``base`` (default: the paper's values) with a flat mapping; unknown keys fail."""
    values = check_overrides(params, TrainConfig, "training parameter")
    for key in ("data", "val_data"):
        if key in values and values[key] is not None and not isinstance(values[key], (list, tuple, str)):
            raise ConfigError(f"{key}: expected a list of directories, got {values[key]!r}")
        if key in values and values[key] is None:
            values[key] = ()
    if base is None:
        return TrainConfig(**values)
    return dataclasses.replace(base, **values)
