"""Single-camera intrinsics: Zhang's method (``cv2.calibrateCameraExtended``), Brown–Conrady.

Pipeline of :func:`calibrate_intrinsics`, each step reported in the result:

1. views with too few or collinear corners are set aside;
2. outlier views are rejected one at a time (per-view RMS above
   ``max(outlier_factor × median, outlier_floor_px)`` under the richest candidate model), refitting
   after each;
3. only a truly singular problem is refused (``ValueError``): fewer than ``min_views`` (2) usable
   views, fewer observations than unknowns, OpenCV failing under every camera-matrix model, or a
   focal length whose σ exceeds ``max_focal_std_rel`` (100 %: the normal equations are singular to
   within the corner noise, e.g. every board fronto-parallel). Weak data — few views, boards at
   nearly one orientation, a focal σ above ``warn_focal_std_rel`` — get an answer with its σ and
   warnings that say what to capture; the camera matrix is then fitted with fewer unknowns where
   that gives the smaller total σ of the focal length (:data:`K_MODELS`: fx = fy, then also the
   principal point at the image centre), and the σ carries what fixing costs: the assumed spread
   of the fixed values (``aspect_prior_std_rel``, ``centre_prior_std_rel``) propagated through the
   fit's Jacobian;
4. every candidate model is fitted on all views (cold, and warm-started from the other models:
   OpenCV initialises without distortion and can end in a wrong minimum on a strong lens) and
   scored by its held-out reprojection RMS: k-fold by view, fit on the other views, pose each
   held-out view with ``solvePnP`` under the fitted intrinsics, reproject its corners that lie
   inside the training corners' convex hull;
5. the simplest model is chosen whose held-out RMS is within ``max(margin_rel × best, margin_px)``
   of the best and whose fx, fy, cx, cy agree with the best model's within ``agree_sigma``
   standard deviations (a too simple model can reproject almost as well while its focal length
   absorbs the missing distortion).

Conventions are :mod:`calibrate.camera`'s: pixel centres at integers, distortion in OpenCV order
(k1, k2, p1, p2, k3[, k4, k5, k6]), board poses board_to_camera 4×4 in metres. RMS figures are
the root mean square of the per-corner reprojection distance (OpenCV's definition).
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .camera import dist8, project

__all__ = ["MODELS", "K_MODELS", "View", "Candidate", "IntrinsicsConfig", "IntrinsicsResult", "calibrate_intrinsics",
           "views_from_images", "intrinsics_from_images", "format_intrinsics", "add_intrinsics_parser"]

#: Candidate distortion models, simplest first: name → calibrateCamera flags.
MODELS: dict[str, int] = {
    "k1k2": cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3,
    "k1k2p1p2": cv2.CALIB_FIX_K3,
    "k1k2p1p2k3": 0,
    "rational": cv2.CALIB_RATIONAL_MODEL,
}
_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
_MODEL_DIST = {"k1k2": ("k1", "k2"), "k1k2p1p2": ("k1", "k2", "p1", "p2"),
               "k1k2p1p2k3": ("k1", "k2", "p1", "p2", "k3"), "rational": _DIST_NAMES}
#: Camera-matrix models, least constrained first: name → (calibrateCamera flags, description). Weak
#: views are fitted with a constrained one (see the module docstring).
K_MODELS: dict[str, tuple[int, str]] = {
    "free": (0, "fx, fy, cx, cy free"),
    "square": (cv2.CALIB_FIX_ASPECT_RATIO, "fx = fy"),
    "centred": (cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_FIX_PRINCIPAL_POINT,
                "fx = fy and the principal point at the image centre"),
}
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-12)


@dataclass
class View:
    """One image's board observation: ``object_points`` (N, 3) board frame, metres;
    ``image_points`` (N, 2) pixels; ``name`` identifies it in reports (e.g. the file name)."""
    name: str
    object_points: np.ndarray
    image_points: np.ndarray

    def __post_init__(self):
        self.object_points = np.asarray(self.object_points, np.float64).reshape(-1, 3)
        self.image_points = np.asarray(self.image_points, np.float64).reshape(-1, 2)
        if len(self.object_points) != len(self.image_points):
            raise ValueError(f"view {self.name}: {len(self.object_points)} object points but "
                             f"{len(self.image_points)} image points")


@dataclass
class IntrinsicsConfig:
    """How :func:`calibrate_intrinsics` fits, selects and refuses (every field is reported)."""
    models: tuple[str, ...] = tuple(MODELS)     # candidates, simplest first
    holdout_folds: int = 5                      # k of the k-fold by view (capped at the view count)
    margin_rel: float = 0.005                   # choose the simplest model within max(0.5 % of the best
    margin_px: float = 0.01                     #   held-out RMS, 0.01 px) of the best
    agree_sigma: float = 2.0                    # ... whose fx, fy, cx, cy are within 2 σ of the best's
    outlier_factor: float = 3.0                 # reject a view above max(3 × median per-view RMS,
    outlier_floor_px: float = 1.0               #   1 px)
    min_views: int = 2                          # one view of a plane leaves nothing to check a lens against
    min_corners: int = 6                        # per view
    min_orientation_spread_deg: float = 5.0     # largest angle between two board normals, below: warn
    warn_focal_std_rel: float = 0.005           # relative σ of fx or fy above which a warning is given
    max_focal_std_rel: float = 1.0              # ... and above which it is singular (σ ≥ f): refused
    warn_coverage: float = 0.3                  # share of the image (10×10 cells) holding corners
    k_models: tuple[str, ...] = tuple(K_MODELS)  # camera-matrix models tried on weak views
    # Assumed spread of what a constrained camera-matrix model fixes (1 σ): square pixels are the
    # rule in today's sensors (the Kinect's fx/fy differ by 0.02 %), principal points lie within a
    # few per cent of the centre (the Kinect's colour camera: 0.9 % of the height).
    aspect_prior_std_rel: float = 0.003
    centre_prior_std_rel: float = 0.02          # of the image width (cx) and height (cy)

    def __post_init__(self):
        unknown = [m for m in self.models if m not in MODELS]
        if unknown or not self.models:
            raise ValueError(f"unknown distortion models {unknown}; choose from {list(MODELS)}")
        self.models = tuple(sorted(self.models, key=list(MODELS).index))
        bad = [m for m in self.k_models if m not in K_MODELS]
        if bad or not self.k_models:
            raise ValueError(f"unknown camera-matrix models {bad}; choose from {list(K_MODELS)}")
        self.k_models = tuple(sorted(self.k_models, key=list(K_MODELS).index))


@dataclass
class Candidate:
    """One distortion model fitted to all accepted views; ``holdout_rms_px`` is NaN when the
    held-out fit failed (too few views for the model)."""
    model: str
    rms_px: float
    holdout_rms_px: float
    params: dict[str, float]
    std: dict[str, float]
    std_kfold: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"model": self.model, "rms_px": _num(self.rms_px), "holdout_rms_px": _num(self.holdout_rms_px),
                "params": self.params, "std": self.std, "std_kfold": self.std_kfold}


@dataclass
class IntrinsicsResult:
    """A calibrated camera and how it was obtained.

    ``K`` (3, 3) and ``dist`` (5,) or (8,) in OpenCV order are for images of ``image_size``
    (width, height) px. ``k_model`` is the camera-matrix model (:data:`K_MODELS`) and
    ``k_models`` how each one tried scored (focal σ, the reason for the choice). ``std`` holds
    one standard deviation per parameter (fx, fy, cx, cy px, distortion terms unitless),
    linearised at the solution from the fit's Jacobian, including the assumed spread of what
    ``k_model`` fixes (a fixed principal point reports its assumed σ); ``std_kfold`` the jackknife standard deviation of fx, fy, cx, cy over the k-fold
    fits, which stays honest where the linearisation does not (weak, nearly degenerate views).
    Warnings and refusals use the larger of the two; :meth:`sigma` gives it.
    ``board_to_camera`` holds the fitted board pose (4, 4) per accepted view.
    """
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    model: str
    rms_px: float
    per_view_rms_px: dict[str, float]
    std: dict[str, float]
    std_kfold: dict[str, float]
    n_views: int
    candidates: list[Candidate]
    rejected_views: dict[str, str]
    selection: str
    coverage: float
    warnings: list[str] = field(default_factory=list)
    board: str | None = None
    config: IntrinsicsConfig = field(default_factory=IntrinsicsConfig)
    board_to_camera: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    k_model: str = "free"
    k_models: dict[str, dict] = field(default_factory=dict)

    def sigma(self, name: str) -> float:
        """The larger of the linearised and the k-fold standard deviation of a parameter."""
        return max(self.std.get(name, 0.0), self.std_kfold.get(name, 0.0))

    @property
    def candidate(self) -> Candidate:
        return next(c for c in self.candidates if c.model == self.model)

    def to_dict(self) -> dict:
        return {
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "K": np.asarray(self.K).tolist(), "dist": np.asarray(self.dist).ravel().tolist(),
            "model": self.model, "rms_px": self.rms_px, "per_view_rms_px": self.per_view_rms_px,
            "std": self.std, "std_kfold": self.std_kfold, "n_views": self.n_views,
            "candidates": [c.to_dict() for c in self.candidates],
            "rejected_views": self.rejected_views, "selection": self.selection,
            "coverage": self.coverage, "warnings": list(self.warnings), "board": self.board,
            "config": asdict(self.config), "k_model": self.k_model, "k_models": self.k_models,
            "camera_from_board": {k: np.asarray(v).tolist() for k, v in self.board_to_camera.items()},
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }

    def save(self, path: str | os.PathLike) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def from_dict(cls, d: dict) -> IntrinsicsResult:
        try:
            cfg = d.get("config") or {}
            cfg = IntrinsicsConfig(**{**cfg, "models": tuple(cfg.get("models", MODELS)),
                                      "k_models": tuple(cfg.get("k_models", K_MODELS))})
            return cls(
                image_size=tuple(int(v) for v in d["image_size"]), K=np.array(d["K"], np.float64),
                dist=np.array(d["dist"], np.float64), model=d["model"], rms_px=float(d["rms_px"]),
                per_view_rms_px={k: float(v) for k, v in d["per_view_rms_px"].items()},
                std={k: float(v) for k, v in d["std"].items()},
                std_kfold={k: float(v) for k, v in d.get("std_kfold", {}).items()}, n_views=int(d["n_views"]),
                candidates=[Candidate(c["model"], float(c["rms_px"]), _unnum(c["holdout_rms_px"]),
                                      c["params"], c["std"], c.get("std_kfold", {})) for c in d["candidates"]],
                rejected_views=dict(d["rejected_views"]), selection=d.get("selection", ""),
                coverage=float(d.get("coverage", float("nan"))), warnings=list(d.get("warnings", [])),
                board=d.get("board"), config=cfg, k_model=d.get("k_model", "free"),
                k_models=dict(d.get("k_models", {})),
                board_to_camera={k: np.array(v) for k, v in d.get("camera_from_board", {}).items()})
        except (KeyError, TypeError) as e:
            raise ValueError(f"not an intrinsics result (missing or bad field {e})") from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> IntrinsicsResult:
        try:
            d = json.loads(Path(path).read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not JSON ({e})") from None
        try:
            return cls.from_dict(d)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None


def _num(x: float):
    return None if not math.isfinite(x) else float(x)


def _unnum(x) -> float:
    return float("nan") if x is None else float(x)


# --- fitting ----------------------------------------------------------------------------------

@dataclass
class _Fit:
    model: str
    rms_px: float
    K: np.ndarray
    dist: np.ndarray
    per_view_rms_px: np.ndarray
    rvecs: list
    tvecs: list
    kmodel: str = "free"
    std_lin: dict = field(default_factory=dict)     # see _linear_std

    def params(self) -> dict[str, float]:
        p = {"fx": self.K[0, 0], "fy": self.K[1, 1], "cx": self.K[0, 2], "cy": self.K[1, 2]}
        d = dist8(self.dist)
        p.update({n: d[_DIST_NAMES.index(n)] for n in _MODEL_DIST[self.model]})
        return {k: float(v) for k, v in p.items()}

    def std(self) -> dict[str, float]:
        return dict(self.std_lin)

    def focal_std_rel(self) -> float:
        """The larger relative σ of fx and fy (linearised)."""
        return max(self.std_lin["fx"] / self.K[0, 0], self.std_lin["fy"] / self.K[1, 1])

    def pose(self, i: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.asarray(self.rvecs[i], np.float64))[0]
        T[:3, 3] = np.asarray(self.tvecs[i], np.float64).ravel()
        return T


@dataclass(frozen=True)
class _Priors:
    """Assumed 1 σ of what a constrained camera-matrix model fixes."""
    aspect_rel: float
    cx_px: float
    cy_px: float

    @classmethod
    def of(cls, cfg: IntrinsicsConfig, image_size) -> _Priors:
        w, h = image_size
        return cls(cfg.aspect_prior_std_rel, cfg.centre_prior_std_rel * w, cfg.centre_prior_std_rel * h)


def _centre(image_size) -> tuple[float, float]:
    """The image centre with pixel centres at integers (where OpenCV puts a fixed principal point)."""
    return (image_size[0] - 1) / 2, (image_size[1] - 1) / 2


def _fit(views: Sequence[View], image_size: tuple[int, int], model: str, start: _Fit | None = None,
         kmodel: str = "free", priors: _Priors | None = None) -> _Fit:
    """One ``calibrateCameraExtended`` run: from OpenCV's own (distortion-free) initialisation,
    or warm-started from another fit's camera matrix and the distortion terms ``model`` has;
    ``kmodel`` constrains the camera matrix (:data:`K_MODELS`)."""
    obj = [v.object_points for v in views]
    img = [v.image_points for v in views]
    flags = MODELS[model] | K_MODELS[kmodel][0]
    cx0, cy0 = _centre(image_size)
    # Without a guess OpenCV takes only fx/fy from K0 (1 for square pixels) and centres a fixed
    # principal point itself.
    K0, d0 = np.array([[1.0, 0, cx0], [0, 1.0, cy0], [0, 0, 1]]), None
    if start is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        K0 = start.K.copy()
        if kmodel != "free":
            K0[0, 0] = K0[1, 1] = math.sqrt(K0[0, 0] * K0[1, 1])
        if kmodel == "centred":
            K0[:2, 2] = cx0, cy0
        d0 = np.zeros(8)
        # Terms the model fixes must start at zero; a rational fit's radial terms mean something
        # else in a polynomial model (and start it far off), so only its tangential terms carry over.
        carry = ("p1", "p2") if start.model == "rational" and model != "rational" else _MODEL_DIST[model]
        for name in set(carry) & set(_MODEL_DIST[model]):
            i = _DIST_NAMES.index(name)
            if i < start.dist.size:
                d0[i] = start.dist[i]
    _, K, dist, rvecs, tvecs, _, _, _ = cv2.calibrateCameraExtended(
        obj, img, tuple(int(s) for s in image_size), K0, d0, flags=flags, criteria=_CRITERIA)
    n = 8 if model == "rational" else 5
    dist = np.asarray(dist, np.float64).ravel()[:n]
    # OpenCV's own error is over float32 points; recompute in float64 against the inputs.
    per_view = np.array([_view_rms(v, K, dist, rvecs[i], tvecs[i]) for i, v in enumerate(views)])
    total = math.sqrt(sum(e * e * len(v.image_points) for e, v in zip(per_view, views))
                      / sum(len(v.image_points) for v in views))
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist)) and math.isfinite(total)):
        raise cv2.error("calibration diverged (non-finite parameters)")
    f = _Fit(model, total, np.asarray(K, np.float64), dist, per_view, list(rvecs), list(tvecs), kmodel)
    if priors is not None:
        f.std_lin = _linear_std(views, f, priors)
    return f


def _unknowns(model: str, kmodel: str, n_views: int) -> int:
    """Parameters a fit estimates: camera matrix, distortion, 6 per board pose."""
    k = {"free": 4, "square": 3, "centred": 1}[kmodel]
    return k + len(_MODEL_DIST[model]) + 6 * n_views


def _linear_std(views: Sequence[View], fit: _Fit, priors: _Priors) -> dict[str, float]:
    """1 σ of fx, fy, cx, cy and the model's distortion terms, linearised at the solution.

    The Jacobian is OpenCV's own (``projectPoints``); board poses are eliminated per view
    (Schur complement), the corner noise is estimated from the residuals (per axis, over the
    degrees of freedom). A constrained camera-matrix model does not know its fixed values
    better than their assumed spread, so that spread (``priors``) is propagated into the free
    parameters through the fit's sensitivity to them, and reported as the fixed values' own σ.
    A singular problem gives inf.
    """
    nd = fit.dist.size
    n_int = 4 + nd
    fx, fy = fit.K[0, 0], fit.K[1, 1]
    cols_f = []                      # free directions in (fx, fy, cx, cy, dist…)
    if fit.kmodel == "free":
        cols_f += [np.eye(n_int)[0], np.eye(n_int)[1]]
    else:
        cols_f.append(np.r_[fx / fy, 1.0, np.zeros(n_int - 2)])
    if fit.kmodel != "centred":
        cols_f += [np.eye(n_int)[2], np.eye(n_int)[3]]
    cols_f += [np.eye(n_int)[4 + _DIST_NAMES.index(n)] for n in _MODEL_DIST[fit.model]]
    cols_b, sig_b = [], []           # fixed directions and their assumed σ
    if fit.kmodel != "free":
        cols_b.append(np.r_[fy, np.zeros(n_int - 1)])        # fx = fy · (1 + δ)
        sig_b.append(priors.aspect_rel)
    if fit.kmodel == "centred":
        cols_b += [np.eye(n_int)[2], np.eye(n_int)[3]]
        sig_b += [priors.cx_px, priors.cy_px]
    E_f = np.array(cols_f).T
    E_b = np.array(cols_b).T if cols_b else np.zeros((n_int, 0))
    q, nb = E_f.shape[1], E_b.shape[1]
    U = np.zeros((q, q))
    Y = np.zeros((q, nb))
    ssr, n_res = 0.0, 0
    for v, rvec, tvec in zip(views, fit.rvecs, fit.tvecs):
        uv, jac = cv2.projectPoints(v.object_points, np.asarray(rvec, np.float64), np.asarray(tvec, np.float64),
                                    fit.K, fit.dist)
        r = uv.reshape(-1, 2) - v.image_points
        ssr += float(np.sum(r * r))
        n_res += r.size
        J_int = jac[:, 6:6 + n_int]
        A, B, Bb = J_int @ E_f, jac[:, :6], J_int @ E_b
        V_inv = np.linalg.pinv(B.T @ B)
        W = A.T @ B
        U += A.T @ A - W @ V_inv @ W.T
        Y += A.T @ Bb - W @ V_inv @ (B.T @ Bb)
    names = ("fx", "fy", "cx", "cy", *_MODEL_DIST[fit.model])
    inf = {k: float("inf") for k in names}
    dof = n_res - q - 6 * len(views)
    if dof <= 0:
        return inf
    d = np.sqrt(np.diag(U))
    if not np.all(d > 0):
        return inf
    Un = U / np.outer(d, d)
    if np.linalg.cond(Un) > 1e12:
        return inf
    U_inv = np.linalg.inv(Un) / np.outer(d, d)
    cov = ssr / dof * E_f @ U_inv @ E_f.T
    if nb:
        G = E_f @ (-U_inv @ Y) + E_b                  # d(parameters)/d(fixed values)
        cov += G @ np.diag(np.square(sig_b)) @ G.T
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    idx = {"fx": 0, "fy": 1, "cx": 2, "cy": 3, **{n: 4 + _DIST_NAMES.index(n) for n in _MODEL_DIST[fit.model]}}
    return {k: float(sd[idx[k]]) for k in names}


def _fit_best(views: Sequence[View], image_size, model: str, warm: Sequence[_Fit] = (), kmodel: str = "free",
              priors: _Priors | None = None) -> _Fit:
    """The lowest-RMS of a cold start and warm starts from ``warm`` fits: OpenCV initialises
    without distortion, which on a strongly distorted lens can end in a wrong local minimum."""
    best, error = None, None
    for start in (None, *warm):
        try:
            f = _fit(views, image_size, model, start, kmodel)
        except cv2.error as e:
            error = e
            continue
        if best is None or f.rms_px < best.rms_px:
            best = f
    if best is None:
        raise error
    if priors is not None:
        best.std_lin = _linear_std(views, best, priors)
    return best


def _view_rms(view: View, K, dist, rvec, tvec) -> float:
    R = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    pc = view.object_points @ R.T + np.asarray(tvec, np.float64).ravel()
    if np.any(pc[:, 2] <= 0):
        return float("inf")
    err = project(pc, K, dist) - view.image_points
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1))))


def _pose_view(view: View, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """board_to_camera of a view under given intrinsics (IPPE for the planar board, then LM)."""
    obj, img = view.object_points, view.image_points.reshape(-1, 1, 2)
    planar = np.ptp(obj[:, 2]) < 1e-9 and abs(obj[0, 2]) < 1e-9
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist,
                                      flags=cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            return None
        return cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    except cv2.error:
        return None


def _holdout(views: Sequence[View], image_size, full: _Fit, folds: int) -> tuple[float, dict[str, float]]:
    """Held-out reprojection RMS (px) of ``model`` — k-fold by view (view i in fold i mod k), over
    the held-out corners inside the convex hull of the fold's training corners — and
    the delete-a-fold jackknife standard deviation of fx, fy, cx, cy (px) over the fold fits,
    which unlike the linearised one also sees a poorly constrained, non-linear problem."""
    k = min(folds, len(views))
    sq, n = 0.0, 0
    nan = (float("nan"), {})
    params = []
    for f in range(k):
        train = [v for i, v in enumerate(views) if i % k != f]
        test = [v for i, v in enumerate(views) if i % k == f]
        try:       # warm from the all-view fit: cross-validate the model, not OpenCV's initialisation
            fit = _fit(train, image_size, full.model, full, full.kmodel)
        except cv2.error:
            try:
                fit = _fit(train, image_size, full.model, None, full.kmodel)
            except cv2.error:
                return nan
        params.append([fit.K[0, 0], fit.K[1, 1], fit.K[0, 2], fit.K[1, 2]])
        hull = cv2.convexHull(np.concatenate([t.image_points for t in train]).astype(np.float32))
        for v in test:
            v = _inside(v, hull)
            if len(v.image_points) < 6:
                continue
            pose = _pose_view(v, fit.K, fit.dist)
            if pose is None:
                return nan
            e = _view_rms(v, fit.K, fit.dist, *pose)
            sq += e * e * len(v.image_points)
            n += len(v.image_points)
    p = np.array(params)
    jack = np.sqrt((k - 1) / k * np.sum((p - p.mean(axis=0)) ** 2, axis=0))
    return (math.sqrt(sq / n) if n else float("nan")), dict(zip(("fx", "fy", "cx", "cy"), map(float, jack)))


def _inside(view: View, hull: np.ndarray) -> View:
    """The part of a held-out view inside the convex hull of the training corners: a model is
    scored where it was fitted, not on its extrapolation (a rational model can fold over just
    outside its data while being right everywhere inside)."""
    keep = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0
                     for x, y in view.image_points], bool)
    return view if keep.all() else View(view.name, view.object_points[keep], view.image_points[keep])


def _collinear(points: np.ndarray) -> bool:
    c = points[:, :2] - points[:, :2].mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return s.size < 2 or s[1] <= 1e-6 * max(s[0], 1e-12)


def _coverage(views: Sequence[View], image_size, cells: int = 10) -> float:
    w, h = image_size
    occ = np.zeros((cells, cells), bool)
    for v in views:
        ij = np.floor(v.image_points / [w, h] * cells).astype(int)
        ok = np.all((ij >= 0) & (ij < cells), axis=1)
        occ[ij[ok, 1], ij[ok, 0]] = True
    return float(occ.mean())


def _orientation_spread_deg(fit: _Fit) -> tuple[float, np.ndarray]:
    """Largest angle (deg) between two fitted board normals, and each board's tilt from the
    optical axis (deg)."""
    normals = np.array([fit.pose(i)[:3, 2] for i in range(len(fit.rvecs))])
    cosines = np.clip(normals @ normals.T, -1, 1)
    spread = float(np.degrees(np.arccos(cosines.min())))
    tilt = np.degrees(np.arccos(np.clip(np.abs(normals[:, 2]), -1, 1)))
    return spread, tilt


def calibrate_intrinsics(views: Sequence[View], image_size: tuple[int, int], *,
                         config: IntrinsicsConfig | None = None, board: str | None = None,
                         rejected: dict[str, str] | None = None) -> IntrinsicsResult:
    """Calibrate one camera from board views (see the module docstring for the steps).

    Parameters
    ----------
    views : sequence of View
        Board observations, one per image (names must be unique).
    image_size : (width, height)
        Image size in pixels.
    config : IntrinsicsConfig, optional
        Fitting, selection and refusal settings.
    board : str, optional
        The board spec, recorded in the result.
    rejected : dict, optional
        Views already set aside by the caller (name → reason), e.g. images without a board;
        they are reported in ``rejected_views``.

    Raises
    ------
    ValueError
        A singular problem only (fewer than ``min_views`` usable views, fewer observations than
        unknowns, OpenCV failing, a focal σ above ``max_focal_std_rel``); the message starts
        with "singular" and says what the views lack. Weak views give a result with warnings.
    """
    cfg = config or IntrinsicsConfig()
    w, h = (int(s) for s in image_size)
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size must be positive (width, height), got {image_size}")
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        raise ValueError("view names must be unique")
    rejected_views = dict(rejected or {})
    usable = []
    for v in views:
        if len(v.image_points) < cfg.min_corners:
            rejected_views[v.name] = f"{len(v.image_points)} corners (< {cfg.min_corners})"
        elif _collinear(v.object_points):
            rejected_views[v.name] = "corners are collinear"
        else:
            usable.append(v)
    _require_views(usable, cfg, rejected_views)
    priors = _Priors.of(cfg, (w, h))
    simplest = cfg.models[0]
    n_obs = 2 * sum(len(v.image_points) for v in usable)
    fewest = _unknowns(simplest, cfg.k_models[-1], len(usable))
    if n_obs <= fewest:
        raise ValueError(f"singular: {n_obs // 2} corners in {len(usable)} views give {n_obs} observations for "
                         f"{fewest} unknowns; take views with more of the board visible")

    def affordable(km: str) -> list[str]:
        return [m for m in cfg.models if _unknowns(m, km, len(usable)) < n_obs]

    while True:
        # The least constrained camera matrix OpenCV can fit: nearly parallel boards can make
        # the free one diverge where fx = fy with a centred principal point still converges.
        fit, error = None, None
        for km in cfg.k_models:
            models = affordable(km)
            if not models:
                continue
            try:
                simple = _fit_best(usable, (w, h), models[0], kmodel=km)
                fit = _fit_best(usable, (w, h), models[-1], warm=[simple], kmodel=km) if len(models) > 1 else simple
                break
            except cv2.error as e:
                error = e
        if fit is None:
            why = _cv_message(error) if error is not None else "more unknowns than corner observations"
            raise ValueError(f"singular: calibration failed on {len(usable)} views under every camera-matrix model "
                             f"({why}); tilt the board 20–45° in different directions") from None
        med = float(np.median(fit.per_view_rms_px))
        threshold = max(cfg.outlier_factor * med, cfg.outlier_floor_px)
        worst = int(np.argmax(fit.per_view_rms_px))
        # Below 4 views one view's error is not an outlier against "the others".
        if fit.per_view_rms_px[worst] <= threshold or len(usable) <= max(cfg.min_views, 3):
            break
        rejected_views[usable[worst].name] = (
            f"outlier: per-view RMS {fit.per_view_rms_px[worst]:.2f} px > {threshold:.2f} px "
            f"(max({cfg.outlier_factor:g} × median {med:.2f} px, {cfg.outlier_floor_px:g} px), model {fit.model})")
        usable = usable[:worst] + usable[worst + 1:]

    warnings = []
    if fit.per_view_rms_px.max() > threshold:
        warnings.append(f"view {usable[worst].name} has a per-view RMS of {fit.per_view_rms_px[worst]:.2f} px "
                        f"(> {threshold:.2f} px) but is kept: only {len(usable)} views")
    spread, tilt = _orientation_spread_deg(fit)
    if spread < cfg.min_orientation_spread_deg:
        warnings.append(f"all {len(usable)} boards have nearly the same orientation (normals within {spread:.1f}° "
                        f"of each other, {tilt.min():.1f}–{tilt.max():.1f}° from the optical axis): the focal "
                        f"length trades against the distance; add views with the board tilted 20–45° about "
                        f"different axes")

    # The camera-matrix model: on weak views, the one whose focal length has the smallest total σ
    # (linearised with the fixed values' assumed spread, or the k-fold jackknife where larger).
    base = _fit_best(usable, (w, h), simplest, warm=[fit], kmodel=fit.kmodel, priors=priors)
    kmodel, levels = base.kmodel, {}
    if kmodel != "free" or spread < cfg.min_orientation_spread_deg or base.focal_std_rel() > cfg.warn_focal_std_rel:
        level_fits = {}
        for km in cfg.k_models:
            try:
                f = base if km == base.kmodel else _fit_best(usable, (w, h), simplest, warm=[base], kmodel=km,
                                                              priors=priors)
            except cv2.error as e:
                levels[km] = {"error": _cv_message(e)}
                continue
            _, jack = _holdout(usable, (w, h), f, cfg.holdout_folds)
            rel = max(max(f.std_lin[n], jack.get(n, 0.0)) / f.params()[n] for n in ("fx", "fy"))
            rel = rel if math.isfinite(rel) and rel > 0 else float("inf")
            levels[km] = {"focal_std_rel": _num(rel), "fx": f.params()["fx"], "rms_px": f.rms_px}
            level_fits[km] = (rel, f)
        if level_fits:
            kmodel = min(level_fits, key=lambda km: level_fits[km][0])
            base = level_fits[kmodel][1]
        for km, lv in levels.items():
            lv["chosen"] = km == kmodel
        # Decided on the simplest distortion model: a richer one only adds unknowns, and on a
        # singular problem its optimiser drifts to a far minimum whose linearised σ looks small.
        if level_fits:
            _refuse_singular_focal(base.params(), {n: level_fits[kmodel][0] * base.params()[n] for n in ("fx", "fy")},
                                   len(usable), kmodel, cfg)

    fits = {simplest: base}
    candidates = []
    for m in affordable(kmodel):
        try:
            if m not in fits:
                fits[m] = _fit_best(usable, (w, h), m, warm=[base, fit], kmodel=kmodel, priors=priors)
        except cv2.error:
            continue
        hold, jack = _holdout(usable, (w, h), fits[m], cfg.holdout_folds)
        candidates.append(Candidate(m, fits[m].rms_px, hold, fits[m].params(), fits[m].std(), jack))
    chosen, selection = _select(candidates, cfg, len(usable))
    final = fits[chosen.model]

    std = final.std()
    kfold = chosen.std_kfold
    _refuse_singular_focal(final.params(), {n: max(std[n], kfold.get(n, 0.0)) for n in ("fx", "fy")},
                           len(usable), kmodel, cfg)
    if kmodel != "free":
        free = levels.get("free", {}).get("focal_std_rel")
        than = f" (against {free:.1%} with fx, fy, cx, cy free)" if free is not None else ""
        warnings.append(
            f"weak views: fitted with {K_MODELS[kmodel][1]}, the smaller focal σ{than}; its σ includes the "
            f"assumed spread of the fixed values (fx/fy ± {cfg.aspect_prior_std_rel:.1%}"
            + (f", cx ± {priors.cx_px:.1f} px, cy ± {priors.cy_px:.1f} px" if kmodel == "centred" else "")
            + "). To measure them, add views with the board tilted 20–45° about different axes, closer to the "
              "camera and near the image edges")
    for name in ("fx", "fy"):
        value = final.params()[name]
        sigma = max(std[name], kfold.get(name, 0.0))
        if sigma / value > cfg.warn_focal_std_rel:
            warnings.append(f"{name} is uncertain: {value:.1f} ± {sigma:.2f} px ({sigma / value:.1%}); add "
                            f"tilted views closer to the camera")
    coverage = _coverage(usable, (w, h))
    if coverage < cfg.warn_coverage:
        warnings.append(f"corners cover only {coverage:.0%} of the image: distortion near the edges "
                        f"is extrapolated; add views with the board near the edges and corners")
    if len(usable) < 6:
        warnings.append(f"only {len(usable)} views: add at least {15 - len(usable)} more (aim for 15–30), "
                        f"tilted and spread over the image")

    return IntrinsicsResult(
        image_size=(w, h), K=final.K, dist=final.dist, model=final.model, rms_px=final.rms_px,
        per_view_rms_px={v.name: float(e) for v, e in zip(usable, final.per_view_rms_px)},
        std=std, std_kfold=dict(kfold), n_views=len(usable), candidates=candidates, rejected_views=rejected_views,
        selection=selection, coverage=coverage, warnings=warnings, board=board, config=cfg,
        board_to_camera={v.name: final.pose(i) for i, v in enumerate(usable)}, k_model=kmodel, k_models=levels)


def _select(candidates: list[Candidate], cfg: IntrinsicsConfig, n_views: int) -> tuple[Candidate, str]:
    """The simplest candidate whose held-out RMS is within the margin of the best and whose
    fx, fy, cx, cy agree with the best model's within ``agree_sigma`` of the best model's
    uncertainty (a simpler model that is biased shows it in the camera matrix before the RMS)."""
    scored = [c for c in candidates if math.isfinite(c.holdout_rms_px)]
    if not scored:
        return candidates[0], (f"{candidates[0].model}: no model could be scored on held-out views "
                               f"({n_views} views), the simplest is kept")
    best = min(scored, key=lambda c: c.holdout_rms_px)
    allowed = best.holdout_rms_px + max(cfg.margin_rel * best.holdout_rms_px, cfg.margin_px)
    passed_over = []
    for c in scored:
        if c.holdout_rms_px > allowed:
            passed_over.append(f"{c.model} held-out {c.holdout_rms_px:.3f} px")
            continue
        off = {k: abs(c.params[k] - best.params[k]) / max(best.std.get(k, 0.0), best.std_kfold.get(k, 0.0), 1e-9)
               for k in ("fx", "fy", "cx", "cy")}
        worst = max(off, key=off.get)
        if c is not best and off[worst] > cfg.agree_sigma:
            passed_over.append(f"{c.model} {worst} {off[worst]:.1f} σ from {best.model}'s")
            continue
        text = (f"{c.model}: the simplest model within max({cfg.margin_rel:.1%}, {cfg.margin_px:g} px) of the best "
                f"held-out RMS ({best.model}, {best.holdout_rms_px:.3f} px; {min(cfg.holdout_folds, n_views)}-fold "
                f"by view) whose camera matrix agrees with it within {cfg.agree_sigma:g} σ")
        return c, text + (f"; passed over: {', '.join(passed_over)}" if passed_over else "")
    raise AssertionError("the best candidate always qualifies")


def _refuse_singular_focal(params, sigmas, n_views: int, kmodel: str, cfg: IntrinsicsConfig) -> None:
    """A focal σ as large as the focal length itself means the data do not bound it: the normal
    equations are singular to within the corner noise (every board fronto-parallel, say)."""
    for name in ("fx", "fy"):
        value = params[name]
        sigma = sigmas[name]
        rel = sigma / value if value > 0 else float("inf")
        if not math.isfinite(rel) or rel > cfg.max_focal_std_rel:
            raise ValueError(
                f"singular: {name} = {value:.1f} ± {sigma:.1f} px ({rel:.0%}) from {n_views} views with the "
                f"best-determined camera matrix ({K_MODELS[kmodel][1]}); add views with the board closer, tilted 20–45° about different axes "
                f"and covering the image")


def _require_views(usable, cfg: IntrinsicsConfig, rejected: dict[str, str]) -> None:
    if len(usable) >= cfg.min_views:
        return
    why = "; ".join(f"{k}: {v}" for k, v in list(rejected.items())[:8])
    raise ValueError(f"singular: {len(usable)} usable view{'s' if len(usable) != 1 else ''}, at least "
                     f"{cfg.min_views} are needed"
                     + (f" (set aside: {why})" if why else "") + "; take 15–30 views of the board, tilted and "
                     "spread over the image")


def _cv_message(e: cv2.error) -> str:
    text = str(e).strip().splitlines()
    return text[-1] if text else "OpenCV error"


# --- images → views, command line -------------------------------------------------------------

def views_from_images(paths: Sequence[str | os.PathLike], board) -> tuple[list[View], tuple[int, int], dict[str, str]]:
    """Detect ``board`` (a spec or :class:`calibrate.targets.Board`) in each image.

    Returns the views (named by file name, or by path when file names repeat), the common image
    size (width, height) and the images set aside (name → reason). Raises ``ValueError`` when
    images differ in size or cannot be read.
    """
    from .targets import detect, parse_board
    b = parse_board(board) if isinstance(board, str) else board
    paths = [Path(p) for p in paths]
    use_names = len({p.name for p in paths}) == len(paths)
    views, skipped, size = [], {}, None
    for p in paths:
        name = p.name if use_names else str(p)
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"{p}: cannot read the image")
        s = (img.shape[1], img.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise ValueError(f"{p}: image is {s[0]}×{s[1]}, the others {size[0]}×{size[1]}; calibrate "
                             f"one camera mode at a time")
        det = detect(b, img)
        if det is None:
            skipped[name] = "board not detected"
            continue
        views.append(View(name, b.object_points(det.ids), det.corners))
    if size is None:
        raise ValueError("no images given")
    return views, size, skipped


def add_intrinsics_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``intrinsics --images GLOB... --board SPEC --out JSON``; handler: :func:`calibrate.cli.intrinsics_command`."""
    p = subparsers.add_parser("intrinsics", help="calibrate one camera from board images (Zhang)",
                              description="Detect the board in every image, reject outlier views, fit the "
                                          "distortion models k1k2, k1k2p1p2, k1k2p1p2k3 and rational, keep the "
                                          "simplest whose held-out reprojection error is within a small margin "
                                          "of the best, and write the result as JSON.")
    p.add_argument("--images", nargs="+", required=True, metavar="GLOB", help="image files or glob patterns")
    p.add_argument("--board", required=True, help="board spec, e.g. checker:9x6:0.025")
    p.add_argument("--out", required=True, help="output JSON")
    p.add_argument("--models", default=",".join(MODELS), help=f"candidate models (default {','.join(MODELS)})")
    return p


def _expand(patterns: Sequence[str]) -> list[str]:
    out = []
    for pat in patterns:
        hits = sorted(glob.glob(os.path.expanduser(pat)))
        if not hits:
            raise ValueError(f"--images {pat}: no file matches")
        out.extend(h for h in hits if h not in out)
    return out


def format_candidates(result: IntrinsicsResult) -> str:
    """The candidate table printed by the command line."""
    lines = [f"{'model':<12} {'rms_px':>7} {'holdout_px':>10} {'fx':>9} {'fy':>9} {'cx':>8} {'cy':>8}"]
    for c in result.candidates:
        mark = " *" if c.model == result.model else ""
        hold = f"{c.holdout_rms_px:10.3f}" if math.isfinite(c.holdout_rms_px) else f"{'-':>10}"
        p = c.params
        lines.append(f"{c.model:<12} {c.rms_px:7.3f} {hold} {p['fx']:9.2f} {p['fy']:9.2f} {p['cx']:8.2f} "
                     f"{p['cy']:8.2f}{mark}")
    return "\n".join(lines)


def intrinsics_from_images(patterns: Sequence[str], board: str, *, models: Sequence[str] = MODELS
                           ) -> IntrinsicsResult:
    """``station-calibrate intrinsics``'s work: the board in the images matching ``patterns``
    (files or globs), the candidate ``models`` fitted, one chosen."""
    views, size, skipped = views_from_images(_expand(patterns), board)
    return calibrate_intrinsics(views, size, config=IntrinsicsConfig(models=tuple(models)), board=board,
                                rejected=skipped)


def format_intrinsics(result: IntrinsicsResult) -> str:
    """What ``station-calibrate intrinsics`` prints: the candidates, the choice, the lens with its
    1-σ, the views set aside and the warnings."""
    s = {k: result.sigma(k) for k in ("fx", "fy", "cx", "cy")}
    size = result.image_size
    lines = [format_candidates(result), f"chosen {result.selection}",
             f"camera matrix: {K_MODELS[result.k_model][1]}" + (" (weak views)" if result.k_model != "free" else ""),
             f"{result.n_views} views, {size[0]}×{size[1]} px: rms {result.rms_px:.3f} px, "
             f"fx {result.K[0, 0]:.2f} ± {s['fx']:.2f}, fy {result.K[1, 1]:.2f} ± {s['fy']:.2f}, "
             f"cx {result.K[0, 2]:.2f} ± {s['cx']:.2f}, cy {result.K[1, 2]:.2f} ± {s['cy']:.2f} px (1 σ)"]
    lines += [f"rejected {name}: {why}" for name, why in result.rejected_views.items()]
    lines += [f"warning: {w}" for w in result.warnings]
    return "\n".join(lines)
