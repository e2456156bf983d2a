"""roadtrace.v1.RoadSegmentation on onnxruntime: Segment, SegmentStream, GetModelInfo."""
from __future__ import annotations

import logging
from typing import Callable

import grpc
import numpy as np

from . import codec, protos
from .codec import InputError
from .config import ServiceConfig
from .model import Segmenter
from .rpc import Stats, StreamLimiter, abort_input, check_deadline, check_id, enum_value

pb = protos.load("segmentation_pb2")
pb_grpc = protos.load("segmentation_pb2_grpc")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["RoadSegmentation"].full_name
_ENCODINGS = (codec.MASK_ENCODING_PNG, codec.MASK_ENCODING_RAW)
log = logging.getLogger(__name__)


class SegmentServicer(pb_grpc.RoadSegmentationServicer):
    """``before_run`` (optional) is called after an image is decoded and before the model runs."""

    def __init__(self, model: Segmenter, config: ServiceConfig | None = None,
                 before_run: Callable[[], None] | None = None):
        self.model = model
        self.config = config or ServiceConfig()
        self.before_run = before_run
        self.stats = Stats("runs", "streams", "stream_items", "rejected")
        self.streams = StreamLimiter(self.config.streams, self.config.stream_idle_s)  # the server's replaces it

    # ------------------------------------------------------------------------ one image
    def _segment(self, req, context, index: int = 0):
        enum_value(req.mask_encoding, _ENCODINGS, "mask_encoding")
        check_id(req.id)
        cfg = self.config
        w, h = codec.image_size(req.image, "image", cfg.max_image_pixels)
        codec.check_answer_size("image", h, w, req.mask_encoding, req.return_probability, cfg.max_message_bytes)
        check_deadline(context, "decoding the image")
        img = codec.decode_image(req.image, "image", cfg.max_image_pixels)
        if self.before_run is not None:
            self.before_run()
        check_deadline(context, "running the model")
        probs, masks, ms = self.model.segment([img], probability=req.return_probability)
        self.stats.add("runs")
        mask = masks[0]
        resp = pb.SegmentResponse(id=req.id, index=index, inference_ms=ms,
                                  road_fraction=np.count_nonzero(mask) / mask.size if mask.size else 0.0)
        codec.fill_mask(resp.mask, mask, req.mask_encoding)
        if req.return_probability:
            codec.fill_soft(resp.probability, probs[0], req.mask_encoding)
        return resp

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
                        id=req.id[:256], index=i,
                        error=pb.Error(code=e.code.value[0], message=f"requests[{i}].{e}"),
                    )
                yield slot.out(resp)

    def GetModelInfo(self, request, context):
        m = self.model.meta
        return pb.ModelInfo(
            name=m.name, sha256=m.sha256, input_name="image",
            input_height=m.input_height, input_width=m.input_width, threshold=m.threshold,
            color_order=m.color_order, layout=m.layout, arch=m.arch, precision=m.precision,
            version=m.version, trained_on=list(m.trained_on), metadata=m.metadata,
            providers=list(m.providers), output_names=["probability", "mask"],
        )


def add_to_server(servicer: SegmentServicer, server: grpc.Server) -> str:
    pb_grpc.add_RoadSegmentationServicer_to_server(servicer, server)
    return SERVICE_NAME
