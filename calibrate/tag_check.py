"""AprilTag reprojection for the calibration check: the tags a camera saw while its calibration
was trusted, lifted to 3-D by its own depth, reprojected into its later frames.

A tag that stays where the camera's background put it says the pose still holds; a knock
moves every tag's image by about the same amount. Reprojected through the pose change that
the registration estimated, the tags should land on their detections again: the tags are
then an independent witness of that estimate (a sharp corner detector against the dense
registration).
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["make_detector", "detect_corners", "anchor_tags", "corner_shift_px", "reprojection_px"]


def make_detector(family: str):
    """align's AprilTag detector (its own options, the safe teardown) for ``family``."""
    from align.tags import DetectorConfig
    return DetectorConfig(family=family).detector()


def detect_corners(color_bgr: np.ndarray, detector) -> dict[int, np.ndarray]:
    """Tag id → its four corners (4, 2) in pixels, OpenCV's convention (pixel centres at
    integers). Ids seen twice are dropped: a corner pair is only meaningful for one tag."""
    from align.tags import detect_tags, opencv_corners
    gray = cv2.cvtColor(color_bgr, cv2.COLOR_BGR2GRAY)
    found: dict[int, np.ndarray] = {}
    twice = set()
    for t in detect_tags(gray, detector=detector):
        if t.id in found:
            twice.add(t.id)
        found[t.id] = opencv_corners(t)
    return {i: c for i, c in found.items() if i not in twice}


def anchor_tags(corners: dict[int, np.ndarray], depth_mm: np.ndarray, K: np.ndarray,
                min_pixels: int = 30) -> dict[int, np.ndarray]:
    """Tag id → its corners in 3-D (4, 3), camera frame, metres: each corner's ray met with the
    plane fitted (least squares, then again without the worst tenth) to the depth inside the
    tag, which is more exact than the depth at a corner (the corner sits on an edge). Tags
    with fewer than ``min_pixels`` depth samples inside are left out."""
    h, w = depth_mm.shape
    Kinv = np.linalg.inv(K)
    out = {}
    for tag_id, c in corners.items():
        mask = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(mask, np.round(c).astype(np.int32), 1)
        v, u = np.nonzero(mask & (depth_mm > 0))
        if len(u) < min_pixels:
            continue
        z = depth_mm[v, u].astype(np.float64) * 1e-3
        P = (np.stack([u, v, np.ones_like(u)], 1).astype(np.float64) @ Kinv.T) * z[:, None]
        keep = np.ones(len(P), bool)
        for _ in range(2):
            centre = P[keep].mean(0)
            normal = np.linalg.svd(P[keep] - centre, full_matrices=False)[2][2]
            d = np.abs((P - centre) @ normal)
            keep = d <= np.quantile(d, 0.9)
        rays = np.c_[c, np.ones(4)] @ Kinv.T
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (centre @ normal) / (rays @ normal)
        if np.all(np.isfinite(s)) and np.all(s > 0):
            out[tag_id] = rays * s[:, None]
    return out


def corner_shift_px(before: dict[int, np.ndarray], after: dict[int, np.ndarray]) -> tuple[float, int]:
    """Median distance (px) each tag corner seen in both moved, and how many tags that is:
    needs no depth, so it covers the tags beyond the depth camera's reach too."""
    ids = sorted(set(before) & set(after))
    if not ids:
        return float("nan"), 0
    d = np.linalg.norm(np.concatenate([after[i] - before[i] for i in ids]), axis=1)
    return float(np.median(d)), len(ids)


def reprojection_px(anchors: dict[int, np.ndarray], corners: dict[int, np.ndarray], K: np.ndarray,
                    change: np.ndarray | None = None) -> tuple[float, int]:
    """Median distance (px) between the detected ``corners`` and the ``anchors`` (camera frame
    at the background's pose) reprojected after the pose change ``change`` (4×4: camera
    coordinates after = change · before; default none), and how many tags it rests on."""
    ids = sorted(set(anchors) & set(corners))
    if not ids:
        return float("nan"), 0
    X = np.concatenate([anchors[i] for i in ids])
    if change is not None:
        X = X @ change[:3, :3].T + change[:3, 3]
    uv = X @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    d = np.linalg.norm(uv - np.concatenate([corners[i] for i in ids]), axis=1)
    return float(np.median(d)), len(ids)
