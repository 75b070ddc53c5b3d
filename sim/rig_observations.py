"""Synthetic ChArUco observations of the simulated rig: the board of the sim's calibration
sequence (``sim.scene.CHARUCO_SPEC``) carried along ``sim.world.board_poses`` through the rig
(``sim.kinect.make_rig``); its inner corners projected through each camera's true lens, kept
when inside the image, in the lens's valid field and on the side of the board the camera
faces, with Gaussian noise per view plus a few gross corner outliers. Used by
``tests/calibrate/test_calib_rig.py`` and ``bench/accuracy_rig.py``."""
from __future__ import annotations

import cv2
import numpy as np

from calibrate.camera import Intrinsics, project, transform_points, undistort_pixels

from .kinect import SimCamera, make_rig
from .scene import CHARUCO_SPEC
from .world import board_poses

_, _SQ, _SQUARE, _MARKER, _DICT = CHARUCO_SPEC.split(":")
_SX, _SY = (int(v) for v in _SQ.split("x"))
BOARD = cv2.aruco.CharucoBoard((_SX, _SY), float(_SQUARE), float(_MARKER),
                               cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, _DICT)))
BOARD_POINTS = np.asarray(BOARD.getChessboardCorners(), np.float64)      # (24, 3) by corner id
BOARD_SIZE_M = (_SX * float(_SQUARE), _SY * float(_SQUARE))


def _valid_radius(intr: Intrinsics) -> float:
    """Largest normalised radius the lens maps into the image (beyond it the rational model
    folds back: a point far outside the field must not land inside the image)."""
    w, h = intr.size
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    norm, _ = undistort_pixels(corners, intr.K, intr.dist)
    return float(np.linalg.norm(norm, axis=1).max())


def observe(cams: list[SimCamera], board_to_world: list[np.ndarray], rng, *, noise_px=(0.1, 0.1),
            outlier_rate=0.003, outlier_px=(3.0, 8.0), min_cos=0.2, margin_px=5.0, min_corners=6):
    """camera → frame → (ids, corners px). ``noise_px`` is the range of each view's 2-D RMS
    corner noise (σ per axis = that / √2); outliers are drawn from their own generator so the
    noise is the same with and without them."""
    out_rng = np.random.default_rng(12345)
    obs = {c.info.name: {} for c in cams}
    for f, Twb in enumerate(board_to_world):
        for c in cams:
            intr = c.truth.color
            Tcb = c.world_to_color @ Twb
            # the camera sees the printed side: board z points away from the viewer
            if Tcb[:3, 2] @ Tcb[:3, 3] / np.linalg.norm(Tcb[:3, 3]) < min_cos:
                continue
            P = transform_points(Tcb, BOARD_POINTS)
            r = np.linalg.norm(P[:, :2] / np.maximum(P[:, 2:3], 1e-9), axis=1)
            uv = project(P, intr.K, intr.dist)
            w, h = intr.size
            ok = ((P[:, 2] > 0.2) & (r < _valid_radius(intr)) & (uv[:, 0] >= margin_px) & (uv[:, 1] >= margin_px)
                  & (uv[:, 0] <= w - 1 - margin_px) & (uv[:, 1] <= h - 1 - margin_px))
            if ok.sum() < min_corners:
                continue
            ids = np.flatnonzero(ok)
            sigma = rng.uniform(*noise_px) / np.sqrt(2)
            pix = uv[ids] + rng.normal(0, sigma, (len(ids), 2))
            bad = out_rng.random(len(ids)) < outlier_rate
            ang = out_rng.uniform(0, 2 * np.pi, bad.sum())
            pix[bad] += np.c_[np.cos(ang), np.sin(ang)] * out_rng.uniform(*outlier_px, bad.sum())[:, None]
            obs[c.info.name][f] = (ids, pix)
    return obs


def zhang_like(intr: Intrinsics, rng) -> Intrinsics:
    """The true lens with the errors of a per-camera calibration: fx, fy ±0.5 %, cx, cy ±3 px, k1 ±0.01."""
    K = intr.K.copy()
    K[0, 0] *= 1 + rng.normal(0, 0.005)
    K[1, 1] *= 1 + rng.normal(0, 0.005)
    K[:2, 2] += rng.normal(0, 3.0, 2)
    d = intr.dist.copy()
    d[0] += rng.normal(0, 0.01)
    return Intrinsics(intr.width_px, intr.height_px, K, d)


def scenario(seed: int, n_frames: int, noise_px, *, intrinsics="zhang", cams=None, outlier_rate=0.003):
    """A rig, its board poses, the corners each camera saw (:func:`observe`) and the lenses the
    rig calibration starts from (``"zhang"``: :func:`zhang_like`; else the true ones)."""
    cams = cams or make_rig(seed)
    rng = np.random.default_rng([seed, 4])
    poses = board_poses(cams, BOARD_SIZE_M, n_frames, rng)
    obs = observe(cams, poses, rng, noise_px=noise_px, outlier_rate=outlier_rate)
    if intrinsics == "zhang":
        intr = {c.info.name: zhang_like(c.truth.color, rng) for c in cams}
    else:
        intr = {c.info.name: c.truth.color for c in cams}
    return cams, poses, obs, intr
