"""Shared-memory I/O (Triton's system shared-memory extension and roadtrace.v1's shm source)
and ModelStatistics, with real clients: tritonclient and the project's SegmentClient."""
from __future__ import annotations

import numpy as np
import pytest

from test_service_support import H, W, direct, image, model_path, seg_server, segmenter  # noqa: F401

import grpc

from roadtrace.service.client import SegmentClient, segment_request

tc = pytest.importorskip("tritonclient.grpc")
shm = pytest.importorskip("tritonclient.utils.shared_memory")
from tritonclient.utils import InferenceServerException  # noqa: E402

MODEL = "road_segmentation"


@pytest.fixture
def triton(seg_server):
    with tc.InferenceServerClient(seg_server.target) as c:
        yield c
        c.unregister_system_shared_memory()


def test_tritonclient_shared_memory_in_and_out(triton, model_path):
    x = np.stack([image(3), image(4)])
    n_in, n_mask, n_prob = x.nbytes, 2 * H * W, 2 * H * W * 4
    hin = shm.create_shared_memory_region("in", "/rt_test_in", n_in)
    hout = shm.create_shared_memory_region("out", "/rt_test_out", 64 + n_mask + n_prob)
    try:
        shm.set_shared_memory_region(hin, [x])
        triton.register_system_shared_memory("in", "/rt_test_in", n_in)
        triton.register_system_shared_memory("out", "/rt_test_out", 64 + n_mask + n_prob)
        status = triton.get_system_shared_memory_status(as_json=True)
        assert {r["name"]: int(r["byte_size"]) for r in status["regions"].values()} == {
            "in": n_in, "out": 64 + n_mask + n_prob}
        inp = tc.InferInput("image", list(x.shape), "UINT8")
        inp.set_shared_memory("in", n_in)
        m_out = tc.InferRequestedOutput("mask")
        m_out.set_shared_memory("out", n_mask, offset=64)
        p_out = tc.InferRequestedOutput("probability")
        p_out.set_shared_memory("out", n_prob, offset=64 + n_mask)
        res = triton.infer(MODEL, [inp], outputs=[m_out, p_out])
        assert not res.get_response().raw_output_contents  # nothing came back in the message
        mask = shm.get_contents_as_numpy(hout, np.uint8, [2, H, W], offset=64)
        prob = shm.get_contents_as_numpy(hout, np.float32, [2, H, W], offset=64 + n_mask)
        for i in range(2):
            want_p, want_m = direct(model_path, x[i])
            assert np.array_equal(mask[i] != 0, want_m)
            np.testing.assert_allclose(prob[i], want_p, atol=1e-6)
        # mixed: input in shared memory, mask in the message
        res = triton.infer(MODEL, [inp], outputs=[tc.InferRequestedOutput("mask")])
        assert np.array_equal(res.as_numpy("mask") != 0, mask != 0)
        # errors Triton's way: a region too small, an unknown region, a name taken twice
        small = tc.InferRequestedOutput("probability")
        small.set_shared_memory("out", 10)
        with pytest.raises(InferenceServerException, match="shared_memory_byte_size"):
            triton.infer(MODEL, [inp], outputs=[small])
        ghost = tc.InferInput("image", list(x.shape), "UINT8")
        ghost.set_shared_memory("nope", n_in)
        with pytest.raises(InferenceServerException, match="NOT_FOUND|no shared-memory region"):
            triton.infer(MODEL, [ghost])
        with pytest.raises(InferenceServerException, match="already registered"):
            triton.register_system_shared_memory("in", "/rt_test_in", n_in)
        triton.unregister_system_shared_memory("in")
        assert set(triton.get_system_shared_memory_status(as_json=True).get("regions", {})) == {"out"}
    finally:
        shm.destroy_shared_memory_region(hin)
        shm.destroy_shared_memory_region(hout)


def test_shared_memory_needs_an_existing_object_and_bounds(triton):
    with pytest.raises(InferenceServerException, match="cannot open shared memory"):
        triton.register_system_shared_memory("x", "/rt_no_such_object", 100)
    h = shm.create_shared_memory_region("s", "/rt_test_small", 100)
    try:
        with pytest.raises(InferenceServerException, match="exceeds"):
            triton.register_system_shared_memory("s", "/rt_test_small", 100, offset=50)
        with pytest.raises(InferenceServerException, match="not a shared-memory object name"):
            triton.register_system_shared_memory("t", "/../etc/passwd", 10)
    finally:
        shm.destroy_shared_memory_region(h)


def test_project_client_shared_memory_session(seg_server, model_path):
    with SegmentClient(seg_server.target, timeout=10) as c:
        with c.shared_memory(H, W, probability=True) as s:
            for seed in (5, 6):
                img = image(seed)
                r = s.segment(img)
                want_p, want_m = direct(model_path, img)
                assert np.array_equal(r.mask, want_m)
                np.testing.assert_allclose(r.probability, want_p, atol=1e-6)
                assert r.response.mask.in_shared_memory and not r.response.mask.data
                assert r.road_fraction == pytest.approx(want_m.mean(), abs=1e-6)
            name = s.name
        with pytest.raises(grpc.RpcError) as ei:  # unregistered on close
            req = segment_request(image(0))
            req.mask_shm.region = name
            c.stub.Segment(req)
        assert ei.value.code() == grpc.StatusCode.NOT_FOUND


def test_model_statistics_as_tritonclient_reads_them(seg_server):
    with tc.InferenceServerClient(seg_server.target) as triton:
        before = triton.get_inference_statistics(MODEL, as_json=True)["model_stats"][0]
        x = np.stack([image(1), image(2), image(3)])
        inp = tc.InferInput("image", list(x.shape), "UINT8")
        inp.set_data_from_numpy(x)
        for _ in range(2):
            triton.infer(MODEL, [inp])
        bad = tc.InferInput("image", [1, H, W, 3], "UINT8")
        bad.set_data_from_numpy(np.zeros((1, H, W, 3), np.uint8))
        bad._get_tensor().shape[:] = [1, H, W, 4]  # a malformed request: a failure
        with pytest.raises(InferenceServerException):
            triton.infer(MODEL, [bad])
        with SegmentClient(seg_server.target) as c:  # roadtrace.v1 runs the same model
            c.segment(image(0))
        after = triton.get_inference_statistics(MODEL, as_json=True)["model_stats"][0]
    assert after["name"] == MODEL and after["version"] == "1"

    def d(key, sub="count"):
        return int(after["inference_stats"][key].get(sub, 0)) - int(before["inference_stats"].get(key, {}).get(sub, 0))

    assert int(after["inference_count"]) - int(before.get("inference_count", 0)) == 7  # 2 x 3 + 1 images
    assert int(after["execution_count"]) - int(before.get("execution_count", 0)) == 3
    assert d("success") == 3 and d("fail") == 1
    for phase in ("queue", "compute_input", "compute_infer", "compute_output"):
        assert d(phase) == 3
    assert d("compute_infer", "ns") > 0 and d("success", "ns") >= d("compute_infer", "ns")
    sizes = {int(b["batch_size"]): int(b["compute_infer"]["count"]) for b in after["batch_stats"]}
    assert sizes.get(3, 0) >= 2 and sizes.get(1, 0) >= 1
    assert int(after["last_inference"]) > 0
    with tc.InferenceServerClient(seg_server.target) as triton:
        with pytest.raises(InferenceServerException, match="unknown model"):
            triton.get_inference_statistics("other")
