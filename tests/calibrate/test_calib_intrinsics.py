"""Board targets and single-camera intrinsics: real images with published figures, synthetic
observations with ground truth, and the extremes (degenerate, sparse, noisy, distorted)."""
from __future__ import annotations

import argparse
import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.cli import board_command, intrinsics_command
from calibrate.intrinsics import (IntrinsicsConfig, IntrinsicsResult, View, add_intrinsics_parser,
                                  calibrate_intrinsics, views_from_images)
from calibrate.targets import add_board_parser, detect, parse_board, render_board
from sim.board_observations import BOARD, KINECT, LENSES, PLAIN, independent_views, lens_views
from sim.kinect import NOMINAL_COLOR

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
needs_chess = pytest.mark.skipif(not (REAL / "opencv_chess").is_dir(),
                                 reason="../shared/data/real/opencv_chess (OpenCV sample images) is absent")
needs_charuco = pytest.mark.skipif(not (REAL / "charuco").is_dir(),
                                   reason="../shared/data/real/charuco (OpenCV tutorial images) is absent")
CHARUCO = "charuco:5x7:0.04:0.02:DICT_6X6_250"

def _errors(result, K):
    """Relative focal errors (fraction) and principal-point errors (px)."""
    return (result.K[0, 0] / K[0, 0] - 1, result.K[1, 1] / K[1, 1] - 1,
            result.K[0, 2] - K[0, 2], result.K[1, 2] - K[1, 2])


def _within_reported_std(result, K, n_sigma=4.0):
    """Errors against the truth are explained by the reported uncertainty (no confident wrong answer)."""
    s = {k: result.sigma(k) for k in ("fx", "fy", "cx", "cy")}
    truth = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    est = {"fx": result.K[0, 0], "fy": result.K[1, 1], "cx": result.K[0, 2], "cy": result.K[1, 2]}
    for k in truth:
        assert abs(est[k] - truth[k]) <= n_sigma * s[k] + 1e-6 * truth[k], (k, est[k], truth[k], s[k])


# --- targets ----------------------------------------------------------------------------------

def test_parse_board_specs_and_errors():
    b = parse_board("checker:9x6:0.025")
    assert (b.kind, b.size, b.square_m, b.squares, b.n_corners) == ("checker", (9, 6), 0.025, (10, 7), 54)
    assert parse_board(b.spec) == b and not b.is_symmetric and parse_board("checker:8x6:0.03").is_symmetric
    c = parse_board(CHARUCO)
    assert (c.kind, c.size, c.marker_m, c.dictionary, c.corner_grid) == ("charuco", (5, 7), 0.02, "DICT_6X6_250", (4, 6))
    assert parse_board(c.spec) == c and parse_board(CHARUCO + ":legacy").legacy
    for bad, why in [("checker:9x6", "fields"), ("checker:9x6:25", "metres"), ("circles:4x11:0.02", "unknown kind"),
                     ("charuco:5x7:0.04:0.05:DICT_6X6_250", "smaller"), ("charuco:5x7:0.04:0.02:DICT_9X9", "dictionary"),
                     ("charuco:30x30:0.04:0.02:DICT_4X4_50", "markers"), ("checker:9by6:0.02", "COLSxROWS")]:
        with pytest.raises(ValueError, match=why):
            parse_board(bad)


def test_object_points_follow_the_board_frame():
    b = parse_board("checker:9x6:0.025")
    p = b.object_points()
    assert p.shape == (54, 3) and np.allclose(p[0], [0.025, 0.025, 0]) and np.allclose(p[8], [0.225, 0.025, 0])
    assert np.allclose(p[9], [0.025, 0.05, 0]) and np.allclose(b.object_points([53]), [[0.225, 0.15, 0]])
    c = parse_board(CHARUCO)
    ref = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250))
    assert np.allclose(c.object_points(), np.asarray(ref.getChessboardCorners()).reshape(-1, 3))
    with pytest.raises(ValueError, match="ids"):
        b.object_points([54])


@pytest.mark.parametrize("spec", ["checker:9x6:0.025", CHARUCO])
@pytest.mark.parametrize("angle_deg", [0, 90, 180, 250])
def test_detect_gives_each_physical_corner_the_same_id(spec, angle_deg):
    """A rendered board seen turned and in perspective: id k lands on object point k."""
    board = parse_board(spec)
    dpi = 60
    img, _ = render_board(board, dpi)
    sq_px = round(board.square_m / 0.0254 * dpi)
    margin = sq_px if board.kind == "checker" else sq_px // 2
    h, w = img.shape
    rot = np.vstack([cv2.getRotationMatrix2D((w / 2, h / 2), angle_deg, 0.9), [0, 0, 1]])
    H = np.array([[1, 0, 250], [0, 1, 250], [0, 0, 1.0]]) @ np.array([[1, 0.06, 0], [0.03, 1, 0], [2e-4, 1e-4, 1]]) @ rot
    seen = cv2.warpPerspective(img, H, (w + 500, h + 500), flags=cv2.INTER_AREA, borderValue=255)
    det = detect(board, cv2.cvtColor(seen, cv2.COLOR_GRAY2BGR))
    assert det is not None and det.orientation_known and det.corners.dtype == np.float64
    # rendered pixel of an object point: margin + x·(px per m); pixel centres at integers → −0.5
    src = board.object_points(det.ids)[:, :2] * (sq_px / board.square_m) + margin - 0.5
    expected = cv2.perspectiveTransform(src.reshape(-1, 1, 2), H).reshape(-1, 2)
    err = np.linalg.norm(expected - det.corners, axis=1)
    assert len(det) == board.n_corners and err.max() < 1.0, err.max()


def test_symmetric_chessboard_says_its_ids_may_be_reversed():
    board = parse_board("checker:8x6:0.025")
    img, _ = render_board(board, 60)
    det = detect(board, np.pad(img, 40, constant_values=255))
    assert det is not None and not det.orientation_known and len(det) == 48
    assert detect(board, np.full((200, 300), 255, np.uint8)) is None


def test_charuco_legacy_pattern_mismatch_names_the_spec_to_use():
    spec = "charuco:5x6:0.04:0.02:DICT_6X6_250"            # an even number of rows
    img = np.pad(render_board(spec + ":legacy", 60)[0], 50, constant_values=255)
    with pytest.raises(ValueError, match=r"matches charuco:5x6:0\.04:0\.02:DICT_6X6_250:legacy"):
        detect(parse_board(spec), img)
    assert len(detect(parse_board(spec + ":legacy"), img)) == 20


def test_detect_in_a_4k_image():
    """The chessboard search runs on a downscaled copy; corners are refined at full resolution."""
    board = parse_board("checker:9x6:0.025")
    img, _ = render_board(board, 250)
    sq_px = round(0.025 / 0.0254 * 250)
    H = np.array([[0.9, 0.1, 600], [-0.05, 0.95, 300], [5e-5, 2e-5, 1]])
    big = cv2.warpPerspective(img, H, (3840, 2160), flags=cv2.INTER_AREA, borderValue=255)
    det = detect(board, big)
    assert det is not None and det.image_size == (3840, 2160)
    src = board.object_points(det.ids)[:, :2] * (sq_px / board.square_m) + sq_px - 0.5
    expected = cv2.perspectiveTransform(src.reshape(-1, 1, 2), H).reshape(-1, 2)
    assert np.abs(expected - det.corners).max() < 0.5


def test_board_command_writes_a_png_that_prints_at_size(tmp_path, capsys):
    p = argparse.ArgumentParser()
    add_board_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["board", CHARUCO, "--out", str(tmp_path / "b.png"), "--dpi", "300"])
    assert board_command(args) == 0
    out = capsys.readouterr().out
    data = (tmp_path / "b.png").read_bytes()
    i = data.index(b"pHYs")
    ppm_x, ppm_y, unit = struct.unpack(">IIB", data[i + 4:i + 13])
    assert unit == 1 and ppm_x == ppm_y == round(300 / 0.0254)     # pixels per metre
    img = cv2.imread(str(tmp_path / "b.png"), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (7 * 472 + 472, 5 * 472 + 472)   # 40 mm = 472 px at 300 dpi, half-square margins
    assert "239.8 × 319.7 mm" in out and "square 39.963 mm" in out
    det = detect(parse_board(CHARUCO), cv2.resize(img, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA))
    assert det is not None and len(det) == 24


# --- real images ------------------------------------------------------------------------------

@needs_chess
def test_real_chessboard_reproduces_the_published_figures():
    """OpenCV tutorial settings (cornerSubPix half window 11, default 5-term model): RMS ≈ 0.41 px,
    fx ≈ 536 (facts.md)."""
    board = parse_board("checker:9x6:0.025")
    views = []
    for p in sorted((REAL / "opencv_chess").glob("left*.jpg")):
        det = detect(board, cv2.imread(str(p)), subpix_half_window_px=11)
        views.append(View(p.name, board.object_points(det.ids), det.corners))
    as_published = IntrinsicsConfig(models=("k1k2p1p2k3",), outlier_factor=float("inf"))
    r = calibrate_intrinsics(views, (640, 480), config=as_published)
    assert r.n_views == 13 and abs(r.rms_px - 0.41) < 0.05 and abs(r.K[0, 0] / 536 - 1) < 0.01
    # Most of that RMS is one view: left02's squares (22 px) are smaller than the 23 px window.
    r = calibrate_intrinsics(views, (640, 480), config=IntrinsicsConfig(models=("k1k2p1p2k3",)))
    assert list(r.rejected_views) == ["left02.jpg"] and r.rms_px < 0.3


@needs_chess
def test_real_chessboard_through_the_command_line(tmp_path, capsys):
    """Our default detection (window scaled to the squares) halves the RMS; fx stays within 1 %."""
    p = argparse.ArgumentParser()
    add_intrinsics_parser(p.add_subparsers(dest="command"))
    out = tmp_path / "intr.json"
    args = p.parse_args(["intrinsics", "--images", str(REAL / "opencv_chess" / "left*.jpg"),
                         "--board", "checker:9x6:0.025", "--out", str(out)])
    assert intrinsics_command(args) == 0
    table = capsys.readouterr().out
    assert "holdout_px" in table and "k1k2p1p2k3" in table and "*" in table
    d = json.loads(out.read_text())
    for key in ("image_size", "K", "dist", "model", "rms_px", "per_view_rms_px", "std", "n_views",
                "candidates", "rejected_views"):
        assert key in d
    assert d["image_size"] == [640, 480] and d["n_views"] == 13 and d["rejected_views"] == {}
    assert d["rms_px"] < 0.25 and abs(d["K"][0][0] / 536 - 1) < 0.01
    assert set(d["per_view_rms_px"]) == {f"left{i:02d}.jpg" for i in range(1, 15) if i != 10}
    assert [c["model"] for c in d["candidates"]] == ["k1k2", "k1k2p1p2", "k1k2p1p2k3", "rational"]
    assert set(d["std"]) >= {"fx", "fy", "cx", "cy", "k1", "k2"} and d["std"]["fx"] < 1.0
    r = IntrinsicsResult.load(out)
    assert r.model == d["model"] and np.allclose(r.K, d["K"])
    # ids follow the physical corners: every board is seen from its printed side
    assert all(T[2, 2] > 0 for T in r.board_to_camera.values())


@needs_charuco
def test_real_charuco_tutorial_images():
    """Five views, small tilts: a sensible fit, with its weak focal length said out loud."""
    views, size, skipped = views_from_images(sorted((REAL / "charuco").glob("*.jpg")), CHARUCO)
    assert size == (640, 480) and not skipped and len(views) == 5
    r = calibrate_intrinsics(views, size, board=CHARUCO)
    assert r.rms_px < 1.0 and 300 < r.K[0, 0] < 700 and 300 < r.K[1, 1] < 700
    assert any("uncertain" in w for w in r.warnings)


@needs_charuco
def test_four_real_charuco_views_are_answered_with_sigma_and_what_to_capture(tmp_path, capsys):
    """The tutorial's img_00..03 (board normals within 4° of each other): an answer with its σ,
    agreeing with the five-view answer within that σ, and warnings that say what to capture."""
    four = sorted((REAL / "charuco").glob("img_0[0-3].jpg"))
    views, size, _ = views_from_images(four, CHARUCO)
    r4 = calibrate_intrinsics(views, size, board=CHARUCO)
    r5 = calibrate_intrinsics(views_from_images(sorted((REAL / "charuco").glob("*.jpg")), CHARUCO)[0], size)
    assert r4.n_views == 4 and r4.k_model != "free"
    for k, v4, v5 in (("fx", r4.K[0, 0], r5.K[0, 0]), ("fy", r4.K[1, 1], r5.K[1, 1]), ("cx", r4.K[0, 2], r5.K[0, 2]),
                      ("cy", r4.K[1, 2], r5.K[1, 2])):
        assert 0 < r4.sigma(k) < 0.5 * v4 and abs(v4 - v5) <= r4.sigma(k), (k, v4, v5, r4.sigma(k))
    text = " ".join(r4.warnings)
    assert "same orientation" in text and "tilted 20–45° about different axes" in text
    assert "weak views: fitted with fx = fy" in text and "add at least 11 more" in text
    # the command line answers too (exit 0) and prints the warnings
    p = argparse.ArgumentParser()
    add_intrinsics_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["intrinsics", "--images", *map(str, four), "--board", CHARUCO, "--out", str(tmp_path / "i.json")])
    assert intrinsics_command(args) == 0
    out = capsys.readouterr().out
    assert f"fx {r4.K[0, 0]:.2f} ± {r4.sigma('fx'):.2f}" in out
    assert sum(line.startswith("warning: ") for line in out.splitlines()) == len(r4.warnings)
    assert IntrinsicsResult.load(tmp_path / "i.json").k_model == r4.k_model


@needs_charuco
def test_one_real_view_or_collinear_corners_are_refused_in_one_line():
    views, size, _ = views_from_images([REAL / "charuco" / "img_00.jpg"], CHARUCO)
    with pytest.raises(ValueError, match=r"^singular: 1 usable view, at least 2") as e:
        calibrate_intrinsics(views, size)
    assert "\n" not in str(e.value)
    views, size, _ = views_from_images(sorted((REAL / "charuco").glob("img_0*.jpg")), CHARUCO)
    row = [View(v.name, v.object_points[:4], v.image_points[:4]) for v in views]     # one row of the board
    row = [View(v.name, np.repeat(v.object_points, 2, 0), np.repeat(v.image_points, 2, 0)) for v in row]
    with pytest.raises(ValueError, match=r"^singular: 0 usable views.*img_00.jpg: corners are collinear") as e:
        calibrate_intrinsics(row, size)
    assert "\n" not in str(e.value)


# --- synthetic, with ground truth --------------------------------------------------------------

@pytest.mark.parametrize("lens", LENSES)
@pytest.mark.parametrize("noise", [0.1, 0.3, 0.5])
def test_synthetic_accuracy_and_model_choice(lens, noise):
    """20 tilted views spread over a 1080p image: fx, fy within 0.1 %, cx, cy within 1 px."""
    K = LENSES[lens][0]
    r = calibrate_intrinsics(lens_views(LENSES[lens], noise=noise, seed=1), LENSES[lens][2])
    dfx, dfy, dcx, dcy = _errors(r, K)
    assert max(abs(dfx), abs(dfy)) < 1e-3 and max(abs(dcx), abs(dcy)) < 1.0, (dfx, dfy, dcx, dcy)
    _within_reported_std(r, K)
    assert (r.model == "k1k2") if lens == "plain" else (r.model != "k1k2")
    assert r.rms_px == pytest.approx(noise * np.sqrt(2), rel=0.1) and not r.rejected_views


@pytest.mark.parametrize("lens", LENSES)
def test_noiseless_views_recover_the_lens_exactly(lens):
    K, _, size = LENSES[lens]
    r = calibrate_intrinsics(lens_views(LENSES[lens], n=12, noise=0.0), size)
    assert r.model == ("k1k2" if lens == "plain" else "rational") and r.rms_px < 1e-3
    assert np.allclose(r.K, K, rtol=1e-5, atol=1e-3)


def test_two_pixel_noise_is_honest():
    K, _, size = KINECT
    r = calibrate_intrinsics(lens_views(KINECT, noise=2.0, seed=2), size)
    _within_reported_std(r, K)
    assert r.rms_px == pytest.approx(2.0 * np.sqrt(2), rel=0.1) and not r.rejected_views


def test_fronto_parallel_views_are_refused():
    """Fronto-parallel boards leave the focal length traded against the distance: singular."""
    views = lens_views(PLAIN, n=12, noise=0.2, tilt_deg=(0, 0), roll_deg=0, fill=0.4)
    with pytest.raises(ValueError, match=r"^singular: f[xy] = .*best-determined camera matrix"):
        calibrate_intrinsics(views, PLAIN[2])


@pytest.mark.parametrize("n_views", [3, 4])
def test_weak_views_sigma_is_honest_against_truth(n_views):
    """Nearly parallel boards from an independent generator, twelve lenses: the reported σ
    explains the true error (normalised errors of about unit spread, none beyond 3.5 σ), and is
    not inflated either."""
    z, constrained = [], 0
    for seed in range(12):
        K, _, views, size = independent_views(seed, n_views)
        r = calibrate_intrinsics(views, size, config=IntrinsicsConfig(models=("k1k2",)))
        constrained += r.k_model != "free"
        z.append([(r.K[0, 0] - K[0, 0]) / r.sigma("fx"), (r.K[1, 1] - K[1, 1]) / r.sigma("fy"),
                  (r.K[0, 2] - K[0, 2]) / r.sigma("cx"), (r.K[1, 2] - K[1, 2]) / r.sigma("cy")])
    z = np.abs(np.array(z))
    assert constrained >= 3, "the generator is meant to give weak views"
    # a Gaussian leaves 4.6 % beyond 2 σ and 0.05 % beyond 3.5 σ (fx, fy, cx, cy of a lens correlate)
    assert z.max() < 3.5 and np.all(np.mean(z <= 2, axis=0) >= 0.8), z.round(2)
    rms = np.sqrt(np.mean(z ** 2, axis=0))
    assert np.all((rms > 0.3) & (rms < 1.5)), rms


def test_linearised_sigma_matches_opencv_for_the_free_camera_matrix():
    """The station's own Jacobian covariance against calibrateCameraExtended's deviations."""
    K, dist, views, size = independent_views(3, 8, spread_deg=20)
    r = calibrate_intrinsics(views, size, config=IntrinsicsConfig(models=("k1k2",)))
    assert r.k_model == "free"
    std_cv = cv2.calibrateCameraExtended([v.object_points.astype(np.float32) for v in views],
                                         [v.image_points.astype(np.float32) for v in views], size, r.K.copy(),
                                         r.dist.copy(), flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
                                         | cv2.CALIB_ZERO_TANGENT_DIST)[5].ravel()
    for i, k in enumerate(("fx", "fy", "cx", "cy", "k1", "k2")):
        assert r.std[k] == pytest.approx(std_cv[i if i < 4 else i], rel=0.05), k


def test_a_fixed_principal_point_reports_its_assumed_spread():
    K, _, views, size = independent_views(5, 3, spread_deg=0.5)
    cfg = IntrinsicsConfig(models=("k1k2",), k_models=("centred",))
    r = calibrate_intrinsics(views, size, config=cfg)
    assert r.k_model == "centred" and np.allclose(r.K[:2, 2], [(size[0] - 1) / 2, (size[1] - 1) / 2])
    assert r.std["cx"] == pytest.approx(cfg.centre_prior_std_rel * size[0])
    assert r.std["cy"] == pytest.approx(cfg.centre_prior_std_rel * size[1])
    blind = calibrate_intrinsics(views, size, config=IntrinsicsConfig(models=("k1k2",), k_models=("centred",),
                                                                      centre_prior_std_rel=0.0,
                                                                      aspect_prior_std_rel=0.0))
    # the same estimate; the assumption's share of the focal σ is what fixing costs
    assert blind.K[0, 0] == pytest.approx(r.K[0, 0]) and blind.std["fx"] < r.std["fx"]


def test_three_views_work_with_looser_bounds():
    K, _, size = PLAIN
    r = calibrate_intrinsics(lens_views(PLAIN, n=3, noise=0.2, seed=3), size)
    assert r.n_views == 3 and any("only 3 views" in w for w in r.warnings)
    _within_reported_std(r, K)
    dfx, dfy, dcx, dcy = _errors(r, K)
    assert max(abs(dfx), abs(dfy)) < 0.01 and max(abs(dcx), abs(dcy)) < 10


def test_fewer_than_two_usable_views_are_refused():
    views = lens_views(PLAIN, n=3, noise=0.2)
    views[2] = View("few", views[2].object_points[:4], views[2].image_points[:4])
    views[1] = View("fewer", views[1].object_points[:3], views[1].image_points[:3])
    with pytest.raises(ValueError, match="singular: 1 usable view, .*fewer: 3 corners.*few: 4 corners"):
        calibrate_intrinsics(views, PLAIN[2])


def test_two_views_are_answered():
    K, _, size = PLAIN
    r = calibrate_intrinsics(lens_views(PLAIN, n=2, noise=0.2, seed=3), size)
    assert r.n_views == 2 and any("only 2 views" in w for w in r.warnings)
    _within_reported_std(r, K)


@pytest.mark.parametrize("k1,k2", [(-0.5, 0.15), (0.5, 0.0)])
def test_strong_distortion(k1, k2):
    """|k1| = 0.5: a wide barrel lens (k2 keeps it from folding over) and a strong pincushion."""
    K = np.array([[900.0, 0, 959.5], [0, 900.0, 539.5], [0, 0, 1]])
    lens = (K, np.array([k1, k2, 0, 0, 0]), (1920, 1080))
    r = calibrate_intrinsics(lens_views(lens, noise=0.2, seed=4, fill=0.45), lens[2])
    dfx, dfy, dcx, dcy = _errors(r, K)
    assert max(abs(dfx), abs(dfy)) < 1e-3 and max(abs(dcx), abs(dcy)) < 1.0, (dfx, dfy, dcx, dcy)
    assert abs(r.dist[0] - k1) < 0.01 and r.model in ("k1k2", "k1k2p1p2"), (r.dist, r.model)
    _within_reported_std(r, K)


def test_board_only_at_the_image_edges():
    K, _, size = KINECT
    r = calibrate_intrinsics(lens_views(KINECT, noise=0.2, seed=5, where="edges", fill=0.35), size)
    _within_reported_std(r, K)
    dfx, dfy, dcx, dcy = _errors(r, K)
    assert max(abs(dfx), abs(dfy)) < 2e-3 and max(abs(dcx), abs(dcy)) < 2.0


def test_tiny_far_board_is_flagged_or_refused():
    K, _, size = PLAIN
    small = parse_board("checker:9x6:0.025")
    views = lens_views(PLAIN, n=10, noise=0.3, seed=6, board=small, fill=0.06, tilt_deg=(10, 30))
    try:
        r = calibrate_intrinsics(views, size)
    except ValueError as e:
        assert str(e).startswith("singular")
        return
    assert any("uncertain" in w for w in r.warnings)
    _within_reported_std(r, K)


def test_4k_images():
    K4 = NOMINAL_COLOR.K.copy()
    K4[:2] *= 2
    K4[:2, 2] += 0.5                      # pixel centres at integers: scaling by 2 shifts by ½ px
    lens = (K4, NOMINAL_COLOR.dist, (3840, 2160))
    r = calibrate_intrinsics(lens_views(lens, noise=0.3, seed=7), lens[2])
    dfx, dfy, dcx, dcy = _errors(r, K4)
    assert max(abs(dfx), abs(dfy)) < 1e-3 and max(abs(dcx), abs(dcy)) < 1.0 and r.model != "k1k2"
    _within_reported_std(r, K4)


def test_outlier_view_is_rejected_and_named():
    K, _, size = PLAIN
    views = lens_views(PLAIN, noise=0.2, seed=8)
    rng = np.random.default_rng(9)
    bad = views[7]
    angle = rng.uniform(0, 2 * np.pi, len(bad.image_points))
    views[7] = View(bad.name, bad.object_points, bad.image_points + 20 * np.c_[np.cos(angle), np.sin(angle)])
    r = calibrate_intrinsics(views, size)
    assert list(r.rejected_views) == [bad.name] and "outlier" in r.rejected_views[bad.name]
    assert bad.name not in r.per_view_rms_px and r.n_views == 19
    dfx, dfy, dcx, dcy = _errors(r, K)
    assert max(abs(dfx), abs(dfy)) < 1e-3 and max(abs(dcx), abs(dcy)) < 1.0


def test_result_json_round_trip(tmp_path):
    r = calibrate_intrinsics(lens_views(PLAIN, n=8, noise=0.2), PLAIN[2], board=BOARD.spec)
    r.save(tmp_path / "i.json")
    back = IntrinsicsResult.load(tmp_path / "i.json")
    assert np.allclose(back.K, r.K) and np.allclose(back.dist, r.dist) and back.model == r.model
    assert back.per_view_rms_px == r.per_view_rms_px and back.board == BOARD.spec
    assert [c.model for c in back.candidates] == [c.model for c in r.candidates]
    with pytest.raises(ValueError, match="not an intrinsics result"):
        IntrinsicsResult.from_dict({"K": []})
