"""One depth camera's calibration take, synthesised independently of the estimator
(``calibrate.depth_camera``): a known depth lens and depth→colour, board poses drawn around
the camera, IR corners projected with OpenCV's own ``projectPoints`` plus noise, colour board
poses from OpenCV's ``solvePnP`` on noisy colour corners (what a rig calibration hands over),
and raw depth images ray-cast onto the board plane with distance-dependent noise and a
scale/offset bias. Used by ``tests/calibrate/test_calib_depth.py`` and ``bench/accuracy_depth.py``."""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calibrate.camera import FactoryCalibration, Intrinsics
from calibrate.targets import parse_board

BOARD = parse_board("charuco:8x6:0.09:0.07:DICT_5X5_100")        # 0.72 × 0.54 m, 35 inner corners
TRUE_DEPTH = Intrinsics(640, 576, np.array([[503.1, 0, 327.4], [0, 503.6, 311.9], [0, 0, 1]]),
                        np.array([-0.27, 0.085, 1.2e-4, -2.1e-4, -0.011, 0, 0, 0]))
COLOR = Intrinsics(1920, 1080, np.array([[915.0, 0, 957.3], [0, 915.4, 548.1], [0, 0, 1]]),
                   np.array([0.08, -0.11, 2e-4, -1e-4, 0.04, 0, 0, 0]))
TRUE_D2C = np.eye(4)
TRUE_D2C[:3, :3] = Rotation.from_euler("xyz", [-5.9, 0.05, -0.07], degrees=True).as_matrix()
TRUE_D2C[:3, 3] = [-0.0321, -0.0021, 0.0039]
TRUE_BIAS = (1.0031, 2.7e-3)                                          # scale, offset (m)


def factory() -> FactoryCalibration:
    """The unit's claim: the truth with errors of a bad-but-real factory calibration."""
    K = TRUE_DEPTH.K.copy()
    K[0, 0] *= 1.004
    K[1, 1] *= 1.0035
    K[0, 2] += 2.0
    K[1, 2] -= 1.5
    d = TRUE_DEPTH.dist.copy()
    d[0] *= 1.03
    d[1] *= 0.97
    T = TRUE_D2C.copy()
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(0.4) * np.array([0.6, -0.64, 0.48])).as_matrix() @ T[:3, :3]
    T[:3, 3] += [0.006, -0.005, 0.004]
    return FactoryCalibration(COLOR, Intrinsics(640, 576, K, d), T)


def board_poses(rng, n: int, *, tilt_deg: float = 35.0, z_m=(1.2, 3.6)) -> list[np.ndarray]:
    """Colour←board poses: the board's centre inside the depth camera's view, tilted."""
    centre_b = np.array([BOARD.extent_m[0] / 2, BOARD.extent_m[1] / 2, 0.0])
    out = []
    while len(out) < n:
        z = rng.uniform(*z_m)
        x, y = rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.3, 0.3) * z
        R = Rotation.from_euler("xyz", [rng.uniform(-tilt_deg, tilt_deg), rng.uniform(-tilt_deg, tilt_deg),
                                        rng.uniform(-20, 20)], degrees=True).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([x, y, z]) - R @ centre_b
        out.append(T)
    return out


def project_corners(T, X, intr):
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(X, rvec, T[:3, 3], intr.K, intr.dist)
    return uv.reshape(-1, 2)


def noisy_corners(T, intr, rng, noise_px):
    X = BOARD.object_points()
    P = X @ T[:3, :3].T + T[:3, 3]
    uv = project_corners(T, X, intr)
    ok = (P[:, 2] > 0) & (uv[:, 0] > 5) & (uv[:, 1] > 5) & (uv[:, 0] < intr.width_px - 6) & \
         (uv[:, 1] < intr.height_px - 6)
    ids = np.nonzero(ok)[0]
    return ids, uv[ok] + rng.normal(0, noise_px, (ok.sum(), 2))


@lru_cache(maxsize=1)
def true_rays():
    w, h = TRUE_DEPTH.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u, v], -1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(pix, TRUE_DEPTH.K, TRUE_DEPTH.dist, None, None,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)).reshape(-1, 2)
    return np.c_[xy, np.ones(len(xy))]


def raw_depth(T_db, rng, bias=TRUE_BIAS):
    """Ray-cast the board plane in the depth camera; the wall behind is out of range (0)."""
    w, h = TRUE_DEPTH.size
    rays = true_rays()
    n, c = T_db[:3, 2], T_db[:3, 3]
    z = (n @ c) / (rays @ n)
    P_b = (rays * z[:, None] - c) @ T_db[:3, :3]                 # into board coordinates
    ew, eh = BOARD.extent_m
    on = (z > 0) & (P_b[:, 0] > -0.02) & (P_b[:, 0] < ew + 0.02) & (P_b[:, 1] > -0.02) & (P_b[:, 1] < eh + 0.02)
    sigma_m = (1.0 + 0.8 * z ** 2) * 1e-3
    meas = bias[0] * z + bias[1] + rng.normal(0, 1, z.size) * sigma_m
    meas = np.where(on & (rng.random(z.size) > 0.05), meas, 0.0)
    return np.clip(np.round(meas * 1e3), 0, 65535).astype(np.uint16).reshape(h, w)


def make_take(seed: int, n_views: int = 16, *, ir: bool = True, depth: bool = True, **pose_kw):
    """Everything one camera's take gives the estimator, and the truth beside it."""
    rng = np.random.default_rng(seed)
    poses, ir_c, col_c, dep = {}, {}, {}, {}
    T_dc = np.linalg.inv(TRUE_D2C)
    for f, T_cb in enumerate(board_poses(rng, n_views, **pose_kw)):
        ids_c, uv_c = noisy_corners(T_cb, COLOR, rng, 0.05)
        ok, rvec, tvec = cv2.solvePnP(BOARD.object_points(ids_c), uv_c, COLOR.K, COLOR.dist)
        if not ok:
            raise RuntimeError(f"solvePnP failed on view {f}")
        est = np.eye(4)
        est[:3, :3] = cv2.Rodrigues(rvec)[0]
        est[:3, 3] = tvec.ravel()
        poses[f] = est
        col_c[f] = (ids_c, uv_c)
        T_db = T_dc @ T_cb
        if ir:
            ids_d, uv_d = noisy_corners(T_db, TRUE_DEPTH, rng, 0.1)
            if len(ids_d) >= 6:
                ir_c[f] = (ids_d, uv_d)
        if depth:
            dep[f] = raw_depth(T_db, rng)
    return {"board_to_color": poses, "ir_corners": ir_c, "color_corners": col_c, "depth": dep}
