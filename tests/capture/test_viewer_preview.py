"""The recorder's live 3D preview (``capture.preview``): its cloud, made from the raw frames
(MJPEG colour, depth in the depth camera's geometry), lies on the surface finalize registers at
full size and has its colours; it takes framesets only when due and free; the recorder runs
with it; a port in use stops ``record`` before anything is recorded."""
from __future__ import annotations

import json
import socket

import numpy as np
import pytest
from scipy.spatial import cKDTree

from capture.cli import main as capture_main
from capture.device import CameraFrame, DepthGeometry, FrameSet
from capture.preview import LivePreview, PreviewError, PreviewServer, preview_cloud, preview_frames, small_camera
from capture.session import open_session
from process.ptcl import backproject
from process.scene import View


@pytest.fixture(scope="module")
def small_sim(tmp_path_factory):
    """A one-frameset synthetic capture at 1/5 size (spool and its finalized rgbd/)."""
    from sim.make import make_session
    out = tmp_path_factory.mktemp("preview") / "sim"
    make_session(out, frames=1, seed=0, progress=False, scale=0.2, workers=1)
    return out


def _frameset(s, n: int = 1) -> FrameSet:
    frames = {}
    for cam in s.camera_names:
        color, depth = s.read_spool(cam, n)
        frames[cam] = CameraFrame(cam, color, depth, DepthGeometry.DEPTH_CAMERA, 0, 0, 0)
    return FrameSet(n - 1, frames)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_preview_cloud_lies_on_the_finalized_surface_with_its_colours(small_sim):
    s = open_session(small_sim)
    fs = _frameset(s)
    K = s.rgbd_intrinsics()
    for cam in s.camera_names:
        # Identity pose: the preview's points in the colour camera, as finalize's registered depth.
        one = preview_frames(FrameSet(0, {cam: fs.frames[cam]}), 4)
        pts, cols = preview_cloud(one, s.rig, {}, {cam: small_camera(s.rig.camera(cam).factory, 4)})
        view = View(cam, 1, s.read_rgb(cam, 1), s.read_depth(cam, 1), K[cam], np.eye(4))
        ref, ref_bgr = backproject(view)
        # Every 4th raw depth pixel each way, less those outside the colour camera's view.
        assert len(pts) > 0.5 * np.count_nonzero(fs.frames[cam].depth[::4, ::4])
        d, i = cKDTree(ref).query(pts)
        # The reference samples the surface every ~1.3 cm here (384 px wide at ~4 m); a tenth of the
        # raw points are seen by the depth camera only (occluded from colour) or fly at edges.
        assert np.median(d) < 0.02 and np.percentile(d, 75) < 0.04, f"{cam}: {np.percentile(d, [50, 75])}"
        near = d < 0.01
        diff = np.abs(cols[near].astype(int) - ref_bgr[i[near]][:, ::-1].astype(int))
        assert np.median(diff) < 20, f"{cam}: colours off by a median {np.median(diff)}"


def test_preview_takes_framesets_only_when_due_and_draws_them(small_sim):
    s = open_session(small_sim)
    poses = {c: np.eye(4) for c in s.camera_names}
    port = _free_port()
    p = LivePreview(s.rig, port, poses, rate_hz=0.001)
    try:
        fs = _frameset(s)
        assert p.offer(fs) is True
        assert p.offer(fs) is False          # not due again for 1000 s
        p.wait()
    finally:
        p.close()
    rep = p.summary()
    assert rep["sent"] == 1 and rep["skipped_rate"] == 1 and rep["errors"] == [] and rep["offered"] == 2
    assert rep["url"] == f"http://127.0.0.1:{port}/"


def test_record_with_preview_records_every_frameset(small_sim, tmp_path, capsys):
    port = _free_port()
    rec = tmp_path / "rec"
    assert capture_main(["record", "--rig", "sim", "--source", str(small_sim), "--session", str(rec),
                         "--seconds", "0.5", "--preview-port", str(port), "--quiet"]) == 0
    out = capsys.readouterr().out
    rep = json.loads(out[out.index("{"): out.rindex("}") + 1])
    assert rep["framesets"] == 15 and rep["complete"] == 15
    assert rep["preview"]["sent"] >= 1 and rep["preview"]["errors"] == []
    assert rep["preview"]["offered"] == 15


def test_record_preview_port_in_use_is_one_line_and_records_nothing(small_sim, tmp_path, capsys):
    rec = tmp_path / "rec"
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        with pytest.raises(PreviewError, match=f"port {port} on 127.0.0.1 is in use"):
            PreviewServer(port)
        assert capture_main(["record", "--rig", "sim", "--source", str(small_sim), "--session", str(rec),
                             "--seconds", "0.5", "--preview-port", str(port), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"port {port}" in err[0] and "in use" in err[0]
    assert not rec.exists()


@pytest.fixture(scope="module")
def posed_sim(small_sim, tmp_path_factory):
    """``small_sim`` with its cameras' true poses in its own camera_pose/ (as a calibrated
    session has them), so the viewer can place them."""
    import shutil
    root = tmp_path_factory.mktemp("posed") / "sim"
    shutil.copytree(small_sim, root)
    shutil.copytree(root / "ground_truth" / "camera_pose", root / "camera_pose")
    return root


@pytest.fixture
def window(small_sim, tmp_path):
    import os
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    from PyQt6.QtWidgets import QApplication
    from gui.app import GuiConfig, MainWindow, make_rig
    app = QApplication.instance() or QApplication(["test-viewer"])
    config = GuiConfig(rig="sim", source=small_sim, session_root=tmp_path / "sessions", tab="sessions")
    rig = make_rig(config)
    rig.open()
    w = MainWindow(config, rig)
    yield app, w
    w.shutdown()


def _pump(app, pred, timeout_s: float, what: str) -> None:
    import time
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        app.processEvents()
        time.sleep(0.02)


def test_gui_live_tab_streams_the_preview(window):
    app, w = window
    port = _free_port()
    p = w.start_preview(port)
    assert p is not None and "starting" in w.preview_label.text()
    _pump(app, lambda: (w.tick(), p._done.value >= 1)[1], 60, "the first preview cloud")
    assert f"http://127.0.0.1:{port}/" in w.preview_label.text()
    w.stop_preview()
    assert p.summary()["sent"] >= 1 and p.summary()["errors"] == []


def test_gui_live_tab_preview_port_in_use_is_said(window):
    app, w = window
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        assert w.start_preview(port) is None
    assert f"port {port}" in w.preview_label.text() and "in use" in w.preview_label.text()
    assert not w.preview_check.isChecked()


def test_session_browser_opens_the_session_in_the_viewer(window, posed_sim):
    import urllib.request
    app, w = window
    b = w.browser
    b.open_browser = False
    assert b.open(posed_sim) and b.view_button.isEnabled()
    b.open_in_viewer()
    _pump(app, lambda: b.viewer.ready.is_set() and "3D viewer:" in b.viewer_label.text(), 90, "the viewer to serve")
    url = b.viewer.url
    assert url == f"http://127.0.0.1:{b.viewer.port}/"
    with urllib.request.urlopen(url, timeout=10) as r:
        assert r.status == 200 and b"<html" in r.read().lower()
    proc = b.viewer.proc
    b.close_viewer()
    assert proc.poll() is not None and b.viewer_label.text() == ""


def test_session_browser_says_why_the_viewer_did_not_start(window, small_sim):
    app, w = window
    b = w.browser
    b.open_browser = False
    assert b.open(small_sim)               # no poses: the viewer refuses, with why
    b.open_in_viewer()
    _pump(app, lambda: b.viewer.ready.is_set() and "did not start" in b.viewer_label.text(), 90, "the viewer's error")
    assert "world_to_camera" in b.viewer_label.text()
    b.close_viewer()
