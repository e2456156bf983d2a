"""The segmenter over the KServe v2 gRPC protocol (``inference.GRPCInferenceService``).

Same server and port as roadtrace.v1, so Triton clients (``tritonclient.grpc``) work
unchanged.  One model, ``road_segmentation`` (configurable), version ``1``; its tensors are the
ONNX graph's: input ``image`` UINT8 [N, H, W, 3], outputs ``probability`` FP32 and ``mask``
UINT8 [N, H, W].  Like Segment, an input of another H, W is resized in and its outputs come
back at the input's size.  Tensors arrive in ``raw_input_contents`` or typed ``contents``;
outputs go back in ``raw_output_contents`` (what Triton does).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import grpc
import numpy as np

from roadtrace.core.contract import INPUT, MASK, PROBABILITY

from . import protos
from . import shm as shm_mod
from .codec import InputError, TooLarge
from .config import ServiceConfig
from .model import Segmenter
from .rpc import Stats, StreamLimiter, abort_input, check_deadline, check_id
from .stats import ModelStats, Timer

SERVICE_NAME = "inference.GRPCInferenceService"
VERSION = "1"
_OUTPUT_TYPES = {PROBABILITY: "FP32", MASK: "UINT8"}


class UnknownModel(InputError):
    status = "NOT_FOUND"


def _server_version() -> str:
    try:
        from importlib.metadata import version

        return version("roadtrace")
    except Exception:
        return "0"


class KServeServicer:
    """``ready()`` tells ServerReady / ModelReady whether the server still takes work."""

    def __init__(self, model: Segmenter, config: ServiceConfig | None = None,
                 ready: Callable[[], bool] = lambda: True, model_stats: ModelStats | None = None):
        self.model = model
        self.model_stats = model_stats if model_stats is not None else ModelStats()
        self.shm = shm_mod.Registry()  # the server's (shared with roadtrace.v1) replaces it
        self.config = config or ServiceConfig()
        self.name = self.config.kserve_model_name
        self.ready = ready
        self.m = protos.kserve_messages()
        self.stats = Stats("infers", "rejected", "streams")
        self.streams = StreamLimiter(self.config.streams, self.config.stream_idle_s)  # the server's replaces it

    # ------------------------------------------------------------------------ health, metadata
    def ServerLive(self, request, context):
        return self.m.ServerLiveResponse(live=True)

    def ServerReady(self, request, context):
        return self.m.ServerReadyResponse(ready=bool(self.ready()))

    def ModelReady(self, request, context):
        ok = request.name == self.name and request.version in ("", VERSION) and self.ready()
        return self.m.ModelReadyResponse(ready=bool(ok))

    def ServerMetadata(self, request, context):
        return self.m.ServerMetadataResponse(name="roadtrace", version=_server_version(),
                                             extensions=["statistics", "system_shared_memory"])

    def _check_model(self, name: str, version: str, field: str = "name") -> None:
        if name != self.name:
            raise UnknownModel(field, f"unknown model {name!r} (this server serves {self.name!r})")
        if version not in ("", VERSION):
            raise UnknownModel("version", f"model {name!r} has version {VERSION!r} only, asked for {version!r}")

    def _tensor_meta(self):
        TM = self.m.ModelMetadataResponse.TensorMetadata
        meta = self.model.meta
        inputs = [TM(name=INPUT, datatype="UINT8", shape=list(meta.input_shape))]
        outputs = [TM(name=n, datatype=t, shape=list(meta.output_shapes[n])) for n, t in _OUTPUT_TYPES.items()]
        return inputs, outputs

    def ModelMetadata(self, request, context):
        try:
            self._check_model(request.name, request.version)
        except InputError as e:
            abort_input(context, e)
        inputs, outputs = self._tensor_meta()
        return self.m.ModelMetadataResponse(name=self.name, versions=[VERSION], platform="onnxruntime_onnx",
                                            inputs=inputs, outputs=outputs)

    def ModelConfig(self, request, context):
        try:
            self._check_model(request.name, request.version)
        except InputError as e:
            abort_input(context, e)
        meta, m = self.model.meta, self.m
        uint8, fp32 = 2, 11  # inference.DataType TYPE_UINT8, TYPE_FP32
        cfg = m.ModelConfig(
            name=self.name, platform="onnxruntime_onnx", backend="onnxruntime", max_batch_size=0,
            default_model_filename=Path(meta.path).name,
            input=[m.ModelInput(name=INPUT, data_type=uint8, format=1, dims=list(meta.input_shape))],
            output=[
                m.ModelOutput(name=PROBABILITY, data_type=fp32, dims=list(meta.output_shapes[PROBABILITY])),
                m.ModelOutput(name=MASK, data_type=uint8, dims=list(meta.output_shapes[MASK])),
            ],
        )
        return m.ModelConfigResponse(config=cfg)

    def RepositoryIndex(self, request, context):
        idx = self.m.RepositoryIndexResponse.ModelIndex(name=self.name, version=VERSION,
                                                        state="READY" if self.ready() else "UNAVAILABLE")
        return self.m.RepositoryIndexResponse(models=[idx])

    # ------------------------------------------------------------------------ inference
    def _decode(self, req) -> np.ndarray:
        self._check_model(req.model_name, req.model_version, "model_name")
        if len(req.inputs) != 1 or req.inputs[0].name != INPUT:
            names = [i.name for i in req.inputs]
            raise InputError("inputs", f"expected exactly one input 'image', got {names}")
        t = req.inputs[0]
        if t.datatype != "UINT8":
            raise InputError("inputs[0].datatype", f"input 'image' is UINT8, got {t.datatype!r}")
        shape = tuple(int(d) for d in t.shape)
        if len(shape) != 4 or shape[3] != 3 or min(shape) <= 0:
            raise InputError("inputs[0].shape", f"expected [N, H, W, 3] with positive dims, got {list(shape)}")
        n, h, w, _ = shape
        if n > self.config.max_batch_images:
            raise TooLarge("inputs[0].shape", f"batch of {n} exceeds max_batch_images = {self.config.max_batch_images}")
        if h * w > self.config.max_image_pixels:
            raise TooLarge("inputs[0].shape", f"{w}x{h} pixels exceeds max_image_pixels = {self.config.max_image_pixels}")
        size = n * h * w * 3
        ref = _shm_ref(t.parameters, "inputs[0].parameters")
        if ref is not None:
            region, offset, nbytes = ref
            if nbytes != size:
                raise InputError("inputs[0].parameters.shared_memory_byte_size",
                                 f"{nbytes} bytes do not match shape {list(shape)} = {size} bytes")
            if req.raw_input_contents:
                raise InputError("raw_input_contents", "set for an input in shared memory")
            data = self.shm.view(region, offset, nbytes, "inputs[0].parameters.shared_memory_region")
            return np.frombuffer(data, np.uint8).reshape(shape)
        if req.raw_input_contents:
            if len(req.raw_input_contents) != len(req.inputs):
                raise InputError("raw_input_contents", f"{len(req.raw_input_contents)} entries for {len(req.inputs)} inputs")
            if t.HasField("contents"):
                raise InputError("inputs[0].contents", "set together with raw_input_contents")
            data = req.raw_input_contents[0]
            if len(data) != size:
                raise InputError("raw_input_contents[0]", f"{len(data)} bytes do not match shape {list(shape)} = {size} bytes")
            return np.frombuffer(data, np.uint8).reshape(shape)
        vals = t.contents.uint_contents
        if len(vals) != size:
            raise InputError("inputs[0].contents.uint_contents", f"{len(vals)} values do not match shape {list(shape)} = {size}")
        arr = np.asarray(vals, dtype=np.uint32)
        if arr.size and arr.max() > 255:
            raise InputError("inputs[0].contents.uint_contents", "UINT8 values must lie in [0, 255]")
        return arr.astype(np.uint8).reshape(shape)

    def _infer(self, req, context):
        timer = Timer(self.model_stats)
        try:
            resp = self._infer_timed(req, context, timer)
        except BaseException:
            timer.done(False)
            raise
        timer.done(True)
        return resp

    def _infer_timed(self, req, context, timer: Timer):
        check_id(req.id)
        timer.mark("input")
        batch = self._decode(req)
        wanted = [o.name for o in req.outputs] or list(_OUTPUT_TYPES)
        refs = {}
        for i, o in enumerate(req.outputs):
            if o.name not in _OUTPUT_TYPES:
                raise InputError(f"outputs[{i}].name", f"unknown output {o.name!r} (outputs: probability, mask)")
            ref = _shm_ref(o.parameters, f"outputs[{i}].parameters")
            if ref is not None:
                refs[o.name] = (i, ref)
        n, h, w = batch.shape[:3]
        timer.batch = n
        out_bytes = sum(n * h * w * (4 if name == PROBABILITY else 1) for name in wanted if name not in refs)
        out_bytes += 256 * len(wanted)
        if out_bytes > self.config.max_message_bytes:
            raise TooLarge("outputs", f"{', '.join(wanted)} of {n}x{h}x{w} take {out_bytes} bytes, over "
                                      f"max_message_bytes = {self.config.max_message_bytes}")
        views = {}
        for name, (i, (region, offset, nbytes)) in refs.items():
            need = n * h * w * (4 if name == PROBABILITY else 1)
            if nbytes < need:
                raise InputError(f"outputs[{i}].parameters.shared_memory_byte_size",
                                 f"{nbytes} bytes, output {name!r} of shape {[n, h, w]} needs {need}")
            views[name] = self.shm.view(region, offset, need, f"outputs[{i}].parameters.shared_memory_region")
        check_deadline(context, "running the model")
        images = [batch[0]] if n == 1 else list(batch)
        timer.mark("infer")
        probs, masks, _ = self.model.segment(images, probability=PROBABILITY in wanted)
        timer.mark("output")
        self.stats.add("infers")
        OT = self.m.ModelInferResponse.InferOutputTensor
        resp = self.m.ModelInferResponse(model_name=self.name, model_version=VERSION, id=req.id)
        in_shm = []
        for name in wanted:
            if name == PROBABILITY:
                a = probs[0][None] if n == 1 else np.stack(probs)
                flat = a.astype("<f4", copy=False)
            else:
                a = masks[0][None] if n == 1 else np.stack(masks)
                flat = a.view(np.uint8)
            if name in views:
                np.frombuffer(views[name], flat.dtype)[:] = flat.reshape(-1)
                in_shm.append((name, a.shape))
                continue
            resp.outputs.append(OT(name=name, datatype=_OUTPUT_TYPES[name], shape=list(a.shape)))
            resp.raw_output_contents.append(flat.tobytes())
        for name, shape in in_shm:  # after the others: raw_output_contents[i] stays outputs[i]'s (Triton's order)
            out = OT(name=name, datatype=_OUTPUT_TYPES[name], shape=list(shape))
            i, (region, offset, nbytes) = refs[name]
            out.parameters["shared_memory_region"].string_param = region
            out.parameters["shared_memory_byte_size"].int64_param = nbytes
            if offset:
                out.parameters["shared_memory_offset"].int64_param = offset
            resp.outputs.append(out)
        return resp

    # ------------------------------------------------------------------------ statistics
    def ModelStatistics(self, request, context):
        if request.name:
            try:
                self._check_model(request.name, request.version)
            except InputError as e:
                abort_input(context, e)
        m, snap = self.m, self.model_stats.snapshot()

        def dur(pair):
            return m.StatisticDuration(count=pair[0], ns=pair[1])

        tot = snap["totals"]
        infer = m.InferStatistics(success=dur(tot["success"]), fail=dur(tot["fail"]), queue=dur(tot["queue"]),
                                  compute_input=dur(tot["compute_input"]), compute_infer=dur(tot["compute_infer"]),
                                  compute_output=dur(tot["compute_output"]),
                                  cache_hit=dur((0, 0)), cache_miss=dur((0, 0)))
        batches = [m.InferBatchStatistics(batch_size=b, compute_input=dur(d["compute_input"]),
                                          compute_infer=dur(d["compute_infer"]), compute_output=dur(d["compute_output"]))
                   for b, d in sorted(snap["batches"].items())]
        st = m.ModelStatistics(name=self.name, version=VERSION, last_inference=snap["last_inference"],
                               inference_count=snap["inference_count"], execution_count=snap["execution_count"],
                               inference_stats=infer, batch_stats=batches)
        return m.ModelStatisticsResponse(model_stats=[st])

    # ------------------------------------------------------------------------ shared memory
    def SystemSharedMemoryRegister(self, request, context):
        shm_mod.serve_register(self.shm, request, context)
        return self.m.SystemSharedMemoryRegisterResponse()

    def SystemSharedMemoryUnregister(self, request, context):
        shm_mod.serve_unregister(self.shm, request, context)
        return self.m.SystemSharedMemoryUnregisterResponse()

    def SystemSharedMemoryStatus(self, request, context):
        regions = shm_mod.serve_status(self.shm, request, context)
        resp = self.m.SystemSharedMemoryStatusResponse()
        for r in regions:
            st = resp.regions[r.name]
            st.name, st.key, st.offset, st.byte_size = r.name, r.key, r.offset, r.byte_size
        return resp

    def ModelInfer(self, request, context):
        try:
            return self._infer(request, context)
        except InputError as e:
            self.stats.add("rejected")
            abort_input(context, e)

    def ModelStreamInfer(self, request_iterator, context):
        with self.streams.open(context, self.stats) as slot:
            for req in slot.requests(request_iterator):
                if not context.is_active():
                    return
                try:
                    resp = self.m.ModelStreamInferResponse(infer_response=self._infer(req, context))
                except InputError as e:
                    self.stats.add("rejected")
                    resp = self.m.ModelStreamInferResponse(error_message=str(e))
                yield slot.out(resp)


def _shm_ref(params, field: str):
    """(region, offset, byte_size) from Triton's shared_memory_* tensor parameters, or None."""
    if "shared_memory_region" not in params:
        for k in ("shared_memory_byte_size", "shared_memory_offset"):
            if k in params:
                raise InputError(f"{field}.{k}", "set without shared_memory_region")
        return None
    region = params["shared_memory_region"].string_param
    if "shared_memory_byte_size" not in params:
        raise InputError(f"{field}.shared_memory_byte_size", "missing (with shared_memory_region)")
    nbytes = int(params["shared_memory_byte_size"].int64_param)
    offset = int(params["shared_memory_offset"].int64_param) if "shared_memory_offset" in params else 0
    if nbytes <= 0 or offset < 0:
        raise InputError(f"{field}.shared_memory_byte_size", f"byte_size {nbytes} / offset {offset} out of range")
    return region, offset, nbytes


def add_to_server(servicer: KServeServicer, server: grpc.Server) -> str:
    """Register every method of the proto's service that the servicer implements."""
    from .rpc import add_service

    return add_service(server, protos.kserve_service_descriptor(), servicer)
