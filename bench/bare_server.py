"""The least a gRPC segment server can do: the benchmark's floor for roadtrace's own server.

    python -m bench.bare_server MODEL [--threads 1] [--workers 9]   # prints "listening on HOST:PORT"

It answers ``roadtrace.v1.RoadSegmentation/Segment`` with nothing but grpcio, protobuf and
onnxruntime: the request parsed by protobuf, its raw RGB8 pixels handed to ``session.run`` as a
view, the raw mask bytes put in the answer. No checks, limits, statistics, interceptors, shared
memory, PNG or error handling. What a client sees on top of ``session.run`` against this server
is the transport's own cost on this machine (the gRPC round trip, the copies of the messages
and the thread hand-offs of a Python server); roadtrace's server is measured against it in the
same run (``bench.bench_service``), so its own overhead is what lies above this floor.
"""
from __future__ import annotations

import argparse
import sys
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np


def serve(model: str, threads: int, workers: int, host: str = "127.0.0.1") -> None:
    import onnxruntime as ort

    from roadtrace.service import protos

    pb = protos.load("segmentation_pb2")
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])

    def segment(req, context):
        raw = req.image.raw
        img = np.frombuffer(raw.data, np.uint8).reshape(1, raw.height, raw.width, 3)
        mask = sess.run(["mask"], {"image": img})[0]
        resp = pb.SegmentResponse(id=req.id)
        resp.mask.height, resp.mask.width, resp.mask.encoding = raw.height, raw.width, pb.MASK_ENCODING_RAW
        resp.mask.data = mask.tobytes()
        return resp

    big = 256 << 20
    server = grpc.server(ThreadPoolExecutor(max_workers=workers),
                         options=[("grpc.max_send_message_length", big), ("grpc.max_receive_message_length", big)])
    handler = grpc.unary_unary_rpc_method_handler(segment, request_deserializer=pb.SegmentRequest.FromString,
                                                  response_serializer=pb.SegmentResponse.SerializeToString)
    server.add_generic_rpc_handlers([grpc.method_handlers_generic_handler(
        pb.DESCRIPTOR.services_by_name["RoadSegmentation"].full_name, {"Segment": handler})])
    port = server.add_insecure_port(f"{host}:0")
    server.start()
    print(f"listening on {host}:{port}", flush=True)
    server.wait_for_termination()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bare_server", description=__doc__.split("\n\n")[0])
    p.add_argument("model")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workers", type=int, default=9)
    a = p.parse_args(argv)
    serve(a.model, a.threads, a.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
