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
        self.limiters: list = []
        self.metrics = None
        self.metrics_port: int | None = None
        self.unix_socket: Path | None = None  # the socket file this server made (removed on stop)

    @property
    def address(self) -> str:
        """The address actually bound (0.0.0.0:PORT listens on every interface)."""
        return _join(self.config.host, self.port)

    @property
    def target(self) -> str:
        """An address a client on this host connects to."""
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
        done = self.server.stop(grace)
        if not done.wait(grace + 0.05 if grace else 0.05):
            for s in self.servicers.values():  # end work that outlives the grace (worker processes)
                close = getattr(s, "close", None)
                if close is not None:
                    close()
            done.wait()
        for s in self.servicers.values():
            close = getattr(s, "close", None)
            if close is not None:
                close()
        for lim in self.limiters:
            lim.close()
        if self.metrics is not None:
            self.metrics.close()
        _remove_socket(self.unix_socket)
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
        # The same answer for every method, existing or not, before anything is parsed: an
        # unauthenticated caller learns neither which methods exist nor how requests parse.
        return _DENY


def _deny(_request, context):
    context.abort(grpc.StatusCode.UNAUTHENTICATED, "authorization: missing or wrong bearer token")


_DENY = grpc.stream_stream_rpc_method_handler(_deny)  # raw bytes in: nothing is deserialized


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
        if name == REFLECTION_V1:
            continue
        src = protos.kserve_pool() if name.startswith("inference.") else default
        add(src.FindServiceByName(name).file)
    if REFLECTION_V1 in service_names:
        pool.AddSerializedFile(_reflection_v1_file())
    return pool


REFLECTION_V1 = "grpc.reflection.v1.ServerReflection"


def _reflection_v1_file() -> bytes:
    """grpc/reflection/v1/reflection.proto: v1alpha's file under the v1 package (the two are
    the same protocol on the wire: same messages, same field numbers)."""
    from google.protobuf import descriptor_pb2
    from grpc_reflection.v1alpha import reflection_pb2

    fdp = descriptor_pb2.FileDescriptorProto()
    reflection_pb2.DESCRIPTOR.CopyToProto(fdp)
    fdp.name, fdp.package = "grpc/reflection/v1/reflection.proto", "grpc.reflection.v1"
    old, new = ".grpc.reflection.v1alpha.", ".grpc.reflection.v1."
    def rename(msgs) -> None:
        for msg in msgs:
            for f in msg.field:
                if f.type_name:
                    f.type_name = f.type_name.replace(old, new)
            rename(msg.nested_type)

    rename(fdp.message_type)
    for svc in fdp.service:
        for m in svc.method:
            m.input_type, m.output_type = m.input_type.replace(old, new), m.output_type.replace(old, new)
    return fdp.SerializeToString()


def _add_reflection(server: grpc.Server, served: list[str]) -> None:
    """Serve grpc.reflection.v1alpha and grpc.reflection.v1 (one servicer, both method paths)."""
    from grpc_reflection.v1alpha import reflection, reflection_pb2

    servicer = reflection.ReflectionServicer(served, pool=reflection_pool(served))
    method = grpc.stream_stream_rpc_method_handler(
        servicer.ServerReflectionInfo, request_deserializer=reflection_pb2.ServerReflectionRequest.FromString,
        response_serializer=reflection_pb2.ServerReflectionResponse.SerializeToString)
    for name in (reflection.SERVICE_NAME, REFLECTION_V1):
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(name, {"ServerReflectionInfo": method}),))


# ---------------------------------------------------------------------------- building
def _read(path: str, field: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(f"{field}: cannot read {path} ({e.strerror})") from None


def _unix_socket(path: str) -> Path:
    """The socket path to bind: refused when something other than a stale socket is there (a
    file is never overwritten) or when another server answers on it."""
    import socket
    import stat

    p = Path(path)
    if not p.parent.is_dir():
        raise ConfigError(f"unix_socket: no such directory {p.parent}")
    try:
        mode = p.lstat().st_mode
    except FileNotFoundError:
        return p
    if not stat.S_ISSOCK(mode):
        raise ConfigError(f"unix_socket: {p} exists and is not a socket (not replaced)")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(p))
    except OSError:
        p.unlink()  # a stale socket of a server that is gone
        return p
    finally:
        probe.close()
    raise ConfigError(f"unix_socket: {p} is in use by another server")


def _remove_socket(path: Path | None) -> None:
    if path is not None:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def _join(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"


def is_loopback(host: str) -> bool:
    import ipaddress

    h = host.strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def start(config: ServiceConfig, register: list[Callable[[grpc.Server, threading.Event], tuple[str, object]]]) -> Running:
    """Build, bind and start a server; ``register`` callbacks add servicers, return (name, servicer)."""
    options = [
        ("grpc.max_send_message_length", config.max_message_bytes),
        ("grpc.max_receive_message_length", config.max_message_bytes),
        ("grpc.so_reuseport", 0),  # a taken port is an error, not a silently shared one
    ]
    from .rpc import MalformedInterceptor, StreamLimiter

    metrics = None
    interceptors = []
    if config.metrics_port is not None:
        from .metrics import Metrics, MetricsInterceptor

        metrics = Metrics()
        interceptors.append(MetricsInterceptor(metrics))  # outermost: counts refused calls too
    if config.token:
        interceptors.append(TokenInterceptor(config.token))
    interceptors.append(MalformedInterceptor())
    creds = None
    if config.tls:
        creds = grpc.ssl_server_credentials([(_read(config.tls_key, "tls_key"), _read(config.tls_cert, "tls_cert"))])
    server = grpc.server(
        ThreadPoolExecutor(max_workers=config.workers, thread_name_prefix="roadtrace-rpc"),
        options=options, interceptors=interceptors, maximum_concurrent_rpcs=config.max_concurrent_rpcs,
    )
    stopping = threading.Event()
    from .shm import Registry

    limiter = StreamLimiter(config.streams, config.stream_idle_s)  # shared by every service
    regions = Registry()  # shared memory: one registry for roadtrace.v1 and KServe
    names, servicers = [], {}
    for reg in register:
        name, servicer = reg(server, stopping)
        names.append(name)
        servicers[name] = servicer
        if hasattr(servicer, "streams"):
            servicer.streams = limiter
        if hasattr(servicer, "shm"):
            servicer.shm = regions
        if metrics is not None and getattr(servicer, "model_stats", None) is not None:
            servicer.model_stats.on_run = metrics.observe_model
    hs = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(hs, server)
    served = [*names, HEALTH]
    if config.reflection:
        from grpc_reflection.v1alpha import reflection

        served += [REFLECTION_V1, reflection.SERVICE_NAME]
        _add_reflection(server, served)
    for name in ["", *served]:  # health answers for every service this server serves
        hs.set(name, health_pb2.HealthCheckResponse.SERVING)
    host = config.host if ":" not in config.host or config.host.startswith("[") else f"[{config.host}]"
    address = f"{host}:{config.port}"
    try:
        port = server.add_secure_port(address, creds) if creds else server.add_insecure_port(address)
    except RuntimeError as e:
        raise ConfigError(f"port: cannot bind {address} ({e})") from None
    if port == 0:
        raise ConfigError(f"port: cannot bind {address}")
    sock = None
    if config.unix_socket:
        sock = _unix_socket(config.unix_socket)
        uds = f"unix:{sock}"
        if not (server.add_secure_port(uds, creds) if creds else server.add_insecure_port(uds)):
            raise ConfigError(f"unix_socket: cannot bind {sock}")
    server.start()
    running = Running(server, port, config, hs, served, servicers, stopping)
    running.unix_socket = sock
    running.limiters.append(limiter)
    running.metrics = metrics
    if metrics is not None:
        try:
            running.metrics_port = metrics.serve(config.host, config.metrics_port)
        except OSError as e:
            server.stop(0)
            raise ConfigError(f"metrics_port: cannot bind {config.host}:{config.metrics_port} ({e.strerror})") from None
        log.info("Prometheus metrics on http://%s/metrics", _join(config.host, running.metrics_port))
    log.info("serving %s on %s%s (%s)", ", ".join(names), running.address,
             f" and unix:{sock}" if sock else "", "TLS" if creds else "plaintext")
    if not is_loopback(config.host) and not creds and not config.token:
        log.warning("%s is reachable from other hosts with neither TLS nor a token: anyone who can "
                    "reach it can call it (set --tls-cert/--tls-key and --token-file)", running.address)
    return running


def serve_segment(config: ServiceConfig, model=None, before_run: Callable[[], None] | None = None) -> Running:
    """Start the segment server; ``model``: a loaded Segmenter (else ``config.model`` is loaded)."""
    from . import segment
    from .model import Segmenter

    if model is None:
        if config.model is None:
            raise ConfigError("model: required to serve segment")
        model = Segmenter(config.model, config.providers, config.threads)

    from .stats import ModelStats

    model_stats = ModelStats()  # one model: both protocols report into the same statistics

    def seg(server, stopping):
        s = segment.SegmentServicer(model, config, before_run=before_run, model_stats=model_stats)
        return segment.add_to_server(s, server), s

    def ks(server, stopping):
        from . import kserve

        s = kserve.KServeServicer(model, config, ready=lambda: not stopping.is_set(), model_stats=model_stats)
        return kserve.add_to_server(s, server), s

    return start(config, [seg, ks] if config.kserve else [seg])


def serve_autolabel(config: ServiceConfig, labeler_config=None, factory=None) -> Running:
    """Start the autolabel server.

    ``factory``: None (the labeler pipeline in worker processes), an object with ``load()`` /
    ``build(cfg, state)`` (run in worker processes; picklable), or a plain ``factory(cfg)``
    (run in the server's threads: tests)."""
    from . import autolabel

    servicer = autolabel.AutolabelServicer(config, labeler_config=labeler_config, factory=factory)
    if factory is None:
        autolabel.check_pipeline(servicer.base, config.components)
    if config.ray_address:
        from .autolabel_ray import RayBackend

        servicer.ray = RayBackend(config.ray_address, config.components, config.crf, config.ray_workers)
    servicer.start()  # the workers have loaded the pipeline (backbone) before health says SERVING

    def reg(server, stopping):
        return autolabel.add_to_server(servicer, server), servicer

    try:
        return start(config, [reg])
    except BaseException:
        servicer.close()
        raise
