"""roadtrace.v1.RoadSegmentation on onnxruntime: Segment, SegmentStream, GetModelInfo."""
from __future__ import annotations

import logging
from typing import Callable

import grpc
import numpy as np

from roadtrace.core import contract

from . import codec, protos
from . import shm as shm_mod
from .stats import ModelStats, Timer
from .codec import InputError
from .config import MAX_ID_CHARS, ServiceConfig
from .model import Segmenter
from .rpc import (Stats, StreamLimiter, abort_input, add_service, check_deadline, check_id, enum_value,
                  status_code, wire_fields)

pb = protos.load("segmentation_pb2")
pb_grpc = protos.load("segmentation_pb2_grpc")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["RoadSegmentation"].full_name
_ENCODINGS = (codec.MASK_ENCODING_PNG, codec.MASK_ENCODING_RAW)
log = logging.getLogger(__name__)


class RequestWithPixels:
    """A SegmentRequest parsed without its raw pixels, and the pixels as a view of the bytes
    gRPC received: the image is never copied (the message parser would copy it twice)."""

    __slots__ = ("msg", "pixels")

    def __init__(self, msg, pixels: memoryview):
        self.msg, self.pixels = msg, pixels


_FAST_MIN_BYTES = 64 * 1024  # below this a copy costs less than the scan


def _parse_fast(data: bytes) -> RequestWithPixels | None:
    """The zero-copy parse of a request with a raw image; None where it does not apply (a
    small or unusual message: repeated fields, other image kinds), which the message parser
    then handles with the full protobuf semantics."""
    if len(data) < _FAST_MIN_BYTES:
        return None
    top = wire_fields(data, 0, len(data))
    nums = [f[0] for f in top]
    if len(set(nums)) != len(nums) or 1 not in nums or top[nums.index(1)][1] != 2:
        return None
    img = top[nums.index(1)]
    sub = wire_fields(data, img[3], img[4])
    if len(sub) != 1 or sub[0][0] != 2 or sub[0][1] != 2:
        return None
    raw = wire_fields(data, sub[0][3], sub[0][4])
    rn = [f[0] for f in raw]
    if len(set(rn)) != len(rn) or 4 not in rn or raw[rn.index(4)][1] != 2:
        return None
    d = raw[rn.index(4)]
    mv = memoryview(data)
    msg = pb.SegmentRequest.FromString(b"".join(mv[f[2]:f[4]] for f in top if f[0] != 1))
    msg.image.raw.SetInParent()
    msg.image.raw.MergeFromString(b"".join(mv[f[2]:f[4]] for f in raw if f[0] != 4))
    return RequestWithPixels(msg, mv[d[3]:d[4]])


class _RequestParser:
    message_class = pb.SegmentRequest  # named in the error when the bytes do not parse

    def __call__(self, data: bytes):
        try:
            fast = _parse_fast(data)
        except (ValueError, IndexError):
            fast = None  # malformed: the message parser says how
        return fast if fast is not None else pb.SegmentRequest.FromString(data)


parse_request = _RequestParser()


def _unwrap(request):
    if isinstance(request, RequestWithPixels):
        return request.msg, request.pixels
    return request, None


class SegmentServicer(pb_grpc.RoadSegmentationServicer):
    """``before_run`` (optional) is called after an image is decoded and before the model runs."""

    def __init__(self, model: Segmenter, config: ServiceConfig | None = None,
                 before_run: Callable[[], None] | None = None, model_stats: ModelStats | None = None):
        self.model = model
        self.model_stats = model_stats if model_stats is not None else ModelStats()
        self.config = config or ServiceConfig()
        self.before_run = before_run
        self.stats = Stats("runs", "streams", "stream_items", "rejected")
        self.streams = StreamLimiter(self.config.streams, self.config.stream_idle_s)  # the server's replaces it
        self.shm = shm_mod.Registry()  # the server's (shared with KServe) replaces it

    # ------------------------------------------------------------------------ one image
    def _segment(self, request, context, index: int = 0):
        timer = Timer(self.model_stats)
        req, pixels = _unwrap(request)
        try:
            resp = self._segment_timed(req, context, index, timer, pixels)
        except BaseException:
            timer.done(False)
            raise
        timer.done(True)
        return resp

    def _segment_timed(self, req, context, index: int, timer: Timer, pixels=None):
        enum_value(req.mask_encoding, _ENCODINGS, "mask_encoding")
        check_id(req.id)
        cfg = self.config
        w, h = codec.image_size(req.image, "image", cfg.max_image_pixels)
        mask_out = prob_out = None
        if req.HasField("mask_shm"):
            mask_out = self._out_view(req.mask_shm, h * w, "mask_shm")
        want_prob = req.return_probability or req.HasField("probability_shm")
        if req.HasField("probability_shm"):
            prob_out = self._out_view(req.probability_shm, 4 * h * w, "probability_shm")
        codec.check_answer_size("image", h, w, req.mask_encoding, want_prob and prob_out is None,
                                cfg.max_message_bytes, mask=mask_out is None)
        check_deadline(context, "decoding the image")
        timer.mark("input")
        img = codec.decode_image(req.image, "image", cfg.max_image_pixels, shm=self.shm, raw_data=pixels)
        if self.before_run is not None:
            self.before_run()
        check_deadline(context, "running the model")
        timer.mark("infer")
        probs, masks, ms = self.model.segment([img], probability=want_prob)
        timer.mark("output")
        self.stats.add("runs")
        mask = masks[0]
        resp = pb.SegmentResponse(id=req.id, index=index, inference_ms=ms,
                                  road_fraction=np.count_nonzero(mask) / mask.size if mask.size else 0.0)
        if mask_out is not None:
            np.frombuffer(mask_out, np.uint8)[:] = mask.view(np.uint8).reshape(-1)
            resp.mask.height, resp.mask.width = h, w
            resp.mask.encoding, resp.mask.in_shared_memory = codec.MASK_ENCODING_RAW, True
        else:
            codec.fill_mask(resp.mask, mask, req.mask_encoding)
        if prob_out is not None:
            np.frombuffer(prob_out, "<f4")[:] = np.asarray(probs[0], "<f4").reshape(-1)
            resp.probability.height, resp.probability.width = h, w
            resp.probability.encoding, resp.probability.in_shared_memory = codec.MASK_ENCODING_RAW, True
        elif want_prob:
            codec.fill_soft(resp.probability, probs[0], req.mask_encoding)
        return resp

    def _out_view(self, ref, need: int, field: str) -> memoryview:
        size = int(ref.byte_size) or need
        if size < need:
            raise InputError(f"{field}.byte_size", f"{size} bytes, the output needs {need}")
        return self.shm.view(ref.region, int(ref.offset), need, field)

    def Segment(self, request, context):
        try:
            return self._segment(request, context)
        except InputError as e:
            self.stats.add("rejected")
            abort_input(context, e)

    def SegmentStream(self, request_iterator, context):
        with self.streams.open(context, self.stats) as slot:
            for i, req in enumerate(slot.requests(request_iterator)):
                if not context.is_active():  # cancelled: stop pulling and free the worker
                    return
                self.stats.add("stream_items")
                try:
                    resp = self._segment(req, context, index=i)
                except InputError as e:
                    self.stats.add("rejected")
                    resp = pb.SegmentResponse(
                        id=_unwrap(req)[0].id[:MAX_ID_CHARS], index=i,
                        error=pb.Error(code=status_code(e).value[0], message=f"requests[{i}].{e}"),
                    )
                yield slot.out(resp)

    # ------------------------------------------------------------------------ shared memory
    def RegisterSharedMemory(self, request, context):
        shm_mod.serve_register(self.shm, request, context)
        return pb.RegisterSharedMemoryResponse()

    def UnregisterSharedMemory(self, request, context):
        shm_mod.serve_unregister(self.shm, request, context)
        return pb.UnregisterSharedMemoryResponse()

    def SharedMemoryStatus(self, request, context):
        regions = shm_mod.serve_status(self.shm, request, context)
        return pb.SharedMemoryStatusResponse(regions=[
            pb.RegisterSharedMemoryRequest(name=r.name, key=r.key, offset=r.offset, byte_size=r.byte_size)
            for r in regions])

    def GetModelInfo(self, request, context):
        m = self.model.meta
        return pb.ModelInfo(
            name=m.name, sha256=m.sha256, input_name=contract.INPUT,
            input_height=m.input_height, input_width=m.input_width, threshold=m.threshold,
            color_order=m.color_order, layout=m.layout, arch=m.arch, precision=m.precision,
            version=m.version, trained_on=list(m.trained_on), metadata=m.metadata,
            providers=list(m.providers), output_names=list(contract.OUTPUTS),
        )


def add_to_server(servicer: SegmentServicer, server: grpc.Server) -> str:
    """The generated registration, with the zero-copy parser for Segment and SegmentStream."""
    return add_service(server, pb.DESCRIPTOR.services_by_name["RoadSegmentation"], servicer,
                       deserializers={"Segment": parse_request, "SegmentStream": parse_request})
