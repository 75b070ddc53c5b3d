"""Depth registration: byte for byte today's (bench/_baseline_register.py), and right on a plane.

Both fast paths (a numba kernel, and NumPy where numba is missing) enumerate candidate pixels
differently but must compute every number as the first version did; these scenes reach every
branch of them: boxes of every shape up to
the 4-pixel cap (colour finer and coarser than depth), cells cut by the image border and
beyond it, depth edges (cells not filled), holes, grazing surfaces, z-buffer conflicts
(surfaces behind surfaces) and pixels that round past 65535 mm.
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.camera import optimal_intrinsics
from calibrate.camera import FactoryCalibration, Intrinsics
import capture.register as register
from capture.register import depth_rays, load_depth_rays, register_depth, save_depth_rays

BENCH = Path(__file__).resolve().parents[2] / "bench"
REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "azure_kinect"


@pytest.fixture(params=["numpy", "numba"])
def path(request, monkeypatch):
    """Each test runs on both implementations: the compiled kernel and the NumPy fallback."""
    if request.param == "numba":
        pytest.importorskip("numba")
    monkeypatch.setattr(register, "USE_NUMBA", request.param == "numba")
    return request.param


def _baseline():
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    return importlib.import_module("_baseline_register")


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz], float))[0]


def _rig(color_px, depth_px, *, d2c_rot=(0.01, -0.02, 0.005), d2c_t=(-0.032, 0.002, 0.004)):
    w, h = color_px
    dw, dh = depth_px
    color = Intrinsics(w, h, [[0.8 * w, 0, (w - 1) / 2 + 3], [0, 0.8 * w + 1, (h - 1) / 2 - 2], [0, 0, 1]],
                       [0.1, -0.05, 0.001, -0.002, 0.01, 0, 0, 0])
    depth = Intrinsics(dw, dh, [[0.9 * dw, 0, (dw - 1) / 2], [0, 0.9 * dw, (dh - 1) / 2], [0, 0, 1]],
                       [0.2, -0.1, 0, 0, 0.02, 0.1, -0.05, 0.01])
    d2c = np.eye(4)
    d2c[:3, :3] = _rot(*d2c_rot)
    d2c[:3, 3] = d2c_t
    f = FactoryCalibration(color, depth, d2c)
    return f, optimal_intrinsics(color.K, color.dist, w, h)


def _scene(depth_px, seed: int) -> np.ndarray:
    """A tilted floor, a nearer box (edges, occlusion), a far grazing wall, holes and noise."""
    dw, dh = depth_px
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:dh, 0:dw].astype(float)
    d = 1800 + 900 * (x / dw) + 400 * (y / dh)
    d[dh // 4:dh // 2, dw // 3:2 * dw // 3] = 900 + 2 * x[dh // 4:dh // 2, dw // 3:2 * dw // 3]
    d[:, : dw // 8] = 3000 + 60 * x[:, : dw // 8]            # a steep wall seen edge-on
    d += rng.normal(0, 3, d.shape)
    d[rng.random(d.shape) < 0.02] = 0                        # dropouts
    d[dh - dh // 6:, dw - dw // 5:] = 0                      # a hole
    return np.clip(np.round(d), 0, 65535).astype(np.uint16)


@pytest.mark.parametrize("color_px, depth_px", [((96, 64), (40, 36)),    # colour 2.4× finer: 2–4 px boxes
                                                ((48, 27), (64, 56)),    # colour coarser: 0–1 px boxes
                                                ((200, 112), (32, 28))])  # 6× finer: boxes capped at 4
def test_byte_identical_to_the_baseline_on_synthetic_scenes(color_px, depth_px, path):
    base = _baseline()
    f, K_opt = _rig(color_px, depth_px)
    for seed in range(3):
        depth = _scene(depth_px, seed)
        want = base.register_depth(depth, f, K_opt, color_px)
        got = register_depth(depth, f, K_opt, color_px)
        assert got.dtype == np.uint16 and got.shape == want.shape
        assert (want > 0).mean() > 0.2          # the scene is seen, not an empty comparison
        np.testing.assert_array_equal(got, want)


def test_byte_identical_where_the_colour_view_cuts_the_depth_and_surfaces_overlap(path):
    """Turned so part of the depth image lands beyond each border of the colour image, and
    strongly enough that surfaces fold behind others (the z-buffer decides); the far plane
    rounds past 65535 mm."""
    base = _baseline()
    for rot in [(0.0, 0.35, 0.0), (0.3, 0.0, 0.2), (-0.25, -0.3, 0.0)]:
        f, K_opt = _rig((80, 60), (48, 40), d2c_rot=rot, d2c_t=(-0.3, 0.1, 0.05))
        depth = _scene((48, 40), 7)
        depth[:6] = 65500                      # beyond the uint16 range once seen from the colour camera
        want = base.register_depth(depth, f, K_opt, (80, 60))
        assert 0 < (want > 0).mean() < 0.95
        np.testing.assert_array_equal(register_depth(depth, f, K_opt, (80, 60)), want)


def test_a_fronto_parallel_plane_registers_to_its_depth_plus_the_offset(path):
    """Analytic: no distortion, depth→colour a pure shift along z of 20 mm, the same K: a plane
    at z = 1500 mm is a plane at 1520 mm in the colour camera, filled everywhere but the border."""
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    lens = Intrinsics(64, 48, K, np.zeros(8))
    d2c = np.eye(4)
    d2c[2, 3] = 0.020
    got = register_depth(np.full((48, 64), 1500, np.uint16), FactoryCalibration(lens, lens, d2c), K, (64, 48))
    inner = got[3:-3, 3:-3]
    assert np.all(inner == 1520)


def test_depth_beyond_the_uint16_range_is_clipped_to_65535(path):
    """The same plane 1 m farther from the colour camera than the 65 m it is from the depth
    camera: 66 m does not fit in uint16 mm and saturates, as the first version did."""
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    lens = Intrinsics(64, 48, K, np.zeros(8))
    d2c = np.eye(4)
    d2c[2, 3] = 1.0
    depth = np.full((48, 64), 65000, np.uint16)
    depth[:, :32] = 64000                   # 65 m in the colour camera: fits
    f = FactoryCalibration(lens, lens, d2c)
    got = register_depth(depth, f, K, (64, 48))
    np.testing.assert_array_equal(got, _baseline().register_depth(depth, f, K, (64, 48)))
    assert np.all(got[3:-3, 36:-3] == 65535) and np.all(got[3:-3, 3:28] == 65000)


@pytest.mark.skipif(not (REAL / "depth_0000.png").is_file(), reason="../shared/data/real/azure_kinect is absent")
def test_byte_identical_to_the_baseline_on_the_real_kinect_frame(path):
    from capture.mkv import kinect_calibration
    f = kinect_calibration(json.loads((REAL / "calibration.json").read_text()), "720P", "NFOV_UNBINNED")
    depth = cv2.imread(str(REAL / "depth_0000.png"), cv2.IMREAD_UNCHANGED)
    K_opt = optimal_intrinsics(f.color.K, f.color.dist, *f.color.size)
    want = _baseline().register_depth(depth, f, K_opt, f.color.size)
    assert (want > 0).mean() > 0.4
    np.testing.assert_array_equal(register_depth(depth, f, K_opt, f.color.size), want)


def test_rays_saved_by_one_process_are_the_ones_computed(tmp_path):
    """What finalize's workers share: the file gives back exactly the computed rays, and a
    file for another lens is refused with a line naming it."""
    f, _ = _rig((64, 48), (40, 36))
    path = tmp_path / "rays.npz"
    save_depth_rays(f.depth, path)
    rays, valid = depth_rays(f.depth)
    with np.load(path) as saved:
        np.testing.assert_array_equal(saved["rays"], rays)
        np.testing.assert_array_equal(saved["valid"], valid)
    other = Intrinsics(20, 10, [[18, 0, 9.5], [0, 18, 4.5], [0, 0, 1]], np.zeros(8))
    with pytest.raises(ValueError, match="rays.npz"):
        load_depth_rays(other, path)
