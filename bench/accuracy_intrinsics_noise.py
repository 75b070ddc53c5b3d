"""Single-camera intrinsics against ground truth, corner noise × lens, several seeds per cell
(docs/accuracy.md, "Calibration (issue 4)" → "Intrinsics": the table of σ 0.1 / 0.3 / 0.5 px).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_intrinsics_noise.py [--noise-px 0.1,0.3,0.5]
        [--seeds 5] [--views 20] [--json FILE]

The views are those of tests/calibrate/test_calib_intrinsics.py (1080p, 17×11 corners, tilts 25–50°;
``lens_views(lens, n, noise, seed)``) for the synthetic Kinect colour lens (8-term rational) and a
plain k1k2 lens; ``calibrate_intrinsics`` runs with every default (model chosen among all
four). Per cell, over seeds 0…seeds−1: worst fx/fy error (%), worst cx/cy error (px) against
the true lens, the models chosen, and the worst error in units of the result's own σ
(``IntrinsicsResult.sigma``, the larger of the linearised and the k-fold one) — whether the
reported uncertainty covers the error.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import Counter

import cv2

from _common import emit, machine  # also puts the repository on sys.path

from calibrate.intrinsics import calibrate_intrinsics  # noqa: E402
from sim.board_observations import LENSES, lens_views  # noqa: E402


def run(lens: str, n_views: int, noise_px: float, seed: int) -> dict:
    K, _, size = LENSES[lens]
    t = time.perf_counter()
    r = calibrate_intrinsics(lens_views(LENSES[lens], n=n_views, noise=noise_px, seed=seed), size)
    err = {"fx": r.K[0, 0] / K[0, 0] - 1, "fy": r.K[1, 1] / K[1, 1] - 1,
           "cx": r.K[0, 2] - K[0, 2], "cy": r.K[1, 2] - K[1, 2]}
    sig = {p: r.sigma(p) for p in err}
    # fx, fy errors are relative; their σ is in pixels of focal length
    z = {p: abs(err[p]) * (K[0, 0] if p == "fx" else K[1, 1] if p == "fy" else 1) / sig[p] if sig[p] > 0 else float("inf")
         for p in err}
    return dict(lens=lens, n_views=n_views, noise_px=noise_px, seed=seed, model=r.model,
                fx_err_pct=100 * err["fx"], fy_err_pct=100 * err["fy"], cx_err_px=err["cx"], cy_err_px=err["cy"],
                sigma=sig, err_over_sigma=z, rms_px=r.rms_px, n_used=r.n_views, warnings=r.warnings,
                time_s=time.perf_counter() - t)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--noise-px", default="0.1,0.3,0.5", help="corner noise σ per axis (px), comma-separated")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--views", type=int, default=20)
    p.add_argument("--json", help="also write every run to this file")
    a = p.parse_args()
    cv2.setNumThreads(1)
    noises = [float(x) for x in a.noise_px.split(",")]
    runs, table = [], []
    for lens in LENSES:
        line = {"lens": lens}
        for noise in noises:
            cell = [run(lens, a.views, noise, seed) for seed in range(a.seeds)]
            runs += cell
            fxy = max(max(abs(r["fx_err_pct"]), abs(r["fy_err_pct"])) for r in cell)
            cxy = max(max(abs(r["cx_err_px"]), abs(r["cy_err_px"])) for r in cell)
            zmax = max(max(r["err_over_sigma"].values()) for r in cell)
            chose = ", ".join(f"{k} ×{v}" for k, v in Counter(r["model"] for r in cell).items())
            line[f"σ {noise:g} px"] = f"{fxy:.3f} %, {cxy:.2f} px"
            line[f"σ {noise:g} px: chose / worst err/σ"] = f"{chose} / {zmax:.1f}"
            print(lens, noise, line[f"σ {noise:g} px"], chose, f"{zmax:.2f}", flush=True)
        table.append(line)
    emit({"machine": machine(), "views": a.views, "seeds": a.seeds, "noise_px": noises, "runs": runs},
         [(f"worst fx/fy error, worst cx/cy error over seeds 0–{a.seeds - 1}, {a.views} views", table,
           list(table[0]))], a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
