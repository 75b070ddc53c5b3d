"""The camera model: pinhole + OpenCV (Brown–Conrady / rational) distortion.

Conventions, stated once for the station: poses are world→camera 4×4 in metres, OpenCV camera
axes (x right, y down, z forward); a transform is named by the frames it maps, source first
(``world_to_camera``, ``depth_to_color``: depth-camera coordinates to colour-camera ones,
``world_to_mesh``); pixel centres at integer coordinates; distortion in OpenCV order
(k1, k2, p1, p2, k3, k4, k5, k6), shorter vectors meaning the missing terms are zero (:func:`dist8`).
Functions take and return numpy arrays; :class:`Intrinsics` and :class:`FactoryCalibration` are
the lens records every stage passes on (capture imports them from here).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = [
    "Intrinsics", "FactoryCalibration", "dist8",
    "distort", "project", "undistort_pixels", "pixel_rays", "backproject_depth", "optimal_intrinsics", "look_at",
    "invert_pose", "transform_points", "rotation_angle_deg", "board_pose",
]


def dist8(dist, *, strict: bool = False) -> np.ndarray:
    """``dist`` as the 8 OpenCV terms (k1, k2, p1, p2, k3, k4, k5, k6): missing terms are zero,
    terms past the eighth (thin prism, tilt) are dropped, or with ``strict`` refused (a
    ``ValueError``) when any of them is non-zero."""
    dist = np.asarray(dist, dtype=np.float64).ravel()
    if strict and dist.size > 8 and np.any(dist[8:] != 0):
        raise ValueError(f"distortion has {dist.size} terms; at most 8 are taken (k1, k2, p1, p2, k3, k4, k5, k6)")
    d = np.zeros(8)
    d[:min(8, dist.size)] = dist[:8]
    return d


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera with OpenCV distortion.

    ``K`` is 3×3 in pixels for an image of ``width_px`` × ``height_px``; ``dist`` in OpenCV
    order (see module docstring).
    """
    width_px: int
    height_px: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(8))

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3×3, got shape {K.shape}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", np.asarray(self.dist, dtype=np.float64).ravel())

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, OpenCV's order."""
        return (self.width_px, self.height_px)

    def scaled(self, factor: float) -> "Intrinsics":
        """The same lens at another resolution: focal lengths and principal point multiplied.

        Pixel centres sit at integer coordinates, so an exact half-resolution image has
        cx' = (cx + 0.5)·f − 0.5; the published SceneHub4D files scale by plain
        multiplication, which is what ``factor`` does here (the 0.25 px difference is the
        dataset's own convention).
        """
        K = self.K.copy()
        K[:2] *= factor
        return Intrinsics(round(self.width_px * factor), round(self.height_px * factor), K, self.dist)

    def to_dict(self) -> dict:
        return {"width_px": self.width_px, "height_px": self.height_px,
                "K": self.K.tolist(), "dist": self.dist.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(int(d["width_px"]), int(d["height_px"]), np.asarray(d["K"]), np.asarray(d["dist"]))


@dataclass(frozen=True)
class FactoryCalibration:
    """What a Kinect's factory calibration gives for the recorded modes, in OpenCV form."""
    color: Intrinsics
    depth: Intrinsics
    depth_to_color: np.ndarray  # 4×4, metres

    def __post_init__(self):
        T = np.asarray(self.depth_to_color, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"depth_to_color must be 4×4, got shape {T.shape}")
        object.__setattr__(self, "depth_to_color", T)

    def to_dict(self) -> dict:
        return {"color": self.color.to_dict(), "depth": self.depth.to_dict(),
                "depth_to_color": self.depth_to_color.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "FactoryCalibration":
        return cls(Intrinsics.from_dict(d["color"]), Intrinsics.from_dict(d["depth"]),
                   np.asarray(d["depth_to_color"]))



def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4×4 transform to points of shape (..., 3)."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4×4 transform, without a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def distort(xy: np.ndarray, dist) -> np.ndarray:
    """Apply OpenCV's distortion to normalised coordinates of shape (..., 2).

    The same polynomial as ``cv2.projectPoints`` (rational radial term and tangential
    p1, p2), vectorised: OpenCV's own call is several times slower on a full image.
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = dist8(dist)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def project(points_cam: np.ndarray, K: np.ndarray, dist=None) -> np.ndarray:
    """Project camera-frame points of shape (..., 3) (metres, z > 0) to pixels (..., 2)."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    xy = points_cam[..., :2] / points_cam[..., 2:3]
    if dist is not None:
        xy = distort(xy, dist)
    K = np.asarray(K, dtype=np.float64)
    u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    return np.stack([u, v], axis=-1)


def undistort_pixels(pixels: np.ndarray, K: np.ndarray, dist, *,
                     max_reprojection_px: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted coordinates (N, 2) of distorted pixels (N, 2), and which converged.

    ``cv2.undistortPoints`` iterates a fixed number of times; the far corners of a strong
    rational lens (the Kinect's colour camera) need hundreds of iterations, so pixels are
    iterated again until their reprojection is within ``max_reprojection_px``. Pixels that
    never converge (the polynomial folds over) are reported, never returned as wrong rays.
    """
    pix = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
    d = dist8(dist)
    K = np.asarray(K, np.float64)
    norm = np.empty((pix.shape[0], 2))
    todo = np.arange(pix.shape[0])
    for iterations in (20, 200, 2000):
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, 1e-14)
        norm[todo] = cv2.undistortPoints(pix[todo], K, d, None, None, criteria=crit).reshape(-1, 2)
        err = np.linalg.norm(project(np.c_[norm[todo], np.ones(todo.size)], K, d) - pix[todo, 0], axis=1)
        todo = todo[err > max_reprojection_px]
        if todo.size == 0:
            break
    converged = np.ones(pix.shape[0], bool)
    converged[todo] = False
    return norm, converged


def pixel_rays(K: np.ndarray, dist, width_px: int, height_px: int, *,
               max_reprojection_px: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ray of every pixel of a distorted image.

    Returns ``rays`` of shape (H, W, 3) with z = 1 (so a ray scaled by depth z is the 3D
    point) and ``valid`` of shape (H, W), False where undistortion did not converge.
    """
    u, v = np.meshgrid(np.arange(width_px, dtype=np.float64), np.arange(height_px, dtype=np.float64))
    norm, valid = undistort_pixels(np.stack([u, v], axis=-1).reshape(-1, 2), K, dist,
                                   max_reprojection_px=max_reprojection_px)
    rays = np.concatenate([norm, np.ones((norm.shape[0], 1))], axis=1)
    return rays.reshape(height_px, width_px, 3), valid.reshape(height_px, width_px)


def backproject_depth(depth_m: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """3D points (H, W, 3) in the camera frame from z-depth (H, W) in metres and z=1 rays."""
    return rays * depth_m[..., None]


def optimal_intrinsics(K: np.ndarray, dist, width_px: int, height_px: int, *, alpha: float = 0.0,
                       samples: int = 64) -> np.ndarray:
    """The camera of the undistorted image of the same size, as ``getOptimalNewCameraMatrix``
    defines it: with alpha 0 every output pixel is valid (no black border), with alpha 1
    every input pixel is kept.

    OpenCV's own function undistorts the image border with a few fixed iterations, which on
    the Kinect's rational lens can land far off (seen: fx 4221 px for a 918 px lens); here
    the border is undistorted to convergence (:func:`undistort_pixels`).
    """
    w, h = width_px, height_px
    t = np.linspace(0, 1, samples)
    xs, ys = t * (w - 1), t * (h - 1)
    edges = {"left": np.c_[np.zeros(samples), ys], "right": np.c_[np.full(samples, w - 1.0), ys],
             "top": np.c_[xs, np.zeros(samples)], "bottom": np.c_[xs, np.full(samples, h - 1.0)]}
    und = {}
    for name, pts in edges.items():
        norm, ok = undistort_pixels(pts, K, dist)
        if not ok.all():
            raise ValueError("optimal_intrinsics: the lens model does not invert at the image border")
        und[name] = norm
    inner = (und["left"][:, 0].max(), und["top"][:, 1].max(), und["right"][:, 0].min(), und["bottom"][:, 1].min())
    allp = np.concatenate(list(und.values()))
    outer = (allp[:, 0].min(), allp[:, 1].min(), allp[:, 0].max(), allp[:, 1].max())
    x0, y0, x1, y1 = (a * (1 - alpha) + b * alpha for a, b in zip(inner, outer))
    fx, fy = (w - 1) / (x1 - x0), (h - 1) / (y1 - y0)
    return np.array([[fx, 0, -fx * x0], [0, fy, -fy * y0], [0, 0, 1.0]])


def board_pose(object_points: np.ndarray, corners_px: np.ndarray, K: np.ndarray, dist, *, min_points: int = 4,
               flags: int = cv2.SOLVEPNP_ITERATIVE) -> np.ndarray | None:
    """Camera←board (4×4, metres) from one view's corners (``solvePnP`` with ``flags``), or None
    for fewer than ``min_points`` or when no pose is found."""
    obj = np.asarray(object_points, np.float64).reshape(-1, 3)
    img = np.asarray(corners_px, np.float64).reshape(-1, 1, 2)
    if len(obj) < min_points:
        return None
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(K, np.float64), np.asarray(dist, np.float64).ravel(),
                                      flags=flags)
    except cv2.error:
        return None
    if not ok:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], np.ravel(tvec)
    return T


def look_at(eye_m, target_m, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World→camera pose of a camera at ``eye_m`` looking at ``target_m`` (OpenCV axes: the
    image's y axis points along −up)."""
    eye, target, up = (np.asarray(x, dtype=np.float64) for x in (eye_m, target_m, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])          # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees, stable near 0 and 180°."""
    c = (np.trace(R[:3, :3]) - 1) / 2
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return float(np.degrees(np.arctan2(s, c)))
