"""Synthetic board observations with ground truth, for calibration tests and benches (no rendering).

:func:`board_poses` places a board in front of a camera (spread over the image, tilted) and
:func:`synthetic_views` projects its corners through the lens (``calibrate.camera.project``)
and adds Gaussian pixel noise. Poses are board_to_camera 4×4 in metres; the board frame is
``calibrate.targets``'. :data:`LENSES` and :func:`lens_views` are the intrinsics tests' and
benches' standard lenses and views; :func:`independent_views` makes views with OpenCV's own
projection, to check ours against something that shares none of its code.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calibrate.camera import distort, project, transform_points
from calibrate.intrinsics import View
from calibrate.targets import Board, parse_board

from .kinect import NOMINAL_COLOR

__all__ = ["board_poses", "synthetic_views", "max_monotonic_radius", "LENSES", "KINECT", "PLAIN", "BOARD",
           "lens_views", "independent_views"]


def max_monotonic_radius(dist, r_max: float = 3.0, samples: int = 3000) -> float:
    """Largest undistorted normalised radius up to which the radial distortion keeps growing
    (beyond it the polynomial folds over and a projection would land on a wrong pixel)."""
    r = np.linspace(0, r_max, samples)
    rd = np.linalg.norm(distort(np.c_[r, np.zeros_like(r)], dist), axis=1)
    bad = np.nonzero(np.diff(rd) <= 0)[0]
    return float(r[bad[0]]) if bad.size else r_max


def _visible(board: Board, T: np.ndarray, K, dist, size, margin_px: float, r_ok: float) -> bool:
    pc = transform_points(T, board.object_points())
    if np.any(pc[:, 2] <= 0.05):
        return False
    if np.any(np.hypot(pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]) > r_ok):
        return False
    uv = project(pc, K, dist)
    w, h = size
    return bool(np.all((uv >= margin_px) & (uv <= [w - 1 - margin_px, h - 1 - margin_px])))


def board_poses(K: np.ndarray, dist, image_size: tuple[int, int], board: Board, n_views: int, *,
                rng: np.random.Generator, tilt_deg: tuple[float, float] = (15.0, 45.0),
                roll_deg: float = 40.0, fill: float = 0.45, where: str = "all",
                margin_px: float = 5.0, max_tries: int = 5000) -> list[np.ndarray]:
    """``n_views`` board_to_camera poses whose corners all project inside the image.

    The board's centre is aimed at pixels spread over the image (``where="all"``: stratified
    over a grid; ``"edges"``: only the outer fifth of the image; ``"center"``: the middle third),
    at the distance where it spans about ``fill`` of the image width, tilted by an angle in
    ``tilt_deg`` about a random in-plane axis and turned by up to ±``roll_deg`` about its
    normal. ``tilt_deg=(0, 0), roll_deg=0`` gives fronto-parallel views.
    """
    K = np.asarray(K, np.float64)
    w, h = image_size
    bw, bh = board.extent_m
    centre = np.array([bw / 2, bh / 2, 0.0])
    r_ok = 0.95 * max_monotonic_radius(dist) if dist is not None else np.inf
    g = int(np.ceil(np.sqrt(n_views)))
    poses: list[np.ndarray] = []
    tries = view_tries = 0
    while len(poses) < n_views:
        tries += 1
        view_tries += 1
        if tries > max_tries:
            raise RuntimeError(f"board_poses: placed {len(poses)} of {n_views} views in {max_tries} tries")
        # A view that keeps failing is moved toward the image centre and made smaller.
        k = len(poses)
        ease = min(1.0, view_tries / 150)
        if where == "all":
            cell = np.array([k % g, (k // g) % g])
            uv = (cell + rng.uniform(0.15, 0.85, 2)) / g
        elif where == "edges":
            while True:
                uv = rng.uniform(0, 1, 2)
                if np.any(np.minimum(uv, 1 - uv) < 0.2):
                    break
            ease *= 0.3                                  # stay at the edges
        elif where == "center":
            uv = rng.uniform(1 / 3, 2 / 3, 2)
        else:
            raise ValueError(f"where must be all, edges or center, got {where!r}")
        uv = (0.5 + (uv - 0.5) * (1 - 0.6 * ease)) * [w, h]
        z = K[0, 0] * bw / (fill * w) * (1 + 2 * ease) * rng.uniform(0.85, 1.15)
        ray = np.array([(uv[0] - K[0, 2]) / K[0, 0], (uv[1] - K[1, 2]) / K[1, 1], 1.0])
        axis_angle = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(rng.uniform(*tilt_deg))
        axis = np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
        roll = np.radians(rng.uniform(-roll_deg, roll_deg))
        R = (Rotation.from_rotvec(axis * tilt) * Rotation.from_rotvec([0, 0, roll])).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = ray * z - R @ centre
        if _visible(board, T, K, dist, (w, h), margin_px, r_ok):
            poses.append(T)
            view_tries = 0
    return poses


def synthetic_views(K: np.ndarray, dist, board: Board, poses: Sequence[np.ndarray], *,
                    noise_px: float, rng: np.random.Generator, prefix: str = "view") -> list[View]:
    """Project every corner of ``board`` in each pose through (K, dist) and add Gaussian noise of
    ``noise_px`` (standard deviation per image coordinate, px). Views are named prefix000…"""
    obj = board.object_points()
    views = []
    for i, T in enumerate(poses):
        uv = project(transform_points(T, obj), K, dist)
        uv = uv + rng.normal(0, noise_px, uv.shape) if noise_px > 0 else uv
        views.append(View(f"{prefix}{i:03d}", obj, uv))
    return views


# Ground-truth lenses: the Kinect colour camera (8-term rational) and a plain k1k2 lens, both 1080p.
KINECT = (NOMINAL_COLOR.K, NOMINAL_COLOR.dist, NOMINAL_COLOR.size)
PLAIN = (np.array([[915.0, 0, 961.3], [0, 916.0, 538.7], [0, 0, 1]]), np.array([-0.12, 0.05, 0, 0, 0]),
         (1920, 1080))
LENSES = {"kinect": KINECT, "plain": PLAIN}
BOARD = parse_board("checker:17x11:0.02")          # 187 corners, like an 18 × 12-square ChArUco


def lens_views(lens, n=20, noise=0.1, seed=0, board=BOARD, **pose_kw) -> list[View]:
    """``n`` noisy views of ``board`` through ``lens`` = (K, dist, size), seeded: the
    intrinsics tests' and benches' standard observations (poses by :func:`board_poses`)."""
    K, d, size = lens
    rng = np.random.default_rng(seed)
    kw = {"fill": 0.6, "tilt_deg": (25, 50), **pose_kw}
    poses = board_poses(K, d, size, board, n, rng=rng, **kw)
    return synthetic_views(K, d, board, poses, noise_px=noise, rng=rng)


def independent_views(seed: int, n_views: int, *, spread_deg: float = 3.0, noise_px: float = 0.3,
                      size=(1280, 720)):
    """An independent generator (OpenCV's ``projectPoints``, not ``calibrate.camera``): a random
    k1k2 lens whose principal point lies about 1 % of the image off centre and whose pixels are
    about 0.2 % off square, and ``n_views`` views of a 9×6, 30 mm grid whose tilts (15–30°) vary
    by only about ``spread_deg`` — nearly parallel boards. Returns (K, dist, views, size)."""
    rng = np.random.default_rng(seed)
    w, h = size
    f = rng.uniform(700, 1100)
    K = np.array([[f * (1 + rng.normal(0, 0.002)), 0, (w - 1) / 2 + rng.normal(0, 0.01 * w)],
                  [0, f, (h - 1) / 2 + rng.normal(0, 0.01 * h)], [0, 0, 1]])
    dist = np.array([rng.uniform(-0.2, 0.05), rng.uniform(-0.05, 0.1), 0, 0, 0])
    gx, gy = np.meshgrid(np.arange(9), np.arange(6))
    obj = np.c_[gx.ravel(), gy.ravel(), np.zeros(54)] * 0.03
    axis0, tilt0 = rng.uniform(0, 2 * np.pi), rng.uniform(15, 30)
    views = []
    while len(views) < n_views:
        axis = axis0 + np.radians(3 * rng.uniform(-spread_deg, spread_deg))
        tilt = np.radians(tilt0 + rng.uniform(-spread_deg, spread_deg) / 2)
        R = (Rotation.from_rotvec(tilt * np.array([np.cos(axis), np.sin(axis), 0]))
             * Rotation.from_rotvec([0, 0, rng.uniform(-0.3, 0.3)])).as_matrix()
        z = f * 0.24 / (0.45 * w) * rng.uniform(0.8, 1.2)          # the 24 cm grid spans ~45 % of the width
        centre = rng.uniform(0.25, 0.75, 2) * [w, h]
        t = np.r_[(centre - K[:2, 2]) / f * z, z] - R @ obj.mean(axis=0)
        uv = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K, dist)[0].reshape(-1, 2)
        if np.all((uv >= 3) & (uv <= [w - 4, h - 4])):
            views.append(View(f"v{len(views)}", obj, uv + rng.normal(0, noise_px, uv.shape)))
    return K, dist, views, size
