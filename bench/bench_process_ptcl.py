"""Point-cloud fusion of one frameset (4 × 1920×1080): ours against Open3D's
``create_from_rgbd_image`` on the same views, in the same run, plus the voxel filter and the
PLY write (figures for docs/benchmarks.md).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_process_ptcl.py SIM_SESSION [--repeat 5] [--as-finalized]
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from _common import median, now, truth_registered

from geometry.ply import point_fields, write_ply
from process.ptcl import PtclConfig, fuse, voxel_downsample
from process.scene import open_scene
from sim.truth import truth_calibration


def open3d_fuse(views):
    import open3d as o3d
    out = o3d.geometry.PointCloud()
    for v in views:
        h, w = v.depth_mm.shape
        intr = o3d.camera.PinholeCameraIntrinsic(w, h, v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2])
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(v.color[..., ::-1])), o3d.geometry.Image(v.depth_mm),
            depth_scale=1000.0, depth_trunc=10.0, convert_rgb_to_intensity=False)
        out += o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr, v.world_to_camera)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--as-finalized", action="store_true", help="the session's rgbd/ as finalized, not re-registered")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if a.as_finalized:
            src, cal = a.session, Path(tmp) / "calibration.json"
            cal.write_text(json.dumps(truth_calibration(a.session)))
        else:       # the simulator finalizes with the units' factory calibration: register with the truth
            src, cal = truth_registered(a.session, Path(tmp) / "registered")
        # The depth as the sensor reports it, as the docs' figures were measured: open_scene would
        # otherwise remove the truth calibration's depth bias (the fusion's cost is the same, the
        # voxel filter's point counts are not).
        views, _ = open_scene(src, calibration=cal, depth_bias=False).views(1)
        ours, theirs, vox, ply, ply_vox = [], [], {}, [], []
        for _ in range(a.repeat):
            t = now(); cloud = fuse(views, PtclConfig()); ours.append(now() - t)
            t = now(); o3 = open3d_fuse(views); theirs.append(now() - t)
            for v in (0.005, 0.01, 0.02):
                t = now(); small = voxel_downsample(cloud, v); vox.setdefault(v, []).append(now() - t)
            t = now(); write_ply(Path(tmp) / "full.ply", point_fields(cloud.points, cloud.colors)); ply.append(now() - t)
            small = voxel_downsample(cloud, 0.005)
            t = now(); write_ply(Path(tmp) / "v5.ply", point_fields(small.points, small.colors)); ply_vox.append(now() - t)
        print(f"points: ours {len(cloud)}, Open3D {len(o3.points)}; after 5 mm voxels {len(small)}")
        print(f"fusion of 4 views: ours {median(ours):.3f} s, Open3D create_from_rgbd_image {median(theirs):.3f} s, "
              f"ratio Open3D/ours {median(theirs) / median(ours):.2f} (medians of {a.repeat})")
        for v, ts in vox.items():
            print(f"voxel {v * 1000:.0f} mm: {median(ts):.3f} s")
        print(f"PLY write: full {median(ply):.3f} s ({(Path(tmp) / 'full.ply').stat().st_size / 1e6:.0f} MB), "
              f"5 mm {median(ply_vox):.3f} s ({(Path(tmp) / 'v5.ply').stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
