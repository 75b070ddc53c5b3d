"""AprilTag detection: the detector's own options, its corners, and tag poses.

Corners are reported as the detector gives them (``corners_px``, pupil-apriltags' order and
pixel convention: pixel centres at +0.5, so the reference detector's expected output compares
directly); :func:`opencv_corners` converts to the station's OpenCV convention (pixel centres at
integer coordinates), which everything geometric here uses.
"""
from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .detector import Detector

__all__ = ["DetectorConfig", "TagDetection", "detect_tags", "opencv_corners", "tag_object_points",
           "tag_pose", "APRILTAG_PIXEL_OFFSET_PX", "FAMILIES", "family_size"]

#: pupil-apriltags puts pixel centres at +0.5 (its origin is the image's corner).
APRILTAG_PIXEL_OFFSET_PX = 0.5

#: Number of codes per family (a valid id is below it).
FAMILIES = {"tag36h11": 587, "tag25h9": 35, "tag16h5": 30, "tagCircle21h7": 38, "tagCircle49h12": 65535,
            "tagStandard41h12": 2115, "tagStandard52h13": 48714, "tagCustom48h12": 42211}


def family_size(family: str) -> int:
    if family not in FAMILIES:
        raise ValueError(f"unknown tag family {family!r} (known: {', '.join(FAMILIES)})")
    return FAMILIES[family]


@dataclass(frozen=True)
class DetectorConfig:
    """pupil-apriltags' own options. Defaults from ``bench/accuracy_align_detect.py`` (the table in
    docs/accuracy.md, "Tag detection"). On the synthetic scene edge refinement makes the corners
    2-3× more accurate (worst 0.21 px against 0.59 px unrefined at full resolution, 2.6 px at
    quad_decimate 3), at the cost of two ~20 px tags of the 47 in the reference photos. quad_sigma
    0.8 is a little more accurate there (worst 0.18 px) but loses half the real photos' tags, and
    decimation loses their small ones (37 of 47 at 1.5): so full resolution, no blur, refined
    edges. The reference detector's settings are ``quad_decimate=1, refine_edges=False``."""
    family: str = "tag36h11"
    quad_decimate: float = 1.0
    quad_sigma: float = 0.0
    refine_edges: bool = True
    decode_sharpening: float = 0.25
    threads: int = 1

    def __post_init__(self):
        family_size(self.family)
        if not self.quad_decimate >= 1.0:
            raise ValueError(f"quad_decimate must be ≥ 1, got {self.quad_decimate}")

    def detector(self) -> Detector:
        return Detector(families=self.family, nthreads=self.threads, quad_decimate=self.quad_decimate,
                        quad_sigma=self.quad_sigma, refine_edges=self.refine_edges,
                        decode_sharpening=self.decode_sharpening)


@dataclass
class TagDetection:
    """One tag in one image. ``corners_px`` (4, 2) in the detector's order and convention;
    with a pose, ``tag_to_camera`` (4×4, metres) and ``pose_rms_px``."""
    id: int
    corners_px: np.ndarray
    center_px: np.ndarray
    decision_margin: float
    hamming: int
    tag_to_camera: np.ndarray | None = None
    pose_rms_px: float | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = {"id": self.id, "corners_px": np.round(self.corners_px, 4).tolist(),
             "center_px": np.round(self.center_px, 4).tolist(),
             "decision_margin": round(float(self.decision_margin), 3), "hamming": int(self.hamming)}
        if self.tag_to_camera is not None:
            d["camera_from_tag"] = self.tag_to_camera.tolist()
            d["pose_rms_px"] = self.pose_rms_px
        return d


def opencv_corners(det: TagDetection) -> np.ndarray:
    return det.corners_px - APRILTAG_PIXEL_OFFSET_PX


def tag_object_points(size_m: float) -> np.ndarray:
    """The tag's corners in its own frame (x right, y down as the tag is printed, z into the
    surface; the library's own pose frame, apriltag_pose.c), in the detector's corner order.

    "Printed" means the AprilTag project's images (apriltag-imgs, the family's own code bits):
    seen upright the detector reports bottom-left, bottom-right, top-right, top-left. OpenCV's
    ``cv2.aruco`` DICT_APRILTAG_36h11 images (4.x, and the 5.1 installed here) are those turned
    by 180° (cf. opencv/opencv#28823), so on them, and on the sim's tags, which are those images,
    the order reads top-right, top-left, bottom-left, bottom-right. Checked on renders and on the
    pupil_labs photos of an upright tag (tests/align/test_align_tags.py)."""
    h = size_m / 2
    return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)


def tag_pose(corners_px: np.ndarray, K: np.ndarray, size_m: float, dist=None) -> tuple[np.ndarray, float]:
    """tag_to_camera (4×4) from OpenCV-convention corners by IPPE (the planar-square solver),
    and its RMS reprojection error (px)."""
    obj = tag_object_points(size_m)
    img = np.asarray(corners_px, np.float64).reshape(4, 1, 2)
    d = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, d, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("tag pose: solvePnP failed")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, d)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T, float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - img.reshape(4, 2)) ** 2, 1))))


def detect_tags(gray: np.ndarray, config: DetectorConfig | None = None, *, detector: Detector | None = None,
                K: np.ndarray | None = None, tag_size_m: float | None = None) -> list[TagDetection]:
    """Tags in a grey uint8 image, sorted by id then position; with ``K`` (of this image, no
    distortion) and ``tag_size_m`` each gets its pose."""
    cfg = config or DetectorConfig()
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"detect_tags needs a grey uint8 image, got {gray.dtype} {gray.shape}")
    det = detector or cfg.detector()
    out = []
    for d in det.detect(np.ascontiguousarray(gray)):
        t = TagDetection(int(d.tag_id), np.asarray(d.corners, np.float64), np.asarray(d.center, np.float64),
                         float(d.decision_margin), int(d.hamming))
        if K is not None and tag_size_m is not None:
            t.tag_to_camera, t.pose_rms_px = tag_pose(opencv_corners(t), K, tag_size_m)
        out.append(t)
    out.sort(key=lambda t: (t.id, float(t.center_px[1]), float(t.center_px[0])))
    return out


def read_grey(path: str | os.PathLike) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return img


def write_detections(path: str | os.PathLike, per_image: dict[str, list[TagDetection]], config: DetectorConfig,
                     *, intrinsics: dict | None = None, tag_size_m: float | None = None) -> Path:
    doc = {"format": "station-tags", "format_version": 1, "detector": asdict(config),
           "pixel_convention": "the detector's: pixel centres at +0.5 (subtract 0.5 for OpenCV's)",
           "corner_order": "the detector's (an upright AprilTag-project tag: bottom-left, bottom-right, top-right, "
                           "top-left; align.tags.tag_object_points gives them in the tag's frame)",
           "tag_size_m": tag_size_m, "intrinsics": intrinsics,
           "images": {name: [d.to_dict() for d in dets] for name, dets in per_image.items()}}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return path


def _expand(patterns) -> list[str]:
    import glob
    out = []
    for pat in patterns:
        hits = sorted(glob.glob(pat))
        if not hits and not any(ch in pat for ch in "*?["):
            raise ValueError(f"{pat}: no such file")
        out += hits
    if not out:
        raise ValueError(f"no images match {' '.join(patterns)}")
    return out


def _intrinsics_K(path) -> np.ndarray:
    from capture._io import load_json
    doc = load_json(Path(path))
    K = np.asarray(doc.get("K_optimal", doc.get("K")) if isinstance(doc, dict) else None, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{path}: needs a 3×3 'K' (or 'K_optimal')")
    return K


@dataclass
class DetectRun:
    """What :func:`detect_images` found: image → its tags, the detections file written, and how
    many images were named (a file matched by two patterns counts twice, as it is read twice)."""
    per_image: dict
    out: Path
    n_images: int

    def format(self) -> str:
        """The lines ``station-align detect`` prints."""
        n = sum(len(v) for v in self.per_image.values())
        lines = [f"{n} tags in {self.n_images} images → {self.out}"]
        lines += [f"  {Path(p).name}: {', '.join(str(d.id) for d in dets) or 'none'}"
                  for p, dets in self.per_image.items()]
        return "\n".join(lines)


def detect_images(patterns: Sequence[str], out, config: DetectorConfig, *, intrinsics=None,
                  tag_size_m: float | None = None) -> DetectRun:
    """``station-align detect``'s work: the tags in every image matching ``patterns``, with poses
    when ``intrinsics`` (a JSON with ``K`` or ``K_optimal``) and ``tag_size_m`` are given, written
    to ``out``."""
    paths = _expand(patterns)
    K = _intrinsics_K(intrinsics) if intrinsics else None
    if (K is None) != (tag_size_m is None):
        raise ValueError("poses need both --intrinsics and --tag-size")
    if tag_size_m is not None and not tag_size_m > 0:
        raise ValueError(f"--tag-size must be positive, got {tag_size_m}")
    det = config.detector()
    per_image = {p: detect_tags(read_grey(p), config, detector=det, K=K, tag_size_m=tag_size_m) for p in paths}
    written = write_detections(out, per_image, config,
                               intrinsics=None if K is None else {"K": K.tolist(), "source": str(intrinsics)},
                               tag_size_m=tag_size_m)
    return DetectRun(per_image, written, len(paths))
