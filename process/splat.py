"""3D Gaussian Splatting initialisation of a frameset, and the same frame as a COLMAP text
model and a nerfstudio ``transforms.json``, so standard splat trainers train it as is.

Layout written by :func:`make_splat` under a scene's geometry folder::

    3dgs/point_cloud/iteration_0/point_cloud_<f>.ply   the initial splats (reference PLY layout)
    3dgs/colmap_<f>/images/<camera>.png                the frame's colour images
    3dgs/colmap_<f>/images_centred/<camera>.png       the same, shifted so the principal point is the
                                                      image centre (for trainers that ignore it)
    3dgs/colmap_<f>/sparse/0/cameras.txt, images.txt, points3D.txt   COLMAP text model
    3dgs/colmap_<f>/sparse/0/points3D.ply              the same points as 3DGS's loader reads them
    3dgs/transforms_<f>.json                           nerfstudio (paths relative to 3dgs/)

``colmap_<f>`` is the ``-s`` folder of the reference 3DGS ``train.py`` (it looks for ``images/``
and ``sparse/0/`` and reads ``points3D.ply`` there before the text model);
``ns-train splatfacto --data 3dgs/transforms_<f>.json`` reads the json, the images and, through
``ply_file_path``, that same ``points3D.ply`` as its initial points. "Iteration 0" is the
initialisation: a trainer writes its later iterations beside it.

Pixel conventions: our intrinsics put pixel centres at integer coordinates (OpenCV); COLMAP puts
the centre of the top-left pixel at (0.5, 0.5) and nerfstudio casts pixel (i, j) through
(i + 0.5, j + 0.5) with the intrinsics it is given, so both files carry cx + 0.5, cy + 0.5.
The reference 3DGS rasteriser uses only the fields of view and assumes the principal point at
the image centre: ``train.py -s colmap_<f> -i images_centred`` gives it the images shifted by
(w/2 − cx', h/2 − cy') (bilinear, black where the shift uncovers the border), which its model
then registers exactly. ``transforms.json`` lists its split explicitly (``train_filenames``:
every camera but the last; ``val_filenames`` = ``test_filenames``: the last), since
nerfstudio's default fraction leaves a 4-camera frame no evaluation image.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture._io import _atomic_write_bytes
from geometry.ply import point_fields, write_ply
from .ptcl import PointCloud, voxel_downsample
from .scene import ProcessError, View

__all__ = ["SplatConfig", "SH_C0", "view_dependence", "pixel_depth", "sh_rest_count", "splat_fields",
           "write_splat_ply", "write_colmap", "write_transforms_json", "make_splat"]

SH_C0 = 0.28209479177387814
"""The degree-0 real spherical harmonic, 1 / (2·sqrt(π)): DC = (rgb − 0.5) / C0."""

_INITIAL_OPACITY = 0.1          # the reference initialisation, stored as its logit
_MIN_SQUARED_DISTANCE_M2 = 1e-7  # the reference clamps coincident points' scale there too


@dataclass(frozen=True)
class SplatConfig:
    """How the splat initialisation is made and how its SH degree is chosen."""
    voxel_m: float | None = 0.02
    """Voxel of the initial cloud: one splat per occupied voxel (None: every point of the fused
    cloud). 2 cm gives 0.43 M splats for the synthetic 6.6 × 8.5 × 3 m lab."""
    sh_degree: int | None = None
    """Spherical-harmonic degree 0–3 (None: chosen by :func:`view_dependence`)."""
    sh_thresholds_dn: tuple[float, float, float] = (2.0, 6.0, 12.0)
    """Measured view-dependence (8-bit levels, :func:`view_dependence`) at which degrees 1, 2 and
    3 begin. 2 levels is about the smallest colour difference visible in 8-bit images, so below
    it a DC-only splat loses nothing one can see; 6 and 12 are a judgement separating a smooth
    sheen from sharp highlights, not yet tuned on real captures."""
    sh_cap_by_cameras: bool = True
    """Never more coefficients per channel, (d + 1)², than cameras: coefficients beyond the number
    of viewing directions add nothing to the fit of the captured views and only extrapolate into
    novel ones (4 cameras: degree ≤ 1)."""
    measure_voxel_m: float = 0.05
    """Surface points measured: one per voxel of this size."""
    measure_window_px: int = 5
    """A camera's colour of a point is the mean over this square window around its pixel."""
    flat_dn_per_px: float = 0.5
    """A camera's sample counts only where the window-mean colour's slope (over a window either
    side) is at most this, in 8-bit levels per pixel: there a pose or depth error of 2 px changes
    the colour by a level at most, so what differs between cameras is the surface, not the
    registration (at 1.0 the synthetic lab, view-independent, reads 1.7 levels of misregistration)."""
    visibility_rel: float = 0.02
    """A camera sees a point when its depth at the point's pixel agrees with the point's depth
    within this fraction of it (2 cm at 1 m)."""
    percentile: float = 90.0
    """The scene's view-dependence is this percentile over its points: highlights cover part of a
    scene, and a median would ignore them."""
    min_points: int = 100
    """Fewer measurable points than this (seen by two cameras in flat texture): degree 0."""

    def __post_init__(self):
        if self.sh_degree is not None and self.sh_degree not in (0, 1, 2, 3):
            raise ProcessError(f"--sh-degree {self.sh_degree}: choose 0, 1, 2 or 3")
        if self.voxel_m is not None and not self.voxel_m > 0:
            raise ProcessError(f"splat voxel {self.voxel_m}: must be > 0 (or None for every point)")
        t = tuple(self.sh_thresholds_dn)
        if len(t) != 3 or list(t) != sorted(t):
            raise ProcessError(f"sh_thresholds_dn {t}: three increasing values expected")


# --------------------------------------------------------------------------------------------
# how view-dependent is the scene
# --------------------------------------------------------------------------------------------

def _window_colour(color_bgr: np.ndarray, window_px: int, flat_dn_per_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Window-mean colour (H, W, 3) float32 and where it is flat (H, W) bool."""
    import cv2
    k = window_px
    mean = cv2.blur(color_bgr.astype(np.float32), (k, k), borderType=cv2.BORDER_REFLECT)
    h, w = mean.shape[:2]
    grad = np.full((h, w), np.inf, np.float32)
    if h > 2 * k and w > 2 * k:
        # Over a window either side: the scale of the registration errors that matter, and the
        # two windows do not overlap, so noise barely reads as texture.
        gx = (mean[k:-k, 2 * k:] - mean[k:-k, :-2 * k]) / (2 * k)
        gy = (mean[2 * k:, k:-k] - mean[:-2 * k, k:-k]) / (2 * k)
        grad[k:-k, k:-k] = np.sqrt(gx * gx + gy * gy).max(axis=2)
    return mean, grad <= flat_dn_per_px


def pixel_depth(view: View, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where world points (M, 3) fall in a view: their camera z (M,) m, the nearest pixel's
    column and row (M,) (0 outside), whether they are in front and inside the image (M,), and
    the view's depth there (M,) m (0: none)."""
    T = view.world_to_camera
    cam = points_m @ T[:3, :3].T + T[:3, 3]
    z = cam[:, 2]
    h, w = view.depth_mm.shape
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = np.round(view.K[0, 0] * cam[:, 0] / zs + view.K[0, 2])
    v = np.round(view.K[1, 1] * cam[:, 1] / zs + view.K[1, 2])
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ui = np.where(inside, u, 0).astype(np.intp)
    vi = np.where(inside, v, 0).astype(np.intp)
    return z, ui, vi, inside, view.depth_mm[vi, ui].astype(np.float64) * 1e-3


def _samples(view: View, points_m: np.ndarray, cfg: SplatConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """This camera's window-mean colour of each point (M, 3), whether it sees the point in flat
    texture (M,), and the noise variance of its window means there (NaN: nothing to measure)."""
    k = cfg.measure_window_px
    mean, flat = _window_colour(view.color, k, cfg.flat_dn_per_px)
    z, ui, vi, inside, depth_m = pixel_depth(view, points_m)
    w = view.depth_mm.shape[1]
    used = inside & (depth_m > 0) & (np.abs(depth_m - z) <= cfg.visibility_rel * z) & flat[vi, ui]
    # The noise a window mean keeps, measured on the surfaces sampled: three windows a window
    # apart do not overlap, so their second difference is noise alone (variance 6σ²) where the
    # colour is flat or a linear ramp; the median ignores what texture gets through.
    row = used & (ui >= k) & (ui < w - k)
    row[row] = flat[vi[row], ui[row] - k] & flat[vi[row], ui[row] + k]
    if not row.any():
        return mean[vi, ui], used, float("nan")
    a, b = vi[row], ui[row]
    d2 = mean[a, b - k] - 2 * mean[a, b] + mean[a, b + k]
    sigma = 1.4826 * float(np.median(np.abs(d2))) / math.sqrt(6)
    return mean[vi, ui], used, sigma * sigma


def view_dependence(views: Sequence[View], cloud: PointCloud, config: SplatConfig | None = None) -> dict:
    """How much a surface point's colour changes with the direction it is seen from, and the SH
    degree that follows.

    Per surface point (one per ``measure_voxel_m`` voxel of ``cloud``) and per camera that sees
    it (its depth agrees) in flat texture (``flat_dn_per_px``): the window-mean colour. Its spread
    s over those cameras (two at least; RMS over B, G, R of the per-channel sample standard
    deviation) less what the cameras' noise explains is the point's view-dependence in 8-bit
    levels: sqrt(max(0, s² − q·σ²)), σ² the mean noise variance of its cameras' window means
    (each measured in its own image, at the points sampled) and q the ``percentile`` quantile
    of χ²(n−1)/(n−1) for its n cameras, the most noise alone makes of s²/σ² at that
    percentile. The scene's view-dependence is the ``percentile`` over its points, so noise
    alone reads 0.

    Returns ``sh_degree``, ``why`` (one line), ``view_dependence_dn`` (the percentile; None when
    unmeasurable), ``median_dn``, ``spread_dn`` (the percentile of s, noise not taken off),
    ``noise_dn`` (RMS over cameras of σ), ``points`` sampled, ``measured_points``, ``cameras``,
    ``cap`` and the ``thresholds_dn`` and ``percentile`` used.

    Degree rule: the number of ``sh_thresholds_dn`` it reaches (0–3), then, with
    ``sh_cap_by_cameras``, at most the largest d with (d + 1)² ≤ the number of cameras; 0 when
    fewer than ``min_points`` points are measurable (no evidence of view-dependence).
    """
    from scipy.stats import chi2
    cfg = config or SplatConfig()
    n_cam = len(views)
    cap = max(0, math.isqrt(n_cam) - 1) if cfg.sh_cap_by_cameras else 3
    points = (voxel_downsample(cloud, cfg.measure_voxel_m).points.astype(np.float64) if len(cloud)
              else np.zeros((0, 3)))
    m = len(points)
    colours = np.zeros((n_cam, m, 3), np.float32)
    used = np.zeros((n_cam, m), bool)
    noise_var = np.full(n_cam, np.nan)
    for i, view in enumerate(views):
        colours[i], used[i], noise_var[i] = _samples(view, points, cfg)
    count = used.sum(0)
    sel = count >= 2
    c, u, n = colours[:, sel], used[:, sel], count[sel].astype(np.float64)
    mean = (c * u[..., None]).sum(0) / n[:, None]
    var = (((c - mean) ** 2) * u[..., None]).sum(0) / (n - 1)[:, None]    # per channel, ddof 1
    spread2 = var.mean(1)
    # A camera with too few flat pixel rows to measure its noise is taken to have the others'.
    finite = np.isfinite(noise_var)
    per_cam = np.where(finite, noise_var, noise_var[finite].mean() if finite.any() else 0.0)
    noise2 = (per_cam[:, None] * u).sum(0) / n
    # Noise alone makes s²/σ² a χ²(n−1)/(n−1) variable: taking its percentile-quantile off
    # leaves noise alone at most (100 − percentile) % of points with any excess, so the scene's
    # percentile reads 0 on a view-independent scene whatever the noise.
    q = chi2.ppf(cfg.percentile / 100, n - 1) / (n - 1)
    excess = np.sqrt(np.maximum(spread2 - q * noise2, 0.0))
    measured = int(sel.sum())
    if measured >= cfg.min_points:
        value = float(np.percentile(excess, cfg.percentile))
        by_spread = int(np.searchsorted(np.asarray(cfg.sh_thresholds_dn), value, side="right"))
        why = (f"p{cfg.percentile:g} view-dependence {value:.2f} levels → degree {by_spread}"
               + (f", capped at {cap} for {n_cam} cameras" if by_spread > cap else ""))
        degree = min(by_spread, cap)
    else:
        value, degree = None, 0
        why = f"only {measured} points seen by two cameras in flat texture (< {cfg.min_points}): degree 0"
    return {"sh_degree": degree, "why": why, "view_dependence_dn": value, "percentile": cfg.percentile,
            "median_dn": float(np.median(excess)) if measured else None,
            "spread_dn": float(np.percentile(np.sqrt(spread2), cfg.percentile)) if measured else None,
            "noise_dn": float(np.sqrt(noise_var[finite].mean())) if finite.any() else None,
            "points": m, "measured_points": measured, "cameras": n_cam, "cap": cap,
            "thresholds_dn": list(cfg.sh_thresholds_dn)}


# --------------------------------------------------------------------------------------------
# the splat PLY
# --------------------------------------------------------------------------------------------

def sh_rest_count(sh_degree: int) -> int:
    """Number of ``f_rest_*`` properties: 3 channels × the (d + 1)² − 1 coefficients above DC."""
    return 3 * ((sh_degree + 1) ** 2 - 1)


def splat_fields(cloud: PointCloud, sh_degree: int) -> dict[str, np.ndarray]:
    """The reference 3DGS vertex properties, in order, of an initialisation from ``cloud``:
    float32 x y z, nx ny nz (0, as the reference writes them), f_dc_0..2 (RGB), f_rest_* (0;
    channel-major: all R coefficients, then G, then B), opacity = logit(0.1), scale_0..2 =
    log(sqrt(mean squared distance to the 3 nearest neighbours)), rot_0..3 = identity (w first)."""
    from scipy.spatial import cKDTree
    if sh_degree not in (0, 1, 2, 3):
        raise ProcessError(f"SH degree {sh_degree}: choose 0, 1, 2 or 3")
    n = len(cloud)
    pts = cloud.points.astype(np.float32)
    if n > 1:
        p64 = pts.astype(np.float64)
        dist, _ = cKDTree(p64).query(p64, k=min(4, n))   # the point itself first, then 3 neighbours
        d2 = np.mean(dist[:, 1:] ** 2, axis=1)
    else:
        d2 = np.full(n, _MIN_SQUARED_DISTANCE_M2)
    log_scale = np.log(np.sqrt(np.maximum(d2, _MIN_SQUARED_DISTANCE_M2))).astype(np.float32)
    rgb = cloud.colors[:, ::-1] / 255.0                   # float64, then one rounding to float32
    dc = ((rgb - 0.5) / SH_C0).astype(np.float32)
    zero = np.zeros(n, np.float32)
    f = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "nx": zero, "ny": zero, "nz": zero}
    f |= {f"f_dc_{i}": dc[:, i] for i in range(3)}
    f |= {f"f_rest_{i}": zero for i in range(sh_rest_count(sh_degree))}
    f["opacity"] = np.full(n, math.log(_INITIAL_OPACITY / (1 - _INITIAL_OPACITY)), np.float32)
    f |= {f"scale_{i}": log_scale for i in range(3)}
    f |= {"rot_0": np.ones(n, np.float32), "rot_1": zero, "rot_2": zero, "rot_3": zero}
    return f


def write_splat_ply(path: str | os.PathLike, cloud: PointCloud, sh_degree: int) -> Path:
    """The initial splats of ``cloud`` (:func:`splat_fields`), written atomically."""
    return write_ply(path, splat_fields(cloud, sh_degree))


# --------------------------------------------------------------------------------------------
# COLMAP and nerfstudio
# --------------------------------------------------------------------------------------------

def _quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q          # q and −q are the same rotation: print the one with w ≥ 0


def _replace_dir(tmp: Path, final: Path) -> None:
    """Put the finished folder ``tmp`` at ``final``; an existing one is moved aside first and
    removed after, so ``final`` is always either the old or the new folder, complete."""
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def _place_image(src: Path | None, view: View, dst: Path) -> None:
    if src is None:
        import cv2
        if not cv2.imwrite(str(dst), view.color, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise ProcessError(f"{dst}: cannot write the image")
        return
    try:
        os.link(src, dst)               # the frame's own bytes, without a second copy on disk
    except OSError:
        shutil.copyfile(src, dst)


def _write_centred(view: View, dst: Path) -> None:
    """The view's image translated so that its principal point lands on the image centre."""
    import cv2
    w, h = view.size
    shift = np.array([[1.0, 0.0, (w - 1) / 2 - view.K[0, 2]], [0.0, 1.0, (h - 1) / 2 - view.K[1, 2]]])
    img = cv2.warpAffine(view.color, shift, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(dst), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise ProcessError(f"{dst}: cannot write the image")


def write_colmap(dir: str | os.PathLike, views: Sequence[View], cloud: PointCloud, *,
                 image_paths: Mapping[str, str | os.PathLike] | None = None) -> dict:
    """A COLMAP text model of the frame in ``dir`` (replaced atomically): ``images/<camera>.png``
    (hard links to ``image_paths[camera]`` where given, else a copy, else the view's colour
    written as PNG), ``sparse/0/cameras.txt`` (one PINHOLE camera per view: fx fy cx+0.5 cy+0.5),
    ``images.txt`` (world→camera qw qx qy qz tx ty tz, no 2D points), ``points3D.txt`` (the
    cloud, RGB, error 0, empty tracks) and ``points3D.ply`` (x y z nx ny nz red green blue, as
    3DGS reads it). Returns the image names and the points PLY path."""
    final = Path(dir)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    sparse = tmp / "sparse" / "0"
    sparse.mkdir(parents=True)
    (tmp / "images").mkdir()
    names = []
    cam_lines = ["# Camera list with one line of data per camera:",
                 "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {len(views)}"]
    img_lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                 "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                 f"# Number of images: {len(views)}, mean observations per image: 0"]
    for i, view in enumerate(views, start=1):
        src = None if image_paths is None or view.camera not in image_paths else Path(image_paths[view.camera])
        name = f"{view.camera}{src.suffix if src is not None else '.png'}"
        _place_image(src, view, tmp / "images" / name)
        _write_centred(view, tmp / "images_centred" / f"{view.camera}.png")
        names.append(name)
        w, h = view.size
        K = view.K
        params = (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)
        cam_lines.append(f"{i} PINHOLE {w} {h} " + " ".join(repr(float(x)) for x in params))
        q = _quaternion_wxyz(view.world_to_camera[:3, :3])
        t = view.world_to_camera[:3, 3]
        img_lines += [f"{i} " + " ".join(repr(float(x)) for x in (*q, *t)) + f" {i} {name}", ""]
    (sparse / "cameras.txt").write_text("\n".join(cam_lines) + "\n", encoding="utf-8")
    (sparse / "images.txt").write_text("\n".join(img_lines) + "\n", encoding="utf-8")
    _write_points3d_text(sparse / "points3D.txt", cloud)
    write_ply(sparse / "points3D.ply", point_fields(cloud.points, cloud.colors, np.zeros_like(cloud.points)))
    _replace_dir(tmp, final)
    return {"dir": final, "images": names, "points_ply": final / "sparse" / "0" / "points3D.ply"}


def _write_points3d_text(path: Path, cloud: PointCloud) -> None:
    n = len(cloud)
    rgb = cloud.colors[:, ::-1].astype(np.float64)
    header = ("# 3D point list with one line of data per point:\n"
              "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
              f"# Number of points: {n}, mean track length: 0\n")
    # float64 holds the ids and colours exactly; micrometres are far below any depth camera's
    # precision.
    table = np.column_stack([np.arange(1, n + 1), cloud.points.astype(np.float64), rgb])
    with open(path, "w", encoding="utf-8") as f:
        f.write(header)
        np.savetxt(f, table, fmt="%d %.6f %.6f %.6f %d %d %d 0")


def write_transforms_json(path: str | os.PathLike, views: Sequence[View], file_paths: Sequence[str],
                          ply_file_path: str | None = None) -> Path:
    """nerfstudio's ``transforms.json`` (atomically): per frame ``file_path`` (relative to the
    json's folder), camera-to-world ``transform_matrix`` in OpenGL/Blender axes (x right, y up,
    z backwards: OpenCV's y and z flipped), fl_x, fl_y, cx + 0.5, cy + 0.5, w, h;
    ``camera_model`` PINHOLE (the images are undistorted) and ``ply_file_path``, the initial
    points splatfacto starts from."""
    if len(file_paths) != len(views):
        raise ValueError(f"{len(views)} views but {len(file_paths)} file paths")
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    frames = []
    for view, rel in zip(views, file_paths):
        c2w = np.linalg.inv(view.world_to_camera) @ flip
        w, h = view.size
        frames.append({"file_path": str(rel), "camera": view.camera, "transform_matrix": c2w.tolist(),
                       "fl_x": float(view.K[0, 0]), "fl_y": float(view.K[1, 1]),
                       "cx": float(view.K[0, 2]) + 0.5, "cy": float(view.K[1, 2]) + 0.5, "w": int(w), "h": int(h)})
    doc: dict = {"camera_model": "PINHOLE", "frames": frames,
                 "train_filenames": [str(r) for r in file_paths[:-1]] if len(file_paths) > 1 else [str(file_paths[0])],
                 "val_filenames": [str(file_paths[-1])], "test_filenames": [str(file_paths[-1])]}
    if ply_file_path is not None:
        doc["ply_file_path"] = str(ply_file_path)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode("utf-8"), fsync=False)
    return path


# --------------------------------------------------------------------------------------------
# one frameset
# --------------------------------------------------------------------------------------------

def make_splat(views: Sequence[View], cloud: PointCloud, config: SplatConfig | None, out_dir_root: str | os.PathLike,
               frame: int, *, image_paths: Mapping[str, str | os.PathLike] | None = None) -> dict:
    """Frame ``frame``'s splat initialisation, COLMAP model and transforms.json under
    ``out_dir_root/3dgs/`` (module docstring), each written under a temporary name and renamed;
    the splat PLY last, so that its existence means the frame's splat outputs are complete.
    ``image_paths`` (camera → the frame's colour PNG) lets the COLMAP images be hard links.
    Returns what was written, the SH degree and why, and the seconds each output took."""
    cfg = config or SplatConfig()
    if not views:
        raise ProcessError(f"frame {frame}: no views to make splats from")
    root = Path(out_dir_root) / "3dgs"
    seconds = {}
    t = time.perf_counter()
    init = voxel_downsample(cloud, cfg.voxel_m) if cfg.voxel_m else cloud
    seconds["voxel"] = time.perf_counter() - t
    t = time.perf_counter()
    if cfg.sh_degree is None:
        measured = view_dependence(views, init, cfg)
        degree, source = measured["sh_degree"], "measured"
    else:
        measured, degree, source = None, cfg.sh_degree, "configured"
    seconds["view_dependence"] = time.perf_counter() - t
    t = time.perf_counter()
    colmap = write_colmap(root / f"colmap_{frame}", views, init, image_paths=image_paths)
    seconds["colmap"] = time.perf_counter() - t
    t = time.perf_counter()
    transforms = write_transforms_json(root / f"transforms_{frame}.json", views,
                                       [f"colmap_{frame}/images/{name}" for name in colmap["images"]],
                                       f"colmap_{frame}/sparse/0/points3D.ply")
    seconds["transforms"] = time.perf_counter() - t
    t = time.perf_counter()
    ply = write_splat_ply(root / "point_cloud" / "iteration_0" / f"point_cloud_{frame}.ply", init, degree)
    seconds["splat_ply"] = time.perf_counter() - t
    return {"splat_ply": str(ply), "colmap_dir": str(colmap["dir"]), "transforms_json": str(transforms),
            "splats": len(init), "sh_degree": degree, "sh_degree_source": source, "view_dependence": measured,
            "time_s": seconds}
