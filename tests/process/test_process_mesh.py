"""TSDF mesh and texture (process/tsdf.py, process/texture.py) against analytic scenes — planes
and boxes seen by pinhole views whose depth is computed exactly here — and against the
simulator's ground-truth mesh."""
from __future__ import annotations

import ctypes
import json

import cv2
import numpy as np
import pytest

from process.scene import View
from process.texture import (TextureConfig, atlas_of, project_vertices, select_views, texture_mesh,
                             triangle_uvs, write_mesh_ply, write_textured_obj)
from process.tsdf import MeshConfig, MeshError, make_mesh, run_isolated, tsdf_mesh

W_PX, H_PX, F_PX = 320, 240, 300.0


# --------------------------------------------------------------------------- analytic scenes

def _K(w=W_PX, h=H_PX, f=F_PX):
    # A fractional principal point, so a half-pixel slip anywhere shows.
    return np.array([[f, 0, w / 2 - 0.3], [0, f, h / 2 + 0.2], [0, 0, 1.0]])


def _look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world→camera, OpenCV axes (x right, y down, z forward)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:                  # looking straight down: pick any right
        x = np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def _rect(centre, half_a, half_b):
    """A rectangle: centre and two half-edge vectors (its normal is a × b)."""
    return np.asarray(centre, float), np.asarray(half_a, float), np.asarray(half_b, float)


def _box(centre, half):
    c, (hx, hy, hz) = np.asarray(centre, float), half
    ex, ey, ez = np.array([hx, 0, 0.0]), np.array([0, hy, 0.0]), np.array([0, 0, hz])
    return [_rect(c + ez, ex, ey), _rect(c - ez, ey, ex), _rect(c + ex, ey, ez), _rect(c - ex, ez, ey),
            _rect(c + ey, ez, ex), _rect(c - ey, ex, ez)]


def _rays(K, T, w, h):
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, t = T[:3, :3], T[:3, 3]
    return -R.T @ t, d_cam @ R                     # ray parameter = camera z, since d_cam.z = 1


def _hit(origin, dirs, rects):
    """Camera z of the nearest rectangle along each ray (inf: none), the hit point, and which
    rectangle (−1: none)."""
    best = np.full(dirs.shape[:-1], np.inf)
    which = np.full(dirs.shape[:-1], -1)
    for k, (c, a, b) in enumerate(rects):
        n = np.cross(a, b)
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((c - origin) @ n) / denom
        p = origin + t[..., None] * dirs
        sa = (p - c) @ a / (a @ a)
        sb = (p - c) @ b / (b @ b)
        nearer = (t > 0) & (np.abs(sa) <= 1) & (np.abs(sb) <= 1) & (t < best)
        best = np.where(nearer, t, best)
        which = np.where(nearer, k, which)
    return best, origin + np.where(np.isfinite(best), best, 0)[..., None] * dirs, which


def _view(name, eye, target, rects, color=(128, 128, 128), pattern=None, K=None, w=W_PX, h=H_PX, frame=1):
    """A view of ``rects`` with exact depth (rounded to the mm, as the sensor writes it); colour
    solid, or ``pattern(points) -> BGR`` of the surface point each pixel sees."""
    K = _K(w, h) if K is None else K
    T = _look_at(eye, target)
    o, d = _rays(K, T, w, h)
    z, p, _ = _hit(o, d, rects)
    depth = np.where(np.isfinite(z), np.round(z * 1000), 0).astype(np.uint16)
    col = np.empty((h, w, 3), np.uint8)
    col[:] = color
    if pattern is not None:
        col = pattern(p)
    return View(name, frame, col, depth, K, T)


def _smooth_pattern(p):
    """A smooth colour field on the surface (bilinear texture lookups reproduce it to < 1 DN)."""
    x, y = p[..., 0], p[..., 1]
    b = 128 + 100 * np.sin(2 * np.pi * x / 0.7)
    g = 128 + 100 * np.cos(2 * np.pi * y / 0.9)
    r = 128 + 60 * np.sin(2 * np.pi * (x + y) / 1.3)
    return np.clip(np.round(np.stack([b, g, r], -1)), 0, 255).astype(np.uint8)


FLOOR = _rect((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.0, 0.5, 0.0))          # 1 m × 1 m at z = 0, normal +z


def _edges(T):
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), 1)
    keys, counts = np.unique(e[:, 0] * (T.max() + 1) + e[:, 1], return_counts=True)
    return keys, counts


def _area(V, T):
    return float(0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1).sum())


def _area_xy(V, T):
    """Area projected on z = 0: a plane's area without the millimetre roughness the voxels'
    nearest-pixel lookups give its mesh (which adds a few % of 3D area at 1 cm voxels)."""
    a, b = V[T[:, 1], :2] - V[T[:, 0], :2], V[T[:, 2], :2] - V[T[:, 0], :2]
    return float(0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum())


def _canonical(V, T):
    """The triangles as a sorted set of exact corner coordinates: Open3D's parallel extraction
    numbers vertices and triangles in a different order each run."""
    corners = V.astype(np.float32).view(np.int32).reshape(-1, 3)[T]          # (T, 3, 3) exact bits
    order = np.lexsort(corners.transpose(2, 0, 1)[::-1], axis=1)
    return np.unique(np.take_along_axis(corners, order[..., None], 1).reshape(len(T), 9), axis=0)


def _distance_to_box_or_floor(P, centre, half):
    q = np.abs(P - centre) - half
    to_box = np.where(q.max(1) > 0, np.linalg.norm(np.maximum(q, 0), axis=1), -q.max(1))
    return np.minimum(to_box, np.abs(P[:, 2]))


def _pixel_depth_step_m(view, rects):
    """Largest depth change between neighbouring pixels of one surface: what the nearest-pixel
    lookup of a voxel's projection can be off by (half of it, at most)."""
    o, d = _rays(view.K, view.world_to_camera, *view.size)
    which = _hit(o, d, rects)[2]
    z = view.depth_mm.astype(float) / 1000
    steps = [np.abs(np.diff(z, axis=a))[(np.diff(which, axis=a) == 0) & (np.delete(which, 0, axis=a) >= 0)]
             for a in (0, 1)]
    return max(float(s.max()) for s in steps)


# --------------------------------------------------------------------------- geometry

def test_plane_mesh_lies_on_the_plane_with_its_area_and_welded_seams():
    view = _view("cam0", (0.3, -1.2, 1.5), (0.0, 0.0, 0.0), [FLOOR])
    voxel = 0.01
    V, T, C, stats = tsdf_mesh([view], MeshConfig(voxel_m=voxel, chunk_blocks=2))       # 32 cm chunks
    assert stats["chunks"] >= 9 and stats["isolated"] and stats["empty"] is None
    # Each voxel reads the depth of the pixel nearest its projection: off by up to half a
    # pixel's depth step, plus the sensor's 0.5 mm rounding.
    bound = 0.5 * _pixel_depth_step_m(view, [FLOOR]) + 0.0005
    z = V[:, 2]
    assert np.abs(z).max() <= bound
    # Those errors dither across voxels; a half-pixel convention slip would bias them all.
    assert abs(z.mean()) < 0.1 * bound
    # The surface stops within a voxel or two of the patch's edge (cells need all 8 corners seen).
    # (0.5 px beyond it at most: at ≤ 2.3 m a pixel is ≤ 7.7 mm.)
    assert 1.0 - 4 * 2 * voxel < _area_xy(V, T) <= 1.0 + 4 * 0.5 * 0.0077
    keys, counts = _edges(T)
    assert counts.max() == 2                                            # manifold
    # Open edges only around the patch (4 m): unwelded chunk seams would add ~2 m per seam line.
    open_keys = keys[counts == 1]
    a, b = open_keys // (T.max() + 1), open_keys % (T.max() + 1)
    assert np.linalg.norm(V[a] - V[b], axis=1).sum() < 4.0 * 1.3
    assert np.all(C == 128)


def test_chunks_do_not_change_the_mesh():
    rects = [FLOOR] + _box((0.1, 0.0, 0.2), (0.2, 0.15, 0.2))
    views = [_view("a", (0.2, -1.5, 1.4), (0, 0, 0.1), rects), _view("b", (-1.3, 0.6, 1.2), (0, 0, 0.1), rects)]
    meshes = []
    for cb in (1, 64):                 # 32 cm chunks (dozens of seams) against one chunk for all
        V, T, _, s = tsdf_mesh(views, MeshConfig(voxel_m=0.02, chunk_blocks=cb, min_component_area_m2=0, isolate=False))
        meshes.append((s["chunks"], _canonical(V, T), len(V)))
    (n_small, tris_small, nv_small), (n_big, tris_big, nv_big) = meshes
    assert n_small > 20 and n_big == 1
    assert np.array_equal(tris_small, tris_big) and nv_small == nv_big


def test_box_from_four_views_lies_on_the_box():
    box = _box((0.0, 0.0, 0.25), (0.25, 0.25, 0.25))
    rects = box + [_rect((0, 0, 0), (1.0, 0, 0), (0, 1.0, 0))]
    eyes = [(1.5, 0.2, 1.2), (-0.2, 1.5, 1.1), (-1.5, -0.1, 1.3), (0.1, -1.5, 1.0)]
    views = [_view(f"cam{k}", e, (0, 0, 0.25), rects) for k, e in enumerate(eyes)]
    V, T, _, stats = tsdf_mesh(views, MeshConfig(voxel_m=0.01, isolate=False))
    bound = 0.5 * max(_pixel_depth_step_m(v, rects) for v in views) + 0.0005
    dist = _distance_to_box_or_floor(V, np.array([0, 0, 0.25]), np.array([0.25, 0.25, 0.25]))
    # 95 % within the analytic bound; the rest is TSDF's known fringe — a view's truncation band
    # behind a silhouette edge or in a concave corner meets another view's free space — which
    # stays within the truncation distance.
    assert np.quantile(dist, 0.95) <= bound and dist.max() <= 8 * 0.01
    # The top (0.25 m²) is seen by all four: its area is there, and nothing grows inside the box.
    c = V[T].mean(1)
    top = (np.abs(c[:, 2] - 0.5) < bound) & np.all(np.abs(c[:, :2]) < 0.25, 1)
    assert 0.25 * 0.95 < _area(V, T[top]) <= 0.25 * 1.02
    assert not np.any(np.all(np.abs(V - (0, 0, 0.25)) < 0.25 - 3 * 0.01, 1))


# --------------------------------------------------------------------------- texture

RED, GREEN = (0, 0, 255), (0, 255, 0)
OCCLUDER = _rect((0.0, 0.0, 0.5), (0.15, 0, 0), (0, 0.15, 0))           # 30 cm square, 50 cm up
EYE_A, EYE_B = np.array([0.05, 0.02, 2.0]), np.array([1.6, 0.1, 1.4])


def _occluded(points, eye, rect):
    """Whether the segment point → eye crosses the rectangle (points below it)."""
    c, a, b = rect
    n = np.cross(a, b)
    d = eye - points
    t = ((c - points) @ n) / (d @ n)
    q = points + t[:, None] * d
    return (t > 0) & (t < 1) & (np.abs((q - c) @ a / (a @ a)) <= 1) & (np.abs((q - c) @ b / (b @ b)) <= 1)


def _floor_grid(half_m=0.6, step_m=0.02):
    n = int(round(2 * half_m / step_m)) + 1
    x, y = np.meshgrid(np.linspace(-half_m, half_m, n), np.linspace(-half_m, half_m, n))
    V = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    T = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])   # normal +z
    return V, T


def _two_views():
    floor = _rect((0, 0, 0), (0.6, 0, 0), (0, 0.6, 0))
    K = _K(400, 300, 350.0)
    a = _view("top", EYE_A, (0, 0, 0), [floor, OCCLUDER], RED, K=K, w=400, h=300)
    b = _view("side", EYE_B, (0, 0, 0), [floor, OCCLUDER], GREEN, K=K, w=400, h=300)
    return a, b


def _expected_view(points, views, margin_m):
    """0 / 1 where only that view can be right, −1 where the answer is not analytic (near a
    shadow or image edge). Both seeing it: 0, the frontal one (both z-errors are depth rounding)."""
    occ = [_occluded(points, -v.world_to_camera[:3, :3].T @ v.world_to_camera[:3, 3], OCCLUDER) for v in views]
    near_edge = np.zeros(len(points), bool)
    for v in views:
        eye = -v.world_to_camera[:3, :3].T @ v.world_to_camera[:3, 3]
        for dx in (-margin_m, margin_m):
            for dy in (-margin_m, margin_m):
                near_edge |= _occluded(points + (dx, dy, 0), eye, OCCLUDER) != _occluded(points, eye, OCCLUDER)
    seen = [~o for o in occ]
    out = np.where(seen[0], 0, np.where(seen[1], 1, -1))
    out[near_edge] = -1
    return out


def test_each_triangle_gets_the_view_that_sees_it():
    a, b = _two_views()
    V, T = _floor_grid()
    projections = [project_vertices(V, v) for v in (a, b)]
    choice, counts = select_views(V, T, projections, TextureConfig())
    expected = _expected_view(V[T].mean(1), (a, b), margin_m=0.03)
    sure = expected >= 0
    assert (expected == 1).sum() > 100 and (expected == 0).sum() > 1000          # both cases occur
    assert np.array_equal(choice[sure], expected[sure])
    assert counts["none"] == 0 and counts["visible"] >= sure.sum()


def test_textured_mesh_shows_the_unoccluded_view(tmp_path):
    a, b = _two_views()
    stats = make_mesh([a, b], MeshConfig(voxel_m=0.01, isolate=False), tmp_path / "m" / "1.obj")
    assert {p.name for p in (tmp_path / "m").iterdir()} == {"1.obj", "1.mtl", "1.png", "1.ply"}
    assert stats["texture"]["choice"]["none"] == 0 and stats["triangles"] == stats["texture"]["triangles_per_view"]["top"] + stats["texture"]["triangles_per_view"]["side"]
    from geometry.obj import read_obj
    from geometry.raycast import MeshRenderer
    r = MeshRenderer(read_obj(tmp_path / "m" / "1.obj")).render(b.K, b.world_to_camera, 400, 300)
    o, d = _rays(b.K, b.world_to_camera, 400, 300)
    z_floor, p, _ = _hit(o, d, [_rect((0, 0, 0), (0.6, 0, 0), (0, 0.6, 0))])
    z_occ = _hit(o, d, [OCCLUDER])[0]
    on_floor = np.isfinite(z_floor) & ~np.isfinite(z_occ) & (r.triangle >= 0)
    expected = np.full(z_floor.shape, -1)
    expected[on_floor] = _expected_view(p[on_floor], (a, b), margin_m=0.03)
    img = r.image.astype(int)
    is_red = (img[..., 2] > 200) & (img[..., 1] < 50)
    is_green = (img[..., 1] > 200) & (img[..., 2] < 50)
    assert (expected == 1).sum() > 200 and (expected == 0).sum() > 5000
    assert is_green[expected == 1].mean() > 0.98
    assert is_red[expected == 0].mean() > 0.98


def test_obj_round_trip_and_render_reproduce_the_view(tmp_path):
    from geometry.obj import read_obj
    from geometry.raycast import MeshRenderer
    view = _view("cam0", (0.2, -1.0, 1.3), (0, 0, 0), [FLOOR], pattern=_smooth_pattern)
    V, T, C, _ = tsdf_mesh([view], MeshConfig(voxel_m=0.01, isolate=False))
    uvs, atlas, tex = texture_mesh(V, T, [view])
    assert atlas.shape == (H_PX + 2 * 2 + 8, W_PX + 2 * 2, 3)
    write_textured_obj(tmp_path / "f.obj", V, T, uvs, atlas)
    write_mesh_ply(tmp_path / "f.ply", V, T, C)
    assert not list(tmp_path.glob(".*.tmp"))
    m = read_obj(tmp_path / "f.obj")
    # 6 decimals written: half a unit of the last, plus float32's rounding of UVs near 1
    assert np.abs(m.vertices - V).max() <= 5e-7 and np.array_equal(m.triangles, T)
    assert np.abs(m.uvs - uvs).max() <= 5e-7 + 1e-7 and np.array_equal(m.textures[0].image, atlas)
    r = MeshRenderer(m).render(view.K, view.world_to_camera, W_PX, H_PX)
    hit = cv2.erode((r.triangle >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert hit.mean() > 0.3
    # The texture is the view's own image at each corner's projection, so rendering it from that
    # view gives the image back (bilinear on a smooth field: well under one level).
    diff = np.abs(r.image.astype(int) - view.color.astype(int))[hit]
    assert diff.mean() < 0.5 and np.quantile(diff, 0.99) <= 2
    import open3d as o3d
    ply = o3d.io.read_triangle_mesh(str(tmp_path / "f.ply"))
    assert np.array_equal(np.asarray(ply.triangles), T) and np.abs(np.asarray(ply.vertices) - V).max() < 1e-6
    assert np.array_equal(np.round(np.asarray(ply.vertex_colors) * 255).astype(np.uint8), C[:, ::-1])


def test_atlas_uvs_point_at_the_projected_pixel():
    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 256, (30, 40, 3), dtype=np.uint8) for _ in range(3)]
    atlas, offsets, grey = atlas_of(imgs, pad_px=2)
    for im, (x0, y0) in zip(imgs, offsets):
        assert np.array_equal(atlas[y0:y0 + 30, x0:x0 + 40], im)
    assert np.all(atlas[grey[1], grey[0]] == 128)
    # one triangle per view, and one untextured: UV → atlas pixel = projected pixel + offset
    from process.texture import Projection
    proj = [Projection(np.array([3.0, 10, 5]) + k, np.array([4.0, 2, 20]), np.zeros(3), np.zeros(3), np.zeros(3))
            for k in range(3)]
    T = np.array([[0, 1, 2]] * 4)
    uv = triangle_uvs(T, np.array([0, 1, 2, -1]), proj, offsets, atlas.shape, grey)
    H, Wa = atlas.shape[:2]
    x, y = uv[..., 0] * Wa - 0.5, (1 - uv[..., 1]) * H - 0.5
    for k in range(3):
        np.testing.assert_allclose(x[k], proj[k].u + offsets[k, 0], atol=1e-3)
        np.testing.assert_allclose(y[k], proj[k].v + offsets[k, 1], atol=1e-3)
    np.testing.assert_allclose(x[3], grey[0], atol=1e-3)
    np.testing.assert_allclose(y[3], grey[1], atol=1e-3)


# --------------------------------------------------------------------------- stability

def test_empty_depth_is_reported_and_writes_nothing(tmp_path):
    view = _view("cam0", (0.3, -1.2, 1.5), (0, 0, 0), [FLOOR])
    blank = View("cam0", 1, view.color, np.zeros_like(view.depth_mm), view.K, view.world_to_camera)
    V, T, C, stats = tsdf_mesh([blank], MeshConfig(voxel_m=0.02))
    assert len(V) == len(T) == 0 and stats["empty"] == "no view has valid depth"
    assert stats["views_ignored"] == {"cam0": "no valid depth"}
    assert tsdf_mesh([], MeshConfig(voxel_m=0.02))[3]["empty"] == "no views"
    with pytest.raises(MeshError, match="no mesh"):
        make_mesh([blank], MeshConfig(voxel_m=0.02), tmp_path / "1.obj")
    assert not list(tmp_path.iterdir())


def test_an_all_invalid_view_is_ignored():
    good = _view("cam0", (0.3, -1.2, 1.5), (0, 0, 0), [FLOOR])
    bad = _view("cam1", (-0.3, 1.2, 1.5), (0, 0, 0), [FLOOR])
    for fill in (0, 65535):
        invalid = View("cam1", 1, bad.color, np.full_like(bad.depth_mm, fill), bad.K, bad.world_to_camera)
        cfg = MeshConfig(voxel_m=0.02, isolate=False)
        V1, T1, _, s1 = tsdf_mesh([good, invalid], cfg)
        V0, T0, _, _ = tsdf_mesh([good], cfg)
        assert s1["views_used"] == ["cam0"] and s1["views_ignored"] == {"cam1": "no valid depth"}
        assert len(T1) > 1000 and np.array_equal(_canonical(V0, T0), _canonical(V1, T1))


def test_the_compiled_mesh_and_its_decimation_repeat_vertex_for_vertex():
    """What lets the compression benchmark's Draco points repeat from run to run: the same
    views give the same vertices in the same order, and so the same decimated mesh (Open3D's
    engine returns them in another order each run, docs/accuracy.md "Compression")."""
    from geometry.decimate import decimate
    from geometry.mesh import Mesh
    views = [_view("cam0", (0.3, -1.2, 1.5), (0, 0, 0), [FLOOR]), _view("cam1", (-0.3, 1.2, 1.5), (0, 0, 0), [FLOOR])]
    runs = []
    for _ in range(2):
        V, T, _, _ = tsdf_mesh(views, MeshConfig(voxel_m=0.02, engine="numba", isolate=False))
        d = decimate(Mesh(V, T), 90.0)
        runs.append((V, T, d.vertices, d.triangles))
    assert len(runs[0][1]) > 1000 and len(runs[0][3]) < 0.2 * len(runs[0][1])
    for a, b in zip(*runs):
        assert np.array_equal(a, b)


def test_depth_65535_and_beyond_depth_max_are_no_measurement():
    view = _view("cam0", (0.3, -1.2, 1.5), (0, 0, 0), [FLOOR])
    holed = view.depth_mm.copy()
    holed[80:160, 100:200][holed[80:160, 100:200] > 0] = 65535
    zeroed = np.where(holed == 65535, 0, holed).astype(np.uint16)
    meshes = []
    for d, depth_max in ((holed, 10.0), (holed, 100.0), (zeroed, 10.0)):
        v = View("cam0", 1, view.color, d, view.K, view.world_to_camera)
        V, T, _, _ = tsdf_mesh([v], MeshConfig(voxel_m=0.02, depth_max_m=depth_max, isolate=False))
        meshes.append(_canonical(V, T))
        assert np.abs(V[:, 2]).max() < 0.01                       # nothing at 65.5 m, nothing off the plane
    assert np.array_equal(meshes[0], meshes[1]) and np.array_equal(meshes[0], meshes[2])
    full = tsdf_mesh([view], MeshConfig(voxel_m=0.02, isolate=False))[1]
    assert len(meshes[0]) < 0.9 * len(full)                      # the hole is a hole
    # the plane is 1.5–2.3 m from the camera: a 1 m depth_max leaves nothing
    assert tsdf_mesh([view], MeshConfig(voxel_m=0.02, depth_max_m=1.0, isolate=False))[3]["empty"]


def test_a_missing_camera_leaves_a_mesh_of_the_others(tmp_path):
    box = _box((0.0, 0.0, 0.25), (0.25, 0.25, 0.25))
    eyes = [(1.5, 0.2, 1.2), (-0.2, 1.5, 1.1), (-1.5, -0.1, 1.3), (0.1, -1.5, 1.0)]
    views = [_view(f"cam{k}", e, (0, 0, 0.25), box, color=(40 * k, 0, 0)) for k, e in enumerate(eyes)]
    stats = make_mesh(views[:1] + views[2:], MeshConfig(voxel_m=0.02, isolate=False), tmp_path / "1.obj")
    assert stats["views_used"] == ["cam0", "cam2", "cam3"]
    assert set(stats["texture"]["triangles_per_view"]) == {"cam0", "cam2", "cam3"}
    from geometry.obj import read_obj
    m = read_obj(tmp_path / "1.obj")
    # The +y face only cam1 saw is gone; the faces the others see are there.
    centroids = m.vertices[m.triangles].mean(1)
    assert not np.any(centroids[:, 1] > 0.25 - 0.01)
    assert np.any(centroids[:, 0] > 0.25 - 0.01) and np.any(centroids[:, 0] < -0.25 + 0.01)


def test_views_without_overlap_give_both_surfaces():
    left = _rect((-3.0, 0.0, 0.0), (0.4, 0, 0), (0, 0.4, 0))
    right = _rect((3.0, 0.0, 0.0), (0.4, 0, 0), (0, 0.4, 0))
    a = _view("a", (-3.0, -0.8, 1.2), (-3.0, 0, 0), [left, right])
    b = _view("b", (3.0, 0.8, 1.2), (3.0, 0, 0), [left, right])
    assert not (a.depth_mm > 0).all() and (a.depth_mm > 0).any() and (b.depth_mm > 0).any()
    V, T, _, stats = tsdf_mesh([a, b], MeshConfig(voxel_m=0.02, isolate=False))
    assert stats["chunks"] >= 2 and np.abs(V[:, 2]).max() < 0.01
    centroid_x = V[T].mean(1)[:, 0]
    for side, x0 in ((centroid_x < 0, -3.0), (centroid_x > 0, 3.0)):
        assert np.abs(V[T[side]].reshape(-1, 3)[:, 0] - x0).max() <= 0.4 + 0.01
        assert 0.64 * 0.85 < _area_xy(V, T[side]) <= 0.64 * 1.02


# --------------------------------------------------------------------------- native crashes

def test_a_native_crash_in_the_child_is_a_clear_error():
    with pytest.raises(MeshError, match="SIGSEGV.*Open3D crashed natively"):
        run_isolated(ctypes.string_at, (0,), "probe")              # reads address 0
    with pytest.raises(MeshError, match="probe.*invalid literal"):
        run_isolated(int, ("x",), "probe")


def test_config_is_checked():
    with pytest.raises(MeshError, match="voxel"):
        MeshConfig(voxel_m=0)
    with pytest.raises(MeshError, match="min_views"):
        MeshConfig(min_views=0)
    with pytest.raises(MeshError, match="bounds"):
        MeshConfig(bounds_m=((0, 0, 0), (1, -1, 1)))


def test_bounds_crop_the_mesh():
    view = _view("cam0", (0.3, -1.2, 1.5), (0, 0, 0), [FLOOR])
    box = ((-0.2, -0.3, -0.1), (0.3, 0.2, 0.1))
    V, T, _, _ = tsdf_mesh([view], MeshConfig(voxel_m=0.01, bounds_m=box, isolate=False))
    c = V[T].mean(1)
    assert np.all((c >= box[0]) & (c < box[1]))
    assert 0.25 * 0.95 < _area_xy(V, T) <= 0.25 * 1.001                  # the 0.5 × 0.5 m of the patch inside


# --------------------------------------------------------------------------- ground truth

def test_sim_session_mesh_against_ground_truth(sim_capture, tmp_path):
    import open3d as o3d
    from process.scene import open_scene
    from sim.truth import truth_calibration
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps(truth_calibration(sim_capture)))
    views, missing = open_scene(sim_capture, calibration=cal).views(1)
    assert len(views) == 4 and not missing
    voxel = 0.02
    V, T, _, stats = tsdf_mesh(views, MeshConfig(voxel_m=voxel))
    assert stats["triangles"] > 100_000

    gt = o3d.io.read_triangle_mesh(str(sim_capture / "ground_truth" / "mesh" / "1.ply"))
    gt_scene = o3d.t.geometry.RaycastingScene()
    gt_scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt))
    d_mesh = gt_scene.compute_distance(o3d.core.Tensor(V.astype(np.float32))).numpy()

    # The bounds, from the simulator's depth model of each camera (ground_truth/cameras.json):
    # a measured pixel is off by its bias |(scale − 1)·z + offset| plus noise of σ(z) = base +
    # per_m2·z², i.e. by |bias| + 0.674σ at the median and |bias| + √(2/π)·σ on average (half-
    # normal). The mesh, fused from those pixels, must be no worse at the median; on average
    # it may add half a voxel of discretisation and the fringe flying pixels leave at edges.
    models = {c["name"]: c["depth_model"] for c in
              json.loads((sim_capture / "ground_truth" / "cameras.json").read_text())["cameras"]}
    at_median, on_average = [], []
    for v in views:
        m = models[v.camera]
        z = v.depth_mm[v.depth_mm > 0].astype(float) / 1000
        bias = np.abs((m["scale"] - 1) * z + m["offset_mm"] / 1000)
        sigma = (m["noise_base_mm"] + m["noise_per_m2_mm"] * z ** 2) / 1000
        at_median.append(bias + 0.674 * sigma)
        on_average.append(bias + np.sqrt(2 / np.pi) * sigma)
    assert np.median(d_mesh) <= np.median(np.concatenate(at_median))
    assert d_mesh.mean() <= np.concatenate(on_average).mean() + voxel / 2

    # Completeness where the cameras measured: surface points of the true mesh within 2 cm of a
    # measured (back-projected) depth pixel must be within 5 cm of the mesh.
    o3d.utility.random.seed(1)
    gt_pts = np.asarray(gt.sample_points_uniformly(60_000).points)
    measured = []
    for v in views:
        vv, uu = np.nonzero(v.depth_mm > 0)
        z = v.depth_mm[vv, uu] / 1000.0
        pc = np.stack([(uu - v.K[0, 2]) * z / v.K[0, 0], (vv - v.K[1, 2]) * z / v.K[1, 1], z], 1)
        R, t = v.world_to_camera[:3, :3], v.world_to_camera[:3, 3]
        measured.append(((pc - t) @ R)[::7])
    from scipy.spatial import cKDTree
    seen = cKDTree(np.concatenate(measured)).query(gt_pts, distance_upper_bound=0.02)[0] < 0.02
    mesh_scene = o3d.t.geometry.RaycastingScene()
    mesh_scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(T.astype(np.uint32)))
    d_gt = mesh_scene.compute_distance(o3d.core.Tensor(gt_pts[seen].astype(np.float32))).numpy()
    assert seen.mean() > 0.3
    assert (d_gt < 0.05).mean() > 0.97


# --------------------------------------------------------------------------- the fast path (issue 15)

def _reference_choice(V, T, projections, cfg):
    """The docstring's rule, triangle by triangle and view by view (slow, obvious)."""
    from process.texture import vertex_normals
    normals = vertex_normals(V, T)
    out = []
    for tri in T:
        centroid = V[tri].mean(0)
        n = normals[tri].sum(0)
        n = n / max(np.linalg.norm(n), 1e-30)
        err, nearest, cos = [], [], []
        for pr in projections:
            e = pr.z_error[tri]
            in_image = not np.isinf(e).any()
            meas = np.isfinite(e)
            agg = e[meas].sum() / max(meas.sum(), 1) if meas.any() else np.inf
            within = not (meas & (pr.excess[tri] > 0)).any()
            err.append(agg if in_image and meas.any() and within else np.inf)
            nearest.append(agg if in_image and meas.any() else np.inf)
            to_cam = pr.centre - centroid
            cos.append(n @ to_cam / max(np.linalg.norm(to_cam), 1e-30) if in_image else -np.inf)
        err, nearest, cos = np.array(err), np.array(nearest), np.array(cos)
        if np.isfinite(err).any():
            tied = np.isfinite(err) & (err <= err.min() + cfg.tie_m)
            out.append(int(np.argmax(np.where(tied, cos, -np.inf))))
        elif np.isfinite(nearest).any():
            out.append(int(np.argmin(nearest)))
        elif np.isfinite(cos).any():
            out.append(int(np.argmax(cos)))
        else:
            out.append(-1)
    return np.array(out)


def test_packed_view_selection_follows_the_rule_corner_by_corner():
    """Random triangles and five views, with every case: seen,
    beyond the tolerance, no depth, outside the image, ties; checked against the rule applied
    one triangle at a time."""
    from process.texture import Projection
    rng = np.random.default_rng(7)
    n_v, n_t, k = 400, 1500, 5
    V = rng.uniform(-1, 1, (n_v, 3))
    T = rng.integers(0, n_v, (n_t, 3))
    projections = []
    for j in range(k):
        z_error = rng.choice([0.001, 0.004, 0.012, 0.03], n_v).astype(np.float32) + rng.uniform(0, 1e-3, n_v).astype(np.float32)
        kind = rng.uniform(size=n_v)
        z_error[kind < 0.08] = np.nan                    # no depth there
        z_error[(kind >= 0.08) & (kind < 0.14)] = np.inf  # outside the image
        excess = (z_error - np.float32(0.015)).astype(np.float32)
        projections.append(Projection(np.zeros(n_v, np.float32), np.zeros(n_v, np.float32), z_error, excess,
                                      rng.uniform(-3, 3, 3)))
    cfg = TextureConfig()
    choice, counts = select_views(V, T, projections, cfg)
    expected = _reference_choice(V, T, projections, cfg)
    assert np.array_equal(choice, expected)
    assert counts["visible"] > 500 and counts["nearest"] > 10 and sum(counts.values()) == n_t


def test_indexed_uvs_are_the_per_corner_uvs():
    from process.texture import indexed_uvs
    a, b = _two_views()
    V, T = _floor_grid()
    projections = [project_vertices(V, v) for v in (a, b)]
    choice, _ = select_views(V, T, projections)
    choice[::7] = -1                                      # some triangles untextured
    atlas, offsets, grey = atlas_of([a.color, b.color])
    per_corner = triangle_uvs(T, choice, projections, offsets, atlas.shape, grey)
    table, index = indexed_uvs(T, choice, projections, offsets, atlas.shape, grey)
    assert np.array_equal(table[index], per_corner)
    # one entry per (vertex, view) used, one for the grey strip
    pairs = {(int(t), int(c)) for row, c in zip(T, choice) if c >= 0 for t in row}
    assert len(table) == len(pairs) + 1


def test_vertex_colours_come_from_the_views_that_see_them():
    """A floor seen by two views of different solid colours: where both see it, the mean;
    where one does, its colour; under the occluder's shadow, the view that sees it."""
    from process.texture import vertex_colors
    a, b = _two_views()
    a = View(a.camera, 1, np.full_like(a.color, (10, 100, 200)), a.depth_mm, a.K, a.world_to_camera)
    b = View(b.camera, 1, np.full_like(b.color, (50, 20, 0)), b.depth_mm, b.K, b.world_to_camera)
    V, _ = _floor_grid()
    projections = [project_vertices(V, v) for v in (a, b)]
    C = vertex_colors(projections, [a, b])
    seen = [np.isfinite(p.z_error) & (p.excess <= 0) for p in projections]
    both, only_a, only_b = seen[0] & seen[1], seen[0] & ~seen[1], ~seen[0] & seen[1]
    assert both.sum() > 100 and only_a.sum() > 10 and only_b.sum() > 10
    assert np.all(C[both] == (30, 60, 100))
    assert np.all(C[only_a] == (10, 100, 200)) and np.all(C[only_b] == (50, 20, 0))


def test_obj_number_text_is_printf_text():
    """The compiled OBJ rows against Python's own %d / %.6f, over the widths and edge values a
    mesh writes, in batches smaller than the rows (number widths are per batch and column)."""
    import io
    from process.objtext import write_face_rows, write_fixed_rows
    rng = np.random.default_rng(0)
    ints = np.concatenate([rng.integers(1, 10 ** 8, 3000), [1, 9, 10, 9999, 10000, 10001, 99999999, 10 ** 8, 123456789],
                           np.arange(1, 120)])
    fv, ft = rng.choice(ints, (1500, 3)), rng.choice(ints[ints < 10 ** 5], (1500, 3))
    got = io.BytesIO()
    write_face_rows(got, fv - 1, ft - 1, batch=400)
    wv, wt = len(str(fv.max())), len(str(ft.max()))
    want = b"".join(b"f" + b"".join(b" %*d/%-*d" % (wv, a, wt, b) for a, b in zip(rv, rt)) + b"\n" for rv, rt in zip(fv, ft))
    assert got.getvalue() == want
    x = np.concatenate([rng.uniform(-12, 12, 3000), [0.0, -0.0, -4e-7, -6e-7, 4.9999995e-7, 0.5, -9.9999996, 1.0]])
    x[1000:1400] /= 100                                 # a batch of narrower numbers
    for values in (x.astype(np.float32), np.abs(x) / 12.5):
        rows = values[:len(values) // 2 * 2].reshape(-1, 2)
        got = io.BytesIO()
        write_fixed_rows(got, b"vt", rows, batch=300)
        want = []
        for s in range(0, len(rows), 300):
            tokens = [[("-" if v < 0 and round(abs(float(v)) * 1e6) > 0 else "") + "%.6f" % abs(float(v)) for v in column]
                      for column in rows[s:s + 300].T.astype(np.float64)]
            widths = [max(len(t.lstrip("-")) for t in column) + 1 for column in tokens]
            want += [b"vt" + b"".join(b" " + t.rjust(w).encode() for t, w in zip(row, widths)) + b"\n"
                     for row in zip(*tokens)]
        assert got.getvalue() == b"".join(want)


def test_make_mesh_records_its_device_stages_and_memory(tmp_path):
    """In the child: the whole frameset (fusion, texture, writes), each stage's time and peak
    RSS recorded; the PLY's vertex colours are the view's colour (solid here)."""
    view = _view("cam0", (0.3, -1.2, 1.5), (0, 0, 0), [FLOOR], color=(40, 90, 160))
    stats = make_mesh([view], MeshConfig(voxel_m=0.02), tmp_path / "1.obj", device="auto")
    assert stats["device"] in ("CPU:0", "CUDA:0") and stats["isolated"]
    assert set(stats["peak_rss_gb"]) == {"integrate", "extract", "merge", "components", "texture", "write_ply",
                                         "write_obj"}
    assert all(0.01 < g < 8 for g in stats["peak_rss_gb"].values())
    import open3d as o3d
    ply = o3d.io.read_triangle_mesh(str(tmp_path / "1.ply"))
    assert len(ply.triangles) == stats["triangles"] > 1000
    assert np.all(np.round(np.asarray(ply.vertex_colors) * 255) == (160, 90, 40))       # RGB in the PLY


def test_devices_are_checked_with_a_one_line_error():
    import open3d as o3d
    from process.tsdf import resolve_device
    assert resolve_device("cpu") == "CPU:0" and resolve_device(None) == "CPU:0"
    assert resolve_device("auto") == ("CUDA:0" if o3d.core.cuda.is_available() else "CPU:0")
    for bad in ("gpu", "cuda:x", "cuda:99"):
        with pytest.raises(MeshError, match="--device") as e:
            resolve_device(bad)
        assert "\n" not in str(e.value)
    if not o3d.core.cuda.is_available():
        with pytest.raises(MeshError, match="no CUDA device"):
            resolve_device("cuda:0")


def test_the_fused_geometry_is_the_same_on_the_cpu_device_in_and_out_of_the_child():
    view = _view("cam0", (0.3, -1.2, 1.5), (0, 0, 0), [FLOOR] + _box((0.1, 0.1, 0.15), (0.1, 0.12, 0.15)))
    cfg = MeshConfig(voxel_m=0.02, chunk_blocks=2)
    V0, T0, _, s0 = tsdf_mesh([view], cfg)
    V1, T1, _, s1 = tsdf_mesh([view], replace_cfg(cfg, isolate=False), device="cpu")
    assert s0["chunks"] > 1 and s0["device"] == s1["device"] == "CPU:0"
    assert np.array_equal(_canonical(V0, T0), _canonical(V1, T1))


def replace_cfg(cfg, **kw):
    from dataclasses import replace
    return replace(cfg, **kw)
