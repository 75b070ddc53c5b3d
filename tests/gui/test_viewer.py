"""The viewer without a browser: what a path holds (session, processed output, alignment), a
frame read from the processed files or fused from rgbd/ (compared with what
``station-process run`` wrote), missing files marked and skipped over, the point and triangle
budgets, the 3DGS reader against an independent covariance, the playback clock, and the
command's bad-input lines (exit 2)."""
from __future__ import annotations

import json
import socket

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gui.viewer.cli import main
from gui.viewer.frames import load_frame, point_spacing_m, read_splats, reduce_mesh, reduce_points
from gui.viewer.server import check_port, pose_of, scan_missing
from gui.viewer.sources import ViewerError, open_target
from gui.viewer.timeline import Timeline, missing_marks
from geometry.ply import read_ply, write_ply
from process.run import ProcessConfig, run
from process.scene import open_scene


@pytest.fixture
def processed(make_session, tmp_path):
    """A 2-camera, 3-frame published-scene-shaped session, processed (ptcl, views) into OUT."""
    made = make_session(tmp_path, station=False, n_cameras=2, frame_numbers=(1, 2, 3))
    out = tmp_path / "out"
    run(open_scene(made.path), [1, 2, 3], ["ptcl", "views"], out, ProcessConfig(n_random_views=5), workers=1,
        progress=False)
    return made, out


def test_processed_output_is_found_and_its_clouds_read_as_written(processed):
    made, out = processed
    t = open_target([out])
    assert t.scene.root == made.path and t.frames == [1, 2, 3]
    g = out / "geometry" / made.scene / made.path.name
    assert t.geometry == g and t.kinds["ptcl"] == str(g / "ptcl")
    ply = read_ply(g / "ptcl" / "2.ply")
    c = load_frame(t, 2, "ptcl", point_budget=10**9)
    assert c.missing == {}
    np.testing.assert_array_equal(c.points, np.stack([ply["x"], ply["y"], ply["z"]], 1))
    np.testing.assert_array_equal(c.colors, np.stack([ply["red"], ply["green"], ply["blue"]], 1))
    # The colour images, RGB, as the frustums show them; or none, and the same cloud.
    np.testing.assert_array_equal(c.images["cam1"], made.rgb["cam1", 2][:, :, ::-1])
    bare = load_frame(t, 2, "ptcl", point_budget=10**9, images=False)
    assert bare.images == {} and bare.missing == {}
    np.testing.assert_array_equal(bare.points, c.points)
    # Pose variants as process.views wrote them: N, 4N, N, and the random set.
    assert {k: len(v) for k, v in t.variants.items()} == {"original": 2, "shifted": 8, "interpolated": 1, "random": 5}
    np.testing.assert_allclose(t.variants["original"], made.world_to_camera)
    assert t.variant_labels["shifted"][:2] == ["cam0:up", "cam0:down"]
    assert t.variant_labels["interpolated"] == ["cam0–cam1"]


def test_unprocessed_session_fuses_the_same_cloud_from_rgbd(processed):
    made, out = processed
    t = open_target([made.path])                  # the session alone: nothing processed inside it
    assert t.kinds == {"ptcl": "fused from rgbd/ on the fly"}
    fused = load_frame(t, 1, "ptcl", point_budget=10**9)
    ply = read_ply(out / "geometry" / made.scene / made.path.name / "ptcl" / "1.ply")
    np.testing.assert_allclose(fused.points, np.stack([ply["x"], ply["y"], ply["z"]], 1), atol=1e-6)
    # Every valid depth pixel of both cameras is a point.
    assert fused.total_points == sum(int(np.count_nonzero(made.depth[c, 1])) for c in made.camera_names)


def test_missing_frame_files_are_marked_and_the_frame_still_loads(processed):
    made, out = processed
    (made.path / "rgbd" / "cam1" / "rgb" / "2.png").unlink()
    (made.path / "rgbd" / "cam1" / "trans_depth" / "2_depth.png").unlink()
    (out / "geometry" / made.scene / made.path.name / "ptcl" / "3.ply").unlink()
    t = open_target([made.path])
    assert scan_missing(t, "ptcl") == {2: {"cam1": "no rgb image"}}
    c = load_frame(t, 2, "ptcl", point_budget=10**9)
    assert set(c.missing) == {"cam1"} and set(c.images) == {"cam0"}
    assert c.total_points == int(np.count_nonzero(made.depth["cam0", 2]))
    t = open_target([out])
    marks = scan_missing(t, "ptcl")
    assert set(marks) == {2, 3} and "3.ply is not there" in marks[3]["ptcl"]
    c = load_frame(t, 3, "ptcl")
    assert c.points is None and "3.ply is not there" in c.missing["ptcl"]
    assert missing_marks(t.frames, marks) == "·××"


def test_alignment_brings_its_calibration_mesh_and_tags(processed, tmp_path):
    made, out = processed
    align = tmp_path / "align"
    (align / "mesh").mkdir(parents=True)
    # The alignment's world: the rig moved 1 m along x (what the poses in calibration.json say).
    shift = np.eye(4)
    shift[0, 3] = -1.0
    cams = [{"name": c, "K": made.optimal[k].K.tolist(), "world_to_camera": (made.world_to_camera[k] @ shift).tolist()}
            for k, c in enumerate(made.camera_names)]
    (align / "calibration.json").write_text(json.dumps({"cameras": cams}))
    corners = np.array([[0, 0, 1], [0.3, 0, 1], [0.3, 0.3, 1], [0, 0.3, 1]], float)
    (align / "mesh" / "room.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (align / "align.json").write_text(json.dumps({
        "session": str(made.path), "mesh_metric": "align/mesh/room.obj",      # relative, as align records it
        "tags": [{"id": 7, "inlier": True, "corners_world_m": corners.tolist()},
                 {"id": 9, "inlier": False, "corners_world_m": corners.tolist()}]}))
    t = open_target([out, align])
    assert t.mesh_path.resolve() == (align / "mesh" / "room.obj").resolve()
    assert [i for i, _ in t.tags] == [7]
    np.testing.assert_array_equal(t.tags[0][1], corners)
    np.testing.assert_allclose(t.scene.world_to_camera["cam1"], made.world_to_camera[1] @ shift)
    wxyz, pos = pose_of(t.scene.world_to_camera["cam0"])
    T = made.world_to_camera[0] @ shift
    np.testing.assert_allclose(pos, -T[:3, :3].T @ T[:3, 3], atol=1e-12)


def test_reduce_points_keeps_a_fixed_subset_of_real_points():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(5000, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (5000, 3), dtype=np.uint8)
    p, c = reduce_points(pts, cols, 1234)
    assert len(p) == 1234
    rows = {tuple(r) for r in np.hstack([pts, cols.astype(np.float32)])}
    assert all(tuple(r) in rows for r in np.hstack([p, c.astype(np.float32)]))
    np.testing.assert_array_equal(reduce_points(pts, cols, 1234)[0], p)
    assert reduce_points(pts, cols, 5000)[0] is pts


def _plane(n: int):
    """An n×n vertex grid on z = 0 over the unit square, triangles facing +z."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1).astype(np.float32)
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    F = np.concatenate([np.stack([i, i + 1, i + n + 1], 1), np.stack([i, i + n + 1, i + n], 1)]).astype(np.int32)
    return V, F


def _normals_area(V, F):
    c = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return c, 0.5 * np.linalg.norm(c, axis=1).sum()


def test_reduce_mesh_fits_the_budget_and_keeps_the_surface():
    V, F = _plane(201)
    C = np.tile(np.array([[10, 200, 30]], np.uint8), (len(V), 1))
    assert _normals_area(V, F)[0][:, 2].min() > 0
    V2, F2, C2 = reduce_mesh(V, F, C, 5000)
    assert 1000 < len(F2) <= 5000
    np.testing.assert_allclose(V2[:, 2], 0, atol=1e-7)            # still the plane
    normals, area = _normals_area(V2, F2)
    assert normals[:, 2].min() > 0                                  # winding kept
    assert area == pytest.approx(1.0, rel=0.1)                      # the square, a cell less at the rim
    np.testing.assert_array_equal(C2, np.tile([[10, 200, 30]], (len(V2), 1)))
    assert reduce_mesh(V, F, C, len(F))[1] is F


def test_point_spacing_of_a_grid():
    x, y = np.meshgrid(np.arange(50) * 0.02, np.arange(40) * 0.02)
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    assert point_spacing_m(pts) == pytest.approx(0.02)
    assert point_spacing_m(pts[:1]) is None


def test_splats_read_with_the_reference_conventions(tmp_path):
    rng = np.random.default_rng(3)
    n = 20
    q = Rotation.random(n, random_state=4)
    xyzw = q.as_quat()
    log_s = rng.uniform(-5, -2, (n, 3))
    rgb = rng.uniform(0.1, 0.9, (n, 3))
    alpha = rng.uniform(0.05, 0.95, n)
    f = {k: rng.normal(size=n).astype(np.float32) for k in "xyz"}
    f |= {f"f_dc_{i}": ((rgb[:, i] - 0.5) / 0.28209479177387814).astype(np.float32) for i in range(3)}
    f["opacity"] = np.log(alpha / (1 - alpha)).astype(np.float32)
    f |= {f"scale_{i}": log_s[:, i].astype(np.float32) for i in range(3)}
    # w first, and not normalised: readers normalise.
    wxyz = 2.0 * np.concatenate([xyzw[:, 3:], xyzw[:, :3]], 1)
    f |= {f"rot_{i}": wxyz[:, i].astype(np.float32) for i in range(4)}
    write_ply(tmp_path / "s.ply", f)
    s = read_splats(tmp_path / "s.ply")
    R = q.as_matrix()
    cov = R @ (np.exp(2 * log_s)[:, :, None] * np.eye(3)) @ R.transpose(0, 2, 1)
    np.testing.assert_allclose(s["covariances"], cov, rtol=1e-4, atol=1e-12)
    np.testing.assert_allclose(s["rgbs"], rgb, atol=1e-6)
    np.testing.assert_allclose(s["opacities"][:, 0], alpha, atol=1e-6)


def test_timeline_plays_by_the_clock_and_wraps():
    t = Timeline([1, 2, 3, 5, 8], fps=10.0)
    assert t.due(100.0) == 0                        # paused: stays
    t.play(100.0)
    assert t.due(100.05) == 0 and t.due(100.31) == 3      # 0.31 s at 10 fps: three frames on
    assert t.frames[t.due(100.52)] == 1             # five frames on: wrapped to the first
    t.pause()
    assert t.due(200.0) == 0
    assert t.step(-1) == 8 and t.step(2) == 2
    assert t.scrub(99) == 8 and t.scrub(-4) == 1
    t.loop = False
    t.play(0.0)
    assert t.due(10.0) == 4 and not t.playing
    with pytest.raises(ValueError):
        Timeline([], 30.0)


def test_cli_a_path_with_nothing_to_show_is_one_line_naming_it(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "--port", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tmp_path / "empty") in err[0] and "no session" in err[0]


def test_cli_a_port_in_use_is_named(processed, capsys):
    made, _ = processed
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ViewerError, match=f"port {port} on 127.0.0.1 is in use"):
            check_port("127.0.0.1", port)
        assert main([str(made.path), "--port", str(port)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"port {port}" in err[0] and "in use" in err[0]


def test_cli_frames_and_kind_are_checked(processed, capsys):
    made, out = processed
    assert main([str(out), "--frames", "2-9"]) == 2
    assert "frame(s) [4, 5, 6, 7, 8]" in capsys.readouterr().err
    assert main([str(out), "--kind", "mesh"]) == 2
    err = capsys.readouterr().err
    assert "--kind mesh" in err and "--outputs mesh" in err
