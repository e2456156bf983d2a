"""What more than one stage shares, importing nothing heavy (numpy, OpenCV for images, stdlib).

errors (one base with ``.field``), components (the cues and their one parser), metrics (one
confusion/IoU/PRE/REC/F1), contract (the ONNX contract), device (auto|cpu|cuda[:N]),
registry (named builders), settings (override checks), atomic (writes, the one mask reader).
pyproject's [tool.importlinter] contracts keep it from importing anything else.
"""
