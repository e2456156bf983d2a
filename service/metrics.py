"""A Prometheus endpoint for the services (``--metrics-port``; off by default; prometheus-client).

Metrics (one registry per server, so several servers in one process stay apart):

* ``roadtrace_grpc_requests_total{method, code}``: finished calls by gRPC status;
* ``roadtrace_grpc_request_seconds{method}``: call latency histogram (handler start to end);
* ``roadtrace_grpc_in_flight{method}``: calls being handled now;
* ``roadtrace_model_run_seconds``: time in the model (``session.run``) per execution;
* ``roadtrace_model_inferences_total``: images inferred.

The endpoint binds the server's host (127.0.0.1 unless told otherwise) and serves
``/metrics`` in the text exposition format.
"""
from __future__ import annotations

import contextlib
import time

import grpc

_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 120.0)


class Metrics:
    def __init__(self):
        from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

        self.registry = CollectorRegistry()
        self.requests = Counter("roadtrace_grpc_requests", "gRPC calls finished, by method and status code",
                                ["method", "code"], registry=self.registry)
        self.latency = Histogram("roadtrace_grpc_request_seconds", "gRPC call latency in the server",
                                 ["method"], buckets=_BUCKETS, registry=self.registry)
        self.in_flight = Gauge("roadtrace_grpc_in_flight", "gRPC calls being handled", ["method"],
                               registry=self.registry)
        self.model_run = Histogram("roadtrace_model_run_seconds", "time in the model per execution",
                                   buckets=_BUCKETS, registry=self.registry)
        self.inferences = Counter("roadtrace_model_inferences", "images inferred", registry=self.registry)
        self._http = None

    def observe_model(self, images: int, run_s: float) -> None:
        self.model_run.observe(run_s)
        self.inferences.inc(images)

    def serve(self, host: str, port: int) -> int:
        """Start the HTTP endpoint; returns the port bound (0 picks a free one)."""
        from prometheus_client import start_http_server

        self._http, _ = start_http_server(port, addr=host.strip("[]"), registry=self.registry)
        return self._http.server_port

    def close(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None


def _code_of(context, error: BaseException | None) -> str:
    code = None
    try:
        code = context.code()
    except Exception:
        pass
    if code is None:
        return "OK" if error is None else ("CANCELLED" if isinstance(error, grpc.RpcError) else "UNKNOWN")
    return code.name if isinstance(code, grpc.StatusCode) else str(code)


class MetricsInterceptor(grpc.ServerInterceptor):
    """Counts, times and tracks every call (streams until their last answer)."""

    def __init__(self, metrics: Metrics):
        self.m = metrics

    def intercept_service(self, continuation, details):
        handler = continuation(details)
        if handler is None:
            return None
        method, m = details.method, self.m

        @contextlib.contextmanager
        def tracked(context):
            """One call in flight: its latency, then its count by final status."""
            m.in_flight.labels(method).inc()
            t0, err = time.perf_counter(), None
            try:
                yield
            except BaseException as e:
                err = e
                raise
            finally:
                m.in_flight.labels(method).dec()
                m.latency.labels(method).observe(time.perf_counter() - t0)
                m.requests.labels(method, _code_of(context, err)).inc()

        def unary_out(behavior):
            def wrapped(req, context):
                with tracked(context):
                    return behavior(req, context)
            return wrapped

        def stream_out(behavior):
            def wrapped(req, context):
                with tracked(context):
                    yield from behavior(req, context)
            return wrapped

        kinds = (
            (handler.unary_unary, grpc.unary_unary_rpc_method_handler, unary_out),
            (handler.unary_stream, grpc.unary_stream_rpc_method_handler, stream_out),
            (handler.stream_unary, grpc.stream_unary_rpc_method_handler, unary_out),
            (handler.stream_stream, grpc.stream_stream_rpc_method_handler, stream_out),
        )
        for behavior, make, wrap in kinds:
            if behavior is not None:
                return make(wrap(behavior), request_deserializer=handler.request_deserializer,
                            response_serializer=handler.response_serializer)
        return handler
