# Verbatim copy of process/texture.py at commit caa7eec, the mesh path issue 15 replaced: the
# baseline bench/bench_mesh.py times the new path against in one run. Edited only where it
# must be to live in bench/: its imports, and the child interpreter's import path.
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

Cost on the 16.6 M-triangle 5 mm lab (2 shared cores): view selection and UVs ~35 s; the OBJ
(1.38 GB of text) ~23 s; the PLY < 1 s. The OBJ text is formatted column-wise with numpy
(per million rows: faces 1.1 s, vertices 0.24 s, against 2.1 s and 1.4 s for ``np.savetxt``).
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from geometry.ply import point_fields, write_ply
from process.scene import View

__all__ = ["TextureConfig", "project_vertices", "vertex_normals", "select_views", "atlas_of", "triangle_uvs", "texture_mesh",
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
    batch_triangles: int = 1_000_000
    """Triangles processed at once: bounds the temporary memory (~100 B a triangle a view)."""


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


def project_vertices(vertices: np.ndarray, view: View, config: TextureConfig | None = None) -> Projection:
    cfg = config or TextureConfig()
    R = view.world_to_camera[:3, :3]
    t = view.world_to_camera[:3, 3]
    pc = (vertices @ R.T + t).astype(np.float32)
    z = pc[:, 2]
    K = view.K
    h, w = view.depth_mm.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.float32(K[0, 0]) * pc[:, 0] / z + np.float32(K[0, 2])
        v = np.float32(K[1, 1]) * pc[:, 1] / z + np.float32(K[1, 2])
    in_image = (z > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    ui = np.clip(np.round(np.nan_to_num(u)), 0, w - 1).astype(np.int64)
    vi = np.clip(np.round(np.nan_to_num(v)), 0, h - 1).astype(np.int64)
    d = view.depth_mm[vi, ui]
    measured = in_image & (d > 0) & (d != 65535)          # 0 and the uint16 sentinel: no measurement
    err = np.abs(z - d.astype(np.float32) * np.float32(1e-3))
    z_error = np.where(measured, err, np.where(in_image, np.float32(np.nan), np.float32(np.inf))).astype(np.float32)
    tolerance = np.float32(cfg.visibility_base_m) + np.float32(cfg.visibility_per_m2) * z * z
    return Projection(u, v, z_error, (z_error - tolerance).astype(np.float32), -R.T @ t)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted mean of the adjacent faces' normals, unit length (zero where undefined).

    A 5 mm TSDF surface carries the Kinect's millimetres of noise, so single faces point
    anywhere (on the synthetic lab 18 % of the triangles face away from every camera that sees
    them); averaged over the one-ring, and once more over the triangle's corners, the normal is
    good enough to say which of two views is more frontal."""
    p0 = vertices[triangles[:, 0]]
    face = np.cross(vertices[triangles[:, 1]] - p0, vertices[triangles[:, 2]] - p0)      # length = 2 × area
    flat = triangles.ravel()
    n = np.stack([np.bincount(flat, np.repeat(face[:, i], 3), len(vertices)) for i in range(3)], 1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def select_views(vertices: np.ndarray, triangles: np.ndarray, projections: Sequence[Projection],
                 config: TextureConfig | None = None) -> tuple[np.ndarray, dict]:
    """The view index colouring each triangle (−1: none can), and counts of how each was chosen:
    ``visible`` (passed the z-test in some view), ``nearest`` (failed it everywhere, e.g. a
    surface the noise pushed past the tolerance: the view with the lowest z-error), ``frontal``
    (no depth at its corners in any view it projects into: the most frontal of those),
    ``none`` (in no view's image)."""
    cfg = config or TextureConfig()
    T = len(triangles)
    normals = vertex_normals(vertices, triangles)
    choice = np.full(T, -1, np.int64)
    counts = {"visible": 0, "nearest": 0, "frontal": 0, "none": 0}
    n_views = len(projections)
    for s in range(0, T, cfg.batch_triangles):
        tri = triangles[s:s + cfg.batch_triangles]
        centroid = vertices[tri].mean(1)
        normal = normals[tri].sum(1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
        err = np.full((n_views, len(tri)), np.inf, np.float32)          # aggregated z-error where seen
        nearest = np.full((n_views, len(tri)), np.inf, np.float32)      # the same wherever measured
        cos = np.full((n_views, len(tri)), -np.inf, np.float32)         # where in the image
        for k, pr in enumerate(projections):
            to_cam = pr.centre - centroid
            c = np.einsum("ij,ij->i", normal, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-30)
            e = pr.z_error[tri]                                             # (B, 3): NaN no depth, inf outside
            in_image = ~np.isinf(e).any(1)
            measured = np.isfinite(e)
            n_meas = measured.sum(1)
            agg = np.where(measured, e, 0).sum(1) / np.maximum(n_meas, 1)
            within = np.where(measured, pr.excess[tri], -np.inf).max(1) <= 0
            has_depth = in_image & (n_meas > 0)
            err[k] = np.where(has_depth & within, agg, np.inf)
            nearest[k] = np.where(has_depth, agg, np.inf)
            cos[k] = np.where(in_image, c, -np.inf)
        best = err.min(0)
        visible = np.isfinite(best)
        tied = np.isfinite(err) & (err <= best + cfg.tie_m)
        near_ok = ~visible & np.isfinite(nearest.min(0))
        front_ok = ~visible & ~near_ok & np.isfinite(cos).any(0)
        out = np.full(len(tri), -1, np.int64)
        out[visible] = np.argmax(np.where(tied, cos, -np.inf), 0)[visible]
        out[near_ok] = np.argmin(nearest, 0)[near_ok]
        out[front_ok] = np.argmax(cos, 0)[front_ok]
        choice[s:s + len(tri)] = out
        counts["visible"] += int(visible.sum())
        counts["nearest"] += int(near_ok.sum())
        counts["frontal"] += int(front_ok.sum())
        counts["none"] += int((out < 0).sum())
    return choice, counts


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


def texture_mesh(vertices: np.ndarray, triangles: np.ndarray, views: Sequence[View],
                 config: TextureConfig | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """UVs (T, 3, 2) into the atlas of ``views`` (returned, BGR), and the selection counts."""
    cfg = config or TextureConfig()
    projections = [project_vertices(vertices, v, cfg) for v in views]
    choice, counts = select_views(vertices, triangles, projections, cfg)
    atlas, offsets, grey = atlas_of([v.color for v in views], cfg.pad_px)
    uvs = triangle_uvs(triangles, choice, projections, offsets, atlas.shape, grey)
    per_view = np.bincount(choice[choice >= 0], minlength=len(views))
    return uvs, atlas, {"choice": counts, "triangles_per_view": {v.camera: int(c) for v, c in zip(views, per_view)},
                        "atlas_px": [int(atlas.shape[1]), int(atlas.shape[0])]}


# --------------------------------------------------------------------------- writing

def _count_digits(n: np.ndarray) -> np.ndarray:
    nd = np.ones(len(n), np.int64)
    p, top = 10, int(n.max(initial=0))
    while p <= top:
        nd += n >= p
        p *= 10
    return nd


def _digits(n: np.ndarray, width: int) -> np.ndarray:
    """Non-negative integers as zero-padded ASCII digits (N, width). One scalar division per
    column: numpy divides by a scalar many times faster than by an array of powers of ten."""
    rest = n.astype(np.int32 if n.max(initial=0) < 2 ** 31 else np.int64)
    out = np.empty((len(n), width), np.uint8)
    for j in range(width - 1, -1, -1):
        q = rest // 10
        out[:, j] = rest - q * 10
        rest = q
    out += 48
    return out


def _int_chars(n: np.ndarray, width: int, left: bool) -> np.ndarray:
    """Non-negative integers as ASCII (N, width): right-aligned behind spaces, or left-aligned
    followed by spaces (OBJ's ``v/t`` tokens need the two numbers touching the slash)."""
    out = _digits(n, width)
    pad = width - _count_digits(n)
    col = np.arange(width)
    if left:
        src = col[None, :] + pad[:, None]
        out = np.take_along_axis(out, np.minimum(src, width - 1), 1)
        out[src >= width] = 32
    else:
        out[col[None, :] < pad[:, None]] = 32
    return out


def _fixed_chars(x: np.ndarray, decimals: int) -> np.ndarray:
    """Floats as fixed-point ASCII (N, W), right-aligned with the sign against the first digit."""
    scale = 10 ** decimals
    q = np.round(np.abs(x.astype(np.float64)) * scale).astype(np.int64)
    whole, frac = np.divmod(q, scale)
    width = int(_count_digits(np.array([whole.max(initial=0)]))[0]) + 1     # room for the sign
    ints = _int_chars(whole, width, left=False)
    rows = np.nonzero((x < 0) & (q > 0))[0]
    ints[rows, width - _count_digits(whole[rows]) - 1] = ord("-")
    return np.concatenate([ints, np.full((len(x), 1), ord("."), np.uint8), _digits(frac, decimals)], 1)


def _lines(prefix: bytes, tokens: list[list[np.ndarray]]) -> bytes:
    """Rows of ``prefix`` and the given tokens separated by spaces, one row per line; a token
    is a list of character columns (N, w) or (1, w) written without spaces between them."""
    n = max(len(part) for token in tokens for part in token)
    width = len(prefix) + sum(1 + sum(part.shape[1] for part in token) for token in tokens) + 1
    out = np.empty((n, width), np.uint8)
    out[:, :len(prefix)] = np.frombuffer(prefix, np.uint8)
    at = len(prefix)
    for token in tokens:
        out[:, at] = 32
        at += 1
        for part in token:
            out[:, at:at + part.shape[1]] = part
            at += part.shape[1]
    out[:, at] = 10
    return out.tobytes()


def _write_rows(f, n: int, make_rows, batch: int = 500_000) -> None:
    for s in range(0, n, batch):
        f.write(make_rows(s, min(n, s + batch)))


def write_textured_obj(path_obj: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray,
                       uvs: np.ndarray, atlas: np.ndarray) -> Path:
    """``NAME.obj`` + ``NAME.mtl`` + ``NAME.png`` (``atlas``, BGR), each written under a temporary
    name and renamed, the .obj last: an existing .obj means all three are complete. ``uvs``:
    (T, 3, 2) OBJ texture coordinates per corner (identical ones are written once)."""
    path = Path(path_obj)
    path.parent.mkdir(parents=True, exist_ok=True)
    name = path.stem
    ok, png = cv2.imencode(".png", atlas, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise OSError(f"{path.with_suffix('.png')}: PNG encoding failed")
    for suffix, data in ((".png", png.tobytes()),
                         (".mtl", f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {name}.png\n".encode())):
        tmp = path.with_name(f".{name}{suffix}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path.with_suffix(suffix))
    corner = np.ascontiguousarray(uvs.reshape(-1, 2).astype(np.float32)).view(np.uint64).ravel()
    unique_uv, uv_index = np.unique(corner, return_inverse=True)
    uv_table = unique_uv.view(np.float32).reshape(-1, 2)
    f_v = (triangles.reshape(-1) + 1).astype(np.int64).reshape(-1, 3)
    f_t = (uv_index.reshape(-1) + 1).astype(np.int64).reshape(-1, 3)
    wv = int(_count_digits(np.array([f_v.max(initial=1)]))[0])
    wt = int(_count_digits(np.array([f_t.max(initial=1)]))[0])
    slash = np.full((1, 1), ord("/"), np.uint8)

    def faces(s: int, e: int) -> bytes:
        return _lines(b"f", [[_int_chars(f_v[s:e, i], wv, False), slash, _int_chars(f_t[s:e, i], wt, True)]
                             for i in range(3)])

    tmp = path.with_name(f".{name}.obj.tmp")
    with open(tmp, "wb") as f:
        f.write(f"# {len(vertices)} vertices, {len(triangles)} triangles\nmtllib {name}.mtl\n".encode())
        _write_rows(f, len(vertices), lambda s, e: _lines(b"v", [[_fixed_chars(vertices[s:e, i], 6)] for i in range(3)]))
        _write_rows(f, len(uv_table), lambda s, e: _lines(b"vt", [[_fixed_chars(uv_table[s:e, i], 6)] for i in range(2)]))
        f.write(f"usemtl {name}\n".encode())
        _write_rows(f, len(triangles), faces)
    os.replace(tmp, path)
    return path


def write_mesh_ply(path: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray,
                   vertex_colors: np.ndarray) -> Path:
    """Binary PLY: float32 x y z, uchar red green blue (from BGR), triangle faces."""
    return write_ply(path, point_fields(vertices, vertex_colors), faces=triangles)
