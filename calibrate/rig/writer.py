"""The rig calibration as files: ``calibration.json`` (through :mod:`calibrate.calibration`), the
SceneHub4D ``camera_pose`` files and the plots."""
from __future__ import annotations

import re
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from calibrate.calibration import CALIBRATION_NAME, FORMAT, FORMAT_VERSION
from calibrate.calibration import write_calibration as write_calibration_file
from calibrate.camera import Intrinsics, optimal_intrinsics
from capture._io import jsonable

from .records import RigCalibration


_CAM_NAME = re.compile(r"^cam(\d+)$")


def _json_frame(f):
    return f if isinstance(f, (int, str)) and not isinstance(f, bool) else (int(f) if isinstance(f, np.integer) else str(f))


def _finite(x):
    return None if x is None or not np.isfinite(x) else float(x)


def calibration_dict(result: RigCalibration, *, serials=None, board_spec: str | None = None,
                     source: str | None = None, depth_bias: Mapping | None = None,
                     depth_calibration: Mapping | None = None) -> dict:
    """The ``calibration.json`` contents (see :func:`write_calibration`); ``depth_calibration``
    (camera → :class:`calibrate.depth_camera.DepthCalibration`) adds each camera's ``depth``,
    ``depth_to_color``, ``depth_source``, ``depth_std`` and ``factory``."""
    from calibrate.depth_rig import calibration_entry
    serial_of = _serial_map(result.names, serials)
    cams = []
    for c in result.cameras:
        w, h = c.image_size
        if c.dist.size and np.any(c.dist != 0):
            try:
                K_opt = optimal_intrinsics(c.K, c.dist, w, h, alpha=0.0)
            except ValueError:
                pts = result.corners_px.get(c.name, np.zeros((0, 2)))
                cells = np.unique(np.floor(pts / [w / 10, h / 10]).astype(int), axis=0) if len(pts) else []
                raise ValueError(
                    f"{c.name}: the calibrated lens (dist {np.round(c.dist, 4).tolist()}) folds over before the "
                    f"image border, so no undistorted image can be made; its corners cover {len(cells)} of 100 "
                    f"image cells: the distortion is extrapolated there. Add views with the board near the "
                    f"image edges and corners (or give intrinsics from station-calibrate intrinsics)") from None
        else:
            K_opt = c.K.copy()
        cams.append({
            "name": c.name, "serial": serial_of.get(c.name, ""), "image_size": [int(w), int(h)],
            "K": c.K.tolist(), "dist": c.dist.tolist(), "K_optimal": K_opt.tolist(),
            "world_to_camera": c.world_to_camera.tolist(),
            "rms_px": c.rms_px, "n_views": c.n_views, "n_corners": c.n_corners,
            "dropped_corners": c.dropped_corners, "intrinsics_refined": c.intrinsics_refined,
            "intrinsics_std_px": c.intrinsics_std,
            "pose_std": {"rotation_deg": c.rotation_std_deg, "translation_mm": c.translation_std_mm},
            "initial": {"K": c.initial_intrinsics.K.tolist(), "dist": c.initial_intrinsics.dist.tolist()},
            "rejected_views": {str(_json_frame(f)): why for f, why in c.rejected_views.items()},
        })
        if depth_calibration and c.name in depth_calibration:
            cams[-1].update(calibration_entry(depth_calibration[c.name]))
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "date": datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "board": board_spec, "world": result.world, "source": source,
        "cameras": cams,
        "pairs": [{"a": p.a, "b": p.b, "rms_px": p.rms_px, "n_frames": p.n_frames, "in_tree": p.in_tree,
                   "a_from_b": p.b_to_a.tolist()} for p in result.pairs],
        "unlinked_pairs": result.unlinked_pairs,
        "rms_px": result.rms_px,
        "loop_closure": {"rotation_deg": _finite(result.loop_closure_rotation_deg),
                         "translation_mm": _finite(result.loop_closure_translation_mm),
                         "cycles": [{"cameras": list(lc.cameras), "rotation_deg": lc.rotation_deg,
                                     "translation_mm": lc.translation_mm} for lc in result.loop_closures]},
        "views": [{"camera": v.camera, "frame": _json_frame(v.frame), "rms_px": v.rms_px, "max_px": v.max_px,
                   "n_corners": v.n_corners} for v in result.view_errors],
        "depth_bias": {cam: jsonable(b.to_dict()) for cam, b in (depth_bias or {}).items()},
        "solver": result.solver,
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in result.config.to_dict().items()},
    }


def _serial_map(names: list[str], serials) -> dict[str, str]:
    if serials is None:
        return {}
    if isinstance(serials, Mapping):
        return {n: str(serials[n]) for n in names if n in serials and serials[n] is not None}
    serials = list(serials)
    if len(serials) != len(names):
        raise ValueError(f"{len(serials)} serials for {len(names)} cameras")
    return {n: str(s) for n, s in zip(names, serials) if s is not None}


def write_calibration(result: RigCalibration, out_dir, *, serials=None, board_spec: str,
                      scene: str = "calibration", source: str | None = None, plots: bool = True,
                      depth_bias: Mapping | None = None, depth_calibration: Mapping | None = None) -> dict:
    """Write ``calibration.json``, the SceneHub4D ``camera_pose`` files and PNG plots.

    Parameters
    ----------
    result : RigCalibration
    out_dir : path
        Created if needed. Gets ``calibration.json``, ``camera_pose/intrinsics/<scene>_config.json``
        (values at 2× image scale, as published) and ``camera_pose/extrinsics/extrinsics_<scene>.npy``
        ((N, 4, 4) world→camera, metres), and ``plots/coverage_<cam>.png``, ``plots/view_errors.png``.
    serials : mapping of camera → serial, or a sequence in camera order, optional
        Device serials; the SceneHub4D config keys cameras by serial, so cameras without one
        are keyed by their name there (and have "" in calibration.json).
    board_spec : str
        The board, as ``calibrate.targets.parse_board`` reads it.
    scene : str
        Scene name of the SceneHub4D files.
    source : str, optional
        Where the observations came from (recorded in the JSON).
    depth_bias : mapping of camera → calibrate.depth_bias.DepthBias, optional
        Recorded under ``depth_bias`` (scale, offset_mm, their σ, …) per camera.
    depth_calibration : mapping of camera → calibrate.depth_camera.DepthCalibration, optional
        Each camera's depth lens and depth→colour (see :func:`calibration_dict`).

    Returns
    -------
    dict
        Paths written: ``calibration``, ``config``, ``extrinsics`` (None with ``scenehub4d_skipped``
        saying why when camera names are not cam0 … camN−1), ``plots`` (list).
    """
    from capture.session import write_camera_pose

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = calibration_dict(result, serials=serials, board_spec=board_spec, source=source, depth_bias=depth_bias,
                           depth_calibration=depth_calibration)
    path = write_calibration_file(out / CALIBRATION_NAME, doc)
    written: dict[str, Any] = {"calibration": path, "config": None, "extrinsics": None, "plots": []}
    names = result.names
    indices = [_CAM_NAME.match(n) for n in names]
    if all(indices) and sorted(int(m.group(1)) for m in indices) == list(range(len(names))):
        serial_of = _serial_map(names, serials)
        ser = [serial_of.get(n) or n for n in names]
        intr = [c.intrinsics for c in result.cameras]
        opt = [Intrinsics(c["image_size"][0], c["image_size"][1], np.asarray(c["K_optimal"]), np.zeros(8))
               for c in doc["cameras"]]
        cfg_path, ext_path = write_camera_pose(out, scene, names, ser, intr, opt,
                                               np.array([c.world_to_camera for c in result.cameras]))
        written["config"], written["extrinsics"] = cfg_path, ext_path
    else:
        written["scenehub4d_skipped"] = f"camera names {names} are not cam0 … cam{len(names) - 1}"
    if plots:
        from calibrate import plots as _plots
        written["plots"] = _plots.write_rig_plots(result, out / "plots")
    return written
