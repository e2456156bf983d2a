"""roadtrace.v1.Autolabel: the labeler pipeline behind gRPC.

One pipeline (``roadtrace.labeler.pipeline.Autolabeler``) per call, so the camera prototype
memory is carried across the frames of a call and never leaks between calls.  The pipeline
runs in a worker process (``roadtrace.service.worker``) that loads the camera backbone once at
start and is ended at a call's deadline, on cancel and on shutdown; client-settable params are
bounded by ``config.PARAM_MAXIMA``.  The request is turned into ``roadtrace.labeler.frame``
objects (Calibration, PoseStream, Scan, OriginPoints.from_config); params go through
``roadtrace.labeler.config.from_mapping`` over the server's config.  A malformed frame
fails that frame (its FrameResult.status and message); a malformed call-level part
(calibration, poses, params, header) fails the call with INVALID_ARGUMENT.
The pipeline module is imported at start-up (``check_pipeline``: a missing dependency refuses
to start); torch, for the camera features, only when the first call builds a pipeline.
"""
from __future__ import annotations

import importlib
import importlib.util
import logging
import math
import re
import time
from dataclasses import dataclass
from typing import Any, Callable

import grpc
import numpy as np
from google.protobuf import json_format

from roadtrace.core.errors import ConfigError, FrameError, RoadtraceError
from roadtrace.labeler.config import LabelerConfig, from_mapping, load_params
from roadtrace.labeler.frame import Calibration, Frame, OriginPoints, PoseStream, Scan

from . import codec, protos
from .codec import InputError, TooLarge
from .config import PARAM_MAXIMA, PARAM_VECTOR_MAX_ABS, SERVER_KEYS, ServiceConfig
from .rpc import Stats, StreamLimiter, abort_input, check_deadline, enum_value
from .worker import PipelineFailed, PipelineRejected, RealFactory, make_pool

pb = protos.load("autolabel_pb2")
pb_grpc = protos.load("autolabel_pb2_grpc")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Autolabel"].full_name
_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}$")
_ENCODINGS = (codec.MASK_ENCODING_PNG, codec.MASK_ENCODING_RAW)
log = logging.getLogger(__name__)

Factory = Callable[[LabelerConfig], Any]  # config -> an object with .label(frame) -> FrameLabels


def check_finite(st, prefix: str = "params") -> None:
    """NaN / Infinity anywhere in a Struct: InputError naming the field (protobuf cannot even
    serialize them back)."""
    for key, value in st.fields.items():
        _check_value(value, f"{prefix}.{key}")


def _check_value(value, field: str) -> None:
    kind = value.WhichOneof("kind")
    if kind == "number_value" and not math.isfinite(value.number_value):
        raise InputError(field, f"must be a finite number, got {value.number_value}")
    if kind == "list_value":
        for i, v in enumerate(value.list_value.values):
            _check_value(v, f"{field}[{i}]")
    elif kind == "struct_value":
        check_finite(value.struct_value, field)


def check_bounds(mapping: dict, cfg: LabelerConfig) -> None:
    """The server's maximum per client-settable param (config.PARAM_MAXIMA)."""
    for key in mapping:
        v = getattr(cfg, key, None)
        if key in PARAM_MAXIMA and v is not None and not isinstance(v, bool) and v > PARAM_MAXIMA[key]:
            raise InputError(f"params.{key}", f"{v!r} exceeds the server's maximum {PARAM_MAXIMA[key]!r}")
        if key.endswith("_scan_loc"):
            for i, c in enumerate(v):
                if abs(c) > PARAM_VECTOR_MAX_ABS:
                    raise InputError(f"params.{key}[{i}]", f"|{c!r}| exceeds the server's maximum "
                                                            f"{PARAM_VECTOR_MAX_ABS!r} m")


def _rigid(T: np.ndarray, tol: float = 1e-3) -> bool:
    R = T[:3, :3]
    return (np.allclose(T[3], [0, 0, 0, 1], atol=1e-9) and np.allclose(R.T @ R, np.eye(3), atol=tol)
            and np.linalg.det(R) > 0)


def check_pipeline(cfg: LabelerConfig, components: tuple[str, ...]) -> None:
    """Fail at start-up, not on every call: the pipeline and the configured backbone exist."""
    if "camera" in components:
        try:
            from roadtrace.labeler.camera.registry import list_backbones

            known = list_backbones()
        except ImportError as e:
            raise ConfigError(f"features: the camera backbones cannot be imported ({e})") from None
        if cfg.features not in known:
            raise ConfigError(f"features: unknown backbone {cfg.features!r} (known: {', '.join(known)})")
    try:  # its own dependencies (scipy, ...) too: a [serve]-only install must refuse to start
        importlib.import_module("roadtrace.labeler.pipeline")
    except ModuleNotFoundError as e:
        raise ConfigError(f"components: the labeler pipeline cannot be imported ({e}); "
                                 "it needs the 'label' extra: pip install 'roadtrace[label]'") from None
    if "camera" in components and importlib.util.find_spec("torch") is None:
        raise ConfigError("components: the camera component needs torch (the 'label' extra): "
                                 "pip install 'roadtrace[label]'")


def _retag(err: RoadtraceError, prefix: str = "") -> InputError:
    """A labeler error (its ``.field`` and reason) as an InputError on the wire field prefix + field."""
    if err.field:
        return InputError(prefix + err.field, err.reason())
    return InputError(prefix.rstrip(".") or "request", str(err))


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
    if np.isfinite(ext).all() and not _rigid(ext):
        raise InputError(f"{field}.extrinsics", "not a rigid transform (rotation part must be orthonormal "
                                                "with determinant +1, last row 0 0 0 1)")
    if np.isfinite(g2l).all() and not np.allclose(g2l[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(f"{field}.gnss2lidar", "last row must be 0 0 0 1")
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
            raise ConfigError(f"params: {e}") from None
        self.base = base
        self.factory = factory or RealFactory(base, self.config.components, self.config.crf)
        self.pool = make_pool(self.factory, self.config.label_workers)
        self.stats = Stats("calls", "frames", "failed_frames", "active_calls", "streams")
        self.streams = StreamLimiter(self.config.streams, self.config.stream_idle_s)  # the server's replaces it

    def start(self) -> None:
        """Start the label workers; each loads the pipeline (backbone) once, before SERVING."""
        try:
            self.pool.start()
        except PipelineFailed as e:
            raise ConfigError(f"features: {e}") from None

    def close(self) -> None:
        self.pool.close()

    # ------------------------------------------------------------------------ call level
    def _call(self, calibration, poses, params, options, has) -> _Call:
        if not has("calibration"):
            raise InputError("calibration", "missing")
        if not has("poses"):
            raise InputError("poses", "missing")
        calib = _calibration(calibration, "calibration")
        stream = _poses(poses, "poses")
        if has("params"):
            check_finite(params)
        mapping = json_format.MessageToDict(params) if has("params") else {}
        for key in SERVER_KEYS:
            if key in mapping:
                raise InputError(f"params.{key}", "set by the server (its params file / --features), not per call")
        try:
            cfg = from_mapping(mapping, base=self.base)
            origin = OriginPoints.from_config(cfg)
        except (ConfigError, FrameError) as e:
            raise _retag(e, "params.") from None
        check_bounds(mapping, cfg)
        enc = enum_value(options.encoding, _ENCODINGS, "options.encoding")
        return _Call(cfg, calib, stream, origin, enc)

    def _session(self, cfg: LabelerConfig, context):
        """The call's pipeline (in a worker), as a context manager."""
        import contextlib

        @contextlib.contextmanager
        def session():
            try:
                with self.pool.session(context, cfg) as s:
                    yield s
            except PipelineRejected as e:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"params: the pipeline rejected the config: {e}")
            except PipelineFailed as e:
                context.abort(grpc.StatusCode.FAILED_PRECONDITION, f"cannot build the pipeline: {e}")

        return session()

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
        if not len(pts):
            raise InputError(p + "scan.points", "empty: a frame needs its lidar scan")
        if msg.scan.n_rings == 0:
            raise InputError(p + "scan.n_rings", "must be > 0 for a scan with points")
        ring = codec.decode_ring(msg.scan.ring, msg.scan.ring_type, len(pts), msg.scan.n_rings, p + "scan.ring")
        populated = int(np.count_nonzero(np.bincount(ring, minlength=1)))
        if populated < self.config.min_scan_rings:
            raise InputError(p + "scan.ring", f"{populated} populated rings, fewer than min_scan_rings = "
                                              f"{self.config.min_scan_rings}: no road profile to follow")
        if msg.HasField("poses"):
            poses = _poses(msg.poses, p + "poses")
        elif msg.pose_id >= len(call.poses):
            raise InputError(p + "pose_id", f"{msg.pose_id} outside the call's pose stream [0, {len(call.poses)})")
        else:
            poses = call.poses[msg.pose_id:]
        if len(poses) < 2:
            raise InputError(p + "poses", f"{len(poses)} pose from this frame on: the trajectory needs at least 2")
        own = msg.HasField("calibration")
        calib = _calibration(msg.calibration, p + "calibration") if own else call.calib
        h, w = image.shape[:2]
        cx, cy = float(calib.K[0, 2]), float(calib.K[1, 2])
        if not (0 <= cx <= w and 0 <= cy <= h):
            field, what = ((p + "calibration.camera_matrix", "principal point") if own
                           else (p + "image", "the call's calibration.camera_matrix principal point"))
            raise InputError(field, f"{what} ({cx:g}, {cy:g}) lies outside the {w}x{h} image: "
                                    f"the calibration is not of this image")
        try:
            return Frame(msg.name, image, Scan(pts, ring, int(msg.scan.n_rings)), poses, calib, call.origin)
        except FrameError as e:
            raise _retag(e, p) from None

    def _label(self, session, frames: "_Frames", i: int, context):
        """Frame ``i``'s result; ``frames`` decodes it (once) and gives its future."""
        t0 = time.perf_counter()
        msg, call = frames.messages[i], frames.call
        res = pb.FrameResult(name=msg.name, index=i)
        try:
            frame, future = frames.get(i), frames.future(i)
        except InputError as e:
            res.status = (pb.FRAME_STATUS_RESOURCE_EXHAUSTED if isinstance(e, TooLarge)
                          else pb.FRAME_STATUS_INVALID_ARGUMENT)
            res.message = str(e)
            self.stats.add("failed_frames")
            return res
        check_deadline(context, f"labelling frames[{i}]")
        try:
            if future is None:
                mask, soft = session.label(frame, f"frames[{i}]")
            else:
                mask, soft = session.label(frame, f"frames[{i}]", future=future)
            if mask.shape != image_shape(frame) or soft.shape != image_shape(frame):
                raise PipelineFailed(f"RuntimeError: pipeline returned mask {mask.shape} / soft {soft.shape} "
                                     f"for an image of {image_shape(frame)}")
        except FrameError as e:
            res.status, res.message = pb.FRAME_STATUS_INVALID_ARGUMENT, f"frames[{i}]: {e}"
        except PipelineFailed as e:
            res.status, res.message = pb.FRAME_STATUS_FAILED, f"frames[{i}]: {e}"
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
            out = pb.AutolabelBatchResponse()
            if self.ray is not None and len(request.frames) >= self.config.ray_min_frames:
                import contextlib

                # labelled on Ray, not in this thread; the loop below reads the labels in order
                batch = contextlib.nullcontext(self.ray.replay(self, call, request.frames))
            else:
                batch = self._session(call.cfg, context)
            with batch as session:
                # Ray decoded the call and labels it, futures included, itself
                decode = getattr(session, "frame_of", None)
                frames = _Frames(self, call, dict(enumerate(request.frames)),
                                 0 if decode else call.cfg.accumulate_frames, decode)
                for i in range(len(request.frames)):
                    check_deadline(context, f"frames[{i}]")
                    out.results.append(frames.answer(session, i, context))
            return out

    def AutolabelStream(self, request_iterator, context):
        with self.stats.active("active_calls"), self.streams.open(context, self.stats) as slot:
            self.stats.add("calls")
            request_iterator = slot.requests(iter(request_iterator))
            first = next(request_iterator, None)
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
            k = call.cfg.accumulate_frames
            with self._session(call.cfg, context) as session:
                # accumulating: frame i is answered once the k frames after it have arrived
                # (or the stream ended), so each label sees its future, as in a recorded run
                pending = _Frames(self, call, {}, k)
                for i, msg in enumerate(request_iterator):
                    if not context.is_active():  # cancelled: stop pulling frames
                        return
                    if msg.WhichOneof("part") != "frame":
                        context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                      f"messages[{i + 1}]: expected a frame, got {msg.WhichOneof('part')}")
                    pending.messages[i] = msg.frame
                    if i - k >= 0:
                        yield slot.out(pending.answer(session, i - k, context))
                for j in sorted(pending.messages):  # the stream ended: the rest with what followed them
                    if not context.is_active():
                        return
                    yield slot.out(pending.answer(session, j, context))


class _Frames:
    """A call's frame messages by index, each decoded once (by ``decode(i)`` when given: Ray's
    replay decoded them already); ``future(i)``: None when the call does not accumulate (k = 0),
    else the decoded frames i+1..i+k that are valid (a malformed one is reported as its own
    frame's failure and left out of the others' futures)."""

    def __init__(self, servicer: "AutolabelServicer", call: _Call, messages: dict, k: int = 0,
                 decode: Callable[[int], Frame] | None = None):
        self.servicer, self.call, self.messages, self.k = servicer, call, messages, int(k)
        self._decode = decode or (lambda i: servicer._frame(call, self.messages[i], i))
        self._decoded: dict = {}

    def get(self, i: int) -> Frame:
        if i not in self._decoded:
            try:
                self._decoded[i] = self._decode(i)
            except InputError as e:
                self._decoded[i] = e
        f = self._decoded[i]
        if isinstance(f, InputError):
            raise f
        return f

    def future(self, i: int) -> list[Frame] | None:
        if not self.k:
            return None
        out = []
        for j in range(i + 1, i + 1 + self.k):
            if j not in self.messages:
                break
            try:
                out.append(self.get(j))
            except InputError:
                continue
        return out

    def answer(self, session, i: int, context):
        """Frame i's result, then its message and decoded frame are let go."""
        res = self.servicer._label(session, self, i, context)
        del self.messages[i]
        self._decoded.pop(i, None)
        return res


def image_shape(frame: Frame) -> tuple[int, int]:
    return frame.height, frame.width


def add_to_server(servicer: AutolabelServicer, server: grpc.Server) -> str:
    pb_grpc.add_AutolabelServicer_to_server(servicer, server)
    return SERVICE_NAME
