"""The rig calibration's records: its configuration and what it found (:func:`~calibrate.rig.calibrate_rig`)."""
from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field

import numpy as np

from calibrate.camera import Intrinsics, invert_pose

#: Per camera: frame id → (ids of shape (N,), corners of shape (N, 2) in distorted pixels).
Observations = Mapping[str, Mapping[Hashable, tuple[np.ndarray, np.ndarray]]]


@dataclass(frozen=True)
class RigConfig:
    """How :func:`calibrate_rig` works; every field is written next to its output."""
    min_corners: int = 6
    """A view needs at least this many corners (spanning two dimensions) to be used."""
    max_view_rms_px: float = 2.0
    """Views whose PnP RMS (after dropping gross corners) exceeds this are rejected."""
    corner_outlier_px: float = 5.0
    """After PnP a corner farther than max(this, 6 × the view's median) is dropped as gross."""
    min_covisible_frames: int = 3
    """A pair is estimated when both cameras have accepted views of this many board instants."""
    refine_intrinsics: bool | None = None
    """Refine fx, fy, cx, cy and distortion: True, False, or None = per camera when it has at
    least ``min_views_for_intrinsics`` accepted views."""
    min_views_for_intrinsics: int = 10
    refine_distortion: str | tuple = "radial"
    """Which distortion terms to refine with the intrinsics, among those given: 'radial'
    (k1, k2, k3; k2 and k3 dropped again for a camera whose refined lens leaves the given one by
    more than :data:`EDGE_GUARD_PX` at the image's edge), 'all', 'none', or a tuple of indices in
    OpenCV order (0 = k1 … 7 = k6).
    Measured on the synthetic rig: refining p1, p2 with the rig lets them trade against cx, cy
    and so against each camera's rotation (pose σ ×2–3, errors to 0.3°), and the rational
    denominators k4–k6 nearly cancel k1–k3 (5–10× the evaluations for the same answer); both
    stay as the intrinsics stage found them."""
    robust_loss: str = "cauchy"
    """scipy loss of the joint refinement ('soft_l1', 'huber', 'cauchy', 'linear'). Cauchy
    bounds the pull of a corner that is several scales off (a misdetection in an oblique view);
    soft-L1 gave the same poses on the held-out rig (docs/accuracy.md) but grows without bound."""
    robust_scale: float = 2.5
    """f_scale = this × the median corner residual (px) of the current solution."""
    min_robust_scale_px: float = 0.02
    """Floor of f_scale (noise-free data)."""
    solver: str = "auto"
    """'auto' = 'sparse': the analytic sparse Jacobian, ``tr_solver='lsmr'``, in Schur-whitened
    variables; 'dense': ``tr_solver='exact'`` (an SVD per iteration). Measured on the 4-camera
    rig: same answer, sparse 6–18× faster (docs/accuracy.md). 'sparse_raw' and 'sparse_block'
    are the unwhitened and block-whitened LSMR variants, kept for that measurement."""
    max_nfev: int = 200
    """Evaluation budget of each robust-scale round of the joint refinement."""
    reference: str | None = None
    """The camera whose frame is the world (default: the first camera)."""
    select_distortion: bool = True
    """Per camera with a 4- or 5-term lens and its distortion refined: also fit the 8-term
    rational model and keep it when the camera's residuals call for it (BIC) or the polynomial
    folds over inside the image (:func:`_select_rational`)."""
    weight_views: bool = True
    """Weigh each view by its own robust corner noise (far boards are noisier than close ones)
    in the joint refinement; False: every corner alike, one loss scale."""
    uncertainty: str = "sandwich"
    """How the reported σ are computed: 'sandwich' (cluster-robust by view, robust weights, board
    poses marginalised: :func:`_camera_covariance_sandwich`) or 'gauss' (σ²(JᵀJ)⁻¹ with one σ
    from the median residual, which trusts every corner to be independent and alike)."""

    def __post_init__(self):
        if self.solver not in ("auto", "dense", "sparse", "sparse_block", "sparse_raw"):
            raise ValueError(f"RigConfig.solver must be 'auto', 'sparse' or 'dense', got {self.solver!r}")
        if self.robust_loss not in ("soft_l1", "huber", "cauchy", "linear", "arctan"):
            raise ValueError(f"RigConfig.robust_loss {self.robust_loss!r} is not a scipy least_squares loss")
        if self.min_corners < 4:
            raise ValueError("RigConfig.min_corners must be at least 4 (PnP needs four points)")
        if self.min_covisible_frames < 1:
            raise ValueError("RigConfig.min_covisible_frames must be at least 1")
        _free_distortion(self.refine_distortion, 8)          # validates the spec
        if self.uncertainty not in ("sandwich", "gauss"):
            raise ValueError(f"RigConfig.uncertainty must be 'sandwich' or 'gauss', got {self.uncertainty!r}")

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class ViewError:
    """Reprojection error of one camera's view of one board instant after refinement (px)."""
    camera: str
    frame: Hashable
    rms_px: float
    max_px: float
    n_corners: int


@dataclass
class RigCamera:
    name: str
    intrinsics: Intrinsics
    """Refined lens (or the given one when not refined), image scale."""
    initial_intrinsics: Intrinsics
    world_to_camera: np.ndarray
    """(4, 4) world→camera, metres."""
    rms_px: float
    n_views: int
    n_corners: int
    intrinsics_refined: bool
    rotation_std_deg: float
    """1-σ rotation uncertainty of the pose from the Jacobian (0 for the world camera)."""
    translation_std_mm: float
    """1-σ uncertainty of the camera centre (norm of the 3 axes' σ)."""
    rejected_views: dict = field(default_factory=dict)
    """frame → why the view was not used."""
    intrinsics_std: dict = field(default_factory=dict)
    """1-σ of fx, fy, cx, cy (px) from the Jacobian when refined."""
    dropped_corners: int = 0
    """Gross corner outliers dropped after PnP."""

    @property
    def K(self) -> np.ndarray:
        return self.intrinsics.K

    @property
    def dist(self) -> np.ndarray:
        return self.intrinsics.dist

    @property
    def image_size(self) -> tuple[int, int]:
        return self.intrinsics.size


@dataclass
class RigPair:
    """The independently estimated relative pose of a pair (intrinsics fixed)."""
    a: str
    b: str
    b_to_a: np.ndarray
    """(4, 4) camera b → camera a, metres."""
    rms_px: float
    n_frames: int
    in_tree: bool = False


@dataclass
class LoopClosure:
    """The pairwise relative poses composed around a cycle of cameras (ideally the identity)."""
    cameras: tuple[str, ...]
    rotation_deg: float
    translation_mm: float


@dataclass
class RigCalibration:
    """What :func:`calibrate_rig` found. ``world`` names the camera whose frame is the world."""
    world: str
    cameras: list[RigCamera]
    pairs: list[RigPair]
    unlinked_pairs: list[dict]
    """Pairs not estimated: {a, b, n_frames} with fewer co-visible frames than required."""
    rms_px: float
    """RMS corner reprojection error over every corner used (px)."""
    loop_closures: list[LoopClosure]
    view_errors: list[ViewError]
    board_to_world: dict
    """frame → (4, 4) world←board pose."""
    solver: dict
    config: RigConfig
    initial_world_to_camera: dict = field(default_factory=dict)
    """camera → (4, 4) pose from the pose tree, before the joint refinement."""
    corners_px: dict = field(default_factory=dict)
    """camera → (N, 2) every corner used (distorted pixels): the coverage plots' data."""

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> RigCamera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r} in this calibration (have {self.names})")

    @property
    def world_to_camera(self) -> dict[str, np.ndarray]:
        return {c.name: c.world_to_camera for c in self.cameras}

    def b_to_a(self, a: str, b: str) -> np.ndarray:
        """(4, 4) camera b → camera a from the refined poses."""
        return self.camera(a).world_to_camera @ invert_pose(self.camera(b).world_to_camera)

    def board_to_camera(self, name: str, frame: Hashable) -> np.ndarray:
        """(4, 4) board → camera ``name`` at board instant ``frame`` (refined)."""
        if frame not in self.board_to_world:
            raise KeyError(f"no board pose for frame {frame!r}")
        return self.camera(name).world_to_camera @ self.board_to_world[frame]

    @property
    def loop_closure_rotation_deg(self) -> float | None:
        return max((c.rotation_deg for c in self.loop_closures), default=None)

    @property
    def loop_closure_translation_mm(self) -> float | None:
        return max((c.translation_mm for c in self.loop_closures), default=None)


def _free_distortion(spec, n_given: int) -> list[int]:
    if spec == "all":
        idx = range(8)
    elif spec == "radial":
        idx = (0, 1, 4)
    elif spec == "none":
        idx = ()
    elif isinstance(spec, (tuple, list)) and all(isinstance(i, (int, np.integer)) and 0 <= i < 8 for i in spec):
        idx = spec
    else:
        raise ValueError(f"RigConfig.refine_distortion must be 'all', 'radial', 'none' or a tuple of indices "
                         f"0…7, got {spec!r}")
    return sorted({int(i) for i in idx if i < n_given})
