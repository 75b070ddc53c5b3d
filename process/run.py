"""``station-process run``: every representation of every frame, resumable, in parallel on
local cores or as Dask distributed tasks.

Output tree (the SceneHub4D geometry layout) under OUT (default: the session)::

    geometry/<scene>/<session>/ptcl/<f>.ply
    geometry/<scene>/<session>/mesh/<f>.obj, <f>.mtl, <f>.png, <f>.ply
    geometry/<scene>/<session>/3dgs/point_cloud/iteration_0/point_cloud_<f>.ply  (+ COLMAP, transforms)
    camera_pose/cam_views/<scene>/…                                             (pose variants)
    geometry/<scene>/<session>/process.json                                      (what was made, how)

Every file is written under a temporary name and renamed, so an output that exists is
complete and a re-run skips it; a frame whose outputs all exist costs nothing.
"""
from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from .ptcl import PtclConfig, fuse
from .scene import ProcessError, Scene

__all__ = ["OUTPUTS", "ProcessConfig", "PRESETS", "output_paths", "process_frame", "run", "RunReport"]

OUTPUTS = ("ptcl", "mesh", "splat", "views")
PER_FRAME = ("ptcl", "mesh", "splat")


def _mesh_config(**kw):
    from .tsdf import MeshConfig
    return MeshConfig(**kw)


def _splat_config(**kw):
    from .splat import SplatConfig
    return SplatConfig(**kw)


@dataclass(frozen=True)
class ProcessConfig:
    """The knobs of every output: each output's own config dataclass (None: its defaults,
    imported only when that output is made)."""
    ptcl: PtclConfig = field(default_factory=PtclConfig)
    mesh: object | None = None
    splat: object | None = None
    n_random_views: int = 50
    views_seed: int = 42

    @property
    def mesh_config(self):
        return self.mesh if self.mesh is not None else _mesh_config()

    @property
    def splat_config(self):
        return self.splat if self.splat is not None else _splat_config()

    def to_dict(self, outputs: Sequence[str] = OUTPUTS) -> dict:
        return {"ptcl": asdict(self.ptcl),
                "mesh": asdict(self.mesh_config) if "mesh" in outputs else None,
                "splat": asdict(self.splat_config) if "splat" in outputs else None,
                "n_random_views": self.n_random_views, "views_seed": self.views_seed}


def preset(name: str) -> ProcessConfig:
    """The named point of the measured speed/accuracy table (docs/accuracy.md, "Processing")."""
    if name not in PRESETS:
        raise ProcessError(f"--preset {name!r}: choose one of {', '.join(PRESETS)}")
    return PRESETS[name]()


def _fast() -> ProcessConfig:
    return ProcessConfig(ptcl=PtclConfig(voxel_m=0.01), mesh=_mesh_config(voxel_m=0.02))


def _default() -> ProcessConfig:
    return ProcessConfig(ptcl=PtclConfig(voxel_m=0.005), mesh=_mesh_config(voxel_m=0.01))


def _best() -> ProcessConfig:
    return ProcessConfig(ptcl=PtclConfig(voxel_m=None), mesh=_mesh_config())


#: Presets, from docs/accuracy.md "Processing → Mesh" (synthetic lab, 4 × 1080p, one frameset):
#: fast = 2 cm TSDF (≈ 5 s, 56 MB OBJ), default = 1 cm (≈ 20 s, 278 MB), best = 5 mm, the
#: TSDF's own defaults (≈ 100 s, 1.4 GB) with every pixel in the point cloud. On the simulator
#: the three meshes are equally accurate (6.6–7.8 mm mean, depth noise dominates) and render
#: alike (SSIM 0.903–0.908); finer voxels keep finer real detail.
PRESETS = {"fast": _fast, "default": _default, "best": _best}


def geometry_root(out_root: Path, scene: Scene) -> Path:
    return Path(out_root) / "geometry" / scene.scene / scene.name


def output_paths(out_root: Path, scene: Scene, n: int) -> dict[str, Path]:
    """The file of each per-frame output whose existence means the output is complete."""
    g = geometry_root(out_root, scene)
    return {"ptcl": g / "ptcl" / f"{n}.ply", "mesh": g / "mesh" / f"{n}.obj",
            "splat": g / "3dgs" / "point_cloud" / "iteration_0" / f"point_cloud_{n}.ply"}


def process_frame(scene: Scene, n: int, outputs: Sequence[str], config: ProcessConfig, out_root: str) -> dict:
    """Make the requested, not yet complete per-frame outputs of frame ``n``; returns its record."""
    import cv2
    cv2.setNumThreads(1)           # the frames already run in parallel
    t0 = time.perf_counter()
    paths = output_paths(Path(out_root), scene, n)
    todo = [o for o in outputs if o in PER_FRAME and not paths[o].exists()]
    rec: dict = {"frame": n, "made": {}, "skipped": [o for o in outputs if o in PER_FRAME and o not in todo]}
    if not todo:
        return rec
    views, missing = scene.views(n)
    views = posed_at(views, scene.pose_source, n)
    rec["missing_cameras"] = missing
    if not views:
        raise ProcessError(f"frame {n}: no camera has a usable colour and depth image ({missing})")
    cloud = None
    if "ptcl" in todo or "splat" in todo:
        t = time.perf_counter()
        cloud = fuse(views, config.ptcl)
        if "ptcl" in todo:
            from .ply import point_fields, write_ply
            write_ply(paths["ptcl"], point_fields(cloud.points, cloud.colors))
            rec["made"]["ptcl"] = {"points": len(cloud), "time_s": time.perf_counter() - t}
            if not len(cloud):
                rec["warnings"] = rec.get("warnings", []) + ["ptcl: no valid depth in any view; the cloud is empty"]
    if "mesh" in todo:
        from .tsdf import make_mesh
        rec["made"]["mesh"] = make_mesh(views, config.mesh_config, paths["mesh"])
    if "splat" in todo:
        from .splat import make_splat
        from capture.session import rgb_relpath
        # The session's own PNGs, hard-linked into the COLMAP model rather than re-encoded.
        images = {v.camera: scene.root / rgb_relpath(v.camera, n) for v in views}
        rec["made"]["splat"] = make_splat(views, cloud, config.splat_config, geometry_root(Path(out_root), scene), n,
                                          image_paths=images)
    rec["time_s"] = time.perf_counter() - t0
    return rec


def poses_valid_at(calibration: dict, n: int) -> dict:
    """World→camera of the cameras a calibration re-posed by frame ``n``: each ``valid_from``
    entry (``station-calibrate check --repair``) holds from its frameset on, the latest one
    winning."""
    import numpy as np
    out = {}
    for e in sorted(calibration.get("valid_from") or [], key=lambda e: e["frameset"]):
        if n >= e["frameset"]:
            out[e["camera"]] = np.asarray(e["world_to_camera"], np.float64)
    return out


def _valid_from(source: str) -> dict:
    if not source.endswith(".json") or not os.path.isfile(source):
        return {}
    with open(source, encoding="utf-8") as f:
        doc = json.load(f)
    return doc if doc.get("valid_from") else {}


def posed_at(views: list, source: str, n: int) -> list:
    """``views`` with the poses the calibration at ``source`` holds for frame ``n``."""
    later = poses_valid_at(_valid_from(source), n) if source else {}
    return [replace(v, world_to_camera=later[v.camera]) if v.camera in later else v for v in views]


@dataclass
class RunReport:
    frames: list[int]
    outputs: list[str]
    records: list[dict]
    views: dict | None
    elapsed_s: float
    workers: int
    scheduler: str | None
    record_path: Path

    @property
    def made(self) -> int:
        return sum(len(r["made"]) for r in self.records)

    @property
    def skipped(self) -> int:
        return sum(len(r["skipped"]) for r in self.records)


def _pool_job(args):
    return process_frame(*args)


def run(scene: Scene, frames: Sequence[int], outputs: Sequence[str], out_root, config: ProcessConfig | None = None,
        *, workers: int | None = None, scheduler: str | None = None, progress: bool = True) -> RunReport:
    """Process ``frames`` of ``scene`` (see the module's docstring). ``scheduler``: a Dask
    scheduler address (``tcp://host:port``) or a ``distributed.Client``; frames then run as
    its tasks."""
    from tqdm import tqdm
    cfg = config or ProcessConfig()
    unknown = [o for o in outputs if o not in OUTPUTS]
    if unknown:
        raise ProcessError(f"--outputs: unknown {unknown} (choose from {', '.join(OUTPUTS)})")
    out_root = Path(out_root)
    t0 = time.perf_counter()
    views_rec = None
    if "views" in outputs:
        from .views import make_views
        views_rec = make_views(scene, cfg.n_random_views, cfg.views_seed, out_root)
    per_frame = [o for o in outputs if o in PER_FRAME]
    records: list[dict] = []
    jobs = [n for n in frames if per_frame and any(not p.exists() for o, p in output_paths(out_root, scene, n).items()
                                                  if o in per_frame)]
    records += [{"frame": n, "made": {}, "skipped": list(per_frame)} for n in frames if n not in jobs]
    n_workers = 1
    bar = tqdm(total=len(jobs), desc="process", unit="frame", disable=not progress)
    try:
        if jobs and scheduler is not None:
            records += _run_dask(scene, jobs, per_frame, cfg, out_root, scheduler, bar)
            n_workers = 0
        elif jobs:
            n_workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
            args = [(scene, n, per_frame, cfg, str(out_root)) for n in jobs]
            if n_workers == 1:
                for a in args:
                    records.append(process_frame(*a))
                    bar.update()
            else:
                import multiprocessing as mp
                with mp.get_context("spawn").Pool(n_workers) as pool:
                    for rec in pool.imap_unordered(_pool_job, args):
                        records.append(rec)
                        bar.update()
    finally:
        bar.close()
    records.sort(key=lambda r: r["frame"])
    report = RunReport(list(frames), list(outputs), records, views_rec, time.perf_counter() - t0, n_workers,
                       None if scheduler is None else str(scheduler), geometry_root(out_root, scene) / "process.json")
    _write_record(report, scene, cfg)
    return report


def _run_dask(scene, jobs, outputs, cfg, out_root, scheduler, bar) -> list[dict]:
    from distributed import Client, as_completed
    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = client.map(process_frame, [scene] * len(jobs), jobs, [outputs] * len(jobs), [cfg] * len(jobs),
                             [str(out_root)] * len(jobs), pure=False)
        out = []
        for fut in as_completed(futures):
            out.append(fut.result())
            bar.update()
        return out
    finally:
        if client is not scheduler:
            client.close()


def _write_record(report: RunReport, scene: Scene, cfg: ProcessConfig) -> None:
    path = report.record_path
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": "station-process", "format_version": 1, "session": str(scene.root), "poses": scene.pose_source,
           "depth_bias_removed": {c: {"scale": b[0], "offset_mm": b[1]} for c, b in scene.depth_bias.items()},
           "frames": report.frames, "outputs": report.outputs, "config": cfg.to_dict(report.outputs),
           "elapsed_s": report.elapsed_s, "workers": report.workers, "scheduler": report.scheduler,
           "views": report.views, "records": report.records}
    from capture._io import _atomic_write_bytes
    _atomic_write_bytes(path, (json.dumps(doc, indent=1, default=_jsonable) + "\n").encode("utf-8"), fsync=False)


def _jsonable(x):
    import numpy as np
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    if isinstance(x, (np.ndarray,)):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def with_overrides(cfg: ProcessConfig, **kw) -> ProcessConfig:
    """``cfg`` with the CLI's explicit settings applied (None = keep the preset's)."""
    ptcl = cfg.ptcl
    if kw.get("voxel_m") is not None:
        ptcl = replace(ptcl, voxel_m=kw["voxel_m"] or None)
    if kw.get("depth_max_m") is not None:
        ptcl = replace(ptcl, depth_max_m=kw["depth_max_m"])
    mesh = cfg.mesh
    if kw.get("tsdf_voxel_m") is not None:
        mesh = replace(cfg.mesh_config, voxel_m=kw["tsdf_voxel_m"])
    if kw.get("depth_max_m") is not None:
        mesh = replace(mesh or cfg.mesh_config, depth_max_m=kw["depth_max_m"])
    splat = cfg.splat
    if kw.get("sh_degree") is not None:
        splat = replace(cfg.splat_config, sh_degree=kw["sh_degree"])
    out = replace(cfg, ptcl=ptcl, mesh=mesh, splat=splat)
    if kw.get("n_random") is not None:
        out = replace(out, n_random_views=kw["n_random"])
    if kw.get("seed") is not None:
        out = replace(out, views_seed=kw["seed"])
    return out
