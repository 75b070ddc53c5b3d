"""What the paths given to ``station-view`` hold, read with the stages' own readers.

A path is one of (checked in this order):

- an alignment (``station-align``'s folder: ``align.json``, ``calibration.json`` in the mesh's
  frame, ``mesh/<scene>.obj`` metric): its calibration places the cameras, and the
  photogrammetry mesh and the AprilTags (``align.json``'s ``tags[].corners_world_m``) are shown;
- a processed output (``station-process run``'s OUT: ``geometry/<scene>/<session>/process.json``,
  or that folder itself): its per-frame ``ptcl/``, ``mesh/`` and ``3dgs/`` files, and the pose
  variants under ``OUT/camera_pose/cam_views/<scene>/``;
- a session (``session.json`` or ``rgbd/``; ours or a published scene), which may hold its own
  processed outputs (the default OUT is the session).

Paths recorded inside those files (``process.json``'s ``session``, ``align.json``'s
``session`` and ``mesh_metric``) are as the stage was given them, often relative to where it ran:
they are looked up as given, then under each folder above the file that records them.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["ViewerError", "Target", "open_target", "KINDS", "VARIANT_SETS"]

#: Per-frame representations, as ``--kind`` names them.
KINDS = ("ptcl", "mesh", "splat")
#: The pose variant sets of :mod:`process.views`, in the order the viewer lists them.
VARIANT_SETS = ("original", "shifted", "interpolated", "random")


class ViewerError(ValueError):
    """Bad input to the viewer (one line, names the path or the option)."""


@dataclass
class Target:
    """Everything the viewer shows, read from disk once (frames are loaded as they play)."""
    label: str
    scene: object
    """The session opened for processing (:class:`process.scene.Scene`): cameras, K, poses, frames."""
    fps: float
    geometry: Path | None
    """``geometry/<scene>/<session>/`` of the processed output, when there is one."""
    kinds: dict[str, str]
    """kind → where its frames come from (a folder, or "fused from rgbd/ on the fly")."""
    frames: list[int]
    variants: dict[str, np.ndarray] = field(default_factory=dict)
    variant_labels: dict[str, list[str]] = field(default_factory=dict)
    mesh_path: Path | None = None
    """The photogrammetry mesh in the cameras' world (an alignment's metric mesh)."""
    tags: list[tuple[int, np.ndarray]] = field(default_factory=list)
    """(id, corners (4, 3) world metres) of the AprilTags an alignment matched."""
    notes: list[str] = field(default_factory=list)

    @property
    def cameras(self) -> list[str]:
        return list(self.scene.cameras)

    def image_size_px(self, cam: str) -> tuple[int, int]:
        K = self.scene.K[cam]
        # The rgbd/ images are made at the optimal K, whose principal point sits at the centre.
        return int(round(2 * K[0, 2] + 1)), int(round(2 * K[1, 2] + 1))


def _resolve(recorded: str, holder: Path) -> Path | None:
    """A path a stage recorded: as given, else under each folder above ``holder``."""
    p = Path(recorded)
    if p.is_absolute():
        return p if p.exists() else None
    for base in [Path.cwd(), *holder.resolve().parents]:
        if (base / p).exists():
            return base / p
    return None


def _read_json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ViewerError(f"{path}: cannot be read as JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ViewerError(f"{path}: not a JSON object")
    return doc


def _process_records(path: Path) -> list[Path]:
    if (path / "process.json").is_file():
        return [path / "process.json"]
    return sorted(path.glob("geometry/*/*/process.json"))


def _is_session(path: Path) -> bool:
    return (path / "session.json").is_file() or (path / "rgbd").is_dir()


@dataclass
class _Found:
    session: Path | None = None
    calibration: Path | None = None
    geometry: Path | None = None
    out_root: Path | None = None
    align: Path | None = None
    camera_pose: Path | None = None


def _classify(path: Path, found: _Found) -> None:
    if not path.exists():
        raise ViewerError(f"{path}: no such file or folder")
    if (path / "align.json").is_file():
        doc = _read_json(path / "align.json")
        found.align = path
        found.calibration = path / "calibration.json"
        if found.session is None and doc.get("session"):
            found.session = _resolve(str(doc["session"]), path / "align.json")
        return
    records = _process_records(path)
    if records:
        rec = records[0]
        doc = _read_json(rec)
        found.geometry = rec.parent
        # OUT is geometry/<scene>/<session>/'s grandparent's parent.
        found.out_root = rec.parent.parents[2] if rec.parent.parent.parent.name == "geometry" else None
        if found.session is None and doc.get("session"):
            found.session = _resolve(str(doc["session"]), rec)
        poses = str(doc.get("poses") or "")
        if found.calibration is None and poses.endswith("calibration.json"):
            cal = _resolve(poses, rec)
            if cal is not None:
                found.calibration = cal
                if found.align is None and (cal.parent / "align.json").is_file():
                    found.align = cal.parent
        elif found.camera_pose is None and poses.endswith("_config.json"):
            # A camera_pose folder's intrinsics/<scene>_config.json: the run was given --camera-pose.
            cfg = _resolve(poses, rec)
            if cfg is not None:
                found.camera_pose = cfg.parent.parent
        if not _is_session(path):
            return
    if _is_session(path):
        found.session = path
        return
    raise ViewerError(f"{path}: holds no session (rgbd/ or session.json), processed output "
                      "(geometry/<scene>/<session>/process.json) or alignment (align.json)")


def _variants(camera_pose_dir: Path, scene: str, cameras: list[str]) -> tuple[dict, dict]:
    d = camera_pose_dir / "cam_views" / scene
    doc_path = d / f"{scene}_views.json"
    if not doc_path.is_file():
        return {}, {}
    doc = _read_json(doc_path)
    out, labels = {}, {}
    entries = {"original": doc.get("original"), "shifted": doc.get("shifted"),
               "interpolated": doc.get("interpolated"),
               "random": (doc.get("random") or [None])[-1]}
    for k, e in entries.items():
        if not isinstance(e, dict) or not (d / str(e.get("file"))).is_file():
            continue
        try:
            T = np.load(d / str(e["file"]))
        except (OSError, ValueError) as err:
            raise ViewerError(f"{d / str(e['file'])}: cannot be read ({err})") from None
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ViewerError(f"{d / str(e['file'])}: (N, 4, 4) poses expected, got {T.shape}")
        out[k] = T
        if k == "original":
            labels[k] = list(e.get("order") or cameras)[:len(T)]
        elif k == "shifted":
            labels[k] = list(e.get("entries") or [])[:len(T)]
        elif k == "interpolated":
            labels[k] = [f"{a}–{b}" for a, b in e.get("pairs") or []][:len(T)]
        labels[k] = labels.get(k) or []
        labels[k] += [f"{k} {i}" for i in range(len(labels[k]), len(T))]
    return out, labels


def _tags(align_dir: Path) -> list[tuple[int, np.ndarray]]:
    doc = _read_json(align_dir / "align.json")
    out = []
    for t in doc.get("tags") or []:
        c = np.asarray(t.get("corners_world_m") or [], np.float64)
        if t.get("inlier", True) and c.shape == (4, 3):
            out.append((int(t["id"]), c))
    return out


def open_target(paths: list[str | os.PathLike], kind: str | None = None, *,
                calibration: str | os.PathLike | None = None, camera_pose: str | os.PathLike | None = None) -> Target:
    """Read what ``paths`` hold (module docstring) into one :class:`Target`; a
    :class:`ViewerError` names the path when one holds nothing the viewer shows. ``calibration``
    / ``camera_pose`` place the cameras instead of what the paths say (as ``station-process``
    takes them)."""
    from process.scene import ProcessError, open_scene
    found = _Found()
    for p in paths:
        _classify(Path(p), found)
    if found.session is None:
        raise ViewerError(f"{paths[0]}: the session it was made from cannot be found (give its folder too)")
    if calibration is not None:
        found.calibration, found.camera_pose = Path(calibration), None
    elif camera_pose is not None:
        found.calibration, found.camera_pose = None, Path(camera_pose)
    try:
        scene = open_scene(found.session, calibration=found.calibration,
                           camera_pose=None if found.calibration is not None else found.camera_pose)
    except (ProcessError, ValueError) as e:
        raise ViewerError(str(e)) from None
    from capture.session import open_session
    fps = 30.0
    try:
        s = open_session(found.session)
        if s.rig is not None:
            fps = float(s.rig.fps)
    except ValueError:
        pass
    if found.geometry is None:
        g = Path(found.session) / "geometry" / scene.scene / scene.name
        if (g / "process.json").is_file():
            found.geometry, found.out_root = g, Path(found.session)
    kinds: dict[str, str] = {}
    frames = set(scene.frames)
    if found.geometry is not None:
        from process.run import output_paths
        for k in KINDS:
            key = "splat-init" if k == "splat" else k     # the viewer draws the initialisation's PLY
            have = [n for n in sorted(frames) if output_paths(found.out_root or found.geometry, scene, n)[key].is_file()]
            if have:
                kinds[k] = str(output_paths(found.out_root or found.geometry, scene, have[0])[key].parent)
    if "ptcl" not in kinds:
        kinds["ptcl"] = "fused from rgbd/ on the fly"
    if kind is not None and kind not in kinds:
        raise ViewerError(f"--kind {kind}: {found.geometry or found.session} has no {kind} outputs "
                          f"(make them with `station-process run {found.session} --outputs {kind}`)")
    variants, labels = ({}, {})
    for root in [r for r in (found.out_root, Path(found.session)) if r is not None]:
        variants, labels = _variants(root / "camera_pose", scene.scene, scene.cameras)
        if variants:
            break
    t = Target(label=scene.name, scene=scene, fps=fps, geometry=found.geometry, kinds=kinds,
               frames=sorted(frames), variants=variants, variant_labels=labels)
    if found.align is not None:
        adoc = _read_json(found.align / "align.json")
        mesh = _resolve(str(adoc.get("mesh_metric") or ""), found.align / "align.json") if adoc.get("mesh_metric") else None
        if mesh is None and (found.align / "mesh").is_dir():
            mesh = next(iter(sorted((found.align / "mesh").glob("*.obj"))), None)
        t.mesh_path = mesh
        t.tags = _tags(found.align)
        if mesh is None:
            t.notes.append(f"{found.align}: the photogrammetry mesh it names is not there")
    return t
