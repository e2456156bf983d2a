"""The KServe v2 protos' descriptor set (``kserve.binpb``), generated at build time."""
