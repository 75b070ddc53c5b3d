"""What ``station-calibrate rig`` does (:func:`run_rig`): the board detected in a session's or
image folders' views, the rig calibrated and written; :func:`format_run` is what the command
prints (:func:`calibrate.cli.rig_command` prints it). Nothing here prints: progress lines go to
the ``say`` callback."""
from __future__ import annotations

import json
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibrate.camera import Intrinsics

from .pipeline import calibrate_rig, single_view_frame
from .pnp import board_point_lookup
from .records import Observations, RigCalibration, RigConfig
from .writer import write_calibration


_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def observations_from_images(images: Mapping[str, Mapping[Hashable, np.ndarray]], board, *,
                             detect: Callable | None = None) -> Observations:
    """Detect the board in every image: camera → frame → image (BGR or grey) becomes
    camera → frame → (ids, corners). Images with no corners are left out."""
    if detect is None:
        from calibrate.targets import detect
    obs: dict = {}
    for cam, frames in images.items():
        obs[cam] = {}
        for f, img in frames.items():
            d = detect(board, img)
            if d is not None and len(d.ids):
                obs[cam][f] = (np.asarray(d.ids).ravel(), np.asarray(d.corners, np.float64).reshape(-1, 2))
    return obs


def load_intrinsics_json(path) -> Intrinsics:
    """Intrinsics from ``station-calibrate intrinsics`` output (``image_size``, ``K``, ``dist``)
    or a ``calibration.json`` camera entry."""
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from None
    try:
        w, h = (int(v) for v in d["image_size"])
        return Intrinsics(w, h, np.asarray(d["K"], np.float64), np.asarray(d["dist"], np.float64))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: needs image_size [w, h], K (3×3) and dist ({e})") from None


def initial_intrinsics(observations: Mapping[Hashable, tuple[np.ndarray, np.ndarray]], board,
                       image_size: tuple[int, int], name: str = "camera", board_spec: str | None = None, *,
                       say: Callable[[str], None] | None = None) -> Intrinsics:
    """A starting lens from one camera's views when none is given: the intrinsics stage
    (:func:`calibrate.intrinsics.calibrate_intrinsics`: Zhang, model chosen by held-out error);
    the joint refinement then refines fx, fy, cx, cy, k1, k2, k3. The intrinsics stage's
    warnings go to ``say``."""
    from calibrate.intrinsics import View, calibrate_intrinsics

    lookup = board_point_lookup(board)
    views = [View(str(f), lookup(ids), corners) for f, (ids, corners) in observations.items()]
    try:
        res = calibrate_intrinsics(views, tuple(int(v) for v in image_size), board=board_spec)
    except ValueError as e:
        raise ValueError(f"{name}: intrinsics from the rig images failed ({e}); pass --intrinsics "
                         f"{name}=intr.json from station-calibrate intrinsics") from None
    for w in res.warnings:
        (say or _quiet)(f"{name}: intrinsics: {w}")
    return Intrinsics(int(image_size[0]), int(image_size[1]), res.K, np.asarray(res.dist).ravel())


def _parse_pairs(items, what: str) -> dict[str, str]:
    out = {}
    for it in items or []:
        if "=" not in it:
            raise ValueError(f"{what}: expected NAME=PATH, got {it!r}")
        k, v = it.split("=", 1)
        if not k or k in out:
            raise ValueError(f"{what}: camera name {k!r} is empty or given twice")
        out[k] = v
    return out


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: unreadable image")
    return img


def _images_from_dirs(dirs: dict[str, str]) -> tuple[dict, dict]:
    """camera → {file stem: lazily read image}, camera → image size."""
    images, sizes = {}, {}
    for cam, d in dirs.items():
        root = Path(d)
        if not root.is_dir():
            raise ValueError(f"{cam}: {root} is not a directory")
        files = sorted(p for p in root.iterdir() if p.suffix.lower() in _IMAGE_EXT)
        if not files:
            raise ValueError(f"{cam}: no images ({', '.join(_IMAGE_EXT)}) in {root}")
        images[cam] = {p.stem: p for p in files}
        first = _read_image(files[0])
        sizes[cam] = (first.shape[1], first.shape[0])
    return images, sizes


def _detect_each(board, loaders: Mapping, size: tuple[int, int], cam: str, what: str, *,
                 say: Callable[[str], None] | None = None) -> dict:
    """frame → (ids, corners) where the board is found in ``loaders``' images (frame → a
    function reading the image, or returning None for a frame without one); how many, to ``say``."""
    found = {}
    for f, load in loaders.items():
        img = load()
        if img is None:
            continue
        if (img.shape[1], img.shape[0]) != tuple(size):
            raise ValueError(f"{cam} frame {f}: image is {img.shape[1]}×{img.shape[0]} px, the camera's "
                             f"others {size[0]}×{size[1]}")
        from calibrate.targets import detect
        d = detect(board, img)
        if d is not None and len(d.ids):
            found[f] = (np.asarray(d.ids).ravel(), np.asarray(d.corners, np.float64).reshape(-1, 2))
    (say or _quiet)(f"{cam}: board found in {len(found)} of {len(loaders)} {what}")
    return found


def _board_spec(given: str | None, ses) -> str:
    """The board of a take: as given, else the one session ``ses`` recorded (a calibration take
    records it in its capture settings)."""
    if given:
        return given
    if ses is not None:
        spec = ((ses.manifest or {}).get("capture") or {}).get("calibration_board")
        if spec:
            return spec
        raise ValueError(f"{ses.root}: the session does not record its calibration board; give --board")
    raise ValueError("--board is needed: image folders do not say which board they show")


@dataclass
class RigRun:
    """What :func:`run_rig` made: the calibration, the files written (see
    :func:`~calibrate.rig.write_calibration`) and, for a session, each camera's depth calibration
    (raw depth) and depth bias."""
    result: RigCalibration
    written: dict
    depth_calibration: dict | None = None
    depth_bias: dict | None = None


def _quiet(line: str) -> None:
    pass


def run_rig(images: Sequence[str], out, *, board_spec: str | None = None, intrinsics: Sequence[str] | None = None,
            views: Sequence[str] | None = None, scene: str | None = None, refine_intrinsics: bool | None = None,
            session=None, say: Callable[[str], None] | None = None) -> RigRun:
    """``station-calibrate rig``'s work: ``images`` (NAME=DIR …, or one session directory),
    ``board_spec`` (default: the session's recorded board), ``intrinsics`` (NAME=intr.json …),
    ``views`` (NAME=DIR of single-camera views), written into ``out``; ``scene`` names the
    SceneHub4D files (default "calibration"); ``refine_intrinsics`` True/False/None (per camera).
    Progress lines (board found in how many images, intrinsics warnings) go to ``say``."""
    from calibrate.targets import parse_board

    items = list(images or [])
    session_dir = session
    if session_dir is None and len(items) == 1 and "=" not in items[0]:
        session_dir = items[0]
    ses = None
    if session_dir is not None:
        from capture.session import open_session
        ses = open_session(session_dir)
    board_spec = _board_spec(board_spec, ses)
    board = parse_board(board_spec)
    serials: dict[str, str] = {}
    given = {k: load_intrinsics_json(v) for k, v in _parse_pairs(intrinsics, "--intrinsics").items()}
    known: dict[str, Intrinsics] = {}
    if ses is not None:
        loaders, sizes = {}, {}
        raw = ses.has_spool
        for cam in ses.camera_names:
            sc = ses.cameras[cam]
            serials[cam] = sc.serial
            if raw:
                frames = [n for n in ses.spool_frames(cam)]

                def load(n, cam=cam):
                    color, _ = ses.read_spool(cam, n)
                    if color is None:
                        return None
                    if isinstance(color, bytes):
                        color = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR)
                    return color
                known[cam] = sc.intrinsics
            else:
                frames = ses.camera_frames(cam)

                def load(n, cam=cam):
                    return ses.read_rgb(cam, n)
                # rgbd/ images are undistorted at the optimal camera: no distortion to refine
                known[cam] = Intrinsics(*sc.optimal.size, sc.optimal.K, np.zeros(0))
            loaders[cam] = {n: (lambda n=n, load=load: load(n)) for n in frames}
            sizes[cam] = known[cam].size
        source = f"session {ses.root} ({'spool: raw colour' if raw else 'rgbd: undistorted colour'})"
    else:
        dirs = _parse_pairs(items, "--images")
        if len(dirs) < 2:
            raise ValueError("--images needs at least two NAME=DIR entries (or one session directory)")
        paths, sizes = _images_from_dirs(dirs)
        loaders = {cam: {f: (lambda p=p: _read_image(p)) for f, p in files.items()} for cam, files in paths.items()}
        source = "images " + " ".join(f"{c}={d}" for c, d in dirs.items())
    if view_dirs_given := _parse_pairs(views, "--views"):
        source += "; single views " + " ".join(f"{c}={d}" for c, d in view_dirs_given.items())
    unknown = sorted(set(given) - set(loaders))
    if unknown:
        raise ValueError(f"--intrinsics names camera(s) {unknown} that have no images (cameras: {list(loaders)})")
    view_dirs = _parse_pairs(views, "--views")
    unknown = sorted(set(view_dirs) - set(loaders))
    if unknown:
        raise ValueError(f"--views names camera(s) {unknown} that have no rig images (cameras: {list(loaders)})")
    view_paths, view_sizes = _images_from_dirs(view_dirs) if view_dirs else ({}, {})
    for cam, size in view_sizes.items():
        if tuple(size) != tuple(sizes[cam]):
            raise ValueError(f"{cam}: --views images are {size[0]}×{size[1]} px, its rig images "
                             f"{sizes[cam][0]}×{sizes[cam][1]}")

    obs = {cam: _detect_each(board, frames, sizes[cam], cam, "images", say=say) for cam, frames in loaders.items()}
    single = {cam: _detect_each(board, {f: (lambda p=p: _read_image(p)) for f, p in files.items()}, sizes[cam], cam,
                                "single views", say=say) for cam, files in view_paths.items()}

    intr = {}
    for cam in obs:
        if cam in given:
            i = given[cam]
            if i.size != tuple(sizes[cam]):
                raise ValueError(f"{cam}: intrinsics are for {i.size[0]}×{i.size[1]} px but the images are "
                                 f"{sizes[cam][0]}×{sizes[cam][1]}")
            intr[cam] = i
        elif cam in known:
            intr[cam] = known[cam]
        else:
            # every view of the camera, close ones included, for the starting lens
            both = dict(obs[cam])
            both.update({single_view_frame(cam, f): v for f, v in single.get(cam, {}).items()})
            intr[cam] = initial_intrinsics(both, board, sizes[cam], cam, board_spec, say=say)
    result = calibrate_rig(obs, intr, board, config=RigConfig(refine_intrinsics=refine_intrinsics),
                           views=single or None)
    biases, depth_cal = None, None
    if ses is not None:
        from calibrate.depth_bias import session_depth_bias
        if raw:
            # the spool's raw depth (and IR) give the depth lens, depth→colour and a bias measured
            # in the depth camera's own geometry
            from calibrate.depth_rig import session_depth_calibration
            depth_cal = session_depth_calibration(ses, result, board, obs)
            biases = {cam: d.depth_bias() for cam, d in depth_cal.items() if d.n_plane_views}
            if set(biases) != set(result.names):      # no raw depth: the registered rgbd/ depth, if any
                biases = {**session_depth_bias(ses, result, board.object_points()), **biases}
        else:
            biases = session_depth_bias(ses, result, board.object_points())
    written = write_calibration(result, out, serials=serials or None, board_spec=board_spec,
                                scene=scene or "calibration", source=source,
                                depth_bias=biases, depth_calibration=depth_cal)
    return RigRun(result, written, depth_cal, biases)


def format_run(run: RigRun) -> str:
    """What ``station-calibrate rig`` prints when done: the summary, the depth side, the file."""
    from calibrate.depth_bias import format_depth_bias
    from calibrate.depth_rig import format_session_depth
    lines = [format_summary(run.result)]
    if run.depth_calibration:
        lines.append(format_session_depth(run.depth_calibration))
    if run.depth_bias:
        lines.append(format_depth_bias(run.depth_bias))
    lines.append(f"wrote {run.written['calibration']}")
    return "\n".join(lines)


def format_summary(result: RigCalibration) -> str:
    """A short table: per camera views, RMS, pose σ; pairs; loop closure."""
    lines = [f"rig RMS {result.rms_px:.3f} px, world = {result.world}",
             f"{'camera':8} {'views':>5} {'rms px':>7} {'σ rot °':>8} {'σ ctr mm':>9} {'fx':>9} {'intr':>6}"]
    for c in result.cameras:
        lines.append(f"{c.name:8} {c.n_views:5d} {c.rms_px:7.3f} {c.rotation_std_deg:8.4f} {c.translation_std_mm:9.2f} "
                     f"{c.K[0, 0]:9.2f} {'refined' if c.intrinsics_refined else 'given':>6}")
    for p in result.pairs:
        lines.append(f"pair {p.a}–{p.b}: {p.n_frames} frames, {p.rms_px:.3f} px{' (tree)' if p.in_tree else ''}")
    for u in result.unlinked_pairs:
        lines.append(f"pair {u['a']}–{u['b']}: {u['n_frames']} co-visible frames, not estimated")
    if result.loop_closures:
        lines.append(f"loop closure: {result.loop_closure_rotation_deg:.4f}° / {result.loop_closure_translation_mm:.2f} mm "
                     f"(worst of {len(result.loop_closures)} cycles)")
    else:
        lines.append("loop closure: no cycle among the pairs")
    return "\n".join(lines)
