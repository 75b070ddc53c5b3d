"""The recorder's drops with and without the live 3D preview (``record --preview-port``), and
how long the viewer takes to load a frame.

    .venv/bin/python bench/bench_preview.py [--source SESSION] [--seconds 20] [--repeat 1]
    .venv/bin/python bench/bench_preview.py --viewer-frames PATH… [--kinds ptcl,mesh,splat]

Records SECONDS through the sim rig (real-size frames replayed in real time, as
``bench_record.py``) twice per repeat: plainly, then with ``--preview-port``, while a websocket
client in this process (not the recorder's) connects to the preview as a browser would and
drains what it is sent. Reports per run the framesets, those the writer could not take
(``dropped_by_host``, goal 0), incomplete framesets, and for the preview the framesets drawn,
the median time to make one cloud and the bytes the client received. Recordings are deleted.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Drain:
    """A viser client that only receives (connects once the port listens)."""

    def __init__(self, port: int):
        self.port, self.bytes, self.messages = port, 0, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()

    async def _run(self) -> None:
        import viser
        import websockets
        while not self._stop.is_set():
            try:
                async with websockets.connect(f"ws://127.0.0.1:{self.port}",
                                              subprotocols=[f"viser-v{viser.__version__}"],
                                              max_size=None) as ws:
                    while not self._stop.is_set():
                        try:
                            msg = await asyncio.wait_for(ws.recv(), 0.2)
                        except asyncio.TimeoutError:
                            continue
                        self.bytes += len(msg)
                        self.messages += 1
            except (OSError, websockets.exceptions.WebSocketException):
                await asyncio.sleep(0.1)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def record_once(source: Path, seconds: float, preview: bool, calibration: Path | None, client: bool = True) -> dict:
    out = Path(tempfile.mkdtemp())
    cmd = [sys.executable, "-m", "capture", "record", "--rig", "sim", "--source", str(source),
           "--session", str(out / "rec"), "--seconds", str(seconds), "--quiet"]
    drain = None
    if preview:
        port = _free_port()
        cmd += ["--preview-port", str(port)]
        if calibration is not None:
            cmd += ["--preview-calibration", str(calibration)]
        drain = Drain(port) if client else None
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    finally:
        if drain is not None:
            drain.stop()
    if r.returncode != 0:
        sys.exit(f"record failed ({r.returncode}): {r.stderr.strip()[-600:]}")
    rep = json.loads(r.stdout[r.stdout.index("{"): r.stdout.rindex("}") + 1])
    journal = [json.loads(line) for line in (out / "rec" / "frames.jsonl").read_text().splitlines()]
    shutil.rmtree(out)
    bad = [j["index"] for j in journal if j["status"] != "complete"]
    res = {"preview": preview, "framesets": rep["framesets"], "dropped_by_host": rep["dropped_by_host"],
           "incomplete_at": [bad[0], bad[-1]] if bad else None,
           "incomplete": sum(1 for j in journal if j["status"] != "complete"), "spool_mb_per_s": rep["spool_mb_per_s"]}
    if preview:
        res |= {"preview_sent": rep["preview"]["sent"], "preview_median_make_ms": rep["preview"]["median_make_ms"],
                "preview_skipped_busy": rep["preview"]["skipped_busy"], "preview_errors": rep["preview"]["errors"],
                "client_mb": round(drain.bytes / 1e6, 1) if drain else None,
                "client_messages": drain.messages if drain else None}
    return res


def viewer_frames(paths: list[str], kinds: list[str], budget: int, images: bool = True) -> dict:
    """Per kind, the time ``station-view`` takes to read a frame from disk and cut it to the
    budget (what the prefetch threads do while a frame plays), each frame once."""
    sys.path.insert(0, str(ROOT))
    from gui.viewer.frames import load_frame
    from gui.viewer.sources import open_target
    t = open_target(paths)
    out = {}
    for kind in kinds:
        if kind not in t.kinds:
            continue
        times, sizes = [], []
        for n in t.frames:
            t0 = time.perf_counter()
            c = load_frame(t, n, kind, budget, images)
            if kind in c.missing:
                continue
            times.append(time.perf_counter() - t0)
            sizes.append(c.total_points)
        if times:
            out[kind] = {"frames": len(times), "median_load_ms": round(1e3 * sorted(times)[len(times) // 2]),
                         "max_load_ms": round(1e3 * max(times)), "on_disk": max(sizes), "budget": budget,
                         "source": t.kinds[kind], "camera_images": images}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", type=Path, default=ROOT / "demo_out" / "lab_capture",
                   help="session to replay (default: the demo's; made with `make demo`)")
    p.add_argument("--calibration", type=Path, default=None,
                   help="calibration.json placing the preview's cameras (default: the source's poses)")
    p.add_argument("--seconds", type=float, default=20)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--no-client", action="store_true", help="no websocket client on the preview")
    p.add_argument("--viewer-frames", nargs="+", default=None, metavar="PATH",
                   help="instead: time the viewer's frame loads on these paths (as station-view takes them)")
    p.add_argument("--kinds", default="ptcl,mesh,splat")
    p.add_argument("--budget", type=int, default=200_000)
    p.add_argument("--no-images", action="store_true", help="--viewer-frames: without the cameras' images")
    a = p.parse_args()
    if a.viewer_frames:
        print(json.dumps(viewer_frames(a.viewer_frames, a.kinds.split(","), a.budget, not a.no_images), indent=1))
        return 0
    if not (a.source / "session.json").exists():
        sys.exit(f"{a.source}: no session there (run `make demo` first or pass --source)")
    runs = []
    for _ in range(a.repeat):
        for preview in (False, True):
            runs.append(record_once(a.source, a.seconds, preview, a.calibration, client=not a.no_client))
            print(json.dumps(runs[-1]), flush=True)
    print(json.dumps({"seconds": a.seconds, "source": str(a.source), "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
