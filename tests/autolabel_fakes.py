"""Pipeline factories the autolabel worker process can import (spawn pickles them by name).

``load()`` runs once in the worker when it starts (where the real factory loads the camera
backbone); ``build(cfg, state)`` makes the per-call pipeline.  Each ``load`` appends a line
to ``log_path`` so a test can count them across processes.
"""
from __future__ import annotations

import os
import time
from types import SimpleNamespace

import numpy as np


class _Pipeline:
    def __init__(self, cfg, hog: str):
        self.cfg, self.hog, self.k = cfg, hog, 0

    def label(self, frame):
        if frame.name.startswith("hog"):
            if self.hog == "gil":  # a C loop that never releases the GIL (as pydensecrf does)
                sum(range(10**10))
            else:
                time.sleep(60)
        self.k += 1
        return SimpleNamespace(mask=frame.image[:, :, 0] > 127,
                               soft=np.full((frame.height, frame.width), min(1.0, 0.1 * self.k), np.float32))


class CountingFactory:
    def __init__(self, log_path: str, hog: str = "gil", load_s: float = 0.0):
        self.log_path, self.hog, self.load_s = str(log_path), hog, load_s

    def load(self):
        time.sleep(self.load_s)
        with open(self.log_path, "a") as f:
            f.write(f"{os.getpid()} {time.time()}\n")
        return {"backbone": "loaded"}

    def build(self, cfg, state):
        assert state == {"backbone": "loaded"}
        return _Pipeline(cfg, self.hog)
