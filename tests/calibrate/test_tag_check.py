"""The calibration check's AprilTag reprojection (calibrate/tag_check.py) on a tag printed on a
tilted wall and ray-cast here (not by the simulator): its corners lifted to 3-D by the depth
are where the wall puts them, and reprojected after a known knock they land on the tag's
detections in the knocked view, and far from them without the knock."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibrate.camera import invert_pose
from calibrate.tag_check import anchor_tags, detect_corners, make_detector, reprojection_px
from sim.bump import Bump, bump_delta

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
SIZE = (640, 480)
TAG_M = 0.3
#: the wall: a point on it and its normal (camera frame before the knock), and its in-plane axes
CENTRE = np.array([0.1, -0.05, 2.5])
NORMAL = np.array([0.3, 0.1, -1.0]) / np.linalg.norm([0.3, 0.1, -1.0])
RIGHT = np.cross(NORMAL, [0.0, 1.0, 0.0])
RIGHT /= np.linalg.norm(RIGHT)
DOWN = np.cross(RIGHT, NORMAL)             # right, down, into the wall: the print seen unmirrored


def _texture():
    """The printed sheet: tag 7's 8-cell marker (0.3 m) on a white margin, 1000 px per metre."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    marker = cv2.aruco.generateImageMarker(d, 7, 300, borderBits=1)
    return cv2.copyMakeBorder(marker, 150, 150, 150, 150, cv2.BORDER_CONSTANT, value=255)


def _render(change: np.ndarray):
    """Colour and depth (mm) of the wall seen after the pose change ``change`` (camera
    coordinates after = change · before)."""
    w, h = SIZE
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays_after = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    back = invert_pose(change)
    origin = back[:3, 3]
    dirs = rays_after @ back[:3, :3].T
    s = ((CENTRE - origin) @ NORMAL) / (dirs @ NORMAL)
    X = origin + dirs * s[..., None]                          # on the wall, frame before
    tex = _texture()
    ppm = 1000.0
    tu = ((X - CENTRE) @ RIGHT) * ppm + tex.shape[1] / 2 - 0.5
    tv = ((X - CENTRE) @ DOWN) * ppm + tex.shape[0] / 2 - 0.5
    gray = cv2.remap(tex, tu.astype(np.float32), tv.astype(np.float32), cv2.INTER_AREA,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=200)
    z_after = s * rays_after[..., 2]          # rays have z = 1 in the frame after: z is s
    return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), np.round(z_after * 1e3).astype(np.uint16)


def test_the_tags_corners_are_lifted_onto_the_wall():
    color, depth = _render(np.eye(4))
    corners = detect_corners(color, make_detector("tag36h11"))
    assert set(corners) == {7}
    rng = np.random.default_rng(0)
    noisy = np.round(depth + rng.normal(0, 3.0, depth.shape)).astype(np.uint16)      # 3 mm of noise
    X = anchor_tags(corners, noisy, K)[7]
    assert np.all(np.abs((X - CENTRE) @ NORMAL) < 0.002)                # on the wall, within 2 mm
    sides = np.linalg.norm(X - np.roll(X, 1, axis=0), axis=1)
    assert np.allclose(sides, TAG_M, atol=0.003), sides                 # and the tag's own size


def test_a_knock_moves_the_tags_by_what_the_knock_predicts():
    detector = make_detector("tag36h11")
    color, depth = _render(np.eye(4))
    anchors = anchor_tags(detect_corners(color, detector), depth, K)
    D = bump_delta(Bump("c", 0.4, 8.0, 1), seed=5, index=0)
    color_after, _ = _render(D)
    seen = detect_corners(color_after, detector)
    still_px, n = reprojection_px(anchors, detect_corners(color, detector), K)
    moved_px, _ = reprojection_px(anchors, seen, K)
    after_px, _ = reprojection_px(anchors, seen, K, D)
    assert n == 1 and still_px < 0.05
    assert moved_px > 2.0                        # 0.4° is 3.5 px at f = 500 px
    assert after_px < 0.25, (moved_px, after_px)


def test_the_corner_shift_needs_no_depth():
    from calibrate.tag_check import corner_shift_px
    before = {3: np.array([[10.0, 10], [20, 10], [20, 20], [10, 20]]), 4: np.zeros((4, 2))}
    after = {3: before[3] + [3.0, 4.0], 5: np.ones((4, 2))}
    assert corner_shift_px(before, after) == (5.0, 1)
    assert corner_shift_px(before, {}) == (pytest.approx(np.nan, nan_ok=True), 0)
