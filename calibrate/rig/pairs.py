"""Step 2: the pair graph: each co-visible pair's relative pose, the pose tree from the world
camera along the cheapest pairs, and loop closure around the graph's cycles."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from scipy.spatial.transform import Rotation

from calibrate.camera import invert_pose

from .bundle import _Bundle, _solve
from .pnp import _pose_error, _rvec_tvec, pose_from_rvec_tvec
from .records import LoopClosure, RigConfig, RigPair


def _average_pose(poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Robust average of rigid transforms; returns (pose, inlier mask)."""
    R = np.array([p[:3, :3] for p in poses])
    t = np.array([p[:3, 3] for p in poses])
    rots = Rotation.from_matrix(R)
    # medoid by rotation distance, then the mean of the inliers in its tangent space
    dists = np.array([(rots[i].inv() * rots).magnitude() for i in range(len(poses))])
    medoid = int(np.argmin(np.median(dists, axis=1) + 1e-3 * np.median(np.linalg.norm(t[:, None] - t[None], axis=2), axis=1)))
    ang = dists[medoid]
    tdev = np.linalg.norm(t - np.median(t, axis=0), axis=1)
    keep = (ang <= max(3 * np.median(ang), 1e-4)) & (tdev <= max(3 * np.median(tdev), 1e-4))
    if keep.sum() == 0:
        keep[medoid] = True
    mean_rv = (rots[medoid].inv() * rots[keep]).as_rotvec().mean(axis=0)
    out = np.eye(4)
    out[:3, :3] = (rots[medoid] * Rotation.from_rotvec(mean_rv)).as_matrix()
    out[:3, 3] = np.median(t[keep], axis=0)
    return out, keep


@dataclass
class _Data:
    names: list[str]
    views: dict          # (cam index, frame) → _View
    frames: list         # board instants with at least one view
    intr: np.ndarray     # (C, 12)
    free_dist: list[list[int]]


def _pair_estimate(data: _Data, a: int, b: int, common: list, cfg: RigConfig) -> tuple[np.ndarray, float]:
    rel = [data.views[a, f].board_to_camera @ invert_pose(data.views[b, f].board_to_camera) for f in common]
    b_to_a, keep = _average_pose(rel)
    frames = [f for f, k in zip(common, keep) if k] if keep.sum() >= cfg.min_covisible_frames else common
    cam, frm, X, uv = [], [], [], []
    for j, f in enumerate(frames):
        for slot, c in enumerate((a, b)):
            v = data.views[c, f]
            cam.append(np.full(len(v.X), slot))
            frm.append(np.full(len(v.X), j))
            X.append(v.X)
            uv.append(v.uv)
    cam_poses = np.array([np.zeros(6), _rvec_tvec(invert_pose(b_to_a))])
    frame_poses = np.array([_rvec_tvec(data.views[a, f].board_to_camera) for f in frames])
    bundle = _Bundle(np.concatenate(cam), np.concatenate(frm), np.concatenate(X), np.concatenate(uv),
                     cam_poses, frame_poses, data.intr[[a, b]], fixed_camera=0, refine=[False, False],
                     free_dist=[[], []])
    x, _ = _solve(bundle, cfg, solver="sparse")
    cp, _, _ = bundle.unpack(x)
    b_pose = pose_from_rvec_tvec(cp[1, :3], cp[1, 3:])      # b ← a (a is the pair's world)
    r = bundle.residuals(x).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
    return invert_pose(b_pose), rms


def _estimate_pairs(data: _Data, cfg: RigConfig) -> tuple[list[RigPair], list[dict]]:
    C = len(data.names)
    by_cam = [{f for (c, f) in data.views if c == k} for k in range(C)]
    pairs, unlinked = [], []
    for a in range(C):
        for b in range(a + 1, C):
            common = [f for f in data.frames if f in by_cam[a] and f in by_cam[b]]
            if len(common) < cfg.min_covisible_frames:
                unlinked.append({"a": data.names[a], "b": data.names[b], "n_frames": len(common)})
                continue
            b_to_a, rms = _pair_estimate(data, a, b, common, cfg)
            pairs.append(RigPair(data.names[a], data.names[b], b_to_a, rms, len(common)))
    return pairs, unlinked


def _pose_tree(names: list[str], pairs: list[RigPair], unlinked: list[dict], ref: int) -> dict[int, int]:
    """Parent of every camera on the cheapest paths from the reference; raises if disconnected."""
    C = len(names)
    W = np.zeros((C, C))
    index = {n: i for i, n in enumerate(names)}
    for p in pairs:
        a, b = index[p.a], index[p.b]
        W[a, b] = W[b, a] = max(p.rms_px, 1e-3) / math.sqrt(p.n_frames)
    dist, pred = shortest_path(csr_matrix(W), directed=False, indices=ref, return_predecessors=True)
    lost = [names[k] for k in range(C) if not np.isfinite(dist[k])]
    if lost:
        linked = [names[k] for k in range(C) if np.isfinite(dist[k])]
        weak = ", ".join(f"{u['a']}–{u['b']}: {u['n_frames']}" for u in unlinked
                         if (u["a"] in lost) != (u["b"] in lost))
        raise ValueError(f"camera(s) {', '.join(lost)} cannot be linked to {', '.join(linked)}: no chain of "
                         f"pairs with enough co-visible board frames (co-visible frames across the gap: "
                         f"{weak or 'none'}); show the board to both sides at once")
    return {k: int(pred[k]) for k in range(C) if k != ref}


def _loop_closures(names: list[str], pairs: list[RigPair]) -> list[LoopClosure]:
    """Every fundamental cycle of the pair graph (relative to a BFS spanning tree)."""
    index = {n: i for i, n in enumerate(names)}
    rel = {}
    adj: dict[int, list[int]] = {i: [] for i in range(len(names))}
    for p in pairs:
        a, b = index[p.a], index[p.b]
        rel[a, b] = p.b_to_a
        rel[b, a] = invert_pose(p.b_to_a)
        adj[a].append(b)
        adj[b].append(a)
    parent: dict[int, int | None] = {}
    tree_edges = set()
    for root in range(len(names)):
        if root in parent:
            continue
        parent[root] = None
        queue = [root]
        while queue:
            u = queue.pop(0)
            for v in sorted(adj[u]):
                if v not in parent:
                    parent[v] = u
                    tree_edges.add(frozenset((u, v)))
                    queue.append(v)

    def path_to_root(u):
        out = [u]
        while parent[out[-1]] is not None:
            out.append(parent[out[-1]])
        return out

    loops = []
    for p in pairs:
        a, b = index[p.a], index[p.b]
        if frozenset((a, b)) in tree_edges:
            continue
        pa, pb = path_to_root(a), path_to_root(b)
        common = next(x for x in pa if x in pb)
        cycle = pa[:pa.index(common) + 1] + pb[:pb.index(common)][::-1]    # a … common … b
        T = np.eye(4)
        for u, v in zip(cycle, cycle[1:] + [cycle[0]]):
            T = T @ rel[u, v]          # u ← v, chained: a ← … ← b ← a
        rot, tr = _pose_error(T)
        loops.append(LoopClosure(tuple(names[k] for k in cycle), rot, tr))
    return loops
