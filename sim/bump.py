"""A camera knocked during a take: from one frameset on, its unit sits at another pose.

``cam2:0.5deg:10mm@40`` turns the unit by 0.5° and moves its colour camera's centre by 10 mm
from frameset 40 on. The directions (rotation axis, translation direction) are drawn from the
session's seed and the bump's place in the list, so a spec names only sizes, as an operator
would describe a knock. Bumps of one camera compose in frameset order.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["Bump", "parse_bump", "bump_delta", "bumped_pose", "bump_truth", "reseen_rgbd", "remeasured_depth"]

_SPEC = re.compile(r"(?P<cam>[^:@]+):(?P<deg>[-+0-9.eE]+)deg:(?P<mm>[-+0-9.eE]+)mm@(?P<at>\d+)")


@dataclass(frozen=True)
class Bump:
    """``camera``'s world→camera pose changes by ``rotation_deg`` and its centre moves by
    ``translation_mm`` from frameset ``frameset`` (1-based, as the sim numbers frames) on."""
    camera: str
    rotation_deg: float
    translation_mm: float
    frameset: int

    def __post_init__(self):
        if self.rotation_deg < 0 or self.translation_mm < 0:
            raise ValueError(f"bump {self.spec}: sizes must be ≥ 0")
        if self.frameset < 1:
            raise ValueError(f"bump {self.spec}: framesets are numbered from 1")

    @property
    def spec(self) -> str:
        return f"{self.camera}:{self.rotation_deg:g}deg:{self.translation_mm:g}mm@{self.frameset}"


def parse_bump(spec: str) -> Bump:
    """``CAM:DEGdeg:MMmm@FRAMESET`` (e.g. ``cam2:0.5deg:10mm@40``) → :class:`Bump`."""
    m = _SPEC.fullmatch(spec.strip())
    if not m:
        raise ValueError(f"bump {spec!r}: expected CAM:DEGdeg:MMmm@FRAMESET, e.g. cam2:0.5deg:10mm@40")
    return Bump(m["cam"], float(m["deg"]), float(m["mm"]), int(m["at"]))


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def bump_delta(bump: Bump, seed: int, index: int) -> np.ndarray:
    """The 4×4 ``D`` with ``world_to_camera_after = D @ world_to_camera_before``: a rotation of
    ``rotation_deg`` about a drawn axis, and a translation of ``translation_mm`` that moves the
    camera centre by exactly that much (D's translation is in the camera frame, and
    ``|C_after − C_before| = |t_D|``)."""
    rng = np.random.default_rng([seed, 4242, index])
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(_unit(rng) * np.deg2rad(bump.rotation_deg)).as_matrix()
    D[:3, 3] = _unit(rng) * bump.translation_mm * 1e-3
    return D


def bumped_pose(world_to_camera: np.ndarray, camera: str, n: int, bumps: Sequence[Bump], seed: int) -> np.ndarray:
    """``camera``'s world→camera pose at frameset ``n`` after the bumps that hit it by then."""
    T = np.asarray(world_to_camera, np.float64)
    order = sorted(range(len(bumps)), key=lambda i: bumps[i].frameset)
    for i in order:
        b = bumps[i]
        if b.camera == camera and n >= b.frameset:
            T = bump_delta(b, seed, i) @ T
    return T


def bump_truth(bumps: Sequence[Bump], seed: int, start_poses: dict[str, np.ndarray]) -> list[dict]:
    """What each bump did, for ground_truth/: the spec, the delta and the pose from then on."""
    out = []
    for i, b in enumerate(bumps):
        after = bumped_pose(start_poses[b.camera], b.camera, b.frameset, bumps, seed)
        out.append({"camera": b.camera, "frameset": b.frameset, "rotation_deg": b.rotation_deg,
                    "translation_mm": b.translation_mm, "spec": b.spec,
                    "delta_world_to_camera": bump_delta(b, seed, i).tolist(),
                    "world_to_color_after": after.tolist()})
    return out


# ---- a knock replayed: the recorded images re-seen from the moved camera ---------------------

def warp_depth(depth_mm: np.ndarray, lens, D: np.ndarray, *, rounds: int = 3) -> np.ndarray:
    """The depth image ``lens`` (Intrinsics, with its distortion) would have seen after its
    pose changed by ``D`` (in its own frame), from the one it saw before.

    Each output pixel's ray is followed back into the old image by a fixed-point iteration
    (guess its depth, move the point by D⁻¹, sample the old depth there, move it forward),
    sampling bilinearly where the four neighbours are one surface: a knock of a tenth of a
    pixel moves the image by that much, which rounding to whole pixels would lose. Pixels
    whose ray meets no measured surface are 0."""
    import cv2
    from calibrate.camera import project
    from capture.register import depth_rays
    rays, ray_ok = depth_rays(lens)
    rays = rays.astype(np.float32)
    z_old = np.where((depth_mm > 0) & ray_ok, depth_mm.astype(np.float32) * 1e-3, np.nan).astype(np.float32)
    Dinv = np.linalg.inv(D)
    z = z_old.copy()
    z[~np.isfinite(z)] = np.nanmedian(z_old) if np.isfinite(z_old).any() else 1.0
    for _ in range(rounds):
        X_new = rays * z[..., None]
        X_old = X_new @ Dinv[:3, :3].T.astype(np.float32) + Dinv[:3, 3].astype(np.float32)
        uv = project(X_old, lens.K, lens.dist).astype(np.float32)
        zs_lin = cv2.remap(np.nan_to_num(z_old), uv[..., 0], uv[..., 1], cv2.INTER_LINEAR, borderValue=0)
        zs_near = cv2.remap(z_old, uv[..., 0], uv[..., 1], cv2.INTER_NEAREST, borderValue=np.nan)
        ok4 = cv2.remap(np.isfinite(z_old).astype(np.float32), uv[..., 0], uv[..., 1], cv2.INTER_LINEAR,
                        borderValue=0)
        # bilinear only inside one surface: a missing neighbour or a depth jump takes the nearest
        zs = np.where((ok4 > 0.999) & (np.abs(zs_lin - zs_near) < 0.03 * zs_near), zs_lin, zs_near)
        r_old = np.stack([cv2.remap(rays[..., i], uv[..., 0], uv[..., 1], cv2.INTER_LINEAR) for i in range(3)], -1)
        X_old = r_old * zs[..., None]
        z = (X_old @ D[:3, :3].T.astype(np.float32) + D[:3, 3].astype(np.float32))[..., 2]
    out = np.where(np.isfinite(z) & (z > 0), np.round(z * 1e3), 0)
    return np.clip(out, 0, 65535).astype(np.uint16)


def colour_maps(lens, D: np.ndarray, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps re-seeing a colour image from a pose changed by ``D``: exact for the
    rotation, and for the translation at ``distance_m`` (parallax elsewhere is ignored: a
    colour image has no depth of its own)."""
    from calibrate.camera import pixel_rays, project
    rays, _ = pixel_rays(lens.K, lens.dist, lens.width_px, lens.height_px)
    X_after = rays.reshape(-1, 3) * distance_m
    X_before = (X_after - D[:3, 3]) @ D[:3, :3]          # D⁻¹ applied to points
    uv = project(X_before, lens.K, lens.dist).reshape(lens.height_px, lens.width_px, 2).astype(np.float32)
    return uv[..., 0], uv[..., 1]


# ---- a real RGB-D frame, knocked ----------------------------------------------------------------

def reseen_rgbd(color: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The RGB-D frame that a camera (pinhole ``K``, no distortion; the depth registered to
    the colour) sees of a static scene, seen as ``color``/``depth_mm``, after the pose change
    ``D`` (camera coordinates after = D · before): the depth splatted forward (the nearer
    surface wins, one-pixel cracks closed), each new pixel's colour sampled back where its
    point was before. What the frame did not show stays without depth."""
    import cv2
    h, w = depth_mm.shape
    v, u = np.mgrid[:h, :w]
    z = depth_mm.astype(np.float64) * 1e-3
    X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)[z > 0]
    Y = X @ D[:3, :3].T + D[:3, 3]
    uu = np.round(K[0, 0] * Y[:, 0] / Y[:, 2] + K[0, 2]).astype(int)
    vv = np.round(K[1, 1] * Y[:, 1] / Y[:, 2] + K[1, 2]).astype(int)
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    zb = np.full(h * w, np.inf)
    np.minimum.at(zb, vv[inside] * w + uu[inside], Y[inside, 2])
    zb = zb.reshape(h, w)
    near = cv2.dilate(np.where(np.isfinite(zb), -zb, -np.inf).astype(np.float32), np.ones((3, 3), np.uint8))
    zb = np.where(np.isfinite(zb), zb, -near.astype(np.float64))
    zb[~np.isfinite(zb)] = 0
    Di = np.linalg.inv(D)
    Xs = np.stack([(u - K[0, 2]) / K[0, 0] * zb, (v - K[1, 2]) / K[1, 1] * zb, zb], -1) @ Di[:3, :3].T + Di[:3, 3]
    with np.errstate(all="ignore"):
        mu = (K[0, 0] * Xs[..., 0] / Xs[..., 2] + K[0, 2]).astype(np.float32)
        mv = (K[1, 1] * Xs[..., 1] / Xs[..., 2] + K[1, 2]).astype(np.float32)
    col = cv2.remap(color, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return col, np.round(np.minimum(zb, 65.535) * 1e3).astype(np.uint16)


def remeasured_depth(depth_mm: np.ndarray, rng: np.random.Generator, model=None) -> np.ndarray:
    """The same surfaces measured again: fresh depth noise of the simulator's unit
    (:class:`sim.kinect.DepthModel`, σ = 1 mm + 0.8 mm/m² · z² by default) on each call."""
    from .kinect import DepthModel
    m = model or DepthModel()
    z = depth_mm.astype(np.float64)
    sigma = m.noise_base_mm + m.noise_per_m2_mm * (z * 1e-3) ** 2
    noisy = z + rng.normal(0.0, 1.0, z.shape) * sigma
    return np.where(depth_mm > 0, np.round(noisy), 0).clip(0, 65535).astype(np.uint16)

