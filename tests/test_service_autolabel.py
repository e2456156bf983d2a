"""roadtrace.v1.Autolabel with a tiny fake pipeline injected (and the real one once it exists)."""
from __future__ import annotations

import time
from types import SimpleNamespace

import cv2
import grpc
import numpy as np
import pytest

from roadtrace.labeler.frame import Calibration, Frame, OriginPoints, PoseStream, Scan
from roadtrace.labeler.config import LabelerConfig
from roadtrace.service import codec
from roadtrace.service.client import AutolabelClient, frame_message, params_of
from roadtrace.service.config import ServiceConfig
from roadtrace.service.server import serve_autolabel

IMG_H, IMG_W = 24, 32
K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
EXT = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)


class FakePipeline:
    """Stands in for roadtrace.labeler.pipeline.Autolabeler: mask from the image, soft from its memory."""

    def __init__(self, cfg, log, delay=0.0):
        self.cfg, self.seen, self.delay = cfg, [], delay
        log.append(self)

    def label(self, frame):
        if self.delay:
            time.sleep(self.delay)
        if frame.name == "explode":
            raise RuntimeError("boom")
        self.seen.append(frame)
        k = len(self.seen)  # frames labelled so far in this call: the "prototype memory"
        return SimpleNamespace(mask=frame.image[:, :, 0] > 127,
                               soft=np.full((frame.height, frame.width), min(1.0, 0.1 * k), np.float32))


def make_frames(n: int, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    poses = PoseStream(60.0 + np.arange(n + 3) * 1e-5, 24.0 + np.zeros(n + 3), np.full(n + 3, 10.0))
    calib = Calibration(K, np.zeros(5), EXT, np.eye(4))
    origin = OriginPoints.from_config(LabelerConfig())
    frames = []
    for i in range(n):
        img = rng.integers(0, 256, (IMG_H, IMG_W, 3), dtype=np.uint8)
        pts = rng.normal(size=(40, 3)) * [10, 5, 0.5] + [15, 0, -2]
        scan = Scan(pts, np.arange(40) % 16, 16)  # 16 populated rings (fewer is degenerate)
        frames.append(Frame(f"{i:06d}", img, scan, poses[i:], calib, origin))
    return frames


@pytest.fixture
def fake():
    log: list[FakePipeline] = []
    state = {"delay": 0.0}
    running = serve_autolabel(ServiceConfig(port=0, max_batch_frames=8, max_scan_points=1000),
                              factory=lambda cfg: FakePipeline(cfg, log, state["delay"]))
    client = AutolabelClient(running.target, timeout=30)
    yield SimpleNamespace(running=running, client=client, log=log, state=state,
                          servicer=running.servicers["roadtrace.v1.Autolabel"])
    client.close()
    running.stop(grace=0)


def _batch(client, frames, params=None, raw=False):
    return client.label_batch(frames, params=params, raw=raw)


def test_batch_builds_frames_and_carries_memory(fake):
    frames = make_frames(3)
    results = _batch(fake.client, frames, params={"center_scan_loc": [1.5, 0.0, -1.8]}, raw=True)
    pb = fake.client.pb
    assert [r.status for r in results] == [pb.FRAME_STATUS_OK] * 3
    assert [r.name for r in results] == [f.name for f in frames] and [r.index for r in results] == [0, 1, 2]
    (p,) = fake.log  # one pipeline per call
    for f, seen, r in zip(frames, p.seen, results):
        assert np.array_equal(seen.image, f.image) and np.array_equal(seen.calib.K, K)
        assert len(seen.poses) == len(f.poses) and np.allclose(seen.poses.lat, f.poses.lat)
        assert np.allclose(seen.scan.points, f.scan.points, atol=1e-5) and np.array_equal(seen.scan.ring, f.scan.ring)
        assert np.allclose(seen.origin.center, [1.5, 0.0, -1.8])  # params reached OriginPoints.from_config
        assert np.array_equal(codec.read_mask(r.mask), f.image[:, :, 0] > 127)
    assert [float(codec.read_soft(r.soft)[0, 0]) for r in results] == pytest.approx([0.1, 0.2, 0.3])
    again = _batch(fake.client, frames[:1])
    assert len(fake.log) == 2 and codec.read_soft(again[0].soft)[0, 0] == pytest.approx(0.1, abs=1 / 255)


def _bad(frame_msg, kind):
    if kind == "nan":
        pts = np.frombuffer(frame_msg.scan.points, "<f4").copy()
        pts[7] = np.nan
        frame_msg.scan.points = pts.tobytes()
    elif kind == "ring":
        frame_msg.scan.ring = frame_msg.scan.ring[:-2]
    elif kind == "image":
        frame_msg.image.encoded = b"\x89PNG\r\n\x1a\n broken"
    elif kind == "pose":
        frame_msg.pose_id = 999
    elif kind == "big":
        frame_msg.scan.points = np.zeros((2000, 3), "<f4").tobytes()
    return frame_msg


def test_bad_frame_fails_that_frame_not_the_batch(fake):
    pb = fake.client.pb
    frames = make_frames(6)
    req = pb.AutolabelBatchRequest()
    req.calibration.CopyFrom(fake.client._header_parts(frames[0], None, False)["calibration"])
    req.poses.CopyFrom(fake.client._header_parts(frames[0], None, False)["poses"])
    kinds = [None, "nan", "ring", "image", "pose", "big"]
    for i, (f, kind) in enumerate(zip(frames, kinds)):
        req.frames.append(_bad(frame_message(f, pb, i), kind) if kind else frame_message(f, pb, i))
    res = fake.client.stub.AutolabelBatch(req, timeout=30).results
    S = pb
    assert [r.status for r in res] == [S.FRAME_STATUS_OK] + [S.FRAME_STATUS_INVALID_ARGUMENT] * 4 + [
        S.FRAME_STATUS_RESOURCE_EXHAUSTED]
    assert res[1].message.startswith("frames[1].scan.points: contains NaN")
    assert res[2].message.startswith("frames[2].scan.ring: 39 ring indices but 40 points")
    assert res[3].message.startswith("frames[3].image.encoded")
    assert res[4].message.startswith("frames[4].pose_id: 999")
    assert res[5].message.startswith("frames[5].scan.points: 2000 points exceeds max_scan_points")
    assert len(fake.log[0].seen) == 1


def test_pipeline_failure_is_a_frame_status(fake):
    frames = make_frames(3)
    object.__setattr__(frames[1], "name", "explode")
    res = _batch(fake.client, frames)
    pb = fake.client.pb
    assert [r.status for r in res] == [pb.FRAME_STATUS_OK, pb.FRAME_STATUS_FAILED, pb.FRAME_STATUS_OK]
    assert res[1].message == "frames[1]: RuntimeError: boom"


def _abort(fn, *a, **kw):
    with pytest.raises(grpc.RpcError) as ei:
        fn(*a, **kw)
    return ei.value


@pytest.mark.parametrize("mutate, code, field", [
    (lambda r: r.ClearField("calibration"), grpc.StatusCode.INVALID_ARGUMENT, "calibration: missing"),
    (lambda r: r.calibration.camera_matrix.pop(), grpc.StatusCode.INVALID_ARGUMENT, "calibration.camera_matrix: expected 9"),
    (lambda r: r.calibration.extrinsics.__setitem__(3, float("nan")), grpc.StatusCode.INVALID_ARGUMENT,
     "calibration.extrinsics: contains NaN"),
    (lambda r: r.ClearField("poses"), grpc.StatusCode.INVALID_ARGUMENT, "poses: missing"),
    (lambda r: r.poses.lon.pop(), grpc.StatusCode.INVALID_ARGUMENT, "poses: lat/lon/azimuth lengths disagree"),
    (lambda r: r.poses.lat.__setitem__(0, 95.0), grpc.StatusCode.INVALID_ARGUMENT, "poses.lat/lon"),
    (lambda r: r.params.update({"no_such_param": 1}), grpc.StatusCode.INVALID_ARGUMENT, "params.no_such_param"),
    (lambda r: r.params.update({"crf_iterations": -3}), grpc.StatusCode.INVALID_ARGUMENT, "params.crf_iterations"),
    (lambda r: r.params.update({"features_checkpoint": "/etc/passwd"}), grpc.StatusCode.INVALID_ARGUMENT,
     "params.features_checkpoint: set by the server"),
    (lambda r: r.params.update({"features_shade_sigma": 0.1}), grpc.StatusCode.INVALID_ARGUMENT,
     "params.features_shade_sigma: set by the server"),
    (lambda r: r.frames.extend([r.frames[0]] * 8), grpc.StatusCode.RESOURCE_EXHAUSTED, "frames: 9 frames"),
])
def test_call_level_errors(fake, mutate, code, field):
    pb = fake.client.pb
    f = make_frames(1)[0]
    req = pb.AutolabelBatchRequest(**fake.client._header_parts(f, None, False))
    req.frames.append(frame_message(f, pb, 0))
    mutate(req)
    err = _abort(fake.client.stub.AutolabelBatch, req, timeout=10)
    assert err.code() == code and err.details().startswith(field), err.details()
    assert _batch(fake.client, [f])[0].status == pb.FRAME_STATUS_OK  # still serving


def test_stream_results_in_order_and_header_rules(fake):
    pb = fake.client.pb
    frames = make_frames(5)
    res = list(fake.client.label_stream(frames, params=params_of(LabelerConfig())))
    assert [r.index for r in res] == list(range(5)) and all(r.status == pb.FRAME_STATUS_OK for r in res)
    assert [float(codec.read_soft(r.soft)[0, 0]) for r in res] == pytest.approx([.1, .2, .3, .4, .5], abs=1 / 255)
    frame_first = iter([pb.AutolabelStreamRequest(frame=frame_message(frames[0], pb, 0))])
    err = _abort(lambda: list(fake.client.stub.AutolabelStream(frame_first, timeout=10)))
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("header:")
    no_calib = pb.AutolabelStreamHeader(poses=fake.client._header_parts(frames[0], None, False)["poses"])
    err = _abort(lambda: list(fake.client.stub.AutolabelStream(iter([pb.AutolabelStreamRequest(header=no_calib)]))))
    assert err.details() == "header.calibration: missing"


def test_stream_deadline_and_cancel_stop_the_work(fake):
    fake.state["delay"] = 0.15
    frames = make_frames(20)
    err = _abort(lambda: list(fake.client.label_stream(frames, timeout=0.5)))
    assert err.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    time.sleep(0.4)
    assert len(fake.log[-1].seen) < 8  # the server stopped labelling once the deadline had passed
    call = fake.client.stub.AutolabelStream(
        iter([fake.client.pb.AutolabelStreamRequest(header=fake.client.pb.AutolabelStreamHeader(
            **fake.client._header_parts(frames[0], None, False)))]
             + [fake.client.pb.AutolabelStreamRequest(frame=frame_message(f, fake.client.pb, i))
                for i, f in enumerate(frames)]))
    next(call)
    call.cancel()
    deadline = time.monotonic() + 5
    while fake.servicer.stats["active_calls"] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert fake.servicer.stats["active_calls"] == 0 and len(fake.log[-1].seen) < 8


def test_client_cli_streams_a_native_sequence(fake, tmp_path, capsys):
    from roadtrace.labeler.layouts.native import SequenceWriter
    from roadtrace.cli import main

    frames = make_frames(3, seed=4)
    src = tmp_path / "seq"
    with SequenceWriter(src, "drive", frames[0].calib, frames[0].poses, n_rings=16,
                        params={"track_width": 1.8}) as w:
        for i, f in enumerate(frames):
            w.add(f.name, f.image, f.scan, pose_id=i)
    out = tmp_path / "out"
    rc = main(["client", "autolabel", str(src), "--target", fake.running.target, "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    (p,) = fake.log
    assert p.cfg.track_width == pytest.approx(1.8)  # the sequence's own params were sent
    assert [len(s.poses) for s in p.seen] == [len(f.poses) for f in frames]
    for k, f in enumerate(frames):
        label = cv2.imread(str(out / "labels" / f"{f.name}.png"), cv2.IMREAD_UNCHANGED)
        soft = cv2.imread(str(out / "soft" / f"{f.name}.png"), cv2.IMREAD_UNCHANGED)
        assert label.dtype == np.uint8 and set(np.unique(label)) <= {0, 255}
        assert np.array_equal(label == 255, f.image[:, :, 0] > 127)
        assert soft[0, 0] == round(255 * 0.1 * (k + 1))


def test_serve_autolabel_rejects_bad_params_by_name(tmp_path, capsys):
    from roadtrace.cli import main

    bad = tmp_path / "params.json"
    bad.write_text('{"track_width": -1}')
    assert main(["serve", "autolabel", "--port", "0", "--params", str(bad)]) == 2
    assert "track_width" in capsys.readouterr().err
    assert main(["serve", "autolabel", "--port", "0", "--features", "no-such-backbone"]) == 2
    assert "features: unknown backbone 'no-such-backbone'" in capsys.readouterr().err


def test_real_pipeline_matches_a_direct_run():
    """The served pipeline is roadtrace.labeler.pipeline.Autolabeler: same labels as calling it directly."""
    pipeline = pytest.importorskip("roadtrace.labeler.pipeline", reason="roadtrace.labeler.pipeline is not in the tree yet")
    import dataclasses

    from scans import road_frame

    frames = []
    for i in range(2):
        f = road_frame()
        scan = Scan(f.scan.points.astype(np.float32).astype(np.float64), f.scan.ring, f.scan.n_rings)
        frames.append(dataclasses.replace(f, name=f"f{i}", scan=scan, poses=f.poses[i:]))
    cfg = LabelerConfig()
    direct = pipeline.Autolabeler(cfg, components=("height", "gradient"), crf=False)
    want = [direct.label(f) for f in frames]
    acc_cfg = cfg.replace(accumulate_frames=1)
    acc = pipeline.Autolabeler(acc_cfg, components=("height", "gradient"), crf=False)
    want_acc = [acc.label(frames[0], future=frames[1:]), acc.label(frames[1], future=[])]
    running = serve_autolabel(ServiceConfig(port=0, components=("height", "gradient"), crf=False))
    try:
        with AutolabelClient(running.target, timeout=120) as c:
            got = c.label_batch(frames, params=params_of(cfg), raw=True)
            assert [r.status for r in got] == [c.pb.FRAME_STATUS_OK] * 2, [r.message for r in got]
            # accumulating, through the worker process: the frame after each one goes with it
            got_acc = c.label_batch(frames, params=params_of(acc_cfg), raw=True)
            assert [r.status for r in got_acc] == [c.pb.FRAME_STATUS_OK] * 2, [r.message for r in got_acc]
    finally:
        running.stop(grace=0)
    for w, r in zip(want_acc, got_acc):
        np.testing.assert_allclose(codec.read_soft(r.soft), np.nan_to_num(w.soft, nan=0.0).clip(0, 1), atol=1e-6)
    for w, r in zip(want, got):
        assert np.array_equal(codec.read_mask(r.mask), w.mask)
        np.testing.assert_allclose(codec.read_soft(r.soft), np.nan_to_num(w.soft, nan=0.0).clip(0, 1), atol=1e-6)


class FuturePipeline(FakePipeline):
    """Records the frames after each frame that the service hands it (``accumulate_frames``)."""

    def label(self, frame, future=None):
        self.futures = getattr(self, "futures", [])
        self.futures.append(None if future is None else [f.name for f in future])
        return super().label(frame)


@pytest.fixture
def fake_future():
    log: list[FakePipeline] = []
    running = serve_autolabel(ServiceConfig(port=0, max_batch_frames=8, max_scan_points=1000),
                              factory=lambda cfg: FuturePipeline(cfg, log))
    client = AutolabelClient(running.target, timeout=30)
    yield SimpleNamespace(running=running, client=client, log=log)
    client.close()
    running.stop(grace=0)


def test_accumulation_gets_the_frames_after_each_frame_in_batches_and_streams(fake_future):
    """accumulate_frames: k in a call's params: each frame is labelled with the (valid) frames
    after it in the call, at most k, as in a recorded run; a stream answers frame i once frame
    i + k has arrived; without it no future is passed (today's labels)."""
    c, pb = fake_future.client, fake_future.client.pb
    frames = make_frames(5)
    names = [f.name for f in frames]
    res = c.label_batch(frames, params={"accumulate_frames": 2})
    assert [r.status for r in res] == [pb.FRAME_STATUS_OK] * 5
    assert fake_future.log[-1].futures == [names[1:3], names[2:4], names[3:5], names[4:5], []]
    streamed = list(c.label_stream(frames, params={"accumulate_frames": 2}))
    assert [r.index for r in streamed] == list(range(5)) and [r.name for r in streamed] == names
    assert fake_future.log[-1].futures == [names[1:3], names[2:4], names[3:5], names[4:5], []]
    # a malformed frame fails alone and is left out of the others' futures
    req = pb.AutolabelBatchRequest(**c._header_parts(frames[0], {"accumulate_frames": 2}, False))
    for i, f in enumerate(frames):
        req.frames.append(_bad(frame_message(f, pb, i), "nan") if i == 2 else frame_message(f, pb, i))
    out = c.stub.AutolabelBatch(req, timeout=10).results
    assert out[2].status == pb.FRAME_STATUS_INVALID_ARGUMENT and out[1].status == pb.FRAME_STATUS_OK
    assert fake_future.log[-1].futures == [[names[1]], [names[3]], [names[4]], []]  # frames 0, 1, 3, 4
    c.label_batch(frames[:2])
    assert fake_future.log[-1].futures == [None, None]
    with pytest.raises(grpc.RpcError) as err:  # a stream cannot be asked to hold back without bound
        c.label_batch(frames[:2], params={"accumulate_frames": 1000})
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "accumulate_frames" in err.value.details()


def test_every_backbone_setting_is_the_servers():
    """A worker loads its backbone once: every labeler field that configures it (features*) is
    refused per call, so a call cannot ask for an input the loaded backbone ignores."""
    from dataclasses import fields

    from roadtrace.labeler.config import LabelerConfig
    from roadtrace.service.config import SERVER_KEYS

    assert {f.name for f in fields(LabelerConfig) if f.name.startswith("features")} == set(SERVER_KEYS)

