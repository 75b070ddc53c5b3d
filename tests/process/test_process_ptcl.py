"""Processing: opening sessions, frame ranges, the fused point cloud (analytic cases, Open3D's
own back-projection, the simulator's true geometry) and the resumable, parallel runner."""
import json
import shutil

import numpy as np
import pytest

from geometry import GeometryError
from geometry.ply import point_fields, read_mesh_ply, read_ply, write_ply
from process.ptcl import PtclConfig, PointCloud, backproject, fuse, voxel_downsample
from process.run import ProcessConfig, run
from process.scene import ProcessError, View, open_scene, parse_frames
from sim.truth import truth_calibration

K = np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])


def _pose(yaw_deg: float, t) -> np.ndarray:
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = t
    return T


def _view(depth_mm, T=np.eye(4), colour=(10, 20, 30), cam="cam0") -> View:
    h, w = depth_mm.shape
    return View(cam, 1, np.full((h, w, 3), colour, np.uint8), depth_mm, K, T)


def test_parse_frames():
    have = list(range(1, 11))
    assert parse_frames(None, have) == have
    assert parse_frames("2-4,7", have) == [2, 3, 4, 7]
    with pytest.raises(ProcessError, match=r"frame\(s\) \[11, 12\] not in the session \(it has 10 frames, 1–10\)"):
        parse_frames("9-12", have)
    with pytest.raises(ProcessError, match="backwards"):
        parse_frames("5-3", have)
    with pytest.raises(ProcessError, match="expected e.g."):
        parse_frames("1..3", have)


def test_backprojection_of_a_plane_through_a_pose():
    depth = np.full((480, 640), 2000, np.uint16)
    depth[0, 0] = 0                                    # no measurement
    depth[0, 1] = 65535                                # saturated: beyond depth_max
    T = _pose(30, [0.1, -0.2, 0.5])
    pts, col = backproject(_view(depth, T))
    assert len(pts) == 640 * 480 - 2 and np.all(col == (10, 20, 30))
    cam = (pts - (-T[:3, :3].T @ T[:3, 3])) @ T[:3, :3].T          # back into the camera frame
    np.testing.assert_allclose(cam[:, 2], 2.0, atol=1e-5)
    # pixel (u, v) = (2, 0) is the first kept one: x = (u − cx) z / fx
    np.testing.assert_allclose(cam[0, :2], [(2 - 319.5) * 2 / 500, -239.5 * 2 / 500], atol=1e-5)


def test_backprojection_equals_open3d(sim_capture, tmp_path):
    """Open3D's create_from_rgbd_image on the same view gives the same points (its pixel
    convention is OpenCV's, integer pixel centres)."""
    import open3d as o3d
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps(truth_calibration(sim_capture)))
    scene = open_scene(sim_capture, calibration=cal)
    view = scene.views(1)[0][0]
    ours, _ = backproject(view, 10.0)
    h, w = view.depth_mm.shape
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, view.K[0, 0], view.K[1, 1], view.K[0, 2], view.K[1, 2])
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(view.color[..., ::-1])), o3d.geometry.Image(view.depth_mm),
        depth_scale=1000.0, depth_trunc=10.0, convert_rgb_to_intensity=False)
    theirs = np.asarray(o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr, view.world_to_camera).points)
    assert len(theirs) == len(ours)
    np.testing.assert_allclose(np.sort(ours, axis=0), np.sort(theirs, axis=0), atol=2e-5)


def test_voxel_downsample_averages_each_voxel():
    pts = np.array([[0.001, 0.001, 0.001], [0.009, 0.009, 0.009], [0.015, 0.0, 0.0]], np.float32)
    cols = np.array([[0, 0, 0], [100, 100, 100], [50, 60, 70]], np.uint8)
    out = voxel_downsample(PointCloud(pts, cols, np.zeros(3, np.int8)), 0.01)
    order = np.argsort(out.points[:, 0])
    np.testing.assert_allclose(out.points[order], [[0.005, 0.005, 0.005], [0.015, 0, 0]], atol=1e-7)
    assert out.colors[order].tolist() == [[50, 50, 50], [50, 60, 70]]


def test_ply_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3)).astype(np.float32)
    cols = rng.integers(0, 255, (100, 3)).astype(np.uint8)
    back = read_ply(write_ply(tmp_path / "x.ply", point_fields(pts, cols)))
    np.testing.assert_array_equal(np.c_[back["x"], back["y"], back["z"]], pts)
    np.testing.assert_array_equal(np.c_[back["blue"], back["green"], back["red"]], cols)
    import open3d as o3d                                # and a reader we did not write agrees
    pc = o3d.io.read_point_cloud(str(tmp_path / "x.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), pts, atol=1e-7)


def test_mesh_ply_round_trip_and_a_truncated_one(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    bgr = rng.integers(0, 255, (50, 3)).astype(np.uint8)
    faces = rng.integers(0, 50, (80, 3)).astype(np.int32)
    path = write_ply(tmp_path / "m.ply", point_fields(pts, bgr), faces=faces)
    V, F, C = read_mesh_ply(path)
    np.testing.assert_array_equal(V, pts)
    np.testing.assert_array_equal(F, faces)
    np.testing.assert_array_equal(C, bgr[:, ::-1])
    import open3d as o3d                                # and a reader we did not write agrees
    m = o3d.io.read_triangle_mesh(str(path))
    np.testing.assert_array_equal(np.asarray(m.triangles), faces)
    np.testing.assert_array_equal(np.round(np.asarray(m.vertex_colors) * 255).astype(np.uint8), C)
    cut = tmp_path / "cut.ply"
    cut.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(GeometryError, match="cut.ply: truncated: the header promises 80 face records"):
        read_mesh_ply(cut)
    with pytest.raises(GeometryError, match="vertices then faces"):
        read_mesh_ply(write_ply(tmp_path / "points.ply", point_fields(pts, bgr)))


def test_fused_cloud_lies_on_the_true_geometry(sim_capture, tmp_path):
    """Against the simulator's mesh of frame 1: the depth noise model is 1 mm + 0.8 mm/m², so
    the median distance stays at a few mm; flying pixels at edges make the tail."""
    import open3d as o3d
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps(truth_calibration(sim_capture)))
    mesh = o3d.io.read_triangle_mesh(str(sim_capture / "ground_truth" / "mesh" / "1.ply"))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    median_mm = {}
    for bias in (False, True):
        scene = open_scene(sim_capture, calibration=cal, depth_bias=bias)
        views, missing = scene.views(1)
        assert not missing and len(views) == 4
        cloud = fuse(views, PtclConfig(voxel_m=0.01))
        d_mm = rc.compute_distance(o3d.core.Tensor(cloud.points)).numpy() * 1e3
        median_mm[bias] = float(np.median(d_mm))
        assert np.median(d_mm) < 6 and np.percentile(d_mm, 90) < 25, (bias, np.median(d_mm), np.percentile(d_mm, 90))
    # The truth's per-unit bias (offsets −8…+3 mm, scales 0.997…1.0003) removed: closer.
    assert scene.depth_bias and median_mm[True] < 0.8 * median_mm[False], median_mm


def test_open_scene_errors(sim_capture, tmp_path):
    # the session as the simulator wrote it: factory lenses only, no poses
    bare = tmp_path / "bare"
    shutil.copytree(sim_capture, bare, ignore=shutil.ignore_patterns("spool", "ground_truth", "camera_pose"))
    manifest = json.loads((bare / "session.json").read_text())
    manifest.pop("calibration", None)
    (bare / "session.json").write_text(json.dumps(manifest))
    with pytest.raises(ProcessError, match="no world_to_camera"):
        open_scene(bare)
    with pytest.raises(ValueError, match="nothing.json: cannot read"):
        open_scene(sim_capture, calibration=tmp_path / "nothing.json")


@pytest.fixture(scope="module")
def calibrated(sim_capture, tmp_path_factory):
    """A copy of the synthetic capture with its true calibration inside (so the session reads
    its poses itself); camera cam2's frame-2 images removed, cam3's frame-2 depth emptied."""
    root = tmp_path_factory.mktemp("proc") / "lab"
    shutil.copytree(sim_capture, root, ignore=shutil.ignore_patterns("spool", "ground_truth"))
    (root / "calibration.json").write_text(json.dumps(truth_calibration(sim_capture)))
    (root / "rgbd" / "cam2" / "rgb" / "2.png").unlink()
    (root / "rgbd" / "cam2" / "trans_depth" / "2_depth.png").unlink()
    import cv2
    p = root / "rgbd" / "cam3" / "trans_depth" / "2_depth.png"
    cv2.imwrite(str(p), np.zeros_like(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)))
    return root


def test_run_is_resumable_and_records_missing_cameras(calibrated, tmp_path):
    scene = open_scene(calibrated)
    cfg = ProcessConfig(ptcl=PtclConfig(voxel_m=0.02))
    out = tmp_path / "out"
    r1 = run(scene, [1, 2], ["ptcl"], out, cfg, workers=2, progress=False)
    assert r1.made == 2 and r1.skipped == 0
    f1 = out / "geometry" / scene.scene / scene.name / "ptcl" / "1.ply"
    f2 = f1.with_name("2.ply")
    assert r1.records[1]["missing_cameras"] == {"cam2": "no rgb image for this frame"}
    n1, n2 = len(read_ply(f1)["x"]), len(read_ply(f2)["x"])
    assert 0 < n2 < n1                                  # frame 2 lacks cam2 and cam3's depth
    before = f1.read_bytes()
    r2 = run(scene, [1, 2], ["ptcl"], out, cfg, workers=1, progress=False)
    assert r2.made == 0 and r2.skipped == 2 and f1.read_bytes() == before
    doc = json.loads((out / "geometry" / scene.scene / scene.name / "process.json").read_text())
    assert doc["frames"] == [1, 2] and doc["config"]["ptcl"]["voxel_m"] == 0.02


def test_dask_tasks_give_the_same_files(calibrated, tmp_path):
    from distributed import Client, LocalCluster
    scene = open_scene(calibrated)
    cfg = ProcessConfig(ptcl=PtclConfig(voxel_m=0.02))
    run(scene, [1], ["ptcl"], tmp_path / "local", cfg, workers=1, progress=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        rep = run(scene, [1], ["ptcl"], tmp_path / "dask", cfg, scheduler=client, progress=False)
    assert rep.made == 1
    rel = f"geometry/{scene.scene}/{scene.name}/ptcl/1.ply"
    assert (tmp_path / "dask" / rel).read_bytes() == (tmp_path / "local" / rel).read_bytes()


def test_cli_errors_are_one_line(calibrated, tmp_path, capsys):
    from process.cli import main
    assert main(["run", str(calibrated), "--frames", "1-5", "--outputs", "ptcl", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "frame(s) [3, 4, 5] not in the session" in err and "\n" not in err
    assert main(["run", str(calibrated), "--outputs", "ptcl,foo", "--out", str(tmp_path)]) == 2
    assert "unknown ['foo']" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert "none" in capsys.readouterr().err


def test_views_without_any_depth_give_an_empty_cloud_not_an_error(tmp_path):
    views = [_view(np.zeros((48, 64), np.uint16)), _view(np.full((48, 64), 65535, np.uint16), cam="cam1")]
    cloud = fuse(views, PtclConfig(voxel_m=0.01, outlier_neighbours=8))
    assert len(cloud) == 0
    back = read_ply(write_ply(tmp_path / "e.ply", point_fields(cloud.points, cloud.colors)))
    assert len(back["x"]) == 0 and set(back) == {"x", "y", "z", "red", "green", "blue"}


def test_every_output_of_a_frame_through_the_command(calibrated, tmp_path, capsys):
    """``station-process run`` with the fast preset: each output lands at its SceneHub4D path,
    the mesh lies on the points, and a second run makes nothing."""
    from process.cli import main
    from process.metrics import compare, load_mesh
    out = tmp_path / "out"
    args = ["run", str(calibrated), "--frames", "1", "--preset", "fast", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    scene = open_scene(calibrated)
    g = out / "geometry" / scene.scene / scene.name
    ply = read_ply(g / "ptcl" / "1.ply")
    mesh = load_mesh(g / "mesh" / "1.obj")
    assert len(mesh) > 100_000 and (g / "mesh" / "1.png").exists() and (g / "mesh" / "1.ply").exists()
    splat = read_ply(g / "3dgs" / "point_cloud" / "iteration_0" / "point_cloud_1.ply")
    assert {"f_dc_0", "opacity", "rot_0"} <= set(splat)
    views = out / "camera_pose" / "cam_views" / scene.scene
    assert np.load(views / f"{scene.scene}_shifted.npy").shape == (16, 4, 4)
    # The 2 cm mesh and the 1 cm cloud of the same views agree to well under a voxel.
    e = compare(np.c_[ply["x"], ply["y"], ply["z"]], mesh)
    assert e.accuracy_m < 0.01, e
    doc = json.loads((g / "process.json").read_text())
    assert doc["depth_bias_removed"].keys() == {"cam0", "cam1", "cam2", "cam3"}
    capsys.readouterr()
    assert main(args) == 0
    assert "0 outputs made, 3 already complete" in capsys.readouterr().out


def test_a_published_scene_is_read_like_our_sessions(calibrated, tmp_path):
    """A SceneHub4D scene: rgbd/ only, the camera files beside the scenes (``--camera-pose``)
    or inside the scene; one set is used whatever its name, ``scene`` picks among several."""
    from calibrate.camera import Intrinsics
    from capture.session import write_camera_pose
    ours = open_scene(calibrated)
    family = tmp_path / "family"
    scene_dir = family / "arena_scene1_100"
    shutil.copytree(calibrated / "rgbd", scene_dir / "rgbd")
    cal = json.loads((calibrated / "calibration.json").read_text())["cameras"]
    names = [c["name"] for c in cal]
    intr = [Intrinsics(*c["image_size"], np.array(c["K"]), np.array(c["dist"])) for c in cal]
    opt = [Intrinsics(*c["image_size"], np.array(c["K_optimal"]), np.zeros(8)) for c in cal]
    poses = np.array([c["world_to_camera"] for c in cal])
    write_camera_pose(family, "arena", names, [c["serial"] for c in cal], intr, opt, poses)
    beside = open_scene(scene_dir, camera_pose=family / "camera_pose")
    assert beside.scene == "arena" and beside.frames == ours.frames
    for k, cam in enumerate(names):
        np.testing.assert_allclose(beside.world_to_camera[cam], poses[k])
        np.testing.assert_allclose(beside.K[cam], ours.K[cam], atol=1e-9)
    shutil.copytree(family / "camera_pose", scene_dir / "camera_pose")
    write_camera_pose(scene_dir, "other", names, [c["serial"] for c in cal], intr, opt, poses + 0.0)
    inside = open_scene(scene_dir, scene="arena")
    np.testing.assert_allclose(inside.world_to_camera["cam1"], poses[1])
    # A published scene has no calibration.json, so no depth bias to remove; ours removes its own.
    assert not inside.depth_bias and set(ours.depth_bias) == set(names)
    assert not np.array_equal(ours.views(1)[0][0].depth_mm, inside.views(1)[0][0].depth_mm)


def test_run_refuses_a_device_open3d_cannot_use_in_one_line(calibrated, tmp_path, capsys):
    from process.cli import main
    for device, why in (("gpu", "expected auto, cpu or cuda:N"), ("cuda:99", "cuda")):
        assert main(["run", str(calibrated), "--outputs", "mesh", "--device", device, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert f"--device {device}" in err and why.lower() in err.lower() and "\n" not in err
    assert not (tmp_path / "geometry").exists() or not list((tmp_path / "geometry").rglob("*.obj"))


def test_take_progress_counts_the_whole_take_and_gives_an_eta(monkeypatch):
    """Off a terminal: one line per update at most every ``every_s``, the framesets already
    complete counted as done, and the ETA from the rate of the ones made in this run."""
    import io
    from process import run as run_module
    clock = {"t": 1000.0}
    monkeypatch.setattr(run_module.time, "monotonic", lambda: clock["t"])
    out = io.StringIO()
    p = run_module.TakeProgress(10, 4, stream=out, every_s=0.0)
    assert p.eta_s() is None
    clock["t"] += 30.0
    p.update({"frame": 5})
    assert p.eta_s() == 30.0 * 5                           # 30 s a frameset, 5 left
    clock["t"] += 30.0
    p.update({"frame": 6, "error": "boom"})
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("take: 5/10 framesets (4 already complete, 0 failed)") and "ETA 02:30" in lines[0]
    assert lines[1].startswith("take: 6/10 framesets (4 already complete, 1 failed)") and "ETA 02:00" in lines[1]
    quiet = io.StringIO()
    q = run_module.TakeProgress(3, 0, stream=quiet, enabled=False)
    q.update({})
    assert quiet.getvalue() == ""
