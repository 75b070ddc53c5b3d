"""``station-align apriltag``: put the rig's world into the photogrammetry mesh's frame.

Tags are found twice — in the session (world frame, metres: :mod:`align.rig_tags`) and on the
mesh (mesh units: :mod:`align.mesh_tags`, or a ``--tags`` file) — and matched by id; RANSAC
over tags and Umeyama give the similarity (:mod:`align.similarity`), ICP of the rig's depth
against the mesh refines it (:mod:`align.icp`).

The mesh's scale is arbitrary, poses are in metres: the aligned world is the mesh frame in
metres, ``p_mesh = scale · p_world``. ``align.json`` holds the transform; the calibration is
rewritten with ``world_to_camera`` in that world, the SceneHub4D ``camera_pose`` files beside
it, the mesh scaled to metres (so it lines up with the extrinsics) and one overlay PNG per
camera: the mesh rendered from the camera blended over its colour frame.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from calibrate.camera import invert_pose, transform_points
from calibrate.calibration import CALIBRATION_NAME, read_calibration, write_calibration
from geometry.mesh import sample_surface
from geometry.obj import read_obj, scale_obj
from geometry.raycast import MeshRenderer

from .icp import IcpResult, icp_refine
from .mesh_tags import MeshTag, find_tags_in_mesh, read_tags_file
from .rig_tags import METHODS, CameraView, WorldTag, fuse_tags, observe_tags
from .similarity import AlignError, Similarity, collinearity, ransac_tags, tag_residuals_m
from .tags import DetectorConfig, family_size

__all__ = ["AlignConfig", "AlignResult", "session_views", "align_session", "write_alignment", "AlignError"]

ALIGN_NAME = "align.json"


@dataclass(frozen=True)
class AlignConfig:
    """Every knob of the alignment; written to align.json."""
    corners: str = "rays"
    """World tag corners from 'depth' (registered depth plane), 'pnp' (tag size), 'both' (their
    median; PnP alone where a tag is beyond the depth camera's range), or 'rays' (triangulated
    from every camera that saw the tag; 'both' for a tag one camera saw). Measured on the
    synthetic scene (docs/accuracy.md, "Alignment"): depth alone misses the far tags, and
    triangulation is ~10× more precise than one camera's range to a far tag."""
    tag_size_m: float | None = None
    with_scale: bool = True
    icp: bool = True
    frames: int = 8
    """Frames per camera, evenly spread over the session (tags are static: more frames average
    the depth noise and survive people walking past)."""
    depth_bias: bool = True
    """Remove the calibration's per-camera depth bias (when it has one) before using depth."""
    inlier_m: float = 0.05
    icp_max_distance_m: float = 0.05
    icp_voxel_m: float = 0.02
    icp_max_range_m: float = 4.0
    """Depth beyond this stays out of ICP: its noise grows with the square of the distance (the
    Kinect's NFOV mode is specified to 3.86 m)."""
    icp_samples: int = 400_000
    icp_max_tag_growth: float = 1.5
    """ICP is kept only if the tags' RMS residual after it is at most this × before (+ 5 mm when
    the fit has tags one camera placed)."""
    detector: DetectorConfig = field(default_factory=DetectorConfig)

    def __post_init__(self):
        if self.corners not in METHODS:
            raise ValueError(f"corners must be one of {METHODS}, got {self.corners!r}")
        if self.corners in ("pnp", "both") and self.tag_size_m is None:
            raise ValueError(f"corners from {self.corners!r} need the tag size (--tag-size M, the printed "
                             "black square's side in metres)")
        if self.tag_size_m is not None and not self.tag_size_m > 0:
            raise ValueError(f"tag size must be positive, got {self.tag_size_m}")
        if self.frames < 1:
            raise ValueError(f"frames must be ≥ 1, got {self.frames}")


@dataclass
class AlignResult:
    """``world_to_mesh``: the final similarity (calibration world, metres → mesh units);
    ``from_tags``: before ICP. Residuals per tag in mm (worst corner, metres of the world)."""
    world_to_mesh: Similarity
    from_tags: Similarity
    inliers: list[int]
    residuals_tags_mm: dict[int, float]
    residuals_final_mm: dict[int, float]
    world_tags: dict[int, WorldTag]
    mesh_tags: dict[int, MeshTag]
    unmatched_world: list[int]
    unmatched_mesh: list[int]
    icp: IcpResult | None
    timing_s: dict[str, float]
    config: AlignConfig
    checks: list[int] = field(default_factory=list)
    """Tags left out of the fit as less certain than the triangulated ones (see :func:`_fit_ids`);
    their residuals check it."""


def session_views(session, calibration, *, frames: int, depth_bias: bool = True) -> list[CameraView]:
    """``frames`` evenly spread camera-frames of every camera, as the tag stage reads them."""
    from calibrate.depth_bias import apply_depth_bias, calibration_depth_bias
    from capture.session import depth_relpath
    Ks = session.rgbd_intrinsics()
    biases = calibration_depth_bias(calibration) if depth_bias else {}
    views = []
    for cam in session.camera_names:
        numbers = session.camera_frames(cam)
        if not numbers:
            continue
        pick = sorted({numbers[int(round(k))] for k in np.linspace(0, len(numbers) - 1, min(frames, len(numbers)))})
        bias = biases.get(cam)
        for n in pick:
            grey = cv2.cvtColor(session.read_rgb(cam, n), cv2.COLOR_BGR2GRAY)
            # No depth PNG makes a colour-only view; one that is there but broken is an error.
            has_depth = (session.root / depth_relpath(cam, n)).is_file()
            depth = session.read_depth(cam, n) if has_depth else None
            if depth is not None and bias is not None:
                depth = apply_depth_bias(depth, *bias)
            views.append(CameraView(cam, n, grey, depth, Ks[cam]))
    return views


def _match_points(world: dict[int, WorldTag], mesh: dict[int, MeshTag]) -> tuple[dict, dict]:
    src, dst = {}, {}
    for i in sorted(set(world) & set(mesh)):
        if mesh[i].corners is not None:
            src[i], dst[i] = world[i].corners, mesh[i].corners
        else:
            src[i], dst[i] = world[i].center[None], mesh[i].center[None]
    return src, dst


def _fit_ids(world: dict[int, WorldTag], src: dict) -> list[int]:
    """The tags the similarity is fitted to: the triangulated ones when three or more, not on one
    line, were. A tag one camera saw has its range from its apparent size, about ten times less
    certain (module docstring of :mod:`align.rig_tags`): in the fit it would only add its noise."""
    rays = [i for i in src if world[i].reprojection_px]
    if len(rays) >= 3 and collinearity(np.array([world[i].center for i in rays])) >= 0.05:
        return rays
    return sorted(src)


def _residuals_mm(sim: Similarity, src: dict, dst: dict) -> dict[int, float]:
    return {i: r * 1e3 for i, r in tag_residuals_m(sim, src, dst).items()}


def _rms(res: dict[int, float], ids) -> float:
    return float(np.sqrt(np.mean([res[i] ** 2 for i in ids])))


def _cloud(views: list[CameraView], poses: dict[str, np.ndarray], *, max_range_m: float, step: int = 3) -> np.ndarray:
    """World points (metres) of the first view of each camera with depth, every ``step`` px,
    no farther than ``max_range_m`` (depth noise grows with the square of the distance)."""
    pts, done = [], set()
    for v in views:
        if v.depth_mm is None or v.camera in done:
            continue
        done.add(v.camera)
        d = v.depth_mm[::step, ::step].astype(np.float64) * 1e-3
        vv, uu = np.nonzero(d > 0)
        z = d[vv, uu]
        near = z <= max_range_m
        z, uu, vv = z[near], uu[near], vv[near]
        u, w = uu * step, vv * step
        X = np.stack([(u - v.K[0, 2]) / v.K[0, 0] * z, (w - v.K[1, 2]) / v.K[1, 1] * z, z], 1)
        pts.append(transform_points(invert_pose(poses[v.camera]), X))
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def align_session(session_path, mesh_path, calibration, *, tags_file=None, config: AlignConfig | None = None,
                  progress=None) -> AlignResult:
    """Align a session's calibrated rig to a textured mesh (see the module's docstring).

    ``calibration``: a calibration.json path or dict with every session camera's
    ``world_to_camera``. ``progress(stage, done, total)`` is called as work goes on.
    """
    from capture.session import open_session
    cfg = config or AlignConfig()
    timing: dict[str, float] = {}
    say = progress or (lambda *a: None)
    session = open_session(session_path)
    cal = read_calibration(calibration)
    poses = cal.require_poses()
    missing = [c for c in session.camera_names if c not in poses]
    if missing:
        raise ValueError(f"{cal.where}: no pose for camera(s) {missing} of {session.root}")

    t = time.perf_counter()
    mesh = read_obj(mesh_path)
    renderer = MeshRenderer(mesh)
    if tags_file is not None:
        mesh_tags = read_tags_file(tags_file, cfg.detector.family)
    else:
        mesh_tags = find_tags_in_mesh(renderer, cfg.detector, progress=lambda d, n: say("mesh tags", d, n))
        if not mesh_tags:
            raise AlignError(f"{mesh_path}: no {cfg.detector.family} tags found on the mesh's texture; "
                             "give their positions with --tags")
    timing["mesh_tags"] = time.perf_counter() - t

    t = time.perf_counter()
    views = session_views(session, cal, frames=cfg.frames, depth_bias=cfg.depth_bias)
    n_codes = family_size(cfg.detector.family)
    obs = observe_tags(views, cfg.detector, tag_size_m=cfg.tag_size_m,
                       progress=lambda d, n: say("session tags", d, n))
    world_tags = fuse_tags(obs, {c: poses[c] for c in session.camera_names}, method=cfg.corners,
                           intrinsics={v.camera: v.K for v in views})
    timing["session_tags"] = time.perf_counter() - t
    if not world_tags:
        raise AlignError(f"{session.root}: no {cfg.detector.family} tags seen by any camera "
                         f"in {len(views)} camera-frames")

    unmatched_world = sorted(set(world_tags) - set(mesh_tags))
    unmatched_mesh = sorted(set(mesh_tags) - set(world_tags))
    src, dst = _match_points(world_tags, mesh_tags)
    if len(src) < 3:
        where = "the --tags file" if tags_file is not None else "the mesh"
        raise AlignError(f"only {len(src)} tag(s) are both in the session and on {where}: session ids "
                         f"{sorted(world_tags)}, {where} ids {sorted(mesh_tags)} (ids must be < {n_codes}); "
                         "at least 3 are needed")
    t = time.perf_counter()
    fit = _fit_ids(world_tags, src)
    sim, inliers, _ = ransac_tags({i: src[i] for i in fit}, {i: dst[i] for i in fit}, with_scale=cfg.with_scale,
                                  inlier_m=cfg.inlier_m)
    timing["similarity"] = time.perf_counter() - t
    final, icp = sim, None
    if cfg.icp:
        t = time.perf_counter()
        target, normals = sample_surface(mesh.vertices / sim.scale, mesh.triangles, cfg.icp_samples)
        cloud = sim.apply(_cloud(views, poses, max_range_m=cfg.icp_max_range_m)) / sim.scale
        if len(cloud):
            icp = icp_refine(cloud, target, normals, voxel_m=cfg.icp_voxel_m,
                             max_distance_m=cfg.icp_max_distance_m)
            refined = sim.then_rigid(icp.transform)
            # The tags are an independent check: ICP on a view dominated by one plane (the
            # floor) can slide along it, and then it moves the tags off their mesh positions.
            before = _rms(_residuals_mm(sim, src, dst), inliers)
            after = _rms(_residuals_mm(refined, src, dst), inliers)
            # Tags one camera placed carry their own few mm of noise, so ICP gets that much
            # slack; triangulated ones do not, and then they judge ICP's depth (noise, bias,
            # the mesh's facets) by their growth alone.
            slack_mm = 0.0 if all(world_tags[i].reprojection_px for i in fit) else 5.0
            icp.accepted = after <= cfg.icp_max_tag_growth * before + slack_mm
            if icp.accepted:
                final = refined
            else:
                why = ("the triangulated tags pin the pose better than the depth does" if slack_mm == 0
                       else "the depth does not constrain the pose")
                icp.note = f"rejected: it would move the tags to {after:.1f} mm RMS from {before:.1f} mm ({why}; see --no-icp)"
        timing["icp"] = time.perf_counter() - t
    return AlignResult(final, sim, inliers, _residuals_mm(sim, src, dst), _residuals_mm(final, src, dst),
                       world_tags, mesh_tags, unmatched_world, unmatched_mesh, icp, timing, cfg,
                       sorted(set(src) - set(fit)))


# --------------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------------

def old_world_to_world(sim: Similarity) -> np.ndarray:
    """Rigid 4×4 from the calibration's world to the aligned one (the mesh frame in metres)."""
    T = np.eye(4)
    T[:3, :3] = sim.R
    T[:3, 3] = sim.t / sim.scale
    return T


def _overlay(renderer: MeshRenderer, sim: Similarity, world_to_camera: np.ndarray, K: np.ndarray,
             photo: np.ndarray, width_px: int = 960) -> np.ndarray:
    """The mesh seen by the camera, half over its photo."""
    h0, w0 = photo.shape[:2]
    f = width_px / w0
    h = int(round(h0 * f))
    Ks = K.copy()
    Ks[:2] *= f
    Ks[0, 2] += (f - 1) / 2          # pixel centres stay at integer coordinates when scaling
    Ks[1, 2] += (f - 1) / 2
    # A camera scaled with the mesh sees the same image: pose in mesh units is R_c Rᵀ, s t_c − R_c Rᵀ t.
    Rc, tc = world_to_camera[:3, :3], world_to_camera[:3, 3]
    T = np.eye(4)
    T[:3, :3] = Rc @ sim.R.T
    T[:3, 3] = sim.scale * tc - T[:3, :3] @ sim.t
    r = renderer.render(Ks, T, width_px, h)
    small = cv2.resize(photo, (width_px, h), interpolation=cv2.INTER_AREA)
    hit = (r.triangle >= 0)[..., None]
    return np.where(hit, cv2.addWeighted(small, 0.5, r.image, 0.5, 0), small)


def _residual_plot(result: AlignResult) -> np.ndarray:
    from calibrate.plots import PALETTE
    ids = sorted(result.residuals_tags_mm)
    w, h, pad = max(480, 70 * len(ids) + 120), 360, 60
    img = np.full((h, w, 3), 255, np.uint8)
    top = max([*result.residuals_tags_mm.values(), *result.residuals_final_mm.values(), 1.0])
    scale = (h - 2 * pad) / top
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, "per-tag residual (mm, worst corner): tags only | after ICP", (10, 22), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for k, i in enumerate(ids):
        x = pad + 70 * k
        for j, (vals, col) in enumerate(((result.residuals_tags_mm, PALETTE[0]), (result.residuals_final_mm, PALETTE[1]))):
            v = vals[i]
            cv2.rectangle(img, (x + 24 * j, h - pad), (x + 24 * j + 20, h - pad - int(v * scale)), col, -1)
        mark = "" if i in result.inliers else "*"
        cv2.putText(img, f"{i}{mark}", (x, h - pad + 18), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (pad - 10, h - pad), (w - 10, h - pad), (0, 0, 0), 1)
    cv2.putText(img, f"{top:.1f} mm", (5, pad), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "* outlier, not used", (10, h - 12), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _json_sim(s: Similarity) -> dict:
    return {"matrix": s.matrix.tolist(), "scale": s.scale, "R": s.R.tolist(), "t": s.t.tolist()}


def write_alignment(result: AlignResult, out_dir, *, session_path, mesh_path, calibration,
                    overlays: bool = True) -> dict[str, Path | list]:
    """Write align.json, calibration.json (world = mesh frame, metres), camera_pose/, the mesh
    in metres (``mesh/<name>.obj``) and ``overlay_<cam>.png``, ``residuals.png``."""
    from capture.session import open_session, write_camera_pose
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = result.world_to_mesh
    cal = read_calibration(calibration)
    where = cal.where
    old_to_new = old_world_to_world(sim)
    new_to_old = invert_pose(old_to_new)
    cams = [c.with_pose(c.world_to_camera @ new_to_old) for c in cal.cameras]
    mesh_path = Path(mesh_path)
    metric = out / "mesh" / mesh_path.name
    scale_obj(mesh_path, metric, 1.0 / sim.scale)
    align_doc = {
        "format": "station-align", "format_version": 1, "session": str(session_path), "mesh": str(mesh_path),
        "calibration_in": where, "mesh_metric": str(metric),
        "world": "the mesh's frame in metres: p_mesh = scale · p_world",
        "mesh_from_old_world": _json_sim(sim), "from_tags": _json_sim(result.from_tags),
        "world_from_old_world": old_to_new.tolist(), "scale_mesh_units_per_m": sim.scale,
        "tags": [{"id": i, "inlier": i in result.inliers, "check": i in result.checks,
                  "cameras": result.world_tags[i].cameras,
                  "reprojection_px": result.world_tags[i].reprojection_px,
                  "dropped_cameras": result.world_tags[i].dropped_cameras,
                  "camera_spread_mm": result.world_tags[i].spread_mm,
                  "observations": result.world_tags[i].n_observations,
                  "residual_mm_tags": result.residuals_tags_mm[i], "residual_mm_final": result.residuals_final_mm[i],
                  "corners_world_m": result.world_tags[i].corners.tolist(),
                  "corners_mesh": (result.mesh_tags[i].points()).tolist()}
                 for i in sorted(result.residuals_tags_mm)],
        "unmatched": {"session_only": result.unmatched_world, "mesh_only": result.unmatched_mesh},
        "icp": None if result.icp is None else {
            "rotation_deg": result.icp.rotation_deg, "translation_mm": result.icp.translation_mm,
            "fitness": result.icp.fitness, "inlier_rmse_mm": result.icp.inlier_rmse_mm,
            "accepted": result.icp.accepted, "note": result.icp.note, "points": result.icp.n_source, "mesh_samples": result.icp.n_target, "time_s": result.icp.time_s},
        "timing_s": result.timing_s,
        "config": {**{k: v for k, v in asdict(result.config).items() if k != "detector"},
                   "detector": asdict(result.config.detector)},
    }
    _write_json(out / ALIGN_NAME, align_doc)
    cal = replace(cal, cameras=tuple(cams), metadata={
        **cal.metadata, "world": f"mesh {mesh_path.name} (metres; p_mesh = {sim.scale:.9g} · p_world)",
        "alignment": {"align": str(out / ALIGN_NAME), "mesh_metric": str(metric)}})
    written: dict = {"align": out / ALIGN_NAME, "calibration": write_calibration(out / CALIBRATION_NAME, cal),
                     "mesh": metric, "overlays": []}
    names = cal.names
    if all(n.startswith("cam") and n[3:].isdigit() for n in names):
        written["camera_pose"] = write_camera_pose(out, "aligned", names, [c.serial or c.name for c in cams],
                                                   [c.color for c in cams], [c.optimal for c in cams],
                                                   np.array([c.world_to_camera for c in cams]))
    cv2.imwrite(str(out / "residuals.png"), _residual_plot(result))
    written["plot"] = out / "residuals.png"
    if overlays:
        session = open_session(session_path)
        renderer = MeshRenderer(read_obj(mesh_path))
        old = {c.name: c.world_to_camera @ old_to_new for c in cams}
        Ks = session.rgbd_intrinsics()
        for cam in session.camera_names:
            frames = session.camera_frames(cam)
            if not frames:
                continue
            img = _overlay(renderer, sim, old[cam], Ks[cam], session.read_rgb(cam, frames[0]))
            p = out / f"overlay_{cam}.png"
            cv2.imwrite(str(p), img)
            written["overlays"].append(p)
    return written


def _write_json(path: Path, doc) -> None:
    from capture._io import _atomic_write_bytes
    _atomic_write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode("utf-8"), fsync=False)


def format_result(result: AlignResult) -> str:
    s = result.world_to_mesh
    lines = [f"scale {s.scale:.6f} mesh units per metre; {len(result.inliers)} tags used "
             f"({', '.join(map(str, result.inliers))})"]
    if result.unmatched_world or result.unmatched_mesh:
        lines.append(f"unmatched: session only {result.unmatched_world}, mesh only {result.unmatched_mesh}")
    lines.append("tag  cameras  residual mm: tags  final")
    for i in sorted(result.residuals_tags_mm):
        flag = "  (check: one camera)" if i in result.checks else "" if i in result.inliers else "  (outlier)"
        lines.append(f"{i:3d}  {len(result.world_tags[i].cameras):7d}  {result.residuals_tags_mm[i]:16.2f}  "
                     f"{result.residuals_final_mm[i]:5.2f}{flag}")
    if result.icp is not None and not result.icp.accepted:
        lines.append(f"ICP {result.icp.note}")
    elif result.icp is not None:
        lines.append(f"ICP moved the alignment by {result.icp.rotation_deg:.3f}° / {result.icp.translation_mm:.1f} mm "
                     f"(fitness {result.icp.fitness:.2f}, inlier RMS {result.icp.inlier_rmse_mm:.1f} mm, "
                     f"{result.icp.time_s:.1f} s)")
    return "\n".join(lines)
