"""station-capture publish: the session's own camera_pose/ in the published layout, one scene."""
from __future__ import annotations

import json

import numpy as np
from scipy.spatial.transform import Rotation

from capture.camera_pose import read_camera_pose
from capture.cli import main
from capture.session import open_session
from process.views import pose_variants, write_views


def _world_change() -> np.ndarray:
    """new_from_old: what an alignment does to the rig's world (rigid here)."""
    G = np.eye(4)
    G[:3, :3] = Rotation.from_euler("zx", [30, 5], degrees=True).as_matrix()
    G[:3, 3] = [1.5, -0.4, 0.2]
    return G


def _aligned_calibration(tmp_path, made, T_new, *, K_shift_px=0.0):
    cams = []
    for k, c in enumerate(made.camera_names):
        K = made.intrinsics[k].K.copy()
        K[0, 2] += K_shift_px
        cams.append({"name": c, "serial": made.serials[k], "image_size": list(made.intrinsics[k].size),
                     "K": K.tolist(), "dist": made.intrinsics[k].dist.tolist(),
                     "K_optimal": made.optimal[k].K.tolist(), "world_to_camera": T_new[k].tolist()})
    path = tmp_path / f"align_{K_shift_px:g}" / "calibration.json"
    path.parent.mkdir()
    path.write_text(json.dumps({"format": "station-calibration", "cameras": cams}))
    return path


def _views(out, names, T, scene="lab"):
    variants = pose_variants(T, [-2, -2, 0], [2, 2, 2.5], [0, 0, 1], n_random=5, seed=42)
    write_views(out / "camera_pose", scene, variants, 42, cameras=names, bounds_min=[-2, -2, 0],
                bounds_max=[2, 2, 2.5], centre=[0, 0, 1])
    return variants


def test_publish_writes_one_scene_with_the_aligned_poses_and_views(tmp_path, make_session, capsys):
    made = make_session(tmp_path, scene="testroom", n_cameras=3)
    G = _world_change()
    T_new = np.stack([T @ np.linalg.inv(G) for T in made.world_to_camera])
    cal = _aligned_calibration(tmp_path, made, T_new)
    variants = _views(tmp_path / "processed", made.camera_names, T_new)
    assert main(["publish", str(made.path), "--calibration", str(cal.parent), "--views",
                 str(tmp_path / "processed")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scene"] == "testroom"
    pose_dir = made.path / "camera_pose"
    assert sorted(p.name for p in (pose_dir / "intrinsics").iterdir()) == ["testroom_config.json"]
    assert sorted(p.name for p in (pose_dir / "cam_views").iterdir()) == ["testroom"]
    pose = read_camera_pose(pose_dir, image_sizes_px=made.intrinsics[0].size)
    # every camera centre moved by the world change, orientation turned with it
    for k, T_old in enumerate(made.world_to_camera):
        c_old = -T_old[:3, :3].T @ T_old[:3, 3]
        c_new = -pose.world_to_camera[k][:3, :3].T @ pose.world_to_camera[k][:3, 3]
        np.testing.assert_allclose(c_new, G[:3, :3] @ c_old + G[:3, 3], atol=1e-12)
        np.testing.assert_allclose(pose.world_to_camera[k][:3, :3] @ G[:3, :3], T_old[:3, :3], atol=1e-12)
        np.testing.assert_allclose(pose.intrinsics[k].K, made.intrinsics[k].K, atol=1e-9)
        np.testing.assert_allclose(pose.optimal[k].K, made.optimal[k].K, atol=1e-9)
    views = pose_dir / "cam_views" / "testroom"
    for key in ("original", "shifted", "interpolated"):
        np.testing.assert_array_equal(np.load(views / f"testroom_{key}.npy"), variants[key])
    np.testing.assert_array_equal(np.load(views / "testroom_random_extrinsics_seed42_sample5.npy"), variants["random"])
    doc = json.loads((views / "testroom_views.json").read_text())
    assert doc["scene"] == "testroom" and doc["original"]["file"] == "testroom_original.npy"
    s = open_session(made.path)                      # the session now reads the aligned world
    np.testing.assert_allclose(s.cameras["cam1"].world_to_camera, T_new[1], atol=1e-12)


def test_publish_refuses_a_calibration_of_other_lenses_and_views_of_other_poses(tmp_path, make_session, capsys):
    made = make_session(tmp_path, scene="testroom")
    T_new = np.stack([T @ np.linalg.inv(_world_change()) for T in made.world_to_camera])
    before = (made.path / "camera_pose" / "extrinsics" / "extrinsics_testroom.npy").read_bytes()
    cal = _aligned_calibration(tmp_path, made, T_new, K_shift_px=0.5)
    assert main(["publish", str(made.path), "--calibration", str(cal)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cam0's colour lens is not the one" in err[0] and "finalize --calibration" in err[0]
    _views(tmp_path / "processed", made.camera_names, made.world_to_camera)          # views of the rig's world, not the aligned one
    assert main(["publish", str(made.path), "--calibration", str(_aligned_calibration(tmp_path, made, T_new)),
                 "--views", str(tmp_path / "processed")]) == 2
    assert "made in another world" in capsys.readouterr().err
    assert not (made.path / "camera_pose" / "cam_views").exists()     # nothing written on a refusal
    assert (made.path / "camera_pose" / "extrinsics" / "extrinsics_testroom.npy").read_bytes() == before
