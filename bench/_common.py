"""Small helpers shared by the benchmark scripts: timing, machine description, output."""
from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run as `python bench/x.py` from anywhere
    sys.path.insert(0, str(ROOT))


def now() -> float:
    return time.perf_counter()


def median(xs) -> float:
    return float(statistics.median(xs))


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict:
    import cv2
    import numpy as np
    try:
        import open3d
        o3d_version = open3d.__version__
    except Exception:          # pragma: no cover - open3d is a dependency
        o3d_version = None
    return {
        "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "nproc": os.cpu_count(), "cpu": cpu_model(), "python": platform.python_version(),
        "numpy": np.__version__, "opencv": cv2.__version__, "open3d": o3d_version,
        "cv2_threads": cv2.getNumThreads(), "loadavg_1m": round(os.getloadavg()[0], 2),
    }


def md_table(rows: list[dict], columns: list[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"
        return "" if v is None else str(v)
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(c)) for c in columns) + " |")
    return "\n".join(lines)


def emit(result: dict, tables: list[tuple[str, list[dict], list[str]]], json_path: str | None) -> None:
    """Print the markdown tables and the JSON; also write the JSON to ``json_path``."""
    m = result.get("machine", {})
    print(f"machine: {m.get('nproc')} cores, {m.get('cpu')}, load {m.get('loadavg_1m')}, "
          f"{m.get('date_utc')}")
    for title, rows, cols in tables:
        print(f"\n### {title}\n")
        print(md_table(rows, cols))
    text = json.dumps(result, indent=1)
    print("\n```json\n" + text + "\n```")
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(text + "\n")


def registered_copy(session: Path, work: Path, calibration_doc: dict, *, workers: int | None = None,
                    progress: bool = False) -> tuple[Path, Path]:
    """A copy of the station session ``session`` under ``work``, finalized with
    ``calibration_doc``; returns (the copy, its calibration.json). The spool is hard-linked,
    session.json and the journal copied, ``ground_truth/`` and ``photogrammetry/`` linked, so
    the source is only read.

    Why: the simulator finalizes with the units' factory calibration, which is off by the
    factory error (issue 13), so a bench that judges a later stage alone against the truth
    must first register the depth with the true calibration, as ``tests/conftest.py``'s
    ``sim_capture`` does."""
    import json
    from capture.finalize import finalize
    session, work = Path(session), Path(work)
    dest = work / session.name
    dest.mkdir(parents=True)
    (dest / "session.json").write_bytes((session / "session.json").read_bytes())
    journal = (session / "frames.jsonl").read_bytes()
    (dest / "frames.jsonl").write_bytes(journal)
    cams = set()
    for line in journal.decode().splitlines():
        if not line.strip():
            continue
        for cam, c in json.loads(line).get("cameras", {}).items():
            cams.add(cam)
            for rel in (c.get("files") or {}).values():
                (dest / rel).parent.mkdir(parents=True, exist_ok=True)
                os.link(session / rel, dest / rel)
    for cam in cams:
        for sub in ("rgb", "trans_depth"):
            (dest / "rgbd" / cam / sub).mkdir(parents=True, exist_ok=True)
    for name in ("ground_truth", "photogrammetry"):
        if (session / name).exists():
            (dest / name).symlink_to((session / name).resolve(), target_is_directory=True)
    cal = work / "calibration.json"
    cal.write_text(json.dumps(calibration_doc))
    r = finalize(dest, calibration=cal, workers=workers, progress=progress)
    if not r.finalized:
        raise RuntimeError(f"{dest}: finalizing with {cal} left {len(r.missing)} camera-frames missing: {r.missing[:3]}")
    return dest, cal


def truth_registered(session: Path, work: Path, *, workers: int | None = None) -> tuple[Path, Path]:
    """:func:`registered_copy` of a ``station-sim make`` session with its true calibration."""
    from sim.truth import truth_calibration
    return registered_copy(session, work, truth_calibration(session), workers=workers)
