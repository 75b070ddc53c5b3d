"""OBJ files: a textured OBJ read into a :class:`~geometry.mesh.Mesh`, a mesh written as one
(its textures packed into one atlas), a geometry-only OBJ (``v`` and ``f`` lines), and a scaled
copy.

Open3D's OBJ reader drops textures it cannot decode and non-triangle faces (the shared
``crate.obj`` loads with no texture and no faces), so the OBJ is read here: ``v``, ``vt``,
``f`` (polygons fanned into triangles; ``v``, ``v/t``, ``v/t/n``, ``v//n``, negative indices),
``mtllib``/``usemtl`` with each material's ``map_Kd``.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from . import GeometryError
from .mesh import Mesh, Texture

__all__ = ["read_obj", "scale_obj", "write_obj", "pack_atlas", "write_obj_geometry", "obj_bytes"]


def _materials(mtl: Path, where: str) -> dict[str, Path]:
    out, name = {}, None
    try:
        lines = mtl.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise GeometryError(f"{where}: cannot read its material library {mtl} ({e.strerror})") from None
    for line in lines:
        parts = line.strip().split(maxsplit=1)
        if not parts:
            continue
        if parts[0] == "newmtl" and len(parts) > 1:
            name = parts[1].strip()
        elif parts[0] == "map_Kd" and name is not None and len(parts) > 1:
            # Options (-s, -o …) may precede the file name, which is the last token.
            out[name] = mtl.parent / parts[1].split()[-1]
    return out


def read_obj(path: str | os.PathLike) -> Mesh:
    """Read a textured OBJ; a one-line :class:`GeometryError` names the file and what is wrong.
    Texture images are BGR (as OpenCV reads them)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise GeometryError(f"{path}: cannot read ({e.strerror or e})") from None
    verts, tex, faces, face_mat = [], [], [], []
    mat_files: dict[str, Path] = {}
    mat_index: dict[str, int] = {}
    current = -1
    for line_no, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        key = parts[0]
        try:
            if key == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif key == "vt":
                tex.append([float(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0])
            elif key == "f":
                corners = []
                for token in parts[1:]:
                    idx = token.split("/")
                    v = int(idx[0])
                    t = int(idx[1]) if len(idx) > 1 and idx[1] else 0
                    corners.append((v - 1 if v > 0 else len(verts) + v,
                                    (t - 1 if t > 0 else len(tex) + t) if t else -1))
                if len(corners) < 3:
                    raise ValueError("a face needs 3 vertices")
                for k in range(1, len(corners) - 1):
                    faces.append((corners[0], corners[k], corners[k + 1]))
                    face_mat.append(current)
            elif key == "mtllib":
                mat_files.update(_materials(path.parent / " ".join(parts[1:]), str(path)))
            elif key == "usemtl":
                name = " ".join(parts[1:])
                current = mat_index.setdefault(name, len(mat_index)) if name in mat_files else -1
        except (ValueError, IndexError) as e:
            raise GeometryError(f"{path}:{line_no}: malformed {key!r} line ({e})") from None
    if not faces:
        raise GeometryError(f"{path}: no faces")
    f = np.asarray(faces, np.int64)                       # (T, 3, 2): vertex, texcoord
    V = np.asarray(verts, np.float64)
    if f[..., 0].min() < 0 or f[..., 0].max() >= len(V):
        raise GeometryError(f"{path}: a face refers to a vertex that does not exist ({len(V)} vertices)")
    T = np.asarray(tex, np.float32).reshape(-1, 2)
    ti = f[..., 1]
    if ti.max(initial=-1) >= len(T):
        raise GeometryError(f"{path}: a face refers to a texture coordinate that does not exist ({len(T)})")
    uvs = np.full(ti.shape + (2,), np.nan, np.float32)
    has = ti >= 0
    uvs[has] = T[ti[has]]
    textures = []
    for name in sorted(mat_index, key=mat_index.get):
        img = cv2.imread(str(mat_files[name]), cv2.IMREAD_COLOR)
        if img is None:
            raise GeometryError(f"{path}: texture {mat_files[name]} of material {name!r} cannot be read")
        textures.append(Texture(img, name=name))
    return Mesh(V, f[..., 0], uvs=uvs, material=np.asarray(face_mat, np.int32), textures=textures, path=path)


def scale_obj(src: str | os.PathLike, dst: str | os.PathLike, factor: float) -> Path:
    """Copy an OBJ with every vertex multiplied by ``factor``; material library and textures
    are copied beside it, so the copy renders as the original."""
    src, dst = Path(src), Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for line in src.read_text(encoding="utf-8", errors="replace").splitlines():
        parts = line.split()
        if parts and parts[0] == "v":
            xyz = np.array(parts[1:4], float) * factor
            line = "v " + " ".join(f"{x:.7g}" for x in xyz) + ("" if len(parts) <= 4 else " " + " ".join(parts[4:]))
        elif parts and parts[0] == "mtllib":
            mtl = src.parent / " ".join(parts[1:])
            if mtl.exists() and mtl.resolve() != (dst.parent / mtl.name).resolve():
                shutil.copy(mtl, dst.parent / mtl.name)
                for tex in set(_materials(mtl, str(src)).values()):
                    if tex.exists() and tex.resolve() != (dst.parent / tex.name).resolve():
                        shutil.copy(tex, dst.parent / tex.name)
        out.append(line)
    dst.write_text("\n".join(out) + "\n", encoding="utf-8")
    return dst




def pack_atlas(images: list[np.ndarray], width_px: int = 4096, pad_px: int = 2
               ) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Shelf-pack images into one atlas; returns it and each image's top-left (x, y).

    Each image is surrounded by ``pad_px`` of its own replicated border so bilinear
    lookups near a seam never reach a neighbour.
    """
    order = sorted(range(len(images)), key=lambda i: -images[i].shape[0])
    pos: list[tuple[int, int]] = [(0, 0)] * len(images)
    x = y = shelf_h = 0
    for i in order:
        h, w = images[i].shape[:2]
        if w + 2 * pad_px > width_px:
            raise ValueError(f"texture {w} px wide does not fit a {width_px} px atlas")
        if x + w + 2 * pad_px > width_px:
            x, y, shelf_h = 0, y + shelf_h, 0
        pos[i] = (x + pad_px, y + pad_px)
        x += w + 2 * pad_px
        shelf_h = max(shelf_h, h + 2 * pad_px)
    atlas = np.zeros((y + shelf_h, width_px, 3), np.uint8)
    for i, (px, py) in enumerate(pos):
        padded = cv2.copyMakeBorder(images[i], pad_px, pad_px, pad_px, pad_px, cv2.BORDER_REPLICATE)
        h, w = padded.shape[:2]
        atlas[py - pad_px:py - pad_px + h, px - pad_px:px - pad_px + w] = padded
    return atlas, pos


def write_obj(path: str | os.PathLike, mesh: Mesh) -> Path:
    """``NAME.obj`` + ``NAME.mtl`` + ``NAME.png`` (every texture packed into one atlas) of a
    mesh whose every triangle is textured."""
    path = Path(path)
    if not mesh.textured or np.any(mesh.material < 0):
        raise ValueError(f"{path}: write_obj takes a mesh whose every triangle is textured")
    if len({t.channels for t in mesh.textures}) > 1:
        raise ValueError(f"{path}: the textures mix channel orders")
    path.parent.mkdir(parents=True, exist_ok=True)
    atlas, pos = pack_atlas([t.image for t in mesh.textures])
    H, W = atlas.shape[:2]
    sizes = np.array([t.image.shape[1::-1] for t in mesh.textures], np.float64)   # (w, h)
    offs = np.array(pos, np.float64)
    k = mesh.material
    uv = mesh.uvs.astype(np.float64)
    au = (offs[k, 0][:, None] + uv[..., 0] * sizes[k, 0][:, None]) / W
    av = (offs[k, 1][:, None] + (1.0 - uv[..., 1]) * sizes[k, 1][:, None]) / H      # from the atlas's top
    cv2.imwrite(str(path.with_suffix(".png")), atlas[..., ::-1] if mesh.textures[0].channels == "rgb" else atlas)
    name = path.stem
    path.with_suffix(".mtl").write_text(f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {name}.png\n")
    n_t = mesh.n_triangles
    vt = np.stack([au.ravel(), 1.0 - av.ravel()], 1)
    f_v = mesh.triangles + 1
    f_t = np.arange(3 * n_t).reshape(n_t, 3) + 1
    with open(path, "w") as f:
        f.write(f"mtllib {name}.mtl\n")
        np.savetxt(f, mesh.vertices, fmt="v %.6f %.6f %.6f")
        np.savetxt(f, vt, fmt="vt %.7f %.7f")
        f.write(f"usemtl {name}\n")
        np.savetxt(f, np.stack([f_v[:, 0], f_t[:, 0], f_v[:, 1], f_t[:, 1], f_v[:, 2], f_t[:, 2]], 1),
                   fmt="f %d/%d %d/%d %d/%d")
    return path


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
