"""Binary little-endian PLY of vertex properties (point clouds, Gaussian splats) and of
triangle meshes, written atomically, and read back; every problem with a file is a one-line
:class:`~geometry.GeometryError` naming it."""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from . import GeometryError

__all__ = ["write_ply", "read_ply", "read_mesh_ply", "ply_problem", "point_fields"]

_TYPES = {np.dtype(np.float32): "float", np.dtype(np.float64): "double", np.dtype(np.uint8): "uchar",
          np.dtype(np.int32): "int", np.dtype(np.uint32): "uint", np.dtype(np.int16): "short",
          np.dtype(np.uint16): "ushort"}
_NUMPY = {v: k for k, v in _TYPES.items()} | {"float32": np.dtype(np.float32), "uint8": np.dtype(np.uint8),
                                              "char": np.dtype(np.int8), "float64": np.dtype(np.float64),
                                              "int32": np.dtype(np.int32), "uint32": np.dtype(np.uint32),
                                              "int16": np.dtype(np.int16), "uint16": np.dtype(np.uint16),
                                              "int8": np.dtype(np.int8)}


def point_fields(points: np.ndarray, colors: np.ndarray | None = None, normals: np.ndarray | None = None) -> dict:
    """The usual fields: x y z (float32), nx ny nz, red green blue (uint8, from BGR colours)."""
    f = {k: points[:, i].astype(np.float32) for i, k in enumerate("xyz")}
    if normals is not None:
        f |= {k: normals[:, i].astype(np.float32) for i, k in enumerate(("nx", "ny", "nz"))}
    if colors is not None:
        f |= {"red": colors[:, 2].astype(np.uint8), "green": colors[:, 1].astype(np.uint8),
              "blue": colors[:, 0].astype(np.uint8)}
    return f


def write_ply(path: str | os.PathLike, fields: Mapping[str, np.ndarray], faces: np.ndarray | None = None) -> Path:
    """One ``vertex`` element with the given properties, in order, and with ``faces`` (T, 3)
    a ``face`` element of triangles (``vertex_indices``, int32); written to a temporary name
    and renamed, so a PLY that exists is complete."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(fields)
    n = len(next(iter(fields.values()))) if names else 0
    dtype = np.dtype([(k, np.asarray(fields[k]).dtype.newbyteorder("<")) for k in names])
    rec = np.empty(n, dtype)
    for k in names:
        if len(fields[k]) != n:
            raise ValueError(f"{path}: property {k} has {len(fields[k])} values, {n} expected")
        rec[k] = fields[k]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_TYPES[np.dtype(dtype[k].newbyteorder('='))]} {k}" for k in names]
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
        face_rec = np.empty(len(faces), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
        face_rec["n"] = 3
        face_rec["i"] = faces
    header.append("end_header")
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rec.tobytes())
        if faces is not None:
            f.write(face_rec.tobytes())
    os.replace(tmp, path)
    return path


_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
          "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_FORMATS = ("binary_little_endian", "binary_big_endian", "ascii")


def _header(f, path: Path) -> tuple[str, list[tuple[str, int, list[tuple[str, str, str | None]]]]]:
    """(format, [(element, count, [(property, type, list count type or None)])]) of a PLY
    header; a :class:`GeometryError` naming the file when it is not one."""
    if f.readline().strip() != b"ply":
        raise GeometryError(f"{path}: not a PLY file (it does not start with 'ply')")
    fmt, elements = None, []
    for _ in range(10_000):
        line = f.readline()
        if not line:
            raise GeometryError(f"{path}: not a whole PLY file (the header has no end_header)")
        words = line.decode("ascii", "replace").split()
        try:
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and elements:
                types = words[2:4] if words[1] == "list" else words[1:2]
                if any(t not in _SIZES for t in types):
                    raise ValueError(types)
                if words[1] == "list":
                    elements[-1][2].append((words[4], words[3], words[2]))
                else:
                    elements[-1][2].append((words[2], words[1], None))
            elif words[0] == "end_header":
                break
            else:
                raise ValueError(words[0])
        except (IndexError, KeyError, ValueError):
            raise GeometryError(f"{path}: damaged PLY header line {line[:60]!r}") from None
    else:
        raise GeometryError(f"{path}: not a PLY file (no end_header in its first 10000 lines)")
    if fmt not in _FORMATS:
        raise GeometryError(f"{path}: PLY format {fmt!r} is not one of {', '.join(_FORMATS)}")
    return fmt, elements


def ply_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` is not a whole PLY (header, and for binary files a body as long as the header
    says: exact for fixed-size elements, triangles for lists), or None."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            fmt, elements = _header(f, path)
            body = path.stat().st_size - f.tell()
    except GeometryError as e:
        return str(e).removeprefix(f"{path}: ")
    if fmt == "ascii":
        return None
    need = 0
    for _, count, props in elements:
        # A list (the faces) is taken as triangles: what the station and Open3D write.
        need += count * sum(_SIZES[t] * (3 if lc else 1) + (_SIZES[lc] if lc else 0) for _, t, lc in props)
    if body < need:
        return f"truncated: the header promises {need} bytes of data, the file has {body}"
    if body > need and not any(lc for _, _, props in elements for _, _, lc in props):
        return f"{body - need} bytes beyond what the header describes"
    return None


def _records(f, path: Path, dtype: np.dtype, n: int, name: str) -> np.ndarray:
    """``n`` records of ``dtype`` read from ``f``; a :class:`GeometryError` when they are not all there."""
    raw = f.read(dtype.itemsize * n)
    if len(raw) < dtype.itemsize * n:
        raise GeometryError(f"{path}: truncated: the header promises {n} {name} records "
                           f"({dtype.itemsize * n} bytes), the file has {len(raw)}")
    return np.frombuffer(raw, dtype, count=n)


def _vertex_dtype(path: Path, fmt: str, elements) -> np.dtype:
    if fmt != "binary_little_endian":
        raise GeometryError(f"{path}: format {fmt}, only binary_little_endian is read")
    if not elements or any(lc for _, _, lc in elements[0][2]):
        raise GeometryError(f"{path}: the first element must hold fixed-size vertex properties")
    return np.dtype([(k, _NUMPY[t].newbyteorder("<")) for k, t, _ in elements[0][2]])


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The vertex properties of a binary little-endian PLY written by :func:`write_ply` (or any
    such PLY with one vertex element first); a :class:`GeometryError` naming the file when it
    is not a whole one."""
    path = Path(path)
    with open(path, "rb") as f:
        fmt, elements = _header(f, path)
        dtype = _vertex_dtype(path, fmt, elements)
        name, n, props = elements[0]
        data = _records(f, path, dtype, n, name)
    return {k: data[k].astype(data[k].dtype.newbyteorder("=")) for k, _, _ in props}


def read_mesh_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices (V, 3) float32, triangles (T, 3) int32 and vertex colours (V, 3) uint8 RGB (None
    without) of a binary little-endian mesh PLY as :func:`write_ply` writes one with faces
    (vertex element, then triangles). A tenth of Open3D's reading time, which a viewer playing
    a take needs; a :class:`GeometryError` naming the file when it is not such a whole one."""
    path = Path(path)
    with open(path, "rb") as f:
        fmt, elements = _header(f, path)
        vdt = _vertex_dtype(path, fmt, elements)
        if len(elements) < 2 or elements[1][0] != "face":
            raise GeometryError(f"{path}: a binary little-endian PLY with vertices then faces expected")
        v = _records(f, path, vdt, elements[0][1], elements[0][0])
        _, nf, fprops = elements[1]
        if len(fprops) != 1 or fprops[0][2] is None:
            raise GeometryError(f"{path}: faces must be one vertex_indices list")
        _, it, lc = fprops[0]
        fdt = np.dtype([("n", _NUMPY[lc].newbyteorder("<")), ("i", _NUMPY[it].newbyteorder("<"), (3,))])
        faces = _records(f, path, fdt, nf, "face")
    if nf and np.any(faces["n"] != 3):
        raise GeometryError(f"{path}: only triangles are read")
    V = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float32)
    C = np.stack([v["red"], v["green"], v["blue"]], 1).astype(np.uint8) if "red" in v.dtype.names else None
    return V, faces["i"].astype(np.int32), C
