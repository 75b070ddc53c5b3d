"""Rig calibration against ground truth: solvers, accuracy, and the joint refinement against the
pairwise-only pose tree (figures for docs/accuracy.md); and the held-out rig of
:mod:`sim.heldout` (another renderer, board and lenses), old chain against the joint refinement.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_rig.py [solvers|accuracy|refinement]
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_rig.py heldout [--root DIR] [--seeds 1,2,3]
        [--scale 1.0] [--supersample 2] [--render-only]
"""
import sys, time, json, os, itertools, statistics
import numpy as np
import _common  # noqa: F401  (puts the repository on sys.path)
from sim.rig_observations import BOARD_POINTS, scenario as _scenario
import calibrate.rig.pipeline as rig
from calibrate.camera import invert_pose, rotation_angle_deg
from calibrate.rig import calibrate_rig, RigConfig

_pose_tree = rig._pose_tree
_pose_tree_done = [0.0]


def _timed_pose_tree(*args, **kwargs):
    """The poses chained along the pose tree are the pairwise-only result
    (``RigCalibration.initial_world_to_camera``): the time until the tree is what it costs."""
    out = _pose_tree(*args, **kwargs)
    _pose_tree_done[0] = time.perf_counter()
    return out


rig._pose_tree = _timed_pose_tree


def worst_pair_error(cams, world_to_camera):
    """Worst relative pose error over the camera pairs: (rotation deg, b's centre in a's frame mm)."""
    truth = {c.info.name: c.world_to_color for c in cams}
    rot_deg = centre_mm = 0.0
    for a, b in itertools.combinations(world_to_camera, 2):
        est = world_to_camera[a] @ invert_pose(world_to_camera[b])
        true = truth[a] @ invert_pose(truth[b])
        rot_deg = max(rot_deg, rotation_angle_deg(est[:3, :3] @ true[:3, :3].T))
        centre_mm = max(centre_mm, float(np.linalg.norm(est[:3, 3] - true[:3, 3]) * 1e3))
    return rot_deg, centre_mm


def run(seed, frames, noise, mode, solver="auto"):
    intr_kind = "true" if mode == "fixed-true" else "zhang"
    cams, _, obs, intr = _scenario(seed, frames, noise, intrinsics=intr_kind)
    cfg = {"refine-radial": RigConfig(solver=solver),
           "refine-all": RigConfig(solver=solver, refine_distortion="all"),
           "fixed-zhang": RigConfig(solver=solver, refine_intrinsics=False),
           "fixed-true": RigConfig(solver=solver, refine_intrinsics=False)}[mode]
    t = time.perf_counter()
    res = calibrate_rig(obs, intr, BOARD_POINTS, config=cfg)
    total = time.perf_counter() - t
    rot, tr = worst_pair_error(cams, res.world_to_camera)
    pair_rot, pair_tr = worst_pair_error(cams, res.initial_world_to_camera)
    fx = max(abs(rc.K[0, 0] / c.truth.color.K[0, 0] - 1) * 100 for c, rc in zip(cams, res.cameras))
    cxy = max(np.abs(rc.K[:2, 2] - c.truth.color.K[:2, 2]).max() for c, rc in zip(cams, res.cameras))
    ba = res.solver
    ba_time = ba["time_s"] + ba.get("poses_first", {}).get("time_s", 0)
    ba_nfev = ba["nfev"] + ba.get("poses_first", {}).get("nfev", 0)
    return dict(seed=seed, frames=frames, noise=noise, mode=mode, solver=ba["solver"],
                rot=rot, tr=tr, pair_rot=pair_rot, pair_tr=pair_tr, pair_s=_pose_tree_done[0] - t,
                fx=fx, cxy=cxy, rms=res.rms_px, loop_rot=res.loop_closure_rotation_deg,
                loop_tr=res.loop_closure_translation_mm, total_s=total, ba_s=ba_time, nfev=ba_nfev,
                status=ba["status"], n_params=ba["n_params"], n_res=ba["n_residuals"],
                rot_std=max(c.rotation_std_deg for c in res.cameras),
                tr_std=max(c.translation_std_mm for c in res.cameras))


def show(r):
    print(f"{r['frames']:4d} {str(r['noise']):11s} {r['mode']:13s} {r['solver']:12s} rot {r['rot']:.4f}° "
          f"tr {r['tr']:6.2f} mm fx {r['fx']:.3f}% c {r['cxy']:.2f}px rms {r['rms']:.3f} "
          f"loop {r['loop_rot']:.4f}°/{r['loop_tr']:.2f}mm σ {r['rot_std']:.4f}°/{r['tr_std']:.2f}mm "
          f"BA {r['ba_s']:.2f}s nfev {r['nfev']} status {r['status']} total {r['total_s']:.2f}s "
          f"({r['n_params']}×{r['n_res']}); pairwise only: rot {r['pair_rot']:.4f}° tr {r['pair_tr']:6.2f} mm "
          f"{r['pair_s']:.2f}s", flush=True)


def refinement_table(rows):
    """Joint refinement against the pairwise-only poses: worst over the seeds, median time."""
    def cell(rs, rot, tr, s):
        return (f"{max(r[rot] for r in rs):.3f}° / {max(r[tr] for r in rs):.1f} mm / "
                f"{statistics.median(r[s] for r in rs):.2f} s")
    lines = ["| board instants | pairwise only | joint, lenses as given | joint, lenses refined (default) "
             "| true lenses: pairwise only | true lenses: joint |", "|---|---|---|---|---|---|"]
    for frames in sorted({r["frames"] for r in rows}):
        mode = {m: [r for r in rows if r["frames"] == frames and r["mode"] == m]
                for m in ("refine-radial", "fixed-zhang", "fixed-true")}
        lines.append(f"| {frames} | {cell(mode['refine-radial'], 'pair_rot', 'pair_tr', 'pair_s')} | "
                     f"{cell(mode['fixed-zhang'], 'rot', 'tr', 'total_s')} | "
                     f"{cell(mode['refine-radial'], 'rot', 'tr', 'total_s')} | "
                     f"{cell(mode['fixed-true'], 'pair_rot', 'pair_tr', 'pair_s')} | "
                     f"{cell(mode['fixed-true'], 'rot', 'tr', 'total_s')} |")
    return "\n".join(lines)


def accuracy_table(rows):
    """Lenses refined with the rig (the default), seed 0: worst pair and lens error per board
    count at each noise level, and the time of the 0.1 px run."""
    def cell(r):
        return f"{r['rot']:.3g}° / {r['tr']:.3g} mm / {r['fx']:.2g} % / {r['cxy']:.2g} px"
    lines = ["| board instants | 0.1 px noise: rotation / centre / fx / cx,cy | 0.1–0.5 px noise | time |",
             "|---|---|---|---|"]
    for frames in sorted({r["frames"] for r in rows}):
        at = {tuple(r["noise"]): r for r in rows if r["frames"] == frames and r["mode"] == "refine-radial"}
        lines.append(f"| {frames} | {cell(at[(0.1, 0.1)])} | {cell(at[(0.1, 0.5)])} | {at[(0.1, 0.1)]['total_s']:.1f} s |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# held-out rig (sim.heldout): the old chain against the joint refinement
# --------------------------------------------------------------------------------------------

def _heldout_observations(root):
    """Detections of every image under root (cached beside them: detection is not what is timed)."""
    import pickle
    from pathlib import Path
    import cv2
    from calibrate.targets import detect, parse_board
    root = Path(root)
    truth = json.loads((root / "truth.json").read_text())
    board = parse_board(truth["board"])
    cache = root / "detections.pkl"
    if cache.exists():
        return truth, board, *pickle.loads(cache.read_bytes())
    out = []
    for kind in ("rig", "single"):
        obs = {}
        for cam in truth["cameras"]:
            obs[cam] = {}
            for p in sorted((root / kind / cam).glob("*.png")):
                d = detect(board, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
                if d is not None and len(d.ids):
                    obs[cam][p.stem] = (d.ids, d.corners)
        out.append(obs)
    cache.write_bytes(pickle.dumps(tuple(out)))
    return truth, board, *out


def _zhang(truth, board, single):
    """``station-calibrate intrinsics`` on each camera's single views."""
    from calibrate.intrinsics import View, calibrate_intrinsics
    from calibrate.camera import Intrinsics
    intr, models = {}, {}
    for cam, c in truth["cameras"].items():
        size = tuple(c["image_size"])
        views = [View(f, board.object_points(i), uv) for f, (i, uv) in single[cam].items()]
        r = calibrate_intrinsics(views, size, board=truth["board"])
        intr[cam] = Intrinsics(*size, r.K, np.asarray(r.dist).ravel())
        models[cam] = r.model
    return intr, models


#: The rig stage as it was before the joint refinement (issue 13): soft-L1, every corner alike,
#: σ²(JᵀJ)⁻¹ with one σ from the median residual, the given lens model kept.
OLD_RIG = dict(robust_loss="soft_l1", weight_views=False, uncertainty="gauss", select_distortion=False)


_ZHANG: dict = {}


def heldout_run(root, method):
    from sim.heldout import calibration_errors
    truth, board, rig_obs, single = _heldout_observations(root)
    key = str(root)
    if key not in _ZHANG:
        t = time.perf_counter()
        _ZHANG[key] = (*_zhang(truth, board, single), time.perf_counter() - t)
    intr, models, zhang_s = _ZHANG[key]
    t = time.perf_counter() - zhang_s          # the intrinsics stage is part of every chain's time
    if method == "old":
        res = calibrate_rig(rig_obs, intr, board, config=RigConfig(**OLD_RIG))
    elif method == "joint":
        res = calibrate_rig(rig_obs, intr, board, views=single)
    elif method == "joint-gauss":
        res = calibrate_rig(rig_obs, intr, board, views=single, config=RigConfig(uncertainty="gauss"))
    elif method in ("joint-lens-fixed-sigma", "old-lens-fixed"):
        # the σ a calibration reports when it takes its lenses as exact: the pose block of the
        # information with the lens unknowns held (conditioned on), not marginalised
        if method == "old-lens-fixed":
            res = calibrate_rig(rig_obs, intr, board, config=RigConfig(refine_intrinsics=False, **OLD_RIG))
        else:
            res = calibrate_rig(rig_obs, intr, board, views=single)
            fixed = calibrate_rig(rig_obs, {c.name: c.intrinsics for c in res.cameras}, board, views=single,
                                  config=RigConfig(refine_intrinsics=False, uncertainty="gauss", select_distortion=False))
            for c, f in zip(res.cameras, fixed.cameras):
                c.rotation_std_deg, c.translation_std_mm, c.intrinsics_std = f.rotation_std_deg, f.translation_std_mm, {}
    else:
        raise ValueError(method)
    total = time.perf_counter() - t
    doc = {"cameras": [{"name": c.name, "K": c.K, "world_to_camera": c.world_to_camera} for c in res.cameras]}
    err = calibration_errors(truth, doc)
    ratios = []
    for c in res.cameras[1:]:
        e = err[c.name]
        ratios += [e["rotation_deg"] / max(c.rotation_std_deg, 1e-12), e["centre_mm"] / max(c.translation_std_mm, 1e-12)]
        for k in ("cx", "cy"):
            if c.intrinsics_std.get(k):
                ratios.append(abs(e[f"{k}_px"]) / c.intrinsics_std[k])
    worst = lambda k: max(abs(v[k]) for v in err.values())
    sel = {c: v["model"] for c, v in (res.solver.get("distortion_selection") or {}).items()}
    return dict(seed=truth["seed"], method=method, models=models, joint_models=sel, time_s=total,
                fx_pct=max(worst("fx_pct"), worst("fy_pct")), cxy_px=max(worst("cx_px"), worst("cy_px")),
                rot_deg=worst("rotation_deg"), centre_mm=worst("centre_mm"),
                rot_std_deg=max(c.rotation_std_deg for c in res.cameras),
                centre_std_mm=max(c.translation_std_mm for c in res.cameras),
                ratio_median=float(np.median(ratios)), ratio_max=float(np.max(ratios)),
                per_camera={c.name: dict(err[c.name], rotation_std_deg=c.rotation_std_deg,
                                         centre_std_mm=c.translation_std_mm, **{f"{k}_std_px": v for k, v in c.intrinsics_std.items()})
                            for c in res.cameras},
                rms_px=res.rms_px)


def heldout_table(rows):
    lines = ["| method | seed | worst fx/fy | worst cx/cy | worst rotation | worst centre | σ claimed (rot / centre, worst camera) "
             "| \|error\| / σ, median / max | time |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['seed']} | {r['fx_pct']:.3f} % | {r['cxy_px']:.2f} px | {r['rot_deg']:.3f}° | "
                     f"{r['centre_mm']:.2f} mm | {r['rot_std_deg']:.3f}° / {r['centre_std_mm']:.2f} mm | "
                     f"{r['ratio_median']:.1f} / {r['ratio_max']:.1f} | {r['time_s']:.1f} s |")
    return "\n".join(lines)


def heldout_main(argv):
    import argparse
    from pathlib import Path
    from sim.heldout import make_rig_scene, write_rig_scene
    p = argparse.ArgumentParser(prog="accuracy_rig.py heldout")
    p.add_argument("--root", default="/tmp/heldout_bench")
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--supersample", type=int, default=2)
    p.add_argument("--render-only", action="store_true")
    p.add_argument("--methods", default="old,old-lens-fixed,joint,joint-gauss,joint-lens-fixed-sigma")
    a = p.parse_args(argv)
    rows = []
    for seed in (int(s) for s in a.seeds.split(",")):
        root = Path(a.root) / f"seed{seed}"
        if not (root / "truth.json").exists():
            t = time.perf_counter()
            write_rig_scene(root, make_rig_scene(seed, scale=a.scale), supersample=a.supersample)
            print(f"seed {seed}: rendered in {time.perf_counter() - t:.0f} s", flush=True)
        if a.render_only:
            continue
        for m in a.methods.split(","):
            r = heldout_run(root, m)
            rows.append(r)
            print(json.dumps({k: v for k, v in r.items() if k != "per_camera"}), flush=True)
    if rows:
        print(heldout_table(rows))
        out = Path(a.root) / f"heldout_{a.seeds.replace(',', '_')}.json"
        out.write_text(json.dumps(rows, indent=1))
        print(f"wrote {out}")


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "accuracy"
    rows = []
    if what == "heldout":
        heldout_main(sys.argv[2:])
        sys.exit(0)
    if what == "solvers":
        for frames in (40, 80):
            for mode in ("fixed-zhang", "refine-radial"):
                for solver in ("dense", "sparse_raw", "sparse_block", "sparse"):
                    r = run(0, frames, (0.1, 0.5), mode, solver)
                    show(r); rows.append(r)
        for frames in (240, 480):
            for solver in ("sparse",):
                r = run(0, frames, (0.1, 0.5), "refine-radial", solver)
                show(r); rows.append(r)
    elif what == "refinement":
        for frames in (60, 120, 240):
            for mode in ("refine-radial", "fixed-zhang", "fixed-true"):
                for seed in (0, 1, 2):
                    r = run(seed, frames, (0.1, 0.5), mode)
                    show(r); rows.append(r)
        print(refinement_table(rows))
    else:
        for noise in ((0.1, 0.1), (0.1, 0.5)):
            for frames in (60, 120, 240, 480):
                for mode in ("refine-radial", "refine-all", "fixed-zhang", "fixed-true"):
                    r = run(0, frames, noise, mode)
                    show(r); rows.append(r)
        print(accuracy_table(rows))
    os.makedirs("/tmp/rigbench", exist_ok=True)
    json.dump(rows, open(f"/tmp/rigbench/{what}.json", "w"), indent=1)
