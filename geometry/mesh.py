"""The one mesh type: triangles, optionally textured (per-corner texture coordinates and a
material per triangle) or vertex-coloured, and what is computed on it without rendering.

Texture coordinates follow OBJ: u right, v up from the image's bottom edge, texel centres at
(i + 0.5) / size; NaN where a face has none. Generated meshes (the simulator's) keep theirs as
float64, so that the image-convention float32 values they were made from come back exactly
(:func:`image_uvs`); read meshes keep the file's float32.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Texture", "Mesh", "obj_uvs", "image_uvs", "concatenate", "sample_surface"]


@dataclass(frozen=True)
class Texture:
    """A texture image. ``channels`` is its channel order: ``"bgr"`` (OpenCV's, how image files
    are read) or ``"rgb"`` (the simulator's); renders come back in the same order.
    ``texel_m`` is the size of one texel on the surface (metres), which picks a mip level;
    None where unknown (no mip-mapping)."""
    image: np.ndarray
    texel_m: float | None = None
    name: str = ""
    channels: str = "bgr"


@dataclass
class Mesh:
    """Triangles in the producer's units (metres for the station's own meshes; a photogrammetry
    mesh's are arbitrary).

    Attributes
    ----------
    vertices : (V, 3) float64
    triangles : (T, 3) int
    vertex_colors : (V, 3) uint8 BGR, or None
    uvs : (T, 3, 2) float, per-corner texture coordinates (module docstring), or None
    material : (T,) int32 index into ``textures`` (−1: untextured, rendered grey), or None
    textures : list of :class:`Texture`
    path : the file it was read from, or None
    """
    vertices: np.ndarray
    triangles: np.ndarray
    vertex_colors: np.ndarray | None = None
    uvs: np.ndarray | None = None
    material: np.ndarray | None = None
    textures: list[Texture] = field(default_factory=list)
    path: Path | None = None

    def __len__(self) -> int:
        return len(self.triangles)

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def textured(self) -> bool:
        """Whether it carries texture images to colour it by."""
        return bool(self.textures) and self.uvs is not None and self.material is not None

    @property
    def extent(self) -> float:
        """Diagonal of the bounding box (mesh units)."""
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))

    def transformed(self, T: np.ndarray) -> "Mesh":
        """The mesh moved by a 4×4 transform (rigid or similarity)."""
        v = self.vertices @ T[:3, :3].T + T[:3, 3]
        return Mesh(v, self.triangles, self.vertex_colors, self.uvs, self.material, self.textures, self.path)


def obj_uvs(image_uv: np.ndarray) -> np.ndarray:
    """Image-convention texture coordinates (v down, float32) as OBJ's (v up), in float64 so
    that :func:`image_uvs` gives the float32 values back bit for bit."""
    uv = np.asarray(image_uv, np.float32).astype(np.float64)
    uv[..., 1] = 1.0 - uv[..., 1]
    return uv


def image_uvs(uvs: np.ndarray) -> np.ndarray:
    """OBJ texture coordinates as the image's (u right, v down), float32."""
    uv = np.asarray(uvs, np.float64).copy()
    uv[..., 1] = 1.0 - uv[..., 1]
    return uv.astype(np.float32)


def concatenate(meshes: list[Mesh]) -> Mesh:
    """One textured mesh from many; textures are shared by identity, not copied."""
    verts, tris, uvs, tex_idx, textures = [], [], [], [], []
    index_of: dict[int, int] = {}
    offset = 0
    for m in meshes:
        remap = []
        for t in m.textures:
            if id(t) not in index_of:
                index_of[id(t)] = len(textures)
                textures.append(t)
            remap.append(index_of[id(t)])
        verts.append(m.vertices)
        tris.append(m.triangles + offset)
        uvs.append(m.uvs)
        tex_idx.append(np.asarray(remap, np.int32)[m.material] if len(remap) else m.material)
        offset += len(m.vertices)
    if not meshes:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), uvs=np.zeros((0, 3, 2)),
                    material=np.zeros(0, np.int32))
    return Mesh(np.concatenate(verts), np.concatenate(tris).astype(np.int32), uvs=np.concatenate(uvs),
                material=np.concatenate(tex_idx).astype(np.int32), textures=textures)


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int, *, seed: int = 0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points (n, 3) spread uniformly over the surface's area (seeded), and the unit
    normals of the faces they lie on."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(triangles, np.int64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    if not len(F) or not area.sum() > 0:
        raise ValueError("a mesh with no area has no surface to sample")
    rng = np.random.default_rng(seed)
    t = rng.choice(len(F), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * a[t] + (s * (1 - r2))[:, None] * b[t] + (s * r2)[:, None] * c[t]
    return pts, cross[t] / area[t, None]
