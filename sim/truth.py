"""Comparisons of a station result with the simulator's ground truth (the demo prints them)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from calibrate.calibration import read_calibration
from calibrate.camera import Intrinsics, invert_pose, project, rotation_angle_deg

__all__ = ["calibration_errors", "truth_calibration", "alignment_errors", "truth_mesh", "lens_errors",
           "registration_surface_error_mm", "lens_of", "transform_error"]


def calibration_errors(calibration_json: Path, sim_session: Path) -> dict[str, dict[str, float]]:
    """Per camera: error of its pose relative to the first camera (rotation deg, camera-centre
    mm — a rig calibration's world is its first camera, the simulator's is the room), and of
    fx, fy (%) and cx, cy (px) against the true colour lens."""
    cal = read_calibration(calibration_json)
    poses = cal.require_poses()
    truth = {c["name"]: c for c in json.loads((Path(sim_session) / "ground_truth" / "cameras.json").read_text())["cameras"]}
    ref = cal.names[0]
    T_ref_est = poses[ref]
    T_ref_true = np.array(truth[ref]["world_to_color"])
    out = {}
    for c in cal.cameras:
        t = truth[c.name]
        rel_est = poses[c.name] @ invert_pose(T_ref_est)      # first camera → this one
        rel_true = np.array(t["world_to_color"]) @ invert_pose(T_ref_true)
        out[c.name] = {
            "rotation_deg": rotation_angle_deg((rel_est @ invert_pose(rel_true))[:3, :3]),
            "translation_mm": float(np.linalg.norm(invert_pose(rel_est)[:3, 3] - invert_pose(rel_true)[:3, 3]) * 1e3),
            **_lens_error(c.K, t["color"])}
    return out


def truth_calibration(sim_session: Path) -> dict:
    """A calibration.json of the simulator's true lenses, depth→colour and poses (world = the
    room). It describes a session's ``rgbd/`` only once finalize has registered it with this
    calibration (``finalize(…, calibration=…)``): the simulator finalizes with the units'
    factory calibration, as a capture is."""
    cams = json.loads((Path(sim_session) / "ground_truth" / "cameras.json").read_text())["cameras"]
    return {"format": "station-calibration", "world": "simulator room (ground truth)", "source": "ground truth",
            "cameras": [{"name": c["name"], "serial": c["serial"],
                         "image_size": [c["color"]["width_px"], c["color"]["height_px"]],
                         "K": c["color"]["K"], "dist": c["color"]["dist"], "K_optimal": c["K_optimal"],
                         "world_to_camera": c["world_to_color"],
                         "depth": {"image_size": [c["depth"]["width_px"], c["depth"]["height_px"]],
                                   "K": c["depth"]["K"], "dist": c["depth"]["dist"]},
                         "depth_to_color": c["depth_to_color"], "depth_source": "ground truth"} for c in cams],
            "depth_bias": {c["name"]: {"scale": c["depth_model"]["scale"], "offset_mm": c["depth_model"]["offset_mm"]}
                           for c in cams}}


def alignment_errors(align_json: Path, sim_session: Path, calibration: dict | Path) -> dict[str, float]:
    """The alignment against the simulator's mesh←room similarity, end to end: per camera the
    aligned pose (calibration ∘ alignment) against the true pose in the mesh frame, worst
    rotation (deg) and camera centre (mm, metres of the room); scale error (%)."""
    al = json.loads(Path(align_json).read_text())
    gt = json.loads((Path(sim_session) / "ground_truth" / "photogrammetry.json").read_text())
    poses = read_calibration(calibration).require_poses()
    truth = {c["name"]: np.array(c["world_to_color"]) for c in
             json.loads((Path(sim_session) / "ground_truth" / "cameras.json").read_text())["cameras"]}
    M_est = np.array(al["mesh_from_old_world"]["matrix"])
    M_gt = np.array(gt["mesh_from_world"])
    s_est, s_gt = al["mesh_from_old_world"]["scale"], gt["scale"]
    rot, centre = 0.0, 0.0
    for name, T_est in poses.items():
        C_est = M_est[:3, :3] @ invert_pose(T_est)[:3, 3] + M_est[:3, 3]
        C_gt = M_gt[:3, :3] @ invert_pose(truth[name])[:3, 3] + M_gt[:3, 3]
        centre = max(centre, float(np.linalg.norm(C_est - C_gt) / s_gt * 1e3))
        R_est = T_est[:3, :3] @ (M_est[:3, :3] / s_est).T        # mesh → camera rotation
        R_gt = truth[name][:3, :3] @ (M_gt[:3, :3] / s_gt).T
        rot = max(rot, rotation_angle_deg(R_est @ R_gt.T))
    return {"rotation_deg": rot, "translation_mm": centre, "scale_pct": float((s_est / s_gt - 1) * 100)}


def truth_mesh(sim_session: Path, n: int, *, frame: str = "room") -> tuple[np.ndarray, np.ndarray]:
    """The scene's true geometry at frame ``n``: vertices (V, 3) metres and triangles, in the
    simulator's room frame, or with ``frame="mesh"`` in the photogrammetry mesh's frame in
    metres — the world an aligned calibration puts the rig in."""
    import open3d as o3d
    m = o3d.io.read_triangle_mesh(str(Path(sim_session) / "ground_truth" / "mesh" / f"{n}.ply"))
    V, F = np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)
    if frame == "mesh":
        gt = json.loads((Path(sim_session) / "ground_truth" / "photogrammetry.json").read_text())
        M = np.array(gt["mesh_from_world"])
        V = (V @ M[:3, :3].T + M[:3, 3]) / gt["scale"]
    elif frame != "room":
        raise ValueError(f"frame must be 'room' or 'mesh', got {frame!r}")
    return V, F


def _lens_error(K_est, true: dict) -> dict[str, float]:
    K, Kt = np.asarray(K_est), np.asarray(true["K"])
    return {"fx_pct": float((K[0, 0] / Kt[0, 0] - 1) * 100), "fy_pct": float((K[1, 1] / Kt[1, 1] - 1) * 100),
            "cx_px": float(K[0, 2] - Kt[0, 2]), "cy_px": float(K[1, 2] - Kt[1, 2])}


def transform_error(est, true) -> dict[str, float]:
    """How far a 4×4 rigid transform is from the true one: rotation ``deg`` and translation ``mm``."""
    D = invert_pose(np.asarray(true)) @ np.asarray(est)
    return {"deg": rotation_angle_deg(D[:3, :3]), "mm": float(np.linalg.norm(D[:3, 3]) * 1e3)}


def lens_errors(sim_session: Path, calibration_json: Path | None = None) -> dict[str, dict]:
    """Per camera, what the unit's factory calibration gets wrong and, with a calibration, what
    is left after it: colour and depth lens (``color``/``depth``: fx, fy %, cx, cy px) and
    depth→colour (``depth_to_color``: deg, mm), under ``factory`` and ``calibrated``."""
    truth = json.loads((Path(sim_session) / "ground_truth" / "cameras.json").read_text())["cameras"]
    cal = {}
    if calibration_json is not None:
        cal = {c.name: c for c in read_calibration(calibration_json).cameras}
    out = {}
    for t in truth:
        f = t["factory"]
        row = {"factory": {"color": _lens_error(f["color"]["K"], t["color"]),
                           "depth": _lens_error(f["depth"]["K"], t["depth"]),
                           "depth_to_color": transform_error(f["depth_to_color"], t["depth_to_color"])}}
        c = cal.get(t["name"])
        if c is not None:
            row["calibrated"] = {"color": _lens_error(c.K, t["color"])}
            if c.depth is not None:
                row["calibrated"]["depth"] = _lens_error(c.depth.K, t["depth"])
            if c.depth_to_color is not None:
                row["calibrated"]["depth_to_color"] = transform_error(c.depth_to_color, t["depth_to_color"])
        out[t["name"]] = row
    return out


def lens_of(d: dict) -> Intrinsics:
    """A lens as ground truth writes it (``Intrinsics.to_dict``) or as calibration.json does
    (``image_size``, ``K``, ``dist``: a camera's colour lens, or its ``depth`` entry)."""
    if "width_px" in d:
        return Intrinsics.from_dict(d)
    return Intrinsics(*d["image_size"], np.asarray(d["K"]), np.asarray(d["dist"]))


def registration_surface_error_mm(sim_session: Path, cam: str, depth, depth_to_color, n: int = 1,
                                  *, color: Intrinsics | None = None, step: int = 2) -> float:
    """How far a registration puts depth from the true surface, mm (median).

    The frame's noise-free true depth is registered as finalize registers it: back-projected
    through the depth lens ``depth`` (Intrinsics), moved by ``depth_to_color`` and projected
    through the colour lens ``color`` (the true one when None) into the colour image. Each
    registered pixel is then read as that colour pixel means it: back-projected through the true
    colour lens at its registered depth and placed in the room by the true colour pose; the
    median distance to the true mesh. A perfect registration gives 0, so sensor noise and the
    depth bias, which every registration shares, are left out, and so is an error of the colour
    lens that depth→colour compensates (the registered depth still lands on the colour pixel
    that sees its point)."""
    import open3d as o3d
    from .kinect import camera_rays
    from .validate import gt_depth, smooth_mask

    t = {c["name"]: c for c in json.loads((Path(sim_session) / "ground_truth" / "cameras.json").read_text())["cameras"]}[cam]
    z = gt_depth(sim_session, cam, n, "depth")
    rays, ok = camera_rays(depth)
    sel = np.flatnonzero(ok & smooth_mask(z, 0.03).ravel())[::step]
    P = rays[sel].astype(np.float64) * z.ravel()[sel, None]
    D2C = np.asarray(depth_to_color)
    P = P @ D2C[:3, :3].T + D2C[:3, 3]
    if color is not None:
        true_color = Intrinsics.from_dict(t["color"])
        uv = project(P, color.K, color.dist)
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), true_color.K, true_color.dist).reshape(-1, 2)
        P = np.c_[xy, np.ones(len(xy))] * P[:, 2:3]
    T = invert_pose(np.asarray(t["world_to_color"]))
    P = P @ T[:3, :3].T + T[:3, 3]
    V, F = truth_mesh(sim_session, n)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(P.astype(np.float32))).numpy()
    return float(np.median(d) * 1e3)
