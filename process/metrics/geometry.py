"""Geometry fidelity of a reconstruction A against a reference B: Chamfer distance (eq. 5),
RMSE, accuracy, completeness, completion ratio and Hausdorff distance, from nearest-neighbour
distances between point samples (scipy ``cKDTree``).

With d_AB(a) = min_b ‖a − b‖ (each point of A to its nearest in B) and d_BA likewise:

- ``chamfer_m2`` (eq. 5, the usual form): mean_A d_AB² + mean_B d_BA² — squared distances,
  each direction averaged over its own points, the two directions summed (so two parallel
  planes d apart give 2d²);
- ``chamfer_m``: (mean_A d_AB + mean_B d_BA) / 2, the unsquared symmetric mean, in metres (the
  same pair of planes gives d) — easier to read, and what the figures plot;
- ``rmse_m``: √(mean_A d_AB²), the reconstruction's RMS distance to the reference;
- ``accuracy_m`` = mean_A d_AB; ``completeness_m`` = mean_B d_BA;
- ``completion_ratio``: share of B's points with d_BA < ``threshold_m`` (5 cm);
- ``hausdorff_m``: max(max_A d_AB, max_B d_BA).

Meshes are sampled area-uniformly (``sample_surface``, 200 k points by default, seeded) —
the common SLAM evaluation; point clouds are used as they are (a seeded subsample above
``max_points``). Distances *to* a mesh are exact (point to surface, :func:`compare`); between
two point sets they overestimate those between surfaces by up to about half the spacing.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from geometry.mesh import Mesh

from ..ptcl import PointCloud

__all__ = ["GeometryComparison", "compare_points", "compare", "distances_to_surface", "sample_surface", "as_points",
           "COMPLETION_THRESHOLD_M", "SAMPLES"]

COMPLETION_THRESHOLD_M = 0.05
SAMPLES = 200_000


@dataclass(frozen=True)
class GeometryComparison:
    """A against B (module docstring); distances in metres, ``n_a``/``n_b`` the points used."""
    chamfer_m2: float
    chamfer_m: float
    rmse_m: float
    accuracy_m: float
    completeness_m: float
    completion_ratio: float
    hausdorff_m: float
    threshold_m: float
    n_a: int
    n_b: int

    def to_dict(self) -> dict:
        return asdict(self)

    def in_mm(self) -> dict:
        """The same figures in mm (mm² for the squared Chamfer)."""
        d = self.to_dict()
        out = {"chamfer_mm2": d["chamfer_m2"] * 1e6}
        for k in ("chamfer", "rmse", "accuracy", "completeness", "hausdorff", "threshold"):
            out[f"{k}_mm"] = d[f"{k}_m"] * 1e3
        return out | {"completion_ratio": d["completion_ratio"], "n_a": d["n_a"], "n_b": d["n_b"]}


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int = SAMPLES, *, seed: int = 0) -> np.ndarray:
    """``n`` points (n, 3) uniform over the surface's area (seeded)."""
    from geometry.mesh import sample_surface as with_normals
    return with_normals(vertices, triangles, n, seed=seed)[0]


def as_points(geometry, *, samples: int = SAMPLES, max_points: int | None = None, seed: int = 0) -> np.ndarray:
    """Points (N, 3) float64 of a Mesh (surface samples), a PointCloud or an (N, 3) array."""
    if isinstance(geometry, Mesh):
        return sample_surface(geometry.vertices, geometry.triangles, samples, seed=seed)
    P = np.asarray(geometry.points if isinstance(geometry, PointCloud) else geometry, np.float64).reshape(-1, 3)
    if max_points is not None and len(P) > max_points:
        P = P[np.random.default_rng(seed).choice(len(P), max_points, replace=False)]
    return P


def compare_points(a: np.ndarray, b: np.ndarray, *, threshold_m: float = COMPLETION_THRESHOLD_M) -> GeometryComparison:
    """The comparison of point set ``a`` (N, 3) against ``b`` (M, 3), metres."""
    from scipy.spatial import cKDTree
    A = np.asarray(a, np.float64).reshape(-1, 3)
    B = np.asarray(b, np.float64).reshape(-1, 3)
    if not len(A) or not len(B):
        raise ValueError(f"cannot compare {len(A)} points with {len(B)}: both need points")
    d_ab, _ = cKDTree(B).query(A, workers=1)
    d_ba, _ = cKDTree(A).query(B, workers=1)
    return _comparison(d_ab, d_ba, threshold_m)


def _comparison(d_ab: np.ndarray, d_ba: np.ndarray, threshold_m: float) -> GeometryComparison:
    return GeometryComparison(
        chamfer_m2=float(np.mean(d_ab ** 2) + np.mean(d_ba ** 2)),
        chamfer_m=float(0.5 * (d_ab.mean() + d_ba.mean())),
        rmse_m=float(np.sqrt(np.mean(d_ab ** 2))),
        accuracy_m=float(d_ab.mean()), completeness_m=float(d_ba.mean()),
        completion_ratio=float(np.mean(d_ba < threshold_m)),
        hausdorff_m=float(max(d_ab.max(), d_ba.max())), threshold_m=float(threshold_m), n_a=len(d_ab), n_b=len(d_ba))


def distances_to_surface(points: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Exact distance (m) of each point to the mesh's surface (Open3D's RaycastingScene)."""
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(np.float64)


def compare(a, b, *, threshold_m: float = COMPLETION_THRESHOLD_M, samples: int = SAMPLES,
            max_points: int | None = 2_000_000, seed: int = 0) -> GeometryComparison:
    """Compare two geometries (meshes, point clouds or arrays), A the reconstruction, B the reference.

    Distances *to* a mesh are exact point-to-surface distances, so they carry no sampling
    error; only the distances from a mesh's samples to a point cloud do (half the cloud's
    spacing at most). Sample-to-sample distances between two room meshes would read ~1 cm off
    at 200 k samples (200 m² of surface: 3 cm apart)."""
    A = as_points(a, samples=samples, max_points=max_points, seed=seed)
    B = as_points(b, samples=samples, max_points=max_points, seed=seed + 1)
    if not len(A) or not len(B):
        raise ValueError(f"cannot compare {len(A)} points with {len(B)}: both need points")
    if not isinstance(a, Mesh) and not isinstance(b, Mesh):
        return compare_points(A, B, threshold_m=threshold_m)
    from scipy.spatial import cKDTree
    d_ab = distances_to_surface(A, b) if isinstance(b, Mesh) else cKDTree(B).query(A, workers=1)[0]
    d_ba = distances_to_surface(B, a) if isinstance(a, Mesh) else cKDTree(A).query(B, workers=1)[0]
    return _comparison(d_ab, d_ba, threshold_m)
