"""Quadric error decimation (Open3D's ``simplify_quadric_decimation``), optionally bounded in
time: decimating a large flat TSDF mesh can take minutes (facts.md), so with ``timeout_s`` it
runs in a spawned child that is stopped when it runs out. Decimated meshes lose their UVs and
colours."""
from __future__ import annotations

import multiprocessing as mp

import numpy as np

from .mesh import Mesh

__all__ = ["DecimationTimeout", "decimate"]


class DecimationTimeout(TimeoutError):
    """Decimating took longer than its bound."""


def _decimate_arrays(vertices: np.ndarray, triangles: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles.astype(np.int32)))
    d = m.simplify_quadric_decimation(target_number_of_triangles=int(target))
    d.remove_unreferenced_vertices()
    return np.asarray(d.vertices, np.float64), np.asarray(d.triangles, np.int64)


def _child(conn, vertices, triangles, target):
    try:
        conn.send(("ok", _decimate_arrays(vertices, triangles, target)))
    except Exception as e:  # noqa: BLE001 — reported to the parent, which raises it
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        conn.close()


def decimate(mesh: Mesh, reduction_pct: float, *, timeout_s: float | None = None) -> Mesh:
    """``mesh`` with ``reduction_pct`` % of its triangles removed by quadric decimation (the
    mesh itself at 0 %).

    With ``timeout_s`` it runs in a child process (spawned) that is stopped after that many
    seconds, raising :class:`DecimationTimeout`; without, in this process."""
    if not 0 <= reduction_pct < 100:
        raise ValueError(f"decimation {reduction_pct} %: must be in [0, 100)")
    target = max(1, int(round(len(mesh.triangles) * (1 - reduction_pct / 100.0))))
    if reduction_pct == 0 or target >= len(mesh.triangles):
        return mesh
    if timeout_s is None:
        return Mesh(*_decimate_arrays(mesh.vertices, mesh.triangles, target))
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child, mesh.vertices, mesh.triangles, target), daemon=True)
    proc.start()
    child.close()
    try:
        if not parent.poll(timeout_s):
            raise DecimationTimeout(f"decimating {len(mesh.triangles)} triangles by {reduction_pct:g} % took over "
                                    f"{timeout_s:g} s")
        status, payload = parent.recv()
    except EOFError:
        raise RuntimeError(f"decimation child died (exit {proc.exitcode})") from None
    finally:
        if proc.is_alive():
            proc.terminate()
        proc.join(5)
        parent.close()
    if status != "ok":
        raise RuntimeError(f"decimation failed: {payload}")
    return Mesh(*payload)
