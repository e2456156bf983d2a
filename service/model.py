"""The ONNX road segmenter behind both segment services (roadtrace.v1 and KServe v2).

Reads the file written under the ONNX contract (docs/CONTRACTS.md): input ``image`` uint8
[N, H, W, 3], outputs ``probability`` float32 and ``mask`` uint8 [N, H, W], and the
``roadtrace.*`` metadata props.  onnxruntime only: nothing here imports torch.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from roadtrace.core import contract
from roadtrace.core.contract import INPUT, OUTPUTS, ContractError, ContractMeta

ModelError = ContractError  # the model file breaks the ONNX contract or cannot be loaded; .field names what


@dataclass(frozen=True)
class ModelMeta(ContractMeta):
    """The contract's metadata (``core.contract.ContractMeta``) plus the file and session."""

    path: str = ""
    name: str = ""
    sha256: str = ""
    providers: tuple[str, ...] = ()
    input_shape: tuple[int, ...] = ()  # graph dims, -1 where symbolic
    output_shapes: dict = field(default_factory=dict)

    @property
    def metadata(self) -> dict:
        return self.props


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
        inputs = {i.name: (i.type, i.shape) for i in self.session.get_inputs()}
        outputs = {o.name: o.type for o in self.session.get_outputs()}
        shape = contract.check_io(inputs, outputs)
        c = contract.read_metadata(self.session.get_modelmeta().custom_metadata_map, shape)
        h, w = c.input_height, c.input_width
        return ModelMeta(
            **{f.name: getattr(c, f.name) for f in fields(ContractMeta)},
            path=str(path),
            name=path.stem,
            sha256=_sha256(path),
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

        An image of another size than the model's is resized in and its probability back by
        the contract's one rule (``core.contract``: area when shrinking in both dimensions,
        else bilinear; bilinear back), then thresholded at ``roadtrace.threshold``.  Returns
        (probabilities, masks, milliseconds in the model).  ``probability=False``: the
        probabilities are None where they were not needed (images at the model's size then
        cost only the mask, a zero-copy bool view of the model's).
        """
        h, w = self.size
        ins, same = [], []
        for img in images:
            same.append(img.shape[:2] == (h, w))
            ins.append(img if same[-1] else contract.resize_image(img, h, w))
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
                p = contract.resize_probability(prob[i], img.shape[0], img.shape[1])
                probs.append(p if probability else None)
                masks.append(p > self.meta.threshold)
        return probs, masks, ms


def _is_01(m: np.ndarray) -> bool:
    """Whether a uint8 mask holds only 0 and 1 (the contract), so it can be viewed as bool."""
    return int(m.max(initial=0)) <= 1
