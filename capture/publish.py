"""A session's own ``camera_pose/`` in the published layout, with one scene name.

After ``station-calibrate rig`` (``calibration/``, scene "calibration"), ``station-align
apriltag`` (``align/``, scene "aligned") and ``station-process views`` (``OUT/camera_pose/
cam_views/<scene>/``) the camera files of a session sit in three folders under three scene
names. :func:`publish` writes them into the session as a published scene has them
(docs/dataset-layout.md)::

    SESSION/camera_pose/intrinsics/<scene>_config.json
    SESSION/camera_pose/extrinsics/extrinsics_<scene>.npy
    SESSION/camera_pose/cam_views/<scene>/<scene>_{original,shifted,interpolated}.npy, …

``<scene>`` is the session's scene (session.json ``scene``, else its name: the one finalize
uses). The intrinsics describe the ``rgbd/`` images as they are (the lens finalize undistorted
with and the K it undistorted to); the poses are the given calibration's (e.g. align's, whose
world is the mesh frame). A calibration whose colour lens is not the one the images were made
with is refused: finalize with it first.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibrate.camera import Intrinsics

from ._io import SessionError, _atomic_write_bytes, load_json
from .camera_pose import _config_paths, write_camera_pose
from .session import _read_calibration, open_session

__all__ = ["PublishResult", "publish"]

_VIEW_SETS = ("original", "shifted", "interpolated")


@dataclass
class PublishResult:
    """``files`` written under the session; ``other_scenes``: configs of other scene names that
    were already in its ``camera_pose/`` (kept, not ours to remove)."""
    session: Path
    scene: str
    calibration: Path | None
    views_from: Path | None
    files: list[Path] = field(default_factory=list)
    other_scenes: list[str] = field(default_factory=list)


def _views_source(views: Path) -> tuple[Path, str]:
    """The ``cam_views/<scene>`` folder in ``views`` (a station-process output, its camera_pose/,
    its cam_views/ or the scene's folder itself) and that scene's name."""
    for d in (views / "camera_pose" / "cam_views", views / "cam_views", views):
        if d.is_dir():
            found = sorted(p.parent for p in d.glob("*/*_views.json"))
            if len(found) == 1:
                return found[0], found[0].name
            if len(found) > 1:
                raise SessionError(f"{d}: pose variants of several scenes {[p.name for p in found]}; "
                                   "give the one to publish")
    found = sorted(views.glob("*_views.json"))
    if len(found) == 1:
        return views, found[0].name.removesuffix("_views.json")
    raise SessionError(f"{views}: no cam_views/<scene>/<scene>_views.json (station-process views writes them)")


def _views_doc(src: Path, src_scene: str, world_to_camera: np.ndarray, names: list[str]) -> dict:
    """The views json of ``src``, checked to be of these cameras at these poses."""
    path = src / f"{src_scene}_views.json"
    doc = load_json(path)
    if not isinstance(doc, dict) or doc.get("cameras") != names:
        raise SessionError(f"{path}: made for cameras {doc.get('cameras') if isinstance(doc, dict) else None}, "
                           f"the session has {names}")
    try:
        original = np.load(src / doc["original"]["file"])
    except (KeyError, TypeError, OSError, ValueError) as e:
        raise SessionError(f"{path}: its original cameras cannot be read ({e})") from None
    if original.shape != world_to_camera.shape or not np.allclose(original, world_to_camera, atol=1e-9):
        raise SessionError(f"{src}: its original cameras are not the calibration's poses (made in another "
                           "world: run station-process views with this calibration)")
    return doc


def _publish_views(src: Path, src_scene: str, doc: dict, dst: Path, scene: str) -> list[Path]:
    dst.mkdir(parents=True, exist_ok=True)
    out = []
    for key in (*_VIEW_SETS, "random"):
        for entry in doc[key] if key == "random" else [doc[key]]:
            new = entry["file"].replace(src_scene, scene, 1)
            shutil.copyfile(src / entry["file"], dst / new)
            entry["file"] = new
            out.append(dst / new)
    doc["scene"] = scene
    path = dst / f"{scene}_views.json"
    _atomic_write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode("utf-8"), fsync=False)
    return out + [path]


def publish(session_dir: str | os.PathLike, *, calibration: str | os.PathLike | None = None,
            views: str | os.PathLike | None = None) -> PublishResult:
    """Write ``session_dir``'s own ``camera_pose/`` (module docstring).

    Parameters
    ----------
    calibration : path, optional
        calibration.json (or its folder) whose ``world_to_camera`` to publish; default the
        poses the session reads now.
    views : path, optional
        A ``station-process views`` output (or its ``cam_views/<scene>`` folder) made with the
        same poses; its pose variants are copied under the session's scene name.
    """
    root = Path(session_dir)
    session = open_session(root)
    scene = (session.manifest or {}).get("scene") or session.scene or session.name
    names = session.camera_names
    rgbd_K = session.rgbd_intrinsics()
    cal_path = None
    if calibration is None:
        poses = {c: session.cameras[c].world_to_camera for c in names}
    else:
        cal_path = Path(calibration)
        if cal_path.is_dir():
            cal_path = cal_path / "calibration.json"
        cal = _read_calibration(cal_path, names)
        for c in names:
            lens, ours = cal[c].intrinsics, session.cameras[c].intrinsics
            if lens.size != ours.size or not (np.allclose(lens.K, ours.K, rtol=0, atol=1e-9)
                                             and np.allclose(lens.dist, ours.dist, rtol=0, atol=1e-12)):
                raise SessionError(f"{cal_path}: {c}'s colour lens is not the one {root}'s rgbd/ images were made "
                                   f"with ({session.cameras[c].source}); run station-capture finalize "
                                   "--calibration with it first")
        poses = {c: cal[c].world_to_camera for c in names}
    unposed = [c for c in names if poses[c] is None]
    if unposed:
        raise SessionError(f"{cal_path or root}: no world_to_camera for {unposed}: nothing to publish")
    T = np.stack([poses[c] for c in names])
    serials = [session.cameras[c].serial or (session.rig.camera(c).serial if session.rig else c) for c in names]
    lenses = [session.cameras[c].intrinsics for c in names]
    optimal = [Intrinsics(*lenses[i].size, rgbd_K[c], np.zeros(8)) for i, c in enumerate(names)]
    result = PublishResult(root, scene, cal_path, None)
    if views is not None:                       # checked before anything is written
        result.views_from, src_scene = _views_source(Path(views))
        doc = _views_doc(result.views_from, src_scene, T, names)
    result.other_scenes = sorted(s for s in _config_paths(root / "camera_pose") if s != scene)
    result.files += write_camera_pose(root, scene, names, serials, lenses, optimal, T)
    if views is not None:
        result.files += _publish_views(result.views_from, src_scene, doc, root / "camera_pose" / "cam_views" / scene,
                                       scene)
    return result
