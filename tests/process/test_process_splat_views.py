"""Splat initialisation (reference 3DGS PLY layout), view-dependence → SH degree, COLMAP and
nerfstudio exports, and the camera pose variants, checked against the published conventions,
analytic values and the simulator's ground truth."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.camera import look_at
from geometry.ply import read_ply
from process.ptcl import PointCloud, PtclConfig, fuse
from process.scene import ProcessError, View, open_scene
from process.splat import SplatConfig, make_splat, view_dependence, write_colmap, write_splat_ply, write_transforms_json
from process.views import make_views, pose_variants, write_views

C0 = 0.28209479177387814             # facts.md: the reference's SH constant
LOGIT_01 = math.log(0.1 / 0.9)


# --------------------------------------------------------------------------------------------
# a synthetic scene rendered analytically: a floor seen from a ring of cameras; either a 2 × 2 m
# floor of four flat 1 m tiles that every camera sees whole, or one colour filling every image
# --------------------------------------------------------------------------------------------

SIZE = (320, 240)
F_PX = 270.0
TILE_M = 1.0
HALF_M = 1.0
EDGE_PX = 10                 # what the measurement's window and slope leave out at image borders


def _palette(seed=1):
    return np.random.default_rng(seed).uniform(50, 200, (64, 3))


def _eye(k, n):
    az = 2 * np.pi * k / n
    return np.array([2.5 * np.cos(az), 2.5 * np.sin(az), 2.0])


def _specular(points, eye, strength_dn):
    """A view-dependent term: strength × the x component of the direction to the camera."""
    d = eye - points
    return strength_dn * d[..., 0] / np.linalg.norm(d, axis=-1)


def _floor_views(n_cam, *, noise_dn=1.0, specular_dn=0.0, seed=0, tiled=True):
    rng = np.random.default_rng(seed)
    w, h = SIZE
    K = np.array([[F_PX, 0, (w - 1) / 2 + 0.3], [0, F_PX, (h - 1) / 2 - 0.2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    palette = _palette()
    views = []
    for k in range(n_cam):
        eye = _eye(k, n_cam)
        T = look_at(eye, (0, 0, 0), up=(0, 0, 1))
        rays = rays_cam @ T[:3, :3]                     # world directions, camera-z component 1
        s = -eye[2] / rays[..., 2]                      # camera-z depth to the plane z = 0
        X = eye + s[..., None] * rays
        hit = s > 0
        if tiled:
            hit &= (np.abs(X[..., 0]) < HALF_M) & (np.abs(X[..., 1]) < HALF_M)
        tile = np.floor(X[..., :2] / TILE_M).astype(int) if tiled else np.zeros(X.shape[:2] + (2,), int)
        colour = palette[(tile[..., 0] * 7 + tile[..., 1] * 3) % len(palette)]
        colour = colour + _specular(X, eye, specular_dn)[..., None] + rng.normal(0, noise_dn, colour.shape)
        colour = np.where(hit[..., None], colour, 0)
        depth = np.where(hit, np.round(s * 1000), 0).astype(np.uint16)
        views.append(View(f"cam{k}", 1, np.clip(np.round(colour), 0, 255).astype(np.uint8), depth, K, T))
    return views


def _project_cv(view, X):
    cam = X @ view.world_to_camera[:3, :3].T + view.world_to_camera[:3, 3]
    return np.stack([view.K[0, 0] * cam[:, 0] / cam[:, 2] + view.K[0, 2],
                     view.K[1, 1] * cam[:, 1] / cam[:, 2] + view.K[1, 2]], 1), cam[:, 2]


# --------------------------------------------------------------------------------------------
# the splat PLY
# --------------------------------------------------------------------------------------------

def _expected_names(degree):
    n_rest = 3 * ((degree + 1) ** 2 - 1)
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(n_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def _header(path):
    head = Path(path).read_bytes().split(b"end_header\n")[0].decode("ascii").splitlines()
    return head, [line.split()[1:] for line in head if line.startswith("property")]


@pytest.mark.parametrize("degree, n_props, n_rest", [(0, 17, 0), (1, 26, 9), (3, 62, 45)])
def test_splat_ply_layout(tmp_path, degree, n_props, n_rest):
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(10), indexing="ij"), -1).reshape(-1, 2) * 0.05
    pts = np.column_stack([grid, np.full(len(grid), 1.5)]).astype(np.float32)
    bgr = np.zeros((len(pts), 3), np.uint8)
    bgr[:] = (0, 128, 255)                                  # RGB (255, 128, 0)
    path = write_splat_ply(tmp_path / "s.ply", PointCloud(pts, bgr, np.zeros(len(pts), np.int8)), degree)
    head, props = _header(path)
    assert head[:3] == ["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}"]
    assert [p[1] for p in props] == _expected_names(degree)
    assert len(props) == n_props and sum(p[1].startswith("f_rest_") for p in props) == n_rest
    assert all(p[0] == "float" for p in props)
    assert path.stat().st_size == len("\n".join(head)) + len("end_header\n") + 1 + 4 * n_props * len(pts)
    f = read_ply(path)
    np.testing.assert_array_equal(f["x"], pts[:, 0])
    np.testing.assert_allclose(f["f_dc_0"], (1.0 - 0.5) / C0, rtol=1e-6)
    np.testing.assert_allclose(f["f_dc_1"], (128 / 255 - 0.5) / C0, rtol=1e-6)
    np.testing.assert_allclose(f["f_dc_2"], (0.0 - 0.5) / C0, rtol=1e-6)
    np.testing.assert_allclose(f["opacity"], LOGIT_01, rtol=1e-6)
    for k in ("nx", "ny", "nz", "rot_1", "rot_2", "rot_3", *(f"f_rest_{i}" for i in range(n_rest))):
        assert np.all(f[k] == 0), k
    assert np.all(f["rot_0"] == 1)
    # 3 nearest neighbours on a grid of spacing a: a, a, a inside and along the edges; a, a,
    # a·√2 at the four corners.
    a = 0.05
    corner = np.isin(grid[:, 0], (0, 0.45)) & np.isin(grid[:, 1], (0, 0.45))
    for k in ("scale_0", "scale_1", "scale_2"):
        np.testing.assert_allclose(f[k][~corner], math.log(a), atol=1e-5)
        np.testing.assert_allclose(f[k][corner], math.log(math.sqrt((a * a + a * a + 2 * a * a) / 3)), atol=1e-5)


# --------------------------------------------------------------------------------------------
# view-dependence → SH degree
# --------------------------------------------------------------------------------------------

def test_lambertian_scene_is_degree_zero():
    views = _floor_views(4, noise_dn=1.0)
    r = view_dependence(views, fuse(views))
    assert r["measured_points"] > 500
    assert r["view_dependence_dn"] < 0.5
    assert r["sh_degree"] == 0


def test_noise_is_not_taken_for_view_dependence():
    # 8 levels of white noise per pixel: a 5 × 5 window mean keeps 8/5 = 1.6, which alone spreads
    # four cameras' samples past the 2-level threshold at the 90th percentile.
    views = _floor_views(4, noise_dn=8.0, seed=3)
    r = view_dependence(views, fuse(views))
    assert r["noise_dn"] == pytest.approx(math.sqrt(64 + 1 / 12) / 5, rel=0.1)
    assert r["spread_dn"] > 2.0
    assert r["view_dependence_dn"] < 0.5
    assert r["sh_degree"] == 0


def _true_view_dependence(views, strength_dn, percentile=90.0):
    """From the scene's definition (the one-colour floor): the percentile over the floor of the
    std of the specular term over the cameras whose image holds the point."""
    xs = np.arange(-12, 12, 0.05) + 0.025
    X = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    X = np.column_stack([X, np.zeros(len(X))])
    vals, seen = [], []
    for view in views:
        px, z = _project_cv(view, X)
        w, h = view.size
        seen.append((z > 0) & (px[:, 0] >= EDGE_PX) & (px[:, 0] < w - EDGE_PX)
                    & (px[:, 1] >= EDGE_PX) & (px[:, 1] < h - EDGE_PX))
        eye = -view.world_to_camera[:3, :3].T @ view.world_to_camera[:3, 3]
        vals.append(_specular(X, eye, strength_dn))
    vals, seen = np.array(vals), np.array(seen)
    stds = [np.std(vals[seen[:, i], i], ddof=1) for i in np.nonzero(seen.sum(0) >= 2)[0]]
    return float(np.percentile(stds, percentile))


def test_view_dependent_scene_gets_a_higher_degree():
    views4 = _floor_views(4, specular_dn=40.0, seed=5, tiled=False)
    cloud4 = fuse(views4)
    r = view_dependence(views4, cloud4)
    assert r["view_dependence_dn"] == pytest.approx(_true_view_dependence(views4, 40.0), rel=0.15)
    assert r["view_dependence_dn"] > 12
    assert r["sh_degree"] == 1                          # (1 + 1)² = 4 coefficients for 4 cameras
    assert view_dependence(views4, cloud4, SplatConfig(sh_cap_by_cameras=False))["sh_degree"] == 3
    views16 = _floor_views(16, specular_dn=40.0, seed=6, tiled=False)
    assert view_dependence(views16, fuse(views16))["sh_degree"] == 3
    weak = _floor_views(4, specular_dn=8.0, seed=7, tiled=False)
    r = view_dependence(weak, fuse(weak), SplatConfig(sh_cap_by_cameras=False))
    truth = _true_view_dependence(weak, 8.0)
    assert 2.0 < truth < 6.0 and r["view_dependence_dn"] == pytest.approx(truth, rel=0.15)
    assert r["sh_degree"] == 1


# --------------------------------------------------------------------------------------------
# COLMAP and nerfstudio
# --------------------------------------------------------------------------------------------

def _qvec2rotmat(q):
    """COLMAP's own formula (Hamilton, w first)."""
    w, x, y, z = q
    return np.array([[1 - 2 * y * y - 2 * z * z, 2 * x * y - 2 * w * z, 2 * z * x + 2 * w * y],
                     [2 * x * y + 2 * w * z, 1 - 2 * x * x - 2 * z * z, 2 * y * z - 2 * w * x],
                     [2 * z * x - 2 * w * y, 2 * y * z + 2 * w * x, 1 - 2 * x * x - 2 * y * y]])


def _parse_colmap(sparse: Path):
    data = lambda name: [l for l in (sparse / name).read_text().splitlines() if not l.startswith("#")]
    cameras = {}
    for line in data("cameras.txt"):
        e = line.split()
        cameras[int(e[0])] = (e[1], int(e[2]), int(e[3]), [float(x) for x in e[4:]])
    images = {}
    lines = data("images.txt")
    for head, pts2d in zip(lines[0::2], lines[1::2]):
        e = head.split()
        images[e[9]] = (np.array([float(x) for x in e[1:5]]), np.array([float(x) for x in e[5:8]]), int(e[8]), pts2d)
    points = np.array([[float(x) for x in l.split()] for l in data("points3D.txt")])
    return cameras, images, points


def test_colmap_model_parses_back_to_the_views(tmp_path):
    views = _floor_views(4)
    cloud = fuse(views, PtclConfig(voxel_m=0.1))
    src = tmp_path / "src"
    src.mkdir()
    cv2.imwrite(str(src / "cam1.png"), views[1].color)
    write_colmap(tmp_path / "colmap", views, cloud, image_paths={"cam1": src / "cam1.png"})
    cameras, images, points = _parse_colmap(tmp_path / "colmap" / "sparse" / "0")
    assert len(cameras) == len(images) == 4
    X = np.array([[0.3, -0.4, 0.0], [1.1, 0.7, 0.2], [-0.6, 0.2, 0.5]])
    for view in views:
        q, t, cam_id, pts2d = images[f"{view.camera}.png"]
        assert pts2d == ""
        assert np.linalg.norm(q) == pytest.approx(1, abs=1e-12)
        np.testing.assert_allclose(_qvec2rotmat(q), view.world_to_camera[:3, :3], atol=1e-12)
        np.testing.assert_allclose(t, view.world_to_camera[:3, 3], atol=1e-12)
        model, w, h, (fx, fy, cx, cy) = cameras[cam_id]
        assert (model, w, h) == ("PINHOLE", *SIZE)
        # COLMAP: the centre of the top-left pixel is (0.5, 0.5); OpenCV: (0, 0).
        x = X @ _qvec2rotmat(q).T + t
        colmap_px = np.stack([fx * x[:, 0] / x[:, 2] + cx, fy * x[:, 1] / x[:, 2] + cy], 1)
        np.testing.assert_allclose(colmap_px, _project_cv(view, X)[0] + 0.5, atol=1e-9)
        img = cv2.imread(str(tmp_path / "colmap" / "images" / f"{view.camera}.png"))
        np.testing.assert_array_equal(img, view.color)
    assert (tmp_path / "colmap" / "images" / "cam1.png").read_bytes() == (src / "cam1.png").read_bytes()
    assert len(points) == len(cloud)
    np.testing.assert_array_equal(points[:, 0], np.arange(1, len(cloud) + 1))
    np.testing.assert_allclose(points[:, 1:4], cloud.points, atol=1e-6)
    np.testing.assert_array_equal(points[:, 4:7], cloud.colors[:, ::-1])
    assert points.shape[1] == 8 and np.all(points[:, 7] == 0)          # error 0, empty tracks
    ply = read_ply(tmp_path / "colmap" / "sparse" / "0" / "points3D.ply")
    assert list(ply) == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]   # as 3DGS's fetchPly reads
    assert sorted(os.listdir(tmp_path)) == ["colmap", "src"]                          # no temporary left


def test_transforms_json_is_the_inverse_pose_in_opengl_axes(tmp_path):
    views = _floor_views(4)
    path = write_transforms_json(tmp_path / "t.json", views, [f"images/{v.camera}.png" for v in views], "points.ply")
    doc = json.loads(path.read_text())
    assert doc["camera_model"] == "PINHOLE" and doc["ply_file_path"] == "points.ply"
    X = np.array([[0.3, -0.4, 0.0], [1.1, 0.7, 0.2], [-0.6, 0.2, 0.5]])
    for view, fr in zip(views, doc["frames"]):
        assert fr["file_path"] == f"images/{view.camera}.png"
        assert (fr["w"], fr["h"]) == SIZE
        c2w = np.array(fr["transform_matrix"])
        np.testing.assert_allclose(c2w[:3, :3].T @ c2w[:3, :3], np.eye(3), atol=1e-12)
        # The camera centre is the OpenCV pose's; OpenGL looks down −z with y up.
        centre = -view.world_to_camera[:3, :3].T @ view.world_to_camera[:3, 3]
        np.testing.assert_allclose(c2w[:3, 3], centre, atol=1e-12)
        np.testing.assert_allclose(c2w[:3, 2], -view.world_to_camera[2, :3], atol=1e-12)
        np.testing.assert_allclose(c2w[:3, 1], -view.world_to_camera[1, :3], atol=1e-12)
        # nerfstudio's pinhole: direction ((u − cx)/fx, −(v − cy)/fy, −1) through pixel
        # coordinates whose top-left pixel centre is (0.5, 0.5).
        p = (X - c2w[:3, 3]) @ c2w[:3, :3]
        ns_px = np.stack([fr["cx"] + fr["fl_x"] * p[:, 0] / -p[:, 2], fr["cy"] - fr["fl_y"] * p[:, 1] / -p[:, 2]], 1)
        np.testing.assert_allclose(ns_px, _project_cv(view, X)[0] + 0.5, atol=1e-9)


def test_make_splat_layout(tmp_path):
    views = _floor_views(4)
    cloud = fuse(views)
    for _ in range(2):                                   # a second run replaces the first
        rec = make_splat(views, cloud, SplatConfig(voxel_m=0.05), tmp_path, 7)
    g = tmp_path / "3dgs"
    assert sorted(os.listdir(g)) == ["colmap_7", "point_cloud", "transforms_7.json"]
    assert os.listdir(g / "point_cloud" / "iteration_0") == ["point_cloud_7.ply"]
    assert sorted(os.listdir(g / "colmap_7" / "images")) == ["cam0.png", "cam1.png", "cam2.png", "cam3.png"]
    assert rec["sh_degree"] == 0 and rec["sh_degree_source"] == "measured"
    _, props = _header(g / "point_cloud" / "iteration_0" / "point_cloud_7.ply")
    assert [p[1] for p in props] == _expected_names(0)
    doc = json.loads((g / "transforms_7.json").read_text())
    assert all((g / fr["file_path"]).is_file() for fr in doc["frames"])
    assert (g / doc["ply_file_path"]).is_file()
    assert make_splat(views, cloud, SplatConfig(voxel_m=0.05, sh_degree=2), tmp_path, 8)["sh_degree"] == 2
    _, props = _header(g / "point_cloud" / "iteration_0" / "point_cloud_8.ply")
    assert len(props) == 17 + 24


# --------------------------------------------------------------------------------------------
# pose variants
# --------------------------------------------------------------------------------------------

def _rig():
    """Four cameras at the corners of a 6 × 8 m room, 1.8 m up, looking down into it with z up.
    The rig is symmetric about the z axis, so the mean of the cameras' −y axes is exactly z."""
    corners = [(-2.5, -3.5), (2.5, -3.5), (2.5, 3.5), (-2.5, 3.5)]
    return np.array([look_at((x, y, 1.8), (0.3 * x, 0.2 * y, 1.0), up=(0, 0, 1)) for x, y in corners])


def _centre(T):
    return -T[:3, :3].T @ T[:3, 3]


def _angle_deg(Ra, Rb):
    return math.degrees(math.acos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1)))


LO, HI = np.array([-3.0, -4.0, 0.0]), np.array([3.0, 4.0, 3.0])
CENTRE = (LO + HI) / 2


def test_shifted_poses_move_ten_cm_along_the_cameras_own_axes():
    T = _rig()
    shifted = pose_variants(T, LO, HI, CENTRE)["shifted"]
    assert shifted.shape == (16, 4, 4)
    axes = {"up": (0, -0.1, 0), "down": (0, 0.1, 0), "left": (-0.1, 0, 0), "right": (0.1, 0, 0)}
    for k in range(4):
        for j, d in enumerate(("up", "down", "left", "right")):
            S = shifted[4 * k + j]
            np.testing.assert_array_equal(S[:3, :3], T[k, :3, :3])
            move = T[k, :3, :3] @ (_centre(S) - _centre(T[k]))          # in camera k's frame
            np.testing.assert_allclose(move, axes[d], atol=1e-12)
    # "up" is up in the world too for these level cameras
    assert _centre(shifted[0])[2] > _centre(T[0])[2]


def test_interpolated_poses_are_halfway():
    T = _rig()
    inter = pose_variants(T, LO, HI, CENTRE)["interpolated"]
    assert inter.shape == (4, 4, 4)                        # the dataset's count for 4 cameras
    for k in range(4):
        a, b, m = T[k, :3, :3], T[(k + 1) % 4, :3, :3], inter[k, :3, :3]
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
        assert _angle_deg(m, a) == pytest.approx(_angle_deg(m, b), abs=1e-9)
        assert _angle_deg(m, a) == pytest.approx(_angle_deg(a, b) / 2, abs=1e-9)
        np.testing.assert_allclose(_centre(inter[k]), (_centre(T[k]) + _centre(T[(k + 1) % 4])) / 2, atol=1e-12)
    assert len(pose_variants(T[:2], LO, HI, CENTRE)["interpolated"]) == 1


def test_interpolated_midpoint_of_two_known_cameras_both_rules():
    # Camera a at the origin looking along +z; camera b 2 m along +x, turned 90° about y (world→
    # camera R_b maps the world's −x onto its z, so it looks back at x = 0 along −x).
    Ta = np.eye(4)
    Tb = np.eye(4)
    Tb[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    Tb[:3, 3] = -Tb[:3, :3] @ [2.0, 0, 0]                 # t_b = (0, 0, 2)
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    R_mid = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # halfway: 45° about y
    T = np.stack([Ta, Tb])
    ours = pose_variants(T, LO, HI, CENTRE)["interpolated"]
    toolkit = pose_variants(T, LO, HI, CENTRE, interpolation="toolkit")["interpolated"]
    assert ours.shape == toolkit.shape == (1, 4, 4)
    np.testing.assert_allclose(ours[0, :3, :3], R_mid, atol=1e-12)
    np.testing.assert_allclose(toolkit[0, :3, :3], R_mid, atol=1e-12)
    np.testing.assert_allclose(_centre(ours[0]), [1, 0, 0], atol=1e-12)             # between the centres
    np.testing.assert_allclose(toolkit[0, :3, 3], [0, 0, 1], atol=1e-12)            # (t_a + t_b) / 2
    np.testing.assert_allclose(_centre(toolkit[0]), [s, 0, -c], atol=1e-12)         # −R_midᵀ (0, 0, 1): off the line
    with pytest.raises(ProcessError, match="--interpolation 'slerp'"):
        pose_variants(T, LO, HI, CENTRE, interpolation="slerp")


def test_random_poses_look_at_the_centre_level_and_seeded():
    T = _rig()
    rnd = pose_variants(T, LO, HI, CENTRE, n_random=50, seed=42)["random"]
    assert rnd.shape == (50, 4, 4)
    K = np.array([[900.0, 0, 959.5], [0, 900.0, 539.5], [0, 0, 1]])
    for P in rnd:
        R = P[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1, abs=1e-12)
        c = R @ CENTRE + P[:3, 3]
        assert c[2] > 0
        np.testing.assert_allclose((K @ c)[:2] / c[2], (959.5, 539.5), atol=1e-9)
        assert abs(R[0] @ (0, 0, 1)) < 1e-12                # x axis level: not rolled
        assert -R[1] @ (0, 0, 1) > 0                        # and not upside down
        assert np.all(_centre(P) >= LO) and np.all(_centre(P) <= HI)
    np.testing.assert_array_equal(rnd, pose_variants(T, LO, HI, CENTRE, n_random=50, seed=42)["random"])
    assert not np.allclose(rnd, pose_variants(T, LO, HI, CENTRE, n_random=50, seed=43)["random"])
    spread = np.array([_centre(P) for P in rnd])
    assert np.all(spread.min(0) < LO + 0.25 * (HI - LO)) and np.all(spread.max(0) > HI - 0.25 * (HI - LO))


def test_write_views_uses_the_dataset_names(tmp_path):
    T = _rig()
    cams = ["cam0", "cam1", "cam2", "cam3"]
    for seed, n in ((42, 50), (7, 10)):
        v = pose_variants(T, LO, HI, CENTRE, n_random=n, seed=seed)
        write_views(tmp_path, "lab", v, seed, cameras=cams, bounds_min=LO, bounds_max=HI, centre=CENTRE)
    d = tmp_path / "cam_views" / "lab"
    assert sorted(os.listdir(d)) == ["lab_interpolated.npy", "lab_original.npy",
                                     "lab_random_extrinsics_seed42_sample50.npy",
                                     "lab_random_extrinsics_seed7_sample10.npy", "lab_shifted.npy", "lab_views.json"]
    shapes = {"original": (4, 4, 4), "shifted": (16, 4, 4), "interpolated": (4, 4, 4),
              "random_extrinsics_seed42_sample50": (50, 4, 4), "random_extrinsics_seed7_sample10": (10, 4, 4)}
    for k, shape in shapes.items():
        a = np.load(d / f"lab_{k}.npy")
        assert a.shape == shape and a.dtype == np.float64
    np.testing.assert_array_equal(np.load(d / "lab_original.npy"), T)
    doc = json.loads((d / "lab_views.json").read_text())
    assert [doc[k]["count"] for k in ("original", "shifted", "interpolated")] == [4, 16, 4]
    assert doc["shifted"]["entries"][:5] == ["cam0:up", "cam0:down", "cam0:left", "cam0:right", "cam1:up"]
    assert [(r["seed"], r["count"]) for r in doc["random"]] == [(42, 50), (7, 10)]
    assert doc["random"][0]["bounds_min_m"] == LO.tolist() and doc["random"][0]["centre_m"] == CENTRE.tolist()
    np.testing.assert_allclose(doc["random"][0]["up"], (0, 0, 1), atol=1e-12)


# --------------------------------------------------------------------------------------------
# the synthetic lab
# --------------------------------------------------------------------------------------------

def test_sim_session_splat_and_views(sim_capture, tmp_path):
    from sim.scene import ROOM_SIZE_M
    from sim.truth import truth_calibration
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps(truth_calibration(sim_capture)))
    scene = open_scene(sim_capture, calibration=cal)
    views, missing = scene.views(1)
    assert not missing
    cloud = fuse(views, PtclConfig(voxel_m=0.05))
    rec = make_splat(views, cloud, SplatConfig(voxel_m=0.05), tmp_path / "geo", 1,
                     image_paths={v.camera: sim_capture / f"rgbd/{v.camera}/rgb/1.png" for v in views})
    # The simulator shades with Lambertian lights only: nothing depends on the view.
    assert rec["sh_degree"] == 0 and rec["view_dependence"]["measured_points"] > 1000
    truth = {c["name"]: np.array(c["world_to_color"]) for c in
             json.loads((sim_capture / "ground_truth" / "cameras.json").read_text())["cameras"]}
    _, images, points = _parse_colmap(tmp_path / "geo" / "3dgs" / "colmap_1" / "sparse" / "0")
    for name, (q, t, _, _) in images.items():
        np.testing.assert_allclose(_qvec2rotmat(q), truth[name[:-4]][:3, :3], atol=1e-9)
        np.testing.assert_allclose(t, truth[name[:-4]][:3, 3], atol=1e-9)
    assert len(points) == rec["splats"]
    out = make_views(scene, 20, 3, tmp_path / "out")
    room_lo = np.array([-ROOM_SIZE_M[0] / 2, -ROOM_SIZE_M[1] / 2, 0.0])
    room_hi = np.array([ROOM_SIZE_M[0] / 2, ROOM_SIZE_M[1] / 2, ROOM_SIZE_M[2]])
    lo, hi = np.array(out["bounds_min_m"]), np.array(out["bounds_max_m"])
    assert np.all(np.abs(lo - room_lo) < 0.3) and np.all(np.abs(hi - room_hi) < 0.3)
    rnd = np.load(Path(out["dir"]) / "lab_random_extrinsics_seed3_sample20.npy")
    centres = np.array([_centre(P) for P in rnd])
    assert np.all(centres >= room_lo - 0.02) and np.all(centres <= room_hi + 0.02)   # inside the room
    assert out["counts"] == {"original": 4, "shifted": 16, "interpolated": 4, "random": 20}
