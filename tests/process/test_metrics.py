"""Metrics (issue 7): analytic meshes, images and clouds whose GCS, SI/TI, SSIM/PSNR, geometry
distances and V-TI are known in closed form, and the VQEG siti-tools published vectors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from process.metrics.gcs import dihedral_angles, gcs, triangle_areas

# ---------------------------------------------------------------------------------------------
# meshes with known areas and angles


def cube(side: float):
    """Unit-winding (outward) cube of edge ``side``: 8 vertices, 12 triangles."""
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * side
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, np.array(tris)


def grid_plane(n: int, side: float):
    """An n × n grid of squares over a side × side square, two triangles per square."""
    xs = np.linspace(0, side, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    idx = lambda i, j: i * (n + 1) + j
    tris = []
    for i in range(n):
        for j in range(n):
            tris += [(idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)), (idx(i, j), idx(i + 1, j + 1), idx(i, j + 1))]
    return v, np.array(tris)


def icosahedron(radius: float):
    p = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], float)
    v *= radius / np.linalg.norm(v[0])
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    return v, f


def icosphere(radius: float, levels: int):
    v, f = icosahedron(1.0)
    for _ in range(levels):
        v = list(v)
        cache = {}

        def mid(a, b):
            k = (min(a, b), max(a, b))
            if k not in cache:
                m = (np.asarray(v[a]) + np.asarray(v[b])) / 2
                v.append(m / np.linalg.norm(m))
                cache[k] = len(v) - 1
            return cache[k]
        nf = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        v, f = np.array(v), np.array(nf)
    return v * radius, f


def folded_strip(alpha: float, beta: float):
    """Three unit squares in a row, folded by alpha at the first crease and beta at the second."""
    prof = [np.zeros(2), np.array([1.0, 0])]
    heading = 0.0
    for turn in (alpha, beta):
        heading += turn
        prof.append(prof[-1] + [np.cos(heading), np.sin(heading)])
    v = np.array([[x, y, z] for x, z in prof for y in (0.0, 1.0)])
    tris = []
    for k in range(3):
        a, b, c, d = 2 * k, 2 * k + 1, 2 * k + 3, 2 * k + 2
        tris += [(a, b, c), (a, c, d)]
    return v, np.array(tris)


# ---------------------------------------------------------------------------------------------
# GCS (eq. 1)


def test_gcs_of_a_cube():
    v, f = cube(0.1)                                      # 10 cm edge: 600 cm², 12 faces of 50 cm²
    r = gcs(v, f)
    assert r.n_triangles == 12 and r.area_cm2 == pytest.approx(600.0)
    assert r.n_dihedral_edges == 12 and r.n_coplanar_edges == 6          # 12 cube edges, 6 face diagonals
    assert r.mean_dihedral_deg == pytest.approx(90.0)
    assert r.cv_area == pytest.approx(0.0, abs=1e-12) and r.cv_dihedral == pytest.approx(0.0, abs=1e-12)
    assert r.gcs == pytest.approx(12 / 600 * np.log10(601.0), rel=1e-12)
    assert gcs(v, f, log_base="e").gcs == pytest.approx(12 / 600 * np.log(601.0), rel=1e-12)


def test_gcs_of_a_plane():
    n, side_m = 8, 0.5                                   # 50 cm square, 128 triangles
    v, f = grid_plane(n, side_m)
    r = gcs(v, f)
    assert r.n_triangles == 2 * n * n and r.area_cm2 == pytest.approx(2500.0)
    assert r.n_dihedral_edges == 0 and r.cv_dihedral == 0.0
    assert r.n_coplanar_edges == 2 * n * (n - 1) + n * n           # inner grid lines + diagonals
    assert r.gcs == pytest.approx(2 * n * n / 2500.0 * np.log10(2501.0), rel=1e-12)


def test_gcs_of_an_icosahedron_and_a_sphere():
    r_m = 0.2
    v, f = icosahedron(r_m)
    edge_cm = 100 * r_m * 4 / np.sqrt(10 + 2 * np.sqrt(5))
    area = 5 * np.sqrt(3) * edge_cm ** 2
    res = gcs(v, f)
    assert res.area_cm2 == pytest.approx(area, rel=1e-12)
    assert res.n_dihedral_edges == 30
    # the normals of adjacent faces meet at arccos(√5/3) (interior dihedral angle 138.19°)
    assert res.mean_dihedral_deg == pytest.approx(np.degrees(np.arccos(np.sqrt(5) / 3)), rel=1e-12)
    assert res.gcs == pytest.approx(20 / area * np.log10(1 + area), rel=1e-12)
    # a refined icosphere approaches the sphere from inside: area below 4πr², within 1 %
    vs, fs = icosphere(r_m, 3)
    sphere = gcs(vs, fs)
    assert 0.99 * 4 * np.pi * 20 ** 2 < sphere.area_cm2 < 4 * np.pi * 20 ** 2
    assert sphere.n_dihedral_edges == 3 * len(fs) // 2 and sphere.n_triangles == 1280


def test_gcs_coefficients_of_variation():
    a, b = np.radians(30), np.radians(90)
    v, f = folded_strip(a, b)
    r = gcs(v, f)
    assert r.n_dihedral_edges == 2 and r.n_coplanar_edges == 3
    np.testing.assert_allclose(np.sort(dihedral_angles(v, f)[0]), [a, b], atol=1e-12)
    assert r.cv_area == pytest.approx(0.0, abs=1e-12)
    assert r.cv_dihedral == pytest.approx((b - a) / (a + b), rel=1e-12)            # two values: std = |a − b| / 2
    # two coplanar triangles of 0.5 and 1.5 m²: mean 1, std 0.5
    v2 = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [-2, 1, 0]], float)
    f2 = np.array([[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(triangle_areas(v2, f2), [0.5, 1.5])
    r2 = gcs(v2, f2)
    assert r2.cv_area == pytest.approx(0.5) and r2.irregularity == pytest.approx(1.25)
    assert r2.gcs == pytest.approx(2 / 2e4 * 1.25 * np.log10(1 + 2e4), rel=1e-12)


def test_gcs_degenerate_and_empty_meshes():
    v, f = cube(0.1)
    v = np.vstack([v, [[0.05, 0, 0]]])                    # on the edge 0–4: a collinear triangle
    f_bad = np.vstack([f, [[0, 0, 1], [0, 8, 4]]])
    r = gcs(v, f_bad)
    assert r.n_degenerate == 2 and r.n_triangles == 12
    assert r.gcs == pytest.approx(gcs(*cube(0.1)).gcs, rel=1e-12)
    empty = gcs(np.zeros((0, 3)), np.zeros((0, 3), int))
    assert empty.gcs == 0.0 and empty.n_triangles == 0
    assert gcs(v, [[0, 0, 1]]).gcs == 0.0
    with pytest.raises(ValueError, match="outside"):
        gcs(v, [[0, 1, 99]])


# ---------------------------------------------------------------------------------------------
# SI / TI (ITU-T P.910, VQEG siti-tools vectors)

from process.metrics.siti import depth_si_ti, luma, si_frame, si_ti


def checkerboard(width: int, height: int, square: int, low: int, high: int) -> np.ndarray:
    yy, xx = np.mgrid[0:height, 0:width]
    return np.where((yy // square + xx // square) % 2 == 0, low, high).astype(np.uint8)


def test_si_reproduces_the_siti_tools_vector():
    """siti-tools' test vector: 320×240 checkerboard of 32 px squares, 16 / 235 as full range,
    PQ domain: SI = 154.77804876773698; static, so TI = 0."""
    board = checkerboard(320, 240, 32, 16, 235)
    r = si_ti([board, board, board])
    assert r.si_max == pytest.approx(154.77804876773698, abs=1e-9)
    assert r.si == pytest.approx([154.77804876773698] * 3, abs=1e-9)
    assert r.ti_max == 0.0 and len(r.ti) == 2
    # the same board as a grey BGR image: luma weights sum to 1
    bgr = np.repeat(board[..., None], 3, axis=2)
    assert si_ti([bgr]).si_max == pytest.approx(154.77804876773698, abs=1e-9)


@pytest.mark.parametrize("frame", [np.zeros((240, 320), np.uint8), np.full((240, 320), 255, np.uint8),
                                   checkerboard(320, 240, 1, 0, 255)], ids=["black", "white", "checkerboard-1x1"])
def test_si_ti_of_the_siti_tools_zero_vectors(frame):
    r = si_ti([frame, frame])
    assert r.si_max == 0.0 and r.ti_max == 0.0


def test_si_of_a_step_and_ti_of_a_signed_difference():
    # vertical step of h: the Sobel magnitude is 4h on the two columns beside it, 0 elsewhere
    h, w, H = 10.0, 40, 30
    plane = np.zeros((H, w))
    plane[:, 20:] = h
    p = 2 / (w - 2)
    assert si_frame(plane) == pytest.approx(4 * h * np.sqrt(p * (1 - p)), rel=1e-12)
    # TI is the std of the signed difference: ±d on halves gives d (the abs would give 0)
    a = np.full((H, w), 100.0)
    b = a + np.where(np.arange(w) % 2 == 0, 5.0, -5.0)
    r = si_ti([a, b, a], domain="luma")
    assert r.ti == pytest.approx([5.0, 5.0]) and r.ti_max == 5.0 and r.ti_mean == 5.0
    assert luma(np.array([[[255, 0, 0]]], np.uint8))[0, 0] == pytest.approx(0.114 * 255)   # BGR order


def test_depth_si_ti_ignore_missing_pixels():
    H, w, h = 30, 40, 200.0
    d = np.full((H, w), 2000, np.uint16)
    d[:, 20:] += int(h)
    holes = d.copy()
    holes[5, 5] = holes[10, 30] = 0                       # two holes away from the step
    r = depth_si_ti([holes, holes])
    # the 3×3 supports around each hole (9 pixels each, inside the cropped image) are left out
    n = (H - 2) * (w - 2) - 18
    p = 2 * (H - 2) / n
    assert r.si_max == pytest.approx(4 * h * np.sqrt(p * (1 - p)), rel=1e-12) and r.unit == "mm"
    moved = d + 7
    moved[0, 0] = 0
    assert depth_si_ti([holes, moved]).ti == [0.0]      # a uniform 7 mm shift: no variation


def test_depth_si_ti_with_holes_counted_as_the_paper_and_ignored_as_ours():
    # 8 × 10 mm: a step of h between columns 4 and 5, one hole at (4, 1) in a flat A region.
    A, B, h = 1000.0, 1100.0, 100.0
    d = np.full((8, 10), A)
    d[:, 5:] = B
    d[4, 1] = 0
    # SI crops one pixel: 6 × 8 = 48 Sobel magnitudes. The step gives 4h in columns 4 and 5 (12
    # pixels). A lone hole in a flat field of A gives 2A at its 4 edge neighbours, √2·A at its
    # corners, 0 on itself; column 0 is cropped, which leaves 3 × 2A and 2 × √2·A.
    counted = [4 * h] * 12 + [2 * A] * 3 + [np.sqrt(2) * A] * 2 + [0.0] * 31
    # Ours leaves out the 6 cropped pixels whose 3 × 3 support holds the hole: 42 left.
    ignored = [4 * h] * 12 + [0.0] * 30
    nxt = d + 10.0
    nxt[4, 1] = 0
    nxt[2, 7] = 0                                          # a new hole where B was
    # TI: every pixel, 78 moved by 10, the old hole 0 − 0, the new hole 0 − B; ours: only the
    # 78 measured in both, all 10.
    ti_counted = [10.0] * 78 + [0.0, -B]
    paper = depth_si_ti([d.astype(np.uint16), nxt.astype(np.uint16)], holes="counted")
    ours = depth_si_ti([d.astype(np.uint16), nxt.astype(np.uint16)])
    assert paper.si[0] == pytest.approx(np.std(counted), rel=1e-12)
    assert ours.si[0] == pytest.approx(np.std(ignored), rel=1e-12)
    assert paper.ti == pytest.approx([np.std(ti_counted)], rel=1e-12) and ours.ti == [0.0]
    assert "holes counted" in paper.method and "3×3 support" in ours.method
    with pytest.raises(ValueError, match="holes 'zero'"):
        depth_si_ti([d], holes="zero")


# ---------------------------------------------------------------------------------------------
# SSIM / PSNR (pinned variant) and the renderers they look through

from geometry.mesh import Mesh
from process.metrics._io import mesh_from_arrays
from process.metrics.render import MeshRendering, PointCloudRenderer, TransferRenderer, scale_intrinsics
from process.metrics.ssim import multiview_ssim, multiview_summary, psnr_db, ssim, ssim_map
from process.ptcl import PointCloud

C1, C2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2


def test_ssim_of_identical_and_constant_images():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    assert ssim(img, img) == pytest.approx(1.0, abs=1e-12)
    assert psnr_db(img, img) == float("inf")
    a, b = np.full((32, 32), 100.0), np.full((32, 32), 140.0)
    # no variance: SSIM is the luminance term alone
    assert ssim(a, b) == pytest.approx((2 * 100 * 140 + C1) / (100 ** 2 + 140 ** 2 + C1), rel=1e-9)
    assert ssim_map(a, b).shape == (22, 22)                  # valid windows only
    assert psnr_db(a, b) == pytest.approx(10 * np.log10(255 ** 2 / 40 ** 2))


def test_ssim_of_a_one_pixel_shift():
    """Columns alternating 0 / 255 shifted by one pixel become their negative, y = 255 − x:
    per window μy = 255 − μx, σy = σx, σxy = −σx², with μx = 255·W, W the Gaussian weight on
    the 255-columns (the even or odd offsets of the 11-tap window, σ 1.5)."""
    x = np.tile(np.array([0.0, 255.0]), 20)[None, :].repeat(30, 0)
    y = np.roll(x, 1, axis=1)
    np.testing.assert_array_equal(y, 255 - x)
    g = np.exp(-np.arange(-5, 6) ** 2 / (2 * 1.5 ** 2))
    g /= g.sum()
    values = []
    # offsets −4, −2, …, 4 (g[1::2]) share the centre column's value, odd offsets the other one
    for w_on in (g[1::2].sum(), g[::2].sum()):          # centre on a 255-column, or next to one
        mx, my = 255 * w_on, 255 * (1 - w_on)
        var = 255 ** 2 * w_on * (1 - w_on)
        values.append((2 * mx * my + C1) * (-2 * var + C2) / ((mx ** 2 + my ** 2 + C1) * (2 * var + C2)))
    assert values[0] == pytest.approx(values[1], rel=1e-12)      # symmetric in μx ↔ μy
    assert ssim(x, y) == pytest.approx(values[0], rel=1e-9)
    assert psnr_db(x, y) == pytest.approx(0.0, abs=1e-12)         # every pixel off by 255
    # the mask picks windows by their centre pixel
    assert np.isnan(ssim(x, y, np.zeros(x.shape, bool)))


def test_scale_intrinsics_keeps_pixel_centres():
    K = np.array([[1000.0, 0, 959.5], [0, 1000, 539.5], [0, 0, 1]])
    K4 = scale_intrinsics(K, 0.25)
    np.testing.assert_allclose(K4, [[250, 0, 239.5], [0, 250, 134.5], [0, 0, 1]])


def _square(z_m: float, half_m: float, colors=None) -> Mesh:
    v = np.array([[-half_m, -half_m, z_m], [half_m, -half_m, z_m], [half_m, half_m, z_m], [-half_m, half_m, z_m]])
    return mesh_from_arrays(v, [[0, 1, 2], [0, 2, 3]], colors)


K_SMALL = np.array([[100.0, 0, 31.5], [0, 100, 23.5], [0, 0, 1]])


def test_mesh_render_of_a_plane():
    """A 1 × 1 m square at z = 2 m, f = 100 px: it spans ±25 px around the principal point."""
    colours = np.array([[10, 20, 30]] * 4, np.uint8)
    r = MeshRendering(_square(2.0, 0.5, colours)).render(K_SMALL, np.eye(4), 64, 48)
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    inside = (np.abs(u - 31.5) < 25) & (np.abs(v - 23.5) < 25)
    np.testing.assert_array_equal(r.hit, inside)
    np.testing.assert_allclose(r.depth_m[inside], 2.0, atol=1e-6)
    assert np.all(r.image[inside] == (10, 20, 30)) and np.all(r.image[~inside] == 0)
    # a camera 1 m further back sees it at 3 m
    T = np.eye(4)
    T[2, 3] = 1.0
    np.testing.assert_allclose(MeshRendering(_square(2.0, 0.5)).render(K_SMALL, T, 64, 48).depth_m[24, 32], 3.0, atol=1e-6)


def test_point_splats_are_z_buffered_discs():
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0]])
    cols = np.array([[0, 0, 255], [0, 255, 0]], np.uint8)
    K = np.array([[100.0, 0, 32], [0, 100, 24], [0, 0, 1]])
    # radius 0.04 m at 2 m is 2 px: the 13 pixel centres within 2 px of the centre
    far = PointCloudRenderer(PointCloud(pts[:1], cols[:1], np.zeros(1, np.int8)), radius_m=0.04).render(K, np.eye(4), 64, 48)
    assert far.hit.sum() == 13 and far.hit[24, 32] and far.hit[24, 34] and not far.hit[25, 34]
    assert far.depth_m[24, 32] == pytest.approx(2.0)
    both = PointCloudRenderer(PointCloud(pts, cols, np.zeros(2, np.int8)), radius_m=0.01).render(K, np.eye(4), 64, 48)
    assert tuple(both.image[24, 32]) == (0, 255, 0) and both.depth_m[24, 32] == pytest.approx(1.0)   # nearer wins


def _look_at_poses(n: int, radius_m: float, height_m: float = 0.3) -> np.ndarray:
    from calibrate.camera import look_at
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        out.append(look_at(np.array([radius_m * np.sin(a), height_m, -radius_m * np.cos(a)]), np.zeros(3),
                           np.array([0.0, -1.0, 0.0])))
    return np.array(out)


def test_multiview_ssim_of_a_mesh_against_itself_and_a_transfer():
    """The same mesh from every pose type gives SSIM 1; an icosphere re-coloured from itself
    (TransferRenderer: closest point on the source) too."""
    v, f = icosphere(0.3, 2)
    rng = np.random.default_rng(3)
    mesh = mesh_from_arrays(v, f, rng.integers(0, 256, (len(v), 3)))
    poses = {"original": _look_at_poses(4, 1.5), "shifted": _look_at_poses(3, 1.6), "random": _look_at_poses(2, 1.2)}
    a = MeshRendering(mesh)
    scores = multiview_ssim(a, MeshRendering(mesh), poses, K_SMALL, (64, 48))
    summary = multiview_summary(scores)
    assert summary["ssim_mv"] == pytest.approx(1.0, abs=1e-12)
    assert [s["views"] for s in summary["pose_types"].values()] == [4, 3, 2]
    assert all(s["psnr_db"] == float("inf") for s in summary["pose_types"].values())
    same = multiview_ssim(a, TransferRenderer(mesh, a), poses, K_SMALL, (64, 48))
    assert all(s.ssim_mean == pytest.approx(1.0, abs=1e-6) for s in same.values())


SHARED = __import__("pathlib").Path(__file__).resolve().parents[3] / "shared" / "data" / "real"


@pytest.mark.skipif(not (SHARED / "textured_mesh").exists(), reason="../shared is absent")
def test_textured_crate_gcs_and_colour_transfer(capsys):
    """The shared crate.obj is a 2 m cube (12 triangles): its GCS is the cube's; rendered with
    its texture and re-coloured from itself by closest point, the two renders agree (SSIM 1)."""
    from process.metrics._io import load_mesh
    path = SHARED / "textured_mesh" / "crate.obj"
    assert process_main(["metrics", "gcs", str(path), "--json"]) == 0
    area_cm2 = 6 * 200.0 ** 2
    assert _json_out(capsys)["gcs"] == pytest.approx(12 / area_cm2 * np.log10(1 + area_cm2), rel=1e-12)
    crate = load_mesh(path)
    textured = MeshRendering(crate)
    from calibrate.camera import look_at
    T = look_at([3.0, 2.5, -4.0], [0, 0, 0], [0, 1, 0])
    K = np.array([[200.0, 0, 63.5], [0, 200, 47.5], [0, 0, 1]])
    a = textured.render(K, T, 128, 96)
    b = TransferRenderer(crate, textured).render(K, T, 128, 96)
    assert a.hit.mean() > 0.3 and len(np.unique(a.image[a.hit].reshape(-1, 3), axis=0)) > 50   # textured, not grey
    np.testing.assert_array_equal(a.hit, b.hit)
    assert ssim(a.image, b.image, a.hit) > 0.999


# ---------------------------------------------------------------------------------------------
# geometry fidelity (eq. 5 and the SLAM measures)

from process.metrics.geometry import compare, compare_points, sample_surface


def _grid(n: int, spacing: float, z: float) -> np.ndarray:
    g = np.arange(n) * spacing
    X, Y = np.meshgrid(g, g)
    return np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)


def test_geometry_of_two_parallel_planes():
    d = 0.004                                            # below the 1 cm spacing: nearest is straight across
    r = compare_points(_grid(30, 0.01, 0.0), _grid(30, 0.01, d))
    assert r.accuracy_m == pytest.approx(d) and r.completeness_m == pytest.approx(d)
    assert r.chamfer_m2 == pytest.approx(2 * d * d) and r.chamfer_m == pytest.approx(d)
    assert r.rmse_m == pytest.approx(d) and r.hausdorff_m == pytest.approx(d) and r.completion_ratio == 1.0
    far = compare_points(_grid(10, 0.01, 0.0), _grid(10, 0.01, 0.06))
    assert far.completion_ratio == 0.0 and far.hausdorff_m == pytest.approx(0.06)
    assert r.in_mm()["chamfer_mm2"] == pytest.approx(2 * 4.0 ** 2)


def test_geometry_of_a_partial_reconstruction():
    """A holds the left half of B's grid: accuracy 0; B's right half is i·s from A's edge."""
    s, n = 0.01, 20
    B = _grid(n, s, 0.0)
    A = B[B[:, 0] < (n / 2) * s - 1e-9]
    r = compare_points(A, B, threshold_m=0.035)
    gaps = np.arange(1, n // 2 + 1) * s                 # columns 10 … 19 are 1 … 10 spacings away
    assert r.accuracy_m == 0.0 and r.rmse_m == 0.0
    assert r.completeness_m == pytest.approx(gaps.sum() / n)
    assert r.completion_ratio == pytest.approx((n // 2 + 3) / n)       # gaps of 1, 2, 3 cm < 3.5 cm
    assert r.hausdorff_m == pytest.approx(gaps[-1])


def test_mesh_sampling_is_area_uniform():
    v, f = icosphere(0.5, 3)
    p = sample_surface(v, f, 50_000, seed=0)
    radius = np.linalg.norm(p, axis=1)
    assert radius.max() <= 0.5 + 1e-12 and radius.min() > 0.5 * 0.98         # on the inscribed facets
    # equal-area octants of a sphere receive equal shares
    octant = (p[:, 0] > 0) * 4 + (p[:, 1] > 0) * 2 + (p[:, 2] > 0)
    assert np.bincount(octant) / len(p) == pytest.approx(np.full(8, 1 / 8), abs=0.01)
    sphere = mesh_from_arrays(v, f)
    assert compare(sphere, sphere, samples=20_000).completion_ratio == 1.0


# ---------------------------------------------------------------------------------------------
# V-TI (eq. 4)

from process.metrics.vti import pair_motion, vti


def _box_surface(spacing: float, size: float, rng=None) -> np.ndarray:
    """Points on three faces of a box (a corner: ICP is constrained in every direction),
    jittered by 0.1 mm when given a generator."""
    g = np.arange(0, size, spacing)
    A, B = np.meshgrid(g, g)
    a, b, z = A.ravel(), B.ravel(), np.zeros(A.size)
    pts = np.concatenate([np.stack([a, b, z], 1), np.stack([a, z, b], 1), np.stack([z, a, b], 1)])
    return pts if rng is None else pts + rng.normal(0, 1e-4, pts.shape)


@pytest.mark.parametrize("t, robust_k_m", [((0.012, -0.008, 0.014), None), ((0.004, -0.003, 0.005), 0.01)],
                         ids=["2cm-least-squares", "7mm-tukey"])
def test_icp_recovers_a_known_motion(t, robust_k_m):
    """The whole scene moved by t: ICP finds the translation, every displacement is the same
    vector, so nothing deforms and V-TI is 0 (to the 0.1 mm jitter). Tukey's kernel (default)
    sees motions within its k; plain least squares farther ones."""
    rng = np.random.default_rng(0)
    p = _box_surface(0.01, 0.5, rng)
    t = np.asarray(t)
    m = pair_motion(p, p + t, voxel_m=None, robust_k_m=robust_k_m)
    np.testing.assert_allclose(np.asarray(m.transform)[:3, 3], t, atol=2e-4)
    np.testing.assert_allclose(np.asarray(m.transform)[:3, :3], np.eye(3), atol=1e-3)
    assert m.fitness == 1.0 and m.mean_displacement_norm_mm == pytest.approx(np.linalg.norm(t) * 1e3, abs=0.1)
    assert m.std_mm < 0.1


def test_vti_of_part_of_a_scene_moving():
    """A still box corner (3 faces of 40 × 40 points) and, 1 m away, a 20 × 20 patch moving
    1 cm along its normal: displacements are 0 or δ, a share p = 400 / 5200 of them δ, so
    their std is δ·√(p(1 − p)) (ICP's compromise shift, ~2 mm, is under half the 1 cm spacing,
    so every point keeps its true match). V-TI is the max over pairs (a still pair gives 0)."""
    box = _box_surface(0.01, 0.4)
    g = np.arange(0, 0.2, 0.01)
    A, B = np.meshgrid(g, g)
    patch = np.stack([A.ravel() + 1.0, B.ravel(), np.full(A.size, 0.1)], 1)
    f0 = np.concatenate([box, patch])
    f1 = np.concatenate([box, patch + [0, 0, 0.01]])
    r = vti([f0, f0, f1], voxel_m=None)
    p = len(patch) / len(f0)
    assert r.pairs[0].std_mm == pytest.approx(0.0, abs=1e-6)
    assert r.pairs[1].n_correspondences == len(f0)
    assert r.pairs[1].std_mm == pytest.approx(10.0 * np.sqrt(p * (1 - p)), rel=1e-6)
    assert r.vti_mm == r.pairs[1].std_mm and r.vti_mean_mm == pytest.approx(r.vti_mm / 2)
    with pytest.raises(ValueError, match="two consecutive"):
        vti([f0])


# ---------------------------------------------------------------------------------------------
# decimation and GCS_SSIM≥τ (eq. 3)

from geometry.decimate import DecimationTimeout, decimate
from geometry.obj import obj_bytes
from process.metrics.decimate import gcs_ssim_threshold


def test_decimation_keeps_the_asked_share_and_is_bounded():
    v, f = icosphere(0.3, 4)                             # 5120 triangles
    mesh = mesh_from_arrays(v, f)
    half = decimate(mesh, 50)
    assert 0.95 * 2560 <= len(half.triangles) <= 2560
    assert decimate(mesh, 0) is mesh
    with pytest.raises(DecimationTimeout, match="took over"):
        decimate(mesh, 50, timeout_s=0.01)               # a spawned interpreter alone takes longer
    # "v x y z" with 6 decimals and "f a b c" lines: 3 + 3·(2 + 6 digits) … for these values
    assert obj_bytes(np.zeros((2, 3)), np.zeros((1, 3), int)) == 2 * len("v 0.000000 0.000000 0.000000\n") + len("f 1 1 1\n")


def test_gcs_ssim_threshold_bounds():
    """τ = 1 lets no decimated mesh pass: the answer is the original's GCS (the icosphere's own);
    a τ every render passes picks the most decimated rung; bisection over 7 rungs evaluates 3."""
    v, f = icosphere(0.3, 3)
    rng = np.random.default_rng(5)
    mesh = mesh_from_arrays(v, f, rng.integers(0, 256, (len(v), 3)))
    poses = {"original": _look_at_poses(3, 1.2), "random": _look_at_poses(2, 1.0, 0.6)}
    strict = gcs_ssim_threshold(mesh, poses, K_SMALL, (64, 48), tau=1.0, levels_pct=(50, 90), timeout_s=None)
    assert strict.reduction_pct == 0.0 and strict.gcs_ssim == pytest.approx(gcs(v, f).gcs)
    assert strict.levels[0].ssim_mv == pytest.approx(1.0, abs=1e-12)
    lax = gcs_ssim_threshold(mesh, poses, K_SMALL, (64, 48), tau=1e-3, search="bisect", timeout_s=None)
    assert lax.reduction_pct == 99.0 and lax.evaluated == 3
    assert lax.levels[-1].n_triangles <= round(0.01 * len(f))


# ---------------------------------------------------------------------------------------------
# calibration perturbation (Fig. 5)

from process.metrics.perturb import perturb_camera, perturbation_analysis, perturbation_plot
from process.scene import View


def _project(K, T, X):
    Xc = T[:3, :3] @ X + T[:3, 3]
    return (K @ (Xc / Xc[2]))[:2]


def test_perturbations_reproject_the_asked_error():
    K = np.array([[900.0, 0, 959.5], [0, 900, 539.5], [0, 0, 1]])
    from calibrate.camera import look_at
    T = look_at([1.0, -2.0, 1.5], [0.2, 0.5, 1.0])
    rng = np.random.default_rng(2)
    X_axis = -T[:3, :3].T @ T[:3, 3] + T[2, :3] * 3.0        # 3 m along the optical axis
    X_any = X_axis + rng.normal(0, 0.3, 3)
    for e in (1.0, 37.0, 1000.0):
        K2, T2 = perturb_camera(K, T, e, "extrinsics", np.array([0.6, 0.8, 0.0]))
        np.testing.assert_allclose(np.linalg.norm(_project(K2, T2, X_axis) - _project(K, T, X_axis)), e, rtol=1e-9)
        np.testing.assert_allclose(T2[:3, :3] @ T2[:3, :3].T, np.eye(3), atol=1e-12)
        # turned about its own centre: the camera has not moved
        np.testing.assert_allclose(-T2[:3, :3].T @ T2[:3, 3], -T[:3, :3].T @ T[:3, 3], atol=1e-12)
        K3, T3 = perturb_camera(K, T, e, "intrinsics", np.array([0.6, -0.8]))
        np.testing.assert_allclose(np.linalg.norm(_project(K3, T3, X_any) - _project(K, T, X_any)), e, rtol=1e-9)


def test_perturbation_analysis_of_one_measured_pixel():
    """One pixel measured at z on the optical axis: turning the camera by θ = arctan(e/f) moves
    its point by the chord 2z·sin(θ/2); moving the principal point by e moves it by e·z/f."""
    f, z_mm = 500.0, 2500
    K = np.array([[f, 0, 32.0], [0, f, 24.0], [0, 0, 1]])
    depth = np.zeros((48, 64), np.uint16)
    depth[24, 32] = z_mm
    from calibrate.camera import look_at
    view = View("cam0", 1, np.zeros((48, 64, 3), np.uint8), depth, K, look_at([0, 0, 1.0], [0, 3.0, 1.0]))
    rows = perturbation_analysis([view], errors_px=(10, 300), ranges_m={"all": (0.0, 6.0)})
    z = z_mm / 1000
    by = {(r.kind, r.error_px): r for r in rows}
    for e in (10, 300):
        assert by["extrinsics", e].rmse_m == pytest.approx(2 * z * np.sin(np.arctan(e / f) / 2), rel=1e-5)
        assert by["intrinsics", e].rmse_m == pytest.approx(e * z / f, rel=1e-5)
        assert by["intrinsics", e].hausdorff_m == pytest.approx(e * z / f, rel=1e-5)
    far = perturbation_analysis([view], errors_px=(10,), ranges_m={"far": (3.0, 6.0)})
    assert all(np.isnan(r.rmse_m) for r in far)                  # nothing measured beyond 3 m
    img = perturbation_plot(rows)
    assert img.ndim == 3 and img.shape[2] == 3


# ---------------------------------------------------------------------------------------------
# the simulator's ground truth, and the command line

import cv2

from process.cli import main as process_main
from geometry.obj import write_obj_geometry
from geometry.ply import point_fields, write_ply
from sim.truth import truth_calibration


def test_mesh_render_matches_the_simulators_true_depth(sim_capture):
    """The true mesh of frame 1 ray-cast through camera 0's true pose and undistorted
    intrinsics against the simulator's own true z-depth, undistorted to the same camera (bilinear,
    away from depth edges, where interpolation is exact to the 0.2 mm quantisation)."""
    from scipy import ndimage
    from process.metrics._io import load_mesh
    cam = json.loads((sim_capture / "ground_truth" / "cameras.json").read_text())["cameras"][0]
    K, dist, K_opt = np.array(cam["color"]["K"]), np.array(cam["color"]["dist"]), np.array(cam["K_optimal"])
    w, h = cam["color"]["width_px"], cam["color"]["height_px"]
    unit = json.loads((sim_capture / "ground_truth" / "sim.json").read_text())["depth_unit_m"]
    gt = cv2.imread(str(sim_capture / "ground_truth" / "depth" / cam["name"] / "1_color.png"), cv2.IMREAD_UNCHANGED) * unit
    mx, my = cv2.initUndistortRectifyMap(K, dist, None, K_opt, (w, h), cv2.CV_32FC1)
    truth = cv2.remap(gt, mx, my, cv2.INTER_LINEAR)
    edges = cv2.remap(ndimage.maximum_filter(gt, 5) - ndimage.minimum_filter(gt, 5), mx, my, cv2.INTER_NEAREST)
    r = MeshRendering(load_mesh(sim_capture / "ground_truth" / "mesh" / "1.ply")).render(K_opt, np.array(cam["world_to_color"]), w, h)
    ok = r.hit & (truth > 0) & (edges < 0.05)
    assert ok.mean() > 0.5
    err = np.abs(r.depth_m[ok] - truth[ok])
    assert np.median(err) < 1e-4 and np.percentile(err, 99) < 5e-4


def _json_out(capsys) -> dict:
    return json.loads(capsys.readouterr().out)


def test_cli_gcs_compare_and_errors(tmp_path, capsys):
    obj = write_obj_geometry(tmp_path / "cube.obj", *cube(0.1))
    assert process_main(["metrics", "gcs", str(obj), "--json"]) == 0
    doc = _json_out(capsys)
    assert doc["gcs"] == pytest.approx(12 / 600 * np.log10(601), rel=1e-9) and doc["log_base"] == "10"
    assert "triangle_density_per_cm2" in doc["units"]
    d = 0.004
    for name, z in (("a.ply", 0.0), ("b.ply", d)):
        write_ply(tmp_path / name, point_fields(_grid(30, 0.01, z)))
    assert process_main(["metrics", "compare", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "--json"]) == 0
    doc = _json_out(capsys)
    assert doc["chamfer_m2"] == pytest.approx(2 * d * d, rel=1e-5) and doc["rmse_m"] == pytest.approx(d, rel=1e-5)
    assert doc["hausdorff_m"] == pytest.approx(d, rel=1e-5) and doc["completion_ratio"] == 1.0
    assert process_main(["metrics", "gcs", str(tmp_path / "missing.obj")]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing.obj" in err and "\n" not in err


def test_cli_siti_of_a_checkerboard_session(make_session, tmp_path, capsys):
    """Every camera films siti-tools' checkerboard and a depth step that stands still."""
    made = make_session(tmp_path, station=False, n_cameras=2, frame_numbers=(1, 2), size_px=(320, 240))
    board = np.repeat(checkerboard(320, 240, 32, 16, 235)[..., None], 3, axis=2)
    depth = np.full((240, 320), 2000, np.uint16)
    depth[:, 160:] = 2200
    for cam in made.camera_names:
        for n in made.frame_numbers:
            cv2.imwrite(str(made.path / "rgbd" / cam / "rgb" / f"{n}.png"), board)
            cv2.imwrite(str(made.path / "rgbd" / cam / "trans_depth" / f"{n}_depth.png"), depth)
    assert process_main(["metrics", "siti", str(made.path), "--json", "--plot", str(tmp_path / "siti.png")]) == 0
    doc = _json_out(capsys)
    p = 2 / (320 - 2)
    assert doc["si"] == pytest.approx(154.77804876773698, abs=1e-9) and doc["ti"] == 0.0
    assert doc["depth_si"] == pytest.approx(4 * 200 * np.sqrt(p * (1 - p)), rel=1e-12) and doc["depth_ti"] == 0.0
    # no holes: the paper's way gives the same
    assert doc["depth_si_holes_counted"] == pytest.approx(4 * 200 * np.sqrt(p * (1 - p)), rel=1e-12)
    assert doc["units"]["depth_si"] == "mm" and (tmp_path / "siti.png").stat().st_size > 0


def test_cli_vti_of_point_clouds(tmp_path, capsys):
    box = _box_surface(0.01, 0.4)
    g = np.arange(0, 0.2, 0.01)
    A, B = np.meshgrid(g, g)
    patch = np.stack([A.ravel() + 1.0, B.ravel(), np.full(A.size, 0.1)], 1)
    paths = []
    for k, dz in enumerate((0.0, 0.0, 0.01)):
        paths.append(str(write_ply(tmp_path / f"{k}.ply", point_fields(np.concatenate([box, patch + [0, 0, dz]])))))
    assert process_main(["metrics", "vti", *paths, "--voxel", "0", "--json"]) == 0
    doc = _json_out(capsys)
    p = len(patch) / (len(box) + len(patch))
    assert doc["vti_mm"] == pytest.approx(10 * np.sqrt(p * (1 - p)), rel=1e-5) and doc["pairs"][0]["std_mm"] == 0.0


@pytest.fixture(scope="module")
def sim_truth(sim_capture, tmp_path_factory):
    cal = tmp_path_factory.mktemp("metrics") / "calibration.json"
    cal.write_text(json.dumps(truth_calibration(sim_capture)))
    return sim_capture, cal


def test_cli_ssim_of_the_true_mesh_against_itself(sim_truth, capsys):
    session, cal = sim_truth
    mesh = str(session / "ground_truth" / "mesh" / "1.ply")
    assert process_main(["metrics", "ssim", mesh, mesh, str(session), "--calibration", str(cal), "--scale", "0.1",
                         "--n-random", "3", "--json"]) == 0
    doc = _json_out(capsys)
    assert doc["ssim"] == pytest.approx(1.0, abs=1e-12) and doc["render_size_px"] == [192, 108]
    assert {k: v["views"] for k, v in doc["pose_types"].items()} == {"original": 4, "shifted": 16, "interpolated": 4,
                                                                     "random": 3}
    assert all(v is None for v in doc["psnr_db"].values())             # identical: +inf, not JSON
    assert doc["ssim_variant"]["window"] == "11×11 Gaussian, sigma 1.5 px"


@pytest.mark.slow
def test_cli_perturb_without_error_reconstructs_the_same(sim_truth, capsys, tmp_path):
    session, cal = sim_truth
    assert process_main(["metrics", "perturb", str(session), "--calibration", str(cal), "--errors", "0,20",
                         "--kinds", "intrinsics", "--plot", str(tmp_path / "fig5.png"), "--json"]) == 0
    doc = _json_out(capsys)
    zero = [r for r in doc["rows"] if r["error_px"] == 0]
    assert len(zero) == 2 and all(r["chamfer_m"] == 0.0 and r["rmse_m"] == 0.0 for r in zero)
    assert all(r["chamfer_m"] > 0 for r in doc["rows"] if r["error_px"] == 20)
    assert (tmp_path / "fig5.png").exists()


@pytest.mark.slow
def test_cli_describe_a_session(sim_truth, capsys, tmp_path):
    """Table 4 of the simulated session with a TSDF mesh of frame 1 (5 cm voxels) in place."""
    from process.metrics.gcs import gcs as gcs_of
    from process.scene import open_scene
    from process.tsdf import MeshConfig, tsdf_mesh
    session, cal = sim_truth
    scene = open_scene(session, calibration=cal)
    V, T, C, _ = tsdf_mesh(scene.views(1)[0], MeshConfig(voxel_m=0.05))
    mesh_dir = tmp_path / "geometry" / scene.scene / scene.name / "mesh"
    mesh_dir.mkdir(parents=True)
    write_obj_geometry(mesh_dir / "1.obj", V, T)
    from process.metrics.dataset import session_row
    row = session_row(scene, geometry_root=tmp_path, search="bisect")
    assert row["frames"] == 2 and row["meshed_frames"] == 1
    assert row["gcs"] == pytest.approx(gcs_of(V, T).gcs, rel=1e-4)          # the OBJ keeps 6 decimals
    assert row["gcs_ssim"] <= row["gcs"] and row["gcs_ssim_frames"][0]["evaluated_levels"] == 3
    assert process_main(["metrics", "describe", str(session), "--calibration", str(cal), "--no-gcs-ssim",
                         "--out", str(tmp_path / "out"), "--json"]) == 0
    doc = _json_out(capsys)
    assert doc["rows"][0]["vti_mm"] > 0 and (tmp_path / "out" / "si_ti.png").exists()
    assert "table4.md" in {p.name for p in (tmp_path / "out").iterdir()}


def test_distances_to_a_mesh_are_exact_not_sampled():
    from process.metrics._io import mesh_from_arrays
    square = mesh_from_arrays([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    g = np.linspace(0.05, 0.95, 40)
    pts = np.array([[x, y, 0.01] for x in g for y in g])
    r = compare(pts, square, samples=500)       # so few samples would read ~2 cm sample to sample
    assert r.accuracy_m == pytest.approx(0.01, abs=1e-6) and r.hausdorff_m < 0.08


def test_draco_is_smaller_than_the_obj_and_keeps_the_shape():
    import DracoPy
    from geometry.draco import draco_bytes
    from geometry.obj import obj_bytes
    u, v = np.meshgrid(np.linspace(0, np.pi, 40), np.linspace(0, 2 * np.pi, 80))
    V = np.c_[(np.sin(u) * np.cos(v)).ravel(), (np.sin(u) * np.sin(v)).ravel(), np.cos(u).ravel()]
    idx = np.arange(40 * 80).reshape(80, 40)
    F = np.concatenate([np.c_[idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()],
                        np.c_[idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()]])
    assert 0 < draco_bytes(V, F) < obj_bytes(V, F) / 3
    back = np.asarray(DracoPy.decode(DracoPy.encode(V, F.astype(np.uint32), quantization_bits=14)).points)
    # 14 bits over the 2 m box: steps of 2/2^14 m, so every decoded point within one step of the sphere
    assert np.abs(np.linalg.norm(back, axis=1) - 1).max() < 2 / 2 ** 14 * 1.8
