"""The calibration file: the typed, versioned record of a rig's cameras and ``calibration.json``.

``station-calibrate rig`` writes it, ``station-align apriltag`` rewrites its poses into the
mesh's frame, ``station-calibrate check --repair`` adds ``valid_from``; finalize, processing,
the live check, the viewer and ``compare`` read it. This module is the one place the file is
parsed and written: everyone else sees a :class:`Calibration`.

The file (``format`` "station-calibration", ``format_version`` 1) holds per camera its colour
lens (``image_size``, ``K``, ``dist``), ``K_optimal`` (the undistorted ``rgbd/`` images'
camera), ``world_to_camera`` (4×4, metres, OpenCV axes) and, from a raw-depth calibration, its
depth lens (``depth``) and ``depth_to_color``; every other key (residuals, σ, pairs, views,
config, ``depth_bias``, ``valid_from``, …) is kept as it was read, in the order it was read, so a
file read and written again has the same keys in the same order. Only ``name`` and ``K`` are
required of a camera: a pose-only document (``K`` and ``world_to_camera``) is a calibration too.

The camera model (:mod:`calibrate.camera`) and this module are what ``capture`` may import
from ``calibrate``; neither imports ``capture`` beyond its file helpers (:mod:`capture._io`).
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calibrate.camera import Intrinsics
from capture._io import _atomic_write_bytes, jsonable, load_json

__all__ = ["CALIBRATION_NAME", "FORMAT", "FORMAT_VERSION", "CalibrationError", "CameraCalibration", "Calibration",
           "read_calibration", "write_calibration", "calibration_from_dict"]

FORMAT = "station-calibration"
FORMAT_VERSION = 1
CALIBRATION_NAME = "calibration.json"

#: The keys a camera entry has as typed fields, in the order the rig writes them.
_TYPED = ("name", "serial", "image_size", "K", "dist", "K_optimal", "world_to_camera", "depth", "depth_to_color")


class CalibrationError(ValueError):
    """A calibration file is unreadable or malformed; the message names the file."""


@dataclass(frozen=True)
class CameraCalibration:
    """One camera of a calibration.

    Attributes
    ----------
    name : str
        ``cam0`` …, the session's camera name.
    K : ndarray of shape (3, 3)
        Colour camera matrix in pixels.
    dist : ndarray of shape (n,)
        Colour distortion in OpenCV order, as many terms as the file gives (0 when absent).
    image_size_px : (width, height) or None
        Colour image size; None in a pose-only document.
    serial : str or None
        Device serial ("" when unknown; None when the file has no ``serial`` key).
    K_optimal : ndarray of shape (3, 3) or None
        Camera matrix of the undistorted colour (``rgbd/``) images.
    world_to_camera : ndarray of shape (4, 4) or None
        World→camera pose, metres, OpenCV axes.
    depth : Intrinsics or None
        The depth camera's lens, when the calibration measured it.
    depth_to_color : ndarray of shape (4, 4) or None
        Depth-camera → colour-camera coordinates, metres.
    extra : dict
        Every other key of the camera's entry, as read (diagnostics, ``depth_source``, ``factory``…).
    """
    name: str
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))
    image_size_px: tuple[int, int] | None = None
    serial: str | None = None
    K_optimal: np.ndarray | None = None
    world_to_camera: np.ndarray | None = None
    depth: Intrinsics | None = None
    depth_to_color: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    key_order: tuple[str, ...] = field(default=(), repr=False, compare=False)
    """The entry's keys in the order they were read (written back in that order)."""

    @property
    def color(self) -> Intrinsics:
        """The colour lens (with distortion); needs ``image_size_px``."""
        if self.image_size_px is None:
            raise CalibrationError(f"{self.name}: the calibration gives no image_size")
        return Intrinsics(*self.image_size_px, self.K, self.dist)

    @property
    def optimal(self) -> Intrinsics:
        """The undistorted ``rgbd/`` images' camera (no distortion)."""
        if self.image_size_px is None or self.K_optimal is None:
            raise CalibrationError(f"{self.name}: the calibration gives no image_size and K_optimal")
        return Intrinsics(*self.image_size_px, self.K_optimal, np.zeros(8))

    def with_pose(self, world_to_camera: np.ndarray) -> "CameraCalibration":
        return replace(self, world_to_camera=np.asarray(world_to_camera, np.float64))

    def to_dict(self) -> dict:
        d: dict = {"name": self.name}
        if self.serial is not None:
            d["serial"] = self.serial
        if self.image_size_px is not None:
            d["image_size"] = [int(v) for v in self.image_size_px]
        d["K"] = self.K.tolist()
        if self.dist.size or "dist" in self.key_order:
            d["dist"] = self.dist.tolist()
        for key in ("K_optimal", "world_to_camera", "depth_to_color"):
            if getattr(self, key) is not None:
                d[key] = getattr(self, key).tolist()
        if self.depth is not None:
            d["depth"] = {"image_size": list(self.depth.size), "K": self.depth.K.tolist(),
                          "dist": self.depth.dist.tolist()}
        d.update(self.extra)
        return _ordered(d, self.key_order)


@dataclass(frozen=True)
class Calibration:
    """A rig's calibration: its cameras and the file's metadata.

    ``metadata`` holds every top-level key but ``cameras`` (``format``, ``format_version``,
    ``date``, ``board``, ``world``, ``source``, ``pairs``, ``valid_from``, …) as read;
    ``where`` names the file it was read from (or "calibration" for one built in memory).
    """
    cameras: tuple[CameraCalibration, ...]
    metadata: dict = field(default_factory=dict)
    where: str = "calibration"
    key_order: tuple[str, ...] = field(default=(), repr=False, compare=False)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def world(self) -> str | None:
        """The frame the poses are in (the world camera's name, or the aligned mesh's)."""
        return self.metadata.get("world")

    @property
    def format_version(self) -> int | None:
        return self.metadata.get("format_version")

    def camera(self, name: str) -> CameraCalibration:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"{self.where}: no camera {name!r} (has {self.names})")

    def poses(self) -> dict[str, np.ndarray]:
        """camera → world→camera (4×4, metres) of the cameras that have one."""
        return {c.name: c.world_to_camera for c in self.cameras if c.world_to_camera is not None}

    def require_poses(self) -> dict[str, np.ndarray]:
        """camera → world→camera of every camera; a :class:`CalibrationError` if one has none."""
        for i, c in enumerate(self.cameras):
            if c.world_to_camera is None:
                raise CalibrationError(f"{self.where}: cameras[{i}] lacks 'world_to_camera'")
        return self.poses()

    def to_dict(self) -> dict:
        d = dict(self.metadata)
        d["cameras"] = [c.to_dict() for c in self.cameras]
        return _ordered(d, self.key_order)


def _ordered(d: dict, order: tuple[str, ...]) -> dict:
    if not order:
        return d
    out = {k: d[k] for k in order if k in d}
    out.update((k, v) for k, v in d.items() if k not in out)
    return out


def _matrix(value, shape: tuple[int, int], where: str, key: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: {key} is not an array of numbers") from None
    if a.shape != shape:
        raise CalibrationError(f"{where}: {key} must be {shape[0]}×{shape[1]}, got shape {a.shape}")
    return a


def _size(value, where: str, key: str) -> tuple[int, int]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)):
        raise CalibrationError(f"{where}: {key} must be [width, height] in pixels, got {value!r}")
    return int(value[0]), int(value[1])


def _vector(value, where: str, key: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: {key} is not an array of numbers") from None


def _camera(c, where: str, i: int) -> CameraCalibration:
    for key in ("name", "K"):
        if not isinstance(c, dict) or key not in c:
            raise CalibrationError(f"{where}: cameras[{i}] lacks {key!r}")
    at = f"{where}: cameras[{i}] ({c['name']})"
    depth = None
    if isinstance(c.get("depth"), dict):
        dd = c["depth"]
        depth = Intrinsics(*_size(dd.get("image_size"), at, "depth.image_size"),
                           _matrix(dd.get("K"), (3, 3), at, "depth.K"), _vector(dd.get("dist", []), at, "depth.dist"))
    opt = {k: (None if c.get(k) is None else _matrix(c[k], shape, at, k))
           for k, shape in (("K_optimal", (3, 3)), ("world_to_camera", (4, 4)), ("depth_to_color", (4, 4)))}
    extra = {k: v for k, v in c.items() if k not in _TYPED or (k == "depth" and depth is None)}
    return CameraCalibration(
        name=str(c["name"]), K=_matrix(c["K"], (3, 3), at, "K"), dist=_vector(c.get("dist", []), at, "dist"),
        image_size_px=None if c.get("image_size") is None else _size(c["image_size"], at, "image_size"),
        serial=None if "serial" not in c else str(c["serial"] or ""), depth=depth, extra=extra,
        key_order=tuple(c), **opt)


def calibration_from_dict(doc, where: str = "calibration") -> Calibration:
    """A :class:`Calibration` from a parsed ``calibration.json``; ``where`` names it in errors.

    Checks what every reader needs: a non-empty ``cameras`` list whose entries have a ``name``
    and a 3×3 ``K``, and 4×4 poses and 3×3 ``K_optimal`` where given. Readers with stricter
    needs (finalize: plausible lenses, rigid transforms) check the record further.
    """
    cams = doc.get("cameras") if isinstance(doc, Mapping) else None
    if not isinstance(cams, list) or not cams:
        raise CalibrationError(f"{where}: no 'cameras' list")
    version = doc.get("format_version")
    if isinstance(version, int) and version > FORMAT_VERSION:
        raise CalibrationError(f"{where}: format_version {version} is newer than this station reads "
                               f"({FORMAT_VERSION})")
    cameras = tuple(_camera(c, where, i) for i, c in enumerate(cams))
    return Calibration(cameras, {k: v for k, v in doc.items() if k != "cameras"}, where, tuple(doc))


def read_calibration(source) -> Calibration:
    """The calibration at ``source``: a ``calibration.json`` path, its folder, a parsed
    document (dict) or a :class:`Calibration` (passed through)."""
    if isinstance(source, Calibration):
        return source
    if isinstance(source, Mapping):
        return calibration_from_dict(dict(source))
    path = Path(source)
    if path.is_dir():
        path = path / CALIBRATION_NAME
    try:
        doc = load_json(path)
    except ValueError as e:
        raise CalibrationError(str(e)) from None
    return calibration_from_dict(doc, str(path))


def write_calibration(path, cal: Calibration | Mapping) -> Path:
    """Write ``cal`` to ``path`` (a file, or a folder that gets ``calibration.json``) atomically;
    non-finite numbers are written as null (JSON has no NaN)."""
    path = Path(path)
    if path.is_dir():
        path = path / CALIBRATION_NAME
    doc = cal.to_dict() if isinstance(cal, Calibration) else dict(cal)
    _atomic_write_bytes(path, (json.dumps(jsonable(doc), indent=2) + "\n").encode("utf-8"), fsync=False)
    return path
