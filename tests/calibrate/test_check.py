"""Calibration health (issue 19): the simulator's knocked cameras, the check that finds them, the
repair, per-frame poses in processing, the replay fault and the live check.

Sizes and poses are judged against the simulator's ground truth (bumps.json) or against
scenes rendered here analytically (planes), never against what the check itself computed.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.camera import invert_pose, rotation_angle_deg
from calibrate.check import (Background, CheckConfig, DepthImage, HealthMonitor, apply_change, change_vector,
                             self_register, _flat, _grid)
from sim.bump import Bump, bump_delta, bumped_pose, parse_bump, remeasured_depth, reseen_rgbd, warp_depth

BUMP = "cam1:0.4deg:8mm@7"
FRAMES = 12
WINDOW = 3


def _centre(T):
    return invert_pose(T)[:3, 3]


def _pose_error(est, true) -> tuple[float, float]:
    """Rotation (deg) and camera-centre (mm) distance between two world→camera poses."""
    est, true = np.asarray(est), np.asarray(true)
    return (rotation_angle_deg(est[:3, :3] @ true[:3, :3].T),
            float(np.linalg.norm(_centre(est) - _centre(true)) * 1e3))


def _start_pose(session, cam):
    cams = json.loads((session / "ground_truth" / "cameras.json").read_text())["cameras"]
    return np.array(next(c["world_to_color"] for c in cams if c["name"] == cam))


def _sim(out, *, seed, frames, bumps=()):
    from sim.make import make_session
    from sim.truth import truth_calibration
    make_session(out, frames=frames, seed=seed, progress=False, scale=0.25, workers=2,
                 bumps=tuple(parse_bump(b) for b in bumps))
    cal = out.parent / f"{out.name}_calibration.json"
    cal.write_text(json.dumps(truth_calibration(out)))
    return out, cal


@pytest.fixture(scope="module")
def bumped(tmp_path_factory):
    """A small capture (quarter resolution, actors walking) whose cam1 is knocked at frameset 7."""
    return _sim(tmp_path_factory.mktemp("bump") / "bumped", seed=3, frames=FRAMES, bumps=[BUMP])


@pytest.fixture(scope="module")
def bumped_check(bumped, tmp_path_factory):
    from calibrate.cli import main
    session, cal = bumped
    out = tmp_path_factory.mktemp("repair") / "repaired.json"
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["check", str(session), "--calibration", str(cal), "--window", str(WINDOW), "--json",
                     "--repair", str(out)]) == 0
    return json.loads(buf.getvalue()), json.loads(out.read_text())


# ---- the simulator's bump -------------------------------------------------------------------

def test_bump_spec_sizes_are_the_pose_change_it_makes():
    b = parse_bump("cam2:0.5deg:10mm@40")
    assert b == Bump("cam2", 0.5, 10.0, 40) and parse_bump(b.spec) == b
    T = np.eye(4)
    T[:3, 3] = [0.3, -1.2, 2.5]
    D = bump_delta(b, seed=7, index=0)
    after = D @ T
    rot, centre_mm = _pose_error(after, T)
    assert rot == pytest.approx(0.5, abs=1e-9)
    assert centre_mm == pytest.approx(10.0, abs=1e-9)
    # two knocks of one camera compose in frameset order; another camera's do not touch it
    bumps = [parse_bump("cam2:0.2deg:0mm@50"), b, parse_bump("cam0:1deg:5mm@1")]
    assert np.allclose(bumped_pose(T, "cam2", 39, bumps, 7), T)
    # each knock's direction is drawn from its place in the list
    D1 = bump_delta(b, 7, 1)
    assert np.allclose(bumped_pose(T, "cam2", 45, bumps, 7), D1 @ T)
    assert np.allclose(bumped_pose(T, "cam2", 60, bumps, 7), bump_delta(bumps[0], 7, 0) @ D1 @ T)
    for bad in ("cam2:0.5:10mm@40", "cam2:0.5deg:10mm", "cam2:-1deg:1mm@3", "cam2:1deg:1mm@0"):
        with pytest.raises(ValueError, match="bump"):
            parse_bump(bad)


def test_the_truth_of_a_bump_is_in_ground_truth_only(bumped):
    session, _ = bumped
    truth = json.loads((session / "ground_truth" / "bumps.json").read_text())["bumps"]
    start = {c["name"]: np.array(c["world_to_color"])
             for c in json.loads((session / "ground_truth" / "cameras.json").read_text())["cameras"]}
    assert [(b["camera"], b["frameset"]) for b in truth] == [("cam1", 7)]
    after = np.array(truth[0]["world_to_color_after"])
    assert np.allclose(after, np.array(truth[0]["delta_world_to_camera"]) @ start["cam1"])
    assert _pose_error(after, start["cam1"]) == pytest.approx((0.4, 8.0), abs=1e-6)
    for f in ("session.json", "frames.jsonl"):
        assert "bump" not in (session / f).read_text()


# ---- the check on the simulator ------------------------------------------------------------

def test_check_finds_the_knocked_camera_where_and_how_far(bumped, bumped_check):
    doc, _ = bumped_check
    session, _ = bumped
    truth = json.loads((session / "ground_truth" / "bumps.json").read_text())["bumps"][0]
    assert set(doc) == {"moved", "cameras"}
    assert len(doc["moved"]) == 1, doc["moved"]
    m = doc["moved"][0]
    assert set(m) == {"camera", "frameset", "rotation_deg", "translation_mm"}
    assert (m["camera"], m["frameset"]) == (truth["camera"], truth["frameset"])
    assert m["rotation_deg"] == pytest.approx(truth["rotation_deg"], abs=0.02)
    assert m["translation_mm"] == pytest.approx(truth["translation_mm"], abs=2.0)
    assert {c: h["status"] for c, h in doc["cameras"].items()} == {"cam0": "ok", "cam1": "moved", "cam2": "ok",
                                                                   "cam3": "ok"}
    assert all(len(h["windows"]) == FRAMES // WINDOW - 1 for h in doc["cameras"].values())


def test_repair_is_the_moved_pose_and_process_takes_it_from_that_frame(bumped, bumped_check):
    from process.scene import poses_valid_at
    _, repaired = bumped_check
    session, _ = bumped
    truth = json.loads((session / "ground_truth" / "bumps.json").read_text())["bumps"][0]
    [entry] = repaired["valid_from"]
    assert (entry["camera"], entry["frameset"]) == ("cam1", 7)
    rot, centre_mm = _pose_error(entry["world_to_camera"], truth["world_to_color_after"])
    before, _ = _pose_error(_start_pose(session, "cam1"), truth["world_to_color_after"])
    assert rot < 0.05 and centre_mm < 2.0, (rot, before, centre_mm)      # the target
    assert poses_valid_at(repaired, 6) == {}
    assert np.allclose(poses_valid_at(repaired, 7)["cam1"], entry["world_to_camera"])
    assert np.allclose(poses_valid_at(repaired, FRAMES)["cam1"], entry["world_to_camera"])


def test_no_false_alarm_on_an_unbumped_take_with_actors(tmp_path):
    from calibrate.check import check_session
    session, cal = _sim(tmp_path / "still", seed=1, frames=9)
    res, _ = check_session(session, calibration=cal, config=CheckConfig(window=WINDOW))
    assert res.moved == []
    assert {h.status for h in res.cameras.values()} == {"ok"}


def test_check_refuses_bad_input_in_one_line(bumped, capsys):
    from calibrate.cli import main
    session, cal = bumped
    assert main(["check", str(session), "--calibration", str(cal), "--window", "1"]) == 2
    assert "--window" in capsys.readouterr().err
    assert main(["check", str(session), "--calibration", str(cal), "--frames", "1-4"]) == 2
    err = capsys.readouterr().err.strip()
    assert "at least 10 framesets" in err and "\n" not in err


# ---- the registration and the monitor on analytic scenes ------------------------------------

_K = np.array([[120.0, 0, 79.5], [0, 120.0, 59.5], [0, 0, 1]])
_SIZE = (160, 120)


def _look(eye, target) -> np.ndarray:
    from calibrate.camera import look_at
    return look_at(np.asarray(eye, float), np.asarray(target, float))


def _render_planes(T: np.ndarray, planes) -> np.ndarray:
    """z-depth (mm, uint16) of the nearest of ``planes`` (n, d with n·X = d, world) seen by the
    pinhole ``_K`` at world→camera ``T``."""
    w, h = _SIZE
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - _K[0, 2]) / _K[0, 0], (v - _K[1, 2]) / _K[1, 1], np.ones_like(u, float)], -1)
    Ti = invert_pose(T)
    dirs = rays @ Ti[:3, :3].T
    c = Ti[:3, 3]
    z = np.full((h, w), np.inf)
    for n, d in planes:
        n = np.asarray(n, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (d - n @ c) / (dirs @ n)          # z = s since the rays have z = 1
        z = np.where((s > 0.3) & (s < z), s, z)
    return np.where(np.isfinite(z) & (z < 6), np.round(z * 1e3), 0).astype(np.uint16)


# floor, a back wall, a side wall and a pillar's face: a corner, which fixes all six directions
_ROOM = [((0, 0, 1), 0.0), ((0, 1, 0), 3.0), ((1, 0, 0), 2.0), ((-0.6, 0.8, 0), 1.2)]
_FLOOR = [((0, 0, 1), 0.0)]


def test_self_registration_recovers_a_known_knock():
    T = _look([-1.0, -2.0, 1.6], [0.8, 1.5, 0.6])
    D = bump_delta(Bump("c", 0.3, 6.0, 1), seed=2, index=0)
    cfg = CheckConfig()
    before = _grid(DepthImage(_render_planes(T, _ROOM), _K), cfg)
    after = _grid(DepthImage(_render_planes(D @ T, _ROOM), _K), cfg)
    reg = self_register([_flat(after)], Background.of([before[0]], before[1]), cfg)
    rot, centre_mm = _pose_error(apply_change(np.eye(4), reg.change) @ T, D @ T)
    assert rot < 0.01 and centre_mm < 0.5, (rot, centre_mm, change_vector(D), reg.change)


def test_monitor_locates_the_step_and_refuses_a_bare_floor():
    T_room = _look([-1.0, -2.0, 1.6], [0.8, 1.5, 0.6])
    T_floor = _look([0.0, 0.0, 2.0], [0.0, 0.4, 0.0])        # looks down: nothing but floor
    D = bump_delta(Bump("room", 0.25, 5.0, 1), seed=4, index=0)
    mon = HealthMonitor({"room": T_room, "floor": T_floor}, CheckConfig(window=3))
    found = []
    for n in range(1, 13):
        T = D @ T_room if n >= 8 else T_room
        found += mon.add(n, {"room": DepthImage(_render_planes(T, _ROOM), _K),
                             "floor": DepthImage(_render_planes(T_floor, _FLOOR), _K)})
    assert [(m.camera, m.frameset) for m in found] == [("room", 8)]
    rot, centre_mm = _pose_error(found[0].world_to_camera, D @ T_room)
    assert rot < 0.01 and centre_mm < 0.5
    assert mon.health["floor"].status == "cannot judge"
    assert "structure" in mon.health["floor"].reason or "static depth" in mon.health["floor"].reason


# ---- the colour term, on the real Azure Kinect capture --------------------------------------

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "azure_kinect"


@pytest.mark.skipif(not (REAL / "depth_0000.png").is_file(), reason="../shared/data/real/azure_kinect is absent")
def test_colour_and_depth_recover_a_knock_of_the_real_kinect_capture():
    """A real room (a textured wall, a mug, a table) as the real camera saw it, knocked by a
    known pose change: the registration with colour finds the change within the issue's
    0.05° / 2 mm, each frame carrying its own depth noise."""
    from calibrate.check import register
    from capture.mkv import kinect_calibration
    from capture.register import register_frame
    f = kinect_calibration(json.loads((REAL / "calibration.json").read_text()), "720P", "NFOV_UNBINNED")
    color, depth, K = register_frame(cv2.imread(str(REAL / "color_0000.jpg")),
                                     cv2.imread(str(REAL / "depth_0000.png"), cv2.IMREAD_UNCHANGED), f)
    cfg = CheckConfig()
    rng = np.random.default_rng(0)
    bg = Background.of_grids([_grid(DepthImage(remeasured_depth(depth, rng), K, color), cfg) for _ in range(3)])
    for seed in (1, 3):
        D = bump_delta(Bump("c", 0.3, 6.0, 1), seed=seed, index=0)
        color_after, depth_after = reseen_rgbd(color, depth, K, D)
        grids = [_grid(DepthImage(remeasured_depth(depth_after, rng), K, color_after), cfg) for _ in range(3)]
        reg = register(grids, bg, cfg)
        rot, centre_mm = _pose_error(apply_change(np.eye(4), reg.change), D)
        assert rot < 0.05 and centre_mm < 2.0, (seed, rot, centre_mm, change_vector(D), reg.change)


# ---- the replay fault and the live check ----------------------------------------------------

def test_replayed_bump_re_sees_a_plane_from_the_moved_pose():
    from calibrate.camera import Intrinsics
    from sim.replay import parse_fault
    assert parse_fault("bump:cam1:0.5deg:10mm@3") == Bump("cam1", 0.5, 10.0, 3)
    lens = Intrinsics(64, 48, [[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]], [0.1, -0.05, 0, 0, 0.01, 0, 0, 0])
    depth = np.full((48, 64), 2000, np.uint16)             # a wall 2 m ahead, square to the lens
    D = bump_delta(Bump("c", 0.5, 10.0, 1), seed=1, index=0)
    got = warp_depth(depth, lens, D).astype(float)
    # the wall n·X = 2 in the old frame is (R n)·X' = 2 + (R n)·t in the new one
    from capture.register import depth_rays
    rays, _ = depth_rays(lens)
    Rn = D[:3, :3] @ [0, 0, 1.0]
    want = (2.0 + Rn @ D[:3, 3]) / (rays @ Rn) * 1e3
    inner = np.s_[4:-4, 4:-4]                               # the border loses what moved out of view
    assert np.all(got[inner] > 0)
    assert np.abs(got[inner] - want[inner]).max() <= 1.0


def test_live_check_warns_of_a_knock_replayed_into_a_recording(tmp_path):
    from calibrate.live import LiveCheck
    from sim.replay import ReplayRig, parse_fault
    session, cal = _sim(tmp_path / "still", seed=2, frames=9)
    poses = {c["name"]: np.array(c["world_to_camera"]) for c in json.loads(cal.read_text())["cameras"]}
    with ReplayRig(session, faults=[parse_fault("bump:cam2:0.5deg:8mm@5")]) as rig:
        check = LiveCheck(rig.info, poses, config=CheckConfig(window=WINDOW))
        for fs in rig:
            assert check.offer(fs)
            check.wait()
        check.close()
    assert check.errors == []
    assert [(w.camera, w.frameset) for w in check.warnings] == [("cam2", 5)]
    assert re.fullmatch(r"cam2 moved at 00:00, about 0\.[4-6]° / \d+ mm", check.warnings[0].text)
    assert check.warnings[0].rotation_deg == pytest.approx(0.5, abs=0.05)


def test_process_takes_each_frames_pose_from_the_calibration(tmp_path, make_session):
    from process.digests import frame_inputs
    from process.scene import open_scene
    made = make_session(tmp_path, station=False, n_cameras=2, frame_numbers=(1, 2, 3))
    new = np.eye(4)
    new[:3, 3] = [0.01, 0.02, 3.0]
    cal = {"cameras": [{"name": c, "K": made.optimal[k].K.tolist(), "world_to_camera": made.world_to_camera[k].tolist()}
                       for k, c in enumerate(made.camera_names)],
           "valid_from": [{"frameset": 2, "camera": "cam1", "world_to_camera": new.tolist()}]}
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(cal))
    sc = open_scene(made.path, calibration=path)
    for n, want in ((1, made.world_to_camera[1]), (2, new), (3, new)):
        views = {v.camera: v for v in sc.views(n)[0]}
        assert np.allclose(views["cam1"].world_to_camera, want)
        assert np.allclose(views["cam0"].world_to_camera, made.world_to_camera[0])
        # and what a resumed run compares: a repair re-makes the frames it re-posed
        assert np.allclose(frame_inputs(sc, n)[0]["cam1"]["world_to_camera"], want)


def test_live_tab_shows_the_checks_warning(tmp_path, qapp):
    from gui.record_panel import RecordPanel
    from gui.workers import Recording
    panel = RecordPanel(tmp_path)
    rec = Recording(None, None, tmp_path / "s", seconds=1.0)
    panel.show_recording(rec)
    assert panel.calibration_label.isHidden()
    rec.calibration_warnings.append("cam2 moved at 01:23, about 0.5° / 10 mm")
    panel.show_recording(rec)
    assert not panel.calibration_label.isHidden()
    assert "cam2 moved at 01:23, about 0.5° / 10 mm" in panel.calibration_label.text()


@pytest.fixture
def qapp():
    import os
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    from PyQt6.QtWidgets import QApplication
    return QApplication.instance() or QApplication([])
