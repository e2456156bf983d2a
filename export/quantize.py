"""int8: onnxruntime static quantization calibrated on real frames.

QDQ format, int8 weights per output channel, uint8 activations, MinMax calibration over the
frames of ``--calibration``.  Only the convolutions (and any MatMul / Gemm) are quantized: the
uint8 -> float normalisation in front and the sigmoid / threshold behind stay float, so the
``probability`` output keeps the contract's float32 and the graph's inputs and outputs are
untouched.  The model is first run through onnxruntime's quantization pre-processing
(shape inference + graph optimisation) when that succeeds.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from roadtrace.core.contract import INPUT

QUANTIZED_OPS = ("Conv", "MatMul", "Gemm")


class QuantizationError(RuntimeError):
    pass


class FrameReader:
    """onnxruntime CalibrationDataReader over uint8 frames (N, H, W, 3), one frame a batch."""

    def __init__(self, frames: np.ndarray):
        self.frames = np.ascontiguousarray(frames, dtype=np.uint8)
        self.i = 0

    def get_next(self):
        if self.i >= len(self.frames):
            return None
        item = {INPUT: self.frames[self.i:self.i + 1]}
        self.i += 1
        return item

    def rewind(self) -> None:
        self.i = 0


def quantize_int8(fp32_path: str | Path, out_path: str | Path, frames: np.ndarray) -> dict:
    """Statically quantize ``fp32_path`` into ``out_path``, calibrated on ``frames``."""
    from onnxruntime.quantization import (
        CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static,
    )

    if len(frames) == 0:
        raise QuantizationError("calibration: no frames to calibrate on")

    class _Reader(FrameReader, CalibrationDataReader):
        pass

    fp32_path, out_path = Path(fp32_path), Path(out_path)
    with tempfile.TemporaryDirectory(prefix=".quant-", dir=out_path.parent) as tmp:
        src = fp32_path
        pre = Path(tmp) / "pre.onnx"
        preprocessed = False
        try:
            from onnxruntime.quantization.shape_inference import quant_pre_process

            quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=False)
            src, preprocessed = pre, True
        except Exception:  # pre-processing is an optimisation; quantize the plain graph instead
            src = fp32_path
        try:
            quantize_static(
                str(src), str(out_path), _Reader(frames),
                quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8, per_channel=True,
                op_types_to_quantize=list(QUANTIZED_OPS), calibrate_method=CalibrationMethod.MinMax,
            )
        except Exception as e:
            raise QuantizationError(f"int8 quantization failed: {type(e).__name__}: {str(e)[:400]}") from None
    return {"method": "onnxruntime static QDQ, MinMax", "calibration_frames": int(len(frames)),
            "quantized_ops": list(QUANTIZED_OPS), "preprocessed": preprocessed}
