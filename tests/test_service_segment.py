"""roadtrace.v1.RoadSegmentation against a real in-process server on an ephemeral port."""
from __future__ import annotations

import threading
import time

import cv2
import grpc
import numpy as np
import pytest

from test_service_support import H, W, direct, image, jpeg, png, seg_server, segmenter, model_path  # noqa: F401

from roadtrace.service import codec
from roadtrace.service.client import SegmentClient, seg_grpc, seg_pb, segment_request
from roadtrace.service.config import ServiceConfig
from roadtrace.service.server import serve_segment


@pytest.fixture
def client(seg_server):
    with SegmentClient(seg_server.target, timeout=20) as c:
        yield c


def _rpc_error(fn, *a, **kw) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as ei:
        fn(*a, **kw)
    return ei.value


def test_masks_identical_to_direct_onnxruntime(client, model_path):
    for seed in range(3):
        img = image(seed)
        prob, mask = direct(model_path, img)
        for sent in (img, png(img)):  # raw RGB8 and PNG bytes
            res = client.segment(sent, probability=True, raw_mask=True)
            assert res.mask.shape == (H, W) and np.array_equal(res.mask, mask)
            np.testing.assert_array_equal(res.probability, prob)  # raw float32: bit-exact
        png_res = client.segment(img)  # default: PNG mask (0 / 255)
        assert np.array_equal(codec.read_mask(png_res.response.mask), mask)
        assert png_res.road_fraction == pytest.approx(mask.mean())


def test_bgr_and_gray_raw_inputs_are_converted(client, model_path):
    img = image(7)
    _, mask = direct(model_path, img)
    req = seg_pb.SegmentRequest(mask_encoding=codec.MASK_ENCODING_RAW)
    req.image.raw.CopyFrom(seg_pb.RawImage(height=H, width=W, format=codec.PIXEL_FORMAT_BGR8,
                                           data=img[:, :, ::-1].tobytes()))
    assert np.array_equal(codec.read_mask(client.stub.Segment(req).mask), mask)
    gray = img[:, :, 1]
    _, gmask = direct(model_path, np.repeat(gray[:, :, None], 3, axis=2))
    assert np.array_equal(client.segment(gray).mask, gmask)


def test_other_sizes_are_resized_and_answered_at_input_size(client, model_path):
    img = image(3)
    big = cv2.resize(img, (2 * W, 2 * H), interpolation=cv2.INTER_NEAREST)
    res = client.segment(big, probability=True, raw_mask=True)
    assert res.mask.shape == (2 * H, 2 * W) and res.probability.shape == (2 * H, 2 * W)
    prob, mask = direct(model_path, cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA))
    back = cv2.resize(prob, (2 * W, 2 * H), interpolation=cv2.INTER_LINEAR)
    assert np.array_equal(res.mask, back > 0.5)
    small = client.segment(jpeg(cv2.resize(img, (W // 2, H // 2))))
    assert small.mask.shape == (H // 2, W // 2)


def test_model_info_reports_the_onnx_metadata(client, segmenter):
    info = client.model_info()
    assert (info.input_height, info.input_width, info.color_order, info.layout) == (H, W, "RGB", "NHWC")
    assert info.threshold == pytest.approx(0.5) and info.version == "test-1"
    assert list(info.trained_on) == ["synthetic/a", "synthetic/b"]
    assert info.metadata["roadtrace.arch"] == "weighted-sum-test" and info.sha256 == segmenter.meta.sha256
    assert "CPUExecutionProvider" in info.providers


def test_stream_answers_in_order(client, model_path):
    imgs = [image(100 + i) for i in range(12)]
    ids = [f"cam0/{i:04d}" for i in range(12)]
    results = list(client.segment_stream(imgs, ids=ids, raw_mask=True))
    assert [r.id for r in results] == ids
    assert [r.response.index for r in results] == list(range(12))
    for img, r in zip(imgs, results):
        assert np.array_equal(r.mask, direct(model_path, img)[1])


def test_stream_item_errors_do_not_end_the_stream(client):
    items = [image(1), b"definitely not an image", image(2)]
    results = list(client.segment_stream(items))
    assert results[0].error is None and results[2].error is None and results[2].mask.shape == (H, W)
    assert results[1].error.startswith("INVALID_ARGUMENT: requests[1].image.encoded")


@pytest.mark.parametrize("make, field", [
    (lambda: seg_pb.SegmentRequest(), "image: missing"),
    (lambda: seg_pb.SegmentRequest(image=seg_pb.Image(encoded=b"\x89PNG\r\n\x1a\n" + b"\0" * 40)), "image.encoded"),
    (lambda: seg_pb.SegmentRequest(image=seg_pb.Image(encoded=b"GIF89a...")), "image.encoded: not a JPEG or PNG"),
    (lambda: seg_pb.SegmentRequest(image=seg_pb.Image(raw=seg_pb.RawImage(
        height=H, width=W, format=codec.PIXEL_FORMAT_RGB8, data=b"\0" * (H * W * 3 - 1)))), "image.raw.data"),
    (lambda: seg_pb.SegmentRequest(image=seg_pb.Image(raw=seg_pb.RawImage(
        height=H, width=W, data=b"\0" * (H * W * 3)))), "image.raw.format"),
    (lambda: seg_pb.SegmentRequest(image=seg_pb.Image(raw=seg_pb.RawImage(
        height=0, width=W, format=codec.PIXEL_FORMAT_GRAY8))), "image.raw.height"),
    (lambda: seg_pb.SegmentRequest(image=seg_pb.Image(encoded=png(image(0))), mask_encoding=9), "mask_encoding"),
])
def test_bad_input_is_invalid_argument_naming_the_field(client, make, field):
    err = _rpc_error(client.stub.Segment, make(), timeout=10)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details().startswith(field), err.details()
    assert client.segment(image(0)).mask.shape == (H, W)  # and the server goes on serving


def test_too_large_is_resource_exhausted(client, seg_server):
    # Over max_message_bytes (4 MiB here): gRPC itself refuses the message.
    huge = np.zeros((1200, 1300, 3), np.uint8)
    err = _rpc_error(client.segment, huge)
    assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    # A small PNG that decodes to more pixels than max_image_pixels (1e6): refused from its header.
    bomb = png(np.zeros((1100, 1000), np.uint8))
    assert len(bomb) < 100_000
    err = _rpc_error(client.segment, bomb)
    assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_image_pixels" in err.details()
    assert client.segment(image(0)).mask.shape == (H, W)


def test_eight_clients_fifty_requests_each_no_errors(seg_server, model_path):
    imgs = [image(200 + i) for i in range(8)]
    want = [direct(model_path, im)[1] for im in imgs]
    errors, done = [], [0] * 8

    def worker(k):
        try:
            with SegmentClient(seg_server.target, timeout=30) as c:
                for _ in range(50):
                    res = c.segment(imgs[k], raw_mask=True)
                    if not np.array_equal(res.mask, want[k]):
                        errors.append(f"client {k}: wrong mask")
                    done[k] += 1
        except Exception as e:  # collected, asserted below
            errors.append(f"client {k}: {e!r}")

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert errors == [] and done == [50] * 8


@pytest.fixture
def slow_server(segmenter):
    gate = {"delay": 0.0, "entered": threading.Semaphore(0)}

    def before_run():
        gate["entered"].release()
        time.sleep(gate["delay"])

    running = serve_segment(ServiceConfig(port=0, workers=4, kserve=False), model=segmenter, before_run=before_run)
    yield running, gate
    running.stop(grace=0)


def test_deadline_is_honoured_before_running_the_model(slow_server):
    running, gate = slow_server
    servicer = running.servicers["roadtrace.v1.RoadSegmentation"]
    gate["delay"] = 0.5
    with SegmentClient(running.target) as c:
        err = _rpc_error(c.segment, image(0), timeout=0.2)
        assert err.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        time.sleep(0.5)  # the handler wakes up after the deadline and must not run the model
        assert servicer.stats["runs"] == 0
        gate["delay"] = 0.0
        assert c.segment(image(0)).mask.shape == (H, W) and servicer.stats["runs"] == 1


def test_cancelled_stream_stops_server_work(slow_server):
    running, gate = slow_server
    servicer = running.servicers["roadtrace.v1.RoadSegmentation"]
    gate["delay"] = 0.02
    req = segment_request(image(0))
    stub = seg_grpc.RoadSegmentationStub(grpc.insecure_channel(running.target))
    call = stub.SegmentStream(iter([req] * 500))  # bounded: 500 requests at most
    got = 0
    for _ in call:
        got += 1
        if got == 3:
            call.cancel()
            break
    deadline = time.monotonic() + 5
    while servicer.stats["streams"] and time.monotonic() < deadline:
        time.sleep(0.02)
    assert servicer.stats["streams"] == 0  # the handler returned
    items = servicer.stats["stream_items"]
    time.sleep(0.2)
    assert servicer.stats["stream_items"] == items < 50  # and pulls no more requests


def test_client_cli_segment_writes_masks(tmp_path, segmenter, capsys):
    from roadtrace.cli import main

    running = serve_segment(ServiceConfig(port=0), model=segmenter)
    try:
        paths = []
        for i in range(3):
            paths.append(tmp_path / f"img{i}.png")
            paths[-1].write_bytes(png(image(300 + i)))
        (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8 not really")
        out = tmp_path / "masks"
        rc = main(["client", "segment", *map(str, paths), "--target", running.target, "--out", str(out)])
        assert rc == 0, capsys.readouterr().err
        for i, p in enumerate(paths):
            m = cv2.imread(str(out / f"img{i}.png"), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(m == 255, direct(segmenter.meta.path, image(300 + i))[1])
        rc = main(["client", "segment", str(paths[0]), str(tmp_path / "bad.jpg"), "--target", running.target,
                   "--out", str(out)])
        assert rc == 1 and "bad.jpg: INVALID_ARGUMENT: requests[1].image.encoded" in capsys.readouterr().err
    finally:
        running.stop(grace=0)


def test_zero_copy_parser_agrees_with_the_message_parser(seg_server, segmenter):
    from roadtrace.service.segment import RequestWithPixels, parse_request, pb

    big = image(7, 200, 160)  # 96 KB of pixels: the zero-copy path
    cases = [segment_request(big, id="a", raw_mask=True, probability=True),
             segment_request(big[:, :, ::-1].copy()),
             segment_request(image(8, 400, 200)[:, :, 0].copy(), id="gray")]
    cases[1].image.raw.format = 2  # BGR8
    for req in cases:
        data = req.SerializeToString()
        got = parse_request(data)
        assert isinstance(got, RequestWithPixels)
        assert bytes(got.pixels) == req.image.raw.data
        rebuilt = pb.SegmentRequest()
        rebuilt.CopyFrom(got.msg)
        rebuilt.image.raw.data = bytes(got.pixels)
        assert rebuilt == req
    small = segment_request(image(0))  # small, or unusual: the message parser
    assert not isinstance(parse_request(small.SerializeToString()), RequestWithPixels)
    twice = cases[0].SerializeToString() + segment_request(big, id="b").SerializeToString()
    assert parse_request(twice) == pb.SegmentRequest.FromString(twice)  # last one wins, as protobuf says
    with SegmentClient(seg_server.target, timeout=10) as c:
        r = c.segment(big, raw_mask=True, probability=True)
        want_p, want_m, _ = segmenter.segment([big])
        assert np.array_equal(r.mask, want_m[0])
        np.testing.assert_allclose(r.probability, want_p[0], atol=1e-6)
        bgr = c.stub.Segment(cases[1])
        assert np.array_equal(codec.read_mask(bgr.mask), want_m[0])
