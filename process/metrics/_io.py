"""Reading the geometry the metrics take: meshes (textured OBJ, PLY with faces) and coloured
point clouds (PLY), into plain arrays."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geometry.mesh import Mesh

from ..ptcl import PointCloud

__all__ = ["load_mesh", "load_cloud", "load_geometry", "mesh_from_arrays"]


def mesh_from_arrays(vertices, triangles, vertex_colors=None) -> Mesh:
    return Mesh(np.asarray(vertices, np.float64).reshape(-1, 3), np.asarray(triangles, np.int64).reshape(-1, 3),
                None if vertex_colors is None else np.asarray(vertex_colors, np.uint8).reshape(-1, 3))


def load_mesh(path: str | os.PathLike) -> Mesh:
    """A mesh file: ``.obj`` (textured, by :func:`geometry.obj.read_obj`) or ``.ply`` with faces
    (Open3D's reader; vertex colours kept). One-line ``ValueError`` on anything else."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such mesh file")
    ext = path.suffix.lower()
    if ext == ".obj":
        from geometry.obj import read_obj
        return read_obj(path)
    if ext == ".ply":
        import open3d as o3d
        from geometry.ply import ply_problem
        if why := ply_problem(path):            # Open3D reads a damaged PLY as an empty one
            raise ValueError(f"{path}: {why}")
        m = o3d.io.read_triangle_mesh(str(path))
        tris = np.asarray(m.triangles, np.int64)
        if not len(tris):
            raise ValueError(f"{path}: a PLY with no faces is a point cloud, not a mesh")
        cols = None
        if m.has_vertex_colors():
            cols = np.round(np.asarray(m.vertex_colors)[:, ::-1] * 255).astype(np.uint8)
        return Mesh(np.asarray(m.vertices, np.float64), tris, cols, path=path)
    raise ValueError(f"{path}: a mesh is .obj or .ply")


def load_cloud(path: str | os.PathLike) -> PointCloud:
    """A point cloud PLY (x y z, optional red green blue): float32 metres, BGR colours (grey when none)."""
    from geometry.ply import read_ply
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such point cloud file")
    f = read_ply(path)
    if not all(k in f for k in "xyz"):
        raise ValueError(f"{path}: no x y z vertex properties")
    pts = np.stack([f["x"], f["y"], f["z"]], 1).astype(np.float32)
    if all(k in f for k in ("red", "green", "blue")):
        cols = np.stack([f["blue"], f["green"], f["red"]], 1).astype(np.uint8)
    else:
        cols = np.full((len(pts), 3), 128, np.uint8)
    return PointCloud(pts, cols, np.full(len(pts), -1, np.int8))


def load_geometry(path: str | os.PathLike) -> Mesh | PointCloud:
    """A mesh if the file has faces, else a point cloud."""
    path = Path(path)
    if path.suffix.lower() == ".obj":
        return load_mesh(path)
    if path.suffix.lower() == ".ply":
        if _ply_has_faces(path):
            return load_mesh(path)
        return load_cloud(path)
    raise ValueError(f"{path}: geometry is .obj or .ply")


def _ply_has_faces(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            for _ in range(200):
                line = f.readline()
                if not line or line.strip() == b"end_header":
                    break
                words = line.split()
                if len(words) >= 3 and words[0] == b"element" and words[1] == b"face":
                    return int(words[2]) > 0
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    return False
