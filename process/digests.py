"""What a derived output records about what made it, and the check that a kept one is whole:
shared by ``station-process run`` (process.json), ``compress`` (compress.json) and
``metrics describe`` (describe.json).

An output's record entry is ``{"digest": …, "files": {relative path: size in bytes}}``: the
digest (:func:`capture.integrity.digest`) of its inputs and parameters, and the files it
consists of. A re-run keeps it only when the digest is today's and :func:`whole` finds every
file there at its size, PLYs as long as their headers say and PNGs with every chunk's CRC right.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

from capture.integrity import file_digest

from .scene import ProcessError, Scene

__all__ = ["frame_inputs", "scene_inputs", "tree_digests", "file_sizes", "whole", "read_record", "keep_or_remake"]


def frame_inputs(scene: Scene, n: int) -> tuple[dict, dict[str, str]]:
    """What frame ``n``'s outputs are made from: per camera the digests of its two PNGs (None:
    absent), K, pose and depth bias; and the cameras whose files are there but damaged, with
    the file and why."""
    from capture.integrity import png_problem
    from capture.session import depth_relpath, rgb_relpath
    cams, damaged = {}, {}
    for cam in scene.cameras:
        entry: dict = {}
        paths = {"rgb": scene.root / rgb_relpath(cam, n), "depth": scene.root / depth_relpath(cam, n)}
        for kind, path in paths.items():
            try:
                data = path.read_bytes()
            except FileNotFoundError:
                entry[kind] = None
                continue
            entry[kind] = hashlib.sha256(data).hexdigest()
            if why := png_problem(data):
                damaged.setdefault(cam, f"{path}: {why}")
        if (entry["rgb"] is None) != (entry["depth"] is None):
            lacking = "rgb" if entry["rgb"] is None else "depth"
            damaged.setdefault(cam, f"{paths[lacking]}: missing, though the frame's other image is there")
        cams[cam] = {**entry, "K": scene.K[cam], "world_to_camera": scene.pose_at(cam, n),
                     "depth_bias": scene.depth_bias.get(cam)}
    return cams, damaged


def scene_inputs(scene: Scene, frames, why: str = "") -> dict:
    """:func:`frame_inputs` of every frame of ``frames`` and the digests of the pose variants
    ``station-process views`` wrote (the multi-view renders use them): what a whole-session
    result is made from. A damaged input file is a :class:`ProcessError` naming it."""
    out = {}
    for n in frames:
        cams, damaged = frame_inputs(scene, n)
        if damaged:
            raise ProcessError(next(iter(damaged.values())) + why)
        out[str(n)] = cams
    return {"frames": out, "cam_views": tree_digests(scene.root / "camera_pose" / "cam_views" / scene.scene)}


def tree_digests(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (empty when there is none), by relative path."""
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    return {p.relative_to(folder).as_posix(): file_digest(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def file_sizes(root: Path, files) -> dict[str, int]:
    """The ``files`` entry of a record: each file's size, by path relative to ``root``."""
    return {Path(p).relative_to(root).as_posix(): Path(p).stat().st_size for p in files}


def whole(root: Path, entry: dict | None, digest_now: str) -> bool:
    """Whether a recorded output was made from today's inputs and parameters and its files are
    all there, of the recorded sizes, PLYs as long as their headers say, PNGs whole."""
    from capture.integrity import png_problem
    from geometry.ply import ply_problem
    if not isinstance(entry, dict) or entry.get("digest") != digest_now or not entry.get("files"):
        return False
    for rel, size in entry["files"].items():
        path = Path(root) / rel
        try:
            if path.stat().st_size != size:
                return False
            if path.suffix == ".png" and png_problem(path.read_bytes()):
                return False
        except OSError:
            return False
        if path.suffix == ".ply" and ply_problem(path):
            return False
    return True


def read_record(path: Path, format_version: int, key: str) -> dict:
    """The record JSON at ``path`` if it is of ``format_version`` and holds ``key``; else empty
    (none, cut short, garbage or older: there is nothing in it to keep)."""
    import json
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(doc, dict) or doc.get("format_version") != format_version or key not in doc:
        return {}
    return doc


def keep_or_remake(out_dir: Path, doc: dict, previous: dict, made_from: str, make, save) -> None:
    """Set ``doc["report"]`` to the record of the files ``make()`` writes (and returns) from
    what ``made_from`` digests: the previous record's files when they are whole and made from
    the same, else newly made. ``save(doc)`` writes the record; it is written without the files
    before they are re-made, so that it never vouches for one it did not make."""
    kept = (previous or {}).get("report")
    if whole(out_dir, kept, made_from):
        doc["report"] = kept
    else:
        doc["report"] = None
        save(doc)
        doc["report"] = {"digest": made_from, "files": file_sizes(out_dir, make())}
    save(doc)
