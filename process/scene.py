"""A session (ours or a published SceneHub4D scene) opened for processing: per frame, each
camera's undistorted colour, registered depth, intrinsics and world→camera pose.

Poses come from ``calibration`` (a calibration.json, e.g. the one ``station-align`` writes in
the mesh's frame) when given, else from the session's own calibration (its calibration.json,
its ``camera_pose/`` files, or ``camera_pose`` / ``scene`` as :func:`capture.session.open_session`
takes them). Intrinsics are those the ``rgbd/`` images were made with.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["View", "Scene", "open_scene", "parse_frames", "ProcessError"]


class ProcessError(ValueError):
    """Bad input to processing (one line, names the file or the option)."""


@dataclass
class View:
    """One camera at one frame: ``color`` (H, W, 3) uint8 BGR, ``depth_mm`` (H, W) uint16
    registered to it (0 = none), ``K`` its intrinsics (no distortion), ``world_to_camera`` 4×4 m."""
    camera: str
    frame: int
    color: np.ndarray
    depth_mm: np.ndarray
    K: np.ndarray
    world_to_camera: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        h, w = self.depth_mm.shape
        return w, h


@dataclass
class Scene:
    """What processing needs of a session (picklable: workers and Dask tasks reopen nothing but
    the images)."""
    root: Path
    name: str
    scene: str
    cameras: list[str]
    frames: list[int]
    K: dict[str, np.ndarray]
    world_to_camera: dict[str, np.ndarray]
    camera_frames: dict[str, set[int]]
    pose_source: str
    depth_bias: dict[str, tuple[float, float]]
    """Per camera (scale, offset_mm) of ``z_measured = scale · z_true + offset``, removed from
    every depth image read: the calibration's ``depth_bias`` (empty when it has none)."""
    pose_changes: list = field(default_factory=list)
    """The calibration's ``valid_from`` entries (``station-calibrate check --repair``): a camera
    knocked at a frameset has another pose from there on."""

    def pose_at(self, camera: str, n: int) -> np.ndarray:
        """World→camera of ``camera`` at frame ``n``."""
        return poses_valid_at({"valid_from": self.pose_changes}, n).get(camera, self.world_to_camera[camera])

    def view(self, camera: str, n: int) -> View:
        """Camera ``camera`` at frame ``n``; a :class:`ProcessError` says why it is unusable."""
        import cv2
        from capture.session import depth_relpath, rgb_relpath
        if n not in self.camera_frames[camera]:
            raise ProcessError(f"{camera} frame {n}: no rgb image for this frame")
        color = cv2.imread(str(self.root / rgb_relpath(camera, n)), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(self.root / depth_relpath(camera, n)), cv2.IMREAD_UNCHANGED)
        if color is None:
            raise ProcessError(f"{self.root / rgb_relpath(camera, n)} cannot be read")
        if depth is None or depth.dtype != np.uint16 or depth.shape != color.shape[:2]:
            raise ProcessError(f"{self.root / depth_relpath(camera, n)} is missing or not uint16 of the colour's size")
        if camera in self.depth_bias:
            from calibrate.depth_bias import apply_depth_bias
            depth = apply_depth_bias(depth, *self.depth_bias[camera])
        return View(camera, n, color, depth, self.K[camera], self.pose_at(camera, n))

    def views(self, n: int) -> tuple[list[View], dict[str, str]]:
        """The views of frame ``n``, and the cameras missing from it with why."""
        views, missing = [], {}
        for cam in self.cameras:
            try:
                views.append(self.view(cam, n))
            except ProcessError as e:
                missing[cam] = str(e).removeprefix(f"{cam} frame {n}: ")
        return views, missing


def poses_valid_at(calibration: dict, n: int) -> dict:
    """World→camera of the cameras a calibration re-posed by frame ``n``: each ``valid_from``
    entry (``station-calibrate check --repair``) holds from its frameset on, the latest one
    winning."""
    out = {}
    for e in sorted(calibration.get("valid_from") or [], key=lambda e: e["frameset"]):
        if n >= e["frameset"]:
            out[e["camera"]] = np.asarray(e["world_to_camera"], np.float64)
    return out


def _scene_name(session) -> str:
    if session.manifest is not None and session.manifest.get("scene"):
        return str(session.manifest["scene"])
    if session.scene:
        return session.scene
    m = re.match(r"(.+?)_scene\d+", session.root.name)
    return m.group(1) if m else session.root.name


def open_scene(path: str | os.PathLike, *, calibration: str | os.PathLike | None = None,
               camera_pose: str | os.PathLike | None = None, scene: str | None = None,
               depth_bias: bool = True) -> Scene:
    """Open a session for processing; a :class:`ProcessError` says what is missing. With
    ``depth_bias`` the calibration's per-camera depth bias (``station-calibrate rig`` measures
    it) is removed from the depth."""
    from capture.session import SessionError, open_session
    try:
        s = open_session(path, camera_pose_dir=camera_pose, scene=scene)
        K = s.rgbd_intrinsics()
    except SessionError as e:
        raise ProcessError(str(e)) from None
    from calibrate.calibration import read_calibration
    cal = None
    if calibration is not None:
        cal = read_calibration(calibration)
        poses = cal.require_poses()
        source = cal.where
    else:
        poses = {c: s.cameras[c].world_to_camera for c in s.camera_names if s.cameras[c].world_to_camera is not None}
        source = next((s.cameras[c].source for c in s.camera_names), "")
        if source.endswith("calibration.json"):
            cal = read_calibration(source)
    lacking = [c for c in s.camera_names if c not in poses]
    if lacking:
        raise ProcessError(f"{calibration or s.root}: no world_to_camera for {lacking} (calibrate the rig, or pass "
                           "--calibration / --camera-pose)")
    frames = {c: set(s.camera_frames(c)) for c in s.camera_names}
    if not s.frame_numbers:
        raise ProcessError(f"{s.root}: no frames in rgbd/")
    from calibrate.depth_bias import calibration_depth_bias
    bias = calibration_depth_bias(cal) if depth_bias else {}
    return Scene(Path(s.root), s.name, _scene_name(s), list(s.camera_names), list(s.frame_numbers), K,
                 {c: poses[c] for c in s.camera_names}, frames, str(source),
                 {c: b for c, b in bias.items() if c in s.camera_names},
                 [e for e in (cal.metadata.get("valid_from") if cal else None) or []
                  if e.get("camera") in s.camera_names])


def parse_frames(spec: str | None, available: list[int]) -> list[int]:
    """``"1-100"``, ``"5"``, ``"1-10,20,30-40"`` or None (all) → frame numbers, each of which
    must exist."""
    if spec is None or spec == "all":
        return list(available)
    wanted: list[int] = []
    for part in spec.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not m:
            raise ProcessError(f"--frames {spec!r}: expected e.g. 1-100 or 1,5,9")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) else a
        if b < a:
            raise ProcessError(f"--frames {spec!r}: range {a}-{b} runs backwards")
        wanted += range(a, b + 1)
    have = set(available)
    beyond = [n for n in wanted if n not in have]
    if beyond:
        lo, hi = (min(available), max(available)) if available else (0, 0)
        raise ProcessError(f"--frames {spec}: frame(s) {beyond[:5]}{'…' if len(beyond) > 5 else ''} not in the "
                           f"session (it has {len(available)} frames, {lo}–{hi})")
    return sorted(set(wanted))
