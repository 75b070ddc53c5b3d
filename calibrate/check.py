"""``station-calibrate check``: does the calibration still hold, judged from the footage alone?

Two measurements per camera and window of framesets:

- **Did it move?** The camera's depth is registered (point-to-plane, Gauss–Newton, Tukey
  weights, projective association) onto its own *static background*: the per-pixel median
  depth (and grey level) of the window the calibration is trusted for, where people passing
  through are gone; then refined with the colour image too (:func:`color_register`), which
  pins the pan and sideways shift that walls seen head-on leave to noisy normals.
  A camera that has not moved needs no correction; a knocked one needs exactly its knock, in
  its own frame (``world_to_camera_after = D @ world_to_camera_before``). Registering a
  camera onto itself is free of every calibration error (lens, depth→colour, depth bias),
  which are the same in both images, so the noise floor is the sensor's noise alone. On the
  simulator's room, registering onto the *other* cameras instead wanders by tenths of a degree
  along the sliding direction their small common volume (floor and people) leaves open: it
  is reported (``agreement_mm``) but does not decide.
- **Does it agree with the others?** The median point-to-plane distance between the camera's
  depth and the other cameras' in the calibration's world, against its level in the first
  window (the noise floor).

A window whose correction turns the camera by more than ``rotation_deg`` (raised to
``noise_factor`` × the window's own 1-σ where the background constrains it less) or moves its
view of the scene by more than ``shift_mm`` (:func:`point_shift_mm`) marks a suspected move,
which counts when the next window needs the same change (a knock is a step; a person walking
close to the lens drags the registration further and further); each frameset around the step is assigned to the pose it fits better, which
gives the frameset it happened at. The camera's new pose is ``D`` applied to the old one, ``D``
estimated jointly over the framesets after the step; its background is then re-learnt, so a
second knock is found too.

A camera whose background leaves a direction unconstrained (a bare floor, too few samples)
is reported as ``cannot judge`` with the reason, never as fine.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, NamedTuple, Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .calibration import FORMAT, Calibration, CameraCalibration
from .camera import invert_pose

__all__ = ["CheckConfig", "DepthImage", "Moved", "CameraHealth", "CheckResult", "Background", "HealthMonitor",
           "Grid", "register", "self_register", "color_register", "run_check", "check_session", "change_vector",
           "apply_change", "repaired_calibration", "calibration_of_scene"]


@dataclass(frozen=True)
class CheckConfig:
    """``window``: framesets per window; ``step``: check every step-th frameset;
    ``grid_px``: the sample grid's pitch on a 1920-wide image (finer images are thinned to
    it); ``max_range_m``: farther depth is too noisy to help; ``rotation_deg`` /
    ``shift_mm``: the smallest window step reported as a move, as a turn or as the median
    distance it moves the camera's view of the scene (:func:`point_shift_mm`);
    ``noise_factor``: a window's turn must also exceed that many of its own σ;
    ``settle_mm`` / ``settle_share``: how much more the window after a step may shift the
    view (mm, or that share of the step), for the step to count as a knock
    (:meth:`HealthMonitor._settle`);
    ``min_samples``: fewest background
    samples a camera's registration may rest on; ``use_color``: refine each registration with
    the colour images too, where there are some (:func:`color_register`), ``color_blur_px``
    the blur of each of its stages (sample-grid pixels) and ``color_iterations`` its steps
    per stage; ``tag_family``: the AprilTags whose reprojection each window reports
    (:mod:`calibrate.tag_check`; None: none)."""
    window: int = 5
    step: int = 1
    grid_px: int = 4
    max_range_m: float = 6.0
    max_distance_m: float = 0.08
    fine_distance_m: float = 0.025
    tukey_m: float = 0.02
    iterations: int = 40
    rotation_deg: float = 0.1
    shift_mm: float = 4.0
    noise_factor: float = 5.0
    settle_mm: float = 3.0
    settle_share: float = 0.6
    min_samples: int = 500
    use_color: bool = True
    color_blur_px: tuple[float, ...] = (2.0, 1.0)
    color_iterations: int = 10
    tag_family: str | None = "tag36h11"


@dataclass
class DepthImage:
    """A depth image registered to an undistorted camera ``K`` (uint16 mm, 0 = none), with
    that camera's colour image (BGR, the same size) when there is one."""
    depth_mm: np.ndarray
    K: np.ndarray
    color: np.ndarray | None = None


@dataclass
class Moved:
    camera: str
    frameset: int
    rotation_deg: float
    translation_mm: float
    world_to_camera: np.ndarray = field(repr=False, default=None)
    detected_at: int = 0          # the last frameset of the window that confirmed it


@dataclass
class CameraHealth:
    """Per camera: ``status`` ok / moved / cannot judge (``reason``); per window its step
    against the trusted background (deg, mm) with the window's 1-σ, the samples it rested on,
    and the cross-camera agreement (median point-to-plane mm; ``agreement_floor_mm`` is the
    first window's)."""
    status: str = "ok"
    reason: str = ""
    threshold_rotation_deg: float = float("nan")
    threshold_shift_mm: float = float("nan")
    agreement_floor_mm: float = float("nan")
    windows: list[dict] = field(default_factory=list)


@dataclass
class CheckResult:
    moved: list[Moved]
    cameras: dict[str, CameraHealth]
    frames: list[int]
    seconds: float
    seconds_per_window: float

    def to_dict(self) -> dict:
        return {"moved": [{"camera": m.camera, "frameset": int(m.frameset), "rotation_deg": round(m.rotation_deg, 4),
                           "translation_mm": round(m.translation_mm, 3)} for m in self.moved],
                "cameras": {c: _health_dict(h) for c, h in self.cameras.items()}}


def _health_dict(h: CameraHealth) -> dict:
    d = asdict(h)
    for k, v in list(d.items()):
        if isinstance(v, float):
            d[k] = None if not np.isfinite(v) else round(v, 4)
    if not h.reason:
        d.pop("reason")
    return d


# ---- pose changes ---------------------------------------------------------------------------

def _exp(xi: np.ndarray) -> np.ndarray:
    G = np.eye(4)
    G[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    G[:3, 3] = xi[3:]
    return G


def change_vector(E: np.ndarray) -> np.ndarray:
    """A pose change ``E`` (``world_to_camera_after = E @ before``) as the 6-vector (rotation
    vector deg, translation mm): ``|translation|`` is exactly the camera centre's shift."""
    return np.concatenate([np.rad2deg(Rotation.from_matrix(E[:3, :3]).as_rotvec()), E[:3, 3] * 1e3])


def _matrix(change: np.ndarray) -> np.ndarray:
    E = np.eye(4)
    E[:3, :3] = Rotation.from_rotvec(np.deg2rad(change[:3])).as_matrix()
    E[:3, 3] = change[3:] * 1e-3
    return E


def apply_change(world_to_camera: np.ndarray, change: np.ndarray) -> np.ndarray:
    return _matrix(change) @ np.asarray(world_to_camera, np.float64)


def _size(change: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(change[:3])), float(np.linalg.norm(change[3:]))


# ---- samples and backgrounds ----------------------------------------------------------------

class Grid(NamedTuple):
    """One camera-frame on the sample grid: depth ``z`` (metres, NaN = none), the grid's
    intrinsics ``K``, and the grey level of the colour image at the same samples (None
    without colour)."""
    z: np.ndarray
    K: np.ndarray
    gray: np.ndarray | None = None


def _grid(img: DepthImage, cfg: CheckConfig) -> Grid:
    h, w = img.depth_mm.shape
    s = max(1, round(cfg.grid_px * w / 1920))
    z = img.depth_mm[::s, ::s].astype(np.float64) * 1e-3
    z[(z <= 0) | (z > cfg.max_range_m)] = np.nan
    K = np.asarray(img.K, np.float64).copy()
    K[:2] /= s
    gray = None
    if img.color is not None:
        g = cv2.cvtColor(img.color, cv2.COLOR_BGR2GRAY).astype(np.float32)
        if s > 1:                # thinned like the depth, so blurred first against aliasing
            g = cv2.GaussianBlur(g, (0, 0), 0.5 * s)
        gray = np.ascontiguousarray(g[::s, ::s])
    return Grid(z, K, gray)


def _points(z: np.ndarray, K: np.ndarray) -> np.ndarray:
    v, u = np.mgrid[:z.shape[0], :z.shape[1]]
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)


def _grid_normals(P: np.ndarray, k: int = 1) -> np.ndarray:
    """Normals (H, W, 3) of an organised point grid from its neighbours ``k`` cells away;
    NaN across depth edges."""
    N = np.full_like(P, np.nan)
    dx = P[k:-k, 2 * k:] - P[k:-k, :-2 * k]
    dy = P[2 * k:, k:-k] - P[:-2 * k, k:-k]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    z = P[k:-k, k:-k, 2:3]
    # a neighbour step longer than 10 % of the depth per cell is an edge, not a surface
    lim = 0.2 * k * z
    edge = (np.linalg.norm(dx, axis=-1, keepdims=True) > lim) | (np.linalg.norm(dy, axis=-1, keepdims=True) > lim)
    n = np.where(edge | ~(norm > 0), np.nan, n / np.where(norm > 0, norm, 1))
    flip = np.einsum("ijk,ijk->ij", n, P[k:-k, k:-k]) > 0          # face the camera
    n[flip] *= -1
    N[k:-k, k:-k] = n
    return N


@dataclass
class Background:
    """A camera's static background: the per-pixel median depth of framesets taken at one
    pose, as points and normals on the sample grid, and their median grey level where every
    frameset had colour."""
    points: np.ndarray
    normals: np.ndarray
    K: np.ndarray
    gray: np.ndarray | None = None

    @classmethod
    def of(cls, grids: Sequence[np.ndarray], K: np.ndarray,
           grays: Sequence[np.ndarray | None] = ()) -> "Background":
        stack = np.stack(grids)
        seen = np.isfinite(stack).sum(0)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)      # pixels never seen: NaN, as meant
            z = np.nanmedian(stack, axis=0)
        # a pixel someone stood in front of for most of the window is no background
        z[seen * 2 <= len(grids)] = np.nan
        P = _points(z, K)
        gray = None
        if grays and all(g is not None for g in grays):
            gray = np.median(np.stack(grays), axis=0).astype(np.float32)
        return cls(P, _grid_normals(P), K, gray)

    @classmethod
    def of_grids(cls, grids: Sequence[Grid]) -> "Background":
        return cls.of([g.z for g in grids], grids[0].K, [g.gray for g in grids])


@dataclass
class SelfRegistration:
    """``change``: the camera's pose change against its background (6-vector, see
    :func:`change_vector`); ``sigma``: its 1-σ per component from the normal equations and
    the residuals' robust scale; ``samples``: matched samples per frameset."""
    change: np.ndarray
    sigma: np.ndarray
    samples: int
    shift_mm: float = float("nan")


def point_shift_mm(change: np.ndarray, points: np.ndarray) -> float:
    """Median distance (mm) the pose change moves camera-frame ``points``: what a change
    does to the camera's view of the scene. Combinations the scene leaves unconstrained (a
    turn undone by a sideways shift, about a far point) move the points little, so this
    is steadier than the rotation and translation themselves."""
    E = _matrix(change)
    return float(np.median(np.linalg.norm(points @ (E[:3, :3] - np.eye(3)).T + E[:3, 3], axis=1)) * 1e3)


def self_register(samples: Sequence[np.ndarray], bg: Background, cfg: CheckConfig,
                  start: np.ndarray | None = None) -> SelfRegistration:
    """Gauss–Newton point-to-plane registration of camera-frame samples (one array per
    frameset, all taken at one pose) onto ``bg``, by projective association, from the pose
    change ``start`` (6-vector; default none)."""
    pts = [p[np.isfinite(p[:, 2])] for p in samples]
    counts = [len(p) for p in pts]
    if not pts or not sum(counts):
        return SelfRegistration(np.full(6, np.nan), np.full(6, np.inf), 0)
    P0 = np.concatenate(pts)
    H_img, W_img = bg.points.shape[:2]
    K = bg.K
    G = np.eye(4) if start is None else invert_pose(_matrix(start))
    H = np.zeros((6, 6))
    r = np.zeros(0)
    n_used = 0
    half = cfg.iterations // 2
    for it in range(cfg.iterations):
        # coarse half on a quarter of the samples with a long reach, then all of them, close
        coarse = it < half
        reach = cfg.max_distance_m if coarse else cfg.fine_distance_m
        src = P0[::4] if coarse else P0
        p = src @ G[:3, :3].T + G[:3, 3]
        with np.errstate(all="ignore"):
            u = np.round(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2])
            v = np.round(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2])
        inside = (p[:, 2] > 0) & (u >= 0) & (u < W_img) & (v >= 0) & (v < H_img)
        idx = np.flatnonzero(inside)
        ui, vi = u[idx].astype(int), v[idx].astype(int)
        q, n = bg.points[vi, ui], bg.normals[vi, ui]
        ok = np.isfinite(q[:, 2]) & np.isfinite(n[:, 0])
        idx, q, n = idx[ok], q[ok], n[ok]
        pi = p[idx]
        r = np.einsum("ij,ij->i", pi - q, n)
        near = (np.abs(r) < reach) & (np.einsum("ij,ij->i", pi - q, pi - q) < 4 * reach ** 2)
        pi, n, r = pi[near], n[near], r[near]
        n_used = len(r)
        if n_used < 6:
            break
        J = np.empty((n_used, 6))
        J[:, :3] = np.cross(pi, n)
        J[:, 3:] = n
        w = (1 - np.minimum((r / cfg.tukey_m) ** 2, 1)) ** 2
        Jw = J * w[:, None]
        H = Jw.T @ J
        g = Jw.T @ r
        if np.linalg.cond(H) > 1e12:
            break
        step = -np.linalg.solve(H, g)
        G = _exp(step) @ G
        if not coarse and np.linalg.norm(step[:3]) < 2e-7 and np.linalg.norm(step[3:]) < 2e-6:
            break
    per_frame = int(n_used / max(len(pts), 1))
    if n_used < 6 or np.linalg.cond(H) > 1e12:
        return SelfRegistration(np.full(6, np.nan), np.full(6, np.inf), per_frame)
    scale = 1.4826 * float(np.median(np.abs(r)))
    cov = np.linalg.inv(H) * scale ** 2
    units = np.r_[np.full(3, np.rad2deg(1.0)), np.full(3, 1e3)]
    # the background's point p_bg = G·p_now, so the pose moved by D = G⁻¹
    change = change_vector(invert_pose(G))
    return SelfRegistration(change, np.sqrt(np.diag(cov)) * units, per_frame, point_shift_mm(change, P0[::7]))


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``img`` (H, W) or (H, W, C) at continuous pixels (u, v), each at least one pixel inside
    the border."""
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - u0, v - v0
    if img.ndim == 3:
        a, b = a[:, None], b[:, None]
    return ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1]
            + (1 - a) * b * img[v0 + 1, u0] + a * b * img[v0 + 1, u0 + 1])


def _tukey(r: np.ndarray, scale: float) -> np.ndarray:
    return (1 - np.minimum((r / (4.685 * scale)) ** 2, 1)) ** 2 / scale ** 2


def color_register(grids: Sequence[Grid], bg: Background, cfg: CheckConfig,
                   start: np.ndarray) -> SelfRegistration:
    """Refine the pose change ``start`` of camera-frames ``grids`` (all taken at one pose)
    against ``bg`` with their colour and depth together: point-to-plane as in
    :func:`self_register` plus the grey-level difference of each sample against the
    background's at its reprojection, each term weighted by its own robust scale (Tukey).

    The depth alone leaves a camera's pan and its sideways shift nearly free where the
    scene is walls seen head-on: sliding along a wall changes no point-to-plane distance,
    and the noisy normals then pull the estimate towards no change (docs/accuracy.md,
    "Calibration health"). The texture slides visibly, which pins them. A sample is
    compared by colour only where its depth agrees with the background's (5 cm), so
    someone passing in front is left out. Coarse to fine over ``cfg.color_blur_px``."""
    K = bg.K
    H_img, W_img = bg.points.shape[:2]
    z_bg = np.nan_to_num(bg.points[..., 2], nan=-1.0).astype(np.float32)
    G = invert_pose(_matrix(start))
    P0 = np.concatenate([_flat(g) for g in grids])
    H = np.zeros((6, 6))
    n_used = 0
    for blur in cfg.color_blur_px:
        I_bg = cv2.GaussianBlur(bg.gray, (0, 0), blur)
        # grey level, depth and the grey level's gradient, sampled together
        maps = np.dstack([I_bg, z_bg, cv2.Sobel(I_bg, cv2.CV_32F, 1, 0, ksize=3) / 8,
                          cv2.Sobel(I_bg, cv2.CV_32F, 0, 1, ksize=3) / 8])
        I0 = np.concatenate([cv2.GaussianBlur(g.gray, (0, 0), blur)[np.isfinite(g.z)] for g in grids])
        for _ in range(cfg.color_iterations):
            p = P0 @ G[:3, :3].T + G[:3, 3]
            with np.errstate(all="ignore"):
                u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
                v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
            idx = np.flatnonzero((p[:, 2] > 0) & (u >= 0) & (u < W_img - 1) & (v >= 0) & (v < H_img - 1))
            p, u, v = p[idx], u[idx], v[idx]
            ui, vi = np.round(u).astype(int), np.round(v).astype(int)
            q, n = bg.points[vi, ui], bg.normals[vi, ui]
            r_g = np.einsum("ij,ij->i", p - q, n)
            geo = np.isfinite(r_g) & (np.abs(r_g) < cfg.fine_distance_m)
            at = _bilinear(maps, u, v)
            r_i = at[:, 0] - I0[idx]
            photo = np.abs(at[:, 1] - p[:, 2]) < 0.05
            if geo.sum() < 6 or photo.sum() < 6:
                return SelfRegistration(np.full(6, np.nan), np.full(6, np.inf), 0)
            pg, ng, r1 = p[geo], n[geo], r_g[geo]
            J1 = np.hstack([np.cross(pg, ng), ng])
            w1 = _tukey(r1, 1.4826 * float(np.median(np.abs(r1))))
            pp, r2 = p[photo], r_i[photo]
            x, y, zz = pp.T
            du, dv = at[photo, 2] * K[0, 0] / zz, at[photo, 3] * K[1, 1] / zz
            grad = np.stack([du, dv, -(du * x + dv * y) / zz], axis=1)      # ∂(grey)/∂(point)
            J2 = np.hstack([np.cross(pp, grad), grad])
            w2 = _tukey(r2, max(1.4826 * float(np.median(np.abs(r2))), 1e-3))
            H = (J1 * w1[:, None]).T @ J1 + (J2 * w2[:, None]).T @ J2
            g = (J1 * w1[:, None]).T @ r1 + (J2 * w2[:, None]).T @ r2
            if np.linalg.cond(H) > 1e12:
                return SelfRegistration(np.full(6, np.nan), np.full(6, np.inf), 0)
            step = -np.linalg.solve(H, g)
            G = _exp(step) @ G
            n_used = len(r1)
            if np.linalg.norm(step[:3]) < 2e-7 and np.linalg.norm(step[3:]) < 2e-6:
                break
    units = np.r_[np.full(3, np.rad2deg(1.0)), np.full(3, 1e3)]
    change = change_vector(invert_pose(G))
    # each term is already divided by its variance, so H⁻¹ is the covariance
    return SelfRegistration(change, np.sqrt(np.diag(np.linalg.inv(H))) * units, n_used // max(len(grids), 1),
                            point_shift_mm(change, P0[::7]))


def register(grids: Sequence[Grid], bg: Background, cfg: CheckConfig,
             start: np.ndarray | None = None) -> SelfRegistration:
    """Camera-frames ``grids`` (all taken at one pose) onto ``bg``: by depth
    (:func:`self_register`), then refined with the colour (:func:`color_register`) where
    ``cfg.use_color`` and the background and every frame have it."""
    reg = self_register([_flat(g) for g in grids], bg, cfg, start=start)
    if (cfg.use_color and bg.gray is not None and all(g.gray is not None for g in grids)
            and np.all(np.isfinite(reg.change))):
        refined = color_register(grids, bg, cfg, reg.change)
        if np.all(np.isfinite(refined.change)):
            return refined
    return reg


# ---- cross-camera agreement -----------------------------------------------------------------

def agreement_mm(grids: dict[str, Grid], poses: dict[str, np.ndarray],
                 reach_m: float = 0.05) -> dict[str, float]:
    """Per camera, the median point-to-plane distance (mm) of its samples to the nearest other
    camera's within ``reach_m``, in the calibration's world."""
    from scipy.spatial import cKDTree
    world, normals = {}, {}
    for c, g in grids.items():
        P = _points(g.z, g.K)
        N = _grid_normals(P)
        ok = np.isfinite(P[..., 2]) & np.isfinite(N[..., 0])
        Ti = invert_pose(poses[c])
        world[c] = P[ok] @ Ti[:3, :3].T + Ti[:3, 3]
        normals[c] = N[ok] @ Ti[:3, :3].T
    trees = {c: cKDTree(p) for c, p in world.items() if len(p)}
    out = {}
    for c, X in world.items():
        best = np.full(len(X), np.inf)
        dist = np.full(len(X), np.nan)
        for o, tree in trees.items():
            if o == c:
                continue
            d, i = tree.query(X, distance_upper_bound=reach_m)
            take = d < best
            best[take] = d[take]
            dist[take] = np.abs(np.einsum("ij,ij->i", X[take] - world[o][i[take]], normals[o][i[take]]))
        hit = np.isfinite(dist)
        out[c] = float(np.median(dist[hit]) * 1e3) if hit.sum() >= 50 else float("nan")
    return out


# ---- the check ------------------------------------------------------------------------------

class HealthMonitor:
    """The check, fed one frameset at a time (``add``), as ``station-capture record`` does
    live and :func:`run_check` does for a whole session. ``poses``: the calibration's
    world→camera; those of cameras found to have moved are replaced by their new ones."""

    def __init__(self, poses: dict[str, np.ndarray], cfg: CheckConfig | None = None):
        self.cfg = cfg or CheckConfig()
        self.poses = {c: np.asarray(T, np.float64) for c, T in poses.items()}
        self.health = {c: CameraHealth() for c in self.poses}
        self.moved: list[Moved] = []
        self._bg: dict[str, Background | None] = {c: None for c in self.poses}
        self._thr: dict[str, tuple[float, float]] = {}
        self._recent: dict[str, list] = {c: [] for c in self.poses}     # (frame, grid) of the windows in hand
        self._pending: dict[str, tuple] = {}     # moved cameras waiting for a window to settle on
        self._window: list[int] = []
        self._grids: dict[int, dict] = {}
        self._tags: dict[int, dict] = {}         # a window's first frameset: camera → (corners, anchors, K)
        self._anchors: dict[str, tuple] = {}     # each camera's background tags: (corners, anchors)
        self._detector = None
        self.windows_checked = 0
        self.seconds = 0.0

    def add(self, frame: int, images: dict[str, DepthImage]) -> list[Moved]:
        """Take frameset ``frame`` (its cameras' registered depth); returns the moves found by
        the window it completes (usually none)."""
        t0 = time.perf_counter()
        grids = {c: _grid(img, self.cfg) for c, img in images.items() if c in self.poses}
        self._grids[frame] = grids
        if not self._window and self.cfg.tag_family:
            self._tags[frame] = self._tags_of(images)
        self._window.append(frame)
        found = []
        if len(self._window) >= self.cfg.window:
            found = self._check_window(self._window)
            self._window = []
        self.seconds += time.perf_counter() - t0
        return found

    def finish(self) -> list[Moved]:
        """Check a last, partial window (at least 2 framesets); a step in the last window has
        no window after it to hold in, and is reported as seen."""
        found = []
        if len(self._window) >= 2:
            found = self._check_window(self._window)
        self._window = []
        for cam, (m, _, _) in list(self._pending.items()):
            del self._pending[cam]
            self.poses[cam] = m.world_to_camera
            self.moved.append(m)
            self.health[cam].status = "moved"
            found.append(m)
        return found

    def _check_window(self, frames: list[int]) -> list[Moved]:
        cfg = self.cfg
        self.windows_checked += 1
        found = []
        agree = agreement_mm({c: g for c, g in self._grids[frames[len(frames) // 2]].items()}, self.poses)
        for cam, h in self.health.items():
            grids = [(n, self._grids[n][cam]) for n in frames if cam in self._grids[n]]
            if not grids:
                continue
            if self._bg[cam] is None:
                self._learn_background(cam, grids, agree.get(cam, float("nan")))
                continue
            if h.status == "cannot judge":
                continue
            if cam in self._pending:
                confirmed = self._settle(cam, grids)
                if confirmed is not None:
                    found.append(confirmed)
                continue
            reg = self._register(grids, self._bg[cam])
            rot, trans = _size(reg.change)
            sig_r, sig_t = _size(reg.sigma)
            h.windows.append({"first": frames[0], "last": frames[-1], "rotation_deg": round(rot, 4),
                              "translation_mm": round(trans, 3), "shift_mm": _round(reg.shift_mm),
                              "sigma_rotation_deg": round(sig_r, 4), "sigma_translation_mm": round(sig_t, 3),
                              "samples": reg.samples, "agreement_mm": _round(agree.get(cam)),
                              **self._tag_figures(cam, frames[0], reg.change)})
            thr_r, thr_s = self._thr[cam]
            moved = np.isfinite(rot) and (rot > max(thr_r, cfg.noise_factor * sig_r) or reg.shift_mm > thr_s)
            if moved:
                self._locate(cam, grids, reg)
            else:
                self._recent[cam] = grids
        for n in frames:
            self._grids.pop(n, None)
            self._tags.pop(n, None)
        return found

    def _tags_of(self, images: dict[str, DepthImage]) -> dict[str, tuple[dict, dict, np.ndarray]]:
        """Each camera's tags in one frameset: the detected corners, and those lifted to 3-D by
        its depth (the anchors, should this window become the camera's background)."""
        from .tag_check import anchor_tags, detect_corners, make_detector
        if self._detector is None:
            self._detector = make_detector(self.cfg.tag_family)
        out = {}
        for c, img in images.items():
            if c in self.poses and img.color is not None:
                K = np.asarray(img.K, np.float64)
                corners = detect_corners(img.color, self._detector)
                out[c] = (corners, anchor_tags(corners, img.depth_mm, K), K)
        return out

    def _tag_figures(self, cam: str, frame: int, change: np.ndarray) -> dict:
        """The window's tags against the camera's background: how far their corners are from
        where the background saw them (``tag_px``: the calibration as it stands; every tag seen
        in both), and from the background's tags lifted to 3-D and moved by the estimated
        ``change`` (``tag_px_estimated``; the tags within the depth camera's reach)."""
        from .tag_check import corner_shift_px, reprojection_px
        ref, seen = self._anchors.get(cam), self._tags.get(frame, {}).get(cam)
        if ref is None or seen is None:
            return {}
        px, n = corner_shift_px(ref[0], seen[0])
        if not n:
            return {}
        out = {"tags": n, "tag_px": _round(px)}
        if ref[1] and np.all(np.isfinite(change)):
            est, n3 = reprojection_px(ref[1], seen[0], seen[2], _matrix(change))
            if n3:
                out.update({"tags_3d": n3, "tag_px_estimated": _round(est)})
        return out

    def _anchor(self, cam: str, frame: int) -> None:
        seen = self._tags.get(frame, {}).get(cam)
        if seen is not None:
            self._anchors[cam] = seen[:2]

    def _register(self, grids, bg: Background, start: np.ndarray | None = None) -> SelfRegistration:
        return register([g for _, g in grids], bg, self.cfg, start=start)

    def _learn_background(self, cam: str, grids, agree: float) -> None:
        cfg = self.cfg
        h = self.health[cam]
        bg = Background.of_grids([g for _, g in grids])
        reg = self_register([_flat(g) for _, g in grids], bg, cfg)
        sig_r, sig_t = _size(reg.sigma)
        n_bg = int(np.isfinite(bg.normals[..., 0]).sum())
        if n_bg < cfg.min_samples or not np.isfinite(sig_r):
            h.status, h.reason = "cannot judge", (f"too little static depth to register against: {n_bg} background "
                                                  f"samples (needs {cfg.min_samples})")
            return
        # the σ of one window's estimate against this background sets how small a turn is
        # still told from noise; beyond the configured floor only where the scene is poorer
        thr = (max(cfg.rotation_deg, cfg.noise_factor * sig_r), cfg.shift_mm)
        if thr[0] > 3 * cfg.rotation_deg or cfg.noise_factor * sig_t > 10 * cfg.shift_mm:
            h.status, h.reason = "cannot judge", (f"too little structure in the static depth: a window's σ is "
                                                  f"{sig_r:.3f}° / {sig_t:.2f} mm")
            return
        self._bg[cam] = bg
        self._anchor(cam, grids[0][0])
        self._thr[cam] = thr
        h.threshold_rotation_deg, h.threshold_shift_mm = thr
        if np.isfinite(agree) and not np.isfinite(h.agreement_floor_mm):
            h.agreement_floor_mm = agree
        self._recent[cam] = grids

    def _locate(self, cam: str, grids, reg: SelfRegistration) -> Moved:
        """Which frameset the step happened at (each frameset of this and the previous window
        goes to the pose it fits better), the pose after it, and a fresh background."""
        cfg = self.cfg
        cand = self._recent[cam] + grids
        bg = self._bg[cam]
        after = _matrix(reg.change)
        first = grids[0][0]
        for n, g in cand:
            # the step is where the frameset stops fitting the old pose better than the new one
            c_old = _fit(g, bg, np.eye(4), cfg)
            c_new = _fit(g, bg, after, cfg)
            if c_new < c_old:
                first = n
                break
        post = [(n, g) for n, g in cand if n >= first]
        reg2 = self._register(post, bg)
        change = reg2.change if np.all(np.isfinite(reg2.change)) else reg.change
        old_pose = self.poses[cam]
        rot, trans = _size(change)
        m = Moved(cam, first, rot, trans, apply_change(old_pose, change), detected_at=grids[-1][0])
        self._pending[cam] = (m, post, change)
        return m

    def _settle(self, cam: str, grids) -> Moved | None:
        """The window after a suspected move decides it. A knock is a step: this window alone
        must need the same change as the framesets after the step (its view within
        ``settle_mm``, or ``settle_share`` of the step, of theirs), and then the move is re-estimated
        over all of them (a better repair than the first guess) and the scene as the camera now
        sees it becomes its background. A change that keeps growing is the scene moving (a
        person close to the lens, walking), not the camera: the suspicion is dropped."""
        cfg = self.cfg
        m, post, first_change = self._pending.pop(cam)
        bg = self._bg[cam]
        # from no change and from the step: a big knock can trap the first in a wrong
        # minimum, a drifting scene can hold the second near the step; the better fit wins
        alone = min((self._register(grids, bg), self._register(grids, bg, start=first_change)),
                    key=lambda r: sum(_fit(g, bg, _matrix(r.change), cfg) for _, g in grids)
                    if np.all(np.isfinite(r.change)) else np.inf)
        reg = self._register(post + grids, bg, start=first_change)
        rot, trans = _size(reg.change)
        sig_r, sig_t = _size(reg.sigma)
        diff = alone.change - first_change
        drift_deg = float(np.linalg.norm(diff[:3]))
        drift_mm = point_shift_mm(diff, _flat(grids[0][1]))
        # judged on the view, not on the turn: the turn wanders along the scene's weak direction
        step_mm = point_shift_mm(first_change, _flat(grids[0][1]))
        steady = np.all(np.isfinite(alone.change)) and drift_mm <= max(cfg.settle_mm, cfg.settle_share * step_mm)
        self.health[cam].windows.append({
            "first": grids[0][0], "last": grids[-1][0], "rotation_deg": round(rot, 4), "translation_mm": round(trans, 3),
            "shift_mm": _round(reg.shift_mm), "sigma_rotation_deg": round(sig_r, 4),
            "sigma_translation_mm": round(sig_t, 3), "samples": reg.samples, "agreement_mm": None,
            "note": (f"against the background before the move at frameset {m.frameset}; re-learnt after it" if steady
                     else f"a step at frameset {m.frameset} did not hold ({drift_deg:.3f}° / {drift_mm:.1f} mm "
                          f"further in this window): the scene moved, not the camera"),
            **self._tag_figures(cam, grids[0][0], reg.change)})
        if not steady:
            self._recent[cam] = grids
            return None
        if np.all(np.isfinite(reg.change)):
            m.rotation_deg, m.translation_mm = rot, trans
            m.world_to_camera = apply_change(self.poses[cam], reg.change)
        m.detected_at = grids[-1][0]
        self.poses[cam] = m.world_to_camera
        self.moved.append(m)
        self.health[cam].status = "moved"
        self._bg[cam] = Background.of_grids([g for _, g in grids])
        self._anchor(cam, grids[0][0])
        self._recent[cam] = grids
        return m


def _round(x, nd: int = 3):
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def _flat(grid: Grid) -> np.ndarray:
    P = _points(grid.z, grid.K).reshape(-1, 3)
    return P[np.isfinite(P[:, 2])]


def _fit(grid: Grid, bg: Background, D: np.ndarray, cfg: CheckConfig) -> float:
    """How badly camera-frame ``grid``, taken at pose change ``D``, fits ``bg`` (lower: the
    pose fits better): with colour, the median grey-level difference of the samples whose
    depth agrees with the background's (the finer measure: a 5 mm shift moves the image
    by a fraction of a pixel); without, the mean truncated point-to-plane cost."""
    G = invert_pose(D)
    points = _flat(grid)
    p = points @ G[:3, :3].T + G[:3, 3]
    K = bg.K
    H, W = bg.points.shape[:2]
    with np.errstate(all="ignore"):
        u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
        v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    inside = (p[:, 2] > 0) & (u >= 0) & (u < W - 1) & (v >= 0) & (v < H - 1)
    p, u, v = p[inside], u[inside], v[inside]
    if cfg.use_color and grid.gray is not None and bg.gray is not None:
        blur = cfg.color_blur_px[-1]
        z_bg = np.nan_to_num(bg.points[..., 2], nan=-1.0).astype(np.float32)
        gray = cv2.GaussianBlur(grid.gray, (0, 0), blur)[np.isfinite(grid.z)][inside]
        r = _bilinear(cv2.GaussianBlur(bg.gray, (0, 0), blur), u, v) - gray
        r = r[np.abs(_bilinear(z_bg, u, v) - p[:, 2]) < 0.05]
        return float(np.median(np.abs(r))) if len(r) else float("inf")
    ui, vi = np.round(u).astype(int), np.round(v).astype(int)
    r = np.einsum("ij,ij->i", p - bg.points[vi, ui], bg.normals[vi, ui])
    r = r[np.isfinite(r)]
    return float(np.mean(np.minimum((r / cfg.tukey_m) ** 2, 1))) if len(r) else float("inf")


def run_check(images_at: Callable[[int], dict[str, DepthImage]], frames: Sequence[int],
              poses: dict[str, np.ndarray], cfg: CheckConfig | None = None) -> CheckResult:
    """The check over ``frames``; ``images_at(n)``: each camera's registered depth at ``n``."""
    cfg = cfg or CheckConfig()
    todo = list(frames)[::cfg.step]
    if len(todo) < 2 * cfg.window:
        raise ValueError(f"the check needs at least {2 * cfg.window} framesets (two windows of {cfg.window}"
                         f"{f', every {cfg.step}th' if cfg.step > 1 else ''}), got {len(todo)}")
    t0 = time.perf_counter()
    mon = HealthMonitor(poses, cfg)
    for n in todo:
        mon.add(n, images_at(n))
    mon.finish()
    secs = time.perf_counter() - t0
    return CheckResult(mon.moved, mon.health, todo, secs, secs / max(mon.windows_checked, 1))


# ---- a session ------------------------------------------------------------------------------

def check_session(path, *, calibration=None, camera_pose=None, scene=None, frames: str | None = None,
                  config: CheckConfig | None = None):
    """The check of a session's ``rgbd/`` with its calibration given as ``station-process run``
    takes it; returns the result and the opened scene (its poses are the calibration's)."""
    from process.scene import open_scene, parse_frames
    sc = open_scene(path, calibration=calibration, camera_pose=camera_pose, scene=scene)
    todo = parse_frames(frames, sc.frames)

    def images_at(n):
        views, _ = sc.views(n)
        return {v.camera: DepthImage(v.depth_mm, v.K, v.color) for v in views}
    return run_check(images_at, todo, dict(sc.world_to_camera), config), sc


def repaired_calibration(base: Calibration, result: CheckResult) -> Calibration:
    """``base`` with a ``valid_from`` list: from each move's frameset on, the moved camera's
    re-estimated world→camera (``station-process run`` takes the pose valid for each frame)."""
    return replace(base, metadata={**base.metadata, "valid_from": [{"frameset": int(m.frameset), "camera": m.camera,
                          "world_to_camera": np.asarray(m.world_to_camera).tolist(),
                          "rotation_deg": m.rotation_deg, "translation_mm": m.translation_mm,
                          "source": "station-calibrate check --repair"} for m in result.moved]})


def format_result(result: CheckResult) -> str:
    lines = [f"{m.camera} moved at frameset {m.frameset}, about {m.rotation_deg:.2f}° / {m.translation_mm:.1f} mm "
             f"(seen by frameset {m.detected_at})" for m in result.moved] or ["no camera moved"]
    for c, h in result.cameras.items():
        if h.status == "cannot judge":
            lines.append(f"  {c}: cannot judge: {h.reason}")
            continue
        worst = max(h.windows, key=lambda w: max(w["rotation_deg"] / h.threshold_rotation_deg,
                                                 (w["shift_mm"] or 0) / h.threshold_shift_mm), default=None)
        lines.append(f"  {c}: {h.status}; threshold {h.threshold_rotation_deg:.3f}° or a {h.threshold_shift_mm:.1f} mm "
                     f"shift of its view; agreement with the others {h.agreement_floor_mm:.1f} mm"
                     + (f"; largest window step {worst['rotation_deg']:.3f}° / {worst['translation_mm']:.2f} mm, "
                        f"view shifted {worst['shift_mm']} mm (framesets {worst['first']}–{worst['last']})"
                        if worst else "")
                     + _tag_line(h))
    lines.append(f"{len(result.frames)} framesets in {result.seconds:.1f} s ({result.seconds_per_window:.2f} s per window)")
    return "\n".join(lines)


def _tag_line(h: CameraHealth) -> str:
    tagged = [w for w in h.windows if w.get("tags")]
    if not tagged:
        return ""
    w = max(tagged, key=lambda w: w["tag_px"])
    after = (f"; {w['tag_px_estimated']} px after the estimated change" if w.get("tag_px_estimated") is not None
             else "")
    return (f"; tags up to {w['tag_px']} px from where its background saw them "
            f"(framesets {w['first']}–{w['last']}{after})")


def calibration_of_scene(sc) -> Calibration:
    """A calibration of the poses and rgbd intrinsics a session was opened with."""
    return Calibration(tuple(CameraCalibration(c, np.asarray(sc.K[c], np.float64),
                                               world_to_camera=np.asarray(sc.world_to_camera[c], np.float64))
                             for c in sc.cameras),
                       {"format": FORMAT, "source": sc.pose_source})
