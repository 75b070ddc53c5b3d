"""Rig calibration against ground truth: solvers, accuracy, and the joint refinement against the
pairwise-only pose tree (figures for docs/accuracy.md).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_rig.py [solvers|accuracy|refinement]
"""
import sys, time, json, os, itertools, statistics
sys.path.insert(0, "tests")
import numpy as np
from test_calib_rig import _scenario, BOARD_POINTS
import calibrate.rig as rig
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


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "accuracy"
    rows = []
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
    os.makedirs("/tmp/rigbench", exist_ok=True)
    json.dump(rows, open(f"/tmp/rigbench/{what}.json", "w"), indent=1)
