"""Where finalize's time goes, per camera-frame and stage, and its throughput with 1 and 2
workers (docs/benchmarks.md, "Capture (issue 3)" → "Finalize").

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_finalize.py [--session DIR] [--repeat 5]
        [--tile 8] [--workers 1,2] [--calibration C] [--json FILE]

Without ``--session`` the source is the real Azure Kinect recording in
``../shared/data/real/azure_kinect/recording.mkv`` (one 720P capture, NFOV unbinned depth),
imported into a temporary session. ``--session`` takes any station session with a spool (a
``station-sim make`` output, a recording); it is only read.

Stages are those of ``capture.finalize._make_frame``, timed around the same calls with the
same parameters (finalize's PNG settings and register_depth arguments; the factory geometry,
or with ``--calibration`` that calibration's lenses and depth→colour), one thread
(``cv2.setNumThreads(1)``, as each finalize worker runs): read the spool files, decode the
MJPEG, undistort the colour, register the depth, encode the two PNGs, write them (temporary
name + rename, no fsync, as finalize does). Undistortion builds its remap tables on a lens's
first frame and caches them, so the first call is reported apart from the median of the rest.

Throughput: the first frameset's spool hard-linked ``--tile`` times into a fresh session (so
every run finalizes the same bytes ``--tile`` times over), then ``capture.finalize.finalize``
on it with each worker count, twice, the order alternated; framesets/s = framesets / wall time
of the whole call (pool start and finalize.json included).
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


def geometry(session, calibration: Path | None) -> dict:
    """What finalize registers and undistorts with: the factory's, or ``calibration``'s."""
    from capture.finalize_calibration import calibration_geometry, factory_geometry
    g = factory_geometry(session)
    return g if calibration is None else calibration_geometry(calibration, session, g)[0]


def stage_times(session_dir: Path, cam: str, n: int, repeat: int, out_dir: Path, calibration: Path | None) -> dict:
    """Per stage: first call and the median of ``repeat`` further calls (s), for one camera-frame."""
    from capture._io import _atomic_write_bytes
    from capture.finalize import DEFAULT_PNG, _REGISTER, _cv2_params
    from capture.register import register_depth, undistort_color
    from capture.session import open_session
    s = open_session(session_dir)
    g = geometry(s, calibration)[cam]
    params = {k: _cv2_params(v) for k, v in DEFAULT_PNG.items()}
    runs: dict[str, list[float]] = {k: [] for k in STAGES}
    sizes = {}
    for _ in range(repeat + 1):
        lap = now()
        color, depth = s.read_spool(cam, n)
        t = {"read spool": now() - lap}
        lap = now()
        img = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR) if isinstance(color, bytes) else color
        t["decode MJPEG"] = now() - lap
        lap = now()
        rgb = undistort_color(img, g.lens, g.undistort_to)
        t["undistort"] = now() - lap
        lap = now()
        reg = register_depth(depth, g.registration, g.K_optimal, g.size, **_REGISTER)
        t["register_depth"] = now() - lap
        lap = now()
        ok1, rgb_png = cv2.imencode(".png", rgb, params["rgb"])
        t["PNG encode rgb"] = now() - lap
        lap = now()
        ok2, depth_png = cv2.imencode(".png", reg, params["depth"])
        t["PNG encode depth"] = now() - lap
        assert ok1 and ok2
        lap = now()
        _atomic_write_bytes(out_dir / f"{cam}_rgb.png", rgb_png.tobytes(), fsync=False)
        _atomic_write_bytes(out_dir / f"{cam}_depth.png", depth_png.tobytes(), fsync=False)
        t["write 2 files"] = now() - lap
        for k in STAGES:
            runs[k].append(t[k])
        sizes = {"color_px": [img.shape[1], img.shape[0]], "depth_px": [depth.shape[1], depth.shape[0]],
                 "rgb_png_MB": rgb_png.size / 1e6, "depth_png_MB": depth_png.size / 1e6}
    rows = [{"camera": cam, "stage": k, "first_s": runs[k][0], "median_s": median(runs[k][1:]),
             "min_s": min(runs[k][1:]), "max_s": max(runs[k][1:])} for k in STAGES]
    total = [sum(runs[k][i] for k in STAGES) for i in range(repeat + 1)]
    rows.append({"camera": cam, "stage": "sum", "first_s": total[0], "median_s": median(total[1:]),
                 "min_s": min(total[1:]), "max_s": max(total[1:])})
    return {"rows": rows, "runs_s": runs, **sizes}


def tiled_session(source: Path, dest: Path, copies: int) -> int:
    """A session whose journal repeats the source's first frameset ``copies`` times, its spool
    files hard-linked (5 fps apart, the source's own cameras); returns the camera-frames."""
    from capture.session import open_session
    s = open_session(source)
    first = s.journal()[0]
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
    lines, frames = [], 0
    for i in range(copies):
        rec = json.loads(json.dumps(first))
        rec["index"] = i + 1
        for cam, c in rec["cameras"].items():
            for kind, rel in list(c["files"].items()):
                new = Path(rel).with_name(Path(rel).name.replace(f"{first['index']}_", f"{i + 1}_", 1))
                (dest / new).parent.mkdir(parents=True, exist_ok=True)
                os.link(source / rel, dest / new)
                c["files"][kind] = new.as_posix()
            for key in ("color_timestamp_usec", "depth_timestamp_usec"):
                if c.get(key) is not None:
                    c[key] += 200_000 * i
            frames += 1
        lines.append(json.dumps(rec, separators=(",", ":")))
    (dest / "frames.jsonl").write_text("\n".join(lines) + "\n")
    manifest = json.loads((dest / "session.json").read_text())
    manifest["state"] = "recorded"
    (dest / "session.json").write_text(json.dumps(manifest, indent=2))
    return frames


def throughput(source: Path, work: Path, copies: int, workers: list[int], calibration: Path | None) -> list[dict]:
    from capture.finalize import finalize
    rows = {w: [] for w in workers}
    order = workers + workers[::-1]
    for k, w in enumerate(order):
        d = work / f"tiled_{k}"
        camera_frames = tiled_session(source, d, copies)
        t = now()
        r = finalize(d, workers=w, progress=False, calibration=calibration)
        wall = now() - t
        assert r.finalized and r.written == camera_frames, r
        rows[w].append(wall)
        shutil.rmtree(d)
    return [{"workers": w, "framesets": copies, "camera_frames": camera_frames, "wall_s_each": [round(x, 2) for x in rows[w]],
             "median_s": median(rows[w]), "framesets_per_s": copies / median(rows[w]),
             "ratio_vs_first": median(rows[workers[0]]) / median(rows[w])} for w in workers]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--session", type=Path, default=None, help="a session with a spool (default: the real MKV, imported)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--tile", type=int, default=8)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--cameras", default=None, help="comma list for the stage split (default: every camera)")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="register and undistort with this calibration.json (as finalize --calibration)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    cv2.setNumThreads(1)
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
        t_rows = throughput(Path(source), tmp, a.tile, [int(w) for w in a.workers.split(",")], a.calibration)
    rows = [r for c in cams for r in stages[c]["rows"]]
    result = {"machine": machine(), "source": what, "frame": n, "repeat": a.repeat,
              "calibration": str(a.calibration) if a.calibration else None,
              "sizes": {c: {k: v for k, v in stages[c].items() if k not in ("rows", "runs_s")} for c in cams},
              "stages": rows, "stage_runs_s": {c: stages[c]["runs_s"] for c in cams}, "throughput": t_rows}
    emit(result, [("stages per camera-frame (s)", rows, ["camera", "stage", "first_s", "median_s", "min_s", "max_s"]),
                  ("finalize throughput", t_rows, ["workers", "framesets", "camera_frames", "wall_s_each", "median_s",
                                                   "framesets_per_s", "ratio_vs_first"])], a.json)


if __name__ == "__main__":
    main()
