"""A PNG writer for finalize's two image kinds: one fixed filter in NumPy, one fast deflate.

Why not ``cv2.imencode``: OpenCV's libpng links the stock zlib (1.2.11 in the wheel), whose
level-1 deflate is most of a camera-frame's PNG time once registration is fast. ISA-L's
deflate (the ``isal`` package) at its level 1 compresses finalize's images to the same size or
smaller in a quarter of the time (``bench/bench_finalize.py`` measures both side by side). The
filter is one per image kind, applied to every row with NumPy, instead of libpng's per-row
choice, which costs time and gains nothing measurable on this content.

Without ``isal`` the same writer uses Python's ``zlib`` at the same level (valid, slower);
:func:`deflate_name` says which one, and finalize records it, because the two give different
bytes for the same pixels.

Output: signature, IHDR, one IDAT, IEND; 8-bit RGB (colour type 2) from a BGR ``uint8``
(H, W, 3) image as OpenCV holds it, or 16-bit greyscale (colour type 0) from ``uint16``
(H, W). Any PNG decoder reads them back bit-exactly (tests/capture/test_png.py).
"""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

try:                                   # optional: the same pixels, four times slower without it
    from isal import isal_zlib as _isal
except ImportError:                    # pragma: no cover - depends on the environment
    _isal = None

__all__ = ["encode_png", "deflate_name", "FILTERS"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: PNG filter type bytes (PNG spec §9.2); AVG and PAETH are not implemented.
FILTERS = {"NONE": 0, "SUB": 1, "UP": 2}


def deflate_name() -> str:
    """The deflate implementation :func:`encode_png` uses here: "isal" or "zlib"."""
    return "isal" if _isal is not None else "zlib"


def _chunk(kind: bytes, data) -> list:
    crc = zlib.crc32(data, zlib.crc32(kind))
    return [struct.pack(">I", len(data)), kind, data, struct.pack(">I", crc)]


def _filtered(rows: np.ndarray, bpp: int, filter_name: str) -> np.ndarray:
    """(H, 1 + row bytes) uint8: each row's filter type byte, then its filtered bytes.

    ``rows`` is (H, row bytes) uint8 in PNG byte order; differences wrap modulo 256 as the
    spec's filters do (uint8 arithmetic)."""
    out = np.empty((rows.shape[0], 1 + rows.shape[1]), np.uint8)
    out[:, 0] = FILTERS[filter_name]
    body = out[:, 1:]
    if filter_name == "NONE":
        body[...] = rows
    elif filter_name == "UP":
        body[0] = rows[0]
        np.subtract(rows[1:], rows[:-1], out=body[1:])
    else:                      # SUB: the byte bpp to the left, the previous pixel's same channel
        body[:, :bpp] = rows[:, :bpp]
        np.subtract(rows[:, bpp:], rows[:, :-bpp], out=body[:, bpp:])
    return out


def encode_png(image: np.ndarray, *, filter: str = "SUB", level: int = 1) -> bytes:
    """The PNG file of ``image``: BGR uint8 (H, W, 3) → 8-bit RGB, uint16 (H, W) → 16-bit grey.

    ``filter`` is applied to every row ("NONE", "SUB", "UP"); ``level`` is the deflate level
    (ISA-L has 0…3, zlib 0…9).
    """
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        h, w = image.shape[:2]
        # BGR → RGB by OpenCV: a NumPy filter over the reversed-channel view is 3× slower
        rgb = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2RGB)
        rows, bpp, bit_depth, colour_type = rgb.reshape(h, 3 * w), 3, 8, 2
    elif image.ndim == 2 and image.dtype == np.uint16:
        h, w = image.shape
        be = image.astype(">u2", copy=False)
        rows, bpp, bit_depth, colour_type = be.view(np.uint8).reshape(h, 2 * w), 2, 16, 0
    else:
        raise ValueError(f"encode_png takes BGR uint8 (H, W, 3) or uint16 (H, W), got {image.dtype} {image.shape}")
    if h == 0 or w == 0:
        raise ValueError(f"encode_png: empty image {image.shape}")
    if filter not in FILTERS:
        raise ValueError(f"PNG filter must be one of {sorted(FILTERS)}, got {filter!r}")
    max_level = 3 if _isal is not None else 9
    if not 0 <= int(level) <= max_level:
        raise ValueError(f"deflate level must be 0…{max_level} with {deflate_name()}, got {level}")
    raw = _filtered(rows, bpp, filter)
    idat = (_isal if _isal is not None else zlib).compress(raw, int(level))
    ihdr = struct.pack(">IIBBBBB", w, h, bit_depth, colour_type, 0, 0, 0)
    parts = [_SIGNATURE, *_chunk(b"IHDR", ihdr), *_chunk(b"IDAT", idat), *_chunk(b"IEND", b"")]
    return b"".join(parts)
