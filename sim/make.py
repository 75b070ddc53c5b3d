"""``station-sim make``: write a synthetic session exactly as a recorded one looks, plus its
ground truth.

Layout of OUT:
- the session: ``session.json``, ``frames.jsonl``, ``spool/`` (MJPEG colour + raw depth, as
  recorded, and the depth camera's IR image ``<n>_ir.npy`` when ``ir``), ``rgbd/`` (the dataset
  layout, finalized with the factory calibration);
- ``photogrammetry/<scene>/<scene>.obj|.mtl|.png``: the static room in its own frame;
- ``ground_truth/``: ``sim.json`` (what was made, units), ``cameras.json`` (true colour and
  depth lenses, depth→colour, world→colour and world→depth poses, depth bias, and under
  ``factory`` what the unit reports — the session's only calibration), ``camera_pose/``
  (the truth in SceneHub4D form), ``depth/cam{k}/{n}_color.png`` and ``{n}_depth.png``
  (true z-depth, raw colour and depth-camera geometry, uint16 in units of
  ``depth_unit_m``), ``mesh/{n}.ply`` (the scene's geometry at frame n, world frame),
  ``photogrammetry.json`` (mesh←world similarity), ``tags.json`` and, for board sequences,
  ``board.json`` (world←board per frame).
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from calibrate.camera import transform_points
from capture.device import CameraFrame, DepthGeometry, FrameSet, RigInfo
from calibrate.camera import Intrinsics
from capture.register import register_frame
from capture.session import SessionWriter, write_camera_pose
from geometry.obj import write_obj
from geometry.ply import write_ply

from .bump import Bump, bump_truth, bumped_pose
from .world import SimWorld

__all__ = ["make_session", "default_ir", "GT_DEPTH_UNIT_M", "SIM_EPOCH_USEC", "MakeResult"]

#: Ground-truth depth PNGs store z in units of 0.2 mm (range 13.1 m, the room's diagonal fits).
GT_DEPTH_UNIT_M = 0.0002
#: The simulated devices' clocks start here; host time is a fixed epoch so output is
#: byte-identical for a seed.
SIM_EPOCH_USEC = 1_000_000
SIM_HOST_EPOCH_NSEC = 1_767_225_600 * 10**9        # 2026-01-01T00:00:00Z
SIM_CREATED_UTC = "2026-01-01T00:00:00Z"


@dataclass
class MakeResult:
    root: Path
    n_frames: int
    sequence: str
    seconds: float


def _gt_depth_png(z_m: np.ndarray) -> np.ndarray:
    q = np.where(np.isfinite(z_m), np.round(z_m / GT_DEPTH_UNIT_M), 0)
    return np.clip(q, 0, 65535).astype(np.uint16)


_WORLD: SimWorld | None = None
_OUT: Path | None = None
_IR = False
_BUMPS: tuple[Bump, ...] = ()


def _init_worker(world: SimWorld, out: Path, ir: bool = False, bumps: tuple[Bump, ...] = ()) -> None:
    global _WORLD, _OUT, _IR, _BUMPS
    _WORLD, _OUT, _IR, _BUMPS = world, out, ir, bumps
    cv2.setNumThreads(1)     # the workers already fill the cores


def _frame_job(n: int):
    return render_frame(_WORLD, _OUT, n, ir=_IR, bumps=_BUMPS)


def world_at(world: SimWorld, n: int, bumps: tuple[Bump, ...]) -> SimWorld:
    """The world whose cameras stand where the bumps have put them by frameset ``n`` (the
    depth camera follows its unit: its pose derives from the colour camera's)."""
    if not any(n >= b.frameset for b in bumps):
        return world
    cams = [replace(c, world_to_color=bumped_pose(c.world_to_color, c.info.name, n, bumps, world.seed))
            for c in world.cameras]
    return replace(world, cameras=cams)


def scaled_rig(world: SimWorld, scale: float) -> None:
    """Every unit's lenses (true and reported, colour and depth) at ``scale`` × the Kinect's
    resolution: the same optics on a coarser sensor, so a test or bench session renders in a
    fraction of the time."""
    def lens(f):
        return replace(f, color=f.color.scaled(scale), depth=f.depth.scaled(scale))
    world.cameras = [replace(c, truth=lens(c.truth), info=replace(c.info, factory=lens(c.info.factory)))
                     for c in world.cameras]


def default_ir(sequence: str) -> bool:
    """Board sequences are calibration takes, which keep IR; a capture does not."""
    return sequence != "capture"


def render_frame(world: SimWorld, out: Path, n: int, *, ir: bool = False, bumps: tuple[Bump, ...] = ()):
    """Render frame n, write its ground truth, return the frameset and dataset images."""
    world = world_at(world, n, bumps)
    rendered = world.render(n, ir=ir)
    period_usec = 1e6 / world.fps
    colour_ts = SIM_EPOCH_USEC + int(round((n - 1) * period_usec))
    frames, dataset = {}, {}
    for k, cam in enumerate(world.cameras):
        r = rendered[cam.info.name]
        gt_dir = out / "ground_truth" / "depth" / cam.info.name
        gt_dir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(gt_dir / f"{n}_color.png"), _gt_depth_png(r.true_depth_color_m), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        cv2.imwrite(str(gt_dir / f"{n}_depth.png"), _gt_depth_png(r.true_depth_depthcam_m), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        bgr = cv2.imdecode(np.frombuffer(r.color_jpeg, np.uint8), cv2.IMREAD_COLOR)
        dataset[cam.info.name] = register_frame(bgr, r.depth_mm, cam.info.factory)[:2]
        host = SIM_HOST_EPOCH_NSEC + int((n - 1) * period_usec * 1000) + 4_000_000 + 150_000 * k
        frames[cam.info.name] = CameraFrame(
            camera=cam.info.name, color=r.color_jpeg, depth=r.depth_mm,
            depth_geometry=DepthGeometry.DEPTH_CAMERA, color_timestamp_usec=colour_ts,
            depth_timestamp_usec=colour_ts + cam.info.depth_delay_off_color_usec,
            host_timestamp_nsec=host, exposure_usec=8000, temperature_c=31.5 + 0.1 * k, ir=r.ir)
    mesh = world.mesh_at(n)
    write_ply(out / "ground_truth" / "mesh" / f"{n}.ply", {k: mesh.vertices[:, i] for i, k in enumerate("xyz")},
              mesh.triangles)
    return FrameSet(n, frames), dataset


def rig_info(world: SimWorld) -> RigInfo:
    return RigInfo("sim", tuple(c.info for c in world.cameras), world.fps)


def make_session(out: str | os.PathLike, *, scene: str = "lab", sequence: str = "capture", frames: int = 10,
                 seed: int = 0, n_actors: int | None = None, workers: int | None = None,
                 progress: bool = True, factory_error: str = "typical", ir: bool | None = None,
                 bumps: tuple[Bump, ...] = (), scale: float = 1.0) -> MakeResult:
    """Write a synthetic session and its ground truth to ``out`` (must not exist or be empty).

    ``factory_error`` ('none', 'typical', 'bad'; :func:`sim.kinect.factory_report`) is how far
    the calibration the units report is from their true one; the images are rendered through
    the true lenses and finalized with the reported calibration, as a real capture is.
    ``ir`` spools the depth camera's IR image of every frame (default: on for the board
    sequences, which are calibration takes, off for a capture); session.json's
    ``capture.ir`` says which. ``bumps`` (:class:`sim.bump.Bump`) knock cameras during the
    take; what each did is in ``ground_truth/bumps.json`` only. ``scale`` renders every
    sensor at that fraction of the Kinect's resolution (tests and benches).
    """

    t0 = time.perf_counter()
    out = Path(out)
    ir = default_ir(sequence) if ir is None else bool(ir)
    world = SimWorld.create(scene=scene, sequence=sequence, n_frames=frames, seed=seed, n_actors=n_actors,
                            factory_error=factory_error)
    bumps = tuple(bumps)
    names = [c.info.name for c in world.cameras]
    for b in bumps:
        if b.camera not in names:
            raise ValueError(f"bump {b.spec}: no camera {b.camera!r} (the rig has {', '.join(names)})")
        if b.frameset > frames:
            raise ValueError(f"bump {b.spec}: the session has only {frames} framesets")
    if not 0 < scale <= 1:
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    if scale != 1:
        scaled_rig(world, scale)
    for cam in world.cameras:          # computed once here, pickled to each worker
        world.rays(cam, "color"), world.rays(cam, "depth")
    rig = rig_info(world)
    name = f"{scene}_{sequence}_seed{seed}"
    settings = {"exposure_usec": 8000, "white_balance_k": 4500, "gain": 128, "powerline_hz": 50,
                "depth_delay_step_usec": 160, "fps": world.fps, "ir": ir,
                "sim": {"seed": seed, "sequence": sequence, "factory_error": factory_error,
                        **({"scale": scale} if scale != 1 else {})}}
    if sequence != "capture":
        # a calibration take says which board it shows, so calibrating it needs no --board
        settings["calibration_board"] = world.scene.boards[sequence].spec
    with SessionWriter(out, rig, name=name, scene=scene, capture_settings=settings,
                       clock=lambda: SIM_CREATED_UTC) as writer:
        _write_static_truth(out, world, scene)
        _dump(out / "ground_truth" / "bumps.json", {
            "bumps": bump_truth(bumps, seed, {c.info.name: c.world_to_color for c in world.cameras}),
            "note": "world_to_color_after is the colour camera's true pose from that frameset on (until a "
                    "later bump of the same camera); cameras.json holds the poses at the take's start"})
        workers = max(1, min(workers or os.cpu_count() or 1, frames))
        jobs = range(1, frames + 1)
        bar = tqdm(total=frames, desc=f"sim {sequence}", unit="frameset", disable=not progress)
        if workers == 1:
            results = (render_frame(world, out, n, ir=ir, bumps=bumps) for n in jobs)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(world, out, ir, bumps))
            results = pool.imap(_frame_job, jobs)
        try:
            for frameset, dataset in results:
                writer.append(frameset)
                for cam, (rgb, depth) in dataset.items():
                    writer.write_dataset_frame(cam, frameset.index, rgb, depth)
                bar.update()
        finally:
            bar.close()
            if pool is not None:
                pool.terminate()
        writer.manifest["frames"] = {"first": 1, "count": frames}
        writer.close()
        writer.set_state("finalized")
    return MakeResult(out, frames, sequence, time.perf_counter() - t0)


def _write_static_truth(out: Path, world: SimWorld, scene: str) -> None:
    gt = out / "ground_truth"
    gt.mkdir(parents=True, exist_ok=True)
    cams = world.cameras
    sim_info = {"scene": scene, "sequence": world.sequence, "seed": world.seed, "frames": world.n_frames,
                "fps": world.fps, "depth_unit_m": GT_DEPTH_UNIT_M, "factory_error": world.factory_error,
                "world_frame": "metres; origin on the floor at the room centre; x along the 6.6 m width, "
                               "y along the 8.5 m length, z up",
                "note": "images are rendered through the true lenses and depth→colour (cameras.json); the "
                        "factory calibration the rig reports (session.json, cameras.json 'factory') is off by "
                        "the factory_error level; depth_model (scale, offset) is the per-unit depth bias "
                        "applied to measurements"}
    _dump(gt / "sim.json", sim_info)
    _dump(gt / "cameras.json", {"cameras": [{
        "name": c.info.name, "serial": c.info.serial,
        "color": c.truth.color.to_dict(), "depth": c.truth.depth.to_dict(),
        "depth_to_color": c.truth.depth_to_color.tolist(),
        "world_to_color": c.world_to_color.tolist(), "world_to_depth": c.world_to_depth.tolist(),
        "K_optimal": c.K_optimal_true.tolist(), "depth_model": c.depth_model.to_dict(),
        "factory": {**c.info.factory.to_dict(), "K_optimal": c.K_optimal.tolist()}} for c in cams]})
    opt = [Intrinsics(c.truth.color.width_px, c.truth.color.height_px, c.K_optimal_true, np.zeros(8)) for c in cams]
    write_camera_pose(gt, scene, [c.info.name for c in cams], [c.info.serial for c in cams],
                      [c.truth.color for c in cams], opt, np.stack([c.world_to_color for c in cams]))
    # The photogrammetry mesh: the static room in an arbitrary frame with arbitrary scale.
    rng = np.random.default_rng([world.seed, 99])
    scale = float(rng.uniform(0.3, 3.0))
    world_to_mesh = np.eye(4)
    world_to_mesh[:3, :3] = scale * Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    world_to_mesh[:3, 3] = rng.uniform(-10, 10, 3)
    write_obj(out / "photogrammetry" / scene / f"{scene}.obj", world.scene.static.transformed(world_to_mesh))
    _dump(gt / "photogrammetry.json", {"mesh_from_world": world_to_mesh.tolist(), "scale": scale,
                                       "mesh": f"photogrammetry/{scene}/{scene}.obj"})
    _dump(gt / "tags.json", {"family": "tag36h11", "tags": [{
        "id": t.id, "size_m": t.size_m, "corners_world": t.corners_world.tolist(),
        "corners_mesh": transform_points(world_to_mesh, t.corners_world).tolist()} for t in world.scene.tags],
        "corner_order": "as pupil-apriltags reports them"})
    if world.sequence != "capture":
        board = world.scene.boards[world.sequence]
        _dump(gt / "board.json", {"spec": board.spec, "pattern_size_m": list(board.pattern_size_m),
                                  "frame": "origin at the pattern's top-left corner, x right, y down, z into the board",
                                  "world_from_board": {str(i + 1): T.tolist() for i, T in
                                                       enumerate(world.board_world_from)}})


def _dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1) + "\n")
