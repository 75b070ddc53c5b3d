"""A metric's ``--plot PNG`` and the record beside it (``PNG.json``): the digest of what the
metric was computed from (input files' sha256, the session's frames as
:func:`process.digests.scene_inputs` sees them) and its settings, the JSON document and the
summary lines. A re-run with the same ``--plot`` whose digest is today's and whose PNG is whole
prints the recorded result and computes nothing; anything else computes and draws again, the
record first no longer vouching for the PNG it is about to replace."""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from capture.integrity import digest, file_digest

from ..digests import keep_or_remake, read_record, whole

__all__ = ["FORMAT_VERSION", "record_path", "geometry_inputs", "recorded", "write_plot"]

#: PNG.json's format.
FORMAT_VERSION = 1


def record_path(plot) -> Path:
    plot = Path(plot)
    return plot.with_name(plot.name + ".json")


def geometry_inputs(path) -> dict[str, str | None]:
    """sha256 of a geometry file and of the MTL and texture ``station-process run`` writes beside
    an OBJ of the same name (None: absent). A missing geometry file is left to its reader."""
    path = Path(path)
    beside = [path.with_suffix(s) for s in (".mtl", ".png")] if path.suffix.lower() == ".obj" else []
    return {p.name: file_digest(p) if p.is_file() else None for p in [path, *beside]}


def recorded(args, inputs: Callable[[], dict], params: dict) -> tuple[str | None, dict | None]:
    """(the digest of this run's inputs and settings, the record to print instead of computing
    or None); (None, None) without ``--plot``: nothing is written, so nothing is kept."""
    if not getattr(args, "plot", None):
        return None, None
    d = digest({"metric": args.metrics_command, "inputs": inputs(), "params": params})
    plot = Path(args.plot)
    prev = read_record(record_path(plot), FORMAT_VERSION, "doc")
    if prev.get("digest") == d and whole(plot.parent, prev.get("report"), d):
        return d, prev
    return d, None


def write_plot(args, d: str, doc: dict, lines: list[str], draw: Callable[[], object]) -> None:
    """Draw ``--plot`` (``draw()`` gives the image) and write its record."""
    from capture._io import _atomic_write_bytes
    from capture._io import jsonable
    from .plots import write_png
    plot = Path(args.plot)
    record = {"format": "station-metrics-plot", "format_version": FORMAT_VERSION, "metric": args.metrics_command,
              "digest": d, "doc": doc, "lines": lines}

    def save(record: dict) -> None:
        plot.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write_bytes(record_path(plot), json.dumps(jsonable(record), indent=1, allow_nan=False).encode(),
                            fsync=False)
    keep_or_remake(plot.parent, record, {}, d, lambda: [write_png(plot, draw())], save)
