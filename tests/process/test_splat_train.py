"""Trained splats: the rasteriser against analytic values and finite differences, a tiny frame
of the synthetic lab trained on the CPU and judged against the simulator's truth at novel
poses, and the run's outputs as stock tools read them."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is not installed (pip install -e '.[splat]', torch==2.13.0)")

from process.splat_raster import project, rasterize_torch, render  # noqa: E402

SCALE = 1 / 12            # 160 × 90


@pytest.fixture(scope="module")
def tiny_lab(tmp_path_factory):
    """A two-frame capture of the lab at 160 × 90, finalized with its true calibration (world =
    the simulator's room), so the truth renders at any pose line up with it."""
    from capture.finalize import finalize
    from sim.make import make_session
    from sim.truth import truth_calibration
    out = tmp_path_factory.mktemp("splat") / "lab_capture"
    make_session(out, sequence="capture", frames=2, seed=0, progress=False, scale=SCALE, workers=1)
    cal = out.parent / "truth_calibration.json"
    cal.write_text(json.dumps(truth_calibration(out)))
    finalize(out, calibration=cal, progress=False)
    return out


def test_one_gaussian_is_the_analytic_ellipse_at_an_off_centre_principal_point():
    """An axis-aligned Gaussian straight ahead: its alpha is o·exp(−½ dᵀΣ⁻¹d) with Σ the
    projected scales (f·s/z)² plus the 0.3 px² dilation, centred at f·x/z + c."""
    K = torch.tensor([[80.0, 0, 71.3], [0, 76.0, 50.8], [0, 0, 1]])
    p = {"means": torch.tensor([[0.1, -0.05, 2.0]]), "quats": torch.tensor([[1.0, 0, 0, 0]]),
         "log_scales": torch.log(torch.tensor([[0.05, 0.02, 0.01]])), "opacity_logit": torch.tensor([2.0]),
         "sh": torch.zeros(1, 1, 3)}
    out = render(p, 0, K, torch.eye(4), 160, 90, torch.zeros(3))
    u0, v0 = 80 * 0.1 / 2 + 71.3, 76 * -0.05 / 2 + 50.8
    var_u, var_v = (80 * 0.05 / 2) ** 2 + 0.3, (76 * 0.02 / 2) ** 2 + 0.3
    uu, vv = np.meshgrid(np.arange(160), np.arange(90))
    expected = 1 / (1 + math.exp(-2)) * np.exp(-0.5 * ((uu - u0) ** 2 / var_u + (vv - v0) ** 2 / var_v))
    expected = np.where(expected >= 1 / 255, expected, 0)
    assert np.abs(out.alpha.numpy() - expected).max() < 1e-4
    # DC coefficient d gives colour C0·d + 0.5, here 0.5 + (0.3, 0, −0.3), weighted by alpha
    p["sh"][0, 0] = torch.tensor([0.3, 0.0, -0.3]) / 0.28209479177387814
    out = render(p, 0, K, torch.eye(4), 160, 90, torch.zeros(3))
    j, i = int(round(v0)), int(round(u0))
    np.testing.assert_allclose(out.image[j, i].numpy(), expected[j, i] * np.array([0.8, 0.5, 0.2]), atol=1e-5)


def test_compositing_gradient_matches_finite_differences():
    """The hand-written backward of the compositing against central differences, float64,
    eight overlapping Gaussians over a background."""
    g = torch.Generator().manual_seed(1)
    n = 8
    means = ((torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([1.0, 0.6, 0.5]) + torch.tensor([0, 0, 2.0])).double()
    quats = torch.randn(n, 4, generator=g).double()
    log_scales = (-2.5 + 0.3 * torch.randn(n, 3, generator=g)).double()
    opacity = torch.sigmoid(torch.randn(n, generator=g)).double()
    colours = torch.rand(n, 3, generator=g).double()
    K = torch.tensor([[24.0, 0, 9.3], [0, 24, 6.7], [0, 0, 1]]).double()
    z, uv, conic, radius, visible = project(means, quats, log_scales, opacity, K, torch.eye(4).double(), 20, 14)
    weights = torch.rand(14, 20, 3, generator=g).double()
    weights_a = torch.rand(14, 20, generator=g).double()
    bg = torch.tensor([0.2, 0.1, 0.3]).double()

    def loss(uv, conic, opacity, colours):
        img, acc = rasterize_torch(uv, conic, radius, z, opacity, colours, visible, 20, 14, bg)
        return (img * weights).sum() + (acc * weights_a).sum()
    inputs = {"uv": uv.detach(), "conic": conic.detach(), "opacity": opacity, "colours": colours}
    leaves = {k: v.clone().requires_grad_(True) for k, v in inputs.items()}
    loss(**leaves).backward()
    eps = 1e-6
    # Directional derivatives: the whole gradient at a few evaluations, along the gradient
    # itself perturbed at random (a wrong component shows as a mismatch either way).
    for name, x in inputs.items():
        grad = leaves[name].grad
        for _ in range(3):
            d = grad / grad.norm() + 0.5 * torch.randn(x.shape, generator=g, dtype=torch.float64) / math.sqrt(x.numel())
            numeric = (loss(**{**inputs, name: x + eps * d}) - loss(**{**inputs, name: x - eps * d})) / (2 * eps)
            analytic = (leaves[name].grad * d).sum()
            assert abs(float(numeric)) > 0.01, name          # the check has something to check
            assert abs(float(analytic - numeric)) < 1e-5 * max(1.0, abs(float(numeric))), name


def _frame(tiny_lab, n, voxel_m=0.1):
    from process.ptcl import PtclConfig, fuse, voxel_downsample
    from process.scene import open_scene
    from process.splat import splat_fields
    views, _ = open_scene(tiny_lab).views(n)
    return views, splat_fields(voxel_downsample(fuse(views, PtclConfig(voxel_m=0.005)), voxel_m), 0)


def test_tiny_frame_trains_on_the_cpu_and_beats_its_initialisation_at_novel_views(tiny_lab):
    """160 × 90, ~2 k Gaussians, 60 iterations: the loss falls, the held-out PSNR rises, and at
    poses no camera had (each camera shifted 10 cm, the midpoints) the trained splats are
    closer to the simulator's noise-free truth than the initialisation they started from."""
    from dataclasses import replace
    from process.splat_train import TrainConfig, evaluate, params_from_fields, train, train_views
    from process.views import pose_variants
    from sim.novel import truth_references, world_of
    views, fields = _frame(tiny_lab, 1)
    assert 1000 < len(fields["x"]) < 5000
    cfg = replace(TrainConfig(), iterations=60, densify_from=30, densify_until=45, densify_every=15,
                  eval_every=20, device="cpu", threads=1, patience=100)
    res = train(train_views(views, 1.0), fields, 0, cfg)
    assert res.iterations == 60 and not res.nan
    loss = np.array([v for _, v in res.loss])
    assert loss[-10:].mean() < 0.8 * loss[:10].mean()
    psnr = [p for _, p in res.heldout_psnr_db]
    assert psnr[-1] > psnr[0] + 2.0
    T = np.array([v.world_to_camera for v in views])
    variants = pose_variants(T, [-1, -1, 0], [1, 1, 2], [0, 0, 1], n_random=0)
    poses = {"shifted": variants["shifted"][::4], "interpolated": variants["interpolated"]}
    w, h = views[0].size
    refs = truth_references(world_of(tiny_lab), 1, poses, views[0].K, w, h)
    rows = evaluate(res.params, params_from_fields(fields, 0, "cpu"), 0, 0, refs)
    gain = [r["trained"]["psnr_db"] - r["init"]["psnr_db"] for r in rows]
    assert min(gain) > 3.0, gain
    assert np.mean([r["trained"]["ssim"] for r in rows]) > np.mean([r["init"]["ssim"] for r in rows])


def test_non_finite_training_stops_and_keeps_the_last_good_state(tiny_lab):
    from dataclasses import replace
    from process.splat_train import TrainConfig, train, train_views
    views, fields = _frame(tiny_lab, 1, voxel_m=0.3)
    cfg = replace(TrainConfig(), iterations=50, lr_scales=math.nan, eval_every=5, device="cpu", threads=1)
    res = train(train_views(views, 0.5), fields, 0, cfg)
    assert res.nan and "non-finite" in res.stop
    assert all(bool(torch.isfinite(v).all()) for v in res.params.values())
    assert res.iterations == 1 and res.kept_iteration == 0
    np.testing.assert_allclose(res.params["means"].numpy(), np.stack([fields[c] for c in "xyz"], 1))


def test_too_few_points_is_a_clear_error():
    from process.scene import ProcessError
    from process.splat_train import train
    fields = {k: np.zeros(3, np.float32) for k in ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                                                   "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2",
                                                   "rot_3")}
    with pytest.raises(ProcessError, match="3 points to initialise"):
        train([], fields, 0)


def test_run_writes_what_stock_tools_open_and_warm_starts_frame_2(tiny_lab, tmp_path, capsys):
    """``station-process run --outputs splat``: per frame the 3DGS model folder (the PLY at
    point_cloud/iteration_N with 3(d+1)²−3 f_rest, cameras.json, a cfg_args that evaluates to
    a Namespace with the SH degree), splat_eval.json per evaluated view, images shifted to a
    centred principal point, transforms.json with its split; frame 2 starts from frame 1."""
    import cv2
    from process.cli import main
    from geometry.ply import read_ply
    from sim.novel import write_eval_views
    ev = write_eval_views(tiny_lab, tmp_path / "eval", [1, 2], n_random=1)
    out = tmp_path / "out"
    rc = main(["run", str(tiny_lab), "--outputs", "splat", "--out", str(out), "--voxel", "0.1",
               "--splat-iterations", "12", "--splat-device", "cpu", "--eval-views", str(ev.parent), "--no-progress"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "no CUDA device: training on the CPU" in err and "expect about" in err
    g = next(out.glob("geometry/*/*"))
    record = json.loads((g / "process.json").read_text())
    made = {r["frame"]: r["made"]["splat"] for r in record["records"]}
    assert made[1]["warm_start"] is None and made[2]["warm_start"]["from"].endswith("point_cloud.ply")
    for n in (1, 2):
        model = g / "3dgs" / f"model_{n}"
        ns = eval((model / "cfg_args").read_text(), {"Namespace": argparse.Namespace})
        degree = ns.sh_degree
        assert degree == made[n]["sh_degree"] and ns.images == "images_centred"
        plys = list((model / "point_cloud").glob("iteration_*/point_cloud.ply"))
        assert len(plys) == 1 and plys[0].parent.name == f"iteration_{made[n]['kept_iteration']}"
        ply = read_ply(plys[0])
        assert sum(k.startswith("f_rest_") for k in ply) == 3 * (degree + 1) ** 2 - 3
        assert np.isfinite(np.stack([ply[k] for k in ply], 1)).all()
        cams = json.loads((model / "cameras.json").read_text())
        assert {c["img_name"] for c in cams} == {"cam0", "cam1", "cam2", "cam3"}
        for c in cams:
            R = np.array(c["rotation"])
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and c["fx"] > 0 and len(c["position"]) == 3
        ev_doc = json.loads((model / "splat_eval.json").read_text())
        kinds = {r["kind"] for r in ev_doc["views"]}
        assert {"shifted", "interpolated", "random", "heldout_pixels"} <= kinds
        for r in ev_doc["views"]:
            assert math.isfinite(r["trained"]["psnr_db"]) and math.isfinite(r["init"]["psnr_db"])
            if r["kind"] != "heldout_pixels":
                assert -1 <= r["trained"]["ssim"] <= 1 and -1 <= r["init"]["ssim"] <= 1
        tj = json.loads((g / "3dgs" / f"transforms_{n}.json").read_text())
        assert len(tj["train_filenames"]) == 3 and tj["val_filenames"] == [tj["frames"][-1]["file_path"]]
        assert not set(tj["train_filenames"]) & set(tj["val_filenames"])
    # The centred image is the original moved by (w−1)/2 − cx, (h−1)/2 − cy.
    colmap = g / "3dgs" / "colmap_1"
    tj = json.loads((g / "3dgs" / "transforms_1.json").read_text())
    f0 = tj["frames"][0]
    src = cv2.imread(str(g / "3dgs" / f0["file_path"]))
    centred = cv2.imread(str(colmap / "images_centred" / f"{f0['camera']}.png"))
    dx, dy = f0["w"] / 2 - f0["cx"], f0["h"] / 2 - f0["cy"]
    assert abs(dx) > 0.05 or abs(dy) > 0.05
    back = cv2.warpAffine(centred, np.array([[1.0, 0, -dx], [0, 1.0, -dy]]), (f0["w"], f0["h"]))
    inner = (slice(4, -4), slice(4, -4))
    assert np.abs(back[inner].astype(int) - src[inner].astype(int)).mean() < 3.0
    assert np.abs(centred[inner].astype(int) - src[inner].astype(int)).mean() > np.abs(
        back[inner].astype(int) - src[inner].astype(int)).mean()


def test_run_refuses_a_missing_evaluation_set_before_training(tiny_lab, tmp_path, capsys):
    from process.cli import main
    rc = main(["run", str(tiny_lab), "--outputs", "splat", "--out", str(tmp_path), "--eval-views",
               str(tmp_path / "nowhere"), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "nowhere" in err and "eval_views.json" in err and "Traceback" not in err
    assert not (tmp_path / "geometry").exists()


def test_run_fails_the_frame_with_too_few_points(tiny_lab, tmp_path, capsys):
    from process.cli import main
    rc = main(["run", str(tiny_lab), "--frames", "1", "--outputs", "splat", "--out", str(tmp_path),
               "--depth-max", "0.05", "--splat-device", "cpu", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "frame 1 failed" in err and "points to initialise splats" in err


def test_warm_start_drops_what_moved_out_of_free_space_and_adds_what_appeared():
    """A wall at 2 m straight ahead: a previous Gaussian at 1 m lies where the camera now sees
    through to the wall (dropped), one on the wall and one behind it stay; of the new
    initialisation, a point beside a kept Gaussian is not added, one 0.5 m from all is."""
    from process.scene import View
    from process.splat_train import warm_start
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    view = View("cam0", 2, np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 2000, np.uint16), K, np.eye(4))

    def fields(points):
        p = np.asarray(points, np.float32)
        return {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "opacity": np.arange(len(p), dtype=np.float32)}
    previous = fields([[0, 0, 2.0], [0.05, 0, 1.0], [0, 0.05, 3.0]])
    init = fields([[0.005, 0, 2.0], [0.5, 0, 2.0]])
    out, counts = warm_start(previous, init, [view], voxel_m=0.02)
    assert counts == {"kept": 2, "dropped": 1, "added": 1}
    np.testing.assert_allclose(np.c_[out["x"], out["y"], out["z"]], [[0, 0, 2], [0, 0.05, 3], [0.5, 0, 2]], atol=1e-6)
    np.testing.assert_array_equal(out["opacity"], [0, 2, 1])       # kept ones carry their state, new ones the init's


def test_leave_one_camera_out_evaluates_on_the_camera_not_trained_on(tiny_lab, tmp_path):
    """A real session's novel view: train without cam3, evaluate on cam3's own image."""
    from dataclasses import replace
    from process.splat_model import make_trained_splat
    from process.splat_train import TrainConfig
    views, fields = _frame(tiny_lab, 1)
    cfg = replace(TrainConfig(), iterations=5, eval_every=5, image_scale=0.5, device="cpu", threads=1)
    out = make_trained_splat(views, fields, 0, {"sh_degree": 0}, cfg, tmp_path, 1, voxel_m=0.1, leave_out="cam3")
    model = tmp_path / "model_1"
    ev = json.loads((model / "splat_eval.json").read_text())
    left = [r for r in ev["views"] if r["kind"] == "left_out_camera"]
    assert [r["name"] for r in left] == ["cam3"] and left[0]["size_px"] == [80, 45]
    assert {r["name"] for r in ev["views"] if r["kind"] == "heldout_pixels"} == {"cam0", "cam1", "cam2"}
    assert json.loads((model / "train.json").read_text())["trained_on"] == ["cam0", "cam1", "cam2"]
    assert {c["img_name"] for c in json.loads((model / "cameras.json").read_text())} == {"cam0", "cam1", "cam2"}
    assert out["eval"]["left_out_camera"]["trained_psnr_db"] > out["eval"]["left_out_camera"]["init_psnr_db"]


def test_budget_caps_densification_and_the_held_out_stop_ends_training(tiny_lab):
    from dataclasses import replace
    from process.splat_train import TrainConfig, train, train_views
    views, fields = _frame(tiny_lab, 1, voxel_m=0.3)
    n0 = len(fields["x"])
    tv = train_views(views, 0.5)
    # A budget of 10 more than the initialisation, a gradient threshold every Gaussian passes.
    cfg = replace(TrainConfig(), iterations=12, densify_from=4, densify_until=12, densify_every=4, densify_grad_ndc=0.0,
                  max_gaussians=n0 + 10, eval_every=4, device="cpu", threads=1)
    res = train(tv, fields, 0, cfg)
    assert n0 < res.gaussians <= n0 + 10
    # A gain nothing reaches: training stops `patience` checks after densification ends.
    cfg = replace(TrainConfig(), iterations=200, densify_from=1000, densify_until=10, eval_every=5, patience=2,
                  min_gain_db=100.0, device="cpu", threads=1)
    res = train(tv, fields, 0, cfg)
    assert res.iterations == 15 and "held-out PSNR rose" in res.stop
    assert res.kept_iteration == max(res.heldout_psnr_db, key=lambda c: c[1])[0]    # the best state is kept
