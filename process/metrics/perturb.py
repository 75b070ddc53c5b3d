"""Calibration perturbation analysis (Fig. 5 of the paper): how reconstruction error grows with
the calibration's reprojection error.

Each camera's calibration is perturbed so that it reprojects the world ``error_px`` pixels off:

- ``extrinsics``: the camera turned about its own centre, about a random axis perpendicular to
  its optical axis, by θ = arctan(e / f) (f = (fx + fy) / 2): the point on the optical axis then
  lands exactly e px from where it did (others within a few % of e for the Kinect's field of
  view);
- ``intrinsics``: the principal point moved by e px in a random direction: every pixel's ray
  changes so that every world point reprojects exactly e px off.

Directions are drawn per camera from ``numpy.random.default_rng(seed)``, so every error level
and kind perturbs the cameras along the same directions, and the curves are comparable.
The frame is then reconstructed with the perturbed calibration — the fused point cloud
(:func:`process.ptcl.fuse`, 1 cm voxels) and, when asked, the TSDF mesh
(:func:`process.tsdf.tsdf_mesh`, 2 cm voxels by default: the analysis compares against
itself, and a coarse mesh is 10× quicker) — from the pixels whose depth lies in each range,
near 0–3 m and far 3–6 m, and compared (:mod:`.geometry`) with the same range reconstructed
with the unperturbed calibration.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..ptcl import PtclConfig, fuse
from ..scene import View
from .geometry import compare_points, sample_surface

__all__ = ["ERRORS_PX", "RANGES_M", "KINDS", "perturb_camera", "perturbation_analysis", "PerturbationRow",
           "perturbation_plot"]

ERRORS_PX = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
RANGES_M = {"near": (0.0, 3.0), "far": (3.0, 6.0)}
KINDS = ("extrinsics", "intrinsics")
_CLOUD_VOXEL_M = 0.01
_MESH_VOXEL_M = 0.02


def _unit_perpendicular(axis: np.ndarray, rng) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    while True:
        r = rng.normal(size=3)
        r -= a * (r @ a)
        n = np.linalg.norm(r)
        if n > 1e-6:
            return r / n


def _rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(np.asarray(axis, float) * angle_rad).as_matrix()


def perturb_camera(K: np.ndarray, world_to_camera: np.ndarray, error_px: float, kind: str,
                   direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (K, world→camera) that reprojects ``error_px`` off (module docstring).

    ``direction``: for ``extrinsics`` the rotation axis in camera coordinates (perpendicular to
    z), for ``intrinsics`` the principal point's shift (2-vector), both unit length."""
    K = np.array(K, np.float64)
    T = np.array(world_to_camera, np.float64)
    if kind == "extrinsics":
        f = 0.5 * (K[0, 0] + K[1, 1])
        R = _rotation(direction, np.arctan(error_px / f))
        T2 = np.eye(4)
        T2[:3, :3] = R @ T[:3, :3]
        T2[:3, 3] = R @ T[:3, 3]          # turning about the camera centre: X_c' = R X_c
        return K, T2
    if kind == "intrinsics":
        K2 = K.copy()
        K2[:2, 2] += error_px * np.asarray(direction, float)[:2]
        return K2, T
    raise ValueError(f"perturbation kind {kind!r}: one of {KINDS}")


def _directions(n_cameras: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_cameras):
        axis = _unit_perpendicular([0, 0, 1], rng)
        a = rng.uniform(0, 2 * np.pi)
        out.append({"extrinsics": axis, "intrinsics": np.array([np.cos(a), np.sin(a)])})
    return out


def _in_range(view: View, lo_m: float, hi_m: float) -> View:
    d = view.depth_mm
    keep = (d > lo_m * 1000) & (d <= hi_m * 1000)
    return replace(view, depth_mm=np.where(keep, d, 0).astype(np.uint16))


@dataclass(frozen=True)
class PerturbationRow:
    kind: str
    error_px: float
    range: str
    geometry: str
    chamfer_m: float
    chamfer_m2: float
    rmse_m: float
    hausdorff_m: float
    completion_ratio: float
    n_points: int
    seconds: float


def _reconstruct(views: Sequence[View], geometry: str, cloud_voxel_m: float, mesh_voxel_m: float,
                 samples: int, seed: int) -> np.ndarray | None:
    if geometry == "ptcl":
        pts = fuse(views, PtclConfig(voxel_m=cloud_voxel_m)).points
        return pts.astype(np.float64) if len(pts) else None
    from ..tsdf import MeshConfig, tsdf_mesh
    V, T, _, stats = tsdf_mesh(views, MeshConfig(voxel_m=mesh_voxel_m), colors=False)
    if stats.get("empty") or not len(T):
        return None
    return sample_surface(V, T, samples, seed=seed)


def perturbation_analysis(views: Sequence[View], *, errors_px: Sequence[float] = ERRORS_PX,
                          kinds: Sequence[str] = KINDS, ranges_m: dict | None = None,
                          geometries: Sequence[str] = ("ptcl",), seed: int = 0,
                          cloud_voxel_m: float = _CLOUD_VOXEL_M, mesh_voxel_m: float = _MESH_VOXEL_M,
                          samples: int = 200_000, progress=None) -> list[PerturbationRow]:
    """Rows of (kind, error, range, geometry) → distances of the perturbed reconstruction A to
    the unperturbed one B. ``geometries``: "ptcl" and/or "mesh". A range with nothing in it,
    or a perturbed reconstruction that comes out empty, gives NaN distances."""
    ranges_m = ranges_m or RANGES_M
    for k in kinds:
        if k not in KINDS:
            raise ValueError(f"perturbation kind {k!r}: one of {KINDS}")
    for g in geometries:
        if g not in ("ptcl", "mesh"):
            raise ValueError(f"geometry {g!r}: 'ptcl' or 'mesh'")
    dirs = _directions(len(views), seed)
    rows = []
    for rname, (lo, hi) in ranges_m.items():
        ranged = [_in_range(v, lo, hi) for v in views]
        for geometry in geometries:
            reference = _reconstruct(ranged, geometry, cloud_voxel_m, mesh_voxel_m, samples, seed)
            for kind in kinds:
                for e in errors_px:
                    t = time.perf_counter()
                    moved = []
                    for v, d in zip(ranged, dirs):
                        K2, T2 = perturb_camera(v.K, v.world_to_camera, e, kind, d[kind])
                        moved.append(replace(v, K=K2, world_to_camera=T2))
                    a = _reconstruct(moved, geometry, cloud_voxel_m, mesh_voxel_m, samples, seed) if reference is not None else None
                    if a is None or reference is None:
                        row = PerturbationRow(kind, float(e), rname, geometry, *([float("nan")] * 5), 0,
                                              time.perf_counter() - t)
                    else:
                        c = compare_points(a, reference)
                        row = PerturbationRow(kind, float(e), rname, geometry, c.chamfer_m, c.chamfer_m2, c.rmse_m,
                                              c.hausdorff_m, c.completion_ratio, c.n_a, time.perf_counter() - t)
                    rows.append(row)
                    if progress:
                        progress(row)
    return rows


def perturbation_plot(rows: Sequence[PerturbationRow]) -> np.ndarray:
    """Fig. 5: per geometry, Chamfer and RMSE (mm, log) against the injected error (px, log),
    one line per (kind, range)."""
    from .plots import line_plot, panel
    images = []
    for geometry in dict.fromkeys(r.geometry for r in rows):
        for metric, label in (("chamfer_m", "Chamfer (symmetric mean, mm)"), ("rmse_m", "RMSE (mm)")):
            series = {}
            for kind in dict.fromkeys(r.kind for r in rows):
                for rng in dict.fromkeys(r.range for r in rows):
                    sel = [r for r in rows if r.geometry == geometry and r.kind == kind and r.range == rng]
                    if sel:
                        series[f"{kind} {rng}"] = ([r.error_px for r in sel], [getattr(r, metric) * 1e3 for r in sel])
            images.append(line_plot(series, title=f"{'point cloud' if geometry == 'ptcl' else 'TSDF mesh'}: {label}",
                                    xlabel="injected reprojection error (px)", ylabel="mm", xlog=True, ylog=True))
    return panel(images, 2)
