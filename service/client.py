"""Python clients of the roadtrace services (what ``roadtrace client`` uses).

    with SegmentClient("127.0.0.1:50051") as c:
        mask = c.segment(Path("frame.png")).mask          # (H, W) bool
    with AutolabelClient("127.0.0.1:50052") as c:
        for result in c.label_stream(sequence): ...

Imports no labeler code: autolabel frames are read by attribute (``labeler.frame.Frame``).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import grpc
import numpy as np

from . import codec, protos
from .config import MiB, SERVER_KEYS

seg_pb = protos.load("segmentation_pb2")
seg_grpc = protos.load("segmentation_pb2_grpc")


class _Client:
    def __init__(self, target: str, token: str | None = None, tls_ca: str | bytes | None = None,
                 tls: bool = False, timeout: float | None = 60.0, max_message_bytes: int = 64 * MiB,
                 server_name: str | None = None):
        options = [("grpc.max_send_message_length", max_message_bytes),
                   ("grpc.max_receive_message_length", max_message_bytes)]
        if server_name:
            options.append(("grpc.ssl_target_name_override", server_name))
        if tls or tls_ca is not None:
            root = Path(tls_ca).read_bytes() if isinstance(tls_ca, (str, Path)) else tls_ca
            self.channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates=root), options)
        else:
            self.channel = grpc.insecure_channel(target, options)
        self.metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self.timeout = timeout

    def _kw(self, timeout: float | None) -> dict:
        return {"metadata": self.metadata, "timeout": self.timeout if timeout is None else timeout}

    def close(self) -> None:
        self.channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------- segment
@dataclass
class SegmentResult:
    id: str
    mask: np.ndarray | None  # (H, W) bool; None when the item failed
    probability: np.ndarray | None
    road_fraction: float
    inference_ms: float
    error: str | None  # "CODE: message" for a failed stream item
    response: object  # the SegmentResponse message (its PNG bytes: response.mask.data)


def segment_request(image, *, id: str = "", raw_mask: bool = False, probability: bool = False):
    """A SegmentRequest from an RGB (H, W, 3) / gray (H, W) array, encoded bytes or a file path."""
    req = seg_pb.SegmentRequest(id=id, return_probability=probability,
                                mask_encoding=codec.MASK_ENCODING_RAW if raw_mask else codec.MASK_ENCODING_PNG)
    if isinstance(image, (str, Path)):
        req.image.encoded = Path(image).read_bytes()
    elif isinstance(image, (bytes, bytearray, memoryview)):
        req.image.encoded = bytes(image)
    else:
        req.image.raw.CopyFrom(seg_pb.RawImage(**codec.raw_image_fields(np.asarray(image))))
    return req


def _result(resp) -> SegmentResult:
    if resp.HasField("error"):
        return SegmentResult(resp.id, None, None, 0.0, 0.0, f"{_code_name(resp.error.code)}: {resp.error.message}", resp)
    prob = codec.read_soft(resp.probability) if resp.HasField("probability") else None
    return SegmentResult(resp.id, codec.read_mask(resp.mask), prob, resp.road_fraction, resp.inference_ms, None, resp)


def _code_name(code: int) -> str:
    for c in grpc.StatusCode:
        if c.value[0] == code:
            return c.name
    return str(code)


class SegmentClient(_Client):
    def __init__(self, target: str, **kw):
        super().__init__(target, **kw)
        self.stub = seg_grpc.RoadSegmentationStub(self.channel)

    def segment(self, image, *, raw_mask: bool = False, probability: bool = False,
                timeout: float | None = None) -> SegmentResult:
        req = segment_request(image, raw_mask=raw_mask, probability=probability)
        return _result(self.stub.Segment(req, **self._kw(timeout)))

    def segment_stream(self, images: Iterable, *, ids: Iterable[str] | None = None, raw_mask: bool = False,
                       probability: bool = False, timeout: float | None = None) -> Iterator[SegmentResult]:
        """One result per image, in order; a failed item has ``error`` set."""
        id_iter = iter(ids) if ids is not None else None

        def requests():
            for i, img in enumerate(images):
                rid = next(id_iter) if id_iter is not None else str(i)
                yield segment_request(img, id=rid, raw_mask=raw_mask, probability=probability)

        for resp in self.stub.SegmentStream(requests(), **self._kw(timeout)):
            yield _result(resp)

    def model_info(self, timeout: float | None = None):
        return self.stub.GetModelInfo(seg_pb.GetModelInfoRequest(), **self._kw(timeout))


# ---------------------------------------------------------------------------- autolabel
def calibration_message(calib, pb):
    return pb.Calibration(camera_matrix=np.asarray(calib.K, float).ravel().tolist(),
                          dist_coeffs=np.asarray(calib.dist, float).ravel().tolist(),
                          extrinsics=np.asarray(calib.extrinsics, float).ravel().tolist(),
                          gnss2lidar=np.asarray(calib.gnss2lidar, float).ravel().tolist())


def poses_message(poses, pb):
    return pb.PoseStream(lat=np.asarray(poses.lat).tolist(), lon=np.asarray(poses.lon).tolist(),
                         azimuth=np.asarray(poses.azimuth).tolist())


def scan_message(scan, pb):
    uint16 = scan.n_rings <= 65536
    ring = np.asarray(scan.ring).astype("<u2" if uint16 else "<i4")
    return pb.Scan(points=np.asarray(scan.points).astype("<f4").tobytes(), ring=ring.tobytes(),
                   ring_type=codec.RING_TYPE_UINT16 if uint16 else codec.RING_TYPE_INT32, n_rings=int(scan.n_rings))


def frame_message(frame, pb, pose_id: int | None, calib_override: bool = False):
    """A Frame message; pose_id None sends the frame's own poses."""
    msg = pb.Frame(name=frame.name, scan=scan_message(frame.scan, pb))
    msg.image.raw.CopyFrom(seg_pb.RawImage(**codec.raw_image_fields(frame.image)))
    if pose_id is None:
        msg.poses.CopyFrom(poses_message(frame.poses, pb))
    else:
        msg.pose_id = pose_id
    if calib_override:
        msg.calibration.CopyFrom(calibration_message(frame.calib, pb))
    return msg


def _same_calib(a, b) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("K", "dist", "extrinsics", "gnss2lidar"))


def _pose_id(header, poses) -> int | None:
    """Where ``poses`` starts inside the header's pose stream (None: it is not a tail of it)."""
    n, m = len(header), len(poses)
    if m > n or m == 0:
        return None
    k = n - m
    h = header.as_array() if hasattr(header, "as_array") else None
    if h is None or not np.array_equal(h[k:], poses.as_array()):
        return None
    return k


def params_of(config) -> dict:
    """The labelling params of a LabelerConfig as a call sends them (server-owned keys removed)."""
    return {k: v for k, v in config.to_dict().items() if k not in SERVER_KEYS}


class AutolabelClient(_Client):
    def __init__(self, target: str, **kw):
        super().__init__(target, **kw)
        self.pb = protos.load("autolabel_pb2")
        self.stub = protos.load("autolabel_pb2_grpc").AutolabelStub(self.channel)

    def _header_parts(self, first, params: Mapping | None, raw: bool):
        from google.protobuf import struct_pb2

        st = struct_pb2.Struct()
        if params:
            st.update(dict(params))
        opts = self.pb.LabelOptions(encoding=codec.MASK_ENCODING_RAW if raw else codec.MASK_ENCODING_PNG)
        return dict(calibration=calibration_message(first.calib, self.pb), poses=poses_message(first.poses, self.pb),
                    params=st, options=opts)

    def label_batch(self, frames: list, params: Mapping | None = None, raw: bool = False,
                    timeout: float | None = None) -> list:
        """Label frames (``labeler.frame.Frame``) in one call; returns the FrameResult messages."""
        if not frames:
            return []
        parts = self._header_parts(frames[0], params, raw)
        req = self.pb.AutolabelBatchRequest(**parts)
        for f in frames:
            req.frames.append(frame_message(f, self.pb, _pose_id(frames[0].poses, f.poses),
                                            not _same_calib(f.calib, frames[0].calib)))
        return list(self.stub.AutolabelBatch(req, **self._kw(timeout)).results)

    def label_stream(self, frames: Iterable, params: Mapping | None = None, raw: bool = False,
                     timeout: float | None = None, sent: list | None = None) -> Iterator:
        """Stream frames one by one (lazily, e.g. a Sequence); yields FrameResult messages in order.

        ``sent`` (optional list) receives each frame name as it is sent.
        """
        it = iter(frames)
        first = next(it, None)
        if first is None:
            return

        def requests():
            yield self.pb.AutolabelStreamRequest(header=self.pb.AutolabelStreamHeader(**self._header_parts(first, params, raw)))
            for frame in itertools.chain([first], it):
                if sent is not None:
                    sent.append(frame.name)
                yield self.pb.AutolabelStreamRequest(frame=frame_message(
                    frame, self.pb, _pose_id(first.poses, frame.poses), not _same_calib(frame.calib, first.calib)))

        yield from self.stub.AutolabelStream(requests(), **self._kw(timeout))
