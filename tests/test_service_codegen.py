"""Generated code: from proto/ by grpcio-tools, regenerated when a .proto changes."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

from service import codegen

from test_service_support import REPO, python


def test_generated_code_is_current_and_not_tracked():
    codegen.ensure()
    assert codegen.is_current()
    assert (codegen.GEN_DIR / "roadtrace" / "v1" / "segmentation_pb2_grpc.py").is_file()
    if shutil.which("git") and (REPO / ".git").exists():  # read-only queries
        tracked = subprocess.run(["git", "ls-files", "service/_gen"], cwd=REPO, capture_output=True, text=True)
        assert tracked.returncode == 0 and tracked.stdout.strip() == ""
        ignored = subprocess.run(["git", "check-ignore", "-q", "service/_gen/roadtrace/v1/segmentation_pb2.py"],
                                 cwd=REPO)
        assert ignored.returncode == 0


def test_regenerated_when_a_proto_is_newer_or_changed(tmp_path):
    protos, gen = tmp_path / "proto", tmp_path / "gen"
    shutil.copytree(codegen.PROTO_DIR, protos)
    assert not codegen.is_current(protos, gen)
    assert codegen.generate(proto_dir=protos, gen_dir=gen) is True
    assert codegen.is_current(protos, gen) and codegen.generate(proto_dir=protos, gen_dir=gen) is False
    seg = protos / "roadtrace" / "v1" / "segmentation.proto"
    later = (gen / "stamp.json").stat().st_mtime + 5
    os.utime(seg, (later, later))  # newer than the generated code
    assert not codegen.is_current(protos, gen)
    assert codegen.generate(proto_dir=protos, gen_dir=gen) is True
    seg.write_text(seg.read_text().replace("string id = 4;                // echoed", "string id = 4;  // echoed\n  uint32 extra_field = 99;  //"))
    assert not codegen.is_current(protos, gen)
    codegen.generate(proto_dir=protos, gen_dir=gen)
    assert "extra_field" in (gen / "roadtrace" / "v1" / "segmentation_pb2.pyi").read_text()
    # the rewritten cross-file import points into the generated package, not the roadtrace CLI
    text = (gen / "roadtrace" / "v1" / "autolabel_pb2.py").read_text()
    assert "from service._gen.roadtrace.v1 import segmentation_pb2" in text
    assert "\nfrom roadtrace.v1 import" not in text


def test_broken_proto_reports_protoc_error(tmp_path):
    protos = tmp_path / "proto"
    shutil.copytree(codegen.PROTO_DIR, protos)
    (protos / "roadtrace" / "v1" / "autolabel.proto").write_text('syntax = "proto3";\nmessage {')
    try:
        codegen.generate(proto_dir=protos, gen_dir=tmp_path / "gen")
    except codegen.CodegenError as e:
        assert "autolabel.proto" in str(e)
    else:
        raise AssertionError("a broken proto must not generate")


def test_server_and_tritonclient_coexist_in_one_process():
    proc = python(
        "import tritonclient.grpc, service.kserve, service.server\n"
        "from service import codegen\n"
        "m = codegen.kserve_messages().ModelInferRequest(model_name='x')\n"
        "from tritonclient.grpc import service_pb2\n"
        "print(service_pb2.ModelInferRequest.FromString(m.SerializeToString()).model_name)\n"
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "x"


def test_codegen_module_entry_point():
    proc = subprocess.run([sys.executable, "-m", "service.codegen"], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0 and "service/_gen" in proc.stdout
    assert codegen.is_current()
