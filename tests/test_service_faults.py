"""The faults of issue 13 (a fuzzing pass), one test each: every one failed before its fix."""
from __future__ import annotations

import logging
import struct
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from test_service_support import H, W, image, jpeg, model_path, png, segmenter  # noqa: F401
from test_service_autolabel import make_frames

from roadtrace.service import codec
from roadtrace.service.client import AutolabelClient, SegmentClient, frame_message, segment_request, seg_grpc, seg_pb
from roadtrace.service.config import ServiceConfig
from roadtrace.service.server import serve_autolabel, serve_segment

SEG = "roadtrace.v1.RoadSegmentation"
SERVING = health_pb2.HealthCheckResponse.SERVING


def _health(target: str, service: str = "", timeout: float = 2.0):
    with grpc.insecure_channel(target) as ch:
        return health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=service),
                                                    timeout=timeout).status


def _rpc_error(fn):
    with pytest.raises(grpc.RpcError) as ei:
        fn()
    return ei.value


# ---------------------------------------------------------------------------- 1. idle streams
def test_idle_streams_neither_starve_the_server_nor_live_forever(segmenter):
    running = serve_segment(ServiceConfig(port=0, workers=8, max_streams=4, stream_idle_s=1.0, kserve=False),
                            model=segmenter)
    release = threading.Event()
    channels, calls = [], []

    def silent():  # a client that opens a stream and never sends
        release.wait(30)
        return
        yield

    try:
        for _ in range(8):
            ch = grpc.insecure_channel(running.target)
            channels.append(ch)
            calls.append(seg_grpc.RoadSegmentationStub(ch).SegmentStream(silent(), timeout=30))
        time.sleep(0.3)
        t0 = time.monotonic()
        assert _health(running.target, SEG) == SERVING
        with SegmentClient(running.target, timeout=3) as c:
            assert c.segment(image(0), raw_mask=True).mask.shape == (H, W)
        codes = []
        for call in calls:  # 4 over the limit refused at once, 4 ended when idle for 1 s
            try:
                list(call)
                codes.append(grpc.StatusCode.OK)
            except grpc.RpcError as e:
                codes.append(e.code())
        assert sorted(c.name for c in codes) == ["CANCELLED"] * 4 + ["RESOURCE_EXHAUSTED"] * 4
        assert time.monotonic() - t0 < 10.0  # 1 s idle limit; far below the 30 s the streams asked
        servicer = running.servicers[SEG]
        deadline = time.monotonic() + 5  # the client sees CANCELLED before the handler's own exit
        while servicer.stats["streams"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert servicer.stats["streams"] == 0
    finally:
        release.set()
        for ch in channels:
            ch.close()
        running.stop(grace=0)


def test_streams_whose_client_never_reads_are_ended(segmenter):
    running = serve_segment(ServiceConfig(port=0, workers=4, max_streams=2, stream_idle_s=1.0, kserve=False,
                                          max_image_pixels=4_000_000, max_message_bytes=32 * 2**20),
                            model=segmenter)
    big = image(1, 1000, 1500)
    req = segment_request(big, raw_mask=True, probability=True)  # 7.5 MB back per request
    channels, calls = [], []
    try:
        for _ in range(2):
            ch = grpc.insecure_channel(running.target, options=[("grpc.max_receive_message_length", 64 * 2**20)])
            channels.append(ch)
            calls.append(seg_grpc.RoadSegmentationStub(ch).SegmentStream(iter([req] * 40), timeout=60))
        time.sleep(2.5)  # the server is blocked sending to both; the idle limit ends them
        assert _health(running.target, SEG) == SERVING
        with SegmentClient(running.target, timeout=5) as c:
            assert c.segment(image(0)).mask.shape == (H, W)
        deadline = time.monotonic() + 5
        while running.servicers[SEG].stats["streams"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert running.servicers[SEG].stats["streams"] == 0
    finally:
        for c in calls:
            c.cancel()
        for ch in channels:
            ch.close()
        running.stop(grace=0)


# ---------------------------------------------------------------------------- 2. and 5. autolabel worker
def _al_request(client, frames, params=None):
    pb = client.pb
    parts = client._header_parts(frames[0], params, True)
    req = pb.AutolabelBatchRequest(**parts)
    for i, f in enumerate(frames):
        req.frames.append(frame_message(f, pb, i))
    return req


@pytest.fixture
def worker_server(tmp_path):
    from autolabel_fakes import CountingFactory

    log = tmp_path / "loads.txt"
    t0 = time.time()
    running = serve_autolabel(ServiceConfig(port=0, grace_s=1.0), factory=CountingFactory(str(log), load_s=0.3))
    started = time.time()
    client = AutolabelClient(running.target, timeout=30)
    yield running, client, log, (t0, started)
    client.close()
    running.stop(grace=0)


def test_unbounded_params_are_refused_with_the_maximum(worker_server):
    running, client, _, _ = worker_server
    frames = make_frames(1)
    err = _rpc_error(lambda: client.stub.AutolabelBatch(_al_request(client, frames, {"crf_iterations": 1000000}),
                                                         timeout=5))
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details().startswith("params.crf_iterations: 1000000 exceeds the server's maximum")
    err = _rpc_error(lambda: client.stub.AutolabelBatch(_al_request(client, frames, {"trajectory_length": 1e9}),
                                                         timeout=5))
    assert err.details().startswith("params.trajectory_length:")


def test_a_gil_holding_frame_ends_at_the_deadline_and_health_answers(worker_server):
    running, client, log, _ = worker_server
    frames = make_frames(2)
    object.__setattr__(frames[1], "name", "hog")
    result: dict = {}

    def call():
        t0 = time.monotonic()
        try:
            client.stub.AutolabelBatch(_al_request(client, frames), timeout=2.0)
        except grpc.RpcError as e:
            result["code"] = e.code()
        result["s"] = time.monotonic() - t0

    t = threading.Thread(target=call)
    t.start()
    time.sleep(0.8)  # inside the hog
    t0 = time.monotonic()
    assert _health(running.target, "roadtrace.v1.Autolabel", timeout=2) == SERVING
    assert time.monotonic() - t0 < 1.0
    t.join(10)
    assert result["code"] == grpc.StatusCode.DEADLINE_EXCEEDED and result["s"] < 3.5
    # the worker was ended and a fresh one (loaded once more) serves the next call
    res = client.label_batch(make_frames(1), raw=True, timeout=30)
    assert res[0].status == client.pb.FRAME_STATUS_OK
    assert len(log.read_text().splitlines()) == 2


def test_shutdown_ends_a_gil_holding_frame_within_the_grace(worker_server):
    running, client, _, _ = worker_server
    frames = make_frames(1)
    object.__setattr__(frames[0], "name", "hog")
    threading.Thread(target=lambda: _rpc_error(
        lambda: client.stub.AutolabelBatch(_al_request(client, frames), timeout=60)), daemon=True).start()
    time.sleep(0.8)
    t0 = time.monotonic()
    running.stop(grace=1.0)
    assert time.monotonic() - t0 < 3.0


def test_backbone_loads_once_before_serving(worker_server):
    running, client, log, (t0, started) = worker_server
    loads = log.read_text().splitlines()
    assert len(loads) == 1 and t0 < float(loads[0].split()[1]) < started  # loaded before serve returned
    for _ in range(3):
        assert client.label_batch(make_frames(2), raw=True)[0].status == client.pb.FRAME_STATUS_OK
    assert len(log.read_text().splitlines()) == 1


# ---------------------------------------------------------------------------- 3. crafted JPEG
def _crafted_jpeg(w: int, h: int) -> bytes:
    data = bytearray(jpeg(image(0, 16, 16)))
    i = 2
    while True:  # patch the frame header's size
        marker, length = data[i + 1], struct.unpack(">H", data[i + 2:i + 4])[0]
        if marker == 0xC0:
            data[i + 5:i + 9] = struct.pack(">HH", h, w)
            break
        i += 2 + length
    j = data.index(b"\xff\xdb")  # a stray byte before DQT: decoders skip it, naive parsers stop
    return bytes(data[:j] + b"\x00" + data[j:])


def test_crafted_jpeg_is_refused_before_decoding():
    bomb = _crafted_jpeg(12000, 12000)
    assert len(bomb) < 1200
    t0 = time.perf_counter()
    with pytest.raises(codec.TooLarge, match="12000x12000"):
        codec._decode_encoded(bomb, "image.encoded", 4096 * 4096)
    assert time.perf_counter() - t0 < 0.2
    headless = b"\xff\xd8\xff\xe0\x00\x10JFIF" + b"\x00" * 40  # no frame header at all
    with pytest.raises(codec.InputError, match="size cannot be read from its header"):
        codec._decode_encoded(headless, "image.encoded", 4096 * 4096)
    ok = _crafted_jpeg(16, 16)  # the stray byte alone is tolerated, as decoders do
    assert codec._decode_encoded(ok, "image.encoded", 4096 * 4096).shape == (16, 16, 3)


def test_the_decoder_itself_is_capped():
    import os

    from roadtrace.service import codec as c  # importing the codec sets the cap

    assert int(os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"]) <= 2**28
    assert c.DECODER_MAX_PIXELS == int(os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"])


# ---------------------------------------------------------------------------- 4. NaN params
@pytest.mark.parametrize("params, field", [
    ({"crf_iterations": float("nan")}, "params.crf_iterations"),
    ({"track_width": float("inf")}, "params.track_width"),
    ({"center_scan_loc": [2.0, float("-inf"), -2.1]}, "params.center_scan_loc[1]"),
])
def test_nan_or_infinity_in_params_names_the_field(params, field):
    from test_service_autolabel import FakePipeline

    log: list = []
    running = serve_autolabel(ServiceConfig(port=0), factory=lambda cfg: FakePipeline(cfg, log))
    try:
        with AutolabelClient(running.target, timeout=10) as client:
            err = _rpc_error(lambda: client.stub.AutolabelBatch(_al_request(client, make_frames(1), params)))
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert err.details().startswith(f"{field}: must be a finite number"), err.details()
    finally:
        running.stop(grace=0)


# ---------------------------------------------------------------------------- 6. answers too large
def test_an_answer_too_large_to_send_is_refused_before_the_work(segmenter):
    runs = []
    running = serve_segment(ServiceConfig(port=0, max_message_bytes=4 * 2**20, max_image_pixels=20_000_000),
                            model=segmenter, before_run=lambda: runs.append(1))
    try:
        big = png(np.zeros((2000, 2000, 3), np.uint8))  # small to send, 4 MB + 16 MB to answer
        with SegmentClient(running.target, timeout=10) as c:
            err = _rpc_error(lambda: c.segment(big, raw_mask=True, probability=True))
            assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "max_message_bytes" in err.details() and err.details().startswith("image")
            assert c.segment(big, raw_mask=True).mask.shape == (2000, 2000)  # 4 MB: fits, is served
        assert len(runs) == 1
        import tritonclient.grpc as tc

        kc = tc.InferenceServerClient(running.target)
        x = np.zeros((1, 900, 1000, 3), np.uint8)  # 2.7 MB in; 3.6 MB + 0.9 MB out
        inp = tc.InferInput("image", list(x.shape), "UINT8")
        inp.set_data_from_numpy(x)
        with pytest.raises(Exception) as ei:
            kc.infer("road_segmentation", [inp], outputs=[tc.InferRequestedOutput("probability"),
                                                          tc.InferRequestedOutput("mask")])
        assert "RESOURCE_EXHAUSTED" in str(ei.value) and "max_message_bytes" in str(ei.value)
        assert running.servicers["inference.GRPCInferenceService"].stats["infers"] == 0
        kc.close()
    finally:
        running.stop(grace=0)


# ---------------------------------------------------------------------------- 7. the real address
def test_a_public_bind_logs_its_real_address_and_warns(segmenter, caplog):
    caplog.set_level(logging.INFO, logger="roadtrace.service.server")
    running = serve_segment(ServiceConfig(port=0, host="0.0.0.0"), model=segmenter)
    try:
        assert running.address == f"0.0.0.0:{running.port}"
        text = caplog.text
        assert f"0.0.0.0:{running.port}" in text and f"127.0.0.1:{running.port}" not in text
        warns = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert any("neither TLS nor a token" in r.getMessage() for r in warns)
    finally:
        running.stop(grace=0)
    caplog.clear()
    running = serve_segment(ServiceConfig(port=0, host="127.0.0.1"), model=segmenter)
    running.stop(grace=0)
    assert not [r for r in caplog.records if r.levelno == logging.WARNING]


# ---------------------------------------------------------------------------- 8. malformed, auth, id
def test_malformed_protobuf_is_invalid_argument_with_one_log_line(segmenter, caplog):
    running = serve_segment(ServiceConfig(port=0), model=segmenter)
    caplog.set_level(logging.DEBUG)
    try:
        with grpc.insecure_channel(running.target) as ch:
            raw = ch.unary_unary(f"/{SEG}/Segment")
            bad_utf8 = b"\x22\x02\xff\xfe"  # field 4 (id), 2 bytes that are not UTF-8
            for body in (b"\xff\xff\xff\xff", bad_utf8):
                caplog.clear()
                err = _rpc_error(lambda: raw(body, timeout=5))
                assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, err
                assert err.details().startswith("request: cannot parse roadtrace.v1.SegmentRequest")
                lines = [r for r in caplog.records if "Segment" in r.getMessage() or r.exc_info]
                assert len(lines) <= 1 and not any(r.exc_info for r in caplog.records)
                assert "Traceback" not in caplog.text
            stream = ch.stream_stream(f"/{SEG}/SegmentStream")
            err = _rpc_error(lambda: list(stream(iter([b"\xff\xff\xff\xff"]), timeout=5)))
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    finally:
        running.stop(grace=0)


def test_unauthenticated_callers_learn_nothing_of_the_methods(segmenter):
    running = serve_segment(ServiceConfig(port=0, token="tok-123"), model=segmenter)
    try:
        with grpc.insecure_channel(running.target) as ch:
            for method in (f"/{SEG}/NoSuchMethod", "/no.such.Service/Call", f"/{SEG}/Segment"):
                err = _rpc_error(lambda: ch.unary_unary(method)(b"\xff\xff", timeout=5))
                assert err.code() == grpc.StatusCode.UNAUTHENTICATED, (method, err)
    finally:
        running.stop(grace=0)


def test_request_id_length_is_limited(segmenter):
    running = serve_segment(ServiceConfig(port=0), model=segmenter)
    try:
        with SegmentClient(running.target, timeout=5) as c:
            req = segment_request(image(0), id="x" * 257)
            err = _rpc_error(lambda: c.stub.Segment(req))
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("id: 257 characters")
            assert c.stub.Segment(segment_request(image(0), id="x" * 256)).id == "x" * 256
    finally:
        running.stop(grace=0)


# ---------------------------------------------------------------------------- 9. degenerate frames
def test_degenerate_frames_fail_that_frame():
    from test_service_autolabel import FakePipeline

    log: list = []
    running = serve_autolabel(ServiceConfig(port=0), factory=lambda cfg: FakePipeline(cfg, log))
    try:
        with AutolabelClient(running.target, timeout=10) as client:
            pb = client.pb
            frames = make_frames(6)
            req = _al_request(client, frames)
            req.frames[1].scan.points, req.frames[1].scan.ring = b"", b""  # empty scan
            req.frames[2].scan.ring = (np.arange(40) % 4).astype("<u2").tobytes()  # 4 populated rings
            req.frames[3].pose_id = len(frames) + 2  # the last pose: nothing left to follow
            req.frames[4].image.raw.CopyFrom(seg_pb.RawImage(**codec.raw_image_fields(np.zeros((8, 8, 3), np.uint8))))
            req.frames[4].calibration.CopyFrom(req.calibration)
            K = np.array([[1000.0, 0, 612], [0, 1000.0, 200], [0, 0, 1]])
            req.frames[4].calibration.camera_matrix[:] = K.ravel().tolist()  # calibrated for 1224x400
            bad = req.frames[5].calibration
            bad.CopyFrom(req.calibration)
            ext = np.array(bad.extrinsics).reshape(4, 4)
            ext[:3, :3] *= 2.0  # a scaling: not a rigid transform
            bad.extrinsics[:] = ext.ravel().tolist()
            res = client.stub.AutolabelBatch(req).results
            S = pb.FRAME_STATUS_INVALID_ARGUMENT
            assert res[0].status == pb.FRAME_STATUS_OK
            assert [r.status for r in res[1:]] == [S] * 5, [r.message for r in res]
            assert res[1].message.startswith("frames[1].scan.points: empty")
            assert res[2].message.startswith("frames[2].scan.ring: 4 populated rings")
            assert res[3].message.startswith("frames[3].poses: 1 pose")
            assert res[4].message.startswith("frames[4].calibration.camera_matrix: principal point")
            assert res[5].message.startswith("frames[5].calibration.extrinsics: not a rigid transform")
            assert len(log[0].seen) == 1
    finally:
        running.stop(grace=0)
