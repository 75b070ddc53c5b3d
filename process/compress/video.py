"""H.265 (PyAV libx265) encode/decode of frame sequences at a constant QP (issue 9).

Constant QP (``x265-params qp=N``), not a rate target, so that the rate/distortion points are
the codec's quantiser steps, as in the paper's QP sweep. Formats:

* colour: BGR uint8 (H, W, 3) frames coded as ``yuv420p`` (the paper's QP 30 point);
* depth, Y only: (H, W) planes as ``gray`` (8-bit), ``gray10le`` or ``gray12le`` (Main12);
* depth, Y+U+V: (3, H, W) planes as ``yuv444p`` (8-bit) or ``yuv444p10le``/``yuv444p12le``.

:func:`main12_available` reports whether this libx265 build takes 12-bit input (it does when
libx265 was built with the 12-bit library; the codec lists ``gray12le``/``yuv444p12le``).
"""
from __future__ import annotations

import io
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

FPS = 30


@dataclass
class Coded:
    frames: list[np.ndarray]
    """Decoded frames, in the layout they were given."""
    size_bytes: int
    """Bitstream size (the whole raw HEVC stream: parameter sets and all frames)."""
    encode_s: float = 0.0
    decode_s: float = 0.0


def _codec_formats() -> set[str]:
    import av
    return {f.name for f in av.codec.Codec("libx265", "w").video_formats}


def main12_available() -> bool:
    try:
        return {"gray12le", "yuv444p12le"} <= _codec_formats()
    except Exception:  # no PyAV or no libx265
        return False


def _high_bit_frame(arr: np.ndarray, pix_fmt: str):
    """PyAV cannot build yuv444p1Xle frames from numpy: copy each plane row by row."""
    import av
    _, h, w = arr.shape
    frame = av.VideoFrame(w, h, pix_fmt)
    for i, plane in enumerate(frame.planes):
        stride = plane.line_size // 2
        buf = np.zeros((h, stride), np.uint16)
        buf[:, :w] = arr[i]
        plane.update(buf.tobytes())
    return frame


def _high_bit_array(frame, channels: int) -> np.ndarray:
    h, w = frame.height, frame.width
    out = []
    for plane in frame.planes[:channels]:
        a = np.frombuffer(bytes(plane), np.uint16).reshape(h, plane.line_size // 2)[:, :w]
        out.append(a)
    return np.stack(out)


def _to_frame(arr: np.ndarray, pix_fmt: str):
    import av
    if pix_fmt == "yuv420p":
        return av.VideoFrame.from_ndarray(np.ascontiguousarray(arr), format="bgr24").reformat(format="yuv420p")
    if pix_fmt.startswith("yuv444p1"):
        return _high_bit_frame(arr, pix_fmt)
    return av.VideoFrame.from_ndarray(np.ascontiguousarray(arr), format=pix_fmt)


def _from_frame(frame, pix_fmt: str) -> np.ndarray:
    if pix_fmt == "yuv420p":
        return frame.to_ndarray(format="bgr24")
    if pix_fmt.startswith("yuv444p1"):
        return _high_bit_array(frame, 3)
    return frame.to_ndarray(format=pix_fmt)


PRESET = "ultrafast"
"""libx265's speed preset. At QP 25 on the simulated lab's depth, veryfast saves 6–9 % of the
size for 2.0–2.5× the encode time and medium 8–18 % for 2.5–3.2× (docs/benchmarks.md,
Compression): ultrafast keeps a 4-camera benchmark in minutes."""


def encode_decode(frames: Sequence[np.ndarray], qp: int, pix_fmt: str, fps: int = FPS, preset: str = PRESET) -> Coded:
    """Encode ``frames`` at constant ``qp`` with libx265 in ``pix_fmt``; return them decoded and the size."""
    import av
    frames = list(frames)
    t0 = time.perf_counter()
    shape = frames[0].shape
    h, w = (shape[1], shape[2]) if pix_fmt.startswith("yuv444") else shape[:2]
    buf = io.BytesIO()
    with av.open(buf, "w", format="hevc") as out:
        st = out.add_stream("libx265", rate=fps)
        st.width, st.height, st.pix_fmt = w, h, pix_fmt
        # log-level none: x265 prints its banner to stderr otherwise; qp: constant quantiser
        st.options = {"x265-params": f"qp={int(qp)}:log-level=none", "preset": preset}
        for i, a in enumerate(frames):
            f = _to_frame(a, pix_fmt)
            f.pts = i
            for pkt in st.encode(f):
                out.mux(pkt)
        for pkt in st.encode(None):
            out.mux(pkt)
    data = buf.getvalue()
    t1 = time.perf_counter()
    decoded = []
    with av.open(io.BytesIO(data), "r", format="hevc") as inp:
        for f in inp.decode(video=0):
            decoded.append(_from_frame(f, pix_fmt))
    if len(decoded) != len(frames):
        raise RuntimeError(f"decoded {len(decoded)} frames of {len(frames)}")
    return Coded(decoded, len(data), t1 - t0, time.perf_counter() - t1)
