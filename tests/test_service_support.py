"""Shared helpers for the service tests: a contract ONNX model built without torch, servers.

Other ``test_service_*`` modules import from here (pytest puts tests/ on sys.path).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from roadtrace.export.contract import reference_model

REPO = Path(__file__).resolve().parent.parent
H, W = 64, 96
WEIGHTS = (0.6, 0.3, 0.1)  # R, G, B: a colour-order mistake changes the masks


def make_contract_model(path: Path, h: int = H, w: int = W, threshold: float = 0.5,
                        batch: str | int = "N", props: dict | None = None) -> Path:
    """The reference contract model (roadtrace.export.contract) with the tests' metadata."""
    meta = {"roadtrace.trained_on": json.dumps(["synthetic/a", "synthetic/b"]),
            "roadtrace.version": "test-1"}
    meta.update(props or {})
    return reference_model(path, h, w, threshold, batch, meta, arch="weighted-sum-test",
                           weights=WEIGHTS)


def direct(model_path: Path, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What onnxruntime says for one RGB image at the model's size: (probability, mask bool)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    prob, mask = sess.run(["probability", "mask"], {"image": rgb[None]})
    return prob[0], mask[0] != 0


def image(seed: int, h: int = H, w: int = W) -> np.ndarray:
    """A random RGB image with large road-like and non-road blobs (both mask values occur)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(max(2, h // 8), max(2, w // 8), 3), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    noise = rng.integers(-8, 9, size=img.shape)
    return np.clip(img.astype(int) + noise, 0, 255).astype(np.uint8)


def png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb)
    assert ok
    return buf.tobytes()


def jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def env() -> dict:
    """Environment for child interpreters: the repo importable, few threads."""
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e.setdefault("OMP_NUM_THREADS", "1")
    return e


def python(code: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                          env=env(), timeout=timeout)


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def model_path(tmp_path_factory) -> Path:
    return make_contract_model(tmp_path_factory.mktemp("model") / "road.onnx")


@pytest.fixture(scope="session")
def segmenter(model_path):
    from roadtrace.service.model import Segmenter

    return Segmenter(model_path, threads=1)


@pytest.fixture(scope="module")
def seg_server(segmenter):
    """An in-process segment server (roadtrace.v1 + KServe) on an ephemeral localhost port."""
    from roadtrace.service.config import ServiceConfig
    from roadtrace.service.server import serve_segment

    running = serve_segment(ServiceConfig(port=0, workers=8, max_message_bytes=4 * 2**20,
                                          max_image_pixels=1_000_000), model=segmenter)
    yield running
    running.stop(grace=0)


# ---------------------------------------------------------------------------- self-checks
def test_contract_model_is_read_with_its_metadata(model_path, segmenter):
    m = segmenter.meta
    assert (m.input_height, m.input_width, m.threshold, m.color_order) == (H, W, 0.5, "RGB")
    assert m.trained_on == ("synthetic/a", "synthetic/b") and m.version == "test-1"
    assert m.input_shape == (-1, H, W, 3) and m.output_shapes["mask"] == (-1, H, W)
    img = image(0)
    prob, mask = direct(model_path, img)
    expected = (img.astype(np.float32) * np.float32(WEIGHTS)).sum(axis=2) / 255.0
    np.testing.assert_allclose(prob, expected, atol=1e-5)
    assert 0.05 < mask.mean() < 0.95  # both classes present: comparisons below mean something
