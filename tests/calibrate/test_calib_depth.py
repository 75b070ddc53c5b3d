"""Depth lens, depth→colour and depth bias from IR corners and board planes (calibrate.depth_camera).

Ground truth comes from a generator written here, independent of the estimator: a known depth
lens and depth→colour, board poses drawn around the camera, IR corners projected with OpenCV's
own ``projectPoints`` plus noise, colour board poses from OpenCV's ``solvePnP`` on noisy colour
corners (what a rig calibration hands over), and raw depth images ray-cast onto the board plane
with distance-dependent noise and a scale/offset bias.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibrate.depth_camera import (
    RECOMMENDED_VIEWS,
    compare_registration,
    detect_ir,
    estimate_depth_calibration,
    ir_to_gray8,
)
from calibrate.targets import render_board
from calibrate.camera import FactoryCalibration, Intrinsics

from sim.depth_observations import (BOARD, TRUE_BIAS, TRUE_D2C, TRUE_DEPTH, board_poses, factory, make_take,
                                    project_corners, raw_depth, true_rays)


def _d2c_error(T):
    dR = T[:3, :3] @ TRUE_D2C[:3, :3].T
    ang = np.degrees(np.linalg.norm(Rotation.from_matrix(dR).as_rotvec()))
    return ang, np.linalg.norm(T[:3, 3] - TRUE_D2C[:3, 3]) * 1e3


@pytest.fixture(scope="module")
def full_take():
    return make_take(3)


@pytest.fixture(scope="module")
def full_estimate(full_take):
    return estimate_depth_calibration("cam0", factory(), BOARD, **full_take)


def test_ir_to_gray8_stretches_a_dim_far_board_and_detect_ir_finds_its_corners():
    rng = np.random.default_rng(0)
    dpi = 100
    tex, _ = render_board(BOARD, dpi=dpi)
    sq_px = int(round(BOARD.square_m / 0.0254 * dpi))
    margin = sq_px // 2
    T_db = np.eye(4)
    T_db[:3, :3] = Rotation.from_euler("xy", [15, -20], degrees=True).as_matrix()
    T_db[:3, 3] = [-0.3, -0.2, 1.8]
    pin = Intrinsics(640, 576, TRUE_DEPTH.K)                          # no distortion: a homography
    ew, eh = BOARD.extent_m
    corners_b = np.array([[0, 0, 0], [ew, 0, 0], [ew, eh, 0], [0, eh, 0]])
    # texture pixel centres at integers: board x ↔ margin + x / square · sq_px − 0.5
    src = corners_b[:, :2] / BOARD.square_m * sq_px + margin - 0.5
    ss = 4                                                           # supersampled, then averaged down
    dst = (project_corners(T_db, corners_b, pin) + 0.5) * ss - 0.5
    H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    big = cv2.warpPerspective(tex.astype(np.float32) / 255, H, (640 * ss, 576 * ss), flags=cv2.INTER_LINEAR)
    albedo = cv2.resize(big, (640, 576), interpolation=cv2.INTER_AREA)
    # a 16-bit IR frame of a far board: a few hundred counts of 65 535, a bright near wall corner
    ir = 40 + albedo * 500 + rng.normal(0, 6, albedo.shape)
    ir[:40, :40] = 30000
    ir = np.clip(ir, 0, 65535).astype(np.uint16)
    g = ir_to_gray8(ir)
    assert g.dtype == np.uint8 and g.shape == ir.shape
    on = albedo > 0.9
    assert np.median(g[on]) - np.median(g[(albedo < 0.1) & (albedo > 0.0)]) > 100      # the pattern uses the range
    assert (ir >> 8).astype(np.uint8)[on].max() <= 2                                     # what a plain shift would give
    ids, uv = detect_ir(BOARD, ir)
    assert len(ids) >= 25
    truth = project_corners(T_db, BOARD.object_points(ids), pin)
    err = np.linalg.norm(uv - truth, axis=1)
    assert np.median(err) < 0.15 and err.max() < 0.6, (np.median(err), err.max())


def test_a_board_too_far_for_its_markers_is_found_in_ir_where_the_factory_guess_puts_it():
    # the board at 3.2 m: 12 px squares, markers at 1.5 px a bit that no decoder reads; the guess
    # (the factory's lens and depth→colour, off by 2 px and 0.4° / 9 mm) is 3–5 px off
    from calibrate.camera import invert_pose
    rng = np.random.default_rng(7)
    tex, to_tex = _texture(64)
    T_cb = np.eye(4)
    T_cb[:3, :3] = Rotation.from_euler("xy", [12, -18], degrees=True).as_matrix()
    T_cb[:3, 3] = [0.25, 0.1, 3.2]
    T_db = np.linalg.inv(TRUE_D2C) @ T_cb
    ir = _render_ir(cv2.GaussianBlur(tex, (0, 0), 3.0), to_tex, T_db).astype(np.float64)
    ir = np.clip(ir + rng.normal(0, 0.04 * ir.max(), ir.shape), 0, 65535).astype(np.uint16)
    plain = detect_ir(BOARD, ir)
    assert plain is None or len(plain[0]) < 6
    fac = factory()
    guess = (fac.depth.K, fac.depth.dist, invert_pose(fac.depth_to_color) @ T_cb)
    ids, uv = detect_ir(BOARD, ir, guess=guess)
    truth = project_corners(T_db, BOARD.object_points(ids), TRUE_DEPTH)
    off = np.linalg.norm(project_corners(guess[2], BOARD.object_points(ids), fac.depth) - truth, axis=1)
    err = np.linalg.norm(uv - truth, axis=1)
    assert len(ids) >= 30 and np.median(off) > 2.5, (len(ids), np.median(off))
    assert np.median(err) < 0.3 and err.max() < 1.0, (np.median(err), err.max())
    # a guess a square off (beyond the search of 0.45 square) matches nothing: no corner rather
    # than corners paired with their neighbours' ids
    far = guess[2].copy()
    far[:3, 3] += far[:3, :3] @ [BOARD.square_m, 0.0, 0.0]
    wrong = detect_ir(BOARD, ir, guess=guess[:2] + (far,))
    assert wrong is None or len(wrong[0]) < 6


def test_ir_and_planes_recover_lens_depth_to_color_and_bias(full_estimate):
    rec, fac = full_estimate, factory()
    assert rec.source == "ir" and not rec.worse_than_factory, rec.warnings
    ang, mm = _d2c_error(rec.depth_to_color)
    ang0, mm0 = _d2c_error(fac.depth_to_color)
    assert ang <= 0.05 and mm <= 1.0, (ang, mm, ang0, mm0)
    for j, name in ((0, "fx"), (1, "fy")):
        e = abs(rec.depth.K[j, j] - TRUE_DEPTH.K[j, j])
        e0 = abs(fac.depth.K[j, j] - TRUE_DEPTH.K[j, j])
        assert e <= e0 / 3, (name, e, e0)
        assert e <= 4 * rec.std[f"{name}_pct"] / 100 * rec.depth.K[j, j] + 1e-9, (name, e, rec.std)
    for j, name in ((0, "cx"), (1, "cy")):
        e = abs(rec.depth.K[j, 2] - TRUE_DEPTH.K[j, 2])
        assert e <= abs(fac.depth.K[j, 2] - TRUE_DEPTH.K[j, 2]) / 3 and e <= 4 * rec.std[f"{name}_px"], (name, e)
    # σ consistent with the true error: neither far too small nor uselessly large
    assert ang <= 4 * rec.std["rotation_deg"] and rec.std["rotation_deg"] < 0.05, (ang, rec.std)
    assert mm <= 4 * rec.std["translation_mm"] and rec.std["translation_mm"] < 1.0, (mm, rec.std)
    assert abs(rec.scale - TRUE_BIAS[0]) <= max(4 * rec.std["scale"], 1e-4), (rec.scale, rec.std)
    assert abs(rec.offset_mm - TRUE_BIAS[1] * 1e3) <= max(4 * rec.std["offset_mm"], 0.1), (rec.offset_mm, rec.std)
    assert rec.scale_fitted and rec.n_ir_views == 16 and rec.n_plane_views == 16
    # the registration on the take's own views improves on the factory one
    assert rec.check["calibrated"]["plane_mm"] < rec.check["factory"]["plane_mm"]
    assert rec.check["calibrated"]["ir_px"] < rec.check["factory"]["ir_px"]


def test_without_ir_the_planes_give_depth_to_color_and_bias_with_their_sigma():
    take = make_take(4, 20, ir=False)
    rec = estimate_depth_calibration("cam1", factory(), BOARD, **take)
    assert rec.source == "planes"
    assert {"fx", "fy", "cx", "cy", "k1"} <= set(rec.kept_factory)
    assert np.array_equal(rec.depth.K, factory().depth.K)
    assert any("no IR frames" in w for w in rec.warnings)
    ang, mm = _d2c_error(rec.depth_to_color)
    ang0, mm0 = _d2c_error(factory().depth_to_color)
    assert ang <= 4 * max(rec.std["rotation_deg"], 1e-3) and ang < ang0 / 2, (ang, ang0, rec.std)
    # through a factory lens that is itself off, planes pin the translation no better than the
    # factory did: it is kept, and the record says why
    err_t = (rec.depth_to_color[:3, 3] - TRUE_D2C[:3, 3]) * 1e3
    kept_t = [n for n in ("tx", "ty", "tz") if n in rec.kept_factory]
    assert kept_t, rec.kept_factory
    for i, n in enumerate(("tx", "ty", "tz")):
        if n in rec.kept_factory:
            assert rec.depth_to_color[i, 3] == factory().depth_to_color[i, 3]
            assert "factory" in rec.kept_factory[n] and "σ" in rec.kept_factory[n]
        else:
            assert abs(err_t[i]) <= 4 * rec.std["translation_xyz_mm"][i], (n, err_t, rec.std)
    assert abs(rec.scale - TRUE_BIAS[0]) <= max(4 * rec.std["scale"], 1e-4)


def test_few_parallel_views_warn_and_keep_what_they_cannot_observe():
    take = make_take(5, 3, tilt_deg=4.0, z_m=(2.4, 2.6))
    rec = estimate_depth_calibration("cam2", factory(), BOARD, **take)
    assert rec.source == "ir"
    text = " ".join(rec.warnings)
    assert "only 3 IR views" in text and "nearly parallel" in text
    assert rec.views_needed == RECOMMENDED_VIEWS["ir"] - 3
    assert "scale" in rec.kept_factory and rec.scale == 1.0 and not rec.scale_fitted
    # the factory registration's bias, what keep_factory would write, keeps scale 1 as well
    assert rec.check["factory"]["bias"][0] == 1.0
    fac = factory()
    kept = set(rec.kept_factory)
    assert kept & {"k1", "k2", "p1", "p2", "k3"}
    for j, n in enumerate(("fx", "fy")):
        if n in kept:
            assert rec.depth.K[j, j] == fac.depth.K[j, j]


def test_no_usable_view_keeps_the_factory_values_and_says_why():
    take = make_take(6, 2, ir=False)
    rec = estimate_depth_calibration("cam3", factory(), BOARD, **take)
    assert rec.source == "factory" and np.array_equal(rec.depth_to_color, factory().depth_to_color)
    assert "singular" in rec.warnings[-1]
    none = estimate_depth_calibration("cam3", factory(), BOARD, {0: np.eye(4)})
    assert none.source == "factory" and "no view" in none.warnings[-1]


def test_a_calibration_worse_than_factory_is_flagged(full_take, full_estimate):
    from dataclasses import replace
    bad = full_estimate.depth_to_color.copy()
    fac = factory()
    # twice the factory's own error, in the same direction
    bad[:3, :3] = fac.depth_to_color[:3, :3] @ TRUE_D2C[:3, :3].T @ fac.depth_to_color[:3, :3]
    bad[:3, 3] = 2 * fac.depth_to_color[:3, 3] - TRUE_D2C[:3, 3]
    worse = replace(full_estimate, depth_to_color=bad, depth=fac.depth)
    check = compare_registration(worse, BOARD, full_take["board_to_color"], ir_corners=full_take["ir_corners"],
                                 depth=full_take["depth"])
    assert check["worse_than_factory"] and "plane_mm" in check["worse"] and "ir_px" in check["worse"]
    assert not full_estimate.check["worse_than_factory"]


def test_raw_depth_of_the_wrong_geometry_is_refused():
    take = make_take(7, 3)
    take["depth"][0] = np.zeros((540, 960), np.uint16)
    with pytest.raises(ValueError, match="cam0 frame 0: raw depth must be uint16 640×576"):
        estimate_depth_calibration("cam0", factory(), BOARD, **take)


# --------------------------------------------------------------------------------------------
# station-calibrate rig SESSION: the spool's raw depth (and IR, where the session has it)
# --------------------------------------------------------------------------------------------

def _texture(sq_px: int = 24):
    """The board's printed texture and the map from board metres to texture pixels."""
    dpi = sq_px * 0.0254 / BOARD.square_m
    tex, _ = render_board(BOARD, dpi=dpi)
    sq = int(round(BOARD.square_m / 0.0254 * dpi))
    return tex, lambda xy_m: xy_m / BOARD.square_m * sq + sq // 2 - 0.5


def _render_color(tex, to_tex, T_cb, K, size):
    """A pinhole colour image of the board (grey surround), BGR."""
    corners_b = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64) * BOARD.extent_m
    src = to_tex(corners_b)
    dst = project_corners(T_cb, np.c_[corners_b, np.zeros(4)], Intrinsics(*size, K))
    H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    img = cv2.warpPerspective(tex, H, size, flags=cv2.INTER_LINEAR, borderValue=150)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def _render_ir(tex, to_tex, T_db):
    """The 16-bit IR image: the board's albedo ray-cast through the true (distorted) depth lens,
    falling off with the square of distance."""
    w, h = TRUE_DEPTH.size
    rays = true_rays()
    n, c = T_db[:3, 2], T_db[:3, 3]
    z = (n @ c) / (rays @ n)
    P_b = (rays * z[:, None] - c) @ T_db[:3, :3]
    uv = to_tex(P_b[:, :2]).astype(np.float32).reshape(h, w, 2)
    albedo = cv2.remap(tex.astype(np.float32) / 255, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0.3)
    return np.clip((50 + 900 * albedo) * (2.0 / z.reshape(h, w)) ** 2, 0, 65535).astype(np.uint16)


N_SESSION_VIEWS = 18
SESSION_KC = np.array([[915.0, 0, 959.5], [0, 915.0, 539.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def rig_session(tmp_path_factory):
    """A two-camera station session whose spool holds colour, raw depth and IR of a board take
    (the IR ray-cast through the true depth lens, so the corners found in it are real detections)."""
    from capture.device import CameraFrame, CameraInfo, DepthGeometry, FrameSet, RigInfo, Role
    from capture.session import SessionWriter

    root = tmp_path_factory.mktemp("depth_rig") / "take"
    size = (1920, 1080)
    Kc = SESSION_KC
    color = Intrinsics(*size, Kc, np.zeros(8))
    fac = factory()
    fac = FactoryCalibration(color, fac.depth, fac.depth_to_color)
    cam1_from_cam0 = np.eye(4)
    cam1_from_cam0[:3, :3] = Rotation.from_euler("y", -10, degrees=True).as_matrix()
    cam1_from_cam0[:3, 3] = cam1_from_cam0[:3, :3] @ np.array([-0.4, 0.0, 0.0])
    rig = RigInfo("sim", tuple(CameraInfo(f"cam{i}", f"00000{i}", Role.STANDALONE, fac) for i in range(2)), 30.0)
    tex, to_tex = _texture(64)
    # the IR camera sees a square as ~20–40 px: the 64 px texture is low-passed first, as the
    # lens and the sensor's pixels would, so the remap does not alias
    tex_ir = cv2.GaussianBlur(tex, (0, 0), 1.5)
    to_tex_ir = to_tex
    rng = np.random.default_rng(21)
    T_dc = np.linalg.inv(TRUE_D2C)
    with SessionWriter(root, rig, name="take", scene="calibration", capture_settings={}, fsync=False) as w:
        for n, T0 in enumerate(board_poses(rng, N_SESSION_VIEWS, z_m=(1.3, 3.0)), start=1):
            frames = {}
            for cam, Tc in (("cam0", np.eye(4)), ("cam1", cam1_from_cam0)):
                T_cb = Tc @ T0
                T_db = T_dc @ T_cb
                frames[cam] = CameraFrame(cam, _render_color(tex, to_tex, T_cb, Kc, size), raw_depth(T_db, rng),
                                          DepthGeometry.DEPTH_CAMERA, 33_333 * n, 33_333 * n, 10 ** 9 * n,
                                          ir=_render_ir(tex_ir, to_tex_ir, T_db))
            w.append(FrameSet(n, frames))
    return root


def _run_rig(root, out, monkeypatch, capsys, ir=True):
    from types import SimpleNamespace

    from calibrate.cli import rig_command
    from capture.session import Session
    if not ir:
        monkeypatch.setattr(Session, "read_spool_ir", lambda self, cam, n: None)      # a take without IR
    # the colour lens given and held: the colour side's own error (its fx sets the take's scale,
    # which the depth fx and bias scale inherit) is the rig calibration's business, not this test's
    import json
    intr = out.parent / f"{out.name}_colour.json"
    intr.write_text(json.dumps({"image_size": [1920, 1080], "K": SESSION_KC.tolist(), "dist": [0.0] * 5}))
    args = SimpleNamespace(images=[str(root)], board=BOARD.spec, intrinsics=[f"cam0={intr}", f"cam1={intr}"],
                           out=str(out), refine_intrinsics=False)
    assert rig_command(args) == 0
    return json.loads((out / "calibration.json").read_text()), capsys.readouterr().out


@pytest.mark.slow
def test_rig_command_calibrates_each_cameras_depth_side_from_the_spool(rig_session, tmp_path, monkeypatch, capsys):
    root = rig_session
    doc, printed = _run_rig(root, tmp_path / "ir", monkeypatch, capsys)
    fac = factory()
    for c in doc["cameras"]:
        assert c["depth_source"] == "ir", printed
        assert c["depth"]["image_size"] == [640, 576] and len(c["depth"]["dist"]) == 8
        ang, mm = _d2c_error(np.asarray(c["depth_to_color"]))
        assert ang <= 0.05 and mm <= 1.0, (c["name"], ang, mm, printed)
        fx = c["depth"]["K"][0][0]
        assert abs(fx - TRUE_DEPTH.K[0, 0]) <= abs(fac.depth.K[0, 0] - TRUE_DEPTH.K[0, 0]) / 3
        np.testing.assert_allclose(c["factory"]["depth_to_color"], fac.depth_to_color)
        assert c["depth_std"]["rotation_deg"] > 0 and c["depth_std"]["translation_mm"] > 0
        bias = doc["depth_bias"][c["name"]]
        assert abs(bias["scale"] - TRUE_BIAS[0]) < 1e-3 and abs(bias["offset_mm"] - TRUE_BIAS[1] * 1e3) < 2.0
    assert f"cam0: board found in {N_SESSION_VIEWS} of {N_SESSION_VIEWS} IR frames" in printed
    assert "cam1: depth from ir" in printed and "registration on this take, factory → calibrated" in printed


@pytest.mark.slow
def test_rig_command_without_ir_falls_back_to_planes_and_says_so(rig_session, tmp_path, monkeypatch, capsys):
    root = rig_session
    doc, printed = _run_rig(root, tmp_path / "planes", monkeypatch, capsys, ir=False)
    for c in doc["cameras"]:
        assert c["depth_source"] == "planes"
        np.testing.assert_allclose(c["depth"]["K"], factory().depth.K)          # the lens stays factory
        assert "fx" in c["depth_calibration"]["kept_factory"]
        ang, _ = _d2c_error(np.asarray(c["depth_to_color"]))
        assert ang < _d2c_error(factory().depth_to_color)[0] and c["depth_std"]["rotation_deg"] > 0
    assert "no IR frames: depth→colour from board planes alone (σ" in printed


def test_calibration_json_entry_and_keeping_factory(full_take, full_estimate):
    from calibrate.depth_rig import calibration_entry, keep_factory
    e = calibration_entry(full_estimate)
    assert e["depth_source"] == "ir" and e["depth"]["image_size"] == [640, 576]
    np.testing.assert_allclose(e["depth"]["K"], full_estimate.depth.K)
    np.testing.assert_allclose(e["depth_to_color"], full_estimate.depth_to_color)
    np.testing.assert_allclose(e["factory"]["depth_to_color"], factory().depth_to_color)
    assert e["depth_std"]["rotation_deg"] == full_estimate.std["rotation_deg"]
    import json
    json.dumps(e, allow_nan=False)                                  # NaN σ become null
    kept = keep_factory(full_estimate, "worse than factory")
    k = calibration_entry(kept)
    assert k["depth_source"] == "factory"
    np.testing.assert_allclose(k["depth_to_color"], factory().depth_to_color)
    np.testing.assert_allclose(k["depth"]["K"], factory().depth.K)
    assert k["depth_calibration"]["kept_factory"]["rx"] == "worse than factory"
    # the bias it keeps is the one fitted for the factory registration, not the calibrated one
    assert kept.scale == pytest.approx(full_estimate.check["factory"]["bias"][0])
