"""A simulated Azure Kinect: lens models, rig placement and the sensors' imperfections.

Nominal parameters are those of a real unit's factory calibration
(``../shared/data/real/azure_kinect/calibration.json``) converted to the 1080p colour and
NFOV-unbinned depth modes; each simulated unit varies around them.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibrate.camera import invert_pose, look_at, optimal_intrinsics, pixel_rays
from capture.device import CameraInfo, Role, depth_delays_usec
from calibrate.camera import FactoryCalibration, Intrinsics

from .scene import CAPTURE_CENTER_M

__all__ = ["SimCamera", "DepthModel", "IRModel", "make_rig", "color_sensor", "depth_sensor", "ir_sensor",
           "factory_report",
           "FACTORY_ERRORS", "NOMINAL_COLOR", "NOMINAL_DEPTH", "NOMINAL_DEPTH_TO_COLOR", "DEPTH_RANGE_M"]

NOMINAL_COLOR = Intrinsics(1920, 1080, np.array([[917.7, 0, 959.2], [0, 917.9, 549.5], [0, 0, 1]]),
                           np.array([0.330, -2.489, -1.62e-4, -1.29e-4, 1.454, 0.209, -2.303, 1.375]))
NOMINAL_DEPTH = Intrinsics(640, 576, np.array([[504.6, 0, 332.8], [0, 504.7, 304.8], [0, 0, 1]]),
                           np.array([0.548, -0.021, 2.06e-5, -7.2e-5, -0.00265, 0.8897, 0.0861, -0.0139]))
NOMINAL_DEPTH_TO_COLOR = np.array([
    [0.9999992, 0.0011818, -0.0004481, -0.0320834],
    [-0.0011388, 0.9962806, 0.0861603, -0.0022054],
    [0.0005483, -0.0861598, 0.9962812, 0.0038837],
    [0, 0, 0, 1.0]])
NOMINAL_DEPTH_TO_COLOR[:3, :3] = Rotation.from_matrix(NOMINAL_DEPTH_TO_COLOR[:3, :3]).as_matrix()  # re-orthonormalise

#: NFOV unbinned operating range as the station models it (outside: no measurement).
DEPTH_RANGE_M = (0.5, 5.46)


@dataclass(frozen=True)
class DepthModel:
    """How a unit's depth departs from the truth: z_measured = scale·z + offset + noise."""
    scale: float = 1.0
    offset_mm: float = 0.0
    noise_base_mm: float = 1.0
    noise_per_m2_mm: float = 0.8          # σ grows with the square of distance
    min_cos_incidence: float = 0.12       # grazing beyond ~83°: no return
    min_albedo: float = 0.06              # dark surfaces absorb the IR
    flying_pixel_rate: float = 0.5        # share of depth-edge pixels that get a mixed depth

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class IRModel:
    """The depth camera's active-IR image: the illuminator sits beside the lens, so a surface
    of IR albedo a at range r, lit at incidence θ, gives ``gain·a·|cos θ|/r² + ambient·a``
    counts, plus shot noise (``dn_per_electron``) and read noise, rounded, saturating at 65535.

    The gain is set from the real NFOV recording in ../shared/data/real/azure_kinect: its IR
    counts × z² are 450–800 (median per 0.5 m depth band, mixed room surfaces at 0.5–2.5 m),
    i.e. ~1500 for a white surface head-on at 1 m.
    """
    gain_dn_m2: float = 1500.0
    ambient_dn: float = 6.0
    dn_per_electron: float = 1.0
    read_noise_dn: float = 3.0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class SimCamera:
    """One simulated unit. ``truth`` is its real lenses and depth→colour (what the images are
    rendered with); ``info.factory`` is what the unit reports, off by the factory's error."""
    info: CameraInfo
    world_to_color: np.ndarray
    depth_model: DepthModel = field(default_factory=DepthModel)
    truth: FactoryCalibration | None = None
    ir_model: IRModel = field(default_factory=IRModel)

    def __post_init__(self):
        if self.truth is None:
            self.truth = self.info.factory

    @property
    def world_to_depth(self) -> np.ndarray:
        return invert_pose(self.truth.depth_to_color) @ self.world_to_color

    @property
    def K_optimal(self) -> np.ndarray:
        """The undistorted colour camera finalize makes from the *reported* calibration."""
        c = self.info.factory.color
        return optimal_intrinsics(c.K, c.dist, c.width_px, c.height_px)

    @property
    def K_optimal_true(self) -> np.ndarray:
        c = self.truth.color
        return optimal_intrinsics(c.K, c.dist, c.width_px, c.height_px)


#: ``--factory-error`` levels: how far a unit's reported calibration is from its true one.
FACTORY_ERRORS = ("none", "typical", "bad")
#: typical: 1-σ of the reported colour and depth lens (focal, relative; principal point, px;
#: distortion, relative to the distortion's own displacement) and of depth→colour (rotation °,
#: translation mm, magnitudes).
TYPICAL_FOCAL_REL = 0.002
TYPICAL_CENTRE_PX = 1.5
TYPICAL_DISTORTION_REL = 0.02
TYPICAL_D2C_DEG = 0.1
TYPICAL_D2C_MM = 2.0
#: bad: one unit of the rig (drawn from the seed) is this far off.
BAD_FOCAL_REL = 0.006
BAD_D2C_DEG = 0.5
BAD_D2C_MM = 10.0


def _random_direction(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _perturb_distortion(intr: Intrinsics, rel: float, rng) -> np.ndarray:
    """A lens whose distortion displacement is off by a few % of itself.

    The rational model's coefficients nearly cancel each other (k1–k3 against k4–k6): 2 %
    independent errors on each move the colour image's corners by hundreds of pixels, which no
    factory ships. A real factory error is a small error in the displacement field, so the
    displacement is scaled by (1 + a + b·r²) and the numerator terms k1, k2, k3 and p1, p2 refit
    to it, denominators kept.
    """
    w, h = intr.size
    u, v = np.meshgrid(np.linspace(0, w - 1, 33), np.linspace(0, h - 1, 25))
    px = np.c_[u.ravel(), v.ravel()]
    d = intr.dist
    xy = cv2.undistortPoints(px.reshape(-1, 1, 2), intr.K, d).reshape(-1, 2)
    X = np.c_[xy, np.ones(len(xy))]
    K0 = np.eye(3)
    dist_xy = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K0, d)[0].reshape(-1, 2)
    r2 = np.sum(xy ** 2, axis=1, keepdims=True)
    a, b = rng.normal(0, rel, 2)
    target = xy + (dist_xy - xy) * (1 + a + b * r2 / max(float(r2.max()), 1e-9))
    free = [0, 1, 4]

    def residual(p):
        dd = d.copy()
        dd[free] = p
        return (cv2.projectPoints(X, np.zeros(3), np.zeros(3), K0, dd)[0].reshape(-1, 2) - target).ravel()

    sol = least_squares(residual, d[free], method="lm")   # 825 points, 3 unknowns: milliseconds
    out = d.copy()
    out[free] = sol.x
    out[2:4] = d[2:4] * (1 + rng.normal(0, rel, 2))
    return out


def _perturb_lens(intr: Intrinsics, rng, focal_rel: float, centre_px: float, dist_rel: float) -> Intrinsics:
    K = intr.K.copy()
    K[0, 0] *= 1 + rng.normal(0, focal_rel)
    K[1, 1] *= 1 + rng.normal(0, focal_rel)
    K[0, 2] += rng.normal(0, centre_px)
    K[1, 2] += rng.normal(0, centre_px)
    return Intrinsics(intr.width_px, intr.height_px, K, _perturb_distortion(intr, dist_rel, rng))


def factory_report(truth: FactoryCalibration, level: str, rng, *, bad: bool = False) -> FactoryCalibration:
    """What a unit whose true calibration is ``truth`` reports as its factory calibration.

    ``level`` is one of :data:`FACTORY_ERRORS`; ``bad`` marks the rig's one bad unit under
    ``level="bad"`` (the others of that rig are typical).
    """
    if level not in FACTORY_ERRORS:
        raise ValueError(f"factory error must be one of {', '.join(FACTORY_ERRORS)}, got {level!r}")
    if level == "none":
        return truth
    color = _perturb_lens(truth.color, rng, TYPICAL_FOCAL_REL, TYPICAL_CENTRE_PX, TYPICAL_DISTORTION_REL)
    depth = _perturb_lens(truth.depth, rng, TYPICAL_FOCAL_REL, TYPICAL_CENTRE_PX, TYPICAL_DISTORTION_REL)
    if bad:
        # exactly the stated size, in a direction from the seed
        K = color.K.copy()
        K[0, 0] = truth.color.K[0, 0] * (1 + BAD_FOCAL_REL * rng.choice([-1.0, 1.0]))
        color = Intrinsics(color.width_px, color.height_px, K, color.dist)
        rot = np.deg2rad(BAD_D2C_DEG) * _random_direction(rng)
        trans = BAD_D2C_MM * 1e-3 * _random_direction(rng)
    else:
        # per axis σ/√3: the magnitudes' RMS is the stated σ
        rot = rng.normal(0, np.deg2rad(TYPICAL_D2C_DEG) / np.sqrt(3), 3)
        trans = rng.normal(0, TYPICAL_D2C_MM * 1e-3 / np.sqrt(3), 3)
    d2c = truth.depth_to_color.copy()
    d2c[:3, :3] = Rotation.from_rotvec(rot).as_matrix() @ d2c[:3, :3]
    d2c[:3, 3] += trans
    return FactoryCalibration(color, depth, d2c)


def _vary(intr: Intrinsics, rng, f_rel=0.008, c_px=6.0, k1=0.003, p=2e-5) -> Intrinsics:
    """A unit of the same model. The rational coefficients nearly cancel each other, so
    varying them independently would make lenses no factory ships; k1 and the tangential
    terms carry the unit-to-unit variation instead."""
    K = intr.K.copy()
    K[0, 0] *= 1 + rng.normal(0, f_rel)
    K[1, 1] = K[0, 0] * (1 + rng.normal(0, 5e-4))
    K[0, 2] += rng.normal(0, c_px)
    K[1, 2] += rng.normal(0, c_px)
    d = intr.dist.copy()
    d[0] += rng.normal(0, k1)
    d[2:4] += rng.normal(0, p, 2)
    return Intrinsics(intr.width_px, intr.height_px, K, d)


def make_rig(seed: int = 0, n_cameras: int = 4, *, radius_m: tuple[float, float] = (2.3, 3.0),
             height_m: float = 1.7, depth_delay_step_usec: int = 160, factory_error: str = "typical") -> list[SimCamera]:
    """Four Kinects on tripods near the room's corners, facing the capture volume's centre.

    Each unit's true lenses and placement depend on the seed alone; ``factory_error`` (see
    :func:`factory_report`) only changes what the units report, from its own random stream.
    """
    if factory_error not in FACTORY_ERRORS:
        raise ValueError(f"factory error must be one of {', '.join(FACTORY_ERRORS)}, got {factory_error!r}")
    rng = np.random.default_rng(10_000 + seed)
    frng = np.random.default_rng([10_000 + seed, 7])
    bad_unit = int(frng.integers(n_cameras)) if factory_error == "bad" else -1
    delays = depth_delays_usec(n_cameras, depth_delay_step_usec)
    cams = []
    for i in range(n_cameras):
        ang = np.deg2rad(225 + 360 * i / n_cameras) + rng.normal(0, 0.05)
        eye = np.array([radius_m[0] * np.sqrt(2) * np.cos(ang), radius_m[1] * np.sqrt(2) * np.sin(ang), height_m])
        eye[:2] = np.clip(eye[:2], [-radius_m[0], -radius_m[1]], [radius_m[0], radius_m[1]])
        eye[2] += rng.normal(0, 0.05)
        target = CAPTURE_CENTER_M + rng.normal(0, 0.1, 3)
        pose = look_at(eye, target)
        roll = Rotation.from_euler("z", rng.normal(0, 1.0), degrees=True).as_matrix()
        pose[:3] = roll @ pose[:3]
        d2c = NOMINAL_DEPTH_TO_COLOR.copy()
        d2c[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.deg2rad(0.1), 3)).as_matrix() @ d2c[:3, :3]
        d2c[:3, 3] += rng.normal(0, 0.001, 3)
        truth = FactoryCalibration(_vary(NOMINAL_COLOR, rng), _vary(NOMINAL_DEPTH, rng, c_px=3.0), d2c)
        reported = factory_report(truth, factory_error, frng, bad=i == bad_unit)
        info = CameraInfo(name=f"cam{i}", serial=f"{int(rng.integers(10**11, 10**12)):012d}",
                          role=Role.MASTER if i == 0 else Role.SUBORDINATE, factory=reported,
                          depth_delay_off_color_usec=delays[i], subordinate_delay_off_master_usec=0)
        model = DepthModel(scale=float(1 + rng.normal(0, 0.002)), offset_mm=float(rng.normal(0, 3.0)))
        cams.append(SimCamera(info, pose, model, truth))
    return cams


def camera_rays(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Flattened z = 1 rays (H·W, 3) float32 of a lens and their validity (cached per lens)."""
    return _camera_rays(intr.width_px, intr.height_px, tuple(intr.K.ravel()), tuple(intr.dist))


@lru_cache(maxsize=16)
def _camera_rays(w: int, h: int, K: tuple, dist: tuple) -> tuple[np.ndarray, np.ndarray]:
    rays, valid = pixel_rays(np.array(K).reshape(3, 3), np.array(dist), w, h)
    rays = rays.reshape(-1, 3).astype(np.float32)
    rays.flags.writeable = False        # shared by every caller
    return rays, valid.ravel()


def color_sensor(linear_rgb: np.ndarray, rng: np.random.Generator, *, noise_dn: float = 1.5,
                 jpeg_quality: int = 92) -> bytes:
    """Linear colour (H, W, 3) in [0, 1] → the camera's MJPEG frame (JPEG bytes, BGR order)."""
    srgb = np.power(np.clip(linear_rgb, 0, 1), 1 / 2.2) * 255.0
    srgb += rng.normal(0, noise_dn, srgb.shape).astype(np.float32)
    bgr = np.clip(srgb, 0, 255).astype(np.uint8)[..., ::-1]
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(bgr), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def depth_sensor(z_true_m: np.ndarray, cos_incidence: np.ndarray, albedo: np.ndarray,
                 model: DepthModel, rng: np.random.Generator) -> np.ndarray:
    """True z-depth (H, W) in metres (inf = no surface) → what the depth camera reports, uint16 mm.

    No measurement outside :data:`DEPTH_RANGE_M`, at grazing incidence or on dark
    surfaces; noise grows with distance; pixels on depth edges are mixed between the near
    and far surface (flying pixels), as time-of-flight sensors do.
    """
    z = z_true_m.astype(np.float64)
    finite = np.isfinite(z)
    zf = np.where(finite, z, 100.0)
    lo = cv2.erode(zf.astype(np.float32), np.ones((3, 3), np.uint8))
    hi = cv2.dilate(zf.astype(np.float32), np.ones((3, 3), np.uint8))
    edge = (hi - lo) > 0.08
    fly = edge & (rng.random(z.shape) < model.flying_pixel_rate)
    mix = rng.random(z.shape)
    zf = np.where(fly, lo + mix * np.minimum(hi - lo, 1.0), zf)
    sigma_m = (model.noise_base_mm + model.noise_per_m2_mm * zf ** 2) * 1e-3
    meas = model.scale * zf + model.offset_mm * 1e-3 + rng.normal(0, 1, z.shape) * sigma_m
    valid = finite & (zf >= DEPTH_RANGE_M[0]) & (zf <= DEPTH_RANGE_M[1])
    valid &= np.abs(cos_incidence) >= model.min_cos_incidence
    valid &= albedo >= model.min_albedo
    out = np.where(valid, np.round(meas * 1e3), 0)
    return np.clip(out, 0, 65535).astype(np.uint16)


def ir_sensor(range_m: np.ndarray, cos_incidence: np.ndarray, albedo: np.ndarray, model: IRModel,
              rng: np.random.Generator, lit: np.ndarray | None = None) -> np.ndarray:
    """Range along each pixel's ray (H, W) in metres, incidence cosine and IR albedo → the depth
    camera's IR image, uint16 counts (see :class:`IRModel`).

    ``lit`` (H, W) bool marks pixels that see a surface; the others (no hit, or outside the
    lens's valid field) read 0, as the real sensor's corners outside its illumination do.
    Noise is drawn after the signal, so it is the only use of ``rng``.
    """
    # float32 throughout: counts need 1 part in 65536, and the image is made for every frame.
    r = np.asarray(range_m, np.float32)
    ok = np.isfinite(r) & (r > 0)
    if lit is not None:
        ok &= np.asarray(lit, bool)
    a = np.clip(np.asarray(albedo, np.float32), 0, 1)
    r2 = np.square(np.where(ok, r, np.float32(1)))
    signal = a * (np.float32(model.gain_dn_m2) * np.abs(np.asarray(cos_incidence, np.float32)) / r2
                  + np.float32(model.ambient_dn))
    signal[~ok] = 0
    sigma = np.sqrt(signal * np.float32(model.dn_per_electron) + np.float32(model.read_noise_dn ** 2))
    counts = signal + sigma * rng.standard_normal(signal.shape, dtype=np.float32)
    counts[~ok] = 0
    return np.clip(np.rint(counts), 0, 65535).astype(np.uint16)
