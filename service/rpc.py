"""Small helpers every servicer shares: deadlines, turning input errors into statuses, counters."""
from __future__ import annotations

import contextlib
import logging
import threading
import time

import grpc

from .codec import InputError
from .config import MAX_ID_CHARS

log = logging.getLogger(__name__)


class Stats:
    """Thread-safe counters a servicer keeps (tests and logs read them)."""

    def __init__(self, *names: str):
        self._lock = threading.Lock()
        self._v = {n: 0 for n in names}

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._v[name] = self._v.get(name, 0) + n

    def __getitem__(self, name: str) -> int:
        with self._lock:
            return self._v.get(name, 0)

    @contextlib.contextmanager
    def active(self, name: str):
        self.add(name)
        try:
            yield
        finally:
            self.add(name, -1)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._v)


def time_left(context) -> float | None:
    """Seconds to the call's deadline; None when it has none."""
    t = context.time_remaining()
    return None if t is None or t > 1e9 else t


def check_deadline(context, what: str) -> None:
    """Abort with DEADLINE_EXCEEDED (or CANCELLED) rather than start work nobody will read."""
    if not context.is_active():
        context.abort(grpc.StatusCode.CANCELLED, f"call ended before {what}")
    t = time_left(context)
    if t is not None and t <= 0:
        context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, f"deadline exceeded before {what}")


def status_code(err: InputError) -> grpc.StatusCode:
    """The gRPC status of an input error (``err.status`` names it)."""
    return grpc.StatusCode[err.status]


def abort_input(context, err: InputError, prefix: str = "") -> None:
    context.abort(status_code(err), f"{prefix}{err}")


def enum_value(value: int, allowed: tuple[int, ...], field: str) -> int:
    if value not in allowed:
        raise InputError(field, f"unknown value {value}")
    return value


def check_id(value: str, field: str = "id") -> None:

    if len(value) > MAX_ID_CHARS:
        raise InputError(field, f"{len(value)} characters exceeds the limit of {MAX_ID_CHARS}")


# ---------------------------------------------------------------------------- streams
class StreamSlot:
    """One open stream: when it last made progress, and whether the server is working on it."""

    __slots__ = ("context", "last", "busy")

    def __init__(self, context):
        self.context, self.last, self.busy = context, time.monotonic(), False

    def requests(self, it):
        """The request iterator, timing the waits for the client (idle) apart from the work."""
        while True:
            self.busy, self.last = False, time.monotonic()
            try:
                req = next(it)
            except StopIteration:
                return
            self.busy, self.last = True, time.monotonic()
            yield req

    def out(self, response):
        """Mark an answer handed to gRPC: until the client takes it, the stream waits on it."""
        self.busy, self.last = False, time.monotonic()
        return response


class StreamLimiter:
    """At most ``limit`` open streams; a stream idle for ``idle_s`` (nothing received from the
    client, no answer taken by it) is cancelled, freeing its worker thread."""

    def __init__(self, limit: int, idle_s: float):
        self.limit, self.idle_s = limit, idle_s
        self._lock = threading.Lock()
        self._open: dict[int, StreamSlot] = {}
        self._reaper: threading.Thread | None = None
        self._closed = threading.Event()

    @contextlib.contextmanager
    def open(self, context, stats: Stats | None = None, name: str = "streams"):
        with self._lock:
            if len(self._open) >= self.limit:
                full = True
            else:
                full = False
                slot = StreamSlot(context)
                self._open[id(slot)] = slot
                if self._reaper is None:
                    self._reaper = threading.Thread(target=self._reap, name="roadtrace-stream-reaper", daemon=True)
                    self._reaper.start()
        if full:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"streams: {self.limit} streams already open (max_streams); retry later")
        if stats is not None:
            stats.add(name)
        try:
            yield slot
        finally:
            with self._lock:
                self._open.pop(id(slot), None)
            if stats is not None:
                stats.add(name, -1)

    def _reap(self) -> None:
        tick = min(0.25, self.idle_s / 4)
        while not self._closed.wait(tick):
            now = time.monotonic()
            with self._lock:
                idle = [s for s in self._open.values() if not s.busy and now - s.last > self.idle_s]
            for s in idle:
                log.info("ending a stream idle for %.1f s (stream_idle_s = %g)", now - s.last, self.idle_s)
                s.last = now  # once
                s.context.cancel()

    def close(self) -> None:
        self._closed.set()


# ---------------------------------------------------------------------------- malformed requests
class Malformed:
    """What a request deserializer returns for bytes that do not parse (never raises)."""

    __slots__ = ("type_name", "error")

    def __init__(self, type_name: str, error: Exception):
        self.type_name, self.error = type_name, error

    def message(self) -> str:
        return f"request: cannot parse {self.type_name} ({type(self.error).__name__}: {self.error})"


def _safe(deserializer):
    if deserializer is None:
        return None
    owner = getattr(deserializer, "message_class", None) or getattr(deserializer, "__self__", None)
    name = owner.DESCRIPTOR.full_name if owner is not None and hasattr(owner, "DESCRIPTOR") else "the request"

    def parse(data):
        try:
            return deserializer(data)
        except Exception as e:  # DecodeError, invalid UTF-8, ...
            return Malformed(name, e)

    return parse


def _refuse(context, bad: Malformed, method: str):
    log.warning("%s: %s", method, bad.message())
    context.abort(grpc.StatusCode.INVALID_ARGUMENT, bad.message())


def _checked_iter(it, context, method):
    for req in it:
        if isinstance(req, Malformed):
            _refuse(context, req, method)
        yield req


class MalformedInterceptor(grpc.ServerInterceptor):
    """Requests that do not parse: INVALID_ARGUMENT and one log line (not INTERNAL and a traceback)."""

    def intercept_service(self, continuation, details):
        handler = continuation(details)
        if handler is None or handler.request_deserializer is None:
            return handler
        method = details.method
        de = _safe(handler.request_deserializer)
        ser = handler.response_serializer
        if handler.unary_unary or handler.unary_stream:
            inner = handler.unary_unary or handler.unary_stream

            def unary(req, context):
                if isinstance(req, Malformed):
                    _refuse(context, req, method)
                return inner(req, context)

            make = grpc.unary_unary_rpc_method_handler if handler.unary_unary else grpc.unary_stream_rpc_method_handler
            return make(unary, request_deserializer=de, response_serializer=ser)
        inner = handler.stream_unary or handler.stream_stream

        def streaming(it, context):
            return inner(_checked_iter(it, context, method), context)

        make = grpc.stream_unary_rpc_method_handler if handler.stream_unary else grpc.stream_stream_rpc_method_handler
        return make(streaming, request_deserializer=de, response_serializer=ser)


# ---------------------------------------------------------------------------- registering
def add_service(server: grpc.Server, service, servicer, pool=None, deserializers: dict | None = None) -> str:
    """Register every method of ``service`` (a ServiceDescriptor) that ``servicer`` implements;
    ``deserializers``: method name -> a request parser replacing the message's FromString."""
    from google.protobuf import message_factory

    kinds = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
    }
    handlers = {}
    for method in service.methods:
        fn = getattr(servicer, method.name, None)
        if fn is None:
            continue
        req_cls = message_factory.GetMessageClass(method.input_type)
        resp_cls = message_factory.GetMessageClass(method.output_type)
        de = (deserializers or {}).get(method.name, req_cls.FromString)
        make = kinds[(method.client_streaming, method.server_streaming)]
        handlers[method.name] = make(fn, request_deserializer=de, response_serializer=resp_cls.SerializeToString)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(service.full_name, handlers),))
    return service.full_name


# ---------------------------------------------------------------------------- zero-copy parsing
def _varint(buf, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, i
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def wire_fields(buf, start: int, end: int) -> list[tuple[int, int, int, int, int]]:
    """The fields of a serialized message in buf[start:end]: (number, wire type, tag start,
    value start, value end).  Length-delimited values are skipped, not read."""
    out, i = [], start
    while i < end:
        t0 = i
        key, i = _varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            _, j = _varint(buf, i)
        elif wt == 2:
            n, i = _varint(buf, i)
            j = i + n
        elif wt == 1:
            j = i + 8
        elif wt == 5:
            j = i + 4
        else:
            raise ValueError(f"wire type {wt}")
        if j > end:
            raise ValueError("truncated")
        out.append((num, wt, t0, i, j))
        i = j
    return out
