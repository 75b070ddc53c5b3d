"""Builders of the synthetic world's textured meshes (:class:`geometry.mesh.Mesh`): quads,
boxes, spheres.

Texture coordinates are laid out in the image's convention (u right, v down, both in [0, 1]
of the texture image) and stored as the mesh's (OBJ's v up, :func:`geometry.mesh.obj_uvs`).
The textures are RGB (:mod:`sim.textures`); ``texel_m`` picks the renderer's mip level.
"""
from __future__ import annotations

import numpy as np

from geometry.mesh import Mesh, Texture, concatenate, obj_uvs

__all__ = ["quad", "box", "uv_sphere"]


def _textured(verts, tris, image_uv, texture: Texture) -> Mesh:
    return Mesh(verts, tris, uvs=obj_uvs(image_uv[tris].astype(np.float32)),
                material=np.zeros(len(tris), np.int32), textures=[texture])


def quad(origin, edge_u, edge_v, texture: Texture, uv_rect=(0.0, 0.0, 1.0, 1.0), subdiv: int = 1) -> Mesh:
    """A planar rectangle ``origin + s·edge_u + t·edge_v`` (s, t ∈ [0, 1]).

    Texture u follows ``edge_u`` and v follows ``edge_v``. The face normal is
    ``edge_v × edge_u``: a quad whose edge_u points right and edge_v down in a camera's image
    faces that camera, with its texture upright. ``subdiv`` splits it into a grid.
    """
    o, eu, ev = (np.asarray(x, dtype=np.float64) for x in (origin, edge_u, edge_v))
    u0, v0, u1, v1 = uv_rect
    n = subdiv + 1
    s, t = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    verts = o + s.reshape(-1, 1) * eu + t.reshape(-1, 1) * ev
    uv = np.stack([u0 + s.ravel() * (u1 - u0), v0 + t.ravel() * (v1 - v0)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    tris = np.concatenate([np.stack([a, c, b], 1), np.stack([a, d, c], 1)]).astype(np.int32)
    return _textured(verts, tris, uv, texture)


def box(center, size, textures: Texture | list[Texture], R: np.ndarray | None = None) -> Mesh:
    """An axis-aligned (then rotated by R about its centre) box with outward faces.

    ``textures`` is one texture for all faces or six: +x, −x, +y, −y, +z (top), −z (bottom).
    """
    c = np.asarray(center, dtype=np.float64)
    hx, hy, hz = np.asarray(size, dtype=np.float64) / 2
    tex = textures if isinstance(textures, list) else [textures] * 6
    X, Y, Z = np.array([hx, 0, 0]), np.array([0, hy, 0]), np.array([0, 0, hz])
    # Each face as (origin, edge_u, edge_v) with edge_v × edge_u pointing outward.
    faces = [
        (X - Y + Z, 2 * Y, -2 * Z),      # +x
        (-X + Y + Z, -2 * Y, -2 * Z),    # −x
        (X + Y + Z, -2 * X, -2 * Z),     # +y
        (-X - Y + Z, 2 * X, -2 * Z),     # −y
        (-X + Y + Z, 2 * X, -2 * Y),     # +z
        (-X - Y - Z, 2 * X, 2 * Y),      # −z
    ]
    parts = [quad(o, eu, ev, t) for (o, eu, ev), t in zip(faces, tex)]
    m = concatenate(parts)
    Rm = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    m.vertices = m.vertices @ Rm.T + c
    return m


def uv_sphere(center, radius_m: float, texture: Texture, n_lat: int = 12, n_lon: int = 24) -> Mesh:
    """A sphere with outward faces, texture wrapped in longitude (u) and latitude (v)."""
    lat = np.linspace(0, np.pi, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon + 1)
    LON, LAT = np.meshgrid(lon, lat)
    verts = np.stack([np.sin(LAT) * np.cos(LON), np.sin(LAT) * np.sin(LON), np.cos(LAT)], -1).reshape(-1, 3)
    verts = verts * radius_m + np.asarray(center, dtype=np.float64)
    uv = np.stack([LON.ravel() / (2 * np.pi), LAT.ravel() / np.pi], 1)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    tris = np.concatenate([np.stack([a, c, b], 1), np.stack([a, d, c], 1)]).astype(np.int32)
    area2 = np.linalg.norm(np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]]), axis=1)
    tris = tris[area2 > 1e-12]      # the poles' zero-area triangles
    return _textured(verts, tris, uv, texture)
