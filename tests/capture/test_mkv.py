"""MKV import: the real Azure Kinect recording in ../shared, and the grouping of captures."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.camera import FactoryCalibration, Intrinsics
from capture.mkv import MkvCapture, import_mkv, kinect_calibration, read_mkv
from capture.register import register_depth
from capture.session import open_session

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "azure_kinect"
needs_real = pytest.mark.skipif(not (REAL / "recording.mkv").is_file(),
                                reason="../shared/data/real/azure_kinect is absent")


# ---- calibration: the SDK's mode rules, restated independently ------------------------------

@needs_real
def test_calibration_follows_the_sdk_mode_rules():
    raw = json.loads((REAL / "calibration.json").read_text())
    cams = {c["Location"]: c for c in raw["CalibrationInformation"]["Cameras"]}
    pc = cams["CALIBRATION_CameraLocationPV0"]["Intrinsics"]["ModelParameters"]
    pd = cams["CALIBRATION_CameraLocationD0"]["Intrinsics"]["ModelParameters"]
    f = kinect_calibration(raw, "720P", "NFOV_UNBINNED")

    # 720P: the 4096×3072 sensor scaled by 1280/4096 after cropping (3072 − 4096·9/16)/2 rows;
    # 0-cornered normalised values → pixel centres at integers (−0.5).
    s, crop = 1280 / 4096, (3072 - 4096 * 9 / 16) / 2
    assert f.color.size == (1280, 720)
    np.testing.assert_allclose(f.color.K, [[pc[2] * 4096 * s, 0, pc[0] * 4096 * s - 0.5],
                                           [0, pc[3] * 3072 * s, (pc[1] * 3072 - crop) * s - 0.5],
                                           [0, 0, 1]], rtol=1e-12)
    # NFOV unbinned: a 640×576 window at (192, 180) of the 1024×1024 sensor (the SDK's table).
    assert f.depth.size == (640, 576)
    np.testing.assert_allclose(f.depth.K, [[pd[2] * 1024, 0, pd[0] * 1024 - 192 - 0.5],
                                           [0, pd[3] * 1024, pd[1] * 1024 - 180 - 0.5],
                                           [0, 0, 1]], rtol=1e-12)
    # Stored cx,cy,fx,fy,k1..k6,codx,cody,p2,p1 → OpenCV k1,k2,p1,p2,k3,k4,k5,k6.
    np.testing.assert_array_equal(f.color.dist, [pc[4], pc[5], pc[13], pc[12], pc[6], pc[7], pc[8], pc[9]])
    # Depth is the reference camera (identity Rt); the colour camera sits ~32 mm to its side.
    rt = cams["CALIBRATION_CameraLocationPV0"]["Rt"]
    np.testing.assert_allclose(f.depth_to_color[:3, :3], np.reshape(rt["Rotation"], (3, 3)))
    np.testing.assert_allclose(f.depth_to_color[:3, 3], rt["Translation"])
    assert 0.030 < np.linalg.norm(f.depth_to_color[:3, 3]) < 0.035


# ---- the real recording ---------------------------------------------------------------------

def _depth_edges(depth: np.ndarray, jump_mm: float = 100.0) -> np.ndarray:
    """Both sides of every depth discontinuity of the registered depth. Registration leaves
    the cells across an edge empty, so small holes are first filled with the farther depth
    around them; a pixel is an edge where a 4-neighbour differs by > max(100 mm, 5 %)."""
    filled = depth.copy()
    far = cv2.dilate(depth, np.ones((7, 7), np.uint8))
    filled[depth == 0] = far[depth == 0]
    f = filled.astype(np.int32)
    edges = np.zeros(depth.shape, bool)
    for shift in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = np.roll(f, shift, axis=(0, 1))
        edges |= (f > 0) & (nb > 0) & (np.abs(nb - f) > np.maximum(jump_mm, 0.05 * np.minimum(f, nb)))
    edges[[0, -1], :] = edges[:, [0, -1]] = False
    return edges


def _distance_surface(dist_to_colour_edge: np.ndarray, edges: np.ndarray, r: int = 10) -> np.ndarray:
    """Mean distance (px) from the depth edges, shifted by (dy, dx) ∈ [−r, r]², to the nearest
    colour edge; entry [dy + r, dx + r]."""
    h, w = dist_to_colour_edge.shape
    ys, xs = np.nonzero(edges)
    out = np.empty((2 * r + 1, 2 * r + 1))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out[dy + r, dx + r] = dist_to_colour_edge[np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)].mean()
    return out


@needs_real
def test_import_real_recording(tmp_path):
    out = import_mkv([REAL / "recording.mkv"], tmp_path / "kinect", workers=1, progress=False)
    s = open_session(out)
    assert s.manifest["state"] == "finalized" and s.rig.backend == "mkv"
    assert (s.rig.color_resolution, s.rig.color_format, s.rig.depth_mode) == ("720P", "MJPG", "NFOV_UNBINNED")
    assert s.rig.fps == 5.0 and s.rig.cameras[0].serial == "001514394512"
    (rec,) = s.journal()
    cam = rec["cameras"]["cam0"]
    # Device µs = packet pts + K4A_START_OFFSET_NS / 1000 (463945 + 336277).
    assert cam["color_timestamp_usec"] == cam["depth_timestamp_usec"] == 800222

    # The spool holds the sensor's own bytes: colour = the MJPEG packet, depth = uint16 mm.
    color, depth = s.read_spool("cam0", 1)
    assert color == (REAL / "color_0000.jpg").read_bytes()
    ref_depth = cv2.imread(str(REAL / "depth_0000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and np.array_equal(depth, ref_depth)

    # Registered depth lines up with the undistorted colour image: the depth discontinuities
    # lie on colour (Canny) edges, better than when shifted 10 px any way, and the shift that
    # fits best is within 3 px of none.
    rgb, reg = s.read_rgb("cam0", 1), s.read_depth("cam0", 1)
    assert rgb.shape[:2] == reg.shape == (720, 1280) and (reg > 0).mean() > 0.4
    grey = cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY), (0, 0), 2)
    colour_edges = cv2.Canny(grey, 10, 30) > 0
    dist = cv2.distanceTransform((~colour_edges).astype(np.uint8), cv2.DIST_L2, 5)
    edges = _depth_edges(reg)
    assert edges.sum() > 500
    surf = _distance_surface(dist, edges)
    at_zero = surf[10, 10]
    ring = np.concatenate([surf[0], surf[-1], surf[1:-1, 0], surf[1:-1, -1]])
    best = np.unravel_index(np.argmin(surf), surf.shape)
    print(f"depth edges {edges.sum()} px, colour edge density {colour_edges.mean():.3f}; mean distance "
          f"to a colour edge {at_zero:.2f} px aligned, {ring.min():.2f}–{ring.max():.2f} px shifted by 10 px, "
          f"best shift (dx, dy) = ({best[1] - 10}, {best[0] - 10}) at {surf.min():.2f} px")
    assert at_zero < 4.5
    assert at_zero < 0.75 * ring.min()
    assert max(abs(best[0] - 10), abs(best[1] - 10)) <= 3

    # Power of the check: with the depth crop the brief's "centred crop" would give (224 rows
    # instead of the SDK's 180), the same measure is far off.
    f = s.rig.cameras[0].factory
    K = f.depth.K.copy()
    K[1, 2] -= 224 - 180
    wrong = FactoryCalibration(f.color, Intrinsics(640, 576, K, f.depth.dist), f.depth_to_color)
    opt = s.cameras["cam0"].optimal
    wrong_reg = register_depth(depth, wrong, opt.K, opt.size)
    wrong_zero = _distance_surface(dist, _depth_edges(wrong_reg), r=0)[0, 0]
    print(f"with a centred depth crop: {wrong_zero:.2f} px")
    assert wrong_zero > 3 * at_zero


# ---- several captures, several devices ------------------------------------------------------

@needs_real
def test_several_captures_and_devices_are_grouped_by_device_time(tmp_path, monkeypatch):
    """Two devices, three captures each on the device clock, one capture of the second device
    lost and one with colour only: every capture is imported, framesets line up by device
    time, the gaps are journaled with why."""
    from capture import mkv

    base = read_mkv(REAL / "recording.mkv")
    cap = base.captures[0]
    period = 1e6 / base.fps

    def rec(serial, times, *, drop=(), colour_only=()):
        caps = []
        for i, t in enumerate(times):
            if i in drop:
                continue
            caps.append(MkvCapture(cap.color, None if i in colour_only else cap.depth, t,
                                   None if i in colour_only else t))
        r = mkv.MkvRecording(**{**base.__dict__, "serial": serial, "captures": caps})
        return r

    t0 = 1_000_000
    a = rec("A1", [t0 + round(i * period) for i in range(3)])
    b = rec("B2", [t0 + 150 + round(i * period) for i in range(3)], drop=(1,), colour_only=(2,))
    recs = {"a.mkv": a, "b.mkv": b}
    monkeypatch.setattr(mkv, "read_mkv", lambda p: recs[Path(p).name])
    out = import_mkv([tmp_path / "a.mkv", tmp_path / "b.mkv"], tmp_path / "rig", finalize=False,
                     progress=False)

    s = open_session(out)
    assert [c.serial for c in s.rig.cameras] == ["A1", "B2"]
    j = s.journal()
    assert [r["index"] for r in j] == [1, 2, 3]
    assert [sorted(r["cameras"]) for r in j] == [["cam0", "cam1"], ["cam0"], ["cam0", "cam1"]]
    assert "no capture within" in j[1]["missing"]["cam1"]
    assert j[2]["cameras"]["cam1"]["error"] == "no depth image"
    assert j[0]["cameras"]["cam1"]["color_timestamp_usec"] - j[0]["cameras"]["cam0"]["color_timestamp_usec"] == 150
    assert s.manifest["capture"]["files"][1]["captures"] == 2


# ---- IR -------------------------------------------------------------------------------------

def _ir_track_by_ffmpeg(path: Path) -> np.ndarray:
    """The recording's first IR image as FFmpeg's rawvideo decoder reads it (gray16be →
    native), a path independent of the importer's byte handling."""
    import av
    with av.open(str(path)) as c:
        (ir_s,) = [s for s in c.streams.video if "K4A_IR_TRACK" in s.metadata]
        return next(iter(c.decode(ir_s))).to_ndarray()


@needs_real
def test_the_real_recordings_ir_track_is_kept(tmp_path):
    out = import_mkv([REAL / "recording.mkv"], tmp_path / "kinect", finalize=False, progress=False)
    s = open_session(out)
    (rec,) = s.journal()
    assert rec["cameras"]["cam0"]["files"]["ir"] == "spool/cam0/1_ir.npy"
    assert s.manifest["capture"]["ir"] is True
    ir = s.read_spool_ir("cam0", 1)
    _, depth = s.read_spool("cam0", 1)
    assert ir.dtype == np.uint16 and ir.shape == depth.shape == (576, 640)
    np.testing.assert_array_equal(ir, _ir_track_by_ffmpeg(REAL / "recording.mkv"))
    # What an Azure Kinect's IR and depth say of each other: a saturated IR pixel has no depth,
    # and every pixel with depth saw some IR.
    saturated = ir == 65535
    assert saturated.sum() > 1000 and not depth[saturated].any()
    assert (ir[depth > 0] > 0).all()


@needs_real
def test_a_recording_without_an_ir_track_imports_without_ir(tmp_path, monkeypatch):
    from capture import mkv
    base = read_mkv(REAL / "recording.mkv")
    assert base.captures[0].ir is not None
    no_ir = mkv.MkvRecording(**{**base.__dict__, "captures": [
        MkvCapture(c.color, c.depth, c.color_timestamp_usec, c.depth_timestamp_usec, c.error) for c in base.captures]})
    monkeypatch.setattr(mkv, "read_mkv", lambda p: no_ir)
    out = import_mkv([tmp_path / "x.mkv"], tmp_path / "s", finalize=False, progress=False)
    s = open_session(out)
    assert set(s.journal()[0]["cameras"]["cam0"]["files"]) == {"color", "depth"}
    assert s.manifest["capture"]["ir"] is False and s.read_spool_ir("cam0", 1) is None
