"""Spatial and temporal information (ITU-T P.910) of colour and depth video.

Per frame F_n: SI_n = std over space of the Sobel gradient magnitude of F_n; TI_n = std over
space of the signed difference F_n − F_{n−1}. The clip's SI and TI are the maxima over time
(P.910); the means are reported too.

Colour follows the VQEG reference implementation (siti-tools, SDR defaults) so our figures
are comparable with anyone's who used it:

- luminance: BT.601 luma of the BGR pixels, Y = 0.299 R + 0.587 G + 0.114 B, unrounded, read as
  full range 0–255 — the Kinect's colour is JPEG, whose YCbCr is full-range BT.601
  (``luma="bt709"`` for HD weights);
- ``domain="pq"`` (default, siti-tools' default): Y/255 through the BT.1886 display model
  (γ 2.4, black 0.1 cd/m², peak 300 cd/m²) to cd/m², then the BT.2100 PQ inverse EOTF to
  [0, 1], then × 255 (its "original SI range"). ``domain="luma"`` is P.910's classic
  computation on the 8-bit luma itself (siti-tools' ``legacy``);
- Sobel by ``scipy.ndimage.sobel`` (border: reflect), magnitude by hypot, one pixel of border
  cropped for SI only; std is the population std (ddof 0).

Depth (``depth_si_ti``) is the same computation on depth in millimetres, without a display
model (depth is not light). Missing pixels (0) are handled one of two ways (``holes``):

- ``"ignored"`` (ours, the default): SI over the pixels whose whole 3 × 3 Sobel support is
  measured, TI over pixels measured in both frames — otherwise every hole edge counts as a jump
  of several metres and SI measures the holes, not the scene;
- ``"counted"`` (the paper's Table 4): the formula on the frame as stored, holes as 0 mm, so
  hole edges count. Use it to compare with published figures (the paper's scenes 1 600–3 100);
  on the demo's frames it reads about ten times ours (docs/accuracy.md, "Metrics").

Its unit is mm (per Sobel step: the Sobel kernel's gain is 8 × the per-pixel derivative, as in
P.910).
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["SiTi", "SiTiAccumulator", "CameraSiTi", "luma", "to_pq", "si_frame", "ti_frame", "si_ti", "depth_si_ti",
           "DEPTH_HOLES", "L_MIN_CD_M2", "L_MAX_CD_M2", "GAMMA"]

L_MIN_CD_M2 = 0.1
L_MAX_CD_M2 = 300.0
GAMMA = 2.4
_PQ_M1 = 0.1593017578125
_PQ_M2 = 78.84375
_PQ_C1 = 0.8359375
_PQ_C2 = 18.8515625
_PQ_C3 = 18.6875
_LUMA = {"bt601": (0.299, 0.587, 0.114), "bt709": (0.2126, 0.7152, 0.0722)}
DEPTH_HOLES = {
    "ignored": "SI over pixels whose 3×3 support is measured, TI over pixels measured in both frames",
    "counted": "holes counted as 0 mm, as the paper's Table 4 (SI and TI over every pixel)",
}
"""How depth SI/TI treat missing pixels (module docstring)."""


@dataclass(frozen=True)
class SiTi:
    """Per-frame SI (n frames) and TI (n − 1 values: TI_k is between frames k and k+1), their
    max (the P.910 figure) and mean; ``unit`` says what the numbers are in."""
    si: list[float]
    ti: list[float]
    si_max: float
    si_mean: float
    ti_max: float | None
    ti_mean: float | None
    unit: str
    method: str

    def to_dict(self) -> dict:
        return asdict(self)


def luma(image_bgr: np.ndarray, standard: str = "bt601") -> np.ndarray:
    """Luma (H, W) float64 in [0, 255] of a BGR uint8 image; a 2-D image is taken as luma."""
    img = np.asarray(image_bgr)
    if img.ndim == 2:
        return img.astype(np.float64)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image of shape {img.shape}: (H, W, 3) BGR or (H, W) expected")
    try:
        kr, kg, kb = _LUMA[standard]
    except KeyError:
        raise ValueError(f"luma {standard!r}: one of {sorted(_LUMA)}") from None
    f = img.astype(np.float64)
    return kb * f[..., 0] + kg * f[..., 1] + kr * f[..., 2]


def to_pq(luma_255: np.ndarray, *, l_min_cd_m2: float = L_MIN_CD_M2, l_max_cd_m2: float = L_MAX_CD_M2,
          gamma: float = GAMMA) -> np.ndarray:
    """Full-range 8-bit luma → PQ signal in [0, 1] through the BT.1886 display (siti-tools' SDR path)."""
    x = np.clip(np.asarray(luma_255, np.float64) / 255.0, 0.0, 1.0)
    display_cd_m2 = (l_max_cd_m2 - l_min_cd_m2) * x ** gamma + l_min_cd_m2
    y = (display_cd_m2 / 10000.0) ** _PQ_M1
    return ((_PQ_C1 + _PQ_C2 * y) / (1.0 + _PQ_C3 * y)) ** _PQ_M2


def _sobel_magnitude(plane: np.ndarray) -> np.ndarray:
    from scipy import ndimage
    return np.hypot(ndimage.sobel(plane, axis=0), ndimage.sobel(plane, axis=1))


def si_frame(plane: np.ndarray, valid: np.ndarray | None = None) -> float:
    """SI of one plane (H, W): std of the Sobel magnitude over the plane less one pixel of
    border, and where ``valid`` is given, only where the whole 3 × 3 support is valid."""
    p = np.asarray(plane, np.float64)
    if p.ndim != 2 or min(p.shape) < 3:
        raise ValueError(f"plane of shape {p.shape}: 2-D, at least 3 × 3, expected")
    mag = _sobel_magnitude(p)[1:-1, 1:-1]
    if valid is None:
        return float(mag.std())
    from scipy import ndimage
    ok = ndimage.minimum_filter(np.asarray(valid, bool).astype(np.uint8), size=3, mode="constant")[1:-1, 1:-1] > 0
    return float(mag[ok].std()) if ok.any() else float("nan")


def ti_frame(plane: np.ndarray, previous: np.ndarray, valid: np.ndarray | None = None) -> float:
    """TI between two planes: std of the signed difference (over ``valid`` pixels if given)."""
    a, b = np.asarray(plane, np.float64), np.asarray(previous, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"frames of shapes {a.shape} and {b.shape}: TI needs equal sizes")
    d = a - b
    if valid is None:
        return float(d.std())
    valid = np.asarray(valid, bool)
    return float(d[valid].std()) if valid.any() else float("nan")


def _summary(si: list[float], ti: list[float], unit: str, method: str) -> SiTi:
    if not si:
        raise ValueError("no frames: SI/TI need at least one")
    s, t = np.asarray(si), np.asarray(ti)
    fin_s, fin_t = s[np.isfinite(s)], t[np.isfinite(t)]
    return SiTi(list(map(float, si)), list(map(float, ti)),
                float(fin_s.max()) if len(fin_s) else float("nan"), float(fin_s.mean()) if len(fin_s) else float("nan"),
                float(fin_t.max()) if len(fin_t) else None, float(fin_t.mean()) if len(fin_t) else None, unit, method)


class SiTiAccumulator:
    """SI/TI frame by frame, for clips too long to hold: ``add`` each frame, then ``result``.

    ``kind="colour"``: BGR uint8 frames (or 2-D luma, 0–255) in ``domain`` "pq" or "luma";
    ``kind="depth"``: (H, W) depth in mm, 0 = none, its holes ``"ignored"`` or ``"counted"``
    (module docstring)."""

    def __init__(self, kind: str = "colour", *, domain: str = "pq", luma_standard: str = "bt601",
                 holes: str = "ignored"):
        if kind not in ("colour", "depth"):
            raise ValueError(f"kind {kind!r}: 'colour' or 'depth'")
        if domain not in ("pq", "luma"):
            raise ValueError(f"domain {domain!r}: 'pq' or 'luma'")
        if holes not in DEPTH_HOLES:
            raise ValueError(f"holes {holes!r}: one of {', '.join(DEPTH_HOLES)}")
        self.kind, self.domain, self.luma_standard, self.holes = kind, domain, luma_standard, holes
        self.si: list[float] = []
        self.ti: list[float] = []
        self._prev = None
        self._prev_ok = None

    def add(self, frame: np.ndarray) -> None:
        if self.kind == "depth":
            d = np.asarray(frame)
            if d.ndim != 2:
                raise ValueError(f"depth of shape {d.shape}: (H, W) expected")
            ok = d > 0 if self.holes == "ignored" else None
            plane = d.astype(np.float64)
            self.si.append(si_frame(plane, ok))
            if self._prev is not None:
                self.ti.append(ti_frame(plane, self._prev, None if ok is None else ok & self._prev_ok))
            self._prev, self._prev_ok = plane, ok
            return
        y = luma(frame, self.luma_standard)
        plane = to_pq(y) * 255.0 if self.domain == "pq" else y
        self.si.append(si_frame(plane))
        if self._prev is not None:
            self.ti.append(ti_frame(plane, self._prev))
        self._prev = plane

    def result(self) -> SiTi:
        if self.kind == "depth":
            return _summary(self.si, self.ti, "mm", f"ITU-T P.910 on depth in mm; {DEPTH_HOLES[self.holes]}; "
                                                    "signed difference; ddof 0")
        unit = "PQ code values × 255 (siti-tools)" if self.domain == "pq" else "8-bit luma levels"
        method = (f"ITU-T P.910; {self.luma_standard} luma, full range; "
                  + ("BT.1886 (γ 2.4, 0.1–300 cd/m²) → PQ, as siti-tools' default" if self.domain == "pq"
                     else "on luma (P.910 classic, siti-tools legacy)")
                  + "; Sobel magnitude, 1 px border cropped for SI; TI on the signed difference; ddof 0")
        return _summary(self.si, self.ti, unit, method)


def si_ti(frames: Iterable[np.ndarray], *, domain: str = "pq", luma_standard: str = "bt601") -> SiTi:
    """SI and TI of a colour clip: BGR uint8 frames (or 2-D luma planes, full range 0–255).

    ``domain="pq"``: siti-tools' default (module docstring); ``"luma"``: on the luma itself."""
    acc = SiTiAccumulator("colour", domain=domain, luma_standard=luma_standard)
    for frame in frames:
        acc.add(frame)
    return acc.result()


def depth_si_ti(frames_mm: Iterable[np.ndarray], *, holes: str = "ignored") -> SiTi:
    """SI and TI of a depth clip: (H, W) depth in mm (uint16; 0 = no measurement), its holes
    ``"ignored"`` (ours) or ``"counted"`` (the paper's)."""
    acc = SiTiAccumulator("depth", holes=holes)
    for frame in frames_mm:
        acc.add(frame)
    return acc.result()


class CameraSiTi:
    """Per camera over a take: colour SI/TI, and depth SI/TI with the holes ignored (ours)
    and counted (the paper's Table 4). ``add`` takes a frameset's views (``color``,
    ``depth_mm``, ``camera``); ``results`` gives each camera that had a usable frame its
    three :class:`SiTi` under the keys ``colour``, ``depth``, ``depth_holes_counted``."""

    def __init__(self, cameras, *, domain: str = "pq"):
        self._acc = {c: {"colour": SiTiAccumulator("colour", domain=domain), "depth": SiTiAccumulator("depth"),
                         "depth_holes_counted": SiTiAccumulator("depth", holes="counted")} for c in cameras}

    def add(self, views) -> None:
        for v in views:
            acc = self._acc[v.camera]
            acc["colour"].add(v.color)
            acc["depth"].add(v.depth_mm)
            acc["depth_holes_counted"].add(v.depth_mm)

    def results(self) -> dict[str, dict[str, SiTi]]:
        return {c: {kind: a.result() for kind, a in acc.items()} for c, acc in self._acc.items() if acc["colour"].si}

