"""The viewer's viser server: the cameras as frustums with their colour images, the
photogrammetry mesh and the AprilTags of an alignment, the frame's cloud / mesh / splats, the
pose variants with "look through this view", and the timeline.

Every scene node lives under a fixed name (``/cameras/<cam>``, ``/frame/<kind>``,
``/variants/<set>/<i>``, ``/photogrammetry``, ``/tags/<id>``); drawing a frame replaces the
nodes of the one before. A client that connects later gets the scene as it is now (viser
replays it), which is what makes a headless screenshot of the current frame possible.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from capture.preview import open_viser, port_problem, pose_of, rig_viewpoint

from .frames import DEFAULT_POINT_BUDGET, FrameContent, Prefetcher, load_frame, point_spacing_m
from .sources import Target, ViewerError
from .timeline import Timeline, missing_marks

__all__ = ["Viewer", "check_port", "pose_of", "scan_missing"]

#: Frames read ahead of the one playing.
PREFETCH_FRAMES = 6
_MISSING_RGB = (220, 40, 40)


def check_port(host: str, port: int) -> None:
    """A :class:`ViewerError` when ``port`` cannot be listened on: viser would quietly take the
    next free one and the operator's URL would show nothing (or someone else's server)."""
    why = port_problem(host, port)
    if why:
        raise ViewerError(f"--port: {why}; pick another")


def scan_missing(target: Target, kind: str) -> dict[int, dict[str, str]]:
    """Per frame, what is missing by file existence (cheap; damage is found when it is read)."""
    out: dict[int, dict[str, str]] = {}
    source = target.kinds.get(kind, "")
    name = {"ptcl": "{n}.ply", "mesh": "{n}.ply", "splat": "point_cloud_{n}.ply"}[kind]
    from pathlib import Path
    for n in target.frames:
        m = {c: "no rgb image" for c in target.cameras if n not in target.scene.camera_frames[c]}
        if not source.startswith("fused") and not (Path(source) / name.format(n=n)).is_file():
            m[kind] = f"{Path(source) / name.format(n=n)} is not there"
        if m:
            out[n] = m
    return out


@dataclass
class Shown:
    frame: int
    content: FrameContent
    at_s: float


class Viewer:
    """Start with :meth:`start`; :meth:`show` draws a frame (blocking); :meth:`close` stops."""

    def __init__(self, target: Target, *, kind: str = "ptcl", host: str = "127.0.0.1", port: int = 8080,
                 point_budget: int = DEFAULT_POINT_BUDGET, look_through: str | None = None,
                 show_views: str | None = None, images: bool = True, on_shown=None):
        if kind not in target.kinds:
            raise ViewerError(f"--kind {kind}: not available ({', '.join(target.kinds)})")
        self.target = target
        self.kind = kind
        self.host, self.port = host, port
        self.point_budget = point_budget
        self.look_through = look_through
        if show_views is not None and show_views not in target.variants:
            raise ViewerError(f"--show-views {show_views}: no such pose set here "
                              f"(have {', '.join(target.variants) or 'none: run station-process run … --outputs views'})")
        self.show_views = show_views
        self.on_shown = on_shown
        self.timeline = Timeline(list(target.frames), target.fps)
        self.missing = scan_missing(target, kind)
        self.images = images
        self.prefetch = Prefetcher(lambda n, k, b, i: load_frame(target, n, k, b, i))
        self.shown: Shown | None = None
        self.late = 0
        self._draw_lock = threading.RLock()
        self._frame_nodes: dict = {}
        self._stop = threading.Event()
        self._updating_gui = False
        self.server = None
        self._centres = {c: pose_of(target.scene.world_to_camera[c])[1] for c in target.cameras}
        spread = np.array(list(self._centres.values()))
        d = np.linalg.norm(spread[:, None] - spread[None], axis=-1)
        pair = d[np.triu_indices(len(spread), 1)] if len(spread) > 1 else np.array([2.0])
        self.frustum_scale_m = float(np.clip(0.1 * np.median(pair), 0.05, 0.4))
        self.point_size_m = 0.01
        self.hidden_camera: str | None = None
        """The camera looked through: its own frustum and image would fill the view."""

    # --- set-up -----------------------------------------------------------------------------------
    def start(self) -> "Viewer":
        check_port(self.host, self.port)
        self.server = open_viser(self.host, self.port, f"station-view: {self.target.label}")
        if self.server is None:
            raise ViewerError(f"port {self.port} on {self.host} is in use; pick another with --port")
        T = np.array([self.target.scene.world_to_camera[c] for c in self.target.cameras])
        self.eye, self.up = rig_viewpoint(T)
        self.server.scene.set_up_direction(tuple(self.up))
        first = self.prefetch.get(self._key(self.timeline.frame))
        spacing = point_spacing_m(first.points if first.points is not None else
                                  (first.splats or {}).get("centers"))
        if spacing is not None:
            # 1.5 spacings: neighbouring points overlap, so a surface reads as closed.
            self.point_size_m = float(np.clip(1.5 * spacing, 0.001, 0.1))
        if self.look_through in self.target.cameras:
            self.hidden_camera = self.look_through
        self._gui()
        self._static()
        if self.show_views is not None:
            self.g_set.value = self.show_views
            self.g_show_set.value = True
            self._set_changed()
        first = self.show_index(0)
        self._initial_camera(first)
        self._player = threading.Thread(target=self._play_loop, name="viewer-play", daemon=True)
        self._player.start()
        return self

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def _initial_camera(self, first: FrameContent) -> None:
        cam = self.server.initial_camera
        if self.look_through is not None:
            T = self._named_pose(self.look_through)
            R_wc = T[:3, :3].T
            centre = -R_wc @ T[:3, 3]
            cam.position = tuple(centre)
            cam.look_at = tuple(centre + R_wc[:, 2])
            cam.up = tuple(-R_wc[:, 1])
            cam.fov = self._fov(self.target.cameras[0] if self.look_through not in self.target.cameras
                                else self.look_through)
            return
        centres = np.array(list(self._centres.values()))
        middle = (np.median(first.points, 0) if first.points is not None and len(first.points)
                  else centres.mean(0))
        cam.position = tuple(self.eye)
        cam.look_at = tuple(middle)
        cam.up = tuple(self.up)

    def _named_pose(self, name: str) -> np.ndarray:
        if name in self.target.cameras:
            return self.target.scene.pose_at(name, self.timeline.frame)
        for k, labels in self.target.variant_labels.items():
            if name in labels:
                return self.target.variants[k][labels.index(name)]
        names = self.target.cameras + [l for ls in self.target.variant_labels.values() for l in ls]
        raise ViewerError(f"--look-through {name}: no such camera or view (have {', '.join(names[:12])}…)")

    def _fov(self, cam: str) -> float:
        w, h = self.target.image_size_px(cam)
        return float(2 * np.arctan(h / (2 * self.target.scene.K[cam][1, 1])))

    def _static(self) -> None:
        t, scene = self.target, self.server.scene
        if t.mesh_path is not None:
            import trimesh
            try:
                mesh = trimesh.load(str(t.mesh_path), force="mesh", process=False)
                self._mesh_node = scene.add_mesh_trimesh("/photogrammetry", mesh)
            except (OSError, ValueError) as e:
                t.notes.append(f"{t.mesh_path}: cannot be drawn ({e})")
        self._draw_tags(True)
        for set_name, poses in t.variants.items():
            for i, T in enumerate(poses):
                wxyz, pos = pose_of(T)
                cam = t.cameras[0]
                w, h = t.image_size_px(cam)
                node = scene.add_camera_frustum(f"/variants/{set_name}/{i}", self._fov(cam), w / h,
                                                scale=0.6 * self.frustum_scale_m, color=(40, 90, 230),
                                                thickness=0.003, wxyz=wxyz, position=pos, visible=False)
                node.on_click(lambda e, s=set_name, i=i: self._look_through(self.target.variants[s][i], cam))

    def _draw_tags(self, visible: bool) -> None:
        for tag_id, corners in self.target.tags:
            segs = np.stack([corners, np.roll(corners, -1, 0)], 1)
            self.server.scene.add_line_segments(f"/tags/{tag_id}", segs, (255, 140, 0), thickness=0.01, visible=visible)
            self.server.scene.add_label(f"/tags/{tag_id}/label", f"tag {tag_id}", position=tuple(corners.mean(0)),
                                        visible=visible)

    def _gui(self) -> None:
        gui, t = self.server.gui, self.target
        with gui.add_folder("Timeline"):
            self.g_status = gui.add_markdown("loading…")
            marks = tuple((i, "×") for i, n in enumerate(t.frames) if n in self.missing)[:40]
            self.g_frame = gui.add_slider("frame", 0, max(1, len(t.frames) - 1), 1, 0, marks=marks or None,
                                          disabled=len(t.frames) < 2)
            self.g_prev = gui.add_button("◀ step")
            self.g_play = gui.add_button("play")
            self.g_next = gui.add_button("step ▶")
            self.g_fps = gui.add_number("fps", float(t.fps), min=0.1, max=120.0, step=0.1)
            self.g_marks = gui.add_markdown(self._marks_text())
        with gui.add_folder("Show"):
            self.g_kind = gui.add_dropdown("representation", list(t.kinds), initial_value=self.kind)
            self.g_budget = gui.add_number("point budget", self.point_budget, min=1000, max=5_000_000, step=1000)
            self.g_size = gui.add_slider("point size (m)", 0.001, 0.1, 0.001, self.point_size_m)
            self.g_cams = gui.add_checkbox("cameras", True)
            self.g_images = gui.add_checkbox("camera images", self.images,
                                             hint="decoding them is most of a frame's load: off plays faster")
            self.g_mesh = gui.add_checkbox("photogrammetry mesh", True, disabled=t.mesh_path is None)
            self.g_tags = gui.add_checkbox("AprilTags", True, disabled=not t.tags)
        with gui.add_folder("Views"):
            sets = ["cameras", *t.variants]
            self.g_set = gui.add_dropdown("pose set", sets, initial_value="cameras")
            self.g_view = gui.add_dropdown("view", t.cameras, initial_value=t.cameras[0])
            self.g_look = gui.add_button("look through this view")
            self.g_show_set = gui.add_checkbox("draw this set's frustums", False)

        self.g_frame.on_update(lambda _: None if self._updating_gui else self.show_index(int(self.g_frame.value)))
        self.g_prev.on_click(lambda _: self._step(-1))
        self.g_next.on_click(lambda _: self._step(1))
        self.g_play.on_click(lambda _: self.toggle_play())
        self.g_fps.on_update(lambda _: self._set_fps(float(self.g_fps.value)))
        self.g_kind.on_update(lambda _: self.set_kind(str(self.g_kind.value)))
        self.g_budget.on_update(lambda _: self._set_budget(int(self.g_budget.value)))
        self.g_size.on_update(lambda _: self._set_point_size(float(self.g_size.value)))
        self.g_cams.on_update(lambda _: self._set_visible("/cameras", self.g_cams.value))
        self.g_images.on_update(lambda _: self._set_images(bool(self.g_images.value)))
        self.g_mesh.on_update(lambda _: self._set_visible("/photogrammetry", self.g_mesh.value))
        self.g_tags.on_update(lambda _: self._set_visible("/tags", self.g_tags.value))
        self.g_set.on_update(lambda _: self._set_changed())
        self.g_show_set.on_update(lambda _: self._set_changed())
        self.g_look.on_click(lambda _: self._look_selected())

    def _marks_text(self) -> str:
        t = self.target
        n_missing = sum(1 for n in t.frames if n in self.missing)
        return (f"`{missing_marks(t.frames, self.missing)}`  \n{len(t.frames)} frames "
                f"{t.frames[0]}–{t.frames[-1]} at {t.fps:g} fps; × = something missing ({n_missing} frames)")

    # --- frames ---------------------------------------------------------------------------------
    def _key(self, n: int) -> tuple:
        return (n, self.kind, self.point_budget, self.images)

    def show_index(self, index: int) -> FrameContent:
        n = self.timeline.scrub(index, time.monotonic())
        return self.show(n)

    def show(self, n: int) -> FrameContent:
        """Load (or take from the prefetch) and draw frame ``n``."""
        content = self.prefetch.get(self._key(n))
        self._draw(content)
        self._prefetch_after(self.timeline.index)
        return content

    def _prefetch_after(self, index: int) -> None:
        for k in range(1, PREFETCH_FRAMES + 1):
            i = (index + k) % len(self.timeline.frames)
            self.prefetch.request(self._key(self.timeline.frames[i]))

    def _draw(self, c: FrameContent) -> None:
        scene, t = self.server.scene, self.target
        with self._draw_lock, self.server.atomic():
            for k in list(self._frame_nodes):
                self._frame_nodes.pop(k).remove()
            if c.points is not None and c.kind == "ptcl":
                self._frame_nodes["ptcl"] = scene.add_point_cloud(
                    "/frame/ptcl", c.points, c.colors, point_size=self.point_size_m, point_shape="rounded",
                    point_shading="flat")
            if c.mesh is not None:
                import trimesh
                V, F, C = c.mesh
                m = trimesh.Trimesh(V, F, vertex_colors=C, process=False)
                self._frame_nodes["mesh"] = scene.add_mesh_trimesh("/frame/mesh", m)
            if c.splats is not None:
                s = c.splats
                self._frame_nodes["splat"] = scene.add_gaussian_splats(
                    "/frame/splat", s["centers"], s["covariances"], s["rgbs"], s["opacities"])
            for cam in t.cameras:
                w, h = t.image_size_px(cam)
                wxyz, pos = pose_of(t.scene.pose_at(cam, c.n))
                missing = cam in c.missing
                node = scene.add_camera_frustum(f"/cameras/{cam}", self._fov(cam), w / h, scale=self.frustum_scale_m,
                                                color=_MISSING_RGB if missing else (30, 30, 30),
                                                thickness=0.004, image=c.images.get(cam), wxyz=wxyz, position=pos,
                                                visible=bool(self.g_cams.value) and cam != self.hidden_camera)
                node.on_click(lambda e, cam=cam: self._look_through(t.scene.pose_at(cam, self.timeline.frame), cam))
                scene.add_label(f"/cameras/{cam}/label", cam + (" (missing)" if missing else ""),
                                visible=bool(self.g_cams.value))
            self._updating_gui = True
            try:
                self.g_frame.value = self.timeline.index
            finally:
                self._updating_gui = False
            self.g_status.content = self._status(c)
        self.shown = Shown(c.n, c, time.monotonic())
        if self.on_shown is not None:
            self.on_shown(c)

    def _status(self, c: FrameContent) -> str:
        parts = [f"**frame {c.n}** ({self.timeline.index + 1} of {len(self.timeline.frames)}), {c.kind}"]
        if c.points is not None:
            parts.append(f"{len(c.points):,} of {c.total_points:,} points")
        if c.mesh is not None:
            parts.append(f"{len(c.mesh[1]):,} triangles")
        if c.splats is not None:
            parts.append(f"{len(c.splats['centers']):,} of {c.total_points:,} splats")
        if self.timeline.playing:
            parts.append(f"playing, {self.late} frames late so far")
        text = ", ".join(parts)
        if c.missing:
            text += "  \n**missing:** " + "; ".join(f"{k}: {why}" for k, why in c.missing.items())
        return text

    # --- controls ---------------------------------------------------------------------------------
    def _step(self, by: int) -> None:
        self.step(by)

    def step(self, by: int = 1) -> FrameContent:
        """Pause and go ``by`` frames on (or back)."""
        self.timeline.pause()
        self.g_play.label = "play"
        return self.show(self.timeline.step(by))

    def toggle_play(self) -> None:
        if self.timeline.playing:
            self.timeline.pause()
            self.g_play.label = "play"
        else:
            self.late = 0
            self.timeline.play(time.monotonic())
            self.g_play.label = "pause"

    def _set_fps(self, fps: float) -> None:
        if fps > 0:
            now = time.monotonic()
            self.timeline.fps = fps
            if self.timeline.playing:
                self.timeline.play(now)

    def set_kind(self, kind: str) -> None:
        if kind in self.target.kinds and kind != self.kind:
            self.kind = kind
            self.missing = scan_missing(self.target, kind)
            self.g_marks.content = self._marks_text()
            self.show(self.timeline.frame)

    def _set_budget(self, budget: int) -> None:
        if budget > 0 and budget != self.point_budget:
            self.point_budget = budget
            self.show(self.timeline.frame)

    def _set_images(self, on: bool) -> None:
        if on != self.images:
            self.images = on
            self.show(self.timeline.frame)

    def _set_point_size(self, size_m: float) -> None:
        self.point_size_m = size_m
        if self.shown is not None:
            self._draw(self.shown.content)

    def _set_visible(self, prefix: str, on: bool) -> None:
        # Re-drawing applies the camera checkbox; the static nodes are toggled in place.
        if prefix == "/cameras" and self.shown is not None:
            self._draw(self.shown.content)
        elif prefix == "/photogrammetry" and hasattr(self, "_mesh_node"):
            self._mesh_node.visible = bool(on)
        elif prefix == "/tags":
            self._draw_tags(bool(on))

    def _set_changed(self) -> None:
        s = str(self.g_set.value)
        labels = self.target.cameras if s == "cameras" else self.target.variant_labels[s]
        self.g_view.options = list(labels)
        self.g_view.value = labels[0]
        for set_name, poses in self.target.variants.items():
            vis = bool(self.g_show_set.value) and set_name == s
            for i in range(len(poses)):
                wxyz, pos = pose_of(poses[i])
                cam = self.target.cameras[0]
                w, h = self.target.image_size_px(cam)
                self.server.scene.add_camera_frustum(f"/variants/{set_name}/{i}", self._fov(cam), w / h,
                                                     scale=0.6 * self.frustum_scale_m, color=(40, 90, 230),
                                                     thickness=0.003, wxyz=wxyz, position=pos, visible=vis)

    def _look_selected(self) -> None:
        s, v = str(self.g_set.value), str(self.g_view.value)
        if s == "cameras":
            self.hidden_camera = v
            self._look_through(self.target.scene.pose_at(v, self.timeline.frame), v)
            if self.shown is not None:
                self._draw(self.shown.content)
        else:
            i = self.target.variant_labels[s].index(v)
            self._look_through(self.target.variants[s][i], self.target.cameras[0])

    def _look_through(self, world_to_camera: np.ndarray, cam: str) -> None:
        """Every connected browser's view moves to this camera (intrinsics of ``cam``)."""
        wxyz, pos = pose_of(world_to_camera)
        fov = self._fov(cam)
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.wxyz = wxyz
                client.camera.position = pos
                client.camera.fov = fov

    # --- playback ---------------------------------------------------------------------------------
    def _play_loop(self) -> None:
        while not self._stop.is_set():
            tl = self.timeline
            if not tl.playing:
                time.sleep(0.02)
                continue
            now = time.monotonic()
            i = tl.due(now)
            n = tl.frames[i]
            if self.shown is None or self.shown.frame != n or self.shown.content.kind != self.kind:
                key = self._key(n)
                if self.prefetch.ready(key):
                    self._draw(self.prefetch.get(key))
                else:
                    self.prefetch.request(key)
                    self.late += 1
                self._prefetch_after(i)
            # Half a frame period: a frame is drawn at most half a period after it falls due.
            time.sleep(max(0.005, 0.5 / tl.fps - (time.monotonic() - now)))

    def close(self) -> None:
        self._stop.set()
        self.prefetch.close()
        if self.server is not None:
            self.server.stop()
