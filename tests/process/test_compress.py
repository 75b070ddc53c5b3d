"""Compression benchmark (issue 9): depth packings, H.265 video, Draco meshes."""
from __future__ import annotations

import numpy as np
import pytest

from process.compress import packing as pk

ALL_DEPTH_MM = np.arange(65536, dtype=np.uint16)


# --- packing -------------------------------------------------------------------------------

@pytest.mark.parametrize("bits", [8, 12])
def test_y_codes_round_trip_exactly(bits):
    codes = np.arange(1 << bits)
    assert np.array_equal(pk.pack_y(pk.unpack_y_exact_mm(codes, bits), bits), codes)


@pytest.mark.parametrize("bits,bound_mm", [(8, 3360 / 254 / 2), (12, 3360 / 4094 / 2)])
def test_y_dequantisation_error_is_half_a_step(bits, bound_mm):
    inside = ALL_DEPTH_MM[(ALL_DEPTH_MM >= 500) & (ALL_DEPTH_MM <= 3860)]
    err = np.abs(pk.unpack_y_exact_mm(pk.pack_y(inside, bits), bits) - inside)
    assert err.max() <= bound_mm + 1e-9
    assert err.max() > 0.9 * bound_mm   # the bound is tight, not loose
    # outside the range (and depth 0, "no measurement") code 0 decodes to 0
    outside = np.array([0, 1, 499, 3861, 65535], np.uint16)
    assert not pk.pack_y(outside, bits).any() and not pk.unpack_y(pk.pack_y(outside, bits), bits).any()


@pytest.mark.parametrize("bits", [8, 10, 12])
def test_yuv_round_trips_all_65536_depths(bits):
    planes = pk.pack_yuv(ALL_DEPTH_MM, bits)
    assert planes.max() == (1 << bits) - 1 and planes.min() == 0
    assert np.array_equal(pk.unpack_yuv(planes, bits), ALL_DEPTH_MM)


def test_yuv_waves_are_continuous_unlike_byte_split():
    # neighbouring depths never differ by more than one code in U or V: no edge for the DCT
    planes = pk.pack_yuv(ALL_DEPTH_MM, 10).astype(int)
    assert np.abs(np.diff(planes[1:], axis=1)).max() == 1
    assert np.abs(np.diff(pk.pack_split(ALL_DEPTH_MM)[1].astype(int))).max() == 255
    assert np.array_equal(pk.unpack_split(pk.pack_split(ALL_DEPTH_MM)), ALL_DEPTH_MM)


def test_yuv_survives_noise_a_byte_split_does_not():
    rng = np.random.default_rng(0)
    d = ALL_DEPTH_MM
    planes = pk.pack_yuv(d, 10).astype(int)
    # within the 15.5-code margin on Y and ±2 codes on U, V: depth off by at most 2 mm (one code = 1 mm)
    noisy = planes + np.stack([rng.integers(-15, 16, d.size), rng.integers(-2, 3, d.size), rng.integers(-2, 3, d.size)])
    err = np.abs(pk.unpack_yuv(np.clip(noisy, 0, 1023), 10).astype(int) - d)
    assert pk.yuv_margin_codes(10) == 15.5
    interior = (d > 64) & (d < 65536 - 64)      # clipping at the ends of the range is not noise
    assert err[interior].max() <= 2
    # one code on Y of a byte split costs 256 mm
    split = pk.pack_split(d).astype(int)
    split[0] = np.clip(split[0] + 1, 0, 255)
    assert np.abs(pk.unpack_split(split.astype(np.uint8)).astype(int) - d)[d < 65280].min() == 256


# --- H.265 video ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def depth_clip(sim_capture):
    """8 real depth frames: the 4 cameras × 2 frames of the simulated session, one clip."""
    from capture.session import open_session
    s = open_session(sim_capture)
    return [s.read_depth(c, n) for c in s.camera_names for n in (1, 2)]


def test_video_low_qp_is_close_to_input():
    from process.compress.video import encode_decode
    yy, xx = np.mgrid[0:96, 0:128]
    seq = [(1500 + 5 * xx + 3 * yy + i).astype(np.uint16) for i in range(4)]
    c = encode_decode([pk.pack_yuv(s, 10) for s in seq], 1, "yuv444p10le")
    err_mm = np.abs(np.stack([pk.unpack_yuv(f, 10) for f in c.frames]).astype(int) - np.stack(seq))
    assert err_mm.max() <= 8 and c.size_bytes > 0   # a few codes of 1 mm each, not periods (2048 mm)
    y = encode_decode([pk.pack_y(s, 8) for s in seq], 1, "gray")
    assert np.abs(np.stack(y.frames).astype(int) - np.stack([pk.pack_y(s, 8) for s in seq])).max() <= 2


@pytest.mark.parametrize("packing,pix_fmt", [("yuv", "yuv444p10le"), ("y", "gray")])
def test_bitrate_falls_as_qp_rises(depth_clip, packing, pix_fmt):
    from process.compress.video import encode_decode
    planes = [pk.pack_yuv(d, 10) if packing == "yuv" else pk.pack_y(d, 8) for d in depth_clip]
    sizes = [encode_decode(planes, qp, pix_fmt).size_bytes for qp in (5, 15, 25, 35, 45)]
    assert all(a > b for a, b in zip(sizes, sizes[1:])), sizes


def test_main12_y_only_point():
    from process.compress.video import encode_decode, main12_available
    if not main12_available():
        pytest.skip("this libx265 build has no 12-bit (Main12) input formats")
    yy, xx = np.mgrid[0:64, 0:96]
    seq = [(1000 + 7 * xx + 2 * yy + 3 * i).astype(np.uint16) for i in range(3)]
    codes = [pk.pack_y(s, 12) for s in seq]
    c = encode_decode(codes, 1, "gray12le")
    assert c.frames[0].dtype == np.uint16 and c.frames[0].max() < 4096
    # 12-bit codes of 0.82 mm: a few codes of codec error are ~mm, far under the 8-bit 13.2 mm step
    err_mm = np.abs(np.stack([pk.unpack_y_exact_mm(f, 12) for f in c.frames]) - np.stack(seq))
    assert err_mm.max() < 13.2 / 2


def test_colour_yuv420p_qp30():
    from process.compress.video import encode_decode
    yy, xx = np.mgrid[0:96, 0:128]
    img = np.stack([xx * 2, yy * 2, (xx + yy)], -1).astype(np.uint8)
    c = encode_decode([img, img], 30, "yuv420p")
    assert c.frames[0].shape == img.shape
    assert np.abs(c.frames[0].astype(int) - img).mean() < 8
    assert c.size_bytes < img.nbytes * 2 / 10    # a smooth image compresses by >10×


# --- Draco ---------------------------------------------------------------------------------

def _grid_mesh(n=30):
    yy, xx = np.mgrid[0:n, 0:n].astype(float)
    v = np.stack([xx.ravel() * 0.05, yy.ravel() * 0.05, 0.1 * np.sin(xx.ravel() / 4)], 1)
    i = (yy[:-1, :-1] * n + xx[:-1, :-1]).astype(int).ravel()
    t = np.concatenate([np.stack([i, i + 1, i + n], 1), np.stack([i + 1, i + n + 1, i + n], 1)])
    return v, t


def _nearest_error(a, b):
    from scipy.spatial import cKDTree
    return np.abs(a - b[cKDTree(b).query(a)[1]]).max()


@pytest.mark.parametrize("bits", [0, 2, 4, 8, 14])
def test_draco_within_its_quantisation(bits):
    from geometry.draco import draco_round_trip, quantisation_bound
    v, t = _grid_mesh()
    c = draco_round_trip(v, t, bits)
    dv, dt, size = c.vertices, c.triangles, c.size_bytes
    assert len(dt) == len(t) and size > 0
    # every decoded vertex is within the per-coordinate bound of some input vertex
    bound = (0.05 * 29) / ((1 << bits) - 1) / 2 if bits else 1.45 * 2.0 ** -24
    assert quantisation_bound(v, bits) == pytest.approx(bound)
    if bits == 0:   # lossless: exactly float32 of an input vertex
        assert _nearest_error(dv, v.astype(np.float32).astype(np.float64)) == 0
    elif bits >= 8:  # coarse grids merge vertices: only check where steps are finer than the grid
        assert _nearest_error(dv, v) <= bound * 1.0001


def test_draco_size_grows_with_bits():
    from geometry.draco import draco_round_trip
    v, t = _grid_mesh()
    # from 8 bits on (steps finer than the 5 cm grid) more bits cost more; at 2–4 bits vertices
    # merge and the connectivity coder sees degenerate triangles, so size need not be monotone there
    sizes = [draco_round_trip(v, t, q).size_bytes for q in (8, 14)]
    assert sizes[0] < sizes[1], sizes
    assert draco_round_trip(v, t, 0).size_bytes > sizes[-1]   # float32 positions cost more than 14 bits


def test_draco_ladder_decimates_to_95_and_99_pct():
    from process.compress.mesh import draco_ladder
    from geometry.mesh import Mesh
    v, t = _grid_mesh(40)
    pts = list(draco_ladder(Mesh(v, t, None, None, None), bits=(0,), timeout_s=None))
    assert [p.reduction_pct for p in pts] == [95, 99]
    for p in pts:   # lossless Draco keeps the decimated triangle count: round(T·(1 − r))
        assert len(p.coded.triangles) <= round(len(t) * (1 - p.reduction_pct / 100)) + 2
    assert pts[0].coded.size_bytes > pts[1].coded.size_bytes


# --- lossless ------------------------------------------------------------------------------

def test_delta_coding_is_a_bijection_on_uint16():
    rng = np.random.default_rng(0)
    d = np.concatenate([ALL_DEPTH_MM, rng.integers(0, 65536, 65536).astype(np.uint16)]).reshape(4, -1)
    assert np.array_equal(pk_delta_decode(pk_delta_encode(d)), d)


def pk_delta_encode(d):
    from process.compress.lossless import delta_encode
    return delta_encode(d)


def pk_delta_decode(d):
    from process.compress.lossless import delta_decode
    return delta_decode(d)


def test_lossless_coders_are_exact_and_beat_raw_on_real_depth(depth_clip):
    from process.compress.lossless import delta_compress, delta_decompress, png_decode, png_encode
    d = depth_clip[0]
    png, zst = png_encode(d), delta_compress(d)
    assert np.array_equal(png_decode(png), d) and np.array_equal(delta_decompress(zst, d.shape), d)
    assert len(png) < d.nbytes and len(zst) < d.nbytes


# --- CLI -----------------------------------------------------------------------------------
def _json_out(capsys):
    import json
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def sim_truth(sim_capture, tmp_path_factory):
    import json
    from sim.truth import truth_calibration
    cal = tmp_path_factory.mktemp("compress") / "calibration.json"
    cal.write_text(json.dumps(truth_calibration(sim_capture)))
    return sim_capture, cal


def test_cli_lossless_pipeline_is_exact_and_bitrate_falls_with_qp(sim_truth, tmp_path, capsys):
    from process.cli import main
    session, cal = sim_truth
    out = tmp_path / "c"
    assert main(["compress", str(session), "--calibration", str(cal), "--pipelines", "h265-y,lossless",
                 "--qps", "5,45", "--colour-qp", "lossless", "--eval-frames", "1", "--voxel", "0.04",
                 "--scale", "0.1", "--n-random", "2", "--no-progress", "--out", str(out), "--json"]) == 0
    doc = _json_out(capsys)
    pts = {(p["pipeline"], p["setting"]): p for p in doc["points"]}
    assert set(pts) == {("h265-y", "QP 5"), ("h265-y", "QP 45"), ("lossless", "PNG 16-bit"),
                        ("lossless", "delta + zstd 3")}
    for key in (("lossless", "PNG 16-bit"), ("lossless", "delta + zstd 3")):
        # an uncompressed pipeline (lossless depth and colour) reconstructs exactly what it was given
        assert pts[key]["ssim"] == 1.0 and pts[key]["chamfer_m"] == 0.0 and pts[key]["rmse_m"] == 0.0
    lo, hi = pts[("h265-y", "QP 5")], pts[("h265-y", "QP 45")]
    assert lo["depth_mbps"] > hi["depth_mbps"] and lo["chamfer_m"] < hi["chamfer_m"] and lo["ssim"] > hi["ssim"]
    # near-lossless coding of 8-bit codes: mean error within the quantiser's half step (the
    # largest camera's: its sequence's depth range over 254 steps)
    step_mm = max((b - a) / 254 for a, b in (c["y_range_mm"] for c in doc["per_camera"].values()))
    assert lo["chamfer_m"] * 1e3 < step_mm / 2
    # the bitrate is the bytes of all cameras at 30 fps over the frames coded
    assert pts[("lossless", "PNG 16-bit")]["colour_mbps"] == doc["colour"]["mbps"] > 0
    assert doc["n_frames"] == 2 and doc["eval_frames"] == [1]
    for name in ("compress.json", "compress.md", "fig9_compression.png"):
        assert (out / name).stat().st_size > 0


def test_draco_pipeline_points_and_their_pareto_front(sim_truth):
    from process.compress.benchmark import CompressConfig, run_benchmark
    from process.scene import open_scene
    session, cal = sim_truth
    scene = open_scene(session, calibration=cal)
    doc = run_benchmark(scene, [1, 2], CompressConfig(pipelines=("draco",), draco_bits=(0, 4, 14), decimation_pct=(95,),
                                                      mesh_voxel_m=0.05, eval_frames=1, render_scale=0.1, n_random=2),
                        progress=False)
    pts = {p["quantization_bits"]: p for p in doc["points"]}
    assert set(pts) == {0, 4, 14} and all(p["reduction_pct"] == 95 for p in pts.values())
    assert pts[0]["depth_mbps"] > pts[14]["depth_mbps"] > pts[4]["depth_mbps"]
    # 14 bits is within 0.1 mm of lossless on a room-sized mesh; 4 bits (15 steps) is centimetres off
    assert abs(pts[14]["chamfer_m"] - pts[0]["chamfer_m"]) < 1e-4 < pts[4]["chamfer_m"] - pts[0]["chamfer_m"]
    assert pts[4]["ssim"] < pts[14]["ssim"] < 1
    assert pts[4]["pareto_ssim"] and pts[14]["pareto_ssim"]        # the cheapest point is always on the front
    assert pts[0]["colour_mbps"] == doc["colour"]["mbps"] and doc["colour"]["codec"] == "H.265 yuv420p QP 30"


def test_cli_errors_are_one_line(sim_truth, tmp_path, capsys):
    from process.cli import main
    session, cal = sim_truth
    base = ["compress", str(session), "--calibration", str(cal), "--out", str(tmp_path / "x"), "--no-progress"]
    for extra, words in ((["--pipelines", "h264"], "--pipelines h264: choose from"),
                         (["--qps", "60"], "--qps (60,): H.265 QPs are 0…51"),
                         (["--colour-qp", "high"], "--colour-qp 'high'"),
                         (["--frames", "1-9"], "not in the session")):
        assert main(base + extra) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and "\n" not in err, err
    assert not (tmp_path / "x").exists()


# --- benchmark pieces ----------------------------------------------------------------------

def test_fill_keeps_valid_depth_and_fills_holes_within_their_border():
    yy, xx = np.mgrid[0:60, 0:80]
    d = (1000 + 10 * xx + 5 * yy).astype(np.uint16)
    holey = d.copy()
    holey[20:40, 30:50] = 0
    filled = pk.fill_invalid(holey)
    assert np.array_equal(filled[holey > 0], d[holey > 0]) and filled.min() > 0
    border = d[19:41, 29:51]
    assert border.min() <= filled[20:40, 30:50].min() and filled[20:40, 30:50].max() <= border.max()
    assert np.abs(np.diff(filled.astype(int), axis=1)).max() < 40      # no jump left where the hole was
    empty = np.zeros((4, 5), np.uint16)
    assert np.array_equal(pk.fill_invalid(empty), empty) and np.array_equal(pk.fill_invalid(d), d)


def test_hole_mask_round_trips():
    from process.compress.lossless import mask_compress, mask_decompress
    m = np.random.default_rng(1).random((37, 53)) > 0.5
    assert np.array_equal(mask_decompress(mask_compress(m), m.shape), m)


def test_pareto_front_and_eval_frames():
    from process.compress.benchmark import eval_frames, pareto_front
    rate, ssim = [1, 2, 3, 4], [0.5, 0.4, 0.9, 0.9]
    assert pareto_front(rate, ssim, higher_is_better=True).tolist() == [True, False, True, False]
    assert pareto_front(rate, [3, 1, 2, 0.5], higher_is_better=False).tolist() == [True, True, False, True]
    assert eval_frames(list(range(1, 31)), 3) == [1, 15, 30] and eval_frames([4, 5], 5) == [4, 5]


def test_depth_range_spans_the_valid_depth():
    from process.compress.benchmark import depth_range_mm
    a = np.array([[0, 1200], [3000, 0]], np.uint16)
    b = np.array([[5000, 0], [800, 0]], np.uint16)
    assert depth_range_mm([a, b]) == (800, 5000)
    assert depth_range_mm([np.zeros((2, 2), np.uint16)]) == (pk.NEAR_MM, pk.FAR_MM)
