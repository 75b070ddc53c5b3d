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
