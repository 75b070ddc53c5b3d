"""Draco mesh coding (DracoPy).

"Lossless" in DracoPy is ``quantization_bits=0``: Draco then stores positions unquantised, as
float32 (DracoPy accepts 0 … 30; 31 is refused). So lossless means exact to float32 — the
decoded positions are the float32 roundings of the input's. With q bits, Draco quantises each
coordinate over the bounding cube of side R (the largest extent) into 2^q − 1 steps, so a
coordinate errs by at most R / (2^q − 1) / 2.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

__all__ = ["COMPRESSION_LEVEL", "DracoCoded", "draco_encode", "draco_round_trip", "draco_bytes", "quantisation_bound"]

COMPRESSION_LEVEL = 10


@dataclass
class DracoCoded:
    """A decoded Draco mesh: ``vertices`` float64, ``triangles`` int64, the bitstream size and
    the encode and decode times."""
    vertices: np.ndarray
    triangles: np.ndarray
    size_bytes: int
    encode_s: float
    decode_s: float


def draco_encode(vertices: np.ndarray, triangles: np.ndarray, quantization_bits: int,
                 compression_level: int = COMPRESSION_LEVEL) -> bytes:
    import DracoPy
    return DracoPy.encode(np.asarray(vertices, np.float64), np.asarray(triangles, np.uint32),
                          quantization_bits=int(quantization_bits), compression_level=int(compression_level))


def draco_round_trip(vertices: np.ndarray, triangles: np.ndarray, quantization_bits: int,
                     compression_level: int = COMPRESSION_LEVEL) -> DracoCoded:
    """Encode with DracoPy and decode."""
    import DracoPy
    t0 = time.perf_counter()
    buf = draco_encode(vertices, triangles, quantization_bits, compression_level)
    t1 = time.perf_counter()
    m = DracoPy.decode(buf)
    v, t = np.asarray(m.points, np.float64), np.asarray(m.faces, np.int64).reshape(-1, 3)
    return DracoCoded(v, t, len(buf), t1 - t0, time.perf_counter() - t1)


def quantisation_bound(vertices: np.ndarray, quantization_bits: int) -> float:
    """Largest per-coordinate error Draco's quantiser allows (0 bits: float32 rounding)."""
    v = np.asarray(vertices, np.float64)
    if quantization_bits == 0:
        return float(np.abs(v).max()) * 2.0 ** -24
    extent = float((v.max(0) - v.min(0)).max())
    return extent / ((1 << quantization_bits) - 1) / 2


def draco_bytes(vertices: np.ndarray, triangles: np.ndarray, *, quantization_bits: int = 14,
                compression_level: int = COMPRESSION_LEVEL) -> int:
    """Size in bytes of the geometry as Draco encodes it (14-bit positions and level 10 by
    default, the paper's finest lossy point)."""
    return len(draco_encode(vertices, triangles, quantization_bits, compression_level))
