"""Depth packings into video planes (issue 9), each a pure numpy encode/decode pair.

``h265-y`` — depth quantised into the luma plane only.
    Quantiser: linear over [near_mm, far_mm] — by default the Kinect NFOV unbinned operating
    range [NEAR_MM, FAR_MM] = [500, 3860] mm; the benchmark spans each camera stream's own
    valid depth instead (sent with the stream), because a room's far walls lie beyond 3.86 m
    (45–49 % of the simulated lab's valid depth does). With
    ``bits`` b the codes are 0 … 2^b − 1; code 0 is reserved for "no depth" (depth 0 or outside
    the range, which the Kinect reports as 0 anyway beyond its range), so valid depth uses the
    n = 2^b − 2 steps of codes 1 … 2^b − 1:

        step_mm = (FAR_MM − NEAR_MM) / n,   code = 1 + round((d − NEAR_MM) / step_mm)

    Dequantisation (``code → NEAR_MM + (code − 1)·step_mm``) errs by at most step_mm / 2 for any
    depth in range: over 500–3860 mm, 8 bits: 3360/254 = 13.23 mm step, ≤ 6.61 mm error; 12 bits (Main12,
    gray12le): 3360/4094 = 0.821 mm step, ≤ 0.410 mm error. Codes round-trip exactly
    (quantise(dequantise(c)) == c for every code).

``h265-yuv`` — all 16 bits in Y, U, V (4:4:4), after Pece, Kautz & Weyrich, "Adapting standard
    video codecs for depth streaming" (EGVE 2011). With b-bit planes (8 or 10):

        Y = L  = d >> (16 − b)                     coarse, linear part (step s = 2^(16−b) mm)
        U = Ha = tri(d mod P)                      triangle wave, period P = 2^(b+1) mm
        V = Hb = tri((d + P/4) mod P)              the same wave a quarter period later

    where tri(x) = x for x < P/2 and P − 1 − x otherwise, so each slope of a wave uses every
    code 0 … 2^b − 1 exactly once. Decoding (Pece's): the phase x = d mod P comes from whichever
    wave is on the straight middle quarter of its slope — where Ha is, Hb ≥ P/4 tells whether Ha
    rises (x = Ha) or falls (x = P − 1 − Ha); where Ha is near a fold, Hb is mid-slope and Ha
    tells Hb's slope. So n codes of noise on U/V move depth by n mm (n < P/8). The period index then comes
    from Y: k = round((s·Y + s/2 − x) / P), d = k·P + x. Exact before encoding for all 65 536
    values (the s/2 − x offset is off by < s/2 < P/2).

    Why it survives the codec where a byte split does not: a byte split (Y = d >> 8, U = d & 255)
    puts a saw-tooth in U whose 255 → 0 jump at every 256 mm is an edge the DCT smears and the
    quantiser rounds, so one code of noise near the jump moves depth by 255 mm; and every code
    of noise on Y moves depth by 256 mm. Here both waves are continuous (no jumps, only folds,
    where a misread lands on the neighbouring value), one code of noise on U/V moves depth by
    1 mm, and noise on Y only matters beyond the margin (P − s)/2 mm — i.e. (P − s)/(2s) codes:
    8-bit planes: P = 512, s = 256, 128 mm = 0.5 code (Y must come back exact); 10-bit planes
    (yuv444p10le): P = 2048, s = 64, 992 mm = 15.5 codes. Hence 10 bits is the default.
"""
from __future__ import annotations

import numpy as np

NEAR_MM = 500
FAR_MM = 3860
"""Kinect NFOV unbinned operating range (mm): the linear quantiser of ``h265-y`` spans it."""


def y_step_mm(bits: int = 8, near_mm: float = NEAR_MM, far_mm: float = FAR_MM) -> float:
    """Quantiser step of ``h265-y``; the dequantisation error bound is half of it."""
    return (far_mm - near_mm) / ((1 << bits) - 2)


def pack_y(depth_mm: np.ndarray, bits: int = 8, near_mm: float = NEAR_MM, far_mm: float = FAR_MM) -> np.ndarray:
    """uint16 depth (mm) → luma codes (uint8 for 8 bits, else uint16); 0 = no depth."""
    d = np.asarray(depth_mm).astype(np.float64)
    step = y_step_mm(bits, near_mm, far_mm)
    code = 1 + np.rint((d - near_mm) / step)
    valid = (d >= near_mm) & (d <= far_mm)
    code = np.where(valid, code, 0)
    return code.astype(np.uint8 if bits <= 8 else np.uint16)


def unpack_y(code: np.ndarray, bits: int = 8, near_mm: float = NEAR_MM, far_mm: float = FAR_MM) -> np.ndarray:
    """Luma codes → uint16 depth (mm), 0 where code is 0 (rounded to whole mm, as stored)."""
    c = np.asarray(code).astype(np.float64)
    d = near_mm + (c - 1) * y_step_mm(bits, near_mm, far_mm)
    return np.where(c > 0, np.rint(d), 0).astype(np.uint16)


def unpack_y_exact_mm(code: np.ndarray, bits: int = 8, near_mm: float = NEAR_MM, far_mm: float = FAR_MM) -> np.ndarray:
    """Luma codes → depth (mm, float64) without rounding to whole mm (for the analytic bound)."""
    c = np.asarray(code).astype(np.float64)
    return np.where(c > 0, near_mm + (c - 1) * y_step_mm(bits, near_mm, far_mm), 0.0)


def yuv_period_mm(bits: int = 10) -> int:
    return 1 << (bits + 1)


def yuv_margin_codes(bits: int = 10) -> float:
    """How many codes of error Y may take before the period index is misread."""
    s = 1 << (16 - bits)
    return (yuv_period_mm(bits) - s) / (2 * s)


def _tri(x: np.ndarray, period: int) -> np.ndarray:
    half = period // 2
    return np.where(x < half, x, period - 1 - x)


def pack_yuv(depth_mm: np.ndarray, bits: int = 10) -> np.ndarray:
    """uint16 depth (mm), shape (...) → planes (3, ...) Y, U, V (uint8 for 8 bits, else uint16)."""
    if bits not in (8, 10, 12):
        raise ValueError("planes of 8, 10 or 12 bits")
    d = np.asarray(depth_mm).astype(np.int64)
    p = yuv_period_mm(bits)
    y = d >> (16 - bits)
    ha = _tri(d % p, p)
    hb = _tri((d + p // 4) % p, p)
    return np.stack([y, ha, hb]).astype(np.uint8 if bits == 8 else np.uint16)


def unpack_yuv(planes: np.ndarray, bits: int = 10) -> np.ndarray:
    """Planes (3, ...) → uint16 depth (mm). Tolerates codec noise as described in the module doc."""
    y, ha, hb = (np.asarray(planes[i]).astype(np.int64) for i in range(3))
    p = yuv_period_mm(bits)
    s = 1 << (16 - bits)
    q = p // 4
    # Ha on the straight middle of a slope (a quarter period wide): read it, its slope from Hb
    # (Hb is then ≥ 3q/2 − 1 or < q/2, far from the threshold q)
    from_a = np.where(hb >= q, ha, p - 1 - ha)
    # Ha near a fold: Hb is on its middle instead; its slope from Ha (near 0: rising, near 2q: falling)
    xb = np.where(ha < q, hb, p - 1 - hb)
    from_b = (xb - q) % p
    middle_a = (ha >= q // 2) & (ha < 3 * q // 2)
    x = np.where(middle_a, from_a, from_b)
    k = np.rint((s * y + s / 2 - x) / p)
    d = k * p + x
    return np.clip(d, 0, 65535).astype(np.uint16)


def pack_split(depth_mm: np.ndarray) -> np.ndarray:
    """The naive byte split (Y = high byte, U = low byte, V = 0): the baseline the waves beat."""
    d = np.asarray(depth_mm).astype(np.uint16)
    return np.stack([d >> 8, d & 255, np.zeros_like(d)]).astype(np.uint8)


def unpack_split(planes: np.ndarray) -> np.ndarray:
    return ((np.asarray(planes[0]).astype(np.uint16) << 8) | np.asarray(planes[1]).astype(np.uint16)).astype(np.uint16)


def fill_invalid(depth_mm: np.ndarray) -> np.ndarray:
    """``depth_mm`` with its holes (0) filled smoothly from the valid depth around them
    (push-pull: valid-weighted means down an image pyramid, interpolated back up into the
    holes); valid pixels keep their value exactly.

    Why: a hole is a jump to 0 in the picture the codec sees, and H.265 spends bits on the
    jump and rings around it — decoded, the ringing is depth in mid-air between the surface
    and the camera. Filled, the picture is smooth there; which pixels are holes travels
    beside it as a lossless mask (:func:`process.compress.lossless.mask_compress`)."""
    import cv2
    d = np.asarray(depth_mm)
    valid = d > 0
    if valid.all() or not valid.any():
        return d.copy()
    value = np.where(valid, d, 0).astype(np.float32)
    weight = valid.astype(np.float32)
    pyramid = []
    while min(value.shape) > 1:
        pyramid.append((value, weight))
        size = ((value.shape[1] + 1) // 2, (value.shape[0] + 1) // 2)
        value = cv2.resize(value, size, interpolation=cv2.INTER_AREA)
        weight = cv2.resize(weight, size, interpolation=cv2.INTER_AREA)
    est = np.full(value.shape, value.sum() / max(weight.sum(), 1e-12), np.float32)
    for value, weight in reversed(pyramid):
        up = cv2.resize(est, (value.shape[1], value.shape[0]), interpolation=cv2.INTER_LINEAR)
        est = np.where(weight > 0, value / np.maximum(weight, 1e-12), up)
    return np.where(valid, d, np.clip(np.rint(est), 1, 65535)).astype(d.dtype)
