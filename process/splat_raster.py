"""Differentiable rendering of 3D Gaussians: the splat trainer's rasteriser.

One function, :func:`render`, with two back ends behind it and one training loop above it:

- ``gsplat`` (nerfstudio's library), its CUDA kernels, when the parameters live on a CUDA
  device and gsplat imports;
- otherwise :func:`rasterize_torch`, the same model in plain PyTorch (autograd gives the
  gradients), fast enough for frames of a few hundred pixels a side on a CPU.

The model is the reference 3DGS one: a Gaussian's world covariance R S Sᵀ Rᵀ (unit quaternion
w x y z, scales as their logs), projected through the full pinhole (fx, fy, cx, cy, pixel
centres at integer coordinates as everywhere in the station) with the EWA Jacobian, dilated by
0.3 px² (the reference's low-pass filter), opacity a sigmoid, colour from real spherical
harmonics of degree 0–3 evaluated along the ray from the camera centre, plus 0.5, clamped at 0.
Alpha α = o·exp(−½ dᵀ Σ⁻¹ d), at most 0.99, ignored below 1/255; composited front to back in
order of camera depth over a background colour.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["SH_C", "eval_sh", "project", "rasterize_torch", "render", "Rendering", "backend_of", "ssim_torch",
           "psnr_db"]

SH_C = (0.28209479177387814,
        (0.4886025119029199,),
        (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396),
        (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435))
"""The real SH constants of the reference implementation, degrees 0–3."""

_TILE_PX = 4
_ALPHA_MIN = 1.0 / 255.0
_ALPHA_MAX = 0.99
_DILATION_PX2 = 0.3
_NEAR_M = 0.05


@dataclass
class Rendering:
    """``image`` (H, W, 3) float in [0, ∞) RGB, ``alpha`` (H, W) accumulated opacity,
    ``means2d`` (N, 2) the projected centres (their gradient drives densification; ``None``
    where the back end does not expose it), ``radii_px`` (N,) 0 where a Gaussian is culled."""
    image: object
    alpha: object
    means2d: object
    radii_px: object


def eval_sh(degree: int, coeffs, dirs):
    """Colour (N, 3) of SH ``coeffs`` (N, (degree+1)², 3) along unit ``dirs`` (N, 3)."""
    c = coeffs
    out = SH_C[0] * c[:, 0]
    if degree < 1:
        return out
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    out = out - SH_C[1][0] * y * c[:, 1] + SH_C[1][0] * z * c[:, 2] - SH_C[1][0] * x * c[:, 3]
    if degree < 2:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    k = SH_C[2]
    out = (out + k[0] * xy * c[:, 4] + k[1] * yz * c[:, 5] + k[2] * (2 * zz - xx - yy) * c[:, 6]
           + k[3] * xz * c[:, 7] + k[4] * (xx - yy) * c[:, 8])
    if degree < 3:
        return out
    k = SH_C[3]
    return (out + k[0] * y * (3 * xx - yy) * c[:, 9] + k[1] * xy * z * c[:, 10]
            + k[2] * y * (4 * zz - xx - yy) * c[:, 11] + k[3] * z * (2 * zz - 3 * xx - 3 * yy) * c[:, 12]
            + k[4] * x * (4 * zz - xx - yy) * c[:, 13] + k[5] * z * (xx - yy) * c[:, 14]
            + k[6] * x * (xx - 3 * yy) * c[:, 15])


def _rotations(quats):
    q = quats / quats.norm(dim=1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)


def project(means, quats, log_scales, opacity, K, world_to_camera, width_px: int, height_px: int):
    """Camera-frame depth (N,), pixel centres (N, 2), inverse 2D covariance (N, 3) as (a, b, c)
    of [[a, b], [b, c]], half-extent in pixels along x and y (N, 2) of the box where α can
    reach 1/255, and which Gaussians are in front and touch the image (N,) bool."""
    R, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
    p = means @ R.T + t
    z = p[:, 2]
    front = z > _NEAR_M
    zs = torch.where(front, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # The reference clamps x/z, y/z to 1.3× the half field of view before the Jacobian: far
    # outside the image the linearisation blows a Gaussian up to cover everything.
    lim_x = 1.3 * max(float(cx), width_px - 1 - float(cx)) / float(fx) + 1e-6
    lim_y = 1.3 * max(float(cy), height_px - 1 - float(cy)) / float(fy) + 1e-6
    tx = (p[:, 0] / zs).clamp(-lim_x, lim_x) * zs
    ty = (p[:, 1] / zs).clamp(-lim_y, lim_y) * zs
    uv = torch.stack([fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy], 1)
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / zs ** 2, zero, fy / zs, -fy * ty / zs ** 2], 1).reshape(-1, 2, 3)
    M = _rotations(quats) * torch.exp(log_scales)[:, None, :]        # R S
    cov3 = M @ M.transpose(1, 2)
    T = J @ R[None]
    cov2 = T @ cov3 @ T.transpose(1, 2)
    a = cov2[:, 0, 0] + _DILATION_PX2
    b = cov2[:, 0, 1]
    c = cov2[:, 1, 1] + _DILATION_PX2
    det = (a * c - b * b).clamp_min(1e-12)
    conic = torch.stack([c / det, -b / det, a / det], 1)
    # The box where α can reach 1/255: at most 3σ (the reference's cut), less for a faint
    # Gaussian (o·exp(−k²/2) < 1/255 beyond k = sqrt(2 ln(255 o))), per image axis.
    k = torch.sqrt(2 * torch.log((255 * opacity.detach()).clamp_min(1.0))).clamp(max=3.0)
    radius = torch.stack([torch.ceil(k * torch.sqrt(a.detach())), torch.ceil(k * torch.sqrt(c.detach()))], 1)
    visible = (front & (k > 0) & (uv[:, 0] + radius[:, 0] > -0.5) & (uv[:, 0] - radius[:, 0] < width_px - 0.5)
               & (uv[:, 1] + radius[:, 1] > -0.5) & (uv[:, 1] - radius[:, 1] < height_px - 0.5))
    return z, uv, conic, radius, visible


def rasterize_torch(uv, conic, radius, depth, opacity, colours, visible, width_px: int, height_px: int, background):
    """Composite the projected Gaussians into an (H, W, 3) image and (H, W) alpha.

    Every (Gaussian, 4×4 tile) pair the Gaussian's box touches is one row of 16 pixels;
    rows sorted by tile, then depth. Transmittance before a row is exp of the exclusive
    cumulative sum of log(1 − α) within its tile (float64: the sum runs over every row of the
    image), so the compositing is one vectorised pass with no per-tile loop."""
    dev = uv.device
    s = _TILE_PX
    tiles_x, tiles_y = -(-width_px // s), -(-height_px // s)
    idx = torch.nonzero(visible).squeeze(1)
    r = radius[idx]
    c = uv[idx].detach()
    x0 = ((c[:, 0] - r[:, 0] + 0.5) / s).floor().clamp(0, tiles_x - 1).long()
    x1 = ((c[:, 0] + r[:, 0] + 0.5) / s).floor().clamp(0, tiles_x - 1).long()
    y0 = ((c[:, 1] - r[:, 1] + 0.5) / s).floor().clamp(0, tiles_y - 1).long()
    y1 = ((c[:, 1] + r[:, 1] + 0.5) / s).floor().clamp(0, tiles_y - 1).long()
    nx, ny = x1 - x0 + 1, y1 - y0 + 1
    counts = nx * ny
    g = torch.repeat_interleave(idx, counts)
    start = torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    k = torch.arange(len(g), device=dev) - start
    nxr = torch.repeat_interleave(nx, counts)
    tx = torch.repeat_interleave(x0, counts) + k % nxr
    ty = torch.repeat_interleave(y0, counts) + k // nxr
    tile = ty * tiles_x + tx
    # Sort by tile, then by depth: depth's rank keys the secondary order exactly.
    rank = torch.empty_like(idx)
    rank[torch.argsort(depth[idx].detach())] = torch.arange(len(idx), device=dev)
    local = torch.searchsorted(idx, g)
    order = torch.argsort(tile * len(idx) + rank[local])
    g, tile, tx, ty = g[order], tile[order], tx[order], ty[order]
    oy, ox = torch.meshgrid(torch.arange(s, device=dev), torch.arange(s, device=dev), indexing="ij")
    px = (tx[:, None] * s + ox.reshape(1, -1))                  # (P, S)
    py = (ty[:, None] * s + oy.reshape(1, -1))
    inside = (px < width_px) & (py < height_px)
    pix = torch.where(inside, py * width_px + px, torch.zeros_like(px))
    last = torch.ones(len(tile), dtype=torch.bool, device=dev)
    last[:-1] = tile[1:] != tile[:-1]
    first = torch.ones_like(last)
    first[1:] = last[:-1]
    rows = torch.arange(len(tile), device=dev)
    seg_start = torch.cummax(torch.where(first, rows, torch.zeros_like(rows)), 0)[0]
    seg_end = torch.where(last, rows, torch.full_like(rows, len(rows))).flip(0).cummin(0)[0].flip(0)
    bg = torch.as_tensor(background, dtype=uv.dtype, device=dev)
    rgb, acc = _Composite.apply(uv, conic, opacity, colours, g, px, py, inside, pix, seg_start, seg_end,
                                width_px * height_px)
    image = rgb + (1 - acc)[:, None] * bg
    return image.reshape(height_px, width_px, 3), acc.reshape(height_px, width_px)


def _alpha(uv, conic, opacity, g, px, py, inside):
    """Per row and pixel: offsets from the Gaussian's centre, its conic, exp(power), α, and
    where α responds to its inputs (neither cut at 1/255 nor clamped at 0.99)."""
    dx = px.to(uv.dtype) - uv[g, 0:1]
    dy = py.to(uv.dtype) - uv[g, 1:2]
    co = conic[g]
    power = -0.5 * (co[:, 0:1] * dx * dx + co[:, 2:3] * dy * dy) - co[:, 1:2] * dx * dy
    gauss = torch.exp(power.clamp(max=0.0))
    raw = opacity[g, None] * gauss
    valid = (raw >= _ALPHA_MIN) & inside & (power <= 0)
    alpha = _where0(valid, raw.clamp(max=_ALPHA_MAX), 0.0)
    return dx, dy, co, gauss, alpha, valid & (raw < _ALPHA_MAX)


class _Composite(torch.autograd.Function):
    """Alpha compositing of the sorted (Gaussian, tile) rows with a hand-written backward
    (the reference's: dL/dα_i = T_i·dL/dw_i − Σ_{j>i} w_j·dL/dw_j / (1 − α_i), w = αT), a
    third faster on a CPU than autograd through the same expressions."""

    @staticmethod
    def forward(ctx, uv, conic, opacity, colours, g, px, py, inside, pix, seg_start, seg_end, n_pix):
        dx, dy, co, gauss, alpha, live = _alpha(uv, conic, opacity, g, px, py, inside)
        log_t = torch.log1p(-alpha).double()
        csum = log_t.cumsum(0)
        before = csum[seg_start] - log_t[seg_start]                   # the tile's sum before its first row
        trans = torch.exp(csum - log_t - before).to(alpha.dtype)     # exclusive: the light reaching the row
        w = alpha * trans
        flat = pix.reshape(-1)
        rgb = torch.zeros(n_pix, 3, dtype=uv.dtype, device=uv.device).index_add_(
            0, flat, (w[..., None] * colours[g][:, None, :]).reshape(-1, 3))
        acc = torch.zeros(n_pix, dtype=uv.dtype, device=uv.device).index_add_(0, flat, w.reshape(-1))
        ctx.save_for_backward(colours, g, pix, seg_end, dx, dy, co, gauss, alpha, live, trans)
        ctx.shapes = (uv.shape, conic.shape, opacity.shape)
        return rgb, acc

    @staticmethod
    def backward(ctx, g_rgb, g_acc):
        colours, g, pix, seg_end, dx, dy, co, gauss, alpha, live, trans = ctx.saved_tensors
        uv_shape, conic_shape, opacity_shape = ctx.shapes
        w = alpha * trans
        gp = g_rgb[pix]                                                # (P, S, 3)
        dl_dw = (gp * colours[g][:, None, :]).sum(-1) + g_acc[pix]
        d_col = torch.zeros_like(colours).index_add_(0, g, (w[..., None] * gp).sum(1))
        u = (dl_dw * w).double().cumsum(0)
        after = (u[seg_end] - u).to(alpha.dtype)                       # Σ over the rows behind, same pixel
        dl_da = dl_dw * trans - after / (1 - alpha)
        dl_dpow = _where0(live, dl_da * alpha, 0.0)
        d_op = colours.new_zeros(opacity_shape).index_add_(0, g, _where0(live, dl_da * gauss, 0.0).sum(1))
        d_con = torch.stack([(-0.5 * dx * dx * dl_dpow).sum(1), (-dx * dy * dl_dpow).sum(1),
                             (-0.5 * dy * dy * dl_dpow).sum(1)], 1)
        d_uv = torch.stack([(dl_dpow * (co[:, 0:1] * dx + co[:, 1:2] * dy)).sum(1),
                            (dl_dpow * (co[:, 1:2] * dx + co[:, 2:3] * dy)).sum(1)], 1)
        return (colours.new_zeros(uv_shape).index_add_(0, g, d_uv),
                colours.new_zeros(conic_shape).index_add_(0, g, d_con), d_op, d_col) + (None,) * 8


def _where0(mask, x, other: float):
    return torch.where(mask, x, torch.full_like(x, other))


def backend_of(device) -> str:
    """``gsplat`` on a CUDA device where gsplat imports, else ``torch``."""
    if getattr(device, "type", str(device)) == "cuda":
        try:
            import gsplat  # noqa: F401
            return "gsplat"
        except ImportError:
            pass
    return "torch"


def render(params: dict, sh_degree: int, K, world_to_camera, width_px: int, height_px: int, background,
           *, backend: str = "torch") -> Rendering:
    """Render the Gaussians ``params`` (tensors ``means`` (N, 3) m, ``quats`` (N, 4) w x y z,
    ``log_scales`` (N, 3), ``opacity_logit`` (N,), ``sh`` (N, (d+1)², 3)) through ``K`` (3, 3)
    and ``world_to_camera`` (4, 4), OpenCV axes, on either back end."""
    means, quats, log_scales = params["means"], params["quats"], params["log_scales"]
    opacity = torch.sigmoid(params["opacity_logit"])
    n_coef = (sh_degree + 1) ** 2
    sh = params["sh"][:, :n_coef]
    if backend == "gsplat":
        from gsplat import rasterization
        colours, alphas, meta = rasterization(
            means, quats, torch.exp(log_scales), opacity, sh, world_to_camera[None], K[None], width_px, height_px,
            sh_degree=sh_degree, backgrounds=background[None], packed=False, absgrad=False)
        means2d = meta["means2d"]                  # (1, N, 2) pixels; its gradient drives densification
        if means2d.requires_grad:
            means2d.retain_grad()
        radii = meta["radii"][0]                   # (N,) or, from gsplat 1.5, (N, 2) per axis
        return Rendering(colours[0], alphas[0, ..., 0], means2d, radii.max(-1).values if radii.dim() == 2 else radii)
    depth, uv, conic, radius, visible = project(means, quats, log_scales, opacity, K, world_to_camera, width_px,
                                                height_px)
    if uv.requires_grad:
        uv.retain_grad()
    centre = -world_to_camera[:3, :3].T @ world_to_camera[:3, 3]
    dirs = means - centre
    dirs = dirs / dirs.norm(dim=1, keepdim=True).clamp_min(1e-12)
    colours = (eval_sh(sh_degree, sh, dirs) + 0.5).clamp_min(0.0)
    image, alpha = rasterize_torch(uv, conic, radius, depth, opacity, colours, visible, width_px, height_px,
                                   background)
    return Rendering(image, alpha, uv, torch.where(visible, radius.max(1).values, torch.zeros_like(depth)))


def ssim_torch(a, b, *, window: int = 11, sigma: float = 1.5):
    """SSIM map (H, W) of two (H, W, 3) images in [0, 1] (Wang et al. 2004: an 11-tap Gaussian
    window of σ 1.5, C1 = 0.01², C2 = 0.03²; mean over channels; borders 'same'-padded)."""
    x = torch.arange(window, dtype=a.dtype, device=a.device) - window // 2
    g = torch.exp(-x * x / (2 * sigma * sigma))
    g = g / g.sum()
    gx = g.reshape(1, 1, 1, window).expand(3, 1, 1, window)
    gy = g.reshape(1, 1, window, 1).expand(3, 1, window, 1)
    A = a.permute(2, 0, 1)[None]
    B = b.permute(2, 0, 1)[None]

    def blur(t):        # the 2D Gaussian window is separable: two 1D passes
        return F.conv2d(F.conv2d(t, gx, padding=(0, window // 2), groups=3), gy, padding=(window // 2, 0), groups=3)
    mu_a, mu_b = blur(A), blur(B)
    saa = blur(A * A) - mu_a * mu_a
    sbb = blur(B * B) - mu_b * mu_b
    sab = blur(A * B) - mu_a * mu_b
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    m = ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a * mu_a + mu_b * mu_b + c1) * (saa + sbb + c2))
    return m[0].mean(0)


def psnr_db(a, b, mask=None) -> float:
    """PSNR in dB of images in [0, 1] (over ``mask`` where given)."""
    d = (a - b) ** 2
    mse = float(d[mask].mean() if mask is not None else d.mean())
    return math.inf if mse == 0 else -10 * math.log10(mse)
