"""One ``capture.finalize.finalize`` call as ``bench/bench_finalize.py`` times it, in its own process.

    python bench/_finalize_run.py SESSION [--workers N] [--calibration C]

prints one JSON line: {"code", "wall_s", "written", "finalized"}. With the environment variable
``STATION_BENCH_CODE=baseline`` the run is today's code as of commit caa7eec: the registration
and undistortion of ``bench/_baseline_register.py`` and OpenCV's PNG settings of then
(``capture.finalize.CV2_PNG``), each worker computing every camera's depth rays itself, as
then; otherwise the current code. The switch is made at import,
at the top of this file, because finalize's workers are spawned: each imports this main module
again (as ``__mp_main__``) and so runs with the same code as the parent.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

CODE = os.environ.get("STATION_BENCH_CODE", "current")
if CODE not in ("baseline", "current"):
    raise SystemExit(f"STATION_BENCH_CODE must be baseline or current, got {CODE!r}")


def _install_baseline() -> None:
    import _baseline_register as base
    import capture.finalize as fin
    fin.register_depth = base.register_depth
    fin.undistort_color = base.undistort_color
    fin._png_settings = lambda png_compression: {"library": "cv2", **{k: dict(v) for k, v in fin.CV2_PNG.items()}}
    fin._share_rays = lambda pool, make, tmp: {}      # then, every worker computed every camera's rays
    fin._warm_up = lambda: None                       # and there was no kernel to compile


if CODE == "baseline":
    _install_baseline()


def main() -> None:
    import argparse
    import json
    import time
    from capture.finalize import finalize
    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--calibration", type=Path, default=None)
    a = ap.parse_args()
    t = time.perf_counter()
    r = finalize(a.session, workers=a.workers, progress=False, calibration=a.calibration)
    wall = time.perf_counter() - t
    print(json.dumps({"code": CODE, "wall_s": wall, "written": r.written, "finalized": r.finalized,
                      "workers": r.workers}))


if __name__ == "__main__":
    main()
