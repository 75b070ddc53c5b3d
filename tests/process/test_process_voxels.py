"""The compiled TSDF kernels (process/voxels.py): marching cubes against analytic signed distance
fields (a sphere, random fields), the integration and vertices against Open3D's, and the union-find
that removes small components (process/tsdf.py) against scipy's connected components."""
from __future__ import annotations

import numpy as np
import pytest

from process import voxels as vx
from process.scene import View
from process.tsdf import MeshConfig, _remove_small_components, tsdf_mesh


def _blocks_of(field: np.ndarray, weight: np.ndarray | None = None):
    """A dense (16 n)³ field as blocks: coords (N, 3), tsdf and weight (N, 4096) in (z, y, x) order."""
    n = field.shape[0] // 16
    coords = np.array([(i, j, k) for i in range(n) for j in range(n) for k in range(n)], np.int64)
    weight = np.ones_like(field) if weight is None else weight
    cut = lambda a: np.stack([a[16 * i:16 * i + 16, 16 * j:16 * j + 16, 16 * k:16 * k + 16].transpose(2, 1, 0).ravel()  # noqa: E731
                              for i, j, k in coords]).astype(np.float32)
    return coords, cut(field), cut(weight)


def _extract(coords, tsdf, weight, voxel=1.0):
    return vx.marching_cubes_blocks(tsdf, weight, coords, vx.neighbour_table(coords), np.ones(len(coords), bool), 0.5,
                                    voxel, coords.min(0) * 16, (coords.max(0) - coords.min(0) + 2) * 16)


def _edge_counts(T):
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), 1).astype(np.int64)
    return np.unique(e[:, 0] * (T.max() + 1) + e[:, 1], return_counts=True)[1]


def _volume(V, T):
    a, b, c = (V[T[:, i]].astype(np.float64) for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def test_the_table_triangulates_every_case_once_per_sign_change():
    table, counts = vx.triangle_table()
    assert counts[0] == counts[255] == 0 and counts.max() <= 5
    for case in range(256):
        inside = [(case >> i) & 1 for i in range(8)]
        crossing = {e for e, (a, b, _) in enumerate(vx._EDGES) if inside[a] != inside[b]}
        used = table[case, :3 * counts[case]]
        assert set(used) == crossing and np.all(table[case, 3 * counts[case]:] == -1)


def test_sphere_is_closed_outward_and_on_the_sphere():
    n, r = 32, 11.3                              # voxels; the sphere well inside the 2 × 2 × 2 blocks
    g = np.arange(n, dtype=float)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    c = np.array([15.6, 16.2, 15.9])
    dist = np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2) - r
    V, T, keys, _ = _extract(*_blocks_of(np.clip(dist / 4, -1, 1)))
    assert len(np.unique(keys)) == len(V)                           # one vertex per edge
    assert np.all(_edge_counts(T) == 2)                             # closed, manifold
    assert len(V) - len(_edge_counts(T)) + len(T) == 2              # Euler: a sphere
    # linear interpolation of a distance along a voxel edge: off by at most h² / (2 r)
    assert np.abs(np.linalg.norm(V - c, axis=1) - r).max() < 1 / (2 * r)
    assert _volume(V, T) == pytest.approx(4 / 3 * np.pi * r ** 3, rel=0.01)   # > 0: normals outward
    normal = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    assert np.all(np.einsum("ij,ij->i", normal, V[T].mean(1) - c) > 0)


@pytest.mark.parametrize("seed", range(3))
def test_random_fields_give_closed_surfaces(seed):
    """Every case and ambiguous face occurs in a random field; positive at the border, its
    surface must close, so each face's rule agrees from both sides."""
    rng = np.random.default_rng(seed)
    field = rng.uniform(-1, 1, (32, 32, 32))
    field[[0, -1]] = field[:, [0, -1]] = field[:, :, [0, -1]] = 1
    V, T, _, _ = _extract(*_blocks_of(field))
    assert len(T) > 10000 and np.all(_edge_counts(T) == 2)
    assert _volume(V, T) > 0                       # oriented consistently, outward from the inside


def test_unobserved_voxels_leave_the_cells_they_touch_out():
    g = np.arange(32, dtype=float)
    field = np.broadcast_to((g - 15.5)[:, None, None] / 4, (32, 32, 32)).copy()   # a plane x = 15.5
    weight = np.ones_like(field)
    weight[:, :8] = 0                                                   # y < 8 never seen
    V, T, _, _ = _extract(*_blocks_of(field, weight))
    assert np.allclose(V[:, 0], 15.5) and V[:, 1].min() == 8 and V[:, 1].max() == 31
    assert len(T) == 2 * 23 * 31                                         # 23 × 31 cells, two triangles each


# --------------------------------------------------------------------------- against Open3D

def _sphere_view(w=320, h=240, f=300.0):
    """A 0.3 m sphere before a wall at 1.5 m, exact depth rounded to the mm."""
    K = np.array([[f, 0, w / 2 - 0.3], [0, f, h / 2 + 0.2], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, 3] = [0.05, -0.02, 1.0]                       # camera at (−0.05, 0.02, −1) looking along +z
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1)
    o = -T[:3, 3]
    b, a, c = d @ o, (d * d).sum(-1), o @ o - 0.3 ** 2
    disc = b * b - a * c
    z = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, 1.5)
    return View("cam0", 1, np.full((h, w, 3), 128, np.uint8), np.round(z * 1000).astype(np.uint16), K, T)


def test_vertices_are_open3ds_bit_for_bit():
    import open3d as o3d
    view = _sphere_view()
    voxel, trunc = 0.01, 8.0
    Ko = view.K.copy()
    Ko[:2, 2] += 0.5
    o3c = o3d.core
    img = o3d.t.geometry.Image(o3c.Tensor(view.depth_mm))
    vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight"), (o3c.float32, o3c.float32), (1, 1), voxel, 16, 4000)
    blocks = vbg.compute_unique_block_coordinates(img, o3c.Tensor(Ko), o3c.Tensor(view.world_to_camera), 1000.0, 10.0, trunc)
    vbg.integrate(blocks, img, o3c.Tensor(Ko), o3c.Tensor(view.world_to_camera), 1000.0, 10.0, trunc)
    mesh = vbg.extract_triangle_mesh(0.5)
    V0, T0 = mesh.vertex.positions.numpy(), mesh.triangle.indices.numpy()

    coords = blocks.numpy().astype(np.int64)
    tsdf, weight = np.zeros((2, len(coords), 4096), np.float32)
    vx.integrate_blocks(tsdf, weight, coords, np.arange(len(coords)), view.depth_mm, Ko, view.world_to_camera, voxel,
                        trunc * voxel, 10.0)
    V1, T1, _, _ = _extract(coords, tsdf, weight, voxel)
    assert len(V0) > 10000 and len(T1) == len(T0)
    bits = lambda V: np.sort(V.view(np.int32).reshape(-1, 3).view(np.dtype((np.void, 12))).ravel())  # noqa: E731
    assert np.array_equal(bits(V0), bits(V1))
    area = lambda V, T: 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1).sum()  # noqa: E731
    assert area(V1, T1) == pytest.approx(area(V0, T0), rel=1e-3)
    # the triangulations differ only inside cells: every centroid within half a voxel of Open3D's surface
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(V0), o3c.Tensor(T0.astype(np.uint32)))
    assert scene.compute_distance(o3c.Tensor(V1[T1].mean(1))).numpy().max() < voxel / 2


def test_both_engines_give_the_same_vertices_through_chunks():
    view = _sphere_view()
    meshes = {e: tsdf_mesh([view], MeshConfig(voxel_m=0.01, chunk_blocks=2, engine=e, isolate=False))
              for e in ("numba", "open3d")}
    (Vn, Tn, _, sn), (Vo, To, _, so) = meshes["numba"], meshes["open3d"]
    assert sn["engine"] == "numba" and so["engine"] == "open3d" and sn["chunks"] == so["chunks"] > 4
    as_set = lambda V: np.unique(V.astype(np.float32).view(np.int32).reshape(-1, 3), axis=0)  # noqa: E731
    assert np.array_equal(as_set(Vn), as_set(Vo)) and len(Tn) == len(To)
    assert sn["vertices_welded"] > 0 and np.all(_edge_counts(Tn) <= 2)


# --------------------------------------------------------------------------- small components

def test_small_components_are_scipys_components():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    rng = np.random.default_rng(3)
    V = rng.uniform(0, 1, (3000, 3))
    T = rng.integers(0, 3000, (1200, 3))
    area = 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)
    edges = np.concatenate([T[:, [0, 1]], T[:, [1, 2]]])
    n, label = connected_components(coo_matrix((np.ones(len(edges)), tuple(edges.T)), shape=(3000, 3000)), directed=False)
    comp_area = np.bincount(label[T[:, 0]], area, n)
    threshold = float(np.median(comp_area[comp_area > 0]))
    _, T_kept, n_small, n_dropped = _remove_small_components(V, T, threshold)
    keep = comp_area[label[T[:, 0]]] >= threshold
    assert n_small == int((comp_area < threshold).sum()) and n_dropped == int((~keep).sum()) > 0
    assert len(T_kept) == keep.sum()
