"""The compression benchmark of SceneHub4D Section 5 (``station-process compress``): what each
pipeline costs in bitrate against how far the reconstruction it decodes to is from the
uncompressed one.

Pipelines (all of them also send the four colour streams, H.265 yuv420p at QP 30):

- ``draco``: per frame, the textured TSDF mesh decimated by quadric error (95 %, 99 %), then
  Draco at position quantisation {lossless, 2, 4, 8, 14} bits, level 10 (:mod:`.mesh`). The
  receiver textures the decoded mesh from the decoded colour, judging visibility by the
  mesh's own depth rendered into each camera (it gets no depth images). Draco is intra-only:
  its rate is the mean size over the evaluated frames × the frame rate.
- ``h265-y``: each camera's depth as 8-bit codes over 500–3860 mm in the luma plane;
  ``h265-y12`` the same with 12-bit codes (Main12, ``gray12le``), where libx265 has them;
  ``h265-yuv``: Pece et al.'s triangle-wave packing over Y, U, V, 10-bit 4:4:4
  (:mod:`.packing` says why this packing and not a byte split).
- ``lossless``: 16-bit PNG as stored, and zstd over delta-coded depth (:mod:`.lossless`).

Video pipelines code one stream per camera over all the frames at a constant QP (libx265
``x265_preset``); the decoded depth is dequantised and fused into the point cloud as
``station-process run`` makes it (back-projection, voxel filter). The depth coded is the depth
processing reads (with the calibration's depth bias removed). Two choices beyond the paper,
both sent with the stream and counted in its rate:

- the Y-only quantisers span the camera sequence's own valid depth (two numbers), not a fixed
  500–3860 mm that would drop the room's far walls;
- holes (no depth, half of a registered 1080p image) are filled smoothly before coding and a
  lossless mask of them is sent beside (``holes="fill"``): coded as 0 in the picture, their
  edges cost bits and ring into depth in mid-air (``holes="zero"`` measures that).

Distortion, on the evaluated frames (``eval_frames`` spread evenly over the range, first and
last included), against the uncompressed reconstruction of the same kind: the fused cloud of
the uncompressed depth and colour for the point-cloud pipelines, the textured TSDF mesh of
the uncompressed frameset for ``draco``:

- ``chamfer_m`` (symmetric mean) and ``rmse_m`` (reconstruction → reference),
  :func:`process.metrics.geometry.compare` (exact point-to-surface distances to meshes);
- ``ssim``: multi-view SSIM (eq. 2) of renders over the four pose variants, the reference's
  renders cached; point clouds are splatted with the reference's disc radius, so the splat
  size does not change with the codec.

Bitrate (Mbps) = bits per second of all four cameras at the capture rate (``fps``): depth (or
mesh) plus colour, each also given alone.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import partial

import numpy as np

from ..scene import ProcessError, Scene, View
from . import packing as pk
from .mesh import DECIMATION_PCT, DRACO_BITS

__all__ = ["PIPELINES", "CompressConfig", "eval_frames", "pareto_front", "run_benchmark", "mark_pareto",
           "planned_points", "point_params", "restricted", "available"]

PIPELINES = ("draco", "h265-y", "h265-y12", "h265-yuv", "lossless")
VIDEO_PIPELINES = ("h265-y", "h265-y12", "h265-yuv")


@dataclass(frozen=True)
class CompressConfig:
    pipelines: tuple[str, ...] = PIPELINES
    qps: tuple[int, ...] = (5, 15, 25, 35, 45)
    draco_bits: tuple[int, ...] = DRACO_BITS
    decimation_pct: tuple[float, ...] = DECIMATION_PCT
    colour_qp: int | None = 30
    """QP of the colour streams; None keeps colour lossless (PNG), for the
    uncompressed end of the curve."""
    yuv_bits: int = 10
    x265_preset: str = "ultrafast"
    holes: str = "fill"
    """Depth holes in the video pipelines: ``fill`` (filled smoothly, a lossless mask beside,
    :func:`.packing.fill_invalid`) or ``zero`` (coded in the picture as 0, as is)."""
    voxel_m: float | None = 0.02
    """Voxel filter of the point clouds compared and rendered (None: every pixel a point)."""
    mesh_voxel_m: float = 0.02
    eval_frames: int = 2
    render_scale: float = 0.25
    n_random: int = 10
    seed: int = 42
    fps: int = 30
    samples: int = 100_000
    """Surface samples per mesh for Chamfer / RMSE."""
    decimation_timeout_s: float | None = 300.0

    def check(self) -> None:
        unknown = [p for p in self.pipelines if p not in PIPELINES]
        if unknown or not self.pipelines:
            raise ProcessError(f"--pipelines {','.join(self.pipelines)}: choose from {', '.join(PIPELINES)}")
        if any(not 0 <= q <= 51 for q in self.qps) or not self.qps:
            raise ProcessError(f"--qps {self.qps}: H.265 QPs are 0…51")
        if self.colour_qp is not None and not 0 <= self.colour_qp <= 51:
            raise ProcessError(f"--colour-qp {self.colour_qp}: H.265 QPs are 0…51 (or 'lossless')")
        if any(not 0 <= b <= 30 for b in self.draco_bits) or not self.draco_bits:
            raise ProcessError(f"--draco-bits {self.draco_bits}: Draco quantises to 0 (lossless) … 30 bits")
        if any(not 0 <= r < 100 for r in self.decimation_pct) or not self.decimation_pct:
            raise ProcessError(f"--decimation {self.decimation_pct}: % of triangles removed, in [0, 100)")
        if self.holes not in ("fill", "zero"):
            raise ProcessError(f"--holes {self.holes!r}: fill or zero")
        if self.eval_frames < 1:
            raise ProcessError(f"--eval-frames {self.eval_frames}: at least 1")
        if self.voxel_m is not None and self.voxel_m <= 0 or self.mesh_voxel_m <= 0:
            raise ProcessError("--voxel / --mesh-voxel: positive sizes in metres")


def eval_frames(frames: Sequence[int], k: int) -> list[int]:
    """``k`` frames spread evenly over ``frames``, the first and the last among them."""
    idx = np.unique(np.rint(np.linspace(0, len(frames) - 1, min(k, len(frames)))).astype(int))
    return [frames[i] for i in idx]


def pareto_front(rate: Sequence[float], quality: Sequence[float], *, higher_is_better: bool) -> np.ndarray:
    """Mask of the points no other point beats: at most the rate and at least the quality,
    one of them strictly."""
    r = np.asarray(rate, float)
    q = np.asarray(quality, float) * (1 if higher_is_better else -1)
    ok = np.isfinite(r) & np.isfinite(q)
    front = np.zeros(len(r), bool)
    for i in np.nonzero(ok)[0]:
        beaten = ok & (r <= r[i]) & (q >= q[i]) & ((r < r[i]) | (q > q[i]))
        front[i] = not beaten.any()
    return front


# ------------------------------------------------------------------------------------ coding

@dataclass
class _Stream:
    """One camera's coded sequence: total size, times, and the decoded evaluated frames."""
    size_bytes: int = 0
    encode_s: float = 0.0
    decode_s: float = 0.0
    decoded: dict[int, np.ndarray] = field(default_factory=dict)


def _video(arrays: list[np.ndarray], frames: list[int], keep: set[int], qp: int, pix_fmt: str,
           pack: Callable, unpack: Callable, cfg: CompressConfig) -> _Stream:
    from .video import encode_decode
    t = time.perf_counter()
    planes = [pack(a) for a in arrays]
    pack_s = time.perf_counter() - t
    c = encode_decode(planes, qp, pix_fmt, cfg.fps, cfg.x265_preset)
    t = time.perf_counter()
    decoded = {n: unpack(f) for n, f in zip(frames, c.frames)}
    unpack_s = time.perf_counter() - t
    return _Stream(c.size_bytes, pack_s + c.encode_s, c.decode_s + unpack_s,
                   {n: a for n, a in decoded.items() if n in keep})


def _intra(arrays: list[np.ndarray], frames: list[int], keep: set[int], encode: Callable, decode: Callable,
           what: str) -> _Stream:
    """A lossless per-image coder; its decoding is checked to be exact."""
    s = _Stream()
    for n, a in zip(frames, arrays):
        t = time.perf_counter()
        data = encode(a)
        t1 = time.perf_counter()
        back = decode(data)
        s.encode_s += t1 - t
        s.decode_s += time.perf_counter() - t1
        s.size_bytes += len(data)
        if not np.array_equal(back, a):
            raise RuntimeError(f"{what} did not decode frame {n} exactly")
        if n in keep:
            s.decoded[n] = back
    return s


def _identity(a):
    return a


def _video_codecs(cfg: CompressConfig, near_mm: float, far_mm: float) -> dict[str, tuple[str, Callable, Callable]]:
    """pipeline → (pix_fmt, pack, unpack) of the depth video pipelines asked for; the Y-only
    quantisers span ``near_mm`` … ``far_mm``."""
    yuv_fmt = {8: "yuv444p", 10: "yuv444p10le", 12: "yuv444p12le"}[cfg.yuv_bits]
    rng = {"near_mm": near_mm, "far_mm": far_mm}
    table = {"h265-y": ("gray", partial(pk.pack_y, bits=8, **rng), partial(pk.unpack_y, bits=8, **rng)),
             "h265-y12": ("gray12le", partial(pk.pack_y, bits=12, **rng), partial(pk.unpack_y, bits=12, **rng)),
             "h265-yuv": (yuv_fmt, partial(pk.pack_yuv, bits=cfg.yuv_bits), partial(pk.unpack_yuv, bits=cfg.yuv_bits))}
    return {p: table[p] for p in VIDEO_PIPELINES if p in cfg.pipelines}


def depth_range_mm(depths: Sequence[np.ndarray]) -> tuple[int, int]:
    """The smallest and largest valid depth of a camera's sequence: the Y-only quantiser's range
    (sent with the stream), so no code is spent on depth that does not occur."""
    lo = min((int(d[d > 0].min()) for d in depths if d.any()), default=pk.NEAR_MM)
    hi = max((int(d.max()) for d in depths if d.any()), default=pk.FAR_MM)
    return lo, max(hi, lo + 1)


def _holes(depths: list[np.ndarray], frames: list[int], keep: set[int]) -> tuple[list[np.ndarray], _Stream]:
    """The filled depth the codec sees, and the lossless hole masks as a stream of their own."""
    from .lossless import mask_compress, mask_decompress
    t = time.perf_counter()
    filled = [pk.fill_invalid(d) for d in depths]
    fill_s = time.perf_counter() - t
    masks = _intra([d > 0 for d in depths], frames, keep, mask_compress,
                   partial(mask_decompress, shape=depths[0].shape), "hole mask")
    masks.encode_s += fill_s
    return filled, masks


def _code_camera(views: list[View], frames: list[int], keep: set[int], cfg: CompressConfig,
                 tick: Callable[[str], None]) -> tuple[_Stream, dict[tuple[str, str], _Stream], dict]:
    """One camera's colour stream, every depth stream of its frames, and what they share."""
    from .lossless import ZSTD_LEVEL, delta_compress, delta_decompress, png_decode, png_encode
    colours = [v.color for v in views]
    depths = [v.depth_mm for v in views]
    if cfg.colour_qp is None:
        colour = _intra(colours, frames, keep, png_encode, png_decode, "colour PNG")
    else:
        colour = _video(colours, frames, keep, cfg.colour_qp, "yuv420p", _identity, _identity, cfg)
    tick("colour")
    near_mm, far_mm = depth_range_mm(depths)
    video = _video_codecs(cfg, near_mm, far_mm)
    shared = {"y_range_mm": [near_mm, far_mm]}
    coded, masks = (_holes(depths, frames, keep) if cfg.holes == "fill" and video else (depths, None))
    depth: dict[tuple[str, str], _Stream] = {}
    for p, (pix_fmt, pack, unpack) in video.items():
        for qp in cfg.qps:
            s = _video(coded, frames, keep, qp, pix_fmt, pack, unpack, cfg)
            if masks is not None:
                s.size_bytes += masks.size_bytes
                s.encode_s += masks.encode_s
                s.decode_s += masks.decode_s
                s.decoded = {n: np.where(masks.decoded[n], a, 0).astype(np.uint16) for n, a in s.decoded.items()}
            depth[(p, f"QP {qp}")] = s
            tick(f"{p} QP {qp}")
    if masks is not None:
        shared["mask_bytes"] = masks.size_bytes
    if "lossless" in cfg.pipelines:
        shape = depths[0].shape
        depth[("lossless", "PNG 16-bit")] = _intra(depths, frames, keep, png_encode, png_decode, "depth PNG")
        depth[("lossless", f"delta + zstd {ZSTD_LEVEL}")] = _intra(
            depths, frames, keep, delta_compress, partial(delta_decompress, shape=shape), "delta + zstd")
        tick("lossless")
    return colour, depth, shared


# ------------------------------------------------------------------------------ distortion

def _distortion(reference, test, ref_renderer, test_renderer, poses, K, size_px, cache, samples: int) -> dict:
    from ..metrics.geometry import compare
    from ..metrics.ssim import multiview_ssim, multiview_summary
    # every point of a cloud (no subsample): two clouds equal point for point then compare as 0
    g = compare(test, reference, samples=samples, max_points=None)
    mv = multiview_summary(multiview_ssim(ref_renderer, test_renderer, poses, K, size_px, reference_cache=cache))
    return {"ssim": mv["ssim_mv"], "ssim_by_pose_type": {k: v["ssim"] for k, v in mv["pose_types"].items()},
            "psnr_db": {k: v["psnr_db"] for k, v in mv["pose_types"].items()},
            "chamfer_m": g.chamfer_m, "rmse_m": g.rmse_m, "chamfer_m2": g.chamfer_m2, "hausdorff_m": g.hausdorff_m,
            "completion_ratio": g.completion_ratio}


def _textured(vertices: np.ndarray, triangles: np.ndarray, views: Sequence[View]):
    """The mesh textured from ``views`` (process/texture.py), as a renderable Mesh."""
    from geometry.mesh import Mesh, Texture
    from ..texture import texture_mesh
    uvs, atlas, _ = texture_mesh(vertices, triangles, views)
    return Mesh(vertices, triangles, uvs=uvs, material=np.zeros(len(triangles), np.int32), textures=[Texture(atlas)])


def _receiver_views(vertices: np.ndarray, triangles: np.ndarray, views: Sequence[View]) -> list[View]:
    """``views`` (decoded colour) with the depth of the decoded mesh itself in place of the
    captured depth, which the Draco receiver does not get."""
    from geometry.mesh import Mesh
    from ..metrics.render import MeshRendering
    r = MeshRendering(Mesh(vertices, triangles))
    out = []
    for v in views:
        w, h = v.size
        z = r.render(v.K, v.world_to_camera, w, h).depth_m
        depth_mm = np.where(np.isfinite(z), np.clip(np.rint(z * 1000.0), 1, 65534), 0).astype(np.uint16)
        out.append(replace(v, depth_mm=depth_mm))
    return out


def _evaluate_clouds(ref_views, decoded_views, cfg, poses, K, size_px, tick) -> dict:
    from ..metrics.render import PointCloudRenderer
    from ..ptcl import PtclConfig, fuse
    pt = PtclConfig(voxel_m=cfg.voxel_m)
    reference = fuse(ref_views, pt)
    ref_r = PointCloudRenderer(reference)
    cache: dict = {}
    out, lossless = {}, None
    for key, views in decoded_views.items():
        if key[0] == "lossless" and lossless is not None:
            out[key] = lossless            # exact depth: the same cloud as the other lossless coder's
        else:
            cloud = fuse(views, pt)
            out[key] = _distortion(reference, cloud, ref_r, PointCloudRenderer(cloud, radius_m=ref_r.radius_m),
                                   poses, K, size_px, cache, cfg.samples) | {"points": len(cloud)}
            if key[0] == "lossless":
                lossless = out[key]
        tick(f"{key[0]} {key[1]}")
    return out


def _evaluate_draco(ref_views, colour_views, cfg, poses, K, size_px, tick) -> dict:
    from geometry.mesh import Mesh
    from ..metrics.render import renderer
    from ..tsdf import MeshConfig, tsdf_mesh
    from .mesh import draco_ladder
    n = ref_views[0].frame
    t = time.perf_counter()
    V, T, _, stats = tsdf_mesh(ref_views, MeshConfig(voxel_m=cfg.mesh_voxel_m), colors=False)
    if stats["empty"]:
        raise ProcessError(f"frame {n}: no mesh to compress ({stats['empty']})")
    reference = _textured(V, T, ref_views)
    mesh_s = time.perf_counter() - t
    ref_r = renderer(reference)
    cache: dict = {}
    out = {}
    for p in draco_ladder(Mesh(V, T), reductions_pct=cfg.decimation_pct, bits=cfg.draco_bits,
                          timeout_s=cfg.decimation_timeout_s):
        c = p.coded
        test = _textured(c.vertices, c.triangles, _receiver_views(c.vertices, c.triangles, colour_views))
        out[("draco", f"{p.reduction_pct:g} % q{p.quantization_bits}")] = _distortion(
            reference, test, ref_r, renderer(test), poses, K, size_px, cache, cfg.samples) | {
            "size_bytes": c.size_bytes, "encode_s": c.encode_s, "decode_s": c.decode_s, "triangles": len(c.triangles),
            "reference_triangles": len(T), "decimation_s": p.decimation_s, "reference_mesh_s": mesh_s,
            "reduction_pct": p.reduction_pct, "quantization_bits": p.quantization_bits}
        tick(f"draco {p.reduction_pct:g} % q{p.quantization_bits}")
    return out


# ------------------------------------------------------------------------------------- run

def _mean(values) -> float:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else float("nan")


def _mbps(total_bytes: float, frames: int, fps: int) -> float:
    return total_bytes * 8.0 * fps / frames / 1e6


def run_benchmark(scene: Scene, frames: Sequence[int], config: CompressConfig | None = None, *,
                  progress: bool = True) -> dict:
    """Every point of every pipeline over ``frames`` of ``scene``: JSON-ready (module docstring)."""
    from tqdm import tqdm
    from ..metrics.dataset import render_camera, session_poses
    cfg = config or CompressConfig()
    cfg.check()
    frames = list(frames)
    cfg, notes = available(cfg)
    evals = eval_frames(frames, cfg.eval_frames)
    keep = set(evals)
    n_video = sum(p in cfg.pipelines for p in VIDEO_PIPELINES)
    n_depth = n_video * len(cfg.qps) + ("lossless" in cfg.pipelines)
    n_points = n_video * len(cfg.qps) + 2 * ("lossless" in cfg.pipelines)
    n_draco = len(cfg.decimation_pct) * len(cfg.draco_bits) if "draco" in cfg.pipelines else 0
    bar = tqdm(total=len(scene.cameras) * (1 + n_depth) + len(evals) * (n_points + n_draco), desc="compress",
               unit="step", disable=not progress)

    def tick(what: str) -> None:
        bar.set_postfix_str(what, refresh=False)
        bar.update()

    t0 = time.perf_counter()
    colour: dict[str, _Stream] = {}
    per_camera: dict[str, dict] = {}
    originals: dict[int, list[View]] = {}       # the evaluated frames' views, as read
    depth: dict[tuple[str, str], dict[str, _Stream]] = {}
    try:
        for cam in scene.cameras:
            try:
                views = [scene.view(cam, n) for n in frames]
            except ProcessError as e:
                raise ProcessError(f"{e} (compression codes every camera over every frame: choose --frames "
                                   "without gaps)") from None
            colour[cam], streams, per_camera[cam] = _code_camera(views, frames, keep, cfg, tick)
            for v in views:
                if v.frame in keep:
                    originals.setdefault(v.frame, []).append(v)
            for key, s in streams.items():
                depth.setdefault(key, {})[cam] = s
            del views
        coding_s = time.perf_counter() - t0
        poses = session_poses(scene, n_random=cfg.n_random, seed=cfg.seed, frame=evals[0])
        K, size_px = render_camera(scene, cfg.render_scale)
        per_frame: dict[tuple[str, str], list[dict]] = {}
        for n in evals:
            ref_views = originals[n]
            colour_views = [replace(v, color=colour[v.camera].decoded[n]) for v in ref_views]
            decoded = {key: [replace(v, depth_mm=cams[v.camera].decoded[n]) for v in colour_views]
                       for key, cams in depth.items()}
            results = _evaluate_clouds(ref_views, decoded, cfg, poses, K, size_px, tick) if decoded else {}
            if "draco" in cfg.pipelines:
                results |= _evaluate_draco(ref_views, colour_views, cfg, poses, K, size_px, tick)
            for key, r in results.items():
                per_frame.setdefault(key, []).append({"frame": n} | r)
    finally:
        bar.close()
    points = _points(per_frame, colour, depth, per_camera, len(frames), cfg)
    return {"session": str(scene.root), "frames": [frames[0], frames[-1]], "n_frames": len(frames),
            "eval_frames": evals, "cameras": scene.cameras, "config": asdict(cfg), "points": points,
            "colour": _colour_summary(colour, len(frames), cfg), "render_size_px": list(size_px),
            "pose_views": {k: len(v) for k, v in poses.items()}, "per_camera": per_camera, "coding_s": coding_s,
            "elapsed_s": time.perf_counter() - t0, "notes": notes, "units": UNITS}


UNITS = {"bitrate_mbps": "Mbit/s, all cameras, depth or mesh + colour, at config.fps",
         "depth_mbps": "Mbit/s (mesh for draco; hole masks included)", "mask_mbps": "Mbit/s of the lossless hole masks",
         "colour_mbps": "Mbit/s", "ssim": "multi-view SSIM (eq. 2), mean over pose types",
         "chamfer_m": "m, symmetric mean", "rmse_m": "m, reconstruction → reference", "chamfer_m2": "m² (eq. 5)",
         "encode_s_per_frameset": "s (all cameras; packing included)",
         "decode_s_per_frameset": "s (all cameras; unpacking included)"}


def _colour_summary(colour: dict[str, _Stream], n_frames: int, cfg: CompressConfig) -> dict:
    size = sum(s.size_bytes for s in colour.values())
    return {"codec": "PNG (lossless)" if cfg.colour_qp is None else f"H.265 yuv420p QP {cfg.colour_qp}",
            "size_bytes": size, "mbps": _mbps(size, n_frames, cfg.fps),
            "encode_s_per_frameset": sum(s.encode_s for s in colour.values()) / n_frames,
            "decode_s_per_frameset": sum(s.decode_s for s in colour.values()) / n_frames}


def _points(per_frame, colour, depth, per_camera, n_frames: int, cfg: CompressConfig) -> list[dict]:
    colour_mbps = _mbps(sum(s.size_bytes for s in colour.values()), n_frames, cfg.fps)
    points = []
    for (pipeline, setting), rows in per_frame.items():
        if pipeline == "draco":
            depth_mbps = _mbps(_mean(r["size_bytes"] for r in rows), 1, cfg.fps)
            enc = _mean(r["encode_s"] for r in rows)
            dec = _mean(r["decode_s"] for r in rows)
            params = {"reduction_pct": rows[0]["reduction_pct"], "quantization_bits": rows[0]["quantization_bits"]}
        else:
            streams = depth[(pipeline, setting)].values()
            depth_mbps = _mbps(sum(s.size_bytes for s in streams), n_frames, cfg.fps)
            enc = sum(s.encode_s for s in streams) / n_frames
            dec = sum(s.decode_s for s in streams) / n_frames
            if pipeline in VIDEO_PIPELINES:
                mask = _mbps(sum(c.get("mask_bytes", 0) for c in per_camera.values()), n_frames, cfg.fps)
                params = {"qp": int(setting.split()[1]), "mask_mbps": mask}
            else:
                params = {"codec": setting}
        points.append({"pipeline": pipeline, "setting": setting} | params | {
            "bitrate_mbps": depth_mbps + colour_mbps, "depth_mbps": depth_mbps, "colour_mbps": colour_mbps,
            "ssim": _mean(r["ssim"] for r in rows), "chamfer_m": _mean(r["chamfer_m"] for r in rows),
            "rmse_m": _mean(r["rmse_m"] for r in rows), "chamfer_m2": _mean(r["chamfer_m2"] for r in rows),
            "encode_s_per_frameset": enc, "decode_s_per_frameset": dec, "per_frame": rows})
    return mark_pareto(points)


def mark_pareto(points: list[dict]) -> list[dict]:
    """Flag each Draco point on the SSIM and the Chamfer Pareto front of its decimation level
    (a front of the points together, so set again whenever one of them is re-made)."""
    def value(x):
        return float("nan") if x is None else x
    for r in {p.get("reduction_pct") for p in points if p["pipeline"] == "draco"}:
        group = [p for p in points if p["pipeline"] == "draco" and p["reduction_pct"] == r]
        rate = [value(p["bitrate_mbps"]) for p in group]
        for key, metric, better in (("pareto_ssim", "ssim", True), ("pareto_chamfer", "chamfer_m", False)):
            for p, on in zip(group, pareto_front(rate, [value(p[metric]) for p in group], higher_is_better=better)):
                p[key] = bool(on)
    return points


def planned_points(cfg: CompressConfig) -> dict[tuple[str, str], dict]:
    """(pipeline, setting) of every point ``cfg`` asks for → what sets that point apart
    (the setting strings are the ones :func:`run_benchmark` gives its points)."""
    from .lossless import ZSTD_LEVEL
    out: dict[tuple[str, str], dict] = {}
    for p in cfg.pipelines:
        if p in VIDEO_PIPELINES:
            out |= {(p, f"QP {q}"): {"qp": q} for q in cfg.qps}
        elif p == "lossless":
            out |= {(p, codec): {"codec": codec} for codec in ("PNG 16-bit", f"delta + zstd {ZSTD_LEVEL}")}
        elif p == "draco":
            out |= {(p, f"{r:g} % q{b}"): {"reduction_pct": r, "quantization_bits": b}
                    for r in cfg.decimation_pct for b in cfg.draco_bits}
    return out


def point_params(cfg: CompressConfig, pipeline: str, point: dict) -> dict:
    """Every setting a point of ``pipeline`` depends on: the colour streams and the
    distortion measurement, which all points share, and its pipeline's own."""
    shared = ["colour_qp", "fps", "eval_frames", "render_scale", "n_random", "seed", "samples"]
    own = {"h265-y": ["x265_preset", "holes", "voxel_m"], "h265-y12": ["x265_preset", "holes", "voxel_m"],
           "h265-yuv": ["x265_preset", "holes", "voxel_m", "yuv_bits"], "lossless": ["voxel_m"],
           "draco": ["mesh_voxel_m", "decimation_timeout_s"]}[pipeline]
    if cfg.colour_qp is not None:
        shared.append("x265_preset")
    c = asdict(cfg)
    return {"pipeline": pipeline, **point, **{k: c[k] for k in sorted(set(shared + own))}}


def restricted(cfg: CompressConfig, keys) -> CompressConfig:
    """``cfg`` narrowed to the pipelines and settings of the points ``keys`` (a Draco ladder
    is a product of reductions and bits, so some points beside them may be made too)."""
    plan = planned_points(cfg)
    keys = [k for k in keys if k in plan]

    def chosen(field_name: str, pipelines, default):
        vals = {plan[k][field_name] for k in keys if k[0] in pipelines}
        return tuple(v for v in default if v in vals) or default
    return replace(cfg, pipelines=tuple(p for p in cfg.pipelines if any(k[0] == p for k in keys)),
                   qps=chosen("qp", VIDEO_PIPELINES, cfg.qps),
                   draco_bits=chosen("quantization_bits", ("draco",), cfg.draco_bits),
                   decimation_pct=chosen("reduction_pct", ("draco",), cfg.decimation_pct))


def available(cfg: CompressConfig) -> tuple[CompressConfig, list[str]]:
    """``cfg`` without the pipelines this machine's codecs cannot run, and a note for each."""
    from .video import main12_available
    if "h265-y12" in cfg.pipelines and not main12_available():
        return (replace(cfg, pipelines=tuple(p for p in cfg.pipelines if p != "h265-y12")),
                ["h265-y12 left out: this libx265 build takes no 12-bit (Main12) input"])
    return cfg, []
