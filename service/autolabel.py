"""roadtrace.v1.Autolabel: the labeler pipeline behind gRPC.

One pipeline (``labeler.pipeline.Autolabeler``) per call, so the camera prototype memory is
carried across the frames of a call and never leaks between calls.  The request is turned
into ``labeler.frame`` objects (Calibration, PoseStream, Scan, OriginPoints.from_config);
params go through ``labeler.config.from_mapping`` over the server's config.  A malformed frame
fails that frame (its FrameResult.status and message); a malformed call-level part
(calibration, poses, params, header) fails the call with INVALID_ARGUMENT.
The pipeline (and with it torch) is imported only when the first call builds one.
"""
from __future__ import annotations

import importlib.util
import logging
import re
import time
from dataclasses import dataclass
from typing import Any, Callable

import grpc
import numpy as np
from google.protobuf import json_format

from roadtrace.labeler.config import ConfigError, LabelerConfig, from_mapping, load_params
from roadtrace.labeler.frame import Calibration, Frame, FrameError, OriginPoints, PoseStream, Scan

from . import codec, protos
from .codec import InputError, TooLarge
from .config import SERVER_KEYS, ServiceConfig
from .config import ConfigError as ServiceConfigError
from .rpc import Stats, abort_input, check_deadline, enum_value

pb = protos.load("autolabel_pb2")
pb_grpc = protos.load("autolabel_pb2_grpc")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Autolabel"].full_name
_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}$")
_ENCODINGS = (codec.MASK_ENCODING_PNG, codec.MASK_ENCODING_RAW)
log = logging.getLogger(__name__)

Factory = Callable[[LabelerConfig], Any]  # config -> an object with .label(frame) -> FrameLabels


def pipeline_factory(components: tuple[str, ...], crf: bool = True) -> Factory:
    """The real pipeline, imported on first use (it brings torch); as ``roadtrace autolabel``."""

    def make(cfg: LabelerConfig):
        from roadtrace.labeler.pipeline import Autolabeler

        return Autolabeler(cfg, components=tuple(components), crf=crf)

    return make


def check_pipeline(cfg: LabelerConfig, components: tuple[str, ...]) -> None:
    """Fail at start-up, not on every call: the pipeline and the configured backbone exist."""
    if "camera" in components:
        try:
            from roadtrace.labeler.camera.registry import list_backbones

            known = list_backbones()
        except ImportError as e:
            raise ServiceConfigError(f"features: the camera backbones cannot be imported ({e})") from None
        if cfg.features not in known:
            raise ServiceConfigError(f"features: unknown backbone {cfg.features!r} (known: {', '.join(known)})")
    if importlib.util.find_spec("roadtrace.labeler.pipeline") is None:
        raise ServiceConfigError("components: the labeler pipeline (labeler.pipeline) is not installed")


def _retag(err: ValueError, prefix: str = "") -> InputError:
    """A labeler error ("field: what") as an InputError on the wire field prefix + field."""
    field, sep, msg = str(err).partition(": ")
    return InputError(prefix + field, msg) if sep else InputError(prefix.rstrip(".") or "request", str(err))


@dataclass(frozen=True)
class _Call:
    cfg: LabelerConfig
    calib: Calibration
    poses: PoseStream
    origin: OriginPoints
    encoding: int


def _calibration(msg, field: str) -> Calibration:
    K = codec.decode_floats(msg.camera_matrix, 9, f"{field}.camera_matrix").reshape(3, 3)
    dist = codec.decode_floats(msg.dist_coeffs, None, f"{field}.dist_coeffs")
    if dist.size > 14:
        raise InputError(f"{field}.dist_coeffs", f"at most 14 values, got {dist.size}")
    ext = codec.decode_floats(msg.extrinsics, 16, f"{field}.extrinsics").reshape(4, 4)
    g2l = codec.decode_floats(msg.gnss2lidar, 16, f"{field}.gnss2lidar").reshape(4, 4)
    try:
        return Calibration(K, dist if dist.size else np.zeros(5), ext, g2l)
    except FrameError as e:  # messages name calibration.<field>
        raise _retag(e, field.rpartition("calibration")[0]) from None


def _poses(msg, field: str) -> PoseStream:
    n = (len(msg.lat), len(msg.lon), len(msg.azimuth))
    if len(set(n)) != 1:
        raise InputError(field, f"lat/lon/azimuth lengths disagree ({n[0]}, {n[1]}, {n[2]})")
    if n[0] == 0:
        raise InputError(field, "empty (at least the first frame's pose is needed)")
    try:
        return PoseStream(np.asarray(msg.lat), np.asarray(msg.lon), np.asarray(msg.azimuth))
    except FrameError as e:  # "poses.lat: ..."
        raise _retag(e, field.rpartition("poses")[0]) from None


class AutolabelServicer(pb_grpc.AutolabelServicer):
    """``factory(config)`` builds the per-call pipeline (inject a fake in tests)."""

    ray = None  # a service.autolabel_ray.RayBackend: large batches are labelled on Ray

    def __init__(self, config: ServiceConfig | None = None, labeler_config: LabelerConfig | None = None,
                 factory: Factory | None = None):
        self.config = config or ServiceConfig()
        base = labeler_config
        try:
            if base is None:
                base = load_params(self.config.params) if self.config.params else LabelerConfig()
            if self.config.features:
                base = from_mapping({"features": self.config.features}, base=base)
        except ConfigError as e:  # the labeler's, naming the key
            raise ServiceConfigError(f"params: {e}") from None
        self.base = base
        self.factory = factory or pipeline_factory(self.config.components, self.config.crf)
        self.stats = Stats("calls", "frames", "failed_frames", "active_calls")

    # ------------------------------------------------------------------------ call level
    def _call(self, calibration, poses, params, options, has) -> _Call:
        if not has("calibration"):
            raise InputError("calibration", "missing")
        if not has("poses"):
            raise InputError("poses", "missing")
        calib = _calibration(calibration, "calibration")
        stream = _poses(poses, "poses")
        mapping = json_format.MessageToDict(params) if has("params") else {}
        for key in SERVER_KEYS:
            if key in mapping:
                raise InputError(f"params.{key}", "set by the server (its params file / --features), not per call")
        try:
            cfg = from_mapping(mapping, base=self.base)
            origin = OriginPoints.from_config(cfg)
        except (ConfigError, FrameError) as e:
            raise _retag(e, "params.") from None
        enc = enum_value(options.encoding, _ENCODINGS, "options.encoding")
        return _Call(cfg, calib, stream, origin, enc)

    def _pipeline(self, cfg: LabelerConfig, context):
        try:
            return self.factory(cfg)
        except (ConfigError, FrameError, ValueError) as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"params: the pipeline rejected the config: {e}")
        except Exception as e:  # a missing backbone, weights, device, ...
            log.exception("cannot build the pipeline")
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, f"cannot build the pipeline: {type(e).__name__}: {e}")

    # ------------------------------------------------------------------------ frame level
    def _frame(self, call: _Call, msg, i: int) -> Frame:
        p = f"frames[{i}]."
        if not _NAME.match(msg.name):
            raise InputError(p + "name", f"{msg.name!r} is not a plain file stem (letters, digits, . _ -)")
        image = codec.decode_image(msg.image if msg.HasField("image") else None, p + "image",
                                   self.config.max_image_pixels)
        if not msg.HasField("scan"):
            raise InputError(p + "scan", "missing")
        pts = codec.decode_points(msg.scan.points, p + "scan.points", self.config.max_scan_points)
        if msg.scan.n_rings == 0 and len(pts):
            raise InputError(p + "scan.n_rings", "must be > 0 for a scan with points")
        ring = codec.decode_ring(msg.scan.ring, msg.scan.ring_type, len(pts), msg.scan.n_rings, p + "scan.ring")
        if msg.HasField("poses"):
            poses = _poses(msg.poses, p + "poses")
        elif msg.pose_id >= len(call.poses):
            raise InputError(p + "pose_id", f"{msg.pose_id} outside the call's pose stream [0, {len(call.poses)})")
        else:
            poses = call.poses[msg.pose_id:]
        calib = _calibration(msg.calibration, p + "calibration") if msg.HasField("calibration") else call.calib
        try:
            return Frame(msg.name, image, Scan(pts, ring, int(msg.scan.n_rings)), poses, calib, call.origin)
        except FrameError as e:
            raise _retag(e, p) from None

    def _label(self, pipeline, call: _Call, msg, i: int, context):
        t0 = time.perf_counter()
        res = pb.FrameResult(name=msg.name, index=i)
        try:
            frame = self._frame(call, msg, i)
        except InputError as e:
            res.status = (pb.FRAME_STATUS_RESOURCE_EXHAUSTED if isinstance(e, TooLarge)
                          else pb.FRAME_STATUS_INVALID_ARGUMENT)
            res.message = str(e)
            self.stats.add("failed_frames")
            return res
        check_deadline(context, f"labelling frames[{i}]")
        try:
            labels = pipeline.label(frame)
            mask, soft = np.asarray(labels.mask), np.asarray(labels.soft)
            if mask.shape != image_shape(frame) or soft.shape != image_shape(frame):
                raise RuntimeError(f"pipeline returned mask {mask.shape} / soft {soft.shape} "
                                   f"for an image of {image_shape(frame)}")
        except FrameError as e:
            res.status, res.message = pb.FRAME_STATUS_INVALID_ARGUMENT, f"frames[{i}]: {e}"
        except Exception as e:
            log.exception("frame %s failed", msg.name)
            res.status, res.message = pb.FRAME_STATUS_FAILED, f"frames[{i}]: {type(e).__name__}: {e}"
        else:
            res.status = pb.FRAME_STATUS_OK
            codec.fill_mask(res.mask, mask, call.encoding)
            codec.fill_soft(res.soft, soft, call.encoding)
        res.seconds = time.perf_counter() - t0
        self.stats.add("frames" if res.status == pb.FRAME_STATUS_OK else "failed_frames")
        return res

    # ------------------------------------------------------------------------ RPCs
    def AutolabelBatch(self, request, context):
        with self.stats.active("active_calls"):
            self.stats.add("calls")
            if len(request.frames) > self.config.max_batch_frames:
                context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                              f"frames: {len(request.frames)} frames exceeds max_batch_frames = "
                              f"{self.config.max_batch_frames} (use AutolabelStream)")
            try:
                call = self._call(request.calibration, request.poses, request.params, request.options,
                                  request.HasField)
            except InputError as e:
                abort_input(context, e)
            if self.ray is not None and len(request.frames) >= self.config.ray_min_frames:
                pipeline = self.ray.replay(self, call, request.frames)  # not in this thread
            else:
                pipeline = self._pipeline(call.cfg, context)
            out = pb.AutolabelBatchResponse()
            for i, msg in enumerate(request.frames):
                check_deadline(context, f"frames[{i}]")
                out.results.append(self._label(pipeline, call, msg, i, context))
            return out

    def AutolabelStream(self, request_iterator, context):
        with self.stats.active("active_calls"):
            self.stats.add("calls")
            first = next(iter(request_iterator), None)
            if first is None:
                return
            if first.WhichOneof("part") != "header":
                context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                              "header: the first message must be the header (calibration, poses, params)")
            h = first.header
            try:
                call = self._call(h.calibration, h.poses, h.params, h.options, h.HasField)
            except InputError as e:
                abort_input(context, e, "header.")
            pipeline = self._pipeline(call.cfg, context)
            for i, msg in enumerate(request_iterator):
                if not context.is_active():  # cancelled: stop pulling frames
                    return
                if msg.WhichOneof("part") != "frame":
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                  f"messages[{i + 1}]: expected a frame, got {msg.WhichOneof('part')}")
                yield self._label(pipeline, call, msg.frame, i, context)


def image_shape(frame: Frame) -> tuple[int, int]:
    return frame.height, frame.width


def add_to_server(servicer: AutolabelServicer, server: grpc.Server) -> str:
    pb_grpc.add_AutolabelServicer_to_server(servicer, server)
    return SERVICE_NAME
