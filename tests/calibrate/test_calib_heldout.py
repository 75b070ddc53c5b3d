"""Rig calibration on images the sim did not render: :mod:`sim.heldout` (its own inverse-mapping
renderer, a DICT_4X4_50 7×5 board of 12 cm squares, Brown-k3 and rational lenses, blur,
vignetting, shot and read noise) against its ``truth.json``.

The goals are issue 13's (worst camera, poses relative to cam0): cx/cy ≤ 0.5 px, rotation
≤ 0.05°, camera centre ≤ 2 mm; and the reported σ must cover the true error (≤ 3σ). Seeds here
(900, 901) are not the benchmark's (1, 2, 3). The rig is a reduced one (half-size images, a
1.6 m circle) so that it renders in about half a minute.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from calibrate.camera import project
from calibrate.cli import main as calibrate_main
from calibrate.targets import detect
from sim.heldout import calibration_errors, make_rig_scene, render_view, write_rig_scene
from sim.heldout import _camera_rays, _texture

GOAL_CXY_PX = 0.5
GOAL_ROTATION_DEG = 0.05
GOAL_CENTRE_MM = 2.0
GOAL_FOCAL_PCT = 0.05


def test_rendered_corners_are_where_the_truth_puts_them():
    """The generator itself: OpenCV's ChArUco detector on its close views finds the corners
    where the true lens projects the true board (no half-pixel shift, no lens mix-up)."""
    scene = make_rig_scene(901, scale=0.4, n_rig=0, n_single=4, radius_m=1.6)
    texture = _texture(scene.board)
    errs, signed = [], []
    for cam in scene.cameras[:2]:       # one Brown lens, one rational lens
        rays = _camera_rays(cam, 2)
        rng = np.random.default_rng(0)
        for Twb in scene.single_frames[cam.name]:
            img = render_view(cam, cam.world_to_camera @ Twb, texture, rays, rng, blur_px=0.3)
            d = detect(scene.board, img)
            assert d is not None and len(d.ids) >= 6
            T = cam.world_to_camera @ Twb
            P = scene.board.object_points(d.ids) @ T[:3, :3].T + T[:3, 3]
            e = d.corners - project(P, cam.K, cam.dist)
            errs.append(np.linalg.norm(e, axis=1))
            signed.append(e)
    errs, signed = np.concatenate(errs), np.concatenate(signed)
    assert np.median(errs) < 0.1
    assert errs.max() < 0.5
    # a convention error (pixel centres, texel centres) would show as a common shift
    assert np.all(np.abs(signed.mean(axis=0)) < 0.03)


def test_the_scene_is_deterministic_and_rig_frames_are_covisible():
    a = make_rig_scene(902, scale=0.25, n_rig=8, n_single=2, radius_m=1.6)
    b = make_rig_scene(902, scale=0.25, n_rig=8, n_single=2, radius_m=1.6)
    assert all(np.array_equal(x, y) for x, y in zip(a.rig_frames, b.rig_frames))
    from sim.heldout import _corners_in_view
    for T in a.rig_frames:
        assert sum(_corners_in_view(c, T, a.board, min_cos=0.25) >= 12 for c in a.cameras) >= 2
    assert len({tuple(np.round(c.dist, 6)) for c in a.cameras}) == 4
    assert {len(c.dist) for c in a.cameras} == {5, 8}


def test_views_for_an_unknown_camera_are_refused(tmp_path, capsys):
    scene = make_rig_scene(903, scale=0.25, n_rig=4, n_single=1, radius_m=1.6)
    write_rig_scene(tmp_path, scene, supersample=1)
    rc = calibrate_main(["rig", "--images", *(f"{c}={tmp_path / 'rig' / c}" for c in ("cam0", "cam1")),
                         "--views", f"cam7={tmp_path / 'single' / 'cam0'}", "--board", scene.board.spec,
                         "--out", str(tmp_path / "cal")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--views" in err and "cam7" in err


@pytest.fixture(scope="module")
def heldout_rig(tmp_path_factory):
    root = tmp_path_factory.mktemp("heldout")
    scene = make_rig_scene(900, scale=0.5, n_rig=24, n_single=12, radius_m=1.6)
    truth = write_rig_scene(root, scene, supersample=2)
    return root, truth


def _calibrate(root, truth, *, with_views: bool) -> dict:
    """``station-calibrate intrinsics`` per camera on its single views, then
    ``station-calibrate rig --intrinsics …`` (and ``--views …`` for the joint refinement)."""
    cams = list(truth["cameras"])
    for c in cams:
        if (root / f"intr_{c}.json").exists():
            continue
        assert calibrate_main(["intrinsics", "--images", str(root / "single" / c / "*.png"), "--board",
                               truth["board"], "--out", str(root / f"intr_{c}.json")]) == 0
    out = root / ("joint" if with_views else "old")
    args = ["rig", "--images", *(f"{c}={root / 'rig' / c}" for c in cams), "--board", truth["board"],
            "--intrinsics", *(f"{c}={root / f'intr_{c}.json'}" for c in cams), "--out", str(out)]
    if with_views:
        args += ["--views", *(f"{c}={root / 'single' / c}" for c in cams)]
    assert calibrate_main(args) == 0
    return json.loads((out / "calibration.json").read_text())


@pytest.fixture(scope="module")
def joint_calibration(heldout_rig):
    root, truth = heldout_rig
    return _calibrate(root, truth, with_views=True)


@pytest.mark.slow
def test_joint_refinement_reaches_the_goal_on_the_heldout_rig(heldout_rig, joint_calibration):
    root, truth = heldout_rig
    doc = joint_calibration
    err = calibration_errors(truth, doc)
    for cam in doc["cameras"]:
        e = err[cam["name"]]
        assert abs(e["fx_pct"]) <= GOAL_FOCAL_PCT and abs(e["fy_pct"]) <= GOAL_FOCAL_PCT, (cam["name"], e)
        assert abs(e["cx_px"]) <= GOAL_CXY_PX and abs(e["cy_px"]) <= GOAL_CXY_PX, (cam["name"], e)
        assert e["rotation_deg"] <= GOAL_ROTATION_DEG, (cam["name"], e)
        assert e["centre_mm"] <= GOAL_CENTRE_MM, (cam["name"], e)
        # the reported uncertainty covers the true error
        s = cam["pose_std"]
        if cam["name"] != doc["world"]:
            assert e["rotation_deg"] <= 3 * s["rotation_deg"], (cam["name"], e, s)
            assert e["centre_mm"] <= 3 * s["translation_mm"], (cam["name"], e, s)
        si = cam["intrinsics_std_px"]
        assert abs(e["cx_px"]) <= 3 * si["cx"] and abs(e["cy_px"]) <= 3 * si["cy"], (cam["name"], e, si)


@pytest.mark.slow
def test_without_the_single_views_the_given_lenses_limit_the_rig(heldout_rig, joint_calibration):
    """The chain of before (lenses from the close views, then the rig on the rig views alone)
    on the same images is the one the joint refinement must beat."""
    root, truth = heldout_rig
    joint = calibration_errors(truth, joint_calibration)
    old = calibration_errors(truth, _calibrate(root, truth, with_views=False))
    worst = lambda e, k: max(abs(v[k]) for v in e.values())
    assert worst(old, "rotation_deg") > 2 * worst(joint, "rotation_deg")
    assert max(worst(old, "cx_px"), worst(old, "cy_px")) > max(worst(joint, "cx_px"), worst(joint, "cy_px"))
