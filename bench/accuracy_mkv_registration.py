"""Depth registration on the real Azure Kinect recording: how far the registered depth's edges
lie from the colour's edges, and the overlay figure (docs/accuracy.md, "Capture (issue 3)" →
"Depth registration on the real Azure Kinect recording", docs/img/mkv_registration.png).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_mkv_registration.py [--mkv FILE]
        [--png docs/img/mkv_registration.png] [--json FILE]

The recording (default ``../shared/data/real/azure_kinect/recording.mkv``) is imported as
``station-capture import-mkv`` does (``capture.mkv.import_mkv``: factory calibration from the
MKV attachment, converted with the SDK's mode rules) into a temporary session, and its first
capture's registered depth is compared with its undistorted colour.

Measure (the one ``tests/capture/test_mkv.py::test_import_real_recording`` asserts on): depth edges are
both sides of every discontinuity of the registered depth (holes up to a few pixels first
filled with the farther depth around them; a 4-neighbour differing by > max(100 mm, 5 %));
colour edges are Canny (10/30) on the grey undistorted colour blurred with σ 2 px; the figure is
the mean distance (px) from the depth edges to the nearest colour edge, with the depth edges as
registered, shifted by 10 px left, right, up and down, over the whole ring of shifts 10 px
away (x, y or both), at the best integer shift in ±10 px, and with the depth
registered through a centred NFOV crop (cy offset 224 rows instead of the SDK's 180), the wrong
mode rule.

Figure: the undistorted colour, the registered depth over it in the VIRIDIS colour map (2nd to
98th percentile of the valid depth, 50 % opacity where there is depth) and the depth edges in
red, scaled to 960 px wide.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, emit, machine  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REAL_MKV = ROOT.parent / "shared" / "data" / "real" / "azure_kinect" / "recording.mkv"
SEARCH_PX = 10


def depth_edges(depth: np.ndarray, jump_mm: float = 100.0) -> np.ndarray:
    """Both sides of every depth discontinuity. Registration leaves the cells across an edge
    empty, so small holes are first filled with the farther depth around them."""
    filled = depth.copy()
    far = cv2.dilate(depth, np.ones((7, 7), np.uint8))
    filled[depth == 0] = far[depth == 0]
    f = filled.astype(np.int32)
    edges = np.zeros(depth.shape, bool)
    for shift in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = np.roll(f, shift, axis=(0, 1))
        edges |= (f > 0) & (nb > 0) & (np.abs(nb - f) > np.maximum(jump_mm, 0.05 * np.minimum(f, nb)))
    edges[[0, -1], :] = edges[:, [0, -1]] = False
    return edges


def colour_edge_distance(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canny edges of the blurred grey image, and each pixel's distance (px) to the nearest one."""
    grey = cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY), (0, 0), 2)
    edges = cv2.Canny(grey, 10, 30) > 0
    return edges, cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5)


def shift_surface(dist: np.ndarray, edges: np.ndarray, r: int = SEARCH_PX) -> np.ndarray:
    """Mean distance from the depth edges moved by (dy, dx) ∈ [−r, r]² to the nearest colour
    edge; entry [dy + r, dx + r]."""
    h, w = dist.shape
    ys, xs = np.nonzero(edges)
    out = np.empty((2 * r + 1, 2 * r + 1))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out[dy + r, dx + r] = dist[np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)].mean()
    return out


def overlay(rgb: np.ndarray, depth: np.ndarray, edges: np.ndarray, width_px: int = 960) -> np.ndarray:
    valid = depth > 0
    lo, hi = np.percentile(depth[valid], [2, 98])
    z = np.clip((depth.astype(np.float64) - lo) / max(hi - lo, 1.0), 0, 1)
    cmap = cv2.applyColorMap((z * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    out = rgb.copy()
    out[valid] = (0.5 * rgb[valid] + 0.5 * cmap[valid]).astype(np.uint8)
    out[edges] = (0, 0, 255)
    h = round(rgb.shape[0] * width_px / rgb.shape[1])
    return cv2.resize(out, (width_px, h), interpolation=cv2.INTER_AREA)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mkv", type=Path, default=REAL_MKV)
    ap.add_argument("--png", type=Path, default=None, help="write the overlay figure here")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    if not a.mkv.is_file():
        sys.exit(f"{a.mkv}: not found")
    from calibrate.camera import FactoryCalibration, Intrinsics
    from capture.mkv import import_mkv
    from capture.register import register_depth
    from capture.session import open_session
    with tempfile.TemporaryDirectory() as tmp:
        s = open_session(import_mkv([a.mkv], Path(tmp) / "kinect", workers=1, progress=False))
        cam = s.camera_names[0]
        n = s.journal()[0]["index"]
        rgb, reg = s.read_rgb(cam, n), s.read_depth(cam, n)
        _, raw_depth = s.read_spool(cam, n)
        f = s.rig.camera(cam).factory
        opt = s.cameras[cam].optimal
    colour_edges, dist = colour_edge_distance(rgb)
    edges = depth_edges(reg)
    surf = shift_surface(dist, edges)
    r = SEARCH_PX
    best = np.unravel_index(np.argmin(surf), surf.shape)
    ring = np.concatenate([surf[0], surf[-1], surf[1:-1, 0], surf[1:-1, -1]])
    K = f.depth.K.copy()
    K[1, 2] -= 224 - 180            # a centred 576-row window of the 1024-row sensor starts at 224
    wrong = FactoryCalibration(f.color, Intrinsics(f.depth.width_px, f.depth.height_px, K, f.depth.dist), f.depth_to_color)
    wrong_reg = register_depth(raw_depth, wrong, opt.K, opt.size)
    rows = [{"registration": "as converted from the factory calibration", "mean_distance_px": surf[r, r]},
            *({"registration": f"shifted {r} px {name}", "mean_distance_px": surf[r + dy, r + dx]}
              for name, dy, dx in (("left", 0, -r), ("right", 0, r), ("up", -r, 0), ("down", r, 0))),
            {"registration": f"shifted by {r} px in x, y or both (the ring of the ±{r} px square): min",
             "mean_distance_px": ring.min()},
            {"registration": f"shifted by {r} px in x, y or both: max", "mean_distance_px": ring.max()},
            {"registration": "with a centred NFOV crop (the wrong mode rule)",
             "mean_distance_px": shift_surface(dist, depth_edges(wrong_reg), r=0)[0, 0]},
            {"registration": f"best integer shift (dx, dy) = ({best[1] - r}, {best[0] - r}) px",
             "mean_distance_px": surf.min()}]
    if a.png:
        a.png.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(a.png), overlay(rgb, reg, edges)):
            sys.exit(f"{a.png}: could not be written")
    result = {"machine": machine(), "mkv": str(a.mkv), "camera": cam, "frame": n,
              "color_px": [rgb.shape[1], rgb.shape[0]], "registered_coverage": float((reg > 0).mean()),
              "depth_edge_px": int(edges.sum()), "colour_edge_density": float(colour_edges.mean()),
              "best_shift_px": [int(best[1] - r), int(best[0] - r)], "rows": rows,
              "surface_px": surf.round(4).tolist(), "png": str(a.png) if a.png else None}
    emit(result, [("depth edges → nearest colour edge", rows, ["registration", "mean_distance_px"])], a.json)


if __name__ == "__main__":
    main()
