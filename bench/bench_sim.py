"""Synthetic rendering throughput: 4 cameras, 1920×1080 colour + 640×576 depth per frameset.

Measures
  (a) ``SimWorld.render(n)``: the pure render of one frameset. The ray tables are computed on
      first use; they are computed (and timed) first, then frame 1 is rendered as warm-up
      (timed, reported apart), then frames 2… are timed and the median reported;
  (a') the per-stage split of one camera's render, timed around the same calls
      ``SimWorld._render_camera`` makes (re-issued here; the sim code is not touched) and
      checked to give byte-identical output;
  (a'') what ``make_session`` does per camera besides rendering (registration, PNG encodes,
      fsync'd writes), timed the same way;
  (b) ``sim.make.make_session`` end to end (spool, dataset PNGs, ground truth) for
      workers=1 and workers=2 in the same run, alternating, and their ratio.

    .venv/bin/python bench/bench_sim.py [--quick] [--parts render,post,make] [--json FILE] [--keep DIR]
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine, median, now  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

N_CAMERAS = 4


def bench_render(repeats: int, stage_repeats: int, seed: int = 0) -> dict:
    from sim.world import SimWorld
    t = now()
    world = SimWorld.create(n_frames=1 + max(repeats, stage_repeats), seed=seed)
    create_s = now() - t
    t = now()
    for cam in world.cameras:
        world.rays(cam, "color"), world.rays(cam, "depth")
    rays_s = now() - t
    t = now()
    world.render(1)
    first_s = now() - t
    times = []
    for n in range(2, 2 + repeats):
        t = now()
        out = world.render(n)
        times.append(now() - t)
    assert len(out) == N_CAMERAS
    med = median(times)
    res = {"create_s": create_s, "rays_all_cameras_s": rays_s, "first_frame_after_rays_s": first_s,
           "first_frame_cold_s": rays_s + first_s, "frames_timed": len(times),
           "frameset_s": times, "frameset_median_s": med, "framesets_per_s": 1 / med,
           "camera_frames_per_s": N_CAMERAS / med}
    res["stages"] = bench_stages(world, stage_repeats, seed)
    return res


def bench_stages(world, repeats: int, seed: int, cam_index: int = 0) -> dict:
    """Per-stage split of camera ``cam_index``'s render (frames 2…)."""
    from geometry.raycast import MeshRenderer
    cam = world.cameras[cam_index]
    laps: dict[str, list[float]] = {}
    whole, matches = [], []
    for n in range(2, 2 + repeats):
        t = now()
        renderer = MeshRenderer(world.mesh_at(n), mipmaps=True)
        laps.setdefault("frameset: mesh_at + BVH + mip pyramids (shared by 4 cameras)", []).append(now() - t)
        t = now()
        ref = world._render_camera(renderer, cam, np.random.default_rng([seed, n, cam_index]))
        whole.append(now() - t)
        last = [now()]

        def lap(name):
            t1 = now()
            laps.setdefault(name, []).append(t1 - last[0])
            last[0] = t1
        timed = world._render_camera(renderer, cam, np.random.default_rng([seed, n, cam_index]), lap)
        jpeg = timed.color_jpeg
        matches.append(jpeg == ref.color_jpeg and np.array_equal(timed.depth_mm, ref.depth_mm))
        # the JPEG encode alone, on the same image the sensor encoded
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        t = now()
        cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])
        laps.setdefault("  of which cv2.imencode (q92)", []).append(now() - t)
    stages = {k: median(v) for k, v in laps.items()}
    cam_total = sum(v for k, v in stages.items() if not k.startswith(("frameset", "  ")))
    return {"camera": cam.info.name, "repeats": repeats, "camera_render_median_s": median(whole),
            "sum_of_stages_s": cam_total, "replica_matches_sim": all(matches), "stages_median_s": stages}


def bench_post_render(repeats: int, seed: int = 0, cam_index: int = 0) -> dict:
    """What ``sim.make._frame_job`` does with one rendered camera besides rendering it, timed
    around the same calls (re-issued here into a scratch folder), plus the per-frameset mesh
    PLY and the once-per-session static truth. The session writer's spool and dataset writes
    are mimicked by the encodes it performs (PNG compression 1) and its atomic fsync'd write."""
    from capture.register import register_depth, undistort_color
    from capture.session import _atomic_write_bytes, _npy_bytes
    from geometry.ply import write_ply
    from sim.make import _gt_depth_png, _write_static_truth
    from geometry.raycast import MeshRenderer
    from sim.world import SimWorld
    world = SimWorld.create(n_frames=1 + repeats, seed=seed)
    cam = world.cameras[cam_index]
    fc = cam.info.factory
    png1 = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    laps: dict[str, list[float]] = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench_post_"))
    try:
        for n in range(2, 2 + repeats):
            r = world._render_camera(MeshRenderer(world.mesh_at(n), mipmaps=True), cam,
                                     np.random.default_rng([seed, n, cam_index]))
            last = [now()]

            def lap(name):
                t1 = now()
                laps.setdefault(name, []).append(t1 - last[0])
                last[0] = t1
            cv2.imwrite(str(tmp / "gt_c.png"), _gt_depth_png(r.true_depth_color_m), png1)
            cv2.imwrite(str(tmp / "gt_d.png"), _gt_depth_png(r.true_depth_depthcam_m), png1)
            lap("ground-truth depth PNGs (2)")
            K_opt = cam.K_optimal
            lap("SimCamera.K_optimal")
            bgr = cv2.imdecode(np.frombuffer(r.color_jpeg, np.uint8), cv2.IMREAD_COLOR)
            lap("decode MJPEG")
            rgb = undistort_color(bgr, fc.color, K_opt)
            lap("undistort_color")
            depth = register_depth(r.depth_mm, fc, K_opt, fc.color.size)
            lap("register_depth")
            files = {"c.jpg": r.color_jpeg, "d.npy": _npy_bytes(r.depth_mm),
                     "rgb.png": cv2.imencode(".png", rgb, png1)[1].tobytes(),
                     "depth.png": cv2.imencode(".png", depth, png1)[1].tobytes()}
            lap("dataset PNG encodes (rgb + trans_depth)")
            for name, data in files.items():
                _atomic_write_bytes(tmp / name, data, fsync=True)
            lap("4 atomic writes with fsync (spool jpg + npy, 2 PNGs)")
            mesh = world.mesh_at(n)
            write_ply(tmp / "mesh.ply", {k: mesh.vertices[:, i] for i, k in enumerate("xyz")}, mesh.triangles)
            lap("frameset: mesh_at + PLY (once per frameset)")
        t = now()
        _write_static_truth(tmp / "static", world, "lab")
        laps.setdefault("session: static truth (OBJ, camera_pose, tags; once)", []).append(now() - t)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    stages = {k: median(v) for k, v in laps.items()}
    per_cam = sum(v for k, v in stages.items() if not k.startswith(("frameset", "session")))
    return {"camera": cam.info.name, "repeats": repeats, "stages_median_s": stages,
            "per_camera_s": per_cam,
            "per_frameset_s": 4 * per_cam + stages["frameset: mesh_at + PLY (once per frameset)"]}


def _du_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def bench_make(frames: int, repeats: int, workers_list=(1, 2), keep: str | None = None) -> dict:
    from sim.make import make_session
    threads = cv2.getNumThreads()
    runs = {w: [] for w in workers_list}
    inner = {w: [] for w in workers_list}
    size = None
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    try:
        for r in range(repeats):
            order = list(workers_list) if r % 2 == 0 else list(reversed(workers_list))
            for w in order:
                out = tmp / f"w{w}_r{r}"
                t = now()
                res = make_session(out, frames=frames, seed=0, workers=w, progress=False)
                runs[w].append(now() - t)
                inner[w].append(res.seconds)
                # make_session(workers=1) runs its worker initializer in this process, which
                # sets OpenCV to one thread; put it back so the next run starts alike.
                cv2.setNumThreads(threads)
                size = _du_bytes(out)
                if keep and w == max(workers_list) and r == repeats - 1:
                    if Path(keep).exists():
                        shutil.rmtree(keep)
                    shutil.move(str(out), keep)
                else:
                    shutil.rmtree(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = {}
    for w in workers_list:
        med = median(runs[w])
        rows[w] = {"workers": w, "frames": frames, "repeats": repeats, "wall_s": runs[w],
                   "wall_median_s": med, "framesets_per_s": frames / med,
                   "make_result_seconds_median": median(inner[w])}
    base = rows[workers_list[0]]["wall_median_s"]
    for w in workers_list:
        rows[w]["speedup_vs_w1"] = base / rows[w]["wall_median_s"]
    return {"runs": [rows[w] for w in workers_list], "output_bytes": size,
            "output_bytes_per_frameset": size / frames if size else None, "kept": keep}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer repeats and frames (about a minute)")
    ap.add_argument("--frames", type=int, help="frames per make_session run (default 4, quick 2)")
    ap.add_argument("--render-repeats", type=int, help="framesets timed after warm-up (default 3, quick 1)")
    ap.add_argument("--make-repeats", type=int, help="make_session runs per worker count, alternating "
                    "the order (default 2, quick 1)")
    ap.add_argument("--parts", default="render,post,make",
                    help="comma-separated subset of render (incl. stage split), post, make")
    ap.add_argument("--keep", help="keep the last workers=2 session here (for bench_replay --session)")
    ap.add_argument("--json", help="also write the JSON result to this file")
    a = ap.parse_args(argv)
    frames = a.frames or (2 if a.quick else 4)
    rrep = a.render_repeats or (1 if a.quick else 3)
    srep = 1 if a.quick else 2
    mrep = a.make_repeats or (1 if a.quick else 2)

    result = {"benchmark": "sim", "quick": a.quick, "machine": machine()}
    t0 = now()
    parts = set(a.parts.split(","))
    if "render" in parts:
        result["render"] = bench_render(rrep, srep)
    if "post" in parts:
        result["post_render"] = bench_post_render(srep)
    if "make" in parts:
        result["make_session"] = bench_make(frames, mrep, keep=a.keep)
    result["machine"]["loadavg_1m_end"] = round(os.getloadavg()[0], 2)
    result["total_s"] = now() - t0

    tables = []
    if "render" in result:
        _render_tables(result["render"], tables)
    if "post_render" in result:
        pr = result["post_render"]
        prow = [{"step": k, "s": v} for k, v in pr["stages_median_s"].items()]
        prow.append({"step": "per camera (sum of the per-camera steps)", "s": pr["per_camera_s"]})
        prow.append({"step": "per frameset (4 cameras + PLY)", "s": pr["per_frameset_s"]})
        tables.append((f"make_session's work besides rendering, one camera ({pr['camera']}), median of "
                       f"{pr['repeats']}", prow, ["step", "s"]))
    if "make_session" in result:
        mk = result["make_session"]
        tables.append((f"make_session end to end ({frames} framesets, "
                       f"{mk['output_bytes'] / 1e6:.0f} MB written in all)",
                       mk["runs"], ["workers", "frames", "repeats", "wall_median_s", "framesets_per_s",
                                    "speedup_vs_w1"]))
    emit(result, tables, a.json)
    return result


def _render_tables(render: dict, tables: list) -> None:
    rows = [{"what": "SimWorld.create", "s": render["create_s"]},
            {"what": "rays, 4 cameras colour+depth (first use)", "s": render["rays_all_cameras_s"]},
            {"what": "frame 1 after rays (warm-up)", "s": render["first_frame_after_rays_s"]},
            {"what": f"frameset, median of {render['frames_timed']}", "s": render["frameset_median_s"],
             "framesets/s": render["framesets_per_s"], "camera-frames/s": render["camera_frames_per_s"]}]
    tables.append(("SimWorld.render (4 × 1920×1080 colour + 640×576 depth)", rows,
                   ["what", "s", "framesets/s", "camera-frames/s"]))
    st = render["stages"]
    cam_s = st["sum_of_stages_s"]
    srows = [{"stage": k, "s": v, "share of camera": None if k.startswith(("frameset", "  ")) else f"{100 * v / cam_s:.0f}%"}
             for k, v in st["stages_median_s"].items()]
    srows.append({"stage": "sum of camera stages", "s": cam_s})
    srows.append({"stage": "SimWorld._render_camera (same camera, same frame)", "s": st["camera_render_median_s"]})
    tables.append((f"one camera ({st['camera']}), median of {st['repeats']}; timed output identical to untimed: "
                   f"{st['replica_matches_sim']}", srows, ["stage", "s", "share of camera"]))


if __name__ == "__main__":
    main()
