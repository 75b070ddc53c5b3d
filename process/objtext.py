"""The OBJ's text, compiled (numba): ``v``/``vt`` rows of ``%.6f`` numbers and ``f`` rows of
``v/vt`` index pairs, formatted byte by byte into a reused buffer (issue 15: formatting the
~16 M faces of a 5 mm frameset dominated the mesh stage's writing).

The layout is fixed-width per batch of rows, so that a reader can rely on nothing but
whitespace-separated tokens while the writer never searches: in a batch of ``batch`` rows each
column of numbers is right-aligned to its widest entry (the sign against the first digit), face
vertex indices right-aligned to the widest index of the file and texture indices left-aligned
behind the slash. ``-0.000000`` is written ``0.000000``. A number is its float64 value's
``round(|x| · 10⁶)`` (half to even) split into whole and fraction, i.e. ``%.6f`` but where
the decimal expansion of |x| · 10⁶ lies within float64 rounding of .5
(``tests/test_process_mesh.py::test_obj_number_text_is_printf_text``).
"""
from __future__ import annotations

import numpy as np

from ._jit import kernels

__all__ = ["write_fixed_rows", "write_face_rows", "count_digits"]

BATCH_ROWS = 500_000
_KERNELS: dict = {}


def _kernels() -> dict:
    return kernels(_KERNELS, fixed=_fixed_rows, faces=_face_rows)


def count_digits(n: int) -> int:
    """Decimal digits of a non-negative integer (1 for 0)."""
    return len(str(int(n)))


def write_fixed_rows(f, prefix: bytes, values: np.ndarray, batch: int = BATCH_ROWS) -> None:
    """Write ``values`` (N, C) as rows ``prefix x y …`` (``%.6f``, widths per batch) to ``f``."""
    values = np.asarray(values)
    n, c = values.shape
    if n == 0:
        return
    # the widest row possible: every number as wide as the largest magnitude's
    top = float(np.abs(values).max(initial=0.0))
    width = count_digits(int(np.rint(top * 1e6)) // 10 ** 6) + 8 if np.isfinite(top) else 0
    if not 0 < width <= 20:
        raise ValueError(f"OBJ numbers must be finite and below 10¹²: got {top}")
    buf = np.empty(min(n, batch) * (len(prefix) + c * (width + 1) + 1), np.uint8)
    pre = np.frombuffer(prefix, np.uint8)
    fixed = _kernels()["fixed"]
    for s in range(0, n, batch):
        block = np.ascontiguousarray(values[s:s + batch], np.float64)
        f.write(memoryview(buf)[:fixed(block, pre, buf)])


def write_face_rows(f, vertex_index: np.ndarray, uv_index: np.ndarray, batch: int = BATCH_ROWS) -> None:
    """Write ``f v/t v/t v/t`` rows to ``f`` from 0-based (T, 3) vertex and texture indices,
    1-based as OBJ counts: vertex indices right-aligned to the widest of the file, texture
    indices left-aligned."""
    n = len(vertex_index)
    if n == 0:
        return
    wv = count_digits(int(vertex_index.max()) + 1)
    wt = count_digits(int(uv_index.max()) + 1)
    buf = np.empty(min(n, batch) * (1 + 3 * (wv + wt + 2) + 1), np.uint8)
    faces = _kernels()["faces"]
    for s in range(0, n, batch):
        fv = np.ascontiguousarray(vertex_index[s:s + batch])
        ft = np.ascontiguousarray(uv_index[s:s + batch])
        f.write(memoryview(buf)[:faces(fv, ft, wv, wt, buf)])


def _fixed_rows(values, prefix, out):  # pragma: no cover - runs compiled
    n, c = values.shape
    widths = np.zeros(c, np.int64)
    for j in range(c):
        top = 0
        for i in range(n):
            whole = np.int64(np.rint(abs(values[i, j]) * 1e6)) // 1000000
            if whole > top:
                top = whole
        nd = 1
        while top >= 10:
            top //= 10
            nd += 1
        widths[j] = nd + 8                            # sign, whole, point, 6 decimals
    at = 0
    for i in range(n):
        for p in range(prefix.size):
            out[at] = prefix[p]
            at += 1
        for j in range(c):
            out[at] = 32
            at += 1
            x = values[i, j]
            q = np.int64(np.rint(abs(x) * 1e6))
            whole = q // 1000000
            frac = q - whole * 1000000
            nd, rest = 1, whole
            while rest >= 10:
                rest //= 10
                nd += 1
            negative = x < 0 and q > 0
            for _ in range(widths[j] - nd - 7 - (1 if negative else 0)):
                out[at] = 32
                at += 1
            if negative:
                out[at] = 45
                at += 1
            for k in range(nd - 1, -1, -1):
                r = whole // 10
                out[at + k] = 48 + (whole - 10 * r)
                whole = r
            at += nd
            out[at] = 46
            for k in range(6, 0, -1):
                r = frac // 10
                out[at + k] = 48 + (frac - 10 * r)
                frac = r
            at += 7
        out[at] = 10
        at += 1
    return at


def _face_rows(fv, ft, wv, wt, out):  # pragma: no cover - runs compiled
    """Rows ``f v/t v/t v/t`` of the 0-based indices ``fv``, ``ft`` written 1-based."""
    at = 0
    for i in range(fv.shape[0]):
        out[at] = 102                                  # f
        at += 1
        for j in range(3):
            out[at] = 32
            at += 1
            for half in range(2):                      # v right-aligned, / , t left-aligned
                x = np.int64(fv[i, j] if half == 0 else ft[i, j]) + 1
                width = wv if half == 0 else wt
                nd, top = 1, np.int64(10)
                while x >= top:
                    nd += 1
                    top *= 10
                for p in range(at, at + width):
                    out[p] = 32
                p = at + (width - 1 if half == 0 else nd - 1)
                for _ in range(nd):
                    q = x // 10
                    out[p] = 48 + (x - 10 * q)
                    p -= 1
                    x = q
                at += width
                if half == 0:
                    out[at] = 47
                    at += 1
        out[at] = 10
        at += 1
    return at
