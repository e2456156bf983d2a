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


def decode_image(data: bytes, rgb: bool = True, what: str = "image") -> np.ndarray:
    """PNG/JPEG bytes -> uint8 array; 3-channel images come back RGB (alpha dropped)."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{what}: not a readable image")
    if img.dtype != np.uint8:
        raise ValueError(f"{what}: must be 8-bit, got {img.dtype}")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if rgb:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def read_png(path: str | Path, rgb: bool = True, what: str = "image") -> np.ndarray:
    """Read a PNG/JPEG as uint8; 3-channel images come back RGB. Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what}: missing file {path}")
    return decode_image(np.fromfile(str(path), dtype=np.uint8).tobytes(), rgb=rgb, what=f"{what}: {path}")


def decode_mask(data: bytes, what: str = "mask") -> np.ndarray:
    """The one mask reader: PNG bytes of a 0/255 (or 0/1) mask -> bool (H, W).

    Road is > 127, or > 0 in a mask whose maximum is 1.  A 3-channel PNG is accepted only
    when its channels are equal (a grey mask saved as RGB); a colour image is an error.
    """
    m = decode_image(data, rgb=False, what=what)
    if m.ndim == 3:
        if not all(np.array_equal(m[..., 0], m[..., c]) for c in range(1, m.shape[2])):
            raise ValueError(f"{what}: a colour image, not a mask")
        m = m[:, :, 0]
    return m > (127 if m.max() > 1 else 0)


def read_mask(path: str | Path, what: str = "mask") -> np.ndarray:
    """Read a mask PNG file as bool (H, W) (``decode_mask``). Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what}: missing file {path}")
    return decode_mask(np.fromfile(str(path), dtype=np.uint8).tobytes(), what=f"{what}: {path}")
