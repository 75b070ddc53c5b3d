"""One synthetic world: the scene, the rig, the sequence, and how a frameset is rendered."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from geometry.raycast import Hits, MeshRenderer

from .kinect import SimCamera, camera_rays, color_sensor, depth_sensor, ir_sensor, make_rig
from .render import shade
from .scene import CAPTURE_CENTER_M, LabScene, build_lab

__all__ = ["SEQUENCES", "SimWorld", "RenderedCamera", "board_poses"]

#: capture: actors move through the room; charuco / checker: a board is carried through the
#: volume and held close to each camera (no actors).
SEQUENCES = ("capture", "charuco", "checker")


@dataclass
class RenderedCamera:
    color_jpeg: bytes
    depth_mm: np.ndarray                 # (576, 640) uint16, depth-camera geometry
    true_depth_color_m: np.ndarray       # (1080, 1920) float32 z, raw (distorted) colour geometry, inf = none
    true_depth_depthcam_m: np.ndarray    # (576, 640) float32 z, depth-camera geometry, inf = none
    ir: np.ndarray | None = None         # (576, 640) uint16 active-IR counts, depth-camera geometry


@dataclass
class SimWorld:
    scene: LabScene
    cameras: list[SimCamera]
    sequence: str = "capture"
    n_frames: int = 10
    seed: int = 0
    fps: float = 30.0
    board_world_from: list[np.ndarray] = field(default_factory=list)
    factory_error: str = "typical"
    _rays: dict = field(default_factory=dict, repr=False)

    @classmethod
    def create(cls, *, scene: str = "lab", sequence: str = "capture", n_frames: int = 10, seed: int = 0,
               n_actors: int | None = None, fps: float = 30.0, factory_error: str = "typical") -> "SimWorld":
        if scene != "lab":
            raise ValueError(f"unknown scene {scene!r}: the simulator has 'lab'")
        if sequence not in SEQUENCES:
            raise ValueError(f"unknown sequence {sequence!r}: choose one of {', '.join(SEQUENCES)}")
        if n_frames < 1:
            raise ValueError("a sequence needs at least one frame")
        lab = build_lab(seed, n_actors=n_actors)
        cams = make_rig(seed, factory_error=factory_error)
        world = cls(lab, cams, sequence, n_frames, seed, fps, factory_error=factory_error)
        if sequence != "capture":
            world.board_world_from = board_poses(cams, lab.boards[sequence].pattern_size_m, n_frames,
                                                 np.random.default_rng([seed, 77]))
        return world

    def time_s(self, n: int) -> float:
        return (n - 1) / self.fps

    def mesh_at(self, n: int):
        if self.sequence == "capture":
            return self.scene.mesh_at(self.time_s(n))
        return self.scene.mesh_at(0.0, actors=False, board=self.sequence,
                                  board_to_world=self.board_world_from[n - 1])

    def rays(self, cam: SimCamera, which: str):
        key = (cam.info.name, which)
        if key not in self._rays:
            intr = cam.truth.color if which == "color" else cam.truth.depth
            self._rays[key] = camera_rays(intr)
        return self._rays[key]

    def render(self, n: int, cameras: list[str] | None = None, *, ir: bool = True) -> dict[str, RenderedCamera]:
        """Render frame ``n`` (from 1) for every camera (or those named); deterministic for
        (seed, n, camera). ``ir=False`` skips the IR image (colour and depth are the same
        either way: the IR noise is drawn last)."""
        if not 1 <= n <= self.n_frames:
            raise ValueError(f"frame {n} is outside this sequence's 1…{self.n_frames}")
        renderer = MeshRenderer(self.mesh_at(n), mipmaps=True)
        out = {}
        for k, cam in enumerate(self.cameras):
            if cameras is None or cam.info.name in cameras:
                rng = np.random.default_rng([self.seed, n, k])
                out[cam.info.name] = self._render_camera(renderer, cam, rng, ir=ir)
        return out

    def radiance(self, renderer: MeshRenderer, world_to_camera: np.ndarray, rays: np.ndarray, fx_px, *,
                 valid: np.ndarray | None = None, lap=None) -> tuple[np.ndarray, Hits]:
        """Linear RGB radiance (N, 3) along camera-frame ``rays`` (N, 3) from ``world_to_camera``,
        and the hits: mip-filtered albedo over each pixel's footprint (``fx_px``: the lens's
        focal length), shaded by the room's lights. ``valid``: the rays inside the lens's field
        (the others hit nothing); ``lap(stage_name)`` as in :meth:`_render_camera`."""
        lap = lap or (lambda name: None)
        hits = renderer.cast_camera(world_to_camera, rays)
        lap("colour: cast rays")
        if valid is not None:
            hits.triangle[~valid] = -1
            hits.depth_z[~valid] = np.inf
        R = world_to_camera[:3, :3].astype(np.float32)
        ray_len = np.sqrt(np.einsum("ij,ij->i", rays, rays))
        dirs_world = (rays @ R) / ray_len[:, None]
        cos = np.abs(np.einsum("ij,ij->i", dirs_world, hits.normal_world))
        z = np.where(hits.hit, hits.depth_z, np.float32(0))
        footprint = z * ray_len / fx_px / np.sqrt(np.maximum(cos, 0.05))
        lap("colour: directions, footprint")
        albedo = renderer.albedo(hits, footprint)
        lap("colour: texture lookup (mip, trilinear)")
        centre = (-world_to_camera[:3, :3].T @ world_to_camera[:3, 3]).astype(np.float32)
        points = centre + dirs_world * (z * ray_len)[:, None]
        linear = shade(np.power(albedo, 2.2), points, hits.normal_world, self.scene.lights_world)
        lap("colour: shading")
        return linear, hits

    def _render_camera(self, renderer: MeshRenderer, cam: SimCamera, rng, lap=None, *,
                       ir: bool = True) -> RenderedCamera:
        """One camera's images; ``lap(stage_name)``, if given, is called after each stage
        (the benchmark's per-stage timing)."""
        lap = lap or (lambda name: None)
        fc = cam.truth              # the lenses the light really goes through
        # colour
        rays, valid = self.rays(cam, "color")
        linear, hits = self.radiance(renderer, cam.world_to_color, rays, fc.color.K[0, 0], valid=valid, lap=lap)
        h, w = fc.color.height_px, fc.color.width_px
        jpeg = color_sensor(linear.reshape(h, w, 3), rng)
        lap("colour: sensor noise + JPEG")
        true_color = hits.depth_z.reshape(h, w).astype(np.float32)
        # depth
        drays, dvalid = self.rays(cam, "depth")
        dh = renderer.cast_camera(cam.world_to_depth, drays)
        lap("depth: cast rays")
        dh.triangle[~dvalid] = -1
        dh.depth_z[~dvalid] = np.inf
        dlen = np.linalg.norm(drays, axis=1)
        ddirs = (drays @ cam.world_to_depth[:3, :3]) / dlen[:, None]
        dcos = np.sum(ddirs * dh.normal_world, axis=1)
        dz = np.where(dh.hit, dh.depth_z, 0.0)
        dalb = renderer.albedo(dh, dz * dlen / fc.depth.K[0, 0]).mean(axis=1)
        lap("depth: incidence + albedo lookup")
        H, W = fc.depth.height_px, fc.depth.width_px
        true_depth = dh.depth_z.reshape(H, W).astype(np.float32)
        depth_mm = depth_sensor(true_depth, dcos.reshape(H, W), dalb.reshape(H, W), cam.depth_model, rng)
        lap("depth: sensor model (noise, flying pixels)")
        ir_counts = None
        if ir:
            # Same rays, hits and albedo lookup as depth: the IR image is the depth camera's.
            range_m = np.where(dh.hit, dh.depth_z * dlen, np.inf).reshape(H, W)
            ir_counts = ir_sensor(range_m, dcos.reshape(H, W), dalb.reshape(H, W), cam.ir_model, rng,
                                  lit=(dh.hit & dvalid).reshape(H, W))
            lap("ir: sensor model (falloff, noise)")
        return RenderedCamera(jpeg, depth_mm, true_color, true_depth, ir_counts)


def board_poses(cameras: list[SimCamera], pattern_size_m, n: int, rng) -> list[np.ndarray]:
    """World←board poses of a board carried through the volume.

    Alternates between holding it close (0.8–1.8 m) in front of one camera, anywhere in
    its view and tilted up to ±40° (for intrinsics), and showing it to a pair of
    neighbouring cameras from the middle of the volume (for their relative pose).
    """
    w, h = pattern_size_m
    poses = []
    n_cam = len(cameras)
    for k in range(n):
        near = k % 2 == 0
        c = cameras[(k // 2) % n_cam]
        Rwc = c.world_to_color[:3, :3].T             # camera axes in world (columns)
        eye = -Rwc @ c.world_to_color[:3, 3]
        if near:
            x, y = rng.uniform(-0.55, 0.55), rng.uniform(-0.35, 0.35)
            dist = rng.uniform(0.8, 1.8)
            centre = eye + Rwc @ (np.array([x, y, 1.0]) * dist)
            base = Rwc.copy()                          # board faces this camera, upright
            tilt = Rotation.from_rotvec(rng.uniform(-1, 1, 3) * np.deg2rad([40, 40, 15])).as_matrix()
        else:
            other = cameras[((k // 2) + 1) % n_cam]
            eye2 = -other.world_to_color[:3, :3].T @ other.world_to_color[:3, 3]
            centre = CAPTURE_CENTER_M + rng.uniform(-0.8, 0.8, 3) * [1, 1, 0.5]
            view = (eye - centre) / np.linalg.norm(eye - centre) + (eye2 - centre) / np.linalg.norm(eye2 - centre)
            zb = -view / np.linalg.norm(view)          # board z points away from the viewers
            xb = np.cross([0, 0, -1.0], zb)
            xb /= np.linalg.norm(xb)
            base = np.stack([xb, np.cross(zb, xb), zb], axis=1)
            # Both cameras see it at ~45° already: little more tilt, or one of them loses it.
            tilt = Rotation.from_rotvec(rng.uniform(-1, 1, 3) * np.deg2rad([8, 8, 5])).as_matrix()
        R = base @ tilt
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre - R @ [w / 2, h / 2, 0]
        poses.append(T)
    return poses

