"""Rig calibration against the simulator's ground truth, its failure modes, recalibration checks
and the depth bias estimate.

Observations are synthetic: the ChArUco board of the sim's calibration sequence
(``sim.scene.CHARUCO_SPEC``) carried along ``sim.world.board_poses`` through the simulated rig
(``sim.kinect.make_rig``); its inner corners are projected through each camera's true lens,
kept when inside the image, in the lens's valid field and on the side of the board the camera
faces, and given Gaussian noise per view plus a few gross corner outliers.
"""
from __future__ import annotations

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from calibrate.camera import invert_pose, look_at, optimal_intrinsics, rotation_angle_deg
from calibrate.cli import compare_command
from calibrate.compare import Thresholds, compare
from calibrate.depth_bias import (
    apply_depth_bias,
    depth_bias_from_rig,
    estimate_depth_bias,
)
from calibrate.rig import RigConfig, calibrate_rig, write_calibration
from capture.session import read_camera_pose
from sim.kinect import SimCamera, make_rig
from sim.scene import CAPTURE_CENTER_M, CHARUCO_SPEC
from sim.world import board_poses

# ---------------------------------------------------------------------------------------------
# synthetic observations
# ---------------------------------------------------------------------------------------------

from sim.rig_observations import BOARD_POINTS, BOARD_SIZE_M, scenario


def pose_errors(cams: list[SimCamera], result) -> dict[tuple[str, str], tuple[float, float]]:
    """Every pair's relative pose error: (rotation deg, translation of b's centre in a's frame, mm)."""
    truth = {c.info.name: c.world_to_color for c in cams}
    out = {}
    names = result.names
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            est = result.b_to_a(a, b)
            true = truth[a] @ invert_pose(truth[b])
            out[a, b] = (rotation_angle_deg(est[:3, :3] @ true[:3, :3].T),
                         float(np.linalg.norm(est[:3, 3] - true[:3, 3]) * 1e3))
    return out


def centre_error_mm(cam: SimCamera, cam0: SimCamera, est_world_to_camera: np.ndarray) -> float:
    true = cam.world_to_color @ invert_pose(cam0.world_to_color)
    c_true = -true[:3, :3].T @ true[:3, 3]
    c_est = -est_world_to_camera[:3, :3].T @ est_world_to_camera[:3, 3]
    return float(np.linalg.norm(c_est - c_true) * 1e3)


@pytest.fixture(scope="module")
def rig_low_noise():
    """480 board instants (the far pair views limit the baseline: 240 give σ ≈ 1.2 mm, 480 give
    0.8 mm), 0.1 px corner noise, Zhang-like starting lenses, intrinsics refined."""
    cams, poses, obs, intr = scenario(0, 480, (0.1, 0.1))
    return cams, poses, obs, calibrate_rig(obs, intr, BOARD_POINTS)


# ---------------------------------------------------------------------------------------------
# accuracy
# ---------------------------------------------------------------------------------------------

def test_rig_recovers_relative_poses_and_intrinsics(rig_low_noise):
    cams, _, _, res = rig_low_noise
    errs = pose_errors(cams, res)
    worst_rot = max(e[0] for e in errs.values())
    worst_tr = max(e[1] for e in errs.values())
    assert worst_rot < 0.05, errs
    assert worst_tr < 2.0, errs
    assert res.rms_px <= 0.5
    for c, rc in zip(cams, res.cameras):
        K, Kt = rc.K, c.truth.color.K
        assert rc.intrinsics_refined
        assert abs(K[0, 0] / Kt[0, 0] - 1) < 1e-3 and abs(K[1, 1] / Kt[1, 1] - 1) < 1e-3, (rc.name, K, Kt)
        assert abs(K[0, 2] - Kt[0, 2]) < 1.0 and abs(K[1, 2] - Kt[1, 2]) < 1.0, (rc.name, K, Kt)
    # loop closure of the independently estimated pairs around the rig's one cycle
    assert len(res.loop_closures) == 1 and set(res.loop_closures[0].cameras) == set(res.names)
    assert res.loop_closure_rotation_deg < 0.05 and res.loop_closure_translation_mm < 2.0
    # the joint refinement is what gets there: the pose tree alone is far off
    init_rot = max(rotation_angle_deg(res.initial_world_to_camera[c.info.name][:3, :3]
                                      @ (c.world_to_color @ invert_pose(cams[0].world_to_color))[:3, :3].T)
                   for c in cams)
    assert init_rot > 4 * worst_rot


def test_reported_uncertainty_covers_the_error(rig_low_noise):
    cams, _, _, res = rig_low_noise
    for c, rc in zip(cams[1:], res.cameras[1:]):
        true = c.world_to_color @ invert_pose(cams[0].world_to_color)
        rot = rotation_angle_deg(rc.world_to_camera[:3, :3] @ true[:3, :3].T)
        assert rot <= 3 * rc.rotation_std_deg + 0.005, (rc.name, rot, rc.rotation_std_deg)
        assert centre_error_mm(c, cams[0], rc.world_to_camera) <= 3 * rc.translation_std_mm + 0.2
        fx_err = abs(rc.K[0, 0] - c.truth.color.K[0, 0])
        assert fx_err <= 4 * rc.intrinsics_std["fx"], (rc.name, fx_err, rc.intrinsics_std)


def test_pairs_without_covisible_frames_are_reported(rig_low_noise):
    _, _, _, res = rig_low_noise
    # cameras across the room never see the printed side at the same instant
    unlinked = {(u["a"], u["b"]): u["n_frames"] for u in res.unlinked_pairs}
    assert unlinked == {("cam0", "cam2"): 0, ("cam1", "cam3"): 0}
    assert {(p.a, p.b) for p in res.pairs} == {("cam0", "cam1"), ("cam1", "cam2"), ("cam2", "cam3"), ("cam0", "cam3")}
    assert all(p.n_frames >= 40 and p.rms_px < 0.5 for p in res.pairs)
    assert sum(p.in_tree for p in res.pairs) == 3


def test_outlier_corners_do_not_pull_the_solution(rig_low_noise):
    _, _, _, res = rig_low_noise
    # the few injected outliers show as views with a large max error, and the per-view
    # errors of the rest stay at the noise
    view_rms = np.array([v.rms_px for v in res.view_errors])
    assert np.median(view_rms) < 0.15
    assert any(v.max_px > 2.5 for v in res.view_errors)


def test_wide_noise_stays_within_its_reported_uncertainty():
    """0.1–0.5 px per view, 240 instants: errors of a few mm (σ ≈ 3 mm), and the calibration says so."""
    cams, _, obs, intr = scenario(1, 240, (0.1, 0.5))
    res = calibrate_rig(obs, intr, BOARD_POINTS)
    errs = pose_errors(cams, res)
    assert max(e[0] for e in errs.values()) < 0.15, errs
    assert max(e[1] for e in errs.values()) < 12.0, errs
    for c, rc in zip(cams[1:], res.cameras[1:]):
        true = c.world_to_color @ invert_pose(cams[0].world_to_color)
        assert rotation_angle_deg(rc.world_to_camera[:3, :3] @ true[:3, :3].T) <= 3 * rc.rotation_std_deg + 0.005
        assert centre_error_mm(c, cams[0], rc.world_to_camera) <= 3 * rc.translation_std_mm + 0.2
        assert abs(rc.K[0, 0] / c.truth.color.K[0, 0] - 1) < 2e-3
        assert abs(rc.K[0, 0] - c.truth.color.K[0, 0]) <= 4 * rc.intrinsics_std["fx"]


# ---------------------------------------------------------------------------------------------
# stability at the extremes
# ---------------------------------------------------------------------------------------------

def test_noise_free_corners_give_the_truth():
    cams, _, obs, intr = scenario(7, 60, (0.0, 0.0), outlier_rate=0.0)
    res = calibrate_rig(obs, intr, BOARD_POINTS)
    errs = pose_errors(cams, res)
    assert max(e[0] for e in errs.values()) < 1e-5 and max(e[1] for e in errs.values()) < 1e-4, errs
    for c, rc in zip(cams, res.cameras):
        np.testing.assert_allclose(rc.K, c.truth.color.K, rtol=1e-8, atol=1e-6)
    assert res.rms_px < 1e-6


def test_two_pixel_noise_is_reported_not_hidden():
    cams, _, obs, intr = scenario(8, 80, (2.0, 2.0))
    res = calibrate_rig(obs, intr, BOARD_POINTS)
    assert 1.6 < res.rms_px < 2.3                     # the noise (less the fitted dof): nothing hides it
    assert res.solver["sigma_px"] == pytest.approx(2.0 / np.sqrt(2), rel=0.1)
    for c, rc in zip(cams[1:], res.cameras[1:]):
        true = c.world_to_color @ invert_pose(cams[0].world_to_color)
        rot = rotation_angle_deg(rc.world_to_camera[:3, :3] @ true[:3, :3].T)
        assert rc.rotation_std_deg > 0.1                     # large, and says so
        assert rot <= 3 * rc.rotation_std_deg
        assert centre_error_mm(c, cams[0], rc.world_to_camera) <= 3 * rc.translation_std_mm

def test_nearly_collinear_cameras():
    """Four cameras on one line along a wall (1 cm off it), all facing the volume."""
    base = make_rig(2)
    rng = np.random.default_rng(7)
    cams = []
    for i, c in enumerate(base):
        eye = np.array([-1.5 + i, -3.0 + rng.normal(0, 0.01), 1.7 + rng.normal(0, 0.01)])
        cams.append(SimCamera(c.info, look_at(eye, CAPTURE_CENTER_M + rng.normal(0, 0.2, 3)), c.depth_model))
    cams, _, obs, intr = scenario(2, 80, (0.1, 0.1), intrinsics="true", cams=cams)
    res = calibrate_rig(obs, intr, BOARD_POINTS, config=RigConfig(refine_intrinsics=False))
    errs = pose_errors(cams, res)
    assert max(e[0] for e in errs.values()) < 0.05, errs
    assert max(e[1] for e in errs.values()) < 2.0, errs
    assert all(np.isfinite(c.rotation_std_deg) and np.isfinite(c.translation_std_mm) for c in res.cameras)
    assert res.loop_closures and res.loop_closure_rotation_deg < 0.05
    assert not any(c.intrinsics_refined for c in res.cameras)


def test_camera_that_never_sees_the_board_is_named():
    _, _, obs, intr = scenario(3, 24, (0.1, 0.1), intrinsics="true")
    obs["cam4"] = {}
    intr["cam4"] = intr["cam0"]
    with pytest.raises(ValueError, match=r"cam4.*never see the board"):
        calibrate_rig(obs, intr, BOARD_POINTS)
    # views that exist but are unusable (3 corners each) say why
    obs["cam4"] = {f: (ids[:3], px[:3]) for f, (ids, px) in obs["cam0"].items()}
    with pytest.raises(ValueError, match=r"cam4.*3 corners"):
        calibrate_rig(obs, intr, BOARD_POINTS)


def test_disconnected_pair_graph_names_the_cameras_that_cannot_be_linked():
    _, _, obs, intr = scenario(4, 48, (0.1, 0.1), intrinsics="true")
    # remove every instant that links {cam0, cam1} with {cam2, cam3}
    for f in {f for f in obs["cam2"]} | {f for f in obs["cam3"]}:
        if f in obs["cam0"] or f in obs["cam1"]:
            obs["cam2"].pop(f, None)
            obs["cam3"].pop(f, None)
    with pytest.raises(ValueError, match=r"camera\(s\) cam2, cam3 cannot be linked to cam0, cam1"):
        calibrate_rig(obs, intr, BOARD_POINTS)


# ---------------------------------------------------------------------------------------------
# output files
# ---------------------------------------------------------------------------------------------

def test_write_calibration_files(rig_low_noise, tmp_path):
    cams, _, _, res = rig_low_noise
    serials = {c.info.name: c.info.serial for c in cams}
    written = write_calibration(res, tmp_path, serials=serials, board_spec=CHARUCO_SPEC)
    doc = json.loads((tmp_path / "calibration.json").read_text())
    assert doc["board"] == CHARUCO_SPEC and doc["world"] == "cam0" and doc["date"].endswith("Z")
    assert [c["name"] for c in doc["cameras"]] == res.names
    for c, rc in zip(doc["cameras"], res.cameras):
        assert c["serial"] == serials[rc.name] and c["image_size"] == [1920, 1080]
        np.testing.assert_allclose(c["world_to_camera"], rc.world_to_camera)
        np.testing.assert_allclose(c["K"], rc.K)
        np.testing.assert_allclose(c["K_optimal"], optimal_intrinsics(rc.K, rc.dist, 1920, 1080, alpha=0.0))
        true = cams[res.names.index(rc.name)].K_optimal
        assert np.abs(np.asarray(c["K_optimal"]) - true).max() < 3.0
    assert {(p["a"], p["b"]) for p in doc["pairs"]} == {(p.a, p.b) for p in res.pairs}
    assert doc["rms_px"] == pytest.approx(res.rms_px)
    assert doc["loop_closure"]["rotation_deg"] == pytest.approx(res.loop_closure_rotation_deg)
    # the SceneHub4D files read back as the same cameras
    pose = read_camera_pose(tmp_path / "camera_pose", scene="calibration", image_sizes_px=[(1920, 1080)] * 4)
    assert pose.serials == [serials[n] for n in res.names]
    np.testing.assert_allclose(pose.world_to_camera, np.array([c.world_to_camera for c in res.cameras]))
    np.testing.assert_allclose(pose.intrinsics[2].K, res.cameras[2].K, rtol=1e-12)
    # plots
    assert {p.name for p in written["plots"]} == {f"coverage_cam{k}.png" for k in range(4)} | {"view_errors.png"}
    for p in written["plots"]:
        img = cv2.imread(str(p))
        assert img is not None and img.ndim == 3 and img.shape[1] >= 480


# ---------------------------------------------------------------------------------------------
# recalibration check
# ---------------------------------------------------------------------------------------------

def _calibration_doc(cams) -> dict:
    T0 = cams[0].world_to_color
    return {"world": "cam0", "cameras": [
        {"name": c.info.name, "image_size": [1920, 1080], "K": c.truth.color.K.tolist(),
         "world_to_camera": (c.world_to_color @ invert_pose(T0)).tolist()} for c in cams]}


def test_compare_identical_calibrations_pass(tmp_path, capsys):
    doc = _calibration_doc(make_rig(0))
    (tmp_path / "old.json").write_text(json.dumps(doc))
    (tmp_path / "new.json").write_text(json.dumps(doc))
    args = SimpleNamespace(old=str(tmp_path / "old.json"), new=str(tmp_path / "new.json"))
    assert compare_command(args) == 0
    assert "PASS" in capsys.readouterr().out


def test_compare_flags_a_rotated_camera(tmp_path, capsys):
    cams = make_rig(0)
    old = _calibration_doc(cams)
    new = json.loads(json.dumps(old))
    # cam2 turned 0.5° about its own vertical axis (its centre stays), cam3 refocused 0.1 %
    T = np.asarray(new["cameras"][2]["world_to_camera"])
    c = 0.5 * np.pi / 180
    turn = np.eye(4)
    turn[:3, :3] = [[np.cos(c), 0, np.sin(c)], [0, 1, 0], [-np.sin(c), 0, np.cos(c)]]
    new["cameras"][2]["world_to_camera"] = (turn @ T).tolist()
    new["cameras"][3]["K"][0][0] *= 1.001
    (tmp_path / "old.json").write_text(json.dumps(old))
    (tmp_path / "new.json").write_text(json.dumps(new))
    report = compare(tmp_path / "old.json", tmp_path / "new.json")
    by = {ch.name: ch for ch in report.cameras}
    assert by["cam2"].rotation_deg == pytest.approx(0.5, abs=1e-9)
    assert by["cam2"].translation_mm == pytest.approx(0.0, abs=1e-9)
    assert by["cam3"].fx_pct == pytest.approx(0.1, abs=1e-9) and not by["cam3"].exceeded
    assert [n for n, ch in by.items() if ch.exceeded] == ["cam2"]
    assert not report.ok
    args = SimpleNamespace(old=str(tmp_path / "old.json"), new=str(tmp_path / "new.json"))
    assert compare_command(args) == 1
    out = capsys.readouterr().out
    assert "cam2" in out and "0.500" in out and "FAIL" in out
    # a shifted camera: 5 mm off, judged by its centre; a tighter focal threshold catches cam3
    Ts = np.asarray(old["cameras"][1]["world_to_camera"])
    Ts[:3, 3] += Ts[:3, :3] @ np.array([0.003, 0.0, -0.004])
    new2 = json.loads(json.dumps(old))
    new2["cameras"][1]["world_to_camera"] = Ts.tolist()
    new2["cameras"][3]["K"][0][0] *= 1.001
    rep2 = compare(old, new2, thresholds=Thresholds(focal_pct=0.05))
    by2 = {ch.name: ch for ch in rep2.cameras}
    assert by2["cam1"].translation_mm == pytest.approx(5.0, abs=1e-9) and by2["cam1"].exceeded
    assert by2["cam3"].exceeded and not by2["cam0"].exceeded


def test_compare_across_different_worlds_uses_the_first_camera():
    cams = make_rig(0)
    old = _calibration_doc(cams)
    new = json.loads(json.dumps(old))
    new["world"] = "floor"
    move = np.eye(4)
    move[:3, 3] = [1.0, 2.0, 0.5]                        # the whole rig re-expressed in another world
    for c in new["cameras"]:
        c["world_to_camera"] = (np.asarray(c["world_to_camera"]) @ move).tolist()
    rep = compare(old, new)
    assert rep.ok and "relative to cam0" in rep.frame
    assert max(ch.translation_mm for ch in rep.cameras) < 1e-9


# ---------------------------------------------------------------------------------------------
# depth bias
# ---------------------------------------------------------------------------------------------

def _registered_depth(cam: SimCamera, board_to_camera: np.ndarray, rng, K: np.ndarray,
                      size=(960, 540)) -> np.ndarray:
    """Registered depth (uint16 mm, undistorted colour geometry at K) of the board on a far
    wall: z_meas = scale·z + offset + N(0, σ(z)), σ = 1 mm + 0.8 mm·z², 2 % holes, 0.5 % flying pixels."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    n, t = board_to_camera[:3, 2], board_to_camera[:3, 3]
    s = (n @ t) / (rays @ n)
    X = rays * s[..., None]
    B = (X - t) @ board_to_camera[:3, :3]                 # board coordinates
    margin = 0.05
    on = (s > 0) & (B[..., 0] > -margin) & (B[..., 0] < BOARD_SIZE_M[0] + margin) \
        & (B[..., 1] > -margin) & (B[..., 1] < BOARD_SIZE_M[1] + margin)
    z = np.where(on, s, 5.0)                                # a wall behind the board
    m = cam.depth_model
    sigma = (1.0 + 0.8 * z ** 2) * 1e-3
    meas = m.scale * z + m.offset_mm * 1e-3 + rng.normal(0, 1, z.shape) * sigma
    fly = rng.random(z.shape) < 0.005
    meas[fly] = rng.uniform(0.5, 5.0, fly.sum())
    out = np.round(meas * 1e3)
    out[rng.random(z.shape) < 0.02] = 0
    return np.clip(out, 0, 65535).astype(np.uint16)


def test_depth_bias_recovers_each_units_scale_and_offset():
    cams = make_rig(5)
    rng = np.random.default_rng(11)
    poses = board_poses(cams, BOARD_SIZE_M, 32, rng)
    for c in cams:
        K = c.K_optimal.copy()
        K[:2] *= 0.5            # half-resolution registered depth: the fit does not care, the test runs 4× faster
        views = {}
        for f, Twb in enumerate(poses):
            Tcb = c.world_to_color @ Twb
            if Tcb[:3, 2] @ Tcb[:3, 3] / np.linalg.norm(Tcb[:3, 3]) < 0.2:
                continue
            views[f] = (Tcb, _registered_depth(c, Tcb, rng, K))
        est = estimate_depth_bias(views, K, BOARD_POINTS, camera=c.info.name)
        assert est and est.scale_fitted and est.n_views >= 6
        assert abs(est.scale - c.depth_model.scale) < 1e-3, (c.info.name, est.scale, c.depth_model.scale)
        assert abs(est.offset_mm - c.depth_model.offset_mm) < 1.0, (c.info.name, est.offset_mm, c.depth_model)
        # applying the estimate removes the bias
        Tcb, depth = next(iter(views.values()))
        fixed = apply_depth_bias(depth, est.scale, est.offset_mm)
        assert fixed.dtype == np.uint16 and np.all((fixed == 0) == (depth == 0))


def test_depth_bias_with_the_rigs_own_board_poses(rig_low_noise):
    """The station's path: board poses from the rig calibration, K_optimal of the refined lens."""
    cams, poses, obs, res = rig_low_noise
    rng = np.random.default_rng(12)
    for c in (cams[0], cams[2]):
        name = c.info.name
        K_true = c.K_optimal.copy()
        K_true[:2] *= 0.5
        rc = res.camera(name)
        K_est = optimal_intrinsics(rc.K, rc.dist, 1920, 1080)
        K_est[:2] *= 0.5
        frames = [f for f in obs[name] if f in res.board_to_world][:20]
        depth = {f: _registered_depth(c, c.world_to_color @ poses[f], rng, K_true) for f in frames}
        est = depth_bias_from_rig(res, name, depth, K_est, BOARD_POINTS)
        assert abs(est.scale - c.depth_model.scale) < 1e-3 and abs(est.offset_mm - c.depth_model.offset_mm) < 1.0, \
            (name, est.scale, est.offset_mm, c.depth_model)
        assert est.to_dict()["camera"] == name


def test_depth_bias_refuses_scale_from_one_distance():
    c = make_rig(5)[0]
    K = c.K_optimal.copy()
    K[:2] *= 0.5
    rng = np.random.default_rng(3)
    T = np.eye(4)
    T[:3, 3] = [-0.35, -0.25, 1.5]                          # fronto-parallel, 1.5 m, centred
    est = estimate_depth_bias([(T, _registered_depth(c, T, rng, K))], K, BOARD_POINTS, camera="cam0")
    assert est and not est.scale_fitted and est.scale == 1.0 and "scale not" in est.note
    # the offset alone absorbs the scale error at that distance
    expect = (c.depth_model.scale - 1) * 1500 + c.depth_model.offset_mm
    assert est.offset_mm == pytest.approx(expect, abs=1.0)
    empty = estimate_depth_bias([(T, np.zeros((540, 960), np.uint16))], K, BOARD_POINTS)
    assert not empty and "no view" in empty.note


# ---------------------------------------------------------------------------------------------
# the Jacobian, and the command line end to end
# ---------------------------------------------------------------------------------------------

def test_analytic_jacobian_matches_finite_differences():
    from calibrate.rig import pipeline as rig

    _, _, obs, intr = scenario(6, 40, (0.1, 0.1))
    built = []

    class Spy(rig._Bundle):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            built.append(self)
    original = rig._Bundle
    rig._Bundle = Spy
    try:
        calibrate_rig(obs, intr, BOARD_POINTS, config=RigConfig(refine_intrinsics=True, refine_distortion="all",
                                                                max_nfev=3))
    finally:
        rig._Bundle = original
    bundle = max(built, key=lambda b: b.n_params)
    assert bundle.intr_idx.max() >= 0                      # intrinsics with all 8 terms are in it
    x = bundle.pack()
    analytic, numeric = bundle.jac_values(x), bundle.jac_values_numeric(x)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-4, atol=1e-5 * np.abs(numeric).max())


def _render(texture: np.ndarray, margin_px: int, m_per_px: float, K: np.ndarray, board_to_camera: np.ndarray,
            size: tuple[int, int]) -> np.ndarray:
    """A pinhole image of a flat board texture (texture pixel i is at board x = (i − margin + ½)·m_per_px)."""
    T = board_to_camera
    to_board = np.array([[m_per_px, 0, (0.5 - margin_px) * m_per_px], [0, m_per_px, (0.5 - margin_px) * m_per_px],
                         [0, 0, 1.0]])
    H = K @ np.c_[T[:3, 0], T[:3, 1], T[:3, 3]] @ to_board
    return cv2.warpPerspective(texture, H, size, flags=cv2.INTER_AREA, borderValue=(150, 150, 150))


def test_rig_command_on_rendered_images(tmp_path, capsys):
    from calibrate.cli import rig_command

    spec = "charuco:7x5:0.04:0.03:DICT_5X5_100"
    px, margin = 40, 20
    board = cv2.aruco.CharucoBoard((7, 5), 0.04, 0.03, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100))
    tex = board.generateImage((7 * px + 2 * margin, 5 * px + 2 * margin), marginSize=margin, borderBits=1)
    tex = cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR)
    size = (800, 600)
    K = np.array([[700.0, 0, 399.5], [0, 700.0, 299.5], [0, 0, 1]])
    cam1_from_cam0 = np.eye(4)
    cam1_from_cam0[:3, :3] = cv2.Rodrigues(np.array([0.0, np.deg2rad(-8), 0.0]))[0]
    cam1_from_cam0[:3, 3] = cam1_from_cam0[:3, :3] @ np.array([-0.25, 0.0, 0.0])
    rng = np.random.default_rng(8)
    dirs = {c: tmp_path / c for c in ("cam0", "cam1")}
    for d in dirs.values():
        d.mkdir()
    n_frames = 24
    for n in range(n_frames):
        tilt = cv2.Rodrigues(rng.uniform(-1, 1, 3) * np.deg2rad([30, 30, 10]))[0]
        z = rng.uniform(0.55, 0.9)
        centre = np.array([0.12 + rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.25, 0.25) * z, z])
        T = np.eye(4)
        T[:3, :3] = tilt
        T[:3, 3] = centre - tilt @ np.array([0.14, 0.10, 0.0])
        for cam, Tc in (("cam0", np.eye(4)), ("cam1", cam1_from_cam0)):
            cv2.imwrite(str(dirs[cam] / f"{n:03d}.png"), _render(tex, margin, 0.04 / px, K, Tc @ T, size))
    (tmp_path / "intr0.json").write_text(json.dumps({"image_size": list(size), "K": K.tolist(), "dist": [0.0] * 5}))
    out = tmp_path / "out"
    args = SimpleNamespace(images=[f"cam0={dirs['cam0']}", f"cam1={dirs['cam1']}"], board=spec,
                           intrinsics=[f"cam0={tmp_path / 'intr0.json'}"], out=str(out))
    assert rig_command(args) == 0
    printed = capsys.readouterr().out
    assert f"cam0: board found in {n_frames} of {n_frames} images" in printed     # cam1 loses a few off its edge
    doc = json.loads((out / "calibration.json").read_text())
    est = np.asarray(doc["cameras"][1]["world_to_camera"])
    assert rotation_angle_deg(est[:3, :3] @ cam1_from_cam0[:3, :3].T) < 0.1
    assert np.linalg.norm(est[:3, 3] - cam1_from_cam0[:3, 3]) * 1e3 < 2.0
    assert abs(doc["cameras"][1]["K"][0][0] / 700 - 1) < 2e-3
    assert doc["rms_px"] < 0.3 and doc["pairs"][0]["n_frames"] >= n_frames - 4
    assert (out / "camera_pose" / "extrinsics" / "extrinsics_calibration.npy").exists()
