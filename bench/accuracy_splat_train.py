"""Trained splats on the synthetic lab against the simulator's truth at novel views
(docs/accuracy.md, "Trained splats (issue 16)").

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_splat_train.py table --scale 0.0833 \
        --iterations 300,1000 --sh 0,1 [--work DIR] [--json FILE]
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_splat_train.py warm --scale 0.0833 \
        --iterations 600 [--work DIR] [--json FILE]

A two-frame capture of the lab is made with ``station-sim``'s renderer at ``--scale`` of the
Kinect's 1920 × 1080 (0.0833: 160 × 90), finalized with its true calibration (world = the
room) and kept in ``--work`` for the next run. Each frame's splats start from its fused cloud
at ``--voxel`` (the initialisation ``make_splat`` writes, opacity 0.1, k-NN scales); they are
trained on the four cameras; the evaluation views are the pose variants no camera had
(``process.views.pose_variants``: each camera shifted 10 cm four ways, the four midpoints, and
``--n-random`` random cameras in the scene's box), rendered noise-free by ``sim.novel``
through the first camera's lens at the same scale.

- ``table``: iterations × SH degree at this scale → PSNR / SSIM (trained and init, mean over
  the evaluation views, per kind too), training time, Gaussians, PLY size; and the sizes per
  component of the reference PLY (the paper's Table 5 row).
- ``warm``: frame 2 trained from scratch and warm-started from frame 1's trained splats
  (``process.splat_train.warm_start``), the same schedule, the warm one stopped at the time
  from-scratch training took for ``--iterations``; the held-out PSNR curves of both, the
  iterations the warm start needs to reach scratch's final held-out PSNR, and the novel-view
  PSNR each reaches.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, md_table  # noqa: E402


def make_lab(work: Path, scale: float) -> Path:
    """The two-frame lab capture at ``scale``, finalized with its true calibration (cached)."""
    from capture.finalize import finalize
    from sim.make import make_session
    from sim.truth import truth_calibration
    session = work / f"lab_capture_scale{scale:g}"
    if (session / ".truth_finalized").exists():
        return session
    if session.exists():
        import shutil
        shutil.rmtree(session)
    make_session(session, sequence="capture", frames=2, seed=0, progress=False, scale=scale, workers=1)
    cal = work / f"truth_calibration_{scale:g}.json"
    cal.write_text(json.dumps(truth_calibration(session)))
    finalize(session, calibration=cal, progress=False)
    (session / ".truth_finalized").touch()
    return session


def frame_inputs(scene, n: int, voxel_m: float, sh_degree: int):
    from process.ptcl import PtclConfig, fuse, voxel_downsample
    from process.splat import splat_fields
    views, _ = scene.views(n)
    cloud = voxel_downsample(fuse(views, PtclConfig(voxel_m=0.005)), voxel_m)
    return views, splat_fields(cloud, sh_degree)


def references(session: Path, scene, views, n: int, n_random: int):
    from process.ptcl import PtclConfig, fuse
    from process.views import pose_variants, scene_bounds
    from sim.novel import truth_references, world_of
    lo, hi, centre = scene_bounds(fuse(views, PtclConfig(voxel_m=0.05)).points)
    T = np.array([v.world_to_camera for v in views])
    variants = pose_variants(T, lo, hi, centre, n_random=n_random, seed=42)
    poses = {k: variants[k] for k in ("shifted", "interpolated", "random")}
    v0 = views[0]
    w, h = v0.size
    return truth_references(world_of(session), n, poses, v0.K, w, h)


def summarise(rows: list[dict]) -> dict:
    out = {}
    for label in ("trained", "init"):
        for m in ("psnr_db", "ssim"):
            out[f"{label}_{m}"] = float(np.mean([r[label][m] for r in rows]))
    for kind in sorted({r["kind"] for r in rows}):
        sel = [r for r in rows if r["kind"] == kind]
        out[f"{kind}_gain_db"] = float(np.mean([r["trained"]["psnr_db"] - r["init"]["psnr_db"] for r in sel]))
    return out


def table(args) -> dict:
    from process.scene import open_scene
    from process.splat_train import TrainConfig, evaluate, params_from_fields, train, train_views
    session = make_lab(Path(args.work), args.scale)
    scene = open_scene(session)
    views, fields = frame_inputs(scene, 1, args.voxel, 3)
    refs = references(session, scene, views, 1, args.n_random)
    tv = train_views(views, 1.0)
    rows = []
    for sh in args.sh:
        for iters in args.iterations:
            cfg = replace(TrainConfig(), iterations=iters, densify_from=min(500, iters // 4),
                          densify_until=iters // 2, max_gaussians=args.budget, threads=args.threads,
                          device=args.device, patience=10_000)
            res = train(tv, fields, sh, cfg)
            init = params_from_fields(fields, 0, res.params["means"].device)
            ev = evaluate(res.params, init, sh, 0, refs)
            n = res.gaussians
            floats = 3 + 3 + 3 * (sh + 1) ** 2 + 1 + 3 + 4
            h, w = tv[0].image.shape[:2]
            row = {"scale": args.scale, "backend": res.backend, "size_px": f"{w}×{h}", "sh": sh,
                   "iterations": res.iterations, "stop": res.stop, "gaussians": n, "train_s": res.time_s,
                   "ply_MB": n * floats * 4 / 1e6, **summarise(ev)}
            rows.append(row)
            print(md_table([row], list(row)), flush=True)
    return {"command": "table", "machine": machine(), "views": len(refs), "init_gaussians": len(fields["x"]),
            "rows": rows}


def warm(args) -> dict:
    from process.scene import open_scene
    from process.splat_train import TrainConfig, evaluate, params_from_fields, fields_from_params, train, \
        train_views, warm_start
    session = make_lab(Path(args.work), args.scale)
    scene = open_scene(session)
    sh = args.sh[0]
    iters = args.iterations[0]
    cfg = replace(TrainConfig(), iterations=iters, densify_from=min(500, iters // 4), densify_until=iters // 2,
                  max_gaussians=args.budget, threads=args.threads, device=args.device, patience=10_000,
                  eval_every=max(10, iters // 20))
    views1, fields1 = frame_inputs(scene, 1, args.voxel, sh)
    first = train(train_views(views1, 1.0), fields1, sh, cfg)
    views2, fields2 = frame_inputs(scene, 2, args.voxel, sh)
    refs = references(session, scene, views2, 2, args.n_random)
    tv2 = train_views(views2, 1.0)
    scratch = train(tv2, fields2, sh, cfg)
    warm_fields, counts = warm_start(fields_from_params(first.params, sh), fields2, views2, args.voxel)
    warmed = train(tv2, warm_fields, sh, cfg, time_budget_s=scratch.time_s)
    init = params_from_fields(fields2, 0, scratch.params["means"].device)
    ev_s = summarise(evaluate(scratch.params, init, sh, 0, refs))
    ev_w = summarise(evaluate(warmed.params, init, sh, 0, refs))
    target = scratch.heldout_psnr_db[-1][1]
    reach = next((it for it, p in warmed.heldout_psnr_db if p >= target), None)
    doc = {"command": "warm", "machine": machine(), "scale": args.scale, "sh": sh, "iterations": iters,
           "warm_counts": counts, "equal_time_s": scratch.time_s,
           "scratch": {**scratch.summary(), **ev_s}, "warm": {**warmed.summary(), **ev_w},
           "warm_iterations_to_scratch_heldout": reach,
           "novel_gain_db": ev_w["trained_psnr_db"] - ev_s["trained_psnr_db"]}
    print(json.dumps({k: v for k, v in doc.items() if k not in ("machine",)}, indent=1, default=str))
    return doc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=("table", "warm"))
    p.add_argument("--scale", type=float, default=1 / 12)
    p.add_argument("--iterations", type=lambda s: [int(x) for x in s.split(",")], default=[300, 1000])
    p.add_argument("--sh", type=lambda s: [int(x) for x in s.split(",")], default=[0])
    p.add_argument("--voxel", type=float, default=0.1, metavar="M")
    p.add_argument("--budget", type=int, default=20_000)
    p.add_argument("--n-random", type=int, default=8)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu", help="cpu, cuda or auto (gsplat's kernels on CUDA)")
    p.add_argument("--work", default="/tmp/splat_train_bench")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    Path(args.work).mkdir(parents=True, exist_ok=True)
    doc = table(args) if args.mode == "table" else warm(args)
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1, default=str) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
