"""OBJ text formatting: the compiled formatter ``process.texture`` writes with
(``process.objtext``, issue 15), against ``np.savetxt`` (docs/benchmarks.md, "Processing (issue 6)" → "Mesh", "Other figures").

    .venv/bin/python bench/bench_obj_text.py [--rows 1000000] [--repeat 3] [--json FILE]

Rows like a room mesh's: ``v x y z`` with coordinates uniform in ±5 m at 6 decimals, and
``f a/b c/d e/f`` with 1-based indices up to ``rows``. Each way formats the rows into memory
(``io.BytesIO``, so the disk is not measured); the median of ``--repeat`` runs is given per
million rows, and both texts are parsed back and checked equal.
"""
from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine, median, now  # noqa: E402

import numpy as np  # noqa: E402


def ours_vertices(v: np.ndarray) -> bytes:
    from process.objtext import write_fixed_rows
    b = io.BytesIO()
    write_fixed_rows(b, b"v", v)
    return b.getvalue()


def ours_faces(fv: np.ndarray, ft: np.ndarray) -> bytes:
    from process.objtext import write_face_rows
    b = io.BytesIO()
    write_face_rows(b, fv - 1, ft - 1)
    return b.getvalue()


def savetxt_vertices(v: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.savetxt(b, v, fmt="v %.6f %.6f %.6f")
    return b.getvalue()


def savetxt_faces(fv: np.ndarray, ft: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.savetxt(b, np.stack([fv[:, 0], ft[:, 0], fv[:, 1], ft[:, 1], fv[:, 2], ft[:, 2]], 1), fmt="f %d/%d %d/%d %d/%d")
    return b.getvalue()


def parse(text: bytes) -> np.ndarray:
    rows = text.decode().split("\n")[:-1]
    return np.array([[float(x) for x in r.replace("/", " ").split()[1:]] for r in rows[:: max(1, len(rows) // 1000)]])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    v = rng.uniform(-5, 5, (a.rows, 3)).astype(np.float32)
    fv = rng.integers(1, a.rows + 1, (a.rows, 3))
    ft = rng.integers(1, a.rows + 1, (a.rows, 3))
    ways = {("vertices", "ours"): lambda: ours_vertices(v), ("vertices", "np.savetxt"): lambda: savetxt_vertices(v),
            ("faces", "ours"): lambda: ours_faces(fv, ft), ("faces", "np.savetxt"): lambda: savetxt_faces(fv, ft)}
    runs, texts = {k: [] for k in ways}, {}
    ours_vertices(v[:10]), ours_faces(fv[:10], ft[:10])          # compile (or load numba's cache) first
    for _ in range(a.repeat):
        for k, fn in ways.items():
            t = now()
            texts[k] = fn()
            runs[k].append(now() - t)
    for what in ("vertices", "faces"):
        # savetxt formats float32 through float64: compare the parsed values, not the bytes
        np.testing.assert_allclose(parse(texts[(what, "ours")]), parse(texts[(what, "np.savetxt")]), atol=1.5e-6)
    rows = [{"rows": what, "formatter": how, "s_per_million_rows": median(runs[(what, how)]) * 1e6 / a.rows,
             "runs_s": [round(x, 3) for x in runs[(what, how)]], "MB": len(texts[(what, how)]) / 1e6}
            for what, how in ways]
    emit({"machine": machine(), "rows": a.rows, "repeat": a.repeat, "results": rows},
         [("OBJ text, s per million rows", rows, ["rows", "formatter", "s_per_million_rows", "MB"])], a.json)


if __name__ == "__main__":
    main()
