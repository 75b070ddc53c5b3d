"""Everything the GUI runs off its own thread, and the thread-safe state it polls.

The device loop must never wait for the GUI, so the GUI never receives frames: a
:class:`LiveFeed` keeps only the newest frameset (one reference swap under a lock, done on the
rig's reader thread) and per-camera counters; the GUI's timer takes a :meth:`LiveFeed.snapshot`
whenever it likes. :class:`TapRig` puts that publish step between any rig and whoever iterates
it, so the recorder's own reader thread feeds the previews while it records and the GUI takes
no frameset the recorder needs.

The stages themselves are the station's: ``capture.record.record`` and
``capture.finalize.finalize`` in :class:`Recording`, ``calibrate.rig`` in
:class:`CalibrationJob`, ``calibrate.targets.detect`` in :class:`BoardWatcher`.
"""
from __future__ import annotations

import json
import shutil
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from capture.device import FrameSet, Rig, RigInfo

__all__ = ["LiveFeed", "CameraStats", "TapRig", "RigStream", "Recording", "JournalTail",
           "BoardWatcher", "CalibrationJob", "ViewNeeds", "decode_color", "disk_status"]

#: How far back the frame rate and the recent-drop count look, seconds of host time.
STATS_WINDOW_S = 2.0


@dataclass
class CameraStats:
    """What one camera has delivered since the feed started (or was reset)."""
    frames: int = 0
    missing: int = 0
    last_missing_why: str = ""
    fps: float = 0.0
    recent_missing: int = 0
    last_host_s: float = float("nan")


class LiveFeed:
    """The newest frameset of a running rig and per-camera counters, safe across threads.

    ``publish`` runs on the rig's reader thread and does constant work per camera; the GUI
    reads with ``snapshot``.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self._lock = threading.Lock()
        self._clock = clock
        self.info: RigInfo | None = None
        self._latest: FrameSet | None = None
        self._seq = 0
        self._stats: dict[str, CameraStats] = {}
        self._arrivals: dict[str, deque] = {}
        self._misses: dict[str, deque] = {}

    def reset(self, info: RigInfo) -> None:
        with self._lock:
            self.info = info
            self._latest = None
            self._stats = {c.name: CameraStats() for c in info.cameras}
            self._arrivals = {c.name: deque() for c in info.cameras}
            self._misses = {c.name: deque() for c in info.cameras}

    def publish(self, fs: FrameSet) -> None:
        now = self._clock()
        with self._lock:
            self._latest = fs
            self._seq += 1
            for cam, st in self._stats.items():
                if cam in fs.frames:
                    st.frames += 1
                    st.last_host_s = now
                    self._arrivals[cam].append(now)
                elif cam in fs.missing:
                    st.missing += 1
                    st.last_missing_why = fs.missing[cam]
                    self._misses[cam].append(now)

    def snapshot(self) -> tuple[int, FrameSet | None, dict[str, CameraStats]]:
        """(sequence number, newest frameset, per-camera stats as of now)."""
        now = self._clock()
        with self._lock:
            out = {}
            for cam, st in self._stats.items():
                for q in (self._arrivals[cam], self._misses[cam]):
                    while q and q[0] < now - STATS_WINDOW_S:
                        q.popleft()
                arr = self._arrivals[cam]
                fps = (len(arr) - 1) / (arr[-1] - arr[0]) if len(arr) > 1 and arr[-1] > arr[0] else 0.0
                out[cam] = CameraStats(st.frames, st.missing, st.last_missing_why, fps,
                                       len(self._misses[cam]), st.last_host_s)
            return self._seq, self._latest, out


class TapRig:
    """A rig that publishes every frameset it yields to a :class:`LiveFeed`.

    Everything else (``open``, ``close``, ``assembler``, ``config``, …) is the wrapped rig's,
    so ``capture.record.record`` treats it as the rig itself.
    """

    def __init__(self, rig: Rig, feed: LiveFeed):
        self._rig = rig
        self._feed = feed

    def open(self) -> RigInfo:
        info = self._rig.open()
        self._feed.reset(info)
        return info

    def __iter__(self) -> Iterator[FrameSet]:
        for fs in self._rig:
            self._feed.publish(fs)
            yield fs

    def close(self) -> None:
        self._rig.close()

    def __enter__(self) -> "TapRig":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rig, name)


class RigStream:
    """Reads an open rig on its own thread for the previews while nothing records.

    :meth:`stop` leaves the rig open, so the recorder can take it over without the Kinects
    restarting; ``error`` holds what ended the stream when the rig failed.
    """

    def __init__(self, rig: Rig, feed: LiveFeed):
        self._tap = TapRig(rig, feed)
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.ended = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gui-live-rig", daemon=True)

    def start(self) -> "RigStream":
        self._tap.open()
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            for _ in self._tap:
                if self._stop.is_set():
                    break
        except Exception as e:          # shown to the operator as a warning
            self.error = e
        finally:
            self.ended.set()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()


def decode_color(color, *, reduce: int = 1) -> np.ndarray | None:
    """A camera frame's colour as BGR (H, W, 3) uint8, decoded at 1/``reduce`` scale (1, 2, 4
    or 8: libjpeg's own cheap reduction); None when it does not decode."""
    if color is None:
        return None
    if isinstance(color, (bytes, bytearray, memoryview)):
        flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
        return cv2.imdecode(np.frombuffer(color, np.uint8), flag)
    img = np.asarray(color)
    if reduce > 1:
        img = cv2.resize(img, (img.shape[1] // reduce, img.shape[0] // reduce), interpolation=cv2.INTER_AREA)
    return img


def disk_status(root: Path, info: RigInfo | None) -> tuple[int, float]:
    """(free bytes where sessions go, seconds of recording they hold at the recorder's own
    estimate of a frameset's size: ``capture.record.planned_bytes``)."""
    from capture.record import planned_bytes

    probe = Path(root)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    per_s = planned_bytes(info, 1.0) if info is not None else 0
    return free, (free / per_s if per_s else float("inf"))


# --------------------------------------------------------------------------------------------
# recording
# --------------------------------------------------------------------------------------------

class JournalTail:
    """Follows a session's ``frames.jsonl`` as the recorder appends to it, reading only what
    is new on each :meth:`poll` (a partial last line waits for the next poll). The panel's
    timer and the recording thread both poll it, so a poll holds ``_lock``: two unguarded
    polls read the same new lines and count them twice."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._offset = 0
        self._rest = b""
        self.framesets = 0
        self.complete = 0
        self.camera_frames = 0
        self.missing: dict[str, int] = {}
        self.sync_problems = 0
        self.last_problem = ""

    def poll(self) -> None:
        with self._lock:
            self._poll()

    def _poll(self) -> None:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return
        self._offset += len(data)
        lines = (self._rest + data).split(b"\n")
        self._rest = lines.pop()
        for raw in lines:
            if not raw.strip():
                continue
            rec = json.loads(raw)
            self.framesets += 1
            self.complete += rec.get("status") == "complete"
            self.camera_frames += len(rec.get("cameras") or {})
            for cam, why in (rec.get("missing") or {}).items():
                self.missing[cam] = self.missing.get(cam, 0) + 1
                self.last_problem = f"frameset {rec['index']}: {cam} {why}"
            for p in rec.get("sync_problems") or ():
                self.sync_problems += 1
                self.last_problem = f"frameset {rec['index']}: {p}"


@dataclass
class RecordingState:
    """What a :class:`Recording` is doing, for the GUI to show (read under the job's lock)."""
    phase: str = "starting"        # starting, recording, finalizing, done, failed
    started_s: float = float("nan")
    ended_s: float = float("nan")
    result: Any = None             # capture.record.RecordResult
    finalize_result: Any = None    # capture.finalize.FinalizeResult
    error: str = ""
    finalize_total: int = 0


class _Job:
    """A worker thread publishing its progress as a dataclass ``state``; the GUI reads
    consistent copies with :meth:`snapshot` (under the lock) whenever its timer fires."""

    def __init__(self, state, name: str):
        self.state = state
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def _run(self) -> None:
        raise NotImplementedError

    def start(self):
        self._thread.start()
        return self

    def join(self, timeout_s: float | None = None) -> bool:
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def _set(self, **kw) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self.state, k, v)

    def snapshot(self):
        with self._lock:
            return type(self.state)(**self.state.__dict__)


class Recording(_Job):
    """``capture.record.record`` of a rig into ``session_dir`` on a worker thread, then
    (optionally) ``capture.finalize.finalize``.

    The rig is wrapped in a :class:`TapRig`, so the previews keep showing what the recorder's
    reader thread reads. :meth:`stop` asks the recorder to end early (its ``stop_event``).
    """

    def __init__(self, rig: Rig, feed: LiveFeed, session_dir: Path, *, seconds: float,
                 name: str | None = None, finalize: bool = True, finalize_workers: int | None = None,
                 capture_settings: dict | None = None, on_done: Callable[[], None] | None = None,
                 ir: bool = False, check_calibration: Path | None = None):
        self.session_dir = Path(session_dir)
        self.check_calibration = check_calibration
        self.calibration_warnings: list[str] = []      # appended by the check's thread
        self.ir = ir
        self.seconds = float(seconds)
        self.name = name
        self.finalize = finalize
        self.finalize_workers = finalize_workers
        self.capture_settings = capture_settings
        super().__init__(RecordingState(), "gui-recording")
        self.journal = JournalTail(self.session_dir / "frames.jsonl")
        self._tap = TapRig(rig, feed)
        self._stop = threading.Event()
        self._on_done = on_done

    def stop(self) -> None:
        self._stop.set()

    def _live_check(self):
        """The recorder's background calibration check against ``check_calibration`` (none
        without one, or for a calibration take, whose cameras are meant to see a moving board)."""
        if self.check_calibration is None:
            return None
            from calibrate.calibration import read_calibration
        from calibrate.live import LiveCheck
        poses = read_calibration(self.check_calibration).require_poses()

        def make(info):
            if any(c.name not in poses for c in info.cameras):
                return None
            return LiveCheck(info, {c.name: poses[c.name] for c in info.cameras},
                             on_warning=lambda w: self.calibration_warnings.append(w.text))
        return make

    def finalize_written(self) -> int:
        """Camera-frames with both dataset PNGs on disk: finalize's progress, counted from its
        output (it reports none while it runs)."""
        rgbd = self.session_dir / "rgbd"
        if not rgbd.is_dir():
            return 0
        rgb = {(p.parts[-3], p.stem) for p in rgbd.glob("cam*/rgb/*.png")}
        depth = {(p.parts[-3], p.stem[:-len("_depth")]) for p in rgbd.glob("cam*/trans_depth/*_depth.png")}
        return len(rgb & depth)

    def _run(self) -> None:
        from capture.finalize import finalize
        from capture.record import record

        try:
            self._set(phase="recording", started_s=time.monotonic())
            res = record(self._tap, self.session_dir, seconds=self.seconds, name=self.name,
                         capture_settings=self.capture_settings, progress=False,
                         stop_event=self._stop, ir=self.ir, live_check=self._live_check())
            self._set(result=res)
            if self.finalize and res.framesets:
                self.journal.poll()
                self._set(phase="finalizing", finalize_total=self.journal.camera_frames)
                fin = finalize(self.session_dir, workers=self.finalize_workers, progress=False)
                self._set(finalize_result=fin)
            self._set(phase="done", ended_s=time.monotonic())
        except Exception as e:          # the operator sees it; the session's journal says the rest
            self._set(phase="failed", error=f"{type(e).__name__}: {e}", ended_s=time.monotonic())
        finally:
            if self._on_done is not None:
                self._on_done()


# --------------------------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------------------------

@dataclass
class BoardView:
    """One camera's detection in the newest analysed frameset (for the overlay)."""
    image: np.ndarray            # BGR, reduced for display
    scale: float                 # display pixels per image pixel
    corners_px: np.ndarray       # (N, 2) image pixels
    ids: np.ndarray              # (N,)


@dataclass
class Observations:
    """Board views collected for the rig calibration: camera → board instant → (ids, corners),
    the form ``calibrate.rig.calibrate_rig`` takes. ``ir_seen``: camera → the instants whose IR
    image showed the board too (co-visible IR + colour, for depth→colour); ``ir_delivered``: the
    cameras whose frames carry an IR image at all. Thread-safe through ``lock``."""
    cameras: list[str]
    views: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    next_instant: int = 1
    ir_seen: dict[str, set[int]] = field(default_factory=dict)
    ir_delivered: set[str] = field(default_factory=set)

    def __post_init__(self):
        for c in self.cameras:
            self.views.setdefault(c, {})
            self.ir_seen.setdefault(c, set())

    def add(self, by_camera: dict[str, tuple[np.ndarray, np.ndarray]], ir_seen=()) -> int:
        """Add one board instant seen by the cameras in ``by_camera`` (and in the IR images of
        those in ``ir_seen``); returns its id."""
        with self.lock:
            k = self.next_instant
            self.next_instant += 1
            for cam, (ids, corners) in by_camera.items():
                self.views.setdefault(cam, {})[k] = (np.asarray(ids).ravel(),
                                                     np.asarray(corners, np.float64).reshape(-1, 2))
            for cam in ir_seen:
                if cam in by_camera:
                    self.ir_seen.setdefault(cam, set()).add(k)
            return k

    def mark_ir_delivered(self, cam: str) -> None:
        with self.lock:
            self.ir_delivered.add(cam)

    def ir_views(self) -> dict[str, set[int]]:
        """camera → co-visible IR + colour instants, for the cameras that deliver IR only."""
        with self.lock:
            return {c: set(self.ir_seen.get(c, ())) for c in self.cameras if c in self.ir_delivered}

    def add_observations(self, obs) -> int:
        """Add every board instant of a ``calibrate.rig`` observations mapping (camera → frame
        → (ids, corners)); frames with the same key are one instant. Returns how many."""
        frames: dict = {}
        for cam, per in obs.items():
            for f, item in per.items():
                frames.setdefault(f, {})[cam] = item
        for f in frames:
            self.add(frames[f])
        return len(frames)

    def copy(self) -> dict[str, dict[int, tuple[np.ndarray, np.ndarray]]]:
        with self.lock:
            return {c: dict(v) for c, v in self.views.items()}

    def clear(self) -> None:
        with self.lock:
            for v in self.views.values():
                v.clear()
            for v in self.ir_seen.values():
                v.clear()

    def counts(self) -> tuple[dict[str, int], dict[str, int], np.ndarray, int]:
        """(views per camera, corners per camera, co-visibility matrix (C, C) of board
        instants seen by both cameras, number of board instants)."""
        with self.lock:
            names = self.cameras
            sets = [set(self.views.get(c, {})) for c in names]
            views = {c: len(s) for c, s in zip(names, sets)}
            corners = {c: int(sum(len(ids) for ids, _ in self.views.get(c, {}).values())) for c in names}
            covis = np.array([[len(a & b) for b in sets] for a in sets], int)
            instants = len(set().union(*sets)) if sets else 0
            return views, corners, covis, instants

    def corners_of(self, cam: str) -> np.ndarray:
        with self.lock:
            pts = [c for _, c in self.views.get(cam, {}).values()]
        return np.concatenate(pts) if pts else np.zeros((0, 2))


class ViewNeeds:
    """Per camera, how many more views the rig calibration needs before it refines the colour
    lens and the depth→colour (``calibrate.needs.camera_needs``), from the views collected so far.

    Each view's board normal comes from a PnP under the lens the rig reports (``lenses``: camera
    → ``calibrate.camera.Intrinsics``), computed once per view and kept. ``ir_views`` (camera →
    board instants found in both the IR and the colour image) is None while the rig delivers no
    IR image: depth→colour then cannot be refined from board views and the text says so.
    """

    def __init__(self, board, lenses: dict, *, min_views_for_intrinsics: int):
        self.board = board
        self.lenses = lenses
        self.min_views_for_intrinsics = min_views_for_intrinsics
        self._geometry: dict[tuple[str, int], Any] = {}

    def _view(self, cam: str, instant: int, ids: np.ndarray, corners: np.ndarray):
        from calibrate.needs import ViewGeometry, board_normal

        key = (cam, instant)
        if key not in self._geometry:
            lens = self.lenses[cam]
            normal = board_normal(self.board.object_points(ids), corners, lens.K, lens.dist)
            self._geometry[key] = ViewGeometry(corners, normal)
        return self._geometry[key]

    def update(self, observations: "Observations", ir_views: dict[str, set] | None = None) -> dict:
        """camera → ``calibrate.needs.CameraNeeds`` for the views in ``observations`` now;
        a camera missing from ``ir_views`` delivers no IR image."""
        from calibrate.needs import camera_needs

        views = observations.copy()
        out = {}
        for cam in observations.cameras:
            colour = [self._view(cam, k, ids, c) for k, (ids, c) in sorted(views.get(cam, {}).items())]
            covisible = None
            if ir_views is not None and cam in ir_views:
                covisible = [self._view(cam, k, *views[cam][k]) for k in sorted(ir_views.get(cam, ()))
                             if k in views.get(cam, {})]
            out[cam] = camera_needs(cam, self.lenses[cam].size, colour, covisible,
                                    min_views_for_intrinsics=self.min_views_for_intrinsics)
        return out

    def clear(self) -> None:
        self._geometry.clear()


class BoardWatcher:
    """Detects the board (``calibrate.targets.detect``) in the newest frameset of a
    :class:`LiveFeed` on its own thread, as fast as it can, and when ``collecting`` adds each
    new board instant to ``observations``.

    A frameset whose detections all lie within ``min_motion_px`` (mean corner shift) of an
    instant already collected is skipped: a board held still, or a looping replay, adds
    nothing new.
    """

    def __init__(self, feed: LiveFeed, board, observations: Observations, *, min_corners: int = 6,
                 min_motion_px: float = 10.0, display_reduce: int = 4, factory: dict | None = None):
        self.feed = feed
        self.factory = factory or {}    # camera → FactoryCalibration: where to seek a far board in IR
        self.board = board
        self.observations = observations
        self.min_corners = min_corners
        self.min_motion_px = min_motion_px
        self.display_reduce = display_reduce
        self.collecting = False
        self.latest: dict[str, BoardView] = {}
        self.analysed = 0
        self.analysed_seq = 0           # the feed's sequence number of the last frameset analysed
        self.skipped_still = 0
        self.error = ""
        self._kept: list[dict[str, tuple[np.ndarray, np.ndarray]]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seen_seq = 0

    def start(self) -> "BoardWatcher":
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="gui-board-watcher", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def forget_kept(self) -> None:
        with self._lock:
            self._kept.clear()

    def views(self) -> dict[str, BoardView]:
        with self._lock:
            return dict(self.latest)

    def _run(self) -> None:
        from calibrate.targets import detect

        while not self._stop.is_set():
            seq, fs, _ = self.feed.snapshot()
            if fs is None or seq == self._seen_seq:
                self._stop.wait(0.02)
                continue
            self._seen_seq = seq
            found, shown, ir_seen = {}, {}, set()
            for cam, frame in fs.frames.items():
                ir = getattr(frame, "ir", None)       # rigs and sessions before IR frames have none
                if ir is not None:
                    self.observations.mark_ir_delivered(cam)
                img = decode_color(frame.color)
                if img is None:
                    continue
                try:
                    d = detect(self.board, img)
                except ValueError as e:         # a board that matches another spec: say so
                    self.error = str(e)
                    d = None
                r = self.display_reduce
                small = cv2.resize(img, (img.shape[1] // r, img.shape[0] // r), interpolation=cv2.INTER_AREA)
                if d is not None and len(d.ids) >= self.min_corners:
                    found[cam] = (d.ids, d.corners)
                    shown[cam] = BoardView(small, 1 / r, d.corners, d.ids)
                    if ir is not None and self._board_in_ir(cam, ir, d):
                        ir_seen.add(cam)
                else:
                    shown[cam] = BoardView(small, 1 / r, np.zeros((0, 2)), np.zeros(0, int))
            with self._lock:
                self.latest = shown
                self.analysed += 1
                self.analysed_seq = seq
                keep = bool(found) and self.collecting and not self._already_kept(found)
                if found and self.collecting and not keep:
                    self.skipped_still += 1
                if keep:
                    self._kept.append(found)
            if keep:
                self.observations.add(found, ir_seen)

    def _board_in_ir(self, cam: str, ir: np.ndarray, d) -> bool:
        # the detector the calibration itself uses, guided where the factory calibration puts
        # the board seen in colour: a far board's markers cannot be read in IR
        from calibrate.depth_camera import color_pose, detect_ir, ir_guess

        fac = self.factory.get(cam)
        T = color_pose(self.board, fac.color, d.ids, d.corners) if fac is not None else None
        try:
            found = detect_ir(self.board, ir, guess=ir_guess(fac, T) if T is not None else None)
        except ValueError:
            return False
        return found is not None and len(found[0]) >= self.min_corners

    def _already_kept(self, found: dict) -> bool:
        for prev in self._kept:
            if set(prev) != set(found):
                continue
            if all(_mean_shift_px(prev[c], found[c]) < self.min_motion_px for c in found):
                return True
        return False


def _mean_shift_px(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> float:
    ids_a, ca = a
    ids_b, cb = b
    common, ia, ib = np.intersect1d(ids_a, ids_b, return_indices=True)
    if len(common) < max(4, 0.5 * max(len(ids_a), len(ids_b))):
        return float("inf")
    return float(np.linalg.norm(ca[ia] - cb[ib], axis=1).mean())


@dataclass
class CalibrationState:
    phase: str = "idle"            # idle, solving, writing, comparing, done, failed
    started_s: float = float("nan")
    ended_s: float = float("nan")
    result: Any = None             # calibrate.rig.RigCalibration
    written: dict | None = None
    comparison: Any = None         # calibrate.compare.CompareReport
    previous: str = ""
    compare_error: str = ""
    error: str = ""


class CalibrationJob(_Job):
    """``calibrate.rig.calibrate_rig`` on collected views, ``write_calibration`` into
    ``out_dir`` and ``calibrate.compare.compare`` with the previous calibration, on a worker
    thread."""

    def __init__(self, observations: dict, intrinsics: dict, board, board_spec: str, out_dir: Path, *,
                 serials: dict | None = None, previous: Path | None = None, source: str = "station-gui",
                 config=None):
        self.observations = observations
        self.intrinsics = intrinsics
        self.board = board
        self.board_spec = board_spec
        self.out_dir = Path(out_dir)
        self.serials = serials
        self.previous = previous
        self.source = source
        self.config = config
        super().__init__(CalibrationState(), "gui-calibration")

    def _run(self) -> None:
        from calibrate.compare import compare
        from calibrate.rig import calibrate_rig, write_calibration

        try:
            self._set(phase="solving", started_s=time.monotonic())
            result = calibrate_rig(self.observations, self.intrinsics, self.board, config=self.config)
            self._set(phase="writing", result=result)
            written = write_calibration(result, self.out_dir, serials=self.serials, board_spec=self.board_spec,
                                        source=self.source)
            self._set(written=written)
            if self.previous is not None:
                self._set(phase="comparing", previous=str(self.previous))
                try:
                    self._set(comparison=compare(self.previous, written["calibration"]))
                except ValueError as e:     # an unreadable or unrelated previous calibration
                    self._set(compare_error=str(e))
            self._set(phase="done", ended_s=time.monotonic())
        except Exception as e:          # e.g. "cam2 never sees the board usably": shown as is
            self._set(phase="failed", error=str(e), ended_s=time.monotonic())


def calibration_dir_name(now: datetime | None = None) -> str:
    """A sortable folder name for a new calibration (UTC)."""
    return (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")


def latest_calibration(root: Path, *, before: str | None = None) -> Path | None:
    """The newest ``calibration.json`` under ``root/*/`` (folders sort by name), optionally
    only those whose folder name sorts before ``before``."""
    root = Path(root)
    if not root.is_dir():
        return None
    found = sorted(p for p in root.glob("*/calibration.json") if before is None or p.parent.name < before)
    return found[-1] if found else None
