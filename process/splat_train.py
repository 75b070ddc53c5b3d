"""Training 3D Gaussian splats of one frameset, from the depth cloud's initialisation or warm
from the previous frame's trained Gaussians, and their evaluation on held-out views.

The loop is the reference 3DGS one (Kerbl et al. 2023): Adam on positions (learning rate
1.6e-4 × the scene's extent, decaying exponentially to 1.6e-6 ×), SH (2.5e-3 DC, /20 above),
opacity logits (0.05), log-scales (5e-3), quaternions (1e-3); loss (1 − λ)·L1 + λ·(1 − SSIM),
λ = 0.2; one SH degree more every 1000 iterations (a quarter of a shorter schedule) up to the
frame's; densification every 100
iterations between ``densify_from`` and ``densify_until`` (clone small Gaussians whose mean
projected-position gradient exceeds 2e-4 in NDC units, split large ones in two at 1/1.6 the
scale), pruning the nearly transparent (< 0.005) and the huge (> 0.1 × the extent), opacity
reset every 3000. What we add, so the model holds only what the scene needs:

- a Gaussian budget (``max_gaussians``): densification stops adding at it;
- a held-out stop: 1/8 of each image's 8 × 8 pixel blocks never enter the loss; every
  ``eval_every`` iterations their PSNR is measured, and training stops once it has not risen
  by ``min_gain_db`` for ``patience`` measurements (the state kept is the best one's);
- a NaN guard: a non-finite loss or parameter stops training at once and the last good state
  (the best held-out one, or the initialisation) is what is returned, with the reason.

The same loop runs on a CPU (:func:`process.splat_raster.rasterize_torch`) and on CUDA
(gsplat's kernels): only the rasteriser differs.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .scene import ProcessError, View

__all__ = ["TrainConfig", "SCHEDULES", "TrainResult", "TrainView", "train_views", "to_train_view", "scaled_K",
           "params_from_fields", "fields_from_params", "train", "warm_start", "evaluate", "render_numpy",
           "image_metrics", "cpu_note", "resolve_device", "MIN_POINTS"]

MIN_POINTS = 16
"""Fewer initial points than this: no splat can be trained for the frame (a clear error)."""


@dataclass(frozen=True)
class TrainConfig:
    """The trainer's schedule, budget and stop (module docstring). ``best`` is the paper's."""
    iterations: int = 7000
    densify_from: int = 500
    densify_until: int = 3500
    densify_every: int = 100
    densify_grad_ndc: float = 2e-4
    opacity_reset_every: int = 3000
    max_gaussians: int = 1_000_000
    """The budget: densification never takes the model past it."""
    image_scale: float = 1.0
    """Training (and evaluation) images at this fraction of the camera's size (CPU runs)."""
    lambda_dssim: float = 0.2
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_sh_dc: float = 2.5e-3
    lr_opacity: float = 0.05
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    holdout_every: int = 8
    """One 8 × 8 pixel block in this many is held out of the loss (0: none, no held-out stop)."""
    eval_every: int = 100
    patience: int = 5
    min_gain_db: float = 0.05
    warm_start: bool = True
    """Frame n + 1 starts from frame n's trained Gaussians (run in frame order) when there are any."""
    warm_depth_tol_rel: float = 0.03
    """Warm start: a Gaussian in front of a camera's measured depth by more than this fraction
    of it is where the scene moved away from, and is dropped; new points farther than the
    init voxel from every kept Gaussian are added fresh."""
    seed: int = 0
    device: str = "auto"
    """``cpu``, ``cuda[:N]`` or ``auto`` (CUDA when torch sees one)."""
    threads: int | None = None
    """torch CPU threads (None: torch's default)."""

    def __post_init__(self):
        for name in ("iterations", "densify_every", "eval_every", "patience", "max_gaussians"):
            if getattr(self, name) < 1:
                raise ProcessError(f"splat training {name} {getattr(self, name)}: must be ≥ 1")
        if not 0 < self.image_scale <= 1:
            raise ProcessError(f"splat training image_scale {self.image_scale}: must be in (0, 1]")


# The presets' schedules. `best` is the paper's (30 k iterations, densify 0.5 k–15 k); `default`
# and `fast` are the cheaper points of docs/accuracy.md "Trained splats".
SCHEDULES = {
    "fast": dict(iterations=2000, densify_from=300, densify_until=1500, max_gaussians=300_000),
    "default": dict(iterations=7000, densify_from=500, densify_until=3500, max_gaussians=1_000_000),
    "best": dict(iterations=30_000, densify_from=500, densify_until=15_000, max_gaussians=3_000_000,
                 patience=1_000_000),
}


@dataclass
class TrainView:
    """A training image at the training scale: ``image`` (H, W, 3) float32 RGB in [0, 1],
    ``K`` (3, 3) scaled with pixel centres kept at integers, ``world_to_camera`` (4, 4)."""
    name: str
    image: np.ndarray
    K: np.ndarray
    world_to_camera: np.ndarray


def scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``K`` of the image resized by (sx, sy): pixel centres at integers, so u' = (u + ½)s − ½."""
    out = np.array(K, np.float64)
    out[0, 0] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def to_train_view(name: str, color_bgr: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray,
                  scale: float) -> TrainView:
    import cv2
    h, w = color_bgr.shape[:2]
    if scale != 1:
        size = (max(8, round(w * scale)), max(8, round(h * scale)))
        color_bgr = cv2.resize(color_bgr, size, interpolation=cv2.INTER_AREA)
    h2, w2 = color_bgr.shape[:2]
    rgb = color_bgr[..., ::-1].astype(np.float32) / 255.0
    return TrainView(name, np.ascontiguousarray(rgb), scaled_K(K, w2 / w, h2 / h), np.asarray(world_to_camera, float))


def train_views(views: Sequence[View], scale: float) -> list[TrainView]:
    return [to_train_view(v.camera, v.color, v.K, v.world_to_camera, scale) for v in views]


# --------------------------------------------------------------------------------------------
# parameters ⇄ the reference PLY's fields
# --------------------------------------------------------------------------------------------

def params_from_fields(fields: dict, sh_degree: int, device) -> dict:
    """Trainable tensors of the reference PLY fields (:func:`process.splat.splat_fields`); SH
    of a lower degree than ``sh_degree`` are padded with zeros."""
    import torch
    n = len(fields["x"])
    k = (sh_degree + 1) ** 2
    sh = np.zeros((n, k, 3), np.float32)
    sh[:, 0] = np.stack([fields[f"f_dc_{i}"] for i in range(3)], 1)
    rest = sorted((int(name[7:]) for name in fields if name.startswith("f_rest_")))
    if rest:
        have = len(rest) // 3
        r = np.stack([fields[f"f_rest_{i}"] for i in range(len(rest))], 1).reshape(n, 3, have).transpose(0, 2, 1)
        m = min(have, k - 1)
        sh[:, 1:1 + m] = r[:, :m]

    def t(a):
        return torch.tensor(np.ascontiguousarray(a, np.float32), device=device, requires_grad=True)
    return {"means": t(np.stack([fields[c] for c in "xyz"], 1)),
            "quats": t(np.stack([fields[f"rot_{i}"] for i in range(4)], 1)),
            "log_scales": t(np.stack([fields[f"scale_{i}"] for i in range(3)], 1)),
            "opacity_logit": t(fields["opacity"]), "sh": t(sh)}


def fields_from_params(params: dict, sh_degree: int) -> dict[str, np.ndarray]:
    """The reference 3DGS PLY fields of trained parameters (``f_rest`` channel-major)."""
    p = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in params.items()}
    n = len(p["means"])
    zero = np.zeros(n, np.float32)
    f = {"x": p["means"][:, 0], "y": p["means"][:, 1], "z": p["means"][:, 2], "nx": zero, "ny": zero, "nz": zero}
    f |= {f"f_dc_{i}": p["sh"][:, 0, i] for i in range(3)}
    k = (sh_degree + 1) ** 2
    rest = p["sh"][:, 1:k].transpose(0, 2, 1).reshape(n, -1)
    f |= {f"f_rest_{i}": rest[:, i] for i in range(rest.shape[1])}
    f["opacity"] = p["opacity_logit"]
    f |= {f"scale_{i}": p["log_scales"][:, i] for i in range(3)}
    q = p["quats"] / np.maximum(np.linalg.norm(p["quats"], axis=1, keepdims=True), 1e-12)
    f |= {f"rot_{i}": q[:, i].astype(np.float32) for i in range(4)}
    return f


# --------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------

@dataclass
class TrainResult:
    """What :func:`train` made and how: ``params`` (the kept state), the SH degree, the
    iterations run and why it stopped, the held-out PSNR curve, the loss curve, seconds, the
    back end, the Gaussians kept, whether a non-finite value stopped it."""
    params: dict
    sh_degree: int
    iterations: int
    stop: str
    heldout_psnr_db: list[tuple[int, float]]
    loss: list[tuple[int, float]]
    time_s: float
    backend: str
    gaussians: int
    nan: bool
    kept_iteration: int
    """The iteration whose state ``params`` is (0: the initialisation)."""

    def summary(self) -> dict:
        return {"iterations": self.iterations, "kept_iteration": self.kept_iteration, "stop": self.stop,
                "gaussians": self.gaussians,
                "sh_degree": self.sh_degree, "backend": self.backend, "time_s": self.time_s,
                "heldout_psnr_db": self.heldout_psnr_db, "loss": self.loss[::max(1, len(self.loss) // 50)],
                "nan": self.nan}


def resolve_device(name: str):
    import torch
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ProcessError(f"--splat-device {name}: this torch sees no CUDA device (use cpu or auto)")
    return dev


def cpu_note(n_gaussians: int, n_views: int, width_px: int, height_px: int, iterations: int) -> str:
    """One line: the CPU path and its rough time. Measured on this project's 2-core machine:
    0.4–1 s an iteration at 160 × 90 (2 k Gaussians, shared CPU); the work grows with the pixels
    the Gaussians cover, about the image's area (docs/accuracy.md, "Trained splats")."""
    per_iter_s = 0.5 * width_px * height_px / (160 * 90)
    total_s = per_iter_s * iterations
    when = f"{total_s / 3600:.0f} h" if total_s >= 5400 else f"{max(total_s / 60, 1):.0f} min"
    return (f"no CUDA device: training on the CPU ({n_gaussians} Gaussians, {n_views} views at "
            f"{width_px}×{height_px}, ≤ {iterations} iterations), expect about {when} "
            f"(a GPU takes minutes; --splat-scale trains on smaller images)")


def _holdout_masks(views: Sequence[TrainView], every: int, seed: int) -> list[np.ndarray]:
    """Per view (H, W) bool: True on the held-out 8 × 8 blocks."""
    rng = np.random.default_rng([seed, 8])
    out = []
    for v in views:
        h, w = v.image.shape[:2]
        by, bx = -(-h // 8), -(-w // 8)
        blocks = (rng.integers(0, every, (by, bx)) == 0) if every else np.zeros((by, bx), bool)
        out.append(np.repeat(np.repeat(blocks, 8, 0), 8, 1)[:h, :w])
    return out


def scene_extent_m(views: Sequence[TrainView]) -> float:
    """The reference's camera extent: 1.1 × the largest camera-centre distance from their mean."""
    centres = np.array([-v.world_to_camera[:3, :3].T @ v.world_to_camera[:3, 3] for v in views])
    return 1.1 * float(np.linalg.norm(centres - centres.mean(0), axis=1).max() or 1.0)


def _optimizer(params: dict, cfg: TrainConfig, extent_m: float):
    import torch
    groups = [{"params": [params["means"]], "lr": cfg.lr_means * extent_m, "name": "means"},
              {"params": [params["quats"]], "lr": cfg.lr_quats, "name": "quats"},
              {"params": [params["log_scales"]], "lr": cfg.lr_scales, "name": "log_scales"},
              {"params": [params["opacity_logit"]], "lr": cfg.lr_opacity, "name": "opacity_logit"},
              {"params": [params["sh"]], "lr": cfg.lr_sh_dc, "name": "sh"}]
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15)


def _sh_grad_scale(params: dict):
    """SH above DC learn at 1/20 the DC's rate (the reference): scale their gradients."""
    g = params["sh"].grad
    if g is not None and g.shape[1] > 1:
        g[:, 1:] /= 20.0


def _update(opt, params: dict, keep, extra: dict | None = None) -> None:
    """Keep the rows ``keep`` (bool tensor) of every parameter and append ``extra``'s rows,
    carrying Adam's moments (zero for new rows)."""
    import torch
    for group in opt.param_groups:
        name = group["name"]
        old = group["params"][0]
        new_rows = extra[name] if extra else old[:0]
        data = torch.cat([old.detach()[keep], new_rows.detach()], 0)
        new = data.clone().requires_grad_(True)
        state = opt.state.pop(old, None)
        if state:
            for key in ("exp_avg", "exp_avg_sq"):
                state[key] = torch.cat([state[key][keep], torch.zeros_like(new_rows)], 0)
            opt.state[new] = state
        group["params"][0] = new
        params[name] = new


def _densify(opt, params: dict, grad_acc, grad_n, cfg: TrainConfig, extent_m: float, gen) -> None:
    import torch
    with torch.no_grad():
        grad = grad_acc / grad_n.clamp_min(1)
        big = grad >= cfg.densify_grad_ndc
        max_scale = torch.exp(params["log_scales"]).max(1).values
        small = max_scale <= 0.01 * extent_m
        room = cfg.max_gaussians - len(grad)
        clone = big & small
        split = big & ~small
        # Within the budget: the largest gradients first (a split adds one net Gaussian too).
        cand = torch.nonzero(clone | split).squeeze(1)
        if len(cand) > room:
            cand = cand[torch.argsort(grad[cand], descending=True)[:max(room, 0)]]
            chosen = torch.zeros_like(big)
            chosen[cand] = True
            clone, split = clone & chosen, split & chosen
        extra = {k: v.detach()[clone] for k, v in params.items()}
        if split.any():
            s = torch.exp(params["log_scales"][split])
            from .splat_raster import _rotations
            Rm = _rotations(params["quats"][split])
            new = {k: v.detach()[split].repeat(2, *([1] * (v.dim() - 1))) for k, v in params.items()}
            offs = torch.randn((2 * len(s), 3), generator=gen, device=s.device) * s.repeat(2, 1)
            new["means"] = new["means"] + (Rm.repeat(2, 1, 1) @ offs[..., None])[..., 0]
            new["log_scales"] = torch.log(s.repeat(2, 1) / 1.6)
            extra = {k: torch.cat([extra[k], new[k]], 0) for k in extra}
        keep = ~split
        op = torch.sigmoid(params["opacity_logit"])
        huge = torch.exp(params["log_scales"]).max(1).values > 0.1 * extent_m
        keep = keep & (op >= 0.005) & ~huge
        extra_keep = (torch.sigmoid(extra["opacity_logit"]) >= 0.005)
        extra = {k: v[extra_keep] for k, v in extra.items()}
    _update(opt, params, keep, extra)


def train(views: Sequence[TrainView], init_fields: dict, sh_degree: int, config: TrainConfig | None = None, *,
          progress: Callable[[int, float], None] | None = None, time_budget_s: float | None = None) -> TrainResult:
    """Train Gaussians from ``init_fields`` (reference PLY fields) on ``views``; see the
    module docstring. ``time_budget_s`` stops at that much training time (equal-time
    comparisons); ``progress(iteration, loss)`` is called every ``eval_every`` iterations."""
    import torch
    from .splat_raster import backend_of, render, ssim_torch
    cfg = config or TrainConfig()
    if len(init_fields["x"]) < MIN_POINTS:
        raise ProcessError(f"{len(init_fields['x'])} points to initialise splats from (< {MIN_POINTS}): "
                           "the frame has too little valid depth")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    dev = resolve_device(cfg.device)
    backend = backend_of(dev)
    gen = torch.Generator(device=dev).manual_seed(cfg.seed)
    params = params_from_fields(init_fields, sh_degree, dev)
    extent = scene_extent_m(views)
    opt = _optimizer(params, cfg, extent)
    images = [torch.tensor(v.image, device=dev) for v in views]
    Ks = [torch.tensor(v.K, dtype=torch.float32, device=dev) for v in views]
    Ts = [torch.tensor(v.world_to_camera, dtype=torch.float32, device=dev) for v in views]
    held = [torch.tensor(m, device=dev) for m in _holdout_masks(views, cfg.holdout_every, cfg.seed)]
    fit = [(~m).float()[..., None] for m in held]
    bg = torch.zeros(3, device=dev)
    rng = np.random.default_rng(cfg.seed)
    grad_acc = torch.zeros(len(params["means"]), device=dev)
    grad_n = torch.zeros_like(grad_acc)

    def snapshot():
        return {k: v.detach().clone() for k, v in params.items()}

    def heldout_psnr(degree):
        if not cfg.holdout_every:
            return math.nan
        with torch.no_grad():
            se, n = 0.0, 0
            for img, K, T, m in zip(images, Ks, Ts, held):
                out = render(params, degree, K, T, img.shape[1], img.shape[0], bg, backend=backend).image.clamp(0, 1)
                se += float(((out - img) ** 2)[m].sum())
                n += int(m.sum()) * 3
        return -10 * math.log10(max(se / max(n, 1), 1e-12))

    best, best_it = snapshot(), 0
    best_psnr = -math.inf
    since_best = 0
    curve, losses = [], []
    stop, nan = "iterations", False
    degree = 0
    # One degree more every 1000 iterations (the reference); a short schedule climbs in its
    # first quarter instead, or it would never leave degree 0.
    sh_every = max(1, min(1000, cfg.iterations // 4))
    t0 = time.perf_counter()
    it = 0
    for it in range(1, cfg.iterations + 1):
        frac = (it - 1) / max(cfg.iterations - 1, 1)
        opt.param_groups[0]["lr"] = extent * cfg.lr_means * (cfg.lr_means_final / cfg.lr_means) ** frac
        degree = min(sh_degree, (it - 1) // sh_every)
        k = int(rng.integers(len(views)))
        img = images[k]
        h, w = img.shape[:2]
        out = render(params, degree, Ks[k], Ts[k], w, h, bg, backend=backend)
        pred = out.image
        l1 = ((pred - img).abs() * fit[k]).sum() / (fit[k].sum() * 3)
        ssim = (ssim_torch(pred, img) * fit[k][..., 0]).sum() / fit[k].sum()
        loss = (1 - cfg.lambda_dssim) * l1 + cfg.lambda_dssim * (1 - ssim)
        if not torch.isfinite(loss):
            stop, nan = f"non-finite loss at iteration {it}: kept the last good state", True
            break
        opt.zero_grad(set_to_none=True)
        loss.backward()
        _sh_grad_scale(params)
        if out.means2d is not None and out.means2d.grad is not None and it < cfg.densify_until:
            g = out.means2d.grad.detach().reshape(-1, 2)
            g = torch.stack([g[:, 0] * 0.5 * w, g[:, 1] * 0.5 * h], 1).norm(dim=1)
            seen = out.radii_px > 0
            grad_acc[seen] += g[seen]
            grad_n[seen] += 1
        opt.step()
        if not all(torch.isfinite(p).all() for p in params.values()):
            stop, nan = f"non-finite parameters at iteration {it}: kept the last good state", True
            break
        losses.append((it, float(loss.detach())))
        if cfg.densify_from <= it < cfg.densify_until and it % cfg.densify_every == 0:
            _densify(opt, params, grad_acc, grad_n, cfg, extent, gen)
            grad_acc = torch.zeros(len(params["means"]), device=dev)
            grad_n = torch.zeros_like(grad_acc)
        if it % cfg.opacity_reset_every == 0 and it < cfg.densify_until:
            with torch.no_grad():
                params["opacity_logit"].clamp_(max=math.log(0.01 / 0.99))
            best_psnr, since_best = -math.inf, 0     # the reset costs quality for a while, by design
        if it % cfg.eval_every == 0 or it == cfg.iterations:
            p = heldout_psnr(degree)
            curve.append((it, p))
            if progress:
                progress(it, float(loss.detach()))
            if math.isnan(p) or p > best_psnr + cfg.min_gain_db:
                best, best_it, since_best = snapshot(), it, 0
                best_psnr = best_psnr if math.isnan(p) else p
            else:
                since_best += 1
                # A stop only once densification is over: before that the model is still growing.
                if since_best >= cfg.patience and it >= cfg.densify_until:
                    stop = f"held-out PSNR rose < {cfg.min_gain_db} dB over {cfg.patience} checks"
                    break
        if time_budget_s is not None and time.perf_counter() - t0 >= time_budget_s:
            stop = f"time budget {time_budget_s:g} s"
            break
    if not nan and (not curve or curve[-1][0] != it):
        p = heldout_psnr(degree)
        curve.append((it, p))
        if math.isnan(p) or p > best_psnr:
            best, best_it = snapshot(), it
    elif not nan and curve and curve[-1][1] >= best_psnr:
        best, best_it = snapshot(), it
    final = {k: v.requires_grad_(False) for k, v in best.items()}
    return TrainResult(final, sh_degree, it, stop, curve, losses, time.perf_counter() - t0, backend,
                       len(final["means"]), nan, best_it)


# --------------------------------------------------------------------------------------------
# warm start
# --------------------------------------------------------------------------------------------

def warm_start(previous: dict, init: dict, views: Sequence[View], voxel_m: float,
               tol_rel: float = 0.03) -> tuple[dict, dict]:
    """The previous frame's trained fields ``previous`` updated where the depth changed:
    Gaussians in front of some camera's measured depth by more than ``tol_rel`` of it (that
    space is empty now) are dropped; the initialisation's points ``init`` farther than
    ``voxel_m`` from every kept Gaussian (surface that appeared) are added. Returns the fields
    and counts (kept, dropped, added)."""
    from scipy.spatial import cKDTree
    from .splat import pixel_depth
    pts = np.stack([previous[c] for c in "xyz"], 1).astype(np.float64)
    empty = np.zeros(len(pts), bool)
    for v in views:
        z, _, _, inside, d = pixel_depth(v, pts)
        empty |= inside & (d > 0) & (z < d * (1 - tol_rel))
    kept = {k: np.asarray(a)[~empty] for k, a in previous.items()}
    new_pts = np.stack([init[c] for c in "xyz"], 1).astype(np.float64)
    if len(kept["x"]):
        dist, _ = cKDTree(np.stack([kept[c] for c in "xyz"], 1)).query(new_pts, k=1)
        add = dist > voxel_m
    else:
        add = np.ones(len(new_pts), bool)
    names = list(previous)
    out = {}
    for k in names:
        extra = init[k][add] if k in init else np.zeros(int(add.sum()), np.float32)
        out[k] = np.concatenate([kept[k], extra.astype(np.float32)])
    return out, {"kept": int((~empty).sum()), "dropped": int(empty.sum()), "added": int(add.sum())}


# --------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------

def render_numpy(params: dict, sh_degree: int, K: np.ndarray, world_to_camera: np.ndarray, width_px: int,
                 height_px: int) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1] of the Gaussians at one pinhole pose."""
    import torch
    from .splat_raster import backend_of, render
    dev = params["means"].device
    with torch.no_grad():
        out = render(params, sh_degree, torch.tensor(K, dtype=torch.float32, device=dev),
                     torch.tensor(world_to_camera, dtype=torch.float32, device=dev), width_px, height_px,
                     torch.zeros(3, device=dev), backend=backend_of(dev))
    return out.image.clamp(0, 1).cpu().numpy()


def image_metrics(pred_rgb: np.ndarray, ref_rgb: np.ndarray) -> dict:
    """PSNR (dB) and SSIM (Wang et al.: 11-tap Gaussian σ 1.5) of two (H, W, 3) [0, 1] images."""
    import torch
    from .splat_raster import psnr_db, ssim_torch
    a, b = torch.tensor(pred_rgb), torch.tensor(ref_rgb)
    return {"psnr_db": psnr_db(a, b), "ssim": float(ssim_torch(a, b).mean())}


def evaluate(trained: dict, init: dict, sh_degree: int, init_sh_degree: int,
             refs: Sequence[dict], lpips=None) -> list[dict]:
    """Per reference view (``kind``, ``name``, ``image`` (H, W, 3) float RGB [0, 1], ``K``,
    ``world_to_camera``): PSNR and SSIM of the trained splat and of its initialisation (and
    LPIPS where ``lpips`` — a callable of two images — is given)."""
    rows = []
    for r in refs:
        h, w = r["image"].shape[:2]
        row = {"kind": r["kind"], "name": r["name"], "size_px": [w, h]}
        for label, params, degree in (("trained", trained, sh_degree), ("init", init, init_sh_degree)):
            img = render_numpy(params, degree, r["K"], r["world_to_camera"], w, h)
            m = image_metrics(img, r["image"])
            if lpips is not None:
                m["lpips"] = float(lpips(img, r["image"]))
            row[label] = m
        rows.append(row)
    return rows
