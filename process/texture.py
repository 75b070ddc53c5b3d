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

Speed (issue 15; docs/benchmarks.md, "Mesh stage: baseline against today"). Per vertex and view
the z-test's outcome is packed into one byte (four views to a uint32), so a triangle's test in
every view is three gathers and two additions; the normals, which only break ties, are made
for the triangles that have one; the UV table is indexed by (vertex, view) pairs marked in a
bitmap, not found by sorting 3 × T corner coordinates; the OBJ's numbers come from tables of
four ASCII digits, two lookups a number where a division per digit was. Per-element passes run
in batches of 2²⁰ rows, so their temporaries are recycled memory, not fresh pages.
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
    n = np.zeros((3, len(vertices)))
    for s in range(0, len(triangles), _BATCH_ROWS):
        tri = triangles[s:s + _BATCH_ROWS]
        p0 = vertices[tri[:, 0]]
        a = vertices[tri[:, 1]] - p0
        b = vertices[tri[:, 2]] - p0
        flat = tri.ravel()
        # a × b (length = 2 × area), each face's added to its three corners in index order
        for i, (j, k) in enumerate(((1, 2), (2, 0), (0, 1))):
            np.add.at(n[i], flat, np.repeat(a[:, j] * b[:, k] - a[:, k] * b[:, j], 3))
    n = n.T
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _corner_codes(projections: Sequence[Projection]) -> tuple[list[np.ndarray], np.ndarray]:
    """Per vertex, what each view knows of it, packed so that one gather per triangle corner and
    two additions give every view's per-triangle counts: byte k % 4 of word k // 4 holds
    1 (view k measured depth there) + 4 (…and it is beyond the visibility tolerance) + 16 (the
    vertex is outside view k's image); three corners add up to at most 63, so the bytes never
    carry into each other. Also each view's z-error where measured, else 0 (V, K) float32."""
    n = len(projections[0].z_error)
    words = [np.zeros(n, np.uint32) for _ in range(math.ceil(len(projections) / 4))]
    err = np.empty((n, len(projections)), np.float32)
    for k, pr in enumerate(projections):
        measured = np.isfinite(pr.z_error)
        code = measured.astype(np.uint32)
        code += (measured & (pr.excess > 0)).astype(np.uint32) << 2
        code += np.isinf(pr.z_error).astype(np.uint32) << 4
        words[k // 4] |= code << np.uint32(8 * (k % 4))
        err[:, k] = np.where(measured, pr.z_error, np.float32(0))
    return words, err


def select_views(vertices: np.ndarray, triangles: np.ndarray, projections: Sequence[Projection],
                 config: TextureConfig | None = None) -> tuple[np.ndarray, dict]:
    """The view index colouring each triangle (−1: none can), and counts of how each was chosen:
    ``visible`` (passed the z-test in some view), ``nearest`` (failed it everywhere, e.g. a
    surface the noise pushed past the tolerance: the view with the lowest z-error), ``frontal``
    (no depth at its corners in any view it projects into: the most frontal of those),
    ``none`` (in no view's image).

    The per-corner tests are packed per vertex (:func:`_corner_codes`), and the normals, which
    only break ties, are computed only for the triangles with a tie or no depth anywhere: the
    same choice as testing every corner in every view, at a fraction of the memory traffic."""
    cfg = config or TextureConfig()
    T = len(triangles)
    choice = np.full(T, -1, np.int64)
    counts = {"visible": 0, "nearest": 0, "frontal": 0, "none": 0}
    n_views = len(projections)
    if T == 0 or n_views == 0:
        counts["none"] = T
        return choice, counts
    words, corner_err = _corner_codes(projections)
    normals = None
    for s in range(0, T, cfg.batch_triangles):
        tri = triangles[s:s + cfg.batch_triangles]
        t0, t1, t2 = tri[:, 0], tri[:, 1], tri[:, 2]
        summed = [w[t0] + w[t1] + w[t2] for w in words]
        # the corners' errors summed as numpy's reduction over them sums (first + (second + third))
        e_sum = (corner_err[t0] + (corner_err[t1] + corner_err[t2])).T                 # (K, B)
        err = np.full((n_views, len(tri)), np.inf, np.float32)          # aggregated z-error where seen
        nearest = np.full((n_views, len(tri)), np.inf, np.float32)      # the same wherever measured
        in_image = np.empty((n_views, len(tri)), bool)
        for k in range(n_views):
            c = summed[k // 4] >> np.uint32(8 * (k % 4))
            n_meas = (c & 3).astype(np.int64)
            within = (c & 12) == 0
            in_image[k] = (c & 48) == 0
            agg = e_sum[k] / np.maximum(n_meas, 1)
            has_depth = in_image[k] & (n_meas > 0)
            err[k] = np.where(has_depth & within, agg, np.inf)
            nearest[k] = np.where(has_depth, agg, np.inf)
        best = err.min(0)
        visible = np.isfinite(best)
        tied = np.isfinite(err) & (err <= best + cfg.tie_m)
        near_ok = ~visible & np.isfinite(nearest.min(0))
        front_ok = ~visible & ~near_ok & in_image.any(0)
        out = np.full(len(tri), -1, np.int64)
        out[visible] = np.argmax(tied, 0)[visible]
        out[near_ok] = np.argmin(nearest, 0)[near_ok]
        frontal = (visible & (tied.sum(0) > 1)) | front_ok
        if frontal.any():
            if normals is None:
                normals = vertex_normals(vertices, triangles)
            rows = np.nonzero(frontal)[0]
            sub = tri[rows]
            centroid = vertices[sub].mean(1)
            normal = normals[sub].sum(1)
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
            cos = np.full((n_views, len(rows)), -np.inf, np.float32)     # where in the image
            for k, pr in enumerate(projections):
                to_cam = pr.centre - centroid
                c = np.einsum("ij,ij->i", normal, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-30)
                cos[k] = np.where(in_image[k, rows], c, -np.inf)
            out[rows] = np.where(visible[rows], np.argmax(np.where(tied[:, rows], cos, -np.inf), 0),
                                 np.argmax(cos, 0))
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


def _ascii_tables():
    """Four-character ASCII of 0…9999 as uint32 (little-endian: first character lowest):
    zero-padded, right-aligned behind spaces, and their digit counts."""
    n = np.arange(10_000)
    digits = np.stack([n // 1000, n // 100 % 10, n // 10 % 10, n % 10], 1).astype(np.uint8) + 48
    count = _count_digits(n).astype(np.uint8)
    spaced = digits.copy()
    spaced[np.arange(4)[None, :] < (4 - count)[:, None]] = 32
    as_u32 = lambda a: np.ascontiguousarray(a).view(np.uint32).ravel()        # noqa: E731
    return as_u32(digits), as_u32(spaced), count


_ZEROS4, _SPACED4, _COUNT4 = _ascii_tables()
_HIGH4 = _SPACED4.copy()
_HIGH4[0] = 0x20202020                 # the upper four digits of a number below 10 000: blank
_LOW4 = np.concatenate([_SPACED4, _ZEROS4])     # the lower four: spaced alone, zero-padded after the upper
_COUNT_HIGH4 = np.where(np.arange(10_000) > 0, _COUNT4 + 4, 0).astype(np.uint8)
_FAST_BELOW = 10 ** 8


def _right8(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integers 0 ≤ n < 10⁸ as eight ASCII characters right-aligned behind spaces, as uint64
    (little-endian), and their digit counts: two table lookups of four digits each instead of
    a division per digit."""
    n = n.astype(np.int32)
    hi = n // 10_000
    lo = n - hi * 10_000
    words = np.empty((len(n), 2), np.uint32)
    words[:, 0] = _HIGH4[hi]
    words[:, 1] = _LOW4[lo + 10_000 * np.minimum(hi, 1)]
    # digits: 4 + those of the upper part where there is one (≥ 5), else those of the lower
    count = np.maximum(_COUNT_HIGH4[hi], _COUNT4[lo])
    return words.view(np.uint64).ravel(), count.astype(np.int64)


def _int_chars(n: np.ndarray, width: int, left: bool) -> np.ndarray:
    """Non-negative integers as ASCII (N, width): right-aligned behind spaces, or left-aligned
    followed by spaces (OBJ's ``v/t`` tokens need the two numbers touching the slash)."""
    if len(n) == 0 or n.max() >= _FAST_BELOW or width > 8:
        return _int_chars_by_digit(n, width, left)
    word, count = _right8(n)
    chars = word.view(np.uint8).reshape(-1, 8)
    if not left:
        return chars[:, 8 - width:]
    # Left-aligned: drop the leading blanks (the lowest bytes) by a shift, blank the top again.
    shift = (8 * (8 - count)).astype(np.uint64)
    blanks = np.where(count < 8, np.uint64(0x2020202020202020) << (np.uint64(8) * count.astype(np.uint64) % np.uint64(64)),
                      np.uint64(0))
    return ((word >> shift) | blanks).view(np.uint8).reshape(-1, 8)[:, :width]


def _int_chars_by_digit(n: np.ndarray, width: int, left: bool) -> np.ndarray:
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
    if len(x) == 0 or width > 8 or decimals != 6:
        ints = _int_chars_by_digit(whole, width, left=False)
        rows = np.nonzero((x < 0) & (q > 0))[0]
        ints[rows, width - _count_digits(whole[rows]) - 1] = ord("-")
        return np.concatenate([ints, np.full((len(x), 1), ord("."), np.uint8), _digits(frac, decimals)], 1)
    word, count = _right8(whole)
    negative = (x < 0) & (q > 0)
    chars = np.empty((len(x), width + 1 + 6), np.uint8)
    chars[:, :width] = word.view(np.uint8).reshape(-1, 8)[:, 8 - width:]
    rows = np.nonzero(negative)[0]
    chars[rows, width - count[rows] - 1] = ord("-")         # the blank just before the first digit
    chars[:, width] = ord(".")
    hi, lo = np.divmod(frac, 10_000)                         # 6 decimals: 2 + 4 digits
    chars[:, width + 1:width + 3] = _ZEROS4[hi].view(np.uint8).reshape(-1, 4)[:, 2:]
    chars[:, width + 3:] = _ZEROS4[lo].view(np.uint8).reshape(-1, 4)
    return chars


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
        tmp = path.with_name(f".{name}{suffix}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path.with_suffix(suffix))
    if uv_index is None:
        corner = np.ascontiguousarray(uvs.reshape(-1, 2).astype(np.float32)).view(np.uint64).ravel()
        unique_uv, uv_index = np.unique(corner, return_inverse=True)
        uv_table = unique_uv.view(np.float32).reshape(-1, 2)
    else:
        uv_table = np.asarray(uvs, np.float32).reshape(-1, 2)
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
