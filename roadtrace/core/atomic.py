"""Atomic file writes: a reader never sees a half-written file, a crash leaves none behind."""
from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np


def write_bytes(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def encode_png(image: np.ndarray, rgb: bool = True) -> bytes:
    """PNG bytes of a uint8 (H, W) or (H, W, 3) array; 3-channel input is RGB by default."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"image: PNG needs uint8, got {img.dtype}")
    if img.ndim == 3 and rgb:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - cv2 fails only on impossible shapes
        raise ValueError(f"image: cannot encode shape {img.shape} as PNG")
    return buf.tobytes()


def write_png(path: str | Path, image: np.ndarray, rgb: bool = True) -> None:
    write_bytes(path, encode_png(image, rgb=rgb))


def write_npz(path: str | Path, **arrays: np.ndarray) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes(path, buf.getvalue())


def read_png(path: str | Path, rgb: bool = True, what: str = "image") -> np.ndarray:
    """Read a PNG/JPEG as uint8; 3-channel images come back RGB. Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what}: missing file {path}")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{what}: {path} is not a readable image")
    if img.dtype != np.uint8:
        raise ValueError(f"{what}: {path} must be 8-bit, got {img.dtype}")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if rgb:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def read_mask(path: str | Path, what: str = "mask") -> np.ndarray:
    """Read a 0/255 (or 0/1) mask PNG as bool (H, W)."""
    m = read_png(path, rgb=False, what=what)
    if m.ndim == 3:
        m = m[:, :, 0]
    return m > (127 if m.max() > 1 else 0)
