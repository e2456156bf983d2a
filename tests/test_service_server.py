"""Server plumbing: health, reflection, TLS, token, graceful shutdown (in-process and SIGTERM)."""
from __future__ import annotations

import json
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from test_service_support import H, REPO, env, image, model_path, python, seg_server, segmenter  # noqa: F401

from roadtrace.service.client import SegmentClient, segment_request, seg_grpc
from roadtrace.service.config import ServiceConfig
from roadtrace.service.server import serve_segment

SEG = "roadtrace.v1.RoadSegmentation"
KSERVE = "inference.GRPCInferenceService"


def _health(target: str, service: str = "", creds=None, timeout: float = 5.0):
    ch = grpc.secure_channel(target, creds) if creds else grpc.insecure_channel(target)
    with ch:
        return health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout).status


def test_health_per_service(seg_server):
    for name in ("", SEG, KSERVE):
        assert _health(seg_server.target, name) == health_pb2.HealthCheckResponse.SERVING
    with pytest.raises(grpc.RpcError) as ei:
        _health(seg_server.target, "no.such.Service")
    assert ei.value.code() == grpc.StatusCode.NOT_FOUND


def test_reflection_lists_and_describes_services(seg_server):
    from google.protobuf import descriptor_pool
    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

    with grpc.insecure_channel(seg_server.target) as ch:
        db = ProtoReflectionDescriptorDatabase(ch)
        services = set(db.get_services())
        assert {SEG, KSERVE, "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"} <= services
        pool = descriptor_pool.DescriptorPool(db)
        infer = pool.FindMessageTypeByName("inference.ModelInferRequest")
        assert infer.fields_by_name["raw_input_contents"].number == 7
        seg = pool.FindServiceByName(SEG)
        assert {m.name for m in seg.methods} == {"Segment", "SegmentStream", "GetModelInfo", "RegisterSharedMemory",
                                                "UnregisterSharedMemory", "SharedMemoryStatus"}
        assert seg.methods_by_name["SegmentStream"].client_streaming


# ---------------------------------------------------------------------------- TLS
def _self_signed(tmp_path, name: str):
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a test certificate")
    key, cert = tmp_path / f"{name}.key", tmp_path / f"{name}.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
         "-keyout", str(key), "-out", str(cert), "-days", "1", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True, capture_output=True, timeout=30,
    )
    return key, cert


def test_tls(tmp_path, segmenter):
    key, cert = _self_signed(tmp_path, "server")
    _, other = _self_signed(tmp_path, "other")
    running = serve_segment(ServiceConfig(port=0, tls_cert=str(cert), tls_key=str(key)), model=segmenter)
    try:
        with SegmentClient(running.target, tls_ca=str(cert), timeout=10) as c:
            assert c.segment(image(0)).mask.shape == (H, 96)
        creds = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        assert _health(running.target, "", creds) == health_pb2.HealthCheckResponse.SERVING
        for kw in ({}, {"tls_ca": str(other)}):  # plaintext, and a CA that did not sign it
            with SegmentClient(running.target, timeout=3, **kw) as c:
                with pytest.raises(grpc.RpcError) as ei:
                    c.segment(image(0))
                assert ei.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        running.stop(grace=0)


# ---------------------------------------------------------------------------- token
def test_bearer_token(segmenter):
    running = serve_segment(ServiceConfig(port=0, token="tok-123"), model=segmenter)
    try:
        for token in (None, "wrong"):
            with SegmentClient(running.target, token=token, timeout=5) as c:
                for call in (lambda: c.segment(image(0)), lambda: list(c.segment_stream([image(0)])), c.model_info):
                    with pytest.raises(grpc.RpcError) as ei:
                        call()
                    assert ei.value.code() == grpc.StatusCode.UNAUTHENTICATED
                    assert "authorization" in ei.value.details()
        with SegmentClient(running.target, token="tok-123", timeout=5) as c:
            assert c.segment(image(0)).mask.shape == (H, 96)
            assert len(list(c.segment_stream([image(0), image(1)]))) == 2
        assert _health(running.target, SEG) == health_pb2.HealthCheckResponse.SERVING  # open without token
    finally:
        running.stop(grace=0)


# ---------------------------------------------------------------------------- shutdown
def test_stop_finishes_in_flight_calls_and_refuses_new_ones(segmenter):
    entered = threading.Semaphore(0)

    def slow():
        entered.release()
        time.sleep(0.8)

    running = serve_segment(ServiceConfig(port=0, workers=8, kserve=False), model=segmenter, before_run=slow)
    watch_ch = grpc.insecure_channel(running.target)
    watch = health_pb2_grpc.HealthStub(watch_ch).Watch(health_pb2.HealthCheckRequest(service=SEG))
    assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
    results, errors = [], []

    def call():
        try:
            with SegmentClient(running.target, timeout=20) as c:
                results.append(c.segment(image(0)).mask.shape)
        except grpc.RpcError as e:
            errors.append(e.code())

    threads = [threading.Thread(target=call) for _ in range(4)]
    for t in threads:
        t.start()
    for _ in threads:
        assert entered.acquire(timeout=10)  # all four are inside the servicer
    stopper = threading.Thread(target=running.stop, kwargs={"grace": 10})
    stopper.start()
    assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
    watch.cancel()
    watch_ch.close()
    time.sleep(0.1)
    with SegmentClient(running.target, timeout=3) as c:
        with pytest.raises(grpc.RpcError) as ei:
            c.segment(image(0))
        assert ei.value.code() == grpc.StatusCode.UNAVAILABLE
    for t in threads:
        t.join(timeout=20)
    stopper.join(timeout=20)
    assert errors == [] and results == [(H, 96)] * 4 and not stopper.is_alive()


def test_sigterm_lets_an_open_stream_finish_then_exits_0(model_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "roadtrace.cli", "serve", "segment", "--model", str(model_path), "--port", "0",
         "--grace", "10", "--threads", "1"],
        cwd=REPO, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert "listening on 127.0.0.1:" in line, line + proc.stderr.read()
        target = line.split("listening on ")[1].split()[0]
        requests: queue.Queue = queue.Queue()

        def gen():
            for _ in range(10):  # bounded
                item = requests.get(timeout=20)
                if item is None:
                    return
                yield item

        ch = grpc.insecure_channel(target)
        responses = seg_grpc.RoadSegmentationStub(ch).SegmentStream(gen(), timeout=30)
        requests.put(segment_request(image(0), id="a"))
        assert next(responses).id == "a"
        proc.send_signal(signal.SIGTERM)
        refused = False
        for _ in range(50):  # new calls are refused once shutdown has started
            try:
                with SegmentClient(target, timeout=1) as c:
                    c.segment(image(0))
            except grpc.RpcError as e:
                if e.code() == grpc.StatusCode.UNAVAILABLE:
                    refused = True
                    break
            time.sleep(0.1)
        assert refused
        for rid in ("b", "c"):  # the stream in flight still gets answers
            requests.put(segment_request(image(1), id=rid))
            assert next(responses).id == rid
        requests.put(None)
        assert list(responses) == []
        ch.close()
        assert proc.wait(timeout=20) == 0
        assert "stopping" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_serving_process_never_imports_torch(model_path):
    code = f"""
import json, sys
import numpy as np
from roadtrace.cli import build_parser
args = build_parser(only="serve").parse_args(["serve", "segment", "--model", {str(model_path)!r}, "--port", "0"])
from roadtrace.service import cli, server, client, codec, kserve, segment
running = server.serve_segment(cli.config_from_args(args))
with client.SegmentClient(running.target) as c:
    assert c.segment(np.zeros((8, 8, 3), "uint8")).mask.shape == (8, 8)
running.stop(0)
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "torchvision") or m.startswith("roadtrace.labeler"))))
"""
    proc = python(code)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == []


def test_cli_rejects_bad_settings_by_name(tmp_path, model_path, capsys):
    from roadtrace.cli import main

    assert main(["serve", "segment", "--model", str(tmp_path / "missing.onnx"), "--port", "0"]) == 2
    assert "model: no such file" in capsys.readouterr().err
    assert main(["serve", "segment", "--model", str(model_path), "--port", "0", "--tls-cert", "c.pem"]) == 2
    assert "tls_key" in capsys.readouterr().err
    assert main(["serve", "segment", "--model", str(model_path), "--port", "70000"]) == 2
    assert "port" in capsys.readouterr().err
    assert main(["serve", "segment", "--model", str(model_path), "--port", "0", "--providers", "NoSuchProvider"]) == 2
    assert "providers: NoSuchProvider" in capsys.readouterr().err


def test_port_in_use_is_an_error(seg_server, segmenter):
    from roadtrace.service.config import ConfigError

    with pytest.raises(ConfigError, match="port"):
        serve_segment(ServiceConfig(port=seg_server.port), model=segmenter)
    with SegmentClient(seg_server.target) as c:
        assert c.segment(image(0)).mask.shape == (H, 96)  # the first server is unaffected
