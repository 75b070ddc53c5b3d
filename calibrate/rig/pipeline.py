"""The whole rig calibration, :func:`calibrate_rig`: per-view poses, pairs, the pose tree, the
joint bundle adjustment and its diagnostics."""
from __future__ import annotations

from collections.abc import Hashable, Mapping

import cv2
import numpy as np

from calibrate.camera import Intrinsics, dist8, invert_pose, project

from .bundle import (_Bundle, _camera_covariance, _camera_covariance_sandwich, _fixed_camera, _pose_std,
                     _select_rational, _solve, _view_noise)
from .pairs import _Data, _estimate_pairs, _loop_closures, _pair_estimate, _pose_tree
from .pnp import _View, _rvec_tvec, _view_pose, board_point_lookup, pose_from_rvec_tvec
from .records import Observations, RigCalibration, RigCamera, RigConfig, RigPair, ViewError, _free_distortion


#: k2 and k3 act mostly where a take's corners seldom go, the image's edge: a camera whose
#: refined lens moves the edge by more than this from the given lens (beyond the few px a
#: factory lens is off there) is refitted with k1 alone. On the demo's take (corners within
#: 56–73 % of the half-diagonal) k1–k3 left two lenses 6.8 and 12.4 px off at the corners,
#: where the alignment's wall tags are, k1 alone ≤ 1.4 px, with the same poses.
EDGE_GUARD_PX = 4.0


def _edge_shift_px(intr_row: np.ndarray, given_dist: np.ndarray, size: tuple[int, int]) -> float:
    """Largest move of the image border's pixels between the given and the refined distortion
    (the refined camera matrix for both)."""
    w, h = size
    t = np.linspace(0, 1, 25)
    border = np.concatenate([np.c_[t * (w - 1), np.zeros_like(t)], np.c_[t * (w - 1), np.full_like(t, h - 1)],
                             np.c_[np.zeros_like(t), t * (h - 1)], np.c_[np.full_like(t, w - 1), t * (h - 1)]])
    fx, fy, cx, cy = intr_row[:4]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    xy = cv2.undistortPoints(border.reshape(-1, 1, 2), K, given_dist, criteria=(3, 50, 1e-10)).reshape(-1, 2)
    moved = project(np.c_[xy, np.ones(len(xy))], K, intr_row[4:])
    return float(np.max(np.linalg.norm(moved - border, axis=1)))


def _edge_guard(bundle: "_Bundle", x: np.ndarray, info: dict, cfg: RigConfig, intr_given: np.ndarray,
                intr_in, names) -> tuple["_Bundle", np.ndarray, dict, dict]:
    """Refit with k1 alone the cameras whose k2/k3 moved the image edge by > EDGE_GUARD_PX."""
    cam_poses, frame_poses, intr_ref = bundle.unpack(x)
    report, guard = {}, []
    for k in range(bundle.C):
        if not (bundle.intr_idx[k, 5] >= 0 or bundle.intr_idx[k, 8] >= 0):      # k2 / k3 not refined
            continue
        shift = _edge_shift_px(intr_ref[k], intr_given[k, 4:], intr_in[k].size)
        report[names[k]] = {"edge_shift_px": shift, "k2_k3_dropped": shift > EDGE_GUARD_PX}
        if shift > EDGE_GUARD_PX:
            guard.append(k)
    if not guard:
        return bundle, x, info, report
    free = [[i for i in range(8) if bundle.intr_idx[k, 4 + i] >= 0 and not (k in guard and i in (1, 4))]
            for k in range(bundle.C)]
    intr_start = intr_ref.copy()
    intr_start[guard] = intr_given[guard]          # the given lens, k1 refined again from there
    refine = [bool(np.any(bundle.intr_idx[k] >= 0)) for k in range(bundle.C)]
    b = _Bundle(bundle.c, bundle.f, bundle.X, bundle.uv, cam_poses, frame_poses, intr_start,
                fixed_camera=_fixed_camera(bundle), refine=refine, free_dist=free, weight=bundle.weight)
    x2, info2 = _solve(b, cfg)
    return b, x2, info2, report


def _check_inputs(observations: Observations, intrinsics) -> tuple[list[str], list[Intrinsics]]:
    if not isinstance(observations, Mapping) or not observations:
        raise ValueError("observations must map camera name → {frame: (ids, corners_px)} for at least two cameras")
    names = [str(n) for n in observations]
    if len(names) < 2:
        raise ValueError(f"a rig needs at least two cameras, got {names}")
    if isinstance(intrinsics, Mapping):
        missing = [n for n in names if n not in intrinsics]
        if missing:
            raise ValueError(f"no intrinsics for camera(s) {', '.join(missing)}")
        intr = [intrinsics[n] for n in names]
    else:
        intr = list(intrinsics)
        if len(intr) != len(names):
            raise ValueError(f"{len(intr)} intrinsics for {len(names)} cameras")
    out = []
    for n, i in zip(names, intr):
        if not isinstance(i, Intrinsics):
            K, dist, size = i
            i = Intrinsics(int(size[0]), int(size[1]), np.asarray(K), np.asarray(dist))
        out.append(i)
    return names, out


def single_view_frame(camera: str, frame: Hashable) -> str:
    """The board-instant id a single-camera view gets in the joint problem (never a rig frame's)."""
    return f"single/{camera}/{frame}"


def _merge_views(observations: Observations, views: Observations | None) -> Observations:
    if not views:
        return observations
    unknown = [c for c in views if c not in observations]
    if unknown:
        raise ValueError(f"single-camera views for camera(s) {unknown} that are not in the rig ({list(observations)})")
    merged = {}
    for cam, frames in observations.items():
        merged[cam] = dict(frames)
        for f, item in (views.get(cam) or {}).items():
            merged[cam][single_view_frame(cam, f)] = item
    return merged


def calibrate_rig(observations: Observations, intrinsics, board, *, config: RigConfig | None = None,
                  views: Observations | None = None) -> RigCalibration:
    """Every camera's pose in one world from views of a board carried through the rig.

    Parameters
    ----------
    observations : mapping of str to mapping of frame to (ndarray (N,), ndarray (N, 2))
        Per camera, in rig order: board instant (a frame id shared by the cameras: views with
        the same id were taken at the same instant) → (corner ids, corner pixels in the raw,
        distorted image).
    intrinsics : mapping of str to Intrinsics, or a sequence in camera order
        Initial lens per camera (``Intrinsics`` or (K, dist, (width, height))). The number of
        distortion terms given is the number refined (4, 5 or 8).
    board : ndarray of shape (M, 3), mapping, or Board
        Board points in metres by corner id (see :func:`board_point_lookup`).
    config : RigConfig, optional
    views : mapping of str to mapping of frame to (ids, corners), optional
        Single-camera views (e.g. the close views taken for the intrinsics): each adds its own
        board pose to the joint refinement (as frame :func:`single_view_frame`), so that the
        lenses are refined on every view at once rather than taken from a separate fit.

    Returns
    -------
    RigCalibration

    Raises
    ------
    ValueError
        A camera never sees the board (usable views: none), or the pair graph is disconnected
        (the message names the cameras that cannot be linked).
    """
    cfg = config or RigConfig()
    names, intr_in = _check_inputs(observations, intrinsics)
    observations = _merge_views(observations, views)
    lookup = board_point_lookup(board)
    ref = 0 if cfg.reference is None else names.index(cfg.reference) if cfg.reference in names else None
    if ref is None:
        raise ValueError(f"RigConfig.reference {cfg.reference!r} is not a camera ({names})")
    C = len(names)
    intr = np.zeros((C, 12))
    free_dist = []
    for k, i in enumerate(intr_in):
        if abs(i.K[0, 1]) > 1e-9 * abs(i.K[0, 0]):
            raise ValueError(f"{names[k]}: K has a skew term ({i.K[0, 1]:g}); the rig model has none")
        intr[k, :4] = i.K[0, 0], i.K[1, 1], i.K[0, 2], i.K[1, 2]
        intr[k, 4:] = _rig_dist(i, names[k])
        free_dist.append(_free_distortion(cfg.refine_distortion, min(8, np.asarray(i.dist).size)))

    # 1. per-view poses
    views: dict = {}
    rejected: list[dict] = [{} for _ in range(C)]
    dropped = [0] * C
    order: dict = {}            # frame ids in first-seen order
    for k, n in enumerate(names):
        K = np.array([[intr[k, 0], 0, intr[k, 2]], [0, intr[k, 1], intr[k, 3]], [0, 0, 1.0]])
        for f, item in observations[n].items():
            order.setdefault(f, None)
            ids, corners = item
            ids = np.asarray(ids).ravel()
            corners = np.asarray(corners, np.float64).reshape(-1, 2)
            if len(ids) != len(corners):
                raise ValueError(f"{n} frame {f!r}: {len(ids)} ids but {len(corners)} corners")
            if len(ids) == 0:
                rejected[k][f] = "no corners"
                continue
            X = lookup(ids)
            got = _view_pose(X, corners, K, intr[k, 4:], cfg)
            if isinstance(got, str):
                rejected[k][f] = got
                continue
            T, rms, keep, nd = got
            views[k, f] = _View(k, f, X[keep], corners[keep], T, rms, nd)
            dropped[k] += nd
    blind = [names[k] for k in range(C) if not any(c == k for c, _ in views)]
    if blind:
        details = "; ".join(f"{n}: {len(observations[n])} images"
                            + (f", e.g. {next(iter(rejected[names.index(n)].values()))}"
                               if rejected[names.index(n)] else "") for n in blind)
        raise ValueError(f"camera(s) {', '.join(blind)} never see the board usably ({details}); "
                         "check the camera's images and that the board spec matches the printed board")
    frames = [f for f in order if any((k, f) in views for k in range(C))]
    data = _Data(names, views, frames, intr, free_dist)

    # 2.–3. pairs and pose tree
    pairs, unlinked = _estimate_pairs(data, cfg)
    parent = _pose_tree(names, pairs, unlinked, ref)
    rel = {}
    for p in pairs:
        a, b = names.index(p.a), names.index(p.b)
        rel[a, b] = p.b_to_a
        rel[b, a] = invert_pose(p.b_to_a)
    world_to_cam = {ref: np.eye(4)}

    def pose_of(k):
        if k not in world_to_cam:
            par = parent[k]
            world_to_cam[k] = rel[k, par] @ pose_of(par)        # k ← parent ← world
            for p in pairs:
                if {p.a, p.b} == {names[k], names[par]}:
                    p.in_tree = True
        return world_to_cam[k]
    for k in range(C):
        pose_of(k)

    # 4. joint refinement
    frame_index = {f: j for j, f in enumerate(frames)}
    frame_poses = np.zeros((len(frames), 6))
    for f in frames:
        best = min((views[k, f] for k in range(C) if (k, f) in views), key=lambda v: v.rms_px)
        frame_poses[frame_index[f]] = _rvec_tvec(invert_pose(world_to_cam[best.camera]) @ best.board_to_camera)
    cam_arr, frm_arr, X, uv = [], [], [], []
    keys = sorted(views, key=lambda kf: (kf[0], frame_index[kf[1]]))
    for k, f in keys:
        v = views[k, f]
        cam_arr.append(np.full(len(v.X), k))
        frm_arr.append(np.full(len(v.X), frame_index[f]))
        X.append(v.X)
        uv.append(v.uv)
    cam_arr = np.concatenate(cam_arr)
    frm_arr = np.concatenate(frm_arr)
    n_views = [sum(1 for c, _ in views if c == k) for k in range(C)]
    if cfg.refine_intrinsics is None:
        refine = [n >= cfg.min_views_for_intrinsics for n in n_views]
    else:
        refine = [bool(cfg.refine_intrinsics)] * C
    X, uv = np.concatenate(X), np.concatenate(uv)
    cam_poses = np.array([_rvec_tvec(world_to_cam[k]) for k in range(C)])
    solver_info = {}
    if any(refine):
        # poses first with the given lenses: the robust scale of the full problem is then set
        # from a solution, not from a start whose lens errors PnP had hidden in the poses
        pose_bundle = _Bundle(cam_arr, frm_arr, X, uv, cam_poses, frame_poses, intr, fixed_camera=ref,
                              refine=[False] * C, free_dist=free_dist)
        x, info = _solve(pose_bundle, cfg)
        cam_poses, frame_poses, _ = pose_bundle.unpack(x)
        solver_info["poses_first"] = info
    bundle = _Bundle(cam_arr, frm_arr, X, uv, cam_poses, frame_poses, intr,
                     fixed_camera=ref, refine=refine, free_dist=free_dist)
    x, info = _solve(bundle, cfg)
    view_of_obs = np.zeros(len(cam_arr), int)
    for i, (k, f) in enumerate(keys):
        view_of_obs[(cam_arr == k) & (frm_arr == frame_index[f])] = i
    view_sigma = None
    if cfg.weight_views:
        # Corners of a board 3 m away are several times noisier than those of a close view: one
        # loss scale for all either treats the far (rig) corners as outliers or lets the close
        # ones count for too little. Each view's residuals are divided by its own robust σ.
        for _ in range(2):
            view_sigma = _view_noise(bundle, x, view_of_obs, frm_arr)
            weight = float(np.median(view_sigma)) / view_sigma[view_of_obs]
            cam_poses, frame_poses, intr_ref = bundle.unpack(x)
            bundle = _Bundle(cam_arr, frm_arr, X, uv, cam_poses, frame_poses, intr_ref,
                             fixed_camera=ref, refine=refine, free_dist=free_dist, weight=weight)
            x, info = _solve(bundle, cfg)
    n_terms = [min(8, np.asarray(i.dist).size) for i in intr_in]
    if cfg.select_distortion:
        bundle, x, info, n_terms, solver_info["distortion_selection"] = _select_rational(
            bundle, x, info, cfg, refine, free_dist, n_terms, names, [i.size for i in intr_in])
    if cfg.refine_distortion == "radial":
        bundle, x, info, solver_info["distortion_edge_guard"] = _edge_guard(bundle, x, info, cfg, intr, intr_in, names)
    solver_info.update(info)
    cam_poses, frame_poses, intr_ref = bundle.unpack(x)
    rw = bundle.residuals(x).reshape(-1, 2)
    r = bundle._project(cam_poses, frame_poses, intr_ref) - uv          # pixels, unweighted
    err = np.linalg.norm(r, axis=1)
    # noise per axis: robust (MAD) so that outlier corners do not inflate the uncertainties
    sigma = float(1.4826 * np.median(np.abs(rw)) * np.sqrt(bundle.n_residuals / max(bundle.n_residuals - bundle.n_params, 1)))
    if cfg.uncertainty == "sandwich":
        c_idx, cov_c = _camera_covariance_sandwich(bundle, x, cfg.robust_loss, info["f_scale_px"][-1], view_of_obs)
    else:
        c_idx, cov_c = _camera_covariance(bundle, x, sigma)
    pos = -np.ones(bundle.n_params, int)
    pos[c_idx] = np.arange(len(c_idx))

    def cov(ix):
        p = pos[ix]
        return cov_c[np.ix_(p, p)]

    refined_intr = []
    for k in range(C):
        fx, fy, cx, cy = intr_ref[k, :4]
        nd = n_terms[k]
        dist = intr_ref[k, 4:4 + nd].copy()
        refined_intr.append(Intrinsics(intr_in[k].width_px, intr_in[k].height_px,
                                       np.array([[fx, 0.0, cx], [0, fy, cy], [0, 0, 1.0]]), dist))

    # 5. diagnostics
    view_errors = []
    for k, f in keys:
        m = (cam_arr == k) & (frm_arr == frame_index[f])
        e = err[m]
        view_errors.append(ViewError(names[k], f, float(np.sqrt(np.mean(e ** 2))), float(e.max()), int(m.sum())))
    cameras = []
    for k in range(C):
        m = cam_arr == k
        T = pose_from_rvec_tvec(cam_poses[k, :3], cam_poses[k, 3:])
        if k == ref:
            rot_std, cen_std = 0.0, 0.0
        else:
            rot_std, cen_std = _pose_std(cam_poses[k], cov(bundle.cam_idx[k]))
        istd = {}
        if refine[k]:
            istd = dict(zip(("fx", "fy", "cx", "cy"), np.sqrt(np.maximum(np.diag(cov(bundle.intr_idx[k, :4])), 0)).tolist()))
        cameras.append(RigCamera(names[k], refined_intr[k], intr_in[k], T,
                                 float(np.sqrt(np.mean(err[m] ** 2))), n_views[k], int(m.sum()), bool(refine[k]),
                                 rot_std, cen_std, rejected[k], istd, dropped[k]))

    # loop closure: pairs again, with the refined intrinsics, composed around each cycle
    data_ref = _Data(names, views, frames, intr_ref, free_dist)
    if any(refine):
        pairs_ref = []
        for p in pairs:
            a, b = names.index(p.a), names.index(p.b)
            common = [f for f in frames if (a, f) in views and (b, f) in views]
            b_to_a, rms = _pair_estimate(data_ref, a, b, common, cfg)
            pairs_ref.append(RigPair(p.a, p.b, b_to_a, rms, p.n_frames, p.in_tree))
        pairs = pairs_ref
    loops = _loop_closures(names, pairs)
    board_to_world = {f: pose_from_rvec_tvec(frame_poses[j, :3], frame_poses[j, 3:]) for f, j in frame_index.items()}
    solver_info["sigma_px"] = sigma
    return RigCalibration(names[ref], cameras, pairs, unlinked, float(np.sqrt(np.mean(err ** 2))), loops,
                          view_errors, board_to_world, solver_info, cfg,
                          {names[k]: world_to_cam[k] for k in range(C)},
                          {names[k]: uv[cam_arr == k] for k in range(C)})


def _rig_dist(intr: Intrinsics, name: str) -> np.ndarray:
    try:
        return dist8(intr.dist, strict=True)
    except ValueError as e:
        raise ValueError(f"{name}: {e} by the rig model") from None
