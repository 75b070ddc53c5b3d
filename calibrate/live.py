"""The calibration check while recording: recent framesets are checked on a background thread
and a knocked camera raises a warning ("cam2 moved at 01:23, about 0.5° / 10 mm").

The recorder only *offers* framesets (:meth:`LiveCheck.offer` never blocks): while the
thread is busy, offered framesets are skipped, so the check takes whatever CPU is left and
never slows the capture. It sees raw frames (MJPEG colour, depth in the depth camera's
geometry) and registers their depth into a small undistorted camera through the unit's
calibration, as finalize would at full size, and resamples the colour image into the same
camera.
"""
from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable

import cv2
import numpy as np

from .check import CheckConfig, DepthImage, HealthMonitor, Moved

__all__ = ["LiveCheck", "HealthWarning", "warning_text", "registered_small"]


@dataclass
class HealthWarning:
    camera: str
    frameset: int
    at_s: float
    rotation_deg: float
    translation_mm: float
    text: str = field(default="")


def warning_text(m: Moved, at_s: float) -> str:
    mins, secs = divmod(int(round(at_s)), 60)
    return f"{m.camera} moved at {mins:02d}:{secs:02d}, about {m.rotation_deg:.1f}° / {m.translation_mm:.0f} mm"


@lru_cache(maxsize=8)
def _small_maps(K_key: tuple, dist_key: tuple, K_small_key: tuple, size: tuple[int, int]):
    return cv2.initUndistortRectifyMap(np.array(K_key).reshape(3, 3), np.array(dist_key), None,
                                       np.array(K_small_key).reshape(3, 3), size, cv2.CV_32FC1)


def _small_color(color, c, K: np.ndarray, size: tuple[int, int]) -> np.ndarray | None:
    """The frame's colour (MJPEG bytes or BGR(A)) resampled into the undistorted camera ``K``
    of ``size``; None when it does not decode."""
    img = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR) if isinstance(color, (bytes, bytearray)) \
        else (np.asarray(color)[:, :, :3] if color is not None else None)
    if img is None or img.shape[:2] != (c.height_px, c.width_px):
        return None
    # blurred to the small camera's pixel pitch first, so that the resampling does not alias
    img = cv2.GaussianBlur(img, (0, 0), 0.5 * c.width_px / size[0])
    m1, m2 = _small_maps(tuple(c.K.ravel()), tuple(np.asarray(c.dist).ravel()), tuple(K.ravel()), size)
    return cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def registered_small(depth_mm: np.ndarray, factory, width_px: int = 480, color=None) -> DepthImage:
    """Raw depth registered into an undistorted copy of the colour camera ``width_px`` wide,
    with the frame's colour (``color``, as the device gave it) resampled into it."""
    from capture.register import register_depth
    from .camera import optimal_intrinsics
    c = factory.color
    s = width_px / c.width_px
    K = optimal_intrinsics(c.K, c.dist, c.width_px, c.height_px).copy()
    K[:2] *= s
    size = (width_px, int(round(c.height_px * s)))
    return DepthImage(register_depth(depth_mm, factory, K, size), K, _small_color(color, c, K, size))


class LiveCheck:
    """Feed it framesets with :meth:`offer`; read :attr:`warnings` (or pass ``on_warning``).
    ``poses``: the calibration's world→camera per camera; ``info``: the rig (its units'
    calibration registers the depth); ``every``: offer every n-th frameset to the check."""

    def __init__(self, info, poses: dict[str, np.ndarray], *, config: CheckConfig | None = None, every: int = 1,
                 on_warning: Callable[[HealthWarning], None] | None = None):
        self.info = info
        self.every = max(1, int(every))
        self.monitor = HealthMonitor(poses, config or CheckConfig())
        self.warnings: list[HealthWarning] = []
        self.on_warning = on_warning
        self.checked = 0
        self.skipped = 0
        self.errors: list[str] = []
        self._first: int | None = None
        self._q: queue.Queue = queue.Queue(maxsize=1)
        self._thread = threading.Thread(target=self._loop, name="calibration-check", daemon=True)
        self._thread.start()

    def offer(self, fs) -> bool:
        """Hand a frameset to the check if it is free; True if taken."""
        if self._first is None:
            self._first = fs.index
        if (fs.index - self._first) % self.every:
            return False
        if not all(f.depth is not None for f in fs.frames.values()) or not fs.frames:
            return False
        try:
            self._q.put_nowait(fs)
            return True
        except queue.Full:
            self.skipped += 1
            return False

    def wait(self) -> None:
        """Block until the frameset in hand is checked (tests; the recorder never waits)."""
        self._q.join()

    def summary(self) -> dict:
        return {"checked_framesets": self.checked, "skipped_busy": self.skipped,
                "warnings": [w.text for w in self.warnings], "errors": self.errors,
                "cameras": {c: h.status for c, h in self.monitor.health.items()}}

    def close(self, timeout_s: float = 30.0) -> None:
        """Let the check finish the frameset in hand, then stop the thread."""
        self._q.put(None)
        self._thread.join(timeout=timeout_s)

    def _loop(self) -> None:
        while True:
            fs = self._q.get()
            if fs is None:
                self._q.task_done()
                return
            try:
                images = {c: registered_small(f.depth, self.info.camera(c).factory, color=f.color)
                          for c, f in fs.frames.items() if c in self.monitor.poses}
                for m in self.monitor.add(fs.index, images):
                    at_s = (m.frameset - self._first) / self.info.fps
                    w = HealthWarning(m.camera, m.frameset, at_s, m.rotation_deg, m.translation_mm, warning_text(m, at_s))
                    self.warnings.append(w)
                    if self.on_warning is not None:
                        self.on_warning(w)
                self.checked += 1
            except Exception as e:          # the check must never take the recording down with it
                self.errors.append(f"frameset {fs.index}: {type(e).__name__}: {e}")
            finally:
                self._q.task_done()
