"""What ``station-process compress`` writes beside its JSON: the Fig. 9-style plot (SSIM,
Chamfer and RMSE against bitrate, one curve per pipeline; Draco as the Pareto front of each
decimation level) and a Markdown table of every point."""
from __future__ import annotations

import numpy as np

__all__ = ["curves", "figure", "table_markdown"]


def curves(points: list[dict], metric: str) -> dict[str, tuple[list[float], list[float]]]:
    """Series name → (bitrates, values) sorted by bitrate: a curve per video pipeline, the
    lossless points, and each Draco decimation level's Pareto front for ``metric``."""
    front_key = {"ssim": "pareto_ssim", "chamfer_m": "pareto_chamfer", "rmse_m": "pareto_chamfer"}[metric]
    groups: dict[str, list[dict]] = {}
    for p in points:
        if p["pipeline"] == "draco":
            if not p.get(front_key, True):
                continue
            name = f"draco {p['reduction_pct']:g}%"
        else:
            name = p["pipeline"]
        groups.setdefault(name, []).append(p)
    out = {}
    for name, ps in groups.items():
        ps = sorted(ps, key=lambda p: p["bitrate_mbps"])
        scale = 1e3 if metric != "ssim" else 1.0
        # a point read back from compress.json has None where it was NaN
        out[name] = ([p["bitrate_mbps"] for p in ps],
                     [float("nan") if p[metric] is None else p[metric] * scale for p in ps])
    return out


def figure(doc: dict) -> np.ndarray:
    from ..metrics.plots import line_plot, panel
    pts = doc["points"]
    colour = doc["colour"]["codec"]
    imgs = [line_plot(curves(pts, "ssim"), title=f"multi-view SSIM vs bitrate (colour {colour})",
                      xlabel="bitrate (Mbps, log)", ylabel="SSIM", xlog=True, size_px=(640, 420)),
            line_plot(curves(pts, "chamfer_m"), title="Chamfer distance vs bitrate (lossless: 0, off the log axis)",
                      xlabel="bitrate (Mbps, log)", ylabel="Chamfer (mm, log)", xlog=True, ylog=True, size_px=(640, 420)),
            line_plot(curves(pts, "rmse_m"), title="RMSE vs bitrate (lossless: 0, off the log axis)",
                      xlabel="bitrate (Mbps, log)", ylabel="RMSE (mm, log)", xlog=True, ylog=True, size_px=(640, 420))]
    return panel(imgs, 3)


def _f(x, fmt):
    return "—" if x is None or not np.isfinite(x) else format(x, fmt)


def table_markdown(doc: dict) -> str:
    head = ("| pipeline | setting | bitrate (Mbps) | depth/mesh (Mbps) | SSIM | Chamfer (mm) | RMSE (mm) "
            "| encode (s/frameset) | decode (s/frameset) |")
    rows = [head, "|---|---|---|---|---|---|---|---|---|"]
    for p in sorted(doc["points"], key=lambda p: (p["pipeline"], -p["bitrate_mbps"])):
        rows.append(f"| {p['pipeline']} | {p['setting']} | {_f(p['bitrate_mbps'], '.2f')} | {_f(p['depth_mbps'], '.2f')} "
                    f"| {_f(p['ssim'], '.4f')} | {_f(p['chamfer_m'] * 1e3, '.2f')} | {_f(p['rmse_m'] * 1e3, '.2f')} "
                    f"| {_f(p['encode_s_per_frameset'], '.3f')} | {_f(p['decode_s_per_frameset'], '.3f')} |")
    return "\n".join(rows)


def write_report(doc: dict, out_dir, previous: dict | None = None) -> dict[str, str]:
    """``fig9_compression.png``, ``compress.md`` and, last (so that it means the run is
    complete), ``compress.json`` under ``out_dir``; returns their paths. The plot and the table
    are kept when ``previous`` (the compress.json there before) records them made from the same
    points and they are whole; before they are re-written, compress.json stops describing them,
    so that it never vouches for a file it did not make, even after a kill -9."""
    import json
    from pathlib import Path
    from capture._io import _atomic_write_bytes
    from capture.integrity import digest
    from ..digests import keep_or_remake
    from capture._io import jsonable
    from ..metrics.plots import write_png
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"plot": str(out / "fig9_compression.png"), "table": str(out / "compress.md"),
             "json": str(out / "compress.json")}
    doc["files"] = paths

    def save(doc: dict) -> None:
        _atomic_write_bytes(out / "compress.json", json.dumps(jsonable(doc), indent=1, allow_nan=False).encode(),
                            fsync=False)

    def make() -> list[Path]:
        _atomic_write_bytes(out / "compress.md", (table_markdown(doc) + "\n").encode("utf-8"), fsync=False)
        return [write_png(out / "fig9_compression.png", figure(doc)), out / "compress.md"]
    made_from = digest({"points": [p.get("digest") for p in doc["points"]], "colour": doc["colour"]["codec"]})
    keep_or_remake(out, doc, previous, made_from, make, save)
    return paths
