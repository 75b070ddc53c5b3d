"""Knobs of the compression benchmark (issue 9), measured in one run on one session.

1. ``codec``: libx265 preset (ultrafast / veryfast / medium) and hole handling (filled + mask
   against holes coded as 0) — size and encode time of one camera's depth clip at QP 25, for
   the Y-only and the YUV packing (median of ``--repeats``).
2. ``lossless``: 16-bit PNG (OpenCV's default level) and zstd levels 1/3/9/19 over
   delta-coded depth — ms and MB per 1920×1080 depth image (median over the session's images).
3. ``voxel``: the point-cloud voxel filter of the distortion measurement (2 cm, 1 cm, none)
   — SSIM, Chamfer and the evaluation time of h265-y at QP 25 and 45 (one evaluated frame).

    .venv/bin/python bench/bench_compress.py SESSION --calibration C [--frames 1-6] [--json FILE]

(``make demo`` leaves demo_out/lab_capture and demo_out/align/calibration.json.)
"""
from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine, median, now  # noqa: E402

import numpy as np  # noqa: E402


def codec_rows(depths: list[np.ndarray], repeats: int) -> list[dict]:
    from process.compress import packing as pk
    from process.compress.benchmark import depth_range_mm
    from process.compress.lossless import mask_compress
    from process.compress.video import encode_decode
    lo, hi = depth_range_mm(depths)
    filled = [pk.fill_invalid(d) for d in depths]
    mask_bytes = sum(len(mask_compress(d > 0)) for d in depths)
    packings = {"h265-y": (partial(pk.pack_y, bits=8, near_mm=lo, far_mm=hi), "gray"),
                "h265-yuv": (partial(pk.pack_yuv, bits=10), "yuv444p10le")}
    rows = []
    for name, (pack, fmt) in packings.items():
        for holes, clip in (("fill", filled), ("zero", depths)):
            planes = [pack(d) for d in clip]
            for preset in ("ultrafast", "veryfast", "medium"):
                if holes == "zero" and preset != "ultrafast":
                    continue
                runs = [encode_decode(planes, 25, fmt, preset=preset) for _ in range(repeats)]
                size = runs[0].size_bytes + (mask_bytes if holes == "fill" else 0)
                rows.append({"pipeline": name, "holes": holes, "preset": preset, "KB_per_frame": size / len(clip) / 1e3,
                             "encode_ms_per_frame": median(r.encode_s for r in runs) / len(clip) * 1e3,
                             "decode_ms_per_frame": median(r.decode_s for r in runs) / len(clip) * 1e3})
    base = {r["pipeline"]: r for r in rows if r["preset"] == "ultrafast" and r["holes"] == "fill"}
    for r in rows:
        b = base[r["pipeline"]]
        r["size_ratio"] = r["KB_per_frame"] / b["KB_per_frame"]
        r["encode_ratio"] = r["encode_ms_per_frame"] / b["encode_ms_per_frame"]
    return rows


def lossless_rows(depths: list[np.ndarray]) -> list[dict]:
    from process.compress.lossless import delta_compress, png_encode
    coders = {"PNG 16-bit (OpenCV default)": png_encode}
    coders |= {f"delta + zstd {lv}": partial(delta_compress, level=lv) for lv in (1, 3, 9, 19)}
    rows = []
    for name, enc in coders.items():
        times, sizes = [], []
        for d in depths:
            t = now()
            sizes.append(len(enc(d)))
            times.append(now() - t)
        rows.append({"coder": name, "ms_per_image": median(times) * 1e3, "MB_per_image": median(sizes) / 1e6})
    return rows


def voxel_rows(scene, frames) -> list[dict]:
    from process.compress.benchmark import CompressConfig, run_benchmark
    rows = []
    for voxel in (0.02, 0.01, None):
        cfg = CompressConfig(pipelines=("h265-y",), qps=(25, 45), voxel_m=voxel, eval_frames=1)
        t = now()
        doc = run_benchmark(scene, frames, cfg, progress=False)
        total = now() - t
        for p in doc["points"]:
            rows.append({"voxel_m": voxel or "none", "QP": p["qp"], "ssim": p["ssim"], "chamfer_mm": p["chamfer_m"] * 1e3,
                         "rmse_mm": p["rmse_m"] * 1e3, "evaluation_s": total - doc["coding_s"]})
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("session")
    p.add_argument("--calibration", required=True)
    p.add_argument("--frames", default="1-6")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    from process.scene import open_scene, parse_frames
    scene = open_scene(args.session, calibration=args.calibration)
    frames = parse_frames(args.frames, scene.frames)
    clip = [scene.view(scene.cameras[0], n).depth_mm for n in frames]
    every = [scene.view(c, n).depth_mm for c in scene.cameras for n in frames]
    out = {"machine": machine(), "session": str(scene.root), "frames": frames,
           "codec": codec_rows(clip, args.repeats), "lossless": lossless_rows(every), "voxel": voxel_rows(scene, frames)}
    emit(out, [("libx265 preset and hole handling (one camera's depth clip, QP 25)", out["codec"],
                ["pipeline", "holes", "preset", "KB_per_frame", "size_ratio", "encode_ms_per_frame", "encode_ratio",
                 "decode_ms_per_frame"]),
               ("lossless depth coders (per 1920×1080 image, median)", out["lossless"],
                ["coder", "ms_per_image", "MB_per_image"]),
               ("point-cloud voxel filter of the distortion measurement (h265-y)", out["voxel"],
                ["voxel_m", "QP", "ssim", "chamfer_mm", "rmse_mm", "evaluation_s"])], args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
