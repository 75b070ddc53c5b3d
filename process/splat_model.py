"""A frame's trained splats as the reference 3DGS output folder, evaluated on held-out views.

Layout under a scene's geometry folder (beside :mod:`process.splat`'s initialisation)::

    3dgs/model_<f>/point_cloud/iteration_<N>/point_cloud.ply   the trained splats (reference layout)
    3dgs/model_<f>/cameras.json      the training cameras as 3DGS writes them (centre, c2w rotation, fx, fy)
    3dgs/model_<f>/cfg_args          Namespace(...) as 3DGS's train.py writes it: sh_degree, source_path
                                     (colmap_<f>), images (images_centred), model_path
    3dgs/model_<f>/train.json        how it was trained: schedule, budget, stop, warm start, SH choice
    3dgs/model_<f>/splat_eval.json   per evaluated view: kind, PSNR and SSIM of trained and init (written last)

``python render.py -m 3dgs/model_<f>`` of the reference implementation opens this folder as it
is (its SH degree from ``cfg_args``); its ``train.py -s colmap_<f> -i images_centred`` reads
the images re-sampled to a centred principal point, which its FoV-only camera model assumes.

Evaluation, per :func:`evaluate_frame`: the views in ``eval_views`` (a folder with
``eval_views.json``, e.g. the simulator's truth at the pose variants, ``python -m sim.novel``),
else the camera left out of training (``leave_out``), and always the held-out 8 × 8 pixel
blocks of the training cameras (kind ``heldout_pixels``).
"""
from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .scene import ProcessError, View

__all__ = ["model_dir", "write_model", "read_eval_views", "make_trained_splat", "latest_iteration_ply",
           "load_lpips"]


def model_dir(root_3dgs: Path, frame: int) -> Path:
    return Path(root_3dgs) / f"model_{frame}"


def latest_iteration_ply(model: Path) -> Path | None:
    """The trained PLY of the highest iteration in a model folder (None: none)."""
    its = sorted((int(p.name.split("_")[1]), p) for p in (Path(model) / "point_cloud").glob("iteration_*")
                 if p.name.split("_")[1].isdigit() and (p / "point_cloud.ply").is_file())
    return its[-1][1] / "point_cloud.ply" if its else None


def _cameras_json(views: Sequence[View]) -> list[dict]:
    """3DGS's ``camera_to_JSON``: id, img_name, width, height, position (camera centre),
    rotation (camera→world 3 × 3, rows), fx, fy."""
    out = []
    for i, v in enumerate(views):
        c2w = np.linalg.inv(v.world_to_camera)
        w, h = v.size
        out.append({"id": i, "img_name": v.camera, "width": int(w), "height": int(h),
                    "position": c2w[:3, 3].tolist(), "rotation": [r.tolist() for r in c2w[:3, :3]],
                    "fy": float(v.K[1, 1]), "fx": float(v.K[0, 0])})
    return out


def write_model(final: Path, fields: dict, iteration: int, sh_degree: int, views: Sequence[View],
                source_path: Path, train_record: dict, eval_record: dict) -> Path:
    """The model folder (module docstring) under a temporary name, then renamed into place;
    ``splat_eval.json`` is written last. Returns the trained PLY's path."""
    from geometry.ply import write_ply
    from .splat import _replace_dir
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    ply = tmp / "point_cloud" / f"iteration_{iteration}" / "point_cloud.ply"
    write_ply(ply, fields)
    (tmp / "cameras.json").write_text(json.dumps(_cameras_json(views)) + "\n", encoding="utf-8")
    # The reference's train.py writes str(Namespace(**vars(args))); render.py eval()s it back.
    (tmp / "cfg_args").write_text(
        f"Namespace(data_device='cuda', eval=False, images='images_centred', model_path={str(final)!r}, "
        f"resolution=-1, sh_degree={int(sh_degree)}, source_path={str(source_path)!r}, white_background=False)",
        encoding="utf-8")
    (tmp / "train.json").write_text(json.dumps(train_record, indent=1, default=str) + "\n", encoding="utf-8")
    (tmp / "splat_eval.json").write_text(json.dumps(eval_record, indent=1) + "\n", encoding="utf-8")
    _replace_dir(tmp, final)
    return final / "point_cloud" / f"iteration_{iteration}" / "point_cloud.ply"


def read_eval_views(folder: str | os.PathLike, frame: int, scale_to: tuple[int, int] | None = None) -> list[dict]:
    """The reference views of ``frame`` in ``folder/eval_views.json``: a list ``views`` of
    {kind, name, frame, file (PNG, relative), K, world_to_camera}, world→camera 4 × 4 in the
    session's world (metres, OpenCV axes). Returns what :func:`process.splat_train.evaluate`
    takes; a missing or unreadable file is a :class:`ProcessError` naming it."""
    import cv2
    path = Path(folder) / "eval_views.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        entries = [e for e in doc["views"] if int(e.get("frame", frame)) == frame]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ProcessError(f"{path}: not a readable eval_views.json ({e})") from None
    out = []
    for e in entries:
        img = cv2.imread(str(path.parent / e["file"]), cv2.IMREAD_COLOR)
        if img is None:
            raise ProcessError(f"{path.parent / e['file']}: cannot read the evaluation image")
        out.append({"kind": e["kind"], "name": e["name"], "image": img[..., ::-1].astype(np.float32) / 255.0,
                    "K": np.array(e["K"], np.float64), "world_to_camera": np.array(e["world_to_camera"], np.float64)})
    return out


def load_lpips(weights: str | os.PathLike):
    """LPIPS (Zhang et al. 2018, AlexNet) from a local state dict of ``lpips.LPIPS(net="alex")``
    (backbone and linear heads; made where the network is reachable by
    ``torch.save(lpips.LPIPS(net="alex").state_dict(), "lpips_alex.pth")``): a callable of two
    (H, W, 3) [0, 1] images. This machine cannot download the backbone, so nothing here does."""
    import torch
    try:
        import lpips
    except ImportError:
        raise ProcessError("--lpips-weights needs the lpips package (pip install lpips)") from None
    path = Path(weights)
    if not path.is_file():
        raise ProcessError(f"--lpips-weights {path}: no such file")
    net = lpips.LPIPS(net="alex", pretrained=False, pnet_rand=True, verbose=False)
    try:
        net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    except (RuntimeError, ValueError, OSError) as e:
        raise ProcessError(f"--lpips-weights {path}: not a state dict of lpips.LPIPS(net='alex') ({e})") from None
    net.eval()

    def score(a, b) -> float:
        with torch.no_grad():
            ta = torch.tensor(a).permute(2, 0, 1)[None] * 2 - 1
            tb = torch.tensor(b).permute(2, 0, 1)[None] * 2 - 1
            return float(net(ta, tb))
    return score


def _heldout_rows(res, init_params, sh_degree: int, views, cfg) -> list[dict]:
    """PSNR of the held-out pixel blocks per training camera, trained and init."""
    from .splat_raster import psnr_db
    from .splat_train import _holdout_masks, render_numpy
    import torch
    rows = []
    for v, m in zip(views, _holdout_masks(views, cfg.holdout_every, cfg.seed)):
        if not m.any():
            continue
        h, w = v.image.shape[:2]
        row = {"kind": "heldout_pixels", "name": v.name, "size_px": [w, h]}
        for label, params, degree in (("trained", res.params, sh_degree), ("init", init_params, 0)):
            img = render_numpy(params, degree, v.K, v.world_to_camera, w, h)
            row[label] = {"psnr_db": psnr_db(torch.tensor(img), torch.tensor(v.image), torch.tensor(m))}
        rows.append(row)
    return rows


def make_trained_splat(views: Sequence[View], init_fields: dict, sh_degree: int, sh_record: dict, train_cfg,
                       root_3dgs: Path, frame: int, *, warm_from: Path | None = None, voxel_m: float,
                       eval_views: str | None = None, leave_out: str | None = None, lpips_weights=None,
                       note=None) -> dict:
    """Train frame ``frame``'s splats (warm from the trained PLY ``warm_from`` when given),
    evaluate them and write the model folder. ``note(line)`` receives the one-line CPU-time
    note. Returns the record for process.json."""
    from geometry.ply import read_ply
    from .splat_train import (cpu_note, evaluate, fields_from_params, params_from_fields, resolve_device, train,
                              train_views, warm_start)
    t0 = time.perf_counter()
    train_set = [v for v in views if v.camera != leave_out]
    if leave_out is not None and len(train_set) == len(views):
        raise ProcessError(f"--splat-leave-out {leave_out}: frame {frame} has no such camera")
    if not train_set:
        raise ProcessError(f"frame {frame}: no camera left to train on")
    warm = None
    fields = init_fields
    if warm_from is not None:
        fields, counts = warm_start(read_ply(warm_from), init_fields, train_set, voxel_m, train_cfg.warm_depth_tol_rel)
        warm = {"from": str(warm_from), **counts}
    tv = train_views(train_set, train_cfg.image_scale)
    dev = resolve_device(train_cfg.device)
    if dev.type == "cpu" and note is not None:
        h, w = tv[0].image.shape[:2]
        note(f"frame {frame}: " + cpu_note(len(fields["x"]), len(tv), w, h, train_cfg.iterations))
    res = train(tv, fields, sh_degree, train_cfg)
    init_params = params_from_fields(init_fields, 0, dev)
    refs = []
    if eval_views:
        refs = read_eval_views(eval_views, frame)
    elif leave_out is not None:
        from .splat_train import to_train_view
        v = next(v for v in views if v.camera == leave_out)
        t = to_train_view(v.camera, v.color, v.K, v.world_to_camera, train_cfg.image_scale)
        refs = [{"kind": "left_out_camera", "name": v.camera, "image": t.image, "K": t.K,
                 "world_to_camera": t.world_to_camera}]
    lpips = load_lpips(lpips_weights) if lpips_weights else None
    rows = evaluate(res.params, init_params, sh_degree, 0, refs, lpips=lpips)
    rows += _heldout_rows(res, init_params, sh_degree, tv, train_cfg)
    summary = {}
    for kind in sorted({r["kind"] for r in rows}):
        sel = [r for r in rows if r["kind"] == kind]
        summary[kind] = {f"{label}_{m}": float(np.mean([r[label][m] for r in sel]))
                         for label in ("trained", "init") for m in ("psnr_db", "ssim") if m in sel[0][label]}
    eval_record = {"format": "station-splat-eval", "frame": frame, "views": rows, "summary": summary,
                   "lpips": str(lpips_weights) if lpips_weights else "not computed: no --lpips-weights given",
                   "reference": (f"{eval_views}/eval_views.json" if eval_views else
                                 f"camera {leave_out} left out of training" if leave_out else
                                 "held-out pixel blocks only (no --eval-views, no --splat-leave-out)")}
    train_record = {"config": asdict(train_cfg), "sh": sh_record, "warm_start": warm, **res.summary(),
                    "init_gaussians": len(init_fields["x"]), "trained_on": [v.camera for v in train_set]}
    trained_fields = fields_from_params(res.params, sh_degree)
    colmap = Path(root_3dgs) / f"colmap_{frame}"
    ply = write_model(model_dir(root_3dgs, frame), trained_fields, res.kept_iteration, sh_degree, train_set, colmap,
                      train_record, eval_record)
    return {"ply": str(ply), "iterations": res.iterations, "kept_iteration": res.kept_iteration, "stop": res.stop,
            "gaussians": res.gaussians, "sh_degree": sh_degree, "backend": res.backend, "warm_start": warm, "nan": res.nan,
            "eval": summary, "time_s": time.perf_counter() - t0}
