"""Today's registration, kept verbatim as the baseline the finalize benchmark runs against.

``capture/register.py`` as of commit caa7eec (2026-12-18; only the relative import made
absolute): ``bench/bench_finalize.py`` runs ``capture.finalize`` with this module's
``register_depth`` and ``undistort_color`` in place of the current ones, on the same frames in
the same run, and ``tests/capture/test_register.py`` checks the current registration equals it byte
for byte. Do not edit it: it is the reference the speed-up is measured and checked against.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from calibrate.camera import pixel_rays

from calibrate.camera import FactoryCalibration, Intrinsics

__all__ = ["undistort_color", "register_depth", "depth_rays"]


def _key(intr: Intrinsics) -> tuple:
    return (intr.width_px, intr.height_px, tuple(intr.K.ravel()), tuple(intr.dist.ravel()))


@lru_cache(maxsize=16)
def _undistort_maps(intr_key: tuple, K_new_key: tuple):
    w, h, K, dist = intr_key
    maps = cv2.initUndistortRectifyMap(np.array(K).reshape(3, 3), np.array(dist), None,
                                       np.array(K_new_key).reshape(3, 3), (w, h), cv2.CV_16SC2)
    return maps


def undistort_color(image: np.ndarray, intr: Intrinsics, K_new: np.ndarray) -> np.ndarray:
    """The colour image resampled (bilinear) to the distortion-free camera ``K_new``, same size."""
    if image.shape[1] != intr.width_px or image.shape[0] != intr.height_px:
        raise ValueError(f"image is {image.shape[1]}×{image.shape[0]}, calibration is for "
                         f"{intr.width_px}×{intr.height_px}")
    m1, m2 = _undistort_maps(_key(intr), tuple(np.asarray(K_new, np.float64).ravel()))
    return cv2.remap(image, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


@lru_cache(maxsize=16)
def _depth_rays_cached(intr_key: tuple) -> tuple[np.ndarray, np.ndarray]:
    w, h, K, dist = intr_key
    rays, valid = pixel_rays(np.array(K).reshape(3, 3), np.array(dist), w, h)
    return rays.astype(np.float32), valid


def depth_rays(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """z = 1 rays (H, W, 3) of the depth camera's pixels and where they are valid (H, W)."""
    return _depth_rays_cached(_key(intr))


def register_depth(depth_mm: np.ndarray, factory: FactoryCalibration, K_color_new: np.ndarray,
                   size_px: tuple[int, int], *, max_gap_mm: float = 50.0, max_gap_rel: float = 0.03) -> np.ndarray:
    """Depth from the depth camera re-expressed in the undistorted colour camera.

    Each 2×2 cell of valid depth pixels whose depths agree within ``max_gap_mm`` plus
    ``max_gap_rel`` of their depth (sensor noise grows with distance) is a small surface patch
    of two triangles: they are projected into the colour camera ``K_color_new`` (no
    distortion) and rasterised with interpolated depth, nearest surface winning (z-buffer).
    Cells across a depth edge are not filled, so occlusion shadows stay empty rather than
    smeared.

    Parameters
    ----------
    depth_mm : ndarray of shape (H_d, W_d), uint16
        Raw depth in millimetres, 0 = no measurement.
    factory : FactoryCalibration
        Depth intrinsics and the depth→colour transform (metres): the unit's factory values or
        a calibration's (only ``depth`` and ``depth_to_color`` are read).
    K_color_new : ndarray of shape (3, 3)
        Intrinsics of the undistorted colour image.
    size_px : (width, height)
        Size of the colour image.

    Returns
    -------
    ndarray of shape (height, width), uint16 millimetres (z in the colour camera), 0 = none.
    """
    if depth_mm.dtype != np.uint16 or depth_mm.shape != (factory.depth.height_px, factory.depth.width_px):
        raise ValueError(f"depth must be uint16 of shape {(factory.depth.height_px, factory.depth.width_px)}, "
                         f"got {depth_mm.dtype} {depth_mm.shape}")
    w, h = size_px
    rays, ray_ok = depth_rays(factory.depth)
    z = depth_mm.astype(np.float32) * 1e-3
    ok = (depth_mm > 0) & ray_ok
    pts = rays * z[..., None]
    T = factory.depth_to_color
    pc = pts @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
    zc = pc[..., 2]
    ok &= zc > 1e-3
    K = np.asarray(K_color_new, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[..., 0] / zc + K[0, 2]
        v = K[1, 1] * pc[..., 1] / zc + K[1, 2]
    # Each 2×2 cell of depth pixels is two triangles, (00, 01, 10) and (11, 10, 01); a colour
    # pixel whose centre falls inside one gets that triangle's depth interpolated
    # barycentrically, as the SDK's own transformation rasterises its depth mesh.
    c = [(slice(None, -1), slice(None, -1)), (slice(None, -1), slice(1, None)),
         (slice(1, None), slice(None, -1)), (slice(1, None), slice(1, None))]
    zs = np.stack([zc[a, b] for a, b in c])
    us = np.stack([u[a, b] for a, b in c])
    vs = np.stack([v[a, b] for a, b in c])
    cell_ok = ok[:-1, :-1] & ok[:-1, 1:] & ok[1:, :-1] & ok[1:, 1:]
    cell_ok &= (zs.max(0) - zs.min(0)) <= max_gap_mm * 1e-3 + max_gap_rel * zs.min(0)
    cell_ok &= np.isfinite(us).all(0) & np.isfinite(vs).all(0)
    zs, us, vs = zs[:, cell_ok], us[:, cell_ok], vs[:, cell_ok]
    zbuf = np.full(h * w, np.inf, np.float32)
    # A cell spans about two colour pixels; boxes are capped so a grazing cell cannot smear.
    span = 4
    for tri in ((0, 1, 2), (3, 2, 1)):
        tu, tv, tz = us[list(tri)], vs[list(tri)], zs[list(tri)]
        u0 = np.ceil(tu.min(0)).astype(np.int64)
        v0 = np.ceil(tv.min(0)).astype(np.int64)
        u1 = np.floor(tu.max(0)).astype(np.int64)
        v1 = np.floor(tv.max(0)).astype(np.int64)
        d = (tu[1] - tu[0]) * (tv[2] - tv[0]) - (tu[2] - tu[0]) * (tv[1] - tv[0])
        good = np.abs(d) > 1e-12
        for dv in range(span):
            for du in range(span):
                uu, vv = u0 + du, v0 + dv
                sel = good & (uu <= u1) & (vv <= v1) & (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
                if not sel.any():
                    continue
                pu, pv = uu[sel], vv[sel]
                a_u, a_v = tu[0][sel], tv[0][sel]
                l1 = ((pu - a_u) * (tv[2][sel] - a_v) - (tu[2][sel] - a_u) * (pv - a_v)) / d[sel]
                l2 = ((tu[1][sel] - a_u) * (pv - a_v) - (pu - a_u) * (tv[1][sel] - a_v)) / d[sel]
                l0 = 1 - l1 - l2
                inside = (l0 >= -1e-6) & (l1 >= -1e-6) & (l2 >= -1e-6)
                zval = l0 * tz[0][sel] + l1 * tz[1][sel] + l2 * tz[2][sel]
                np.minimum.at(zbuf, (pv * w + pu)[inside], zval[inside].astype(np.float32))
    out = np.where(np.isfinite(zbuf), np.round(zbuf * 1e3), 0)
    return np.clip(out, 0, 65535).astype(np.uint16).reshape(h, w)
