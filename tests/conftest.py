"""Shared fixtures: small synthetic sessions built in a test's tmp_path.

``make_session(parent, …)`` builds a station session (manifest, journal, spool, rgbd,
camera_pose) or a published-scene-shaped directory (rgbd + camera_pose only) and returns a
:class:`MadeSession` holding everything that was written, so tests compare what they read with
what went in rather than with hard-coded numbers.
"""
from __future__ import annotations

import os

# OpenBLAS threads fight over this 2-core machine: the rig solver's many small vector norms
# cost 200× more with them (measured 1.2 ms vs 6 µs); set before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import pytest

#: The fake pyk4a is a plugin: its ``fake_k4a`` fixture installs it for a test.
pytest_plugins = ["fake_pyk4a"]

from calibrate.camera import FactoryCalibration, Intrinsics
from capture.device import CameraFrame, CameraInfo, DepthGeometry, FrameSet, RigInfo, Role, depth_delays_usec
from capture.session import SessionWriter, write_camera_pose


@dataclass
class MadeSession:
    """What :func:`make_session` wrote. Keys of the image dicts are (camera name, frame n)."""
    path: Path
    camera_names: list[str]
    frame_numbers: list[int]
    serials: list[str]
    rig: RigInfo | None
    scene: str
    intrinsics: list[Intrinsics]          # lens model per camera, image scale, with distortion
    optimal: list[Intrinsics]             # undistorted-image intrinsics per camera
    world_to_camera: np.ndarray | None    # (N, 4, 4)
    rgb: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    depth: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    spool_color: dict[tuple[str, int], bytes] = field(default_factory=dict)
    spool_depth: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    framesets: list[FrameSet] = field(default_factory=list)
    capture_settings: dict = field(default_factory=dict)


def _rotation_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def synthetic_rig(n_cameras: int, size_px: tuple[int, int], depth_size_px: tuple[int, int],
                  fps: float = 30.0, serial_base: int = 100000000) -> RigInfo:
    """A rig of ``n_cameras`` with distinct, non-trivial factory calibrations."""
    w, h = size_px
    dw, dh = depth_size_px
    delays = depth_delays_usec(n_cameras)
    cams = []
    for k in range(n_cameras):
        color = Intrinsics(w, h, [[0.8 * w + k, 0, (w - 1) / 2 + 0.25 * k],
                                  [0, 0.8 * w + k + 0.5, (h - 1) / 2 - 0.25 * k], [0, 0, 1]],
                           [0.1 + 0.01 * k, -0.05, 0.001, -0.002, 0.01, 0.0, 0.0, 0.0])
        depth = Intrinsics(dw, dh, [[0.9 * dw, 0, (dw - 1) / 2], [0, 0.9 * dw, (dh - 1) / 2],
                                    [0, 0, 1]], [0.2, -0.1, 0, 0, 0.02, 0.1, -0.05, 0.01])
        d2c = np.eye(4)
        d2c[0, 3] = -0.032
        role = Role.STANDALONE if n_cameras == 1 else (Role.MASTER if k == 0 else Role.SUBORDINATE)
        cams.append(CameraInfo(f"cam{k}", str(serial_base + 1111 * k), role,
                               FactoryCalibration(color, depth, d2c),
                               depth_delay_off_color_usec=delays[k]))
    return RigInfo("sim", tuple(cams), fps)


def _lens_models(n_cameras: int, size_px: tuple[int, int]):
    """Calibrated lens and optimal intrinsics per camera, with fractional principal points."""
    w, h = size_px
    intrinsics, optimal = [], []
    for k in range(n_cameras):
        K = np.array([[0.81 * w + k, 0, w / 2 - 0.25 - 0.5 * k],
                      [0, 0.81 * w + k + 0.25, h / 2 + 0.75], [0, 0, 1]])
        dist = np.array([0.11, -0.04, 0.0012, -0.0021, 0.013, 0.002, -0.003, 0.004]) * (1 + 0.1 * k)
        K_opt = K.copy()
        K_opt[:2, :2] *= 0.97
        intrinsics.append(Intrinsics(w, h, K, dist))
        optimal.append(Intrinsics(w, h, K_opt, np.zeros(8)))
    return intrinsics, optimal


def _poses(n_cameras: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n_cameras, 1, 1))
    for k in range(n_cameras):
        poses[k, :3, :3] = _rotation_y(2 * np.pi * k / n_cameras)
        poses[k, :3, 3] = [0.1 * k, -0.2, 3.0 + 0.05 * k]
    return poses


def build_session(parent: Path, *, name: str = "session", station: bool = True,
                  n_cameras: int = 2, frame_numbers: Sequence[int] = (1, 2, 3),
                  size_px: tuple[int, int] = (64, 48), depth_size_px: tuple[int, int] = (32, 24),
                  spool: bool = True, dataset: bool = True, camera_pose: bool = True,
                  scene: str = "testroom", fps: float = 30.0, seed: int = 0) -> MadeSession:
    """Build a small session under ``parent / name``; see the module docstring.

    With ``station=True`` it is written by :class:`SessionWriter` (spool frames are the
    writer's own numbers 1…len(frame_numbers); rgbd frames use ``frame_numbers``). With
    ``station=False`` only ``rgbd/`` and (if ``camera_pose``) ``camera_pose/`` are written, with
    plain cv2.imwrite as a published scene would have them.
    """
    rng = np.random.default_rng(seed)
    root = parent / name
    w, h = size_px
    rig = synthetic_rig(n_cameras, size_px, depth_size_px, fps) if station else None
    names = [f"cam{k}" for k in range(n_cameras)]
    serials = [c.serial for c in rig.cameras] if rig else [str(200000000 + 7 * k) for k in range(n_cameras)]
    intrinsics, optimal = _lens_models(n_cameras, size_px)
    poses = _poses(n_cameras)
    made = MadeSession(root, names, sorted(frame_numbers), serials, rig, scene, intrinsics,
                       optimal, poses if camera_pose else None)
    made.capture_settings = {"exposure_usec": 8000, "white_balance_k": 4500, "gain": 10,
                             "powerline_hz": 50, "depth_delay_step_usec": 160}
    for cam in names:
        for n in frame_numbers:
            made.rgb[cam, n] = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            d = rng.integers(300, 6000, (h, w), dtype=np.uint16)
            d[rng.random((h, w)) < 0.1] = 0
            made.depth[cam, n] = d

    if station:
        period_usec = 1e6 / fps
        writer = SessionWriter(root, rig, name=name, scene=scene,
                               capture_settings=made.capture_settings, software_version="test-0")
        with writer:
            if spool:
                for i in range(len(frame_numbers)):
                    n = i + 1
                    frames = {}
                    for k, cam in enumerate(names):
                        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
                        ok, jpg = cv2.imencode(".jpg", img)
                        assert ok
                        raw = rng.integers(0, 5000, depth_size_px[::-1], dtype=np.uint16)
                        made.spool_color[cam, n] = jpg.tobytes()
                        made.spool_depth[cam, n] = raw
                        ts = 1_000_000 + round(i * period_usec)
                        frames[cam] = CameraFrame(
                            cam, jpg.tobytes(), raw, DepthGeometry.DEPTH_CAMERA, ts + k,
                            ts + k + rig.cameras[k].depth_delay_off_color_usec,
                            1_700_000_000_000_000_000 + int(i * period_usec * 1000) + 3_000_000 + k,
                            exposure_usec=8000, temperature_c=31.5 + k)
                    fs = FrameSet(index=i, frames=frames)
                    made.framesets.append(fs)
                    writer.append(fs)
            if dataset:
                for cam in names:
                    for n in frame_numbers:
                        writer.write_dataset_frame(cam, n, made.rgb[cam, n], made.depth[cam, n])
    else:
        for cam in names:
            (root / "rgbd" / cam / "rgb").mkdir(parents=True)
            (root / "rgbd" / cam / "trans_depth").mkdir(parents=True)
            for n in frame_numbers:
                assert cv2.imwrite(str(root / "rgbd" / cam / "rgb" / f"{n}.png"), made.rgb[cam, n])
                assert cv2.imwrite(str(root / "rgbd" / cam / "trans_depth" / f"{n}_depth.png"),
                                   made.depth[cam, n])
    if camera_pose:
        write_camera_pose(root, scene, names, serials, intrinsics, optimal, poses)
    return made


@pytest.fixture
def make_session():
    """The :func:`build_session` factory: ``make_session(tmp_path, station=False, …)``."""
    return build_session


@pytest.fixture(scope="session")
def sim_capture(tmp_path_factory):
    """A two-frame synthetic capture session of the lab (seed 0), made once per test run, and
    finalized again with its true calibration: the dataset images a perfect calibration gives,
    on which a later stage (alignment, processing, metrics) is judged alone. The units' factory
    calibration is off by the simulator's typical error, as a real rig's is."""
    import json
    from capture.finalize import finalize
    from sim.make import make_session as make_sim
    from sim.truth import truth_calibration
    out = tmp_path_factory.mktemp("sim") / "lab_capture"
    make_sim(out, sequence="capture", frames=2, seed=0, progress=False)
    cal = out.parent / "truth_calibration.json"
    cal.write_text(json.dumps(truth_calibration(out)))
    finalize(out, calibration=cal, progress=False)
    return out
