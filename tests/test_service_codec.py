"""Decoding and validation of wire inputs; mask / soft-map encodings; the service config."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from test_service_support import image, jpeg, png

from roadtrace.service import codec
from roadtrace.service.client import seg_pb
from roadtrace.service.config import ConfigError, ServiceConfig, read_token


def _raw(h, w, fmt, data):
    return seg_pb.Image(raw=seg_pb.RawImage(height=h, width=w, format=fmt, data=data))


def test_decodes_png_jpeg_and_raw_formats_to_rgb():
    img = image(5, 20, 30)
    assert np.array_equal(codec.decode_image(seg_pb.Image(encoded=png(img))), img)
    assert np.abs(codec.decode_image(seg_pb.Image(encoded=jpeg(img))).astype(int) - img).mean() < 4
    assert np.array_equal(codec.decode_image(_raw(20, 30, codec.PIXEL_FORMAT_RGB8, img.tobytes())), img)
    bgr = np.ascontiguousarray(img[:, :, ::-1])
    assert np.array_equal(codec.decode_image(_raw(20, 30, codec.PIXEL_FORMAT_BGR8, bgr.tobytes())), img)
    gray = codec.decode_image(_raw(20, 30, codec.PIXEL_FORMAT_GRAY8, img[:, :, 0].tobytes()))
    assert gray.shape == (20, 30, 3) and np.array_equal(gray[:, :, 2], img[:, :, 0])


def test_header_sizes_without_decoding():
    img = image(1, 37, 53)
    assert codec.encoded_size(png(img)) == (53, 37)
    assert codec.encoded_size(jpeg(img)) == (53, 37)
    assert codec.encoded_size(b"\xff\xd8\xff") is None


@pytest.mark.parametrize("msg, field, large", [
    (seg_pb.Image(), "image: missing", False),
    (seg_pb.Image(encoded=b""), "image.encoded: empty", False),
    (seg_pb.Image(encoded=b"\xff\xd8" + b"\x00" * 50), "image.encoded", False),
    (_raw(4, 4, codec.PIXEL_FORMAT_RGB8, b"\0" * 47), "image.raw.data", False),
    (_raw(4, 4, 0, b"\0" * 48), "image.raw.format", False),
    (_raw(4, 0, codec.PIXEL_FORMAT_RGB8, b""), "image.raw.width", False),
    (_raw(100, 100, codec.PIXEL_FORMAT_GRAY8, b"\0" * 10000), "image.raw", True),
])
def test_bad_images_name_the_field(msg, field, large):
    with pytest.raises(codec.InputError) as ei:
        codec.decode_image(msg, "image", max_pixels=5000)
    assert str(ei.value).startswith(field) and isinstance(ei.value, codec.TooLarge) is large


def test_points_and_rings():
    pts = np.arange(12, dtype="<f4").reshape(4, 3)
    assert np.array_equal(codec.decode_points(pts.tobytes(), "scan.points", 10), pts.astype(np.float64))
    bad = pts.copy()
    bad[2, 1] = np.nan
    with pytest.raises(codec.InputError, match=r"^scan\.points: contains NaN .*first at 2"):
        codec.decode_points(bad.tobytes(), "scan.points", 10)
    with pytest.raises(codec.InputError, match=r"^scan\.points: 13 bytes"):
        codec.decode_points(b"\0" * 13, "scan.points", 10)
    with pytest.raises(codec.TooLarge, match="max_scan_points"):
        codec.decode_points(pts.tobytes(), "scan.points", 3)
    ring16 = np.array([0, 1, 1, 2], "<u2").tobytes()
    assert codec.decode_ring(ring16, codec.RING_TYPE_UINT16, 4, 3, "scan.ring").tolist() == [0, 1, 1, 2]
    with pytest.raises(codec.InputError, match=r"^scan\.ring: 4 ring indices but 5 points"):
        codec.decode_ring(ring16, codec.RING_TYPE_UINT16, 5, 3, "scan.ring")
    with pytest.raises(codec.InputError, match=r"^scan\.ring: indices must lie in \[0, n_rings = 2\)"):
        codec.decode_ring(np.array([0, 2], "<i4").tobytes(), codec.RING_TYPE_INT32, 2, 2, "scan.ring")


@settings(max_examples=25, deadline=None)
@given(h=st.integers(1, 40), w=st.integers(1, 40), raw=st.booleans(), seed=st.integers(0, 2**16))
def test_mask_and_soft_round_trip(h, w, raw, seed):
    rng = np.random.default_rng(seed)
    mask = rng.random((h, w)) > 0.5
    soft = rng.random((h, w)).astype(np.float32)
    enc = codec.MASK_ENCODING_RAW if raw else codec.MASK_ENCODING_PNG
    m, s = seg_pb.Mask(), seg_pb.SoftMap()
    codec.fill_mask(m, mask, enc)
    codec.fill_soft(s, soft, enc)
    assert np.array_equal(codec.read_mask(m), mask)
    got = codec.read_soft(s)
    assert np.allclose(got, soft, atol=0 if raw else 0.5 / 255 + 1e-6)
    assert codec.read_mask(seg_pb.Mask(height=h, width=w, encoding=codec.MASK_ENCODING_PNG,
                                       data=codec.png_bytes_of_mask(m))).tolist() == mask.tolist()


# ---------------------------------------------------------------------------- config
def test_config_defaults_are_sane():
    c = ServiceConfig()
    assert c.host == "127.0.0.1" and c.port == 50051 and c.kserve and c.reflection and not c.tls
    assert c.token is None and "token" not in repr(ServiceConfig(token="abc"))


@pytest.mark.parametrize("kw, name", [
    ({"port": 70000}, "port"), ({"port": "1"}, "port"), ({"workers": 0}, "workers"),
    ({"max_message_bytes": 10}, "max_message_bytes"), ({"grace_s": -1.0}, "grace_s"),
    ({"grace_s": float("nan")}, "grace_s"), ({"tls_cert": "c.pem"}, "tls_key"), ({"tls_key": "k.pem"}, "tls_cert"),
    ({"token": "two words"}, "token"), ({"components": ("camera", "sky")}, "components"),
    ({"providers": ()}, "providers"), ({"host": " "}, "host"), ({"kserve": "yes"}, "kserve"),
    ({"max_image_pixels": True}, "max_image_pixels"), ({"threads": -1}, "threads"),
])
def test_bad_config_values_are_rejected_by_name(kw, name):
    with pytest.raises(ConfigError) as ei:
        ServiceConfig(**kw)
    assert str(ei.value).startswith(name + ":")


def test_replace_and_token_file(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="^colour: unknown"):
        ServiceConfig().replace(colour=1)
    assert ServiceConfig().replace(port=0).port == 0
    f = tmp_path / "token"
    f.write_text("abc123\n")
    assert read_token(str(f)) == "abc123"
    monkeypatch.setenv("ROADTRACE_TOKEN", "from-env")
    assert read_token(None) == "from-env"
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ConfigError, match="^token_file"):
        read_token(str(tmp_path / "empty"))
