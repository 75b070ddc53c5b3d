"""Ray casting a :class:`~geometry.mesh.Mesh` on the CPU (Open3D's ``RaycastingScene``), and
its texture colour at the hits: bilinear from the full-resolution texture (:meth:`MeshRenderer.shade`,
what a photogrammetry mesh's renders use), or mip-mapped and trilinear by each pixel's footprint
(:meth:`MeshRenderer.albedo`, what the simulator uses so that far or oblique surfaces do not
alias: calibration corners depend on it).

Cameras are pinholes with OpenCV intrinsics (pixel centres at integer coordinates) and
world→camera poses in mesh units.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .mesh import Mesh, image_uvs

__all__ = ["MeshRenderer", "Render", "Hits"]


@dataclass
class Render:
    """One ray-cast view: ``image`` uint8 in the textures' channel order (grey 128 on untextured
    faces, 0 where nothing is hit), ``depth`` z along the optical axis in mesh units (inf where
    nothing is hit), ``triangle`` hit (−1: none)."""
    image: np.ndarray
    depth: np.ndarray
    triangle: np.ndarray


@dataclass
class Hits:
    """Hits of camera-frame rays with z = 1, so the distance along a ray is the z-depth."""
    depth_z: np.ndarray      # (N,) float32 z in the camera frame, inf where nothing was hit
    triangle: np.ndarray     # (N,) int64, −1 where nothing was hit
    bary: np.ndarray         # (N, 2) float32, Open3D's (u, v): hit = (1-u-v)·v0 + u·v1 + v·v2
    normal_world: np.ndarray  # (N, 3) float32 unit face normals

    @property
    def hit(self) -> np.ndarray:
        return self.triangle >= 0


class MeshRenderer:
    """Renders one mesh from any camera. Build once per geometry state (the BVH build is cheap);
    ``mipmaps=True`` also builds each texture's mip pyramid, which :meth:`albedo` samples."""

    def __init__(self, mesh: Mesh, *, mipmaps: bool = False):
        import open3d as o3d
        self.mesh = mesh
        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        if mesh.n_triangles:
            self._scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                      o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        self._pyramids = [_mip_pyramid(t.image) for t in mesh.textures] if mipmaps else None
        self._image_uvs = image_uvs(mesh.uvs) if mipmaps and mesh.uvs is not None else None

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray hits: distance along each (not necessarily unit) direction, triangle id (−1 for
        a miss), barycentric (u, v) — for rays of shape (..., 3)."""
        o3d = self._o3d
        shape = origins.shape[:-1]
        rays = np.concatenate([origins.reshape(-1, 3), directions.reshape(-1, 3)], 1).astype(np.float32)
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().astype(np.float64)
        tri = hit["primitive_ids"].numpy().astype(np.int64)
        tri[~np.isfinite(t)] = -1
        return t.reshape(shape), tri.reshape(shape), hit["primitive_uvs"].numpy().reshape(shape + (2,))

    def cast_camera(self, world_to_camera: np.ndarray, rays_cam: np.ndarray) -> Hits:
        """Cast camera-frame rays of shape (N, 3) (z = 1) from the camera of ``world_to_camera``."""
        o3d = self._o3d
        R, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
        centre = -R.T @ t
        dirs = rays_cam @ R                      # R.T @ ray, for each row
        rays = np.concatenate([np.broadcast_to(centre, dirs.shape), dirs], axis=1).astype(np.float32)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
        tri = ans["primitive_ids"].numpy().astype(np.int64)
        miss = tri == o3d.t.geometry.RaycastingScene.INVALID_ID
        tri[miss] = -1
        depth = ans["t_hit"].numpy()
        depth[miss] = np.inf
        return Hits(depth, tri, ans["primitive_uvs"].numpy(), ans["primitive_normals"].numpy())

    def render(self, K: np.ndarray, world_to_camera: np.ndarray, width_px: int, height_px: int) -> Render:
        u, v = np.meshgrid(np.arange(width_px, dtype=np.float64), np.arange(height_px, dtype=np.float64))
        dirs_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        R, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
        origin = -R.T @ t
        dirs = dirs_cam @ R                    # (R^T d) for each row d
        depth, tri, bary = self.cast(np.broadcast_to(origin, dirs.shape), dirs)
        return Render(self.shade(tri, bary), depth, tri)

    def shade(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Texture colour at hits (bilinear, full resolution), mid-grey for untextured faces,
        black for misses."""
        out = np.zeros(tri.shape + (3,), np.uint8)
        hit = tri >= 0
        if not hit.any():
            return out
        t = tri[hit]
        colours = np.full((len(t), 3), 128, np.uint8)
        if self.mesh.textured:
            b = bary[hit].astype(np.float32)
            w = np.stack([1 - b[:, 0] - b[:, 1], b[:, 0], b[:, 1]], 1)
            uv = np.einsum("nk,nkc->nc", w, self.mesh.uvs[t])
            mat = self.mesh.material[t]
            for m, tex in enumerate(self.mesh.textures):
                sel = (mat == m) & np.isfinite(uv[:, 0])
                if not sel.any():
                    continue
                h, w_ = tex.image.shape[:2]
                uv_m = uv[sel]
                uv_m = np.where((uv_m < 0) | (uv_m > 1), uv_m % 1.0, uv_m)      # repeating textures
                x = uv_m[:, 0] * w_ - 0.5
                y = (1.0 - uv_m[:, 1]) * h - 0.5
                colours[sel] = _sample(tex.image, x, y, 4096)
        out[hit] = colours
        return out

    def albedo(self, hits: Hits, footprint_m: np.ndarray) -> np.ndarray:
        """Texture colour (N, 3) float32 in [0, 1] at the hits; black where nothing was hit.

        ``footprint_m`` (N,) is the size of one pixel on the surface, which selects the mip
        level (trilinear between the two nearest) by each texture's ``texel_m``.
        """
        if self._pyramids is None:
            raise ValueError("albedo samples mip pyramids: build the renderer with mipmaps=True")
        out = np.zeros((hits.triangle.shape[0], 3), np.float32)
        idx = np.flatnonzero(hits.hit)
        if idx.size == 0:
            return out
        tri = hits.triangle[idx]
        b = hits.bary[idx]
        uvs = self._image_uvs[tri]                              # (n, 3, 2)
        uv = (1 - b[:, :1] - b[:, 1:]) * uvs[:, 0] + b[:, :1] * uvs[:, 1] + b[:, 1:] * uvs[:, 2]
        tex_of = self.mesh.material[tri]
        # One contiguous slice per texture instead of a boolean mask per texture.
        order = np.argsort(tex_of, kind="stable")
        ks, starts = np.unique(tex_of[order], return_index=True)
        ends = np.append(starts[1:], order.size)
        fp = footprint_m[idx]
        for k, a, b_ in zip(ks, starts, ends):
            sel = order[a:b_]
            texture = self.mesh.textures[k]
            pyramid = self._pyramids[k]
            lod = np.log2(np.maximum(fp[sel] / texture.texel_m, 1e-6))
            lod = np.clip(lod, 0, len(pyramid) - 1)
            out[idx[sel]] = _sample_trilinear(pyramid, uv[sel], lod)
        return out


def _sample(image: np.ndarray, x: np.ndarray, y: np.ndarray, cols: int) -> np.ndarray:
    """Bilinear samples of ``image`` at pixel coordinates (x, y), clamped at the borders.

    ``cv2.remap`` does the interpolation (an order of magnitude faster than numpy fancy
    indexing); it takes maps under 32767 wide, so the points go in rows of ``cols``."""
    n = len(x)
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(image, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


def _mip_pyramid(image: np.ndarray) -> list[np.ndarray]:
    # Box-filtered halving keeps texel centres where the sampler expects them
    # (level-L texel i centred at (i + 0.5) / width_L); cv2.pyrDown centres texel i on the
    # finer texel 2i, which shifts far textures by up to half a pixel.
    levels = [image.astype(np.float32) / 255.0]
    while min(levels[-1].shape[:2]) >= 2:
        h, w = levels[-1].shape[:2]
        levels.append(cv2.resize(levels[-1], (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA))
    return levels


def _sample_trilinear(pyramid: list[np.ndarray], uv: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Image-convention (u, v) between the two mip levels around ``lod``."""
    lo = np.floor(lod).astype(np.int64)
    frac = (lod - lo)[:, None].astype(np.float32)
    out = np.empty((uv.shape[0], 3), np.float32)
    for level in np.unique(lo):
        sel = lo == level
        img, nxt = pyramid[level], pyramid[min(level + 1, len(pyramid) - 1)]
        a = _sample(img, uv[sel, 0] * img.shape[1] - 0.5, uv[sel, 1] * img.shape[0] - 0.5, 1024)
        b = _sample(nxt, uv[sel, 0] * nxt.shape[1] - 0.5, uv[sel, 1] * nxt.shape[0] - 0.5, 1024)
        out[sel] = a * (1 - frac[sel]) + b * frac[sel]
    return out
