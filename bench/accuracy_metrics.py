"""The metrics on the synthetic lab against its ground truth, and what they cost
(docs/accuracy.md, "Metrics (issue 7)").

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_metrics.py SIM_SESSION [--mesh MESH.ply] \
        [--parts gcs,siti,geometry,vti,render,threshold,perturb] [--depth-bias raw|removed] [--as-finalized] [--out DIR]

SIM_SESSION is a ``station-sim make`` output (its ground_truth/ is read). MESH is a TSDF mesh
of its first frame; without ``--mesh`` the bench makes it (``process.tsdf.tsdf_mesh`` of the
same views at ``--tsdf-voxel``, 2 cm by default), so mesh and clouds share one depth.

The true calibration carries the simulator's per-unit depth bias, and ``open_scene`` removes a
calibration's bias itself. ``--depth-bias raw`` (the default: the depth as the sensor reports
it, what docs/accuracy.md's metrics table measures) opens the scene without it; ``removed``
lets ``open_scene`` remove it, once. A ``--mesh`` made by ``station-process run`` has it
removed unless that ran with ``--no-depth-bias``.

The depth is registered with the true calibration first (a copy of the session finalized with
it: the simulator finalizes with the units' imperfect factory calibration), unless
``--as-finalized``; a ``--mesh`` should come from such a registration too.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from _common import truth_registered  # also puts the repository on sys.path

from process.metrics._io import load_mesh
from capture._io import jsonable
from process.ptcl import PtclConfig, fuse
from process.scene import open_scene
from sim.truth import truth_calibration


def open_bench_scene(session: Path, calibration: Path, depth_bias: str):
    """The scene the metrics are measured on: ``depth_bias`` "raw" keeps the depth as the
    sensor reported it; "removed" lets ``open_scene`` take the calibration's bias out (once:
    nothing here removes it again)."""
    if depth_bias not in ("raw", "removed"):
        raise ValueError(f"--depth-bias {depth_bias!r}: 'raw' or 'removed'")
    scene = open_scene(session, calibration=calibration, depth_bias=depth_bias == "removed")
    if depth_bias == "removed" and (lacking := [c for c in scene.cameras if c not in scene.depth_bias]):
        raise ValueError(f"{calibration}: no depth_bias for {lacking}")
    return scene


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("--mesh", type=Path, default=None)
    ap.add_argument("--tsdf-voxel", type=float, default=0.02, help="voxel (m) of the mesh made without --mesh")
    ap.add_argument("--depth-bias", choices=("raw", "removed"), default="raw")
    ap.add_argument("--as-finalized", action="store_true",
                    help="the session's rgbd/ as finalized (factory registration), not a copy registered with the truth")
    ap.add_argument("--parts", default="gcs,siti,geometry,vti,render,threshold,perturb")
    ap.add_argument("--out", type=Path, default=Path("bench_out/metrics"))
    ap.add_argument("--scale", type=float, default=0.25)
    a = ap.parse_args()
    parts = set(a.parts.split(","))
    a.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp())
    if a.as_finalized:
        src, cal = a.session, work / "calibration.json"
        cal.write_text(json.dumps(truth_calibration(a.session)))
    else:
        src, cal = truth_registered(a.session, work)
    scene = open_bench_scene(src, cal, a.depth_bias)
    views = {n: scene.views(n)[0] for n in scene.frames}
    out: dict = {"session": str(a.session), "depth_bias": a.depth_bias,
                 "registration": "as finalized" if a.as_finalized else "true calibration",
                 "depth_bias_removed": {c: list(b) for c, b in scene.depth_bias.items()}}
    if a.mesh is not None:
        mesh = load_mesh(a.mesh)
        out["mesh"] = str(a.mesh)
    else:
        from process.metrics._io import mesh_from_arrays
        from process.tsdf import MeshConfig, tsdf_mesh
        t = time.perf_counter()
        V, T, C, _ = tsdf_mesh(views[scene.frames[0]], MeshConfig(voxel_m=a.tsdf_voxel))
        mesh = mesh_from_arrays(V, T, C)
        out["mesh"] = {"tsdf_voxel_m": a.tsdf_voxel, "frame": scene.frames[0], "triangles": len(T),
                       "seconds": round(time.perf_counter() - t, 2)}
    print(json.dumps({k: out[k] for k in ("depth_bias", "mesh")}), flush=True)

    def timed(name, fn):
        t = time.perf_counter()
        r = fn()
        out[name] = jsonable(r) | {"seconds": round(time.perf_counter() - t, 2)}
        print(json.dumps({name: out[name]}, default=str)[:3000], flush=True)

    if "gcs" in parts:
        from process.metrics.gcs import gcs
        gt = load_mesh(a.session / "ground_truth" / "mesh" / f"{scene.frames[0]}.ply")
        photo = load_mesh(next((a.session / "photogrammetry").glob("*/*.obj")))
        timed("gcs_tsdf", lambda: gcs(mesh.vertices, mesh.triangles).to_dict() | {"triangles_in_file": len(mesh.triangles)})
        timed("gcs_tsdf_natural_log", lambda: gcs(mesh.vertices, mesh.triangles, log_base="e").to_dict())
        timed("gcs_ground_truth_mesh", lambda: gcs(gt.vertices, gt.triangles).to_dict())
        timed("gcs_photogrammetry_mesh_units", lambda: gcs(photo.vertices, photo.triangles).to_dict())

    if "siti" in parts:
        from process.metrics.siti import SiTiAccumulator
        def siti():
            res = {}
            for cam in scene.cameras:
                c, d = SiTiAccumulator("colour"), SiTiAccumulator("depth")
                paper = SiTiAccumulator("depth", holes="counted")
                for n in scene.frames:
                    for v in views[n]:
                        if v.camera == cam:
                            c.add(v.color)
                            d.add(v.depth_mm)
                            paper.add(v.depth_mm)
                res[cam] = {"colour": c.result().to_dict(), "depth": d.result().to_dict(),
                            "depth_holes_counted": paper.result().to_dict()}
            return res
        timed("siti", siti)

    clouds = {n: fuse(views[n], PtclConfig(voxel_m=0.01)) for n in scene.frames}
    if "geometry" in parts:
        from process.metrics.geometry import compare
        gt = load_mesh(a.session / "ground_truth" / "mesh" / f"{scene.frames[0]}.ply")
        timed("fused_cloud_vs_truth", lambda: compare(clouds[scene.frames[0]], gt).in_mm())
        timed("tsdf_mesh_vs_truth", lambda: compare(mesh, gt).in_mm())

    if "vti" in parts and len(scene.frames) > 1:
        from process.metrics.vti import vti
        timed("vti", lambda: vti([clouds[n] for n in scene.frames]).to_dict())
        timed("vti_least_squares", lambda: vti([clouds[n] for n in scene.frames], robust_k_m=None).to_dict())
        timed("vti_still", lambda: {"vti_mm": vti([clouds[scene.frames[0]], clouds[scene.frames[0]]]).vti_mm})

    if "render" in parts or "threshold" in parts:
        from process.metrics.dataset import render_camera, session_poses
        poses = session_poses(scene)
        K, size = render_camera(scene, a.scale)

    if "render" in parts:
        from process.metrics.render import MeshRendering, PointCloudRenderer
        from process.metrics.ssim import multiview_ssim, multiview_summary

        def render_times():
            res = {}
            for name, r in (("tsdf_mesh", MeshRendering(mesh)), ("fused_cloud_1cm", PointCloudRenderer(clouds[scene.frames[0]]))):
                t = time.perf_counter()
                for T in poses["random"][:10]:
                    r.render(K, T, *size)
                res[name + "_s_per_view"] = (time.perf_counter() - t) / 10
            s = multiview_summary(multiview_ssim(MeshRendering(mesh), PointCloudRenderer(clouds[scene.frames[0]]),
                                                 poses, K, size))
            res["cloud_vs_mesh"] = {"ssim_mv": s["ssim_mv"]} | {k: {"ssim": v["ssim"], "psnr_db": v["psnr_db"], "views": v["views"]}
                                                                 for k, v in s["pose_types"].items()}
            return res
        timed("render", render_times)

    if "threshold" in parts:
        from process.metrics.dataset import deep_dive_plot
        from process.metrics.decimate import gcs_ssim_threshold
        from process.metrics.plots import write_png
        for search in ("ladder", "bisect"):
            def run(search=search):
                r = gcs_ssim_threshold(mesh, poses, K, size, search=search, timeout_s=600, measure_bytes=search == "ladder")
                if search == "ladder":
                    write_png(a.out / "gcs_deep_dive.png", deep_dive_plot(r))
                return r.to_dict()
            timed(f"gcs_ssim_{search}", run)

    if "perturb" in parts:
        from process.metrics.perturb import perturbation_analysis, perturbation_plot
        from process.metrics.plots import write_png

        def perturb():
            rows = perturbation_analysis(views[scene.frames[0]], geometries=("ptcl", "mesh"),
                                         progress=lambda r: print(r, flush=True))
            write_png(a.out / "perturbation.png", perturbation_plot(rows))
            return [r.__dict__ for r in rows]
        timed("perturbation", perturb)

    (a.out / "accuracy_metrics.json").write_text(json.dumps(jsonable(out), indent=1))


if __name__ == "__main__":
    main()
