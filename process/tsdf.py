"""The TSDF mesh of a frameset: every view's registered depth fused into a truncated signed
distance on 16³-voxel blocks and extracted by marching cubes, in spatial chunks; small
components removed; then textured from the views (:mod:`process.texture`) by :func:`make_mesh`.

Two engines (``MeshConfig.engine``). On the CPU the integration and the marching cubes are
compiled here (:mod:`process.voxels`, numba): Open3D's integration number for number, so the
same vertices bit for bit, but dense per-chunk block arrays, one vertex per voxel edge shared by
the cells around it, and no hash map. On a CUDA device (``--device``) it is Open3D's
``VoxelBlockGrid``; ``engine="open3d"`` runs that path on the CPU too (the tests do). The block
listing (Open3D's frustum pass over each view's depth, cheap) and everything after extraction
are the same code for both.

Why chunks. A lab-sized room at 5 mm voxels is ~25 k blocks and ~17 M triangles from four
Kinects (measured on the synthetic lab, docs/accuracy.md "Processing"); Open3D's CPU extraction
has been seen to die with a segmentation fault past ~10 M triangles (facts.md), and a whole
room's dense blocks would hold ~2 GB. So the grid is never built whole: the listed blocks are
grouped into cubes of ``chunk_blocks`` blocks, and each cube gets its own grid of exactly the
blocks it needs (Open3D's preallocated: a rehash cost 15–24 s at room scale). Compiled, a chunk
integrates its core and one block beyond its upper faces, and extracts the cells whose origin
voxel is in its core; a vertex is named by its voxel edge, so the vertices that neighbouring
chunks both made on their shared faces are welded by that name, exactly. Open3D's chunks carry
one block of margin on every side and keep each triangle in the one chunk that owns the cell of
its lowest corner (per axis); the margin guarantees that chunk extracted it (a cell's triangles
have their corners on the cell's edges, or by float rounding just outside), so no triangle is
lost or doubled, and vertices on chunk faces — the same float32 values from the same voxels —
are welded where bit-identical.

Why a child process. By default the whole fusion runs in a fresh interpreter (``isolate``), so
a segfault in native code (Open3D's) or the OOM killer becomes a :class:`MeshError` naming the
stage and chunk instead of killing the caller (a ``station-process run`` worker, a Dask task)
without a word. It is a ``subprocess``, not ``multiprocessing``: pool workers are daemons and
may not have children. :func:`make_mesh` runs all of a frameset there — fusion, texture,
writing — so the mesh never crosses back, and the child keeps freed memory for reuse
(:func:`recycle_freed_memory`), which the caller, a long-lived process, should not.

Speed (issue 15; docs/benchmarks.md, "Mesh stage: baseline against today"). The grid holds no
colour: integrating colour cost 3.7× the geometry and made extraction 1.7× slower; the PLY's
vertex colours come from the views (:func:`process.texture.vertex_colors`) in the texture pass,
which projects every vertex anyway. The compiled engine took the 5 mm lab's fusion from ~50 to
~17 CPU-seconds (integration 4.4, marching cubes 4.7, weld 2.4, small components 3.6 by
union-find, against scipy's graph).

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

from .scene import ProcessError, View
from .texture import (TextureConfig, project_vertices, texture_indexed, vertex_colors, write_mesh_ply,
                      write_textured_obj)

__all__ = ["MeshConfig", "MeshError", "tsdf_mesh", "make_mesh", "run_isolated", "usable_depth", "resolve_device",
           "recycle_freed_memory", "peak_rss_gb"]

_BLOCK_RES = 16               # voxels per block edge: Open3D's default, and what its kernels are tuned for
_ENGINES = ("auto", "numba", "open3d")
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
    bounds what one extraction holds: on the synthetic lab at 5 mm the largest of 39 chunks had
    1.45 M triangles (5.7 k blocks; ~0.5 GB of dense blocks and edge slots compiled), an order
    of magnitude below the ~10 M where Open3D has crashed, while Open3D's margins cost 13 % more
    triangles extracted than kept (the compiled engine extracts each cell once)."""
    min_component_area_m2: float = 0.01
    """Connected components smaller than this (10 × 10 cm) are dropped: they are the sheets
    that flying pixels at depth edges and isolated noise leave in free space (27.5 k
    components, 1.7 % of the triangles, on the 5 mm lab); the smallest real objects of a room
    (a cup seen from one side) are larger."""
    bounds_m: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """World box ((x0, y0, z0), (x1, y1, z1)) to model, e.g. the capture volume; None: all
    depth up to ``depth_max_m``. Blocks outside are never allocated."""
    engine: str = "auto"
    """The kernels that fuse and extract: ``numba`` (:mod:`process.voxels`, compiled here; CPU
    only), ``open3d`` (Open3D's ``VoxelBlockGrid``, on any device: the GPU path, which this
    runs on the CPU in tests), or ``auto``: numba on the CPU, Open3D on a CUDA device. Both
    give the same vertices, bit for bit; their marching-cubes tables triangulate some cells
    differently (:mod:`process.voxels`)."""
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
        if self.engine not in _ENGINES:
            raise MeshError(f"mesh engine {self.engine!r}: expected one of {', '.join(_ENGINES)}")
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


def recycle_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse instead of returning it to the kernel (no mmap
    for large blocks, no trimming). The mesh path allocates and frees arrays of hundreds of MB
    many times; each fresh mmap is page-faulted in and zeroed again, which on this machine made
    copying into a new 400 MB array 16× slower than into a recycled one (0.81 s against
    0.05 s). Only for a short-lived process (the child): its resident size never shrinks
    until it exits. False where the C library has no ``mallopt``."""
    import ctypes
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_max = -1, -4
    return bool(mallopt(m_mmap_max, 0)) and bool(mallopt(m_trim_threshold, 2 ** 31 - 1))


def _peak_rss_reset() -> None:
    """Start a new peak-RSS window (Linux ≥ 4.0: writing 5 to clear_refs resets VmHWM)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def peak_rss_gb() -> float:
    """Peak resident set of this process since the last :func:`_peak_rss_reset` (VmHWM), GB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e9
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


class _Stages:
    """Wall time and peak RSS of each named stage (``with stages("texture"): …``)."""

    def __init__(self):
        self.time_s: dict[str, float] = {}
        self.peak_gb: dict[str, float] = {}

    def __call__(self, name: str):
        import contextlib

        @contextlib.contextmanager
        def stage():
            _peak_rss_reset()
            t = time.perf_counter()
            try:
                yield
            finally:
                self.time_s[name] = self.time_s.get(name, 0.0) + time.perf_counter() - t
                self.peak_gb[name] = max(self.peak_gb.get(name, 0.0), peak_rss_gb())
        return stage()


def _child(workdir: str) -> None:
    global _stage_stream
    _stage_stream = sys.stdout
    recycle_freed_memory()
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
    root = str(Path(__file__).resolve().parent.parent)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    with tempfile.TemporaryDirectory(prefix="station-mesh-") as tmp:
        with open(Path(tmp) / "in.pkl", "wb") as f:
            pickle.dump((fn, args), f, protocol=pickle.HIGHEST_PROTOCOL)
        code = "import sys; from process.tsdf import _child; _child(sys.argv[1])"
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

def _grid(o3d, voxel_m: float, block_count: int, device):
    o3c = o3d.core
    # No colour: integrating it took 3.7× the time of the geometry alone and made extraction
    # 1.7× slower (one 4 k-block chunk of the 5 mm lab); vertex colours come from the views
    # instead (process.texture.vertex_colors), which the texture pass projects into anyway.
    # Open3D takes a colourless grid's weight as float32 only.
    return o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight"), (o3c.float32, o3c.float32), ((1), (1)), voxel_m,
                                         _BLOCK_RES, max(int(block_count), 1), device)


def resolve_device(name: str | None) -> str:
    """``auto`` → ``cuda:0`` when Open3D was built with CUDA and sees a GPU, else ``cpu``;
    ``cpu`` / ``cuda:N`` checked against what this Open3D can use (a :class:`MeshError` naming
    the device otherwise). Returns Open3D's spelling (``CPU:0``, ``CUDA:0``)."""
    import open3d as o3d
    text = (name or "cpu").strip().lower()
    has_cuda = o3d.core.cuda.is_available()
    if text == "auto":
        return "CUDA:0" if has_cuda else "CPU:0"
    if text in ("cpu", "cpu:0"):
        return "CPU:0"
    kind, _, index = text.partition(":")
    if kind != "cuda" or not (index or "0").isdigit():
        raise MeshError(f"--device {name}: expected auto, cpu or cuda:N")
    if not has_cuda:
        raise MeshError(f"--device {name}: this Open3D ({o3d.__version__}) has no CUDA device "
                        "(a CPU-only build, no NVIDIA driver, or no GPU); use --device cpu or auto")
    n = o3d.core.cuda.device_count()
    if int(index or 0) >= n:
        raise MeshError(f"--device {name}: only {n} CUDA device(s) here (cuda:0…cuda:{n - 1})")
    return f"CUDA:{int(index or 0)}"


def _engine(cfg: MeshConfig, device: str) -> str:
    """``numba`` or ``open3d`` for ``cfg.engine`` on Open3D's ``device`` (``CPU:0``, ``CUDA:0``)."""
    on_cpu = device.upper().startswith("CPU")
    if cfg.engine == "auto":
        return "numba" if on_cpu else "open3d"
    if cfg.engine == "numba" and not on_cpu:
        raise MeshError(f"mesh engine numba runs on the CPU, not {device}: use engine auto or open3d")
    return cfg.engine


def _block_box_mask(blocks: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((blocks >= lo) & (blocks < hi), axis=1)


def _compact(vertices: np.ndarray, triangles: np.ndarray, *extra: np.ndarray):
    """Drop vertices no triangle uses; renumber."""
    used = np.zeros(len(vertices), bool)
    used[triangles.ravel()] = True
    remap = (np.cumsum(used, dtype=np.int32) - 1)
    return (vertices[used], remap[triangles], *(e[used] for e in extra))


def _weld_seams(vertices: np.ndarray, triangles: np.ndarray, voxel_m: float, chunk_voxels: int,
                origin_voxels: np.ndarray):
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
        return vertices, triangles, 0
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
    v, t = _compact(vertices, triangles)
    return v, t, int(merged.sum())


def _triangle_areas_m2(vertices: np.ndarray, triangles: np.ndarray, batch: int = 1 << 20) -> np.ndarray:
    out = np.empty(len(triangles), vertices.dtype)
    for s in range(0, len(triangles), batch):
        t = triangles[s:s + batch]
        a = vertices[t[:, 0]]
        ab = vertices[t[:, 1]] - a
        ac = vertices[t[:, 2]] - a
        cross = [ab[:, j] * ac[:, k] - ab[:, k] * ac[:, j] for j, k in ((1, 2), (2, 0), (0, 1))]
        out[s:s + len(t)] = 0.5 * np.sqrt(cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2])
    return out


_COMPONENT_KERNELS: dict = {}


def _component_roots(triangles, n):  # pragma: no cover - runs compiled
    """Union-find over the triangles' edges (0–1, 1–2): each vertex's component, named by one of
    its vertices."""
    parent = np.arange(n, dtype=np.int32)
    for i in range(triangles.shape[0]):
        for j in range(2):
            a, b = triangles[i, j], triangles[i, j + 1]
            while parent[a] != a:                        # path halving
                parent[a] = parent[parent[a]]
                a = parent[a]
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a != b:
                if a < b:
                    parent[b] = a
                else:
                    parent[a] = b
    for v in range(n):
        parent[v] = parent[parent[v]]                   # roots are below v: already final
    return parent


def _remove_small_components(vertices: np.ndarray, triangles: np.ndarray, min_area_m2: float):
    """Drop connected components (triangles sharing vertices) smaller than ``min_area_m2``.

    A compiled union-find (:func:`_component_roots`): on the 16.5 M-triangle 5 mm lab mesh it
    and the areas take ~3.6 CPU-s, where scipy's connected components on the vertex graph took
    ~5 s (most of it building the graph) and Open3D's ``cluster_connected_triangles`` 127 s and
    ~9 GB (its edge map)."""
    if min_area_m2 <= 0 or len(triangles) == 0:
        return vertices, triangles, 0, 0
    from ._jit import kernels
    roots = kernels(_COMPONENT_KERNELS, roots=_component_roots)["roots"](
        np.ascontiguousarray(triangles, np.int32), len(vertices))
    tri_root = roots[triangles[:, 0]]
    area = np.bincount(tri_root, _triangle_areas_m2(vertices, triangles), len(vertices))
    small = area < min_area_m2
    drop = small[tri_root]
    if not drop.any():
        return vertices, triangles, 0, 0
    v, t = _compact(vertices, triangles[~drop])
    return v, t, int((small & (roots == np.arange(len(vertices)))).sum()), int(drop.sum())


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


def _list_blocks(o3d, depths, Ks, poses, cfg: MeshConfig, dev):
    """Each view's blocks (Open3D's frustum pass over its depth, cropped to ``cfg.bounds_m``) and
    the Open3D images, intrinsics (pixel centres at +0.5) and extrinsics it was given."""
    o3c = o3d.core
    images, intrinsics, extrinsics, view_blocks = [], [], [], []
    scratch = _grid(o3d, cfg.voxel_m, 1, dev)
    for d, K, T in zip(depths, Ks, poses):
        Ko = np.array(K, np.float64)
        Ko[0, 2] += 0.5                                  # Open3D picks pixel floor(u): centres at +0.5
        Ko[1, 2] += 0.5
        img_d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d)).to(dev))
        # intrinsics and extrinsics stay on the CPU: Open3D reads them there for any device
        Kt, Tt = o3c.Tensor(Ko), o3c.Tensor(np.asarray(T, np.float64))
        _stage(f"listing the blocks of view {len(images) + 1}/{len(depths)}")
        b = scratch.compute_unique_block_coordinates(img_d, Kt, Tt, 1000.0, cfg.depth_max_m,
                                                     float(cfg.trunc_voxels)).cpu().numpy()
        if cfg.bounds_m is not None:
            lo_b = np.floor(np.asarray(cfg.bounds_m[0]) / (cfg.voxel_m * _BLOCK_RES)).astype(np.int64)
            hi_b = np.floor(np.asarray(cfg.bounds_m[1]) / (cfg.voxel_m * _BLOCK_RES)).astype(np.int64) + 1
            b = b[_block_box_mask(b, lo_b, hi_b)]
        images.append(img_d)
        intrinsics.append(Ko)
        extrinsics.append(Tt)
        view_blocks.append(b.astype(np.int64))
    return images, intrinsics, extrinsics, view_blocks


def _in_bounds(V: np.ndarray, T: np.ndarray, bounds_m) -> np.ndarray:
    centroid = V[T].mean(1, dtype=np.float64)
    return np.all((centroid >= bounds_m[0]) & (centroid < bounds_m[1]), axis=1)


def _chunk_open3d(o3d, dev, sel, images, intrinsics, extrinsics, cfg: MeshConfig, core_lo, core_hi, stages):
    """One chunk on Open3D's ``VoxelBlockGrid`` (the CUDA path, and ``engine="open3d"``):
    (triangles extracted, (vertices, triangles) of those its core owns (see the module
    docstring), or None)."""
    o3c = o3d.core
    capacity = sum(len(s) for s in sel)
    with stages("integrate"):
        vbg = _grid(o3d, cfg.voxel_m, capacity, dev)
        for s, img_d, Ko, Tt in zip(sel, images, intrinsics, extrinsics):
            if len(s):
                vbg.integrate(o3c.Tensor(s.astype(np.int32)).to(dev), img_d, o3c.Tensor(Ko), Tt, 1000.0,
                              cfg.depth_max_m, float(cfg.trunc_voxels))
    with stages("extract"):
        mesh = vbg.extract_triangle_mesh(cfg.min_views - 0.5).cpu()
        del vbg
        v = mesh.vertex.positions.numpy()
        tri = mesh.triangle.indices.numpy() if "indices" in mesh.triangle else np.zeros((0, 3), np.int32)
    if not len(tri):
        return 0, None
    # The owning cell: that of the triangle's lowest corner per axis (floor per vertex, then the
    # minimum over the corners). Any function of the corners' exact float32 values would do,
    # since neighbouring chunks extract the same triangle bit for bit; this one is a per-vertex
    # pass, and within one voxel of the marching-cubes cell that made the triangle, so inside
    # the margin.
    vcell = np.floor(v / np.float32(cfg.voxel_m)).astype(np.int32)
    cell = np.minimum(np.minimum(vcell[tri[:, 0]], vcell[tri[:, 1]]), vcell[tri[:, 2]])
    keep = _block_box_mask(cell, core_lo * _BLOCK_RES, core_hi * _BLOCK_RES)
    if cfg.bounds_m is not None:
        keep &= _in_bounds(v, tri, cfg.bounds_m)
    return len(tri), (_compact(v, tri[keep]) if keep.any() else None)


class _BlockKeys:
    """Block coordinates as sortable integers within the box of ``blocks`` (plus one block on
    the upper sides, the margin a chunk reads)."""

    def __init__(self, blocks: np.ndarray):
        self.lo = blocks.min(0)
        self.span = blocks.max(0) - self.lo + 2

    def key(self, b: np.ndarray) -> np.ndarray:
        r = b - self.lo
        return (r[:, 0] * self.span[1] + r[:, 1]) * self.span[2] + r[:, 2]

    def coords(self, k: np.ndarray) -> np.ndarray:
        yz, z = np.divmod(k, self.span[2])
        x, y = np.divmod(yz, self.span[1])
        return np.stack([x, y, z], 1) + self.lo


def _chunk_numba(keys: _BlockKeys, view_keys, sel_masks, depths, intrinsics, poses, cfg: MeshConfig, core_lo,
                 core_hi, stages):
    """One chunk with the compiled kernels (:mod:`process.voxels`): dense 16³ blocks for its
    core and one block beyond its upper faces, where the cells of its last voxel layer read
    their upper corners. Returns (triangles extracted, (vertices, triangles, edge keys, shared)
    or None)."""
    from . import voxels
    chunk_keys = np.unique(np.concatenate([k[m] for k, m in zip(view_keys, sel_masks)]))
    coords = keys.coords(chunk_keys)
    with stages("integrate"):
        tsdf = np.zeros((len(coords), voxels.BLOCK_RES ** 3), np.float32)
        weight = np.zeros_like(tsdf)
        for k, m, d, Ko, T in zip(view_keys, sel_masks, depths, intrinsics, poses):
            if m.any():
                voxels.integrate_blocks(tsdf, weight, coords, np.searchsorted(chunk_keys, k[m]), d, Ko, T, cfg.voxel_m,
                                        cfg.voxel_m * cfg.trunc_voxels, cfg.depth_max_m)
    with stages("extract"):
        core = _block_box_mask(coords, core_lo, core_hi)
        V, T, vkeys, shared = voxels.marching_cubes_blocks(
            tsdf, weight, coords, voxels.neighbour_table(coords), core, cfg.min_views - 0.5, cfg.voxel_m,
            keys.lo * _BLOCK_RES, keys.span * _BLOCK_RES, core_lo)
        del tsdf, weight
    n = len(T)
    if n and cfg.bounds_m is not None:
        keep = _in_bounds(V, T, cfg.bounds_m)
        if not keep.all():
            V, T, vkeys, shared = _compact(V, T[keep], vkeys, shared)
    return n, ((V, T, vkeys, shared) if len(T) else None)


def _weld_by_key(V: np.ndarray, T: np.ndarray, keys: np.ndarray, shared: np.ndarray):
    """Merge the vertices neighbouring chunks both made for one voxel edge (same key): exact,
    since a key names an edge, not a position."""
    idx = np.flatnonzero(shared)
    order = idx[np.argsort(keys[idx], kind="stable")]
    k = keys[order]
    repeat = np.flatnonzero(k[1:] == k[:-1]) + 1
    if not len(repeat):
        return V, T, 0
    first = np.maximum.accumulate(np.where(np.r_[True, k[1:] != k[:-1]], np.arange(len(k)), 0))
    remap = np.arange(len(V), dtype=np.int32)
    remap[order[repeat]] = order[first[repeat]]
    v, t = _compact(V, remap[T])
    return v, t, int(len(repeat))


def _fuse(depths: list[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray], cfg: MeshConfig,
          device: str = "CPU:0", stages: _Stages | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """The chunked fusion and extraction (see the module docstring) on Open3D's ``device``, with
    the compiled kernels on the CPU unless ``cfg.engine`` says ``open3d``; runs in the child when
    ``cfg.isolate``. Returns float32 vertices, int32 triangles, stats (with ``stages``: their
    times and peak RSS recorded there too)."""
    import open3d as o3d
    dev = o3d.core.Device(device)
    compiled = _engine(cfg, device) == "numba"
    stages = stages or _Stages()
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    images, intrinsics, extrinsics, view_blocks = _list_blocks(o3d, depths, Ks, poses, cfg, dev)
    times["blocks_s"] = time.perf_counter() - t0

    cb = cfg.chunk_blocks
    all_blocks = np.unique(np.concatenate(view_blocks), axis=0)
    origin = _chunk_origin(all_blocks, cb)
    chunk_keys = np.unique(np.floor_divide(all_blocks - origin, cb), axis=0)
    if compiled:
        del images
        keys = _BlockKeys(all_blocks)
        view_keys = [keys.key(b) for b in view_blocks]
    parts: list[tuple] = []
    n_vertices = extracted = max_blocks = max_triangles = 0
    for i, key in enumerate(chunk_keys):
        core_lo, core_hi = key * cb + origin, (key + 1) * cb + origin
        # Open3D's ownership rule needs a block of margin on every side; the compiled cells,
        # owned by their origin voxel, only on the upper ones.
        lo, hi = (core_lo, core_hi + 1) if compiled else (core_lo - 1, core_hi + 1)
        masks = [_block_box_mask(b, lo, hi) for b in view_blocks]
        capacity = sum(int(m.sum()) for m in masks)
        where = f"chunk {i + 1}/{len(chunk_keys)} ({capacity} blocks)"
        _stage(f"fusing {where}")
        if compiled:
            n, part = _chunk_numba(keys, view_keys, masks, depths, intrinsics, poses, cfg, core_lo, core_hi, stages)
        else:
            n, part = _chunk_open3d(o3d, dev, [b[m] for b, m in zip(view_blocks, masks)], images, intrinsics,
                                    extrinsics, cfg, core_lo, core_hi, stages)
        extracted += n
        max_blocks, max_triangles = max(max_blocks, capacity), max(max_triangles, n)
        if part is not None:
            parts.append((part[0], part[1] + n_vertices, *part[2:]))
            n_vertices += len(part[0])

    _stage("merging the chunks")
    with stages("merge"):
        if parts:
            V, T, *extra = (np.concatenate(p) for p in zip(*parts))
        else:
            V, T, extra = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), []
        del parts
        if len(chunk_keys) <= 1 or not len(T):
            welded = 0
        elif compiled:
            V, T, welded = _weld_by_key(V, T, *extra)
        else:
            V, T, welded = _weld_seams(V, T, cfg.voxel_m, cb * _BLOCK_RES, origin * _BLOCK_RES)
        del extra
    _stage(f"removing small components of {len(T)} triangles")
    with stages("components"):
        V, T, n_small, tri_small = _remove_small_components(V, T, cfg.min_component_area_m2)
    times |= {f"{k}_s": stages.time_s.get(k, 0.0) for k in ("integrate", "extract", "merge", "components")}
    stats = {"blocks": int(len(all_blocks)), "chunks": int(len(chunk_keys)), "chunk_edge_m": cb * _BLOCK_RES * cfg.voxel_m,
             "chunk_max_blocks": int(max_blocks), "chunk_max_triangles": int(max_triangles),
             "triangles_extracted": int(extracted), "vertices_welded": int(welded),
             "components_removed": n_small, "triangles_removed_small": tri_small,
             "engine": "numba" if compiled else "open3d", "time": times}
    return V.astype(np.float32, copy=False), T.astype(np.int32, copy=False), stats


def _usable(views: Sequence[View], cfg: MeshConfig) -> tuple[list[View], list[np.ndarray], dict]:
    """The views with usable depth, that depth, and the stats so far (the ignored views with why)."""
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
    if not used:
        stats |= {"empty": "no view has valid depth" if views else "no views", "triangles": 0, "vertices": 0,
                  "time": {}}
    return used, depths, stats


def _finish(stats: dict, s: dict, n_vertices: int, n_triangles: int) -> dict:
    stats |= s
    stats |= {"triangles": int(n_triangles), "vertices": int(n_vertices)}
    if not n_triangles:
        stats["empty"] = "no surface: no voxel was observed by min_views views on both sides of a zero crossing"
    return stats


def tsdf_mesh(views: Sequence[View], config: MeshConfig | None = None, device: str = "cpu", *,
              colors: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict]:
    """Fuse ``views`` into a mesh: vertices (V, 3) float64 world metres, triangles (T, 3) int64
    (counter-clockwise seen from the side the cameras saw), vertex colours (V, 3) uint8 BGR,
    and stats (JSON-able: counts, per-stage times, chunks, which views were used).
    ``device``: Open3D's device for the fusion (``cpu``, ``cuda:0``, ``auto``: :func:`resolve_device`).
    ``colors=False``: None for the colours, which then cost nothing (the grid holds none: they
    are a projection of every vertex into every view).""

    Views with no usable depth are ignored (``stats["views_ignored"]``); when none is left the
    mesh is empty and ``stats["empty"]`` says why — never an error, so a run over many frames
    records the frame and goes on.
    """
    cfg = config or MeshConfig()
    t0 = time.perf_counter()
    used, depths, stats = _usable(views, cfg)
    if not used:
        stats["time"]["total_s"] = time.perf_counter() - t0
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8) if colors else None, stats
    dev = resolve_device(device)
    _engine(cfg, dev)
    args = (depths, [v.K for v in used], [v.world_to_camera for v in used], cfg, dev)
    if cfg.isolate:
        V, T, s = run_isolated(_fuse, args, f"TSDF mesh of frame {used[0].frame} at {cfg.voxel_m * 1000:g} mm")
    else:
        V, T, s = _fuse(*args)
    stats = _finish(stats, s, len(V), len(T))
    stats["device"] = dev
    V = V.astype(np.float64)
    C = None
    if colors:
        t = time.perf_counter()
        C = vertex_colors([project_vertices(V, v, cfg.texture) for v in used], used)
        stats["time"]["colors_s"] = time.perf_counter() - t
    stats["time"]["total_s"] = time.perf_counter() - t0
    return V, T.astype(np.int64), C, stats


def _mesh_files(used: list[View], depths: list[np.ndarray], cfg: MeshConfig, out_obj: Path, device: str,
                stats: dict) -> dict:
    """Fuse, texture and write (what :func:`make_mesh` runs, in the child when isolated):
    nothing but the stats crosses back, so a 16 M-triangle mesh is never pickled."""
    stages = _Stages()
    t0 = time.perf_counter()
    V, T, s = _fuse(depths, [v.K for v in used], [v.world_to_camera for v in used], cfg, device, stages)
    stats = _finish(stats, s, len(V), len(T))
    stats["time"]["tsdf_s"] = time.perf_counter() - t0
    if stats["empty"]:
        return stats
    V = V.astype(np.float64)
    T = T.astype(np.int64)
    _stage(f"texturing {len(T)} triangles")
    with stages("texture"):
        projections = [project_vertices(V, v, cfg.texture) for v in used]
        table, index, atlas, tex_stats = texture_indexed(V, T, used, cfg.texture, projections)
        C = vertex_colors(projections, used)
        del projections
    stats["texture"] = tex_stats
    _stage("writing the PLY")
    with stages("write_ply"):
        write_mesh_ply(out_obj.with_suffix(".ply"), V, T, C)
    _stage("writing the OBJ")
    with stages("write_obj"):
        write_textured_obj(out_obj, V, T, table, atlas, uv_index=index)
    stats["time"] |= {"texture_s": stages.time_s["texture"], "write_s": stages.time_s["write_ply"] + stages.time_s["write_obj"],
                      "write_ply_s": stages.time_s["write_ply"], "write_obj_s": stages.time_s["write_obj"]}
    stats["peak_rss_gb"] = {k: round(v, 3) for k, v in stages.peak_gb.items()}
    return stats


def make_mesh(views: Sequence[View], config: MeshConfig | None, out_obj: str | os.PathLike,
              device: str = "cpu") -> dict:
    """The textured mesh of a frameset: ``<f>.obj`` + ``.mtl`` + ``.png`` (atlas of the views)
    and ``<f>.ply`` (vertex colours) beside it; returns the stats (JSON-able: counts, per-stage
    times and peak resident memory, the Open3D device). The .obj is written last, so an
    existing .obj means the output is complete. A :class:`MeshError` when there is nothing to
    mesh (no valid depth): an empty OBJ is no output. With ``config.isolate`` the whole of it —
    fusion, texture, writing — runs in one child interpreter (:func:`run_isolated`)."""
    cfg = config or MeshConfig()
    out_obj = Path(out_obj)
    t0 = time.perf_counter()
    used, depths, stats = _usable(views, cfg)
    if used:
        dev = resolve_device(device)
        _engine(cfg, dev)
        stats["device"] = dev
        args = (used, depths, cfg, out_obj, dev, stats)
        if cfg.isolate:
            stats = run_isolated(_mesh_files, args, f"mesh of frame {used[0].frame} at {cfg.voxel_m * 1000:g} mm")
        else:
            stats = _mesh_files(*args)
    if stats["empty"]:
        frame = views[0].frame if views else "?"
        raise MeshError(f"frame {frame}: no mesh ({stats['empty']}; ignored: {stats['views_ignored'] or 'none'})")
    stats["time"]["make_mesh_s"] = time.perf_counter() - t0
    return stats
