"""The playback clock: which frame is due, "live-like" — at the take's frame rate by the wall
clock, so a frame that is not loaded in time is skipped rather than slowing the take down.

Pure state (no threads, no viser): the server's play loop asks :meth:`Timeline.due` with the
time now and shows what it returns.
"""
from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Timeline", "missing_marks"]


@dataclass
class Timeline:
    frames: list[int]
    fps: float
    index: int = 0
    playing: bool = False
    loop: bool = True
    _t0: float = field(default=0.0, repr=False)
    _i0: int = field(default=0, repr=False)

    def __post_init__(self) -> None:
        if not self.frames:
            raise ValueError("a timeline needs at least one frame")
        if not self.fps > 0:
            raise ValueError(f"frame rate {self.fps}: must be > 0")

    @property
    def frame(self) -> int:
        return self.frames[self.index]

    def play(self, now_s: float) -> None:
        self.playing = True
        self._t0, self._i0 = now_s, self.index

    def pause(self) -> None:
        self.playing = False

    def scrub(self, index: int, now_s: float | None = None) -> int:
        """Go to position ``index`` (clamped); playing goes on from there."""
        self.index = max(0, min(len(self.frames) - 1, int(index)))
        if self.playing and now_s is not None:
            self._t0, self._i0 = now_s, self.index
        return self.frame

    def step(self, by: int = 1, now_s: float | None = None) -> int:
        """``by`` frames on (or back), wrapping around when looping."""
        i = self.index + by
        i = i % len(self.frames) if self.loop else i
        return self.scrub(i, now_s)

    def due(self, now_s: float) -> int:
        """The position the clock has reached (moves :attr:`index`); paused, it stays."""
        if self.playing:
            i = self._i0 + int((now_s - self._t0) * self.fps + 1e-9)
            if i >= len(self.frames):
                if self.loop:
                    i %= len(self.frames)
                else:
                    i, self.playing = len(self.frames) - 1, False
            self.index = i
        return self.index


def missing_marks(frames: list[int], missing: dict[int, dict[str, str]], width: int = 60) -> str:
    """A text timeline, ``width`` characters: ``·`` frames with everything, ``×`` frames with
    something missing (a camera's images or the frame's output)."""
    if not frames:
        return ""
    cells = min(width, len(frames))
    out = []
    for c in range(cells):
        lo, hi = c * len(frames) // cells, max(c * len(frames) // cells + 1, (c + 1) * len(frames) // cells)
        out.append("×" if any(missing.get(n) for n in frames[lo:hi]) else "·")
    return "".join(out)
