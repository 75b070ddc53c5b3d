"""The CPU rasteriser's time per view, forward and backward, against its tile size
(docs/benchmarks.md, "Splat rasteriser on the CPU (issue 16)").

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_splat_raster.py [--scale 0.0833333333] \
        [--voxel 0.1] [--repeat 3] [--work DIR]

The synthetic lab's frame 1 (``accuracy_splat_train.make_lab``) at ``--scale``, its
initialisation at ``--voxel``; each camera's view rendered and back-propagated ``--repeat``
times per tile size (4, 8, 16 px; one torch thread), median per tile size and its ratio to
the 8 px tiles'.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, md_table, median  # noqa: E402
from accuracy_splat_train import frame_inputs, make_lab  # noqa: E402


def main(argv=None) -> int:
    import torch
    import process.splat_raster as raster
    from process.scene import open_scene
    from process.splat_train import params_from_fields, train_views
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scale", type=float, default=1 / 12)
    p.add_argument("--voxel", type=float, default=0.1)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--work", default="/tmp/splat_train_bench")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    Path(args.work).mkdir(parents=True, exist_ok=True)
    views, fields = frame_inputs(open_scene(make_lab(Path(args.work), args.scale)), 1, args.voxel, 0)
    tv = train_views(views, 1.0)
    params = params_from_fields(fields, 0, "cpu")
    default = raster._TILE_PX
    rows = []
    try:
        for tile in (4, 8, 16):
            raster._TILE_PX = tile
            times = []
            for _ in range(args.repeat):
                for v in tv:
                    t = time.perf_counter()
                    out = raster.render(params, 0, torch.tensor(v.K, dtype=torch.float32),
                                        torch.tensor(v.world_to_camera, dtype=torch.float32), v.image.shape[1],
                                        v.image.shape[0], torch.zeros(3))
                    out.image.sum().backward()
                    times.append(time.perf_counter() - t)
            rows.append({"tile_px": tile, "median_s": median(times), "min_s": min(times), "max_s": max(times)})
    finally:
        raster._TILE_PX = default
    base = next(r["median_s"] for r in rows if r["tile_px"] == 8)
    for r in rows:
        r["vs_8px"] = r["median_s"] / base
    m = machine()
    h, w = tv[0].image.shape[:2]
    print(f"machine: {m['nproc']} cores, {m['cpu']}, load {m['loadavg_1m']}, {m['date_utc']}; "
          f"{w}×{h}, {len(fields['x'])} Gaussians, {args.repeat}×{len(tv)} views per tile size")
    print(md_table(rows, ["tile_px", "median_s", "min_s", "max_s", "vs_8px"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
