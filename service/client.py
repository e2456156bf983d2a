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

    def shared_memory(self, height: int, width: int, probability: bool = False) -> "SharedMemorySession":
        """Same-host zero-copy I/O for images of one size: see :class:`SharedMemorySession`."""
        return SharedMemorySession(self, height, width, probability)


class SharedMemoryRegion:
    """A POSIX shared-memory object made by this process (``/dev/shm/<key>``), mapped; Linux."""

    def __init__(self, key: str, byte_size: int):
        import mmap
        import os

        self.key, self.byte_size = key, int(byte_size)
        self.path = f"/dev/shm/{key.lstrip('/')}"
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, self.byte_size)
            self.mapping = mmap.mmap(fd, self.byte_size)
        finally:
            os.close(fd)

    def array(self, offset: int, shape: tuple[int, ...], dtype) -> np.ndarray:
        n = int(np.prod(shape)) * np.dtype(dtype).itemsize
        return np.frombuffer(self.mapping, dtype, count=n // np.dtype(dtype).itemsize, offset=offset).reshape(shape)

    def close(self) -> None:
        import os

        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass


class SharedMemorySession:
    """One shared-memory region holding an RGB image, its mask (and probability), registered
    with the server: ``segment(rgb)`` copies the image in, the server reads it and writes the
    mask there; nothing but the request's few fields crosses gRPC.  Same host only."""

    def __init__(self, client: SegmentClient, height: int, width: int, probability: bool = False):
        import os
        import uuid

        self.client, self.h, self.w, self.probability = client, int(height), int(width), probability
        px = self.h * self.w
        self._mask_at, self._prob_at = 3 * px, 4 * px
        size = 4 * px + (4 * px if probability else 0)
        self.name = f"roadtrace-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.region = SharedMemoryRegion(self.name, size)
        self.image = self.region.array(0, (self.h, self.w, 3), np.uint8)  # write frames here directly
        self.mask = self.region.array(self._mask_at, (self.h, self.w), np.uint8)
        self.prob = self.region.array(self._prob_at, (self.h, self.w), "<f4") if probability else None
        try:
            client.stub.RegisterSharedMemory(seg_pb.RegisterSharedMemoryRequest(
                name=self.name, key=f"/{self.name}", offset=0, byte_size=size), **client._kw(None))
        except grpc.RpcError:
            self.region.close()
            raise
        self.request = seg_pb.SegmentRequest(mask_encoding=codec.MASK_ENCODING_RAW)
        src = self.request.image.shm
        src.ref.region, src.ref.byte_size = self.name, 3 * px
        src.height, src.width, src.format = self.h, self.w, codec.PIXEL_FORMAT_RGB8
        self.request.mask_shm.region, self.request.mask_shm.offset = self.name, self._mask_at
        if probability:
            self.request.probability_shm.region, self.request.probability_shm.offset = self.name, self._prob_at

    def segment(self, rgb: np.ndarray | None = None, timeout: float | None = None) -> SegmentResult:
        """Segment ``rgb`` (None: what is already in ``self.image``); the mask is a copy."""
        if rgb is not None:
            self.image[...] = rgb
        resp = self.client.stub.Segment(self.request, **self.client._kw(timeout))
        prob = self.prob.copy() if self.prob is not None else None
        return SegmentResult(resp.id, self.mask != 0, prob, resp.road_fraction, resp.inference_ms, None, resp)

    def close(self) -> None:
        try:
            self.client.stub.UnregisterSharedMemory(seg_pb.UnregisterSharedMemoryRequest(name=self.name),
                                                    **self.client._kw(None))
        except grpc.RpcError:
            pass
        self.region.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
