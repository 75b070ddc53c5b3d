"""AprilTag detector options against the synthetic scene's true corners (docs/accuracy.md,
"Tag detection"; the figures DetectorConfig's defaults in align/tags.py are chosen by).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_align_detect.py [--session DIR] [--repeat 3] [--json OUT]

Without --session it renders a fresh capture session (``sim.make.make_session(…, sequence="capture",
frames=2, seed=0)``, about a minute) into a temporary folder. For every quad_decimate × refine_edges
× quad_sigma it detects tags in every camera's undistorted 1080p colour frames and compares the
corners, in the OpenCV pixel convention (``align.tags.opencv_corners``), with the true corners
(``ground_truth/tags.json`` corners_world, moved by ``world_to_color`` and projected with
``K_optimal`` — as ``sim.validate.tag_corner_errors_px`` does).

A tag counts as in view when its four corners project inside the image and its centre and four
points just inside its corners are not hidden (a ray-cast of the true mesh from the camera hits
them within 1 cm); partly hidden tags are listed apart, since the detector may or may not find them.

Where ../shared/data/real/apriltag is present it also counts, per configuration, the tags found in
the real photos: of the 47 the reference detector lists for the three aprilrobotics images (same
id, centre within 2 px) and in all the pupil_labs images (no list; more is better) — the
synthetic scene's tags are large and clean, the photos have small, blurred and noisy ones.
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import emit, machine, truth_registered  # noqa: E402
from calibrate.camera import project, transform_points  # noqa: E402
from capture.session import open_session  # noqa: E402
from sim.validate import gt_cameras  # noqa: E402

from align.tags import DetectorConfig, detect_tags, opencv_corners  # noqa: E402

DECIMATES = (1.0, 1.5, 2.0, 3.0)
REFINE = (True, False)
SIGMAS = (0.0, 0.8)
#: A ray-cast hit this close to the tag point means the point is seen (the mesh is exact).
VISIBLE_TOL_M = 0.01
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "apriltag"


def _real_images():
    """(grey, expected [(id, centre)] or None) for the real photos, [] when they are absent."""
    out = []
    for jpg in sorted((REAL / "aprilrobotics").glob("*.jpg")):
        exp = []
        for line in jpg.with_suffix(".txt").read_text().splitlines():
            nums = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", line)]
            if len(nums) == 9:
                exp.append((int(nums[0]), np.array(nums[1:]).reshape(4, 2).mean(0)))
        out.append((cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE), exp))
    for png in sorted((REAL / "pupil_labs").glob("*.png")):
        out.append((cv2.imread(str(png), cv2.IMREAD_GRAYSCALE), None))
    return out


def real_recall(images, cfg: DetectorConfig) -> dict:
    det = cfg.detector()
    ref_found = ref_total = other_found = 0
    for grey, exp in images:
        dets = detect_tags(grey, cfg, detector=det)
        if exp is None:
            other_found += len(dets)
            continue
        ref_total += len(exp)
        free = set(range(len(dets)))
        for eid, centre in exp:
            hit = next((j for j in sorted(free) if dets[j].id == eid
                        and np.linalg.norm(dets[j].center_px - centre) < 2), None)
            if hit is not None:
                free.discard(hit)
                ref_found += 1
    return {"aprilrobotics_found": f"{ref_found}/{ref_total}", "pupil_labs_found": other_found}


def _views(root: Path):
    """(name, grey image, true corners per tag id in view, ids partly hidden) per camera and frame."""
    import open3d as o3d
    tags = json.loads((root / "ground_truth" / "tags.json").read_text())["tags"]
    s = open_session(root)
    views = []
    for n in s.frame_numbers:
        mesh = o3d.io.read_triangle_mesh(str(root / "ground_truth" / "mesh" / f"{n}.ply"))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        for cam in gt_cameras(root):
            K, T = np.array(cam["K_optimal"]), np.array(cam["world_to_color"])
            centre_w = -T[:3, :3].T @ T[:3, 3]
            grey = cv2.cvtColor(s.read_rgb(cam["name"], n), cv2.COLOR_BGR2GRAY)
            h, w = grey.shape
            in_view, partly = {}, []
            for t in tags:
                Pw = np.array(t["corners_world"])
                Pc = transform_points(T, Pw)
                if not (Pc[:, 2] > 0).all():
                    continue
                uv = project(Pc, K)
                if not ((uv >= 0).all() and (uv[:, 0] <= w - 1).all() and (uv[:, 1] <= h - 1).all()):
                    continue
                mid = Pw.mean(0)
                pts = np.vstack([mid, mid + 0.9 * (Pw - mid)])
                d = pts - centre_w
                dist = np.linalg.norm(d, axis=1)
                rays = np.hstack([np.tile(centre_w, (len(pts), 1)), d / dist[:, None]]).astype(np.float32)
                hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
                seen = np.abs(hit - dist) < VISIBLE_TOL_M
                if seen.all():
                    in_view[t["id"]] = uv
                elif seen.any():
                    partly.append(t["id"])
            views.append((f"{cam['name']}/{n}", grey, in_view, partly))
    return views


def measure(views, cfg: DetectorConfig, repeat: int) -> dict:
    det = cfg.detector()
    found = in_view = partly_found = partly = wrong = 0
    errs, offsets, times = [], [], []
    for _, grey, truth, hidden in views:
        for _ in range(repeat):
            t0 = time.perf_counter()
            dets = detect_tags(grey, cfg, detector=det)
            times.append(time.perf_counter() - t0)
        in_view += len(truth)
        partly += len(hidden)
        for d in dets:
            if d.id in truth:
                found += 1
                diff = opencv_corners(d) - truth[d.id]
                errs += list(np.linalg.norm(diff, axis=1))
                offsets.append(diff)
            elif d.id in hidden:
                partly_found += 1
            else:
                wrong += 1
    off = np.concatenate(offsets) if offsets else np.zeros((0, 2))
    return {"quad_decimate": cfg.quad_decimate, "refine_edges": cfg.refine_edges, "quad_sigma": cfg.quad_sigma,
            "found": f"{found}/{in_view}", "found_n": found, "in_view_n": in_view,
            "partly_hidden_found": f"{partly_found}/{partly}", "other": wrong,
            "corner_err_median_px": float(np.median(errs)) if errs else None,
            "corner_err_max_px": float(np.max(errs)) if errs else None,
            "mean_offset_x_px": float(off[:, 0].mean()) if len(off) else None,
            "mean_offset_y_px": float(off[:, 1].mean()) if len(off) else None,
            "time_per_image_ms": statistics.median(times) * 1e3}


def report(root: Path, repeat: int, json_path: str | None) -> None:
    views = _views(root)
    real = _real_images()
    rows = []
    for dec in DECIMATES:
        for refine in REFINE:
            for sigma in SIGMAS:
                cfg = DetectorConfig(quad_decimate=dec, refine_edges=refine, quad_sigma=sigma)
                rows.append(measure(views, cfg, repeat))
                if real:
                    rows[-1].update(real_recall(real, cfg))
                r = rows[-1]
                print(f"decimate {dec} refine {refine} sigma {sigma}: {r['found']}, median "
                      f"{r['corner_err_median_px']:.3f} max {r['corner_err_max_px']:.3f} px, "
                      f"{r['time_per_image_ms']:.0f} ms", file=sys.stderr)
    h, w = views[0][1].shape
    result = {"machine": machine(), "session": str(root), "images": len(views), "image_size_px": [w, h],
              "repeat": repeat, "threads": DetectorConfig().threads,
              "defaults": asdict(DetectorConfig()), "rows": rows}
    cols = ["quad_decimate", "refine_edges", "quad_sigma", "found", "partly_hidden_found", "other",
            "corner_err_median_px", "corner_err_max_px", "mean_offset_x_px", "mean_offset_y_px",
            "time_per_image_ms"] + (["aprilrobotics_found", "pupil_labs_found"] if real else [])
    emit(result, [(f"Tag detection: {len(views)} images {w}×{h}, {repeat} timed runs each", rows, cols)],
         json_path)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--session", type=Path, help="an existing synthetic capture session (read only)")
    p.add_argument("--repeat", type=int, default=3, help="timed detections per image")
    p.add_argument("--json", default=None, help="also write the results here")
    a = p.parse_args()
    from sim.make import make_session
    with tempfile.TemporaryDirectory() as tmp:
        root = a.session
        if root is None:
            root = Path(tmp) / "cap"
            make_session(root, sequence="capture", frames=2, seed=0, progress=False)
        # the units' factory lenses are off the truth: a copy undistorted with the true lenses,
        # so the corners are compared in the geometry their true projection assumes
        registered, _ = truth_registered(root, Path(tmp) / "registered")
        report(registered, a.repeat, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
