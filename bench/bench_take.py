"""A 60-second take's budget (issue 15): finalize and each output × preset, in core-seconds per
frameset on this machine, the wall time of a 1800-frameset take here (measured through
``station-process run --scheduler`` on a Dask LocalCluster of 2 workers), and a projection to 8
and 32 workers (docs/benchmarks.md, "A take's budget").

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_take.py SESSION [--frames 1,2]
        [--presets fast,default,best] [--outputs ptcl,mesh,splat-init] [--no-cluster] [--only finalize]
        [--take-framesets 1800] [--json FILE]

SESSION: a finalized 4-camera station session (the demo's ``demo_out/lab_capture``), only read;
the outputs go to a temporary folder.

- **core-s / frameset**: CPU seconds (this process and its children: the mesh's child
  interpreter) of ``process.run.run`` making one output of one frameset with ``workers=1`` in
  this process, on the first ``--serial-frames`` of ``--frames`` (median). ``views`` is made once per take, so its
  row is per take. **finalize**: ``capture.finalize.finalize(workers=1)`` of a copy of the
  session holding ``--frames`` (spool hard-linked), per frameset, with the session's own
  calibration — what the capture code does today.
- **take wall here**: ``run(…, scheduler=LocalCluster(2 workers, 1 thread each))`` of all
  ``--frames`` for that output and preset, the frames' wall time scaled to ``--take-framesets``
  (start-up of the cluster and the workers' imports not counted). Finalize: ``finalize(workers=2)``, scaled the same way.
  Pairs in ``--cluster-skip`` (default the 5 mm mesh, minutes a frameset here) are not run on
  the cluster: their take wall is their core-seconds over 2 workers at the mean efficiency of
  the rows measured (marked ``derived``).
- **projection, N workers**: ``take-framesets × core-s / N`` — N dedicated cores, one worker
  each, no scaling loss; a projection, not a measurement (the measured 2-worker efficiency is
  printed beside it: serial core-seconds over 2 × cluster wall).

Every number here moves with the load of this shared machine; the 1-min load is printed.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine, registered_copy  # noqa: E402
from bench_mesh import subset_session  # noqa: E402


def cpu_s() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def fmt_h(seconds: float) -> str:
    h, rest = divmod(int(round(seconds)), 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}"


def finalize_rows(session: Path, frames: list[int], tmp: Path, cluster: bool) -> dict:
    doc = json.loads((session / "session.json").read_text())
    cal_path = Path(doc["calibration"]["path"]) if doc.get("calibration", {}).get("path") else None
    if cal_path is None or not cal_path.is_file():
        raise SystemExit(f"{session}: session.json names no readable calibration to finalize with")
    cal = json.loads(cal_path.read_text())
    out = {}
    for workers in ([1, 2] if cluster else [1]):
        sub = subset_session(session, frames, tmp / f"fin_sub_{workers}")
        c, t = cpu_s(), time.perf_counter()
        # hard-links the spool (milliseconds) and finalizes: what the capture code does today
        registered_copy(sub, tmp / f"fin_reg_{workers}", cal, workers=workers)
        out[workers] = {"wall_s": time.perf_counter() - t, "cpu_s": cpu_s() - c}
    return out


def _warm() -> None:
    import cv2  # noqa: F401
    import open3d  # noqa: F401
    import scipy.spatial  # noqa: F401
    import process.ptcl  # noqa: F401
    import process.splat  # noqa: F401
    import process.tsdf  # noqa: F401


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("--frames", default="1,2", help="consecutive frames measured (default 1,2)")
    ap.add_argument("--serial-frames", type=int, default=1, help="of --frames, how many are timed serially (default 1)")
    ap.add_argument("--presets", default="fast,default,best")
    ap.add_argument("--outputs", default="ptcl,mesh,splat-init")
    ap.add_argument("--no-cluster", action="store_true", help="serial core-seconds only (no LocalCluster)")
    ap.add_argument("--skip", default="", help="output:preset pairs not measured at all (e.g. mesh:best, which "
                                                "bench/bench_mesh.py measures)")
    ap.add_argument("--cluster-skip", default="mesh:best",
                    help="output:preset pairs not run on the cluster (their take wall is derived from their "
                         "core-seconds and the mean 2-worker efficiency of the measured rows); '' for none")
    ap.add_argument("--only", choices=("finalize", "process"), default=None)
    ap.add_argument("--take-framesets", type=int, default=1800, help="60 s at 30 fps")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from process.run import preset, run
    from process.scene import open_scene
    frames = [int(x) for x in a.frames.split(",") if x.strip()]
    presets = [p.strip() for p in a.presets.split(",") if p.strip()]
    outputs = [o.strip() for o in a.outputs.split(",") if o.strip()]
    n_take = a.take_framesets
    skip = {x.strip() for x in a.cluster_skip.split(",") if x.strip()}
    skipped = {x.strip() for x in a.skip.split(",") if x.strip()}
    rows = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-take-") as tmp:
        tmp = Path(tmp)
        if a.only != "process":
            f = finalize_rows(a.session, frames, tmp, not a.no_cluster)
            core = f[1]["cpu_s"] / len(frames)
            row = {"stage": "finalize", "preset": "(capture)", "core_s_per_frameset": core,
                   "wall_s_per_frameset_1w": f[1]["wall_s"] / len(frames)}
            if 2 in f:
                row |= {"take_wall_here_s": f[2]["wall_s"] / len(frames) * n_take,
                        "efficiency_2w": f[1]["cpu_s"] / (2 * f[2]["wall_s"])}
            rows.append(row)
            print(row, flush=True)
        if a.only != "finalize":
            scene = open_scene(a.session)
            client = cluster = None
            if not a.no_cluster:
                from distributed import Client, LocalCluster
                cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
                client = Client(cluster)
                client.run(_warm)        # imports in each worker, once: a take's cost, not a frameset's
            try:
                c, t = cpu_s(), time.perf_counter()
                run(scene, frames[:1], ["views"], tmp / "views", preset("default"), workers=1, progress=False)
                rows.append({"stage": "views", "preset": "(once per take)", "core_s_per_take": cpu_s() - c,
                             "wall_s_per_take": time.perf_counter() - t})
                for p in presets:
                    for o in outputs:
                        if f"{o}:{p}" in skipped:
                            continue
                        per = []
                        for n in frames[:a.serial_frames]:
                            c, t = cpu_s(), time.perf_counter()
                            rep = run(scene, [n], [o], tmp / f"serial_{p}_{o}_{n}", preset(p), workers=1, progress=False)
                            if rep.errors:
                                raise SystemExit(f"{o} {p} frame {n}: {rep.errors}")
                            per.append((cpu_s() - c, time.perf_counter() - t))
                        core = sorted(x[0] for x in per)[len(per) // 2]
                        row = {"stage": o, "preset": p, "core_s_per_frameset": core,
                               "wall_s_per_frameset_1w": sorted(x[1] for x in per)[len(per) // 2]}
                        if client is not None and f"{o}:{p}" not in skip:
                            t = time.perf_counter()
                            rep = run(scene, frames, [o], tmp / f"cluster_{p}_{o}", preset(p), scheduler=client,
                                      progress=False)
                            wall = time.perf_counter() - t
                            if rep.errors:
                                raise SystemExit(f"{o} {p} on the cluster: {rep.errors}")
                            row |= {"take_wall_here_s": wall / len(frames) * n_take,
                                    "efficiency_2w": core * len(frames) / (2 * wall)}
                        rows.append(row)
                        print(row, flush=True)
            finally:
                if client is not None:
                    client.close()
                    cluster.close()
    measured = [r["efficiency_2w"] for r in rows if "efficiency_2w" in r and r["stage"] != "finalize"]
    for row in rows:
        if "core_s_per_frameset" in row and "take_wall_here_s" not in row and measured and row["stage"] != "finalize":
            eff = sum(measured) / len(measured)
            row |= {"take_wall_here_s": row["core_s_per_frameset"] * n_take / (2 * eff), "efficiency_2w": eff,
                    "derived": True}
    for row in rows:
        core = row.get("core_s_per_frameset")
        if core is not None:
            row["take_core_h"] = core * n_take / 3600
            for n in (8, 32):
                row[f"projected_{n}w"] = fmt_h(core * n_take / n)
        if "take_wall_here_s" in row:
            row["take_wall_here"] = fmt_h(row["take_wall_here_s"])
    command = "OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_take.py " + " ".join(sys.argv[1:])
    result = {"machine": machine(), "command": command, "session": str(a.session), "frames": frames,
              "take_framesets": n_take, "rows": rows, "elapsed_s": time.perf_counter() - t_all}
    emit(result, [(f"a {n_take}-frameset take", rows,
                   ["stage", "preset", "core_s_per_frameset", "take_core_h", "take_wall_here", "efficiency_2w",
                    "derived", "projected_8w", "projected_32w", "core_s_per_take"])], a.json)
    print(f"\ncommand: {command}")


if __name__ == "__main__":
    main()
