"""Lossless depth points (issue 9): 16-bit PNG as stored, and zstd over delta-coded depth.

Delta coding: each row's first value is kept and the rest replaced by the difference to the
left neighbour, modulo 2^16 (so it is a bijection on uint16: exact inverse by a cumulative sum
modulo 2^16). Smooth surfaces then become small values the entropy coder packs tightly.

zstd level 3 is the fast point: on a 1920×1080 depth image of the simulated lab it takes
18 ms for 852 KB, against 24 ms / 904 KB for PNG and 1.1 s / 774 KB at level 19
(docs/benchmarks.md, Compression).
"""
from __future__ import annotations

import numpy as np


def png_encode(image: np.ndarray) -> bytes:
    """PNG of the image as it is (OpenCV's default level): 16-bit for depth, as the session
    stores it, 8-bit BGR for colour."""
    import cv2
    ok, buf = cv2.imencode(".png", np.asarray(image))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def png_decode(data: bytes) -> np.ndarray:
    import cv2
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def delta_encode(depth_mm: np.ndarray) -> np.ndarray:
    d = np.asarray(depth_mm, np.uint16)
    out = d.copy()
    out[..., 1:] = d[..., 1:] - d[..., :-1]   # uint16 arithmetic wraps modulo 2^16
    return out


def delta_decode(delta: np.ndarray) -> np.ndarray:
    return np.cumsum(np.asarray(delta, np.uint16), axis=-1, dtype=np.uint64).astype(np.uint16)


ZSTD_LEVEL = 3


def delta_compress(depth_mm: np.ndarray, level: int = ZSTD_LEVEL) -> bytes:
    import zstandard
    return zstandard.ZstdCompressor(level=level).compress(delta_encode(depth_mm).astype("<u2").tobytes())


def delta_decompress(data: bytes, shape: tuple[int, ...]) -> np.ndarray:
    import zstandard
    return delta_decode(np.frombuffer(zstandard.ZstdDecompressor().decompress(data), "<u2").reshape(shape))


MASK_ZSTD_LEVEL = 9
"""On the simulated lab's 1080p hole masks (packed bits): level 3 5.9 KB in 1 ms, 9 5.0 KB in
2.7 ms, 19 4.6 KB in 123 ms a mask."""


def mask_compress(valid: np.ndarray, level: int = MASK_ZSTD_LEVEL) -> bytes:
    """A boolean mask as packed bits, zstd-compressed (the holes beside a filled depth video)."""
    import zstandard
    return zstandard.ZstdCompressor(level=level).compress(np.packbits(np.asarray(valid, bool)).tobytes())


def mask_decompress(data: bytes, shape: tuple[int, ...]) -> np.ndarray:
    import zstandard
    bits = np.frombuffer(zstandard.ZstdDecompressor().decompress(data), np.uint8)
    return np.unpackbits(bits, count=int(np.prod(shape))).reshape(shape).astype(bool)
