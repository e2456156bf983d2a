"""Generated code: built from proto/ at build time, shipped in the package, never at run time."""
from __future__ import annotations

import runpy
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest

import roadtrace
from roadtrace.service import protos

from test_service_support import REPO, python

PKG_ROOT = Path(roadtrace.__file__).resolve().parent.parent  # where roadtrace/ is installed


# proto/build.py is a standalone script (setup.py runs it at build time); load it once.
BUILD = SimpleNamespace(**runpy.run_path(str(REPO / "proto" / "build.py")))


def test_installed_generated_code_matches_the_protos(tmp_path):
    build = BUILD
    build.generate(tmp_path)
    for rel in build.GENERATED:
        fresh, installed = tmp_path / rel, PKG_ROOT / rel
        assert installed.is_file(), f"{rel} is not installed"
        assert installed.read_bytes() == fresh.read_bytes(), f"{rel} is stale: reinstall (make proto)"


def test_generated_code_imports_as_protoc_writes_it():
    text = (PKG_ROOT / "roadtrace" / "v1" / "autolabel_pb2.py").read_text()
    assert "from roadtrace.v1 import segmentation_pb2" in text
    seg = protos.load("segmentation_pb2")
    assert seg.DESCRIPTOR.package == "roadtrace.v1"
    assert seg.__name__ == "roadtrace.v1.segmentation_pb2"


def test_generated_code_is_not_tracked():
    if not (shutil.which("git") and (REPO / ".git").exists()):
        pytest.skip("not a git checkout")
    tracked = subprocess.run(["git", "ls-files", "roadtrace/v1", "roadtrace/kserve"], cwd=REPO,
                             capture_output=True, text=True)
    assert tracked.returncode == 0
    assert sorted(tracked.stdout.split()) == ["roadtrace/kserve/__init__.py", "roadtrace/v1/__init__.py"]


def test_a_changed_proto_changes_the_generated_code(tmp_path):
    build = BUILD
    protos_dir = tmp_path / "proto"
    shutil.copytree(REPO / "proto", protos_dir)
    seg = protos_dir / "roadtrace" / "v1" / "segmentation.proto"
    text = seg.read_text()
    assert "string id = 4;" in text
    seg.write_text(text.replace("string id = 4;", "uint32 extra_field = 99;\n  string id = 4;", 1))
    build.generate(tmp_path / "out", proto_dir=protos_dir)
    assert "extra_field" in (tmp_path / "out" / "roadtrace" / "v1" / "segmentation_pb2.pyi").read_text()
    assert "extra_field" not in (PKG_ROOT / "roadtrace" / "v1" / "segmentation_pb2.pyi").read_text()


def test_broken_proto_reports_protoc_error_and_writes_nothing(tmp_path):
    build = BUILD
    protos_dir = tmp_path / "proto"
    shutil.copytree(REPO / "proto", protos_dir)
    (protos_dir / "roadtrace" / "v1" / "autolabel.proto").write_text('syntax = "proto3";\nmessage {')
    with pytest.raises(build.ProtoBuildError, match="autolabel.proto"):
        build.generate(tmp_path / "out", proto_dir=protos_dir)
    assert not (tmp_path / "out").exists()


def test_server_and_tritonclient_coexist_in_one_process():
    proc = python(
        "import tritonclient.grpc, roadtrace.service.kserve, roadtrace.service.server\n"
        "from roadtrace.service import protos\n"
        "m = protos.kserve_messages().ModelInferRequest(model_name='x')\n"
        "from tritonclient.grpc import service_pb2\n"
        "print(service_pb2.ModelInferRequest.FromString(m.SerializeToString()).model_name)\n"
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "x"


def test_current_tritonclient_and_protobuf_below_7():
    from importlib.metadata import version

    major = lambda v: tuple(int(p) for p in v.split(".")[:2])  # noqa: E731
    assert major(version("tritonclient")) >= (2, 75), version("tritonclient")
    assert major(version("protobuf")) < (7, 0), version("protobuf")  # what tritonclient accepts
