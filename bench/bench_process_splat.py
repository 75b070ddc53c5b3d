"""Splats and views of one frameset: the measured view-dependence (SH degree) per frame, the
flatness limit swept, and what each output of ``make_splat`` / ``make_views`` costs
(docs/accuracy.md, "Processing (issue 6)" → "Splats and views"; docs/benchmarks.md,
"Processing (issue 6)" → "Splats and views (one frameset)").

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_process_splat.py SIM_SESSION [--frames 1,2,3]
        [--repeat 2] [--depth-bias raw|removed] [--as-finalized] [--json FILE]

SIM_SESSION is a ``station-sim make`` session; its true calibration (world = the room) is
used, so only the splat step is measured: a copy is first finalized with it (the simulator
finalizes with the units' factory calibration), unless ``--as-finalized``. ``--depth-bias raw`` (default) keeps the depth as the
sensor reported it; ``removed`` lets ``open_scene`` take the true bias out, once.

- View-dependence: ``process.splat.view_dependence`` of each frame's views on the 2 cm
  initial cloud (``SplatConfig()``'s voxel) of the frame's fused 5 mm cloud, as
  ``make_splat`` runs it; then on the first frame with the flat-texture slope limit
  (``SplatConfig.flat_dn_per_px``) swept over 0.25, 0.5, 1, 2 levels/px and none.
- Time (first frame, median and range of ``--repeat`` runs): the 5 mm fusion, then
  ``make_splat``'s own stage times (its ``time_s``: voxel, view-dependence, COLMAP model with
  the images hard-linked, transforms.json, splat PLY at the measured degree), ``make_splat``
  with the images encoded again as PNG (no ``image_paths``), the splat PLY at degree 3, and
  ``make_views`` (74 poses; once per session).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine, median, truth_registered  # noqa: E402

FLAT_LIMITS = (0.25, 0.5, 1.0, 2.0, float("inf"))


def spread(xs: list[float]) -> str:
    return f"{median(xs):.2f} ({min(xs):.2f}–{max(xs):.2f})"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("--frames", default=None, help="comma list (default: every frame)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--depth-bias", choices=("raw", "removed"), default="raw")
    ap.add_argument("--as-finalized", action="store_true",
                    help="the session's rgbd/ as finalized (factory registration), not a copy registered with the truth")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from capture.session import rgb_relpath
    from process.ptcl import PtclConfig, fuse, voxel_downsample
    from process.scene import open_scene
    from process.splat import SplatConfig, make_splat, view_dependence, write_splat_ply
    from process.views import make_views
    from sim.truth import truth_calibration
    cfg = SplatConfig()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if a.as_finalized:
            src, cal = a.session, tmp / "calibration.json"
            cal.write_text(json.dumps(truth_calibration(a.session)))
        else:
            src, cal = truth_registered(a.session, tmp / "registered")
        scene = open_scene(src, calibration=cal, depth_bias=a.depth_bias == "removed")
        frames = [int(x) for x in a.frames.split(",")] if a.frames else scene.frames
        vd_rows, clouds = [], {}
        for n in frames:
            views, missing = scene.views(n)
            t = time.perf_counter()
            cloud = fuse(views, PtclConfig(voxel_m=0.005))
            fuse_s = time.perf_counter() - t
            clouds[n] = (views, cloud, fuse_s)
            init = voxel_downsample(cloud, cfg.voxel_m)
            vd = view_dependence(views, init, cfg)
            vd_rows.append({"frame": n, "view_dependence_p90_dn": vd["view_dependence_dn"], "spread_p90_dn": vd["spread_dn"],
                            "noise_dn": vd["noise_dn"], "points": vd["points"], "measured_points": vd["measured_points"],
                            "sh_degree": vd["sh_degree"], "why": vd["why"], "missing": missing})
            print(vd_rows[-1], flush=True)
        first = frames[0]
        views, cloud, _ = clouds[first]
        init = voxel_downsample(cloud, cfg.voxel_m)
        sweep = []
        for limit in FLAT_LIMITS:
            vd = view_dependence(views, init, replace(cfg, flat_dn_per_px=limit))
            sweep.append({"flat_dn_per_px": "none" if limit == float("inf") else limit,
                          "view_dependence_p90_dn": vd["view_dependence_dn"], "measured_points": vd["measured_points"],
                          "sh_degree": vd["sh_degree"]})
            print(sweep[-1], flush=True)
        images = {v.camera: scene.root / rgb_relpath(v.camera, first) for v in views}
        runs: dict[str, list[float]] = {}
        sizes = {}
        for k in range(a.repeat):
            t = time.perf_counter()
            fused = fuse(views, PtclConfig(voxel_m=0.005))
            runs.setdefault("fuse 5 mm", []).append(time.perf_counter() - t)
            t = time.perf_counter()
            rec = make_splat(views, fused, cfg, tmp / f"linked_{k}", first, image_paths=images)
            runs.setdefault("make_splat (images hard-linked)", []).append(time.perf_counter() - t)
            for stage, s in rec["time_s"].items():
                runs.setdefault(f"  {stage}", []).append(s)
            ply = Path(rec["splat_ply"])
            pts3d = Path(rec["colmap_dir"]) / "sparse" / "0" / "points3D.txt"
            sizes = {"splats": rec["splats"], "sh_degree": rec["sh_degree"], "splat_ply_MB": ply.stat().st_size / 1e6,
                     "points3D_txt_MB": pts3d.stat().st_size / 1e6}
            t = time.perf_counter()
            make_splat(views, fused, cfg, tmp / f"encoded_{k}", first)
            runs.setdefault("make_splat (images encoded as PNG)", []).append(time.perf_counter() - t)
            t = time.perf_counter()
            p3 = write_splat_ply(tmp / f"degree3_{k}.ply", voxel_downsample(fused, cfg.voxel_m), 3)
            runs.setdefault("splat PLY, degree 3 (with its 2 cm voxel)", []).append(time.perf_counter() - t)
            sizes["splat_ply_degree3_MB"] = p3.stat().st_size / 1e6
            t = time.perf_counter()
            vrec = make_views(scene, 50, 42, tmp / f"views_{k}", frame=first)
            runs.setdefault("make_views (once per session)", []).append(time.perf_counter() - t)
            sizes["poses"] = sum(vrec["counts"].values())
            for d in tmp.glob(f"*_{k}"):
                if d.is_dir():
                    shutil.rmtree(d)
        time_rows = [{"step": k, "s": spread(v), "runs_s": [round(x, 3) for x in v]} for k, v in runs.items()]
    result = {"machine": machine(), "session": str(a.session), "depth_bias": a.depth_bias, "frames": frames,
              "registration": "as finalized" if a.as_finalized else "true calibration",
              "repeat": a.repeat, "sizes": sizes, "view_dependence": vd_rows, "flat_sweep": sweep, "time": time_rows}
    emit(result, [("view-dependence per frame", vd_rows, ["frame", "view_dependence_p90_dn", "spread_p90_dn", "noise_dn",
                                                          "measured_points", "sh_degree"]),
                  (f"flat slope limit, frame {first}", sweep, ["flat_dn_per_px", "view_dependence_p90_dn",
                                                              "measured_points", "sh_degree"]),
                  (f"time, frame {first}, median (range) of {a.repeat}", time_rows, ["step", "s"])], a.json)


if __name__ == "__main__":
    main()
