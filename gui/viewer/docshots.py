"""Screenshots of ``station-view`` for the documentation: the viewer started on a free port,
drawn by headless Chromium (SwiftShader WebGL), saved as PNG.

    python -m gui.viewer.docshots OUT.png [--wait-ms 15000] -- PATH … [station-view options]
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from .launch import ViewerProcess


def screenshot(url: str, out: Path, *, wait_ms: int = 15000, size_px: tuple[int, int] = (1280, 800)) -> Path:
    """``url`` as headless Chromium draws it once ``wait_ms`` of virtual time has passed."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise OSError("no chromium on PATH (make browser, or: apt-get install -y chromium)")
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([chromium, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                        f"--window-size={size_px[0]},{size_px[1]}", f"--virtual-time-budget={wait_ms}",
                        "--hide-scrollbars", f"--user-data-dir={profile}", f"--screenshot={out}", url],
                       check=True, capture_output=True, timeout=300)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        print(__doc__, file=sys.stderr)
        return 2
    i = argv.index("--")
    p = argparse.ArgumentParser(prog="python -m gui.viewer.docshots")
    p.add_argument("out", type=Path)
    p.add_argument("--wait-ms", type=int, default=15000)
    a = p.parse_args(argv[:i])
    v = ViewerProcess([], extra=argv[i + 1:])
    try:
        v.ready.wait(timeout=300)
        if v.url is None:
            print(f"station-view did not start: {v.error}", file=sys.stderr)
            return 2
        a.out.parent.mkdir(parents=True, exist_ok=True)
        screenshot(v.url, a.out, wait_ms=a.wait_ms)
    finally:
        v.stop()
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
