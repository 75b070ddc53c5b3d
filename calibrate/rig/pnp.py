"""Step 1: each camera's board pose per view (PnP), and the pose and board-point helpers."""
from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calibrate.camera import project, rotation_angle_deg

from .records import RigConfig


def pose_from_rvec_tvec(rvec, tvec) -> np.ndarray:
    """(4, 4) pose from a rotation vector and a translation."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(rvec, np.float64).ravel()).as_matrix()
    T[:3, 3] = np.asarray(tvec, np.float64).ravel()
    return T


def _rvec_tvec(T: np.ndarray) -> np.ndarray:
    return np.r_[Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]]


def _pose_error(T: np.ndarray) -> tuple[float, float]:
    """Rotation (deg) and translation (mm) of a transform that should be the identity."""
    return rotation_angle_deg(T[:3, :3]), float(np.linalg.norm(T[:3, 3]) * 1e3)

def board_point_lookup(board) -> Callable[[np.ndarray], np.ndarray]:
    """A function ids (N,) → board points (N, 3) in metres, from an (M, 3) array indexed by id,
    a mapping id → point, or an object with ``object_points(ids)`` (calibrate.targets.Board)."""
    if hasattr(board, "object_points"):
        return lambda ids: np.asarray(board.object_points(np.asarray(ids)), np.float64).reshape(-1, 3)
    if isinstance(board, Mapping):
        table = {int(k): np.asarray(v, np.float64) for k, v in board.items()}

        def lookup(ids):
            try:
                return np.array([table[int(i)] for i in np.asarray(ids).ravel()]).reshape(-1, 3)
            except KeyError as e:
                raise ValueError(f"corner id {e.args[0]} is not on the board") from None
        return lookup
    pts = np.asarray(board, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"board points must be an (M, 3) array indexed by corner id, got shape {pts.shape}")

    def lookup(ids):
        ids = np.asarray(ids).ravel().astype(np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= len(pts)):
            raise ValueError(f"corner ids must be in 0…{len(pts) - 1}, got {ids.min()}…{ids.max()}")
        return pts[ids]
    return lookup


@dataclass
class _View:
    camera: int
    frame: Hashable
    X: np.ndarray          # (N, 3) board points kept
    uv: np.ndarray         # (N, 2) pixels kept
    board_to_camera: np.ndarray
    rms_px: float
    dropped: int


def _reprojection(T: np.ndarray, X: np.ndarray, K: np.ndarray, dist: np.ndarray, uv: np.ndarray) -> np.ndarray:
    Pc = X @ T[:3, :3].T + T[:3, 3]
    if np.any(Pc[:, 2] <= 1e-6):
        return np.full(len(X), np.inf)
    return np.linalg.norm(project(Pc, K, dist) - uv, axis=1)


def _pnp(X: np.ndarray, uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    obj = np.ascontiguousarray(X, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2)
    best = None
    try:
        _, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        rvecs, tvecs = [], []
    candidates = list(zip(rvecs, tvecs))
    if not candidates:
        ok, rv, tv = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if ok:
            candidates = [(rv, tv)]
    for rv, tv in candidates:
        rv, tv = rv.copy(), tv.copy()
        try:
            rv, tv = cv2.solvePnPRefineLM(obj, img, K, dist, rv, tv)
        except cv2.error:
            pass
        T = pose_from_rvec_tvec(rv, tv)
        err = _reprojection(T, X, K, dist, uv)
        score = float(np.sqrt(np.mean(err ** 2)))
        if best is None or score < best[0]:
            best = (score, T, err)
    if best is None or not np.isfinite(best[0]):
        return None
    return best[1], best[2]


def _view_pose(X, uv, K, dist, cfg: RigConfig):
    """(T, rms, kept mask, dropped) or a string saying why the view is unusable."""
    if len(X) < cfg.min_corners:
        return f"{len(X)} corners (< {cfg.min_corners})"
    centred = X - X.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] < 1e-3 * max(sv[0], 1e-12):
        return "corners are collinear"
    keep = np.ones(len(X), bool)
    for _ in range(3):
        got = _pnp(X[keep], uv[keep], K, dist)
        if got is None:
            return "PnP failed"
        T, _ = got
        err = _reprojection(T, X, K, dist, uv)
        limit = max(cfg.corner_outlier_px, 6.0 * float(np.median(err[keep])))
        new_keep = err <= limit
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
        if keep.sum() < cfg.min_corners:
            return f"only {int(keep.sum())} corners agree with one board pose"
    rms = float(np.sqrt(np.mean(err[keep] ** 2)))
    if rms > cfg.max_view_rms_px:
        return f"PnP RMS {rms:.2f} px > {cfg.max_view_rms_px} px"
    return T, rms, keep, int((~keep).sum())
