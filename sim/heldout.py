"""A held-out calibration image generator, independent of the simulator's ray-cast renderer.

Why a second renderer: the rig calibration was tuned on images the sim renders (its lenses, its
board, its texture filtering); a calibration that only works there proves little. This module
shares nothing with ``geometry.raycast`` / ``sim.render`` / ``sim.world`` / ``sim.kinect``: it maps every output pixel
backwards through a lens (undistort the pixel's ray, intersect it with the board plane, sample
the board texture of ``calibrate.targets.render_board``), area-filters (s × s sub-pixel samples
from a mip level chosen per image, then a box average), and adds optical blur, vignetting,
shot and read noise and 8-bit quantisation.

The rig scene (:func:`make_rig_scene`): four cameras on a circle looking inward, each with its
own lens (two 5-term Brown lenses with a real k3, two 8-term rational lenses, two sizes), a
ChArUco board of another dictionary carried through the middle so that every rig frameset is
seen by a pair (or more) of neighbours, and close single-camera views per camera.

Layout written by :func:`write_rig_scene` (``python -m sim.heldout OUT [--seed S] [--scale F]``)::

    OUT/rig/camK/NNN.png       rig framesets: the same NNN in two folders = the same instant
    OUT/single/camK/NNN.png    close views of one camera only
    OUT/truth.json             true K, dist, world_to_camera per camera, board poses;
                               never read by calibrate/

Conventions are :mod:`calibrate.camera`'s: world→camera 4×4 in metres, OpenCV axes, pixel
centres at integer coordinates, distortion in OpenCV order. The world is z up.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calibrate.calibration import read_calibration
from calibrate.camera import invert_pose, look_at, project, undistort_pixels
from calibrate.targets import Board, parse_board, render_board

__all__ = ["HeldoutCamera", "RigScene", "BOARD_SPEC", "LENSES", "make_rig_scene", "render_view",
           "write_rig_scene", "calibration_errors", "main"]

#: 7×5 squares of 12 cm, 9 cm markers, a dictionary the sim does not use (it uses DICT_5X5_100).
BOARD_SPEC = "charuco:7x5:0.12:0.09:DICT_4X4_50"

#: Full-size lenses: (width, height, fx, fy, cx, cy, dist). Two 5-term Brown lenses with a real
#: k3 and two 8-term rational lenses, none of them the sim's Kinect lens.
LENSES = (
    (1600, 1200, 1180.0, 1178.0, 806.3, 594.1, (-0.205, 0.152, 4e-4, -6e-4, -0.041)),
    (1440, 1080, 1010.0, 1012.5, 716.8, 545.2,
     (0.62, -0.05, -3e-4, 5e-4, 0.012, 0.95, 0.11, 0.004)),
    (1600, 1200, 1230.0, 1231.5, 793.9, 607.4, (-0.12, -0.066, -5e-4, 2e-4, 0.026)),
    (1440, 1080, 980.0, 981.0, 724.1, 536.6,
     (0.40, 0.06, 2e-4, -4e-4, -0.004, 0.58, 0.14, 0.012)),
)


@dataclass
class HeldoutCamera:
    name: str
    width_px: int
    height_px: int
    K: np.ndarray
    dist: np.ndarray
    world_to_camera: np.ndarray

    def to_dict(self) -> dict:
        return {"image_size": [self.width_px, self.height_px], "K": self.K.tolist(),
                "dist": self.dist.tolist(), "world_to_camera": self.world_to_camera.tolist()}


@dataclass
class RigScene:
    board: Board
    cameras: list[HeldoutCamera]
    rig_frames: list[np.ndarray]
    """world←board (4, 4) of each rig frameset."""
    single_frames: dict[str, list[np.ndarray]]
    """camera → world←board of each of its close views."""
    seed: int
    scale: float
    noise: dict = field(default_factory=dict)


def _scaled_lens(spec, scale: float):
    w, h, fx, fy, cx, cy, dist = spec
    W, H = int(round(w * scale)), int(round(h * scale))
    # pixel centres at integers: a pixel's edge at −0.5 scales about that edge
    K = np.array([[fx * scale, 0, (cx + 0.5) * scale - 0.5], [0, fy * scale, (cy + 0.5) * scale - 0.5], [0, 0, 1.0]])
    return W, H, K, np.asarray(dist, np.float64)


def _rotation(axis, angle_rad) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * angle_rad)[0]


def _board_pose(centre, facing, up, board: Board, rng, tilt_deg: float, roll_deg: float) -> np.ndarray:
    """world←board with the printed side facing ``facing`` (unit vector towards the viewers),
    tilted by up to ``tilt_deg`` about a random in-plane axis and rolled by up to ``roll_deg``."""
    z = -np.asarray(facing, np.float64)
    z /= np.linalg.norm(z)
    y = -np.asarray(up, np.float64)
    y = y - (y @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)
    a = rng.uniform(0, 2 * np.pi)
    tilt = _rotation(np.cos(a) * x + np.sin(a) * y, np.radians(rng.uniform(0, tilt_deg)))
    roll = _rotation(z, np.radians(rng.uniform(-roll_deg, roll_deg)))
    R = tilt @ roll @ R
    w, h = board.extent_m
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(centre, np.float64) - R @ np.array([w / 2, h / 2, 0.0])
    return T


def _corners_in_view(cam: HeldoutCamera, board_to_world: np.ndarray, board: Board, *, min_cos: float) -> int:
    """How many corners the camera sees on the printed side (0 when it faces the back)."""
    T = cam.world_to_camera @ board_to_world
    centre = T[:3, :3] @ np.r_[np.array(board.extent_m) / 2, 0] + T[:3, 3]
    if (T[:3, 2] @ centre) / np.linalg.norm(centre) < min_cos:      # board z points away from the viewer
        return 0
    P = board.object_points() @ T[:3, :3].T + T[:3, 3]
    if np.any(P[:, 2] < 0.1):
        return 0
    uv = project(P, cam.K, cam.dist)
    # beyond the lens's field the rational model folds back: count only rays the lens covers
    x = np.linalg.norm(P[:, :2] / P[:, 2:3], axis=1)
    rmax = np.linalg.norm(undistort_pixels(np.array([[0.0, 0.0]]), cam.K, cam.dist)[0])
    ok = ((uv[:, 0] > 3) & (uv[:, 1] > 3) & (uv[:, 0] < cam.width_px - 4) & (uv[:, 1] < cam.height_px - 4)
          & (x < rmax))
    return int(ok.sum())


def make_rig_scene(seed: int = 0, *, scale: float = 1.0, n_rig: int = 40, n_single: int = 20,
                   radius_m: float = 3.0, board_spec: str = BOARD_SPEC, lenses=LENSES) -> RigScene:
    """The held-out rig: cameras, lenses and board poses drawn from ``seed``.

    Cameras sit on a circle of ``radius_m`` at 1.3–1.6 m height looking at the middle (azimuths
    jittered by ±8°). Rig framesets face the midpoint between two neighbours (pair n mod 4,
    ±25°) at 0–0.6 m from the middle, tilted up to 25°; a frameset is kept when at least two
    cameras see 12 or more corners. Single views put the board at 0.27–0.53 × ``radius_m`` (0.8–1.6 m
    at 3 m) in front of one camera,
    at a random place in its image, tilted 15–45°.
    """
    rng = np.random.default_rng(seed)
    board = parse_board(board_spec)
    n_cam = len(lenses)
    cams = []
    target = np.array([0.0, 0.0, 1.2])
    for k, spec in enumerate(lenses):
        W, H, K, dist = _scaled_lens(spec, scale)
        az = 2 * np.pi * k / n_cam + np.radians(rng.uniform(-8, 8))
        eye = np.array([radius_m * np.cos(az), radius_m * np.sin(az), rng.uniform(1.3, 1.6)])
        T = look_at(eye, target + rng.uniform(-0.15, 0.15, 3))
        T[:3, :3] = _rotation(rng.normal(size=3), np.radians(rng.uniform(0, 3))) @ T[:3, :3] @ np.eye(3)
        T[:3, 3] = -T[:3, :3] @ eye
        cams.append(HeldoutCamera(f"cam{k}", W, H, K, dist, T))
    centres = [invert_pose(c.world_to_camera)[:3, 3] for c in cams]
    rig = []
    tries = 0
    while len(rig) < n_rig:
        tries += 1
        if tries > 50 * n_rig:
            raise RuntimeError("held-out rig: could not place the board in view of two cameras")
        a = len(rig) % n_cam
        b = (a + 1) % n_cam
        mid = centres[a][:2] + centres[b][:2]
        psi = math.atan2(mid[1], mid[0]) + np.radians(rng.uniform(-25, 25))
        r, phi = rng.uniform(0, 0.6), rng.uniform(0, 2 * np.pi)
        centre = np.array([r * np.cos(phi), r * np.sin(phi), rng.uniform(0.9, 1.5)])
        T = _board_pose(centre, [np.cos(psi), np.sin(psi), 0.0], [0, 0, 1.0], board, rng, 25.0, 20.0)
        seen = [_corners_in_view(c, T, board, min_cos=0.25) for c in cams]
        if sum(s >= 12 for s in seen) >= 2:
            rig.append(T)
    single = {}
    for c in cams:
        views = []
        cam_to_world = invert_pose(c.world_to_camera)
        tries = 0
        while len(views) < n_single:
            tries += 1
            if tries > 100 * n_single:
                raise RuntimeError(f"held-out rig: could not place close views in {c.name}'s image")
            d = rng.uniform(0.27, 0.53) * radius_m
            u, v = rng.uniform(0.2, 0.8) * c.width_px, rng.uniform(0.2, 0.8) * c.height_px
            ray, _ = undistort_pixels(np.array([[u, v]]), c.K, c.dist)
            p_cam = np.r_[ray[0], 1.0] * d
            facing_cam = -p_cam / np.linalg.norm(p_cam)
            up_cam = np.array([0.0, -1.0, 0.0])
            Tcb = _board_pose(p_cam, facing_cam, up_cam, board, rng, 45.0, 30.0)
            # at least 15° of tilt: fronto-parallel views do not separate focal length from distance
            if np.degrees(np.arccos(min(1.0, abs(Tcb[:3, 2] @ facing_cam)))) < 15:
                continue
            Twb = cam_to_world @ Tcb
            if _corners_in_view(c, Twb, board, min_cos=0.3) >= 12:
                views.append(Twb)
        single[c.name] = views
    return RigScene(board, cams, rig, single, seed, scale)


# --------------------------------------------------------------------------------------------
# the renderer
# --------------------------------------------------------------------------------------------

@dataclass
class _Texture:
    levels: list[np.ndarray]       # float32 mip pyramid, level L has 2^-L the resolution
    px_per_m: float                # level 0
    margin_px: float               # level 0: the pattern's top-left outer corner


def _texture(board: Board, px_per_square: int = 96) -> _Texture:
    dpi = px_per_square / board.square_m * 0.0254
    img, _ = render_board(board, dpi)
    sq_px = int(round(board.square_m / 0.0254 * dpi))
    margin = sq_px if board.kind == "checker" else sq_px // 2
    levels = [img.astype(np.float32) / 255.0]
    while min(levels[-1].shape) > 16:
        prev = levels[-1]
        h, w = prev.shape
        # an even size so that texel i of level L+1 is exactly texels 2i, 2i+1 of level L
        prev = np.pad(prev, ((0, h % 2), (0, w % 2)), mode="edge")
        levels.append(prev.reshape(prev.shape[0] // 2, 2, prev.shape[1] // 2, 2).mean(axis=(1, 3)))
    return _Texture(levels, sq_px / board.square_m, float(margin))


@dataclass
class _Rays:
    x: np.ndarray           # (H·s, W·s) float32 normalised undistorted coordinates of sub-pixel samples
    y: np.ndarray
    valid: np.ndarray
    s: int


def _camera_rays(cam: HeldoutCamera, s: int) -> _Rays:
    """Rays of an s × s split of every pixel's area (sample j of pixel u at u − 0.5 + (j + 0.5)/s).

    Undistortion is exact (iterated to 1e-4 px) on the pixel grid and bilinear between pixels:
    the lens moves a ray by well under 1e-4 px between neighbouring pixels' linear
    interpolation and the truth, and exact undistortion of every sample costs s² times more.
    """
    W, H = cam.width_px, cam.height_px
    U, V = np.meshgrid(np.arange(-1, W + 1, dtype=np.float64), np.arange(-1, H + 1, dtype=np.float64))
    norm, ok = undistort_pixels(np.stack([U.ravel(), V.ravel()], 1), cam.K, cam.dist, max_reprojection_px=1e-4)
    gx, gy = norm[:, 0].reshape(U.shape), norm[:, 1].reshape(U.shape)
    gok = ok.reshape(U.shape)
    off = (np.arange(s) + 0.5) / s - 0.5
    x = np.empty((H * s, W * s), np.float32)
    y = np.empty_like(x)
    valid = np.empty(x.shape, bool)
    for j, oy in enumerate(off):
        r0 = 1 if oy >= 0 else 0            # rows of the padded grid bracketing the sample
        wy = oy if oy >= 0 else 1 + oy
        for i, ox in enumerate(off):
            c0 = 1 if ox >= 0 else 0
            wx = ox if ox >= 0 else 1 + ox
            sl = [(slice(r0 + a, r0 + a + H), slice(c0 + b, c0 + b + W)) for a in (0, 1) for b in (0, 1)]
            wts = [(1 - wy) * (1 - wx), (1 - wy) * wx, wy * (1 - wx), wy * wx]
            x[j::s, i::s] = sum(w * gx[q] for w, q in zip(wts, sl))
            y[j::s, i::s] = sum(w * gy[q] for w, q in zip(wts, sl))
            valid[j::s, i::s] = np.logical_and.reduce([gok[q] for q in sl])
    return _Rays(x, y, valid, s)


def _background(cam: HeldoutCamera, rng) -> np.ndarray:
    """A smooth, dim, structureless backdrop (no edges the detector could take for markers)."""
    low = rng.uniform(0.25, 0.55, (6, 8)).astype(np.float32)
    return cv2.resize(low, (cam.width_px, cam.height_px), interpolation=cv2.INTER_CUBIC)


def render_view(cam: HeldoutCamera, board_to_camera: np.ndarray, texture: _Texture, rays: _Rays, rng, *,
                blur_px: float = 0.7, gain: float = 0.85, black: float = 0.06, vignette: float = 0.35,
                electrons_at_white: float = 2500.0, read_noise_dn: float = 1.5) -> np.ndarray:
    """One grey uint8 image of the board at ``board_to_camera`` (4, 4), metres."""
    R, t = board_to_camera[:3, :3], board_to_camera[:3, 3]
    n = R[:, 2]
    r = R.tolist()       # Python floats keep the per-sample arithmetic in float32
    # the hit point λ·ray of the plane n·P = n·t, in board coordinates Rᵀ(λ·ray − t): every
    # term is affine in (x, y) over the same denominator, so two fused expressions suffice
    denom = r[0][2] * rays.x + r[1][2] * rays.y + np.float32(r[2][2])
    d = float(n @ t)
    ok = rays.valid & (denom * np.float32(d) > 0)
    inv = np.float32(1.0) / np.where(ok, denom, np.float32(1.0))
    ppm, m0 = texture.px_per_m, texture.margin_px
    a = R[:, 0] @ t, R[:, 1] @ t
    # level-0 texel-edge coordinates of the hit point
    tex_x = (np.float32(d * ppm) * (r[0][0] * rays.x + r[1][0] * rays.y + np.float32(r[2][0]))) * inv \
        + np.float32(m0 - float(a[0]) * ppm)
    tex_y = (np.float32(d * ppm) * (r[0][1] * rays.x + r[1][1] * rays.y + np.float32(r[2][1]))) * inv \
        + np.float32(m0 - float(a[1]) * ppm)
    # mip level: texels per sub-sample along the faster image axis, median over the board
    th, tw = texture.levels[0].shape
    sub = (slice(None, None, 8), slice(None, None, 8))
    sx, sy, sok = tex_x[sub], tex_y[sub], ok[sub]
    gx = np.hypot(np.diff(sx, axis=1)[:-1], np.diff(sy, axis=1)[:-1]) / 8
    gy = np.hypot(np.diff(sx, axis=0)[:, :-1], np.diff(sy, axis=0)[:, :-1]) / 8
    inside = (sok & (sx > 0) & (sy > 0) & (sx < tw) & (sy < th))[:-1, :-1] & sok[1:, :-1] & sok[:-1, 1:]
    level = 0
    if inside.sum() > 4:
        foot = float(np.median(np.maximum(gx, gy)[inside]))
        level = int(np.clip(np.floor(np.log2(max(foot, 1.0))), 0, len(texture.levels) - 1))
    scale = np.float32(2.0 ** -level)
    mx = np.where(ok, tex_x * scale - np.float32(0.5), np.float32(-1e6))
    my = np.where(ok, tex_y * scale - np.float32(0.5), np.float32(-1e6))
    albedo = cv2.remap(texture.levels[level], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=-1.0)
    # outside the board: the backdrop (the texture's border value marks it)
    on_board = cv2.remap(np.ones_like(texture.levels[level]), mx, my, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    H, W = cam.height_px, cam.width_px
    s = rays.s
    albedo = np.where(on_board > 0, np.maximum(albedo, 0) / np.maximum(on_board, 1e-6), 0.0)
    albedo_px = cv2.resize(albedo * on_board, (W, H), interpolation=cv2.INTER_AREA)
    cover = cv2.resize(on_board, (W, H), interpolation=cv2.INTER_AREA)
    # a light board in a dim room: shading falls off with the incidence angle
    shade = gain * (0.75 + 0.25 * abs(float(n @ (t / np.linalg.norm(t)))))
    board_img = black + (shade - black) * albedo_px
    img = cover * board_img + (1 - cover) * _background(cam, rng)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    u, v = np.meshgrid(np.arange(W) - cam.K[0, 2], np.arange(H) - cam.K[1, 2])
    r2 = (u * u + v * v) / (0.25 * (W * W + H * H))
    img = img * (1 - vignette * r2)
    # shot noise (Poisson in electrons, Gaussian at these counts) and read noise, in DN of 255
    e = np.clip(img, 0, None) * electrons_at_white
    e = e + rng.normal(size=e.shape) * np.sqrt(e)
    dn = e / electrons_at_white * 255.0 + rng.normal(0, read_noise_dn, e.shape)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def _png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"{path}: PNG write failed")


def write_rig_scene(out, scene: RigScene, *, supersample: int = 3, noise_seed: int | None = None) -> dict:
    """Render every view of ``scene`` into ``out`` (layout in the module docstring).

    A camera gets a rig image only when the board is in front of it with at least 4 corners
    inside the image: partial views are kept (ChArUco identifies the corners it finds).
    Returns the truth document also written to ``out/truth.json``.
    """
    out = Path(out)
    texture = _texture(scene.board)
    # optical blur is a property of the lens: in pixels it shrinks with the image
    blur_px = 0.7 * scene.scale
    rng = np.random.default_rng(scene.seed + 7919 if noise_seed is None else noise_seed)
    counts = {}
    for cam in scene.cameras:
        rays = _camera_rays(cam, supersample)
        n = 0
        for i, Twb in enumerate(scene.rig_frames):
            if _corners_in_view(cam, Twb, scene.board, min_cos=0.2) >= 4:
                _png(out / "rig" / cam.name / f"{i:03d}.png",
                     render_view(cam, cam.world_to_camera @ Twb, texture, rays, rng, blur_px=blur_px))
                n += 1
        for i, Twb in enumerate(scene.single_frames[cam.name]):
            _png(out / "single" / cam.name / f"{i:03d}.png",
                 render_view(cam, cam.world_to_camera @ Twb, texture, rays, rng, blur_px=blur_px))
        counts[cam.name] = {"rig": n, "single": len(scene.single_frames[cam.name])}
    truth = {
        "generator": "sim.heldout", "seed": scene.seed, "scale": scene.scale, "supersample": supersample,
        "blur_px": blur_px,
        "board": scene.board.spec, "world": "z up; poses world→camera, metres, OpenCV axes",
        "cameras": {c.name: c.to_dict() for c in scene.cameras},
        "rig_world_from_board": {f"{i:03d}": T.tolist() for i, T in enumerate(scene.rig_frames)},
        "single_world_from_board": {cam: {f"{i:03d}": T.tolist() for i, T in enumerate(v)}
                                    for cam, v in scene.single_frames.items()},
        "images": counts,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "truth.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    return truth


def calibration_errors(truth: dict, calibration) -> dict[str, dict]:
    """Per camera, a calibration against ``truth.json``: fx, fy error (%), cx, cy error (px), and
    the pose relative to the first camera (the world is arbitrary): rotation error (deg) and
    the camera centre's error in the first camera's frame (mm).

    ``calibration`` is a calibration (a ``calibration.json`` path, its document or a
    :class:`~calibrate.calibration.Calibration`; its cameras need K and world_to_camera).
    """
    cal = read_calibration(calibration)
    cams, poses = {c.name: c for c in cal.cameras}, cal.require_poses()
    names = list(truth["cameras"])
    ref = names[0]
    T_ref = poses[ref]
    G_ref = np.asarray(truth["cameras"][ref]["world_to_camera"])
    out = {}
    for n in names:
        tc = truth["cameras"][n]
        Kt, Ke = np.asarray(tc["K"]), cams[n].K
        # camera n in the first camera's frame: ref ← n
        est = T_ref @ invert_pose(poses[n])
        true = G_ref @ invert_pose(np.asarray(tc["world_to_camera"]))
        dR = est[:3, :3] @ true[:3, :3].T
        ang = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        out[n] = {"fx_pct": float((Ke[0, 0] / Kt[0, 0] - 1) * 100), "fy_pct": float((Ke[1, 1] / Kt[1, 1] - 1) * 100),
                  "cx_px": float(Ke[0, 2] - Kt[0, 2]), "cy_px": float(Ke[1, 2] - Kt[1, 2]),
                  "rotation_deg": 0.0 if n == ref else ang,
                  "centre_mm": 0.0 if n == ref else float(np.linalg.norm(est[:3, 3] - true[:3, 3]) * 1e3)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.heldout",
                                description="Render a held-out 4-camera ChArUco rig (independent renderer).")
    p.add_argument("out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scale", type=float, default=1.0, help="image size relative to the full lenses")
    p.add_argument("--rig-frames", type=int, default=40)
    p.add_argument("--single-frames", type=int, default=20)
    p.add_argument("--supersample", type=int, default=3)
    a = p.parse_args(argv)
    scene = make_rig_scene(a.seed, scale=a.scale, n_rig=a.rig_frames, n_single=a.single_frames)
    truth = write_rig_scene(a.out, scene, supersample=a.supersample)
    for cam, c in truth["images"].items():
        print(f"{cam}: {c['rig']} rig images, {c['single']} single views")
    print(f"board {truth['board']}; wrote {Path(a.out) / 'truth.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
