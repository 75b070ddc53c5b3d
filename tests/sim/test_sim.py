"""The synthetic world against its own ground truth and against independent detectors."""
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from calibrate.camera import project, transform_points
from capture.session import open_session
from sim.cli import main as sim_main
from sim.kinect import DEPTH_RANGE_M
from sim.make import make_session
from sim.replay import ReplayRig
from sim.scene import build_lab
from sim.validate import (depth_noise_ratio, depth_to_color_consistency_px, gt_cameras, gt_depth,
                          registration_error_mm, smooth_mask, tag_corner_errors_px)
from sim.world import SimWorld


def test_true_depth_lands_on_the_colour_geometry(sim_capture):
    """Depth-camera truth → depth→colour → colour lens: the same surface the colour camera saw."""
    for cam in gt_cameras(sim_capture):
        err_px = depth_to_color_consistency_px(sim_capture, cam)
        assert len(err_px) > 5_000, cam["name"]
        assert np.median(err_px) < 0.05, cam["name"]
        assert np.percentile(err_px, 99) < 0.5, cam["name"]


def test_depth_noise_range_and_bias_follow_the_model(sim_capture):
    s = open_session(sim_capture)
    n_far = n_far_measured = 0
    for cam in gt_cameras(sim_capture):
        for lo, (ratio, mean_mm, count) in depth_noise_ratio(sim_capture, cam).items():
            if count >= 2000:
                assert ratio == pytest.approx(1.0, abs=0.1), (cam["name"], lo)
                assert abs(mean_mm) < 0.6, (cam["name"], lo)
        _, meas = s.read_spool(cam["name"], 1)
        z = gt_depth(sim_capture, cam["name"], 1, "depth")
        far = smooth_mask(z, 0.1) & (z > DEPTH_RANGE_M[1] + 0.05)
        n_far += far.sum()
        n_far_measured += (meas[far] > 0).sum()
    assert n_far > 1000 and n_far_measured / n_far < 0.001


def test_registered_depth_matches_an_ideal_render_of_the_undistorted_colour_camera(sim_capture):
    err_mm, share = registration_error_mm(sim_capture, gt_cameras(sim_capture)[1])
    assert share > 0.2
    assert np.median(err_mm) < 1.0
    assert np.percentile(err_mm, 95) < 5.0


def test_session_dataset_layout_and_replay(sim_capture):
    s = open_session(sim_capture)
    assert s.camera_names == ["cam0", "cam1", "cam2", "cam3"] and s.frame_numbers == [1, 2]
    assert s.manifest["state"] == "finalized" and len(s.journal()) == 2
    rgb = s.read_rgb("cam2", 2)
    assert rgb.shape == (1080, 1920, 3) and rgb.std() > 20
    with ReplayRig(sim_capture) as rig:
        sets = list(rig)
        info = rig.info
    assert [fs.index for fs in sets] == [1, 2] and all(fs.complete for fs in sets)
    for fs in sets:
        for name, f in fs.frames.items():
            assert f.color == (sim_capture / "spool" / name / f"{fs.index}_color.jpg").read_bytes()
            assert f.depth_timestamp_usec - f.color_timestamp_usec == info.camera(name).depth_delay_off_color_usec
    assert [c.depth_delay_off_color_usec for c in info.cameras] == [-240, -80, 80, 240]


def test_tags_in_the_dataset_images_are_where_the_truth_says(sim_capture):
    errors = tag_corner_errors_px(sim_capture)
    assert len(errors) >= 4
    assert max(errors) < 0.6 and np.median(errors) < 0.3


@pytest.fixture(scope="module")
def charuco_cam0():
    """Frame 1 of a charuco sequence (seed 0) holds the board close to cam0: the world and
    cam0's render."""
    world = SimWorld.create(sequence="charuco", n_frames=1, seed=0)
    return world, world.render(1, cameras=["cam0"])["cam0"]


def test_charuco_corners_are_where_the_board_pose_says(charuco_cam0):
    world, rendered = charuco_cam0
    cam = world.cameras[0]
    jpeg = rendered.color_jpeg
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    from calibrate.targets import parse_board
    from sim.scene import CHARUCO_SPEC
    spec = parse_board(CHARUCO_SPEC)
    board = cv2.aruco.CharucoBoard(spec.size, spec.square_m, spec.marker_m,
                                   cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary)))
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(img)
    assert ids is not None and len(ids) >= 12
    obj = board.getChessboardCorners()[ids.ravel()]
    fc = cam.truth.color
    truth = project(transform_points(cam.world_to_color @ world.board_world_from[0], obj), fc.K, fc.dist)
    err = np.linalg.norm(corners.reshape(-1, 2) - truth, axis=1)
    assert np.median(err) < 0.15 and err.max() < 0.5


def test_photogrammetry_mesh_is_the_static_room_under_the_stated_similarity(sim_capture):
    gt = json.loads((sim_capture / "ground_truth" / "photogrammetry.json").read_text())
    S = np.array(gt["mesh_from_world"])
    assert np.cbrt(np.linalg.det(S[:3, :3])) == pytest.approx(gt["scale"], rel=1e-9)
    verts = np.array([[float(x) for x in line.split()[1:]] for line in
                      (sim_capture / gt["mesh"]).read_text().splitlines() if line.startswith("v ")])
    lab = build_lab(0)
    np.testing.assert_allclose(verts, transform_points(S, lab.static.vertices), atol=2e-6 * max(1, gt["scale"]) * 10)
    mesh = o3d.io.read_triangle_mesh(str(sim_capture / gt["mesh"]), True)
    assert len(mesh.triangles) == lab.static.n_triangles and mesh.has_textures() and mesh.has_triangle_uvs()


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow      # three sessions rendered (~35 s)
def test_same_seed_same_bytes_other_seed_other_world(tmp_path):
    a = make_session(tmp_path / "a", frames=1, seed=5, n_actors=1, workers=1, progress=False, ir=True).root
    b = make_session(tmp_path / "b", frames=1, seed=5, n_actors=1, workers=1, progress=False, ir=True).root
    da, db = _tree_digest(a), _tree_digest(b)
    assert da == db and len(da) > 30
    assert sorted(p for p in da if p.endswith("_ir.npy")) == [f"spool/cam{k}/1_ir.npy" for k in range(4)]
    w5, w6 = SimWorld.create(seed=5), SimWorld.create(seed=6)
    assert not np.allclose(w5.cameras[0].world_to_color, w6.cameras[0].world_to_color)


def test_cli_errors_are_one_line_with_exit_2(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("")
    assert sim_main(["make", str(tmp_path / "x"), "--frames", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(tmp_path / "x") in err
    assert sim_main(["replay", str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err
    assert sim_main(["replay", str(tmp_path / "x"), "--fault", "explode:cam0"]) == 2
    assert "explode" in capsys.readouterr().err
    assert sim_main(["make", str(tmp_path / "y"), "--actors", "9"]) == 2


def test_chessboard_corners_are_where_the_board_pose_says():
    world = SimWorld.create(sequence="checker", n_frames=1, seed=0)
    cam = world.cameras[0]
    jpeg = world.render(1, cameras=["cam0"])["cam0"].color_jpeg
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    found, corners = cv2.findChessboardCorners(img, (9, 6))
    assert found
    corners = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)).reshape(-1, 2)
    # inner corners of a 10 × 7-square board whose pattern starts at the board origin
    gx, gy = np.meshgrid(np.arange(1, 10), np.arange(1, 7))
    obj = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)] * 0.08
    fc = cam.truth.color
    truth = project(transform_points(cam.world_to_color @ world.board_world_from[0], obj), fc.K, fc.dist)
    # A 10 × 7 board is not symmetric under a half turn, so OpenCV's order is the board's own,
    # read from either end; take the order that matches.
    err = min((np.linalg.norm(corners - t, axis=1) for t in (truth, truth[::-1])), key=np.median)
    assert np.median(err) < 0.15 and err.max() < 0.5


# ---- IR ---------------------------------------------------------------------------------------

def test_charuco_corners_in_the_ir_image_are_where_the_true_depth_lens_says(charuco_cam0):
    from calibrate.camera import invert_pose
    from calibrate.depth_camera import detect_ir
    from calibrate.targets import parse_board
    from sim.scene import CHARUCO_SPEC
    world, rendered = charuco_cam0
    cam = world.cameras[0]
    ir = rendered.ir
    assert ir.dtype == np.uint16 and ir.shape == (576, 640)
    board = parse_board(CHARUCO_SPEC)
    det = detect_ir(board, ir)
    assert det is not None and len(det[0]) >= 12
    ids, corners = det
    obj = board.object_points(ids)
    to_board = world.board_world_from[0]
    fd = cam.truth.depth
    truth = project(transform_points(cam.world_to_depth @ to_board, obj), fd.K, fd.dist)
    err = np.linalg.norm(corners - truth, axis=1)
    assert np.median(err) < 0.3 and err.max() < 1.0
    # Power: the lens and depth→colour the unit reports put them elsewhere.
    rep = cam.info.factory
    reported = project(transform_points(invert_pose(rep.depth_to_color) @ cam.world_to_color @ to_board, obj),
                       rep.depth.K, rep.depth.dist)
    assert np.median(np.linalg.norm(corners - reported, axis=1)) > 1.0


def test_ir_off_leaves_colour_and_depth_as_they_were(charuco_cam0):
    world, with_ir = charuco_cam0
    without = world.render(1, cameras=["cam0"], ir=False)["cam0"]
    assert without.ir is None
    assert without.color_jpeg == with_ir.color_jpeg
    np.testing.assert_array_equal(without.depth_mm, with_ir.depth_mm)


def test_ir_sensor_follows_its_model():
    from sim.kinect import IRModel, ir_sensor
    model = IRModel()
    h, w = 200, 300
    r = np.full((h, w), 1.6)
    cos = np.full((h, w), 0.8)
    albedo = np.full((h, w), 0.7)
    lit = np.ones((h, w), bool)
    lit[:, :10] = False                                   # outside the lens's field
    ir = ir_sensor(r, cos, albedo, model, np.random.default_rng(1), lit=lit)
    signal = model.gain_dn_m2 * 0.7 * 0.8 / 1.6 ** 2 + model.ambient_dn * 0.7
    v = ir[:, 10:].astype(float)
    assert ir.dtype == np.uint16 and not ir[:, :10].any()
    assert v.mean() == pytest.approx(signal, rel=0.005)
    assert v.std() == pytest.approx(np.sqrt(signal * model.dn_per_electron + model.read_noise_dn ** 2), rel=0.03)
    # 1/r² and |cos|: a quarter at twice the range, a back-lit face like a front-lit one
    far = ir_sensor(2 * r, -cos, albedo, model, np.random.default_rng(1), lit=lit)[:, 10:].astype(float)
    assert far.mean() - model.ambient_dn * 0.7 == pytest.approx((signal - model.ambient_dn * 0.7) / 4, rel=0.01)
    # saturation, and nothing hit
    near = ir_sensor(np.full((4, 4), 0.01), cos[:4, :4], albedo[:4, :4], model, np.random.default_rng(2))
    assert (near == 65535).all()
    none = ir_sensor(np.full((4, 4), np.inf), cos[:4, :4], albedo[:4, :4], model, np.random.default_rng(2))
    assert not none.any()
    again = ir_sensor(r, cos, albedo, model, np.random.default_rng(1), lit=lit)
    assert np.array_equal(again, ir)


def test_ir_is_on_for_calibration_takes_and_off_for_a_capture(sim_capture):
    from sim.cli import _parser
    from sim.make import default_ir
    assert default_ir("charuco") and default_ir("checker") and not default_ir("capture")
    assert _parser().parse_args(["make", "x", "--sequence", "charuco"]).ir is None     # the default
    assert _parser().parse_args(["make", "x", "--no-ir"]).ir is False
    assert _parser().parse_args(["make", "x", "--ir"]).ir is True
    s = open_session(sim_capture)
    assert s.manifest["capture"]["ir"] is False
    assert not list(sim_capture.glob("spool/*/*_ir.npy"))
    assert all(set(e["files"]) == {"color", "depth"} for r in s.journal() for e in r["cameras"].values())
