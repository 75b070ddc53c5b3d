"""``station-process compress`` into a folder that already holds a run: only the points whose
inputs or settings changed are made again.

``compress.json`` records, for every point, the digest of what made it: the sha256 of every
camera's colour and depth PNG of every frame coded, their K, pose and depth bias, the pose
variants the renders use (:func:`process.digests.scene_inputs`), and the settings the point
depends on (:func:`.benchmark.point_params`). A re-run keeps each point whose digest is today's
and makes the others in one narrowed benchmark run (:func:`.benchmark.restricted`); the Draco
Pareto fronts are drawn again over the points together. Points ``--pipelines`` and the other
lists no longer ask for leave the record. The plot and the table beside are kept while they
are whole and made from the same points (:func:`.report.write_report`).
"""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from collections.abc import Sequence

from capture.integrity import digest

from ..digests import read_record, scene_inputs
from ..scene import Scene
from .benchmark import CompressConfig, available, mark_pareto, planned_points, point_params, restricted, run_benchmark
from .report import write_report

__all__ = ["FORMAT_VERSION", "point_digests", "compress_into"]

#: compress.json's format: 2 added each point's digest of inputs and settings, and the report's.
FORMAT_VERSION = 2


def point_digests(scene: Scene, frames: Sequence[int], cfg: CompressConfig) -> tuple[str, dict[tuple[str, str], str]]:
    """The digest of the inputs, and each planned point's digest of inputs and settings."""
    inputs = digest(scene_inputs(scene, frames, " (compression codes every camera over every frame)"))
    return inputs, {key: digest({"point": list(key), "inputs": inputs, "params": point_params(cfg, key[0], point)})
                    for key, point in planned_points(cfg).items()}


def compress_into(scene: Scene, frames: Sequence[int], config: CompressConfig, out_dir, *,
                  progress: bool = True) -> dict:
    """The benchmark document of ``frames`` of ``scene`` written under ``out_dir`` (module
    docstring); its ``made`` and ``kept`` list the points this run made and kept."""
    config.check()
    frames = list(frames)
    cfg, notes = available(config)
    inputs, digests = point_digests(scene, frames, cfg)
    out = Path(out_dir)
    previous = read_record(out / "compress.json", FORMAT_VERSION, "points")
    old = {(p.get("pipeline"), p.get("setting")): p for p in previous.get("points") or [] if isinstance(p, dict)}
    kept = {k: old[k] for k, d in digests.items() if k in old and old[k].get("digest") == d}
    todo = [k for k in digests if k not in kept]
    made: dict[tuple[str, str], dict] = {}
    if todo:
        run = run_benchmark(scene, frames, restricted(cfg, todo), progress=progress)
        made = {(p["pipeline"], p["setting"]): p | {"digest": digests[(p["pipeline"], p["setting"])]}
                for p in run["points"] if (p["pipeline"], p["setting"]) in todo}
        base = run
        per_camera = {c: {**(previous.get("per_camera") or {}).get(c, {}), **v} for c, v in run["per_camera"].items()}
    else:
        base, per_camera = previous, previous.get("per_camera")
    points = mark_pareto([kept.get(k) or made[k] for k in digests if k in kept or k in made])
    doc = {"format": "station-compress", "format_version": FORMAT_VERSION, "session": str(scene.root),
           "frames": [frames[0], frames[-1]], "n_frames": len(frames), "eval_frames": base["eval_frames"],
           "cameras": scene.cameras, "config": asdict(cfg), "inputs_digest": inputs, "points": points,
           "made": [list(k) for k in made], "kept": [list(k) for k in kept],
           "colour": base["colour"], "render_size_px": base["render_size_px"], "pose_views": base["pose_views"],
           "per_camera": per_camera, "coding_s": base["coding_s"], "elapsed_s": base["elapsed_s"],
           "notes": notes + [f"{' '.join(k)}: not made ({'decimation timed out' if k[0] == 'draco' else 'no result'})"
                             for k in todo if k not in made],
           "units": base["units"]}
    write_report(doc, out, previous)
    return doc
