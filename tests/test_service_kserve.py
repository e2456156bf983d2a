"""The KServe v2 endpoint, driven by tritonclient.grpc unchanged (same server and port)."""
from __future__ import annotations

import queue

import numpy as np
import pytest
import tritonclient.grpc as tc
from tritonclient.grpc import model_config_pb2 as triton_config_pb2
from tritonclient.grpc import service_pb2 as triton_pb2
from tritonclient.grpc import service_pb2_grpc as triton_grpc
from tritonclient.utils import InferenceServerException

from test_service_support import H, W, direct, image, model_path, seg_server, segmenter  # noqa: F401

from roadtrace.service import protos
from roadtrace.service.config import ServiceConfig
from roadtrace.service.server import serve_segment

MODEL = "road_segmentation"


@pytest.fixture
def triton(seg_server):
    c = tc.InferenceServerClient(seg_server.target)
    yield c
    c.close()


def _fields(desc) -> dict:
    out = {}
    for f in desc.fields:
        tname = (f.message_type or f.enum_type).full_name if (f.message_type or f.enum_type) else None
        out[f.number] = (f.name, f.type, f.is_repeated, tname)
    return out


def _walk(desc, prefix=""):
    yield prefix + desc.name, desc
    for n in desc.nested_types:
        yield from _walk(n, prefix + desc.name + ".")


def test_message_definitions_match_tritonclients():
    """Every message, field number, type and RPC of our proto is the one Triton's client uses.

    Both live in one process: ours in a private descriptor pool, Triton's in the default one."""
    ours = protos.kserve_pool()
    compared = 0
    for fname, theirs_fd in (("kserve/grpc_service.proto", triton_pb2.DESCRIPTOR),
                             ("kserve/model_config.proto", triton_config_pb2.DESCRIPTOR)):
        fd = ours.FindFileByName(fname)
        for top in fd.message_types_by_name.values():
            for name, desc in _walk(top):
                theirs = theirs_fd.pool.FindMessageTypeByName("inference." + name)
                mine, their = _fields(desc), _fields(theirs)
                for number, spec in mine.items():
                    assert their.get(number) == spec, f"inference.{name} field {number}: {spec} vs {their.get(number)}"
                    compared += 1
        for e in fd.enum_types_by_name.values():
            theirs = theirs_fd.pool.FindEnumTypeByName("inference." + e.name)
            assert {v.name: v.number for v in e.values} == {v.name: v.number for v in theirs.values}
    assert compared > 60
    svc = protos.kserve_service_descriptor()
    theirs = triton_pb2.DESCRIPTOR.services_by_name["GRPCInferenceService"]
    for m in svc.methods:
        t = theirs.methods_by_name[m.name]
        assert (m.input_type.full_name, m.output_type.full_name, m.client_streaming, m.server_streaming) == (
            t.input_type.full_name, t.output_type.full_name, t.client_streaming, t.server_streaming)


def test_health_and_metadata(triton, seg_server):
    assert triton.is_server_live() and triton.is_server_ready()
    assert triton.is_model_ready(MODEL) and triton.is_model_ready(MODEL, "1")
    assert not triton.is_model_ready("other_model") and not triton.is_model_ready(MODEL, "7")
    assert triton.get_server_metadata(as_json=True)["name"] == "roadtrace"
    meta = triton.get_model_metadata(MODEL, as_json=True)
    assert meta["inputs"] == [{"name": "image", "datatype": "UINT8", "shape": ["-1", str(H), str(W), "3"]}]
    assert {o["name"]: o["datatype"] for o in meta["outputs"]} == {"probability": "FP32", "mask": "UINT8"}
    cfg = triton.get_model_config(MODEL).config
    assert cfg.platform == "onnxruntime_onnx" and [i.name for i in cfg.input] == ["image"]
    assert list(cfg.input[0].dims) == [-1, H, W, 3] and cfg.input[0].data_type == triton_config_pb2.TYPE_UINT8
    assert [m.name for m in triton.get_model_repository_index().models] == [MODEL]
    with pytest.raises(InferenceServerException) as ei:
        triton.get_model_metadata("nope")
    assert "NOT_FOUND" in ei.value.status()


def test_infer_batch_with_raw_input_contents(triton, model_path):
    imgs = np.stack([image(10), image(11)])
    inp = tc.InferInput("image", list(imgs.shape), "UINT8")
    inp.set_data_from_numpy(imgs)  # tritonclient sends raw_input_contents
    res = triton.infer(MODEL, [inp], request_id="r1")
    assert res.get_response().id == "r1"
    prob, mask = res.as_numpy("probability"), res.as_numpy("mask")
    assert prob.dtype == np.float32 and mask.dtype == np.uint8 and mask.shape == (2, H, W)
    for i, img in enumerate(imgs):
        p, m = direct(model_path, img)
        np.testing.assert_array_equal(prob[i], p)
        assert np.array_equal(mask[i] != 0, m)
    only = triton.infer(MODEL, [inp], outputs=[tc.InferRequestedOutput("mask")])
    assert only.as_numpy("probability") is None and np.array_equal(only.as_numpy("mask"), mask)


def test_infer_with_typed_contents_through_tritons_stub(seg_server, model_path):
    import grpc

    img = image(12)
    req = triton_pb2.ModelInferRequest(model_name=MODEL)
    t = req.inputs.add(name="image", datatype="UINT8", shape=[1, H, W, 3])
    t.contents.uint_contents.extend(img.ravel().tolist())
    with grpc.insecure_channel(seg_server.target) as ch:
        resp = triton_grpc.GRPCInferenceServiceStub(ch).ModelInfer(req, timeout=20)
    names = [o.name for o in resp.outputs]
    mask = np.frombuffer(resp.raw_output_contents[names.index("mask")], np.uint8).reshape(H, W)
    assert np.array_equal(mask != 0, direct(model_path, img)[1])


def test_stream_infer(triton, model_path):
    results: queue.Queue = queue.Queue()
    triton.start_stream(callback=lambda result, error: results.put((result, error)))
    imgs = [image(20 + i) for i in range(3)]
    try:
        for i, img in enumerate(imgs):
            inp = tc.InferInput("image", [1, H, W, 3], "UINT8")
            inp.set_data_from_numpy(img[None])
            triton.async_stream_infer(MODEL, [inp], request_id=str(i))
        got = [results.get(timeout=20) for _ in imgs]
    finally:
        triton.stop_stream()
    for (result, error), img, i in zip(got, imgs, range(3)):
        assert error is None and result.get_response().id == str(i)
        assert np.array_equal(result.as_numpy("mask")[0] != 0, direct(model_path, img)[1])


@pytest.mark.parametrize("dtype, shape, nbytes, field", [
    ("FP32", [1, H, W, 3], H * W * 3 * 4, "inputs[0].datatype"),
    ("UINT8", [1, H, W], H * W, "inputs[0].shape"),
    ("UINT8", [1, H, W, 3], H * W * 3 - 5, "raw_input_contents[0]"),
])
def test_bad_infer_requests_are_invalid_argument(triton, seg_server, dtype, shape, nbytes, field):
    import grpc

    req = triton_pb2.ModelInferRequest(model_name=MODEL)
    req.inputs.add(name="image", datatype=dtype, shape=shape)
    req.raw_input_contents.append(b"\0" * nbytes)
    with grpc.insecure_channel(seg_server.target) as ch:
        with pytest.raises(grpc.RpcError) as ei:
            triton_grpc.GRPCInferenceServiceStub(ch).ModelInfer(req, timeout=10)
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT and ei.value.details().startswith(field)
    inp = tc.InferInput("image", [1, H, W, 3], "UINT8")
    inp.set_data_from_numpy(image(0)[None])
    assert triton.infer(MODEL, [inp]).as_numpy("mask").shape == (1, H, W)  # still serving


def test_triton_client_with_bearer_token(segmenter):
    running = serve_segment(ServiceConfig(port=0, token="s3cret-token"), model=segmenter)
    try:
        c = tc.InferenceServerClient(running.target)
        inp = tc.InferInput("image", [1, H, W, 3], "UINT8")
        inp.set_data_from_numpy(image(0)[None])
        with pytest.raises(InferenceServerException) as ei:
            c.infer(MODEL, [inp])
        assert "UNAUTHENTICATED" in ei.value.status()
        res = c.infer(MODEL, [inp], headers={"authorization": "Bearer s3cret-token"})
        assert res.as_numpy("mask").shape == (1, H, W)
        c.close()
    finally:
        running.stop(grace=0)
