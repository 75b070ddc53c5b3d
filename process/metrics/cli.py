"""What ``station-process metrics …`` runs: one function per sub-command, taking the parsed
arguments (``process/cli.py`` only parses). Each prints a short summary, or with ``--json`` one
JSON document whose keys name the quantity (``gcs``, ``ssim``, ``psnr_db``, ``si``, ``ti``,
``vti_mm``, ``chamfer_m`` …) with a ``units`` entry, and writes PNG plots where a plot is the
natural result, with the record of what it was made from beside it (:mod:`.plotted`: a re-run
whose inputs and settings are unchanged prints the recorded result and computes nothing).
Expected failures raise ``ValueError`` (one line, exit 2)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from capture._io import jsonable

from ..cliargs import numbers, open_from_args

__all__ = ["gcs_command", "siti_command", "ssim_command", "gcs_ssim_command", "compare_command", "vti_command",
           "perturb_command", "describe_command"]


def _emit(args, doc: dict, lines: list[str]) -> int:
    if getattr(args, "json", False):
        print(json.dumps(jsonable(doc), indent=1, allow_nan=False))
    else:
        print("\n".join(lines))
    return 0


def _finish(args, d: str | None, doc: dict, lines: list[str], draw) -> int:
    """Print the result; with ``--plot``, draw it and record what it was made from beside it
    (:mod:`.plotted`)."""
    doc["plots"] = [str(args.plot)] if getattr(args, "plot", None) else []
    lines = lines + [f"plot: {p}" for p in doc["plots"]]
    if doc["plots"]:
        from .plotted import write_plot
        write_plot(args, d, doc, lines, draw)
    return _emit(args, doc, lines)


def _kept(args, inputs, params: dict):
    from .plotted import recorded
    return recorded(args, inputs, params)


def _scene_inputs(scene, frames):
    from ..digests import scene_inputs
    return lambda: scene_inputs(scene, frames)


def _frames(args, scene):
    from ..scene import parse_frames
    return parse_frames(getattr(args, "frames", None), scene.frames)


def _f(x, fmt=".4g"):
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


# --------------------------------------------------------------------------------------------

def gcs_command(args) -> int:
    from ._io import load_mesh
    from .gcs import gcs
    m = load_mesh(args.mesh)
    r = gcs(m.vertices, m.triangles, cm_per_unit=args.cm_per_unit, log_base=args.log_base)
    doc = {"mesh": str(args.mesh)} | r.to_dict() | {
        "units": {"gcs": "1/cm² × log units (eq. 1)", "triangle_density_per_cm2": "triangles / cm²",
                  "area_cm2": "cm²", "mean_dihedral_deg": "degrees", "cv_area": "ratio", "cv_dihedral": "ratio"},
        "definition": "GCS = N/A · (1 + 0.5·CV(area) + 0.5·CV(dihedral)) · log(1 + A), A in cm²; dihedral = angle "
                      "between the normals of the two faces of an interior edge, |cos| ≥ 1 − 1e-3 left out; "
                      f"log base {r.log_base}; degenerate triangles dropped"}
    return _emit(args, doc, [f"{args.mesh}: GCS {r.gcs:.4f}  (density {r.triangle_density_per_cm2:.4g}/cm², "
                             f"irregularity {r.irregularity:.4f}, log{'10' if r.log_base == '10' else ''}(1+A) "
                             f"{r.scale_term:.4f}; {r.n_triangles} triangles, {r.area_cm2:.5g} cm², "
                             f"{r.n_degenerate} degenerate)"])


def siti_command(args) -> int:
    from .plots import line_plot, panel
    from .siti import CameraSiTi
    scene = open_from_args(args)
    frames = _frames(args, scene)
    d, kept = _kept(args, _scene_inputs(scene, frames), {"domain": args.domain})
    if kept:
        return _emit(args, kept["doc"], kept["lines"])
    siti = CameraSiTi(scene.cameras, domain=args.domain)
    for n in frames:
        siti.add(scene.views(n)[0])
    per = {c: {kind: r.to_dict() for kind, r in res.items()} for c, res in siti.results().items()}
    if not per:
        raise ValueError(f"{scene.root}: no camera has a usable frame among {len(frames)}")

    def mean(kind, key):
        v = [p[kind][key] for p in per.values() if p[kind][key] is not None and math.isfinite(p[kind][key])]
        return float(np.mean(v)) if v else None
    doc = {"session": str(scene.root), "frames": len(frames),
           "si": mean("colour", "si_max"), "ti": mean("colour", "ti_max"),
           "si_mean": mean("colour", "si_mean"), "ti_mean": mean("colour", "ti_mean"),
           "depth_si": mean("depth", "si_max"), "depth_ti": mean("depth", "ti_max"),
           "depth_si_holes_counted": mean("depth_holes_counted", "si_max"),
           "depth_ti_holes_counted": mean("depth_holes_counted", "ti_max"),
           "aggregation": "per camera: max over time (P.910), mean too; session: mean over cameras; depth_si/ti "
                          "ignore the depth's holes, depth_*_holes_counted count them (the paper's Table 4)",
           "units": {"si": per[next(iter(per))]["colour"]["unit"], "ti": per[next(iter(per))]["colour"]["unit"],
                     "depth_si": "mm", "depth_ti": "mm", "depth_si_holes_counted": "mm",
                     "depth_ti_holes_counted": "mm"},
           "cameras": per}

    def draw():
        imgs = []
        for kind, label in (("colour", "colour"), ("depth", "depth (mm)")):
            imgs.append(line_plot({c: (frames[:len(p[kind]["si"])], p[kind]["si"]) for c, p in per.items()},
                                  title=f"SI per frame, {label}", xlabel="frame", ylabel="SI"))
            imgs.append(line_plot({c: (frames[1:len(p[kind]["ti"]) + 1], p[kind]["ti"]) for c, p in per.items()},
                                  title=f"TI per frame, {label}", xlabel="frame", ylabel="TI"))
        return panel(imgs, 2)
    return _finish(args, d, doc, [f"{scene.name}: {len(frames)} frames; colour SI {_f(doc['si'])} TI {_f(doc['ti'])} "
                                  f"({args.domain}); depth SI {_f(doc['depth_si'])} mm, TI {_f(doc['depth_ti'])} mm, holes "
                                  f"ignored; {_f(doc['depth_si_holes_counted'])} mm, "
                                  f"{_f(doc['depth_ti_holes_counted'])} mm counted, as the paper's Table 4 "
                                  "(max over time, mean over cameras)"], draw)


def _renderers(args):
    from geometry.mesh import Mesh

    from ._io import load_geometry
    from .render import TransferRenderer, renderer
    ref = load_geometry(args.reference)
    test = load_geometry(args.test)
    r_ref = renderer(ref)
    if getattr(args, "colour_from_reference", False):
        if not isinstance(ref, Mesh) or not isinstance(test, Mesh):
            raise ValueError("--colour-from-reference needs two meshes")
        return r_ref, TransferRenderer(test, r_ref)
    return r_ref, renderer(test)


def ssim_command(args) -> int:
    from .dataset import render_camera, session_poses
    from .ssim import multiview_ssim, multiview_summary
    scene = open_from_args(args)
    poses = session_poses(scene, n_random=args.n_random, seed=args.seed)
    K, size = render_camera(scene, args.scale)
    ref, test = _renderers(args)
    s = multiview_summary(multiview_ssim(ref, test, poses, K, size))
    per = s["pose_types"]
    doc = {"reference": str(args.reference), "test": str(args.test), "ssim": s["ssim_mv"],
           "psnr_db": {k: v["psnr_db"] for k, v in per.items()}, "ssim_by_pose_type": {k: v["ssim"] for k, v in per.items()},
           "render_size_px": list(size), "ssim_variant": s["ssim_variant"],
           "units": {"ssim": "mean over pose types of the mean over views", "psnr_db": "dB (range 255, BGR)"},
           "pose_types": per}
    lines = [f"multi-view SSIM {_f(s['ssim_mv'], '.5f')} at {size[0]}×{size[1]} px "
             f"({s['ssim_variant']['window']}, grey, union of hit masks)"]
    lines += [f"  {k:12s} ({v['short']}, {v['views']} views): SSIM {_f(v['ssim'], '.5f')}, PSNR {_f(v['psnr_db'], '.2f')} dB"
              for k, v in per.items()]
    return _emit(args, doc, lines)


def gcs_ssim_command(args) -> int:
    from ._io import load_mesh
    from .dataset import deep_dive_plot, render_camera, session_poses
    from .decimate import gcs_ssim_threshold
    from .plotted import geometry_inputs
    scene = open_from_args(args)
    levels = list(numbers(args.levels, "--levels", float))
    d, kept = _kept(args, lambda: {"mesh": geometry_inputs(args.mesh), "session": _scene_inputs(scene, scene.frames[:1])()},
                    {"scale": args.scale, "n_random": args.n_random, "seed": args.seed, "tau": args.tau,
                     "levels": levels, "timeout": args.timeout})
    if kept:
        return _emit(args, kept["doc"], kept["lines"])
    mesh = load_mesh(args.mesh)
    poses = session_poses(scene, n_random=args.n_random, seed=args.seed)
    K, size = render_camera(scene, args.scale)
    search = "ladder" if args.plot else args.search
    r = gcs_ssim_threshold(mesh, poses, K, size, tau=args.tau, levels_pct=levels,
                           search=search, timeout_s=args.timeout or None, measure_bytes=bool(args.plot))
    doc = {"mesh": str(args.mesh), "gcs_ssim": r.gcs_ssim, "tau": r.tau, "reduction_pct": r.reduction_pct,
           "gcs": r.original_gcs} | r.to_dict() | {
        "units": {"gcs_ssim": "GCS (eq. 1) of the chosen rung", "reduction_pct": "% of triangles removed",
                  "decimation_s": "s", "render_s": "s", "obj_bytes": "bytes (v + f lines, 6 decimals)",
                  "draco_bytes": "bytes (DracoPy, 14-bit positions, compression level 10)"}}
    lines = [f"GCS_SSIM≥{r.tau:g} = {r.gcs_ssim:.4f} at {r.reduction_pct:g} % removed (original GCS {r.original_gcs:.4f}; "
             f"{search}, {r.evaluated} rung(s) evaluated, {r.elapsed_s:.1f} s, {size[0]}×{size[1]} px)"]
    lines += [f"  {lv.reduction_pct:5g} %: {lv.n_triangles:9d} triangles, GCS {_f(lv.gcs)}, SSIM {_f(lv.ssim_mv, '.5f')}"
              + (f"  [{lv.error}]" if lv.error else f"  ({lv.decimation_s:.1f} s + {lv.render_s:.1f} s)")
              for lv in r.levels]
    return _finish(args, d, doc, lines, lambda: deep_dive_plot(r))


def compare_command(args) -> int:
    from ._io import load_geometry
    from .geometry import compare
    a, b = load_geometry(args.a), load_geometry(args.b)
    r = compare(a, b, threshold_m=args.threshold, samples=args.samples, seed=args.seed)
    doc = {"a": str(args.a), "b": str(args.b)} | r.to_dict() | {
        "units": {k: "m" for k in ("chamfer_m", "rmse_m", "accuracy_m", "completeness_m", "hausdorff_m", "threshold_m")}
        | {"chamfer_m2": "m² (eq. 5: mean A→B² + mean B→A²)", "completion_ratio": "share of B within threshold"},
        "definition": "A = reconstruction, B = reference; chamfer_m = (accuracy + completeness) / 2; rmse = √mean(A→B²); "
                      "meshes sampled area-uniformly"}
    mm = r.in_mm()
    return _emit(args, doc, [f"A→B accuracy {mm['accuracy_mm']:.2f} mm, B→A completeness {mm['completeness_mm']:.2f} mm, "
                             f"Chamfer {mm['chamfer_mm']:.2f} mm (squared form {mm['chamfer_mm2']:.4g} mm²), RMSE "
                             f"{mm['rmse_mm']:.2f} mm, Hausdorff {mm['hausdorff_mm']:.1f} mm, completion "
                             f"{100 * r.completion_ratio:.1f} % within {mm['threshold_mm']:.0f} mm ({r.n_a} / {r.n_b} points)"])


def vti_command(args) -> int:
    from ._io import load_cloud
    from .plots import line_plot
    from .plotted import geometry_inputs
    from .vti import vti
    inputs = [Path(p) for p in args.inputs]
    params = {"voxel": args.voxel, "max_distance": args.max_distance}
    if len(inputs) == 1 and inputs[0].is_dir():
        from ..ptcl import PtclConfig, fuse
        args.session = str(inputs[0])
        scene = open_from_args(args)
        frames = _frames(args, scene)
        d, kept = _kept(args, _scene_inputs(scene, frames), params)
        if kept:
            return _emit(args, kept["doc"], kept["lines"])
        clouds = (fuse(scene.views(n)[0], PtclConfig(voxel_m=args.voxel or None)) for n in frames)
        names = [str(n) for n in frames]
    else:
        d, kept = _kept(args, lambda: [geometry_inputs(p) for p in inputs], params)
        if kept:
            return _emit(args, kept["doc"], kept["lines"])
        clouds = [load_cloud(p) for p in inputs]
        names = [p.name for p in inputs]
    r = vti(clouds, voxel_m=args.voxel, max_correspondence_m=args.max_distance)

    def draw():
        return line_plot({"V-TI": (list(range(1, len(r.pairs) + 1)), [p.std_mm for p in r.pairs])},
                         title="V-TI per consecutive pair", xlabel="pair", ylabel="mm")
    doc = {"inputs": names, "vti_mm": r.vti_mm, "vti_mean_mm": r.vti_mean_mm} | r.to_dict() | {
        "units": {"vti_mm": "mm (max over pairs of the std of displacement vectors)", "vti_mean_mm": "mm",
                  "std_mm": "mm"}}
    return _finish(args, d, doc, [f"V-TI {_f(r.vti_mm, '.2f')} mm (mean {_f(r.vti_mean_mm, '.2f')} mm) over "
                                  f"{len(r.pairs)} pairs"]
                   + [f"  {a} → {b}: std {_f(p.std_mm, '.2f')} mm, mean motion {_f(p.mean_displacement_norm_mm, '.2f')} "
                      f"mm, fitness {p.fitness:.3f}" for a, b, p in zip(names[:-1], names[1:], r.pairs)], draw)


def perturb_command(args) -> int:
    from .perturb import perturbation_analysis, perturbation_plot
    scene = open_from_args(args)
    n = args.frame if args.frame is not None else scene.frames[0]
    if n not in scene.frames:
        raise ValueError(f"--frame {n}: not in the session ({scene.frames[0]}–{scene.frames[-1]})")
    errors = list(numbers(args.errors, "--errors", float))
    d, kept = _kept(args, _scene_inputs(scene, [n]), {"errors": errors, "kinds": args.kinds, "mesh": args.mesh,
                                                      "seed": args.seed})
    if kept:
        return _emit(args, kept["doc"], kept["lines"])
    views, missing = scene.views(n)
    if not views:
        raise ValueError(f"frame {n}: no usable view ({missing})")
    geometries = ["ptcl", "mesh"] if args.mesh else ["ptcl"]
    rows = perturbation_analysis(views, errors_px=errors, kinds=args.kinds.split(","), geometries=geometries,
                                 seed=args.seed)
    doc = {"session": str(scene.root), "frame": n, "rows": [r.__dict__ for r in rows],
           "units": {"error_px": "px", "chamfer_m": "m (symmetric mean)", "chamfer_m2": "m² (eq. 5)",
                     "rmse_m": "m", "hausdorff_m": "m", "seconds": "s"},
           "ranges_m": {"near": [0, 3], "far": [3, 6]}}
    lines = [f"{scene.name} frame {n}: reconstruction with perturbed against unperturbed calibration"]
    lines += [f"  {r.geometry:4s} {r.kind:10s} {r.range:4s} {r.error_px:6g} px: Chamfer {_f(r.chamfer_m * 1e3, '.1f')} mm, "
              f"RMSE {_f(r.rmse_m * 1e3, '.1f')} mm" for r in rows]
    return _finish(args, d, doc, lines, lambda: perturbation_plot(rows))


def describe_command(args) -> int:
    from .dataset import session_row
    from .describe import describe_into
    params = {"tau": args.tau, "search": args.search, "with_gcs_ssim": not args.no_gcs_ssim,
              "timeout_s": args.timeout or None, "geometry_root": args.geometry}
    scenes = []
    for s in args.sessions:
        args.session = s
        scene = open_from_args(args)
        scenes.append((scene, _frames(args, scene)))

    def make_row(scene, frames):
        return session_row(scene, frames=frames, tau=params["tau"], search=params["search"],
                           with_gcs_ssim=params["with_gcs_ssim"], timeout_s=params["timeout_s"],
                           geometry_root=params["geometry_root"])
    doc = describe_into(scenes, params, make_row, args.out)
    lines = doc["table_markdown"].splitlines() + [n for r in doc["rows"] for n in r["notes"]]
    if args.out:
        lines += [f"plot: {p}" for p in doc["plots"]]
        lines.append(f"{len(doc['made'])} rows made, {len(doc['kept'])} kept (their inputs and settings unchanged) "
                     f"→ {Path(args.out) / 'describe.json'}")
    return _emit(args, doc, lines)
