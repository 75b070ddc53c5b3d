"""Synthetic board observations with ground truth, for calibration tests and benches (no rendering).

:func:`board_poses` places a board in front of a camera (spread over the image, tilted) and
:func:`synthetic_views` projects its corners through the lens (``calibrate.camera.project``)
and adds Gaussian pixel noise. Poses are camera_from_board 4×4 in metres; the board frame is
``calibrate.targets``'.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from calibrate.camera import distort, project, transform_points
from calibrate.intrinsics import View
from calibrate.targets import Board

__all__ = ["board_poses", "synthetic_views", "max_monotonic_radius"]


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
    """``n_views`` camera_from_board poses whose corners all project inside the image.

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
