"""The generated gRPC code, as the wheel ships it (built from ``proto/`` by ``proto/build.py``).

* ``roadtrace.v1``: ``segmentation_pb2``, ``autolabel_pb2`` and their ``_pb2_grpc`` stubs,
  imported as protoc wrote them.
* KServe v2 (proto package ``inference``): :func:`kserve_pool` builds a private descriptor pool
  from ``roadtrace/kserve/kserve.binpb`` and :func:`kserve_messages` its message classes.
  tritonclient registers the same ``inference.*`` names in protobuf's default pool, so
  generated ``_pb2`` modules there would make the server and tritonclient impossible to import
  in one process; a private pool keeps them apart.

Nothing is generated or written here at run time: a read-only install works.
"""
from __future__ import annotations

import importlib
from functools import lru_cache
from importlib import resources
from types import ModuleType, SimpleNamespace

KSERVE_PROTOS = ("kserve/model_config.proto", "kserve/grpc_service.proto")
KSERVE_DESCRIPTORS = "kserve.binpb"


class GeneratedCodeMissing(ImportError):
    """The install lacks the generated code (a checkout that was never built)."""


_HINT = ("the generated gRPC code is missing from this install: build or install roadtrace "
         "(pip install ., or pip install -e . in a checkout) rather than running the source tree")


def load(name: str) -> ModuleType:
    """A generated roadtrace.v1 module, e.g. ``load("segmentation_pb2_grpc")``."""
    try:
        return importlib.import_module(f"roadtrace.v1.{name}")
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("roadtrace.v1"):
            raise GeneratedCodeMissing(f"roadtrace.v1.{name}: {_HINT}") from None
        raise


@lru_cache(maxsize=1)
def kserve_pool():
    """A private descriptor pool holding the KServe v2 protos (package ``inference``)."""
    from google.protobuf import descriptor_pb2, descriptor_pool

    try:
        data = resources.files("roadtrace.kserve").joinpath(KSERVE_DESCRIPTORS).read_bytes()
    except FileNotFoundError:
        raise GeneratedCodeMissing(f"roadtrace/kserve/{KSERVE_DESCRIPTORS}: {_HINT}") from None
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for fdp in fds.file:  # --include_imports writes dependencies first
        pool.AddSerializedFile(fdp.SerializeToString())
    return pool


@lru_cache(maxsize=1)
def kserve_messages() -> SimpleNamespace:
    """Message classes of the KServe protos by short name (``ModelInferRequest``, ...)."""
    from google.protobuf import message_factory

    pool = kserve_pool()
    classes = {}
    for fname in KSERVE_PROTOS:
        fd = pool.FindFileByName(fname)
        for name, desc in fd.message_types_by_name.items():
            classes[name] = message_factory.GetMessageClass(desc)
    return SimpleNamespace(**classes)


def kserve_service_descriptor():
    return kserve_pool().FindServiceByName("inference.GRPCInferenceService")
