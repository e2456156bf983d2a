"""The export stage's configuration; bad values are rejected by name (``ConfigError``).

Defaults: the checkpoint's own input size (the paper's 1224x400 for a default run), opset 17,
fp32, a static batch of 1, and the verification bounds of the ONNX contract's check: max
|probability difference| <= 1e-4 against torch and >= 99.9 % of mask pixels equal.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from roadtrace.core.errors import ConfigError
from roadtrace.core.settings import check_overrides

PRECISIONS = ("fp32", "fp16", "int8")
MIN_OPSET = 13
MAX_OPSET = 21


@dataclass(frozen=True)
class ExportConfig:
    checkpoint: str = ""  # RUN_DIR/best.pt
    out: str = "model.onnx"
    height: int | None = None  # None: the checkpoint's input size
    width: int | None = None
    dynamic_batch: bool = False  # symbolic batch dimension N (default: N = 1)
    precision: str = "fp32"  # fp32 | fp16 | int8
    threshold: float | None = None  # None: the checkpoint's (0.5)
    opset: int = 17
    calibration: str | None = None  # int8: native sequence, winter ROOT (+ calibration_seq), autolabel dir or image dir
    calibration_seq: str | None = None
    calibration_frames: int = 32
    verify_data: str | None = None  # real frames for the parity check (default: calibration, else synthetic)
    verify_seq: str | None = None
    verify_frames: int = 8
    max_prob_diff: float = 1e-4  # fp32: max |p_onnx - p_torch|
    min_mask_agreement: float = 0.999  # fp32: fraction of equal mask pixels
    min_iou: float = 0.9  # fp16 / int8: IoU of its mask against the fp32 mask; 0 = report only
    threads: int = 0  # onnxruntime intra-op threads during verification (0: its default)

    def __post_init__(self):
        _validate(self)

    def replace(self, **overrides) -> "ExportConfig":
        return from_mapping(overrides, base=self)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _validate(cfg: ExportConfig) -> None:
    if not cfg.checkpoint:
        raise ConfigError("checkpoint: a checkpoint file (RUN_DIR/best.pt) is required")
    if not cfg.out:
        raise ConfigError("out: an output .onnx path is required")
    for name in ("height", "width"):
        v = getattr(cfg, name)
        if v is not None and (not _is_int(v) or v < 32):
            raise ConfigError(f"{name}: must be an integer >= 32, got {v!r}")
    if (cfg.height is None) != (cfg.width is None):
        raise ConfigError("height/width: give both or neither (neither: the checkpoint's input size)")
    if cfg.precision not in PRECISIONS:
        raise ConfigError(f"precision: must be one of {', '.join(PRECISIONS)}, got {cfg.precision!r}")
    if cfg.precision == "int8" and not cfg.calibration:
        raise ConfigError("calibration: int8 quantization needs --calibration DIR (frames to calibrate on)")
    if not _is_int(cfg.opset) or not MIN_OPSET <= cfg.opset <= MAX_OPSET:
        raise ConfigError(f"opset: must be an integer in [{MIN_OPSET}, {MAX_OPSET}], got {cfg.opset!r}")
    for name in ("calibration_frames", "verify_frames"):
        v = getattr(cfg, name)
        if not _is_int(v) or v < 1:
            raise ConfigError(f"{name}: must be a positive integer, got {v!r}")
    if not _is_int(cfg.threads) or cfg.threads < 0:
        raise ConfigError(f"threads: must be a non-negative integer, got {cfg.threads!r}")
    for name in ("max_prob_diff", "min_mask_agreement", "min_iou"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{name}: must be a finite number, got {v!r}")
    if cfg.max_prob_diff < 0:
        raise ConfigError(f"max_prob_diff: must be >= 0, got {cfg.max_prob_diff}")
    for name in ("min_mask_agreement", "min_iou"):
        if not 0 <= getattr(cfg, name) <= 1:
            raise ConfigError(f"{name}: must lie in [0, 1], got {getattr(cfg, name)}")
    if cfg.threshold is not None and (
        isinstance(cfg.threshold, bool) or not isinstance(cfg.threshold, (int, float)) or not 0 < cfg.threshold < 1
    ):
        raise ConfigError(f"threshold: must lie in (0, 1), got {cfg.threshold!r}")
    if not isinstance(cfg.dynamic_batch, bool):
        raise ConfigError(f"dynamic_batch: expected true/false, got {cfg.dynamic_batch!r}")


def from_mapping(params: Mapping[str, Any], base: ExportConfig | None = None) -> ExportConfig:
    params = check_overrides(params, ExportConfig, "export parameter")
    if base is None:
        return ExportConfig(**params)
    return dataclasses.replace(base, **params)
