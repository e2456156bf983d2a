"""Predict road masks for a sequence with a torch checkpoint (.pt) or an ONNX file (.onnx).

Both go through the same steps, so they give the same masks: the frame is resized to the
model's input size, the model gives the road probability, the probability is resized back to
the frame's size (bilinear) and thresholded.  The output directory looks like an autolabel
directory, so ``roadtrace evaluate`` scores predictions and autolabels alike::

    DIR/manifest.json      {"kind": "prediction", "source": {"path", "seq"}, "frames": [...],
                            "model": {...}, "status", "versions"}
    DIR/labels/<frame>.png road mask 0/255
    DIR/soft/<frame>.png   road probability 0..255

An ONNX file is run with onnxruntime only: predicting with one never imports torch.
"""
from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Protocol

import cv2
import numpy as np

from roadtrace.core import atomic, contract
from roadtrace.labeler.layouts import LayoutError, open_sequence



class PredictError(ValueError):
    """A model file or a source cannot be used for prediction."""


class Predictor(Protocol):
    kind: str  # "torch" | "onnx"
    height: int
    width: int
    threshold: float
    info: dict

    def probability(self, images: np.ndarray) -> np.ndarray:
        """uint8 (N, height, width, 3) RGB -> float32 (N, height, width) road probability."""


class TorchPredictor:
    kind = "torch"

    def __init__(self, path: str | Path, device: str = "auto"):
        import torch

        from .checkpoint import load_checkpoint, model_from_checkpoint, threshold_of
        from .models import ContractSegmenter
        from .train import resolve_device

        ckpt = load_checkpoint(path)
        self._torch = torch
        self.device = resolve_device(device)
        self.threshold = threshold_of(ckpt)
        self.model = ContractSegmenter(model_from_checkpoint(ckpt), self.threshold).to(self.device).eval()
        self.height = ckpt["input_size"]["height"]
        self.width = ckpt["input_size"]["width"]
        self.info = {"path": str(Path(path).resolve()), "kind": "torch", "arch": ckpt["arch"],
                     "precision": "fp32", "epoch": ckpt["epoch"],
                     "input_size": {"height": self.height, "width": self.width}}

    def probability(self, images: np.ndarray) -> np.ndarray:
        torch = self._torch
        with torch.inference_mode():
            prob, _ = self.model(torch.from_numpy(np.ascontiguousarray(images)).to(self.device))
        return prob.cpu().numpy()


class OnnxPredictor:
    kind = "onnx"

    def __init__(self, path: str | Path, threads: int | None = None):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise PredictError(f"model {path}: no such file")
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:
            raise PredictError(f"model {path}: onnxruntime cannot load it ({str(e)[:300]})") from None
        inputs = {i.name: (i.type, i.shape) for i in self.session.get_inputs()}
        outputs = {o.name: o.type for o in self.session.get_outputs()}
        try:  # the service's checks: one strict reader of the contract
            shape = contract.check_io(inputs, outputs)
            meta = contract.read_metadata(self.session.get_modelmeta().custom_metadata_map, shape)
        except contract.ContractError as e:
            raise PredictError(f"model {path}: not a roadtrace segmenter ({e})") from None
        self.height, self.width, self.threshold = meta.input_height, meta.input_width, meta.threshold
        self.color_order = meta.color_order
        self.fixed_batch = meta.batch if meta.batch > 0 else None
        self.info = {"path": str(path.resolve()), "kind": "onnx", "arch": meta.arch,
                     "precision": meta.precision,
                     "input_size": {"height": self.height, "width": self.width}}

    def probability(self, images: np.ndarray) -> np.ndarray:
        if self.color_order == "BGR":
            images = images[..., ::-1]
        images = np.ascontiguousarray(images, dtype=np.uint8)
        run = [contract.PROBABILITY]
        if self.fixed_batch is not None and len(images) != self.fixed_batch:
            return np.concatenate([
                self.session.run(run, {contract.INPUT: images[i:i + self.fixed_batch]})[0]
                for i in range(0, len(images), self.fixed_batch)
            ])
        return self.session.run(run, {contract.INPUT: images})[0]


def _is_onnx(path: Path) -> bool:
    if path.suffix.lower() == ".onnx":
        return True
    if path.suffix.lower() in (".pt", ".pth"):
        return False
    with open(path, "rb") as f:  # torch files are zip archives
        return f.read(2) != b"PK"


def load_predictor(path: str | Path, device: str = "auto", threads: int | None = None) -> Predictor:
    """A predictor for a .pt checkpoint (torch) or a .onnx file (onnxruntime, CPU)."""
    path = Path(path)
    if not path.is_file():
        raise PredictError(f"model {path}: no such file")
    if _is_onnx(path):
        return OnnxPredictor(path, threads=threads)
    return TorchPredictor(path, device=device)


def predict_probabilities(predictor: Predictor, images: list[np.ndarray]) -> list[np.ndarray]:
    """Road probability of each image (any size, uint8 RGB) at that image's own size."""
    if not images:
        return []
    batch = np.stack([contract.resize_image(im, predictor.height, predictor.width) for im in images])
    probs = predictor.probability(batch)
    out = []
    for im, p in zip(images, probs):
        p = contract.resize_probability(p, im.shape[0], im.shape[1])
        out.append(np.clip(p, 0.0, 1.0).astype(np.float32))
    return out


def _batches(it: Iterable, n: int):
    buf = []
    for x in it:
        buf.append(x)
        if len(buf) == n:
            yield buf
            buf = []
    if buf:
        yield buf


def _versions() -> dict:
    out = {"python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__}
    for mod in ("torch", "onnxruntime"):
        m = sys.modules.get(mod)
        if m is not None:
            out[mod] = getattr(m, "__version__", "present")
    return out


def predict_sequence(
    src: str | Path,
    model: str | Path | Predictor,
    out: str | Path,
    seq: str | None = None,
    *,
    batch_size: int = 4,
    device: str = "auto",
    threshold: float | None = None,
    soft: bool = True,
    overrides: Mapping[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Write DIR/labels/<frame>.png (and soft/) for every frame of ``src``; returns a summary."""
    from tqdm import tqdm

    if batch_size < 1:
        raise PredictError(f"batch_size: must be >= 1, got {batch_size}")
    if threshold is not None and not 0 < threshold < 1:
        raise PredictError(f"threshold: must lie in (0, 1), got {threshold}")
    predictor = load_predictor(model, device=device) if isinstance(model, (str, Path)) else model
    thr = predictor.threshold if threshold is None else float(threshold)
    try:
        sequence = open_sequence(src, seq, overrides)
    except (LayoutError, ValueError) as e:
        raise PredictError(f"source {src}: {e}") from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = {
        "kind": "prediction",
        "source": {"path": str(Path(src).resolve()), "seq": seq},
        "model": predictor.info,
        "threshold": thr,
        "status": "running",
        "frames": [],
        "versions": _versions(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    atomic.write_json(out / "manifest.json", manifest)
    t0 = time.time()
    bar = tqdm(total=len(sequence), desc="predict", disable=not progress, file=sys.stderr)
    for frames in _batches(iter(sequence), batch_size):
        probs = predict_probabilities(predictor, [f.image for f in frames])
        for f, p in zip(frames, probs):
            atomic.write_png(out / "labels" / f"{f.name}.png", (p > thr).astype(np.uint8) * 255, rgb=False)
            if soft:
                atomic.write_png(out / "soft" / f"{f.name}.png", np.round(p * 255).astype(np.uint8), rgb=False)
            manifest["frames"].append(f.name)
        bar.update(len(frames))
    bar.close()
    elapsed = time.time() - t0
    manifest.update(status="complete", finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                    seconds=round(elapsed, 3))
    atomic.write_json(out / "manifest.json", manifest)
    n = len(manifest["frames"])
    return {"out": str(out), "frames": n, "model": predictor.info, "threshold": thr,
            "ms_per_frame": round(1000 * elapsed / max(n, 1), 2)}


def read_manifest(out: str | Path) -> dict:
    return json.loads((Path(out) / "manifest.json").read_text())
