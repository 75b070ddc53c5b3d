"""Measurements of a synthetic session against its own ground truth.

The tests assert bounds on these numbers and ``bench/accuracy_foundation.py`` reports them in
``docs/accuracy.md``; both call the same functions, so what is documented is what is tested.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from scipy.ndimage import map_coordinates

from calibrate.camera import project, transform_points, undistort_pixels
from calibrate.camera import FactoryCalibration, Intrinsics
from capture.register import register_depth
from capture.session import open_session

from .kinect import camera_rays
from .make import GT_DEPTH_UNIT_M

__all__ = ["gt_cameras", "gt_depth", "smooth_mask", "depth_to_color_consistency_px",
           "registration_error_mm", "depth_noise_ratio", "tag_corner_errors_px", "APRILTAG_PIXEL_OFFSET_PX"]

#: pupil-apriltags reports corners with pixel centres at +0.5 (its origin is the image's
#: corner); subtract this to get the station's OpenCV convention.
APRILTAG_PIXEL_OFFSET_PX = 0.5


def gt_cameras(root: Path) -> list[dict]:
    return json.loads((Path(root) / "ground_truth" / "cameras.json").read_text())["cameras"]


def gt_depth(root: Path, cam: str, n: int, which: str) -> np.ndarray:
    """True z-depth in metres, NaN where no surface; ``which`` is "color" or "depth"."""
    q = cv2.imread(str(Path(root) / "ground_truth" / "depth" / cam / f"{n}_{which}.png"), cv2.IMREAD_UNCHANGED)
    if q is None:
        raise ValueError(f"{root}: no ground-truth depth for {cam} frame {n} ({which})")
    z = q.astype(np.float64) * GT_DEPTH_UNIT_M
    z[q == 0] = np.nan
    return z


def smooth_mask(z: np.ndarray, tol_m: float) -> np.ndarray:
    """Pixels whose 3×3 neighbourhood is valid and within ``tol_m`` of each other (no edge)."""
    zf = np.nan_to_num(z, nan=-100.0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    return (cv2.dilate(zf, k) - cv2.erode(zf, k) < tol_m) & np.isfinite(z)


def depth_to_color_consistency_px(root: Path, cam: dict, n: int = 1, *, step: int = 3) -> np.ndarray:
    """For depth-camera pixels off edges: the true point, moved by depth→colour and projected
    through the colour lens, against the point the colour camera's true depth puts there.
    Returns the distances in colour pixels."""
    color, depth = Intrinsics.from_dict(cam["color"]), Intrinsics.from_dict(cam["depth"])
    zd, zc = gt_depth(root, cam["name"], n, "depth"), gt_depth(root, cam["name"], n, "color")
    rays, ok = camera_rays(depth)
    sel = np.flatnonzero(ok & smooth_mask(zd, 0.03).ravel())[::step]
    P = transform_points(np.array(cam["depth_to_color"]), rays[sel] * zd.ravel()[sel, None])
    uv = project(P, color.K, color.dist)
    inside = ((uv[:, 0] > 1) & (uv[:, 0] < color.width_px - 2) & (uv[:, 1] > 1) & (uv[:, 1] < color.height_px - 2))
    P, uv = P[inside], uv[inside]
    ui, vi = np.round(uv).astype(int).T
    keep = smooth_mask(zc, 0.03)[vi, ui]
    P, uv = P[keep], uv[keep]
    z_at = map_coordinates(np.nan_to_num(zc), [uv[:, 1], uv[:, 0]], order=1)
    norm, converged = undistort_pixels(uv, color.K, color.dist)
    if not converged.all():
        raise ValueError(f"{cam['name']}: colour lens does not invert at some projected points")
    Q = np.c_[norm, np.ones(len(norm))] * z_at[:, None]
    return np.linalg.norm(Q - P, axis=1) * color.K[0, 0] / P[:, 2]


def registration_error_mm(root: Path, cam: dict, n: int = 1) -> tuple[np.ndarray, float]:
    """True depth-camera depth registered to the undistorted colour camera against a ray-cast
    of the true mesh from that camera. Returns |error| in mm over pixels both cover, off
    edges, and the share of the image those pixels are."""
    factory = FactoryCalibration(Intrinsics.from_dict(cam["color"]), Intrinsics.from_dict(cam["depth"]),
                                 np.array(cam["depth_to_color"]))
    K = np.array(cam["K_optimal"])
    zd = gt_depth(root, cam["name"], n, "depth")
    reg = register_depth(np.round(np.nan_to_num(zd) * 1e3).astype(np.uint16), factory, K,
                         factory.color.size).astype(float) * 1e-3
    mesh = o3d.io.read_triangle_mesh(str(Path(root) / "ground_truth" / "mesh" / f"{n}.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    w, h = factory.color.size
    T = np.array(cam["world_to_color"])
    Ko = K.copy()
    Ko[:2, 2] += 0.5     # Open3D casts pixel (u, v) through (u + 0.5, v + 0.5)
    rays = scene.create_rays_pinhole(o3d.core.Tensor(Ko), o3d.core.Tensor(T), w, h)
    t = scene.cast_rays(rays)["t_hit"].numpy()
    z_true = t * (rays.numpy()[..., 3:] @ T[2, :3])
    both = (reg > 0) & np.isfinite(z_true) & smooth_mask(np.where(reg > 0, reg, np.nan), 0.03)
    return np.abs(reg[both] - z_true[both]) * 1e3, float(both.mean())


def depth_noise_ratio(root: Path, cam: dict, n: int = 1, bins_m=(0.5, 1.5, 2.5, 3.5, 4.5)) -> dict:
    """Measured depth minus (scale·z + offset), over the model's σ(z), per depth bin.

    Returns {bin start: (std of the normalised residual, mean residual mm, count)}: a std of
    1 means the noise is what the model says."""
    model = cam["depth_model"]
    _, meas = open_session(root).read_spool(cam["name"], n)
    z = gt_depth(root, cam["name"], n, "depth")
    valid = smooth_mask(z, 0.01) & (meas > 0)
    resid = meas[valid] * 1e-3 - (model["scale"] * z[valid] + model["offset_mm"] * 1e-3)
    zv = z[valid]
    out = {}
    for lo, hi in zip(bins_m[:-1], bins_m[1:]):
        b = (zv >= lo) & (zv < hi)
        if b.sum():
            sigma_m = (model["noise_base_mm"] + model["noise_per_m2_mm"] * zv[b] ** 2) * 1e-3
            out[lo] = (float(np.std(resid[b] / sigma_m)), float(np.mean(resid[b]) * 1e3), int(b.sum()))
    return out


def tag_corner_errors_px(root: Path, n: int = 1) -> list[float]:
    """Worst-corner error (px, OpenCV convention) of every tag pupil-apriltags finds in the
    session's undistorted colour images, against the true corners."""
    from align.detector import Detector
    tags = json.loads((Path(root) / "ground_truth" / "tags.json").read_text())["tags"]
    det = Detector(families="tag36h11", quad_decimate=1.0, refine_edges=True)
    s = open_session(root)
    errors = []
    for cam in gt_cameras(root):
        grey = cv2.cvtColor(s.read_rgb(cam["name"], n), cv2.COLOR_BGR2GRAY)
        K, T = np.array(cam["K_optimal"]), np.array(cam["world_to_color"])
        for d in det.detect(grey):
            truth = project(transform_points(T, np.array(tags[d.tag_id]["corners_world"])), K)
            errors.append(float(np.linalg.norm(d.corners - APRILTAG_PIXEL_OFFSET_PX - truth, axis=1).max()))
    return errors
