"""capture.png: finalize's PNG writer. Files that libpng (OpenCV) decodes bit-exactly, with
the header finalize's completeness check expects, with ISA-L and with the zlib fallback."""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

import capture.png as png
from capture.integrity import png_problem


def _images(seed: int = 0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    rgb[:5] = [0, 128, 255]                           # runs, and the wrap of the SUB/UP differences
    depth = rng.integers(0, 65536, (41, 29), dtype=np.uint16)
    depth[:, :4] = 65535
    depth[-3:] = 0
    return rgb, depth


@pytest.mark.parametrize("filter_name", sorted(png.FILTERS))
def test_decodes_bit_exactly_with_every_filter(filter_name):
    rgb, depth = _images()
    for image in (rgb, depth):
        data = png.encode_png(image, filter=filter_name)
        back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert back.dtype == image.dtype and back.shape == image.shape
        np.testing.assert_array_equal(back, image)   # OpenCV's BGR in, BGR out: channels in order
        assert png_problem(data) is None


def test_header_and_filter_bytes_are_what_the_spec_says():
    rgb, depth = _images(1)
    for image, bits, ctype, bpp, f in ((rgb, 8, 2, 3, "SUB"), (depth, 16, 0, 2, "UP")):
        data = png.encode_png(image, filter=f)
        w, h, b, c, comp, filt, lace = struct.unpack(">IIBBBBB", data[16:29])
        assert (w, h, b, c, comp, filt, lace) == (image.shape[1], image.shape[0], bits, ctype, 0, 0, 0)
        n = int.from_bytes(data[33:37], "big")
        assert data[37:41] == b"IDAT"
        raw = np.frombuffer(zlib.decompress(data[41:41 + n]), np.uint8).reshape(image.shape[0], -1)
        assert np.all(raw[:, 0] == png.FILTERS[f])
        # undo the filter by hand (PNG spec §9.2) and compare with the image in PNG byte order
        body = raw[:, 1:].astype(np.int64)
        if f == "SUB":
            for i in range(bpp, body.shape[1]):
                body[:, i] = (body[:, i] + body[:, i - bpp]) % 256
        else:
            body = np.cumsum(body, axis=0) % 256
        want = image[..., ::-1].reshape(image.shape[0], -1) if image.ndim == 3 else \
            image.astype(">u2").view(np.uint8).reshape(image.shape[0], -1)
        np.testing.assert_array_equal(body, want)


def test_zlib_fallback_gives_the_same_pixels(monkeypatch):
    rgb, depth = _images(2)
    monkeypatch.setattr(png, "_isal", None)
    assert png.deflate_name() == "zlib"
    for image in (rgb, depth):
        data = png.encode_png(image, filter="SUB", level=6)
        np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), image)


def test_isal_is_used_when_installed():
    pytest.importorskip("isal")
    assert png.deflate_name() == "isal"
    rgb, _ = _images(3)
    with pytest.raises(ValueError, match="0…3 with isal"):
        png.encode_png(rgb, level=4)


@pytest.mark.parametrize("image, says", [(np.zeros((4, 4), np.float32), "float32"),
                                         (np.zeros((4, 4, 4), np.uint8), r"\(4, 4, 4\)"),
                                         (np.zeros((0, 4), np.uint16), "empty")])
def test_bad_input_is_one_line(image, says):
    with pytest.raises(ValueError, match=says) as e:
        png.encode_png(image)
    assert "\n" not in str(e.value)


def test_unknown_filter_is_refused():
    with pytest.raises(ValueError, match="PAETH"):
        png.encode_png(np.zeros((2, 2), np.uint16), filter="PAETH")
