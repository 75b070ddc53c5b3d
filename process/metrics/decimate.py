"""Quadric decimation ladders and GCS_SSIM≥τ (eq. 3): the lowest GCS of a mesh decimated so far
that its multi-view SSIM against the original stays ≥ τ (0.98).

The ladder removes 50, 60, 70, 80, 90, 95 and 99 % of the triangles (:func:`geometry.decimate.decimate`: Open3D's quadric error
decimation, ``simplify_quadric_decimation``, to round(T·(1 − r)) triangles), each level from the
original mesh. Decimated meshes lose their UVs, so they are rendered with the original's
colours carried over (:class:`~process.metrics.render.TransferRenderer`: colour of the closest
point on the original surface): the SSIM then measures what decimation does to the geometry
— silhouettes, occlusions, where the texture lands — not a re-texturing.

The original (0 %) has SSIM 1 by definition and is always a candidate, so when no level
passes, GCS_SSIM≥τ is the original's GCS.

Time. Decimating a large flat TSDF mesh can take minutes (facts.md; docs/accuracy.md
"Metrics" has the measured times): every level runs in a child process bounded by
``timeout_s``; a level that runs out is recorded as such and counts as failing τ (so the
search moves to less decimation, where the answer is conservative, never optimistic).

Search. ``"ladder"`` decimates and renders every level. ``"bisect"`` assumes SSIM falls as
decimation grows (it does for quadric decimation, which removes the least-error edges first)
and binary-searches the ladder for the most decimated level that passes: ⌈log2(8)⌉ = 3
levels of 7 instead of 7. Its cost in accuracy: where SSIM is not monotone along the ladder it
can stop at a less decimated level than the exhaustive search, i.e. report a higher GCS
(measured in docs/accuracy.md).
"""
from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from geometry.decimate import DecimationTimeout, decimate
from geometry.draco import draco_bytes
from geometry.mesh import Mesh
from geometry.obj import obj_bytes

from .gcs import gcs
from .render import MeshRendering, TransferRenderer
from .ssim import SSIM_VARIANT, multiview_ssim

__all__ = ["DECIMATION_LEVELS_PCT", "LevelResult", "ThresholdResult", "gcs_ssim_threshold"]

DECIMATION_LEVELS_PCT = (50, 60, 70, 80, 90, 95, 99)
"""Share of the triangles removed at each level of the ladder (%)."""
SSIM_TAU = 0.98


@dataclass
class LevelResult:
    """One rung: ``reduction_pct`` removed (0: the original), what is left, its GCS, multi-view
    SSIM (``ssim_mv``: mean of the pose types' means) and per pose type, times, OBJ and Draco sizes.
    ``error`` says why a rung has no SSIM (e.g. decimation ran out of time)."""
    reduction_pct: float
    n_triangles: int
    gcs: float
    triangle_density_per_cm2: float
    ssim_mv: float
    ssim_by_pose_type: dict = field(default_factory=dict)
    psnr_db_by_pose_type: dict = field(default_factory=dict)
    decimation_s: float = 0.0
    render_s: float = 0.0
    obj_bytes: int = 0
    draco_bytes: int = 0
    error: str | None = None

    def passes(self, tau: float) -> bool:
        return self.error is None and np.isfinite(self.ssim_mv) and self.ssim_mv >= tau


@dataclass
class ThresholdResult:
    """GCS_SSIM≥τ and the rungs it was found on (``levels``: in ladder order, only those evaluated)."""
    gcs_ssim: float
    tau: float
    reduction_pct: float
    original_gcs: float
    search: str
    levels: list[LevelResult]
    evaluated: int
    elapsed_s: float
    ssim_variant: dict
    render_size_px: tuple[int, int]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["render_size_px"] = list(self.render_size_px)
        return d


def _evaluate(mesh: Mesh, source: MeshRendering, pct: float, poses, K, size_px, cache, timeout_s, cm_per_unit,
              measure_bytes: bool) -> LevelResult:
    t = time.perf_counter()
    try:
        dec = decimate(mesh, pct, timeout_s=timeout_s)
    except DecimationTimeout as e:
        return LevelResult(pct, 0, float("nan"), float("nan"), float("nan"), decimation_s=time.perf_counter() - t,
                           error=str(e))
    t_dec = time.perf_counter() - t
    g = gcs(dec.vertices, dec.triangles, cm_per_unit=cm_per_unit)
    size = obj_bytes(dec.vertices, dec.triangles) if measure_bytes else 0
    size_draco = draco_bytes(dec.vertices, dec.triangles) if measure_bytes else 0
    if dec is mesh:                      # the original against itself: SSIM 1 and PSNR +inf by definition
        return LevelResult(pct, len(dec.triangles), g.gcs, g.triangle_density_per_cm2, 1.0, {k: 1.0 for k in poses},
                           {k: float("inf") for k in poses}, t_dec, 0.0, size, size_draco)
    t = time.perf_counter()
    scores = multiview_ssim(source, TransferRenderer(dec, source), poses, K, size_px, reference_cache=cache)
    means = [s.ssim_mean for s in scores.values() if np.isfinite(s.ssim_mean)]
    return LevelResult(pct, len(dec.triangles), g.gcs, g.triangle_density_per_cm2,
                       float(np.mean(means)) if means else float("nan"),
                       {k: s.ssim_mean for k, s in scores.items()}, {k: s.psnr_db_mean for k, s in scores.items()},
                       t_dec, time.perf_counter() - t, size, size_draco)


def gcs_ssim_threshold(mesh: Mesh, poses: Mapping[str, np.ndarray], K: np.ndarray, size_px: tuple[int, int], *,
                       tau: float = SSIM_TAU, levels_pct: Sequence[float] = DECIMATION_LEVELS_PCT,
                       search: str = "ladder", timeout_s: float | None = 120.0, cm_per_unit: float = 100.0,
                       measure_bytes: bool = False) -> ThresholdResult:
    """GCS_SSIM≥τ of ``mesh`` (module docstring).

    Parameters
    ----------
    mesh : Mesh
        The original, rendered with its own colours (texture, vertex colours, or grey).
    poses : mapping of pose type → (N, 4, 4) world→camera
    K : (3, 3) intrinsics at ``size_px`` (width, height)
    search : {"ladder", "bisect"}
    timeout_s : float or None
        Bound per decimation level (None: unbounded, in this process).
    measure_bytes : bool
        Also write each rung as a geometry OBJ and record its size (Fig. 8).
    """
    if search not in ("ladder", "bisect"):
        raise ValueError(f"search {search!r}: 'ladder' or 'bisect'")
    if not 0 < tau <= 1:
        raise ValueError(f"tau {tau}: must be in (0, 1]")
    t0 = time.perf_counter()
    levels = sorted(float(p) for p in levels_pct if p > 0)
    source = MeshRendering(mesh)
    cache: dict = {}
    results: dict[float, LevelResult] = {}

    def run(p: float) -> LevelResult:
        if p not in results:
            results[p] = _evaluate(mesh, source, p, poses, K, size_px, cache, timeout_s, cm_per_unit, measure_bytes)
        return results[p]

    original = run(0.0)
    if search == "ladder":
        for p in levels:
            run(p)
    else:
        lo, hi = -1, len(levels)             # levels[lo] passes (−1: the original), levels[hi] fails
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if run(levels[mid]).passes(tau):
                lo = mid
            else:
                hi = mid
    passing = [r for r in results.values() if r.passes(tau)]
    best = min(passing, key=lambda r: (r.gcs, -r.reduction_pct)) if passing else original
    ordered = [results[p] for p in [0.0, *levels] if p in results]
    return ThresholdResult(best.gcs, tau, best.reduction_pct, original.gcs, search, ordered, len(ordered) - 1,
                           time.perf_counter() - t0, SSIM_VARIANT, tuple(size_px))
