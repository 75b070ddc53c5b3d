"""Accuracy of the synthetic world against its own ground truth (docs/accuracy.md, issue 2).

    .venv/bin/python bench/accuracy_foundation.py [--session DIR] [--frames 2] [--seed 0]

Without --session it renders a fresh capture session into a temporary folder. The AprilTag
line is measured on a copy finalized with the true calibration: the session's own images are
undistorted with the units' factory lenses, which are off the truth (issue 13).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import truth_registered  # noqa: E402
from sim.make import make_session  # noqa: E402
from sim.validate import (depth_noise_ratio, depth_to_color_consistency_px, gt_cameras,  # noqa: E402
                          registration_error_mm, tag_corner_errors_px)


def report(root: Path) -> str:
    lines = ["| camera | depth→colour consistency, median / p99 (px) | registration error, median / p95 / p99 (mm) | "
             "registered coverage | depth noise std / model σ, per 1 m bin from 0.5 m |",
             "|---|---|---|---|---|"]
    for cam in gt_cameras(root):
        c = depth_to_color_consistency_px(root, cam)
        r, share = registration_error_mm(root, cam)
        noise = depth_noise_ratio(root, cam)
        ratios = ", ".join(f"{v[0]:.2f}" for v in noise.values())
        lines.append(f"| {cam['name']} | {np.median(c):.3f} / {np.percentile(c, 99):.3f} | "
                     f"{np.median(r):.2f} / {np.percentile(r, 95):.2f} / {np.percentile(r, 99):.2f} | "
                     f"{share:.0%} | {ratios} |")
    with tempfile.TemporaryDirectory() as tmp:
        t = tag_corner_errors_px(truth_registered(root, Path(tmp))[0])
    lines += ["", f"AprilTags found in the undistorted colour images: {len(t)}; worst-corner error against "
              f"the truth (after the library's +0.5 px convention) median {np.median(t):.2f} px, max {max(t):.2f} px."]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--session", type=Path)
    p.add_argument("--frames", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    if a.session:
        print(report(a.session))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        root = make_session(Path(tmp) / "s", frames=a.frames, seed=a.seed, progress=False).root
        print(report(root))
    return 0


if __name__ == "__main__":
    sys.exit(main())
