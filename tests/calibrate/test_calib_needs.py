"""How many more views each camera needs (calibrate.needs): analytic cases — counts against the
rig's own threshold, board normals at known angles, corners at known places."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibrate.camera import project, transform_points
from calibrate.needs import (DEPTH_TO_COLOR_MIN_TILT_SPREAD_DEG, DEPTH_TO_COLOR_MIN_VIEWS, MIN_BOARD_SPAN,
                             ViewGeometry, board_normal, board_span, camera_needs, edge_coverage, rig_needs,
                             tilt_spread_deg)
from calibrate.rig import RigConfig
from calibrate.targets import parse_board

SIZE = (1920, 1080)


def _normal(tilt_deg: float, axis_deg: float = 0.0) -> np.ndarray:
    """The optical axis's opposite direction turned by ``tilt_deg`` about an in-plane axis."""
    a = np.radians(axis_deg)
    return Rotation.from_rotvec(np.radians(tilt_deg) * np.array([np.cos(a), np.sin(a), 0])).apply([0, 0, 1.0])


def _grid(x0, y0, x1, y1, n=5) -> np.ndarray:
    gx, gy = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    return np.c_[gx.ravel(), gy.ravel()]


BIG_EVERYWHERE = [_grid(0, 0, SIZE[0] - 1, SIZE[1] - 1, 10)]        # reaches every border cell


def _views(tilts_deg, corners=None, axis_step_deg=37.0):
    """Boards tilted by ``tilts_deg``, view i about the in-plane axis at i × ``axis_step_deg``."""
    corners = corners if corners is not None else BIG_EVERYWHERE[0]
    return [ViewGeometry(corners, _normal(t, axis_step_deg * i)) for i, t in enumerate(tilts_deg)]


def test_tilt_spread_is_the_largest_angle_between_normals():
    assert tilt_spread_deg([_normal(0), _normal(25)]) == pytest.approx(25.0)
    # two boards tilted 15° about opposite directions of one axis are 30° apart
    assert tilt_spread_deg([_normal(15, 0), _normal(15, 180), _normal(5, 90)]) == pytest.approx(30.0)
    assert tilt_spread_deg([_normal(40)]) == 0.0 and tilt_spread_deg([]) == 0.0


def test_edge_coverage_and_board_span():
    assert edge_coverage(BIG_EVERYWHERE, SIZE) == 1.0
    assert edge_coverage([_grid(800, 400, 1100, 650)], SIZE) == 0.0            # the middle only
    top_row = np.c_[np.arange(10) * 192 + 96, np.full(10, 50)]
    assert edge_coverage([top_row], SIZE) == pytest.approx(10 / 36)           # 36 cells in the ring
    assert board_span(np.array([[0, 0], [0.2 * SIZE[0], 0.2 * SIZE[1]]]), SIZE) == pytest.approx(0.2)


def test_lens_needs_follow_the_rigs_threshold():
    need = RigConfig().min_views_for_intrinsics
    for n in (0, 1, need - 1, need, need + 5):
        c = camera_needs("cam0", SIZE, _views([30.0 * (i % 2) for i in range(n)]), None)
        assert c.lens_views == n and c.lens_more == max(0, need - n)
    assert camera_needs("cam0", SIZE, _views([0, 30, 0]), None, min_views_for_intrinsics=4).lens_more == 1


def test_lens_kinds_say_what_is_missing():
    small_centre = _grid(900, 500, 1000, 560)                              # span ≈ 0.053 < MIN_BOARD_SPAN
    assert board_span(small_centre, SIZE) < MIN_BOARD_SPAN
    c = camera_needs("cam0", SIZE, _views([20, 22, 21], small_centre, axis_step_deg=0), None)
    assert c.lens_kinds == ("tilted", "closer", "near the image edges") and c.tilt_spread_deg < 20
    c = camera_needs("cam0", SIZE, _views([0, 30, 30]), None)
    assert c.lens_kinds == () and c.tilt_spread_deg == pytest.approx(30.0)


def test_depth_to_color_needs_count_and_tilt_spread():
    m = DEPTH_TO_COLOR_MIN_VIEWS
    spread = DEPTH_TO_COLOR_MIN_TILT_SPREAD_DEG
    at_one_tilt = camera_needs("cam1", SIZE, _views([0] * 12), [ViewGeometry(BIG_EVERYWHERE[0], _normal(10))] * m)
    assert at_one_tilt.d2c_views == m and at_one_tilt.d2c_more == 1 and at_one_tilt.d2c_kinds[0] == "tilted"
    tilted = [0.0, spread + 1] + [5.0] * (m - 2)
    ok = camera_needs("cam1", SIZE, _views([0] * 12), _views(tilted))
    assert ok.d2c_more == 0 and ok.d2c_ready and ok.d2c_tilt_spread_deg >= spread
    few = camera_needs("cam1", SIZE, _views([0] * 12), _views(tilted[:2]))
    assert few.d2c_more == m - 2
    none = camera_needs("cam1", SIZE, _views([0] * 12), [])
    assert none.d2c_more == m
    no_ir = camera_needs("cam1", SIZE, _views([0] * 12), None)
    assert not no_ir.ir and not no_ir.d2c_ready


def test_text_says_how_many_more():
    need = RigConfig().min_views_for_intrinsics
    c = camera_needs("cam2", SIZE, _views([0, 30, 0]), _views([0, 30]))
    assert c.text() == (f"cam2: needs {need - 3} more views for its lens / "
                        f"{DEPTH_TO_COLOR_MIN_VIEWS - 2} more for depth→colour")
    c = camera_needs("cam2", SIZE, _views([0, 30] * need), None)
    assert c.text() == f"cam2: lens: enough ({2 * need} views); depth→colour: IR not delivered by this rig"
    r = rig_needs({"a": SIZE, "b": SIZE}, {"a": _views([0] * need)}, None)
    assert r["a"].lens_more == 0 and r["b"].lens_more == need and r["b"].text().startswith(f"b: needs {need} more")


def test_board_normal_recovers_a_known_pose():
    board = parse_board("charuco:7x5:0.12:0.09:DICT_5X5_100")
    K = np.array([[918.0, 0, 955.0], [0, 917.0, 551.0], [0, 0, 1]])
    dist = np.array([0.08, -0.06, 0.0, 0.0, 0.01])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(28) * np.array([0.6, 0.8, 0])).as_matrix()
    T[:3, 3] = [-0.3, -0.2, 2.5]
    uv = project(transform_points(T, board.object_points()), K, dist)
    n = board_normal(board.object_points(), uv, K, dist)
    assert np.degrees(np.arccos(np.clip(n @ T[:3, 2], -1, 1))) < 0.01
    assert board_normal(board.object_points()[:3], uv[:3], K, dist) is None
