"""The live 3D preview while recording: a low-resolution fused cloud of the newest frameset,
served to the browser (viser) a few times a second.

It must never slow the capture. The recorder (or the GUI's live tab) only *offers* framesets:
:meth:`LivePreview.offer` returns at once, takes a frameset only when the preview is due
(``rate_hz``) and the preview is free, and otherwise drops it — preview frames are dropped,
never capture frames. The cloud is made in a child process at low priority from the raw frames
(MJPEG colour decoded at 1/8 size, every 8th raw depth pixel by default back-projected through the unit's
depth lens and depth→colour, as finalize does at full size).

This module uses viser directly: capture never imports the GUI.
"""
from __future__ import annotations

import socket
import time
from dataclasses import dataclass

import numpy as np

__all__ = ["PreviewError", "port_problem", "open_viser", "pose_of", "rig_viewpoint", "PreviewServer", "LivePreview",
           "preview_cloud", "preview_frames", "PreviewFrame", "SmallCamera", "small_camera"]


class PreviewError(ValueError):
    """Bad preview settings (a port in use), one line."""


def port_problem(host: str, port: int) -> str | None:
    """Why ``port`` cannot be listened on, or None. (viser itself would quietly take the next
    free port, and the URL the operator was given would show nothing.)"""
    if not 0 < port < 65536:
        return f"port {port}: must be 1–65535"
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    # SO_REUSEADDR lets the probe bind over a closed server's TIME_WAIT, never over a listener.
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind((host, port))
    except OSError as e:
        return f"port {port} on {host} is in use ({e.strerror})"
    finally:
        s.close()
    return None


def open_viser(host: str, port: int, label: str):
    """A viser server on exactly ``host:port`` (after :func:`port_problem` said it was free), or
    None when the port was taken between that probe and the bind: viser would quietly serve on
    the next free port instead."""
    import viser
    server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
    if server.get_port() != port:
        server.stop()
        return None
    return server


def pose_of(world_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of a camera in the world, for viser (which shares OpenCV's camera axes)."""
    import viser.transforms as vtf
    T = np.asarray(world_to_camera, np.float64)
    R_wc = T[:3, :3].T
    return vtf.SO3.from_matrix(R_wc).wxyz, -R_wc @ T[:3, 3]


def rig_viewpoint(world_to_cameras: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a viewer of the rig starts, and its up direction (the cameras' mean −y; zero when
    they cancel): inside the rig, halfway from its middle to the first camera and a little
    above the cameras, since a room seen from outside is its ceiling and walls."""
    T = np.asarray(world_to_cameras, np.float64)
    up = -T[:, 1, :3].mean(0)
    up = up / max(np.linalg.norm(up), 1e-9)
    centres = np.array([pose_of(t)[1] for t in T])
    if len(centres) == 1:
        return centres[0] + 0.3 * up, up
    return centres.mean(0) + 0.5 * (centres[0] - centres.mean(0)) + 0.3 * up, up


@dataclass(frozen=True)
class SmallCamera:
    """What the preview needs of a unit, computed once: the depth camera's z = 1 rays at every
    ``step``-th pixel, and the colour lens scaled to the JPEG decoded at 1/``reduce``."""
    rays: np.ndarray
    step: int
    reduce: int
    K_color: np.ndarray
    dist_color: np.ndarray
    size_color_px: tuple[int, int]


def small_camera(factory, depth_step: int = 4, color_width_px: int = 240) -> SmallCamera:
    """The preview's view of a unit: every ``depth_step``-th raw depth pixel, and colour from
    the JPEG decoded at the largest 1/2ⁿ that is still ``color_width_px`` wide (libjpeg decodes
    at 1/2, 1/4, 1/8 almost for free). Registering the depth into a small colour camera, as
    finalize does, costs ~0.3 s a camera (it rasterises every raw pixel): far too slow here."""
    from .register import depth_rays
    c = factory.color
    reduce = 1
    while reduce < 8 and c.width_px // (reduce * 2) >= color_width_px:
        reduce *= 2
    rays, ok = depth_rays(factory.depth)
    rays = np.where(ok[..., None], rays, np.nan)[::depth_step, ::depth_step]
    K = c.K.copy()
    K[:2] /= reduce
    # Pixel centres: OpenCV's are at integer coordinates; 1/n decoding averages n×n blocks.
    K[:2, 2] = (c.K[:2, 2] + 0.5) / reduce - 0.5
    return SmallCamera(np.ascontiguousarray(rays, np.float32), depth_step, reduce, K, np.asarray(c.dist, np.float64),
                       (-(-c.width_px // reduce), -(-c.height_px // reduce)))


@dataclass
class PreviewFrame:
    """What the preview takes of a camera-frame: the colour as delivered (MJPEG bytes or BGR)
    and every ``step``-th raw depth pixel (a small copy: the recorder's frames are not held)."""
    color: bytes | np.ndarray
    depth: np.ndarray


def preview_frames(fs, step: int) -> dict[str, PreviewFrame]:
    """The cameras of frameset ``fs`` the preview can use (colour and raw depth), reduced."""
    from .device import DepthGeometry
    out = {}
    for cam, f in fs.frames.items():
        if (f.color is None or f.depth is None or getattr(f, "error", None)
                or f.depth_geometry != DepthGeometry.DEPTH_CAMERA):
            continue
        color = bytes(f.color) if f.color_is_encoded else np.asarray(f.color)
        out[cam] = PreviewFrame(color, np.ascontiguousarray(f.depth[::step, ::step]))
    return out


def preview_cloud(frames: dict[str, PreviewFrame], info, poses: dict[str, np.ndarray],
                  cameras: dict[str, SmallCamera], depth_max_m: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) float32 and RGB colours (N, 3) uint8 of ``frames``
    (:func:`preview_frames`): each kept depth pixel back-projected through the depth lens,
    moved to the colour camera (the unit's depth→colour), coloured where it projects into the
    colour image (through its lens), moved to the world by the colour camera's pose."""
    import cv2
    pts, cols = [], []
    flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
             8: cv2.IMREAD_REDUCED_COLOR_8}
    for cam, f in frames.items():
        sc = cameras.get(cam)
        if sc is None:
            continue
        if isinstance(f.color, (bytes, bytearray)):
            img = cv2.imdecode(np.frombuffer(f.color, np.uint8), flags[sc.reduce])
        else:
            img = cv2.resize(np.asarray(f.color)[:, :, :3], sc.size_color_px, interpolation=cv2.INTER_AREA)
        if img is None or f.depth.shape != sc.rays.shape[:2]:
            continue
        z = f.depth.astype(np.float32) * np.float32(1e-3)
        keep = (z > 0) & (z <= depth_max_m) & np.isfinite(sc.rays[..., 0])
        p = sc.rays[keep] * z[keep][:, None]
        T = info.camera(cam).factory.depth_to_color
        p = p @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
        p = p[p[:, 2] > 1e-3]
        if not len(p):
            continue
        uv, _ = cv2.projectPoints(p.astype(np.float64), np.zeros(3), np.zeros(3), sc.K_color, sc.dist_color)
        uv = np.round(uv.reshape(-1, 2)).astype(np.int64)
        h, w = img.shape[:2]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        p, uv = p[inside], uv[inside]
        W = poses.get(cam, np.eye(4))
        pts.append((p - W[:3, 3].astype(np.float32)) @ W[:3, :3].astype(np.float32))
        cols.append(img[uv[:, 1], uv[:, 0]][:, ::-1])
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    return np.concatenate(pts).astype(np.float32), np.ascontiguousarray(np.concatenate(cols))


class PreviewServer:
    """A viser server on ``host:port``; a :class:`PreviewError` when the port is in use."""

    def __init__(self, port: int, host: str = "127.0.0.1", label: str = "station-capture: live preview"):
        why = port_problem(host, port)
        if why:
            raise PreviewError(f"--preview-port: {why}; pick another")
        self.server = open_viser(host, port, label)
        if self.server is None:
            raise PreviewError(f"--preview-port: port {port} on {host} is in use; pick another")
        self.host, self.port = host, port
        self.status = self.server.gui.add_markdown("waiting for the first frameset…")

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def close(self) -> None:
        self.server.stop()


class LivePreview:
    """Offer framesets with :meth:`offer` (never blocks); at most ``rate_hz`` of them become a
    cloud of every ``depth_step``-th raw depth pixel of each camera, served at
    ``http://host:port/``. ``poses``: world→camera per camera (cameras without one are drawn in
    their own frame).

    The cloud is made and served by a child process at lower CPU priority (``nice`` +10): on
    the preview's own thread the recorder lost 83 of 600 framesets to it on this 2-core machine
    (GIL and CPU), in a child none (docs/benchmarks.md, "Live preview"). The recorder's side is
    a rate check, a copy of every ``depth_step``-th depth pixel and a put into a one-slot queue.
    """

    def __init__(self, info, port: int, poses: dict[str, np.ndarray] | None = None, *, host: str = "127.0.0.1",
                 rate_hz: float = 2.0, depth_step: int = 8, start_timeout_s: float = 60.0, wait: bool = True):
        import multiprocessing as mp
        why = port_problem(host, port)
        if why:
            raise PreviewError(f"--preview-port: {why}; pick another")
        self.host, self.port = host, port
        self.period_s = 1.0 / rate_hz
        self.depth_step = depth_step
        self.offered = self.taken = self.skipped_rate = self.skipped_busy = 0
        self._next_s = 0.0
        ctx = mp.get_context("spawn")
        self._q = ctx.Queue(maxsize=1)
        self._done = ctx.Value("i", 0)
        self._result, child_end = ctx.Pipe(duplex=False)
        poses = {k: np.asarray(v, np.float64) for k, v in (poses or {}).items()}
        self._proc = ctx.Process(target=_child, args=(self._q, child_end, self._done, info, poses, host, port,
                                                      depth_step), name="live-preview", daemon=True)
        self._proc.start()
        child_end.close()
        self._final: dict | None = None
        self._state = "starting"
        if wait:
            if not self._result.poll(start_timeout_s):
                self._proc.kill()
                raise PreviewError(f"--preview-port: the preview did not start in {start_timeout_s:g} s")
            if self.state != "ok":
                self._proc.join(timeout=5)
                raise PreviewError(self._state)

    @property
    def state(self) -> str:
        """"starting", "ok", or why it could not start (``wait=False`` lets a window poll this
        instead of waiting the second or two a child process takes to start)."""
        if self._state == "starting" and self._result.poll(0):
            try:
                self._state = str(self._result.recv())
            except (EOFError, OSError):
                self._state = "--preview-port: the preview process ended before it started"
        elif self._state == "starting" and not self._proc.is_alive():
            self._state = "--preview-port: the preview process ended before it started"
        return self._state

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def offer(self, fs) -> bool:
        """Take ``fs`` if a preview is due and the preview is free; True if taken."""
        import queue
        self.offered += 1
        if self._state != "ok" and self.state != "ok":
            return False
        now = time.monotonic()
        if now < self._next_s:
            self.skipped_rate += 1
            return False
        if self.taken - self._done.value > 0:        # the child has not finished the last one
            self.skipped_busy += 1
            return False
        try:
            self._q.put_nowait((fs.index, preview_frames(fs, self.depth_step)))
        except queue.Full:
            self.skipped_busy += 1
            return False
        self.taken += 1
        self._next_s = now + self.period_s
        return True

    def wait(self, timeout_s: float = 60.0) -> None:
        """Until every frameset taken is drawn (tests; the recorder never waits)."""
        t0 = time.monotonic()
        while self._done.value < self.taken and time.monotonic() - t0 < timeout_s and self._proc.is_alive():
            time.sleep(0.01)

    def summary(self) -> dict:
        child = self._final or {}
        return {"url": self.url, "offered": self.offered, "sent": child.get("sent", self._done.value),
                "skipped_rate": self.skipped_rate, "skipped_busy": self.skipped_busy,
                "errors": child.get("errors", []), "median_make_ms": child.get("median_make_ms")}

    def close(self, timeout_s: float = 10.0) -> None:
        if self._final is not None:
            return
        try:
            if self.state == "ok":
                self._q.put(None, timeout=timeout_s)
                if self._result.poll(timeout_s):
                    self._final = self._result.recv()
        except (OSError, EOFError, ValueError):
            pass
        self._final = self._final or {}
        self._proc.join(timeout=timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._q.close()
        self._q.join_thread()
        self._result.close()


def _child(q, result, done, info, poses, host, port, depth_step) -> None:
    """The preview process: serve, then turn each frameset it is given into the cloud."""
    import os
    os.nice(10)
    try:
        server = PreviewServer(port, host)
        cameras = {c.name: small_camera(c.factory, depth_step) for c in info.cameras}
    except Exception as e:
        result.send(str(e) if isinstance(e, PreviewError) else f"--preview-port: {type(e).__name__}: {e}")
        return
    result.send("ok")
    view = _PreviewScene(server, info, poses, cameras)
    errors, make_ms = [], []
    while True:
        item = q.get()
        if item is None:
            break
        index, frames = item
        try:
            t0 = time.perf_counter()
            view.draw(index, frames)
            make_ms.append((time.perf_counter() - t0) * 1e3)
        except Exception as e:          # the preview must never take the recording down with it
            errors.append(f"frameset {index}: {type(e).__name__}: {e}")
        with done.get_lock():
            done.value += 1
    ms = sorted(make_ms)
    result.send({"sent": len(make_ms), "errors": errors[:5], "median_make_ms": round(ms[len(ms) // 2], 1) if ms else None})
    server.close()


class _PreviewScene:
    def __init__(self, server: PreviewServer, info, poses, cameras):
        self.server, self.info, self.poses, self.cameras = server, info, poses, cameras
        self.point_size_m: float | None = None
        self.sent = 0
        self._frustums()

    def _frustums(self) -> None:
        T = np.array([self.poses.get(c.name, np.eye(4)) for c in self.info.cameras])
        eye, up = rig_viewpoint(T)
        if np.linalg.norm(T[:, 1, :3].mean(0)) > 1e-6 and len(T) > 1:
            # As station-view starts: inside the rig, looking where the cameras look.
            centres = np.array([pose_of(t)[1] for t in T])
            cam = self.server.server.initial_camera
            cam.position = tuple(eye)
            cam.look_at = tuple((centres + 2.0 * T[:, 2, :3]).mean(0))
            cam.up = tuple(up)
            self.server.server.scene.set_up_direction(tuple(up))
        for c, t in zip(self.info.cameras, T):
            col = c.factory.color
            wxyz, position = pose_of(t)
            self.server.server.scene.add_camera_frustum(
                f"/live/cameras/{c.name}", float(2 * np.arctan(col.height_px / (2 * col.K[1, 1]))),
                col.width_px / col.height_px, scale=0.2, thickness=0.004, wxyz=wxyz, position=position)
            self.server.server.scene.add_label(f"/live/cameras/{c.name}/label", c.name)

    def draw(self, index: int, frames: dict) -> None:
        pts, cols = preview_cloud(frames, self.info, self.poses, self.cameras)
        if self.point_size_m is None and len(pts) > 1:
            # The spacing of the kept depth pixels at the median distance, 1.5× so they overlap.
            c0 = self.info.cameras[0]
            fx_kept = c0.factory.depth.K[0, 0] / self.cameras[c0.name].step
            centres = np.array([-T[:3, :3].T @ T[:3, 3] for T in self.poses.values()] or [np.zeros(3)])
            some = pts[:: max(1, len(pts) // 500)]
            z = float(np.median(np.min(np.linalg.norm(some[:, None] - centres[None], axis=2), axis=1)))
            self.point_size_m = float(np.clip(1.5 * z / fx_kept, 0.003, 0.1))
        self.sent += 1
        with self.server.server.atomic():
            self.server.server.scene.add_point_cloud("/live/cloud", pts, cols, point_size=self.point_size_m or 0.02,
                                                     point_shape="rounded", point_shading="flat")
            self.server.status.content = (f"**frameset {index}**: {len(pts):,} points from {len(frames)} cameras; "
                                          f"{self.sent} drawn")
