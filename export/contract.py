"""The ONNX segmenter contract (docs/CONTRACTS.md) and a torch-free reference model of it.

``reference_model`` builds a tiny graph that follows the contract exactly (uint8 NHWC RGB in,
``probability`` and ``mask`` out, the ``roadtrace.*`` metadata props) without torch, so the
service's tests and benchmarks can run against a real ONNX file: probability is a weighted
sum of the colour channels / 255, with unequal weights so a colour-order mistake shows.
"""
from __future__ import annotations

from pathlib import Path

from roadtrace.core.contract import INPUT, MASK, PROBABILITY, metadata_props

REFERENCE_WEIGHTS = (0.6, 0.3, 0.1)  # R, G, B


def reference_model(path: str | Path, h: int, w: int, threshold: float = 0.5,
                    batch: str | int = "N", props: dict | None = None,
                    arch: str = "reference-weighted-sum", weights=REFERENCE_WEIGHTS) -> Path:
    """Write the reference contract model to ``path``; ``props`` override/extend the metadata
    (a None value removes a key)."""
    import onnx
    from onnx import TensorProto, helper

    nodes = [
        helper.make_node("Cast", [INPUT], ["x"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["x", "w"], ["xw"]),
        helper.make_node("ReduceSum", ["xw", "axes"], ["s"], keepdims=0),
        helper.make_node("Div", ["s", "k255"], [PROBABILITY]),
        helper.make_node("Greater", [PROBABILITY, "thr"], ["b"]),
        helper.make_node("Cast", ["b"], [MASK], to=TensorProto.UINT8),
    ]
    inits = [
        helper.make_tensor("w", TensorProto.FLOAT, [3], list(weights)),
        helper.make_tensor("axes", TensorProto.INT64, [1], [3]),
        helper.make_tensor("k255", TensorProto.FLOAT, [], [255.0]),
        helper.make_tensor("thr", TensorProto.FLOAT, [], [threshold]),
    ]
    graph = helper.make_graph(
        nodes, "road_contract_reference",
        [helper.make_tensor_value_info(INPUT, TensorProto.UINT8, [batch, h, w, 3])],
        [helper.make_tensor_value_info(PROBABILITY, TensorProto.FLOAT, [batch, h, w]),
         helper.make_tensor_value_info(MASK, TensorProto.UINT8, [batch, h, w])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = metadata_props(h, w, threshold, arch, [], "fp32", "reference")
    meta.update(props or {})
    helper.set_model_props(model, {k: v for k, v in meta.items() if v is not None})
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, str(path))
    return path
