"""The depth side of ``station-calibrate rig SESSION``: read the take's IR frames and raw depth,
find the board in IR, run :func:`calibrate.depth_camera.estimate_depth_calibration` per camera
with the rig's colour board poses, and shape the result for ``calibration.json``.

A camera whose calibrated registration fits the take worse than its factory one keeps the
factory lens and depth→colour (:func:`keep_factory`): the command prints it, never writes the
worse calibration silently.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import numpy as np

from calibrate.camera import dist8
from calibrate.depth_camera import (PARAM_NAMES, DepthCalibration, detect_ir, estimate_depth_calibration,
                                    format_depth_calibration, ir_guess)
from capture._io import jsonable
from capture.device import DepthGeometry

__all__ = ["session_depth_calibration", "keep_factory", "calibration_entry", "format_session_depth"]


def keep_factory(rec: DepthCalibration, why: str) -> DepthCalibration:
    """``rec`` with the factory depth lens and depth→colour, and the bias refitted for them (the
    check's factory-geometry fit), saying ``why``."""
    fac = rec.factory
    bias = rec.check.get("factory", {}).get("bias")
    scale, offset = (float(bias[0]), float(bias[1])) if bias else (1.0, 0.0)
    kept = {n: why for n in PARAM_NAMES if n not in ("scale", "offset")}
    std = {"scale": float("nan"), "offset_mm": float("nan"), "rotation_deg": 0.0, "translation_mm": 0.0,
           "fx_pct": 0.0, "fy_pct": 0.0, "cx_px": 0.0, "cy_px": 0.0}
    return replace(rec, depth=fac.depth, depth_to_color=fac.depth_to_color.copy(), scale=scale, offset_mm=offset,
                   source="factory", kept_factory=kept, warnings=list(rec.warnings) + [why], std=std,
                   scale_fitted=bool(bias) and rec.scale_fitted)


def _depth_is_raw(ses, cam: str) -> bool:
    """Whether the spool's depth is in the depth camera's own geometry (the journal says so)."""
    for rec in ses.journal():
        entry = (rec.get("cameras") or {}).get(cam) if isinstance(rec.get("cameras"), dict) else None
        if entry and entry.get("depth_geometry"):
            return entry["depth_geometry"] == DepthGeometry.DEPTH_CAMERA.value
    return True


def session_depth_calibration(ses, result, board, color_obs: Mapping, *, max_views: int = 40,
                              min_corners: int = 12, log=print) -> dict[str, DepthCalibration]:
    """Per camera of ``result`` (a :class:`calibrate.rig.RigCalibration` of session ``ses``'s
    spool), the depth calibration from the spool's IR frames and raw depth.

    ``color_obs``: camera → frame → (ids, corners_px), the colour detections the rig used.
    Board instants where the camera saw fewer than ``min_corners`` colour corners are skipped
    (their board pose is uncertain by millimetres); at most ``max_views`` per camera, spread
    evenly. Cameras absent from the session's rig record are left out.
    """
    if ses.rig is None:
        return {}
    infos = {c.name: c for c in ses.rig.cameras}
    read_ir = getattr(ses, "read_spool_ir", None)
    out: dict[str, DepthCalibration] = {}
    for cam in result.names:
        if cam not in infos:
            continue
        seen = {v.frame: v.n_corners for v in result.view_errors if v.camera == cam}
        # spool frames only: single views (``--views``) have no depth or IR
        frames = [f for f in result.board_to_world if isinstance(f, (int, np.integer)) and seen.get(f, 0) >= min_corners]
        if len(frames) > max_views:
            frames = [frames[i] for i in np.linspace(0, len(frames) - 1, max_views).round().astype(int)]
        raw = _depth_is_raw(ses, cam)
        cal = infos[cam].factory
        poses, ir, depth, col = {}, {}, {}, {}
        for f in frames:
            poses[f] = result.board_to_camera(cam, f)
            if f in color_obs.get(cam, {}):
                col[f] = color_obs[cam][f]
            try:
                _, d = ses.read_spool(cam, f)
            except (OSError, ValueError):
                d = None
            if raw and d is not None:
                depth[f] = d
            if read_ir is not None:
                img = read_ir(cam, f)
                if img is not None:
                    found = detect_ir(board, img, guess=ir_guess(cal, poses[f]))
                    if found is not None:
                        ir[f] = found
        if read_ir is not None:
            log(f"{cam}: board found in {len(ir)} of {len(frames)} IR frames")
        rec = estimate_depth_calibration(cam, cal, board, poses, ir_corners=ir, color_corners=col,
                                         depth=depth, color=result.camera(cam).intrinsics)
        if rec.worse_than_factory:
            rec = keep_factory(rec, "the calibrated registration fitted this take worse than the factory one: "
                                    "factory depth lens and depth→colour kept")
        out[cam] = rec
    return out


def calibration_entry(rec: DepthCalibration) -> dict:
    """The keys a camera of ``calibration.json`` gains (``station-capture finalize --calibration``
    reads ``depth`` and ``depth_to_color``)."""
    d = rec.depth
    fac = rec.factory
    return jsonable({
        "depth": {"image_size": [int(d.width_px), int(d.height_px)], "K": d.K.tolist(), "dist": dist8(d.dist).tolist()},
        "depth_to_color": rec.depth_to_color.tolist(),
        "depth_source": rec.source,
        "depth_std": rec.std,
        "depth_calibration": {"n_views": rec.n_views, "n_ir_views": rec.n_ir_views,
                              "n_plane_views": rec.n_plane_views, "views_needed": rec.views_needed,
                              "kept_factory": rec.kept_factory,
                              "warnings": rec.warnings, "check": rec.check, "rms_ir_px": rec.rms_ir_px,
                              "plane_residual_mm": rec.plane_residual_mm},
        "factory": {"depth": {"image_size": list(fac.depth.size), "K": fac.depth.K.tolist(),
                              "dist": fac.depth.dist.tolist()},
                    "depth_to_color": fac.depth_to_color.tolist()},
    })


def format_session_depth(recs: Mapping[str, DepthCalibration]) -> str:
    return "\n".join(format_depth_calibration(r) for r in recs.values())
