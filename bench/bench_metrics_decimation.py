"""How long quadric decimation takes on TSDF meshes (docs/accuracy.md, "Metrics"): a room mesh
cut to growing boxes around its centre, each decimated by 50 % and 90 % under a time bound.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_metrics_decimation.py MESH.ply [--timeout 300]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

import _common  # noqa: F401 — puts the repository on sys.path

from geometry.mesh import Mesh
from process.metrics._io import load_mesh
from geometry.decimate import DecimationTimeout, decimate


def crop(mesh: Mesh, keep_triangles: int) -> Mesh:
    """The triangles nearest the mesh's centre (by centroid), ``keep_triangles`` of them."""
    c = mesh.vertices[mesh.triangles].mean(1)
    d = np.linalg.norm(c - np.median(c, 0), axis=1)
    sel = np.argsort(d)[:keep_triangles]
    T = mesh.triangles[sel]
    used, inv = np.unique(T, return_inverse=True)
    return Mesh(mesh.vertices[used], inv.reshape(-1, 3))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mesh")
    ap.add_argument("--sizes", default="100000,300000,1000000,all")
    ap.add_argument("--levels", default="50,90")
    ap.add_argument("--timeout", type=float, default=300.0)
    a = ap.parse_args()
    mesh = load_mesh(a.mesh)
    rows = []
    for s in a.sizes.split(","):
        m = mesh if s == "all" else crop(mesh, min(int(s), len(mesh.triangles)))
        for lv in map(float, a.levels.split(",")):
            t = time.perf_counter()
            try:
                d = decimate(m, lv, timeout_s=a.timeout)
                rows.append({"triangles": len(m.triangles), "reduction_pct": lv, "seconds": round(time.perf_counter() - t, 2),
                             "left": len(d.triangles)})
            except DecimationTimeout:
                rows.append({"triangles": len(m.triangles), "reduction_pct": lv, "seconds": None,
                             "timeout_s": a.timeout})
            print(json.dumps(rows[-1]), flush=True)


if __name__ == "__main__":
    main()
