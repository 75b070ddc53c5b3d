"""``station-process``: point clouds, meshes, splats and pose variants of captured sessions, and
their metrics (parses and delegates)."""
from __future__ import annotations

import argparse
import json
import sys

from capture.cliutil import run

from .cliargs import numbers, open_from_args
from .compress.benchmark import PIPELINES as COMPRESS_PIPELINES, CompressConfig
from .scene import ProcessError


def _scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", help="a station session or a published SceneHub4D scene (the folder with rgbd/)")
    p.add_argument("--calibration", default=None,
                   help="calibration.json with the poses to use (e.g. station-align's, in the mesh frame)")
    p.add_argument("--camera-pose", default=None, metavar="DIR",
                   help="a camera_pose folder (published scenes keep it beside the scenes)")
    p.add_argument("--scene", default=None, help="which scene's camera files, when the folder has several")
    p.add_argument("--no-depth-bias", action="store_true",
                   help="keep the depth as measured (default: remove the calibration's per-camera depth bias)")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="station-process",
                                description="Representations of captured sessions: point clouds, TSDF meshes, "
                                            "Gaussian splats, camera pose variants.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("run", help="make the outputs of every frame (resumable, parallel)",
                       description="Writes the SceneHub4D geometry layout under OUT (default: the session). "
                                   "An output is kept while the digest of its inputs and settings recorded in "
                                   "process.json is unchanged and its files are whole, so an interrupted run "
                                   "resumes and a changed one re-makes what changed. A damaged input fails its "
                                   "frame (exit 2) unless --allow-missing-cameras.")
    _scene_args(r)
    r.add_argument("--frames", default=None, help="e.g. 1-100 or 1,5,9 (default: all)")
    r.add_argument("--outputs", default="ptcl,mesh,splat-init,views",
                   help="comma-separated: ptcl, mesh, splat (trained; includes splat-init), splat-init (the "
                        "initialisation, COLMAP and transforms.json), views (default: ptcl,mesh,splat-init,views: "
                        "training takes a GPU's minutes or a CPU's hours per 1080p frameset)")
    r.add_argument("--out", default=None, help="output root (default: the session)")
    r.add_argument("--preset", default="default", help="fast | default | best (docs/accuracy.md, Processing)")
    r.add_argument("--voxel", type=float, default=None, metavar="M", help="point-cloud voxel size (0: none)")
    r.add_argument("--tsdf-voxel", type=float, default=None, metavar="M", help="TSDF voxel size")
    r.add_argument("--depth-max", type=float, default=None, metavar="M", help="ignore depth beyond this")
    r.add_argument("--sh-degree", type=int, default=None, help="splat SH degree (default: from the scene)")
    r.add_argument("--splat-iterations", type=int, default=None, metavar="N",
                   help="training iterations (default: the preset's: fast 2000, default 7000, best 30000 = the "
                        "paper's); densification keeps its share of them")
    r.add_argument("--splat-scale", type=float, default=None, metavar="F",
                   help="train on the images resized by F (0 < F ≤ 1; default 1; CPU runs)")
    r.add_argument("--gaussian-budget", type=int, default=None, metavar="N", help="most Gaussians densification makes")
    r.add_argument("--splat-device", default=None, metavar="auto|cpu|cuda:N",
                   help="torch device of splat training (default auto: CUDA with gsplat's kernels when there, "
                        "else the CPU rasteriser)")
    r.add_argument("--no-warm-start", action="store_true",
                   help="train every frame from its initialisation (default: frame n + 1 from frame n's splats)")
    r.add_argument("--eval-views", default=None, metavar="DIR",
                   help="evaluate trained splats on the views of DIR/eval_views.json (e.g. python -m sim.novel's "
                        "truth at the pose variants); written to model_<f>/splat_eval.json")
    r.add_argument("--splat-leave-out", default=None, metavar="CAMERA",
                   help="train without CAMERA and evaluate on it (a real session's novel view)")
    r.add_argument("--lpips-weights", default=None, metavar="PTH",
                   help="LPIPS in splat_eval.json too: a local state dict of lpips.LPIPS(net='alex') "
                        "(README, Trained splats; it cannot be downloaded here)")
    r.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    r.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run frames as tasks of this Dask scheduler (workers must see the same files)")
    r.add_argument("--allow-missing-cameras", action="store_true",
                   help="make a frame without a camera whose input file is damaged (recorded in process.json) "
                        "instead of failing the frame")
    r.add_argument("--device", default="cpu", metavar="auto|cpu|cuda:N",
                   help="Open3D device for the mesh's TSDF fusion and extraction (default cpu; auto: CUDA when "
                        "this Open3D sees a GPU, else CPU)")
    r.add_argument("--no-progress", action="store_true",
                   help="no progress (default: a bar on a terminal, else a line every 30 s; both with the take's ETA)")
    v = sub.add_parser("views", help="camera pose variants: original, shifted, interpolated, random",
                       description="Writes camera_pose/cam_views/<scene>/ with the SceneHub4D names, plus JSON.")
    _scene_args(v)
    v.add_argument("--n-random", type=int, default=50)
    v.add_argument("--seed", type=int, default=42)
    v.add_argument("--interpolation", choices=["station", "toolkit"], default="station",
                   help="interpolated cameras halfway between the centres (station) or the published toolkit's "
                        "mean world→camera translation (toolkit: to compare metrics with its figures)")
    v.add_argument("--out", default=None, help="output root (default: the session)")
    c = sub.add_parser("compress", help="compression benchmark (Section 5): Draco meshes against H.265 depth",
                       description="Bitrate against multi-view SSIM, Chamfer and RMSE of every pipeline point "
                                   "(docs/accuracy.md, Compression). Writes compress.json, compress.md and "
                                   "fig9_compression.png under --out; a re-run into the same --out makes only "
                                   "the points whose inputs or settings changed.")
    _scene_args(c)
    d = CompressConfig()

    def listed(values) -> str:
        return ",".join(f"{v:g}" for v in values)
    c.add_argument("--frames", default=None, help="e.g. 1-30 (default: all; every camera must have every frame)")
    c.add_argument("--pipelines", default=",".join(COMPRESS_PIPELINES),
                   help=f"comma-separated, of {', '.join(COMPRESS_PIPELINES)} (default: all)")
    c.add_argument("--qps", default=listed(d.qps), help="H.265 QPs of the depth pipelines")
    c.add_argument("--draco-bits", default=listed(d.draco_bits), help="Draco position bits (0: lossless)")
    c.add_argument("--decimation", default=listed(d.decimation_pct),
                   help="%% of the mesh's triangles removed before Draco")
    c.add_argument("--colour-qp", default=str(d.colour_qp), help="QP of the colour streams, or 'lossless' (PNG)")
    c.add_argument("--x265-preset", default=d.x265_preset,
                   choices=("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower",
                            "veryslow"),
                   help="libx265 speed preset (default ultrafast; docs/benchmarks.md has the trade)")
    c.add_argument("--holes", choices=("fill", "zero"), default=d.holes,
                   help="depth holes in the video pipelines: filled + lossless mask (default), or coded as 0")
    c.add_argument("--voxel", type=float, default=d.voxel_m, metavar="M", help="point-cloud voxel filter (0: none)")
    c.add_argument("--mesh-voxel", type=float, default=d.mesh_voxel_m, metavar="M",
                   help="TSDF voxel of the Draco pipeline")
    c.add_argument("--eval-frames", type=int, default=d.eval_frames,
                   help=f"frames the distortion is measured on, spread over the range (default {d.eval_frames})")
    c.add_argument("--scale", type=float, default=d.render_scale,
                   help=f"render size / camera image size (default {d.render_scale:g})")
    c.add_argument("--n-random", type=int, default=d.n_random, help="random poses when the session has no cam_views")
    c.add_argument("--seed", type=int, default=d.seed)
    c.add_argument("--out", required=True, metavar="DIR")
    c.add_argument("--json", action="store_true", help="print the JSON document")
    c.add_argument("--no-progress", action="store_true")
    _metrics_args(sub)
    return p


def _metrics_args(sub) -> None:
    """``metrics`` and its sub-commands (process/metrics/cli.py runs them)."""
    m = sub.add_parser("metrics", help="GCS, SI/TI, multi-view SSIM, geometry fidelity, V-TI, perturbation, Table 4",
                       description="Metrics of sessions and their outputs (docs/accuracy.md, Metrics). Every "
                                   "sub-command prints JSON with --json. A --plot PNG gets PNG.json beside it, and "
                                   "describe --out describe.json, recording what they were made from: a re-run with "
                                   "the same inputs and settings keeps what matches (docs/reliability.md).")
    m.set_defaults(metrics_parser=m)
    ms = m.add_subparsers(dest="metrics_command", metavar="METRIC")

    def common(p):
        p.add_argument("--json", action="store_true", help="print one JSON document")
        return p

    def render_args(p):
        p.add_argument("--scale", type=float, default=0.25, help="render size / camera image size (default 0.25)")
        p.add_argument("--n-random", type=int, default=50, help="random poses when the session has no cam_views")
        p.add_argument("--seed", type=int, default=42)

    g = common(ms.add_parser("gcs", help="geometric complexity score of a mesh (eq. 1)"))
    g.add_argument("mesh", help=".obj or .ply with faces")
    g.add_argument("--log-base", choices=("10", "e"), default="10", help="scale-term logarithm (default 10)")
    g.add_argument("--cm-per-unit", type=float, default=100.0, help="centimetres per mesh unit (100: metres)")
    st = common(ms.add_parser("siti", help="SI/TI (ITU-T P.910) of colour and depth, per camera"))
    _scene_args(st)
    st.add_argument("--frames", default=None)
    st.add_argument("--domain", choices=("pq", "luma"), default="pq", help="colour: siti-tools' PQ (default) or luma")
    st.add_argument("--plot", default=None, metavar="PNG", help="SI and TI per frame")
    ss = common(ms.add_parser("ssim", help="multi-view SSIM and PSNR of TEST against REFERENCE (eq. 2)"))
    ss.add_argument("reference", help="mesh (.obj/.ply) or point cloud (.ply)")
    ss.add_argument("test", help="mesh (.obj/.ply) or point cloud (.ply)")
    _scene_args(ss)
    render_args(ss)
    ss.add_argument("--colour-from-reference", action="store_true",
                    help="colour TEST (a mesh) by the closest point of REFERENCE (decimated meshes have no UVs)")
    gs = common(ms.add_parser("gcs-ssim", help="GCS_SSIM≥τ over a quadric decimation ladder (eq. 3)"))
    gs.add_argument("mesh")
    _scene_args(gs)
    render_args(gs)
    gs.add_argument("--tau", type=float, default=0.98)
    gs.add_argument("--levels", default="50,60,70,80,90,95,99", help="%% of triangles removed per rung")
    gs.add_argument("--search", choices=("ladder", "bisect"), default="ladder")
    gs.add_argument("--timeout", type=float, default=300.0, metavar="S", help="bound per decimation (0: none)")
    gs.add_argument("--plot", default=None, metavar="PNG", help="Fig. 8 (GCS deep dive; runs the whole ladder)")
    c = common(ms.add_parser("compare", help="Chamfer, RMSE, accuracy, completeness, Hausdorff of A against B"))
    c.add_argument("a", help="reconstruction: mesh or point cloud")
    c.add_argument("b", help="reference: mesh or point cloud")
    c.add_argument("--threshold", type=float, default=0.05, metavar="M", help="completion ratio threshold")
    c.add_argument("--samples", type=int, default=200_000, help="surface samples per mesh")
    c.add_argument("--seed", type=int, default=0)
    vt = common(ms.add_parser("vti", help="V-TI (eq. 4) of a session or of consecutive point clouds"))
    vt.add_argument("inputs", nargs="+", help="a session folder, or two or more point-cloud PLYs in order")
    vt.add_argument("--calibration", default=None)
    vt.add_argument("--camera-pose", default=None, metavar="DIR")
    vt.add_argument("--scene", default=None)
    vt.add_argument("--frames", default=None)
    vt.add_argument("--voxel", type=float, default=0.01, metavar="M")
    vt.add_argument("--max-distance", type=float, default=0.05, metavar="M", help="ICP correspondence distance")
    vt.add_argument("--plot", default=None, metavar="PNG")
    pt = common(ms.add_parser("perturb", help="calibration perturbation analysis (Fig. 5)"))
    _scene_args(pt)
    pt.add_argument("--frame", type=int, default=None)
    pt.add_argument("--errors", default="1,2,5,10,20,50,100,200,500,1000", metavar="PX")
    pt.add_argument("--kinds", default="extrinsics,intrinsics")
    pt.add_argument("--mesh", action="store_true", help="TSDF meshes too (2 cm voxels; minutes)")
    pt.add_argument("--seed", type=int, default=0)
    pt.add_argument("--plot", default=None, metavar="PNG")
    d = common(ms.add_parser("describe", help="Table-4 rows and the Fig. 6 scatter plots of sessions"))
    d.add_argument("sessions", nargs="+")
    d.add_argument("--calibration", default=None)
    d.add_argument("--camera-pose", default=None, metavar="DIR")
    d.add_argument("--scene", default=None)
    d.add_argument("--frames", default=None)
    d.add_argument("--tau", type=float, default=0.98)
    d.add_argument("--search", choices=("ladder", "bisect"), default="bisect")
    d.add_argument("--timeout", type=float, default=300.0, metavar="S")
    d.add_argument("--no-gcs-ssim", action="store_true", help="skip GCS_SSIM≥τ (it decimates and renders)")
    d.add_argument("--geometry", default=None, metavar="DIR",
                   help="where station-process run wrote the outputs (its --out; default: the session)")
    d.add_argument("--out", default=None, metavar="DIR", help="write table4.md and the scatter plots here")


def _metrics(args):
    from .metrics import cli as metrics_cli
    handlers = {"gcs": metrics_cli.gcs_command, "siti": metrics_cli.siti_command, "ssim": metrics_cli.ssim_command,
                "gcs-ssim": metrics_cli.gcs_ssim_command, "compare": metrics_cli.compare_command,
                "vti": metrics_cli.vti_command, "perturb": metrics_cli.perturb_command,
                "describe": metrics_cli.describe_command}
    if args.metrics_command is None:
        args.metrics_parser.print_help()
        return 2
    return handlers[args.metrics_command](args)


def _run(args):
    from .run import preset, run as run_frames, with_overrides
    from .scene import parse_frames
    scene = open_from_args(args)
    frames = parse_frames(args.frames, scene.frames)
    outputs = [o.strip() for o in args.outputs.split(",") if o.strip()]
    cfg = with_overrides(preset(args.preset), voxel_m=args.voxel, tsdf_voxel_m=args.tsdf_voxel,
                         depth_max_m=args.depth_max, sh_degree=args.sh_degree, device=args.device,
                         splat_iterations=args.splat_iterations, splat_scale=args.splat_scale,
                         gaussian_budget=args.gaussian_budget, splat_device=args.splat_device,
                         splat_warm_start=False if args.no_warm_start else None, eval_views=args.eval_views,
                         splat_leave_out=args.splat_leave_out, lpips_weights=args.lpips_weights)
    if args.workers is not None and args.workers < 1:
        raise ProcessError(f"--workers {args.workers}: must be ≥ 1")
    report = run_frames(scene, frames, outputs, args.out or scene.root, cfg, workers=args.workers,
                        scheduler=args.scheduler, progress=not args.no_progress,
                        allow_missing=args.allow_missing_cameras)
    print(f"{len(frames)} frames: {report.made} outputs made, {report.skipped} already complete, "
          f"{len(report.errors)} failed, in {report.elapsed_s:.1f} s ({report.workers or 'dask'} workers) "
          f"→ {report.record_path.parent}")
    # Partial failures and what a frame was made without go to stderr, where they are seen.
    for r in report.records:
        if r.get("missing_cameras") and not r.get("error"):
            print(f"station-process run: frame {r['frame']} made without "
                  f"{', '.join(f'{c} ({why})' for c, why in r['missing_cameras'].items())}", file=sys.stderr)
        for w in r.get("warnings", []):
            print(f"station-process run: frame {r['frame']}: {w}", file=sys.stderr)
    for n, why in report.errors.items():
        print(f"station-process run: frame {n} failed: {why}", file=sys.stderr)
    return 2 if report.errors else 0


def _views(args):
    from .views import make_views
    scene = open_from_args(args)
    rec = make_views(scene, args.n_random, args.seed, args.out or scene.root, interpolation=args.interpolation)
    print(json.dumps(rec, indent=1, default=str))
    return 0


def _compress(args):
    from .compress.report import table_markdown
    from .compress.resume import compress_into
    from capture._io import jsonable
    from .scene import parse_frames
    scene = open_from_args(args)
    frames = parse_frames(args.frames, scene.frames)
    colour_qp = None if args.colour_qp.strip().lower() == "lossless" else numbers(args.colour_qp, "--colour-qp")
    if colour_qp is not None and len(colour_qp) != 1:
        raise ProcessError(f"--colour-qp {args.colour_qp!r}: one QP, or 'lossless'")
    cfg = CompressConfig(pipelines=tuple(p.strip() for p in args.pipelines.split(",") if p.strip()),
                         qps=numbers(args.qps, "--qps"), draco_bits=numbers(args.draco_bits, "--draco-bits"),
                         decimation_pct=numbers(args.decimation, "--decimation", float),
                         colour_qp=None if colour_qp is None else colour_qp[0], holes=args.holes,
                         x265_preset=args.x265_preset, voxel_m=args.voxel or None, mesh_voxel_m=args.mesh_voxel,
                         eval_frames=args.eval_frames, render_scale=args.scale, n_random=args.n_random, seed=args.seed)
    doc = compress_into(scene, frames, cfg, args.out, progress=not args.no_progress)
    files = doc["files"]
    if args.json:
        print(json.dumps(jsonable(doc), indent=1, allow_nan=False))
    else:
        print(f"{scene.name}: {len(frames)} frames coded, distortion on frames {doc['eval_frames']}, "
              f"{doc['elapsed_s']:.0f} s; {len(doc['made'])} points made, {len(doc['kept'])} kept "
              "(their inputs and settings unchanged)")
        print(table_markdown(doc))
        for note in doc["notes"]:
            print(f"note: {note}")
        print(f"wrote {files['json']}, {files['table']}, {files['plot']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(_parser(), argv, {"run": _run, "views": _views, "metrics": _metrics,
                                 "compress": _compress})


if __name__ == "__main__":
    sys.exit(main())
