"""A running gRPC server: health, reflection, TLS, bearer token, limits, graceful shutdown.

``serve_segment(config)`` serves roadtrace.v1.RoadSegmentation and (unless ``config.kserve``
is off) inference.GRPCInferenceService on one port; ``serve_autolabel(config)`` serves
roadtrace.v1.Autolabel.  Both add grpc.health.v1.Health (one status per service, open without
a token) and server reflection, and bind ``config.host`` (127.0.0.1 unless told otherwise).
"""
from __future__ import annotations

import hmac
import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from . import protos
from .config import ConfigError, ServiceConfig

HEALTH = health.SERVICE_NAME
log = logging.getLogger(__name__)


class Running:
    """A started server.  ``stop(grace)``: refuse new calls, let in-flight ones finish."""

    def __init__(self, server: grpc.Server, port: int, config: ServiceConfig,
                 health_servicer: health.HealthServicer, services: list[str], servicers: dict,
                 stopping: threading.Event):
        self.server, self.port, self.config = server, port, config
        self.health, self.services, self.servicers = health_servicer, services, servicers
        self._stopping = stopping
        self._stopped = threading.Event()

    @property
    def target(self) -> str:
        host = self.config.host
        if host in ("0.0.0.0", "::", "[::]", ""):
            host = "127.0.0.1"
        return f"[{host}]:{self.port}" if ":" in host and not host.startswith("[") else f"{host}:{self.port}"

    def ready(self) -> bool:
        return not self._stopping.is_set()

    def stop(self, grace: float | None = None) -> None:
        """Health goes NOT_SERVING, new calls are refused, in-flight calls get ``grace`` s."""
        grace = self.config.grace_s if grace is None else grace
        self._stopping.set()
        self.health.enter_graceful_shutdown()
        self.server.stop(grace).wait()
        self._stopped.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self.server.wait_for_termination(timeout)

    def __enter__(self) -> "Running":
        return self

    def __exit__(self, *exc) -> None:
        if not self._stopped.is_set():
            self.stop(grace=0)


# ---------------------------------------------------------------------------- bearer token
class TokenInterceptor(grpc.ServerInterceptor):
    """Calls must carry ``authorization: Bearer <token>``; others get UNAUTHENTICATED."""

    def __init__(self, token: str, open_services: tuple[str, ...] = (HEALTH,)):
        self._expected = f"Bearer {token}".encode()
        self._open = tuple(f"/{s}/" for s in open_services)

    def _authorized(self, details) -> bool:
        for key, value in details.invocation_metadata or ():
            if key == "authorization":
                got = value.encode() if isinstance(value, str) else bytes(value)
                return hmac.compare_digest(got, self._expected)
        return False

    def intercept_service(self, continuation, details):
        if details.method.startswith(self._open) or self._authorized(details):
            return continuation(details)
        handler = continuation(details)
        if handler is None:
            return None
        return _deny_like(handler)


def _deny_like(handler):
    def deny(_request, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, "authorization: missing or wrong bearer token")

    kinds = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }
    make = kinds[(handler.request_streaming, handler.response_streaming)]
    return make(deny, request_deserializer=handler.request_deserializer,
                response_serializer=handler.response_serializer)


# ---------------------------------------------------------------------------- reflection
def reflection_pool(service_names: list[str]):
    """A descriptor pool with the files of every served service (KServe from its private pool)."""
    from google.protobuf import descriptor_pb2, descriptor_pool

    default, pool, added = descriptor_pool.Default(), descriptor_pool.DescriptorPool(), set()

    def add(fd) -> None:
        if fd.name in added:
            return
        for dep in fd.dependencies:
            add(dep)
        fdp = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(fdp)
        pool.AddSerializedFile(fdp.SerializeToString())
        added.add(fd.name)

    for name in service_names:
        src = protos.kserve_pool() if name.startswith("inference.") else default
        add(src.FindServiceByName(name).file)
    return pool


# ---------------------------------------------------------------------------- building
def _read(path: str, field: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(f"{field}: cannot read {path} ({e.strerror})") from None


def start(config: ServiceConfig, register: list[Callable[[grpc.Server, threading.Event], tuple[str, object]]]) -> Running:
    """Build, bind and start a server; ``register`` callbacks add servicers, return (name, servicer)."""
    options = [
        ("grpc.max_send_message_length", config.max_message_bytes),
        ("grpc.max_receive_message_length", config.max_message_bytes),
        ("grpc.so_reuseport", 0),  # a taken port is an error, not a silently shared one
    ]
    interceptors = [TokenInterceptor(config.token)] if config.token else []
    creds = None
    if config.tls:
        creds = grpc.ssl_server_credentials([(_read(config.tls_key, "tls_key"), _read(config.tls_cert, "tls_cert"))])
    server = grpc.server(
        ThreadPoolExecutor(max_workers=config.workers, thread_name_prefix="roadtrace-rpc"),
        options=options, interceptors=interceptors, maximum_concurrent_rpcs=config.max_concurrent_rpcs,
    )
    stopping = threading.Event()
    names, servicers = [], {}
    for reg in register:
        name, servicer = reg(server, stopping)
        names.append(name)
        servicers[name] = servicer
    hs = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(hs, server)
    for name in ["", *names]:
        hs.set(name, health_pb2.HealthCheckResponse.SERVING)
    served = [*names, HEALTH]
    if config.reflection:
        from grpc_reflection.v1alpha import reflection

        served.append(reflection.SERVICE_NAME)
        reflection.enable_server_reflection(served, server, pool=reflection_pool(served))
    host = config.host if ":" not in config.host or config.host.startswith("[") else f"[{config.host}]"
    address = f"{host}:{config.port}"
    try:
        port = server.add_secure_port(address, creds) if creds else server.add_insecure_port(address)
    except RuntimeError as e:
        raise ConfigError(f"port: cannot bind {address} ({e})") from None
    if port == 0:
        raise ConfigError(f"port: cannot bind {address}")
    server.start()
    log.info("serving %s on %s (%s)", ", ".join(names), address, "TLS" if creds else "plaintext")
    return Running(server, port, config, hs, served, servicers, stopping)


def serve_segment(config: ServiceConfig, model=None, before_run: Callable[[], None] | None = None) -> Running:
    """Start the segment server; ``model``: a loaded Segmenter (else ``config.model`` is loaded)."""
    from . import segment
    from .model import Segmenter

    if model is None:
        if config.model is None:
            raise ConfigError("model: required to serve segment")
        model = Segmenter(config.model, config.providers, config.threads)

    def seg(server, stopping):
        s = segment.SegmentServicer(model, config, before_run=before_run)
        return segment.add_to_server(s, server), s

    def ks(server, stopping):
        from . import kserve

        s = kserve.KServeServicer(model, config, ready=lambda: not stopping.is_set())
        return kserve.add_to_server(s, server), s

    return start(config, [seg, ks] if config.kserve else [seg])


def serve_autolabel(config: ServiceConfig, labeler_config=None, factory=None) -> Running:
    """Start the autolabel server; ``factory(config)`` builds the per-call pipeline."""
    from . import autolabel

    servicer = autolabel.AutolabelServicer(config, labeler_config=labeler_config, factory=factory)
    if factory is None:
        autolabel.check_pipeline(servicer.base, config.components)
    if config.ray_address:
        from .autolabel_ray import RayBackend

        servicer.ray = RayBackend(config.ray_address, config.components, config.crf, config.ray_workers)

    def reg(server, stopping):
        return autolabel.add_to_server(servicer, server), servicer

    return start(config, [reg])
