"""Draco mesh points of the compression benchmark (issue 9): a mesh decimated by quadric error
(:func:`geometry.decimate.decimate`, bounded in a child) at 95 % and 99 %, then DracoPy at
position quantisation {lossless, 2, 4, 8, 14} bits, compression level 10 (what the bits mean:
:mod:`geometry.draco`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from geometry.decimate import decimate
from geometry.draco import DracoCoded, draco_round_trip

DRACO_BITS = (0, 2, 4, 8, 14)
"""0 = lossless (float32 positions)."""
DECIMATION_PCT = (95, 99)


@dataclass
class DracoPoint:
    reduction_pct: float
    quantization_bits: int
    coded: DracoCoded
    decimation_s: float
    """Time of the decimation this point's mesh came from (shared by its quantisations)."""


def draco_ladder(mesh, *, reductions_pct=DECIMATION_PCT, bits=DRACO_BITS, timeout_s: float | None = 300.0):
    """Every (decimation, quantisation) point of ``mesh`` (a :class:`geometry.mesh.Mesh`), in order."""
    for r in reductions_pct:
        t = time.perf_counter()
        d = decimate(mesh, r, timeout_s=timeout_s)
        decimation_s = time.perf_counter() - t
        for q in bits:
            yield DracoPoint(r, q, draco_round_trip(d.vertices, d.triangles, q), decimation_s)
