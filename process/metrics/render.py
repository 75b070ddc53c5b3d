"""CPU renders of textured meshes, vertex-coloured meshes and coloured point clouds through a
pinhole camera at any intrinsics, pose and size — what every view-based metric looks through.

Conventions: world→camera 4×4 poses in metres, OpenCV axes and intrinsics (pixel centres at
integer coordinates, so a ray through pixel (u, v) has direction ((u − cx)/fx, (v − cy)/fy, 1)),
BGR images, depth as z along the optical axis.

- Meshes are ray-cast with Open3D's ``RaycastingScene`` through :class:`geometry.raycast.MeshRenderer`
  (one ray per pixel centre, no anti-aliasing); textured OBJs are shaded by their texture
  (bilinear), vertex-coloured meshes by barycentric interpolation of the colours, meshes with
  neither in grey.
- Point clouds have no surface to hit, so they are splatted: each point is a flat disc facing
  the camera, of radius ``radius_m`` (default 0.75 × the median nearest-neighbour spacing:
  discs of radius ≥ spacing/√2 close the gaps of a regular sampling), z-buffered per pixel
  (nearest point wins; a pixel is covered when its centre lies within a disc).
- :class:`TransferRenderer` renders one mesh's geometry with another's colours (the colour of
  the closest point on the source surface): decimated meshes lose their UVs, and this way their
  SSIM against the original measures geometry, not a re-texturing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry.mesh import Mesh
from geometry.raycast import MeshRenderer

from ..ptcl import PointCloud

__all__ = ["Rendering", "scale_intrinsics", "MeshRendering", "PointCloudRenderer", "TransferRenderer",
           "renderer", "default_point_radius_m"]


@dataclass
class Rendering:
    """``image`` (H, W, 3) uint8 BGR (black where nothing is hit), ``depth_m`` (H, W) float64 z
    (inf where nothing is hit); ``hit`` (H, W) bool."""
    image: np.ndarray
    depth_m: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.depth_m)


def scale_intrinsics(K: np.ndarray, scale: float) -> np.ndarray:
    """Intrinsics of the same camera with images resized by ``scale`` (OpenCV pixel centres:
    c' = (c + 0.5)·s − 0.5)."""
    K2 = np.array(K, np.float64)
    K2[0, 0] *= scale
    K2[1, 1] *= scale
    K2[0, 1] *= scale
    K2[0, 2] = (K2[0, 2] + 0.5) * scale - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * scale - 0.5
    return K2


def _check_camera(K, world_to_camera, width_px, height_px):
    K = np.asarray(K, np.float64)
    T = np.asarray(world_to_camera, np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K {K.shape} and world_to_camera {T.shape}: (3, 3) and (4, 4) expected")
    if int(width_px) < 1 or int(height_px) < 1:
        raise ValueError(f"image size {width_px}×{height_px}: must be positive")
    return K, T, int(width_px), int(height_px)


def _shaded_renderer(textured_mesh, shade):
    """A :class:`geometry.raycast.MeshRenderer` whose shading is ``shade(tri, bary)``."""

    class _Shaded(MeshRenderer):
        def shade(self, tri, bary):
            return shade(tri, bary)
    return _Shaded(textured_mesh)


class MeshRendering:
    """Renders a :class:`~geometry.mesh.Mesh` (textured, vertex-coloured or plain)."""

    def __init__(self, mesh: Mesh):
        if not len(mesh.triangles):
            raise ValueError("an empty mesh cannot be rendered")
        self.mesh = mesh
        if not mesh.textured and mesh.vertex_colors is not None:
            self._renderer = _shaded_renderer(mesh, self.shade)
        else:
            self._renderer = MeshRenderer(mesh)

    def shade(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Colours (…, 3) uint8 BGR at hits ``tri`` (−1: none, black) with barycentric (u, v)."""
        if self.mesh.textured or self.mesh.vertex_colors is None:
            return self._renderer.shade(tri, bary)          # the texture (or grey) shading
        out = np.zeros(tri.shape + (3,), np.uint8)
        hit = tri >= 0
        if hit.any():
            b = bary[hit].astype(np.float64)
            w = np.stack([1 - b[:, 0] - b[:, 1], b[:, 0], b[:, 1]], 1)
            c = self.mesh.vertex_colors[self.mesh.triangles[tri[hit]]].astype(np.float64)
            out[hit] = np.clip(np.rint(np.einsum("nk,nkc->nc", w, c)), 0, 255).astype(np.uint8)
        return out

    def render(self, K, world_to_camera, width_px: int, height_px: int) -> Rendering:
        K, T, w, h = _check_camera(K, world_to_camera, width_px, height_px)
        r = self._renderer.render(K, T, w, h)
        return Rendering(r.image, np.where(r.triangle >= 0, r.depth, np.inf))


class TransferRenderer(MeshRendering):
    """The geometry of ``mesh`` coloured by ``source`` (a :class:`MeshRendering`): each hit takes
    the colour of the closest point on the source's surface."""

    def __init__(self, mesh: Mesh, source: MeshRendering):
        import open3d as o3d
        if not len(mesh.triangles):
            raise ValueError("an empty mesh cannot be rendered")
        self.mesh = Mesh(mesh.vertices, mesh.triangles, path=mesh.path)
        self.source = source
        self._o3d = o3d
        self._closest = o3d.t.geometry.RaycastingScene()
        self._closest.add_triangles(o3d.core.Tensor(source.mesh.vertices.astype(np.float32)),
                                    o3d.core.Tensor(source.mesh.triangles.astype(np.uint32)))
        self._renderer = _shaded_renderer(self.mesh, self.shade)

    def shade(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        out = np.zeros(tri.shape + (3,), np.uint8)
        hit = tri >= 0
        if not hit.any():
            return out
        b = bary[hit].astype(np.float64)
        corners = self.mesh.vertices[self.mesh.triangles[tri[hit]]]
        p = (1 - b[:, 0] - b[:, 1])[:, None] * corners[:, 0] + b[:, 0:1] * corners[:, 1] + b[:, 1:2] * corners[:, 2]
        q = self._closest.compute_closest_points(self._o3d.core.Tensor(p.astype(np.float32)))
        out[hit] = self.source.shade(q["primitive_ids"].numpy().astype(np.int64), q["primitive_uvs"].numpy())
        return out


def default_point_radius_m(points: np.ndarray, *, sample: int = 20000, seed: int = 0) -> float:
    """0.75 × the median nearest-neighbour distance of (a seeded sample of) the points."""
    from scipy.spatial import cKDTree
    P = np.asarray(points, np.float64)
    if len(P) < 2:
        return 0.01
    rng = np.random.default_rng(seed)
    q = P[rng.choice(len(P), min(sample, len(P)), replace=False)]
    d, _ = cKDTree(P).query(q, k=2)
    spacing = float(np.median(d[:, 1]))
    return 0.75 * spacing if spacing > 0 else 0.01


class PointCloudRenderer:
    """Z-buffered disc splats of a coloured point cloud (module docstring).

    Parameters
    ----------
    cloud : PointCloud
        ``points`` (N, 3) metres, world frame; ``colors`` (N, 3) uint8 BGR.
    radius_m : float, optional
        Disc radius (default: :func:`default_point_radius_m`).
    max_radius_px : int
        Discs are capped at this radius (a point right in front of the lens would cover the image).
    """

    def __init__(self, cloud: PointCloud, *, radius_m: float | None = None, max_radius_px: int = 8):
        self.points = np.asarray(cloud.points, np.float64).reshape(-1, 3)
        self.colors = np.asarray(cloud.colors, np.uint8).reshape(-1, 3)
        if len(self.points) != len(self.colors):
            raise ValueError(f"{len(self.points)} points but {len(self.colors)} colours")
        self.radius_m = float(radius_m) if radius_m is not None else default_point_radius_m(self.points)
        self.max_radius_px = int(max_radius_px)

    def render(self, K, world_to_camera, width_px: int, height_px: int) -> Rendering:
        K, T, w, h = _check_camera(K, world_to_camera, width_px, height_px)
        image = np.zeros((h, w, 3), np.uint8)
        depth = np.full((h, w), np.inf)
        X = self.points @ T[:3, :3].T + T[:3, 3]
        z = X[:, 2]
        front = z > 1e-6
        idx = np.nonzero(front)[0]
        X, z = X[front], z[front]
        u = K[0, 0] * X[:, 0] / z + K[0, 1] * X[:, 1] / z + K[0, 2]
        v = K[1, 1] * X[:, 1] / z + K[1, 2]
        f = 0.5 * (K[0, 0] + K[1, 1])
        r_px = np.minimum(self.radius_m * f / z, self.max_radius_px)
        level = np.floor(r_px).astype(np.int64)
        pix_all, z_all, who_all = [], [], []
        for k in np.unique(level):
            sel = np.nonzero(level == k)[0]
            us, vs, zs, rs = u[sel], v[sel], z[sel], r_px[sel]
            cu, cv_ = np.rint(us).astype(np.int64), np.rint(vs).astype(np.int64)
            inside = (cu >= -k) & (cu < w + k) & (cv_ >= -k) & (cv_ < h + k)
            sel, us, vs, zs, rs, cu, cv_ = sel[inside], us[inside], vs[inside], zs[inside], rs[inside], cu[inside], cv_[inside]
            for dy in range(-k - 1, k + 2):
                for dx in range(-k - 1, k + 2):
                    pu, pv = cu + dx, cv_ + dy
                    # a pixel is covered when its centre is within the disc (the nearest pixel always is)
                    ok = ((pu - us) ** 2 + (pv - vs) ** 2 <= np.maximum(rs, 0.5) ** 2) | ((dx == 0) & (dy == 0))
                    ok &= (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
                    if ok.any():
                        pix_all.append(pv[ok] * w + pu[ok])
                        z_all.append(zs[ok])
                        who_all.append(sel[ok])
        if pix_all:
            pix, zz, who = np.concatenate(pix_all), np.concatenate(z_all), np.concatenate(who_all)
            order = np.lexsort((zz, pix))
            pix, zz, who = pix[order], zz[order], who[order]
            first = np.r_[True, pix[1:] != pix[:-1]]
            pix, zz, who = pix[first], zz[first], who[first]
            depth.reshape(-1)[pix] = zz
            image.reshape(-1, 3)[pix] = self.colors[idx[who]]
        return Rendering(image, depth)


def renderer(geometry: Mesh | PointCloud, **kw):
    """The renderer of a mesh or a point cloud (``kw``: :class:`PointCloudRenderer`'s options)."""
    if isinstance(geometry, PointCloud):
        return PointCloudRenderer(geometry, **kw)
    if isinstance(geometry, Mesh):
        return MeshRendering(geometry)
    raise ValueError(f"cannot render a {type(geometry).__name__}: a Mesh or a PointCloud")
