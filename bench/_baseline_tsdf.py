# Verbatim copy of process/tsdf.py at commit caa7eec, the mesh path issue 15 replaced: the
# baseline bench/bench_mesh.py times the new path against in one run. Edited only where it
# must be to live in bench/: its imports, and the child interpreter's import path.
"""The TSDF mesh of a frameset: every view's registered depth fused into Open3D's
``VoxelBlockGrid`` and extracted by marching cubes, in spatial chunks; small components
removed; then textured from the views (:mod:`process.texture`) by :func:`make_mesh`.

Why chunks. A lab-sized room at 5 mm voxels is ~25 k blocks and ~17 M triangles from four
Kinects (measured on the synthetic lab, docs/accuracy.md "Processing"); Open3D's CPU extraction
has been seen to die with a segmentation fault past ~10 M triangles (facts.md). So the
grid is never built whole: the blocks each view touches are listed first (Open3D's own frustum
pass, cheap), grouped into cubes of ``chunk_blocks`` blocks, and each cube gets its own grid,
preallocated to exactly what it will hold (no rehash: a rehash cost 15–24 s at room scale),
integrating only its blocks plus one block of margin on every side, so the marching-cubes cells
at its faces see the same voxels a whole-room grid would. Each triangle is kept by the one
chunk that owns the cell its centroid lies in; the margin guarantees that chunk extracted it
(a cell's triangles have their centroid in the cell's closed box, or by float rounding just
outside it), so no triangle is lost or doubled, and vertices on chunk faces — the same float32 values from the same voxels — are
welded.

Why a child process. Extraction is native code; by default the whole fusion runs in a fresh
interpreter (``isolate``), so a segfault or the OOM killer becomes a :class:`MeshError` naming
the stage and chunk instead of killing the caller (a ``station-process run`` worker, a Dask
task) without a word. It is a ``subprocess``, not ``multiprocessing``: pool workers are daemons
and may not have children.

Conventions: world metres, world→camera poses, OpenCV intrinsics (pixel centres at integer
coordinates). Open3D's integration truncates the projected coordinate to pick a pixel, i.e.
it puts pixel centres at +0.5, so it is given cx + 0.5, cy + 0.5.
"""
from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from process.scene import ProcessError, View
from _baseline_texture import TextureConfig, texture_mesh, write_mesh_ply, write_textured_obj

__all__ = ["MeshConfig", "MeshError", "tsdf_mesh", "make_mesh", "run_isolated", "usable_depth"]

_BLOCK_RES = 16               # voxels per block edge: Open3D's default, and what its kernels are tuned for
_INVALID_DEPTH_MM = 65535     # uint16 saturation: some writers mark "no measurement" with it


class MeshError(ProcessError):
    """The mesh could not be made (one line: what, where, and what to change)."""


@dataclass(frozen=True)
class MeshConfig:
    """How the TSDF mesh is fused, cleaned and textured."""
    voxel_m: float = 0.005
    """Voxel edge. 5 mm is about the Kinect's depth noise at 1–2 m and its pixel footprint at
    3 m (≈3 mm), so finer voxels only resolve noise; triangles, memory and time grow as
    1 / voxel² (docs/accuracy.md "Processing": 5 mm / 1 cm / 2 cm)."""
    trunc_voxels: float = 8.0
    """Truncation distance in voxels (8 × 5 mm = 4 cm). It must exceed the depth noise where
    views overlap (σ ≈ 1 cm at 3 m) so noisy samples of one surface average into one zero
    crossing, and stay below the gaps to keep open (a person 5 cm from a wall)."""
    depth_max_m: float = 10.0
    """Depth beyond this is ignored. The Kinect NFOV mode measures to ~5.5 m; the default only
    rejects junk (e.g. 65535 mm, which is dropped regardless)."""
    min_views: int = 1
    """A voxel is meshed when at least this many views observed it (surface or free space).
    Each view adds weight 1 and Open3D's ``weight_threshold`` is strict (>), so
    ``min_views − 0.5`` is passed; Open3D's default 3.0 would keep only voxels all four of a
    4-camera rig see, i.e. a fraction of a room."""
    chunk_blocks: int = 24
    """Chunk edge in blocks (24 × 16 voxels × 5 mm = 1.92 m; it scales with the voxel). It
    bounds what one native extraction holds: on the synthetic lab at 5 mm the largest of 39
    chunks had 1.45 M triangles (5.7 k blocks), an order of magnitude below the ~10 M where
    Open3D has crashed, while the margins cost 13 % more triangles extracted than kept."""
    min_component_area_m2: float = 0.01
    """Connected components smaller than this (10 × 10 cm) are dropped: they are the sheets
    that flying pixels at depth edges and isolated noise leave in free space (27.5 k
    components, 1.7 % of the triangles, on the 5 mm lab); the smallest real objects of a room
    (a cup seen from one side) are larger."""
    bounds_m: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """World box ((x0, y0, z0), (x1, y1, z1)) to model, e.g. the capture volume; None: all
    depth up to ``depth_max_m``. Blocks outside are never allocated."""
    isolate: bool = True
    """Fuse in a child interpreter so a native crash becomes a :class:`MeshError`. It costs
    starting the interpreter and moving the images in and the mesh out: ~0.6–1 s at 2 cm,
    ~6 s for the 16.6 M-triangle 5 mm room."""
    texture: TextureConfig = field(default_factory=TextureConfig)
    """How triangles pick their view (see :class:`process.texture.TextureConfig`)."""

    def __post_init__(self):
        if not self.voxel_m > 0:
            raise MeshError(f"mesh voxel {self.voxel_m}: must be > 0 m")
        if not self.trunc_voxels >= 1:
            raise MeshError(f"mesh truncation {self.trunc_voxels} voxels: must be ≥ 1 (marching cubes needs the "
                            "signed distance on both sides of the surface)")
        if not self.depth_max_m > 0:
            raise MeshError(f"mesh depth_max {self.depth_max_m}: must be > 0 m")
        if self.min_views < 1:
            raise MeshError(f"mesh min_views {self.min_views}: must be ≥ 1")
        if self.chunk_blocks < 1:
            raise MeshError(f"mesh chunk_blocks {self.chunk_blocks}: must be ≥ 1")
        if self.bounds_m is not None and not np.all(np.less(*np.asarray(self.bounds_m, float))):
            raise MeshError(f"mesh bounds {self.bounds_m}: expected ((x0, y0, z0), (x1, y1, z1)) with x0 < x1 …")


def usable_depth(view: View, depth_max_m: float) -> np.ndarray:
    """The view's depth (uint16 mm) with every unusable pixel 0: the 65535 sentinel and
    anything beyond ``depth_max_m``."""
    d = view.depth_mm
    if d.dtype != np.uint16 or d.ndim != 2:
        raise MeshError(f"{view.camera} frame {view.frame}: depth must be (H, W) uint16 mm, got {d.dtype} {d.shape}")
    if view.color.shape[:2] != d.shape or view.color.dtype != np.uint8:
        raise MeshError(f"{view.camera} frame {view.frame}: colour {view.color.shape} {view.color.dtype} is not "
                        f"uint8 of the depth's size {d.shape}")
    bad = (d == _INVALID_DEPTH_MM) | (d > depth_max_m * 1000.0)
    return np.where(bad, np.uint16(0), d) if bad.any() else d


# --------------------------------------------------------------------------- isolation

_stage_stream = None          # the child's stdout while fusing in a child (see run_isolated)


def _stage(text: str) -> None:
    """Say what the child is about to do, so a crash can be placed."""
    if _stage_stream is not None:
        print(f"@stage {text}", file=_stage_stream, flush=True)


def _child(workdir: str) -> None:
    global _stage_stream
    _stage_stream = sys.stdout
    with open(Path(workdir) / "in.pkl", "rb") as f:
        fn, args = pickle.load(f)
    result = fn(*args)
    tmp = Path(workdir) / "out.pkl.tmp"
    with open(tmp, "wb") as f:
        pickle.dump(result, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, Path(workdir) / "out.pkl")


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = " (killed: out of memory?)" if -code == signal.SIGKILL else ""
        return f"died with {name}{hint}"
    return f"exited with status {code}"


def run_isolated(fn, args: tuple, what: str):
    """``fn(*args)`` in a fresh interpreter; its result, or a :class:`MeshError` that says how and
    in which reported stage it died. ``fn`` and ``args`` must pickle (a module-level function)."""
    root = os.pathsep.join([str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parent.parent)])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    with tempfile.TemporaryDirectory(prefix="station-mesh-") as tmp:
        with open(Path(tmp) / "in.pkl", "wb") as f:
            pickle.dump((fn, args), f, protocol=pickle.HIGHEST_PROTOCOL)
        code = "import sys; from _baseline_tsdf import _child; _child(sys.argv[1])"
        proc = subprocess.run([sys.executable, "-c", code, tmp], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, errors="replace")
        stages = [line[7:] for line in proc.stdout.splitlines() if line.startswith("@stage ")]
        where = f" during {stages[-1]}" if stages else ""
        if proc.returncode != 0:
            tail = [line for line in proc.stderr.strip().splitlines() if line.strip()][-1:]
            detail = f": {tail[0].strip()}" if tail else ""
            if proc.returncode > 0 and tail:               # a Python exception in the child: pass its message on
                raise MeshError(f"{what}{where}{detail}")
            raise MeshError(f"{what} {_describe_exit(proc.returncode)}{where}{detail}; Open3D crashed natively — "
                            "try a smaller chunk_blocks or a coarser voxel")
        with open(Path(tmp) / "out.pkl", "rb") as f:
            return pickle.load(f)


# --------------------------------------------------------------------------- fusion

def _grid(o3d, voxel_m: float, block_count: int):
    o3c = o3d.core
    # uint16 weight and colour: 12 bytes a voxel instead of 20 with float32, and Open3D's fast
    # path for uint16 depth + uint8 colour images.
    return o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32, o3c.uint16, o3c.uint16),
                                         ((1), (1), (3)), voxel_m, _BLOCK_RES, max(int(block_count), 1),
                                         o3c.Device("CPU:0"))


def _block_box_mask(blocks: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((blocks >= lo) & (blocks < hi), axis=1)


def _compact(vertices: np.ndarray, triangles: np.ndarray, *extra: np.ndarray):
    """Drop vertices no triangle uses; renumber."""
    used = np.zeros(len(vertices), bool)
    used[triangles.ravel()] = True
    remap = (np.cumsum(used, dtype=np.int32) - 1)
    return (vertices[used], remap[triangles], *(e[used] for e in extra))


def _weld_seams(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray, voxel_m: float,
                chunk_voxels: int, origin_voxels: np.ndarray):
    """Merge the duplicate vertices that neighbouring chunks both made on their shared faces.

    A vertex shared across a chunk face lies on a voxel edge in that face, so one of its
    coordinates is the face's (``origin_voxels`` + a multiple of ``chunk_voxels``); both chunks computed it from
    the same voxels with the same float32 arithmetic, so it is welded only where the
    coordinates are bit-identical — distinct vertices a hair apart near a voxel corner (where
    the signed distance is ~0) must stay apart, or their triangles collapse."""
    g = vertices / np.float32(voxel_m) - origin_voxels.astype(np.float32)
    on_face = np.any(np.abs(g - np.round(g / chunk_voxels) * chunk_voxels) < 1e-2, axis=1)
    idx = np.nonzero(on_face)[0].astype(np.int32)
    if len(idx) == 0:
        return vertices, triangles, colors, 0
    _, first, inverse = np.unique(vertices[idx].view(np.int32), axis=0, return_index=True, return_inverse=True)
    remap = np.arange(len(vertices), dtype=np.int32)
    remap[idx] = idx[first[inverse.ravel()]]
    merged = remap != np.arange(len(vertices), dtype=np.int32)
    triangles = remap[triangles]
    # Two corners of one triangle coincide only if Open3D made two vertices at one point (a
    # zero signed distance at a voxel) and the weld joined them: such a triangle has no area.
    touched = np.nonzero(merged[triangles].any(1))[0]
    t = triangles[touched]
    degenerate = touched[(t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 0] == t[:, 2])]
    if len(degenerate):
        triangles = np.delete(triangles, degenerate, axis=0)
    v, t, c = _compact(vertices, triangles, colors)
    return v, t, c, int(merged.sum())


def _triangle_areas_m2(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a = vertices[triangles[:, 0]]
    ab = vertices[triangles[:, 1]] - a
    ac = vertices[triangles[:, 2]] - a
    return 0.5 * np.linalg.norm(np.cross(ab, ac), axis=1)


def _remove_small_components(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray, min_area_m2: float):
    """Drop connected components (triangles sharing vertices) smaller than ``min_area_m2``.

    scipy's connected components, not Open3D's ``cluster_connected_triangles``: on the
    16.5 M-triangle 5 mm lab mesh Open3D took 127 s and ~9 GB (its edge map), this ~5 s."""
    if min_area_m2 <= 0 or len(triangles) == 0:
        return vertices, triangles, colors, 0, 0
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    n = len(vertices)
    rows = np.concatenate([triangles[:, 0], triangles[:, 1]])
    cols = np.concatenate([triangles[:, 1], triangles[:, 2]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n)).tocsr()
    n_comp, label = connected_components(graph, directed=False)
    tri_label = label[triangles[:, 0]]
    area = np.bincount(tri_label, _triangle_areas_m2(vertices, triangles), n_comp)
    small = area < min_area_m2
    drop = small[tri_label]
    if not drop.any():
        return vertices, triangles, colors, 0, 0
    v, t, c = _compact(vertices, triangles[~drop], colors)
    return v, t, c, int(small.sum()), int(drop.sum())


def _chunk_origin(blocks: np.ndarray, chunk_blocks: int) -> np.ndarray:
    """Per axis, where the chunk grid starts (in blocks): the offset that puts the fewest
    blocks in the two layers beside chunk faces, which both neighbours integrate and extract.
    A room's floor at world z = 0 lies on a block face; on a chunk face it would be extracted
    twice (measured: +40 % triangles extracted on the 5 mm lab)."""
    origin = np.zeros(3, np.int64)
    for a in range(3):
        per_layer = np.bincount(np.mod(blocks[:, a], chunk_blocks), minlength=chunk_blocks)
        origin[a] = int(np.argmin(per_layer + np.roll(per_layer, 1)))      # layers o and o − 1
    return origin


def _fuse(depths: list[np.ndarray], colors: list[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray],
          cfg: MeshConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The chunked fusion and extraction (see the module docstring); runs in the child when
    ``cfg.isolate``. Returns float32 vertices, int32 triangles, uint8 BGR colours, stats."""
    import open3d as o3d
    o3c = o3d.core
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    trunc = float(cfg.trunc_voxels)
    images, intrinsics, extrinsics, view_blocks = [], [], [], []
    scratch = _grid(o3d, cfg.voxel_m, 1)
    for d, c, K, T in zip(depths, colors, Ks, poses):
        Ko = np.array(K, np.float64)
        Ko[0, 2] += 0.5                                  # Open3D picks pixel floor(u): centres at +0.5
        Ko[1, 2] += 0.5
        img_d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d)))
        img_c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(c)))
        Kt, Tt = o3c.Tensor(Ko), o3c.Tensor(np.asarray(T, np.float64))
        _stage(f"listing the blocks of view {len(images) + 1}/{len(depths)}")
        b = scratch.compute_unique_block_coordinates(img_d, Kt, Tt, 1000.0, cfg.depth_max_m, trunc).numpy()
        if cfg.bounds_m is not None:
            lo_b = np.floor(np.asarray(cfg.bounds_m[0]) / (cfg.voxel_m * _BLOCK_RES)).astype(np.int64)
            hi_b = np.floor(np.asarray(cfg.bounds_m[1]) / (cfg.voxel_m * _BLOCK_RES)).astype(np.int64) + 1
            b = b[_block_box_mask(b, lo_b, hi_b)]
        images.append((img_d, img_c))
        intrinsics.append(Kt)
        extrinsics.append(Tt)
        view_blocks.append(b.astype(np.int64))
    del scratch
    times["blocks_s"] = time.perf_counter() - t0

    cb = cfg.chunk_blocks
    all_blocks = np.unique(np.concatenate(view_blocks), axis=0)
    origin = _chunk_origin(all_blocks, cb)
    chunk_keys = np.unique(np.floor_divide(all_blocks - origin, cb), axis=0)
    weight_threshold = cfg.min_views - 0.5
    parts_v, parts_t, parts_c = [], [], []
    n_vertices = extracted = max_blocks = max_triangles = 0
    t_int = t_ext = 0.0
    for i, key in enumerate(chunk_keys):
        core_lo, core_hi = key * cb + origin, (key + 1) * cb + origin
        lo, hi = core_lo - 1, core_hi + 1                    # one block of margin on every side
        sel = [b[_block_box_mask(b, lo, hi)] for b in view_blocks]
        # Open3D rehashes when size + (keys in this call) > capacity, counting duplicates, so
        # the sum over views is the capacity that never rehashes.
        capacity = sum(len(s) for s in sel)
        where = f"chunk {i + 1}/{len(chunk_keys)} ({capacity} blocks)"
        t = time.perf_counter()
        _stage(f"integrating {where}")
        vbg = _grid(o3d, cfg.voxel_m, capacity)
        for s, (img_d, img_c), Kt, Tt in zip(sel, images, intrinsics, extrinsics):
            if len(s):
                vbg.integrate(o3c.Tensor(s.astype(np.int32)), img_d, img_c, Kt, Kt, Tt, 1000.0,
                              cfg.depth_max_m, trunc)
        t_int += time.perf_counter() - t
        t = time.perf_counter()
        _stage(f"extracting {where}")
        mesh = vbg.extract_triangle_mesh(weight_threshold)
        del vbg
        v = mesh.vertex.positions.numpy()
        tri = mesh.triangle.indices.numpy() if "indices" in mesh.triangle else np.zeros((0, 3), np.int32)
        t_ext += time.perf_counter() - t
        extracted += len(tri)
        max_blocks, max_triangles = max(max_blocks, capacity), max(max_triangles, len(tri))
        if len(tri):
            col = mesh.vertex.colors.numpy()
            centroid = v[tri].mean(1, dtype=np.float64)
            cell = np.floor(centroid / cfg.voxel_m).astype(np.int64)
            keep = _block_box_mask(cell, core_lo * _BLOCK_RES, core_hi * _BLOCK_RES)
            if cfg.bounds_m is not None:
                keep &= np.all((centroid >= cfg.bounds_m[0]) & (centroid < cfg.bounds_m[1]), axis=1)
            if keep.any():
                cv, ct, cc = _compact(v, tri[keep], col)
                parts_v.append(cv)
                parts_t.append(ct + n_vertices)
                parts_c.append(cc)
                n_vertices += len(cv)
    times["integrate_s"], times["extract_s"] = t_int, t_ext

    t = time.perf_counter()
    _stage("merging the chunks")
    if parts_t:
        V = np.concatenate(parts_v)
        T = np.concatenate(parts_t)
        C = np.concatenate(parts_c)
    else:
        V, T, C = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
    V, T, C, welded = (_weld_seams(V, T, C, cfg.voxel_m, cb * _BLOCK_RES, origin * _BLOCK_RES) if len(chunk_keys) > 1
                       else (V, T, C, 0))
    times["merge_s"] = time.perf_counter() - t
    t = time.perf_counter()
    _stage(f"removing small components of {len(T)} triangles")
    V, T, C, n_small, tri_small = _remove_small_components(V, T, C, cfg.min_component_area_m2)
    times["components_s"] = time.perf_counter() - t
    bgr = np.clip(np.round(C * 255.0), 0, 255).astype(np.uint8)       # Open3D returns colour / 255, channel order kept
    stats = {"blocks": int(len(all_blocks)), "chunks": int(len(chunk_keys)), "chunk_edge_m": cb * _BLOCK_RES * cfg.voxel_m,
             "chunk_max_blocks": int(max_blocks), "chunk_max_triangles": int(max_triangles),
             "triangles_extracted": int(extracted), "vertices_welded": int(welded),
             "components_removed": n_small, "triangles_removed_small": tri_small, "time": times}
    return V.astype(np.float32), T.astype(np.int32), bgr, stats


def tsdf_mesh(views: Sequence[View], config: MeshConfig | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Fuse ``views`` into a mesh: vertices (V, 3) float64 world metres, triangles (T, 3) int64
    (counter-clockwise seen from the side the cameras saw), vertex colours (V, 3) uint8 BGR,
    and stats (JSON-able: counts, per-stage times, chunks, which views were used).

    Views with no usable depth are ignored (``stats["views_ignored"]``); when none is left the
    mesh is empty and ``stats["empty"]`` says why — never an error, so a run over many frames
    records the frame and goes on.
    """
    cfg = config or MeshConfig()
    t0 = time.perf_counter()
    used, ignored, depths = [], {}, []
    for v in views:
        d = usable_depth(v, cfg.depth_max_m)
        if not d.any():
            ignored[v.camera] = "no valid depth"
            continue
        used.append(v)
        depths.append(d)
    stats: dict = {"voxel_m": cfg.voxel_m, "trunc_m": cfg.voxel_m * cfg.trunc_voxels, "views_used": [v.camera for v in used],
                   "views_ignored": ignored, "isolated": cfg.isolate, "empty": None}
    empty = (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8))
    if not used:
        stats |= {"empty": "no view has valid depth" if views else "no views", "triangles": 0, "vertices": 0,
                  "time": {"total_s": time.perf_counter() - t0}}
        return (*empty, stats)
    args = (depths, [v.color for v in used], [v.K for v in used], [v.world_to_camera for v in used], cfg)
    if cfg.isolate:
        V, T, C, s = run_isolated(_fuse, args, f"TSDF mesh of frame {used[0].frame} at {cfg.voxel_m * 1000:g} mm")
    else:
        V, T, C, s = _fuse(*args)
    stats |= s
    stats |= {"triangles": int(len(T)), "vertices": int(len(V))}
    if not len(T):
        stats["empty"] = "no surface: no voxel was observed by min_views views on both sides of a zero crossing"
    stats["time"]["total_s"] = time.perf_counter() - t0
    return V.astype(np.float64), T.astype(np.int64), C, stats


def make_mesh(views: Sequence[View], config: MeshConfig | None, out_obj: str | os.PathLike) -> dict:
    """The textured mesh of a frameset: ``<f>.obj`` + ``.mtl`` + ``.png`` (atlas of the views)
    and ``<f>.ply`` (vertex colours) beside it; returns the stats (JSON-able). The .obj is
    written last, so an existing .obj means the output is complete. A :class:`MeshError` when
    there is nothing to mesh (no valid depth): an empty OBJ is no output."""
    cfg = config or MeshConfig()
    out_obj = Path(out_obj)
    t0 = time.perf_counter()
    V, T, C, stats = tsdf_mesh(views, cfg)
    if stats["empty"]:
        frame = views[0].frame if views else "?"
        raise MeshError(f"frame {frame}: no mesh ({stats['empty']}; ignored: {stats['views_ignored'] or 'none'})")
    used = [v for v in views if v.camera in stats["views_used"]]
    t = time.perf_counter()
    uvs, atlas, tex_stats = texture_mesh(V, T, used, cfg.texture)
    stats["time"]["texture_s"] = time.perf_counter() - t
    stats["texture"] = tex_stats
    t = time.perf_counter()
    write_mesh_ply(out_obj.with_suffix(".ply"), V, T, C)
    write_textured_obj(out_obj, V, T, uvs, atlas)
    stats["time"]["write_s"] = time.perf_counter() - t
    stats["time"]["make_mesh_s"] = time.perf_counter() - t0
    return stats
