"""Verification of an exported segmenter: the graph, the contract, and its numbers.

* :func:`check_contract`: ``onnx.checker`` (full check) and the ONNX contract of
  docs/CONTRACTS.md: input ``image`` uint8 [N, H, W, 3], outputs ``probability`` float32
  [N, H, W] and ``mask`` uint8 [N, H, W], the metadata props.
* :func:`compare_torch`: onnxruntime against the torch model on the same uint8 frames: max
  |probability difference| and the fraction of equal mask pixels.
* :func:`compare_onnx`: a reduced-precision model against the fp32 one: mask IoU, mask
  agreement, max probability difference.
* :func:`load_frames`: the frames to verify or calibrate on: a native sequence, a winter
  ROOT (with a sequence name), an autolabel directory (its source), or a directory of images;
  :func:`synthetic_frames` when none is given.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from roadtrace.core.contract import INPUT, MASK, OUTPUTS, PROBABILITY, resize_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


class VerificationError(RuntimeError):
    """The exported model breaks the contract or disagrees with the checkpoint."""


# --- frames -------------------------------------------------------------------------------


def _spread(n_total: int, n: int) -> list[int]:
    if n_total <= n:
        return list(range(n_total))
    return sorted(set(np.linspace(0, n_total - 1, n).round().astype(int).tolist()))


def load_frames(path: str | Path, n: int, height: int, width: int, seq: str | None = None) -> np.ndarray:
    """Up to ``n`` frames spread over ``path``, resized to (height, width): uint8 (n, H, W, 3)."""
    from roadtrace.labeler.layouts import LayoutError, open_sequence
    from roadtrace.core.atomic import read_png

    p = Path(path)
    if not p.exists():
        raise VerificationError(f"frames {p}: no such file or directory")
    images: list[np.ndarray] = []
    if (p / "manifest.json").is_file():  # an autolabel (or prediction) dir: read its source
        try:
            src = json.loads((p / "manifest.json").read_text())["source"]
            p, seq = Path(src["path"]), src.get("seq")
        except (ValueError, KeyError, TypeError) as e:
            raise VerificationError(f"frames {path}: unreadable manifest.json ({e})") from None
    files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES) if p.is_dir() else []
    if files and not (p / "sequence.json").is_file():
        for i in _spread(len(files), n):
            try:
                images.append(read_png(files[i], what="frame"))
            except (ValueError, FileNotFoundError) as e:
                raise VerificationError(f"frames {p}: {e}") from None
    else:
        try:
            sequence = open_sequence(p, seq)
            images = [sequence[i].image for i in _spread(len(sequence), n)]
        except (LayoutError, ValueError, OSError) as e:
            raise VerificationError(f"frames {path}: neither a sequence nor a directory of images ({e})") from None
    images = [im if im.ndim == 3 else np.repeat(im[..., None], 3, axis=2) for im in images]
    if not images:
        raise VerificationError(f"frames {path}: no frames found")
    return np.stack([resize_image(im, height, width) for im in images])


def synthetic_frames(n: int, height: int, width: int, seed: int = 0) -> np.ndarray:
    """Road-like frames (sky, ground, a darker road trapezoid, texture, noise) for a parity
    check when no real frames are given."""
    import cv2

    rng = np.random.default_rng(seed)
    out = np.empty((n, height, width, 3), np.uint8)
    for k in range(n):
        horizon = int(height * rng.uniform(0.3, 0.5))
        img = np.empty((height, width, 3), np.float32)
        img[:horizon] = rng.uniform(120, 230, size=3)
        img[horizon:] = rng.uniform(90, 240, size=3)
        cx = width * rng.uniform(0.35, 0.65)
        bw, tw = width * rng.uniform(0.5, 0.9), width * rng.uniform(0.03, 0.1)
        poly = np.array([[cx - bw / 2, height - 1], [cx + bw / 2, height - 1],
                         [cx + tw / 2, horizon], [cx - tw / 2, horizon]], np.int32)
        road = np.zeros((height, width), np.uint8)
        cv2.fillPoly(road, [poly], 1)
        img[road.astype(bool)] = rng.uniform(40, 130, size=3)
        texture = cv2.GaussianBlur(rng.normal(0, 25, size=(height, width)).astype(np.float32), (0, 0), 3)
        img += texture[..., None] + rng.normal(0, 6, size=img.shape)
        out[k] = np.clip(img, 0, 255).astype(np.uint8)
    return out


# --- the graph ----------------------------------------------------------------------------


def _dims(value_info) -> list[int | str]:
    return [d.dim_param if d.HasField("dim_param") else (d.dim_value if d.HasField("dim_value") else "?")
            for d in value_info.type.tensor_type.shape.dim]


def check_contract(path: str | Path, height: int, width: int, dynamic_batch: bool,
                   metadata: Mapping[str, str] | None = None) -> dict[str, str]:
    """onnx.checker + the contract's inputs, outputs and metadata; returns the metadata read back."""
    import onnx

    path = Path(path)
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except Exception as e:
        raise VerificationError(f"onnx.checker rejects {path.name}: {str(e)[:400]}") from None
    model = onnx.load(str(path), load_external_data=False)
    g = model.graph
    init = {i.name for i in g.initializer}
    inputs = [i for i in g.input if i.name not in init]
    T = onnx.TensorProto
    batch = "symbolic" if dynamic_batch else 1

    def check(vi, what, elem, shape):
        dims = _dims(vi)
        if vi.type.tensor_type.elem_type != elem:
            raise VerificationError(
                f"{what} {vi.name!r}: element type {T.DataType.Name(vi.type.tensor_type.elem_type)}, "
                f"contract says {T.DataType.Name(elem)}"
            )
        ok = len(dims) == len(shape) and all(
            (isinstance(d, str) and d not in ("?", "")) if want == "symbolic" else d == want
            for d, want in zip(dims, shape)
        )
        if not ok:
            raise VerificationError(f"{what} {vi.name!r}: shape {dims}, contract says {list(shape)}")

    if [i.name for i in inputs] != [INPUT]:
        raise VerificationError(f"inputs: {[i.name for i in inputs]}, contract says {[INPUT]}")
    check(inputs[0], "input", T.UINT8, (batch, height, width, 3))
    outs = {o.name: o for o in g.output}
    if sorted(outs) != sorted(OUTPUTS):
        raise VerificationError(f"outputs: {sorted(outs)}, contract says {sorted(OUTPUTS)}")
    check(outs[PROBABILITY], "output", T.FLOAT, (batch, height, width))
    check(outs[MASK], "output", T.UINT8, (batch, height, width))
    props = {p.key: p.value for p in model.metadata_props}
    for k, v in (metadata or {}).items():
        if props.get(k) != v:
            raise VerificationError(f"metadata {k}: reads back {props.get(k)!r}, expected {v!r}")
    return props


# --- the numbers --------------------------------------------------------------------------


def session(path: str | Path, threads: int = 0):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:
        raise VerificationError(f"onnxruntime cannot load {Path(path).name}: {str(e)[:400]}") from None


def run_onnx(sess, frames: np.ndarray, dynamic_batch: bool) -> tuple[np.ndarray, np.ndarray]:
    """probability, mask of ``frames`` (uint8 (N, H, W, 3)): one frame a call for a static
    graph, two a call for a dynamic one (a real batch, and bounded memory at full size)."""
    step = 2 if dynamic_batch else 1
    try:
        outs = [sess.run(list(OUTPUTS), {INPUT: frames[i:i + step]})
                for i in range(0, len(frames), step)]
    except Exception as e:
        raise VerificationError(f"onnxruntime fails to run the model: {str(e)[:400]}") from None
    return np.concatenate([o[0] for o in outs]), np.concatenate([o[1] for o in outs])


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(bool), b.astype(bool)
    union = int((a | b).sum())
    return float((a & b).sum()) / union if union else 1.0


@dataclass(frozen=True)
class Comparison:
    frames: int
    max_prob_diff: float
    mask_agreement: float
    mask_iou: float
    road_fraction: float  # of the reference mask

    def to_dict(self) -> dict[str, Any]:
        return {"frames": self.frames, "max_prob_diff": self.max_prob_diff,
                "mask_agreement": self.mask_agreement, "mask_iou": self.mask_iou,
                "road_fraction": self.road_fraction}


def compare(ref_prob: np.ndarray, ref_mask: np.ndarray, prob: np.ndarray, mask: np.ndarray) -> Comparison:
    if prob.shape != ref_prob.shape or mask.shape != ref_mask.shape:
        raise VerificationError(f"output shapes {prob.shape}, {mask.shape} differ from {ref_prob.shape}")
    if prob.dtype != np.float32 or mask.dtype != np.uint8:
        raise VerificationError(f"output dtypes {prob.dtype}, {mask.dtype}; contract says float32, uint8")
    if not np.all(np.isfinite(prob)):
        raise VerificationError("probability output holds NaN or infinite values")
    return Comparison(
        frames=len(prob),
        max_prob_diff=float(np.abs(prob.astype(np.float64) - ref_prob).max()),
        mask_agreement=float((mask.astype(bool) == ref_mask.astype(bool)).mean()),
        mask_iou=mask_iou(mask, ref_mask),
        road_fraction=float(ref_mask.astype(bool).mean()),
    )


def compare_torch(module, onnx_path: str | Path, frames: np.ndarray, dynamic_batch: bool,
                  threads: int = 0) -> Comparison:
    """onnxruntime vs the torch ``ContractSegmenter`` on ``frames``."""
    import torch

    with torch.inference_mode():  # one frame at a time: bounded memory at full size
        outs = [module(torch.from_numpy(np.ascontiguousarray(frames[i:i + 1]))) for i in range(len(frames))]
    tp, tm = torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])
    sess = session(onnx_path, threads)
    prob, mask = run_onnx(sess, frames, dynamic_batch)
    if dynamic_batch and len(frames) > 1:  # the batch dimension really is free
        p1, _ = run_onnx(sess, frames[:1], False)
        if not np.allclose(p1, prob[:1], atol=1e-5):
            raise VerificationError("dynamic batch: a batch of 1 gives other probabilities than a batch of 2")
    return compare(tp.numpy(), tm.numpy(), prob, mask)


def compare_onnx(ref_path: str | Path, path: str | Path, frames: np.ndarray, dynamic_batch: bool,
                 threads: int = 0) -> Comparison:
    """A reduced-precision model vs the fp32 model, both in onnxruntime."""
    rp, rm = run_onnx(session(ref_path, threads), frames, dynamic_batch)
    p, m = run_onnx(session(path, threads), frames, dynamic_batch)
    return compare(rp, rm, p, m)
