"""Checks applied where data enters the station: calibrations, images, arrays, digests.

Each check raises :class:`SessionError` with one line that starts with the file (or the
option) and says what is wrong, so that every command reports a broken input the same way and
nothing downstream has to cope with NaN poses, mirrored rotations or half-decoded frames.

Why decoding goes further than ``cv2.imdecode``: OpenCV returns an image for a JPEG whose
entropy-coded data is damaged (libjpeg fills what it cannot decode with grey and only *warns*,
on the process's stderr), and for a PNG whose chunk CRCs are wrong in ancillary chunks. A warning
is corruption here: :func:`decode_jpeg` captures libjpeg's stderr around the decode and
:func:`png_problem` checks every chunk's CRC and the closing IEND chunk.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import threading
import zlib
from pathlib import Path

import numpy as np

from capture._io import SessionError

__all__ = ["check_camera_matrix", "check_rigid", "check_finite", "jpeg_problem", "decode_jpeg", "png_problem",
           "load_npy", "file_digest", "digest", "positive", "NPY_MAGIC"]

NPY_MAGIC = b"\x93NUMPY"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: A rotation read from JSON or float32 .npy is orthonormal to ~1e-7; a scaled (×1.001) or
#: sheared one is off by ≥ 1e-3.
_ORTHONORMAL_ATOL = 1e-5
#: fx, fy of any real lens lie well inside this many image widths (a Kinect's 1080p colour
#: camera: 0.47; a 10° telephoto: 5.7).
_FOCAL_WIDTHS = (0.05, 20.0)


# --------------------------------------------------------------------------------------------
# calibrations
# --------------------------------------------------------------------------------------------

def check_finite(value, shape: tuple[int, ...] | None, where: str) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` holding only finite numbers."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SessionError(f"{where} is not an array of numbers") from None
    if shape is not None and a.shape != shape:
        raise SessionError(f"{where} must be {'×'.join(map(str, shape))}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SessionError(f"{where} holds NaN or infinity")
    return a


def check_camera_matrix(K, size_px: tuple[int, int] | None, where: str) -> np.ndarray:
    """A pinhole camera matrix: finite, fx and fy positive and plausible for the image width,
    last row 0 0 1, principal point within an image size of the image."""
    K = check_finite(K, (3, 3), where)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise SessionError(f"{where} is not a camera matrix (fx, fy > 0, last row 0 0 1)")
    if size_px is not None:
        w, h = size_px
        lo, hi = _FOCAL_WIDTHS
        if not (lo * w <= K[0, 0] <= hi * w and lo * w <= K[1, 1] <= hi * w):
            raise SessionError(f"{where}: fx {K[0, 0]:g}, fy {K[1, 1]:g} px are implausible for an image "
                               f"{w} px wide (expected {lo * w:g}…{hi * w:g})")
        # Cropped or shifted images move it, but never by more than an image size.
        if not (-w <= K[0, 2] <= 2 * w and -h <= K[1, 2] <= 2 * h):
            raise SessionError(f"{where}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) px lies far outside the "
                               f"{w}×{h} px image")
    return K


def check_rigid(T, where: str) -> np.ndarray:
    """A 4×4 rigid transform: finite, last row 0 0 0 1, a rotation (orthonormal, det +1)."""
    T = check_finite(T, (4, 4), where)
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise SessionError(f"{where} is not a rigid transform: last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > _ORTHONORMAL_ATOL:
        raise SessionError(f"{where} is not a rigid transform: rotation is not orthonormal (RᵀR differs from I by {err:.2g}; "
                           "scaled, sheared or zero)")
    if np.linalg.det(R) < 0:
        raise SessionError(f"{where} is not a rigid transform: rotation has determinant −1 (a mirror)")
    return T


def positive(value: float, option: str, *, zero_ok: bool = False) -> float:
    """A numeric option that must be > 0 (or ≥ 0): a one-line error naming the option."""
    v = float(value)
    if not np.isfinite(v) or v < 0 or (v == 0 and not zero_ok):
        raise SessionError(f"{option} {value:g}: must be {'≥ 0' if zero_ok else '> 0'}")
    return v


# --------------------------------------------------------------------------------------------
# images and arrays
# --------------------------------------------------------------------------------------------

_STDERR_LOCK = threading.Lock()


def jpeg_problem(data: bytes) -> str | None:
    """Why ``data`` is not a complete JPEG, or None. Cheap (no decode): a frame cut short by the
    USB transfer loses its end-of-image marker."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return "colour is not a JPEG (no start-of-image marker)"
    # Some MJPEG sources pad the buffer, so the marker need only be near the end.
    if b"\xff\xd9" not in data[-1024:]:
        return "colour JPEG is truncated (no end-of-image marker)"
    return None


def decode_jpeg(data: bytes, where: str) -> np.ndarray:
    """Decode a JPEG to BGR; a :class:`SessionError` when it is cut short, does not decode, or
    libjpeg warns while decoding it (damaged entropy-coded data decodes to grey blocks)."""
    import cv2
    if why := jpeg_problem(data):
        raise SessionError(f"{where}: {why}")
    # fd 2 is the process's: whatever is written there during the decode is taken as libjpeg's.
    # Finalize's workers decode one frame at a time on one thread, so nothing else writes then.
    with _STDERR_LOCK, tempfile.TemporaryFile() as captured:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(captured.fileno(), 2)
        try:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        said = captured.read().decode("utf-8", "replace").strip()
    if img is None:
        raise SessionError(f"{where}: colour JPEG does not decode{f' ({said})' if said else ''}")
    if said:
        raise SessionError(f"{where}: colour JPEG is damaged (libjpeg: {said.splitlines()[0]})")
    return img


def png_problem(data: bytes) -> str | None:
    """Why ``data`` is not a whole PNG (signature, every chunk's CRC, IEND last), or None."""
    if data[:8] != _PNG_SIGNATURE:
        return "not a PNG file"
    pos, end = 8, len(data)
    while pos + 12 <= end:
        length = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        stop = pos + 12 + length
        if stop > end:
            return f"truncated inside its {kind.decode('latin-1')} chunk"
        crc = int.from_bytes(data[stop - 4:stop], "big")
        if zlib.crc32(data[pos + 4:stop - 4]) != crc:
            return f"CRC error in its {kind.decode('latin-1')} chunk at byte {pos}"
        if kind == b"IEND":
            return None if stop == end else f"{end - stop} bytes after IEND"
        pos = stop
    return "truncated (no IEND chunk)"


def load_npy(path: Path, what: str) -> np.ndarray:
    """A .npy file written with ``allow_pickle=False``; one line naming the file otherwise."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(NPY_MAGIC))
            if head != NPY_MAGIC:
                raise SessionError(f"{path}: not a .npy file (no NumPy header)")
            f.seek(0)
            return np.load(f, allow_pickle=False)
    except SessionError:
        raise
    except OSError as e:
        raise SessionError(f"{path}: cannot read ({e.strerror})") from None
    except (ValueError, EOFError) as e:
        # np.load's messages for a cut-short file ("cannot reshape array of size …").
        raise SessionError(f"{path}: {what} .npy is truncated or damaged ({e})") from None


# --------------------------------------------------------------------------------------------
# digests
# --------------------------------------------------------------------------------------------

def file_digest(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def digest(obj) -> str:
    """sha256 of the canonical JSON of ``obj`` (keys sorted, no NaN)."""
    canon = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False, default=_plain)
    return hashlib.sha256(canon.encode()).hexdigest()


def _plain(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"{type(x).__name__} is not part of a digest")
