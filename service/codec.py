"""Decode and validate what arrives over the wire; encode masks and soft maps to send back.

Every rejection is an :class:`InputError` whose message starts with the field it is about
(``image.raw.data: ...``); :class:`TooLarge` marks inputs beyond the configured limits.
The servicers turn them into INVALID_ARGUMENT / RESOURCE_EXHAUSTED.  Works on the generated
message objects by field name only, so it imports no generated code.
"""
from __future__ import annotations

import os
import struct

# OpenCV's own cap on what its decoders allocate, read at the first decode: a second line
# behind the header check (a file whose header lies).  An operator's setting is kept.
DECODER_MAX_PIXELS = int(os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(2**26)))

import cv2  # noqa: E402
import numpy as np

from roadtrace.core import atomic
from roadtrace.core.errors import InputError  # noqa: F401  (defined once, in core)

# Enum values of roadtrace.v1 (segmentation.proto).
PIXEL_FORMAT_RGB8, PIXEL_FORMAT_BGR8, PIXEL_FORMAT_GRAY8 = 1, 2, 3
MASK_ENCODING_PNG, MASK_ENCODING_RAW = 0, 1
RING_TYPE_INT32, RING_TYPE_UINT16 = 0, 1
_CHANNELS = {PIXEL_FORMAT_RGB8: 3, PIXEL_FORMAT_BGR8: 3, PIXEL_FORMAT_GRAY8: 1}
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", 0)  # OpenCV >= 4.10 decodes straight to RGB
# Binary masks: no row filter + run-length deflate is ~4x faster than the defaults and smaller.
_MASK_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
    _MASK_PNG += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
                  cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


class TooLarge(InputError):
    """Well-formed input beyond a configured limit."""

    status = "RESOURCE_EXHAUSTED"


# --------------------------------------------------------------------------- images in
def encoded_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header without decoding; None if not found.

    JPEG: walks the markers as libjpeg does, skipping stray bytes between segments (a
    decoder accepts them, so the header check must too) up to the first frame header.
    """
    if data[:8] == _PNG_MAGIC and len(data) >= 24 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:2] == b"\xff\xd8":
        i, n = 2, len(data)
        while i + 4 <= n:
            if data[i] != 0xFF:  # garbage before a marker: libjpeg skips to the next 0xFF
                j = data.find(b"\xff", i)
                if j < 0:
                    return None
                i = j
                continue
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0x00, 0x01, 0xD8) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            if marker in _JPEG_SOF:
                if i + 9 > n:
                    return None
                h, w = struct.unpack(">HH", data[i + 5 : i + 9])
                return int(w), int(h)
            if marker in (0xDA, 0xD9):  # scan or end of image before any frame header
                return None
            (length,) = struct.unpack(">H", data[i + 2 : i + 4])
            if length < 2:
                return None
            i += 2 + length
    return None


def _check_pixels(field: str, w: int, h: int, max_pixels: int) -> None:
    if w * h > max_pixels:
        raise TooLarge(field, f"{w}x{h} = {w * h} pixels exceeds max_image_pixels = {max_pixels}")


def image_size(msg, field: str = "image", max_pixels: int = 4096 * 4096) -> tuple[int, int]:
    """(width, height) of an ``Image`` message from its header / fields, before any decoding."""
    kind = msg.WhichOneof("source") if msg is not None else None
    if kind is None:
        raise InputError(field, "missing (set encoded or raw)")
    if kind == "encoded":
        return _encoded_size(msg.encoded, f"{field}.encoded", max_pixels)
    raw, field = (msg.raw, f"{field}.raw") if kind == "raw" else (msg.shm, f"{field}.shm")
    h, w = int(raw.height), int(raw.width)
    if h == 0 or w == 0:
        raise InputError(f"{field}.height" if h == 0 else f"{field}.width", "must be > 0")
    _check_pixels(field, w, h, max_pixels)
    return w, h


def decode_image(msg, field: str = "image", max_pixels: int = 4096 * 4096, shm=None,
                 raw_data=None) -> np.ndarray:
    """An ``Image`` message -> (H, W, 3) uint8 RGB (a raw RGB8 image: a view of the message
    bytes, or of the shared memory for a ``shm`` image; ``shm``: the server's shm.Registry;
    ``raw_data``: the raw pixels when the parser kept them out of the message)."""
    kind = msg.WhichOneof("source") if msg is not None else None
    if kind is None:
        raise InputError(field, "missing (set encoded or raw)")
    if kind == "encoded":
        return _decode_encoded(msg.encoded, f"{field}.encoded", max_pixels)
    if kind == "shm":
        if shm is None:
            raise InputError(f"{field}.shm", "this service takes no shared-memory images")
        m, f = msg.shm, f"{field}.shm"
        if m.format not in _CHANNELS:
            raise InputError(f"{f}.format", "must be RGB8, BGR8 or GRAY8")
        need = int(m.height) * int(m.width) * _CHANNELS[m.format]
        size = int(m.ref.byte_size) or need
        if size != need:
            raise InputError(f"{f}.ref.byte_size", f"{size} bytes do not match height*width*channels = {need}")
        data = shm.view(m.ref.region, int(m.ref.offset), need, f"{f}.ref")
        return _pixels(data, int(m.height), int(m.width), m.format, f, max_pixels)
    return _decode_raw(msg.raw, f"{field}.raw", max_pixels, raw_data)


def _encoded_size(data: bytes, field: str, max_pixels: int) -> tuple[int, int]:
    if not data:
        raise InputError(field, "empty")
    if not (data[:8] == _PNG_MAGIC or data[:2] == b"\xff\xd8"):
        raise InputError(field, "not a JPEG or PNG image")
    size = encoded_size(data)
    if size is None:  # never decode what the header check could not size
        raise InputError(field, "not a valid JPEG or PNG: the image size cannot be read from its header")
    if 0 in size:
        raise InputError(field, f"image header gives size {size[0]}x{size[1]}")
    _check_pixels(field, *size, max_pixels)
    return size


def _decode_encoded(data: bytes, field: str, max_pixels: int) -> np.ndarray:
    _encoded_size(data, field, max_pixels)  # (image_size read the header before: cheap)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), _IMREAD_RGB or cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(field, f"cannot decode the image ({len(data)} bytes)")
    _check_pixels(field, img.shape[1], img.shape[0], max_pixels)
    return img if _IMREAD_RGB else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _decode_raw(raw, field: str, max_pixels: int, data=None) -> np.ndarray:
    if raw.format not in _CHANNELS:
        raise InputError(f"{field}.format", "must be RGB8, BGR8 or GRAY8")
    h, w, c = int(raw.height), int(raw.width), _CHANNELS[raw.format]
    if h == 0 or w == 0:
        raise InputError(f"{field}.height" if h == 0 else f"{field}.width", "must be > 0")
    _check_pixels(field, w, h, max_pixels)
    if data is None:
        data = raw.data  # read once: each read of a bytes field is a new bytes object
    if len(data) != h * w * c:
        raise InputError(
            f"{field}.data",
            f"{len(data)} bytes do not match height*width*channels = {h}*{w}*{c} = {h * w * c}",
        )
    return _pixels(data, h, w, raw.format, field, max_pixels)


def _pixels(data, h: int, w: int, fmt: int, field: str, max_pixels: int) -> np.ndarray:
    if h == 0 or w == 0:
        raise InputError(f"{field}.height" if h == 0 else f"{field}.width", "must be > 0")
    _check_pixels(field, w, h, max_pixels)
    c = _CHANNELS[fmt]
    arr = np.frombuffer(data, np.uint8).reshape(h, w, c)
    if fmt == PIXEL_FORMAT_BGR8:
        return np.ascontiguousarray(arr[:, :, ::-1])
    if fmt == PIXEL_FORMAT_GRAY8:
        return np.repeat(arr, 3, axis=2)
    return arr  # read-only view of the message bytes: no copy of an image that is only read


def answer_bytes(h: int, w: int, encoding: int, probability: bool, n: int = 1, mask: bool = True) -> int:
    """An upper bound on the bytes a mask (and probability) of n (h, w) images take on the wire.

    Raw: 1 byte per mask pixel, 4 per probability pixel.  PNG: stored (incompressible)
    deflate of 8-bit rows, h * (w + 1) plus block and chunk overhead.
    """
    px = h * w
    if encoding == MASK_ENCODING_RAW:
        per = px * ((1 if mask else 0) + (4 if probability else 0))
    else:
        png = h * (w + 1) + 5 * (h * (w + 1) // 16384 + 1) + 256
        per = png * ((1 if mask else 0) + (1 if probability else 0))
    return n * (per + 64)


def check_answer_size(field: str, h: int, w: int, encoding: int, probability: bool, limit: int,
                      n: int = 1, mask: bool = True) -> None:
    """TooLarge before any work when the answer could not be sent under ``limit`` bytes."""
    need = answer_bytes(h, w, encoding, probability, n, mask)
    if need > limit:
        what = "mask and probability" if probability else "mask"
        raise TooLarge(field, f"the {what} of a {w}x{h} image take up to {need} bytes, over "
                              f"max_message_bytes = {limit}: send a smaller image, ask for PNG "
                              f"or no probability")


def raw_image_fields(rgb: np.ndarray) -> dict:
    """Keyword arguments of a RawImage message holding an (H, W, 3) RGB or (H, W) image."""
    a = np.ascontiguousarray(rgb, dtype=np.uint8)
    if a.ndim == 2:
        return {"height": a.shape[0], "width": a.shape[1], "format": PIXEL_FORMAT_GRAY8, "data": a.tobytes()}
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"image: expected (H, W, 3) or (H, W), got {a.shape}")
    return {"height": a.shape[0], "width": a.shape[1], "format": PIXEL_FORMAT_RGB8, "data": a.tobytes()}


# --------------------------------------------------------------------------- arrays in
def decode_points(data: bytes, field: str, max_points: int) -> np.ndarray:
    """Packed float32 little-endian xyz -> (N, 3) float64; rejects NaN/inf."""
    if len(data) % 12:
        raise InputError(field, f"{len(data)} bytes is not a whole number of float32 xyz points (12 bytes each)")
    n = len(data) // 12
    if n > max_points:
        raise TooLarge(field, f"{n} points exceeds max_scan_points = {max_points}")
    pts = np.frombuffer(data, "<f4").reshape(n, 3)
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise InputError(field, f"contains NaN or infinite values ({int(bad.sum())} points, first at {int(np.argmax(bad))})")
    return pts.astype(np.float64)


def decode_ring(data: bytes, ring_type: int, n_points: int, n_rings: int, field: str) -> np.ndarray:
    """Packed ring indices (int32 or uint16 little-endian) -> (N,) int32, checked against the points."""
    if ring_type not in (RING_TYPE_INT32, RING_TYPE_UINT16):
        raise InputError(f"{field}_type", f"unknown ring type {ring_type}")
    size = 4 if ring_type == RING_TYPE_INT32 else 2
    if len(data) % size:
        raise InputError(field, f"{len(data)} bytes is not a whole number of {size}-byte ring indices")
    ring = np.frombuffer(data, "<i4" if size == 4 else "<u2").astype(np.int32)
    if len(ring) != n_points:
        raise InputError(field, f"{len(ring)} ring indices but {n_points} points: lengths must agree")
    if len(ring) and (ring.min() < 0 or ring.max() >= n_rings):
        raise InputError(field, f"indices must lie in [0, n_rings = {n_rings}), got [{ring.min()}, {ring.max()}]")
    return ring


def decode_floats(values, n: int | None, field: str) -> np.ndarray:
    """A repeated double field -> float64 array of length n (any length if n is None), finite."""
    a = np.asarray(list(values), dtype=np.float64)
    if n is not None and a.size != n:
        raise InputError(field, f"expected {n} values, got {a.size}")
    if not np.isfinite(a).all():
        raise InputError(field, "contains NaN or infinite values")
    return a


# --------------------------------------------------------------------------- maps out
def _png(img: np.ndarray, params=(cv2.IMWRITE_PNG_COMPRESSION, 1)) -> bytes:
    ok, buf = cv2.imencode(".png", img, list(params))
    if not ok:  # pragma: no cover - only impossible shapes fail
        raise ValueError(f"cannot encode an array of shape {img.shape} as PNG")
    return buf.tobytes()


def fill_mask(msg, mask: np.ndarray, encoding: int) -> None:
    """Write an (H, W) bool/0-1 mask into a Mask message."""
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        m = m.astype(bool)
    msg.height, msg.width = m.shape
    msg.encoding = encoding
    u8 = m.view(np.uint8)  # 0 / 1, no copy
    if encoding == MASK_ENCODING_RAW:
        msg.data = u8.tobytes()
    else:
        msg.data = _png(u8 * np.uint8(255), _MASK_PNG)


def fill_soft(msg, soft: np.ndarray, encoding: int) -> None:
    """Write an (H, W) map in [0, 1] into a SoftMap message (NaN sent as 0)."""
    s = np.asarray(soft, dtype="<f4")
    if not (s.min(initial=0.0) >= 0.0 and s.max(initial=0.0) <= 1.0):  # NaN fails both
        s = np.nan_to_num(s, nan=0.0).clip(0.0, 1.0)
    msg.height, msg.width = s.shape
    msg.encoding = encoding
    if encoding == MASK_ENCODING_RAW:
        msg.data = s.tobytes()
    else:
        msg.data = _png(soft_to_u8(s))


def soft_to_u8(soft: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(soft, 0.0, 1.0) * 255.0).astype(np.uint8)


def read_mask(msg) -> np.ndarray:
    """A Mask message -> (H, W) bool."""
    h, w = int(msg.height), int(msg.width)
    if msg.encoding == MASK_ENCODING_RAW:
        if len(msg.data) != h * w:
            raise InputError("mask.data", f"{len(msg.data)} bytes for a {h}x{w} mask")
        return np.frombuffer(msg.data, np.uint8).reshape(h, w) != 0
    try:
        m = atomic.decode_mask(bytes(msg.data), what="mask.data")
    except ValueError:
        m = None
    if m is None or m.shape != (h, w):
        raise InputError("mask.data", f"not a {h}x{w} PNG mask")
    return m


def read_soft(msg) -> np.ndarray:
    """A SoftMap message -> (H, W) float32 in [0, 1]."""
    h, w = int(msg.height), int(msg.width)
    if msg.encoding == MASK_ENCODING_RAW:
        if len(msg.data) != 4 * h * w:
            raise InputError("soft.data", f"{len(msg.data)} bytes for a {h}x{w} float32 map")
        return np.frombuffer(msg.data, "<f4").reshape(h, w).astype(np.float32)
    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.shape != (h, w):
        raise InputError("soft.data", f"not a {h}x{w} PNG map")
    return img.astype(np.float32) / 255.0


def png_bytes_of_mask(msg) -> bytes:
    """The mask as PNG file bytes (0 / 255), re-encoding a raw mask."""
    if msg.encoding == MASK_ENCODING_PNG:
        return bytes(msg.data)
    return _png(read_mask(msg).astype(np.uint8) * 255)


def png_bytes_of_soft(msg) -> bytes:
    """The soft map as 8-bit PNG file bytes (0..255)."""
    if msg.encoding == MASK_ENCODING_PNG:
        return bytes(msg.data)
    return _png(soft_to_u8(read_soft(msg)))
