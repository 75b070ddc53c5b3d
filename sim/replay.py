"""A rig that replays a recorded session, with the timing and faults of real Kinects.

:class:`ReplayRig` implements :class:`capture.device.Rig` on top of any session that
:func:`capture.session.open_session` reads:

- a station session with a spool: colour is the sensor's MJPEG bytes (or the decoded array the
  recording rig delivered) and depth the raw uint16 image in ``DepthGeometry.DEPTH_CAMERA``
  (or whatever geometry the journal records); the IR image too, for frames that have one
  (``CameraFrame.ir``; unless ``ir=False``);
- a published SceneHub4D scene, or a session without a spool: colour is the decoded BGR array
  of ``rgbd/…/rgb`` and depth ``trans_depth``, already registered and undistorted
  (``DepthGeometry.COLOR_UNDISTORTED``).

Timestamps are synthesised the way daisy-chained Azure Kinects produce them, from the capture
instant ``t = (n − 1) · 1e6 / fps`` µs of source frame ``n``:

- colour, camera k: ``start + t · (1 + drift_ppm[k]·1e-6) + jitter`` (jitter a few µs, uniform
  integers in ±``color_jitter_usec``), so all cameras agree up to jitter and their drift;
- depth, camera k: colour + the camera's ``depth_delay_off_color_usec``, exactly;
- host: ``host_start + t`` (ns) + a latency of ``host_latency_usec`` plus up to
  ``host_jitter_usec`` of jitter.

Jitter is drawn from a generator seeded by ``(seed, camera index, frame number)``, so a frame's
timestamps do not depend on which other frames are played or on the faults injected.

Faults are injected by source frame number (see :class:`Drop`, :class:`Stall`,
:class:`Disconnect`, :class:`TimestampJump`, :class:`Corrupt`, and :class:`sim.bump.Bump`: a
camera knocked, whose depth and colour are re-seen from its moved pose from then on).
"""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence, Union

import cv2
import numpy as np

from capture.device import (CameraFrame, CameraInfo, DepthGeometry, DeviceError, FrameSet, RigInfo, Role,
                            depth_delays_usec)
from calibrate.camera import FactoryCalibration, Intrinsics
from capture.session import Session, open_session

from .bump import Bump, bumped_pose, colour_maps, parse_bump, warp_depth

__all__ = ["ReplayRig", "Drop", "Stall", "Disconnect", "TimestampJump", "Corrupt", "Bump", "Fault",
           "corrupt_jpeg", "DEFAULT_FPS"]

#: The published SceneHub4D scenes are 30 fps and carry no manifest saying so.
DEFAULT_FPS = 30.0


@dataclass(frozen=True)
class Drop:
    """``camera`` delivers nothing for the source frames ``frames``."""
    camera: str
    frames: tuple[int, ...]

    def __post_init__(self):
        frames = (self.frames,) if isinstance(self.frames, (int, np.integer)) else self.frames
        object.__setattr__(self, "frames", tuple(int(n) for n in frames))


@dataclass(frozen=True)
class Stall:
    """``camera`` stops delivering for ``n_frames`` frames from ``start``, then comes back.

    Its device clock keeps running, so the returned frames carry ordinary device timestamps,
    but the host gets them late: the first by the stall's duration, then the backlog drains by
    ``drain_usec_per_frame`` per frame (default half a frame period).
    """
    camera: str
    start: int
    n_frames: int
    drain_usec_per_frame: float | None = None


@dataclass(frozen=True)
class Disconnect:
    """``camera`` is gone from source frame ``at`` on; the others keep going."""
    camera: str
    at: int


@dataclass(frozen=True)
class TimestampJump:
    """``camera``'s device clock jumps by ``jump_usec`` at source frame ``at`` (and stays)."""
    camera: str
    at: int
    jump_usec: int


@dataclass(frozen=True)
class Corrupt:
    """``camera``'s colour at source ``frame`` is a garbled MJPEG that does not decode; its
    depth is intact. The rig does not flag it (a Kinect does not either): a consumer that
    checks or decodes the JPEG finds it."""
    camera: str
    frame: int


Fault = Union[Drop, Stall, Disconnect, TimestampJump, Corrupt, Bump]


def corrupt_jpeg(data: bytes, rng: np.random.Generator) -> bytes:
    """A JPEG cut off before its scan data, followed by garbage, as a broken USB transfer
    leaves it; ``cv2.imdecode`` returns None for it.

    Cutting before the first start-of-scan marker matters: a JPEG truncated inside its scan
    still decodes (to a partly grey image) with only a warning from libjpeg.
    """
    sos = data.find(b"\xff\xda")
    head = data[:sos] if sos > 0 else data[: len(data) // 2]
    # No 0xFF bytes in the garbage, so it cannot form a marker that libjpeg would resync on.
    garbage = rng.integers(0, 0xFF, size=64, dtype=np.uint8).tobytes()
    return head + garbage


class ReplayRig:
    """Replays a session as a :class:`capture.device.Rig`.

    Parameters
    ----------
    session_path : path
        A station session or a published scene directory.
    realtime : bool
        Pace delivery to the frame rate (× ``speed``); by default frames come as fast as they
        can be read.
    speed : float
        Playback speed factor for ``realtime``; > 0. Timestamps always follow the source rate.
    faults : iterable of Fault
        Faults to inject, by source frame number.
    clock_drift_ppm : sequence of float, optional
        Per-camera device-clock drift in parts per million (default 0 for every camera).
    seed : int
        Seed for timestamp jitter and corrupt bytes.
    frames : iterable of int, optional
        Source frame numbers to play (default all), played in increasing order.
    camera_pose_dir, scene :
        Passed to :func:`capture.session.open_session` (a published scene needs its
        camera_pose folder for serials and intrinsics).
    fps : float, optional
        Frame rate; default the manifest's, or 30 for a published scene.
    color_jitter_usec : int
        Half-width of the uniform colour-timestamp jitter, µs.
    host_latency_usec, host_jitter_usec : float
        Host receive latency and its jitter (uniform in [0, jitter]), µs.
    start_timestamp_usec : int
        Device timestamp of source frame 1.
    host_start_nsec : int, optional
        Host time of source frame 1's capture; default ``time.time_ns()`` at :meth:`open`.
    length : int, optional
        Play this many framesets, numbered 1…length, cycling through the source frames (a
        long recording from a short session); faults and timestamps follow the output numbers.
    ir : bool
        Deliver the spooled IR image of frames that have one (default); False leaves
        ``CameraFrame.ir`` None and does not read the files. :meth:`set_ir` changes it.

    Notes
    -----
    The :class:`RigInfo` comes from ``session.json`` (backend set to "replay"). For a published
    scene it is synthesised: serials from the config JSON, cam0 master and the others
    subordinate, depth delays from :func:`capture.device.depth_delays_usec`. When colour and
    depth are replayed from ``rgbd/`` the frames are already undistorted and registered, so the
    factory calibration is replaced by what describes those pixels: the optimal (zero-distortion)
    intrinsics for colour and for depth, with an identity ``depth_to_color``.
    """

    def __init__(self, session_path: str | os.PathLike, *, realtime: bool = False,
                 speed: float = 1.0, faults: Iterable[Fault] = (),
                 clock_drift_ppm: Sequence[float] | None = None, seed: int = 0,
                 frames: Iterable[int] | None = None,
                 camera_pose_dir: str | os.PathLike | None = None, scene: str | None = None,
                 fps: float | None = None, color_jitter_usec: int = 2,
                 host_latency_usec: float = 3000.0, host_jitter_usec: float = 500.0,
                 start_timestamp_usec: int = 1_000_000, host_start_nsec: int | None = None,
                 length: int | None = None, ir: bool = True):
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        if fps is not None and not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        if color_jitter_usec < 0 or host_jitter_usec < 0 or host_latency_usec < 0:
            raise ValueError("jitter and latency must be ≥ 0")
        self.session_path = session_path
        self.realtime = bool(realtime)
        self.speed = float(speed)
        self.faults: tuple[Fault, ...] = tuple(faults)
        self._drift_arg = None if clock_drift_ppm is None else [float(p) for p in clock_drift_ppm]
        self.seed = int(seed)
        self._frames_arg = None if frames is None else sorted({int(n) for n in frames})
        self._camera_pose_dir = camera_pose_dir
        self._scene = scene
        self._fps_arg = fps
        self.color_jitter_usec = int(color_jitter_usec)
        self.host_latency_usec = float(host_latency_usec)
        self.host_jitter_usec = float(host_jitter_usec)
        self.start_timestamp_usec = int(start_timestamp_usec)
        self._host_start_arg = host_start_nsec
        if length is not None and length < 1:
            raise ValueError(f"length must be ≥ 1, got {length}")
        self.length = length
        self.ir = bool(ir)
        self.info: RigInfo | None = None
        self._open = False
        self._bump_maps: dict = {}

    # ---- Rig protocol ------------------------------------------------------------------------

    def open(self) -> RigInfo:
        """Open the session and return what the rig is (idempotent)."""
        if self.info is not None and self._open:
            return self.info
        session = open_session(self.session_path, camera_pose_dir=self._camera_pose_dir,
                               scene=self._scene)
        self._session = session
        self._from_spool = session.has_spool
        self.info = self._rig_info(session)
        names = [c.name for c in self.info.cameras]
        self._check_faults(names)
        drift = self._drift_arg if self._drift_arg is not None else [0.0] * len(names)
        if len(drift) != len(names):
            raise ValueError(f"clock_drift_ppm has {len(drift)} values for {len(names)} cameras")
        self._drift_ppm = dict(zip(names, drift))
        if self._from_spool:
            self._available = {c: set(session.spool_frames(c)) for c in names}
        else:
            self._available = {c: set(session.camera_frames(c)) for c in names}
        source = sorted(set().union(*self._available.values()))
        if self._frames_arg is None:
            self._play = source
        else:
            unknown = sorted(set(self._frames_arg) - set(source))
            if unknown:
                raise ValueError(f"{session.root}: frames {unknown} are not in the session "
                                 f"(it has {source[0] if source else '-'}…{source[-1] if source else '-'})")
            self._play = self._frames_arg
        self._journal = self._journal_by_frame(session) if self._from_spool else {}
        self._host_start_nsec = (time.time_ns() if self._host_start_arg is None
                                 else int(self._host_start_arg))
        self._open = True
        return self.info

    def set_ir(self, enabled: bool) -> None:
        """Deliver (or not) the spooled IR images, from the next frameset on."""
        self.ir = bool(enabled)

    def __iter__(self) -> Iterator[FrameSet]:
        if not self._open:
            raise DeviceError("ReplayRig is not open: call open() or use it as a context manager")
        return self._run()

    def close(self) -> None:
        """Stop delivering; an iteration in progress ends at the next frameset."""
        self._open = False

    def __enter__(self) -> "ReplayRig":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- setup -------------------------------------------------------------------------------

    @property
    def frame_numbers(self) -> list[int]:
        """Source frame numbers that will be played (after :meth:`open`)."""
        return list(self._play)

    def _rig_info(self, session: Session) -> RigInfo:
        if session.rig is not None:
            fps = self._fps_arg or session.rig.fps
            info = dataclasses.replace(session.rig, backend="replay", fps=float(fps))
            if self._from_spool:
                return info
            cameras = tuple(dataclasses.replace(c, factory=_registered_factory(session, c.name))
                            for c in info.cameras)
            return dataclasses.replace(info, cameras=cameras, color_format="BGR24")
        names = session.camera_names
        delays = depth_delays_usec(len(names))
        cameras = []
        for i, name in enumerate(names):
            role = Role.STANDALONE if len(names) == 1 else (Role.MASTER if i == 0 else Role.SUBORDINATE)
            cameras.append(CameraInfo(name, session.cameras[name].serial, role,
                                      _registered_factory(session, name),
                                      depth_delay_off_color_usec=delays[i]))
        return RigInfo("replay", tuple(cameras), float(self._fps_arg or DEFAULT_FPS),
                       color_format="BGR24")

    def _check_faults(self, names: list[str]) -> None:
        for f in self.faults:
            if not isinstance(f, (Drop, Stall, Disconnect, TimestampJump, Corrupt, Bump)):
                raise TypeError(f"not a fault: {f!r}")
            if f.camera not in names:
                raise ValueError(f"fault {f!r} names camera {f.camera!r}; the rig has {names}")
            if isinstance(f, Stall) and f.n_frames < 1:
                raise ValueError(f"fault {f!r}: n_frames must be ≥ 1")

    @staticmethod
    def _journal_by_frame(session: Session) -> dict[tuple[int, str], dict]:
        out = {}
        for rec in session.journal():
            for cam, entry in (rec.get("cameras") or {}).items():
                if isinstance(entry, dict):
                    out[(rec["index"], cam)] = entry
        return out

    # ---- timing ------------------------------------------------------------------------------

    def _capture_time_usec(self, n: int) -> float:
        return (n - 1) * self.info.frame_period_usec

    def _device_timestamp_usec(self, cam: str, k: int, n: int) -> int:
        t = self._capture_time_usec(n)
        rng = np.random.default_rng((self.seed, k, n))
        jitter = int(rng.integers(-self.color_jitter_usec, self.color_jitter_usec + 1))
        jump = sum(f.jump_usec for f in self.faults
                   if isinstance(f, TimestampJump) and f.camera == cam and n >= f.at)
        drift = 1.0 + self._drift_ppm[cam] * 1e-6
        return int(round(self.start_timestamp_usec + t * drift)) + jitter + int(jump)

    def _host_timestamp_nsec(self, cam: str, k: int, n: int) -> int:
        # A second, independent stream so host jitter does not correlate with device jitter.
        rng = np.random.default_rng((self.seed, k, n, 1))
        latency_usec = self.host_latency_usec + rng.uniform(0.0, self.host_jitter_usec)
        t_usec = self._capture_time_usec(n) + latency_usec + self._backlog_usec(cam, n)
        return self._host_start_nsec + int(round(t_usec * 1000))

    def _backlog_usec(self, cam: str, n: int) -> float:
        period = self.info.frame_period_usec
        late = 0.0
        for f in self.faults:
            if isinstance(f, Stall) and f.camera == cam:
                back = f.start + f.n_frames  # first frame delivered after the stall
                if n >= back:
                    drain = f.drain_usec_per_frame if f.drain_usec_per_frame is not None else period / 2
                    late = max(late, f.n_frames * period - (n - back) * drain)
        return late

    def _missing_reason(self, cam: str, n: int, expected_usec: int) -> str | None:
        for f in self.faults:
            if isinstance(f, Disconnect) and f.camera == cam and n >= f.at:
                return "disconnected"
        for f in self.faults:
            if isinstance(f, Stall) and f.camera == cam and f.start <= n < f.start + f.n_frames:
                return f"stalled (expected device timestamp {expected_usec} usec)"
        for f in self.faults:
            if isinstance(f, Drop) and f.camera == cam and n in f.frames:
                return f"dropped (expected device timestamp {expected_usec} usec)"
        if self._source_frame(n) not in self._available[cam]:
            return "not in the source session"
        return None

    # ---- delivery ----------------------------------------------------------------------------

    def _source_frame(self, n: int) -> int:
        """The source frame played as output frame ``n`` (``length`` cycles the source)."""
        return n if self.length is None else self._play[(n - 1) % len(self._play)]

    def _run(self) -> Iterator[FrameSet]:
        wall_start = None
        period_s = self.info.frame_period_usec * 1e-6
        for n in (self._play if self.length is None else range(1, self.length + 1)):
            if not self._open:
                return
            if self.realtime:
                if wall_start is None:
                    wall_start = time.monotonic()
                due = wall_start + (n - (self._play[0] if self.length is None else 1)) * period_s / self.speed
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            yield self._frameset(n)

    def _frameset(self, n: int) -> FrameSet:
        frames: dict[str, CameraFrame] = {}
        missing: dict[str, str] = {}
        for k, cam in enumerate(c.name for c in self.info.cameras):
            color_ts = self._device_timestamp_usec(cam, k, n)
            reason = self._missing_reason(cam, n, color_ts)
            if reason is not None:
                missing[cam] = reason
                continue
            frames[cam] = self._camera_frame(cam, k, n, color_ts)
        return FrameSet(index=n, frames=frames, missing=missing)

    def _camera_frame(self, cam: str, k: int, n: int, color_ts: int) -> CameraFrame:
        info = self.info.camera(cam)
        src = self._source_frame(n)
        ir = None
        if self._from_spool:
            color, depth = self._session.read_spool(cam, src)
            if self.ir:
                ir = self._session.read_spool_ir(cam, src)
            entry = self._journal.get((src, cam), {})
            geometry = DepthGeometry(entry.get("depth_geometry", DepthGeometry.DEPTH_CAMERA.value))
            exposure_usec = int(entry.get("exposure_usec") or self._default_exposure_usec())
            temperature = entry.get("temperature_c")
            temperature_c = float("nan") if temperature is None else float(temperature)
        else:
            color = self._session.read_rgb(cam, src)
            depth_file = self._session.root / "rgbd" / cam / "trans_depth" / f"{src}_depth.png"
            depth = self._session.read_depth(cam, src) if depth_file.exists() else None
            geometry = DepthGeometry.COLOR_UNDISTORTED
            exposure_usec = self._default_exposure_usec()
            temperature_c = float("nan")
        if any(isinstance(f, Bump) and f.camera == cam and n >= f.frameset for f in self.faults):
            color, depth = self._bumped(cam, n, color, depth)
        if any(isinstance(f, Corrupt) and f.camera == cam and f.frame == n for f in self.faults):
            color = self._corrupted(color, k, n)
        return CameraFrame(
            camera=cam, color=color, depth=depth, depth_geometry=geometry,
            color_timestamp_usec=color_ts,
            depth_timestamp_usec=color_ts + int(info.depth_delay_off_color_usec),
            host_timestamp_nsec=self._host_timestamp_nsec(cam, k, n),
            exposure_usec=exposure_usec, temperature_c=temperature_c, ir=ir)

    def _bumped(self, cam: str, n: int, color, depth):
        """The frame as the knocked unit would have seen it (:func:`sim.bump.warp_depth`,
        :func:`sim.bump.colour_maps`; the directions drawn from the replay's seed)."""
        bumps = [f for f in self.faults if isinstance(f, Bump)]
        D = bumped_pose(np.eye(4), cam, n, bumps, self.seed)        # the colour camera's change
        fc = self.info.camera(cam).factory
        d2c = fc.depth_to_color
        D_depth = np.linalg.inv(d2c) @ D @ d2c
        if depth is not None:
            depth = warp_depth(depth, fc.depth, D_depth)
        if color is not None:
            key = (cam, D.tobytes())
            if key not in self._bump_maps:
                valid = depth[depth > 0] if depth is not None else np.zeros(0)
                self._bump_maps[key] = colour_maps(fc.color, D, float(np.median(valid)) * 1e-3 if len(valid) else 3.0)
            encoded = isinstance(color, (bytes, bytearray, memoryview))
            img = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR) if encoded else color
            if img is not None:
                img = cv2.remap(img, *self._bump_maps[key], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                if encoded:
                    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])
                    color = buf.tobytes() if ok else color
                else:
                    color = img
        return color, depth

    def _default_exposure_usec(self) -> int:
        manifest = self._session.manifest or {}
        return int((manifest.get("capture") or {}).get("exposure_usec") or 0)

    def _corrupted(self, color: bytes | np.ndarray | None, k: int, n: int) -> bytes:
        if color is None or not isinstance(color, (bytes, bytearray, memoryview)):
            image = color if color is not None else np.zeros((8, 8, 3), np.uint8)
            ok, buf = cv2.imencode(".jpg", image)
            if not ok:
                raise DeviceError(f"replay: could not JPEG-encode frame {n} of camera {k}")
            color = buf.tobytes()
        return corrupt_jpeg(bytes(color), np.random.default_rng((self.seed, k, n, 2)))


def _registered_factory(session: Session, cam: str) -> FactoryCalibration:
    """The calibration that describes undistorted, colour-registered frames of ``cam``."""
    opt = session.cameras[cam].optimal
    pinhole = Intrinsics(opt.width_px, opt.height_px, opt.K, np.zeros(8))
    return FactoryCalibration(color=pinhole, depth=pinhole, depth_to_color=np.eye(4))


_FAULT_SYNTAX = ("drop:CAM:N[,N…]", "stall:CAM:START:COUNT", "disconnect:CAM:AT", "jump:CAM:AT:USEC",
                 "corrupt:CAM:N", "bump:CAM:DEGdeg:MMmm@N")


def parse_fault(spec: str) -> Fault:
    """A fault from its command-line form, e.g. ``drop:cam2:5,6`` or ``jump:cam1:10:5000``."""
    parts = spec.split(":")
    kind, args = parts[0], parts[1:]
    try:
        if kind == "drop" and len(args) == 2:
            return Drop(args[0], tuple(int(x) for x in args[1].split(",")))
        if kind == "stall" and len(args) == 3:
            return Stall(args[0], int(args[1]), int(args[2]))
        if kind == "disconnect" and len(args) == 2:
            return Disconnect(args[0], int(args[1]))
        if kind == "jump" and len(args) == 3:
            return TimestampJump(args[0], int(args[1]), int(args[2]))
        if kind == "corrupt" and len(args) == 2:
            return Corrupt(args[0], int(args[1]))
        if kind == "bump" and len(args) == 3:
            return parse_bump(":".join(args))
    except ValueError:
        pass
    raise ValueError(f"fault {spec!r} is not one of: {', '.join(_FAULT_SYNTAX)}")


def replay_report(session_path, *, faults: Sequence[Fault] = (), **rig_options) -> dict:
    """Replay a whole session and summarise what the rig delivered: per camera frames (and
    how many carried IR), missing frames and why, undecodable colour, and the sync checks
    (spread, stagger)."""
    from capture.health import check_sync

    t0 = time.perf_counter()
    with ReplayRig(session_path, faults=faults, **rig_options) as rig:
        info = rig.info
        per_cam = {c.name: {"delivered": 0, "with_ir": 0, "missing": {}, "undecodable_color": []}
                   for c in info.cameras}
        n_sets = n_complete = 0
        spreads, sync_problems = [], []
        for fs in rig:
            n_sets += 1
            n_complete += fs.complete
            for cam, why in fs.missing.items():
                key = why.split(":")[0].split(" (")[0]
                per_cam[cam]["missing"][key] = per_cam[cam]["missing"].get(key, 0) + 1
            for cam, f in fs.frames.items():
                per_cam[cam]["delivered"] += 1
                per_cam[cam]["with_ir"] += f.ir is not None
                if f.color_is_encoded and cv2.imdecode(np.frombuffer(f.color, np.uint8), cv2.IMREAD_REDUCED_COLOR_8) is None:
                    per_cam[cam]["undecodable_color"].append(fs.index)
            rep = check_sync(fs, info)
            spreads.append(rep.spread_usec)
            if not rep:
                sync_problems.extend(f"frameset {fs.index}: {p}" for p in rep.problems)
    seconds = time.perf_counter() - t0
    return {"session": str(session_path), "framesets": n_sets, "complete": n_complete,
            "seconds": round(seconds, 3), "framesets_per_s": round(n_sets / seconds, 1) if seconds else None,
            "max_color_spread_usec": int(max(spreads)) if spreads else 0,
            "depth_delays_usec": {c.name: c.depth_delay_off_color_usec for c in info.cameras},
            "cameras": per_cam, "sync_problems": sync_problems}
