"""The camera model against OpenCV and against itself."""
import cv2
import numpy as np
import pytest

from calibrate.camera import (distort, invert_pose, look_at, optimal_intrinsics, pixel_rays, project,
                              rotation_angle_deg, undistort_pixels)
from sim.kinect import NOMINAL_COLOR, NOMINAL_DEPTH

LENSES = {
    "brown": (np.array([[500.0, 0, 320], [0, 502, 240], [0, 0, 1]]), np.array([-0.2, 0.05, 0.001, 0.001, 0.0]), (640, 480)),
    "kinect_color": (NOMINAL_COLOR.K, NOMINAL_COLOR.dist, NOMINAL_COLOR.size),
    "kinect_depth": (NOMINAL_DEPTH.K, NOMINAL_DEPTH.dist, NOMINAL_DEPTH.size),
}


@pytest.mark.parametrize("lens", LENSES)
def test_project_matches_opencv(lens):
    K, d, _ = LENSES[lens]
    rng = np.random.default_rng(1)
    P = rng.uniform([-0.8, -0.5, 1], [0.8, 0.5, 3], (500, 3))
    ours = project(P, K, d)
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, np.r_[d, np.zeros(8 - d.size)])
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-9)


@pytest.mark.parametrize("lens", LENSES)
def test_pixel_rays_reproject_to_their_pixels(lens):
    K, d, (w, h) = LENSES[lens]
    rays, valid = pixel_rays(K, d, w, h)
    assert valid.all()
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    back = project(rays.reshape(-1, 3)[::97], K, d)
    np.testing.assert_allclose(back, np.c_[u.ravel(), v.ravel()][::97], atol=0.01)


def test_undistort_reports_pixels_that_do_not_invert():
    K = np.array([[300.0, 0, 320], [0, 300, 240], [0, 0, 1]])
    d = np.array([-1.5, 0, 0, 0, 0])   # r(1 − 1.5 r²) peaks at r = 0.471: no pixel beyond x ≈ 414 has a ray
    r = np.linspace(0, 1, 1001)
    peak_px = K[0, 2] + K[0, 0] * distort(np.c_[r, 0 * r], d)[:, 0].max()
    _, ok = undistort_pixels(np.array([[320.0, 240.0], [peak_px - 5, 240.0], [630.0, 240.0]]), K, d)
    assert ok.tolist() == [True, True, False]


def test_optimal_intrinsics_agrees_with_opencv_on_an_ordinary_lens():
    K, d, size = LENSES["brown"]
    for alpha in (0.0, 1.0):
        ours = optimal_intrinsics(K, d, *size, alpha=alpha)
        ref, _ = cv2.getOptimalNewCameraMatrix(K, d, size, alpha, size)
        np.testing.assert_allclose(ours, ref, atol=0.1)


def test_optimal_intrinsics_alpha0_leaves_no_invalid_pixel_on_the_kinect_lens():
    K, d, (w, h) = LENSES["kinect_color"]
    Kn = optimal_intrinsics(K, d, w, h)
    # every corner of the undistorted image must map inside the distorted one
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    rays = np.c_[(corners - Kn[:2, 2]) / np.diag(Kn)[:2], np.ones(4)]
    px = project(rays, K, d)
    assert (px >= -0.5).all() and (px[:, 0] <= w - 0.5).all() and (px[:, 1] <= h - 0.5).all()
    assert 0.9 < Kn[0, 0] / K[0, 0] < 1.2          # a zoom, not OpenCV's divergent 4× (see docstring)


def test_look_at_and_pose_helpers():
    T = look_at([1, 2, 3], [1, 5, 3])
    np.testing.assert_allclose(T[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-12)   # looks along +y
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, -1, 0], atol=1e-12)  # world up is image up
    np.testing.assert_allclose(invert_pose(T) @ T, np.eye(4), atol=1e-12)
    R = cv2.Rodrigues(np.array([0.0, 0.0, np.deg2rad(179.9)]))[0]
    assert rotation_angle_deg(R) == pytest.approx(179.9, abs=1e-9)
