"""How many more board views each camera needs before the rig calibration refines its colour
lens and its depth→colour, and what kind of view would help (pure functions on counts and
view geometry; the calibration assistant shows the answer as views come in).

The lens rule is the rig's own: ``calibrate.rig.RigConfig.min_views_for_intrinsics`` accepted
views refine a camera's colour lens, fewer keep the given (factory) one. The depth→colour rule
is :data:`DEPTH_TO_COLOR_MIN_VIEWS` co-visible IR + colour views whose board tilts spread by at
least :data:`DEPTH_TO_COLOR_MIN_TILT_SPREAD_DEG`.

Geometry is per view: the board's corners in the image (px) and its normal in the camera frame
(:func:`board_normal`, a PnP under the lens known so far). Angles are in degrees, between board
normals (the tilt spread) or from the optical axis (the tilt).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from calibrate.camera import board_pose
from calibrate.depth_camera import RECOMMENDED_VIEWS

__all__ = ["DEPTH_TO_COLOR_MIN_VIEWS", "DEPTH_TO_COLOR_MIN_TILT_SPREAD_DEG", "LENS_MIN_TILT_SPREAD_DEG",
           "MIN_EDGE_COVERAGE", "MIN_BOARD_SPAN", "ViewGeometry", "CameraNeeds", "camera_needs", "rig_needs",
           "board_normal", "tilt_spread_deg", "edge_coverage", "board_span"]

#: Co-visible IR + colour board views a take gives each camera for its depth→colour: the take
#: length at which the depth side reached its targets on held-out data
#: (:data:`calibrate.depth_camera.RECOMMENDED_VIEWS`, measured in ``bench/accuracy_depth.py``;
#: with fewer the estimate still comes, with its σ and a warning).
DEPTH_TO_COLOR_MIN_VIEWS = RECOMMENDED_VIEWS["ir"]
#: ... and the largest angle between two of those views' board normals. A board pose's worst
#: direction is its tilt traded against its distance; boards at one orientation share that
#: error, so the transform's rotation absorbs it. 20° is the low end of the 20–45° tilts Zhang's
#: method asks of a lens calibration (the same views refine the IR lens).
DEPTH_TO_COLOR_MIN_TILT_SPREAD_DEG = 20.0
#: Below this spread of board normals the colour lens's focal length trades against the
#: distance (``calibrate.intrinsics`` warns at 5°; this asks for the views that fix it).
LENS_MIN_TILT_SPREAD_DEG = 20.0
#: Share of the image's border cells (the outer ring of a 10 × 10 grid) the corners should
#: reach: distortion is largest there and is extrapolated where no corner was seen.
MIN_EDGE_COVERAGE = 0.5
#: The board should span at least this share of the image diagonal in a typical (median) view:
#: a small far board constrains the focal length weakly (``calibrate.intrinsics``' tiny-board case).
MIN_BOARD_SPAN = 0.3

_GRID = 10


@dataclass
class ViewGeometry:
    """One board view: ``corners_px`` (N, 2) in the image, ``normal`` the board's unit normal in
    the camera frame (None when no pose could be found)."""
    corners_px: np.ndarray
    normal: np.ndarray | None = None

    def __post_init__(self):
        self.corners_px = np.asarray(self.corners_px, np.float64).reshape(-1, 2)
        if self.normal is not None:
            n = np.asarray(self.normal, np.float64).ravel()
            self.normal = n / np.linalg.norm(n)


@dataclass
class CameraNeeds:
    """What one camera still needs. ``*_more`` are view counts (0: enough); ``*_kinds`` say which
    kind of view would help most ("tilted", "closer", "near the image edges"); ``ir`` is False
    when the rig delivers no IR image, so depth→colour cannot be refined from board views."""
    camera: str
    lens_views: int
    lens_more: int
    lens_kinds: tuple[str, ...] = ()
    d2c_views: int = 0
    d2c_more: int = DEPTH_TO_COLOR_MIN_VIEWS
    d2c_kinds: tuple[str, ...] = ()
    ir: bool = True
    tilt_spread_deg: float = 0.0
    d2c_tilt_spread_deg: float = 0.0

    @property
    def lens_ready(self) -> bool:
        return self.lens_more == 0

    @property
    def d2c_ready(self) -> bool:
        return self.ir and self.d2c_more == 0

    def text(self) -> str:
        """One line for the operator, e.g. "cam1: needs 4 more views for its lens (tilted) /
        6 more for depth→colour"."""
        def hint(kinds: tuple[str, ...]) -> str:
            return f" ({', '.join(kinds)})" if kinds else ""

        needs = []
        if self.lens_more:
            needs.append(f"{self.lens_more} more view{'s' if self.lens_more != 1 else ''} for its lens"
                         f"{hint(self.lens_kinds)}")
        if self.ir and self.d2c_more:
            needs.append(f"{self.d2c_more} more for depth→colour{hint(self.d2c_kinds)}")
        parts = ["needs " + " / ".join(needs)] if needs else []
        if not self.lens_more:
            parts.append(f"lens: enough ({self.lens_views} views)")
        if not self.ir:
            parts.append("depth→colour: IR not delivered by this rig")
        elif not self.d2c_more:
            parts.append(f"depth→colour: enough ({self.d2c_views} views)")
        return f"{self.camera}: " + "; ".join(parts)


def tilt_spread_deg(normals: Sequence[np.ndarray]) -> float:
    """Largest angle (deg) between two board normals; 0 for fewer than two."""
    n = np.array([np.asarray(v, np.float64) / np.linalg.norm(v) for v in normals if v is not None])
    if len(n) < 2:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(n @ n.T, -1.0, 1.0).min())))


def edge_coverage(corners_px: Sequence[np.ndarray], image_size: tuple[int, int]) -> float:
    """Share of the border cells of a 10 × 10 grid over the image holding at least one corner."""
    w, h = image_size
    occ = np.zeros((_GRID, _GRID), bool)
    for c in corners_px:
        ij = np.floor(np.asarray(c, np.float64).reshape(-1, 2) / [w, h] * _GRID).astype(int)
        ok = np.all((ij >= 0) & (ij < _GRID), axis=1)
        occ[ij[ok, 1], ij[ok, 0]] = True
    ring = np.ones((_GRID, _GRID), bool)
    ring[1:-1, 1:-1] = False
    return float(occ[ring].mean())


def board_span(corners_px: np.ndarray, image_size: tuple[int, int]) -> float:
    """The diagonal of a view's corner bounding box as a share of the image diagonal."""
    c = np.asarray(corners_px, np.float64).reshape(-1, 2)
    if len(c) == 0:
        return 0.0
    return float(np.linalg.norm(np.ptp(c, axis=0)) / np.hypot(*image_size))


def _kinds(views: Sequence[ViewGeometry], image_size, min_spread_deg: float) -> tuple[tuple[str, ...], float]:
    """Which kinds of view the set lacks, and its tilt spread (deg)."""
    if not views:
        return (), 0.0
    spread = tilt_spread_deg([v.normal for v in views])
    kinds = []
    if spread < min_spread_deg:
        kinds.append("tilted")
    if float(np.median([board_span(v.corners_px, image_size) for v in views])) < MIN_BOARD_SPAN:
        kinds.append("closer")
    if edge_coverage([v.corners_px for v in views], image_size) < MIN_EDGE_COVERAGE:
        kinds.append("near the image edges")
    return tuple(kinds), spread


def camera_needs(camera: str, image_size: tuple[int, int], color_views: Sequence[ViewGeometry],
                 covisible_views: Sequence[ViewGeometry] | None, *, min_views_for_intrinsics: int | None = None) -> CameraNeeds:
    """How many more views ``camera`` needs before its colour lens and its depth→colour are refined.

    Parameters
    ----------
    camera : str
        The camera's name.
    image_size : (width, height)
        The colour image size, px.
    color_views : sequence of ViewGeometry
        Its colour board views so far (each with at least the rig's ``min_corners``).
    covisible_views : sequence of ViewGeometry or None
        Its views with the board found in both the IR and the colour image (colour geometry);
        None when the rig delivers no IR image.
    min_views_for_intrinsics : int, optional
        Default: ``calibrate.rig.RigConfig().min_views_for_intrinsics``.
    """
    if min_views_for_intrinsics is None:
        from .rig import RigConfig
        min_views_for_intrinsics = RigConfig().min_views_for_intrinsics
    n = len(color_views)
    lens_kinds, spread = _kinds(color_views, image_size, LENS_MIN_TILT_SPREAD_DEG)
    out = CameraNeeds(camera, n, max(0, min_views_for_intrinsics - n), lens_kinds, tilt_spread_deg=spread)
    if covisible_views is None:
        out.ir, out.d2c_views, out.d2c_more = False, 0, 0
        return out
    m = len(covisible_views)
    d2c_kinds, d2c_spread = _kinds(covisible_views, image_size, DEPTH_TO_COLOR_MIN_TILT_SPREAD_DEG)
    more = max(0, DEPTH_TO_COLOR_MIN_VIEWS - m)
    if d2c_spread < DEPTH_TO_COLOR_MIN_TILT_SPREAD_DEG:
        more = max(more, 1)        # enough views at one orientation still need one tilted away
        if "tilted" not in d2c_kinds:
            d2c_kinds = ("tilted", *d2c_kinds)
    out.d2c_views, out.d2c_more, out.d2c_kinds, out.d2c_tilt_spread_deg = m, more, d2c_kinds, d2c_spread
    return out


def rig_needs(image_sizes: dict[str, tuple[int, int]], color_views: dict[str, Sequence[ViewGeometry]],
              covisible_views: dict[str, Sequence[ViewGeometry]] | None, *,
              min_views_for_intrinsics: int | None = None) -> dict[str, CameraNeeds]:
    """:func:`camera_needs` for every camera of ``image_sizes`` (``covisible_views`` None: no IR)."""
    return {cam: camera_needs(cam, size, color_views.get(cam, ()),
                              None if covisible_views is None else covisible_views.get(cam, ()),
                              min_views_for_intrinsics=min_views_for_intrinsics)
            for cam, size in image_sizes.items()}


def board_normal(object_points: np.ndarray, corners_px: np.ndarray, K: np.ndarray, dist) -> np.ndarray | None:
    """The board's unit normal (its z axis) in the camera frame from one view (IPPE, the planar
    PnP), under the lens known so far; None when the pose cannot be found."""
    T = board_pose(object_points, corners_px, K, dist, flags=cv2.SOLVEPNP_IPPE)
    return None if T is None else T[:3, 2]
