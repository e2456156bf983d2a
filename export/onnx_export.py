"""Export a trained checkpoint to an ONNX file that follows the contract, verified.

The graph (docs/CONTRACTS.md): input ``image`` uint8 [N, H, W, 3] RGB NHWC; the scaling and
ImageNet normalisation inside; outputs ``probability`` float32 [N, H, W] and ``mask`` uint8
[N, H, W] (probability > threshold); ``roadtrace.*`` metadata props.  N is 1 unless
``dynamic_batch``.

Exporter: ``torch.onnx.export(..., dynamo=False)``, the TorchScript-based exporter.  torch
2.14 defaults to the dynamo exporter, which needs ``onnxscript`` (not a dependency here); the
TorchScript exporter handles torchvision's segmentation models at opset 17 and is verified
below on every export.

fp16: the model is exported from torch in half precision (weights and compute fp16; the
uint8 input and the float32 probability are kept), so no converter package is needed.
int8: see :mod:`export.quantize`.

Nothing is left at ``out`` unless every check passed: everything is written in a temporary
directory beside it and renamed into place last.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from roadtrace.core import contract
from roadtrace.core.contract import CONTRACT_VERSION
from roadtrace.predictor.checkpoint import load_checkpoint, model_from_checkpoint, threshold_of, trained_on_names
from roadtrace.predictor.models import ContractSegmenter, RoadSegmenter

from .config import ExportConfig
from .quantize import quantize_int8
from .verify import (
    VerificationError, check_contract, compare_onnx, compare_torch, load_frames, synthetic_frames,
)



def roadtrace_version() -> str:
    try:
        from importlib.metadata import version

        return version("roadtrace")
    except Exception:
        try:
            from roadtrace import __version__  # the top package's version constant only

            return __version__
        except ImportError:  # pragma: no cover
            return "unknown"


def metadata_for(ckpt: dict, height: int, width: int, threshold: float, precision: str,
                 dynamic_batch: bool) -> dict[str, str]:
    """The contract's metadata props (all strings) plus a few informative extras."""
    metrics = ckpt.get("metrics") or {}
    props = contract.metadata_props(
        height, width, threshold, ckpt["arch"], trained_on_names(ckpt), precision, roadtrace_version(),
        # extras (not required by the contract)
        extras={"contract_version": CONTRACT_VERSION, "dynamic_batch": "true" if dynamic_batch else "false",
                "epoch": str(ckpt.get("epoch"))},
    )
    if isinstance(metrics.get("val_iou"), (int, float)):
        props[contract.META_PREFIX + "val_iou"] = f"{metrics['val_iou']:.6f}"
    return props


def torch_to_onnx(module: torch.nn.Module, path: str | Path, height: int, width: int,
                  dynamic_batch: bool, opset: int) -> None:
    """Trace ``module`` (a ContractSegmenter) into ``path`` with the TorchScript exporter."""
    dummy = torch.zeros((1, height, width, 3), dtype=torch.uint8)
    axes = {name: {0: "N"} for name in (contract.INPUT, *contract.OUTPUTS)} if dynamic_batch else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's deprecation and tracer warnings
        torch.onnx.export(
            module.eval(), (dummy,), str(path), input_names=[contract.INPUT], output_names=list(contract.OUTPUTS),
            opset_version=opset, dynamic_axes=axes, do_constant_folding=True, dynamo=False,
        )


def finalize(path: str | Path, props: dict[str, str], height: int, width: int, dynamic_batch: bool) -> None:
    """Write the metadata props and pin the outputs' declared shapes to [N, H, W].

    With a symbolic batch the TorchScript exporter also leaves the outputs' H and W symbolic
    (they come out of a Resize to the input's size); they equal the input's static H and W,
    so the declared shapes say so, as the contract does."""
    import onnx

    model = onnx.load(str(path))
    existing = {p.key: p for p in model.metadata_props}
    for k, v in props.items():
        if k in existing:
            existing[k].value = v
        else:
            entry = model.metadata_props.add()
            entry.key, entry.value = k, v
    for out in model.graph.output:
        dims = out.type.tensor_type.shape.dim
        if len(dims) != 3:
            continue  # check_contract reports it
        for d, want in zip(dims, ("N" if dynamic_batch else 1, height, width)):
            if isinstance(want, str):
                d.Clear()
                d.dim_param = want
            else:
                d.Clear()
                d.dim_value = want
    model.producer_name = "roadtrace"
    onnx.save(model, str(path))


def _frames(config: ExportConfig, height: int, width: int) -> tuple[np.ndarray, str]:
    if config.verify_data:
        return (load_frames(config.verify_data, config.verify_frames, height, width, config.verify_seq),
                str(config.verify_data))
    if config.calibration:
        return (load_frames(config.calibration, config.verify_frames, height, width, config.calibration_seq),
                str(config.calibration))
    return synthetic_frames(config.verify_frames, height, width), "synthetic"


def export_checkpoint(config: ExportConfig, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Export ``config.checkpoint`` to ``config.out``; returns the verification report.

    Raises CheckpointError (a bad or foreign checkpoint), VerificationError (the graph breaks
    the contract or disagrees with torch beyond the bounds), QuantizationError; in every
    failing case ``config.out`` is left as it was.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    t0 = time.time()
    ckpt = load_checkpoint(config.checkpoint)
    seg: RoadSegmenter = model_from_checkpoint(ckpt)
    size = ckpt["input_size"]
    height = config.height or size["height"]
    width = config.width or size["width"]
    threshold = threshold_of(ckpt) if config.threshold is None else float(config.threshold)
    frames, frames_from = _frames(config, height, width)
    out = Path(config.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {
        "checkpoint": str(config.checkpoint), "out": str(out), "arch": ckpt["arch"],
        "input_size": {"height": height, "width": width}, "precision": config.precision,
        "dynamic_batch": config.dynamic_batch, "opset": config.opset, "threshold": threshold,
        "verified_on": frames_from, "exporter": "torch.onnx.export(dynamo=False)",
    }
    dyn = config.dynamic_batch
    with tempfile.TemporaryDirectory(prefix=f".{out.name}.", dir=out.parent) as tmp:
        fp32 = Path(tmp) / "fp32.onnx"
        module = ContractSegmenter(seg, threshold).eval()
        torch_to_onnx(module, fp32, height, width, dyn, config.opset)
        meta32 = metadata_for(ckpt, height, width, threshold, "fp32", dyn)
        finalize(fp32, meta32, height, width, dyn)
        check_contract(fp32, height, width, dyn, meta32)
        parity = compare_torch(module, fp32, frames, dyn, config.threads)
        report["fp32_vs_torch"] = parity.to_dict()
        log(f"fp32 vs torch on {parity.frames} frames ({frames_from}): max |dp| {parity.max_prob_diff:.2e}, "
            f"mask agreement {parity.mask_agreement:.5f}")
        if parity.max_prob_diff > config.max_prob_diff:
            raise VerificationError(
                f"fp32 ONNX vs torch: max |probability difference| {parity.max_prob_diff:.3e} > {config.max_prob_diff:g}"
            )
        if parity.mask_agreement < config.min_mask_agreement:
            raise VerificationError(
                f"fp32 ONNX vs torch: mask agreement {parity.mask_agreement:.5f} < {config.min_mask_agreement}"
            )
        final = fp32
        if config.precision != "fp32":
            final = Path(tmp) / f"{config.precision}.onnx"
            if config.precision == "fp16":
                half = ContractSegmenter(model_from_checkpoint(ckpt).half(), threshold, torch.float16).eval()
                torch_to_onnx(half, final, height, width, dyn, config.opset)
                report["fp16_method"] = "torch half-precision export (weights and compute fp16)"
            else:
                calib = load_frames(config.calibration, config.calibration_frames, height, width,
                                    config.calibration_seq)
                report["int8"] = quantize_int8(fp32, final, calib)
                report["int8"]["calibrated_on"] = str(config.calibration)
            meta = metadata_for(ckpt, height, width, threshold, config.precision, dyn)
            finalize(final, meta, height, width, dyn)
            check_contract(final, height, width, dyn, meta)
            cmp = compare_onnx(fp32, final, frames, dyn, config.threads)
            report[f"{config.precision}_vs_fp32"] = cmp.to_dict()
            log(f"{config.precision} vs fp32: mask IoU {cmp.mask_iou:.4f}, agreement {cmp.mask_agreement:.4f}, "
                f"max |dp| {cmp.max_prob_diff:.3e}")
            if cmp.mask_iou < config.min_iou:
                raise VerificationError(
                    f"{config.precision} vs fp32: mask IoU {cmp.mask_iou:.4f} < --min-iou {config.min_iou}"
                )
        os.replace(final, out)  # same filesystem: the temporary directory is beside out
    report["bytes"] = out.stat().st_size
    report["seconds"] = round(time.time() - t0, 2)
    log(f"wrote {out} ({report['bytes'] / 1e6:.1f} MB, {config.precision}) in {report['seconds']} s")
    return report
