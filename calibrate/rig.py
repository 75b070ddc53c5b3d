"""Rig extrinsics from board observations: every camera's pose in one world, jointly refined.

Pure functions on observation arrays; images and detection live elsewhere
(:func:`rig_command` ties them together for ``station-calibrate rig``).

Conventions (those of :mod:`calibrate.camera`): poses are world→camera 4×4 in metres, OpenCV
axes; ``a_from_b`` maps camera b's coordinates into camera a's; the world is the first camera
(or ``RigConfig.reference``); pixel centres at integer coordinates; distortion in OpenCV order.

Pipeline (:func:`calibrate_rig`):

1. per camera and view, the board pose by ``solvePnPGeneric`` (IPPE, both planar solutions)
   and ``solvePnPRefineLM``; gross corner outliers dropped, views with a large PnP RMS rejected;
2. for every pair with at least ``min_covisible_frames`` views of the same board instant, the
   relative pose: robust average of the per-frame relative poses, then a two-camera bundle
   adjustment (intrinsics fixed, robust loss) whose RMS is the pair's ``rms_px``;
3. a pose tree from the world camera along the cheapest pairs (cost = pair RMS / √frames);
4. a joint bundle adjustment of all camera poses, board poses (rig instants and, when given,
   single-camera views) and (per camera, when it has enough views) fx, fy, cx, cy and the
   radial distortion terms, with ``scipy.optimize.least_squares``: Cauchy loss at
   ``robust_scale`` × the median corner residual, re-scaled until stable, each view's
   residuals divided by its own robust noise; analytic sparse Jacobian, LSMR in variables
   whitened by the Schur complement of the board poses (poses first with the given lenses,
   then everything); per camera, the 8-term rational lens instead of a polynomial one when its
   residuals call for it;
5. diagnostics: per-camera and per-view RMS, pose and lens standard deviations from a
   cluster-robust (per view) sandwich with the board poses and lenses marginalised, and
   loop closure: pairs re-estimated with the refined intrinsics, composed around every cycle
   of the pair graph.
"""
from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from scipy.sparse.linalg import aslinearoperator
from scipy.spatial.transform import Rotation

from capture._io import jsonable

from calibrate.calibration import CALIBRATION_NAME, FORMAT, FORMAT_VERSION
from calibrate.calibration import write_calibration as write_calibration_file
from calibrate.camera import (
    Intrinsics,
    dist8,
    invert_pose,
    optimal_intrinsics,
    project,
    rotation_angle_deg,
)

__all__ = [
    "CALIBRATION_NAME",
    "LoopClosure",
    "RigCalibration",
    "RigCamera",
    "RigConfig",
    "RigPair",
    "ViewError",
    "board_point_lookup",
    "calibrate_rig",
    "calibration_dict",
    "format_summary",
    "initial_intrinsics",
    "load_intrinsics_json",
    "observations_from_images",
    "pose_from_rvec_tvec",
    "rig_command",
    "single_view_frame",
    "write_calibration",
]

#: Per camera: frame id → (ids of shape (N,), corners of shape (N, 2) in distorted pixels).
Observations = Mapping[str, Mapping[Hashable, tuple[np.ndarray, np.ndarray]]]


@dataclass(frozen=True)
class RigConfig:
    """How :func:`calibrate_rig` works; every field is written next to its output."""
    min_corners: int = 6
    """A view needs at least this many corners (spanning two dimensions) to be used."""
    max_view_rms_px: float = 2.0
    """Views whose PnP RMS (after dropping gross corners) exceeds this are rejected."""
    corner_outlier_px: float = 5.0
    """After PnP a corner farther than max(this, 6 × the view's median) is dropped as gross."""
    min_covisible_frames: int = 3
    """A pair is estimated when both cameras have accepted views of this many board instants."""
    refine_intrinsics: bool | None = None
    """Refine fx, fy, cx, cy and distortion: True, False, or None = per camera when it has at
    least ``min_views_for_intrinsics`` accepted views."""
    min_views_for_intrinsics: int = 10
    refine_distortion: str | tuple = "radial"
    """Which distortion terms to refine with the intrinsics, among those given: 'radial'
    (k1, k2, k3; k2 and k3 dropped again for a camera whose refined lens leaves the given one by
    more than :data:`EDGE_GUARD_PX` at the image's edge), 'all', 'none', or a tuple of indices in
    OpenCV order (0 = k1 … 7 = k6).
    Measured on the synthetic rig: refining p1, p2 with the rig lets them trade against cx, cy
    and so against each camera's rotation (pose σ ×2–3, errors to 0.3°), and the rational
    denominators k4–k6 nearly cancel k1–k3 (5–10× the evaluations for the same answer); both
    stay as the intrinsics stage found them."""
    robust_loss: str = "cauchy"
    """scipy loss of the joint refinement ('soft_l1', 'huber', 'cauchy', 'linear'). Cauchy
    bounds the pull of a corner that is several scales off (a misdetection in an oblique view);
    soft-L1 gave the same poses on the held-out rig (docs/accuracy.md) but grows without bound."""
    robust_scale: float = 2.5
    """f_scale = this × the median corner residual (px) of the current solution."""
    min_robust_scale_px: float = 0.02
    """Floor of f_scale (noise-free data)."""
    solver: str = "auto"
    """'auto' = 'sparse': the analytic sparse Jacobian, ``tr_solver='lsmr'``, in Schur-whitened
    variables; 'dense': ``tr_solver='exact'`` (an SVD per iteration). Measured on the 4-camera
    rig: same answer, sparse 10–70× faster (docs/accuracy.md). 'sparse_raw' and 'sparse_block'
    are the unwhitened and block-whitened LSMR variants, kept for that measurement."""
    max_nfev: int = 200
    """Evaluation budget of each robust-scale round of the joint refinement."""
    reference: str | None = None
    """The camera whose frame is the world (default: the first camera)."""
    select_distortion: bool = True
    """Per camera with a 4- or 5-term lens and its distortion refined: also fit the 8-term
    rational model and keep it when the camera's residuals call for it (BIC) or the polynomial
    folds over inside the image (:func:`_select_rational`)."""
    weight_views: bool = True
    """Weigh each view by its own robust corner noise (far boards are noisier than close ones)
    in the joint refinement; False: every corner alike, one loss scale."""
    uncertainty: str = "sandwich"
    """How the reported σ are computed: 'sandwich' (cluster-robust by view, robust weights, board
    poses marginalised: :func:`_camera_covariance_sandwich`) or 'gauss' (σ²(JᵀJ)⁻¹ with one σ
    from the median residual, which trusts every corner to be independent and alike)."""

    def __post_init__(self):
        if self.solver not in ("auto", "dense", "sparse", "sparse_block", "sparse_raw"):
            raise ValueError(f"RigConfig.solver must be 'auto', 'sparse' or 'dense', got {self.solver!r}")
        if self.robust_loss not in ("soft_l1", "huber", "cauchy", "linear", "arctan"):
            raise ValueError(f"RigConfig.robust_loss {self.robust_loss!r} is not a scipy least_squares loss")
        if self.min_corners < 4:
            raise ValueError("RigConfig.min_corners must be at least 4 (PnP needs four points)")
        if self.min_covisible_frames < 1:
            raise ValueError("RigConfig.min_covisible_frames must be at least 1")
        _free_distortion(self.refine_distortion, 8)          # validates the spec
        if self.uncertainty not in ("sandwich", "gauss"):
            raise ValueError(f"RigConfig.uncertainty must be 'sandwich' or 'gauss', got {self.uncertainty!r}")

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class ViewError:
    """Reprojection error of one camera's view of one board instant after refinement (px)."""
    camera: str
    frame: Hashable
    rms_px: float
    max_px: float
    n_corners: int


@dataclass
class RigCamera:
    name: str
    intrinsics: Intrinsics
    """Refined lens (or the given one when not refined), image scale."""
    initial_intrinsics: Intrinsics
    world_to_camera: np.ndarray
    """(4, 4) world→camera, metres."""
    rms_px: float
    n_views: int
    n_corners: int
    intrinsics_refined: bool
    rotation_std_deg: float
    """1-σ rotation uncertainty of the pose from the Jacobian (0 for the world camera)."""
    translation_std_mm: float
    """1-σ uncertainty of the camera centre (norm of the 3 axes' σ)."""
    rejected_views: dict = field(default_factory=dict)
    """frame → why the view was not used."""
    intrinsics_std: dict = field(default_factory=dict)
    """1-σ of fx, fy, cx, cy (px) from the Jacobian when refined."""
    dropped_corners: int = 0
    """Gross corner outliers dropped after PnP."""

    @property
    def K(self) -> np.ndarray:
        return self.intrinsics.K

    @property
    def dist(self) -> np.ndarray:
        return self.intrinsics.dist

    @property
    def image_size(self) -> tuple[int, int]:
        return self.intrinsics.size


@dataclass
class RigPair:
    """The independently estimated relative pose of a pair (intrinsics fixed)."""
    a: str
    b: str
    a_from_b: np.ndarray
    """(4, 4) camera b → camera a, metres."""
    rms_px: float
    n_frames: int
    in_tree: bool = False


@dataclass
class LoopClosure:
    """The pairwise relative poses composed around a cycle of cameras (ideally the identity)."""
    cameras: tuple[str, ...]
    rotation_deg: float
    translation_mm: float


@dataclass
class RigCalibration:
    """What :func:`calibrate_rig` found. ``world`` names the camera whose frame is the world."""
    world: str
    cameras: list[RigCamera]
    pairs: list[RigPair]
    unlinked_pairs: list[dict]
    """Pairs not estimated: {a, b, n_frames} with fewer co-visible frames than required."""
    rms_px: float
    """RMS corner reprojection error over every corner used (px)."""
    loop_closures: list[LoopClosure]
    view_errors: list[ViewError]
    world_from_board: dict
    """frame → (4, 4) world←board pose."""
    solver: dict
    config: RigConfig
    initial_world_to_camera: dict = field(default_factory=dict)
    """camera → (4, 4) pose from the pose tree, before the joint refinement."""
    corners_px: dict = field(default_factory=dict)
    """camera → (N, 2) every corner used (distorted pixels): the coverage plots' data."""

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> RigCamera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r} in this calibration (have {self.names})")

    @property
    def world_to_camera(self) -> dict[str, np.ndarray]:
        return {c.name: c.world_to_camera for c in self.cameras}

    def a_from_b(self, a: str, b: str) -> np.ndarray:
        """(4, 4) camera b → camera a from the refined poses."""
        return self.camera(a).world_to_camera @ invert_pose(self.camera(b).world_to_camera)

    def camera_from_board(self, name: str, frame: Hashable) -> np.ndarray:
        """(4, 4) board → camera ``name`` at board instant ``frame`` (refined)."""
        if frame not in self.world_from_board:
            raise KeyError(f"no board pose for frame {frame!r}")
        return self.camera(name).world_to_camera @ self.world_from_board[frame]

    @property
    def loop_closure_rotation_deg(self) -> float | None:
        return max((c.rotation_deg for c in self.loop_closures), default=None)

    @property
    def loop_closure_translation_mm(self) -> float | None:
        return max((c.translation_mm for c in self.loop_closures), default=None)


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------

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


def _rig_dist(intr: Intrinsics, name: str) -> np.ndarray:
    try:
        return dist8(intr.dist, strict=True)
    except ValueError as e:
        raise ValueError(f"{name}: {e} by the rig model") from None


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


# --------------------------------------------------------------------------------------------
# step 1: per-view board poses
# --------------------------------------------------------------------------------------------

@dataclass
class _View:
    camera: int
    frame: Hashable
    X: np.ndarray          # (N, 3) board points kept
    uv: np.ndarray         # (N, 2) pixels kept
    camera_from_board: np.ndarray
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


# --------------------------------------------------------------------------------------------
# the bundle adjustment engine
# --------------------------------------------------------------------------------------------

_LEG_NFEV = 12    # evaluations per whitening before it is renewed
_FTOL = 1e-7      # relative cost change: ~1e-4 of χ² at the solution, far below one σ


def _rotation_derivatives(rotvecs: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """∂R/∂ω_j of R = exp([ω]×) for each row of ``rotvecs`` (K, 3): (K, 3, 3, 3), index j second.
    Central differences on the matrices: error ~h², far below what the solver needs."""
    K = len(rotvecs)
    if K == 0:
        return np.zeros((0, 3, 3, 3))
    steps = np.eye(3) * h
    plus = Rotation.from_rotvec((rotvecs[:, None, :] + steps).reshape(-1, 3)).as_matrix().reshape(K, 3, 3, 3)
    minus = Rotation.from_rotvec((rotvecs[:, None, :] - steps).reshape(-1, 3)).as_matrix().reshape(K, 3, 3, 3)
    return (plus - minus) / (2 * h)


class _Bundle:
    """Reprojection residuals of board corners over cameras × board instants and their sparse
    Jacobian: each residual depends on one camera pose, one board pose and one camera's
    intrinsics, so the pattern is known in advance (``rows``, ``cols``)."""

    def __init__(self, cam: np.ndarray, frame: np.ndarray, X: np.ndarray, uv: np.ndarray,
                 cam_poses: np.ndarray, frame_poses: np.ndarray, intr: np.ndarray,
                 *, fixed_camera: int, refine: Sequence[bool], free_dist: Sequence[Sequence[int]],
                 weight: np.ndarray | None = None):
        self.c, self.f, self.X, self.uv = cam, frame, X, uv
        # per corner 1/σ of its view, relative (see calibrate_rig): residuals in units of noise
        self.weight = None if weight is None else np.asarray(weight, np.float64)
        self.C, self.F = len(cam_poses), len(frame_poses)
        self.cam0 = np.array(cam_poses, np.float64)       # (C, 6) rotvec, t
        self.frame0 = np.array(frame_poses, np.float64)   # (F, 6)
        self.intr0 = np.array(intr, np.float64)           # (C, 12) fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6
        self.rows_of = [np.flatnonzero(cam == k) for k in range(self.C)]
        # parameter index of each unpacked slot, −1 where fixed
        idx = 0
        self.cam_idx = -np.ones((self.C, 6), int)
        for k in range(self.C):
            if k != fixed_camera:
                self.cam_idx[k] = np.arange(idx, idx + 6)
                idx += 6
        self.frame_idx = np.arange(idx, idx + 6 * self.F).reshape(self.F, 6)
        idx += 6 * self.F
        self.intr_idx = -np.ones((self.C, 12), int)
        for k in range(self.C):
            if refine[k]:
                slots = [0, 1, 2, 3] + [4 + int(i) for i in free_dist[k]]
                self.intr_idx[k, slots] = np.arange(idx, idx + len(slots))
                idx += len(slots)
        self.n_params = idx
        self.n_residuals = 2 * len(cam)
        # Jacobian pattern: for each slot group, the (row, col) pairs it fills
        self.groups = []      # (kind, slot, obs mask, cols per kept obs)
        rows, cols = [], []
        obs = np.arange(len(cam))
        for kind, table, owner in (("cam", self.cam_idx, cam), ("frame", self.frame_idx, frame),
                                   ("intr", self.intr_idx, cam)):
            for s in range(table.shape[1]):
                col = table[owner, s]
                m = col >= 0
                if not m.any():
                    continue
                self.groups.append((kind, s, m))
                o = obs[m]
                rows.append(np.stack([2 * o, 2 * o + 1], 1).ravel())
                cols.append(np.repeat(col[m], 2))
        self.rows = np.concatenate(rows)
        self.cols = np.concatenate(cols)

    # -- packing --------------------------------------------------------------------------
    def pack(self, cam_poses=None, frame_poses=None, intr=None) -> np.ndarray:
        cam_poses = self.cam0 if cam_poses is None else cam_poses
        frame_poses = self.frame0 if frame_poses is None else frame_poses
        intr = self.intr0 if intr is None else intr
        x = np.empty(self.n_params)
        for table, values in ((self.cam_idx, cam_poses), (self.frame_idx, frame_poses), (self.intr_idx, intr)):
            m = table >= 0
            x[table[m]] = values[m]
        return x

    def unpack(self, x: np.ndarray):
        out = []
        for table, base in ((self.cam_idx, self.cam0), (self.frame_idx, self.frame0), (self.intr_idx, self.intr0)):
            v = base.copy()
            m = table >= 0
            v[m] = x[table[m]]
            out.append(v)
        return out

    # -- residuals ------------------------------------------------------------------------
    def _points(self, cam_poses, frame_poses):
        Rf = Rotation.from_rotvec(frame_poses[:, :3]).as_matrix()
        Rc = Rotation.from_rotvec(cam_poses[:, :3]).as_matrix()
        Pw = np.einsum("nij,nj->ni", Rf[self.f], self.X) + frame_poses[self.f, 3:]
        Pc = np.einsum("nij,nj->ni", Rc[self.c], Pw) + cam_poses[self.c, 3:]
        Pc[:, 2] = np.maximum(Pc[:, 2], 1e-6)     # a board flipped behind a camera: huge residual, no NaN
        return Rf, Rc, Pw, Pc

    def _project(self, cam_poses, frame_poses, intr) -> np.ndarray:
        Pc = self._points(cam_poses, frame_poses)[3]
        out = np.empty((len(self.c), 2))
        for k, rows in enumerate(self.rows_of):
            if rows.size:
                fx, fy, cx, cy = intr[k, :4]
                K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
                out[rows] = project(Pc[rows], K, intr[k, 4:])
        return out

    def residuals_unpacked(self, cam_poses, frame_poses, intr) -> np.ndarray:
        r = self._project(cam_poses, frame_poses, intr) - self.uv
        if self.weight is not None:
            r = r * self.weight[:, None]
        return r.ravel()

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return self.residuals_unpacked(*self.unpack(x))

    def jac_values(self, x: np.ndarray) -> np.ndarray:
        """Non-zeros of the Jacobian in the order of ``self.rows``/``self.cols``: analytic through
        the projection and the distortion, rotation derivatives by central differences of the
        3×3 matrices (one set per camera and per board instant, not per residual)."""
        cam_poses, frame_poses, intr = self.unpack(x)
        _, Rc, Pw, Pc = self._points(cam_poses, frame_poses)
        q = intr[self.c]                                    # (n, 12) per-row intrinsics
        fx, fy = q[:, 0], q[:, 1]
        k1, k2, p1, p2, k3, k4, k5, k6 = q[:, 4:].T
        X, Y, Z = Pc.T
        x_, y_ = X / Z, Y / Z
        r2 = x_ * x_ + y_ * y_
        N = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        D = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        rad = N / D
        drad = ((k1 + r2 * (2 * k2 + 3 * k3 * r2)) * D - N * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / D ** 2
        xd = x_ * rad + 2 * p1 * x_ * y_ + p2 * (r2 + 2 * x_ * x_)
        yd = y_ * rad + p1 * (r2 + 2 * y_ * y_) + 2 * p2 * x_ * y_
        # ∂(xd, yd)/∂(x, y)
        a11 = rad + 2 * x_ * x_ * drad + 2 * p1 * y_ + 6 * p2 * x_
        a12 = 2 * x_ * y_ * drad + 2 * p1 * x_ + 2 * p2 * y_
        a22 = rad + 2 * y_ * y_ * drad + 6 * p1 * y_ + 2 * p2 * x_
        # ∂(u, v)/∂Pc = diag(fx, fy) · ∂(xd, yd)/∂(x, y) · ∂(x, y)/∂Pc
        iz = 1 / Z
        A = np.empty((len(X), 2, 3))
        A[:, 0, 0] = fx * a11 * iz
        A[:, 0, 1] = fx * a12 * iz
        A[:, 0, 2] = -fx * (a11 * x_ + a12 * y_) * iz
        A[:, 1, 0] = fy * a12 * iz
        A[:, 1, 1] = fy * a22 * iz
        A[:, 1, 2] = -fy * (a12 * x_ + a22 * y_) * iz
        dRc = _rotation_derivatives(cam_poses[:, :3])      # (C, 3, 3, 3): ∂R/∂ω_j
        dRf = _rotation_derivatives(frame_poses[:, :3])
        cols: dict[tuple[str, int], np.ndarray] = {}
        for j in range(3):
            cols["cam", j] = np.einsum("nab,nb->na", A, np.einsum("nij,nj->ni", dRc[self.c, j], Pw))
            cols["cam", 3 + j] = A[:, :, j]
            dPw = np.einsum("nij,nj->ni", dRf[self.f, j], self.X)
            cols["frame", j] = np.einsum("nab,nb->na", A, np.einsum("nij,nj->ni", Rc[self.c], dPw))
            cols["frame", 3 + j] = np.einsum("nab,nb->na", A, Rc[self.c][:, :, j])
        zero, one = np.zeros_like(X), np.ones_like(X)
        cols["intr", 0] = np.stack([xd, zero], 1)
        cols["intr", 1] = np.stack([zero, yd], 1)
        cols["intr", 2] = np.stack([one, zero], 1)
        cols["intr", 3] = np.stack([zero, one], 1)
        r4, r6 = r2 * r2, r2 * r2 * r2
        for i, (gx, gy) in enumerate((
                (x_ * r2 / D, y_ * r2 / D), (x_ * r4 / D, y_ * r4 / D),
                (2 * x_ * y_, r2 + 2 * y_ * y_), (r2 + 2 * x_ * x_, 2 * x_ * y_),
                (x_ * r6 / D, y_ * r6 / D),
                (-x_ * N * r2 / D ** 2, -y_ * N * r2 / D ** 2), (-x_ * N * r4 / D ** 2, -y_ * N * r4 / D ** 2),
                (-x_ * N * r6 / D ** 2, -y_ * N * r6 / D ** 2))):
            cols["intr", 4 + i] = np.stack([fx * gx, fy * gy], 1)
        if self.weight is not None:
            cols = {key: v * self.weight[:, None] for key, v in cols.items()}
        return np.concatenate([cols[kind, s][m].ravel() for kind, s, m in self.groups])

    def jac_values_numeric(self, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
        """The same non-zeros by grouped central differences (a check on :meth:`jac_values`)."""
        base = self.unpack(x)
        vals = []
        which = {"cam": 0, "frame": 1, "intr": 2}
        for kind, s, m in self.groups:
            k = which[kind]
            step = h * (1e3 if k == 2 and s < 4 else 1.0)
            plus = [b.copy() for b in base]
            minus = [b.copy() for b in base]
            plus[k][:, s] += step
            minus[k][:, s] -= step
            d = (self.residuals_unpacked(*plus) - self.residuals_unpacked(*minus)) / (2 * step)
            vals.append(d.reshape(-1, 2)[m].ravel())
        return np.concatenate(vals)

    def jac_sparse(self, x: np.ndarray) -> csr_matrix:
        return csr_matrix((self.jac_values(x), (self.rows, self.cols)), shape=(self.n_residuals, self.n_params))

    def jac_dense(self, x: np.ndarray) -> np.ndarray:
        J = np.zeros((self.n_residuals, self.n_params))
        J[self.rows, self.cols] = self.jac_values(x)
        return J

    def sparsity(self) -> csr_matrix:
        return csr_matrix((np.ones(len(self.rows)), (self.rows, self.cols)), shape=(self.n_residuals, self.n_params))


def _param_blocks(bundle: _Bundle) -> list[np.ndarray]:
    blocks = [row for row in bundle.cam_idx if row[0] >= 0]
    blocks += list(bundle.frame_idx)
    blocks += [row[row >= 0] for row in bundle.intr_idx if row[0] >= 0]
    return blocks


def _inv_sqrt(B: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """Symmetric B^(-1/2) of a (…, k, k) stack, eigenvalues floored at floor × the largest."""
    w, V = np.linalg.eigh(B)
    w = np.maximum(w, floor * np.maximum(w.max(axis=-1, keepdims=True), 1e-300))
    return (V / np.sqrt(w)[..., None, :]) @ np.swapaxes(V, -1, -2)


def _block_jacobi(J: csr_matrix, blocks: list[np.ndarray]) -> csr_matrix:
    """Sparse block-diagonal P making the diagonal blocks of (JP)ᵀ(JP) the identity."""
    Jc = J.tocsc()
    rows, cols, vals = [], [], []
    for idx in blocks:
        Pb = _inv_sqrt((Jc[:, idx].T @ Jc[:, idx]).toarray())
        r, c = np.meshgrid(idx, idx, indexing="ij")
        rows.append(r.ravel()); cols.append(c.ravel()); vals.append(Pb.ravel())
    n = J.shape[1]
    return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _schur_parts(J: csr_matrix, bundle: _Bundle):
    """Camera-level indices c, board-pose indices f, and from H = JᵀJ: S = H_cc − H_cf H_ff⁻¹ H_fc
    (the Schur complement), Y = H_ff⁻¹ H_fc of shape (F, 6, nc) and H_ff^(-1/2) (F, 6, 6)."""
    n = bundle.n_params
    f_idx = bundle.frame_idx.ravel()
    is_f = np.zeros(n, bool)
    is_f[f_idx] = True
    c_idx = np.flatnonzero(~is_f)
    F = bundle.F
    Jc, Jf = J[:, c_idx], J[:, f_idx]
    Hcc = (Jc.T @ Jc).toarray()
    Hfc = (Jf.T @ Jc).toarray().reshape(F, 6, len(c_idx))
    Jf = Jf.tocoo()
    frame_of_col, slot = np.divmod(Jf.col, 6)
    compact = np.zeros((J.shape[0], 6))
    compact[Jf.row, slot] = Jf.data
    frame_of_row = np.zeros(J.shape[0], int)
    frame_of_row[Jf.row] = frame_of_col
    Hff = np.zeros((F, 6, 6))
    np.add.at(Hff, frame_of_row, compact[:, :, None] * compact[:, None, :])
    w, V = np.linalg.eigh(Hff)
    w = np.maximum(w, 1e-12 * np.maximum(w.max(axis=-1, keepdims=True), 1e-300))
    Hff_inv = (V / w[..., None, :]) @ np.swapaxes(V, -1, -2)
    Hff_isqrt = (V / np.sqrt(w)[..., None, :]) @ np.swapaxes(V, -1, -2)
    Y = Hff_inv @ Hfc
    S = Hcc - np.einsum("fia,fib->ab", Hfc, Y)
    return c_idx, f_idx, (S + S.T) / 2, Y, Hff_isqrt


def _schur_whitening(J: csr_matrix, bundle: _Bundle) -> csr_matrix:
    """Sparse P with (JP)ᵀ(JP) = I at the point where J was taken.

    With camera-level unknowns c (poses, intrinsics) and board poses f (6×6 blocks of a
    block-diagonal H_ff), Δx = P Δz where Δx_c = S^(-1/2) Δz_c and
    Δx_f = H_ff^(-1/2) Δz_f − H_ff⁻¹ H_fc S^(-1/2) Δz_c, S = H_cc − H_cf H_ff⁻¹ H_fc (the Schur
    complement). LSMR on JP then needs a handful of iterations per step where on J (or a
    block-diagonal scaling of it) it crawls: the camera–board coupling (focal length against
    board distance, principal point against rotation) is what makes the problem ill-conditioned.
    """
    n = bundle.n_params
    c_idx, f_idx, S, Y, Hff_isqrt = _schur_parts(J, bundle)
    F, nc = bundle.F, len(c_idx)
    S_isqrt = _inv_sqrt(S, 1e-14) if nc else np.zeros((0, 0))
    M = -(Y.reshape(6 * F, nc) @ S_isqrt)       # (6F, nc)
    rows = [np.repeat(c_idx, nc), np.repeat(f_idx, nc), np.repeat(f_idx.reshape(F, 6), 6, axis=1).ravel()]
    cols = [np.tile(c_idx, nc), np.tile(c_idx, 6 * F), np.tile(f_idx.reshape(F, 1, 6), (1, 6, 1)).ravel()]
    vals = [S_isqrt.ravel(), M.ravel(), Hff_isqrt.ravel()]
    return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _camera_covariance(bundle: _Bundle, x: np.ndarray, sigma_px: float) -> dict[int, np.ndarray]:
    """Covariance σ² S⁺ of the camera-level unknowns (board poses marginalised), as a map
    parameter index → row of the (nc, nc) matrix's index space: returns (c_idx, cov)."""
    c_idx, _, S, _, _ = _schur_parts(bundle.jac_sparse(x), bundle)
    d = np.sqrt(np.maximum(np.diag(S), 1e-300))
    cov = np.linalg.pinv(S / np.outer(d, d), rcond=1e-12, hermitian=True) / np.outer(d, d)
    return c_idx, cov * sigma_px ** 2


def _robust_derivatives(r: np.ndarray, loss: str, f_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """ρ'(z) and ρ''(z), z = (r / f_scale)², of scipy's losses, per residual component: the
    influence of a residual is ψ(r) = ρ'·r and its slope ψ'(r) = ρ' + 2zρ''."""
    z = (r / f_scale) ** 2
    if loss == "linear":
        return np.ones_like(z), np.zeros_like(z)
    if loss == "soft_l1":
        return 1 / np.sqrt(1 + z), -0.5 * (1 + z) ** -1.5
    if loss == "huber":
        big = z > 1
        zz = np.maximum(z, 1)
        return np.where(big, zz ** -0.5, 1.0), np.where(big, -0.5 * zz ** -1.5, 0.0)
    if loss == "cauchy":
        return 1 / (1 + z), -1 / (1 + z) ** 2
    if loss == "arctan":
        return 1 / (1 + z ** 2), -2 * z / (1 + z ** 2) ** 2
    raise ValueError(f"unknown loss {loss!r}")


def _camera_covariance_sandwich(bundle: _Bundle, x: np.ndarray, loss: str, f_scale: float,
                                view_of_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Covariance of the camera-level unknowns (board poses marginalised) that does not trust
    the residuals to be independent, equal-variance and Gaussian: the cluster-robust sandwich
    S⁻¹ (Σ_views g̃ g̃ᵀ) S⁻¹ of the robust (IRLS-weighted) problem.

    Why: corner errors are neither independent nor alike. Within an image they share the blur,
    the perspective and the detector's bias (a view's residuals are correlated), close single
    views are 2–5× more precise than boards at 3 m, and a robust loss has down-weighted some
    corners. The textbook σ² (JᵀJ)⁻¹ with one σ from the median residual takes the precise
    close views' σ for every view and every corner as independent, which on the held-out rig
    claimed 3–8× too little. Here each view's score g_v = J_vᵀ W_v r_v, reduced by the Schur
    complement to the camera unknowns (g̃_v = g_v,c − Y_fᵀ g_v,f), is the unit of information,
    inflated by its leverage (a view's board pose absorbs 6 of its residual dimensions).
    Returns (camera-level parameter indices, covariance).
    """
    r = bundle.residuals(x)
    rho1, rho2 = _robust_derivatives(r, loss, f_scale)
    w = rho1
    # the curvature of the robust cost is Σ ψ'(r) JᵀJ, not the IRLS Σ ρ' JᵀJ: a corner in the
    # loss's tail moves the solution less than its weight says (ψ' < ρ'), and taking ρ' would
    # understate the covariance
    slope = np.maximum(rho1 + 2 * (r / f_scale) ** 2 * rho2, 0.0)
    J = bundle.jac_sparse(x)
    Jw = csr_matrix(J.multiply(np.sqrt(slope)[:, None]))
    c_idx, f_idx, S, Y, _ = _schur_parts(Jw, bundle)
    # per-view scores, every unknown: rows of J scaled by w·r, summed per view
    obs_of_row = np.repeat(np.arange(len(view_of_obs)), 2)
    V = int(view_of_obs.max()) + 1
    A = csr_matrix((np.ones(len(obs_of_row)), (view_of_obs[obs_of_row], np.arange(len(obs_of_row)))),
                   shape=(V, bundle.n_residuals))
    G = (A @ csr_matrix(J.multiply((w * r)[:, None]))).toarray()
    frame_of_view = np.zeros(V, int)
    frame_of_view[view_of_obs] = bundle.f
    gf = G[:, f_idx].reshape(V, bundle.F, 6)[np.arange(V), frame_of_view]       # (V, 6)
    Gt = G[:, c_idx] - np.einsum("vi,vic->vc", gf, Y[frame_of_view])
    # leverage: a view's residual dimensions minus its share of its board pose's 6
    m_v = np.bincount(view_of_obs, minlength=V) * 2.0
    m_f = np.bincount(frame_of_view, weights=m_v, minlength=bundle.F)
    p_v = 6.0 * m_v / m_f[frame_of_view]
    Gt *= np.sqrt(m_v / np.maximum(m_v - p_v, 1.0))[:, None]
    B = Gt.T @ Gt * (V / max(V - 1, 1))
    d = np.sqrt(np.maximum(np.diag(S), 1e-300))
    S_inv = np.linalg.pinv(S / np.outer(d, d), rcond=1e-12, hermitian=True) / np.outer(d, d)
    cov = S_inv @ B @ S_inv
    return c_idx, (cov + cov.T) / 2


def _view_noise(bundle: _Bundle, x: np.ndarray, view_of_obs: np.ndarray, frame_of_obs: np.ndarray) -> np.ndarray:
    """Robust per-axis σ (px) of each view's corner residuals: 1.4826 × MAD, inflated for the
    residual dimensions its board pose absorbs, floored at half the median view's σ (a view of
    a few lucky corners must not get a huge weight)."""
    cp, fp, ip = bundle.unpack(x)
    r = np.abs(bundle._project(cp, fp, ip) - bundle.uv)
    V = int(view_of_obs.max()) + 1
    sig = np.empty(V)
    m_v = np.bincount(view_of_obs, minlength=V) * 2.0
    frame_of_view = np.zeros(V, int)
    frame_of_view[view_of_obs] = frame_of_obs
    m_f = np.bincount(frame_of_view, weights=m_v)
    order = np.argsort(view_of_obs, kind="stable")
    bounds = np.searchsorted(view_of_obs[order], np.arange(V + 1))
    for v in range(V):
        rv = r[order[bounds[v]:bounds[v + 1]]].ravel()
        p = 6.0 * m_v[v] / m_f[frame_of_view[v]]
        sig[v] = 1.4826 * np.median(rv) * np.sqrt(m_v[v] / max(m_v[v] - p, 1.0))
    floor = max(0.5 * float(np.median(sig)), 1e-4)
    return np.maximum(sig, floor)


def _robust_cost(r: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
    """f² ρ((r / f)²) per residual component: ≈ r² for small r, as scipy minimises (× ½)."""
    z = (r / f_scale) ** 2
    rho = {"linear": lambda z: z, "soft_l1": lambda z: 2 * (np.sqrt(1 + z) - 1), "cauchy": np.log1p,
           "huber": lambda z: np.where(z <= 1, z, 2 * np.sqrt(np.maximum(z, 1)) - 1),
           "arctan": np.arctan}[loss]
    return f_scale ** 2 * rho(z)


def _folds_over(intr_row: np.ndarray, n_terms: int, size) -> bool:
    K = np.array([[intr_row[0], 0, intr_row[2]], [0, intr_row[1], intr_row[3]], [0, 0, 1.0]])
    try:
        optimal_intrinsics(K, intr_row[4:4 + n_terms], int(size[0]), int(size[1]), alpha=0.0)
    except ValueError:
        return True
    return False


def _select_rational(bundle: _Bundle, x: np.ndarray, info: dict, cfg: RigConfig, refine, free_dist,
                     n_terms: list[int], names: list[str], sizes):
    """Per camera whose lens is refined with a polynomial model (4 or 5 terms): keep it, or take
    the 8-term rational model, by the Bayesian information criterion on that camera's robust
    cost (3 more unknowns: k4, k5, k6); a polynomial lens that folds over inside the image takes
    the rational one when that does not.

    Why: the intrinsics stage chooses its model on 15–30 close views, where a 5-term polynomial
    can follow a wide rational lens nearly as well and is chosen for being simpler; the rig then
    extrapolates it to the image corners, and the lens folds over (no undistorted image can
    be made) or bends the far views' rays, which the poses absorb.
    """
    cand = [k for k in range(bundle.C) if refine[k] and n_terms[k] < 8 and free_dist[k]]
    if not cand:
        return bundle, x, info, n_terms, {}
    f_scale = info["f_scale_px"][-1]
    cp, fp, ip = bundle.unpack(x)
    fd8 = [sorted(set(fd) | ({4, 5, 6, 7} if k in cand else set())) for k, fd in enumerate(free_dist)]
    b8 = _Bundle(bundle.c, bundle.f, bundle.X, bundle.uv, cp, fp, ip, fixed_camera=_fixed_camera(bundle),
                 refine=refine, free_dist=fd8, weight=bundle.weight)
    x8, _ = _solve(b8, cfg)
    r_poly = _robust_cost(bundle.residuals(x), cfg.robust_loss, f_scale).reshape(-1, 2).sum(axis=1)
    r_rat = _robust_cost(b8.residuals(x8), cfg.robust_loss, f_scale).reshape(-1, 2).sum(axis=1)
    rw = bundle.residuals(x)
    var = float((1.4826 * np.median(np.abs(rw))) ** 2)
    _, _, ip8 = b8.unpack(x8)
    chosen, report = [], {}
    for k in cand:
        m = bundle.c == k
        gain = float((r_poly[m].sum() - r_rat[m].sum()) / max(var, 1e-30))
        bic = (len(fd8[k]) - len(free_dist[k])) * math.log(2 * m.sum())    # the unknowns the rational lens adds
        fold_poly = _folds_over(ip[k], n_terms[k], sizes[k])
        fold_rat = _folds_over(ip8[k], 8, sizes[k])
        take = (not fold_rat) and (gain > bic or fold_poly)
        report[names[k]] = {"model": "rational" if take else f"{n_terms[k]} terms", "cost_drop_sigma2": gain,
                            "bic_threshold": bic, "polynomial_folds_over": fold_poly, "rational_folds_over": fold_rat}
        if take:
            chosen.append(k)
    if not chosen:
        return bundle, x, info, n_terms, report
    # the chosen models from the rational solution; the others keep k4–k6 at zero
    ip_final = ip8.copy()
    for k in range(bundle.C):
        if k not in chosen:
            ip_final[k] = ip[k]
    cp8, fp8, _ = b8.unpack(x8)
    fd = [fd8[k] if k in chosen else free_dist[k] for k in range(bundle.C)]
    final = _Bundle(bundle.c, bundle.f, bundle.X, bundle.uv, cp8, fp8, ip_final, fixed_camera=_fixed_camera(b8),
                    refine=refine, free_dist=fd, weight=bundle.weight)
    xf, infof = _solve(final, cfg)
    n_terms = [8 if k in chosen else n for k, n in enumerate(n_terms)]
    return final, xf, infof, n_terms, report


def _fixed_camera(b: _Bundle) -> int:
    return int(np.flatnonzero(b.cam_idx[:, 0] < 0)[0])


def _solve(bundle: _Bundle, cfg: RigConfig, *, solver: str | None = None) -> tuple[np.ndarray, dict]:
    """Robust refinement with the loss scale re-estimated from the solution until it settles
    (f_scale = ``robust_scale`` × median corner residual, at most four rounds).

    'sparse' (= 'auto'): the analytic sparse Jacobian, ``tr_solver='lsmr'``, in variables whitened
    by :func:`_schur_whitening` (as a LinearOperator J·P, which is sparser than the product);
    the whitening is renewed every ``_LEG_NFEV`` evaluations. The others are kept for the
    measurements in docs/accuracy.md: 'dense' (``tr_solver='exact'``, an SVD per iteration,
    O(m n²)), 'sparse_raw' (lsmr on J with x_scale='jac': crawls), 'sparse_block' (lsmr on J
    whitened per 6×6 block: converges on poses, crawls with intrinsics).
    """
    solver = solver or cfg.solver
    if solver == "auto":
        solver = "sparse"
    x = bundle.pack()
    t0 = time.perf_counter()
    nfev = njev = 0
    scales = []
    res = None
    blocks = _param_blocks(bundle) if solver == "sparse_block" else None
    for _ in range(4):
        r = bundle.residuals(x).reshape(-1, 2)
        med = float(np.median(np.linalg.norm(r, axis=1)))
        f_scale = max(cfg.robust_scale * med, cfg.min_robust_scale_px)
        if scales and abs(f_scale - scales[-1]) <= 0.2 * scales[-1]:
            break
        scales.append(f_scale)
        kw: dict[str, Any] = dict(loss=cfg.robust_loss, f_scale=f_scale, max_nfev=cfg.max_nfev,
                                  method="trf", xtol=1e-10, ftol=_FTOL, gtol=1e-10)
        if solver == "dense":
            res = least_squares(bundle.residuals, x, jac=bundle.jac_dense, tr_solver="exact", x_scale="jac", **kw)
            x = res.x
        elif solver == "sparse_raw":
            res = least_squares(bundle.residuals, x, jac=bundle.jac_sparse, tr_solver="lsmr", x_scale="jac", **kw)
            x = res.x
        elif solver == "sparse_block":
            x0 = x.copy()
            P = _block_jacobi(bundle.jac_sparse(x0), blocks)
            res = least_squares(lambda z, x0=x0, P=P: bundle.residuals(x0 + P @ z), np.zeros(bundle.n_params),
                                jac=lambda z, x0=x0, P=P: bundle.jac_sparse(x0 + P @ z) @ P, tr_solver="lsmr",
                                **kw)
            x = x0 + P @ res.x
        else:
            # whitened at the start of each leg; a leg that used its budget is restarted from
            # where it got to with a fresh whitening
            budget = cfg.max_nfev
            while True:
                x0 = x.copy()
                P = _schur_whitening(bundle.jac_sparse(x0), bundle)
                kw["max_nfev"] = min(_LEG_NFEV, budget)
                Pop = aslinearoperator(P)
                res = least_squares(lambda z, x0=x0, P=P: bundle.residuals(x0 + P @ z), np.zeros(bundle.n_params),
                                    jac=lambda z, x0=x0, P=P, Pop=Pop: aslinearoperator(bundle.jac_sparse(x0 + P @ z)) @ Pop,
                                    tr_solver="lsmr", **kw)
                x = x0 + P @ res.x
                nfev += res.nfev
                njev += res.njev or 0
                budget -= res.nfev
                if res.status != 0 or budget <= 0:
                    break
            continue
        nfev += res.nfev
        njev += res.njev or 0
    info = {"solver": solver, "tr_solver": "exact" if solver == "dense" else "lsmr",
            "loss": cfg.robust_loss, "f_scale_px": scales, "nfev": int(nfev), "njev": int(njev),
            "n_params": int(bundle.n_params), "n_residuals": int(bundle.n_residuals),
            "status": None if res is None else int(res.status),
            "time_s": round(time.perf_counter() - t0, 3)}
    return x, info


def _centre_of(p: np.ndarray) -> np.ndarray:
    return -Rotation.from_rotvec(p[:3]).as_matrix().T @ p[3:]


def _pose_std(p: np.ndarray, cov6: np.ndarray) -> tuple[float, float]:
    """1-σ rotation (deg, root-sum of the three axes) and camera-centre (mm) uncertainty of a
    world→camera pose (rotvec, t) with covariance cov6, the centre −Rᵀt propagated exactly."""
    G = np.zeros((3, 6))
    for j in range(6):
        h = np.zeros(6)
        h[j] = 1e-7
        G[:, j] = (_centre_of(p + h) - _centre_of(p - h)) / 2e-7
    rot = float(np.degrees(np.sqrt(max(np.trace(cov6[:3, :3]), 0))))
    cen = float(np.sqrt(max(np.trace(G @ cov6 @ G.T), 0)) * 1e3)
    return rot, cen


# --------------------------------------------------------------------------------------------
# step 2: pairs
# --------------------------------------------------------------------------------------------

def _average_pose(poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Robust average of rigid transforms; returns (pose, inlier mask)."""
    R = np.array([p[:3, :3] for p in poses])
    t = np.array([p[:3, 3] for p in poses])
    rots = Rotation.from_matrix(R)
    # medoid by rotation distance, then the mean of the inliers in its tangent space
    dists = np.array([(rots[i].inv() * rots).magnitude() for i in range(len(poses))])
    medoid = int(np.argmin(np.median(dists, axis=1) + 1e-3 * np.median(np.linalg.norm(t[:, None] - t[None], axis=2), axis=1)))
    ang = dists[medoid]
    tdev = np.linalg.norm(t - np.median(t, axis=0), axis=1)
    keep = (ang <= max(3 * np.median(ang), 1e-4)) & (tdev <= max(3 * np.median(tdev), 1e-4))
    if keep.sum() == 0:
        keep[medoid] = True
    mean_rv = (rots[medoid].inv() * rots[keep]).as_rotvec().mean(axis=0)
    out = np.eye(4)
    out[:3, :3] = (rots[medoid] * Rotation.from_rotvec(mean_rv)).as_matrix()
    out[:3, 3] = np.median(t[keep], axis=0)
    return out, keep


@dataclass
class _Data:
    names: list[str]
    views: dict          # (cam index, frame) → _View
    frames: list         # board instants with at least one view
    intr: np.ndarray     # (C, 12)
    free_dist: list[list[int]]


def _pair_estimate(data: _Data, a: int, b: int, common: list, cfg: RigConfig) -> tuple[np.ndarray, float]:
    rel = [data.views[a, f].camera_from_board @ invert_pose(data.views[b, f].camera_from_board) for f in common]
    a_from_b, keep = _average_pose(rel)
    frames = [f for f, k in zip(common, keep) if k] if keep.sum() >= cfg.min_covisible_frames else common
    cam, frm, X, uv = [], [], [], []
    for j, f in enumerate(frames):
        for slot, c in enumerate((a, b)):
            v = data.views[c, f]
            cam.append(np.full(len(v.X), slot))
            frm.append(np.full(len(v.X), j))
            X.append(v.X)
            uv.append(v.uv)
    cam_poses = np.array([np.zeros(6), _rvec_tvec(invert_pose(a_from_b))])
    frame_poses = np.array([_rvec_tvec(data.views[a, f].camera_from_board) for f in frames])
    bundle = _Bundle(np.concatenate(cam), np.concatenate(frm), np.concatenate(X), np.concatenate(uv),
                     cam_poses, frame_poses, data.intr[[a, b]], fixed_camera=0, refine=[False, False],
                     free_dist=[[], []])
    x, _ = _solve(bundle, cfg, solver="sparse")
    cp, _, _ = bundle.unpack(x)
    b_pose = pose_from_rvec_tvec(cp[1, :3], cp[1, 3:])      # b ← a (a is the pair's world)
    r = bundle.residuals(x).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
    return invert_pose(b_pose), rms


def _estimate_pairs(data: _Data, cfg: RigConfig) -> tuple[list[RigPair], list[dict]]:
    C = len(data.names)
    by_cam = [{f for (c, f) in data.views if c == k} for k in range(C)]
    pairs, unlinked = [], []
    for a in range(C):
        for b in range(a + 1, C):
            common = [f for f in data.frames if f in by_cam[a] and f in by_cam[b]]
            if len(common) < cfg.min_covisible_frames:
                unlinked.append({"a": data.names[a], "b": data.names[b], "n_frames": len(common)})
                continue
            a_from_b, rms = _pair_estimate(data, a, b, common, cfg)
            pairs.append(RigPair(data.names[a], data.names[b], a_from_b, rms, len(common)))
    return pairs, unlinked


def _pose_tree(names: list[str], pairs: list[RigPair], unlinked: list[dict], ref: int) -> dict[int, int]:
    """Parent of every camera on the cheapest paths from the reference; raises if disconnected."""
    C = len(names)
    W = np.zeros((C, C))
    index = {n: i for i, n in enumerate(names)}
    for p in pairs:
        a, b = index[p.a], index[p.b]
        W[a, b] = W[b, a] = max(p.rms_px, 1e-3) / math.sqrt(p.n_frames)
    dist, pred = shortest_path(csr_matrix(W), directed=False, indices=ref, return_predecessors=True)
    lost = [names[k] for k in range(C) if not np.isfinite(dist[k])]
    if lost:
        linked = [names[k] for k in range(C) if np.isfinite(dist[k])]
        weak = ", ".join(f"{u['a']}–{u['b']}: {u['n_frames']}" for u in unlinked
                         if (u["a"] in lost) != (u["b"] in lost))
        raise ValueError(f"camera(s) {', '.join(lost)} cannot be linked to {', '.join(linked)}: no chain of "
                         f"pairs with enough co-visible board frames (co-visible frames across the gap: "
                         f"{weak or 'none'}); show the board to both sides at once")
    return {k: int(pred[k]) for k in range(C) if k != ref}


def _loop_closures(names: list[str], pairs: list[RigPair]) -> list[LoopClosure]:
    """Every fundamental cycle of the pair graph (relative to a BFS spanning tree)."""
    index = {n: i for i, n in enumerate(names)}
    rel = {}
    adj: dict[int, list[int]] = {i: [] for i in range(len(names))}
    for p in pairs:
        a, b = index[p.a], index[p.b]
        rel[a, b] = p.a_from_b
        rel[b, a] = invert_pose(p.a_from_b)
        adj[a].append(b)
        adj[b].append(a)
    parent: dict[int, int | None] = {}
    tree_edges = set()
    for root in range(len(names)):
        if root in parent:
            continue
        parent[root] = None
        queue = [root]
        while queue:
            u = queue.pop(0)
            for v in sorted(adj[u]):
                if v not in parent:
                    parent[v] = u
                    tree_edges.add(frozenset((u, v)))
                    queue.append(v)

    def path_to_root(u):
        out = [u]
        while parent[out[-1]] is not None:
            out.append(parent[out[-1]])
        return out

    loops = []
    for p in pairs:
        a, b = index[p.a], index[p.b]
        if frozenset((a, b)) in tree_edges:
            continue
        pa, pb = path_to_root(a), path_to_root(b)
        common = next(x for x in pa if x in pb)
        cycle = pa[:pa.index(common) + 1] + pb[:pb.index(common)][::-1]    # a … common … b
        T = np.eye(4)
        for u, v in zip(cycle, cycle[1:] + [cycle[0]]):
            T = T @ rel[u, v]          # u ← v, chained: a ← … ← b ← a
        rot, tr = _pose_error(T)
        loops.append(LoopClosure(tuple(names[k] for k in cycle), rot, tr))
    return loops


# --------------------------------------------------------------------------------------------
# the whole pipeline
# --------------------------------------------------------------------------------------------

def _free_distortion(spec, n_given: int) -> list[int]:
    if spec == "all":
        idx = range(8)
    elif spec == "radial":
        idx = (0, 1, 4)
    elif spec == "none":
        idx = ()
    elif isinstance(spec, (tuple, list)) and all(isinstance(i, (int, np.integer)) and 0 <= i < 8 for i in spec):
        idx = spec
    else:
        raise ValueError(f"RigConfig.refine_distortion must be 'all', 'radial', 'none' or a tuple of indices "
                         f"0…7, got {spec!r}")
    return sorted({int(i) for i in idx if i < n_given})


#: k2 and k3 act mostly where a take's corners seldom go, the image's edge: a camera whose
#: refined lens moves the edge by more than this from the given lens (beyond the few px a
#: factory lens is off there) is refitted with k1 alone. On the demo's take (corners within
#: 56–73 % of the half-diagonal) k1–k3 left two lenses 6.8 and 12.4 px off at the corners,
#: where the alignment's wall tags are, k1 alone ≤ 1.4 px, with the same poses.
EDGE_GUARD_PX = 4.0


def _edge_shift_px(intr_row: np.ndarray, given_dist: np.ndarray, size: tuple[int, int]) -> float:
    """Largest move of the image border's pixels between the given and the refined distortion
    (the refined camera matrix for both)."""
    w, h = size
    t = np.linspace(0, 1, 25)
    border = np.concatenate([np.c_[t * (w - 1), np.zeros_like(t)], np.c_[t * (w - 1), np.full_like(t, h - 1)],
                             np.c_[np.zeros_like(t), t * (h - 1)], np.c_[np.full_like(t, w - 1), t * (h - 1)]])
    fx, fy, cx, cy = intr_row[:4]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    xy = cv2.undistortPoints(border.reshape(-1, 1, 2), K, given_dist, criteria=(3, 50, 1e-10)).reshape(-1, 2)
    moved = project(np.c_[xy, np.ones(len(xy))], K, intr_row[4:])
    return float(np.max(np.linalg.norm(moved - border, axis=1)))


def _edge_guard(bundle: "_Bundle", x: np.ndarray, info: dict, cfg: RigConfig, intr_given: np.ndarray,
                intr_in, names) -> tuple["_Bundle", np.ndarray, dict, dict]:
    """Refit with k1 alone the cameras whose k2/k3 moved the image edge by > EDGE_GUARD_PX."""
    cam_poses, frame_poses, intr_ref = bundle.unpack(x)
    report, guard = {}, []
    for k in range(bundle.C):
        if not (bundle.intr_idx[k, 5] >= 0 or bundle.intr_idx[k, 8] >= 0):      # k2 / k3 not refined
            continue
        shift = _edge_shift_px(intr_ref[k], intr_given[k, 4:], intr_in[k].size)
        report[names[k]] = {"edge_shift_px": shift, "k2_k3_dropped": shift > EDGE_GUARD_PX}
        if shift > EDGE_GUARD_PX:
            guard.append(k)
    if not guard:
        return bundle, x, info, report
    free = [[i for i in range(8) if bundle.intr_idx[k, 4 + i] >= 0 and not (k in guard and i in (1, 4))]
            for k in range(bundle.C)]
    intr_start = intr_ref.copy()
    intr_start[guard] = intr_given[guard]          # the given lens, k1 refined again from there
    refine = [bool(np.any(bundle.intr_idx[k] >= 0)) for k in range(bundle.C)]
    b = _Bundle(bundle.c, bundle.f, bundle.X, bundle.uv, cam_poses, frame_poses, intr_start,
                fixed_camera=_fixed_camera(bundle), refine=refine, free_dist=free, weight=bundle.weight)
    x2, info2 = _solve(b, cfg)
    return b, x2, info2, report


def _check_inputs(observations: Observations, intrinsics) -> tuple[list[str], list[Intrinsics]]:
    if not isinstance(observations, Mapping) or not observations:
        raise ValueError("observations must map camera name → {frame: (ids, corners_px)} for at least two cameras")
    names = [str(n) for n in observations]
    if len(names) < 2:
        raise ValueError(f"a rig needs at least two cameras, got {names}")
    if isinstance(intrinsics, Mapping):
        missing = [n for n in names if n not in intrinsics]
        if missing:
            raise ValueError(f"no intrinsics for camera(s) {', '.join(missing)}")
        intr = [intrinsics[n] for n in names]
    else:
        intr = list(intrinsics)
        if len(intr) != len(names):
            raise ValueError(f"{len(intr)} intrinsics for {len(names)} cameras")
    out = []
    for n, i in zip(names, intr):
        if not isinstance(i, Intrinsics):
            K, dist, size = i
            i = Intrinsics(int(size[0]), int(size[1]), np.asarray(K), np.asarray(dist))
        out.append(i)
    return names, out


def single_view_frame(camera: str, frame: Hashable) -> str:
    """The board-instant id a single-camera view gets in the joint problem (never a rig frame's)."""
    return f"single/{camera}/{frame}"


def _merge_views(observations: Observations, views: Observations | None) -> Observations:
    if not views:
        return observations
    unknown = [c for c in views if c not in observations]
    if unknown:
        raise ValueError(f"single-camera views for camera(s) {unknown} that are not in the rig ({list(observations)})")
    merged = {}
    for cam, frames in observations.items():
        merged[cam] = dict(frames)
        for f, item in (views.get(cam) or {}).items():
            merged[cam][single_view_frame(cam, f)] = item
    return merged


def calibrate_rig(observations: Observations, intrinsics, board, *, config: RigConfig | None = None,
                  views: Observations | None = None) -> RigCalibration:
    """Every camera's pose in one world from views of a board carried through the rig.

    Parameters
    ----------
    observations : mapping of str to mapping of frame to (ndarray (N,), ndarray (N, 2))
        Per camera, in rig order: board instant (a frame id shared by the cameras: views with
        the same id were taken at the same instant) → (corner ids, corner pixels in the raw,
        distorted image).
    intrinsics : mapping of str to Intrinsics, or a sequence in camera order
        Initial lens per camera (``Intrinsics`` or (K, dist, (width, height))). The number of
        distortion terms given is the number refined (4, 5 or 8).
    board : ndarray of shape (M, 3), mapping, or Board
        Board points in metres by corner id (see :func:`board_point_lookup`).
    config : RigConfig, optional
    views : mapping of str to mapping of frame to (ids, corners), optional
        Single-camera views (e.g. the close views taken for the intrinsics): each adds its own
        board pose to the joint refinement (as frame :func:`single_view_frame`), so that the
        lenses are refined on every view at once rather than taken from a separate fit.

    Returns
    -------
    RigCalibration

    Raises
    ------
    ValueError
        A camera never sees the board (usable views: none), or the pair graph is disconnected
        (the message names the cameras that cannot be linked).
    """
    cfg = config or RigConfig()
    names, intr_in = _check_inputs(observations, intrinsics)
    observations = _merge_views(observations, views)
    lookup = board_point_lookup(board)
    ref = 0 if cfg.reference is None else names.index(cfg.reference) if cfg.reference in names else None
    if ref is None:
        raise ValueError(f"RigConfig.reference {cfg.reference!r} is not a camera ({names})")
    C = len(names)
    intr = np.zeros((C, 12))
    free_dist = []
    for k, i in enumerate(intr_in):
        if abs(i.K[0, 1]) > 1e-9 * abs(i.K[0, 0]):
            raise ValueError(f"{names[k]}: K has a skew term ({i.K[0, 1]:g}); the rig model has none")
        intr[k, :4] = i.K[0, 0], i.K[1, 1], i.K[0, 2], i.K[1, 2]
        intr[k, 4:] = _rig_dist(i, names[k])
        free_dist.append(_free_distortion(cfg.refine_distortion, min(8, np.asarray(i.dist).size)))

    # 1. per-view poses
    views: dict = {}
    rejected: list[dict] = [{} for _ in range(C)]
    dropped = [0] * C
    order: dict = {}            # frame ids in first-seen order
    for k, n in enumerate(names):
        K = np.array([[intr[k, 0], 0, intr[k, 2]], [0, intr[k, 1], intr[k, 3]], [0, 0, 1.0]])
        for f, item in observations[n].items():
            order.setdefault(f, None)
            ids, corners = item
            ids = np.asarray(ids).ravel()
            corners = np.asarray(corners, np.float64).reshape(-1, 2)
            if len(ids) != len(corners):
                raise ValueError(f"{n} frame {f!r}: {len(ids)} ids but {len(corners)} corners")
            if len(ids) == 0:
                rejected[k][f] = "no corners"
                continue
            X = lookup(ids)
            got = _view_pose(X, corners, K, intr[k, 4:], cfg)
            if isinstance(got, str):
                rejected[k][f] = got
                continue
            T, rms, keep, nd = got
            views[k, f] = _View(k, f, X[keep], corners[keep], T, rms, nd)
            dropped[k] += nd
    blind = [names[k] for k in range(C) if not any(c == k for c, _ in views)]
    if blind:
        details = "; ".join(f"{n}: {len(observations[n])} images"
                            + (f", e.g. {next(iter(rejected[names.index(n)].values()))}"
                               if rejected[names.index(n)] else "") for n in blind)
        raise ValueError(f"camera(s) {', '.join(blind)} never see the board usably ({details}); "
                         "check the camera's images and that the board spec matches the printed board")
    frames = [f for f in order if any((k, f) in views for k in range(C))]
    data = _Data(names, views, frames, intr, free_dist)

    # 2.–3. pairs and pose tree
    pairs, unlinked = _estimate_pairs(data, cfg)
    parent = _pose_tree(names, pairs, unlinked, ref)
    rel = {}
    for p in pairs:
        a, b = names.index(p.a), names.index(p.b)
        rel[a, b] = p.a_from_b
        rel[b, a] = invert_pose(p.a_from_b)
    world_to_cam = {ref: np.eye(4)}

    def pose_of(k):
        if k not in world_to_cam:
            par = parent[k]
            world_to_cam[k] = rel[k, par] @ pose_of(par)        # k ← parent ← world
            for p in pairs:
                if {p.a, p.b} == {names[k], names[par]}:
                    p.in_tree = True
        return world_to_cam[k]
    for k in range(C):
        pose_of(k)

    # 4. joint refinement
    frame_index = {f: j for j, f in enumerate(frames)}
    frame_poses = np.zeros((len(frames), 6))
    for f in frames:
        best = min((views[k, f] for k in range(C) if (k, f) in views), key=lambda v: v.rms_px)
        frame_poses[frame_index[f]] = _rvec_tvec(invert_pose(world_to_cam[best.camera]) @ best.camera_from_board)
    cam_arr, frm_arr, X, uv = [], [], [], []
    keys = sorted(views, key=lambda kf: (kf[0], frame_index[kf[1]]))
    for k, f in keys:
        v = views[k, f]
        cam_arr.append(np.full(len(v.X), k))
        frm_arr.append(np.full(len(v.X), frame_index[f]))
        X.append(v.X)
        uv.append(v.uv)
    cam_arr = np.concatenate(cam_arr)
    frm_arr = np.concatenate(frm_arr)
    n_views = [sum(1 for c, _ in views if c == k) for k in range(C)]
    if cfg.refine_intrinsics is None:
        refine = [n >= cfg.min_views_for_intrinsics for n in n_views]
    else:
        refine = [bool(cfg.refine_intrinsics)] * C
    X, uv = np.concatenate(X), np.concatenate(uv)
    cam_poses = np.array([_rvec_tvec(world_to_cam[k]) for k in range(C)])
    solver_info = {}
    if any(refine):
        # poses first with the given lenses: the robust scale of the full problem is then set
        # from a solution, not from a start whose lens errors PnP had hidden in the poses
        pose_bundle = _Bundle(cam_arr, frm_arr, X, uv, cam_poses, frame_poses, intr, fixed_camera=ref,
                              refine=[False] * C, free_dist=free_dist)
        x, info = _solve(pose_bundle, cfg)
        cam_poses, frame_poses, _ = pose_bundle.unpack(x)
        solver_info["poses_first"] = info
    bundle = _Bundle(cam_arr, frm_arr, X, uv, cam_poses, frame_poses, intr,
                     fixed_camera=ref, refine=refine, free_dist=free_dist)
    x, info = _solve(bundle, cfg)
    view_of_obs = np.zeros(len(cam_arr), int)
    for i, (k, f) in enumerate(keys):
        view_of_obs[(cam_arr == k) & (frm_arr == frame_index[f])] = i
    view_sigma = None
    if cfg.weight_views:
        # Corners of a board 3 m away are several times noisier than those of a close view: one
        # loss scale for all either treats the far (rig) corners as outliers or lets the close
        # ones count for too little. Each view's residuals are divided by its own robust σ.
        for _ in range(2):
            view_sigma = _view_noise(bundle, x, view_of_obs, frm_arr)
            weight = float(np.median(view_sigma)) / view_sigma[view_of_obs]
            cam_poses, frame_poses, intr_ref = bundle.unpack(x)
            bundle = _Bundle(cam_arr, frm_arr, X, uv, cam_poses, frame_poses, intr_ref,
                             fixed_camera=ref, refine=refine, free_dist=free_dist, weight=weight)
            x, info = _solve(bundle, cfg)
    n_terms = [min(8, np.asarray(i.dist).size) for i in intr_in]
    if cfg.select_distortion:
        bundle, x, info, n_terms, solver_info["distortion_selection"] = _select_rational(
            bundle, x, info, cfg, refine, free_dist, n_terms, names, [i.size for i in intr_in])
    if cfg.refine_distortion == "radial":
        bundle, x, info, solver_info["distortion_edge_guard"] = _edge_guard(bundle, x, info, cfg, intr, intr_in, names)
    solver_info.update(info)
    cam_poses, frame_poses, intr_ref = bundle.unpack(x)
    rw = bundle.residuals(x).reshape(-1, 2)
    r = bundle._project(cam_poses, frame_poses, intr_ref) - uv          # pixels, unweighted
    err = np.linalg.norm(r, axis=1)
    # noise per axis: robust (MAD) so that outlier corners do not inflate the uncertainties
    sigma = float(1.4826 * np.median(np.abs(rw)) * np.sqrt(bundle.n_residuals / max(bundle.n_residuals - bundle.n_params, 1)))
    if cfg.uncertainty == "sandwich":
        c_idx, cov_c = _camera_covariance_sandwich(bundle, x, cfg.robust_loss, info["f_scale_px"][-1], view_of_obs)
    else:
        c_idx, cov_c = _camera_covariance(bundle, x, sigma)
    pos = -np.ones(bundle.n_params, int)
    pos[c_idx] = np.arange(len(c_idx))

    def cov(ix):
        p = pos[ix]
        return cov_c[np.ix_(p, p)]

    refined_intr = []
    for k in range(C):
        fx, fy, cx, cy = intr_ref[k, :4]
        nd = n_terms[k]
        dist = intr_ref[k, 4:4 + nd].copy()
        refined_intr.append(Intrinsics(intr_in[k].width_px, intr_in[k].height_px,
                                       np.array([[fx, 0.0, cx], [0, fy, cy], [0, 0, 1.0]]), dist))

    # 5. diagnostics
    view_errors = []
    for k, f in keys:
        m = (cam_arr == k) & (frm_arr == frame_index[f])
        e = err[m]
        view_errors.append(ViewError(names[k], f, float(np.sqrt(np.mean(e ** 2))), float(e.max()), int(m.sum())))
    cameras = []
    for k in range(C):
        m = cam_arr == k
        T = pose_from_rvec_tvec(cam_poses[k, :3], cam_poses[k, 3:])
        if k == ref:
            rot_std, cen_std = 0.0, 0.0
        else:
            rot_std, cen_std = _pose_std(cam_poses[k], cov(bundle.cam_idx[k]))
        istd = {}
        if refine[k]:
            istd = dict(zip(("fx", "fy", "cx", "cy"), np.sqrt(np.maximum(np.diag(cov(bundle.intr_idx[k, :4])), 0)).tolist()))
        cameras.append(RigCamera(names[k], refined_intr[k], intr_in[k], T,
                                 float(np.sqrt(np.mean(err[m] ** 2))), n_views[k], int(m.sum()), bool(refine[k]),
                                 rot_std, cen_std, rejected[k], istd, dropped[k]))

    # loop closure: pairs again, with the refined intrinsics, composed around each cycle
    data_ref = _Data(names, views, frames, intr_ref, free_dist)
    if any(refine):
        pairs_ref = []
        for p in pairs:
            a, b = names.index(p.a), names.index(p.b)
            common = [f for f in frames if (a, f) in views and (b, f) in views]
            a_from_b, rms = _pair_estimate(data_ref, a, b, common, cfg)
            pairs_ref.append(RigPair(p.a, p.b, a_from_b, rms, p.n_frames, p.in_tree))
        pairs = pairs_ref
    loops = _loop_closures(names, pairs)
    world_from_board = {f: pose_from_rvec_tvec(frame_poses[j, :3], frame_poses[j, 3:]) for f, j in frame_index.items()}
    solver_info["sigma_px"] = sigma
    return RigCalibration(names[ref], cameras, pairs, unlinked, float(np.sqrt(np.mean(err ** 2))), loops,
                          view_errors, world_from_board, solver_info, cfg,
                          {names[k]: world_to_cam[k] for k in range(C)},
                          {names[k]: uv[cam_arr == k] for k in range(C)})


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------

_CAM_NAME = re.compile(r"^cam(\d+)$")


def _json_frame(f):
    return f if isinstance(f, (int, str)) and not isinstance(f, bool) else (int(f) if isinstance(f, np.integer) else str(f))


def _finite(x):
    return None if x is None or not np.isfinite(x) else float(x)


def calibration_dict(result: RigCalibration, *, serials=None, board_spec: str | None = None,
                     source: str | None = None, depth_bias: Mapping | None = None,
                     depth_calibration: Mapping | None = None) -> dict:
    """The ``calibration.json`` contents (see :func:`write_calibration`); ``depth_calibration``
    (camera → :class:`calibrate.depth_camera.DepthCalibration`) adds each camera's ``depth``,
    ``depth_to_color``, ``depth_source``, ``depth_std`` and ``factory``."""
    from calibrate.depth_rig import calibration_entry
    serial_of = _serial_map(result.names, serials)
    cams = []
    for c in result.cameras:
        w, h = c.image_size
        if c.dist.size and np.any(c.dist != 0):
            try:
                K_opt = optimal_intrinsics(c.K, c.dist, w, h, alpha=0.0)
            except ValueError:
                pts = result.corners_px.get(c.name, np.zeros((0, 2)))
                cells = np.unique(np.floor(pts / [w / 10, h / 10]).astype(int), axis=0) if len(pts) else []
                raise ValueError(
                    f"{c.name}: the calibrated lens (dist {np.round(c.dist, 4).tolist()}) folds over before the "
                    f"image border, so no undistorted image can be made; its corners cover {len(cells)} of 100 "
                    f"image cells: the distortion is extrapolated there. Add views with the board near the "
                    f"image edges and corners (or give intrinsics from station-calibrate intrinsics)") from None
        else:
            K_opt = c.K.copy()
        cams.append({
            "name": c.name, "serial": serial_of.get(c.name, ""), "image_size": [int(w), int(h)],
            "K": c.K.tolist(), "dist": c.dist.tolist(), "K_optimal": K_opt.tolist(),
            "world_to_camera": c.world_to_camera.tolist(),
            "rms_px": c.rms_px, "n_views": c.n_views, "n_corners": c.n_corners,
            "dropped_corners": c.dropped_corners, "intrinsics_refined": c.intrinsics_refined,
            "intrinsics_std_px": c.intrinsics_std,
            "pose_std": {"rotation_deg": c.rotation_std_deg, "translation_mm": c.translation_std_mm},
            "initial": {"K": c.initial_intrinsics.K.tolist(), "dist": c.initial_intrinsics.dist.tolist()},
            "rejected_views": {str(_json_frame(f)): why for f, why in c.rejected_views.items()},
        })
        if depth_calibration and c.name in depth_calibration:
            cams[-1].update(calibration_entry(depth_calibration[c.name]))
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "date": datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "board": board_spec, "world": result.world, "source": source,
        "cameras": cams,
        "pairs": [{"a": p.a, "b": p.b, "rms_px": p.rms_px, "n_frames": p.n_frames, "in_tree": p.in_tree,
                   "a_from_b": p.a_from_b.tolist()} for p in result.pairs],
        "unlinked_pairs": result.unlinked_pairs,
        "rms_px": result.rms_px,
        "loop_closure": {"rotation_deg": _finite(result.loop_closure_rotation_deg),
                         "translation_mm": _finite(result.loop_closure_translation_mm),
                         "cycles": [{"cameras": list(lc.cameras), "rotation_deg": lc.rotation_deg,
                                     "translation_mm": lc.translation_mm} for lc in result.loop_closures]},
        "views": [{"camera": v.camera, "frame": _json_frame(v.frame), "rms_px": v.rms_px, "max_px": v.max_px,
                   "n_corners": v.n_corners} for v in result.view_errors],
        "depth_bias": {cam: jsonable(b.to_dict()) for cam, b in (depth_bias or {}).items()},
        "solver": result.solver,
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in result.config.to_dict().items()},
    }


def _serial_map(names: list[str], serials) -> dict[str, str]:
    if serials is None:
        return {}
    if isinstance(serials, Mapping):
        return {n: str(serials[n]) for n in names if n in serials and serials[n] is not None}
    serials = list(serials)
    if len(serials) != len(names):
        raise ValueError(f"{len(serials)} serials for {len(names)} cameras")
    return {n: str(s) for n, s in zip(names, serials) if s is not None}


def write_calibration(result: RigCalibration, out_dir, *, serials=None, board_spec: str,
                      scene: str = "calibration", source: str | None = None, plots: bool = True,
                      depth_bias: Mapping | None = None, depth_calibration: Mapping | None = None) -> dict:
    """Write ``calibration.json``, the SceneHub4D ``camera_pose`` files and PNG plots.

    Parameters
    ----------
    result : RigCalibration
    out_dir : path
        Created if needed. Gets ``calibration.json``, ``camera_pose/intrinsics/<scene>_config.json``
        (values at 2× image scale, as published) and ``camera_pose/extrinsics/extrinsics_<scene>.npy``
        ((N, 4, 4) world→camera, metres), and ``plots/coverage_<cam>.png``, ``plots/view_errors.png``.
    serials : mapping of camera → serial, or a sequence in camera order, optional
        Device serials; the SceneHub4D config keys cameras by serial, so cameras without one
        are keyed by their name there (and have "" in calibration.json).
    board_spec : str
        The board, as ``calibrate.targets.parse_board`` reads it.
    scene : str
        Scene name of the SceneHub4D files.
    source : str, optional
        Where the observations came from (recorded in the JSON).
    depth_bias : mapping of camera → calibrate.depth_bias.DepthBias, optional
        Recorded under ``depth_bias`` (scale, offset_mm, their σ, …) per camera.
    depth_calibration : mapping of camera → calibrate.depth_camera.DepthCalibration, optional
        Each camera's depth lens and depth→colour (see :func:`calibration_dict`).

    Returns
    -------
    dict
        Paths written: ``calibration``, ``config``, ``extrinsics`` (None with ``scenehub4d_skipped``
        saying why when camera names are not cam0 … camN−1), ``plots`` (list).
    """
    from capture.session import write_camera_pose

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = calibration_dict(result, serials=serials, board_spec=board_spec, source=source, depth_bias=depth_bias,
                           depth_calibration=depth_calibration)
    path = write_calibration_file(out / CALIBRATION_NAME, doc)
    written: dict[str, Any] = {"calibration": path, "config": None, "extrinsics": None, "plots": []}
    names = result.names
    indices = [_CAM_NAME.match(n) for n in names]
    if all(indices) and sorted(int(m.group(1)) for m in indices) == list(range(len(names))):
        serial_of = _serial_map(names, serials)
        ser = [serial_of.get(n) or n for n in names]
        intr = [c.intrinsics for c in result.cameras]
        opt = [Intrinsics(c["image_size"][0], c["image_size"][1], np.asarray(c["K_optimal"]), np.zeros(8))
               for c in doc["cameras"]]
        cfg_path, ext_path = write_camera_pose(out, scene, names, ser, intr, opt,
                                               np.array([c.world_to_camera for c in result.cameras]))
        written["config"], written["extrinsics"] = cfg_path, ext_path
    else:
        written["scenehub4d_skipped"] = f"camera names {names} are not cam0 … cam{len(names) - 1}"
    if plots:
        from calibrate import plots as _plots
        written["plots"] = _plots.write_rig_plots(result, out / "plots")
    return written


# --------------------------------------------------------------------------------------------
# from images: station-calibrate rig
# --------------------------------------------------------------------------------------------

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def observations_from_images(images: Mapping[str, Mapping[Hashable, np.ndarray]], board, *,
                             detect: Callable | None = None) -> Observations:
    """Detect the board in every image: camera → frame → image (BGR or grey) becomes
    camera → frame → (ids, corners). Images with no corners are left out."""
    if detect is None:
        from calibrate.targets import detect
    obs: dict = {}
    for cam, frames in images.items():
        obs[cam] = {}
        for f, img in frames.items():
            d = detect(board, img)
            if d is not None and len(d.ids):
                obs[cam][f] = (np.asarray(d.ids).ravel(), np.asarray(d.corners, np.float64).reshape(-1, 2))
    return obs


def load_intrinsics_json(path) -> Intrinsics:
    """Intrinsics from ``station-calibrate intrinsics`` output (``image_size``, ``K``, ``dist``)
    or a ``calibration.json`` camera entry."""
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from None
    try:
        w, h = (int(v) for v in d["image_size"])
        return Intrinsics(w, h, np.asarray(d["K"], np.float64), np.asarray(d["dist"], np.float64))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: needs image_size [w, h], K (3×3) and dist ({e})") from None


def initial_intrinsics(observations: Mapping[Hashable, tuple[np.ndarray, np.ndarray]], board,
                       image_size: tuple[int, int], name: str = "camera", board_spec: str | None = None) -> Intrinsics:
    """A starting lens from one camera's views when none is given: the intrinsics stage
    (:func:`calibrate.intrinsics.calibrate_intrinsics`: Zhang, model chosen by held-out error);
    the joint refinement then refines fx, fy, cx, cy, k1, k2, k3."""
    from calibrate.intrinsics import View, calibrate_intrinsics

    lookup = board_point_lookup(board)
    views = [View(str(f), lookup(ids), corners) for f, (ids, corners) in observations.items()]
    try:
        res = calibrate_intrinsics(views, tuple(int(v) for v in image_size), board=board_spec)
    except ValueError as e:
        raise ValueError(f"{name}: intrinsics from the rig images failed ({e}); pass --intrinsics "
                         f"{name}=intr.json from station-calibrate intrinsics") from None
    for w in res.warnings:
        print(f"{name}: intrinsics: {w}")
    return Intrinsics(int(image_size[0]), int(image_size[1]), res.K, np.asarray(res.dist).ravel())


def _parse_pairs(items, what: str) -> dict[str, str]:
    out = {}
    for it in items or []:
        if "=" not in it:
            raise ValueError(f"{what}: expected NAME=PATH, got {it!r}")
        k, v = it.split("=", 1)
        if not k or k in out:
            raise ValueError(f"{what}: camera name {k!r} is empty or given twice")
        out[k] = v
    return out


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: unreadable image")
    return img


def _images_from_dirs(dirs: dict[str, str]) -> tuple[dict, dict]:
    """camera → {file stem: lazily read image}, camera → image size."""
    images, sizes = {}, {}
    for cam, d in dirs.items():
        root = Path(d)
        if not root.is_dir():
            raise ValueError(f"{cam}: {root} is not a directory")
        files = sorted(p for p in root.iterdir() if p.suffix.lower() in _IMAGE_EXT)
        if not files:
            raise ValueError(f"{cam}: no images ({', '.join(_IMAGE_EXT)}) in {root}")
        images[cam] = {p.stem: p for p in files}
        first = _read_image(files[0])
        sizes[cam] = (first.shape[1], first.shape[0])
    return images, sizes


def _detect_each(board, loaders: Mapping, size: tuple[int, int], cam: str, what: str) -> dict:
    """frame → (ids, corners) where the board is found in ``loaders``' images (frame → a
    function reading the image, or returning None for a frame without one)."""
    found = {}
    for f, load in loaders.items():
        img = load()
        if img is None:
            continue
        if (img.shape[1], img.shape[0]) != tuple(size):
            raise ValueError(f"{cam} frame {f}: image is {img.shape[1]}×{img.shape[0]} px, the camera's "
                             f"others {size[0]}×{size[1]}")
        from calibrate.targets import detect
        d = detect(board, img)
        if d is not None and len(d.ids):
            found[f] = (np.asarray(d.ids).ravel(), np.asarray(d.corners, np.float64).reshape(-1, 2))
    print(f"{cam}: board found in {len(found)} of {len(loaders)} {what}")
    return found


def _board_spec(given: str | None, ses) -> str:
    """The board of a take: as given, else the one session ``ses`` recorded (a calibration take
    records it in its capture settings)."""
    if given:
        return given
    if ses is not None:
        spec = ((ses.manifest or {}).get("capture") or {}).get("calibration_board")
        if spec:
            return spec
        raise ValueError(f"{ses.root}: the session does not record its calibration board; give --board")
    raise ValueError("--board is needed: image folders do not say which board they show")


def rig_command(args) -> int:
    """``station-calibrate rig``: ``args.images`` (NAME=DIR …, or one session directory),
    ``args.board`` (spec; default: the session's recorded board), ``args.intrinsics`` (NAME=intr.json …, optional), ``args.out``;
    optional ``args.refine_intrinsics`` (True/False/None), ``args.scene``."""
    from calibrate.targets import parse_board

    items = list(getattr(args, "images", None) or [])
    session_dir = getattr(args, "session", None)
    if session_dir is None and len(items) == 1 and "=" not in items[0]:
        session_dir = items[0]
    ses = None
    if session_dir is not None:
        from capture.session import open_session
        ses = open_session(session_dir)
    board_spec = _board_spec(getattr(args, "board", None), ses)
    board = parse_board(board_spec)
    serials: dict[str, str] = {}
    given = {k: load_intrinsics_json(v) for k, v in _parse_pairs(getattr(args, "intrinsics", None),
                                                                   "--intrinsics").items()}
    known: dict[str, Intrinsics] = {}
    if ses is not None:
        loaders, sizes = {}, {}
        raw = ses.has_spool
        for cam in ses.camera_names:
            sc = ses.cameras[cam]
            serials[cam] = sc.serial
            if raw:
                frames = [n for n in ses.spool_frames(cam)]

                def load(n, cam=cam):
                    color, _ = ses.read_spool(cam, n)
                    if color is None:
                        return None
                    if isinstance(color, bytes):
                        color = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR)
                    return color
                known[cam] = sc.intrinsics
            else:
                frames = ses.camera_frames(cam)

                def load(n, cam=cam):
                    return ses.read_rgb(cam, n)
                # rgbd/ images are undistorted at the optimal camera: no distortion to refine
                known[cam] = Intrinsics(*sc.optimal.size, sc.optimal.K, np.zeros(0))
            loaders[cam] = {n: (lambda n=n, load=load: load(n)) for n in frames}
            sizes[cam] = known[cam].size
        source = f"session {ses.root} ({'spool: raw colour' if raw else 'rgbd: undistorted colour'})"
    else:
        dirs = _parse_pairs(items, "--images")
        if len(dirs) < 2:
            raise ValueError("--images needs at least two NAME=DIR entries (or one session directory)")
        paths, sizes = _images_from_dirs(dirs)
        loaders = {cam: {f: (lambda p=p: _read_image(p)) for f, p in files.items()} for cam, files in paths.items()}
        source = "images " + " ".join(f"{c}={d}" for c, d in dirs.items())
    if view_dirs_given := _parse_pairs(getattr(args, "views", None), "--views"):
        source += "; single views " + " ".join(f"{c}={d}" for c, d in view_dirs_given.items())
    unknown = sorted(set(given) - set(loaders))
    if unknown:
        raise ValueError(f"--intrinsics names camera(s) {unknown} that have no images (cameras: {list(loaders)})")
    view_dirs = _parse_pairs(getattr(args, "views", None), "--views")
    unknown = sorted(set(view_dirs) - set(loaders))
    if unknown:
        raise ValueError(f"--views names camera(s) {unknown} that have no rig images (cameras: {list(loaders)})")
    view_paths, view_sizes = _images_from_dirs(view_dirs) if view_dirs else ({}, {})
    for cam, size in view_sizes.items():
        if tuple(size) != tuple(sizes[cam]):
            raise ValueError(f"{cam}: --views images are {size[0]}×{size[1]} px, its rig images "
                             f"{sizes[cam][0]}×{sizes[cam][1]}")

    obs = {cam: _detect_each(board, frames, sizes[cam], cam, "images") for cam, frames in loaders.items()}
    single = {cam: _detect_each(board, {f: (lambda p=p: _read_image(p)) for f, p in files.items()}, sizes[cam], cam,
                                "single views") for cam, files in view_paths.items()}

    intr = {}
    for cam in obs:
        if cam in given:
            i = given[cam]
            if i.size != tuple(sizes[cam]):
                raise ValueError(f"{cam}: intrinsics are for {i.size[0]}×{i.size[1]} px but the images are "
                                 f"{sizes[cam][0]}×{sizes[cam][1]}")
            intr[cam] = i
        elif cam in known:
            intr[cam] = known[cam]
        else:
            # every view of the camera, close ones included, for the starting lens
            both = dict(obs[cam])
            both.update({single_view_frame(cam, f): v for f, v in single.get(cam, {}).items()})
            intr[cam] = initial_intrinsics(both, board, sizes[cam], cam, board_spec)
    refine = getattr(args, "refine_intrinsics", None)
    result = calibrate_rig(obs, intr, board, config=RigConfig(refine_intrinsics=refine), views=single or None)
    biases, depth_cal = None, None
    if ses is not None:
        from calibrate.depth_bias import format_depth_bias, session_depth_bias
        if raw:
            # the spool's raw depth (and IR) give the depth lens, depth→colour and a bias measured
            # in the depth camera's own geometry
            from calibrate.depth_rig import format_session_depth, session_depth_calibration
            depth_cal = session_depth_calibration(ses, result, board, obs)
            biases = {cam: d.depth_bias() for cam, d in depth_cal.items() if d.n_plane_views}
            if set(biases) != set(result.names):      # no raw depth: the registered rgbd/ depth, if any
                biases = {**session_depth_bias(ses, result, board.object_points()), **biases}
        else:
            biases = session_depth_bias(ses, result, board.object_points())
    written = write_calibration(result, args.out, serials=serials or None, board_spec=board_spec,
                                scene=getattr(args, "scene", None) or "calibration", source=source,
                                depth_bias=biases, depth_calibration=depth_cal)
    print(format_summary(result))
    if depth_cal:
        print(format_session_depth(depth_cal))
    if biases:
        print(format_depth_bias(biases))
    print(f"wrote {written['calibration']}")
    return 0


def format_summary(result: RigCalibration) -> str:
    """A short table: per camera views, RMS, pose σ; pairs; loop closure."""
    lines = [f"rig RMS {result.rms_px:.3f} px, world = {result.world}",
             f"{'camera':8} {'views':>5} {'rms px':>7} {'σ rot °':>8} {'σ ctr mm':>9} {'fx':>9} {'intr':>6}"]
    for c in result.cameras:
        lines.append(f"{c.name:8} {c.n_views:5d} {c.rms_px:7.3f} {c.rotation_std_deg:8.4f} {c.translation_std_mm:9.2f} "
                     f"{c.K[0, 0]:9.2f} {'refined' if c.intrinsics_refined else 'given':>6}")
    for p in result.pairs:
        lines.append(f"pair {p.a}–{p.b}: {p.n_frames} frames, {p.rms_px:.3f} px{' (tree)' if p.in_tree else ''}")
    for u in result.unlinked_pairs:
        lines.append(f"pair {u['a']}–{u['b']}: {u['n_frames']} co-visible frames, not estimated")
    if result.loop_closures:
        lines.append(f"loop closure: {result.loop_closure_rotation_deg:.4f}° / {result.loop_closure_translation_mm:.2f} mm "
                     f"(worst of {len(result.loop_closures)} cycles)")
    else:
        lines.append("loop closure: no cycle among the pairs")
    return "\n".join(lines)
