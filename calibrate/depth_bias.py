"""Per-camera depth bias: scale and offset of the registered depth against the board plane.

The Azure Kinect's depth is off by up to about a centimetre on some units. The colour
calibration knows where the board was (its pose in the colour camera), so every registered
depth pixel on the board has a true z: the intersection of the pixel's ray with the board
plane. A robust straight-line fit of measured z against that plane z, over all board pixels of
all views, gives the unit's depth model ``z_measured = scale · z_true + offset``;
:func:`apply_depth_bias` inverts it.

Conventions: depth images are uint16 millimetres (0 = no measurement) registered to the
*undistorted* colour image, whose camera is ``K_optimal`` (zero distortion) — the layout of the
session's ``rgbd/<cam>/trans_depth`` images; poses are board→camera 4×4 in metres (the colour
camera's frame, which undistortion does not change); pixel centres at integer coordinates.
"""
from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibrate.calibration import Calibration

__all__ = [
    "DepthBias",
    "apply_depth_bias",
    "board_outline",
    "board_plane_depth",
    "depth_bias_from_rig",
    "estimate_depth_bias",
    "format_depth_bias",
    "calibration_depth_bias",
    "session_depth_bias",
]


@dataclass
class DepthBias:
    """``z_measured = scale · z_true + offset_mm`` for one camera, and how well it is known.

    Falsy (with ``note`` saying why) when no usable board pixels were found.
    """
    camera: str
    scale: float
    offset_mm: float
    scale_std: float
    offset_std_mm: float
    residual_std_mm: float
    """Robust (MAD) spread of the measured depth about the fitted line, over inlier pixels."""
    n_pixels: int
    """Pixels with weight in the final fit."""
    n_views: int
    z_range_m: tuple[float, float]
    scale_fitted: bool = True
    """False when the views span too little depth to separate scale from offset (then scale = 1)."""
    note: str = ""
    per_view: list[dict] = field(default_factory=list)
    """Per view: frame, n_pixels, median residual (mm) after the fit, median plane z (m)."""

    def __bool__(self) -> bool:
        return self.n_pixels > 0

    def correct(self, depth_mm: np.ndarray) -> np.ndarray:
        """Depth with this bias removed (see :func:`apply_depth_bias`)."""
        return apply_depth_bias(depth_mm, self.scale, self.offset_mm)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["z_range_m"] = list(self.z_range_m)
        return d


def calibration_depth_bias(calibration: Calibration | Mapping | None) -> dict[str, tuple[float, float]]:
    """Per camera (scale, offset_mm) from a calibration's ``depth_bias`` (as
    :func:`calibrate.rig.write_calibration` records it), for :func:`apply_depth_bias`."""
    doc = calibration.metadata if isinstance(calibration, Calibration) else (calibration or {})
    out = {}
    for cam, b in (doc.get("depth_bias") or {}).items():
        # A falsy estimate (no board pixels) records n_pixels 0 and says why; it removes nothing.
        if b and b.get("scale") and b.get("n_pixels", 1) and b.get("offset_mm") is not None:
            out[cam] = (float(b["scale"]), float(b["offset_mm"]))
    return out


def apply_depth_bias(depth_mm: np.ndarray, scale: float, offset_mm: float) -> np.ndarray:
    """Invert ``z_measured = scale · z_true + offset``: uint16 mm in, uint16 mm out, 0 stays 0."""
    d = np.asarray(depth_mm)
    if d.dtype != np.uint16:
        raise ValueError(f"depth must be uint16 millimetres, got {d.dtype}")
    if not scale > 0:
        raise ValueError(f"depth scale must be positive, got {scale}")
    z = (d.astype(np.float64) - offset_mm) / scale
    out = np.where(d > 0, np.clip(np.round(z), 1, 65535), 0)
    return out.astype(np.uint16)


def board_outline(board_points: np.ndarray) -> np.ndarray:
    """Convex hull (K, 2) in board coordinates (metres, z = 0 plane) of the board's points:
    the region whose depth is compared. The hull of a ChArUco board's inner corners stays a
    square inside the printed edge, away from the depth discontinuity."""
    pts = np.asarray(board_points, np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3) or len(pts) < 3:
        raise ValueError(f"board points must be (M, 2) or (M, 3) with M ≥ 3, got shape {pts.shape}")
    if pts.shape[1] == 3 and np.ptp(pts[:, 2]) > 1e-9:
        raise ValueError("board points must lie in the board's z = 0 plane")
    hull = cv2.convexHull(pts[:, :2].astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) < 3 or cv2.contourArea(hull.astype(np.float32)) <= 0:
        raise ValueError("board points are collinear: no area to compare depth on")
    return hull


def board_plane_depth(board_to_camera: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                      outline_m: np.ndarray, *, erode_px: int = 2) -> np.ndarray:
    """z (H, W) float64 metres of the board plane at each pixel inside the outline, NaN elsewhere.

    Parameters
    ----------
    board_to_camera : ndarray of shape (4, 4)
        Board → camera, metres.
    K : ndarray of shape (3, 3)
        The undistorted image's camera (zero distortion).
    image_size : (width, height)
    outline_m : ndarray of shape (K, 2)
        Convex polygon in board coordinates (:func:`board_outline`).
    erode_px : int
        Pixels trimmed off the polygon's edge.
    """
    w, h = (int(v) for v in image_size)
    T = np.asarray(board_to_camera, np.float64)
    poly = np.c_[outline_m, np.zeros(len(outline_m))] @ T[:3, :3].T + T[:3, 3]
    z = np.full((h, w), np.nan)
    if np.any(poly[:, 2] <= 1e-3):
        return z                                   # board (partly) behind the camera
    uv = poly[:, :2] / poly[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, np.round(uv * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    if erode_px > 0:
        mask = cv2.erode(mask, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8))
    v, u = np.nonzero(mask)
    if u.size == 0:
        return z
    n = T[:3, 2]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.size)], axis=1)
    denom = rays @ n
    ok = np.abs(denom) > 1e-9
    s = np.where(ok, (n @ T[:3, 3]) / np.where(ok, denom, 1), np.nan)
    s[s <= 0] = np.nan
    z[v, u] = s                                    # rays have z = 1, so the scale is the depth
    return z


def _views(views) -> list[tuple[Hashable, np.ndarray, np.ndarray]]:
    if isinstance(views, Mapping):
        items = [(f, T, d) for f, (T, d) in views.items()]
    else:
        items = [(i, T, d) for i, (T, d) in enumerate(views)]
    return items


def estimate_depth_bias(views, K_optimal: np.ndarray, board_points: np.ndarray, *, camera: str = "",
                        min_z_span_m: float = 0.5, min_pixels_per_view: int = 200,
                        erode_px: int = 2, iterations: int = 15) -> DepthBias:
    """Fit ``z_measured = scale · z_plane + offset`` over the board pixels of every view.

    Parameters
    ----------
    views : mapping frame → (board_to_camera, depth_mm), or a sequence of such pairs
        ``board_to_camera`` (4, 4) in metres from the colour calibration; ``depth_mm`` (H, W)
        uint16 registered to the undistorted colour image.
    K_optimal : ndarray of shape (3, 3)
        The undistorted colour camera.
    board_points : ndarray of shape (M, 3) or (M, 2)
        Board points (metres); their convex hull is the compared region.
    camera : str
        Name for the report.
    min_z_span_m : float
        Below this spread of plane depth over all views scale is not separable from offset:
        only the offset is fitted (scale = 1, ``scale_fitted`` False).
    min_pixels_per_view : int
        Views with fewer valid board pixels are skipped.

    Returns
    -------
    DepthBias

    Notes
    -----
    Iteratively reweighted least squares with Tukey's biweight (c = 4.685) on residuals scaled
    by each view's own MAD (depth noise grows with distance, and flying pixels at the board's
    edge are outliers), so each view is weighted by its inverse noise variance.
    """
    outline = board_outline(board_points)
    K = np.asarray(K_optimal, np.float64)
    zs, ms, vid, per = [], [], [], []
    for f, T, depth in _views(views):
        depth = np.asarray(depth)
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise ValueError(f"{camera} view {f!r}: depth must be a 2-D uint16 image of millimetres, "
                             f"got {depth.dtype} {depth.shape}")
        zp = board_plane_depth(T, K, (depth.shape[1], depth.shape[0]), outline, erode_px=erode_px)
        ok = np.isfinite(zp) & (depth > 0)
        if ok.sum() < min_pixels_per_view:
            per.append({"frame": f, "n_pixels": int(ok.sum()), "skipped": "too few board pixels with depth"})
            continue
        per.append({"frame": f, "n_pixels": int(ok.sum())})
        zs.append(zp[ok])
        ms.append(depth[ok].astype(np.float64) * 1e-3)
        vid.append(np.full(int(ok.sum()), len(zs) - 1))
    if not zs:
        return DepthBias(camera, 1.0, 0.0, np.inf, np.inf, np.nan, 0, 0, (np.nan, np.nan), False,
                         "no view has board pixels with depth", per)
    z, m, view = np.concatenate(zs), np.concatenate(ms), np.concatenate(vid)
    nv = len(zs)
    z_lo, z_hi = float(np.percentile(z, 1)), float(np.percentile(z, 99))
    fit_scale = (z_hi - z_lo) >= min_z_span_m
    note = "" if fit_scale else (f"plane depth spans only {z_hi - z_lo:.2f} m (< {min_z_span_m} m): scale not "
                                 "separable from offset, offset fitted with scale 1; add views at other distances")
    A = np.c_[z, np.ones_like(z)] if fit_scale else np.ones((z.size, 1))
    b = m if fit_scale else m - z
    # start: plain least squares per all pixels, then robust iterations
    w = np.ones_like(z)
    coef = np.linalg.lstsq(A, b, rcond=None)[0]
    sig_v = np.ones(nv)
    for _ in range(iterations):
        e = b - A @ coef
        for k in range(nv):
            sel = view == k
            ek = e[sel] - np.median(e[sel])
            sig_v[k] = max(1.4826 * float(np.median(np.abs(ek))), 2e-4)
        sv = sig_v[view]
        u = e / (4.685 * sv)
        w = np.where(np.abs(u) < 1, (1 - u ** 2) ** 2, 0.0) / sv ** 2
        Aw = A * w[:, None]
        new = np.linalg.solve(A.T @ Aw, Aw.T @ b)
        done = np.allclose(new, coef, rtol=0, atol=1e-10)
        coef = new
        if done:
            break
    e = b - A @ coef
    inl = w > 0
    # formal covariance of the weighted fit (pixels treated as independent)
    Aw = A * w[:, None]
    N = A.T @ Aw
    dof = max(int(inl.sum()) - A.shape[1], 1)
    s2 = float(np.sum(w * e ** 2) / dof)
    cov = np.linalg.inv(N) * s2
    if fit_scale:
        scale, offset = float(coef[0]), float(coef[1])
        scale_std, off_std = float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1]))
    else:
        scale, offset, scale_std, off_std = 1.0, float(coef[0]), np.nan, float(np.sqrt(cov[0, 0]))
    used = [p for p in per if "skipped" not in p]
    for k, p in enumerate(used):
        sel = view == k
        p["median_residual_mm"] = float(np.median(e[sel]) * 1e3)
        p["plane_z_median_m"] = float(np.median(z[sel]))
    resid = 1.4826 * float(np.median(np.abs(e[inl] - np.median(e[inl])))) * 1e3 if inl.any() else np.nan
    return DepthBias(camera, scale, offset * 1e3, scale_std, off_std * 1e3, resid, int(inl.sum()), nv,
                     (float(z.min()), float(z.max())), fit_scale, note, per)


def depth_bias_from_rig(result, camera: str, depth_by_frame: Mapping[Hashable, np.ndarray],
                        K_optimal: np.ndarray, board_points: np.ndarray, *, min_corners: int = 12,
                        **kw) -> DepthBias:
    """:func:`estimate_depth_bias` with the board poses of a :class:`calibrate.rig.RigCalibration`.

    ``depth_by_frame``: board instant → registered depth of ``camera``. Instants without a
    refined board pose are skipped, and so are those where ``camera`` itself saw fewer than
    ``min_corners`` corners: a far board seen by a few corners has a board pose whose depth is
    uncertain by millimetres, and far views are the ones that fix the scale (measured on the
    sim's rendered sessions: 6–7 corners at 4 m moved the scale by 0.2 %).
    """
    seen = {v.frame: v.n_corners for v in result.view_errors if v.camera == camera}
    views = {f: (result.board_to_camera(camera, f), d) for f, d in depth_by_frame.items()
             if f in result.board_to_world and seen.get(f, 0) >= min_corners}
    return estimate_depth_bias(views, K_optimal, board_points, camera=camera, **kw)


def session_depth_bias(session, result, board_points: np.ndarray, *, max_views: int = 60, **kw) -> dict[str, DepthBias]:
    """Depth bias of every camera of ``result`` from a session's registered depth.

    ``session`` is a :class:`capture.session.Session` whose frame numbers are the board
    instants of ``result`` (as ``station-calibrate rig SESSION`` makes them); the depth images
    are in the undistorted geometry the session was finalized with, so its ``optimal`` camera is
    the K used. Cameras with no depth at the board instants are left out. At most ``max_views``
    instants per camera are read, spread evenly.
    """
    from capture.session import depth_relpath
    out: dict[str, DepthBias] = {}
    for cam in result.names:
        if cam not in session.cameras:
            continue
        have = set(session.camera_frames(cam))
        frames = [f for f in result.board_to_world if f in have]
        if len(frames) > max_views:
            frames = [frames[i] for i in np.linspace(0, len(frames) - 1, max_views).round().astype(int)]
        depth = {}
        for f in frames:
            # A frame without a depth PNG is skipped; a broken one is an error, not "no depth".
            if (session.root / depth_relpath(cam, f)).is_file():
                depth[f] = session.read_depth(cam, f)
        if depth:
            out[cam] = depth_bias_from_rig(result, cam, depth, session.cameras[cam].optimal.K, board_points, **kw)
    return out


def format_depth_bias(biases: Mapping[str, DepthBias]) -> str:
    """One line per camera: scale, offset, their σ, residual spread, pixels and views."""
    lines = []
    for cam, b in biases.items():
        if not b:
            lines.append(f"{cam}: depth bias not estimated ({b.note})")
            continue
        scale = f"scale {b.scale:.5f} ± {b.scale_std:.5f}" if b.scale_fitted else "scale 1 (not fitted)"
        lines.append(f"{cam}: depth {scale}, offset {b.offset_mm:+.2f} ± {b.offset_std_mm:.2f} mm "
                     f"(residual {b.residual_std_mm:.2f} mm, {b.n_pixels} px in {b.n_views} views, "
                     f"z {b.z_range_m[0]:.2f}–{b.z_range_m[1]:.2f} m){'; ' + b.note if b.note else ''}")
    return "\n".join(lines)
