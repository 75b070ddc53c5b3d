"""Finalize against today's code, side by side on the same frames in one run (docs/benchmarks.md,
"Capture (issue 3)" → "Finalize"; issue 15).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_finalize.py [--session DIR] [--repeat 5]
        [--tiles 1,3] [--runs 1] [--take 1800] [--workers N] [--calibration C] [--cameras cam0] [--json FILE]

The baseline is today's code as of commit caa7eec: ``bench/_baseline_register.py`` (the
registration and undistortion of then, verbatim) and OpenCV's PNG settings of then
(``capture.finalize.CV2_PNG``), run inside the current ``finalize`` (``bench/_finalize_run.py``
switches them in, workers included).

Without ``--session`` the source is the real Azure Kinect recording in
``../shared/data/real/azure_kinect/recording.mkv`` (one 720P capture, NFOV unbinned depth),
imported into a temporary session. ``--session`` takes any station session with a spool (a
``station-sim make`` output, a recording, ``demo_out/lab_capture``); it is only read.

Stages: per camera-frame, the steps of ``capture.finalize._make_frame`` timed around the same
calls with the same parameters (the session's recorded calibration, or ``--calibration``'s, or
the factory's), one OpenCV thread as each worker runs, baseline and current alternated on the
same frame: read the spool, decode the MJPEG, undistort, register the depth, encode the two PNGs,
write them. The first call (remap tables, depth rays) is reported apart from the median of the
rest. Each pair is checked equal: registered depth byte for byte, PNGs decoded pixel for pixel.

Throughput: every journaled frameset of the source, its spool hard-linked ``tile`` times into a
fresh session, for each of ``--tiles``, finalized by a fresh process (``bench/_finalize_run.py``)
with the baseline and with the current code, ``--runs`` times each in the order B C C B …;
framesets/s = framesets / wall time of the whole ``finalize`` call (pool start and
finalize.json included); the ratio is the baseline's median wall time over the current's. From
two tiles, each code's fixed cost (starting the pool, depth rays, kernels) and its cost per
frameset, T = fixed + per · framesets, and from them the time of a ``--take``-frameset take
(default 1800: 60 s at 30 fps), where the fixed cost no longer matters. Peak memory: the resident set of the process
and its workers together, sampled every 50 ms (psutil), and the largest single process's peak
(``ru_maxrss`` of the children). After the runs every PNG of a baseline output is decoded and
compared with the current output's: depth equal pixel for pixel, colour equal pixel for pixel.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, emit, machine, median, now  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REAL_MKV = ROOT.parent / "shared" / "data" / "real" / "azure_kinect" / "recording.mkv"
STAGES = ("read spool", "decode MJPEG", "undistort", "register_depth", "PNG encode rgb", "PNG encode depth",
          "write 2 files")
CODES = ("baseline", "current")


def geometry(session, calibration: Path | None) -> dict:
    """What finalize registers and undistorts with: ``calibration``'s, else the calibration
    session.json records (as a plain finalize re-uses it), else the factory's."""
    from capture.finalize import _calibration_to_use
    from capture.finalize_calibration import calibration_geometry, factory_geometry
    g = factory_geometry(session)
    path = _calibration_to_use(session, calibration, False)
    return g if path is None else calibration_geometry(path, session, g)[0]


def _steps(code: str):
    """(undistort, register, {kind: encode}) of the baseline or the current code."""
    from capture.finalize import CV2_PNG, DEFAULT_PNG, _encoder
    if code == "baseline":
        import _baseline_register as reg
        png = {"library": "cv2", **CV2_PNG}
    else:
        import capture.register as reg
        from capture.png import deflate_name
        png = {"library": "station", "deflate": deflate_name(), **DEFAULT_PNG}
    return reg.undistort_color, reg.register_depth, {k: _encoder(png, k) for k in ("rgb", "depth")}


def stage_times(session_dir: Path, cam: str, n: int, repeat: int, out_dir: Path, calibration: Path | None) -> dict:
    """Per code and stage: first call and the median of ``repeat`` further calls (s) for one
    camera-frame, the two codes alternated; and whether their outputs are equal."""
    from capture._io import _atomic_write_bytes
    from capture.finalize import _REGISTER
    from capture.session import open_session
    s = open_session(session_dir)
    g = geometry(s, calibration)[cam]
    steps = {c: _steps(c) for c in CODES}
    runs = {c: {k: [] for k in STAGES} for c in CODES}
    outputs, sizes = {}, {}
    for _ in range(repeat + 1):
        for code in CODES:
            undistort, register, encode = steps[code]
            t = {}
            lap = now()
            color, depth = s.read_spool(cam, n)
            t["read spool"] = now() - lap
            lap = now()
            img = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR) if isinstance(color, bytes) else color
            t["decode MJPEG"] = now() - lap
            lap = now()
            rgb = undistort(img, g.lens, g.undistort_to)
            t["undistort"] = now() - lap
            lap = now()
            reg = register(depth, g.registration, g.K_optimal, g.size, **_REGISTER)
            t["register_depth"] = now() - lap
            lap = now()
            rgb_png = encode["rgb"](rgb)
            t["PNG encode rgb"] = now() - lap
            lap = now()
            depth_png = encode["depth"](reg)
            t["PNG encode depth"] = now() - lap
            lap = now()
            _atomic_write_bytes(out_dir / f"{cam}_{code}_rgb.png", rgb_png, fsync=False)
            _atomic_write_bytes(out_dir / f"{cam}_{code}_depth.png", depth_png, fsync=False)
            t["write 2 files"] = now() - lap
            for k in STAGES:
                runs[code][k].append(t[k])
            outputs[code] = (rgb, reg, rgb_png, depth_png)
            sizes[code] = {"rgb_png_MB": len(rgb_png) / 1e6, "depth_png_MB": len(depth_png) / 1e6}
    (b_rgb, b_reg, b_rgb_png, b_depth_png), (c_rgb, c_reg, c_rgb_png, c_depth_png) = (outputs[c] for c in CODES)

    def decoded(buf):
        return cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_UNCHANGED)
    equal = {"registered depth byte-identical": bool(b_reg.dtype == c_reg.dtype and np.array_equal(b_reg, c_reg)),
             "undistorted colour identical": bool(np.array_equal(b_rgb, c_rgb)),
             "PNGs decode to the same pixels": bool(np.array_equal(decoded(b_rgb_png), decoded(c_rgb_png))
                                                    and np.array_equal(decoded(b_depth_png), decoded(c_depth_png)))}
    rows = []
    for k in (*STAGES, "sum"):
        r = {"camera": cam, "stage": k}
        for code in CODES:
            xs = runs[code][k] if k != "sum" else [sum(runs[code][j][i] for j in STAGES) for i in range(repeat + 1)]
            r[f"{code}_first_s"], r[f"{code}_median_s"] = xs[0], median(xs[1:])
            r[f"{code}_range_s"] = [min(xs[1:]), max(xs[1:])]
        r["ratio"] = r["baseline_median_s"] / r["current_median_s"] if r["current_median_s"] > 0 else None
        rows.append(r)
    return {"rows": rows, "runs_s": runs, "sizes": sizes, "equal": equal,
            "color_px": [img.shape[1], img.shape[0]], "depth_px": [depth.shape[1], depth.shape[0]]}


def tiled_session(source: Path, dest: Path, copies: int) -> tuple[int, int]:
    """A session whose journal is the source's, ``copies`` times over, its spool files
    hard-linked (renumbered 1, 2, …, 5 fps apart); returns (framesets, camera-frames)."""
    from capture.session import open_session
    s = open_session(source)
    journal = s.journal()
    dest.mkdir(parents=True)
    shutil.copy2(source / "session.json", dest / "session.json")
    # the lens the stages were timed with: open_session takes it from these when they exist
    if (source / "calibration.json").is_file():
        shutil.copy2(source / "calibration.json", dest / "calibration.json")
    if (source / "camera_pose").is_dir():
        shutil.copytree(source / "camera_pose", dest / "camera_pose")
    for cam in s.camera_names:          # as SessionWriter leaves them: finalize writes into them
        for sub in ("rgb", "trans_depth"):
            (dest / "rgbd" / cam / sub).mkdir(parents=True)
    lines, frames, n = [], 0, 0
    for _ in range(copies):
        for first in journal:
            n += 1
            rec = json.loads(json.dumps(first))
            rec["index"] = n
            for cam, c in rec["cameras"].items():
                for kind, rel in list(c.get("files", {}).items()):
                    new = Path(rel).with_name(Path(rel).name.replace(f"{first['index']}_", f"{n}_", 1))
                    (dest / new).parent.mkdir(parents=True, exist_ok=True)
                    os.link(source / rel, dest / new)
                    c["files"][kind] = new.as_posix()
                for key in ("color_timestamp_usec", "depth_timestamp_usec"):
                    if c.get(key) is not None:
                        c[key] = c[key] - first["cameras"][cam][key] + 200_000 * (n - 1)
                frames += 1
            lines.append(json.dumps(rec, separators=(",", ":")))
    (dest / "frames.jsonl").write_text("\n".join(lines) + "\n")
    manifest = json.loads((dest / "session.json").read_text())
    manifest["state"] = "recorded"
    manifest["frames_journaled"] = n
    (dest / "session.json").write_text(json.dumps(manifest, indent=2))
    return n, frames


def _timed_run(code: str, session: Path, workers: int | None, calibration: Path | None) -> dict:
    """One finalize in a fresh process; its wall time and peak memory."""
    import subprocess
    import threading
    import psutil
    cmd = [sys.executable, str(Path(__file__).resolve().parent / "_finalize_run.py"), str(session)]
    if workers:
        cmd += ["--workers", str(workers)]
    if calibration:
        cmd += ["--calibration", str(calibration)]
    env = {**os.environ, "STATION_BENCH_CODE": code}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = {"total": 0, "max_single": 0}
    done = threading.Event()

    def sample():
        p = psutil.Process(proc.pid)
        while not done.is_set():
            try:
                tree = [p] + p.children(recursive=True)
                rss = []
                for q in tree:
                    try:
                        rss.append(q.memory_info().rss)
                    except psutil.Error:
                        pass
                peak["total"] = max(peak["total"], sum(rss))
                peak["max_single"] = max(peak["max_single"], max(rss, default=0))
            except psutil.Error:
                pass
            done.wait(0.05)
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out, err = proc.communicate()
    done.set()
    th.join()
    if proc.returncode != 0:
        raise RuntimeError(f"{code} finalize of {session} failed ({proc.returncode}): {err.strip()[-2000:]}")
    r = json.loads(out.strip().splitlines()[-1])
    r["peak_rss_total_MB"] = peak["total"] / 2**20
    r["peak_rss_one_process_MB"] = peak["max_single"] / 2**20
    return r


def _compare_outputs(a: Path, b: Path) -> dict:
    """Every PNG of finalized copy ``a`` decoded against ``b``'s: how many files and pixels differ."""
    from capture.session import open_session
    s = open_session(a)
    files = diff_files = diff_depth_px = diff_rgb_px = valid_a = valid_b = 0
    worst_mm = 0
    for rec in s.journal():
        for cam in rec["cameras"]:
            n = rec["index"]
            for rel, is_depth in ((f"rgbd/{cam}/rgb/{n}.png", False), (f"rgbd/{cam}/trans_depth/{n}_depth.png", True)):
                x = cv2.imread(str(a / rel), cv2.IMREAD_UNCHANGED)
                y = cv2.imread(str(b / rel), cv2.IMREAD_UNCHANGED)
                files += 1
                if x is None or y is None or x.shape != y.shape or x.dtype != y.dtype:
                    diff_files += 1
                    continue
                if is_depth:
                    diff_depth_px += int(np.count_nonzero(x != y))
                    valid_a += int(np.count_nonzero(x))
                    valid_b += int(np.count_nonzero(y))
                    both = (x > 0) & (y > 0)
                    if both.any():
                        worst_mm = max(worst_mm, int(np.abs(x[both].astype(np.int32) - y[both]).max()))
                else:
                    diff_rgb_px += int(np.count_nonzero((x != y).any(axis=-1)))
                diff_files += bool(np.any(x != y))
    return {"png_files": files, "files_with_other_pixels": diff_files, "depth_px_differing": diff_depth_px,
            "rgb_px_differing": diff_rgb_px, "valid_depth_px_baseline": valid_a, "valid_depth_px_current": valid_b,
            "max_depth_difference_mm": worst_mm}


def throughput(source: Path, work: Path, tiles: list[int], workers: int | None, runs: int,
               calibration: Path | None, take_framesets: int) -> tuple[list[dict], list[dict], dict]:
    """Whole-call wall times per code and tile; from two tiles, each code's fixed cost (pool
    start, rays, kernels) and its cost per frameset, and the projected take."""
    rows = {(c, t): [] for c in CODES for t in tiles}
    kept = {}
    sizes = {}
    for tile in tiles:
        order = ([CODES[0], CODES[1], CODES[1], CODES[0]] * runs)[:2 * runs]
        for k, code in enumerate(order):
            d = work / f"tiled_{tile}_{k}_{code}"
            sizes[tile] = tiled_session(source, d, tile)
            r = _timed_run(code, d, workers, calibration)
            assert r["finalized"] and r["written"] == sizes[tile][1], r
            rows[code, tile].append(r)
            if code not in kept:
                kept[code] = d          # the first output of each code, compared below
            else:
                shutil.rmtree(d)
    same = _compare_outputs(kept["baseline"], kept["current"])
    for d in kept.values():
        shutil.rmtree(d)
    med = {key: median([r["wall_s"] for r in v]) for key, v in rows.items()}
    table = []
    for tile in tiles:
        for c in CODES:
            rs = rows[c, tile]
            table.append({"code": c, "workers": rs[0]["workers"], "framesets": sizes[tile][0],
                          "camera_frames": sizes[tile][1], "wall_s_each": [round(r["wall_s"], 2) for r in rs],
                          "median_s": med[c, tile], "framesets_per_s": sizes[tile][0] / med[c, tile],
                          "speed-up": med["baseline", tile] / med[c, tile],
                          "peak_rss_total_MB": max(r["peak_rss_total_MB"] for r in rs),
                          "peak_rss_one_process_MB": max(r["peak_rss_one_process_MB"] for r in rs)})
    model = []
    if len(tiles) >= 2:
        lo, hi = min(tiles), max(tiles)
        n_lo, n_hi = sizes[lo][0], sizes[hi][0]
        for c in CODES:
            per = (med[c, hi] - med[c, lo]) / (n_hi - n_lo)
            fixed = med[c, lo] - per * n_lo
            model.append({"code": c, "fixed_s": fixed, "s_per_frameset": per, "framesets_per_s": 1 / per,
                          f"take_{take_framesets}_min": (fixed + per * take_framesets) / 60})
        for r in model:
            r["speed-up per frameset"] = model[0]["s_per_frameset"] / r["s_per_frameset"]
            r["speed-up on the take"] = model[0][f"take_{take_framesets}_min"] / r[f"take_{take_framesets}_min"]
    return table, model, same


def thread_scaling(source: Path, work: Path, tile: int, threads: list[int], calibration: Path | None) -> list[dict]:
    """The current per-frame work (``_make_frame``) in this one process on 1, 2, … threads
    (cv2, the numba kernel, isal and NumPy release the GIL), on the tiled session, after every
    camera's rays, maps and the kernel are warm; each count twice, in alternating order."""
    import time
    from concurrent.futures import ThreadPoolExecutor
    import capture.finalize as fin
    from capture.session import open_session
    d = work / "threads"
    framesets, frames = tiled_session(source, d, tile)
    s = open_session(d)
    fin._setup(d, fin._png_settings(None), geometry(s, calibration))
    fin._warm_up()
    tasks = [(c, r["index"]) for r in s.journal() for c in r["cameras"]]
    for cam in s.camera_names:
        assert fin._make_frame(cam, next(n for c, n in tasks if c == cam)) is None
    rows = {t: [] for t in threads}
    for t in threads + threads[::-1]:
        lap, cpu = now(), time.process_time()
        with ThreadPoolExecutor(t) as ex:
            assert all(why is None for why in ex.map(lambda f: fin._make_frame(*f), tasks))
        rows[t].append((now() - lap, time.process_time() - cpu))
    fin._W.clear()
    shutil.rmtree(d)
    return [{"threads": t, "camera_frames": frames, "wall_s_each": [round(w, 2) for w, _ in rows[t]],
             "cpu_s_each": [round(c, 2) for _, c in rows[t]], "median_wall_s": median([w for w, _ in rows[t]]),
             "speed-up": median([w for w, _ in rows[threads[0]]]) / median([w for w, _ in rows[t]])} for t in threads]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--session", type=Path, default=None, help="a session with a spool (default: the real MKV, imported)")
    ap.add_argument("--repeat", type=int, default=5, help="stage timings: repeats after the first call")
    ap.add_argument("--tiles", default="1,3",
                    help="throughput: the source's framesets this many times over, one session each (comma list; "
                         "two or more give the fixed and per-frameset costs)")
    ap.add_argument("--take", type=int, default=1800, help="framesets of the take to project (60 s at 30 fps)")
    ap.add_argument("--workers", type=int, default=None, help="finalize's workers (default: finalize's, every core)")
    ap.add_argument("--runs", type=int, default=1, help="throughput: finalize runs per code and tile (0: none)")
    ap.add_argument("--cameras", default=None, help="comma list for the stage split (default: every camera)")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="register and undistort with this calibration.json (as finalize --calibration)")
    ap.add_argument("--threads", default=None,
                    help="also: the current per-frame work on these thread counts in one process (comma list), "
                         "on the session tiled by the first of --tiles")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    from capture.png import deflate_name
    from capture.session import open_session
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if a.session is None:
            from capture.mkv import import_mkv
            if not REAL_MKV.is_file():
                sys.exit(f"{REAL_MKV}: not found (pass --session)")
            source = import_mkv([REAL_MKV], tmp / "kinect", workers=1, progress=False)
            what = f"{REAL_MKV} (imported)"
        else:
            source, what = a.session, str(a.session)
        s = open_session(source)
        n = s.journal()[0]["index"]
        cams = a.cameras.split(",") if a.cameras else list(s.journal()[0]["cameras"])
        (tmp / "png").mkdir()
        stages = {c: stage_times(source, c, n, a.repeat, tmp / "png", a.calibration) for c in cams}
        tiles = [int(t) for t in a.tiles.split(",")]
        t_rows, model, same = (throughput(Path(source), tmp, tiles, a.workers, a.runs, a.calibration, a.take)
                               if a.runs > 0 else ([], [], {}))
        thr = (thread_scaling(Path(source), tmp, tiles[0], [int(t) for t in a.threads.split(",")], a.calibration)
               if a.threads else [])
    rows = [r for c in cams for r in stages[c]["rows"]]
    table = [{"camera": r["camera"], "stage": r["stage"],
              "baseline_ms": f"{1e3 * r['baseline_median_s']:.1f} ({1e3 * r['baseline_range_s'][0]:.0f}–{1e3 * r['baseline_range_s'][1]:.0f})",
              "current_ms": f"{1e3 * r['current_median_s']:.1f} ({1e3 * r['current_range_s'][0]:.0f}–{1e3 * r['current_range_s'][1]:.0f})",
              "first_call_ms": f"{1e3 * r['baseline_first_s']:.0f} / {1e3 * r['current_first_s']:.0f}",
              "ratio": r["ratio"]} for r in rows]
    result = {"machine": machine(), "source": what, "frame": n, "repeat": a.repeat, "tiles": tiles, "take": a.take,
              "calibration": str(a.calibration) if a.calibration else None, "deflate": deflate_name(),
              "sizes": {c: stages[c]["sizes"] for c in cams}, "equal_per_frame": {c: stages[c]["equal"] for c in cams},
              "stages": rows, "stage_runs_s": {c: stages[c]["runs_s"] for c in cams},
              "throughput": t_rows, "cost_model": model, "outputs_compared": same, "threads": thr}
    tables = [("stages per camera-frame, median ms (range); first call baseline / current", table,
                   ["camera", "stage", "baseline_ms", "current_ms", "first_call_ms", "ratio"]),
                  ("finalize throughput", t_rows, ["code", "workers", "framesets", "camera_frames", "wall_s_each",
                                                   "median_s", "framesets_per_s", "speed-up", "peak_rss_total_MB",
                                                   "peak_rss_one_process_MB"]),
                  (f"fixed and per-frameset cost (from the two tiles), a {a.take}-frameset take", model,
                   list(model[0]) if model else []),
                  ("baseline output against current output", [same] if same else [], list(same)),
                  ("current per-frame work on threads, one process", thr, list(thr[0]) if thr else [])]
    emit(result, [t for t in tables if t[1]], a.json)


if __name__ == "__main__":
    main()
