"""The ONNX segmenter contract (docs/CONTRACTS.md), spelled once: names, metadata, resizing.

A contract model takes ``image`` uint8 [N, H, W, 3] (NHWC, RGB unless the metadata says BGR)
and returns ``probability`` float32 [N, H, W] and ``mask`` uint8 [N, H, W]; its
``roadtrace.*`` metadata props give the input size, the threshold and where it came from.
Export writes the metadata with ``metadata_props``; the service and offline prediction read
it with the one strict reader ``read_metadata`` and check the graph with ``check_io``; both
resize with ``resize_image`` / ``resize_probability``.  Nothing heavy: numpy and OpenCV
(resizing), no onnx, onnxruntime or torch -- callers hand in what their runtime reports.

The resize rule (one, for the service, ``roadtrace predict`` and training's data):
an image is resized exactly when its (h, w) differs from the model's (H, W); the
interpolation is area when it shrinks in both dimensions (h >= H and w >= W) and bilinear
otherwise; the probability comes back to (h, w) bilinearly and is thresholded there.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import cv2
import numpy as np

from .errors import RoadtraceError

INPUT = "image"
PROBABILITY = "probability"
MASK = "mask"
OUTPUTS = (PROBABILITY, MASK)
INPUT_TYPE = "tensor(uint8)"  # onnxruntime's spelling of the element types
OUTPUT_TYPES = {PROBABILITY: "tensor(float)", MASK: "tensor(uint8)"}
CONTRACT_VERSION = "1"

META_PREFIX = "roadtrace."
INPUT_HEIGHT = META_PREFIX + "input_height"
INPUT_WIDTH = META_PREFIX + "input_width"
COLOR_ORDER = META_PREFIX + "color_order"
LAYOUT = META_PREFIX + "layout"
THRESHOLD = META_PREFIX + "threshold"
ARCH = META_PREFIX + "arch"
TRAINED_ON = META_PREFIX + "trained_on"
PRECISION = META_PREFIX + "precision"
VERSION = META_PREFIX + "version"
REQUIRED_KEYS = (INPUT_HEIGHT, INPUT_WIDTH, COLOR_ORDER, LAYOUT, THRESHOLD, ARCH, TRAINED_ON,
                 PRECISION, VERSION)
COLOR_ORDERS = ("RGB", "BGR")


class ContractError(RoadtraceError):
    """A model breaks the contract; ``.field`` names the input, output or metadata key."""


@dataclass(frozen=True)
class ContractMeta:
    """What the metadata (and the graph) say, validated."""

    input_height: int
    input_width: int
    threshold: float
    color_order: str
    layout: str
    arch: str
    precision: str
    version: str
    trained_on: tuple[str, ...]
    batch: int  # the graph's batch dimension, -1 when dynamic
    props: dict = field(repr=False, default_factory=dict)


def metadata_props(height: int, width: int, threshold: float, arch: str, trained_on: Sequence[str],
                   precision: str, version: str, color_order: str = "RGB",
                   extras: Mapping[str, str] | None = None) -> dict[str, str]:
    """The contract's metadata props (all strings), plus ``extras`` (keys without the prefix)."""
    props = {
        INPUT_HEIGHT: str(int(height)), INPUT_WIDTH: str(int(width)),
        COLOR_ORDER: color_order, LAYOUT: "NHWC", THRESHOLD: repr(float(threshold)),
        ARCH: str(arch), TRAINED_ON: json.dumps(list(trained_on)), PRECISION: str(precision),
        VERSION: str(version),
    }
    for k, v in (extras or {}).items():
        props[META_PREFIX + k] = str(v)
    return props


def _dim(d) -> int:
    return d if isinstance(d, int) and d > 0 else -1


def check_io(inputs: Mapping[str, tuple[str, Sequence]], outputs: Mapping[str, str]) -> tuple[int, ...]:
    """The graph's names and types: ``inputs`` {name: (type, shape)}, ``outputs`` {name: type}
    as onnxruntime reports them.  Returns the input shape, -1 where symbolic."""
    if INPUT not in inputs:
        raise ContractError(f"model input {INPUT!r}", f"missing (inputs: {', '.join(inputs)})")
    typ, shape = inputs[INPUT]
    if typ != INPUT_TYPE:
        raise ContractError(f"model input {INPUT!r}", f"must be uint8, got {typ}")
    dims = tuple(_dim(d) for d in shape)
    if len(dims) != 4 or dims[3] not in (3, -1):
        raise ContractError(f"model input {INPUT!r}", f"must be [N, H, W, 3] (NHWC), got {list(shape)}")
    for name in OUTPUTS:
        if name not in outputs:
            raise ContractError(f"model output {name!r}", f"missing (outputs: {', '.join(outputs)})")
        if outputs[name] != OUTPUT_TYPES[name]:
            want = "float32" if name == PROBABILITY else "uint8"
            raise ContractError(f"model output {name!r}", f"must be {want}, got {outputs[name]}")
    return dims


def _meta_int(props: Mapping[str, str], key: str, graph_dim: int) -> int:
    raw = props.get(key)
    if raw is None:
        if graph_dim > 0:
            return graph_dim
        raise ContractError(f"metadata {key}", "missing, and the graph's dimension is symbolic")
    try:
        v = int(raw)
    except ValueError:
        raise ContractError(f"metadata {key}", f"expected an integer, got {raw!r}") from None
    if v <= 0:
        raise ContractError(f"metadata {key}", f"must be > 0, got {v}")
    if graph_dim > 0 and graph_dim != v:
        raise ContractError(f"metadata {key}", f"{v} differs from the graph's input dimension {graph_dim}")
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


def read_metadata(props: Mapping[str, str], input_shape: Sequence[int] = (-1, -1, -1, 3)) -> ContractMeta:
    """The one (strict) metadata reader.  Sizes fall back to the graph's static dimensions
    and must agree with them; threshold in [0, 1] (default 0.5); color order RGB or BGR;
    layout NHWC only."""
    props = dict(props)
    dims = tuple(_dim(d) for d in input_shape)
    h = _meta_int(props, INPUT_HEIGHT, dims[1])
    w = _meta_int(props, INPUT_WIDTH, dims[2])
    raw_thr = props.get(THRESHOLD, "0.5")
    try:
        thr = float(raw_thr)
    except ValueError:
        raise ContractError(f"metadata {THRESHOLD}", f"expected a number, got {raw_thr!r}") from None
    if not 0.0 <= thr <= 1.0:
        raise ContractError(f"metadata {THRESHOLD}", f"must lie in [0, 1], got {thr}")
    color = props.get(COLOR_ORDER, "RGB").upper()
    if color not in COLOR_ORDERS:
        raise ContractError(f"metadata {COLOR_ORDER}", f"must be RGB or BGR, got {color!r}")
    layout = props.get(LAYOUT, "NHWC").upper()
    if layout != "NHWC":
        raise ContractError(f"metadata {LAYOUT}", f"only NHWC is served, got {layout!r}")
    return ContractMeta(
        input_height=h, input_width=w, threshold=thr, color_order=color, layout=layout,
        arch=props.get(ARCH, ""), precision=props.get(PRECISION, ""), version=props.get(VERSION, ""),
        trained_on=_trained_on(props.get(TRAINED_ON)), batch=dims[0], props=props,
    )


# ------------------------------------------------------------------------------ resizing
def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w, 3) uint8 -> (height, width, 3): unchanged when the size is the model's; area
    when shrinking in both dimensions, else bilinear (module doc)."""
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    interp = cv2.INTER_AREA if h >= height and w >= width else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interp)


def resize_probability(prob: np.ndarray, height: int, width: int) -> np.ndarray:
    """A model-size probability map back to the image's (height, width), bilinearly."""
    if prob.shape == (height, width):
        return prob
    return cv2.resize(prob, (width, height), interpolation=cv2.INTER_LINEAR)
