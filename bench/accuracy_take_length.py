"""Calibration take length against every error it fixes, on a simulated ChArUco take.

The take's first N framesets are calibrated as ``station-calibrate rig SESSION`` does (colour
lenses and poses by the joint refinement, then each camera's depth lens, depth→colour and
depth bias from its IR and raw depth); each result is judged against ``ground_truth/`` beside
the units' factory error, with the time of each step.

    python bench/accuracy_take_length.py demo_out/lab_charuco --lengths 24,48,72 --json out.json

(``demo_out/lab_charuco`` is the demo's take: ``make demo``, or
``python -m sim make demo_out/lab_charuco --sequence charuco --frames 72 --seed 0``.)
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401  (puts the repository on sys.path)
import cv2
import numpy as np

from calibrate.depth_rig import session_depth_calibration
from calibrate.rig import calibrate_rig, write_calibration
from calibrate.rig.command import _detect_each
from calibrate.targets import parse_board
from capture.session import open_session
from sim.truth import calibration_errors, lens_errors, lens_of, registration_surface_error_mm

TARGETS = {"color_fx_pct": 0.05, "color_cx_px": 0.5, "d2c_deg": 0.05, "d2c_mm": 1.0, "pose_deg": 0.05, "pose_mm": 2.0}


def colour_observations(ses, board) -> dict:
    """The board in every spooled colour frame, found as ``station-calibrate rig`` finds it."""
    def loader(cam, n):
        return lambda: cv2.imdecode(np.frombuffer(ses.read_spool(cam, n)[0], np.uint8), cv2.IMREAD_COLOR)
    return {cam: _detect_each(board, {n: loader(cam, n) for n in ses.spool_frames(cam)},
                              ses.cameras[cam].intrinsics.size, cam, "images", say=print) for cam in ses.camera_names}


def _worst(rows, key):
    return max(abs(r[key]) for r in rows)


def measure(root: Path, n_frames: int, obs: dict, board, spec: str) -> dict:
    ses = open_session(root)
    sub = {c: {f: v for f, v in o.items() if f <= n_frames} for c, o in obs.items()}
    intr = {c: ses.cameras[c].intrinsics for c in ses.camera_names}
    t0 = time.perf_counter()
    result = calibrate_rig(sub, intr, board)
    t_rig = time.perf_counter() - t0
    t0 = time.perf_counter()
    depth = session_depth_calibration(ses, result, board, sub, log=lambda *_: None)
    t_depth = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        write_calibration(result, tmp, board_spec=spec, plots=False,
                          depth_bias={c: d.depth_bias() for c, d in depth.items()}, depth_calibration=depth)
        cal_path = Path(tmp) / "calibration.json"
        lens = lens_errors(root, cal_path)
        pose = calibration_errors(cal_path, root)
        cal = {c["name"]: c for c in json.loads(cal_path.read_text())["cameras"]}
    cams = []
    for name, e in lens.items():
        f, c = e["factory"], e["calibrated"]
        reg = registration_surface_error_mm(root, name, lens_of(cal[name]["depth"]), cal[name]["depth_to_color"],
                                            color=lens_of(cal[name]))
        cams.append({"camera": name, "colour_views": result.camera(name).n_views,
                     "ir_views": depth[name].n_ir_views, "depth_source": depth[name].source,
                     "color_fx_pct": c["color"]["fx_pct"], "color_cx_px": max(abs(c["color"]["cx_px"]), abs(c["color"]["cy_px"])),
                     "factory_color_fx_pct": f["color"]["fx_pct"],
                     "factory_color_cx_px": max(abs(f["color"]["cx_px"]), abs(f["color"]["cy_px"])),
                     "depth_fx_pct": c["depth"]["fx_pct"], "factory_depth_fx_pct": f["depth"]["fx_pct"],
                     "depth_cx_px": max(abs(c["depth"]["cx_px"]), abs(c["depth"]["cy_px"])),
                     "factory_depth_cx_px": max(abs(f["depth"]["cx_px"]), abs(f["depth"]["cy_px"])),
                     "d2c_deg": c["depth_to_color"]["deg"], "d2c_mm": c["depth_to_color"]["mm"],
                     "factory_d2c_deg": f["depth_to_color"]["deg"], "factory_d2c_mm": f["depth_to_color"]["mm"],
                     "pose_deg": pose[name]["rotation_deg"], "pose_mm": pose[name]["translation_mm"],
                     "registration_mm": reg,
                     "kept_factory": sorted(depth[name].kept_factory)})
    worst = {k: _worst(cams, k) for k in ("color_fx_pct", "color_cx_px", "depth_fx_pct", "depth_cx_px", "d2c_deg",
                                          "d2c_mm", "pose_deg", "pose_mm", "registration_mm")}
    # what is left of each factory error (the goal: at most a third of it)
    ratio = {k: max(abs(r[k]) / max(abs(r["factory_" + k]), 1e-12) for r in cams)
             for k in ("color_fx_pct", "color_cx_px", "depth_fx_pct", "depth_cx_px", "d2c_deg", "d2c_mm")}
    return {"framesets": n_frames, "rig_s": t_rig, "depth_s": t_depth, "cameras": cams, "worst": worst,
            "left_of_factory": ratio,
            "min_colour_views": min(r["colour_views"] for r in cams), "min_ir_views": min(r["ir_views"] for r in cams),
            "meets": {k: worst[k] <= v for k, v in TARGETS.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session")
    p.add_argument("--lengths", default="24,48,72", help="framesets of the take to calibrate with")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    root = Path(a.session)
    ses = open_session(root)
    spec = ses.manifest["capture"]["calibration_board"]
    board = parse_board(spec)
    t0 = time.perf_counter()
    obs = colour_observations(ses, board)
    print(f"colour detection: {time.perf_counter() - t0:.0f} s for {sum(len(o) for o in obs.values())} views")
    rows = []
    for n in (int(x) for x in a.lengths.split(",")):
        r = measure(root, n, obs, board, spec)
        rows.append(r)
        w = r["worst"]
        print(f"{n:3d} framesets ({r['min_colour_views']}+ colour, {r['min_ir_views']}+ IR views per camera): "
              f"colour fx {w['color_fx_pct']:.3f} %, cx {w['color_cx_px']:.2f} px, depth fx {w['depth_fx_pct']:.3f} %, "
              f"cx {w['depth_cx_px']:.2f} px, d2c {w['d2c_deg']:.3f}° / {w['d2c_mm']:.2f} mm, pose {w['pose_deg']:.3f}° / "
              f"{w['pose_mm']:.2f} mm, registration {w['registration_mm']:.2f} mm; rig {r['rig_s']:.0f} s, "
              f"depth {r['depth_s']:.0f} s")
        print("      left of the factory error (worst camera): " +
              ", ".join(f"{k} {v:.2f}" for k, v in r["left_of_factory"].items()))
    factory = rows[-1]["cameras"]
    print("factory (worst): colour fx {:.3f} %, cx {:.2f} px, depth fx {:.3f} %, cx {:.2f} px, d2c {:.3f}° / {:.2f} mm".format(
        *(max(abs(c[k]) for c in factory) for k in ("factory_color_fx_pct", "factory_color_cx_px", "factory_depth_fx_pct",
                                                     "factory_depth_cx_px", "factory_d2c_deg", "factory_d2c_mm"))))
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
