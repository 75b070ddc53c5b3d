"""TSDF integration and marching cubes on 16³-voxel blocks, compiled with numba: the CPU path of
:mod:`process.tsdf` (issue 15), in place of Open3D's ``VoxelBlockGrid`` kernels.

The integration is Open3D's, number for number: a voxel's corner at integer voxel coordinates
(x, y, z) · voxel goes through the float32 world→camera transform and pinhole projection, picks
the pixel floor(u), floor(v), and takes the signed distance depth − z_camera, clipped to the
truncation and divided by it, into a running mean of weight 1 per view. So the same blocks
integrated from the same views give the same float32 TSDF (``tests/test_process_voxels.py``
checks the vertices against Open3D's, bit for bit).

The marching cubes differs from Open3D's in how it numbers and triangulates, not where it puts
vertices: a vertex is made once per voxel edge with a sign change (``tsdf < 0`` is inside) of a
cell whose eight corners all have weight > the threshold, at Open3D's interpolated position, and
is indexed by its edge, so the triangles of neighbouring cells share it without a welding pass.
The triangulation table is built here (:func:`triangle_table`) from a rule rather than copied:
on each cube face the sign changes are joined into segments, an ambiguous face (diagonal corners
alike) cutting off its negative corners — the same rule on both sides of a face, so the surface
is watertight — and the loops the segments form are fanned into triangles, counter-clockwise
seen from the positive (free-space, camera) side.

Blocks are addressed through a neighbour table: ``neighbours[b, dx + 2 dy + 4 dz]`` is the row
of the block at offset (dx, dy, dz) ∈ {0, 1}³ from block b, or −1. A cell at voxel (x, y, z)
reads its corners from its own block and, at a block's upper faces, the neighbours'.
Voxels are stored per block as ``(z · 16 + y) · 16 + x`` (Open3D's order).
"""
from __future__ import annotations

import functools

import numpy as np

from ._jit import kernels

__all__ = ["BLOCK_RES", "triangle_table", "integrate_blocks", "marching_cubes_blocks", "neighbour_table"]

BLOCK_RES = 16
_VOXELS = BLOCK_RES ** 3
_CORNERS = np.array([(i & 1, (i >> 1) & 1, (i >> 2) & 1) for i in range(8)], np.int64)
"""Cube corner i at offset (bit 0, bit 1, bit 2) of i."""
_EDGES = [(a, a | 1 << k, k) for k in range(3) for a in range(8) if not a >> k & 1]
"""The 12 cube edges: (lower corner, upper corner, axis)."""
EDGE_ORIGIN = np.array([_CORNERS[a] for a, _, _ in _EDGES], np.int64)
EDGE_AXIS = np.array([k for _, _, k in _EDGES], np.int64)


def triangle_table() -> tuple[np.ndarray, np.ndarray]:
    """The marching-cubes cases: (256, 3 · max) int64 edge indices (−1 past the end) and the
    triangle count of each case; bit i of a case is corner i inside (tsdf < 0)."""
    corners = _CORNERS.astype(float)
    edge_of = {frozenset((a, b)): e for e, (a, b, _) in enumerate(_EDGES)}
    midpoint = [(corners[a] + corners[b]) / 2 for a, b, _ in _EDGES]
    faces = []
    for k in range(3):
        a1, a2 = [j for j in range(3) if j != k]
        for s in (0, 1):
            cycle = [(s << k) | (p << a1) | (q << a2) for p, q in ((0, 0), (1, 0), (1, 1), (0, 1))]
            normal = np.zeros(3)
            normal[k] = 2 * s - 1                                  # outward
            faces.append((cycle, [edge_of[frozenset((cycle[j], cycle[(j + 1) % 4]))] for j in range(4)], normal))
    faces_of = [{f for f, (_, cycle_edges, _) in enumerate(faces) if e in cycle_edges} for e in range(12)]
    cases = []
    for case in range(256):
        inside = [bool(case >> i & 1) for i in range(8)]
        successor: dict[int, int] = {}
        for cycle, cycle_edges, normal in faces:
            crossing = [j for j in range(4) if inside[cycle[j]] != inside[cycle[(j + 1) % 4]]]
            if len(crossing) == 4:             # ambiguous face: cut off each inside corner
                pairs = [((j - 1) % 4, j) for j in range(4) if inside[cycle[j]]]
            else:
                pairs = [tuple(crossing)] if crossing else []
            for j1, j2 in pairs:
                e1, e2 = cycle_edges[j1], cycle_edges[j2]
                p, q = midpoint[e1], midpoint[e2]
                shared = set(_EDGES[e1][:2]) & set(_EDGES[e2][:2])
                if shared:                     # the segment cuts off one corner
                    c = shared.pop()
                    towards_outside = ((p + q) / 2 - corners[c]) * (1 if inside[c] else -1)
                else:                          # it separates two pairs of corners
                    towards_outside = (np.mean([corners[c] for c in cycle if not inside[c]], 0)
                                       - np.mean([corners[c] for c in cycle if inside[c]], 0))
                # The boundary of a surface patch with normal m runs along m × (outward face normal).
                if (q - p) @ np.cross(towards_outside, normal) < 0:
                    e1, e2 = e2, e1
                if e1 in successor:
                    raise AssertionError(f"case {case}: edge {e1} starts two segments")
                successor[e1] = e2
        triangles = []
        while successor:
            start = min(successor)
            loop, e = [start], successor.pop(start)
            while e != start:
                loop.append(e)
                e = successor.pop(e)
            triangles += _ears(loop, faces_of)
        cases.append(triangles)
    width = 3 * max(len(t) for t in cases)
    table = np.full((256, width), -1, np.int64)
    for case, triangles in enumerate(cases):
        flat = [e for t in triangles for e in t]
        table[case, :len(flat)] = flat
    return table, np.array([len(t) for t in cases], np.int64)


def _ears(loop: list[int], faces_of: list[set[int]]) -> list[tuple[int, int, int]]:
    """Triangles of a loop of edge points, in its order, cut as ears whose closing diagonal
    does not join two points of one cube face: the neighbour across that face sees those points
    too and may join them as well, which would give an edge three or four triangles."""
    if len(loop) == 3:
        return [tuple(loop)]
    n = len(loop)
    for i in range(n):
        a, b, c = loop[i], loop[(i + 1) % n], loop[(i + 2) % n]
        if not faces_of[a] & faces_of[c]:
            return [(a, b, c)] + _ears([e for e in loop if e != b], faces_of)
    raise AssertionError(f"loop {loop}: every ear's diagonal lies on a cube face")


def neighbour_table(coords: np.ndarray) -> np.ndarray:
    """(N, 8) int64: the row of the block at each offset (dx, dy, dz) ∈ {0, 1}³ from each of
    ``coords`` (N, 3) integer block coordinates (unique), −1 where there is none."""
    coords = np.asarray(coords, np.int64)
    out = np.full((len(coords), 8), -1, np.int64)
    if len(coords) == 0:
        return out
    lo = coords.min(0)
    span = coords.max(0) - lo + 2
    key = lambda c: ((c[:, 0] - lo[0]) * span[1] + (c[:, 1] - lo[1])) * span[2] + (c[:, 2] - lo[2])  # noqa: E731
    keys = key(coords)
    order = np.argsort(keys)
    sorted_keys = keys[order]
    for i, off in enumerate(_CORNERS):
        k = key(coords + off)
        at = np.minimum(np.searchsorted(sorted_keys, k), len(keys) - 1)
        out[:, i] = np.where(sorted_keys[at] == k, order[at], -1)
    return out


# --------------------------------------------------------------------------- compiled kernels

_KERNELS: dict = {}


def _kernels() -> dict:
    return kernels(_KERNELS, integrate=_integrate, cases=_mark_cells, vertices=_make_vertices,
                   triangles=_make_triangles)


def integrate_blocks(tsdf: np.ndarray, weight: np.ndarray, coords: np.ndarray, rows: np.ndarray,
                     depth_mm: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray, voxel_m: float,
                     trunc_m: float, depth_max_m: float) -> None:
    """Integrate one view into ``rows`` of the blocks, in place: ``tsdf``, ``weight`` (N, 4096)
    float32, ``coords`` (N, 3) int64 block coordinates, ``depth_mm`` (H, W) uint16 (0: none),
    ``K`` with pixel centres at +0.5 (Open3D's: the pixel is floor(u)), ``world_to_camera`` 4×4
    metres. Voxel corners at integer multiples of ``voxel_m``."""
    E = np.ascontiguousarray(np.asarray(world_to_camera, np.float64)[:3, :4], np.float32)
    f32 = np.float32
    _kernels()["integrate"](tsdf, weight, np.ascontiguousarray(coords, np.int64), np.ascontiguousarray(rows, np.int64),
                            np.ascontiguousarray(depth_mm, np.uint16), E, f32(K[0, 0]), f32(K[1, 1]), f32(K[0, 2]),
                            f32(K[1, 2]), f32(voxel_m), f32(trunc_m), f32(depth_max_m))


def marching_cubes_blocks(tsdf: np.ndarray, weight: np.ndarray, coords: np.ndarray, neighbours: np.ndarray,
                          core: np.ndarray, weight_threshold: float, voxel_m: float, key_origin: np.ndarray,
                          key_span: np.ndarray, core_lo: np.ndarray | None = None):
    """The surface of the cells whose origin voxel is in a ``core`` block (N,) bool: vertices
    (V, 3) float32 metres, triangles (T, 3) int32 (counter-clockwise seen from tsdf > 0), each
    vertex's edge key (V,) int64 — ``((X · sy + Y) · sz + Z) · 3 + axis`` for its edge's lower
    voxel (X, Y, Z) − ``key_origin`` in a box of ``key_span`` voxels — and whether another
    region may make the same vertex (V,) bool: its edge's voxel lies in a block that is not
    core, or on the lower face (``core_lo``, blocks) of the core region."""
    table, counts = _table()
    k = _kernels()
    f32 = np.float32
    coords = np.ascontiguousarray(coords, np.int64)
    neighbours = np.ascontiguousarray(neighbours, np.int64)
    lo = np.full(3, np.iinfo(np.int64).min, np.int64) if core_lo is None else np.asarray(core_lo, np.int64)
    cases, slots, n_triangles = k["cases"](tsdf, weight, neighbours, np.ascontiguousarray(core, np.bool_),
                                           f32(weight_threshold), table, counts, EDGE_ORIGIN, EDGE_AXIS)
    V, keys, shared = k["vertices"](tsdf, coords, neighbours, np.ascontiguousarray(core, np.bool_), slots, f32(voxel_m),
                                    np.asarray(key_origin, np.int64), np.asarray(key_span, np.int64), lo)
    T = k["triangles"](cases, slots, neighbours, n_triangles, table, counts, EDGE_ORIGIN, EDGE_AXIS)
    return V, T, keys, shared


@functools.cache
def _table() -> tuple[np.ndarray, np.ndarray]:
    return triangle_table()


def _integrate(tsdf, weight, coords, rows, depth, E, fx, fy, cx, cy, voxel, trunc, depth_max):  # pragma: no cover
    h, w = depth.shape
    right, bottom = np.float32(w - 1), np.float32(h - 1)
    one, zero, scale = np.float32(1.0), np.float32(0.0), np.float32(1000.0)
    for r in range(rows.size):
        b = rows[r]
        xb, yb, zb = coords[b, 0] * 16, coords[b, 1] * 16, coords[b, 2] * 16
        for zv in range(16):
            zs = np.float32(zb + zv) * voxel
            for yv in range(16):
                ys = np.float32(yb + yv) * voxel
                for xv in range(16):
                    xs = np.float32(xb + xv) * voxel
                    # Open3D's float32 arithmetic, in its order (no fused multiply-add without fastmath)
                    zc = xs * E[2, 0] + ys * E[2, 1] + zs * E[2, 2] + E[2, 3]
                    xc = xs * E[0, 0] + ys * E[0, 1] + zs * E[0, 2] + E[0, 3]
                    yc = xs * E[1, 0] + ys * E[1, 1] + zs * E[1, 2] + E[1, 3]
                    inv_z = one / zc
                    u = fx * xc * inv_z + cx
                    v = fy * yc * inv_z + cy
                    if not (u >= zero and v >= zero and u <= right and v <= bottom):
                        continue
                    d = np.float32(depth[np.int64(v), np.int64(u)]) / scale
                    sdf = d - zc
                    if d <= zero or d > depth_max or zc <= zero or sdf < -trunc:
                        continue
                    if sdf > trunc:
                        sdf = trunc
                    sdf = sdf / trunc
                    i = (zv * 16 + yv) * 16 + xv
                    wt = weight[b, i]
                    tsdf[b, i] = (wt * tsdf[b, i] + sdf) * (one / (wt + one))
                    weight[b, i] = wt + one


def _mark_cells(tsdf, weight, neighbours, core, threshold, table, counts, edge_origin, edge_axis):  # pragma: no cover
    """Each core cell's case (0: none) and the edges its triangles use marked −2 in ``slots``."""
    n = neighbours.shape[0]
    cases = np.zeros((n, 4096), np.uint8)
    slots = np.full((n, 4096, 3), -1, np.int32)
    n_triangles = 0
    for b in range(n):
        if not core[b]:
            continue
        for zv in range(16):
            for yv in range(16):
                for xv in range(16):
                    case = 0
                    ok = True
                    for c in range(8):
                        x, y, z = xv + (c & 1), yv + ((c >> 1) & 1), zv + ((c >> 2) & 1)
                        bb = neighbours[b, (x >> 4) | ((y >> 4) << 1) | ((z >> 4) << 2)]
                        if bb < 0:
                            ok = False
                            break
                        i = ((z & 15) * 16 + (y & 15)) * 16 + (x & 15)
                        if not weight[bb, i] > threshold:
                            ok = False
                            break
                        if tsdf[bb, i] < 0:
                            case |= 1 << c
                    if not ok or case == 0 or case == 255:
                        continue
                    cases[b, (zv * 16 + yv) * 16 + xv] = case
                    n_triangles += counts[case]
                    for j in range(3 * counts[case]):
                        e = table[case, j]
                        x, y, z = xv + edge_origin[e, 0], yv + edge_origin[e, 1], zv + edge_origin[e, 2]
                        bb = neighbours[b, (x >> 4) | ((y >> 4) << 1) | ((z >> 4) << 2)]
                        slots[bb, ((z & 15) * 16 + (y & 15)) * 16 + (x & 15), edge_axis[e]] = -2
    return cases, slots, n_triangles


def _make_vertices(tsdf, coords, neighbours, core, slots, voxel, key_origin, key_span, core_lo):  # pragma: no cover
    """A vertex for each marked edge, numbered in block, voxel, axis order (into ``slots``)."""
    n = neighbours.shape[0]
    count = 0
    for b in range(n):
        for i in range(4096):
            for a in range(3):
                if slots[b, i, a] == -2:
                    count += 1
    V = np.empty((count, 3), np.float32)
    keys = np.empty(count, np.int64)
    shared = np.empty(count, np.bool_)
    zero = np.float32(0.0)
    at = 0
    for b in range(n):
        xb, yb, zb = coords[b, 0] * 16, coords[b, 1] * 16, coords[b, 2] * 16
        for zv in range(16):
            for yv in range(16):
                for xv in range(16):
                    i = (zv * 16 + yv) * 16 + xv
                    for a in range(3):
                        if slots[b, i, a] != -2:
                            continue
                        x, y, z = xv + (a == 0), yv + (a == 1), zv + (a == 2)
                        bb = neighbours[b, (x >> 4) | ((y >> 4) << 1) | ((z >> 4) << 2)]
                        to = tsdf[b, i]
                        te = tsdf[bb, ((z & 15) * 16 + (y & 15)) * 16 + (x & 15)]
                        ratio = (zero - to) / (te - to)
                        X, Y, Z = xb + xv, yb + yv, zb + zv
                        V[at, 0] = voxel * (np.float32(X) + (ratio if a == 0 else zero))
                        V[at, 1] = voxel * (np.float32(Y) + (ratio if a == 1 else zero))
                        V[at, 2] = voxel * (np.float32(Z) + (ratio if a == 2 else zero))
                        keys[at] = (((X - key_origin[0]) * key_span[1] + (Y - key_origin[1])) * key_span[2]
                                    + (Z - key_origin[2])) * 3 + a
                        shared[at] = (not core[b] or (coords[b, 0] == core_lo[0] and xv == 0)
                                      or (coords[b, 1] == core_lo[1] and yv == 0)
                                      or (coords[b, 2] == core_lo[2] and zv == 0))
                        slots[b, i, a] = at
                        at += 1
    return V, keys, shared


def _make_triangles(cases, slots, neighbours, n_triangles, table, counts, edge_origin, edge_axis):  # pragma: no cover
    T = np.empty((n_triangles, 3), np.int32)
    at = 0
    n = neighbours.shape[0]
    for b in range(n):
        for zv in range(16):
            for yv in range(16):
                for xv in range(16):
                    case = cases[b, (zv * 16 + yv) * 16 + xv]
                    if case == 0:
                        continue
                    for j in range(3 * counts[case]):
                        e = table[case, j]
                        x, y, z = xv + edge_origin[e, 0], yv + edge_origin[e, 1], zv + edge_origin[e, 2]
                        bb = neighbours[b, (x >> 4) | ((y >> 4) << 1) | ((z >> 4) << 2)]
                        T[at + j // 3, j % 3] = slots[bb, ((z & 15) * 16 + (y & 15)) * 16 + (x & 15), edge_axis[e]]
                    at += counts[case]
    return T
