"""Alignment against the simulator's known mesh←room similarity: session corners from depth,
PnP, both or rays, with and without ICP, mesh tags from the true file or found on the mesh,
frames per camera (figures for docs/accuracy.md).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/accuracy_align.py SIM_SESSION [--calibration CAL] [--json OUT]

SIM_SESSION is a ``station-sim make`` capture session (it has ground_truth/). Without
``--calibration`` a copy re-finalized with the true lenses, registration and poses is aligned,
so only the alignment is measured; with one (e.g. the demo's rig calibration, world = cam0,
on a session finalized with it) the errors are end to end.
"""
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import truth_registered  # noqa: E402

from align.apriltag import AlignConfig, align_session, write_alignment  # noqa: E402
from align.similarity import AlignError  # noqa: E402
from sim.truth import alignment_errors, truth_calibration  # noqa: E402


def run(session: Path, calibration, out: Path, *, corners: str, icp: bool, tags: bool, frames: int) -> dict:
    cfg = AlignConfig(corners=corners, tag_size_m=None if corners == "depth" else 0.3, icp=icp, frames=frames)
    t = time.perf_counter()
    row = {"corners": corners, "icp": icp, "mesh_tags": "file" if tags else "found", "frames": frames}
    try:
        res = align_session(session, session / "photogrammetry" / "lab" / "lab.obj", calibration,
                            tags_file=session / "ground_truth" / "tags.json" if tags else None, config=cfg)
    except AlignError as e:
        return {**row, "error": str(e)}
    elapsed = time.perf_counter() - t
    w = write_alignment(res, out, session_path=session, mesh_path=session / "photogrammetry" / "lab" / "lab.obj",
                        calibration=calibration, overlays=False)
    e = alignment_errors(w["align"], session, calibration)
    return {**row, **e, "time_s": elapsed, "tags_used": len(res.inliers),
            "icp_accepted": None if res.icp is None else res.icp.accepted, "timing_s": res.timing_s}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("session", type=Path)
    p.add_argument("--calibration", default=None)
    p.add_argument("--json", default=None)
    p.add_argument("--out", default="/tmp/alignbench")
    a = p.parse_args()
    session, tmp = a.session, None
    if a.calibration:
        cal = json.loads(Path(a.calibration).read_text())
    else:
        tmp = tempfile.TemporaryDirectory(prefix="align_truth_")
        session, _ = truth_registered(a.session, Path(tmp.name))
        cal = truth_calibration(a.session)
    rows = []
    cases = [(c, i, True, 8) for c in ("depth", "pnp", "both", "rays") for i in (False, True)]
    cases += [("rays", False, False, 8), ("rays", False, True, 1), ("both", False, True, 1)]
    for corners, icp, tags, frames in cases:
        r = run(session, cal, Path(a.out) / f"{corners}_{icp}_{tags}_{frames}", corners=corners, icp=icp,
                tags=tags, frames=frames)
        rows.append(r)
        if "error" in r:
            print(f"{corners:5s} icp={icp!s:5s} tags={r['mesh_tags']:5s} frames={frames}: {r['error']}", flush=True)
        else:
            print(f"{corners:5s} icp={icp!s:5s} tags={r['mesh_tags']:5s} frames={frames}: rot {r['rotation_deg']:.4f}° "
                  f"centre {r['translation_mm']:.2f} mm scale {r['scale_pct']:+.4f} % tags {r['tags_used']} "
                  f"icp kept {r['icp_accepted']} {r['time_s']:.1f} s {r['timing_s']}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
