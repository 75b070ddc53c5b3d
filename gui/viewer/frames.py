"""One frame's representation read from disk (the processed output's own files, or a cloud
fused from ``rgbd/`` when nothing was processed), reduced to a point budget, and a prefetcher
that reads the next frames while one plays.

A frame whose files are missing or damaged is still a frame: :class:`FrameContent` then holds
what could be read and ``missing`` says what could not and why, so playback goes on.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["FrameContent", "reduce_points", "load_frame", "reduce_mesh", "point_spacing_m", "read_splats", "Prefetcher",
           "THUMB_WIDTH_PX", "DEFAULT_POINT_BUDGET"]

#: Width of the colour images drawn in the frustums (enough to recognise a view, cheap to send).
THUMB_WIDTH_PX = 320
#: Points sent per frame at most: ~1.4 M points of a 4-camera 1080p frame are ~20 MB a frame,
#: which neither the websocket nor a laptop's GPU keeps up with at 30 fps.
DEFAULT_POINT_BUDGET = 200_000


@dataclass
class FrameContent:
    n: int
    kind: str
    points: np.ndarray | None = None
    """(N, 3) float32 world metres (ptcl, or the splats' centres)."""
    colors: np.ndarray | None = None
    """(N, 3) uint8 RGB."""
    total_points: int = 0
    """Points on disk before the budget."""
    mesh: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None
    """(vertices (V, 3), faces (F, 3), vertex colours (V, 3) uint8 RGB or None)."""
    splats: dict[str, np.ndarray] | None = None
    """centers (N, 3), covariances (N, 3, 3), rgbs (N, 3) 0–1, opacities (N, 1) 0–1."""
    images: dict[str, np.ndarray] = field(default_factory=dict)
    """camera → its colour image, RGB, :data:`THUMB_WIDTH_PX` wide."""
    missing: dict[str, str] = field(default_factory=dict)
    """what could not be read (a camera, or the kind) → why."""


def reduce_points(points: np.ndarray, colors: np.ndarray, budget: int, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """At most ``budget`` of the points, each kept with the same probability (a little over
    budget/n, the excess cut); the same seed keeps the same subset of a cloud of the same size,
    so a still scene does not shimmer. A Bernoulli draw, not ``choice(replace=False)``: that
    permutes all n (30 ms for 1.4 M points here)."""
    n = len(points)
    if budget <= 0 or n <= budget:
        return points, colors
    p = min(1.0, budget / n * 1.01 + 3 * np.sqrt(budget) / n)
    keep = np.flatnonzero(np.random.default_rng(seed).random(n, dtype=np.float32) < p)[:budget]
    return points[keep], colors[keep]


def point_spacing_m(points: np.ndarray, sample: int = 2000, seed: int = 0) -> float | None:
    """Median distance from a point to its nearest neighbour (None for fewer than 2 points): the
    size a point must be drawn at for a surface to look closed."""
    if points is None or len(points) < 2:
        return None
    from scipy.spatial import cKDTree
    pts = np.asarray(points, np.float64)
    idx = np.random.default_rng(seed).choice(len(pts), min(sample, len(pts)), replace=False)
    d, _ = cKDTree(pts).query(pts[idx], k=2)
    return float(np.median(d[:, 1]))


def reduce_mesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, budget: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """At most about ``budget`` triangles, by vertex clustering: vertices merged per cell of a
    grid (position and colour averaged), triangles that collapse or repeat dropped. The cell is
    chosen from the surface area A, since a surface meshed at spacing s has about 2·A/s²
    triangles; quadric decimation keeps shape better but takes minutes on the TSDF meshes."""
    if budget <= 0 or len(faces) <= budget:
        return vertices, faces, colors
    V = vertices.astype(np.float64)
    tri = V[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    cell = max(np.sqrt(2.0 * area / budget), 1e-9)
    for _ in range(8):          # the estimate is rough on ragged surfaces: grow the cell until it fits
        q = np.floor((V - V.min(0)) / cell).astype(np.int64)
        dims = q.max(0) + 1
        _, inverse, counts = np.unique((q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2],
                                       return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        F = inverse[faces]
        F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
        # Duplicates found on sorted indices, but the kept triangles keep their own winding.
        S = np.sort(F, axis=1).astype(np.int64)
        m = len(counts)
        key = (S[:, 0] * m + S[:, 1]) * m + S[:, 2] if m < 2**21 else None
        _, first = (np.unique(key, return_index=True) if key is not None
                    else np.unique(S, axis=0, return_index=True))
        F = F[np.sort(first)]
        if len(F) <= budget:
            break
        cell *= 1.25
    newV = np.zeros((len(counts), 3))
    np.add.at(newV, inverse, V)
    newV /= counts[:, None]
    newC = None
    if colors is not None:
        acc = np.zeros((len(counts), 3))
        np.add.at(acc, inverse, colors.astype(np.float64))
        newC = np.clip(np.round(acc / counts[:, None]), 0, 255).astype(np.uint8)
    return newV.astype(np.float32), F.astype(np.int32), newC


def read_splats(path: str | Path) -> dict[str, np.ndarray]:
    """A 3D Gaussian Splatting PLY (the reference layout, docs: opacity a logit, scales logs,
    rotation w first, DC colour through SH C0) as viser draws it."""
    from geometry.ply import read_ply
    from process.splat import SH_C0
    f = read_ply(path)
    centers = np.stack([f["x"], f["y"], f["z"]], 1).astype(np.float32)
    q = np.stack([f[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    w, x, y, z = q.T
    R = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                  np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                  np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)
    s2 = np.exp(2 * np.stack([f[f"scale_{i}"] for i in range(3)], 1).astype(np.float64))
    cov = np.einsum("nij,nj,nkj->nik", R, s2, R).astype(np.float32)
    rgb = np.clip(0.5 + SH_C0 * np.stack([f[f"f_dc_{i}"] for i in range(3)], 1), 0, 1).astype(np.float32)
    opacity = (1 / (1 + np.exp(-f["opacity"].astype(np.float64)))).astype(np.float32)[:, None]
    return {"centers": centers, "covariances": cov, "rgbs": rgb, "opacities": opacity}


def _thumb(bgr: np.ndarray) -> np.ndarray:
    import cv2
    h, w = bgr.shape[:2]
    if w > THUMB_WIDTH_PX:
        bgr = cv2.resize(bgr, (THUMB_WIDTH_PX, max(1, round(h * THUMB_WIDTH_PX / w))), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(bgr[:, :, ::-1])


def load_frame(target, n: int, kind: str, point_budget: int = DEFAULT_POINT_BUDGET,
               images: bool = True) -> FrameContent:
    """Frame ``n`` of ``target`` (:class:`gui.viewer.sources.Target`) as ``kind``; what is
    missing is recorded in ``missing``, never raised. ``images``: also the cameras' colour
    images for the frustums (decoding four 1080p PNGs is most of a processed frame's load)."""
    import cv2
    from capture.session import rgb_relpath
    from geometry.ply import read_mesh_ply
    from process.scene import ProcessError
    scene = target.scene
    out = FrameContent(n, kind)
    source = target.kinds.get(kind, "")
    fused = kind == "ptcl" and source.startswith("fused")
    views = []
    for cam in scene.cameras:
        if fused:
            try:
                v = scene.view(cam, n)
            except ProcessError as e:
                out.missing[cam] = str(e).removeprefix(f"{cam} frame {n}: ")
            else:
                views.append(v)
                out.images[cam] = _thumb(v.color)
                continue
        elif n not in scene.camera_frames[cam]:
            out.missing[cam] = "no rgb image for this frame"
        # Only the colour for the frustum's image: the processed output is what is drawn.
        path = scene.root / rgb_relpath(cam, n)
        if not images:
            if not path.is_file() and cam not in out.missing:
                out.missing[cam] = "no rgb image for this frame"
            continue
        img = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
        if img is not None:
            out.images[cam] = _thumb(img)
        elif cam not in out.missing:
            out.missing[cam] = f"{path} cannot be read"
    try:
        if kind == "ptcl" and not fused:
            _read_ptcl(out, Path(source) / f"{n}.ply", point_budget)
        elif kind == "ptcl":
            from process.ptcl import fuse
            if not views:
                raise ProcessError("no camera has a usable colour and depth image")
            cloud = fuse(views)
            out.total_points = len(cloud)
            out.points, out.colors = reduce_points(cloud.points, np.ascontiguousarray(cloud.colors[:, ::-1]),
                                                   point_budget)
        elif kind == "mesh":
            path = Path(source) / f"{n}.ply"
            if not path.is_file():
                raise ProcessError(f"{path} is not there")
            V, F, C = read_mesh_ply(path)
            out.total_points = len(F)
            # A triangle costs about what a point does to send and draw (three indices, shared vertices).
            out.mesh = reduce_mesh(V, F, C, point_budget)
        elif kind == "splat":
            path = Path(source) / f"point_cloud_{n}.ply"
            if not path.is_file():
                raise ProcessError(f"{path} is not there")
            s = read_splats(path)
            out.total_points = len(s["centers"])
            if point_budget > 0 and len(s["centers"]) > point_budget:
                idx = np.arange(len(s["centers"]))
                keep, _ = reduce_points(idx, idx, point_budget)
                s = {k: v[keep] for k, v in s.items()}
            out.splats = s
        else:
            raise ProcessError(f"no {kind} outputs")
    except (ProcessError, OSError, ValueError) as e:
        out.missing[kind] = str(e)
    return out


def _read_ptcl(out: FrameContent, path: Path, budget: int) -> None:
    from geometry.ply import read_ply
    from process.scene import ProcessError
    if not path.is_file():
        raise ProcessError(f"{path} is not there")
    f = read_ply(path)
    pts = np.stack([f["x"], f["y"], f["z"]], 1).astype(np.float32)
    cols = (np.stack([f["red"], f["green"], f["blue"]], 1).astype(np.uint8) if "red" in f
            else np.full((len(pts), 3), 200, np.uint8))
    out.total_points = len(pts)
    out.points, out.colors = reduce_points(pts, cols, budget)


class Prefetcher:
    """Frames read ahead on worker threads (reading and decoding PNG/PLY release the GIL),
    kept in a small LRU so scrubbing back is instant."""

    def __init__(self, load, *, workers: int = 2, keep: int = 16):
        self._load = load
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="viewer-load")
        self._cache: OrderedDict[tuple, Future] = OrderedDict()
        self._keep = keep
        self._lock = threading.Lock()

    def request(self, key: tuple) -> Future:
        with self._lock:
            fut = self._cache.get(key)
            if fut is None:
                fut = self._pool.submit(self._load, *key)
                self._cache[key] = fut
            self._cache.move_to_end(key)
            while len(self._cache) > self._keep:
                self._cache.popitem(last=False)
            return fut

    def get(self, key: tuple, timeout_s: float | None = None):
        return self.request(key).result(timeout=timeout_s)

    def ready(self, key: tuple) -> bool:
        with self._lock:
            fut = self._cache.get(key)
        return fut is not None and fut.done()

    def clear(self) -> None:
        with self._lock:
            self._cache.clear()

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
