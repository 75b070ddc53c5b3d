"""Which lenses and depth→colour transform make a session's ``rgbd/`` images.

:func:`factory_geometry` is what finalize has always used: the colour lens the session reads
(``open_session(...).cameras``) and the unit's factory depth lens and depth→colour transform.
:func:`calibration_geometry` reads a ``calibration.json`` from ``station-calibrate rig`` and
takes, per camera, its colour lens and ``K_optimal`` and, where it has them, its ``depth``
lens and ``depth_to_color``; what it lacks stays the unit's factory value, and the
:class:`CameraGeometry` says which is which.

A calibration whose colour distortion is all zero was made from the undistorted ``rgbd/``
images: it describes the images the session already has, so the raw colour is undistorted
exactly as before (the colour pixels do not change) and only the ``K`` the images are said to
have, and the depth registered into them, come from the calibration.

Every problem with the file raises :class:`SessionError`, one line naming the file and what is
wrong (the command lines turn it into exit status 2).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibrate.calibration import Calibration, CalibrationError, CameraCalibration, read_calibration
from calibrate.camera import FactoryCalibration, Intrinsics
from capture._io import SessionError
from capture.integrity import check_camera_matrix, check_finite, check_rigid, digest

__all__ = ["CameraGeometry", "factory_geometry", "calibration_geometry", "geometry_digest",
           "UNDISTORTED_K_TOLERANCE"]

#: How far (relative fx/fy, px for cx/cy) a zero-distortion calibration's K may be from the K of
#: the ``rgbd/`` images it claims to describe: a re-estimate of the same images lands well
#: inside this; further off, the calibration was made from other images (or without
#: distortion by mistake) and using it would mislabel every frame.
UNDISTORTED_K_TOLERANCE = (0.02, 20.0)

_DIST_SIZES = (4, 5, 8, 12, 14)        # the coefficient counts OpenCV accepts


@dataclass(frozen=True)
class CameraGeometry:
    """How one camera's raw frames become its ``rgbd/`` images.

    Attributes
    ----------
    lens : Intrinsics
        The raw colour image's lens (with distortion), used to undistort it.
    undistort_to : ndarray (3, 3)
        The K the raw colour is resampled to.
    K_optimal : ndarray (3, 3)
        The K the ``rgbd/`` images have (recorded in finalize.json and camera_pose/), and the
        camera the depth is registered into. Equal to ``undistort_to`` except for a calibration
        made from the undistorted images.
    registration : FactoryCalibration
        Depth lens and depth→colour transform used for registration (``color`` = ``lens``).
    world_to_camera : ndarray (4, 4) or None
    sources : dict
        ``colour``, ``depth``, ``depth_to_color``: the file each came from, or ``"factory"``
        (the unit's values in session.json); with a calibration also its ``depth_source``.
    """
    lens: Intrinsics
    undistort_to: np.ndarray
    K_optimal: np.ndarray
    registration: FactoryCalibration
    world_to_camera: np.ndarray | None
    sources: dict

    @property
    def size(self) -> tuple[int, int]:
        return self.lens.size


def factory_geometry(session) -> dict[str, CameraGeometry]:
    """Finalize's geometry without a calibration: the colour lens the session reads, the
    unit's factory depth lens and depth→colour."""
    out = {}
    for cam in session.camera_names:
        sc = session.cameras[cam]
        factory = session.rig.camera(cam).factory
        out[cam] = CameraGeometry(sc.intrinsics, sc.optimal.K, sc.optimal.K, factory, sc.world_to_camera,
                                  {"colour": sc.source, "depth": "factory", "depth_to_color": "factory"})
    return out


def geometry_digest(geometry: dict[str, CameraGeometry]) -> str:
    """sha256 of the numbers that make the images (lenses, Ks, depth→colour), camera by camera."""
    doc = {cam: {"lens": g.lens.to_dict(), "undistort_to": np.asarray(g.undistort_to).tolist(),
                 "K_optimal": np.asarray(g.K_optimal).tolist(), "depth": g.registration.depth.to_dict(),
                 "depth_to_color": g.registration.depth_to_color.tolist()}
           for cam, g in sorted(geometry.items())}
    return digest(doc)


# --------------------------------------------------------------------------------------------
# reading a calibration.json
# --------------------------------------------------------------------------------------------

def _lens(intr: Intrinsics, path: Path, where: str) -> Intrinsics:
    K = _pinhole(intr.K, path, f"{where}.K", intr.size)
    dist = check_finite(intr.dist, None, f"{path}: {where}.dist").ravel()
    if dist.size not in _DIST_SIZES:
        raise SessionError(f"{path}: {where}.dist has {dist.size} coefficients (OpenCV takes "
                           f"{', '.join(map(str, _DIST_SIZES))})")
    return Intrinsics(intr.width_px, intr.height_px, K, dist)


def _pinhole(value, path: Path, where: str, size_px: tuple[int, int] | None = None) -> np.ndarray:
    return check_camera_matrix(value, size_px, f"{path}: {where}")


def _entries(cal: Calibration, path: Path, session) -> dict[str, CameraCalibration]:
    by_name: dict[str, CameraCalibration] = {}
    for c in cal.cameras:
        if c.name in by_name:
            raise SessionError(f"{path}: camera {c.name!r} appears twice")
        by_name[c.name] = c
    names = list(session.camera_names)
    if sorted(by_name) != sorted(names):
        raise SessionError(f"{path}: calibrates cameras {sorted(by_name)} but the session "
                           f"{session.root} has {names}")
    for cam in names:
        serial, rig_serial = by_name[cam].serial or "", session.rig.camera(cam).serial
        if serial and rig_serial and serial != rig_serial:
            raise SessionError(f"{path}: {cam} is serial {serial!r}, the session's {cam} is {rig_serial!r}")
    return {cam: by_name[cam] for cam in names}


def calibration_geometry(path: str | Path, session, rgbd_now: dict[str, CameraGeometry]
                         ) -> tuple[dict[str, CameraGeometry], list[str]]:
    """Per-camera geometry from the calibration at ``path``, and notes on what it lacked.

    ``rgbd_now`` is how the session's ``rgbd/`` images are made today (the previous
    finalize's geometry, else :func:`factory_geometry`): a calibration made from those
    undistorted images keeps their colour as it is.
    """
    try:
        cal = read_calibration(path)
    except CalibrationError as e:
        raise SessionError(str(e)) from None
    path = Path(cal.where)          # the file, when given its folder
    entries = _entries(cal, path, session)
    out, notes = {}, []
    for cam, c in entries.items():
        where = f"{cam}"
        factory = session.rig.camera(cam).factory
        for key in ("image_size", "dist"):
            if key not in c.key_order:
                raise SessionError(f"{path}: missing key {where}.{key}")
        lens = _lens(c.color, path, where)
        if lens.size != factory.color.size:
            raise SessionError(f"{path}: {cam}'s image_size is {lens.width_px}×{lens.height_px} px but the "
                               f"session recorded {factory.color.width_px}×{factory.color.height_px} px")
        if c.K_optimal is None:
            raise SessionError(f"{path}: missing key {where}.K_optimal")
        K_opt = _pinhole(c.K_optimal, path, f"{where}.K_optimal", lens.size)
        pose = None if c.world_to_camera is None else check_rigid(c.world_to_camera, f"{path}: {where}.world_to_camera")
        # "factory" (the unit's own values, copied) or what measured them: "ir", "planes", …
        source = c.extra.get("depth_source", "factory")
        if not isinstance(source, str) or not source:
            raise SessionError(f"{path}: {where}.depth_source must be a non-empty string, got {source!r}")
        sources = {"colour": str(path), "depth_source": source}
        if "depth" in c.key_order:
            if c.depth is None:
                raise SessionError(f"{path}: {where}.depth is not an object")
            depth = _lens(c.depth, path, f"{where}.depth")
            if depth.size != factory.depth.size:
                raise SessionError(f"{path}: {cam}'s depth.image_size is {depth.width_px}×{depth.height_px} px "
                                   f"but the session recorded {factory.depth.width_px}×{factory.depth.height_px} px")
            sources["depth"] = str(path)
        else:
            depth = factory.depth
            sources["depth"] = "factory"
        if c.depth_to_color is not None:
            d2c = check_rigid(c.depth_to_color, f"{path}: {where}.depth_to_color")
            sources["depth_to_color"] = str(path)
        else:
            d2c = factory.depth_to_color
            sources["depth_to_color"] = "factory"
        lacking = [k for k in ("depth", "depth_to_color") if sources[k] == "factory"]
        if lacking:
            notes.append(f"{cam}: {path} has no {' or '.join(lacking)}: registered with the unit's factory "
                         f"{' and '.join(lacking)} from session.json")
        if not np.any(lens.dist):
            lens, undistort_to = _as_undistorted(cam, lens, K_opt, rgbd_now[cam], path)
            notes.append(f"{cam}: {path} has no colour distortion, so it describes the undistorted rgbd/ "
                         "images: their colour is kept as it is")
        else:
            undistort_to = K_opt
        out[cam] = CameraGeometry(lens, undistort_to, K_opt, FactoryCalibration(lens, depth, d2c), pose, sources)
    return out, notes


def _as_undistorted(cam: str, lens: Intrinsics, K_opt: np.ndarray, now: CameraGeometry, path: Path
                    ) -> tuple[Intrinsics, np.ndarray]:
    """The raw lens and target K that make the images a zero-distortion calibration describes."""
    K_now = np.asarray(now.K_optimal)
    rel_tol, px_tol = UNDISTORTED_K_TOLERANCE
    off_f = max(abs(lens.K[0, 0] / K_now[0, 0] - 1), abs(lens.K[1, 1] / K_now[1, 1] - 1))
    off_c = max(abs(lens.K[0, 2] - K_now[0, 2]), abs(lens.K[1, 2] - K_now[1, 2]))
    if off_f > rel_tol or off_c > px_tol or not np.allclose(K_opt, lens.K, rtol=1e-9, atol=1e-9):
        raise SessionError(
            f"{path}: {cam}'s dist is all zero, so it must describe the undistorted rgbd/ images (K = "
            f"K_optimal ≈ the images' K), but its K is fx {lens.K[0, 0]:.3f} cx {lens.K[0, 2]:.3f} and "
            f"K_optimal fx {K_opt[0, 0]:.3f}, while rgbd/ has fx {K_now[0, 0]:.3f} cx {K_now[0, 2]:.3f} px")
    return now.lens, np.asarray(now.undistort_to)
