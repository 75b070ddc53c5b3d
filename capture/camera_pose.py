"""SceneHub4D ``camera_pose`` files: the published intrinsics config and extrinsics.

Reads and writes, for one scene::

    camera_pose/intrinsics/<scene>_config.json      camera_config + device_calibration
    camera_pose/extrinsics/extrinsics_<scene>.npy   (N, 4, 4) world→camera, metres

The config holds the published values at 3840×2160 scale, i.e. :data:`CONFIG_SCALE` (2×) the
1920×1080 image scale: they are multiplied by 0.5 on read (and by 2 on write).

Every problem with a file raises :class:`~capture.session.SessionError` whose one-line message
starts with the offending path and says what is wrong.
"""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from capture._io import SessionError, _atomic_write_bytes, _camera_index, load_json
from calibrate.camera import Intrinsics, dist8
from capture.integrity import check_camera_matrix, check_finite, check_rigid, load_npy

__all__ = ["CameraPose", "write_camera_pose", "read_camera_pose", "CONFIG_SCALE"]

#: The published config JSON holds intrinsics at 3840×2160 for 1920×1080 images: config values
#: are this many times the image-scale values.
CONFIG_SCALE = 2.0

#: OpenCV's order of the 8-term rational model, which is how the config's named terms map.
_DIST_KEYS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
_INTRINSIC_KEYS = ("fx", "fy", "cx", "cy")

_CONFIG_RE = re.compile(r"^(.+)_config\.json$")


def _K_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CameraPose:
    """The contents of one scene's ``camera_pose`` files, at image scale.

    Attributes
    ----------
    scene : str
        The scene name in the file names.
    serials : list of str
        Serial of camera index k (``camera_config[str(k)]``).
    intrinsics : list of Intrinsics
        Lens model per camera index, at image scale, with distortion (OpenCV order).
    optimal : list of Intrinsics
        Intrinsics of the undistorted images per camera index, zero distortion.
    world_to_camera : ndarray of shape (N, 4, 4) or None
        World→camera poses in metres, or None when the extrinsics file is absent.
    config_path, extrinsics_path : Path
        Where they were read from.
    """
    scene: str
    serials: list[str]
    intrinsics: list[Intrinsics]
    optimal: list[Intrinsics]
    world_to_camera: np.ndarray | None
    config_path: Path
    extrinsics_path: Path


def write_camera_pose(root: str | os.PathLike, scene: str, names: Sequence[str],
                      serials: Sequence[str], intrinsics_1080p: Sequence[Intrinsics],
                      optimal_1080p: Sequence[Intrinsics], world_to_camera: np.ndarray,
                      ) -> tuple[Path, Path]:
    """Write ``camera_pose/intrinsics/<scene>_config.json`` and the extrinsics ``.npy``.

    Parameters
    ----------
    root : path
        Directory in which ``camera_pose/`` is created (a session root, or a scene family).
    scene : str
        Scene name used in both file names.
    names : sequence of str
        Camera names ``cam<k>``; ``k`` becomes the config key and the extrinsics row, so the
        indices must be exactly 0 … N−1 (in any order).
    serials : sequence of str
        Device serial per camera, same order as ``names``.
    intrinsics_1080p, optimal_1080p : sequence of Intrinsics
        Lens model (with distortion) and undistorted-image intrinsics at image scale
        (1920×1080 for the dataset); written multiplied by :data:`CONFIG_SCALE`.
    world_to_camera : array_like of shape (N, 4, 4)
        World→camera poses in metres, same order as ``names``.

    Returns
    -------
    config_path, extrinsics_path : Path
    """
    root = Path(root)
    n = len(names)
    where = f"{root / 'camera_pose'}"
    if not (len(serials) == len(intrinsics_1080p) == len(optimal_1080p) == n) or n == 0:
        raise SessionError(f"{where}: names, serials, intrinsics and optimal must have the same "
                           f"non-zero length (got {n}, {len(serials)}, {len(intrinsics_1080p)}, "
                           f"{len(optimal_1080p)})")
    poses = np.asarray(world_to_camera, dtype=np.float64)
    if poses.shape != (n, 4, 4):
        raise SessionError(f"{where}: world_to_camera must have shape ({n}, 4, 4), got {poses.shape}")
    indices = [_camera_index(nm, where) for nm in names]
    if sorted(indices) != list(range(n)):
        raise SessionError(f"{where}: camera indices must be 0…{n - 1}, got {sorted(indices)}")
    if len(set(map(str, serials))) != n:
        raise SessionError(f"{where}: serials must be distinct, got {list(serials)}")

    order = np.argsort(indices)
    camera_config: dict[str, str] = {}
    device_calibration: dict[str, dict] = {}
    for k in order:
        intr, opt, serial = intrinsics_1080p[k], optimal_1080p[k], str(serials[k])
        try:
            dist = dist8(intr.dist, strict=True)
        except ValueError as e:
            raise SessionError(f"{where}: {names[k]}: {e} by the config") from None
        camera_config[str(indices[k])] = serial
        device_calibration[serial] = {
            "intrinsics": _intrinsic_dict(intr.K),
            "distortion": {key: float(v) for key, v in zip(_DIST_KEYS, dist)},
            "optimal_intrinsics": _intrinsic_dict(opt.K),
        }
    config = {"camera_config": camera_config, "device_calibration": device_calibration}

    intr_dir = root / "camera_pose" / "intrinsics"
    extr_dir = root / "camera_pose" / "extrinsics"
    intr_dir.mkdir(parents=True, exist_ok=True)
    extr_dir.mkdir(parents=True, exist_ok=True)
    config_path = intr_dir / f"{scene}_config.json"
    extrinsics_path = extr_dir / f"extrinsics_{scene}.npy"
    _atomic_write_bytes(config_path, (json.dumps(config, indent=2) + "\n").encode(), fsync=True)
    with open(extrinsics_path, "wb") as f:
        np.save(f, poses[order])
    return config_path, extrinsics_path


def _intrinsic_dict(K: np.ndarray) -> dict[str, float]:
    return {"fx": float(K[0, 0]) * CONFIG_SCALE, "fy": float(K[1, 1]) * CONFIG_SCALE,
            "cx": float(K[0, 2]) * CONFIG_SCALE, "cy": float(K[1, 2]) * CONFIG_SCALE}


def _config_paths(camera_pose_dir: Path) -> dict[str, Path]:
    intr_dir = camera_pose_dir / "intrinsics"
    if not intr_dir.is_dir():
        return {}
    out = {}
    for p in sorted(intr_dir.iterdir()):
        m = _CONFIG_RE.match(p.name)
        if m and p.is_file():
            out[m.group(1)] = p
    return out


def _pick_scene(camera_pose_dir: Path, scene: str | None) -> tuple[str, Path]:
    configs = _config_paths(camera_pose_dir)
    if not configs:
        raise SessionError(f"{camera_pose_dir / 'intrinsics'}: no <scene>_config.json file")
    if scene is not None:
        if scene not in configs:
            raise SessionError(f"{camera_pose_dir / 'intrinsics'}: no config for scene {scene!r} "
                               f"(have {sorted(configs)})")
        return scene, configs[scene]
    if len(configs) > 1:
        raise SessionError(f"{camera_pose_dir / 'intrinsics'}: several scenes {sorted(configs)}; "
                           "pick one with scene=")
    (only, path), = configs.items()
    return only, path


def _number(d: Mapping, key: str, path: Path, where: str) -> float:
    if not isinstance(d, Mapping) or key not in d:
        raise SessionError(f"{path}: missing key {where}.{key}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SessionError(f"{path}: {where}.{key} must be a finite number, got {v!r}")
    return float(v)


def read_camera_pose(camera_pose_dir: str | os.PathLike, *, scene: str | None = None,
                     image_sizes_px: Sequence[tuple[int, int]] | tuple[int, int] = (1920, 1080),
                     ) -> CameraPose:
    """Read one scene's config JSON and extrinsics, scaled to the images.

    Parameters
    ----------
    camera_pose_dir : path
        The ``camera_pose`` directory (holding ``intrinsics/`` and ``extrinsics/``).
    scene : str, optional
        Which ``<scene>_config.json`` to use; needed only when there are several.
    image_sizes_px : (width, height) or sequence of them per camera index
        Image size the intrinsics describe. Config values are multiplied by
        ``1 / CONFIG_SCALE`` (0.5: never floored, which would move the principal point).

    Returns
    -------
    CameraPose
    """
    camera_pose_dir = Path(camera_pose_dir)
    scene, config_path = _pick_scene(camera_pose_dir, scene)
    cfg = load_json(config_path)
    if not isinstance(cfg, dict):
        raise SessionError(f"{config_path}: expected a JSON object at the top level")
    for key in ("camera_config", "device_calibration"):
        if not isinstance(cfg.get(key), dict):
            raise SessionError(f"{config_path}: missing key {key}")
    camera_config, device_calibration = cfg["camera_config"], cfg["device_calibration"]
    try:
        keys = sorted(int(k) for k in camera_config)
    except ValueError:
        raise SessionError(f"{config_path}: camera_config keys must be camera indices "
                           f"0…N−1, got {sorted(camera_config)}") from None
    n = len(keys)
    if n == 0 or keys != list(range(n)):
        raise SessionError(f"{config_path}: camera_config keys must be 0…N−1, got {keys}")
    if len(image_sizes_px) == 2 and all(isinstance(v, (int, np.integer)) for v in image_sizes_px):
        sizes = [tuple(image_sizes_px)] * n
    else:
        sizes = list(image_sizes_px)
        if len(sizes) != n:
            raise SessionError(f"{config_path}: {n} cameras but {len(sizes)} image sizes given")

    factor = 1.0 / CONFIG_SCALE
    serials, intrinsics, optimal = [], [], []
    for k in range(n):
        serial = str(camera_config[str(k)])
        entry = device_calibration.get(serial)
        where = f"device_calibration[{serial!r}]"
        if not isinstance(entry, dict):
            raise SessionError(f"{config_path}: missing key {where} (camera {k})")
        for sub in ("intrinsics", "distortion", "optimal_intrinsics"):
            if not isinstance(entry.get(sub), dict):
                raise SessionError(f"{config_path}: missing key {where}.{sub}")
        raw = [_number(entry["intrinsics"], key, config_path, f"{where}.intrinsics")
               for key in _INTRINSIC_KEYS]
        raw_opt = [_number(entry["optimal_intrinsics"], key, config_path,
                           f"{where}.optimal_intrinsics") for key in _INTRINSIC_KEYS]
        dist = [_number(entry["distortion"], key, config_path, f"{where}.distortion")
                for key in _DIST_KEYS]
        w, h = (int(s) for s in sizes[k])
        serials.append(serial)
        K = check_camera_matrix(_K_matrix(*(v * factor for v in raw)), (w, h), f"{config_path}: {where}.intrinsics")
        K_opt = check_camera_matrix(_K_matrix(*(v * factor for v in raw_opt)), (w, h),
                                    f"{config_path}: {where}.optimal_intrinsics")
        check_finite(dist, None, f"{config_path}: {where}.distortion")
        intrinsics.append(Intrinsics(w, h, K, np.array(dist)))
        optimal.append(Intrinsics(w, h, K_opt, np.zeros(8)))

    extrinsics_path = camera_pose_dir / "extrinsics" / f"extrinsics_{scene}.npy"
    poses = _read_extrinsics(extrinsics_path, n) if extrinsics_path.exists() else None
    return CameraPose(scene, serials, intrinsics, optimal, poses, config_path, extrinsics_path)


def _read_extrinsics(path: Path, n_cameras: int) -> np.ndarray:
    poses = load_npy(path, "extrinsics")
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise SessionError(f"{path}: shape {poses.shape}, expected (N, 4, 4) world→camera poses")
    if poses.shape[0] != n_cameras:
        raise SessionError(f"{path}: {poses.shape[0]} poses for {n_cameras} cameras")
    if not np.issubdtype(poses.dtype, np.floating):
        raise SessionError(f"{path}: dtype {poses.dtype}, expected float poses")
    for k, T in enumerate(poses):
        check_rigid(T, f"{path}: pose {k}")
    return poses.astype(np.float64)


def _peek_camera_count(config_path: Path) -> int:
    cfg = load_json(config_path)
    if not isinstance(cfg, dict) or not isinstance(cfg.get("camera_config"), dict):
        raise SessionError(f"{config_path}: missing key camera_config")
    return len(cfg["camera_config"])
