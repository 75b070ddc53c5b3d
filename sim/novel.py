"""The simulator's truth seen from any pinhole camera: what a novel-view evaluation compares a
representation with (splats, meshes) at poses no capture camera had.

The world is rebuilt from the session's own record (``session.json``: seed, sequence, frame
count), so the truth is the scene the session was rendered from, noise-free: the same
ray-cast renderer, textures, mip filtering and shading as the cameras, the same sRGB encoding,
without sensor noise or JPEG. Poses are world→camera 4×4 in metres, OpenCV axes, in the
simulator's room frame (the world of a session finalized with its true calibration,
:func:`sim.truth.truth_calibration`).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from geometry.raycast import MeshRenderer

from .world import SimWorld

__all__ = ["world_of", "render_truth", "truth_references", "write_eval_views", "main"]


def world_of(sim_session: str | Path) -> SimWorld:
    """The :class:`SimWorld` a synthetic session was made from (its seed, sequence and frame
    count; the actors are the seed's default, which is what ``station-sim make`` renders)."""
    m = json.loads((Path(sim_session) / "session.json").read_text(encoding="utf-8"))
    sim = m.get("capture", {}).get("sim")
    if not sim:
        raise ValueError(f"{sim_session}: not a synthetic session (session.json has no capture.sim)")
    return SimWorld.create(sequence=sim["sequence"], n_frames=int(m["frames"]["count"]), seed=int(sim["seed"]),
                           factory_error=sim.get("factory_error", "typical"))


def render_truth(world: SimWorld, n: int, K: np.ndarray, world_to_camera: np.ndarray, width_px: int,
                 height_px: int, *, renderer: MeshRenderer | None = None) -> np.ndarray:
    """Frame ``n`` of ``world`` through an ideal pinhole ``K`` (pixel centres at integers) at
    ``world_to_camera``: (H, W, 3) uint8 BGR, black where no surface is hit. Pass ``renderer``
    (:class:`MeshRenderer` of ``world.mesh_at(n)``) to render many poses of one frame."""
    renderer = renderer or MeshRenderer(world.mesh_at(n), mipmaps=True)
    u, v = np.meshgrid(np.arange(width_px, dtype=np.float32), np.arange(height_px, dtype=np.float32))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    rays = rays.astype(np.float32)
    linear, hits = world.radiance(renderer, np.asarray(world_to_camera, np.float64), rays, float(K[0, 0]))
    linear[~hits.hit] = 0
    srgb = np.power(np.clip(linear, 0, 1), 1 / 2.2) * 255.0
    rgb = np.clip(np.round(srgb), 0, 255).astype(np.uint8).reshape(height_px, width_px, 3)
    return np.ascontiguousarray(rgb[..., ::-1])


def truth_references(world: SimWorld, n: int, poses: dict[str, np.ndarray], K: np.ndarray, width_px: int,
                     height_px: int) -> list[dict]:
    """Truth views of frame ``n`` at every pose of ``poses`` (kind → (M, 4, 4) world→camera),
    all through ``K``: ``kind``, ``name`` (kind and index), ``image`` (H, W, 3) float32 RGB in
    [0, 1], ``K``, ``world_to_camera`` — what :func:`process.splat_train.evaluate` takes."""
    renderer = MeshRenderer(world.mesh_at(n), mipmaps=True)
    out = []
    for kind, Ts in poses.items():
        for i, T in enumerate(np.asarray(Ts, np.float64)):
            bgr = render_truth(world, n, K, T, width_px, height_px, renderer=renderer)
            out.append({"kind": kind, "name": f"{kind}_{i}", "image": bgr[..., ::-1].astype(np.float32) / 255.0,
                        "K": np.asarray(K, np.float64), "world_to_camera": T})
    return out


def write_eval_views(sim_session: str | Path, out: str | Path, frames, *, n_random: int = 8, seed: int = 42,
                     shift_m: float = 0.10) -> Path:
    """The truth at the pose variants (``process.views.pose_variants`` of the true cameras:
    shifted, interpolated, ``n_random`` random in the box of the true geometry) of each frame
    in ``frames``, through the first camera's undistorted lens (``K_optimal``), as
    ``out/eval_views.json`` and ``out/<frame>/<name>.png``: what ``station-process run
    --eval-views`` evaluates trained splats on. Returns the json's path."""
    import cv2
    from process.views import pose_variants, scene_bounds
    from .truth import truth_mesh
    session, out = Path(sim_session), Path(out)
    cams = json.loads((session / "ground_truth" / "cameras.json").read_text(encoding="utf-8"))["cameras"]
    T = np.array([c["world_to_color"] for c in cams], np.float64)
    K = np.array(cams[0]["K_optimal"], np.float64)
    w, h = cams[0]["color"]["width_px"], cams[0]["color"]["height_px"]
    world = world_of(session)
    entries = []
    for n in frames:
        lo, hi, centre = scene_bounds(truth_mesh(session, n)[0])
        variants = pose_variants(T, lo, hi, centre, n_random=n_random, seed=seed, shift_m=shift_m)
        poses = {k: variants[k] for k in ("shifted", "interpolated", "random")}
        (out / str(n)).mkdir(parents=True, exist_ok=True)
        for ref in truth_references(world, n, poses, K, w, h):
            rel = f"{n}/{ref['name']}.png"
            cv2.imwrite(str(out / rel), np.round(ref["image"][..., ::-1] * 255).astype(np.uint8))
            entries.append({"kind": ref["kind"], "name": ref["name"], "frame": int(n), "file": rel,
                            "K": K.tolist(), "world_to_camera": ref["world_to_camera"].tolist()})
    doc = {"format": "station-eval-views", "session": str(session),
           "poses": "world→camera 4×4, metres, OpenCV axes; the simulator's room frame",
           "truth": "noise-free render of the simulator's scene (sim.novel)", "views": entries}
    path = out / "eval_views.json"
    path.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return path


def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="python -m sim.novel", description=write_eval_views.__doc__)
    p.add_argument("session", help="a station-sim make session (finalized with its true calibration)")
    p.add_argument("out", help="folder for eval_views.json and the images")
    p.add_argument("--frames", default="1", help="comma-separated frames (default 1)")
    p.add_argument("--n-random", type=int, default=8)
    p.add_argument("--seed", type=int, default=42)
    args = p.parse_args(argv)
    path = write_eval_views(args.session, args.out, [int(f) for f in args.frames.split(",") if f.strip()],
                            n_random=args.n_random, seed=args.seed)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
