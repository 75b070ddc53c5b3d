"""``station-view`` started from the GUI: a child process on a free port, so a slow frame load
or a crash in the viewer never freezes the operator's window."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

__all__ = ["ViewerProcess", "free_port"]

_ROOT = Path(__file__).resolve().parents[2]


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class ViewerProcess:
    """``station-view PATHS --port P`` as a child. :attr:`url` is set once it serves (its first
    line says so); :attr:`error` holds its last stderr line when it ends without serving."""

    def __init__(self, paths: list[str | os.PathLike], *, port: int | None = None, host: str = "127.0.0.1",
                 extra: list[str] | None = None):
        self.port = port or free_port(host)
        self.url: str | None = None
        self.error: str | None = None
        self.ready = threading.Event()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        self.proc = subprocess.Popen([sys.executable, "-m", "gui.viewer", *map(str, paths), "--port", str(self.port),
                                      "--host", host, *(extra or [])], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, env=env)
        threading.Thread(target=self._watch, name="viewer-watch", daemon=True).start()

    def _watch(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("station-view: http"):
                self.url = line.split()[1]
                self.ready.set()
        self.proc.wait()
        if self.url is None:
            lines = [l.strip() for l in self.proc.stderr.read().splitlines() if l.strip()]
            self.error = lines[-1] if lines else f"station-view exited with status {self.proc.returncode}"
        self.ready.set()

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.ready.wait(timeout=5)
        for f in (self.proc.stdout, self.proc.stderr):
            f.close()
