"""roadtrace.v1: the gRPC messages and stubs, generated from proto/roadtrace/v1 at build time.

The ``*_pb2*.py`` modules beside this file come from ``proto/build.py`` (run by the wheel build
or ``pip install -e``); they are never written by hand or at run time.
"""
