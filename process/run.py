"""``station-process run``: every representation of every frame, resumable, in parallel on
local cores or as Dask distributed tasks.

Output tree (the SceneHub4D geometry layout) under OUT (default: the session)::

    geometry/<scene>/<session>/ptcl/<f>.ply
    geometry/<scene>/<session>/mesh/<f>.obj, <f>.mtl, <f>.png, <f>.ply
    geometry/<scene>/<session>/3dgs/point_cloud/iteration_0/point_cloud_<f>.ply  (+ COLMAP, transforms)
    geometry/<scene>/<session>/3dgs/model_<f>/…                                 (trained splats, 3DGS layout)
    camera_pose/cam_views/<scene>/…                                             (pose variants)
    geometry/<scene>/<session>/process.json                                      (what was made, how)

Resume: ``process.json`` records, for each output of each frame, the digest of what made it
(the digests of the frame's colour and depth PNGs of every camera, their K, pose and depth bias,
and the output's settings) and the size of each of its files. A re-run keeps an output only
when that digest is today's and its files are all there at their sizes (PLYs as long as their
headers say, PNGs with every chunk's CRC right: :func:`process.digests.whole`); anything else is removed from the record and from disk first, then re-made, so
``process.json`` never vouches for a file it does not describe, even after a kill -9. Records
of frames outside ``--frames`` stay while their files are whole.

Trained splats (``splat``) warm-start frame n from frame n − 1's trained model when it is on
disk, so local runs make them in frame order in one process; on a Dask cluster a frame starts
from scratch when its predecessor is not yet written. Their digest does not cover the
predecessor: re-making frame n − 1 keeps frame n.

A damaged input (a PNG that fails its CRC or does not decode, one image of a camera's pair
missing) fails its frame, with the file and why, unless ``allow_missing`` (the CLI's
``--allow-missing-cameras``): then the frame is made without that camera and the record says
so; once the file is repaired its digest changes and the frame is re-made. A camera with
neither image for a frame was absent at capture: the frame is made without it, as noted.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from capture.integrity import digest

from .digests import file_sizes, frame_inputs, read_record, whole
from .ptcl import PtclConfig, fuse
from .scene import ProcessError, Scene

__all__ = ["OUTPUTS", "ProcessConfig", "PRESETS", "output_paths", "output_files", "frame_inputs", "process_frame",
           "run", "RunReport", "check_config", "check_scene"]

OUTPUTS = ("ptcl", "mesh", "splat", "splat-init", "views")
#: process.json's format: 2 added each output's digest of inputs and parameters.
FORMAT_VERSION = 2
PER_FRAME = ("ptcl", "mesh", "splat", "splat-init")


def _mesh_config(**kw):
    from .tsdf import MeshConfig
    return MeshConfig(**kw)


def _splat_config(**kw):
    from .splat import SplatConfig
    return SplatConfig(**kw)


def _train_config(preset_name: str = "default", **kw):
    from .splat_train import SCHEDULES, TrainConfig
    return TrainConfig(**{**SCHEDULES[preset_name], **kw})


@dataclass(frozen=True)
class ProcessConfig:
    """The knobs of every output: each output's own config dataclass (None: its defaults,
    imported only when that output is made)."""
    ptcl: PtclConfig = field(default_factory=PtclConfig)
    mesh: object | None = None
    splat: object | None = None
    splat_train: object | None = None
    """The splat trainer's :class:`process.splat_train.TrainConfig` (None: the default preset's)."""
    eval_views: str | None = None
    """A folder with ``eval_views.json``: the reference views trained splats are evaluated on."""
    splat_leave_out: str | None = None
    """A camera left out of splat training and evaluated on (a real session's novel view)."""
    lpips_weights: str | None = None
    n_random_views: int = 50
    views_seed: int = 42
    device: str = "cpu"
    """Open3D device of the mesh's fusion: ``cpu``, ``cuda:N`` or ``auto`` (CUDA when Open3D
    sees one). Not part of any output's digest: the CPU and GPU meshes agree (bench/device_check.sh),
    so a mesh made on either is kept by a re-run on the other."""

    @property
    def mesh_config(self):
        return self.mesh if self.mesh is not None else _mesh_config()

    @property
    def splat_config(self):
        return self.splat if self.splat is not None else _splat_config()

    @property
    def train_config(self):
        return self.splat_train if self.splat_train is not None else _train_config()

    def to_dict(self, outputs: Sequence[str] = OUTPUTS) -> dict:
        return {"ptcl": asdict(self.ptcl),
                "mesh": asdict(self.mesh_config) if "mesh" in outputs else None,
                "splat": asdict(self.splat_config) if {"splat", "splat-init"} & set(outputs) else None,
                "splat_train": asdict(self.train_config) if "splat" in outputs else None,
                "eval_views": self.eval_views, "splat_leave_out": self.splat_leave_out,
                "lpips_weights": self.lpips_weights,
                "n_random_views": self.n_random_views, "views_seed": self.views_seed, "device": self.device}


def preset(name: str) -> ProcessConfig:
    """The named point of the measured speed/accuracy table (docs/accuracy.md, "Processing")."""
    if name not in PRESETS:
        raise ProcessError(f"--preset {name!r}: choose one of {', '.join(PRESETS)}")
    return PRESETS[name]()


def _fast() -> ProcessConfig:
    return ProcessConfig(ptcl=PtclConfig(voxel_m=0.01), mesh=_mesh_config(voxel_m=0.02),
                         splat_train=_train_config("fast"))


def _default() -> ProcessConfig:
    return ProcessConfig(ptcl=PtclConfig(voxel_m=0.005), mesh=_mesh_config(voxel_m=0.01),
                         splat_train=_train_config("default"))


def _best() -> ProcessConfig:
    return ProcessConfig(ptcl=PtclConfig(voxel_m=None), mesh=_mesh_config(), splat_train=_train_config("best"))


#: Presets, from docs/accuracy.md "Processing → Mesh" (synthetic lab, 4 × 1080p, one frameset):
#: fast = 2 cm TSDF (≈ 5 s, 56 MB OBJ), default = 1 cm (≈ 20 s, 278 MB), best = 5 mm, the
#: TSDF's own defaults (≈ 100 s, 1.4 GB) with every pixel in the point cloud. On the simulator
#: the three meshes are equally accurate (6.6–7.8 mm mean, depth noise dominates) and render
#: alike (SSIM 0.903–0.908); finer voxels keep finer real detail. Trained splats: `best` is the
#: paper's schedule (30 k iterations, densification 0.5 k–15 k), a GPU schedule; `fast` (2 k)
#: and `default` (7 k) are cheaper points (docs/accuracy.md, "Trained splats").
PRESETS = {"fast": _fast, "default": _default, "best": _best}


def geometry_root(out_root: Path, scene: Scene) -> Path:
    return Path(out_root) / "geometry" / scene.scene / scene.name


def output_paths(out_root: Path, scene: Scene, n: int) -> dict[str, Path]:
    """The file of each per-frame output whose existence means the output is complete."""
    g = geometry_root(out_root, scene)
    return {"ptcl": g / "ptcl" / f"{n}.ply", "mesh": g / "mesh" / f"{n}.obj",
            "splat-init": g / "3dgs" / "point_cloud" / "iteration_0" / f"point_cloud_{n}.ply",
            "splat": g / "3dgs" / f"model_{n}" / "splat_eval.json"}


def output_files(out_root: Path, scene: Scene, n: int, output: str) -> list[Path]:
    """Every file output ``output`` of frame ``n`` consists of, as it is on disk now."""
    g = geometry_root(out_root, scene)
    if output == "ptcl":
        files = [g / "ptcl" / f"{n}.ply"]
    elif output == "mesh":
        files = [g / "mesh" / f"{n}{suffix}" for suffix in (".obj", ".mtl", ".png", ".ply")]
    else:
        files = [output_paths(out_root, scene, n)["splat-init"], g / "3dgs" / f"transforms_{n}.json"]
        files += sorted(p for p in (g / "3dgs" / f"colmap_{n}").rglob("*") if p.is_file())
        if output == "splat":       # the trained model and the initialisation it started from
            files += sorted(p for p in (g / "3dgs" / f"model_{n}").rglob("*") if p.is_file())
    return [p for p in files if p.is_file()]


def output_params(cfg: ProcessConfig, output: str) -> dict:
    """The settings output ``output`` is made with (the splats start from the fused cloud)."""
    if output == "ptcl":
        return {"ptcl": asdict(cfg.ptcl)}
    if output == "mesh":
        return {"mesh": asdict(cfg.mesh_config)}
    init = {"ptcl": asdict(cfg.ptcl), "splat": asdict(cfg.splat_config)}
    if output == "splat-init":
        return init
    # The device and thread count change the time, not the model: not part of the digest.
    train = {k: v for k, v in asdict(cfg.train_config).items() if k not in ("device", "threads")}
    return {**init, "train": train, "eval_views": cfg.eval_views, "leave_out": cfg.splat_leave_out,
            "lpips_weights": cfg.lpips_weights}


@dataclass
class FrameJob:
    """One frame's work: the outputs to make, each output's digest of inputs and parameters
    (and of the parameters alone), and the cameras whose input files are damaged."""
    frame: int
    todo: list[str]
    digests: dict[str, str]
    params: dict[str, str]
    damaged: dict[str, str]


def process_frame(scene: Scene, job: FrameJob, config: ProcessConfig, out_root: str,
                  allow_missing: bool = False) -> dict:
    """Make the outputs ``job.todo`` of one frame; returns its record (``error`` set, nothing
    made, when an input is damaged and ``allow_missing`` is off, or nothing can be made)."""
    import cv2
    cv2.setNumThreads(1)           # the frames already run in parallel
    t0 = time.perf_counter()
    n, todo = job.frame, list(job.todo)
    paths = output_paths(Path(out_root), scene, n)
    rec: dict = {"frame": n, "made": {}, "skipped": [], "outputs": {}}
    if not todo:
        return rec
    views, missing = scene.views(n)
    damaged = dict(job.damaged)
    for cam, why in missing.items():
        if cam not in damaged and _has_files(scene, cam, n):
            damaged[cam] = why       # there but unreadable: damage, not a camera that was absent
    views = [v for v in views if v.camera not in damaged]
    missing = {c: (f"damaged: {damaged[c]}" if c in damaged else why)
               for c, why in {**missing, **damaged}.items()}
    rec["missing_cameras"] = missing
    if damaged and not allow_missing:
        rec["error"] = "; ".join(f"{c}: {why}" for c, why in damaged.items()) + \
            " (repair or remove the file, or pass --allow-missing-cameras)"
        return rec
    if not views:
        rec["error"] = f"frame {n}: no camera has a usable colour and depth image ({missing})"
        return rec
    try:
        _make(scene, n, todo, views, config, Path(out_root), paths, rec)
    except ProcessError as e:
        rec["error"] = str(e)
    for o in rec["made"]:
        rec["outputs"][o] = {"digest": job.digests[o], "params": job.params[o],
                             "files": file_sizes(Path(out_root), output_files(Path(out_root), scene, n, o)),
                             "missing_cameras": missing, "warnings": rec.get("warnings", [])}
    rec["time_s"] = time.perf_counter() - t0
    return rec


def _has_files(scene: Scene, cam: str, n: int) -> bool:
    from capture.session import depth_relpath, rgb_relpath
    return (scene.root / rgb_relpath(cam, n)).is_file() or (scene.root / depth_relpath(cam, n)).is_file()


def _make(scene: Scene, n: int, todo: list[str], views, config: ProcessConfig, out_root: Path, paths: dict,
          rec: dict) -> None:
    cloud = None
    if {"ptcl", "splat", "splat-init"} & set(todo):
        t = time.perf_counter()
        cloud = fuse(views, config.ptcl)
        if "ptcl" in todo:
            from geometry.ply import point_fields, write_ply
            write_ply(paths["ptcl"], point_fields(cloud.points, cloud.colors))
            rec["made"]["ptcl"] = {"points": len(cloud), "time_s": time.perf_counter() - t}
            if not len(cloud):
                rec["warnings"] = rec.get("warnings", []) + ["ptcl: no valid depth in any view; the cloud is empty"]
    if "mesh" in todo:
        from .tsdf import make_mesh
        rec["made"]["mesh"] = make_mesh(views, config.mesh_config, paths["mesh"], device=config.device)
    if "splat" in todo or "splat-init" in todo:
        from .splat import make_splat
        from capture.session import rgb_relpath
        # The session's own PNGs, hard-linked into the COLMAP model rather than re-encoded.
        images = {v.camera: scene.root / rgb_relpath(v.camera, n) for v in views}
        init = make_splat(views, cloud, config.splat_config, geometry_root(out_root, scene), n, image_paths=images)
        if "splat-init" in todo:
            rec["made"]["splat-init"] = init
        if "splat" in todo:
            rec["made"]["splat"] = _train_splat(scene, n, views, init, config, out_root, paths, rec)


def _train_splat(scene: Scene, n: int, views, init: dict, config: ProcessConfig, out_root: Path, paths: dict,
                 rec: dict) -> dict:
    """Frame ``n``'s trained splats from the initialisation just written, warm from frame
    n − 1's trained splats when the config says so and they are there."""
    import sys
    from geometry.ply import read_ply
    from .splat_model import latest_iteration_ply, make_trained_splat, model_dir
    cfg = config.train_config
    root = geometry_root(out_root, scene) / "3dgs"
    warm_from = latest_iteration_ply(model_dir(root, n - 1)) if cfg.warm_start and n - 1 in scene.frames else None
    voxel = config.splat_config.voxel_m or 0.02
    out = make_trained_splat(views, read_ply(paths["splat-init"]), init["sh_degree"],
                             {k: init[k] for k in ("sh_degree", "sh_degree_source", "view_dependence")}, cfg, root, n,
                             warm_from=warm_from, voxel_m=voxel, eval_views=config.eval_views,
                             leave_out=config.splat_leave_out, lpips_weights=config.lpips_weights,
                             note=lambda line: print(f"station-process run: {line}", file=sys.stderr, flush=True))
    if out["nan"]:
        rec["warnings"] = rec.get("warnings", []) + [
            f"splat: training stopped ({out['stop']}); the model written is the last good state, "
            f"iteration {out['kept_iteration']}"]
    return out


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

    @property
    def errors(self) -> dict[int, str]:
        return {r["frame"]: r["error"] for r in self.records if r.get("error")}


class TakeProgress:
    """Progress over the whole take: every frame asked for counts, those already complete from
    the start, so the rate and the ETA are for what is left of the take. On a terminal a tqdm
    bar; otherwise (a log, a batch job) one line at most every ``every_s`` seconds and at the
    end, which a log keeps readable where a bar's carriage returns would not."""

    def __init__(self, total: int, done: int, *, enabled: bool = True, every_s: float = 30.0, stream=None):
        import sys
        self.total, self.done, self.kept, self.failed = total, done, done, 0
        self.enabled, self.every_s = enabled, every_s
        self.stream = stream or sys.stderr
        self.t0 = time.monotonic()
        self.last = -math.inf
        self.bar = None
        if enabled and getattr(self.stream, "isatty", lambda: False)():
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=done, desc="take", unit="frameset", file=self.stream,
                            smoothing=0.1, dynamic_ncols=True)

    def eta_s(self) -> float | None:
        """Seconds left at the rate of the framesets made in this run (None before the first)."""
        made = self.done - self.kept
        if made <= 0:
            return None
        return (time.monotonic() - self.t0) / made * (self.total - self.done)

    def line(self) -> str:
        from tqdm import tqdm
        eta = self.eta_s()
        elapsed = time.monotonic() - self.t0
        rate = (self.done - self.kept) / elapsed if elapsed > 0 else 0.0
        return (f"take: {self.done}/{self.total} framesets ({self.kept} already complete, {self.failed} failed), "
                f"{rate:.3g} framesets/s, elapsed {tqdm.format_interval(elapsed)}, "
                f"ETA {tqdm.format_interval(eta) if eta is not None else '?'}")

    def update(self, rec: dict | None = None) -> None:
        self.done += 1
        if rec is not None and rec.get("error"):
            self.failed += 1
        if self.bar is not None:
            self.bar.update()
            if self.failed:
                self.bar.set_postfix(failed=self.failed, refresh=False)
        elif self.enabled and (time.monotonic() - self.last >= self.every_s or self.done == self.total):
            print(self.line(), file=self.stream, flush=True)
            self.last = time.monotonic()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _pool_job(args):
    return process_frame(*args)


def run(scene: Scene, frames: Sequence[int], outputs: Sequence[str], out_root, config: ProcessConfig | None = None,
        *, workers: int | None = None, scheduler: str | None = None, progress: bool = True,
        allow_missing: bool = False) -> RunReport:
    """Process ``frames`` of ``scene`` (see the module's docstring). ``scheduler``: a Dask
    scheduler address (``tcp://host:port``) or a ``distributed.Client``; frames then run as
    its tasks. ``allow_missing``: make a frame without the cameras whose input files are
    damaged (recorded, with the file and why) instead of failing that frame."""
    cfg = config or ProcessConfig()
    check_config(cfg)
    check_scene(scene)
    unknown = [o for o in outputs if o not in OUTPUTS]
    if unknown:
        raise ProcessError(f"--outputs: unknown {unknown} (choose from {', '.join(OUTPUTS)})")
    out_root = Path(out_root)
    if "mesh" in outputs and scheduler is None:
        from .tsdf import resolve_device
        resolve_device(cfg.device)              # a device this Open3D cannot use fails here, not per frame
    t0 = time.perf_counter()
    views_rec = None
    if "views" in outputs:
        from .views import make_views
        views_rec = make_views(scene, cfg.n_random_views, cfg.views_seed, out_root)
    per_frame = [o for o in outputs if o in PER_FRAME]
    if "splat" in per_frame and "splat-init" in per_frame:
        per_frame.remove("splat-init")          # the trained output holds the initialisation too
    record_path = geometry_root(out_root, scene) / "process.json"
    previous = read_record(record_path, FORMAT_VERSION, "records")
    described = _described(out_root, previous, frames)
    params = {o: output_params(cfg, o) for o in per_frame}
    params_digest = {o: digest(params[o]) for o in per_frame}
    configs = {**(previous.get("configs") or {}), **{params_digest[o]: params[o] for o in per_frame}}
    records: dict[int, dict] = {}
    jobs: list[FrameJob] = []
    for n in frames:
        inputs, damaged = frame_inputs(scene, n) if per_frame else ({}, {})
        digests = {o: digest({"output": o, "inputs": inputs, "params": params[o]}) for o in per_frame}
        old = (described.get(n) or {}).get("outputs") or {}
        kept = {o: old[o] for o in per_frame if whole(out_root, old.get(o), digests[o])}
        todo = [o for o in per_frame if o not in kept]
        for o in todo:
            for path in output_files(out_root, scene, n, o):
                path.unlink()
        # Outputs about to be re-made leave the record first: a run killed half-way must not
        # leave process.json vouching for files it no longer describes.
        others = {o: e for o, e in old.items() if o not in per_frame}
        records[n] = _frame_record(n, {**others, **kept}, skipped=list(kept))
        if todo:
            jobs.append(FrameJob(n, todo, digests, {o: params_digest[o] for o in per_frame}, damaged))
    for n, rec in described.items():
        records.setdefault(n, rec)
    state = {"t": 0.0}

    def save(final: bool) -> None:
        if final or time.monotonic() - state["t"] > 2.0:
            _write_record(record_path, scene, cfg, outputs, sorted(records.values(), key=lambda r: r["frame"]),
                          configs, views_rec, time.perf_counter() - t0, n_workers, scheduler, final)
            state["t"] = time.monotonic()

    def finished(rec: dict) -> None:
        base = records[rec["frame"]]
        outputs_now = {**base["outputs"], **rec["outputs"]}
        records[rec["frame"]] = {**_frame_record(rec["frame"], outputs_now, skipped=base["skipped"]),
                                 "made": rec["made"], **({"error": rec["error"]} if rec.get("error") else {}),
                                 **({"time_s": rec["time_s"]} if "time_s" in rec else {})}
        if rec.get("error") and rec.get("missing_cameras"):
            records[rec["frame"]]["missing_cameras"] = rec["missing_cameras"]
        bar.update(rec)
        save(False)

    n_workers = 1
    save(True)
    bar = TakeProgress(len(frames), len(frames) - len(jobs), enabled=progress)
    try:
        if jobs and scheduler is not None:
            n_workers = 0
            _run_dask(scene, jobs, cfg, out_root, scheduler, allow_missing, finished)
        elif jobs:
            n_workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
            if "splat" in per_frame and cfg.train_config.warm_start:
                n_workers = 1       # frame n + 1 starts from frame n's trained splats: in order
            jobs.sort(key=lambda j: j.frame)
            args = [(scene, job, cfg, str(out_root), allow_missing) for job in jobs]
            if n_workers == 1:
                for a in args:
                    finished(process_frame(*a))
            else:
                import multiprocessing as mp
                with mp.get_context("spawn").Pool(n_workers) as pool:
                    for rec in pool.imap_unordered(_pool_job, args):
                        finished(rec)
    finally:
        bar.close()
        save(True)
    wanted = set(frames)
    report = RunReport(list(frames), list(outputs), [records[n] for n in sorted(records) if n in wanted], views_rec,
                       time.perf_counter() - t0, n_workers, None if scheduler is None else str(scheduler), record_path)
    return report


def _frame_record(n: int, outputs: dict[str, dict], *, skipped: list[str]) -> dict:
    """A frame's entry in process.json: its outputs, and the cameras any of them was made
    without (with why) and their warnings, from the runs that made them."""
    rec: dict = {"frame": n, "made": {}, "skipped": list(skipped), "outputs": outputs}
    missing = {c: why for e in outputs.values() for c, why in (e.get("missing_cameras") or {}).items()}
    warnings = sorted({w for e in outputs.values() for w in e.get("warnings") or []})
    if missing:
        rec["missing_cameras"] = missing
    if warnings:
        rec["warnings"] = warnings
    return rec


def _described(out_root: Path, previous: dict, frames: Sequence[int]) -> dict[int, dict]:
    """The earlier records whose outputs are still there whole (frames of other runs stay
    described; what is gone is dropped)."""
    out = {}
    for rec in previous.get("records") or []:
        if not isinstance(rec, dict) or not isinstance(rec.get("outputs"), dict):
            continue
        outputs = {o: e for o, e in rec["outputs"].items() if whole(out_root, e, e.get("digest"))}
        if outputs or rec["frame"] in frames:
            out[rec["frame"]] = _frame_record(rec["frame"], outputs, skipped=[])
    return out


def _run_dask(scene, jobs, cfg, out_root, scheduler, allow_missing, finished) -> None:
    from distributed import Client, as_completed
    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = client.map(process_frame, [scene] * len(jobs), jobs, [cfg] * len(jobs),
                             [str(out_root)] * len(jobs), [allow_missing] * len(jobs), pure=False)
        for fut in as_completed(futures):
            finished(fut.result())
    finally:
        if client is not scheduler:
            client.close()


def _write_record(path: Path, scene: Scene, cfg: ProcessConfig, outputs, records: list[dict], configs: dict,
                  views, elapsed_s: float, workers: int, scheduler, final: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    errors = [r["frame"] for r in records if r.get("error")]
    doc = {"format": "station-process", "format_version": FORMAT_VERSION, "session": str(scene.root),
           "state": ("incomplete" if errors else "complete") if final else "running",
           "poses": scene.pose_source,
           "depth_bias_removed": {c: {"scale": b[0], "offset_mm": b[1]} for c, b in scene.depth_bias.items()},
           "frames": [r["frame"] for r in records], "outputs": list(outputs), "config": cfg.to_dict(outputs),
           "configs": configs, "elapsed_s": elapsed_s, "workers": workers,
           "scheduler": None if scheduler is None else str(scheduler), "views": views,
           "frames_failed": errors, "records": records}
    from capture._io import _atomic_write_bytes, jsonable
    _atomic_write_bytes(path, (json.dumps(jsonable(doc), indent=1) + "\n").encode("utf-8"), fsync=False)


def check_scene(scene: Scene) -> None:
    """Every camera's K and world→camera pose usable (finite, a real rotation): a broken
    calibration gives NaN or mirrored clouds, never an error, unless stopped here."""
    from capture.integrity import check_camera_matrix, check_rigid
    for cam in scene.cameras:
        check_camera_matrix(scene.K[cam], None, f"{scene.pose_source}: {cam} K")
        check_rigid(scene.world_to_camera[cam], f"{scene.pose_source}: {cam} world_to_camera")


def check_config(cfg: ProcessConfig) -> None:
    """Numeric settings that would make nonsense (a negative voxel keeps ~240 points a frame)."""
    checks = [("--voxel", cfg.ptcl.voxel_m, True), ("--depth-max", getattr(cfg.ptcl, "depth_max_m", None), False)]
    if cfg.mesh is not None:
        checks += [("--tsdf-voxel", getattr(cfg.mesh, "voxel_m", None), False),
                   ("--depth-max", getattr(cfg.mesh, "depth_max_m", None), False)]
    for option, value, zero_ok in checks:
        if value is not None and not (math.isfinite(value) and (value > 0 or (zero_ok and value == 0))):
            raise ProcessError(f"{option} {value:g}: must be {'≥ 0' if zero_ok else '> 0'}")
    if cfg.n_random_views < 0:
        raise ProcessError(f"--n-random {cfg.n_random_views}: must be ≥ 0")
    # Files the splat evaluation reads are checked before any training, not after a frame's.
    if cfg.eval_views is not None and not (Path(cfg.eval_views) / "eval_views.json").is_file():
        raise ProcessError(f"--eval-views {cfg.eval_views}: no eval_views.json there (python -m sim.novel writes one)")
    if cfg.lpips_weights is not None and not Path(cfg.lpips_weights).is_file():
        raise ProcessError(f"--lpips-weights {cfg.lpips_weights}: no such file")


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
    train = cfg.splat_train
    train_kw = {k: kw[name] for name, k in (("splat_iterations", "iterations"), ("splat_scale", "image_scale"),
                                            ("splat_device", "device"), ("gaussian_budget", "max_gaussians"),
                                            ("splat_warm_start", "warm_start")) if kw.get(name) is not None}
    if train_kw:
        from .splat_train import TrainConfig
        base = cfg.train_config
        if "iterations" in train_kw:    # the schedule's phases keep their share of the iterations
            f = train_kw["iterations"] / base.iterations
            train_kw |= {"densify_from": round(base.densify_from * f), "densify_until": round(base.densify_until * f)}
        train = TrainConfig(**{**asdict(base), **train_kw})
    out = replace(cfg, ptcl=ptcl, mesh=mesh, splat=splat, splat_train=train)
    for name in ("eval_views", "splat_leave_out", "lpips_weights"):
        if kw.get(name) is not None:
            out = replace(out, **{name: kw[name]})
    if kw.get("n_random") is not None:
        out = replace(out, n_random_views=kw["n_random"])
    if kw.get("seed") is not None:
        out = replace(out, views_seed=kw["seed"])
    if kw.get("device") is not None:
        out = replace(out, device=kw["device"])
    return out
