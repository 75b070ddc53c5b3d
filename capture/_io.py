"""The station's file helpers: :class:`SessionError`, the one atomic (temp-and-rename) writer,
JSON reading and :func:`jsonable`.

They import nothing of the station, so every package may use them (the calibration file in
:mod:`calibrate.calibration` included, which ``capture`` itself reads).
"""
from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np

_CAM_RE = re.compile(r"^cam(\d+)$")


class SessionError(ValueError):
    """A session file is missing, malformed or inconsistent; the message names the file."""


def _camera_index(name: str, where: object) -> int:
    m = _CAM_RE.match(name)
    if not m:
        raise SessionError(f"{where}: camera name {name!r} is not of the form cam<k>")
    return int(m.group(1))


def _atomic_write_bytes(path: Path, data: bytes, *, fsync: bool) -> None:
    # Rename is atomic on POSIX, so a reader (or the journal) never sees a partial file.
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.filename is not None:
            raise
        # A write or fsync on a full disk names no file: name the one being written.
        raise type(e)(e.errno, e.strerror, str(path)) from e


def load_json(path: Path) -> object:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SessionError(f"{path}: cannot read ({e.strerror})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise SessionError(f"{path}: invalid JSON (line {e.lineno}: {e.msg})") from None


def jsonable(x):
    """JSON-safe: numpy scalars and arrays to Python, NaN and ±inf to None (strict JSON has neither)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x
