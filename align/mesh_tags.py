"""Where the tags are on the photogrammetry mesh, in mesh units.

Either read from a file (``--tags``), or found on the textured mesh itself: render it from
virtual cameras at the centre of its bounding box looking all around (a room mesh is seen from
inside), detect tags in the renders, then render each tag again from straight in front, close
enough to fill a few hundred pixels, and take its corners from the rays through the detected
corner pixels.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibrate.camera import look_at
from capture._io import load_json
from geometry.raycast import MeshRenderer

from .tags import DetectorConfig, detect_tags, family_size, opencv_corners

__all__ = ["MeshTag", "read_tags_file", "find_tags_in_mesh", "sphere_directions"]


@dataclass
class MeshTag:
    """A tag in mesh units: ``corners`` (4, 3) in the detector's order, or only ``center``;
    ``normal`` points out of the surface, towards whoever can read the tag. ``views`` counts the
    survey renders it was found in."""
    id: int
    center: np.ndarray
    corners: np.ndarray | None = None
    normal: np.ndarray | None = None
    size: float | None = None
    views: int = 0

    def points(self) -> np.ndarray:
        return self.corners if self.corners is not None else self.center[None]


def _vec(x, n: int, where: str) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: expected {n} numbers, got {x!r}")
    return a


def read_tags_file(path: str | os.PathLike, family: str = "tag36h11") -> dict[int, MeshTag]:
    """Tag positions in mesh units. Accepted: ``{"tags": [{"id": 3, "corners": [[x,y,z]×4]}, …]}``
    (``corners_mesh`` also read, as the simulator's ground truth writes it), entries with
    ``center``, ``normal``, ``size`` instead of corners, or a plain ``{"3": [[x,y,z]×4], …}``."""
    path = Path(path)
    doc = load_json(path)
    if isinstance(doc, dict) and "tags" in doc:
        entries = doc["tags"]
    elif isinstance(doc, dict):
        entries = [{"id": k, "corners": v} for k, v in doc.items()]
    else:
        entries = doc
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: no tags (expected a 'tags' list)")
    n_codes = family_size(family)
    out: dict[int, MeshTag] = {}
    for i, e in enumerate(entries):
        where = f"{path}: tags[{i}]"
        if not isinstance(e, dict) or "id" not in e:
            raise ValueError(f"{where} has no id")
        try:
            tag_id = int(e["id"])
        except (TypeError, ValueError):
            raise ValueError(f"{where}: id {e['id']!r} is not an integer") from None
        if not 0 <= tag_id < n_codes:
            raise ValueError(f"{where}: id {tag_id} is not a {family} id (0…{n_codes - 1})")
        if tag_id in out:
            raise ValueError(f"{where}: id {tag_id} appears twice")
        corners = e.get("corners", e.get("corners_mesh"))
        if corners is not None:
            c = np.asarray(corners, np.float64)
            if c.shape != (4, 3) or not np.all(np.isfinite(c)):
                raise ValueError(f"{where} (id {tag_id}): corners must be 4 points of 3 numbers")
            out[tag_id] = MeshTag(tag_id, c.mean(0), corners=c)
        elif "center" in e:
            out[tag_id] = MeshTag(tag_id, _vec(e["center"], 3, f"{where} center"),
                                  normal=None if e.get("normal") is None else _vec(e["normal"], 3, f"{where} normal"),
                                  size=None if e.get("size") is None else float(e["size"]))
        else:
            raise ValueError(f"{where} (id {tag_id}): needs 'corners' or 'center'")
    return out


def sphere_directions(n: int) -> np.ndarray:
    """``n`` unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5 ** 0.5) * k
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def _pinhole(width_px: int, height_px: int, fov_deg: float) -> np.ndarray:
    f = width_px / 2 / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, (width_px - 1) / 2], [0, f, (height_px - 1) / 2], [0, 0, 1.0]])


def _up_for(direction: np.ndarray) -> np.ndarray:
    # Any up vector not parallel to the view direction; tag detection does not care about roll.
    return np.array([0, 0, 1.0]) if abs(direction[2]) < 0.9 else np.array([0, 1.0, 0])


def _corner_hits(renderer: MeshRenderer, K: np.ndarray, T: np.ndarray, corners_px: np.ndarray) -> np.ndarray | None:
    R, t = T[:3, :3], T[:3, 3]
    origin = -R.T @ t
    d_cam = np.c_[(corners_px[:, 0] - K[0, 2]) / K[0, 0], (corners_px[:, 1] - K[1, 2]) / K[1, 1], np.ones(4)]
    d = d_cam @ R
    dist, tri, _ = renderer.cast(np.broadcast_to(origin, d.shape).copy(), d)
    if np.any(tri < 0):
        return None
    return origin + d * dist[:, None]


def find_tags_in_mesh(renderer: MeshRenderer, config: DetectorConfig | None = None, *,
                      n_directions: int = 20, width_px: int = 1600, height_px: int = 1200,
                      fov_deg: float = 80.0, closeup_px: int = 800, tag_fill: float = 0.5,
                      progress=None) -> dict[int, MeshTag]:
    """Tags found on the textured mesh (see the module's docstring).

    A tag seen in several survey views is re-rendered once, from in front of its best survey
    view; its corners are the ray hits of the close-up's detected corners (the survey view's
    hits when the close-up does not find it).
    """
    cfg = config or DetectorConfig()
    det = cfg.detector()
    mesh = renderer.mesh
    centre = (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2
    K = _pinhole(width_px, height_px, fov_deg)
    best: dict[int, tuple[float, np.ndarray, np.ndarray, int]] = {}    # id → (area, corners, eye, views)
    dirs = sphere_directions(n_directions)
    for i, d in enumerate(dirs):
        T = look_at(centre, centre + d, _up_for(d))
        img = renderer.render(K, T, width_px, height_px).image
        for tag in detect_tags(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cfg, detector=det):
            px = opencv_corners(tag)
            area = float(cv2.contourArea(px.astype(np.float32)))
            hits = _corner_hits(renderer, K, T, px)
            if hits is None:
                continue
            prev = best.get(tag.id)
            views = (prev[3] if prev else 0) + 1
            if prev is None or area > prev[0]:
                best[tag.id] = (area, hits, centre, views)
            else:
                best[tag.id] = prev[:3] + (views,)
        if progress:
            progress(i + 1, len(dirs))
    Kc = _pinhole(closeup_px, closeup_px, 40.0)
    out: dict[int, MeshTag] = {}
    for tag_id, (_, corners, eye, views) in sorted(best.items()):
        c = corners.mean(0)
        x_axis = corners[0] - corners[1]
        y_axis = corners[3] - corners[0]
        normal = np.cross(x_axis, y_axis)          # z of the tag's frame: into the surface
        normal /= np.linalg.norm(normal)
        if np.dot(eye - c, normal) > 0:
            normal = -normal
        size = float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, 0), axis=1)))
        dist = Kc[0, 0] * size / (tag_fill * closeup_px)
        cam = c - normal * dist
        T = look_at(cam, c, -y_axis / np.linalg.norm(y_axis))
        img = renderer.render(Kc, T, closeup_px, closeup_px).image
        found = [t for t in detect_tags(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cfg, detector=det) if t.id == tag_id]
        if len(found) == 1:
            hits = _corner_hits(renderer, Kc, T, opencv_corners(found[0]))
            if hits is not None:
                corners = hits
        out[tag_id] = MeshTag(tag_id, corners.mean(0), corners=corners, normal=-normal,
                              size=float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, 0), axis=1))),
                              views=views)
    return out
