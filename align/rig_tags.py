"""Where the tags are in the rig's world, from a session's undistorted colour and registered
depth.

Each camera-frame gives, per tag, its corners in that camera's frame two ways:
- ``depth``: a robust plane through the registered depth inside the tag, and the corner pixels'
  rays cut with it (the depth camera measures the distance, the colour camera the outline);
- ``pnp``: the tag's pose from its four corners and its printed size (IPPE).
Per camera the frames' estimates are combined by the median (tags are static; a passer-by only
removes frames), then the cameras' estimates are averaged in the world frame after dropping any
camera that disagrees with the others by more than ``outlier_m``.

``rays`` triangulates each corner from every camera that saw the tag instead (the per-camera
median pixel, so the same robustness to passers-by). A single camera's range to a tag 7 m away
comes from the tag's apparent size, ±0.3 % for a 50-px tag; the rig's metre-long baselines pin
it to a few hundredths of that. A tag only one camera saw keeps that camera's ``both`` estimate.
"""
from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibrate.camera import invert_pose, transform_points

from .tags import DetectorConfig, detect_tags, opencv_corners, tag_object_points, tag_pose

__all__ = ["CameraView", "TagObservation", "WorldTag", "observe_tags", "plane_from_depth",
           "corners_from_depth", "fuse_tags", "triangulate", "METHODS"]

METHODS = ("depth", "pnp", "both", "rays")

#: A camera whose rays miss the triangulated corners by more than this (RMS) is dropped from
#: them; with two cameras left the tag falls back to the per-camera estimates.
RAY_OUTLIER_PX = 2.0


@dataclass
class CameraView:
    """One camera-frame of the session, as the tag stage needs it: grey undistorted colour,
    registered depth (uint16 mm, bias already removed), the images' intrinsics (no distortion)."""
    camera: str
    frame: int
    grey: np.ndarray
    depth_mm: np.ndarray | None
    K: np.ndarray


@dataclass
class TagObservation:
    """One tag in one camera-frame: corners (4, 3) in the camera frame, metres, per method."""
    camera: str
    frame: int
    id: int
    corners_px: np.ndarray
    depth: np.ndarray | None = None
    pnp: np.ndarray | None = None
    plane_rms_mm: float | None = None
    depth_pixels: int = 0


@dataclass
class WorldTag:
    """A tag in the rig's world: ``corners`` (4, 3) metres; per camera its own estimate, and
    the spread (mm, worst corner) of the cameras that were kept about their mean — for a
    triangulated tag, the farthest any kept camera's ray passes from its corner."""
    id: int
    corners: np.ndarray
    per_camera: dict[str, np.ndarray] = field(default_factory=dict)
    dropped_cameras: list[str] = field(default_factory=list)
    spread_mm: float = 0.0
    n_observations: int = 0
    reprojection_px: dict[str, float] = field(default_factory=dict)
    """``rays``: each triangulating camera's RMS reprojection error."""

    @property
    def cameras(self) -> list[str]:
        return sorted(set(self.per_camera) | set(self.reprojection_px))

    @property
    def center(self) -> np.ndarray:
        return self.corners.mean(0)


def plane_from_depth(depth_mm: np.ndarray, polygon_px: np.ndarray, K: np.ndarray, *, min_pixels: int = 30,
                     iterations: int = 4) -> tuple[np.ndarray, float, float, int] | None:
    """Plane n·X = d (camera frame, metres, unit n towards the camera) through the depth inside
    ``polygon_px`` (OpenCV pixel convention), refitted without points beyond 3 robust σ (and
    never tighter than 1 mm). Returns (n, d, rms_mm, pixels used) or None with too few pixels."""
    h, w = depth_mm.shape
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, np.round(polygon_px * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    v, u = np.nonzero(mask & (depth_mm > 0))
    if len(u) < min_pixels:
        return None
    z = depth_mm[v, u].astype(np.float64) * 1e-3
    X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    keep = np.ones(len(X), bool)
    for _ in range(iterations):
        c = X[keep].mean(0)
        n = np.linalg.svd(X[keep] - c, full_matrices=False)[2][2]
        r = (X - c) @ n
        sigma = max(1.4826 * np.median(np.abs(r[keep])), 1e-3)
        new = np.abs(r) < 3 * sigma
        if new.sum() < min_pixels or np.array_equal(new, keep):
            break
        keep = new
    if n @ c > 0:              # the camera (origin) is on the side n points to
        n = -n
    d = float(n @ c)
    return n, d, float(np.sqrt(np.mean(r[keep] ** 2)) * 1e3), int(keep.sum())


def corners_from_depth(corners_px: np.ndarray, plane: tuple[np.ndarray, float], K: np.ndarray) -> np.ndarray | None:
    n, d = plane
    rays = np.c_[(corners_px[:, 0] - K[0, 2]) / K[0, 0], (corners_px[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(corners_px))]
    denom = rays @ n
    if np.any(np.abs(denom) < 1e-6):
        return None
    s = d / denom
    if np.any(s <= 0):
        return None
    return rays * s[:, None]


def observe_tags(views: Sequence[CameraView], config: DetectorConfig | None = None, *,
                 tag_size_m: float | None = None, known_ids: set[int] | None = None,
                 progress=None) -> list[TagObservation]:
    """Detect the tags of every view and estimate their corners (depth: when the view has
    depth; pnp: when ``tag_size_m`` is given)."""
    cfg = config or DetectorConfig()
    det = cfg.detector()
    out = []
    for i, view in enumerate(views):
        for tag in detect_tags(view.grey, cfg, detector=det):
            if known_ids is not None and tag.id not in known_ids:
                continue
            px = opencv_corners(tag)
            ob = TagObservation(view.camera, view.frame, tag.id, px)
            if view.depth_mm is not None:
                plane = plane_from_depth(view.depth_mm, px, view.K)
                if plane is not None:
                    ob.depth = corners_from_depth(px, plane[:2], view.K)
                    ob.plane_rms_mm, ob.depth_pixels = plane[2], plane[3]
            if tag_size_m is not None:
                T, _ = tag_pose(px, view.K, tag_size_m)
                ob.pnp = transform_points(T, tag_object_points(tag_size_m))
            if ob.depth is not None or ob.pnp is not None:
                out.append(ob)
        if progress:
            progress(i + 1, len(views))
    return out


def triangulate(pixels: Mapping[str, np.ndarray], world_to_camera: Mapping[str, np.ndarray],
                K: Mapping[str, np.ndarray], *, iterations: int = 5) -> tuple[np.ndarray, dict[str, float]]:
    """World points (N, 3) from their undistorted pixels ``pixels[cam]`` (N, 2) in two or more
    cameras: the linear (DLT) solution refined by Gauss–Newton on the reprojection error; and each
    camera's RMS reprojection error (px)."""
    cams = list(pixels)
    P = np.stack([K[c] @ np.asarray(world_to_camera[c], np.float64)[:3] for c in cams])       # (C, 3, 4)
    uv = np.stack([np.asarray(pixels[c], np.float64) for c in cams])                          # (C, N, 2)
    A = np.concatenate([uv[..., :1] * P[:, None, 2] - P[:, None, 0],
                        uv[..., 1:] * P[:, None, 2] - P[:, None, 1]], axis=0)                 # (2C, N, 4)
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    v = np.linalg.svd(np.transpose(A, (1, 0, 2)))[2][:, -1]                                  # (N, 4)
    X = v[:, :3] / v[:, 3:]
    for _ in range(iterations):
        h = np.einsum("cij,nj->cni", P[:, :, :3], X) + P[:, None, :, 3]                        # (C, N, 3)
        proj = h[..., :2] / h[..., 2:]
        J = (P[:, None, :2, :3] - proj[..., None] * P[:, None, 2:, :3]) / h[..., 2:, None]    # (C, N, 2, 3)
        r = (uv - proj)[..., None]
        JtJ = np.einsum("cnki,cnkj->nij", J, J)
        X = X + np.linalg.solve(JtJ, np.einsum("cnki,cnkl->nil", J, r))[..., 0]
    h = np.einsum("cij,nj->cni", P[:, :, :3], X) + P[:, None, :, 3]
    err = np.linalg.norm(uv - h[..., :2] / h[..., 2:], axis=2)
    return X, {c: float(np.sqrt(np.mean(e ** 2))) for c, e in zip(cams, err)}


def _ray_distance_mm(X: np.ndarray, pixels: np.ndarray, world_to_camera: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Distance of each world point to its pixel's ray."""
    T = np.asarray(world_to_camera, np.float64)
    Xc = X @ T[:3, :3].T + T[:3, 3]
    d = np.c_[(pixels - K[:2, 2]) / np.diag(K)[:2], np.ones(len(pixels))]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.linalg.norm(Xc - (Xc * d).sum(1, keepdims=True) * d, axis=1) * 1e3


def _rays(by_cam: Mapping[str, list[TagObservation]], world_to_camera, K) -> tuple[np.ndarray, dict, float] | None:
    """The tag's corners triangulated from the cameras' median pixels, dropping the worst camera
    while it misses them by more than RAY_OUTLIER_PX and three or more remain; None when fewer
    than two cameras agree."""
    pixels = {c: np.median(np.stack([o.corners_px for o in obs]), axis=0) for c, obs in by_cam.items()}
    while len(pixels) >= 2:
        X, rms = triangulate(pixels, world_to_camera, K)
        worst = max(rms, key=rms.get)
        if rms[worst] <= RAY_OUTLIER_PX:
            spread = max(float(_ray_distance_mm(X, pixels[c], world_to_camera[c], K[c]).max()) for c in pixels)
            return X, rms, spread
        if len(pixels) == 2:
            return None
        del pixels[worst]
    return None


def _per_camera(obs: Sequence[TagObservation], method: str) -> np.ndarray | None:
    if method in ("both", "rays"):
        est = [o.depth for o in obs if o.depth is not None] + [o.pnp for o in obs if o.pnp is not None]
    else:
        est = [getattr(o, method) for o in obs if getattr(o, method) is not None]
    return np.median(np.stack(est), axis=0) if est else None


def fuse_tags(observations: Sequence[TagObservation], world_to_camera: Mapping[str, np.ndarray], *,
              method: str = "depth", outlier_m: float = 0.05,
              intrinsics: Mapping[str, np.ndarray] | None = None) -> dict[int, WorldTag]:
    """Per tag, the world corners from every camera that saw it (see the module's docstring).
    ``intrinsics``: each camera's K of the undistorted images, which ``rays`` needs."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "rays" and intrinsics is None:
        raise ValueError("triangulating the tags ('rays') needs the cameras' intrinsics")
    groups: dict[int, dict[str, list[TagObservation]]] = defaultdict(lambda: defaultdict(list))
    for o in observations:
        groups[o.id][o.camera].append(o)
    out = {}
    for tag_id, by_cam in sorted(groups.items()):
        per_cam = {}
        for cam, obs in by_cam.items():
            c = _per_camera(obs, method)
            if c is not None:
                per_cam[cam] = transform_points(invert_pose(world_to_camera[cam]), c)
        n_obs = sum(len(v) for v in by_cam.values())
        rays = _rays(by_cam, world_to_camera, intrinsics) if method == "rays" else None
        if rays is not None:
            out[tag_id] = WorldTag(tag_id, rays[0], per_cam, sorted(set(by_cam) - set(rays[1])), rays[2], n_obs,
                                   rays[1])
            continue
        if not per_cam:
            continue
        stack = np.stack(list(per_cam.values()))
        med = np.median(stack, axis=0)
        keep = [cam for cam, c in per_cam.items() if np.linalg.norm(c - med, axis=1).max() <= outlier_m]
        if not keep:
            keep = list(per_cam)
        mean = np.mean([per_cam[c] for c in keep], axis=0)
        spread = max(float(np.linalg.norm(per_cam[c] - mean, axis=1).max()) for c in keep) * 1e3
        out[tag_id] = WorldTag(tag_id, mean, per_cam, sorted(set(per_cam) - set(keep)), spread, n_obs)
    return out
