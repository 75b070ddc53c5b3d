"""The operator GUI, offscreen, with the sim rig: the window comes up and its previews follow
the rig, a recording started and stopped from it is a complete session, the calibration
assistant detects the board live and produces a calibration that matches the simulator's
truth, the lights send the right DMX frames, the browser shows a session's frames and drops.

The default run uses the two-frame ``sim_capture`` session; the end-to-end calibration on a
rendered ChArUco sequence (24 framesets, minutes to render) is marked slow.
"""
from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from PyQt6.QtWidgets import QApplication

from calibrate.camera import project, transform_points
from capture.device import CameraFrame, DepthGeometry, FrameSet
from capture.lights import dmx_frame
from capture.record import record
from capture.session import open_session
from gui.app import GuiConfig, MainWindow, make_rig
from gui.cli import main
from gui.previews import PREVIEW_SIZE_PX, _fit, depth_to_bgr
from sim.replay import Drop, ReplayRig, TimestampJump
from sim.scene import CHARUCO_SPEC
from sim.truth import calibration_errors, truth_calibration

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def qapp():
    return QApplication.instance() or QApplication(["test-gui"])


def wait_until(pred, timeout_s: float, what: str):
    """Run the Qt event loop until ``pred()`` is true."""
    t0 = time.monotonic()
    app = QApplication.instance()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        app.processEvents()
        time.sleep(0.01)
    app.processEvents()


@pytest.fixture
def window(qapp, sim_capture, tmp_path):
    config = GuiConfig(rig="sim", source=sim_capture, session_root=tmp_path / "sessions", finalize_workers=1,
                       refresh_ms=50)
    w = MainWindow(config, make_rig(config))
    w.show()
    yield w
    w.close()


# ---- command line -------------------------------------------------------------------------------

def test_bad_input_is_one_line_and_exit_2(qapp, tmp_path, capsys):
    assert main(["--rig", "kinect"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("station-gui: error: pyk4a is not installed")
    assert main(["--rig", "sim"]) == 2
    assert "--source" in capsys.readouterr().err
    missing = tmp_path / "no_such_session"
    assert main(["--rig", "sim", "--source", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0]
    assert main(["--rig", "sim", "--source", str(tmp_path), "--screenshot", str(tmp_path / "x.png")]) == 2
    assert "--quit-after" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--rig", "webcam"])
    assert e.value.code == 2


def test_kinect_backend_is_imported_only_for_the_kinect_rig(sim_capture):
    code = ("import sys; from gui.app import GuiConfig, make_rig; import gui.cli; "
            f"make_rig(GuiConfig(rig='sim', source={str(sim_capture)!r})).open(); "
            "print('capture.kinect' in sys.modules, 'pyk4a' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_screenshot_and_quit_after(qapp, sim_capture, tmp_path):
    shot = tmp_path / "shots" / "live.png"
    t0 = time.monotonic()
    assert main(["--rig", "sim", "--source", str(sim_capture), "--session-root", str(tmp_path / "s"),
                 "--screenshot", str(shot), "--quit-after", "1.5"]) == 0
    assert time.monotonic() - t0 < 20
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[1] >= 1200 and img.shape[0] >= 700
    # the previews hold the rendered room, not the empty placeholder
    assert img.std() > 30


# ---- live previews ------------------------------------------------------------------------------

def test_window_comes_up_and_previews_follow_the_rig(window, sim_capture):
    manifest = json.loads((sim_capture / "session.json").read_text())
    cams = manifest["rig"]["cameras"]
    grid = window.previews
    assert list(grid.previews) == [c["name"] for c in cams]
    wait_until(lambda: all(p.frames_shown >= 5 for p in grid.previews.values()), 20, "previews to update")
    wait_until(lambda: all(25 < s.fps < 35 for s in window.feed.snapshot()[2].values()), 10, "30 fps")
    for c in cams:
        status = grid.previews[c["name"]].status.text()
        assert f"serial {c['serial']}" in status and c["role"] in status
        assert "drops 0" in status and "exposure 8 ms" in status and "°C" in status
    assert "in sync" in grid.sync_label.text() and grid.sync_failed == 0 and grid.sync_checked > 0
    assert grid.warnings == []
    # the preview is the decoded colour frame of the rig, a quarter of its size
    _, fs, stats = window.feed.snapshot()
    grid.update_from(10**9, fs, stats, now_s=time.monotonic())
    cam = cams[0]["name"]
    jpeg = cv2.imdecode(np.frombuffer(fs.frames[cam].color, np.uint8), cv2.IMREAD_REDUCED_COLOR_4)
    assert np.array_equal(grid.previews[cam].last_image, _fit(jpeg, PREVIEW_SIZE_PX))
    grid.depth_button.setChecked(True)
    grid.update_from(10**9 + 1, fs, stats, now_s=time.monotonic())
    expected = _fit(depth_to_bgr(fs.frames[cam].depth), PREVIEW_SIZE_PX)
    assert np.array_equal(grid.previews[cam].last_image, expected)


def test_drops_and_sync_faults_become_plain_warnings(qapp, sim_capture):
    from gui.previews import PreviewGrid
    from gui.workers import LiveFeed, TapRig

    feed = LiveFeed()
    rig = TapRig(ReplayRig(sim_capture, length=6, faults=[Drop("cam2", (3,)), TimestampJump("cam1", 5, 5000)]), feed)
    with rig:
        framesets = list(rig)
    assert [fs.index for fs in framesets] == [1, 2, 3, 4, 5, 6]
    grid = PreviewGrid()
    grid.set_rig(feed.info)
    seq, fs, stats = feed.snapshot()
    assert stats["cam2"].missing == 1 and stats["cam0"].frames == 6 and stats["cam2"].frames == 5
    grid.update_from(seq, fs, stats, now_s=time.monotonic())
    assert any(w.startswith("cam2 missed 1 frame(s)") and "dropped" in w for w in grid.warnings)
    assert "OUT OF SYNC" in grid.sync_label.text() and "cam1" in grid.sync_label.text()
    assert "drops 1" in grid.previews["cam2"].status.text()


# ---- recording ----------------------------------------------------------------------------------

def _journal(session: Path) -> list[dict]:
    return [json.loads(line) for line in (session / "frames.jsonl").read_text().splitlines()]


def _factory_finalized(session, cam: str, n: int):
    """What a plain finalize makes of a spooled frame: colour undistorted and depth registered
    with the unit's factory calibration."""
    from capture.register import register_frame
    jpeg, depth = session.read_spool(cam, n)
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    return register_frame(bgr, depth, session.rig.camera(cam).factory)[:2]


def test_recording_from_the_gui_is_a_complete_finalized_session(window, sim_capture):
    panel = window.record_panel
    wait_until(lambda: window.previews.previews["cam0"].frames_shown > 0, 20, "the first preview")
    panel.name_edit.setText("take1")
    panel.seconds_spin.setValue(0.1)
    panel.start_button.click()
    rec = window.recording
    assert rec is not None and window.stream is None            # the recorder reads the rig now
    shown_before = window.previews.previews["cam0"].frames_shown
    wait_until(lambda: rec.snapshot().phase != "recording" and rec.snapshot().phase != "starting", 30,
               "the recording to end")
    assert window.previews.previews["cam0"].frames_shown > shown_before   # previews ran while recording
    wait_until(lambda: not rec.running, 120, "finalize")
    wait_until(lambda: window.stream is not None and window.stream.running, 10, "the live stream to restart")
    st = rec.snapshot()
    assert st.phase == "done", st.error
    session = window.session_root / "take1"
    journal = _journal(session)
    assert len(journal) == 3 and all(r["status"] == "complete" for r in journal)
    assert [r["index"] for r in journal] == list(range(1, 4))
    manifest = json.loads((session / "session.json").read_text())
    assert manifest["state"] == "finalized" and manifest["stop_reason"] == "planned duration reached"
    assert manifest["host_dropped_framesets"] == 0
    assert st.finalize_result.finalized and st.finalize_result.written == 12
    rec_s, src = open_session(session), open_session(sim_capture)
    for n in (1, 2, 3):                      # the replay loops the two source frames
        m = (n - 1) % 2 + 1
        # the take is finalized with the units' factory calibration (the source was registered
        # again with its true one): the source's raw frames under the factory calibration
        rgb, depth = _factory_finalized(src, "cam1", m)[0], _factory_finalized(src, "cam3", m)[1]
        assert np.array_equal(rec_s.read_rgb("cam1", n), rgb)
        assert np.array_equal(rec_s.read_depth("cam3", n), depth)
    window.tick()
    assert panel.finalize_bar.value() == panel.finalize_bar.maximum() == 12
    assert "3 framesets, 3 complete, 0 dropped by the host" in panel.message_label.text()
    assert "take1" in [window.browser.session_list.item(i).text() for i in range(window.browser.session_list.count())]
    panel.name_edit.setText("take1")
    panel.start_button.click()
    assert window.recording is rec and "exists already" in panel.message_label.text()


def test_the_journal_tail_counts_each_line_once_when_two_threads_poll(tmp_path):
    # the panel's timer and the recording thread poll the same tail; the finalize bar's total
    # is its camera-frame count, so a line read by both must still count once
    from gui.workers import JournalTail
    path = tmp_path / "frames.jsonl"
    lines = [json.dumps({"index": i, "status": "complete",
                         "cameras": {f"cam{c}": {} for c in range(4)}}) for i in range(1, 3001)]
    tail = JournalTail(path)
    start = threading.Barrier(4)

    def poll_often():
        start.wait()
        for _ in range(200):
            tail.poll()

    with open(path, "w") as f:
        threads = [threading.Thread(target=poll_often) for _ in range(4)]
        for t in threads:
            t.start()
        for i, line in enumerate(lines):
            f.write(line + "\n")
            if i % 50 == 0:
                f.flush()
        f.flush()
        for t in threads:
            t.join()
    tail.poll()
    assert tail.framesets == 3000 and tail.complete == 3000
    assert tail.camera_frames == 4 * 3000


def test_stop_button_ends_the_recording_early_and_cleanly(window):
    panel = window.record_panel
    panel.name_edit.setText("take_stopped")
    panel.seconds_spin.setValue(60)
    panel.finalize_check.setChecked(False)
    panel.start_button.click()
    rec = window.recording
    session = window.session_root / "take_stopped"
    wait_until(lambda: (session / "frames.jsonl").exists() and rec.journal.framesets >= 10 and panel.stop_button.isEnabled(),
               30, "ten framesets")
    t_stop = time.monotonic()
    panel.stop_button.click()
    wait_until(lambda: not rec.running, 30, "the recorder to stop")
    assert time.monotonic() - t_stop < 5
    journal = _journal(session)
    manifest = json.loads((session / "session.json").read_text())
    assert 10 <= len(journal) < 300 and all(r["status"] == "complete" for r in journal)
    assert manifest["state"] == "recorded"
    assert manifest["stop_reason"] == f"stopped by the operator after {len(journal)} framesets"
    assert rec.snapshot().result.framesets == len(journal)


def test_record_stop_event_ends_after_the_framesets_already_read(sim_capture, tmp_path):
    """The hook the GUI's Stop button uses (``capture.record.record(stop_event=…)``)."""
    stop = threading.Event()

    class StopsAfterFive:
        def __init__(self, rig):
            self.rig = rig

        def open(self):
            return self.rig.open()

        def close(self):
            self.rig.close()

        def __iter__(self):
            for fs in self.rig:
                if fs.index == 6:
                    stop.set()
                yield fs

    res = record(StopsAfterFive(ReplayRig(sim_capture, length=100)), tmp_path / "rec", seconds=100 / 30,
                 progress=False, stop_event=stop)
    assert res.framesets == res.complete == 5
    assert res.stop_reason == "stopped by the operator after 5 framesets"
    assert len(_journal(tmp_path / "rec")) == 5


# ---- calibration assistant ----------------------------------------------------------------------

def _observations(n_instants: int, seed: int):
    """The sim lab rig's true lenses and poses (``sim.kinect.make_rig(0)``, the rig of the
    sim sessions of seed 0) viewing the lab's ChArUco board along ``sim.world.board_poses``,
    corners with 0.1 px noise: what the detector finds in rendered frames, without rendering."""
    from calibrate.targets import parse_board
    from sim.kinect import make_rig
    from sim.world import board_poses

    board = parse_board(CHARUCO_SPEC)
    cams = make_rig(0)
    rng = np.random.default_rng(seed)
    obs = {c.info.name: {} for c in cams}
    for f, board_to_world in enumerate(board_poses(cams, board.extent_m, n_instants, rng)):
        for c in cams:
            intr = c.truth.color
            cam_from_board = c.world_to_color @ board_to_world
            if cam_from_board[:3, 2] @ cam_from_board[:3, 3] / np.linalg.norm(cam_from_board[:3, 3]) < 0.2:
                continue                  # the camera sees the board's back
            X = transform_points(cam_from_board, board.object_points())
            uv = project(X, intr.K, intr.dist)
            w, h = intr.size
            ok = (X[:, 2] > 0.2) & np.all(uv >= 5, axis=1) & (uv[:, 0] <= w - 6) & (uv[:, 1] <= h - 6)
            if ok.sum() >= 6:
                ids = np.flatnonzero(ok)
                obs[c.info.name][f] = (ids, uv[ids] + rng.normal(0, 0.07, (len(ids), 2)))
    return obs


def test_calibration_assistant_calibrates_and_compares_with_the_previous(window, sim_capture):
    calib_root = window.session_root / "calibrations"
    previous = calib_root / "20000101T000000Z_truth" / "calibration.json"
    previous.parent.mkdir(parents=True)
    previous.write_text(json.dumps(truth_calibration(sim_capture)))
    window.show_tab("calibration")
    panel = window.calibration
    obs = _observations(48, seed=3)
    assert panel.add_observations(obs) == len(set().union(*(set(v) for v in obs.values())))
    window.tick()
    views, _, covis, instants = panel.observations.counts()
    assert views == {c: len(v) for c, v in obs.items()}
    assert covis[0, 1] == len(set(obs["cam0"]) & set(obs["cam1"])) >= 3
    assert panel.covis_table.item(0, 1).text() == str(covis[0, 1])
    assert "Ready" in panel.counts_label.text()
    assert not panel.coverages["cam2"].pixmap().isNull()
    job = panel.calibrate()
    assert job is not None
    wait_until(lambda: not job.running, 120, "the calibration")
    window.tick()
    st = job.snapshot()
    assert st.phase == "done", st.error
    written = Path(st.written["calibration"])
    assert written.parent.parent == calib_root and written.exists()
    errors = calibration_errors(written, sim_capture)
    assert set(errors) == {"cam0", "cam1", "cam2", "cam3"}
    for cam, e in errors.items():
        assert e["rotation_deg"] < 0.1 and e["translation_mm"] < 5.0, (cam, e)
        assert abs(e["fx_pct"]) < 0.2, (cam, e)
    assert st.previous == str(previous)
    assert st.comparison.ok and st.comparison.frame.startswith("relative to cam0")
    assert "PASS" in panel.compare_text.toPlainText()
    assert panel.camera_table.rowCount() == 4 and panel.camera_table.item(1, 0).text() == "cam1"
    assert panel.camera_table.item(1, 6).text().startswith("refined fx fy cx cy + k1 k2 k3")
    assert float(panel.camera_table.item(1, 2).text()) == pytest.approx(st.result.camera("cam1").rms_px, abs=1e-3)
    assert panel.pair_table.rowCount() >= 3
    assert f"Rig RMS {st.result.rms_px:.3f} px" in panel.status_label.text()


def test_assistant_says_how_many_more_views_each_camera_needs(window):
    """The per-camera "needs N more views for its lens / M more for depth→colour" lines follow
    calibrate.needs on the views collected, and move as views come in."""
    from calibrate.needs import ViewGeometry, board_normal, camera_needs
    from calibrate.rig import RigConfig
    from calibrate.targets import parse_board

    board = parse_board(CHARUCO_SPEC)
    window.show_tab("calibration")
    panel = window.calibration
    need = RigConfig().min_views_for_intrinsics

    def expected(obs):
        out = {}
        for cam in panel.observations.cameras:
            lens = panel.info.camera(cam).factory.color
            views = [ViewGeometry(c, board_normal(board.object_points(ids), c, lens.K, lens.dist))
                     for _, (ids, c) in sorted(obs.get(cam, {}).items())]
            out[cam] = camera_needs(cam, lens.size, views, None)
        return out

    first = _observations(4, seed=5)
    panel.add_observations(first)
    window.tick()
    exp = expected(first)
    assert panel.needs_label.text().splitlines() == [n.text() for n in exp.values()]
    for cam, n in exp.items():
        assert panel.needs[cam].lens_more == n.lens_more == need - len(first[cam]) > 0
        assert f"{cam}: needs {n.lens_more} more view" in panel.needs_label.text()
    assert panel.needs_label.text().count("IR not delivered by this rig") == len(exp)

    more = _observations(30, seed=6)
    panel.add_observations(more)
    window.tick()
    both = {cam: {**first[cam], **{1000 + k: v for k, v in more[cam].items()}} for cam in first}
    exp = expected(both)
    assert panel.needs_label.text().splitlines() == [n.text() for n in exp.values()]
    assert any(n.lens_more == 0 for n in panel.needs.values())
    for cam, n in panel.needs.items():
        assert n.lens_views == len(both[cam]) and n.lens_more == max(0, need - len(both[cam]))
    panel.clear()
    window.tick()
    assert all(n.lens_more == need for n in panel.needs.values())


def test_assistant_counts_co_visible_ir_views_for_depth_to_color(window):
    """A camera that delivers IR gets "M more for depth→colour" from its co-visible IR + colour
    views (calibrate.needs); the others say their rig delivers no IR."""
    from calibrate.needs import DEPTH_TO_COLOR_MIN_VIEWS, ViewGeometry, board_normal, camera_needs
    from calibrate.targets import parse_board

    board = parse_board(CHARUCO_SPEC)
    window.show_tab("calibration")
    panel = window.calibration
    obs = _observations(12, seed=7)
    frames = sorted(set().union(*(set(v) for v in obs.values())))
    ir_frames = [f for f in frames if f in obs["cam0"]][:3]
    panel.observations.mark_ir_delivered("cam0")
    for f in frames:
        by_cam = {c: v[f] for c, v in obs.items() if f in v}
        panel.observations.add(by_cam, ir_seen={"cam0"} if f in ir_frames else ())
    panel._counts_key = None
    window.tick()
    lens = panel.info.camera("cam0").factory.color

    def geometry(fs):
        return [ViewGeometry(obs["cam0"][f][1], board_normal(board.object_points(obs["cam0"][f][0]), obs["cam0"][f][1],
                                                              lens.K, lens.dist)) for f in fs]

    exp = camera_needs("cam0", lens.size, geometry([f for f in frames if f in obs["cam0"]]), geometry(ir_frames))
    got = panel.needs["cam0"]
    assert got.ir and got.d2c_views == 3 and got.d2c_more == exp.d2c_more >= DEPTH_TO_COLOR_MIN_VIEWS - 3
    assert got.d2c_tilt_spread_deg == pytest.approx(exp.d2c_tilt_spread_deg)
    lines = panel.needs_label.text().splitlines()
    assert lines[0] == exp.text() and f"{exp.d2c_more} more for depth→colour" in lines[0]
    assert all(line.endswith("depth→colour: IR not delivered by this rig") for line in lines[1:])


def _board_image(shift_px: tuple[int, int]) -> bytes:
    from calibrate.targets import render_board

    board, _ = render_board(CHARUCO_SPEC, dpi=18)
    canvas = np.full((1080, 1920), 128, np.uint8)
    x, y = 300 + shift_px[0], 150 + shift_px[1]
    canvas[y:y + board.shape[0], x:x + board.shape[1]] = board
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(canvas, cv2.COLOR_GRAY2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return jpg.tobytes()


def _frameset(index: int, colors: dict[str, bytes]) -> FrameSet:
    depth = np.zeros((576, 640), np.uint16)
    return FrameSet(index, {cam: CameraFrame(cam, c, depth, DepthGeometry.DEPTH_CAMERA, 1000 + index, 1000 + index,
                                             0, exposure_usec=8000) for cam, c in colors.items()})


def test_live_board_detection_collects_each_new_board_instant_once(window):
    from calibrate.targets import detect, parse_board

    panel = window.calibration
    window.stream.stop()                  # this test feeds the frames itself
    window.show_tab("calibration")
    feed, watcher = window.feed, panel.watcher
    board = _board_image((0, 0))
    plain = cv2.imencode(".jpg", np.full((1080, 1920, 3), 128, np.uint8))[1].tobytes()
    moved = _board_image((400, 200))
    expected = len(detect(parse_board(CHARUCO_SPEC), cv2.imdecode(np.frombuffer(board, np.uint8), cv2.IMREAD_COLOR)))
    assert expected == 24
    views = {"cam0": board, "cam1": board, "cam2": plain, "cam3": moved}
    for i, frames in enumerate([views, views, dict(views, cam0=moved)]):
        feed.publish(_frameset(100 + i, frames))
        seq = feed.snapshot()[0]
        wait_until(lambda: watcher.analysed_seq == seq, 20, "the detector")
        window.tick()
    counts, corners, covis, instants = panel.observations.counts()
    assert instants == 2                  # the repeated frameset added nothing
    assert watcher.skipped_still == 1
    assert counts == {"cam0": 2, "cam1": 2, "cam2": 0, "cam3": 2}
    assert corners["cam1"] == 2 * expected
    assert covis[0, 3] == 2 and covis[0, 2] == 0
    assert "cam2 has not seen the board" in panel.counts_label.text()
    live = watcher.views()
    assert len(live["cam0"].ids) == expected and len(live["cam2"].ids) == 0
    assert not panel.overlays["cam0"].pixmap().isNull()


def test_live_ir_board_views_count_for_depth_to_color(window):
    """Frames with an IR image: the board found in both the colour and the IR image of a camera
    counts for its depth→colour; a camera whose frames carry no IR says so."""
    from calibrate.needs import DEPTH_TO_COLOR_MIN_VIEWS
    from calibrate.targets import render_board

    panel = window.calibration
    window.stream.stop()                  # this test feeds the frames itself
    window.show_tab("calibration")
    feed, watcher = window.feed, panel.watcher
    board_ir = np.full((576, 640), 300, np.uint16)
    pattern, _ = render_board(CHARUCO_SPEC, dpi=10)
    board_ir[60:60 + pattern.shape[0], 80:80 + pattern.shape[1]] = 300 + 12 * pattern.astype(np.uint16)
    blank_ir = np.full((576, 640), 300, np.uint16)
    for i, shift in enumerate([(0, 0), (400, 200)]):
        colour = _board_image(shift)
        fs = _frameset(200 + i, {"cam0": colour, "cam1": colour, "cam2": colour})
        fs.frames["cam0"].ir = board_ir
        fs.frames["cam1"].ir = blank_ir
        feed.publish(fs)
        seq = feed.snapshot()[0]
        wait_until(lambda: watcher.analysed_seq == seq, 20, "the detector")
        window.tick()
    obs = panel.observations
    assert obs.ir_delivered == {"cam0", "cam1"}
    assert len(obs.ir_seen["cam0"]) == 2 and not obs.ir_seen["cam1"]
    needs = panel.needs
    assert needs["cam0"].d2c_views == 2 and needs["cam0"].d2c_more >= DEPTH_TO_COLOR_MIN_VIEWS - 2
    assert needs["cam1"].ir and needs["cam1"].d2c_views == 0 and needs["cam1"].d2c_more == DEPTH_TO_COLOR_MIN_VIEWS
    assert not needs["cam2"].ir
    lines = dict(line.split(":", 1) for line in panel.needs_label.text().splitlines())
    assert f"{needs['cam0'].d2c_more} more for depth→colour" in lines["cam0"]
    assert "IR not delivered by this rig" in lines["cam2"] and "IR not delivered" not in lines["cam1"]


# ---- lights -------------------------------------------------------------------------------------

class FakePort:
    def __init__(self):
        self.writes: list[bytes] = []
        self.closed = False

    def write(self, data: bytes) -> int:
        self.writes.append(bytes(data))
        return len(data)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.closed = True


def test_lights_sliders_and_blackout_send_dmx_frames(qapp):
    from gui.lights_panel import LightsPanel

    port = FakePort()
    opened = []
    panel = LightsPanel("fake0", panels=4, opener=lambda p, **kw: opened.append((p, kw)) or port)
    assert opened[0][0] == "fake0" and panel.sliders[1].isEnabled()
    panel.sliders[2].setValue(50)
    panel.sliders[4].setValue(80)
    panel.flush()
    levels = bytearray(24)
    levels[1], levels[3] = 128, 204
    assert port.writes == [dmx_frame(levels)]           # two moves, one frame
    assert panel.value_labels[4].text() == "80 %"
    panel.blackout()
    assert port.writes[-1] == dmx_frame(bytes(24))
    assert all(s.value() == 0 for s in panel.sliders.values())
    panel.close_port()
    assert port.closed


def test_lights_without_a_controller_say_why(qapp, tmp_path):
    from gui.lights_panel import LightsPanel

    panel = LightsPanel(str(tmp_path / "ttyUSB9"), panels=2)
    assert "no such port" in panel.status_label.text()
    assert not panel.sliders[1].isEnabled() and not panel.blackout_button.isEnabled()


# ---- session browser ----------------------------------------------------------------------------

def test_browser_shows_frames_journal_drops_and_calibration(window, sim_capture, tmp_path):
    browser = window.browser
    assert browser.open(sim_capture)
    assert browser.frames == [1, 2] and not browser.from_spool
    browser.scrub_to(2)
    src = open_session(sim_capture)
    assert browser.shown_frame == 2
    expected = cv2.resize(src.read_rgb("cam1", 2), browser.last_images["cam1"].shape[1::-1], interpolation=cv2.INTER_AREA)
    assert np.array_equal(browser.last_images["cam1"], expected)
    assert "cam0: serial " in browser.calibration_text.toPlainText()

    dropped = tmp_path / "with_drops"
    record(ReplayRig(sim_capture, length=6, faults=[Drop("cam2", (3,))]), dropped, seconds=6 / 30, progress=False)
    assert not browser.open(tmp_path / "missing")
    assert "Cannot open" in browser.summary_label.text()
    assert browser.open(dropped)
    assert browser.from_spool and browser.frames == [1, 2, 3, 4, 5, 6]
    assert browser.journal_table.rowCount() == 6
    assert browser.journal_table.item(2, 1).text() == "incomplete"
    assert browser.journal_table.item(2, 2).text().startswith("cam2: dropped")
    assert "missing camera-frames: cam2 1" in browser.journal_label.text()
    browser.problems_only.setChecked(True)
    assert browser.journal_table.rowCount() == 1
    browser.scrub_to(3)
    assert set(browser.last_images) == {"cam0", "cam1", "cam3"}          # cam2 dropped frameset 3
    assert "from factory" in browser.calibration_text.toPlainText()


# ---- end to end on rendered frames --------------------------------------------------------------

@pytest.mark.slow
def test_calibration_assistant_on_a_rendered_charuco_sequence(qapp, sim_capture, tmp_path_factory):
    """The live path: a rendered ChArUco sequence replayed as the rig, the board detected in
    every frameset, calibrated, against the simulator's truth. 24 framesets: the sequence
    shows the board to each neighbouring pair every 8 framesets, and a pair needs 3."""
    from sim.make import make_session

    seq = tmp_path_factory.mktemp("charuco") / "lab_charuco"
    make_session(seq, sequence="charuco", frames=24, seed=0, progress=False)
    config = GuiConfig(rig="sim", source=seq, session_root=tmp_path_factory.mktemp("gui") / "sessions")
    w = MainWindow(config, make_rig(config))
    try:
        w.show_tab("calibration")
        panel = w.calibration
        wait_until(lambda: panel.observations.counts()[3] >= 24, 300, "every board instant")
        job = panel.calibrate()
        wait_until(lambda: not job.running, 300, "the calibration")
        st = job.snapshot()
        assert st.phase == "done", st.error
        for cam, e in calibration_errors(Path(st.written["calibration"]), seq).items():
            assert e["rotation_deg"] < 0.2 and e["translation_mm"] < 10, (cam, e)
    finally:
        w.close()
