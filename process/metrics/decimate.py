"""Quadric decimation ladders and GCS_SSIM≥τ (eq. 3): the lowest GCS of a mesh decimated so far
that its multi-view SSIM against the original stays ≥ τ (0.98).

The ladder removes 50, 60, 70, 80, 90, 95 and 99 % of the triangles (Open3D's quadric error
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

import multiprocessing as mp
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ._io import Mesh
from .gcs import gcs
from .render import MeshRendering, TransferRenderer
from .ssim import SSIM_VARIANT, multiview_ssim

__all__ = ["DECIMATION_LEVELS_PCT", "DecimationTimeout", "decimate", "LevelResult", "ThresholdResult",
           "gcs_ssim_threshold", "obj_bytes", "draco_bytes", "write_obj_geometry"]

DECIMATION_LEVELS_PCT = (50, 60, 70, 80, 90, 95, 99)
"""Share of the triangles removed at each level of the ladder (%)."""
SSIM_TAU = 0.98


class DecimationTimeout(TimeoutError):
    """Decimating took longer than its bound."""


def _decimate_arrays(vertices: np.ndarray, triangles: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles.astype(np.int32)))
    d = m.simplify_quadric_decimation(target_number_of_triangles=int(target))
    d.remove_unreferenced_vertices()
    return np.asarray(d.vertices, np.float64), np.asarray(d.triangles, np.int64)


def _child(conn, vertices, triangles, target):
    try:
        conn.send(("ok", _decimate_arrays(vertices, triangles, target)))
    except Exception as e:  # noqa: BLE001 — reported to the parent, which raises it
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        conn.close()


def decimate(mesh: Mesh, reduction_pct: float, *, timeout_s: float | None = None) -> Mesh:
    """``mesh`` with ``reduction_pct`` % of its triangles removed by quadric decimation.

    With ``timeout_s`` it runs in a child process (spawned) that is stopped after that many
    seconds, raising :class:`DecimationTimeout`; without, in this process."""
    if not 0 <= reduction_pct < 100:
        raise ValueError(f"decimation {reduction_pct} %: must be in [0, 100)")
    target = max(1, int(round(len(mesh.triangles) * (1 - reduction_pct / 100.0))))
    if reduction_pct == 0 or target >= len(mesh.triangles):
        return mesh
    if timeout_s is None:
        V, T = _decimate_arrays(mesh.vertices, mesh.triangles, target)
        return Mesh(V, T, None, None, None)
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child, mesh.vertices, mesh.triangles, target), daemon=True)
    proc.start()
    child.close()
    try:
        if not parent.poll(timeout_s):
            raise DecimationTimeout(f"decimating {len(mesh.triangles)} triangles by {reduction_pct:g} % took over "
                                    f"{timeout_s:g} s")
        status, payload = parent.recv()
    except EOFError:
        raise RuntimeError(f"decimation child died (exit {proc.exitcode})") from None
    finally:
        if proc.is_alive():
            proc.terminate()
        proc.join(5)
        parent.close()
    if status != "ok":
        raise RuntimeError(f"decimation failed: {payload}")
    V, T = payload
    return Mesh(V, T, None, None, None)


def write_obj_geometry(path: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray) -> Path:
    """An OBJ of ``v`` (6 decimals) and ``f`` lines only — the raw file whose size Fig. 8 plots."""
    path = Path(path)
    with open(path, "w", encoding="ascii") as f:
        np.savetxt(f, np.asarray(vertices, np.float64), fmt="v %.6f %.6f %.6f")
        np.savetxt(f, np.asarray(triangles, np.int64) + 1, fmt="f %d %d %d")
    return path


def obj_bytes(vertices: np.ndarray, triangles: np.ndarray) -> int:
    """Size in bytes of :func:`write_obj_geometry`'s file."""
    with tempfile.TemporaryDirectory() as d:
        return os.path.getsize(write_obj_geometry(Path(d) / "m.obj", vertices, triangles))


def draco_bytes(vertices: np.ndarray, triangles: np.ndarray, *, quantization_bits: int = 14,
                compression_level: int = 10) -> int:
    """Size in bytes of the geometry as Draco encodes it (DracoPy; 14-bit positions and level 10,
    the paper's finest lossy point)."""
    from ..compress.mesh import draco_encode
    return len(draco_encode(vertices, triangles, quantization_bits, compression_level))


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
