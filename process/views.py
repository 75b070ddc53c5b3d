"""Camera pose variants for novel-view evaluation, as the SceneHub4D paper makes them: the
original cameras, each shifted ±10 cm, midpoints of consecutive cameras, and random cameras in
the scene's bounding box looking at its centre.

Files (the dataset's names, docs/dataset-layout.md), all world→camera 4×4 float64 in metres,
OpenCV camera axes (x right, y down, z forward)::

    camera_pose/cam_views/<scene>/<scene>_original.npy        (N, 4, 4)  the cameras, in order
    camera_pose/cam_views/<scene>/<scene>_shifted.npy         (4N, 4, 4) camera-major: up, down,
                                                                          left, right of each
    camera_pose/cam_views/<scene>/<scene>_interpolated.npy    (N, 4, 4)  k: between k and k+1 mod N
    camera_pose/cam_views/<scene>/<scene>_random_extrinsics_seed<S>_sample<K>.npy   (K, 4, 4)
    camera_pose/cam_views/<scene>/<scene>_views.json          what each file holds, and how

Where the dataset's own script (SceneHub ``experiments/multiview_renderer.py``) differs, we
keep its sets and names but not its mistakes: its random cameras use a fixed world up of +y
and an axis order that makes their rotations reflections (det −1) rolled by 90°; ours are
proper rotations whose x axis is level with the rig's up. Its interpolated cameras average the
world→camera translations, which moves them off the line between the two cameras (out along the
arc around the point they face; in the synthetic lab through the walls): ours sit halfway
between the camera centres. It shifts by 0.2 m in the shipped script; the dataset's description
says ±10 cm, which is our default.

Which interpolated cameras (``interpolation``): ``"station"`` (default) for views that look at
the scene from between two cameras, the point of a novel-view test; ``"toolkit"`` (the published
toolkit's rule: Slerp of the rotations, the world→camera translations averaged) only to compare
a metric on interpolated views with a figure made by the toolkit, e.g. the paper's. The
toolkit's midpoints depend on the world frame (the mean of −R·c moves with the origin unless
the two rotations agree), so such a comparison also needs the toolkit's world.
"""
from __future__ import annotations

import io
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from calibrate.camera import look_at
from capture._io import _atomic_write_bytes

from .ptcl import PtclConfig, fuse
from .scene import ProcessError, Scene

__all__ = ["SHIFT_ORDER", "INTERPOLATIONS", "pose_variants", "world_up", "scene_bounds", "write_views", "make_views",
           "views_dir", "random_name"]

SHIFT_ORDER = ("up", "down", "left", "right")
"""Order of the shifted poses of each camera: along its own −y, +y, −x, +x axes."""
_SHIFT_AXIS = {"up": (0.0, -1.0, 0.0), "down": (0.0, 1.0, 0.0), "left": (-1.0, 0.0, 0.0), "right": (1.0, 0.0, 0.0)}

INTERPOLATIONS = {
    "station": "Slerp of rotation at 0.5; camera centre the midpoint of the two centres",
    "toolkit": "Slerp of rotation at 0.5; world→camera translation the mean of the two (the published toolkit's)",
}
"""The rules for the interpolated cameras (module docstring says when to use which)."""

BOUNDS_PERCENTILES = (1.0, 99.0)
"""The scene's box: these percentiles per world axis of the fused cloud thinned to one point per
5 cm voxel (surfaces near a camera, sampled densely, then weigh no more than far ones); a few
flying pixels or points seen through a doorway do not stretch it."""
_BOUNDS_VOXEL_M = 0.05


def world_up(world_to_camera: np.ndarray) -> np.ndarray:
    """The rig's up in the world: the mean of the cameras' −y axes (cameras are mounted level
    more or less, whatever the world's axes are)."""
    T = np.asarray(world_to_camera, np.float64)
    up = -T[:, 1, :3].mean(0)
    norm = np.linalg.norm(up)
    if norm < 1e-6:
        raise ProcessError("the cameras' y axes cancel out: no common up to level random views by")
    return up / norm


def _shifted(T: np.ndarray, shift_m: float) -> np.ndarray:
    out = []
    for pose in T:
        for d in SHIFT_ORDER:
            p = pose.copy()
            # Moving the camera centre by Rᵀ·v (v in its own frame) leaves R and moves t by −v.
            p[:3, 3] -= shift_m * np.asarray(_SHIFT_AXIS[d])
            out.append(p)
    return np.array(out).reshape(-1, 4, 4)


def _centre(pose: np.ndarray) -> np.ndarray:
    return -pose[:3, :3].T @ pose[:3, 3]


def _pairs(n: int) -> list[tuple[int, int]]:
    """Consecutive pairs, cyclically as the dataset does (4 cameras: 4 midpoints); two cameras
    have one midpoint, not the same one twice."""
    if n < 2:
        return []
    if n == 2:
        return [(0, 1)]
    return [(k, (k + 1) % n) for k in range(n)]


def _interpolated(T: np.ndarray, interpolation: str = "station") -> np.ndarray:
    from scipy.spatial.transform import Rotation, Slerp
    if interpolation not in INTERPOLATIONS:
        raise ProcessError(f"--interpolation {interpolation!r}: one of {', '.join(INTERPOLATIONS)}")
    out = []
    for a, b in _pairs(len(T)):
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(T[[a, b], :3, :3]))
        R = slerp([0.5]).as_matrix()[0]
        p = np.eye(4)
        p[:3, :3] = R
        if interpolation == "toolkit":
            p[:3, 3] = 0.5 * (T[a, :3, 3] + T[b, :3, 3])
        else:
            # Halfway between the camera centres. The toolkit's mean translation, for cameras
            # facing a common point, swings the midpoint out along the arc around it: in the
            # synthetic lab 0.8–1.5 m off, two of four behind a wall.
            p[:3, 3] = -R @ (0.5 * (_centre(T[a]) + _centre(T[b])))
        out.append(p)
    return np.array(out).reshape(-1, 4, 4)


def _random(bounds_min: np.ndarray, bounds_max: np.ndarray, centre: np.ndarray, up: np.ndarray,
            n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    redrawn = 0
    while len(out) < n:
        eye = rng.uniform(bounds_min, bounds_max)
        d = centre - eye
        dist = np.linalg.norm(d)
        # On the centre, or looking straight along up, a camera has no level orientation: draw
        # again (in a box of any volume that happens with probability 0).
        if dist < 1e-6 or np.linalg.norm(np.cross(d / dist, up)) < 1e-6:
            redrawn += 1
            if redrawn > 1000:
                raise ProcessError(f"box {bounds_min.tolist()}–{bounds_max.tolist()} has no room for a camera "
                                   f"looking at {centre.tolist()} with a level x axis")
            continue
        out.append(look_at(eye, centre, up))
    return np.array(out).reshape(-1, 4, 4)


def pose_variants(world_to_camera: np.ndarray, bounds_min, bounds_max, centre, *, n_random: int = 50,
                  seed: int = 42, shift_m: float = 0.10, interpolation: str = "station") -> dict[str, np.ndarray]:
    """The four pose sets of an N-camera rig (world→camera 4×4, metres):

    - ``original`` (N): the cameras.
    - ``shifted`` (4N): camera-major; each camera moved ``shift_m`` along its own −y (up), +y
      (down), −x (left), +x (right), orientation kept (:data:`SHIFT_ORDER`).
    - ``interpolated`` (N for N ≥ 3; 1 for 2; none for 1): entry k between camera k and k+1
      (mod N): rotation by Slerp at 0.5, camera centre halfway between theirs, or with
      ``interpolation="toolkit"`` the mean of their world→camera translations
      (:data:`INTERPOLATIONS`).
    - ``random`` (``n_random``): centres uniform in [bounds_min, bounds_max] (numpy
      ``default_rng(seed)``, one x y z draw per camera), each looking at ``centre`` with its x
      axis level (perpendicular to :func:`world_up` of the cameras), so none is rolled.
    """
    T = np.asarray(world_to_camera, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not len(T):
        raise ProcessError(f"world_to_camera: (N, 4, 4) expected, got {T.shape}")
    lo, hi, c = (np.asarray(x, np.float64).reshape(3) for x in (bounds_min, bounds_max, centre))
    if np.any(hi < lo):
        raise ProcessError(f"bounds: max {hi.tolist()} below min {lo.tolist()}")
    if n_random < 0:
        raise ProcessError(f"--n-random {n_random}: must be ≥ 0")
    return {"original": T.copy(), "shifted": _shifted(T, shift_m), "interpolated": _interpolated(T, interpolation),
            "random": _random(lo, hi, c, world_up(T), n_random, seed)}


def scene_bounds(points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Box (min, max) of :data:`BOUNDS_PERCENTILES` per axis of ``points_m`` and its centre."""
    if not len(points_m):
        raise ProcessError("no points to bound the scene with")
    lo, hi = np.percentile(np.asarray(points_m, np.float64), BOUNDS_PERCENTILES, axis=0)
    return lo, hi, (lo + hi) / 2


def views_dir(camera_pose_dir: str | os.PathLike, scene: str) -> Path:
    return Path(camera_pose_dir) / "cam_views" / scene


def random_name(scene: str, seed: int, n: int) -> str:
    return f"{scene}_random_extrinsics_seed{seed}_sample{n}.npy"


def _save_npy(path: Path, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array)
    _atomic_write_bytes(path, buf.getvalue(), fsync=False)


def write_views(camera_pose_dir: str | os.PathLike, scene: str, variants: dict[str, np.ndarray], seed: int, *,
                cameras: Sequence[str], bounds_min, bounds_max, centre, shift_m: float = 0.10,
                bounds_from: str = "", interpolation: str = "station") -> dict:
    """The four sets as ``cam_views/<scene>/`` files (module docstring) and
    ``<scene>_views.json`` describing them; each file is written under a temporary name and
    renamed. Random sets of other seeds or sizes already listed in the json are kept, so every
    run adds its own. Returns the json's content."""
    out = views_dir(camera_pose_dir, scene)
    out.mkdir(parents=True, exist_ok=True)
    names = {k: f"{scene}_{k}.npy" for k in ("original", "shifted", "interpolated")}
    rand = random_name(scene, seed, len(variants["random"]))
    for k, name in names.items():
        _save_npy(out / name, np.asarray(variants[k], np.float64))
    _save_npy(out / rand, np.asarray(variants["random"], np.float64))
    cams = list(cameras)
    pairs = _pairs(len(cams))
    json_path = out / f"{scene}_views.json"
    earlier = []
    if json_path.exists():
        try:
            earlier = json.loads(json_path.read_text(encoding="utf-8")).get("random", [])
        except (OSError, ValueError):
            earlier = []
    earlier = [r for r in earlier
               if isinstance(r, dict) and r.get("file") != rand and (out / str(r.get("file"))).exists()]
    doc = {
        "format": "station-cam-views", "format_version": 1, "scene": scene,
        "poses": "world→camera 4×4, metres; camera axes x right, y down, z forward (OpenCV)",
        "cameras": cams,
        "original": {"file": names["original"], "count": len(variants["original"]), "order": cams},
        "shifted": {"file": names["shifted"], "count": len(variants["shifted"]), "shift_m": shift_m,
                    "order": "camera-major; per camera up, down, left, right = its own −y, +y, −x, +x",
                    "entries": [f"{c}:{d}" for c in cams for d in SHIFT_ORDER]},
        "interpolated": {"file": names["interpolated"], "count": len(variants["interpolated"]),
                         "interpolation": interpolation, "rule": INTERPOLATIONS[interpolation],
                         "pairs": [[cams[a], cams[b]] for a, b in pairs]},
        "random": earlier + [{
            "file": rand, "count": len(variants["random"]), "seed": seed,
            "sampling": "numpy default_rng(seed): centre uniform in the box, one x, y, z draw per camera; "
                        "looking at the box centre, x axis level",
            "bounds_min_m": np.asarray(bounds_min, float).tolist(),
            "bounds_max_m": np.asarray(bounds_max, float).tolist(),
            "centre_m": np.asarray(centre, float).tolist(), "up": world_up(variants["original"]).tolist(),
            "bounds_from": bounds_from}],
    }
    _atomic_write_bytes(json_path, (json.dumps(doc, indent=1) + "\n").encode("utf-8"), fsync=False)
    return doc


def make_views(scene: Scene, n_random: int, seed: int, out_dir: str | os.PathLike, *, frame: int | None = None,
               shift_m: float = 0.10, interpolation: str = "station") -> dict:
    """The pose variants of ``scene``'s cameras under ``out_dir/camera_pose/cam_views/<scene>/``:
    the box comes from the fused cloud of ``frame`` (default: the first), every camera's valid
    depth, :data:`BOUNDS_PERCENTILES`. Returns the paths, counts and box, for the run's record."""
    n = scene.frames[0] if frame is None else frame
    views, missing = scene.views(n)
    if not views:
        raise ProcessError(f"frame {n}: no camera has a usable colour and depth image ({missing})")
    cloud = fuse(views, PtclConfig(voxel_m=_BOUNDS_VOXEL_M))
    lo, hi, centre = scene_bounds(cloud.points)
    T = np.array([scene.world_to_camera[c] for c in scene.cameras])
    variants = pose_variants(T, lo, hi, centre, n_random=n_random, seed=seed, shift_m=shift_m,
                             interpolation=interpolation)
    how = (f"frame {n}, {len(views)} cameras, percentiles {BOUNDS_PERCENTILES[0]:g}/{BOUNDS_PERCENTILES[1]:g} "
           f"per axis of the fused cloud at {_BOUNDS_VOXEL_M * 100:g} cm voxels ({len(cloud)} points)")
    camera_pose = Path(out_dir) / "camera_pose"
    doc = write_views(camera_pose, scene.scene, variants, seed, cameras=scene.cameras, bounds_min=lo,
                      bounds_max=hi, centre=centre, shift_m=shift_m, bounds_from=how, interpolation=interpolation)
    d = views_dir(camera_pose, scene.scene)
    return {"dir": str(d), "files": [str(d / doc[k]["file"]) for k in ("original", "shifted", "interpolated")]
            + [str(d / random_name(scene.scene, seed, n_random))],
            "counts": {k: len(v) for k, v in variants.items()}, "seed": seed, "interpolation": interpolation,
            "bounds_min_m": lo.tolist(), "bounds_max_m": hi.tolist(), "centre_m": centre.tolist(),
            "missing_cameras": missing}
