"""TSDF mesh against the simulator's ground truth: voxel size × time × error, the texture
rendered back at the views (SSIM), and the fused point cloud for comparison (figures for
docs/accuracy.md and docs/benchmarks.md, "Processing (issue 6)" → "Mesh").

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_process_mesh.py SIM_SESSION [--frame 1]
        [--voxels 0.02,0.01,0.005] [--repeat 1] [--out DIR] [--json FILE] [--isolation] [--as-finalized]

SIM_SESSION is a ``station-sim make`` capture session (it has ground_truth/); its true
calibration (world = the room) is used, so only the meshing is measured: a copy of the session
is first finalized with it (the simulator finalizes with the units' factory calibration, which
is off by the factory error), unless ``--as-finalized``.

Metrics (common SLAM evaluation, 200 k area-uniform samples of each surface, seed 0):
accuracy = mean distance reconstruction → ground-truth mesh; completeness = mean distance
ground truth → reconstruction; completion ratio = share of ground-truth samples within 5 cm of
the reconstruction. The ground truth is the whole room, including what no camera sees, so
completeness has a floor well above zero; so it is also given over the "visible" samples,
those within 2 cm of what some camera has in view within the sensor's range. SSIM: grey (OpenCV BGR→grey), 7 × 7 uniform window,
data range 255 (C1 = (0.01·255)², C2 = (0.03·255)²), population moments, averaged over the
pixels where the rendered mesh is hit with the hit mask eroded by 3 px (so no window sees the
black background), between the textured mesh ray-cast at each original view
(``geometry.raycast.MeshRenderer``) and that view's captured colour.

``--isolation`` measures only what the child interpreter costs: ``tsdf_mesh`` at the first of
``--voxels`` with ``MeshConfig(isolate=True)`` and ``isolate=False``, ``--repeat`` times each.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine, median, truth_registered  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

N_SAMPLES = 200_000
RATIO_M = 0.05


def ssim_grey(a_bgr: np.ndarray, b_bgr: np.ndarray, mask: np.ndarray) -> float:
    a = cv2.cvtColor(a_bgr, cv2.COLOR_BGR2GRAY).astype(np.float64)
    b = cv2.cvtColor(b_bgr, cv2.COLOR_BGR2GRAY).astype(np.float64)
    blur = lambda x: cv2.blur(x, (7, 7), borderType=cv2.BORDER_REFLECT)      # noqa: E731
    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a ** 2
    var_b = blur(b * b) - mu_b ** 2
    cov = blur(a * b) - mu_a * mu_b
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
    return float(s[mask].mean())


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int, rng) -> np.ndarray:
    from geometry.mesh import sample_surface as with_normals
    return with_normals(vertices, triangles, n, seed=int(rng.integers(2**31)))[0]


def distances_to_mesh(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    from process.metrics._io import mesh_from_arrays
    from process.metrics.geometry import distances_to_surface
    return distances_to_surface(points, mesh_from_arrays(vertices, triangles))


def visible_mask(session: Path, frame: int, gt_samples: np.ndarray) -> np.ndarray:
    """Ground-truth samples within 2 cm of a surface point some depth camera has in view and
    within its range (the simulator's true depth in the depth cameras, ground_truth/depth,
    every pixel): the part of the room a perfect sensor would have measured, for a
    completeness that unseen walls do not swamp. Dark or grazing surfaces the Kinect does not
    measure stay in it."""
    from scipy.spatial import cKDTree
    from sim.kinect import DEPTH_RANGE_M
    from sim.make import GT_DEPTH_UNIT_M
    pts = []
    for c in json.loads((session / "ground_truth" / "cameras.json").read_text())["cameras"]:
        raw = cv2.imread(str(session / "ground_truth" / "depth" / c["name"] / f"{frame}_depth.png"), cv2.IMREAD_UNCHANGED)
        z = raw.astype(np.float64) * GT_DEPTH_UNIT_M
        vv, uu = np.nonzero((z >= DEPTH_RANGE_M[0]) & (z <= DEPTH_RANGE_M[1]))
        z = z[vv, uu]
        # the true depth is in the raw (distorted) depth image: undo the lens first
        xy = cv2.undistortPoints(np.stack([uu, vv], 1).astype(np.float64).reshape(-1, 1, 2),
                                 np.array(c["depth"]["K"]), np.array(c["depth"]["dist"]),
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)).reshape(-1, 2)
        T = np.array(c["world_to_depth"])
        pts.append((np.column_stack([xy * z[:, None], z]) - T[:3, 3]) @ T[:3, :3])
    return cKDTree(np.concatenate(pts)).query(gt_samples, distance_upper_bound=0.02, workers=1)[0] < 0.02


def errors(rec_to_gt: np.ndarray, gt_to_rec: np.ndarray, visible: np.ndarray) -> dict:
    return {"accuracy_mm": float(rec_to_gt.mean() * 1e3), "accuracy_median_mm": float(np.median(rec_to_gt) * 1e3),
            "completeness_mm": float(gt_to_rec.mean() * 1e3), "completion_ratio": float((gt_to_rec < RATIO_M).mean()),
            "completeness_visible_mm": float(gt_to_rec[visible].mean() * 1e3),
            "completion_ratio_visible": float((gt_to_rec[visible] < RATIO_M).mean())}


def render_ssim(V, T, uvs, atlas, views) -> list[float]:
    from geometry.mesh import Mesh, Texture
    from geometry.raycast import MeshRenderer
    mesh = Mesh(V, T, uvs=uvs, material=np.zeros(len(T), np.int32), textures=[Texture(atlas)])
    renderer = MeshRenderer(mesh)
    out = []
    for v in views:
        w, h = v.size
        r = renderer.render(v.K, v.world_to_camera, w, h)
        hit = cv2.erode((r.triangle >= 0).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        out.append(ssim_grey(r.image, v.color, hit))
    return out


def mesh_row(views, voxel_m: float, gt_V, gt_T, gt_samples, visible, out_dir: Path, repeat: int, rng_seed: int,
             label: str) -> dict:
    from process.texture import texture_mesh, write_mesh_ply, write_textured_obj
    from process.tsdf import MeshConfig, tsdf_mesh
    cfg = MeshConfig(voxel_m=voxel_m)
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        V, T, C, stats = tsdf_mesh(views, cfg)
        runs.append(time.perf_counter() - t)
    tex = []
    for _ in range(repeat):
        t = time.perf_counter()
        uvs, atlas, tex_stats = texture_mesh(V, T, views, cfg.texture)
        tex.append(time.perf_counter() - t)
    obj = out_dir / f"{label}.obj"
    t = time.perf_counter()
    write_mesh_ply(obj.with_suffix(".ply"), V, T, C)
    t_ply = time.perf_counter() - t
    t = time.perf_counter()
    write_textured_obj(obj, V, T, uvs, atlas)
    t_obj = time.perf_counter() - t
    sizes = {s: obj.with_suffix(s).stat().st_size / 1e6 for s in (".obj", ".png", ".ply")}
    rng = np.random.default_rng(rng_seed)
    rec = sample_surface(V, T, N_SAMPLES, rng)
    err = errors(distances_to_mesh(rec, gt_V, gt_T), distances_to_mesh(gt_samples, V, T), visible)
    t = time.perf_counter()
    ssim = render_ssim(V, T, uvs, atlas, views)
    t_render = time.perf_counter() - t
    for s in (".obj", ".png", ".ply", ".mtl"):
        obj.with_suffix(s).unlink()
    return {"what": label, "voxel_mm": voxel_m * 1e3, "tsdf_s": median(runs), "tsdf_runs_s": runs,
            "texture_s": median(tex), "texture_runs_s": tex, "write_ply_s": t_ply, "write_obj_s": t_obj,
            "triangles_M": stats["triangles"] / 1e6, "vertices_M": stats["vertices"] / 1e6, **err,
            "ssim_mean": float(np.mean(ssim)), "ssim_per_view": ssim, "render_s": t_render,
            "obj_MB": sizes[".obj"], "png_MB": sizes[".png"], "ply_MB": sizes[".ply"],
            "chunks": stats["chunks"], "chunk_max_triangles_M": stats["chunk_max_triangles"] / 1e6,
            "triangles_extracted_M": stats["triangles_extracted"] / 1e6, "components_removed": stats["components_removed"],
            "tsdf_stages_s": stats["time"], "texture_choice": tex_stats["choice"]}


def cloud_row(views, gt_V, gt_T, gt_samples, visible, rng_seed: int) -> dict:
    from scipy.spatial import cKDTree
    from process.ptcl import fuse
    t = time.perf_counter()
    cloud = fuse(views)
    t_fuse = time.perf_counter() - t
    rng = np.random.default_rng(rng_seed)
    pts = cloud.points[rng.choice(len(cloud), min(N_SAMPLES, len(cloud)), replace=False)].astype(np.float64)
    gt_to_rec = cKDTree(cloud.points).query(gt_samples, workers=1)[0]
    return {"what": "point cloud (ptcl.fuse, every pixel)", "points_M": len(cloud) / 1e6, "fuse_s": t_fuse,
            **errors(distances_to_mesh(pts, gt_V, gt_T), gt_to_rec, visible)}


def emit_isolation(views, voxel_m: float, repeat: int, json_path) -> None:
    """What running the fusion in a child interpreter costs: ``tsdf_mesh`` isolated and
    in-process on the same views, alternating, the triangle counts checked equal."""
    from process.tsdf import MeshConfig, tsdf_mesh
    runs, tris = {True: [], False: []}, {}
    for k in range(repeat):
        for isolate in ((True, False) if k % 2 == 0 else (False, True)):
            t = time.perf_counter()
            _, T, _, stats = tsdf_mesh(views, MeshConfig(voxel_m=voxel_m, isolate=isolate))
            runs[isolate].append(time.perf_counter() - t)
            tris[isolate] = stats["triangles"]
    rows = [{"isolate": iso, "voxel_mm": voxel_m * 1e3, "median_s": median(runs[iso]), "runs_s": runs[iso],
             "triangles": tris[iso]} for iso in (True, False)]
    emit({"machine": machine(), "rows": rows, "isolation_cost_s": median(runs[True]) - median(runs[False])},
         [("tsdf_mesh isolated and in-process", rows, ["isolate", "voxel_mm", "median_s", "triangles"])], json_path)


def bench_views(session: Path, calibration: Path, frame: int) -> tuple[list, list, dict]:
    """Frame ``frame``'s views as measured (``raw``) and with the calibration's depth bias
    removed (``unbiased``), and the cameras missing with why.

    ``open_scene`` removes a calibration's ``depth_bias`` itself, and the truth calibration
    carries one: so the "as measured" rows must open the scene without it, and the "bias
    removed" row must not remove it a second time."""
    from process.scene import open_scene
    raw, missing = open_scene(session, calibration=calibration, depth_bias=False).views(frame)
    corrected = open_scene(session, calibration=calibration)
    if lacking := [c for c in corrected.cameras if c not in corrected.depth_bias]:
        raise ValueError(f"{calibration}: no depth_bias for {lacking}, so the bias-removed row would be the raw one")
    unbiased, _ = corrected.views(frame)
    return raw, unbiased, missing


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("session", type=Path)
    p.add_argument("--frame", type=int, default=1)
    p.add_argument("--voxels", default="0.02,0.01,0.005")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--out", type=Path, default=None, help="where the OBJ/PLY go while measured (default: a temp dir)")
    p.add_argument("--json", default=None)
    p.add_argument("--as-finalized", action="store_true",
                   help="use the session's rgbd/ as finalized (the units' factory registration) instead of "
                        "registering a copy with the true calibration first")
    p.add_argument("--isolation", action="store_true",
                   help="only time tsdf_mesh at the first voxel in the child and in-process, --repeat each, alternating")
    a = p.parse_args()
    import open3d as o3d
    from sim.truth import truth_calibration
    with tempfile.TemporaryDirectory() as tmp:
        out = a.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        if a.as_finalized:
            src, cal = a.session, out / "calibration.json"
            cal.write_text(json.dumps(truth_calibration(a.session)))
        else:
            src, cal = truth_registered(a.session, Path(tmp) / "registered")
        views, unbiased, missing = bench_views(src, cal, a.frame)
        if a.isolation:
            emit_isolation(views, float(a.voxels.split(",")[0]), a.repeat, a.json)
            return
        gt = o3d.io.read_triangle_mesh(str(a.session / "ground_truth" / "mesh" / f"{a.frame}.ply"))
        gt_V, gt_T = np.asarray(gt.vertices), np.asarray(gt.triangles)
        gt_samples = sample_surface(gt_V, gt_T, N_SAMPLES, np.random.default_rng(1))
        visible = visible_mask(a.session, a.frame, gt_samples)
        rows = [cloud_row(views, gt_V, gt_T, gt_samples, visible, 0)]
        print(rows[-1], flush=True)
        for vox in sorted((float(x) for x in a.voxels.split(",")), reverse=True):
            rows.append(mesh_row(views, vox, gt_V, gt_T, gt_samples, visible, out, a.repeat, 0, f"mesh {vox * 1e3:g} mm"))
            print({k: v for k, v in rows[-1].items() if not k.endswith("runs_s")}, flush=True)
        # What the per-unit depth bias costs: the same mesh with the true bias taken out.
        rows.append(mesh_row(unbiased, 0.01, gt_V, gt_T, gt_samples, visible, out, 1, 0, "mesh 10 mm, depth bias removed"))
        print({k: v for k, v in rows[-1].items() if not k.endswith("runs_s")}, flush=True)
    result = {"machine": machine(), "session": str(a.session), "frame": a.frame, "missing": missing,
              "registration": "as finalized" if a.as_finalized else "true calibration",
              "repeat": a.repeat, "visible_share": float(visible.mean()), "rows": rows}
    acc_cols = ["what", "triangles_M", "accuracy_mm", "accuracy_median_mm", "completeness_mm", "completion_ratio",
                "completeness_visible_mm", "completion_ratio_visible", "ssim_mean"]
    time_cols = ["what", "tsdf_s", "texture_s", "write_obj_s", "write_ply_s", "triangles_M", "chunks",
                 "chunk_max_triangles_M", "obj_MB", "png_MB", "ply_MB"]
    emit(result, [("accuracy", rows, acc_cols), ("time", rows[1:], time_cols)], a.json)


if __name__ == "__main__":
    main()
