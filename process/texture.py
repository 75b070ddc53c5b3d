"""Texturing a mesh from the views it was fused from, and writing it.

Each triangle is projected into every view; a view sees it when all three corners land in the
image and their z agrees with that view's depth within the depth noise (a nearer surface in
that view's depth means something occludes it; a farther one, that the view looks past its
edge). Among the views that see it, the one with the lowest aggregated z-error (the mean over
the corners) wins: its depth and the mesh agree best, so its colour belongs to this surface.
Views within ``tie_m`` of the best are a tie, broken by the most frontal view (most pixels per
triangle), judged by a smoothed normal. The normal never decides visibility: the z-test does
that, and a noisy 5 mm surface's own normals are unreliable. The texture is an atlas of the views' own images,
tiled, and a corner's UV is its projected pixel in the chosen view's tile — no resampling.

Conventions: OpenCV intrinsics (pixel centres at integer coordinates); OBJ texture coordinates
with v up and texel centres at (i + 0.5) / size, as :mod:`geometry.obj` reads them.

Speed (issue 15; docs/benchmarks.md, "Mesh stage: baseline against today"). The view choice is
one compiled pass over the triangles (numba: every view's z-test of the three corners, no
per-view temporaries), 5× faster than the array code it replaced and the same choice on the
5 mm lab's 16.6 M triangles; the normals, which only break ties, are made when some triangle
has one; the UV table is indexed by (vertex, view) pairs marked in a bitmap, not found by
sorting 3 × T corner coordinates; the OBJ's text is formatted compiled (:mod:`process.objtext`),
the same bytes as before. Per-element array passes run in batches of 2²⁰ rows, so their
temporaries are recycled memory, not fresh pages.
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from capture._io import _atomic_write_bytes
from geometry.ply import point_fields, write_ply

from .objtext import write_face_rows, write_fixed_rows
from .scene import View

__all__ = ["TextureConfig", "project_vertices", "vertex_normals", "select_views", "atlas_of", "triangle_uvs",
           "indexed_uvs", "texture_indexed", "texture_mesh", "vertex_colors",
           "write_textured_obj", "write_mesh_ply"]

_UNTEXTURED_GREY = 128


@dataclass(frozen=True)
class TextureConfig:
    """How a triangle picks the view that colours it."""
    visibility_base_m: float = 0.01
    """z-error a corner may have and still count as seen: about twice the TSDF surface's own
    error (half a 5 mm voxel plus the Kinect's ~1 mm noise floor and ~1 mm depth rounding)."""
    visibility_per_m2: float = 0.0024
    """…plus this × z² (m): three times the growth of time-of-flight noise with distance
    (σ ≈ 1 mm + 0.8 mm/m² · z²), so far surfaces are not declared occluded by their own noise
    while an occluder a few cm in front at 2 m (tolerance 2 cm) still is."""
    tie_m: float = 0.01
    """Views whose aggregated z-error is within this of the best are equally good, and the most
    frontal of them is taken. z-errors that differ by less than a Kinect's per-unit depth bias
    (up to ~1 cm) and its noise at 2–3 m (σ ≈ 4–8 mm) do not say which view is right, while
    the frontal view has the most pixels per triangle: on the synthetic lab at 1 cm, SSIM of the
    renders rose from 0.887 (no ties) and 0.897 (2 mm) to 0.908 at 1 cm, flat beyond."""
    pad_px: int = 2
    """Replicated border around each view in the atlas, so bilinear lookups at a view's edge
    never reach its neighbour (1 px suffices for bilinear; 2 leaves room for mip-mapping)."""


@dataclass
class Projection:
    """One view's look at every vertex: its pixel (u, v); ``z_error``, the absolute difference
    of its camera z and the view's depth at the nearest pixel (NaN: no depth there, inf: not
    in the image); ``excess``, that error less the visibility tolerance at its z (≤ 0: seen);
    and the camera centre (world)."""
    u: np.ndarray
    v: np.ndarray
    z_error: np.ndarray
    excess: np.ndarray
    centre: np.ndarray
    pixel: np.ndarray | None = None
    """The flat index (row × width + column) of the nearest pixel, clipped into the image."""


_BATCH_ROWS = 1 << 20
"""Rows (vertices, triangles) per step of the per-element passes: their temporaries stay a few
tens of MB, which the allocator reuses from one step to the next, where whole-mesh
temporaries of hundreds of MB are fresh pages each time (page faults, zeroing)."""


def project_vertices(vertices: np.ndarray, view: View, config: TextureConfig | None = None) -> Projection:
    cfg = config or TextureConfig()
    R = view.world_to_camera[:3, :3]
    t = view.world_to_camera[:3, 3]
    K = view.K
    h, w = view.depth_mm.shape
    n = len(vertices)
    u, v = np.empty(n, np.float32), np.empty(n, np.float32)
    z_error, excess = np.empty(n, np.float32), np.empty(n, np.float32)
    pixel = np.empty(n, np.int32)
    fx, cx, fy, cy = (np.float32(x) for x in (K[0, 0], K[0, 2], K[1, 1], K[1, 2]))
    base, per_m2 = np.float32(cfg.visibility_base_m), np.float32(cfg.visibility_per_m2)
    for s in range(0, n, _BATCH_ROWS):
        e = min(n, s + _BATCH_ROWS)
        pc = (vertices[s:e] @ R.T + t).astype(np.float32)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            ub = fx * pc[:, 0] / z + cx
            vb = fy * pc[:, 1] / z + cy
        in_image = (z > 0) & (ub >= -0.5) & (ub < w - 0.5) & (vb >= -0.5) & (vb < h - 0.5)
        ui = np.clip(np.round(np.nan_to_num(ub)), 0, w - 1).astype(np.int64)
        vi = np.clip(np.round(np.nan_to_num(vb)), 0, h - 1).astype(np.int64)
        d = view.depth_mm[vi, ui]
        measured = in_image & (d > 0) & (d != 65535)          # 0 and the uint16 sentinel: no measurement
        err = np.abs(z - d.astype(np.float32) * np.float32(1e-3))
        ze = np.where(measured, err, np.where(in_image, np.float32(np.nan), np.float32(np.inf))).astype(np.float32)
        u[s:e], v[s:e], z_error[s:e] = ub, vb, ze
        excess[s:e] = ze - (base + per_m2 * z * z)
        pixel[s:e] = vi * w + ui
    return Projection(u, v, z_error, excess, -R.T @ t, pixel)


def vertex_colors(projections: Sequence[Projection], views: Sequence[View]) -> np.ndarray:
    """Each vertex's colour (V, 3) uint8 BGR: the mean of its nearest pixel's colour over the
    views that see it (the z-test of :func:`select_views`), else that of the view whose depth
    is nearest to it, else that of a view it is in the image of, else mid-grey. It replaces the TSDF's own colour channel (averaged over
    every view whose truncation band reached the voxel, occluded or not), which cost more
    than the geometry to integrate."""
    n = len(projections[0].u) if projections else 0
    total = np.zeros((n, 3), np.uint16)                   # ≤ 257 views of 255
    count = np.zeros(n, np.uint16)
    nearest_err = np.full(n, np.inf, np.float32)
    nearest = np.full((n, 3), _UNTEXTURED_GREY, np.uint8)
    for pr, view in zip(projections, views):
        colour = view.color.reshape(-1, 3)[pr.pixel]
        seen = pr.excess <= 0                               # NaN (no depth) and inf (outside) are not
        np.add(total, colour, out=total, where=seen[:, None])
        count += seen
        # no depth at its pixel (NaN) ranks after any depth, before outside the image (inf)
        key = np.where(np.isnan(pr.z_error), np.float32(1e30), pr.z_error)
        closer = key < nearest_err
        np.copyto(nearest, colour, where=closer[:, None])
        np.copyto(nearest_err, key, where=closer)
    mean = np.round(total / np.maximum(count, 1)[:, None].astype(np.float32)).astype(np.uint8)
    return np.where(count[:, None] > 0, mean, nearest)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted mean of the adjacent faces' normals, unit length (zero where undefined).

    A 5 mm TSDF surface carries the Kinect's millimetres of noise, so single faces point
    anywhere (on the synthetic lab 18 % of the triangles face away from every camera that sees
    them); averaged over the one-ring, and once more over the triangle's corners, the normal is
    good enough to say which of two views is more frontal."""
    return _texture_kernels()["normals"](np.ascontiguousarray(vertices, np.float64),
                                         np.ascontiguousarray(triangles, np.int64))


def select_views(vertices: np.ndarray, triangles: np.ndarray, projections: Sequence[Projection],
                 config: TextureConfig | None = None) -> tuple[np.ndarray, dict]:
    """The view index colouring each triangle (−1: none can), and counts of how each was chosen:
    ``visible`` (passed the z-test in some view), ``nearest`` (failed it everywhere, e.g. a
    surface the noise pushed past the tolerance: the view with the lowest z-error), ``frontal``
    (no depth at its corners in any view it projects into: the most frontal of those),
    ``none`` (in no view's image).

    One compiled pass over the triangles (:func:`_choose`); the normals, which only break ties,
    are computed when some triangle has a tie or no depth anywhere, and only those triangles
    are looked at again (:func:`_choose_frontal`)."""
    cfg = config or TextureConfig()
    T = len(triangles)
    counts = {"visible": 0, "nearest": 0, "frontal": 0, "none": 0}
    if T == 0 or not projections:
        counts["none"] = T
        return np.full(T, -1, np.int64), counts
    k = _texture_kernels()
    tri = np.ascontiguousarray(triangles, np.int64)
    z_error = np.stack([pr.z_error for pr in projections]).astype(np.float32, copy=False)
    excess = np.stack([pr.excess for pr in projections]).astype(np.float32, copy=False)
    choice, kind, in_image, tied = k["choose"](tri, z_error, excess, np.float32(cfg.tie_m))
    rows = np.flatnonzero(kind >= 3)
    if len(rows):
        V = np.ascontiguousarray(vertices, np.float64)
        centres = np.stack([np.asarray(pr.centre, np.float64) for pr in projections])
        k["frontal"](rows, tri, V, k["normals"](V, tri), centres, in_image, tied, kind, choice)
    found = np.bincount(kind, minlength=5)
    counts |= {"visible": int(found[1] + found[3]), "nearest": int(found[2]), "frontal": int(found[4])}
    counts["none"] = int((choice < 0).sum())
    return choice, counts


_KERNELS: dict = {}


def _texture_kernels() -> dict:
    from ._jit import kernels
    return kernels(_KERNELS, normals=_normals, choose=_choose, frontal=_choose_frontal)


def _normals(vertices, triangles):  # pragma: no cover - runs compiled
    """:func:`vertex_normals`: each face's a × b added to its corners in index order, float64."""
    n = np.zeros((vertices.shape[0], 3))
    for t in range(triangles.shape[0]):
        i0, i1, i2 = triangles[t, 0], triangles[t, 1], triangles[t, 2]
        ax, ay, az = vertices[i1, 0] - vertices[i0, 0], vertices[i1, 1] - vertices[i0, 1], vertices[i1, 2] - vertices[i0, 2]
        bx, by, bz = vertices[i2, 0] - vertices[i0, 0], vertices[i2, 1] - vertices[i0, 1], vertices[i2, 2] - vertices[i0, 2]
        cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        for i in (i0, i1, i2):
            n[i, 0] += cx
            n[i, 1] += cy
            n[i, 2] += cz
    for v in range(n.shape[0]):
        norm = max(np.sqrt(n[v, 0] * n[v, 0] + n[v, 1] * n[v, 1] + n[v, 2] * n[v, 2]), 1e-30)
        n[v, 0] /= norm
        n[v, 1] /= norm
        n[v, 2] /= norm
    return n


def _choose(tri, z_error, excess, tie):  # pragma: no cover - runs compiled
    """Per triangle and view the z-test of the module docstring. Returns the choice (first tied
    view, or the nearest), how it was made (0 none, 1 visible, 2 nearest, 3 visible with a tie,
    4 no depth anywhere: 3 and 4 are settled by :func:`_choose_frontal`), and per view whether
    the triangle is in its image and among the tied."""
    n_t, n_k = tri.shape[0], z_error.shape[0]
    choice = np.full(n_t, -1, np.int64)
    kind = np.zeros(n_t, np.int64)
    in_image = np.zeros((n_t, n_k), np.bool_)
    tied = np.zeros((n_t, n_k), np.bool_)
    err = np.empty(n_k, np.float32)
    near = np.empty(n_k, np.float32)
    inf = np.float32(np.inf)
    zero = np.float32(0.0)
    for t in range(n_t):
        best = inf
        best_near = inf
        nearest = -1
        anywhere = False
        for k in range(n_k):
            n_meas = 0
            beyond = False
            outside = False
            e0, e1, e2 = zero, zero, zero
            for j in range(3):
                ze = z_error[k, tri[t, j]]
                if np.isfinite(ze):
                    n_meas += 1
                    if j == 0:
                        e0 = ze
                    elif j == 1:
                        e1 = ze
                    else:
                        e2 = ze
                    if excess[k, tri[t, j]] > 0:
                        beyond = True
                elif np.isinf(ze):
                    outside = True
            # summed as the array code summed (first + (second + third)), mean in float64
            agg = np.float32(np.float64(e0 + (e1 + e2)) / max(n_meas, 1))
            has_depth = not outside and n_meas > 0
            err[k] = agg if has_depth and not beyond else inf
            near[k] = agg if has_depth else inf
            in_image[t, k] = not outside
            anywhere |= not outside
            if err[k] < best:
                best = err[k]
            if near[k] < best_near:
                best_near, nearest = near[k], k
        if best < inf:
            limit = best + tie
            n_tied = 0
            for k in range(n_k):
                if err[k] < inf and err[k] <= limit:
                    tied[t, k] = True
                    if n_tied == 0:
                        choice[t] = k
                    n_tied += 1
            kind[t] = 3 if n_tied > 1 else 1
        elif best_near < inf:
            choice[t] = nearest
            kind[t] = 2
        elif anywhere:
            kind[t] = 4
    return choice, kind, in_image, tied


def _choose_frontal(rows, tri, vertices, normals, centres, in_image, tied, kind, choice):  # pragma: no cover
    """For ``rows`` (ties, no depth anywhere): the most frontal of the tied views, or of those
    whose image it is in, judged by the corners' summed normal at the centroid."""
    n_k = centres.shape[0]
    for r in range(rows.size):
        t = rows[r]
        i0, i1, i2 = tri[t, 0], tri[t, 1], tri[t, 2]
        nx = normals[i0, 0] + normals[i1, 0] + normals[i2, 0]
        ny = normals[i0, 1] + normals[i1, 1] + normals[i2, 1]
        nz = normals[i0, 2] + normals[i1, 2] + normals[i2, 2]
        norm = max(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-30)
        nx, ny, nz = nx / norm, ny / norm, nz / norm
        px = (vertices[i0, 0] + vertices[i1, 0] + vertices[i2, 0]) / 3.0
        py = (vertices[i0, 1] + vertices[i1, 1] + vertices[i2, 1]) / 3.0
        pz = (vertices[i0, 2] + vertices[i1, 2] + vertices[i2, 2]) / 3.0
        best = -np.inf
        pick = 0
        for k in range(n_k):
            if not in_image[t, k] or (kind[t] == 3 and not tied[t, k]):
                continue
            dx, dy, dz = centres[k, 0] - px, centres[k, 1] - py, centres[k, 2] - pz
            c = np.float32((nx * dx + ny * dy + nz * dz) / max(np.sqrt(dx * dx + dy * dy + dz * dz), 1e-30))
            if c > best:
                best, pick = c, k
        choice[t] = pick


def atlas_of(images: Sequence[np.ndarray], pad_px: int = 2) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """The views' images tiled in a near-square grid, each with ``pad_px`` of replicated
    border, above a strip of mid-grey for triangles no view can colour. Returns the atlas, each
    image's top-left (x, y) in it, and the grey strip's centre pixel (x, y)."""
    n = len(images)
    cols = max(1, math.ceil(math.sqrt(n)))
    rows = max(1, math.ceil(n / cols))
    cell_w = max(im.shape[1] for im in images) + 2 * pad_px
    cell_h = max(im.shape[0] for im in images) + 2 * pad_px
    strip_h = 2 * pad_px + 4
    atlas = np.full((rows * cell_h + strip_h, cols * cell_w, 3), _UNTEXTURED_GREY, np.uint8)
    offsets = np.zeros((n, 2), np.int64)
    for i, im in enumerate(images):
        x0, y0 = (i % cols) * cell_w, (i // cols) * cell_h
        h, w = im.shape[:2]
        atlas[y0:y0 + h + 2 * pad_px, x0:x0 + w + 2 * pad_px] = cv2.copyMakeBorder(
            im, pad_px, pad_px, pad_px, pad_px, cv2.BORDER_REPLICATE)
        offsets[i] = (x0 + pad_px, y0 + pad_px)
    grey = (2, rows * cell_h + strip_h // 2)
    return atlas, offsets, grey


def triangle_uvs(triangles: np.ndarray, choice: np.ndarray, projections: Sequence[Projection],
                 offsets: np.ndarray, atlas_shape: tuple[int, ...], grey_px: tuple[int, int]) -> np.ndarray:
    """OBJ texture coordinates (T, 3, 2) float32: each corner's pixel in its triangle's view,
    moved to that view's tile; the grey strip for triangles without a view."""
    H, W = atlas_shape[:2]
    x = np.full(triangles.shape, float(grey_px[0]), np.float32)
    y = np.full(triangles.shape, float(grey_px[1]), np.float32)
    for k, pr in enumerate(projections):
        sel = choice == k
        if sel.any():
            t = triangles[sel]
            x[sel] = pr.u[t] + np.float32(offsets[k, 0])
            y[sel] = pr.v[t] + np.float32(offsets[k, 1])
    # Atlas pixel centres sit at (i + 0.5) / size in texture space; OBJ's v grows upwards.
    return np.stack([(x + 0.5) / W, 1.0 - (y + 0.5) / H], -1).astype(np.float32)


def indexed_uvs(triangles: np.ndarray, choice: np.ndarray, projections: Sequence[Projection],
                offsets: np.ndarray, atlas_shape: tuple[int, ...], grey_px: tuple[int, int]
                ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`triangle_uvs` as a table and an index: (N, 2) float32 texture coordinates and (T, 3)
    int32 rows of it. A corner's UV depends only on its vertex and its triangle's view, so the
    table has one entry per (vertex, view) pair used (and one for the grey strip), found by
    marking those pairs rather than sorting the corners' coordinates."""
    H, W = atlas_shape[:2]
    n_views = len(projections)
    n_vertices = len(projections[0].u) if n_views else 0
    keys = triangles.astype(np.int64) * n_views + choice[:, None] + 1
    keys[choice < 0] = 0                                 # key 0: the grey strip, whatever the vertex
    used = np.zeros(n_vertices * n_views + 1, bool)
    used[keys.ravel()] = True
    if len(used) >= 2 ** 31:
        raise ValueError(f"{len(triangles)} triangles: too many (vertex, view) pairs for int32 UV indices")
    rank = np.cumsum(used, dtype=np.int32) - 1
    index = rank[keys]
    pairs = np.flatnonzero(used)
    x = np.full(len(pairs), float(grey_px[0]), np.float32)
    y = np.full(len(pairs), float(grey_px[1]), np.float32)
    vertex, view = np.divmod(pairs - 1, n_views)
    for k, pr in enumerate(projections):
        sel = (pairs > 0) & (view == k)
        x[sel] = pr.u[vertex[sel]] + np.float32(offsets[k, 0])
        y[sel] = pr.v[vertex[sel]] + np.float32(offsets[k, 1])
    # Atlas pixel centres sit at (i + 0.5) / size in texture space; OBJ's v grows upwards.
    return np.stack([(x + 0.5) / W, 1.0 - (y + 0.5) / H], -1).astype(np.float32), index


def texture_indexed(vertices: np.ndarray, triangles: np.ndarray, views: Sequence[View],
                    config: TextureConfig | None = None, projections: Sequence[Projection] | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The UV table and per-corner index (:func:`indexed_uvs`) into the atlas of ``views``
    (returned, BGR), and the selection counts; what :func:`write_textured_obj` writes fastest.
    ``projections``: the vertices already projected into ``views`` (:func:`project_vertices`)."""
    cfg = config or TextureConfig()
    if projections is None:
        projections = [project_vertices(vertices, v, cfg) for v in views]
    choice, counts = select_views(vertices, triangles, projections, cfg)
    atlas, offsets, grey = atlas_of([v.color for v in views], cfg.pad_px)
    table, index = indexed_uvs(triangles, choice, projections, offsets, atlas.shape, grey)
    per_view = np.bincount(choice[choice >= 0], minlength=len(views))
    return table, index, atlas, {"choice": counts, "triangles_per_view": {v.camera: int(c) for v, c in zip(views, per_view)},
                                 "atlas_px": [int(atlas.shape[1]), int(atlas.shape[0])], "uv_entries": int(len(table))}


def texture_mesh(vertices: np.ndarray, triangles: np.ndarray, views: Sequence[View],
                 config: TextureConfig | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """UVs (T, 3, 2) into the atlas of ``views`` (returned, BGR), and the selection counts."""
    table, index, atlas, stats = texture_indexed(vertices, triangles, views, config)
    return table[index], atlas, stats


# --------------------------------------------------------------------------- writing

def write_textured_obj(path_obj: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray,
                       uvs: np.ndarray, atlas: np.ndarray, uv_index: np.ndarray | None = None) -> Path:
    """``NAME.obj`` + ``NAME.mtl`` + ``NAME.png`` (``atlas``, BGR), each written under a temporary
    name and renamed, the .obj last: an existing .obj means all three are complete. ``uvs``:
    (T, 3, 2) OBJ texture coordinates per corner (identical ones are written once), or with
    ``uv_index`` (T, 3) a table (N, 2) of them that it indexes (:func:`texture_indexed`),
    written as given."""
    path = Path(path_obj)
    path.parent.mkdir(parents=True, exist_ok=True)
    name = path.stem
    ok, png = cv2.imencode(".png", atlas, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise OSError(f"{path.with_suffix('.png')}: PNG encoding failed")
    for suffix, data in ((".png", png.tobytes()),
                         (".mtl", f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {name}.png\n".encode())):
        _atomic_write_bytes(path.with_suffix(suffix), data, fsync=False)
    if uv_index is None:
        corner = np.ascontiguousarray(uvs.reshape(-1, 2).astype(np.float32)).view(np.uint64).ravel()
        unique_uv, uv_index = np.unique(corner, return_inverse=True)
        uv_table = unique_uv.view(np.float32).reshape(-1, 2)
    else:
        uv_table = np.asarray(uvs, np.float32).reshape(-1, 2)
    tmp = path.with_name(f".{name}.obj.tmp")
    with open(tmp, "wb") as f:
        f.write(f"# {len(vertices)} vertices, {len(triangles)} triangles\nmtllib {name}.mtl\n".encode())
        write_fixed_rows(f, b"v", vertices)
        write_fixed_rows(f, b"vt", uv_table)
        f.write(f"usemtl {name}\n".encode())
        write_face_rows(f, triangles.reshape(-1, 3), uv_index.reshape(-1, 3))
    os.replace(tmp, path)
    return path


def write_mesh_ply(path: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray,
                   vertex_colors: np.ndarray) -> Path:
    """Binary PLY: float32 x y z, uchar red green blue (from BGR), triangle faces."""
    return write_ply(path, point_fields(vertices, vertex_colors), faces=triangles)
