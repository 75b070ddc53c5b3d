"""Draco mesh points of the compression benchmark (issue 9): a mesh decimated by quadric error
(:func:`process.metrics.decimate.decimate`, bounded in a child) at 95 % and 99 %, then DracoPy
at position quantisation {lossless, 2, 4, 8, 14} bits, compression level 10.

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

DRACO_BITS = (0, 2, 4, 8, 14)
"""0 = lossless (float32 positions)."""
DECIMATION_PCT = (95, 99)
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


@dataclass
class DracoPoint:
    reduction_pct: float
    quantization_bits: int
    coded: DracoCoded
    decimation_s: float
    """Time of the decimation this point's mesh came from (shared by its quantisations)."""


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


def draco_ladder(mesh, *, reductions_pct=DECIMATION_PCT, bits=DRACO_BITS, timeout_s: float | None = 300.0):
    """Every (decimation, quantisation) point of ``mesh`` (a process.metrics Mesh), in order."""
    from process.metrics.decimate import decimate
    for r in reductions_pct:
        t = time.perf_counter()
        d = decimate(mesh, r, timeout_s=timeout_s)
        decimation_s = time.perf_counter() - t
        for q in bits:
            yield DracoPoint(r, q, draco_round_trip(d.vertices, d.triangles, q), decimation_s)
