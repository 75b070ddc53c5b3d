"""Single-camera intrinsics, speed against accuracy (figures for docs/accuracy.md, issue 4).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_intrinsics.py [--views 5,10,20,50,100]
        [--seeds 3] [--noise-px 0.3] [--json FILE]

For the synthetic Kinect colour lens (8-term rational) and a plain k1k2 lens (1080p, the
views of tests/calibrate/test_calib_intrinsics.py: 17×11 corners, tilts 25–50°), every view count runs
``calibrate_intrinsics`` once per distortion model forced (``IntrinsicsConfig(models=(m,))``)
and once with automatic selection (all four candidates). Per cell: worst fx/fy error (%) and
worst cx/cy error (px) against the true lens over the seeds, median wall time, and median RMS.
A forced model is still scored on held-out views (the result reports it), so the time spent in
the k-fold hold-out is measured separately: it is the cost of choosing a model.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_intrinsics.py --weak [--views 3,4,5,8,15]
        [--spreads 3,20] [--seeds 10] [--noise-px 0.3] [--json FILE]

``--weak`` (issue 13, weak data): the true error against the reported σ on the independent
generator of the tests (``independent_views``: OpenCV's projectPoints, a random k1k2 lens per
seed, principal point ~1 % off centre, 9×6 grid) with boards at nearly one orientation (tilt
spread ~3°) and spread (~20°); the default pipeline (all four distortion candidates). Per cell:
median absolute fx error % and median reported σ(fx) %, the RMS of the normalised errors (error / σ)
of fx and cx (honest σ: about 1; below 1 cautious, above optimistic), the share of fx errors
within 2 σ, the camera-matrix models chosen, refusals.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import Counter

import cv2
import numpy as np

from _common import emit, machine  # also puts the repository on sys.path

import calibrate.intrinsics as intrinsics  # noqa: E402
from calibrate.intrinsics import MODELS, IntrinsicsConfig, calibrate_intrinsics  # noqa: E402
from sim.board_observations import LENSES, independent_views, lens_views  # noqa: E402

AUTO = "auto"

_holdout = intrinsics._holdout
_holdout_s = [0.0]


def _timed_holdout(*args, **kwargs):
    """The k-fold scoring, timed: calibrate_intrinsics runs it for every candidate model."""
    t = time.perf_counter()
    try:
        return _holdout(*args, **kwargs)
    finally:
        _holdout_s[0] += time.perf_counter() - t


intrinsics._holdout = _timed_holdout


def run(lens: str, n_views: int, seed: int, noise_px: float, model: str) -> dict:
    K, _, size = LENSES[lens]
    views = lens_views(LENSES[lens], n=n_views, noise=noise_px, seed=seed)
    cfg = IntrinsicsConfig() if model == AUTO else IntrinsicsConfig(models=(model,))
    _holdout_s[0] = 0.0
    t = time.perf_counter()
    try:
        r = calibrate_intrinsics(views, size, config=cfg)
    except ValueError as e:
        return dict(lens=lens, n_views=n_views, seed=seed, model=model, refused=str(e),
                    time_s=time.perf_counter() - t)
    total_s = time.perf_counter() - t
    return dict(lens=lens, n_views=n_views, seed=seed, model=model, chosen=r.model,
                fxy_err_pct=100 * max(abs(r.K[0, 0] / K[0, 0] - 1), abs(r.K[1, 1] / K[1, 1] - 1)),
                cxy_err_px=float(np.abs(r.K[:2, 2] - K[:2, 2]).max()), rms_px=r.rms_px,
                holdout_rms_px=r.candidate.holdout_rms_px, time_s=total_s, holdout_s=_holdout_s[0],
                n_used=r.n_views, warnings=r.warnings)


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if "refused" not in r]
    out = dict(n_runs=len(rows), n_refused=len(rows) - len(ok), time_s=statistics.median(r["time_s"] for r in rows))
    if ok:
        out.update(fxy_err_pct=max(r["fxy_err_pct"] for r in ok), cxy_err_px=max(r["cxy_err_px"] for r in ok),
                   rms_px=statistics.median(r["rms_px"] for r in ok),
                   holdout_s=statistics.median(r["holdout_s"] for r in ok),
                   chosen=dict(Counter(r["chosen"] for r in ok)))
    return out


def cell(s: dict) -> str:
    if "fxy_err_pct" not in s:
        return f"refused ({s['n_refused']}/{s['n_runs']})"
    refused = f", {s['n_refused']} refused" if s["n_refused"] else ""
    return (f"{s['fxy_err_pct']:.3f} % / {s['cxy_err_px']:.2f} px / {s['rms_px']:.3f} / "
            f"{s['time_s']:.2f} s{refused}")


def weak_run(n_views: int, seed: int, spread_deg: float, noise_px: float) -> dict:
    K, _, views, size = independent_views(seed, n_views, spread_deg=spread_deg, noise_px=noise_px)
    t = time.perf_counter()
    try:
        r = calibrate_intrinsics(views, size)
    except ValueError as e:
        return dict(n_views=n_views, seed=seed, spread_deg=spread_deg, refused=str(e))
    err = {"fx": r.K[0, 0] - K[0, 0], "cx": r.K[0, 2] - K[0, 2]}
    return dict(n_views=n_views, seed=seed, spread_deg=spread_deg, time_s=time.perf_counter() - t,
                k_model=r.k_model, model=r.model, fx_err_pct=100 * err["fx"] / K[0, 0],
                fx_sigma_pct=100 * r.sigma("fx") / K[0, 0], z_fx=err["fx"] / r.sigma("fx"),
                cx_err_px=err["cx"], cx_sigma_px=r.sigma("cx"), z_cx=err["cx"] / r.sigma("cx"),
                warnings=len(r.warnings))


def weak_main(a) -> int:
    counts = [int(v) for v in a.views.split(",")]
    rows, summary = [], []
    for spread in (float(v) for v in a.spreads.split(",")):
        for n in counts:
            runs = [weak_run(n, seed, spread, a.noise_px) for seed in range(a.seeds)]
            rows += runs
            ok = [r for r in runs if "refused" not in r]
            z_fx = np.array([r["z_fx"] for r in ok])
            z_cx = np.array([r["z_cx"] for r in ok])
            line = {"boards": f"spread ~{spread:g}°", "views": n,
                    "median abs fx err %": f"{np.median([abs(r['fx_err_pct']) for r in ok]):.2f}",
                    "median σ(fx) %": f"{np.median([r['fx_sigma_pct'] for r in ok]):.2f}",
                    "RMS err/σ fx": f"{np.sqrt(np.mean(z_fx ** 2)):.2f}",
                    "RMS err/σ cx": f"{np.sqrt(np.mean(z_cx ** 2)):.2f}",
                    "fx within 2σ": f"{np.mean(np.abs(z_fx) <= 2):.0%}",
                    "median abs cx err px": f"{np.median([abs(r['cx_err_px']) for r in ok]):.1f}",
                    "median σ(cx) px": f"{np.median([r['cx_sigma_px'] for r in ok]):.1f}",
                    "camera matrix": ", ".join(f"{k} ×{v}" for k, v in Counter(r["k_model"] for r in ok).items()),
                    "refused": len(runs) - len(ok),
                    "median time s": f"{np.median([r['time_s'] for r in ok]):.2f}"}
            summary.append(line)
            print(" | ".join(str(v) for v in line.values()), flush=True)
    emit({"machine": machine(), "noise_px": a.noise_px, "seeds": a.seeds, "runs": rows},
         [(f"weak data: true error against reported σ, σ {a.noise_px} px, {a.seeds} seeds", summary,
           list(summary[0]))], a.json)
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", default=None, help="view counts, comma-separated (default 5,10,20,50,100; "
                                                 "--weak: 3,4,5,8,15)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per cell (default 3; --weak: 10)")
    p.add_argument("--noise-px", type=float, default=0.3, help="corner noise σ per axis (px)")
    p.add_argument("--weak", action="store_true", help="the weak-data table (issue 13) instead")
    p.add_argument("--spreads", default="3,20", help="--weak: spreads of the board tilts (deg), comma-separated")
    p.add_argument("--json", help="also write every run to this file")
    a = p.parse_args()
    cv2.setNumThreads(1)               # one core, as the docs' figures say
    if a.weak:
        a.views, a.seeds = a.views or "3,4,5,8,15", a.seeds or 10
        return weak_main(a)
    a.views, a.seeds = a.views or "5,10,20,50,100", a.seeds or 3
    counts = [int(v) for v in a.views.split(",")]
    models = [*MODELS, AUTO]
    rows, summary = [], []
    for lens in LENSES:
        for n in counts:
            line = dict(lens=lens, views=n)
            for m in models:
                runs = [run(lens, n, seed, a.noise_px, m) for seed in range(a.seeds)]
                rows += runs
                s = summarise(runs)
                line[m] = cell(s)
                if m == AUTO:
                    line["auto chose"] = ", ".join(f"{k} ×{v}" for k, v in s.get("chosen", {}).items())
                    line["hold-out share of auto"] = f"{s['holdout_s'] / s['time_s']:.0%}" if "holdout_s" in s else ""
            summary.append(line)
            print(" | ".join(str(v) for v in line.values()), flush=True)
    cols = ["lens", "views", *models, "auto chose", "hold-out share of auto"]
    emit({"machine": machine(), "noise_px": a.noise_px, "seeds": a.seeds, "runs": rows},
         [(f"worst fx/fy % / worst cx/cy px / median RMS px / median time, σ {a.noise_px} px, "
           f"{a.seeds} seeds", summary, cols)], a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
