"""Calibration health (``station-calibrate check``) against knocked cameras on the simulator.

Each run makes small quarter-resolution capture sessions (actors walking), checks them with
their true start calibration (the morning's, perfect) and judges the result against
``ground_truth/bumps.json``:

    python bench/accuracy_bump.py bumps --sizes 0.2:0,0:5,0.5:10,0.1:2 --frames 12 --at 7 --json out.json
    python bench/accuracy_bump.py still --seeds 0-9 --frames 9 --json out.json
    python bench/accuracy_bump.py plot --size 0.2:5 --frames 15 --at 8 --png docs/img/check_health.png

    python bench/accuracy_bump.py real --seeds 0-3

``real``: the real Azure Kinect capture (``../shared/data/real/azure_kinect``) re-seen after a
0.3° / 6 mm knock in each seed's direction (:func:`sim.bump.reseen_rgbd`, fresh depth noise
on every frame), registered with and without the colour term against the truth.
``--depth-only`` checks without the colour term (the knob ``CheckConfig.use_color``);
``--scale`` sets the sessions' resolution (quarter by default; the tags need more).

``bumps``: one session per size, every camera knocked by that size at frameset ``--at``
(each camera's check is its own, so four knocks at once are four trials); per camera the
detection delay (framesets from the knock to the end of the window that revealed it), the
frameset reported, and the repaired pose's error. ``still``: unbumped sessions, one per
seed, and what the check flagged on them. ``plot``: the per-window health signal.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import _common  # noqa: F401  (puts the repository on sys.path)
import numpy as np

from calibrate.camera import invert_pose, rotation_angle_deg
from calibrate.check import CheckConfig, check_session
from sim.bump import parse_bump
from sim.make import make_session
from sim.truth import truth_calibration

CAMERAS = ("cam0", "cam1", "cam2", "cam3")


def _session(root: Path, name: str, *, seed: int, frames: int, bumps=(), scale: float = 0.25) -> tuple[Path, Path]:
    out = root / name
    make_session(out, frames=frames, seed=seed, progress=False, scale=scale, workers=2,
                 bumps=tuple(parse_bump(b) for b in bumps))
    cal = root / f"{name}_calibration.json"
    cal.write_text(json.dumps(truth_calibration(out)))
    return out, cal


def _pose_error(est, true) -> tuple[float, float]:
    est, true = np.asarray(est), np.asarray(true)
    return (rotation_angle_deg(est[:3, :3] @ true[:3, :3].T),
            float(np.linalg.norm(invert_pose(est)[:3, 3] - invert_pose(true)[:3, 3]) * 1e3))


def _sizes(spec: str) -> list[tuple[float, float]]:
    return [tuple(float(x) for x in s.split(":")) for s in spec.split(",") if s]


def run_bumps(args, root: Path) -> dict:
    rows = []
    cfg = CheckConfig(window=args.window, use_color=not args.depth_only)
    for k, (deg, mm) in enumerate(_sizes(args.sizes)):
        specs = [f"{c}:{deg:g}deg:{mm:g}mm@{args.at}" for c in CAMERAS]
        t0 = time.perf_counter()
        session, cal = _session(root, f"bump{k}", seed=args.seed + k, frames=args.frames, bumps=specs,
                                scale=args.scale)
        t_sim = time.perf_counter() - t0
        res, _ = check_session(session, calibration=cal, config=cfg)
        truth = {b["camera"]: b for b in json.loads((session / "ground_truth" / "bumps.json").read_text())["bumps"]}
        start = {c["name"]: np.array(c["world_to_color"]) for c in
                 json.loads((session / "ground_truth" / "cameras.json").read_text())["cameras"]}
        found = {m.camera: m for m in res.moved}
        for cam in CAMERAS:
            m = found.get(cam)
            row = {"size": f"{deg:g}° / {mm:g} mm", "camera": cam, "seed": args.seed + k,
                   "status": res.cameras[cam].status, "sim_s": round(t_sim, 1),
                   "s_per_window": round(res.seconds_per_window, 2)}
            if m is not None:
                rot, centre = _pose_error(m.world_to_camera, truth[cam]["world_to_color_after"])
                row.update({"found_at": m.frameset, "delay_framesets": m.detected_at - args.at,
                            "est_deg": round(m.rotation_deg, 3), "est_mm": round(m.translation_mm, 2),
                            "repair_err_deg": round(rot, 3), "repair_err_mm": round(centre, 2)})
                # the tags in the window that confirmed it: as the old pose has them, and after the repair
                w = next((w for w in res.cameras[cam].windows if w["last"] == m.detected_at), {})
                if w.get("tags"):
                    row.update({"tags": w["tags"], "tag_px": w["tag_px"], "tags_3d": w.get("tags_3d", 0),
                                "tag_px_repaired": w.get("tag_px_estimated")})
            rot0, centre0 = _pose_error(start[cam], truth[cam]["world_to_color_after"])
            row.update({"unrepaired_err_deg": round(rot0, 3), "unrepaired_err_mm": round(centre0, 2)})
            rows.append(row)
    return {"rows": rows, "frames": args.frames, "at": args.at, "window": args.window}


def run_still(args, root: Path) -> dict:
    lo, hi = (int(x) for x in args.seeds.split("-"))
    rows = []
    cfg = CheckConfig(window=args.window, use_color=not args.depth_only)
    for seed in range(lo, hi + 1):
        session, cal = _session(root, f"still{seed}", seed=seed, frames=args.frames, scale=args.scale)
        res, _ = check_session(session, calibration=cal, config=cfg)
        worst = max((w for h in res.cameras.values() for w in h.windows), key=lambda w: w["rotation_deg"],
                    default={})
        worst_shift = max((w["shift_mm"] or 0 for h in res.cameras.values() for w in h.windows), default=0)
        rows.append({"seed": seed, "false_alarms": len(res.moved),
                     "flagged": ", ".join(f"{m.camera}@{m.frameset}" for m in res.moved) or "-",
                     "cannot_judge": ", ".join(c for c, h in res.cameras.items() if h.status == "cannot judge") or "-",
                     "largest_turn_deg": worst.get("rotation_deg"), "largest_shift_mm": worst_shift,
                     "s_per_window": round(res.seconds_per_window, 2)})
        shutil_rm(session)
    return {"rows": rows, "frames": args.frames, "window": args.window}


def shutil_rm(path: Path) -> None:
    import shutil
    shutil.rmtree(path, ignore_errors=True)


def run_plot(args, root: Path) -> dict:
    from process.metrics.plots import line_plot, panel, write_png
    deg, mm = _sizes(args.size)[0]
    session, cal = _session(root, "plot", seed=args.seed, frames=args.frames,
                            bumps=[f"cam1:{deg:g}deg:{mm:g}mm@{args.at}"])
    res, _ = check_session(session, calibration=cal, config=CheckConfig(window=args.window, use_color=not args.depth_only))
    cfg = CheckConfig()
    charts = []
    for key, thr, what in (("rotation_deg", cfg.rotation_deg, "turn against the background (deg)"),
                           ("shift_mm", cfg.shift_mm, "shift of the camera's view (mm)")):
        series = {cam: ([w["last"] for w in h.windows], [w[key] for w in h.windows]) for cam, h in res.cameras.items()}
        charts.append(line_plot(series, title=f"cam1 knocked {deg:g} deg / {mm:g} mm at frameset {args.at}; "
                                              f"dashed: threshold", xlabel="last frameset of the window",
                                ylabel=what, hline=thr, size_px=(620, 400)))
    write_png(args.png, panel(charts, columns=2))
    return {"png": args.png, "moved": res.to_dict()["moved"],
            "windows": {c: h.windows for c, h in res.cameras.items()}}


def run_real(args, root: Path) -> dict:
    import cv2

    from calibrate.check import Background, DepthImage, _grid, register
    from capture.mkv import kinect_calibration
    from capture.register import register_frame
    from sim.bump import Bump, bump_delta, remeasured_depth, reseen_rgbd
    real = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "azure_kinect"
    f = kinect_calibration(json.loads((real / "calibration.json").read_text()), "720P", "NFOV_UNBINNED")
    color, depth, K = register_frame(cv2.imread(str(real / "color_0000.jpg")),
                                     cv2.imread(str(real / "depth_0000.png"), cv2.IMREAD_UNCHANGED), f)
    cfg = CheckConfig()
    rng = np.random.default_rng(0)
    bg = Background.of_grids([_grid(DepthImage(remeasured_depth(depth, rng), K, color), cfg) for _ in range(3)])
    lo, hi = (int(x) for x in args.seeds.split("-"))
    rows = []
    for seed in range(lo, hi + 1):
        D = bump_delta(Bump("c", 0.3, 6.0, 1), seed=seed, index=0)
        col, dep = reseen_rgbd(color, depth, K, D)
        grids = [_grid(DepthImage(remeasured_depth(dep, rng), K, col), cfg) for _ in range(3)]
        t0 = time.perf_counter()
        by_depth = register(grids, bg, replace(cfg, use_color=False))
        t1 = time.perf_counter()
        both = register(grids, bg, cfg)
        t2 = time.perf_counter()
        row = {"seed": seed}
        for name, reg in (("depth", by_depth), ("colour", both)):
            rot, centre = _pose_error(_change_matrix(reg.change), D)
            row.update({f"{name}_err_deg": round(rot, 4), f"{name}_err_mm": round(centre, 3)})
        row.update({"depth_s": round(t1 - t0, 2), "colour_and_depth_s": round(t2 - t1, 2)})
        rows.append(row)
    return {"rows": rows, "knock": "0.3° / 6 mm", "frames": 3}


def _change_matrix(change) -> np.ndarray:
    from calibrate.check import apply_change
    return apply_change(np.eye(4), change)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    b = sub.add_parser("bumps")
    b.add_argument("--sizes", default="0.2:0,0:5,0.5:10,0.1:2", help="DEG:MM,… knock sizes")
    b.add_argument("--frames", type=int, default=12)
    b.add_argument("--at", type=int, default=7)
    s = sub.add_parser("still")
    s.add_argument("--seeds", default="0-9")
    s.add_argument("--frames", type=int, default=9)
    g = sub.add_parser("plot")
    g.add_argument("--size", default="0.2:5")
    g.add_argument("--frames", type=int, default=15)
    g.add_argument("--at", type=int, default=8)
    g.add_argument("--png", default="docs/img/check_health.png")
    r = sub.add_parser("real")
    r.add_argument("--seeds", default="0-3")
    for q in (b, s, g, r):
        q.add_argument("--window", type=int, default=3)
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--json", default=None)
        q.add_argument("--depth-only", action="store_true", help="register by depth alone (no colour term)")
        q.add_argument("--scale", type=float, default=0.25, help="the sessions' resolution (default quarter)")
    args = p.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        doc = {"bumps": run_bumps, "still": run_still, "plot": run_plot, "real": run_real}[args.what](args, Path(tmp))
    doc.update({"machine": _common.machine(), "elapsed_s": round(time.perf_counter() - t0, 1)})
    if "rows" in doc:
        print(_common.md_table(doc["rows"], list(doc["rows"][0])))
    print(json.dumps({k: v for k, v in doc.items() if k != "rows"}, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
