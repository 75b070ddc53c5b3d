"""From a Kinect's raw images to the dataset layout: undistort colour, register depth.

Pure functions on arrays, driven by a lens model and depth→colour transform alone (no SDK):
the unit's factory calibration, or a calibration's (a ``FactoryCalibration`` built from
calibration.json by :mod:`capture.finalize_calibration`), so a session can be finalized offline
and again after a recalibration. Maps and depth rays are cached per calibration because
computing them costs more than applying them.

Registration rasterises with a numba kernel where numba is installed and with NumPy otherwise
(8–9× and about 3× faster than the first version on the demo's 1080p capture,
docs/benchmarks.md "Finalize"); both give the same bytes as the first version, kept as
``bench/_baseline_register.py``, which ``tests/capture/test_register.py`` checks on every path.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from calibrate.camera import FactoryCalibration, Intrinsics, optimal_intrinsics, pixel_rays

__all__ = ["undistort_color", "register_depth", "register_frame", "depth_rays", "save_depth_rays",
           "load_depth_rays", "warm_up"]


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


def register_frame(color: np.ndarray, depth_mm: np.ndarray,
                   factory: FactoryCalibration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One raw frame as a finalize with the unit's factory calibration makes it: ``(colour,
    depth_mm, K)``, the colour undistorted to the distortion-free ``K`` of the full image
    (``optimal_intrinsics``, alpha 0) and the depth registered into that camera."""
    K = optimal_intrinsics(factory.color.K, factory.color.dist, *factory.color.size)
    return (undistort_color(color, factory.color, K), register_depth(depth_mm, factory, K, factory.color.size), K)


_RAYS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
_RAYS_MAX = 16


def depth_rays(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """z = 1 rays (H, W, 3) of the depth camera's pixels and where they are valid (H, W).

    Cached per lens: they cost about half a second (iterated undistortion of every pixel),
    registering a frame with them a tenth of that."""
    key = _key(intr)
    if key not in _RAYS:
        w, h, K, dist = key
        rays, valid = pixel_rays(np.array(K).reshape(3, 3), np.array(dist), w, h)
        _remember_rays(key, rays.astype(np.float32), valid)
    return _RAYS[key]


def _remember_rays(key: tuple, rays: np.ndarray, valid: np.ndarray) -> None:
    if len(_RAYS) >= _RAYS_MAX:
        _RAYS.pop(next(iter(_RAYS)))
    rays.setflags(write=False)
    valid.setflags(write=False)
    _RAYS[key] = (rays, valid)


def save_depth_rays(intr: Intrinsics, path) -> None:
    """Write the lens's rays (computing them if need be) to ``path`` (.npz) for
    :func:`load_depth_rays` in another process, so that workers share one computation."""
    rays, valid = depth_rays(intr)
    np.savez(path, rays=rays, valid=valid)


def load_depth_rays(intr: Intrinsics, path) -> None:
    """Take the lens's rays from a :func:`save_depth_rays` file instead of computing them."""
    key = _key(intr)
    if key in _RAYS:
        return
    with np.load(path, allow_pickle=False) as f:
        rays, valid = f["rays"], f["valid"]
    if rays.shape != (intr.height_px, intr.width_px, 3) or rays.dtype != np.float32:
        raise ValueError(f"{path}: rays of shape {rays.shape} {rays.dtype}, the lens is "
                         f"{intr.width_px}×{intr.height_px}")
    _remember_rays(key, rays, valid)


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

    The result is byte-identical to the first version's (kept as
    ``bench/_baseline_register.py``, checked by ``tests/capture/test_register.py``): every number is
    computed by the same float64/float32 operations in the same order. Only the order of work
    differs: a compiled loop over the cells (numba), or, without numba, the candidate pixels
    enumerated per triangle box shape instead of by masking every triangle sixteen times and
    the z-buffer's minimum taken without ``np.minimum.at`` over every candidate.
    """
    if depth_mm.dtype != np.uint16 or depth_mm.shape != (factory.depth.height_px, factory.depth.width_px):
        raise ValueError(f"depth must be uint16 of shape {(factory.depth.height_px, factory.depth.width_px)}, "
                         f"got {depth_mm.dtype} {depth_mm.shape}")
    w, h = size_px
    H, W = depth_mm.shape
    rays, ray_ok = depth_rays(factory.depth)
    z = depth_mm.astype(np.float32) * 1e-3
    ok = (depth_mm > 0) & ray_ok
    pts = rays * z[..., None]
    T = factory.depth_to_color
    # The same matmul on the same (H, W, 3) array as before: BLAS may round a row differently
    # depending on where it sits in a block, so a subset would not be byte-identical.
    pc = pts @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
    zc = np.ascontiguousarray(pc[..., 2])
    ok &= zc > 1e-3
    K = np.asarray(K_color_new, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[..., 0] / zc + K[0, 2]
        v = K[1, 1] * pc[..., 1] / zc + K[1, 2]
    ok &= np.isfinite(u) & np.isfinite(v)
    # Cohen–Sutherland codes: a cell whose four corners are all beyond one side of the colour
    # image has no box pixel inside it (its boxes would be cut to nothing below), so it is
    # dropped here, before any per-triangle work.
    side = ((u < 0).view(np.uint8) | ((u > w - 1).view(np.uint8) << 1)
            | ((v < 0).view(np.uint8) << 2) | ((v > h - 1).view(np.uint8) << 3))
    cell = ok[:-1, :-1] & ok[:-1, 1:] & ok[1:, :-1] & ok[1:, 1:]
    cell &= (side[:-1, :-1] & side[:-1, 1:] & side[1:, :-1] & side[1:, 1:]) == 0
    p00 = np.flatnonzero(cell)
    p00 += p00 // (W - 1)                   # cell (r, c) → its top-left depth pixel r·W + c
    zf, uf, vf = zc.ravel(), u.ravel(), v.ravel()
    z00, z01, z10, z11 = zf[p00], zf[p00 + 1], zf[p00 + W], zf[p00 + W + 1]
    z_lo = np.minimum(np.minimum(z00, z01), np.minimum(z10, z11))
    z_hi = np.maximum(np.maximum(z00, z01), np.maximum(z10, z11))
    p00 = p00[(z_hi - z_lo) <= max_gap_mm * 1e-3 + max_gap_rel * z_lo]
    # Each 2×2 cell of depth pixels is two triangles, (00, 01, 10) and (11, 10, 01); a colour
    # pixel whose centre falls inside one gets that triangle's depth interpolated
    # barycentrically, as the SDK's own transformation rasterises its depth mesh.
    kernels = _compiled_kernels()
    if kernels is not None:
        zbuf = np.full(h * w, np.inf, np.float32)
        out = np.empty(h * w, np.uint16)
        kernels[0](p00, W, uf, vf, zf, w, h, _SPAN_PX, zbuf)
        kernels[1](zbuf, out)
        return out.reshape(h, w)
    pix, zval = [], []
    for a, b, c in ((p00, p00 + 1, p00 + W), (p00 + W + 1, p00 + W, p00 + 1)):
        _raster_triangles(uf[a], vf[a], zf[a], uf[b], vf[b], zf[b], uf[c], vf[c], zf[c], w, h, pix, zval)
    pix = np.concatenate(pix) if pix else np.zeros(0, np.int64)
    zval = np.concatenate(zval) if zval else np.zeros(0, np.float32)
    # Nearly every colour pixel has one candidate: a plain store, then the few pixels where a
    # smaller candidate lost the store race go through minimum.at. Pixels no candidate reached
    # keep 0, which converts to 0 as the empty (infinite) z-buffer did.
    zbuf = np.zeros(h * w, np.float32)
    zbuf[pix] = zval
    lost = np.flatnonzero(zval < zbuf[pix])
    if lost.size:
        np.minimum.at(zbuf, pix[lost], zval[lost])
    out = np.clip(np.round(zbuf * 1e3), 0, 65535).astype(np.uint16)
    return out.reshape(h, w)


#: A cell spans about two colour pixels; boxes are capped so a grazing cell cannot smear.
_SPAN_PX = 4
#: Candidate pixels per chunk, so a chunk's temporaries stay in the CPU's cache.
_CHUNK = 1 << 15


def _raster_triangles(au, av, az, bu, bv, bz, cu, cv, cz, w: int, h: int, pix: list, zval: list) -> None:
    """Append the colour pixels (flat index) inside triangles (a, b, c) and their depth.

    Candidates are the integer pixels of each triangle's bounding box, the box cut to
    ``_SPAN_PX`` from its top-left and to the image; the triangles are grouped by box shape so
    that each group is one broadcast (rows × columns × triangles) with no per-candidate gather.
    """
    u0 = np.ceil(np.minimum(np.minimum(au, bu), cu)).astype(np.int64)
    v0 = np.ceil(np.minimum(np.minimum(av, bv), cv)).astype(np.int64)
    u1 = np.floor(np.maximum(np.maximum(au, bu), cu)).astype(np.int64)
    v1 = np.floor(np.maximum(np.maximum(av, bv), cv)).astype(np.int64)
    e_bu, e_bv, e_cu, e_cv = bu - au, bv - av, cu - au, cv - av
    d = e_bu * e_cv - e_cu * e_bv
    ua, va = np.maximum(u0, 0), np.maximum(v0, 0)
    nu = np.minimum(np.minimum(u1, u0 + _SPAN_PX - 1), w - 1) - ua + 1
    nv = np.minimum(np.minimum(v1, v0 + _SPAN_PX - 1), h - 1) - va + 1
    use = (np.abs(d) > 1e-12) & (nu > 0) & (nv > 0)
    shape = np.where(use, (nv - 1) * _SPAN_PX + (nu - 1), -1).astype(np.int8)
    counts = np.bincount(shape[use], minlength=_SPAN_PX * _SPAN_PX)
    order = np.argsort(shape, kind="stable")[np.count_nonzero(~use):]    # 8-bit keys: a radix sort
    # The edge differences the barycentric formula uses, per triangle: the same operands as
    # evaluating them per candidate, so the same doubles.
    cols = [x[order] for x in (ua, va, au, av, az, bz, cz, d, e_cv, e_cu, e_bu, e_bv)]
    start = 0
    for s, n in enumerate(counts):
        if n == 0:
            continue
        rows, ncol = s // _SPAN_PX + 1, s % _SPAN_PX + 1
        step = max(1, _CHUNK // (rows * ncol))
        for lo in range(start, start + n, step):
            t_ua, t_va, t_au, t_av, t_az, t_bz, t_cz, t_d, e_cv, e_cu, e_bu, e_bv = (
                x[lo:min(lo + step, start + n)] for x in cols)
            pu = t_ua + np.arange(ncol)[:, None]                 # (ncol, m)
            pv = t_va + np.arange(rows)[:, None]                 # (rows, m)
            du = pu - t_au
            dv = pv - t_av
            l1 = (du * e_cv - (e_cu * dv)[:, None]) / t_d         # (rows, ncol, m)
            l2 = ((e_bu * dv)[:, None] - du * e_bv) / t_d
            l0 = 1 - l1 - l2
            # flatnonzero + take: boolean indexing with a mask this irregular costs 4× more
            k = np.flatnonzero(np.minimum(np.minimum(l0, l1), l2) >= -1e-6)
            zv = l0 * t_az + l1 * t_bz + l2 * t_cz
            zval.append(zv.ravel().take(k).astype(np.float32))
            pix.append((pv[:, None] * w + pu).ravel().take(k))
        start += n


# --------------------------------------------------------------------------------------------
# the same rasterisation compiled (numba), when numba is installed
# --------------------------------------------------------------------------------------------

#: False: always the NumPy path (tests compare both with the baseline).
USE_NUMBA = True
_KERNELS: list = []


def _compiled_kernels():
    """(rasterise, to millimetres) compiled by numba (or loaded from its cache) on first use;
    None without numba or with :data:`USE_NUMBA` off."""
    if not USE_NUMBA:
        return None
    if not _KERNELS:
        try:
            import numba
        except ImportError:
            _KERNELS.append(None)
        else:
            def jit(f):
                try:
                    return numba.njit(cache=True, nogil=True)(f)
                except RuntimeError:          # nowhere to write numba's cache: compile per process
                    return numba.njit(nogil=True)(f)
            _KERNELS.append((jit(_raster_cells), jit(_to_mm)))
    return _KERNELS[0]


def warm_up() -> None:
    """Compile the kernels now (or load them from numba's cache: about a second either way),
    so that a worker's first frame is not its slow one."""
    kernels = _compiled_kernels()
    if kernels is not None:
        zbuf = np.full(1, np.inf, np.float32)
        kernels[0](np.zeros(0, np.int64), 2, np.zeros(4), np.zeros(4), np.zeros(4, np.float32), 1, 1,
                   _SPAN_PX, zbuf)
        kernels[1](zbuf, np.empty(1, np.uint16))


def _to_mm(zbuf, out):  # pragma: no cover - runs compiled
    """float32 metres → uint16 mm as ``np.clip(np.round(z * 1e3), 0, 65535)``; +inf → 0."""
    for i in range(zbuf.size):
        z = zbuf[i]
        if z == np.inf:
            out[i] = 0
        else:
            m = np.rint(z * np.float32(1000.0))
            out[i] = 0 if m < 0 else (65535 if m > 65535 else np.uint16(m))


def _raster_cells(p00, W, uf, vf, zf, w, h, span, zbuf):  # pragma: no cover - runs compiled
    """Both triangles of every cell ``p00`` into ``zbuf`` (float32, +inf = empty), one loop.

    Every number is the NumPy path's (and the first version's): float64 operations on the same
    operands in the same order, no fused multiply-add (numba does not contract without
    fastmath), the depth rounded to float32 before the z-buffer comparison."""
    for i in range(p00.size):
        p = p00[i]
        for t in range(2):
            if t == 0:
                a, b, c = p, p + 1, p + W
            else:
                a, b, c = p + W + 1, p + W, p + 1
            au, av, bu, bv, cu, cv = uf[a], vf[a], uf[b], vf[b], uf[c], vf[c]
            e_bu, e_bv, e_cu, e_cv = bu - au, bv - av, cu - au, cv - av
            d = e_bu * e_cv - e_cu * e_bv
            if not abs(d) > 1e-12:
                continue
            u0 = int(np.ceil(min(min(au, bu), cu)))
            v0 = int(np.ceil(min(min(av, bv), cv)))
            u1 = int(np.floor(max(max(au, bu), cu)))
            v1 = int(np.floor(max(max(av, bv), cv)))
            az, bz, cz = np.float64(zf[a]), np.float64(zf[b]), np.float64(zf[c])
            for dv in range(span):
                pv = v0 + dv
                if pv > v1 or pv < 0 or pv >= h:
                    continue
                dvf = np.float64(pv) - av
                for du in range(span):
                    pu = u0 + du
                    if pu > u1 or pu < 0 or pu >= w:
                        continue
                    duf = np.float64(pu) - au
                    l1 = (duf * e_cv - e_cu * dvf) / d
                    l2 = (e_bu * dvf - duf * e_bv) / d
                    l0 = 1 - l1 - l2
                    if l0 >= -1e-6 and l1 >= -1e-6 and l2 >= -1e-6:
                        z = np.float32(l0 * az + l1 * bz + l2 * cz)
                        k = pv * w + pu
                        if z < zbuf[k]:
                            zbuf[k] = z
