"""Calibrate what the factory got wrong on the depth side: the depth lens, depth→colour, the bias.

An Azure Kinect's depth camera sees a printed board in its IR image, and its depth of the board
must lie on the board's plane. The colour calibration (:mod:`calibrate.rig`) already knows where
each board was in the colour camera, so per camera this module estimates

- the depth lens (fx, fy, cx, cy and the distortion terms the views constrain) from the IR
  corners,
- depth→colour (6 dof) from the IR corners and the depth of the board planes,
- the depth bias ``z_measured = scale · z_true + offset`` in the depth camera's *own* geometry:
  the true z of a raw depth pixel is where its ray meets the board plane carried from the colour
  camera through depth→colour⁻¹, so a wrong registration no longer leaks into the bias as it
  does when the bias is fitted on registered depth (:mod:`calibrate.depth_bias`).

Everything is one robust least-squares problem (scipy, Cauchy loss on residuals in units of
their own noise), with the board poses refined too when the colour corners are given. Without IR
frames only the planes remain: depth→colour and the bias, the lens kept at factory.

The factory values are the prior (:data:`FACTORY_STD`; the radial distortion's as a displacement
field). A parameter the take alone pins no better than the factory did keeps its factory value,
and so does a depth→colour term that, with the kept lens's factory uncertainty carried in, is not
expected to beat the factory's; the record says why. One observed to less than a third of the
factory's σ is estimated with a warning.
A calibrated registration that fits the take's own views worse than the factory one is flagged
(:attr:`DepthCalibration.worse_than_factory`), so a caller can keep the factory values.

Conventions: the depth image is the raw sensor geometry (640×576 NFOV unbinned), uint16 mm,
0 = no measurement; IR images are uint16; poses 4×4 metres, OpenCV axes; ``board_to_colour``
maps board to colour camera; distortion in OpenCV order (k1, k2, p1, p2, k3, k4, k5, k6).
"""
from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibrate.camera import (FactoryCalibration, Intrinsics, board_pose, dist8, invert_pose, project,
                              rotation_angle_deg)
from calibrate.depth_bias import DepthBias, board_outline

__all__ = ["DepthCalibration", "FACTORY_STD", "RECOMMENDED_VIEWS", "ir_to_gray8", "detect_ir", "ir_guess", "color_pose",
           "estimate_depth_calibration",
           "registration_metrics", "compare_registration", "format_depth_calibration", "PARAM_NAMES"]

#: Names of the camera-level parameters, in the order of the internal parameter vector.
PARAM_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
               "rx", "ry", "rz", "tx", "ty", "tz", "scale", "offset")
_DIST = list(range(4, 12))
_ROT = [12, 13, 14]
_TRA = [15, 16, 17]
_S, _O = 18, 19
_NP = len(PARAM_NAMES)

#: What a factory calibration is good to (1σ), as real units and the issue state it: lenses to
#: a few tenths of a percent and about 1.5 px, distortion to a few percent of its displacement,
#: depth→colour to about 0.1–0.5° and 2–10 mm. A parameter the take cannot pin to a third of
#: this keeps its factory value. The radial distortion's uncertainty is a field, not a
#: coefficient's: ``dist_rel`` of the factory lens's radial displacement (plus
#: ``dist_floor_px``) at a few radii out to the image corner (:func:`_radial_modes`). The
#: rational model's terms nearly cancel each other, so a per-coefficient σ of a few % moves the
#: depth image's corners by ~10 px, beyond any factory's error, and as a kept term's prior it
#: left every depth lens of the demo's take at its factory value. Tangential terms: ``dist_rel``
#: of the coefficient with a floor (``dist_floor``).
FACTORY_STD = {"f_rel": 0.003, "c_px": 1.5, "dist_rel": 0.02, "dist_floor_px": 0.1,
               "dist_floor": (0.0016, 0.006, 0.0008, 0.0008, 0.025, 0.0016, 0.006, 0.025),
               "rotation_deg": 0.2, "translation_mm": 3.0, "scale": 0.003, "offset_mm": 5.0}
#: Distortion terms the estimator may free; the rational denominator (k4–k6) nearly cancels the
#: numerator on the Kinect's depth lens, so the views cannot separate them from k1–k3.
_DIST_CANDIDATES = [4, 5, 6, 7, 8]
_RADIAL = [4, 5, 8]                       # k1, k2, k3: the radial field's free terms, in order
_TANGENTIAL = [6, 7]
_RADII = (0.4, 0.7, 1.0)                  # where the field is judged, × the image corner's radius
_OBSERVED = 1 / 3            # σ / factory σ at most this: the take observes the parameter
_MIN_Z_SPAN_M = 0.5          # below this the bias scale is not separable from its offset
_MIN_TILT_SPREAD_DEG = 20.0
#: Board views per camera that reach the targets: with IR, depth→colour's (0.05° / 1 mm) from 18
#: on the independent generator (``bench/accuracy_depth.py length``), and the registered
#: depth's (0.3 mm above a perfect registration, which also carries the colour lens's error)
#: from 35 on the simulator's take (``bench/accuracy_take_length.py``, 96 framesets).
RECOMMENDED_VIEWS = {"ir": 35, "planes": 24}


@dataclass
class DepthCalibration:
    """One camera's calibrated depth side (see the module docstring).

    ``std`` holds the 1σ of each estimate: ``fx_pct``, ``fy_pct``, ``cx_px``, ``cy_px``,
    ``dist`` (8, 0 where kept), ``rotation_deg`` / ``translation_mm`` (of depth→colour, the norm
    over the three axes), per axis ``rotation_xyz_deg`` / ``translation_xyz_mm``, ``scale``,
    ``offset_mm``; a kept parameter has σ 0 here and its reason in ``kept_factory``. These σ
    carry the kept parameters' own factory uncertainty (:data:`FACTORY_STD`) into what was
    estimated; ``std["data_only"]`` is the same record from the take's noise alone, which is
    what decides whether a parameter is observed.
    """
    camera: str
    depth: Intrinsics
    depth_to_color: np.ndarray
    scale: float
    offset_mm: float
    std: dict
    n_views: int
    n_ir_views: int
    n_plane_views: int
    source: str
    """"ir" (IR corners, with planes when depth is given), "planes" (depth alone), "factory"."""
    kept_factory: dict
    """parameter name → why it keeps its factory value (or scale 1 / offset 0 for the bias)."""
    warnings: list
    factory: FactoryCalibration
    check: dict = field(default_factory=dict)
    """``factory`` and ``calibrated``: registration metrics on the take's own views
    (:func:`registration_metrics`), and ``worse_than_factory``."""
    rms_ir_px: float = float("nan")
    plane_residual_mm: float = float("nan")
    """Robust (MAD) spread of the depth about the board planes, after the fit."""
    n_pixels: int = 0
    z_range_m: tuple = (float("nan"), float("nan"))
    scale_fitted: bool = False

    @property
    def views_needed(self) -> int:
        """More board views this camera needs for the take length that reaches the targets
        (:data:`RECOMMENDED_VIEWS`, with IR when it has IR frames, else planes)."""
        if self.n_ir_views:
            return max(0, RECOMMENDED_VIEWS["ir"] - self.n_ir_views)
        return max(0, RECOMMENDED_VIEWS["planes"] - self.n_plane_views)

    @property
    def worse_than_factory(self) -> bool:
        return bool(self.check.get("worse_than_factory", False))

    def calibration(self) -> FactoryCalibration:
        """The estimate in the factory record's form (colour lens unchanged)."""
        return FactoryCalibration(self.factory.color, self.depth, self.depth_to_color)

    def depth_bias(self) -> DepthBias:
        """The bias as :mod:`calibrate.depth_bias` records it (measured in the depth geometry)."""
        note = "measured in the depth camera's geometry (board planes through depth→colour⁻¹)"
        if not self.scale_fitted:
            note += "; " + self.kept_factory.get("scale", "scale not fitted")
        return DepthBias(self.camera, self.scale, self.offset_mm, self.std.get("scale", np.nan),
                         self.std.get("offset_mm", np.nan), self.plane_residual_mm, self.n_pixels,
                         self.n_plane_views, tuple(self.z_range_m), self.scale_fitted, note)


# --------------------------------------------------------------------------------------------
# IR images
# --------------------------------------------------------------------------------------------

def ir_to_gray8(ir: np.ndarray, *, low_pct: float = 1.0, high_pct: float = 99.5,
                gamma: float = 0.5) -> np.ndarray:
    """A 16-bit IR image as 8-bit grey for board detection.

    IR falls off with the square of distance and the active illumination saturates near
    objects, so a fixed shift (``>> 8``) leaves a far board nearly black: the valid pixels are
    stretched between two percentiles and a gamma < 1 lifts the dark far end.
    """
    ir = np.asarray(ir)
    if ir.ndim != 2 or not np.issubdtype(ir.dtype, np.integer) and not np.issubdtype(ir.dtype, np.floating):
        raise ValueError(f"IR image must be a 2-D numeric array, got {ir.dtype} {ir.shape}")
    v = ir.astype(np.float64)
    valid = v > 0
    if not valid.any():
        return np.zeros(ir.shape, np.uint8)
    lo, hi = np.percentile(v[valid], [low_pct, high_pct])
    if hi <= lo:
        hi = lo + 1.0
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) ** gamma
    return np.round(t * 255.0).astype(np.uint8)


def detect_ir(board, ir: np.ndarray, *, upscale: int = 2, guess: tuple | None = None):
    """Board corners ``(ids, corners_px)`` in a 16-bit IR image (raw depth geometry), or None.

    The IR image is small (640×576): a far board's markers are a few pixels per bit, so the
    detection runs on an upscaled copy and the corners are mapped back (pixel centres at
    integers: x = (x_up + 0.5) / s − 0.5).

    ``guess``: ``(K, dist, board_to_depth)``, where the unit's factory calibration and the
    board's colour pose put the board. Beyond about 2.5 m the markers cannot be decoded in IR
    (2 px a bit) while the chessboard corners stay sharp, so the corners not decoded are sought
    where the guess puts them (:func:`_guided_corners`).
    """
    from calibrate.targets import detect
    g = ir_to_gray8(ir)
    if upscale > 1:
        g = cv2.resize(g, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
    d = detect(board, g)
    if d is not None and len(d.ids):
        found = (np.asarray(d.ids, np.int64).ravel(),
                 (np.asarray(d.corners, np.float64).reshape(-1, 2) + 0.5) / upscale - 0.5)
    else:
        found = (np.zeros(0, np.int64), np.zeros((0, 2)))
    if guess is not None:
        found = _guided_corners(board, np.asarray(ir, np.float32), found, *guess)
    return found if len(found[0]) else None


def ir_guess(factory: FactoryCalibration, board_to_color: np.ndarray) -> tuple:
    """The ``guess`` of :func:`detect_ir` for a board at ``board_to_color`` (4×4, metres)."""
    return factory.depth.K, factory.depth.dist, invert_pose(factory.depth_to_color) @ board_to_color


def color_pose(board, color: Intrinsics, ids: np.ndarray, corners_px: np.ndarray) -> np.ndarray | None:
    """Colour←board from one view's corners (``solvePnP``), or None for fewer than 6."""
    return board_pose(board.object_points(ids), corners_px, color.K, color.dist, min_points=6)


#: Guided corners: the sub-pixel window's half size as a fraction of the local square size
#: (a ChArUco marker's corner is 0.19 squares from the chessboard corner: a wider window is
#: pulled towards it), the furthest a corner may move from its (offset-corrected) guess, and the
#: homography residual a corner may have against the others of its view.
_GUIDE_WINDOW_SQ = 0.16
_GUIDE_MAX_SHIFT_SQ = 0.25
_GUIDE_MIN_SQUARE_PX = 8.0
_GUIDE_RESIDUAL_PX = 0.8


def _board_shift(board, ir: np.ndarray, X: np.ndarray, uv: np.ndarray, usable: list,
                 spacing_px: float) -> np.ndarray | None:
    """The whole-pixel shift that best matches the board's printed pattern, warped to where the
    guess puts it, to the IR image (normalised correlation over the board's area), or None when
    the best match is at the search's edge or weak. A far board's chessboard corners are a few
    px from its markers' corners, so the guess's error cannot be taken out corner by corner; the
    whole pattern has one best shift. Its markers are too blurred to tell squares apart, so the
    pattern repeats every two squares: the search stays within 0.45 square (8 px at most), and a
    guess off by more than that gives no corner rather than corners with their neighbours' ids."""
    from calibrate.targets import render_board
    if len(usable) < 6:
        return None
    sq_tex = 16
    tex, _ = render_board(board, sq_tex / board.square_m * 0.0254)
    margin = sq_tex if board.kind == "checker" else sq_tex // 2
    Hb, _ = cv2.findHomography(X[usable, :2], uv[usable])
    if Hb is None:
        return None
    A = np.array([[board.square_m / sq_tex, 0, -margin * board.square_m / sq_tex],
                  [0, board.square_m / sq_tex, -margin * board.square_m / sq_tex], [0, 0, 1.0]])
    h, w = ir.shape
    H = Hb @ A
    tmpl = cv2.warpPerspective(tex.astype(np.float32), H, (w, h), flags=cv2.INTER_AREA)
    mask = cv2.warpPerspective(np.ones(tex.shape, np.float32), H, (w, h), flags=cv2.INTER_NEAREST) > 0.5
    mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    S = int(min(8, max(2, np.floor(0.45 * spacing_px))))
    mask[:S], mask[-S:], mask[:, :S], mask[:, -S:] = False, False, False, False
    vv, uu = np.nonzero(mask)
    if uu.size < 200:
        return None
    t = tmpl[vv, uu] - tmpl[vv, uu].mean()
    t /= np.linalg.norm(t) + 1e-12
    scores = np.full((2 * S + 1, 2 * S + 1), -1.0)
    for dy in range(-S, S + 1):
        for dx in range(-S, S + 1):
            i = ir[vv + dy, uu + dx].astype(np.float64)
            i -= i.mean()
            scores[dy + S, dx + S] = float(t @ i) / (np.linalg.norm(i) + 1e-12)
    k = np.unravel_index(np.argmax(scores), scores.shape)
    best = scores[k]
    # a clear match: the pattern correlates well, and better than anywhere a square away
    if best < 0.3 or k[0] in (0, 2 * S) or k[1] in (0, 2 * S):
        return None
    return np.array([k[1] - S, k[0] - S], np.float64)


def _guided_corners(board, ir: np.ndarray, found: tuple, K: np.ndarray, dist: np.ndarray,
                    T_db: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``found`` completed by the corners ``cornerSubPix`` finds where the guess puts them.

    The guess is off by the factory's error (a few px); the decoded corners, when there are
    some, give its offset. A corner is kept when it moved less than a quarter square and lies
    on the board's plane with the others (a homography in the factory lens's undistorted
    coordinates, whose error is smooth over one board): a window locked on a marker corner or
    on noise is off it by a fifth of a square or more.
    """
    ids_f, uv_f = found
    n = board.n_corners
    ids = np.arange(n)
    X = board.object_points(ids)
    R, t = T_db[:3, :3], T_db[:3, 3]
    P = X @ R.T + t
    if np.any(P[:, 2] <= 0.1):
        return found
    uv = project(P, K, dist)
    sq = board.square_m
    spacing = np.minimum(np.linalg.norm(project((X + [sq, 0, 0]) @ R.T + t, K, dist) - uv, axis=1),
                         np.linalg.norm(project((X + [0, sq, 0]) @ R.T + t, K, dist) - uv, axis=1))
    h, w = ir.shape
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.01)

    def refine(seeds, idx, half):
        inside = [(i, half[i]) for i in idx
                  if half[i] + 2 <= seeds[i, 0] <= w - 3 - half[i] and half[i] + 2 <= seeds[i, 1] <= h - 3 - half[i]]
        out = {}
        for i, hw in inside:
            c = cv2.cornerSubPix(ir, seeds[i].reshape(1, 1, 2).astype(np.float32), (int(hw), int(hw)), (-1, -1), crit)
            out[i] = c.reshape(2).astype(np.float64)
        return out

    usable = [i for i in ids if spacing[i] >= _GUIDE_MIN_SQUARE_PX]
    if len(ids_f) >= 4:
        uv = uv + np.median(uv_f - uv[ids_f], axis=0)
    else:
        shift = _board_shift(board, ir, X, uv, usable, float(np.median(spacing[usable])) if usable else 0.0)
        if shift is None:
            return found
        uv = uv + shift
    half = np.clip(np.floor(_GUIDE_WINDOW_SQ * spacing), 2, 8).astype(int)
    decoded = set(ids_f.tolist())
    fine = refine(uv, [i for i in usable if i not in decoded], half)
    new_ids = [i for i, c in fine.items() if np.linalg.norm(c - uv[i]) <= _GUIDE_MAX_SHIFT_SQ * spacing[i]]
    new_uv = [fine[i] for i in new_ids]
    if not new_ids:
        return found
    all_ids = np.r_[ids_f, new_ids].astype(np.int64)
    all_uv = np.r_[uv_f.reshape(-1, 2), np.array(new_uv)]
    if len(all_ids) < 6:
        return found
    xy = cv2.undistortPoints(all_uv.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    Hm, _ = cv2.findHomography(X[all_ids, :2], xy, cv2.RANSAC, _GUIDE_RESIDUAL_PX / K[0, 0])
    if Hm is None:
        return found
    q = np.c_[X[all_ids, :2], np.ones(len(all_ids))] @ Hm.T
    res_px = np.linalg.norm(q[:, :2] / q[:, 2:] - xy, axis=1) * K[0, 0]
    keep = np.r_[np.ones(len(ids_f), bool), res_px[len(ids_f):] <= _GUIDE_RESIDUAL_PX]
    order = np.argsort(all_ids[keep])
    return all_ids[keep][order], all_uv[keep][order]


# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------

def _pose(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[:3]).as_matrix()
    T[:3, 3] = p[3:6]
    return T


def _camera_params(cal: FactoryCalibration) -> np.ndarray:
    K, d = cal.depth.K, dist8(cal.depth.dist)
    return np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], d, 0, 0, 0, cal.depth_to_color[:3, 3], 1.0, 0.0]


def _prior_std(p0: np.ndarray) -> np.ndarray:
    s = np.empty(_NP)
    s[0:2] = FACTORY_STD["f_rel"] * p0[0:2]
    s[2:4] = FACTORY_STD["c_px"]
    s[4:12] = np.maximum(FACTORY_STD["dist_rel"] * np.abs(p0[4:12]), FACTORY_STD["dist_floor"])
    s[_ROT] = np.deg2rad(FACTORY_STD["rotation_deg"])
    s[_TRA] = FACTORY_STD["translation_mm"] * 1e-3
    s[_S] = FACTORY_STD["scale"]
    s[_O] = FACTORY_STD["offset_mm"] * 1e-3
    return s


def _radial_modes(K: np.ndarray, dist: np.ndarray, r_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The radial displacement field at :data:`_RADII` of ``r_max`` (undistorted normalised
    radius): its derivative (3, 8) in px per unit of each distortion coefficient, and what a
    factory is good to there (3,) px (:data:`FACTORY_STD`)."""
    r = r_max * np.array(_RADII)
    d = dist8(dist)
    r2 = r ** 2
    pw = np.stack([r2, r2 ** 2, r2 ** 3], axis=1)
    num = 1 + pw @ d[[0, 1, 4]]
    den = 1 + pw @ d[5:8]
    f = 0.5 * (K[0, 0] + K[1, 1])
    M = np.zeros((r.size, 8))
    M[:, [0, 1, 4]] = f * (r / den)[:, None] * pw
    M[:, 5:8] = -f * (r * num / den ** 2)[:, None] * pw
    sigma = FACTORY_STD["dist_rel"] * f * np.abs(r * num / den - r) + FACTORY_STD["dist_floor_px"]
    return M, sigma


class _Problem:
    """Residuals of one camera's data, as functions of the full parameter vector.

    Full vector: the 20 camera parameters (:data:`PARAM_NAMES`; rotation as a rotation vector
    applied on the left of the factory rotation, translation absolute, offset in metres), then
    6 per view (a rotation vector and translation added to the initial colour←board pose) when
    the board poses are refined. Every view's points are stacked, so one evaluation is a few
    array operations however many views there are.
    """

    def __init__(self, factory: FactoryCalibration, frames: list, T_cb0: dict, X_of, ir: dict,
                 color: dict, planes: dict, refine_boards: bool, sigma: dict):
        self.R_f = factory.depth_to_color[:3, :3]
        self.frames = frames
        self.refine_boards = refine_boards
        self.Kc, self.dc = factory.color.K, factory.color.dist
        self.n_full = _NP + (6 * len(frames) if refine_boards else 0)
        self.R0 = np.array([T_cb0[f][:3, :3] for f in frames])
        self.t0 = np.array([T_cb0[f][:3, 3] for f in frames])

        def stack(data):
            ks = [k for k, f in enumerate(frames) if f in data]
            if not ks:
                return np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, int)
            X = np.concatenate([X_of(data[frames[k]][0]) for k in ks])
            uv = np.concatenate([data[frames[k]][1] for k in ks])
            fi = np.concatenate([np.full(len(data[frames[k]][0]), k) for k in ks])
            return X, uv, fi
        self.X_ir, self.uv_ir, self.f_ir = stack(ir)
        self.X_c, self.uv_c, self.f_c = stack(color if refine_boards else {})
        ks = [k for k, f in enumerate(frames) if f in planes]
        self.pix = np.concatenate([planes[frames[k]][0] for k in ks]).reshape(-1, 1, 2) if ks else np.zeros((0, 1, 2))
        self.zm = np.concatenate([planes[frames[k]][1] for k in ks]) if ks else np.zeros(0)
        self.f_p = np.concatenate([np.full(len(planes[frames[k]][1]), k) for k in ks]) if ks else np.zeros(0, int)
        self.plane_frames = ks
        self.set_sigma(sigma)
        self.row_frame = np.concatenate([np.repeat(self.f_ir, 2), np.repeat(self.f_c, 2), self.f_p])
        self._rays: dict = {}

    def set_sigma(self, sigma: dict) -> None:
        self.sigma = sigma                      # "ir" px (or frame → px), "color" px; "depth" frame → m
        ir = sigma["ir"]
        self.sig_ir = (np.array([ir[self.frames[k]] for k in self.f_ir]) if isinstance(ir, dict)
                       else np.full(self.f_ir.size, float(ir)))[:, None]
        self.sig_p = np.array([sigma["depth"][self.frames[k]] for k in self.f_p]) if self.f_p.size else np.zeros(0)

    def depth_to_color(self, p: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(p[_ROT]).as_matrix() @ self.R_f
        T[:3, 3] = p[_TRA]
        return T

    @staticmethod
    def lens(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        K = np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])
        return K, p[4:12].copy()

    def board_poses(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Colour←board rotations (F, 3, 3) and translations (F, 3)."""
        if not self.refine_boards:
            return self.R0, self.t0
        q = p[_NP:].reshape(-1, 6)
        return Rotation.from_rotvec(q[:, :3]).as_matrix() @ self.R0, self.t0 + q[:, 3:]

    def board_pose(self, p: np.ndarray, k: int) -> np.ndarray:
        R, t = self.board_poses(p)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[k], t[k]
        return T

    def rays(self, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates of every sampled depth pixel, cached per lens: the
        board-pose columns of the Jacobian and most steps keep the lens."""
        key = (K.tobytes(), dist.tobytes())
        xy = self._rays.get(key)
        if xy is None:
            crit = (cv2.TERM_CRITERIA_COUNT, 30, 0)   # a fixed count keeps the residual smooth in p
            xy = (cv2.undistortPoints(self.pix, K, dist, None, None, criteria=crit).reshape(-1, 2)
                  if len(self.pix) else np.zeros((0, 2)))
            if len(self._rays) > 3:
                self._rays.clear()
            self._rays[key] = xy
        return xy

    def parts(self, p: np.ndarray) -> dict:
        """Physical residuals: IR and colour reprojection errors (N, 2) px, and the board-plane
        z (depth camera, m) of each sampled depth pixel before the bias."""
        K, dist = self.lens(p)
        T_cd = self.depth_to_color(p)
        R_dc = T_cd[:3, :3].T
        t_dc = -R_dc @ T_cd[:3, 3]
        R_cb, t_cb = self.board_poses(p)
        R_db = R_dc @ R_cb
        t_db = t_cb @ R_dc.T + t_dc
        out = {}
        P = np.einsum("nij,nj->ni", R_db[self.f_ir], self.X_ir) + t_db[self.f_ir]
        out["ir"] = project(P, K, dist) - self.uv_ir
        if self.refine_boards:
            P = np.einsum("nij,nj->ni", R_cb[self.f_c], self.X_c) + t_cb[self.f_c]
            out["color"] = project(P, self.Kc, self.dc) - self.uv_c
        else:
            out["color"] = np.zeros((0, 2))
        n = R_db[:, :, 2]
        d = np.einsum("ni,ni->n", n, t_db)
        xy = self.rays(K, dist)
        nf = n[self.f_p]
        denom = xy[:, 0] * nf[:, 0] + xy[:, 1] * nf[:, 1] + nf[:, 2]
        out["z_plane"] = d[self.f_p] / np.where(np.abs(denom) > 1e-9, denom, 1e-9)
        out["rays"] = xy
        return out

    def residuals(self, p: np.ndarray) -> np.ndarray:
        r = self.parts(p)
        return np.concatenate([(r["ir"] / self.sig_ir).ravel(), (r["color"] / self.sigma["color"]).ravel(),
                               (self.zm - (p[_S] * r["z_plane"] + p[_O])) / self.sig_p])


def _jacobian(fun, x: np.ndarray, ng: int, n_board_cols: int, row_frame: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Forward differences of ``fun`` at ``x``, whose first ``ng`` entries are camera parameters
    and the last ``n_board_cols`` 6 per view, grouped: a view's pose touches only its own rows
    (``row_frame``), so the same pose component of every view is stepped at once (6 evaluations
    for all views' poses)."""
    r0 = fun(x)
    J = np.zeros((r0.size, x.size))
    for j in range(ng):
        xp = x.copy()
        xp[j] += h[j]
        J[:, j] = (fun(xp) - r0) / h[j]
    if n_board_cols:
        nf = n_board_cols // 6
        for c in range(6):
            cols = ng + 6 * np.arange(nf) + c
            xp = x.copy()
            xp[cols] += h[cols]
            d = fun(xp) - r0
            J[np.arange(r0.size), cols[row_frame]] = d / h[cols[row_frame]]
    return J


def _mad(e: np.ndarray) -> float:
    e = np.asarray(e, np.float64)
    return 1.4826 * float(np.median(np.abs(e - np.median(e)))) if e.size else float("nan")


# --------------------------------------------------------------------------------------------
# the estimator
# --------------------------------------------------------------------------------------------

def _select_pixels(T_db: np.ndarray, K: np.ndarray, dist: np.ndarray, depth: np.ndarray, outline_m: np.ndarray,
                   max_pixels: int, erode_px: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Sampled pixels (N, 2) of the board region of a raw depth image and their depth (m)."""
    h, w = depth.shape
    poly = np.c_[outline_m, np.zeros(len(outline_m))] @ T_db[:3, :3].T + T_db[:3, 3]
    if np.any(poly[:, 2] <= 0.05):
        return np.zeros((0, 2)), np.zeros(0)
    # the outline's edges are densified: a straight board edge is curved in the distorted image
    t = np.linspace(0, 1, 12, endpoint=False)
    dense = np.concatenate([a + t[:, None] * (b - a) for a, b in zip(poly, np.roll(poly, -1, axis=0))])
    uv = project(dense, K, dist)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round(uv * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    if erode_px > 0:
        mask = cv2.erode(mask, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8))
    v, u = np.nonzero(mask & (depth > 0))
    if u.size > max_pixels:
        pick = rng.choice(u.size, max_pixels, replace=False)
        u, v = u[pick], v[pick]
    return np.c_[u, v].astype(np.float64), depth[v, u].astype(np.float64) * 1e-3


def _tilt_spread_deg(normals: list[np.ndarray]) -> float:
    if len(normals) < 2:
        return 0.0
    N = np.array(normals)
    cos = np.clip(N @ N.T, -1, 1)
    return float(np.degrees(np.arccos(cos.min())))


def estimate_depth_calibration(camera: str, factory: FactoryCalibration, board,
                               board_to_color: Mapping[Hashable, np.ndarray], *,
                               ir_corners: Mapping[Hashable, tuple] | None = None,
                               color_corners: Mapping[Hashable, tuple] | None = None,
                               depth: Mapping[Hashable, np.ndarray] | None = None,
                               color: Intrinsics | None = None,
                               max_pixels_per_view: int = 300, erode_px: int = 4,
                               min_corners: int = 6, seed: int = 0) -> DepthCalibration:
    """Estimate one camera's depth lens, depth→colour and depth bias from one take.

    Parameters
    ----------
    camera : str
        Name for the record and messages.
    factory : FactoryCalibration
        The unit's own calibration: the start, and the value of whatever the take cannot observe.
    board : calibrate.targets.Board
        The board (its ``object_points(ids)`` and the hull of its corners for the plane region).
    board_to_color : mapping frame → (4, 4)
        Board → colour camera per view, metres (``RigCalibration.board_to_camera``).
    ir_corners : mapping frame → (ids (N,), corners_px (N, 2)), optional
        Board corners found in the IR image (raw depth geometry, :func:`detect_ir`).
    color_corners : mapping frame → (ids, corners_px), optional
        The colour corners of those views: given, the board poses are refined jointly with the
        colour lens held at ``color`` (or the factory colour lens), so their uncertainty enters
        the σ; without them the poses are taken as exact.
    depth : mapping frame → (576, 640) uint16 mm, optional
        Raw depth images (depth camera geometry): board-plane constraints and the bias.
    max_pixels_per_view, erode_px : int
        Depth pixels sampled per view, and pixels trimmed off the board region's edge (flying
        pixels and the registration's own error live there).

    Returns
    -------
    DepthCalibration
    """
    ir_corners = dict(ir_corners or {})
    color_corners = dict(color_corners or {})
    depth = dict(depth or {})
    if color is not None:
        factory_c = FactoryCalibration(color, factory.depth, factory.depth_to_color)
    else:
        factory_c = factory
    dw, dh = factory.depth.size
    for f, d in depth.items():
        d = np.asarray(d)
        if d.dtype != np.uint16 or d.shape != (dh, dw):
            raise ValueError(f"{camera} frame {f!r}: raw depth must be uint16 {dw}×{dh} (the depth camera's "
                             f"geometry), got {d.dtype} {d.shape[::-1]}")
    X_of = board.object_points
    outline = board_outline(board.object_points())
    frames_pose = [f for f in board_to_color]
    ir = {f: (np.asarray(i, np.int64).ravel(), np.asarray(c, np.float64).reshape(-1, 2))
          for f, (i, c) in ir_corners.items() if f in board_to_color and len(np.ravel(i)) >= min_corners}
    col = {f: (np.asarray(i, np.int64).ravel(), np.asarray(c, np.float64).reshape(-1, 2))
           for f, (i, c) in color_corners.items() if f in board_to_color and len(np.ravel(i)) >= 4}
    T_cb0 = {f: np.asarray(board_to_color[f], np.float64) for f in frames_pose}
    p0 = _camera_params(factory)
    K0, d0 = factory.depth.K, p0[4:12]
    T_dc0 = invert_pose(factory.depth_to_color)
    rng = np.random.default_rng(seed)
    planes, sig_depth, normals, zs = {}, {}, [], []
    for f in frames_pose:
        T_db = T_dc0 @ T_cb0[f]
        normals.append(T_db[:3, 2] * np.sign(T_db[:3, 2] @ T_db[:3, 3] or 1.0))
        if f not in depth:
            continue
        pix, zm = _select_pixels(T_db, K0, d0, np.asarray(depth[f]), outline, max_pixels_per_view, erode_px, rng)
        if len(zm) < 30:
            continue
        planes[f] = (pix, zm)
    warnings: list[str] = []
    kept: dict[str, str] = {}
    frames = [f for f in frames_pose if f in ir or f in planes]
    source = "ir" if ir else ("planes" if planes else "factory")
    n_views = len(frames)

    def factory_record(reason: str) -> DepthCalibration:
        kept_all = {n: reason for n in PARAM_NAMES}
        return DepthCalibration(camera, factory.depth, factory.depth_to_color.copy(), 1.0, 0.0,
                                {}, n_views, len(ir), len(planes), "factory", kept_all,
                                warnings + [reason], factory, {}, scale_fitted=False)

    if not frames:
        return factory_record("no view with board corners in IR (≥ %d) nor board depth: factory values kept; "
                              "capture the board in front of this camera with IR frames recorded" % min_corners)
    if source == "planes" and len(planes) < 3:
        return factory_record(f"only {len(planes)} view(s) of board depth and no IR corners: depth→colour is "
                              "singular; factory values kept — capture ≥ 3 board orientations (ideally "
                              f"{RECOMMENDED_VIEWS['planes']}), or record IR frames")

    # initial depth noise per view about the factory planes (the bias is not yet known)
    prob0 = _Problem(factory_c, frames, T_cb0, X_of, ir, col, planes, False,
                     {"ir": 1.0, "color": 1.0, "depth": {f: 1.0 for f in planes}})
    e0 = prob0.zm - prob0.parts(p0)["z_plane"]
    for k in prob0.plane_frames:
        sel = prob0.f_p == k
        sig_depth[frames[k]] = max(_mad(e0[sel]), 5e-4)
        zs.append(prob0.zm[sel])
    z_all = np.concatenate(zs) if zs else np.zeros(0)
    z_span = float(np.percentile(z_all, 99) - np.percentile(z_all, 1)) if z_all.size else 0.0

    # which parameters are candidates at all
    free = np.zeros(_NP, bool)
    if len(ir) >= 3:
        free[[0, 1, 2, 3] + _DIST_CANDIDATES] = True
    else:
        why = ("no IR frames: the depth lens needs IR board corners" if not ir else
               f"only {len(ir)} IR view(s): the depth lens needs ≥ 3")
        for j in range(12):
            kept[PARAM_NAMES[j]] = why
    for j in range(12):
        if j in _DIST and j not in _DIST_CANDIDATES and PARAM_NAMES[j] not in kept:
            kept[PARAM_NAMES[j]] = "rational denominator term: not separable from k1–k3 on a board take"
    free[_ROT + _TRA] = True
    if planes:
        free[_O] = True
        if z_span >= _MIN_Z_SPAN_M:
            free[_S] = True
        else:
            kept["scale"] = (f"board depth spans only {z_span:.2f} m (< {_MIN_Z_SPAN_M} m): scale not separable "
                             "from offset, scale 1; add views at other distances")
    else:
        kept["scale"] = kept["offset"] = "no raw depth: bias not measured"
    spread = _tilt_spread_deg(normals)
    refine_boards = bool(col)
    sigma = {"ir": 0.15, "color": 0.1, "depth": dict(sig_depth)}
    prior = _prior_std(p0)
    # the field is judged out to where the take's IR corners and board depth reach (the NFOV
    # image's corners lie outside its field of view); beyond, it is the factory's, extrapolated
    seen = [c for _, c in ir.values()] + [pix for pix, _ in planes.values()]
    uv_seen = np.concatenate(seen).reshape(-1, 1, 2) if seen else np.array([[[dw / 2, dh / 2]]], np.float64)
    r_cover = max(float(np.percentile(np.linalg.norm(cv2.undistortPoints(uv_seen, K0, d0).reshape(-1, 2), axis=1),
                                      95)), 0.1)
    M_rad, sig_rad = _radial_modes(K0, d0, r_cover)
    # the field modes: each moves the radial displacement at one radius by its factory σ
    rad_modes = np.linalg.solve(M_rad[:, [j - 4 for j in _RADIAL]], np.diag(sig_rad))

    def prior_matrix(free_mask: np.ndarray) -> np.ndarray:
        """The factory prior's rows on the free lens and depth→colour parameters, in units of
        ``prior``: one per parameter, and the radial terms' through the displacement field."""
        fi = np.nonzero(free_mask)[0]
        rows = [np.eye(len(fi))[c] for c, j in enumerate(fi) if j < _S and j not in _RADIAL]
        rad = [c for c, j in enumerate(fi) if j in _RADIAL]
        if rad:
            block = np.zeros((len(sig_rad), len(fi)))
            block[:, rad] = M_rad[:, fi[rad] - 4] * prior[fi[rad]] / sig_rad[:, None]
            rows.extend(block)
        return np.array(rows).reshape(-1, len(fi))

    def field_std(cov_g: np.ndarray, free_mask: np.ndarray) -> np.ndarray:
        """σ (px) of the radial displacement at the judged radii, from a covariance of the free
        parameters."""
        fi = np.nonzero(free_mask)[0]
        rad = [c for c, j in enumerate(fi) if j in _RADIAL]
        if not rad:
            return np.zeros(len(sig_rad))
        Mf = M_rad[:, fi[rad] - 4]
        return np.sqrt(np.maximum(np.diag(Mf @ cov_g[np.ix_(rad, rad)] @ Mf.T), 0))
    board_scale = np.tile(np.r_[np.full(3, np.deg2rad(0.05)), np.full(3, 1e-3)], len(frames))

    def solve(free_mask: np.ndarray, start: np.ndarray, sigma: dict):
        prob = _Problem(factory_c, frames, T_cb0, X_of, ir, col, planes, refine_boards, sigma)
        scale = np.r_[prior[free_mask], board_scale if refine_boards else []]
        full0 = start.copy() if start.size == prob.n_full else np.r_[start, np.zeros(prob.n_full - start.size)]
        idx = np.r_[np.nonzero(free_mask)[0], _NP + np.arange(6 * len(frames)) if refine_boards else []].astype(int)

        def full(x):
            q = full0.copy()
            q[idx] = full0[idx] + x * scale
            return q

        ng = int(free_mask.sum())
        # the factory values are a prior (in units of what a factory is good to): a take that
        # barely constrains a parameter moves it only as far as its evidence outweighs the
        # factory's, never to a wild value
        Pm = prior_matrix(free_mask)
        off = (full0[idx[:ng]] - p0[idx[:ng]]) / scale[:ng]

        def data(x):
            return prob.residuals(full(x))

        def fun(x):
            return np.r_[data(x), Pm @ (x[:ng] + off)]

        J_prior = np.zeros((Pm.shape[0], idx.size))
        J_prior[:, :ng] = Pm

        def jac(x):
            return np.vstack([_jacobian(data, x, ng, 6 * len(frames) if refine_boards else 0,
                                        prob.row_frame, np.full(x.size, 1e-4)), J_prior])

        x0 = np.zeros(idx.size)
        res = least_squares(fun, x0, jac=jac, method="trf", loss="cauchy", f_scale=3.0, x_scale=1.0,
                            tr_solver="exact", max_nfev=60, ftol=1e-9, xtol=1e-9)
        q = full(res.x)
        # σ of the take alone (the prior's rows left out): what decides whether a parameter is
        # observed; from the robustly weighted Gauss–Newton Hessian (least_squares' res.jac)
        Jd = res.jac[:res.jac.shape[0] - Pm.shape[0]]
        JTJ = Jd.T @ Jd
        w, V = np.linalg.eigh(JTJ)
        good = w > max(w.max(), 1e-300) * 1e-12
        cov = (V[:, good] / w[good]) @ V[:, good].T
        var = np.diag(cov).copy()
        null = (V[:, ~good] ** 2).sum(axis=1) > 1e-6 if (~good).any() else np.zeros(idx.size, bool)
        var[null] = np.inf
        std_full = np.zeros(full0.size)
        std_full[idx] = np.sqrt(np.maximum(var, 0)) * scale
        cov_g = cov[:ng, :ng] * np.outer(scale[:ng], scale[:ng])
        return prob, q, std_full, cov_g, res

    def total_std(prob: _Problem, q: np.ndarray, free_mask: np.ndarray, kept_mask: np.ndarray):
        """σ of the estimates with the kept parameters' own factory uncertainty carried in: a
        kept lens or translation that is off by its factory error biases what is estimated
        (a depth cx error of 2 px turns depth→colour by 0.2°), and the data cannot show it."""
        scale = np.r_[prior[free_mask], board_scale if refine_boards else []]
        idx = np.r_[np.nonzero(free_mask)[0], _NP + np.arange(6 * len(frames)) if refine_boards else []].astype(int)
        # the radial terms' factory error is the field's (its modes below), whichever are kept
        kidx = [j for j in np.nonzero(kept_mask)[0] if j not in _DIST or j in _TANGENTIAL]

        def fun_at(delta_idx, delta):
            qq = q.copy()
            qq[delta_idx] += delta
            return prob.residuals(qq)
        r0 = prob.residuals(q)
        J = _jacobian(lambda x: fun_at(idx, x * scale), np.zeros(idx.size), int(free_mask.sum()),
                      6 * len(frames) if refine_boards else 0, prob.row_frame, np.full(idx.size, 1e-4))
        cols = [(fun_at([j], 1e-4 * prior[j]) - r0) / 1e-4 for j in kidx]
        cols += [(fun_at(_RADIAL, 1e-3 * m) - r0) / 1e-3 for m in rad_modes.T]
        Jk = np.stack(cols, axis=1)
        w = 1.0 / (1.0 + (r0 / 3.0) ** 2)            # the Cauchy loss's IRLS weights at f_scale 3
        N = (J * w[:, None]).T @ J
        ng_ = int(free_mask.sum())
        Pm = prior_matrix(free_mask)
        N[:ng_, :ng_] += Pm.T @ Pm                     # the factory prior
        cov = np.linalg.pinv(N, rcond=1e-12, hermitian=True)
        dx = -cov @ ((J * w[:, None]).T @ Jk)
        cov = cov + dx @ dx.T
        ng = int(free_mask.sum())
        std_full = np.zeros(q.size)
        std_full[idx] = np.sqrt(np.maximum(np.diag(cov), 0)) * scale
        cov_g = cov[:ng, :ng] * np.outer(scale[:ng], scale[:ng])
        return std_full, cov_g

    def kept_from(free_mask: np.ndarray) -> np.ndarray:
        """The kept lens, depth→colour and (with depth) bias scale: they carry their factory σ."""
        kept_mask = ~free_mask
        kept_mask[_O] = False
        kept_mask[_S] = kept_mask[_S] and bool(planes)
        return kept_mask

    def ratios(std, cov, free_mask, k: float = 1.0):
        """Per parameter: σ over ``k`` × the factory's σ, the radial terms by the field they
        make; and the field's σ at the judged radii."""
        r = np.where(free_mask, std[:_NP] / (k * prior), 0.0)
        fs = field_std(cov, free_mask) if cov is not None else np.full(len(sig_rad), np.inf)
        for j in _RADIAL:
            if free_mask[j]:
                r[j] = np.max(fs / (k * sig_rad))
        r[[_S, _O]] = 0.0                       # the bias is always estimated when measured
        return r, fs

    def radial_why(j, fs):
        i = int(np.argmax(fs / sig_rad))
        return (f"radial distortion field not observed by this take for {PARAM_NAMES[j]} (σ {fs[i]:.2f} px at "
                f"{_RADII[i]:.0%} of the radius the take's corners and depth reach > the factory's {sig_rad[i]:.2f} px)")

    prob, q, std_full, cov_g, res = solve(free, p0.copy(), sigma)
    # the noise levels (per residual kind, per view for depth and IR) come from the fit
    sigma = _renew_sigma(prob, q, sigma)
    prob, q, std_full, cov_g, res = solve(free, q, sigma)
    # 1. not observed: the take alone pins it no better than the factory did; with the factory
    # as the prior it would stay there anyway, so it keeps the factory value. One at a time, the
    # least observed first: distortion terms are strongly correlated, so fixing one (the
    # field's highest order, say) often makes the others observable; fixing a parameter never
    # loosens the others, so this ends
    while True:
        finite = np.isfinite(std_full[:_NP][free]).all()
        r_data, f_data = ratios(std_full, cov_g if finite else None, free)
        if finite and not (free & (r_data > 1.0)).any():
            break
        over = free & ((r_data > 1.0) | ~np.isfinite(std_full[:_NP]))
        over[[_S, _O]] = False
        if not over.any():
            break
        dist_over = [j for j in _DIST if over[j] and j not in _RADIAL] + [j for j in _RADIAL[::-1] if over[j]][:1]
        j = max(dist_over, key=lambda j: r_data[j]) if dist_over else int(np.argmax(np.where(over, r_data, -1)))
        free[j] = False
        q = q.copy()
        q[j] = p0[j]
        kept[PARAM_NAMES[j]] = (radial_why(j, f_data) if j in _RADIAL else
                                f"not observed by this take (σ {_fmt_param(j, std_full[j], p0)} > what the factory "
                                f"is good to, {_fmt_param(j, prior[j], p0)})")
        prob, q, std_full, cov_g, res = solve(free, q, sigma)
    # 2. depth→colour with the kept lens's factory uncertainty carried in is still expected to
    # beat the factory's (planes alone fit its translation tightly, but through a factory lens
    # that is itself off: measured, they made it worse than the factory's). Only depth→colour,
    # the worst first: fixing a lens term here raises every other total σ, and that cascaded
    # through a lens the take had pinned
    while np.isfinite(std_full[:_NP][free]).all():
        std_tot, _ = total_std(prob, q, free, kept_from(free))
        r_tot = np.where(free, std_tot[:_NP] / prior, 0.0)
        over = [j for j in _ROT + _TRA if free[j] and r_tot[j] > 1.0]
        if not over:
            break
        j = max(over, key=lambda j: r_tot[j])
        free[j] = False
        q = q.copy()
        q[j] = p0[j]
        kept[PARAM_NAMES[j]] = (f"not better than factory (σ {_fmt_param(j, std_tot[j], p0)} with the kept "
                                f"lens's factory uncertainty > the factory's {_fmt_param(j, prior[j], p0)})")
        prob, q, std_full, cov_g, res = solve(free, q, sigma)
    # estimated, but short of a third of the factory's σ: the factory prior still carries them
    weak, _ = ratios(std_full, cov_g, free, _OBSERVED) if np.isfinite(std_full[:_NP][free]).all() else (None, None)
    weak = [PARAM_NAMES[j] for j in range(_S) if weak is not None and free[j] and weak[j] > 1.0]
    p = q[:_NP]
    free_idx = np.nonzero(free)[0]
    if not np.isfinite(std_full[:_NP][free]).all():
        return factory_record("singular problem (a parameter has no constraint): factory values kept")
    std_data = _std_record(p, std_full[:_NP], cov_g, free_idx)
    std_full, cov_g = total_std(prob, q, free, kept_from(free))

    K, dist = prob.lens(p)
    d2c = prob.depth_to_color(p)
    std = _std_record(p, std_full[:_NP], cov_g, free_idx)
    std["data_only"] = std_data
    # residual summaries at the solution
    r = prob.parts(q)
    rms_ir = float(np.sqrt(np.mean(r["ir"] ** 2))) if ir else float("nan")
    plane_res = _mad(prob.zm - (p[_S] * r["z_plane"] + p[_O])) * 1e3 if planes else float("nan")

    # weak data: say what to capture
    need = RECOMMENDED_VIEWS["ir" if ir else "planes"]
    have = len(ir) if ir else len(planes)
    if have < need:
        warnings.append(f"only {have} {'IR' if ir else 'depth'} views: σ is large and parameters may stay at factory; "
                        f"capture ≥ {need} board views spread over the depth image and over distance")
    if spread < _MIN_TILT_SPREAD_DEG:
        warnings.append(f"boards nearly parallel (normals within {spread:.0f}°): tilt the board by ±30° about both "
                        "axes between views")
    lens_kept = [n for n in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3") if n in kept and ir]
    if len(ir) >= 3 and lens_kept:
        warnings.append(f"depth lens {', '.join(lens_kept)} kept at factory: show the board near the depth image's "
                        "edges and corners, tilted")
    if weak:
        warnings.append(f"{', '.join(weak)} observed only to between a third of the factory's σ and the factory's: "
                        f"estimated with the factory values as a prior; capture ≥ {RECOMMENDED_VIEWS['ir' if ir else 'planes']} "
                        "views spread over the depth image, tilted and at several distances")
    d2c_kept = [n for n in ("rx", "ry", "rz", "tx", "ty", "tz") if n in kept]
    if d2c_kept:
        warnings.append(f"depth→colour {', '.join(d2c_kept)} kept at factory: "
                        + ("record IR frames, or capture more board orientations"
                           if not ir else "capture more views with the board at several orientations"))
    loose = [what for what, v, lim in (("rotation", std["rotation_deg"], FACTORY_STD["rotation_deg"]),
                                       ("translation", std["translation_mm"], FACTORY_STD["translation_mm"]))
             if v > lim * _OBSERVED]
    if loose and any(n in kept for n in ("fx", "fy", "cx", "cy", "k1")):
        warnings.append(f"depth→colour {' and '.join(loose)} σ ({std['rotation_deg']:.3f}° / {std['translation_mm']:.2f} mm, "
                        "with the kept depth lens's factory uncertainty) is over a third of the factory's: it fits this "
                        "take's registration, partly by absorbing the kept lens's error, but is not a trustworthy "
                        f"transform; capture ≥ {RECOMMENDED_VIEWS['ir']} views with IR frames")
    if source == "planes":
        warnings.append("no IR frames: depth→colour from board planes alone (σ "
                        f"{std['rotation_deg']:.3f}° / {std['translation_mm']:.2f} mm); the depth lens stays factory")
    if not refine_boards:
        warnings.append("colour corners not given: board poses taken as exact, so σ leaves out their error")

    if not free[:_S].any():
        # nothing of the lens or depth→colour beat the factory: only the bias was measured
        source = "factory"
        warnings.append("no depth lens or depth→colour parameter is observed better than the factory's: factory "
                        "values kept, only the depth bias measured")
    rec = DepthCalibration(camera, Intrinsics(dw, dh, K, dist), d2c, float(p[_S]), float(p[_O] * 1e3), std,
                           n_views, len(ir), len(planes), source, kept, warnings, factory,
                           rms_ir_px=rms_ir, plane_residual_mm=plane_res,
                           n_pixels=int(sum(len(v[1]) for v in planes.values())),
                           z_range_m=(float(z_all.min()), float(z_all.max())) if z_all.size else (np.nan, np.nan),
                           scale_fitted=bool(free[_S]))
    if source != "factory":                         # with the factory geometry there is nothing to compare
        rec.check = compare_registration(rec, board, board_to_color, ir_corners=ir, depth=depth,
                                         max_pixels_per_view=max_pixels_per_view, erode_px=erode_px)
    if rec.worse_than_factory:
        warnings.append("the calibrated registration fits this take worse than the factory one "
                        f"({_check_text(rec.check)}): keep the factory values")
    return rec


def _renew_sigma(prob: _Problem, q: np.ndarray, sigma: dict) -> dict:
    """Noise levels from the residuals of the current fit (robust: MAD), depth and IR per view:
    both grow with distance (IR falls off as 1/r², a far board's corners are found in a dim,
    noisy image). A view's IR level is shrunk towards the take's, as 24 corners give a rough
    MAD."""
    r = prob.parts(q)
    e = prob.zm - (q[_S] * r["z_plane"] + q[_O])
    dep = {prob.frames[k]: max(_mad(e[prob.f_p == k]), 5e-4) for k in prob.plane_frames}
    out = {"ir": sigma["ir"], "color": sigma["color"], "depth": dep or sigma["depth"]}
    if r["ir"].size:
        g = max(_mad(r["ir"].ravel()), 0.01)
        out["ir"] = {}
        for k in np.unique(prob.f_ir):
            e_v = r["ir"][prob.f_ir == k].ravel()
            out["ir"][prob.frames[k]] = max(np.sqrt((e_v.size * _mad(e_v) ** 2 + 20 * g ** 2) / (e_v.size + 20)), 0.01)
    if r["color"].size:
        out["color"] = max(_mad(r["color"].ravel()), 0.005)
    return out


def _fmt_param(j: int, v: float, p0: np.ndarray) -> str:
    name = PARAM_NAMES[j]
    if name in ("fx", "fy"):
        return f"{100 * v / p0[j]:.3f} %"
    if name in ("cx", "cy"):
        return f"{v:.2f} px"
    if j in _ROT:
        return f"{np.degrees(v):.3f}°"
    if j in _TRA or j == _O:
        return f"{v * 1e3:.2f} mm"
    return f"{v:.2g}"


def _std_record(p: np.ndarray, s: np.ndarray, cov: np.ndarray, free_idx: np.ndarray) -> dict:
    pos = {j: i for i, j in enumerate(free_idx)}

    def block(js):
        ii = [pos[j] for j in js if j in pos]
        return float(np.sqrt(np.trace(cov[np.ix_(ii, ii)]))) if ii else 0.0
    return {"fx_pct": float(100 * s[0] / p[0]), "fy_pct": float(100 * s[1] / p[1]),
            "cx_px": float(s[2]), "cy_px": float(s[3]), "dist": [float(v) for v in s[4:12]],
            "rotation_deg": float(np.degrees(block(_ROT))), "translation_mm": block(_TRA) * 1e3,
            "rotation_xyz_deg": [float(np.degrees(v)) for v in s[_ROT]],
            "translation_xyz_mm": [float(v * 1e3) for v in s[_TRA]],
            "scale": float(s[_S]), "offset_mm": float(s[_O] * 1e3)}


# --------------------------------------------------------------------------------------------
# the check: is the calibrated registration better than the factory one?
# --------------------------------------------------------------------------------------------

def registration_metrics(cal: FactoryCalibration, board, board_to_color: Mapping[Hashable, np.ndarray], *,
                         ir_corners: Mapping | None = None, depth: Mapping | None = None,
                         bias: tuple[float, float] | None = None, fit_scale: bool = True,
                         max_pixels_per_view: int = 300, erode_px: int = 4, seed: int = 1) -> dict:
    """How well a registration (depth lens + depth→colour) fits a take's views.

    ``plane_mm``: median distance, in the colour camera, of the board's raw depth pixels
    (back-projected with the depth lens, the bias removed, carried by depth→colour) to the board
    plane of the colour pose — what a registered depth image's error on the board is.
    ``ir_px``: median reprojection error of the board corners in the IR image. ``bias``: (scale,
    offset_mm) to remove; None fits the best one for this registration, so a factory
    registration is not blamed for a bias it never claimed to know (its offset alone, scale 1,
    when not ``fit_scale``: a take whose depth spans too little to separate them).
    """
    outline = board_outline(board.object_points())
    T_dc = invert_pose(cal.depth_to_color)
    K, dist = cal.depth.K, cal.depth.dist
    rng = np.random.default_rng(seed)
    out = {"plane_mm": float("nan"), "ir_px": float("nan")}
    e = []
    for f, (ids, uv) in (ir_corners or {}).items():
        if f not in board_to_color:
            continue
        T_db = T_dc @ np.asarray(board_to_color[f])
        X = board.object_points(ids)
        e.append(project(X @ T_db[:3, :3].T + T_db[:3, 3], K, dist) - np.asarray(uv).reshape(-1, 2))
    if e:
        # median, as for the planes: one mis-detected corner must not outweigh a better fit
        out["ir_px"] = float(np.median(np.linalg.norm(np.concatenate(e), axis=1)))
    samples = []
    for f, d in (depth or {}).items():
        if f not in board_to_color:
            continue
        T_cb = np.asarray(board_to_color[f])
        pix, zm = _select_pixels(T_dc @ T_cb, K, dist, np.asarray(d), outline, max_pixels_per_view, erode_px, rng)
        if len(zm) < 30:
            continue
        xy = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, dist, None, None,
                                 criteria=(cv2.TERM_CRITERIA_COUNT, 30, 0)).reshape(-1, 2)
        rays = np.c_[xy, np.ones(len(xy))]
        T_db = T_dc @ T_cb
        n, c = T_db[:3, 2], T_db[:3, 3]
        z_plane = (n @ c) / (rays @ n)
        samples.append((rays, zm, z_plane, T_cb))
    if samples:
        if bias is None:
            z = np.concatenate([s[2] for s in samples])
            m = np.concatenate([s[1] for s in samples])
            A = np.c_[z, np.ones_like(z)] if fit_scale else np.ones((z.size, 1))
            y = m if fit_scale else m - z
            w = np.ones_like(z)
            for _ in range(10):                     # Cauchy-weighted line fit
                coef = np.linalg.lstsq(A * w[:, None], y * w, rcond=None)[0]
                r = y - A @ coef
                w = np.sqrt(1 / (1 + (r / (3 * max(_mad(r), 1e-4))) ** 2))
            s_, o_ = (float(coef[0]), float(coef[1])) if fit_scale else (1.0, float(coef[0]))
        else:
            s_, o_ = bias[0], bias[1] * 1e-3
        dists = []
        for rays, zm, _, T_cb in samples:
            P_d = rays * ((zm - o_) / s_)[:, None]
            P_c = P_d @ cal.depth_to_color[:3, :3].T + cal.depth_to_color[:3, 3]
            n_c, c_c = T_cb[:3, 2], T_cb[:3, 3]
            dists.append(np.abs((P_c - c_c) @ n_c))
        out["plane_mm"] = float(np.median(np.concatenate(dists)) * 1e3)
        out["bias"] = [s_, o_ * 1e3]
    return out


def compare_registration(rec: DepthCalibration, board, board_to_color, *, ir_corners=None, depth=None,
                         tolerance: float = 0.02, **kw) -> dict:
    """Factory against calibrated :func:`registration_metrics` on the same views; flags the
    calibration when it is worse on any metric by more than ``tolerance`` (relative) plus the
    metric's resolution (0.05 mm, 0.01 px)."""
    fac = registration_metrics(rec.factory, board, board_to_color, ir_corners=ir_corners, depth=depth,
                               fit_scale=rec.scale_fitted, **kw)
    cal = registration_metrics(rec.calibration(), board, board_to_color, ir_corners=ir_corners, depth=depth,
                               bias=(rec.scale, rec.offset_mm) if rec.n_plane_views else None, **kw)
    worse = []
    for key, eps in (("plane_mm", 0.05), ("ir_px", 0.01)):
        a, b = fac[key], cal[key]
        if np.isfinite(a) and np.isfinite(b) and b > a * (1 + tolerance) + eps:
            worse.append(key)
    return {"factory": fac, "calibrated": cal, "worse_than_factory": bool(worse), "worse": worse}


def _check_text(check: dict) -> str:
    f, c = check.get("factory", {}), check.get("calibrated", {})
    parts = []
    if np.isfinite(f.get("plane_mm", np.nan)):
        parts.append(f"board-plane {f['plane_mm']:.2f} → {c['plane_mm']:.2f} mm")
    if np.isfinite(f.get("ir_px", np.nan)):
        parts.append(f"IR {f['ir_px']:.2f} → {c['ir_px']:.2f} px")
    return ", ".join(parts)


def format_depth_calibration(rec: DepthCalibration) -> str:
    """A few lines for the command's output: change against factory, σ, kept parameters, warnings."""
    fac = rec.factory
    if rec.source == "factory":
        lines = [f"{rec.camera}: depth lens and depth→colour kept at factory ({rec.n_views} views: {rec.n_ir_views} IR, "
                 f"{rec.n_plane_views} with depth)"]
        if rec.n_plane_views:
            lines.append(f"{rec.camera}: bias scale {rec.scale:.5f} ± {rec.std.get('scale', np.nan):.5f}, offset "
                         f"{rec.offset_mm:+.2f} ± {rec.std.get('offset_mm', np.nan):.2f} mm")
        lines += [f"{rec.camera}: warning: {w}" for w in rec.warnings]
        return "\n".join(lines)
    dR = rec.depth_to_color[:3, :3] @ fac.depth_to_color[:3, :3].T
    dt = (rec.depth_to_color[:3, 3] - fac.depth_to_color[:3, 3]) * 1e3
    dfx = 100 * (rec.depth.K[0, 0] / fac.depth.K[0, 0] - 1)
    dcx = rec.depth.K[0, 2] - fac.depth.K[0, 2]
    s = rec.std
    lines = [f"{rec.camera}: depth from {rec.source} ({rec.n_views} views: {rec.n_ir_views} IR, {rec.n_plane_views} "
             f"with depth): depth→colour moved {rotation_angle_deg(dR):.3f}° / {np.linalg.norm(dt):.2f} mm from "
             f"factory (σ {s['rotation_deg']:.3f}° / {s['translation_mm']:.2f} mm); depth fx {dfx:+.3f} % "
             f"(σ {s['fx_pct']:.3f} %), cx {dcx:+.2f} px (σ {s['cx_px']:.2f} px); bias scale {rec.scale:.5f} "
             f"± {s['scale']:.5f}, offset {rec.offset_mm:+.2f} ± {s['offset_mm']:.2f} mm; "
             f"IR rms {rec.rms_ir_px:.3f} px, plane residual {rec.plane_residual_mm:.2f} mm",
             f"{rec.camera}: registration on this take, factory → calibrated: {_check_text(rec.check)}"]
    if rec.kept_factory:
        groups: dict[str, list[str]] = {}
        for n, why in rec.kept_factory.items():
            groups.setdefault(why, []).append(n)
        for why, names in groups.items():
            lines.append(f"{rec.camera}: kept at factory: {', '.join(names)} — {why}")
    for w in rec.warnings:
        lines.append(f"{rec.camera}: warning: {w}")
    return "\n".join(lines)
