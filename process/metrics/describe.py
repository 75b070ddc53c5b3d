"""``station-process metrics describe --out DIR``: the Table-4 rows of sessions, with what made
each one, so that a re-run into the same ``--out`` computes only the rows whose inputs or
settings changed.

``describe.json`` records, for every row, the digest of what made it: the session's frames
(:func:`process.digests.scene_inputs`: every camera's colour and depth PNG, K, pose, depth
bias, the pose variants), the sha256 of each frame's mesh (OBJ, MTL, texture) and point cloud
that ``station-process run`` wrote, and the row's settings. ``table4.md`` and the Fig. 6
scatter plots beside are kept while they are whole and made from the same rows.
"""
from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

from capture.integrity import digest, file_digest

from ..digests import keep_or_remake, read_record, scene_inputs
from ..scene import Scene

__all__ = ["FORMAT_VERSION", "row_digest", "table_markdown", "describe_into"]

#: describe.json's format.
FORMAT_VERSION = 1


def row_digest(scene: Scene, frames: Sequence[int], geometry_root, params: dict) -> str:
    """The digest of what a session's row is made from (module docstring)."""
    from .dataset import session_geometry_dir
    g = session_geometry_dir(scene, geometry_root)
    geometry = {}
    for n in frames:
        files = [g / "mesh" / f"{n}{s}" for s in (".obj", ".mtl", ".png")] + [g / "ptcl" / f"{n}.ply"]
        geometry[str(n)] = {p.relative_to(g).as_posix(): file_digest(p) if p.is_file() else None for p in files}
    return digest({"inputs": scene_inputs(scene, frames), "geometry": geometry, "params": params})


def table_markdown(rows: Sequence[dict], tau: float) -> str:
    """The rows as the paper's Table 4, with depth SI both ways: holes counted (the paper's, to
    compare with its rows) and ignored (ours)."""
    head = (f"| session | frames | triangle density (1/cm²) | GCS | GCS_SSIM≥{tau:g} | depth SI, holes counted (mm) "
            "| depth SI, holes ignored (mm) | V-TI (mm) |")

    def f(x):
        return "—" if x is None else format(x, ".4g")
    return "\n".join([head, "|---|---|---|---|---|---|---|---|"] + [
        f"| {r['session']} | {r['frames']} | {f(r['triangle_density_per_cm2'])} | {f(r['gcs'])} | {f(r['gcs_ssim'])} "
        f"| {f(r.get('depth_si_holes_counted'))} | {f(r['depth_si'])} | {f(r['vti_mm'])} |" for r in rows])


def describe_into(scenes: Sequence[tuple[Scene, list[int]]], params: dict, make_row: Callable[[Scene, list[int]], dict],
                  out_dir=None) -> dict:
    """The rows of ``scenes`` (each with its frames) and, under ``out_dir``, describe.json,
    table4.md and the scatter plots. ``params``: the settings every row is made with
    (``geometry_root`` among them); ``make_row(scene, frames)`` computes one row."""
    from capture._io import jsonable
    from .dataset import scatter_plots
    from .plots import write_png
    out = Path(out_dir) if out_dir else None
    previous = read_record(out / "describe.json", FORMAT_VERSION, "rows") if out else {}
    old = {r.get("session_root"): r for r in previous.get("rows") or [] if isinstance(r, dict)}
    rows, made, kept = [], [], []
    for scene, frames in scenes:
        d = row_digest(scene, frames, params.get("geometry_root"), params)
        key = str(scene.root)
        if out and key in old and old[key].get("digest") == d:
            rows.append(old[key])
            kept.append(key)
        else:
            rows.append(jsonable(make_row(scene, frames)) | {"session_root": key, "digest": d})
            made.append(key)
    tau = params["tau"]
    doc = {"format": "station-metrics-describe", "format_version": FORMAT_VERSION, "params": jsonable(params),
           "rows": rows, "table_markdown": table_markdown(rows, tau), "made": made, "kept": kept, "plots": []}
    if out is None:
        return doc
    out.mkdir(parents=True, exist_ok=True)

    def save(doc: dict) -> None:
        from capture._io import _atomic_write_bytes
        _atomic_write_bytes(out / "describe.json", json.dumps(jsonable(doc), indent=1, allow_nan=False).encode(),
                            fsync=False)

    def make() -> list[Path]:
        (out / "table4.md").write_text(doc["table_markdown"] + "\n", encoding="utf-8")
        return [out / "table4.md"] + [write_png(out / f"{name}.png", img) for name, img in scatter_plots(rows).items()]
    doc["plots"] = [str(out / f"{name}.png") for name in ("si_ti", "depth_si_vti")]
    keep_or_remake(out, doc, previous, digest([r["digest"] for r in rows]), make, save)
    return doc
