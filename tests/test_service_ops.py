"""Operations: Prometheus metrics, reflection v1, health for every service, --config, JSON logs."""
from __future__ import annotations

import json
import logging
import urllib.request

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from test_service_support import image, model_path, segmenter  # noqa: F401  (fixtures)

from roadtrace.service.client import SegmentClient, segment_request
from roadtrace.service.config import ConfigError, ServiceConfig
from roadtrace.service.server import serve_segment

SEG = "roadtrace.v1.RoadSegmentation"


def _metrics(port: int) -> dict:
    from prometheus_client.parser import text_string_to_metric_families

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_prometheus_metrics_count_time_and_track_calls(segmenter):
    running = serve_segment(ServiceConfig(port=0, metrics_port=0), model=segmenter)
    try:
        assert running.metrics_port and running.metrics_port != running.port
        with SegmentClient(running.target, timeout=10) as c:
            for _ in range(3):
                c.segment(image(0), raw_mask=True)
            with pytest.raises(grpc.RpcError):
                c.stub.Segment(segment_request(image(0), id="x" * 300))
            assert len(list(c.segment_stream([image(1), image(2)]))) == 2
        m = _metrics(running.metrics_port)
        seg = f"/{SEG}/Segment"
        assert m[("roadtrace_grpc_requests_total", (("code", "OK"), ("method", seg)))] == 3
        assert m[("roadtrace_grpc_requests_total", (("code", "INVALID_ARGUMENT"), ("method", seg)))] == 1
        assert m[("roadtrace_grpc_requests_total", (("code", "OK"), ("method", f"/{SEG}/SegmentStream")))] == 1
        assert m[("roadtrace_grpc_request_seconds_count", (("method", seg),))] == 4
        assert m[("roadtrace_grpc_request_seconds_sum", (("method", seg),))] > 0
        assert m[("roadtrace_grpc_in_flight", (("method", seg),))] == 0
        assert m[("roadtrace_model_run_seconds_count", ())] == 5  # 3 + 2 in the stream; the refused one never ran
        assert m[("roadtrace_model_inferences_total", ())] == 5
    finally:
        running.stop(grace=0)
    with pytest.raises(OSError):  # the endpoint is gone with the server
        urllib.request.urlopen(f"http://127.0.0.1:{running.metrics_port}/metrics", timeout=2)


def test_metrics_are_off_by_default(segmenter):
    running = serve_segment(ServiceConfig(port=0), model=segmenter)
    try:
        assert running.metrics is None and running.metrics_port is None
    finally:
        running.stop(grace=0)


def _reflect(ch, service: str, request):
    from grpc_reflection.v1alpha import reflection_pb2 as r

    call = ch.stream_stream(f"/{service}/ServerReflectionInfo",
                            request_serializer=r.ServerReflectionRequest.SerializeToString,
                            response_deserializer=r.ServerReflectionResponse.FromString)
    return next(iter(call(iter([request]), timeout=5)))


def test_reflection_v1_beside_v1alpha_and_health_for_every_service(segmenter):
    from google.protobuf import descriptor_pb2
    from grpc_reflection.v1alpha import reflection_pb2 as r

    running = serve_segment(ServiceConfig(port=0), model=segmenter)
    try:
        with grpc.insecure_channel(running.target) as ch:
            for svc in ("grpc.reflection.v1.ServerReflection", "grpc.reflection.v1alpha.ServerReflection"):
                names = {s.name for s in _reflect(ch, svc, r.ServerReflectionRequest(list_services="")).list_services_response.service}
                assert {SEG, "inference.GRPCInferenceService", "grpc.health.v1.Health",
                        "grpc.reflection.v1.ServerReflection", "grpc.reflection.v1alpha.ServerReflection"} <= names
            resp = _reflect(ch, "grpc.reflection.v1.ServerReflection",
                            r.ServerReflectionRequest(file_containing_symbol="grpc.reflection.v1.ServerReflection"))
            files = [descriptor_pb2.FileDescriptorProto.FromString(b)
                     for b in resp.file_descriptor_response.file_descriptor_proto]
            (v1,) = [f for f in files if f.package == "grpc.reflection.v1"]
            assert v1.service[0].method[0].input_type == ".grpc.reflection.v1.ServerReflectionRequest"
            resp = _reflect(ch, "grpc.reflection.v1.ServerReflection", r.ServerReflectionRequest(file_containing_symbol=SEG))
            assert resp.file_descriptor_response.file_descriptor_proto
            hs = health_pb2_grpc.HealthStub(ch)
            for name in ["", *running.services]:
                assert hs.Check(health_pb2.HealthCheckRequest(service=name), timeout=5).status == \
                    health_pb2.HealthCheckResponse.SERVING, name
    finally:
        running.stop(grace=0)


def _args(argv):
    from roadtrace.cli import build_parser

    return build_parser(only="serve").parse_args(["serve", *argv])


def test_config_file_sets_every_setting_and_flags_win(tmp_path, model_path):
    from roadtrace.service.cli import config_from_args

    tok = tmp_path / "token"
    tok.write_text("tok-from-file\n")
    cfg_file = tmp_path / "server.yaml"
    cfg_file.write_text(f"workers: 6\nport: 6000\nmax_image_pixels: 1000000\nkserve: false\n"
                        f"metrics_port: 9100\nlog_json: true\nstream_idle_s: 5\ntoken_file: {tok}\n"
                        f"providers: [CPUExecutionProvider]\nunix_socket: {tmp_path / 's.sock'}\n")
    cfg = config_from_args(_args(["segment", "--model", str(model_path), "--config", str(cfg_file)]))
    assert (cfg.workers, cfg.port, cfg.max_image_pixels, cfg.kserve, cfg.metrics_port, cfg.log_json,
            cfg.stream_idle_s, cfg.token) == (6, 6000, 1_000_000, False, 9100, True, 5, "tok-from-file")
    assert cfg.unix_socket == str(tmp_path / "s.sock")
    cfg = config_from_args(_args(["segment", "--model", str(model_path), "--config", str(cfg_file),
                                  "--workers", "8", "--port", "0", "--unix-socket", str(tmp_path / "t.sock")]))
    assert (cfg.workers, cfg.port, cfg.max_image_pixels) == (8, 0, 1_000_000)  # flags win, the rest stays
    assert cfg.unix_socket == str(tmp_path / "t.sock")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"wokers": 3}))
    with pytest.raises(ConfigError, match="config.wokers: unknown setting"):
        config_from_args(_args(["segment", "--model", str(model_path), "--config", str(bad)]))
    bad.write_text(json.dumps({"token": "secret"}))
    with pytest.raises(ConfigError, match="token_file"):
        config_from_args(_args(["segment", "--model", str(model_path), "--config", str(bad)]))
    bad.write_text(json.dumps({"workers": -1}))
    with pytest.raises(ConfigError, match="workers: must be"):
        config_from_args(_args(["segment", "--model", str(model_path), "--config", str(bad)]))


def test_json_logs_one_object_per_line():
    import io

    from roadtrace.service import logs

    buf = io.StringIO()
    logs.configure(verbose=True, json_lines=True, stream=buf)
    try:
        logging.getLogger("roadtrace.service.server").info("serving %s", "x")
        try:
            raise ValueError("bad")
        except ValueError:
            logging.getLogger("roadtrace.service.segment").exception("failed")
    finally:
        logs.configure(verbose=False, json_lines=False)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2
    a, b = (json.loads(line) for line in lines)
    assert a["message"] == "serving x" and a["level"] == "INFO" and a["logger"] == "roadtrace.service.server"
    assert b["level"] == "ERROR" and "ValueError: bad" in b["exception"] and a["time"].endswith("Z")


def test_unix_socket_serves_local_clients_with_shared_memory_and_keeps_files(segmenter, tmp_path):
    """--unix-socket: the same services on a Unix domain socket (a client on this host, no TCP
    stack); shared memory registers over it (a local peer); a file in the way is never replaced,
    a socket another server answers on is refused, a stale one is reused; stop removes it."""
    import numpy as np

    path = tmp_path / "seg.sock"
    running = serve_segment(ServiceConfig(port=0, unix_socket=str(path)), model=segmenter)
    try:
        assert running.unix_socket == path and path.is_socket()
        want = segmenter.segment([image(0)], probability=False)[1][0]
        with SegmentClient(f"unix:{path}", timeout=10) as c:
            assert np.array_equal(c.segment(image(0), raw_mask=True).mask, want)
            with c.shared_memory(*image(0).shape[:2]) as shm:
                assert np.array_equal(shm.segment(image(0)).mask, want)
        with pytest.raises(ConfigError, match="unix_socket: .* in use"):
            serve_segment(ServiceConfig(port=0, unix_socket=str(path)), model=segmenter)
    finally:
        running.stop(grace=0)
    assert not path.exists()
    # a stale socket (its server gone) is reused
    import socket

    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()
    again = serve_segment(ServiceConfig(port=0, unix_socket=str(path)), model=segmenter)
    again.stop(grace=0)
    # a regular file is never replaced
    keep = tmp_path / "notes.txt"
    keep.write_text("mine")
    with pytest.raises(ConfigError, match="unix_socket: .*not a socket"):
        serve_segment(ServiceConfig(port=0, unix_socket=str(keep)), model=segmenter)
    assert keep.read_text() == "mine"
    with pytest.raises(ConfigError, match="unix_socket: no such directory"):
        serve_segment(ServiceConfig(port=0, unix_socket=str(tmp_path / "no" / "s.sock")), model=segmenter)
