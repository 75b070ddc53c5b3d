"""The mesh stage per frameset, today's path against the baseline kept in bench/ (issue 15):
time, CPU time and peak resident memory of each stage, and accuracy against the simulator's
ground truth, all in one run (docs/benchmarks.md, "Mesh stage: baseline against today").

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_mesh.py SIM_SESSION [--frames 1] [--voxel 0.005]
        [--paths baseline,cpu] [--repeat 1] [--no-accuracy] [--json FILE]

SIM_SESSION is a ``station-sim make`` session (it has ground_truth/). A copy holding only
``--frames`` is registered with the true calibration first (``_common.registered_copy``), so only
the meshing is measured. ``--paths``: ``baseline`` (bench/_baseline_tsdf.py and
_baseline_texture.py, the mesh path before issue 15, run stage by stage exactly as its
``make_mesh`` did), and one entry per Open3D device for today's ``process.tsdf.make_mesh``
(``cpu``, ``cuda:0``, ``auto``). Each path makes the frameset's OBJ + MTL + PNG + PLY into a
temporary folder; paths alternate within a repeat.

Per path: wall seconds per stage, and CPU seconds (this process and its children: the
fusion runs in a child interpreter in both) for the whole frameset; peak RSS per stage (Linux
VmHWM, reset before each stage; the child's own for the fusion). Accuracy (once per path, on
the PLY it wrote): accuracy / completeness as ``bench/accuracy_process_mesh.py`` measures them
(200 k samples, seed 0). The geometry of each path is compared with the first path's: vertex
sets and triangle sets, exactly (bit for bit, in any order); where they differ (another
device), the distance of its vertices to the first path's surface. The PLY vertex colours are
compared where the vertices coincide (mean absolute difference, 0–255).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine, registered_copy  # noqa: E402

import numpy as np  # noqa: E402


def subset_session(session: Path, frames: list[int], work: Path) -> Path:
    """A view of ``session`` whose journal holds only ``frames`` (everything else linked), so
    registering it costs those frames only."""
    dest = work / session.name
    dest.mkdir(parents=True)
    if sorted(frames) != list(range(min(frames), max(frames) + 1)):
        raise SystemExit(f"--frames {frames}: give consecutive frames (the session's frame range must stay whole)")
    doc = json.loads((session / "session.json").read_text())
    doc["frames"] = {**doc.get("frames", {}), "first": min(frames), "count": len(frames)}
    doc["frames_journaled"] = len(frames)
    (dest / "session.json").write_text(json.dumps(doc))
    lines = [ln for ln in (session / "frames.jsonl").read_text().splitlines()
             if ln.strip() and json.loads(ln).get("index") in frames]
    if not lines:
        raise SystemExit(f"{session}: none of frames {frames} in frames.jsonl")
    (dest / "frames.jsonl").write_text("\n".join(lines) + "\n")
    for name in ("spool", "ground_truth", "photogrammetry"):
        if (session / name).exists():
            (dest / name).symlink_to((session / name).resolve(), target_is_directory=True)
    return dest


def _cpu_s() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def baseline_make_mesh(views, voxel_m: float, out_obj: Path) -> dict:
    """The baseline's ``make_mesh``, stage by stage, timed and with each stage's peak RSS."""
    import _baseline_texture as bt
    import _baseline_tsdf as bs
    from process.tsdf import _Stages
    stages = _Stages()
    cfg = bs.MeshConfig(voxel_m=voxel_m)
    with stages("tsdf"):
        V, T, C, stats = bs.tsdf_mesh(views, cfg)
    child_peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024 / 1e9
    used = [v for v in views if v.camera in stats["views_used"]]
    with stages("texture"):
        uvs, atlas, _ = bt.texture_mesh(V, T, used, cfg.texture)
    with stages("write_ply"):
        bt.write_mesh_ply(out_obj.with_suffix(".ply"), V, T, C)
    with stages("write_obj"):
        bt.write_textured_obj(out_obj, V, T, uvs, atlas)
    peak = dict(stages.peak_gb)
    peak["tsdf"] = max(peak["tsdf"], child_peak_gb)         # the fusion's child (largest child so far)
    return {"stages_s": {"tsdf": stages.time_s["tsdf"], "texture": stages.time_s["texture"],
                         "write_ply": stages.time_s["write_ply"], "write_obj": stages.time_s["write_obj"]},
            "tsdf_detail_s": stats["time"], "peak_rss_gb": peak, "triangles": stats["triangles"]}


def today_make_mesh(views, voxel_m: float, out_obj: Path, device: str) -> dict:
    from process.tsdf import MeshConfig, make_mesh
    t = time.perf_counter()
    stats = make_mesh(views, MeshConfig(voxel_m=voxel_m), out_obj, device=device)
    total = time.perf_counter() - t
    tm = stats["time"]
    tsdf = total - tm["texture_s"] - tm["write_ply_s"] - tm["write_obj_s"]     # child start + fusion
    return {"stages_s": {"tsdf": tsdf, "texture": tm["texture_s"], "write_ply": tm["write_ply_s"],
                         "write_obj": tm["write_obj_s"]},
            "tsdf_detail_s": {k: v for k, v in tm.items() if k not in ("texture_s", "write_s", "write_ply_s", "write_obj_s")},
            "peak_rss_gb": stats["peak_rss_gb"], "triangles": stats["triangles"], "device": stats["device"]}


def read_mesh(ply: Path):
    import open3d as o3d
    m = o3d.io.read_triangle_mesh(str(ply))
    return (np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64),
            np.round(np.asarray(m.vertex_colors) * 255).astype(np.uint8))


def _vertex_hash(V: np.ndarray) -> np.ndarray:
    bits = V.astype(np.float32).view(np.uint32).astype(np.uint64)
    with np.errstate(over="ignore"):
        return (bits[:, 0] * np.uint64(0x9E3779B97F4A7C15) ^ bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)
                ^ bits[:, 2] * np.uint64(0x165667B19E3779F9))


def compare_geometry(ref, other) -> dict:
    """Bit-exact vertex and triangle sets (in any order), colour difference on shared
    vertices, and the other's vertices' distance to the reference surface."""
    (V0, T0, C0), (V1, T1, C1) = ref, other
    h0, h1 = _vertex_hash(V0), _vertex_hash(V1)
    with np.errstate(over="ignore"):
        t0 = np.sort(h0[T0].sum(1)) if len(T0) else np.zeros(0, np.uint64)
        t1 = np.sort(h1[T1].sum(1)) if len(T1) else np.zeros(0, np.uint64)
    same_v = len(V0) == len(V1) and np.array_equal(np.sort(h0), np.sort(h1))
    same_t = len(T0) == len(T1) and np.array_equal(t0, t1)
    o0, o1 = np.argsort(h0), np.argsort(h1)
    common, i0, i1 = np.intersect1d(h0[o0], h1[o1], assume_unique=False, return_indices=True)
    colour = np.abs(C0[o0[i0]].astype(int) - C1[o1[i1]].astype(int))
    out = {"same_vertices": bool(same_v), "same_triangles": bool(same_t), "triangles": int(len(T1)),
           "shared_vertices": int(len(common)), "colour_mad": float(colour.mean()) if len(common) else None,
           "colour_p99": float(np.quantile(colour.max(1), 0.99)) if len(common) else None}
    if not same_t:
        from accuracy_process_mesh import distances_to_mesh
        rng = np.random.default_rng(0)
        pick = rng.choice(len(V1), min(200_000, len(V1)), replace=False)
        d = distances_to_mesh(V1[pick], V0, T0)
        out |= {"vertex_to_ref_mean_mm": float(d.mean() * 1e3), "vertex_to_ref_p99_mm": float(np.quantile(d, 0.99) * 1e3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("--frames", default="1", help="comma-separated frame numbers (default 1)")
    ap.add_argument("--voxel", type=float, default=0.005)
    ap.add_argument("--paths", default="baseline,cpu", help="baseline and/or Open3D devices for today's path")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--no-accuracy", action="store_true", help="skip the ground-truth accuracy (saves ~1 min at 5 mm)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from process.scene import open_scene
    from sim.truth import truth_calibration
    frames = [int(x) for x in a.frames.split(",") if x.strip()]
    paths = [p.strip() for p in a.paths.split(",") if p.strip()]
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-mesh-") as tmp:
        tmp = Path(tmp)
        sub = subset_session(a.session, frames, tmp / "subset")
        src, cal = registered_copy(sub, tmp / "registered", truth_calibration(a.session))
        scene = open_scene(src, calibration=cal, depth_bias=False)
        runs: dict[str, list[dict]] = {p: [] for p in paths}
        for r in range(a.repeat):
            for n in frames:
                views, _ = scene.views(n)
                order = paths if r % 2 == 0 else paths[::-1]
                for p in order:
                    out = tmp / "out" / p.replace(":", "_") / f"{n}.obj"
                    out.parent.mkdir(parents=True, exist_ok=True)
                    c0, t0 = _cpu_s(), time.perf_counter()
                    rec = baseline_make_mesh(views, a.voxel, out) if p == "baseline" else \
                        today_make_mesh(views, a.voxel, out, p)
                    rec |= {"frame": n, "repeat": r, "wall_s": time.perf_counter() - t0, "cpu_s": _cpu_s() - c0,
                            "obj_MB": out.stat().st_size / 1e6, "ply_MB": out.with_suffix(".ply").stat().st_size / 1e6}
                    runs[p].append(rec)
                    print(p, json.dumps({k: v for k, v in rec.items() if k != "tsdf_detail_s"}), flush=True)
        # accuracy and agreement on the first frame's files of the last repeat
        n = frames[0]
        meshes = {p: read_mesh(tmp / "out" / p.replace(":", "_") / f"{n}.ply") for p in paths}
        acc = {}
        if not a.no_accuracy:
            import open3d as o3d
            from accuracy_process_mesh import N_SAMPLES, distances_to_mesh, errors, sample_surface, visible_mask
            gt = o3d.io.read_triangle_mesh(str(a.session / "ground_truth" / "mesh" / f"{n}.ply"))
            gt_V, gt_T = np.asarray(gt.vertices), np.asarray(gt.triangles)
            gt_samples = sample_surface(gt_V, gt_T, N_SAMPLES, np.random.default_rng(1))
            visible = visible_mask(sub, n, gt_samples)
            for p, (V, T, _) in meshes.items():
                rec_pts = sample_surface(V, T, N_SAMPLES, np.random.default_rng(0))
                acc[p] = errors(distances_to_mesh(rec_pts, gt_V, gt_T), distances_to_mesh(gt_samples, V, T), visible)
        agreement = {p: compare_geometry(meshes[paths[0]], meshes[p]) for p in paths[1:]}
    rows = []
    for p in paths:
        rs = runs[p]
        med = lambda xs: float(np.median(xs))        # noqa: E731
        row = {"path": p, "wall_s": med([r["wall_s"] for r in rs]), "cpu_s": med([r["cpu_s"] for r in rs]),
               **{f"{k}_s": med([r["stages_s"][k] for r in rs]) for k in ("tsdf", "texture", "write_ply", "write_obj")},
               **{f"peak_{k}_GB": max(r["peak_rss_gb"].get(k, 0.0) for r in rs) for k in rs[0]["peak_rss_gb"]},
               "triangles_M": rs[0]["triangles"] / 1e6, "obj_MB": rs[0]["obj_MB"], "ply_MB": rs[0]["ply_MB"],
               **acc.get(p, {})}
        rows.append(row)
    if "baseline" in paths:
        base = rows[paths.index("baseline")]
        for row in rows:
            row["speedup_wall"] = base["wall_s"] / row["wall_s"]
            row["speedup_cpu"] = base["cpu_s"] / row["cpu_s"]
            if "accuracy_mm" in row and "accuracy_mm" in base:
                row["accuracy_minus_baseline_mm"] = row["accuracy_mm"] - base["accuracy_mm"]
                row["completeness_minus_baseline_mm"] = row["completeness_mm"] - base["completeness_mm"]
    command = "OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_mesh.py " + " ".join(sys.argv[1:])
    result = {"machine": machine(), "command": command, "session": str(a.session), "frames": frames,
              "voxel_m": a.voxel, "repeat": a.repeat, "rows": rows, "runs": runs, "agreement_with_first": agreement,
              "elapsed_s": time.perf_counter() - t_all}
    peak_cols = sorted({k for r in rows for k in r if k.startswith("peak_")})
    emit(result, [("time per frameset (median of repeats)", rows,
                   ["path", "wall_s", "cpu_s", "speedup_wall", "speedup_cpu", "tsdf_s", "texture_s", "write_obj_s",
                    "write_ply_s", "triangles_M", "obj_MB", "ply_MB"]),
                  ("peak RSS per stage (GB)", rows, ["path"] + peak_cols),
                  ("accuracy against ground truth", rows,
                   ["path", "accuracy_mm", "completeness_mm", "completeness_visible_mm", "completion_ratio",
                    "accuracy_minus_baseline_mm", "completeness_minus_baseline_mm"]),
                  (f"agreement with {paths[0]}", [{"path": p, **v} for p, v in agreement.items()],
                   ["path", "same_vertices", "same_triangles", "triangles", "colour_mad", "colour_p99",
                    "vertex_to_ref_mean_mm", "vertex_to_ref_p99_mm"])], a.json)
    print(f"\ncommand: {command}")


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    main()
