"""Build hook: generate the protobuf/gRPC code from proto/ into the wheel (see proto/build.py).

An ordinary build writes the generated modules into the build tree, so the wheel carries them
and nothing is generated at run time; an editable install (``pip install -e``) writes them into
the source tree's ``roadtrace/v1/`` and ``roadtrace/kserve/``, which git ignores.
"""
import importlib.util
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _proto_build():
    spec = importlib.util.spec_from_file_location("_roadtrace_proto_build", ROOT / "proto" / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BuildPyWithProtos(build_py):
    def run(self):
        super().run()
        out = ROOT if self.editable_mode else Path(self.build_lib)
        for path in _proto_build().generate(out):
            self.announce(f"generated {path}", level=2)


setup(cmdclass={"build_py": BuildPyWithProtos})
