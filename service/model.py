"""The ONNX road segmenter behind both segment services (roadtrace.v1 and KServe v2).

Reads the file written under the ONNX contract (docs/CONTRACTS.md): input ``image`` uint8
[N, H, W, 3], outputs ``probability`` float32 and ``mask`` uint8 [N, H, W], and the
``roadtrace.*`` metadata props.  onnxruntime only: nothing here imports torch.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

INPUT = "image"
OUTPUTS = ("probability", "mask")
_PREFIX = "roadtrace."


class ModelError(ValueError):
    """The model file breaks the ONNX contract or cannot be loaded; names what is wrong."""


@dataclass(frozen=True)
class ModelMeta:
    path: str
    name: str
    sha256: str
    input_height: int
    input_width: int
    threshold: float
    color_order: str
    layout: str
    arch: str
    precision: str
    version: str
    trained_on: tuple[str, ...]
    metadata: dict = field(repr=False)
    providers: tuple[str, ...] = ()
    input_shape: tuple[int, ...] = ()  # graph dims, -1 where symbolic
    output_shapes: dict = field(default_factory=dict)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _dims(shape) -> tuple[int, ...]:
    return tuple(d if isinstance(d, int) and d > 0 else -1 for d in shape)


def _meta_int(props: dict, key: str, graph_dim: int) -> int:
    raw = props.get(_PREFIX + key)
    if raw is None:
        if graph_dim > 0:
            return graph_dim
        raise ModelError(f"metadata {_PREFIX}{key}: missing, and the graph's dimension is symbolic")
    try:
        v = int(raw)
    except ValueError:
        raise ModelError(f"metadata {_PREFIX}{key}: expected an integer, got {raw!r}") from None
    if v <= 0:
        raise ModelError(f"metadata {_PREFIX}{key}: must be > 0, got {v}")
    if graph_dim > 0 and graph_dim != v:
        raise ModelError(f"metadata {_PREFIX}{key}: {v} differs from the graph's input dimension {graph_dim}")
    return v


def _trained_on(raw: str | None) -> tuple[str, ...]:
    if not raw:
        return ()
    try:
        v = json.loads(raw)
    except ValueError:
        return (raw,)
    if isinstance(v, list):
        return tuple(str(x) for x in v)
    return (str(v),)


class Segmenter:
    """An onnxruntime session for a contract model plus the pre/post-processing around it."""

    def __init__(self, path: str | Path, providers=("CPUExecutionProvider",), threads: int = 0,
                 spin: bool = False):
        """``threads``: intra-op threads (0: onnxruntime's choice, one per core).  ``spin``:
        let idle intra-op threads busy-wait for work (onnxruntime's default).  Off here: in a
        server, spinning pool threads take the cores the gRPC threads and the other calls'
        runs need, and between requests they burn a core for nothing."""
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise ModelError(f"model: no such file {path}")
        available = ort.get_available_providers()
        missing = [p for p in providers if p not in available]
        if missing:
            raise ModelError(f"providers: {', '.join(missing)} not available (available: {', '.join(available)})")
        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = int(threads)
            so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
        so.add_session_config_entry("session.inter_op.allow_spinning", "1" if spin else "0")
        try:
            self.session = ort.InferenceSession(str(path), so, providers=list(providers))
        except Exception as e:  # onnxruntime raises its own exception types
            raise ModelError(f"model: cannot load {path}: {e}") from None
        self.meta = self._read_meta(path)

    def _read_meta(self, path: Path) -> ModelMeta:
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if INPUT not in inputs:
            raise ModelError(f"model input {INPUT!r}: missing (inputs: {', '.join(inputs)})")
        inp = inputs[INPUT]
        if inp.type != "tensor(uint8)":
            raise ModelError(f"model input {INPUT!r}: must be uint8, got {inp.type}")
        shape = _dims(inp.shape)
        if len(shape) != 4 or shape[3] not in (3, -1):
            raise ModelError(f"model input {INPUT!r}: must be [N, H, W, 3] (NHWC), got {inp.shape}")
        for name in OUTPUTS:
            if name not in outputs:
                raise ModelError(f"model output {name!r}: missing (outputs: {', '.join(outputs)})")
        if outputs["probability"].type != "tensor(float)":
            raise ModelError(f"model output 'probability': must be float32, got {outputs['probability'].type}")
        if outputs["mask"].type != "tensor(uint8)":
            raise ModelError(f"model output 'mask': must be uint8, got {outputs['mask'].type}")
        props = dict(self.session.get_modelmeta().custom_metadata_map)
        h = _meta_int(props, "input_height", shape[1])
        w = _meta_int(props, "input_width", shape[2])
        raw_thr = props.get(_PREFIX + "threshold", "0.5")
        try:
            thr = float(raw_thr)
        except ValueError:
            raise ModelError(f"metadata {_PREFIX}threshold: expected a number, got {raw_thr!r}") from None
        if not 0.0 <= thr <= 1.0:
            raise ModelError(f"metadata {_PREFIX}threshold: must lie in [0, 1], got {thr}")
        color = props.get(_PREFIX + "color_order", "RGB").upper()
        if color not in ("RGB", "BGR"):
            raise ModelError(f"metadata {_PREFIX}color_order: must be RGB or BGR, got {color!r}")
        layout = props.get(_PREFIX + "layout", "NHWC").upper()
        if layout != "NHWC":
            raise ModelError(f"metadata {_PREFIX}layout: only NHWC is served, got {layout!r}")
        return ModelMeta(
            path=str(path),
            name=path.stem,
            sha256=_sha256(path),
            input_height=h,
            input_width=w,
            threshold=thr,
            color_order=color,
            layout=layout,
            arch=props.get(_PREFIX + "arch", ""),
            precision=props.get(_PREFIX + "precision", ""),
            version=props.get(_PREFIX + "version", ""),
            trained_on=_trained_on(props.get(_PREFIX + "trained_on")),
            metadata=props,
            providers=tuple(self.session.get_providers()),
            input_shape=(shape[0], h, w, 3),
            output_shapes={name: (shape[0], h, w) for name in OUTPUTS},
        )

    # ------------------------------------------------------------------------ inference
    @property
    def size(self) -> tuple[int, int]:
        return self.meta.input_height, self.meta.input_width

    def run(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, H, W, 3) uint8 RGB at the model's size -> probability (N, H, W) f32, mask (N, H, W) u8."""
        prob, mask = self._run(batch, OUTPUTS)
        return prob, mask

    def _run(self, batch: np.ndarray, names: tuple[str, ...]) -> list[np.ndarray]:
        h, w = self.size
        if batch.ndim != 4 or batch.shape[1:] != (h, w, 3) or batch.dtype != np.uint8:
            raise ValueError(f"batch: expected (N, {h}, {w}, 3) uint8, got {batch.shape} {batch.dtype}")
        if self.meta.color_order == "BGR":
            batch = batch[..., ::-1]
        batch = np.ascontiguousarray(batch)  # no copy for a contiguous RGB batch
        names = list(names)
        if self.meta.input_shape[0] == -1 or len(batch) == self.meta.input_shape[0]:
            outs = self.session.run(names, {INPUT: batch})
        else:  # a graph with a fixed batch size: one image at a time
            parts = [self.session.run(names, {INPUT: batch[i : i + 1]}) for i in range(len(batch))]
            outs = [np.concatenate([p[k] for p in parts]) for k in range(len(names))]
        n = len(batch)
        try:
            return [o.reshape(n, h, w).astype(np.float32 if nm == "probability" else o.dtype, copy=False)
                    for nm, o in zip(names, outs)]
        except ValueError:
            shapes = ", ".join(f"{nm} {o.shape}" for nm, o in zip(names, outs))
            raise ModelError(f"model outputs: expected [N, {h}, {w}], got {shapes}") from None

    def segment(self, images: list[np.ndarray], probability: bool = True
                ) -> tuple[list[np.ndarray | None], list[np.ndarray], float]:
        """RGB images of any size -> their probabilities and bool masks at their own sizes.

        An image of another size than the model's is resized in (area when shrinking,
        bilinear when growing); its probability is resized back bilinearly and thresholded at
        ``roadtrace.threshold``.  Returns (probabilities, masks, milliseconds in the model).
        ``probability=False``: the probabilities are None where they were not needed (images
        at the model's size then cost only the mask, a zero-copy bool view of the model's).
        """
        h, w = self.size
        ins, same = [], []
        for img in images:
            if img.shape[:2] == (h, w):
                ins.append(img)
                same.append(True)
            else:
                shrink = img.shape[0] * img.shape[1] > h * w
                ins.append(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR))
                same.append(False)
        batch = ins[0][None] if len(ins) == 1 else np.stack(ins)
        need_prob = probability or not all(same)
        t0 = time.perf_counter()
        if need_prob:
            prob, mask = self._run(batch, OUTPUTS)
        else:
            (mask,) = self._run(batch, ("mask",))
            prob = None
        ms = (time.perf_counter() - t0) * 1e3
        probs, masks = [], []
        for i, img in enumerate(images):
            if same[i]:
                probs.append(prob[i] if probability else None)
                m = mask[i]
                masks.append(m.view(np.bool_) if m.dtype == np.uint8 and _is_01(m) else m != 0)
            else:
                p = cv2.resize(prob[i], (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR)
                probs.append(p if probability else None)
                masks.append(p > self.meta.threshold)
        return probs, masks, ms


def _is_01(m: np.ndarray) -> bool:
    """Whether a uint8 mask holds only 0 and 1 (the contract), so it can be viewed as bool."""
    return int(m.max(initial=0)) <= 1
