"""``station-align detect`` and align/tags.py: the reference detector's published output, real
photos with known intrinsics and tag size, renders with known corners and poses, and the CLI's
errors."""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from align.cli import main
from align.tags import (APRILTAG_PIXEL_OFFSET_PX, DetectorConfig, TagDetection, detect_tags, opencv_corners,
                        tag_object_points, tag_pose)

APRILTAG = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "apriltag"
APRILROBOTICS = APRILTAG / "aprilrobotics"
PUPIL = APRILTAG / "pupil_labs"
needs_aprilrobotics = pytest.mark.skipif(not APRILROBOTICS.is_dir(), reason=f"{APRILROBOTICS} is absent")
needs_pupil = pytest.mark.skipif(not PUPIL.is_dir(), reason=f"{PUPIL} is absent")

# Intrinsics and tag size published with the pupil_labs images (../shared/README.md).
PUPIL_TAG_SIZE_M = 0.065
PUPIL_ROTATION_K = [[329.873, 0, 528], [0, 332.946, 396], [0, 0, 1]]
PUPIL_MULTIPLE_K = [[338.563, 0, 336.455], [0, 338.939, 230.487], [0, 0, 1]]
PUPIL_MULTIPLE_IDS = {22, 24, 58, 85, 144, 198}
PUPIL_ROTATION_DISTANCE_M = 0.2

# Reference reproduction. The .txt files were written by the C library's own test, which
# compares with 0.1 px (AprilRobotics test_detection.c) on images decoded by its own JPEG
# decoder (pjpeg). OpenCV's libjpeg decodes a few pixels differently; measured against the .txt,
# 40 of the 46 matched tags agree to within 0.003 px (the file has 4 decimals; median 0.0006 px)
# and 6 move by 0.01-0.14 px. 0.2 px admits the decoder's effect and nothing else: a pixel-convention slip is
# 0.7 px, a change of corner order a whole tag side (≥ 12 px here). The median bound catches a
# systematic change that stays under 0.2 px.
REFERENCE_TOL_PX = 0.2
REFERENCE_MEDIAN_TOL_PX = 0.01
# The one tag the reference finds and OpenCV's decoding loses: ~12 px wide, in this image and box.
REFERENCE_KNOWN_MISS = ("34085369442_304b6bafd9_c", (696.0, 708.7), (107.8, 121.3))


def _read_reference(path: Path) -> list[tuple[int, np.ndarray]]:
    """``id, (x y) (x y) (x y) (x y)`` per line → [(id, (4, 2) corners)]."""
    out = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        nums = re.findall(r"-?\d+(?:\.\d+)?", line)
        assert len(nums) == 9, line
        out.append((int(nums[0]), np.array(nums[1:], float).reshape(4, 2)))
    return out


def _detect(tmp_path: Path, *args: str) -> dict:
    out = tmp_path / "tags.json"
    assert main(["detect", *args, "--out", str(out)]) == 0
    return json.loads(out.read_text())


def _by_name(doc: dict) -> dict[str, list[dict]]:
    return {Path(p).stem: dets for p, dets in doc["images"].items()}


def _write_K(tmp_path: Path, K, name: str) -> Path:
    p = tmp_path / name
    p.write_text(json.dumps({"K": K}))
    return p


# --- (a) the reference detector's published output --------------------------------------------

@needs_aprilrobotics
def test_reproduces_the_reference_detections(tmp_path):
    doc = _detect(tmp_path, "--images", str(APRILROBOTICS / "*.jpg"), "--quad-decimate", "1", "--no-refine-edges")
    assert doc["detector"]["quad_decimate"] == 1 and doc["detector"]["refine_edges"] is False
    found = _by_name(doc)
    expected_files = sorted(APRILROBOTICS.glob("*.txt"))
    assert sorted(found) == [p.stem for p in expected_files]
    diffs, misses = [], []
    for txt in expected_files:
        exp, dets = _read_reference(txt), found[txt.stem]
        # Hungarian assignment on the worst-corner distance, same id only.
        cost = np.full((len(exp), len(dets)), 1e9)
        for i, (eid, ec) in enumerate(exp):
            for j, d in enumerate(dets):
                if d["id"] == eid:
                    cost[i, j] = np.linalg.norm(np.array(d["corners_px"]) - ec, axis=1).max()
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] <= REFERENCE_TOL_PX
        diffs += list(cost[rows, cols][ok])
        matched_det = set(cols[ok])
        assert len(matched_det) == len(dets), f"{txt.stem}: detections the reference does not have"
        misses += [(txt.stem, exp[i][1]) for i in sorted(set(range(len(exp))) - set(rows[ok]))]
    assert len(misses) <= 1
    for name, corners in misses:
        stem, (x0, x1), (y0, y1) = REFERENCE_KNOWN_MISS
        assert name == stem
        assert (corners[:, 0] >= x0).all() and (corners[:, 0] <= x1).all()
        assert (corners[:, 1] >= y0).all() and (corners[:, 1] <= y1).all()
    assert np.median(diffs) < REFERENCE_MEDIAN_TOL_PX


# --- (b) real photos with known intrinsics and tag size ------------------------------------------

def _rotation_images() -> dict[int, Path]:
    out = {}
    for p in PUPIL.glob("test_image_rotation_*.png"):
        out[int(p.stem.rsplit("_", 1)[1])] = p
    return dict(sorted(out.items()))


@needs_pupil
def test_pupil_rotation_poses(tmp_path):
    images = _rotation_images()
    assert len(images) == 15
    K = _write_K(tmp_path, PUPIL_ROTATION_K, "rotation_intrinsics.json")
    doc = _detect(tmp_path, "--images", *map(str, images.values()), "--intrinsics", str(K),
                  "--tag-size", str(PUPIL_TAG_SIZE_M))
    found = _by_name(doc)
    R_of, yaw_deg = {}, {}
    for deg, path in images.items():
        (tag,) = found[path.stem]
        T = np.array(tag["camera_from_tag"])
        R, t = T[:3, :3], T[:3, 3]
        R_of[deg] = R
        # "~0.2 m" (README); measured 0.205-0.215 m.
        assert abs(np.linalg.norm(t) - PUPIL_ROTATION_DISTANCE_M) < 0.02, (deg, t)
        # The tag stands upright on its stand: its y axis (down as printed) points down in the
        # image and its x axis to the right (cos of the turn: 0.32 at ±70 deg), which checks
        # tag_object_points' frame on a real print; the frame turned by 180 deg gives -0.96, < 0.
        assert R[1, 1] > 0.8 and R[0, 0] > 0, (deg, R)
        # Rotation about the camera's y axis (OpenCV frame: x right, y down, z forward, right-handed)
        # of the tag's normal (its z axis, into the tag, +z when it faces the camera squarely).
        yaw_deg[deg] = np.degrees(np.arctan2(R[0, 2], R[2, 2]))
        # The sign independently of the pose: a positive rotation about y-down brings the tag's
        # right edge nearer, so for deg < 0 the right edge is the longer one in the image.
        c = np.array(tag["corners_px"])             # bottom-left, bottom-right, top-right, top-left
        left, right = np.linalg.norm(c[3] - c[0]), np.linalg.norm(c[2] - c[1])
        if abs(deg) >= 20:
            assert (right > left) == (deg < 0), (deg, left, right)
    # The README's "rotated by about -deg about the camera's y axis" holds in that frame (in a
    # y-up frame it would read +deg). Measured: yaw + deg = -2.3..+4.6 deg for |deg| ≥ 20, mean
    # +1.9 (the stand's zero is a little off the camera's axis); facing the camera a planar pose is
    # weakly determined and these corners fit a square worse (reprojection RMS 1.4-1.6 px at
    # deg = -10..10, 0.3-0.9 px elsewhere): -3.5, +1.9, +7.2 deg at -10, 0, 10.
    for deg, yaw in yaw_deg.items():
        assert abs(yaw + deg) < (6.0 if abs(deg) >= 20 else 9.0), (deg, yaw)
    yaws = [yaw_deg[d] for d in images]
    assert all(a > b for a, b in zip(yaws, yaws[1:]))     # one way round, as the turntable turns
    # From -70 to +70 the tag turns by 140 deg about the turntable's axis (measured 138.1). The
    # camera looks down at it, so that axis is the camera's y tilted towards z (measured 15.4 deg).
    rvec = cv2.Rodrigues(R_of[70] @ R_of[-70].T)[0].ravel()
    angle_deg = np.degrees(np.linalg.norm(rvec))
    axis = rvec / np.linalg.norm(rvec)
    assert abs(angle_deg - 140) < 4, angle_deg
    assert np.degrees(np.arccos(-axis[1])) < 25, axis          # about -y: -deg, as above


@needs_pupil
def test_pupil_multiple_ids(tmp_path):
    images = sorted(PUPIL.glob("test_image_multiple_*.png"))
    assert len(images) == 10
    K = _write_K(tmp_path, PUPIL_MULTIPLE_K, "multiple_intrinsics.json")
    doc = _detect(tmp_path, "--images", str(PUPIL / "test_image_multiple_*.png"), "--intrinsics", str(K),
                  "--tag-size", str(PUPIL_TAG_SIZE_M))
    found = _by_name(doc)
    assert sorted(found) == [p.stem for p in images]
    seen = set()
    for name, dets in found.items():
        ids = [d["id"] for d in dets]
        # Each photo shows some of the six (the others are out of frame or hidden by the stands).
        assert len(ids) == len(set(ids)) and set(ids) <= PUPIL_MULTIPLE_IDS, (name, ids)
        assert all(d["hamming"] == 0 for d in dets)
        assert all(np.array(d["camera_from_tag"])[2, 3] > 0 for d in dets)      # in front of the camera
        seen |= set(ids)
    assert seen == PUPIL_MULTIPLE_IDS


# --- (c) renders with known corners and poses --------------------------------------------------

CELL_PX = 32            # marker cell in the source image
SUPERSAMPLE = 4         # render at 4× and box-filter down: area-sampled edges, no aliasing bias
LENS_BLUR_PX = 0.8      # a sharp lens's point spread (σ), so edges are not unrealistically hard


def _official_marker(tag_id: int) -> np.ndarray:
    """The AprilTag project's image of the tag (apriltag-imgs, the family's code bits), 8 cells of
    CELL_PX: OpenCV's DICT_APRILTAG_36h11 image turned by 180° (cf. opencv/opencv#28823; the
    upright real tag in test_pupil_rotation_poses gives the same order and frame)."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return np.rot90(cv2.aruco.generateImageMarker(d, tag_id, 8 * CELL_PX, borderBits=1), 2).copy()


def _marker_corners(marker: np.ndarray) -> np.ndarray:
    """The black square's outer corners in marker pixels (OpenCV convention): TL, TR, BR, BL."""
    s = marker.shape[0] - 0.5
    return np.array([[-0.5, -0.5], [s, -0.5], [s, s], [-0.5, s]])


def _render(marker: np.ndarray, H: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    """The marker on a white page, mapped by H (marker pixel → image pixel, both OpenCV
    convention) into a grey image."""
    pad = 2 * CELL_PX
    page = cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    f = SUPERSAMPLE
    # image pixel u ↔ supersampled pixel f·u + (f-1)/2 (INTER_AREA averages f×f blocks).
    A = np.array([[f, 0, (f - 1) / 2], [0, f, (f - 1) / 2], [0, 0, 1.0]])
    P = np.array([[1, 0, -pad], [0, 1, -pad], [0, 0, 1.0]])
    w, h = size_px
    big = cv2.warpPerspective(page, A @ H @ P, (w * f, h * f), flags=cv2.INTER_LINEAR, borderValue=255)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(img, (0, 0), LENS_BLUR_PX)


def _apply(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.c_[p, np.ones(len(p))] @ H.T
    return q[:, :2] / q[:, 2:]


@pytest.mark.parametrize("quarter_turns", [0, 1, 2, 3])
def test_corner_order_and_pixel_convention_on_a_render(quarter_turns):
    marker = _official_marker(11 + quarter_turns)
    src = _marker_corners(marker)
    # A perspective view of the tag, turned in the image by quarter_turns × 90° (+ 17° more).
    quad = np.array([[230.0, 140.0], [440.0, 175.0], [425.0, 370.0], [205.0, 340.0]])
    c = quad.mean(0)
    a = np.radians(90 * quarter_turns + 17)
    quad = (quad - c) @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]]) + c
    H = cv2.getPerspectiveTransform(src.astype(np.float32), quad.astype(np.float32)).astype(np.float64)
    (tag,) = detect_tags(_render(marker, H, (640, 480)))
    assert tag.id == 11 + quarter_turns and tag.hamming == 0
    # The order follows the tag, not the image: bottom-left, bottom-right, top-right, top-left
    # of the tag as printed, wherever those are in the image.
    truth_px = _apply(H, src[[3, 2, 1, 0]])
    err_px = np.linalg.norm(opencv_corners(tag) - truth_px, axis=1)
    assert err_px.max() < 0.1, err_px
    # The detector's own convention is the OpenCV one shifted by +0.5 px in x and y.
    offset_px = (tag.corners_px - truth_px).mean(0)
    assert np.allclose(offset_px, APRILTAG_PIXEL_OFFSET_PX, atol=0.05), offset_px


def test_opencv_marker_images_are_the_official_ones_turned():
    """On OpenCV's own image of the tag (what sim/textures.py puts in the scene) the order
    reads top-right, top-left, bottom-left, bottom-right of that image."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    marker = cv2.aruco.generateImageMarker(d, 5, 8 * CELL_PX, borderBits=1)
    src = _marker_corners(marker)
    H = np.array([[0.9, 0.05, 150.0], [-0.04, 0.85, 110.0], [0.0, 0.0, 1.0]])
    (tag,) = detect_tags(_render(marker, H, (640, 480)))
    assert tag.id == 5
    assert np.linalg.norm(opencv_corners(tag) - _apply(H, src[[1, 0, 3, 2]]), axis=1).max() < 0.1


def test_tag_pose_recovers_a_rendered_pose():
    K = np.array([[800.0, 0, 479.5], [0, 800.0, 359.5], [0, 0, 1]])
    size_m = 0.16
    R_true = cv2.Rodrigues(np.array([0.35, -0.55, 0.25]))[0]
    t_true = np.array([0.06, -0.04, 0.9])
    marker = _official_marker(42)
    n = marker.shape[0]
    # Marker pixel (x, y) → tag point ((x + 0.5)/n − 1/2, (y + 0.5)/n − 1/2)·size, z = 0: the frame
    # tag_object_points documents (x right, y down as printed); then the pinhole camera.
    M = np.array([[size_m / n, 0, (0.5 / n - 0.5) * size_m], [0, size_m / n, (0.5 / n - 0.5) * size_m], [0, 0, 1]])
    H = K @ np.c_[R_true[:, :2], t_true] @ M
    (tag,) = detect_tags(_render(marker, H, (960, 720)), K=K, tag_size_m=size_m)
    assert tag.id == 42
    T = tag.tag_to_camera
    # Measured 0.03 deg and 0.2 mm (tag 113-147 px, tilted 37 deg); the bounds leave room for the
    # library's corner noise, while a wrong corner order or tag frame is off by 90 or 180 deg.
    rot_err_deg = np.degrees(np.linalg.norm(cv2.Rodrigues(T[:3, :3] @ R_true.T)[0]))
    assert rot_err_deg < 0.5, rot_err_deg
    assert np.linalg.norm(T[:3, 3] - t_true) < 0.002          # metres
    assert tag.pose_rms_px < 0.1
    # tag_object_points in the detector's order lands on the detected corners.
    obj_px = _apply(K @ np.c_[T[:3, :2], T[:3, 3]], tag_object_points(size_m)[:, :2])
    assert np.linalg.norm(obj_px - opencv_corners(tag), axis=1).max() < 0.1
    # and tag_pose on the true corners gives the true pose
    truth_px = _apply(H, _marker_corners(marker)[[3, 2, 1, 0]])
    T2, rms_px = tag_pose(truth_px, K, size_m)
    assert np.allclose(T2[:3, :3], R_true, atol=1e-6) and np.allclose(T2[:3, 3], t_true, atol=1e-8)
    assert rms_px < 1e-6


def test_opencv_corners_shifts_by_the_library_convention():
    c = np.array([[10.5, 20.5], [30.5, 20.5], [30.5, 40.5], [10.5, 40.5]])
    det = TagDetection(3, c, c.mean(0), 50.0, 0)
    assert np.allclose(opencv_corners(det), c - 0.5)


# --- (d) the command line's errors -------------------------------------------------------------

def _error(capsys, argv) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_cli_errors(tmp_path, capsys):
    out = str(tmp_path / "tags.json")
    missing = tmp_path / "missing.png"
    assert str(missing) in _error(capsys, ["detect", "--images", str(missing), "--out", out])
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    assert str(bad) in _error(capsys, ["detect", "--images", str(bad), "--out", out])
    good = tmp_path / "white.png"
    cv2.imwrite(str(good), np.full((40, 40), 255, np.uint8))
    msg = _error(capsys, ["detect", "--images", str(good), "--tag-size", "0.1", "--out", out])
    assert "--intrinsics" in msg
    no_k = tmp_path / "no_such_intrinsics.json"
    assert str(no_k) in _error(capsys, ["detect", "--images", str(good), "--intrinsics", str(no_k),
                                        "--tag-size", "0.1", "--out", out])
    msg = _error(capsys, ["detect", "--images", str(good), "--family", "tag99h1", "--out", out])
    assert "tag99h1" in msg and "family" in msg
    assert not Path(out).exists()


def test_detector_config_rejects_bad_options():
    with pytest.raises(ValueError, match="quad_decimate"):
        DetectorConfig(quad_decimate=0.5)
