"""``station-view`` in a real browser: headless Chromium (Debian's ``chromium``; ``make
browser`` installs it) renders viser's WebGL through SwiftShader, and the screenshot must show
the session's cloud where the camera sees it, and the next frame's once the timeline advances.

The session is drawn by the test itself, so the picture to expect is known: two cameras, each
seeing a wall 2 m away. cam0's colour image is split down the middle, left and right halves in
two colours that change from frame to frame; looking through cam0, the left of the screen must
show the left colour and the right the right one. Frame 3 has cam1's files removed: the viewer
says it is missing and still draws cam0's part.

Chromium is run with ``--virtual-time-budget``: headless Chromium then runs the page's timers on
virtual time and takes the screenshot once that much virtual time has passed, which gives
viser's websocket client time to connect, receive the scene and draw it; 15 s of virtual time
takes a few seconds of wall time here. On a loaded machine the budget can run out before the
scene has arrived (seen: a blank canvas at a load average of 8 on 2 cores), so a picture that
does not show the frame yet is taken again with twice the budget, up to 60 s; what is asserted
is always the last picture.
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
if CHROMIUM is None:
    pytest.skip("no chromium on PATH: the browser test needs Debian's chromium "
                "(`make browser`, or: apt-get install -y chromium)", allow_module_level=True)

#: (left, right) BGR colours of cam0's image per frame.
COLOURS = {1: ((0, 0, 255), (255, 0, 0)),      # red | blue
           2: ((255, 0, 0), (0, 200, 0)),      # blue | green
           3: ((0, 200, 0), (0, 0, 255))}      # green | red
WALL_MM = 2000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def walls(tmp_path_factory):
    from conftest import build_session
    made = build_session(tmp_path_factory.mktemp("view"), name="walls", station=False, n_cameras=2,
                         frame_numbers=(1, 2, 3), size_px=(64, 48))
    root = made.path
    for n, (left, right) in COLOURS.items():
        img = np.zeros((48, 64, 3), np.uint8)
        img[:, :32] = left
        img[:, 32:] = right
        assert cv2.imwrite(str(root / "rgbd" / "cam0" / "rgb" / f"{n}.png"), img)
        assert cv2.imwrite(str(root / "rgbd" / "cam1" / "rgb" / f"{n}.png"), np.full((48, 64, 3), 128, np.uint8))
        for cam in made.camera_names:
            assert cv2.imwrite(str(root / "rgbd" / cam / "trans_depth" / f"{n}_depth.png"),
                               np.full((48, 64), WALL_MM, np.uint16))
    (root / "rgbd" / "cam1" / "rgb" / "3.png").unlink()
    (root / "rgbd" / "cam1" / "trans_depth" / "3_depth.png").unlink()
    return made


def screenshot(url: str, out: Path, budget_ms: int = 15000) -> np.ndarray:
    """The page as headless Chromium draws it (BGR)."""
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--window-size=1280,800", f"--virtual-time-budget={budget_ms}", "--hide-scrollbars",
           f"--user-data-dir={out.parent / 'chromium-profile'}", f"--screenshot={out}", url]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    img = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert img is not None, f"chromium wrote no screenshot to {out}"
    return img


def regions(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right of the screen's middle, clear of the GUI panel (its right third) and of
    the wall's edges: through cam0 the wall fills its field of view."""
    h, w = img.shape[:2]
    return (img[h // 4: 3 * h // 4, w // 8: w // 2 - w // 16],
            img[h // 4: 3 * h // 4, w // 2 + w // 16: 5 * w // 8])


def shot_of_frame(url: str, out: Path, n: int) -> np.ndarray:
    """A screenshot once it shows frame ``n``'s colours on both halves (or the last try's)."""
    for budget_ms in (15000, 30000, 60000):
        img = screenshot(url, out, budget_ms)
        left, right = regions(img)
        if share(left, COLOURS[n][0]) > 0.6 and share(right, COLOURS[n][1]) > 0.6:
            break
    return img


def share(img: np.ndarray, bgr, margin: int = 80) -> float:
    """Fraction of ``img``'s pixels whose strongest channel is that of the pure colour ``bgr``,
    ahead of the others by ``margin``. By hue, not by value: viser fades a replaced cloud in, so
    a screenshot may catch it part-blended with the white background (255, 97, 97 for blue)."""
    c = int(np.argmax(bgr))
    px = img.astype(int)
    others = np.delete(px, c, axis=2).max(axis=2)
    return float(np.mean(px[:, :, c] - others > margin))


class ViewerProcess:
    """station-view in a subprocess with its stdin control (``--control stdin``)."""

    def __init__(self, args: list[str]):
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.p = subprocess.Popen([sys.executable, "-m", "gui.viewer", *args, "--control", "stdin"], cwd=REPO,
                                  env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)

    def expect(self, prefix: str, timeout_s: float = 60.0) -> str:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            line = self.p.stdout.readline()
            if not line:
                raise AssertionError(f"station-view ended (rc {self.p.wait()}): {self.p.stderr.read()[-2000:]}")
            if line.startswith(prefix):
                return line.strip()
        raise AssertionError(f"no {prefix!r} line from station-view in {timeout_s} s")

    def send(self, command: str) -> str:
        self.p.stdin.write(command + "\n")
        self.p.stdin.flush()
        return self.expect("shown")

    def close(self) -> None:
        if self.p.poll() is None:
            try:
                self.p.stdin.write("quit\n")
                self.p.stdin.flush()
                self.p.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.p.kill()
                self.p.wait()
        for f in (self.p.stdin, self.p.stdout, self.p.stderr):
            f.close()


def test_browser_shows_the_cloud_where_the_camera_sees_it_and_the_timeline_advances(walls, tmp_path):
    port = free_port()
    v = ViewerProcess([str(walls.path), "--port", str(port), "--look-through", "cam0"])
    try:
        v.expect("station-view: http")
        assert v.expect("shown") == "shown 1"
        url = f"http://127.0.0.1:{port}/"
        shots = {1: shot_of_frame(url, tmp_path / "frame1.png", 1)}
        assert v.send("frame 2") == "shown 2"
        shots[2] = shot_of_frame(url, tmp_path / "frame2.png", 2)
        # Frame 3 lacks cam1's files: said so, and cam0's wall is still drawn.
        assert v.send("step") == "shown 3 missing cam1"
        shots[3] = shot_of_frame(url, tmp_path / "frame3.png", 3)
    finally:
        v.close()
    for n, img in shots.items():
        left, right = regions(img)
        (lc, rc), others = COLOURS[n], [c for k, cs in COLOURS.items() if k != n for c in cs]
        assert share(left, lc) > 0.6, f"frame {n}: the left of the view is not cam0's left colour {lc}"
        assert share(right, rc) > 0.6, f"frame {n}: the right of the view is not cam0's right colour {rc}"
        assert share(left, rc) < 0.05 and share(right, lc) < 0.05, f"frame {n}: the halves are swapped or mixed"
        for c in set(others) - {lc, rc}:
            assert share(np.hstack([left, right]), c) < 0.02, f"frame {n}: colour {c} of another frame is still drawn"
