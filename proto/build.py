"""Generate the Python code of ``proto/`` (used at build time by ``setup.py``, and by a test).

Standalone on purpose: it runs inside pip's isolated build environment, before the package
exists, so it imports nothing from roadtrace.  Everything it writes goes under ``out_root``:

* ``roadtrace/v1/{segmentation,autolabel}_pb2.py``, ``*_pb2_grpc.py`` and ``*.pyi``: protoc's
  output as protoc writes it (the proto package ``roadtrace.v1`` lives at ``roadtrace/v1/``,
  so its cross-file imports resolve without rewriting), plus the ``.proto`` sources.
* ``roadtrace/kserve/kserve.binpb``: a FileDescriptorSet of the KServe v2 protos (proto package
  ``inference``) with their ``.proto`` sources.  The service builds its KServe messages from it
  in a private descriptor pool, because tritonclient registers the same ``inference.*`` names
  in protobuf's default pool and generated ``_pb2`` modules would clash with it in one process.

Run it by hand with ``python proto/build.py OUT_ROOT`` (``make proto`` regenerates in the tree).
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PROTO_DIR = Path(__file__).resolve().parent
ROADTRACE_PROTOS = ("roadtrace/v1/segmentation.proto", "roadtrace/v1/autolabel.proto")
KSERVE_PROTOS = ("kserve/model_config.proto", "kserve/grpc_service.proto")
KSERVE_DESCRIPTORS = "roadtrace/kserve/kserve.binpb"
#: Every file :func:`generate` writes, relative to ``out_root`` (the test compares these).
GENERATED = (
    "roadtrace/v1/segmentation_pb2.py", "roadtrace/v1/segmentation_pb2.pyi",
    "roadtrace/v1/segmentation_pb2_grpc.py",
    "roadtrace/v1/autolabel_pb2.py", "roadtrace/v1/autolabel_pb2.pyi",
    "roadtrace/v1/autolabel_pb2_grpc.py",
    KSERVE_DESCRIPTORS,
)


class ProtoBuildError(RuntimeError):
    """protoc failed; the message carries its output."""


def _protoc(proto_dir: Path, args: list[str]) -> None:
    try:
        import grpc_tools
    except ImportError:
        raise ProtoBuildError("grpcio-tools is needed to build roadtrace from source "
                              "(pyproject.toml's build-system requires it)") from None
    include = Path(grpc_tools.__file__).parent / "_proto"
    cmd = [sys.executable, "-m", "grpc_tools.protoc", f"-I{proto_dir}", f"-I{include}", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise ProtoBuildError(f"protoc failed ({proc.returncode}): {(proc.stderr or proc.stdout).strip()}")


def generate(out_root: str | Path, proto_dir: str | Path = PROTO_DIR) -> list[Path]:
    """Write the generated code under ``out_root``; returns the files written.

    protoc writes into a temporary folder first, so a failure leaves ``out_root`` untouched.
    """
    out_root, proto_dir = Path(out_root), Path(proto_dir)
    with tempfile.TemporaryDirectory(prefix="roadtrace-proto-") as tmp:
        tmp = Path(tmp)
        _protoc(proto_dir, [f"--python_out={tmp}", f"--grpc_python_out={tmp}", f"--pyi_out={tmp}",
                            *[str(proto_dir / p) for p in ROADTRACE_PROTOS]])
        (tmp / KSERVE_DESCRIPTORS).parent.mkdir(parents=True, exist_ok=True)
        _protoc(proto_dir, [f"--descriptor_set_out={tmp / KSERVE_DESCRIPTORS}", "--include_imports",
                            *[str(proto_dir / p) for p in KSERVE_PROTOS]])
        written = []
        for rel in GENERATED:
            dst = out_root / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(tmp / rel, dst)
            written.append(dst)
    for rel, pkg in [(p, "roadtrace/v1") for p in ROADTRACE_PROTOS] + [(p, "roadtrace/kserve") for p in KSERVE_PROTOS]:
        dst = out_root / pkg / Path(rel).name
        shutil.copyfile(proto_dir / rel, dst)
        written.append(dst)
    return written


if __name__ == "__main__":  # pragma: no cover
    if len(sys.argv) != 2:
        sys.exit("usage: python proto/build.py OUT_ROOT")
    for path in generate(sys.argv[1]):
        print(path)
