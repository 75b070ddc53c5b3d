"""The dataset description: a Table-4 row per session, the SI–TI and depth-SI–V-TI scatter
plots (Fig. 6) and the GCS deep dive of one mesh (Fig. 8).

A session's row (one number per column, how each is aggregated stated here and in the JSON):

- ``frames``: frames in the session (or the ones asked for);
- ``triangle_density_per_cm2`` and ``gcs``: means over the frames that have a TSDF mesh
  (``geometry/<scene>/<name>/mesh/<f>.obj``, as ``station-process run`` writes it);
- ``gcs_ssim``: GCS_SSIM≥τ (τ 0.98) of the first meshed frame, or of ``ssim_frames`` (mean) —
  it decimates and renders, so it is not run on every frame;
- ``depth_si`` / ``si`` / ``ti``: per camera the P.910 figure of its clip (max over time), then
  the mean over cameras (each camera is its own video; their max would follow the one camera
  that happens to see the most edges). ``depth_si`` ignores the depth's holes (ours);
  ``depth_si_holes_counted`` beside it counts them, as the paper's Table 4 does
  (:mod:`process.metrics.siti`): compare that one with published rows;
- ``vti_mm``: V-TI over the fused clouds of consecutive frames (the session's ``ptcl/<f>.ply``
  where present, else fused from the views), max over pairs.

Multi-view renders use the pose sets of ``camera_pose/cam_views/<scene>/`` when
``station-process views`` has written them, else they are made the same way
(:func:`process.views.pose_variants`: 50 random, seed 42), and the first camera's intrinsics
scaled by ``render_scale`` (0.25: 480 × 270 for the Kinect's 1080p).
"""
from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..ptcl import PtclConfig, fuse
from ..scene import Scene
from .gcs import gcs
from .render import scale_intrinsics
from .siti import CameraSiTi
from .vti import pair_motion

__all__ = ["session_poses", "load_cam_views", "render_camera", "session_geometry_dir", "session_row",
           "scatter_plots", "deep_dive_plot", "UNITS"]

UNITS = {"frames": "count", "triangle_density_per_cm2": "triangles / cm²", "gcs": "GCS (eq. 1, log10)",
         "gcs_ssim": "GCS of the most decimated mesh with multi-view SSIM ≥ τ", "depth_si": "mm",
         "depth_si_holes_counted": "mm",
         "si": "PQ code values × 255 (siti-tools)", "ti": "PQ code values × 255 (siti-tools)", "vti_mm": "mm"}


def session_geometry_dir(scene: Scene, root: str | Path | None = None) -> Path:
    """Where ``station-process run`` put the scene's outputs (``root`` default: the session)."""
    return Path(root or scene.root) / "geometry" / scene.scene / scene.name


def load_cam_views(camera_pose_dir: str | Path, scene_name: str) -> dict[str, np.ndarray] | None:
    """The pose sets ``station-process views`` wrote (the newest random set), or None."""
    d = Path(camera_pose_dir) / "cam_views" / scene_name
    j = d / f"{scene_name}_views.json"
    if not j.exists():
        return None
    doc = json.loads(j.read_text(encoding="utf-8"))
    out = {}
    for k in ("original", "shifted", "interpolated"):
        if k in doc and (d / doc[k]["file"]).exists():
            out[k] = np.load(d / doc[k]["file"])
    rnd = [r for r in doc.get("random", []) if (d / r["file"]).exists()]
    if rnd:
        out["random"] = np.load(d / rnd[-1]["file"])
    return {k: v for k, v in out.items() if len(v)} or None


def session_poses(scene: Scene, *, n_random: int = 50, seed: int = 42, frame: int | None = None) -> dict[str, np.ndarray]:
    """The four pose sets of ``scene`` (module docstring: the written ones, or made alike)."""
    written = load_cam_views(scene.root / "camera_pose", scene.scene)
    if written:
        return written
    from ..views import pose_variants, scene_bounds
    n = scene.frames[0] if frame is None else frame
    views, _ = scene.views(n)
    if not views:
        raise ValueError(f"{scene.root}: frame {n} has no usable view to bound the random poses with")
    lo, hi, c = scene_bounds(fuse(views, PtclConfig(voxel_m=0.05)).points)
    T = np.array([scene.world_to_camera[cam] for cam in scene.cameras])
    return pose_variants(T, lo, hi, c, n_random=n_random, seed=seed)


def render_camera(scene: Scene, scale: float = 0.25, size_px: tuple[int, int] | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    """The first camera's intrinsics and image size scaled by ``scale``."""
    cam = scene.cameras[0]
    if size_px is None:
        views, _ = scene.views(scene.frames[0])
        if not views:
            raise ValueError(f"{scene.root}: no view in frame {scene.frames[0]} to take the image size from")
        size_px = views[0].size
    w, h = size_px
    return scale_intrinsics(scene.K[cam], scale), (max(1, int(round(w * scale))), max(1, int(round(h * scale))))


def _cloud(scene: Scene, n: int, geometry_dir: Path):
    ply = geometry_dir / "ptcl" / f"{n}.ply"
    if ply.exists():
        from ._io import load_cloud
        return load_cloud(ply)
    views, _ = scene.views(n)
    return fuse(views, PtclConfig(voxel_m=0.01))


def session_row(scene: Scene, *, frames: Sequence[int] | None = None, geometry_root: str | Path | None = None,
                tau: float = 0.98, ssim_frames: Sequence[int] | None = None, render_scale: float = 0.25,
                search: str = "bisect", timeout_s: float | None = 300.0, with_gcs_ssim: bool = True,
                progress=None) -> dict:
    """The Table-4 row of a session (module docstring), JSON-ready, with per-camera detail."""
    from ._io import load_mesh
    t0 = time.perf_counter()
    frames = list(frames or scene.frames)
    gdir = session_geometry_dir(scene, geometry_root)
    siti = CameraSiTi(scene.cameras)
    gcs_rows, pairs, prev = [], [], None
    for n in frames:
        siti.add(scene.views(n)[0])
        mesh_path = gdir / "mesh" / f"{n}.obj"
        if mesh_path.exists():
            m = load_mesh(mesh_path)
            gcs_rows.append((n, gcs(m.vertices, m.triangles)))
        cloud = _cloud(scene, n, gdir)
        if prev is not None and len(cloud) >= 3 and len(prev) >= 3:
            pairs.append(pair_motion(prev, cloud))
        prev = cloud
        if progress:
            progress(n)
    per_cam = {c: {"si": r["colour"].si_max, "ti": r["colour"].ti_max, "depth_si": r["depth"].si_max,
                   "depth_ti_mm": r["depth"].ti_max, "depth_si_holes_counted": r["depth_holes_counted"].si_max,
                   "depth_ti_holes_counted_mm": r["depth_holes_counted"].ti_max}
               for c, r in siti.results().items()}

    def mean_of(key):
        vals = [v[key] for v in per_cam.values() if v[key] is not None and np.isfinite(v[key])]
        return float(np.mean(vals)) if vals else None

    vti_vals = [p.std_mm for p in pairs if np.isfinite(p.std_mm)]
    row = {"session": scene.name, "scene": scene.scene, "frames": len(frames),
           "meshed_frames": len(gcs_rows),
           "triangle_density_per_cm2": float(np.mean([g.triangle_density_per_cm2 for _, g in gcs_rows])) if gcs_rows else None,
           "gcs": float(np.mean([g.gcs for _, g in gcs_rows])) if gcs_rows else None,
           "gcs_ssim": None, "tau": tau,
           "depth_si": mean_of("depth_si"), "depth_si_holes_counted": mean_of("depth_si_holes_counted"),
           "si": mean_of("si"), "ti": mean_of("ti"),
           "vti_mm": float(max(vti_vals)) if vti_vals else None,
           "vti_mean_mm": float(np.mean(vti_vals)) if vti_vals else None,
           "per_camera": per_cam, "units": UNITS,
           "notes": []}
    if not gcs_rows:
        row["notes"].append(f"no TSDF meshes under {gdir / 'mesh'}: run `station-process run --outputs mesh` first")
    if len(frames) < 2:
        row["notes"].append("one frame: TI and V-TI need two")
    if with_gcs_ssim and gcs_rows:
        from .decimate import gcs_ssim_threshold
        which = list(ssim_frames) if ssim_frames else [gcs_rows[0][0]]
        poses = session_poses(scene)
        K, size = render_camera(scene, render_scale)
        vals, detail = [], []
        for n in which:
            r = gcs_ssim_threshold(load_mesh(gdir / "mesh" / f"{n}.obj"), poses, K, size, tau=tau, search=search,
                                   timeout_s=timeout_s)
            vals.append(r.gcs_ssim)
            detail.append({"frame": n, "gcs_ssim": r.gcs_ssim, "reduction_pct": r.reduction_pct,
                           "evaluated_levels": r.evaluated, "elapsed_s": r.elapsed_s})
        row["gcs_ssim"] = float(np.mean(vals))
        row["gcs_ssim_frames"] = detail
        row["render_size_px"] = list(size)
    row["elapsed_s"] = time.perf_counter() - t0
    return row


def scatter_plots(rows: Sequence[dict]) -> dict[str, np.ndarray]:
    """Fig. 6: colour SI against TI, and depth SI against V-TI, one labelled point per session."""
    from .plots import scatter_plot
    labels = [r["session"] for r in rows]

    def col(key):
        return [np.nan if r.get(key) is None else r[key] for r in rows]
    return {"si_ti": scatter_plot({"sessions": (col("si"), col("ti"))}, labels={"sessions": labels},
                                  title="SI against TI (colour, P.910 / siti-tools PQ)", xlabel="SI", ylabel="TI"),
            "depth_si_vti": scatter_plot({"sessions": (col("depth_si"), col("vti_mm"))}, labels={"sessions": labels},
                                         title="depth SI against V-TI", xlabel="depth SI (mm)", ylabel="V-TI (mm)")}


def deep_dive_plot(result) -> np.ndarray:
    """Fig. 8 of one mesh from a ladder :class:`~process.metrics.decimate.ThresholdResult`
    (``measure_bytes=True``): GCS against decimation, SSIM against GCS (τ dashed), raw OBJ size
    and Draco (14-bit, level 10) sizes against GCS."""
    from .plots import line_plot, panel
    lv = [r for r in result.levels if r.error is None]
    red = [r.reduction_pct for r in lv]
    g = [r.gcs for r in lv]
    by_type = {}
    for r in lv:
        for k, s in r.ssim_by_pose_type.items():
            by_type.setdefault(k, []).append(s)
    ssim_series = {"mean of pose types": (g, [r.ssim_mv for r in lv])}
    ssim_series |= {k: (g, v) for k, v in by_type.items() if len(v) == len(lv)}
    imgs = [line_plot({"GCS": (red, g)}, title="GCS against decimation", xlabel="triangles removed (%)", ylabel="GCS"),
            line_plot(ssim_series, title=f"multi-view SSIM against GCS (dashed: tau {result.tau:g})", xlabel="GCS",
                      ylabel="SSIM", hline=result.tau),
            line_plot({"raw OBJ (v, f)": (g, [r.obj_bytes / 1e6 for r in lv]),
                       "Draco 14-bit, level 10": (g, [r.draco_bytes / 1e6 for r in lv])},
                      title="file size against GCS", xlabel="GCS", ylabel="MB", ylog=True)]
    return panel(imgs, 3)
