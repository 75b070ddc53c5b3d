"""The Azure Kinect backend: daisy-chained devices through pyk4a, as a :class:`capture.device.Rig`.

This is the only module that imports pyk4a, and it does so lazily (on :func:`discover` or
:meth:`KinectRig.open`), so the station installs and tests without the Azure Kinect SDK.

What :meth:`KinectRig.open` does, in order:

1. Finds the devices (index → serial) and picks the ones the :class:`KinectConfig` names.
2. Gives each its role — the master by serial, the others subordinates (a lone device is
   standalone) — and checks the sync jacks against it: the master needs Sync Out connected and,
   in a chain, nothing in Sync In; every subordinate needs Sync In connected. A mismatch is a
   :class:`capture.device.DeviceError` naming the device's serial, before anything starts.
3. Configures every device identically — colour 1080p MJPEG, depth NFOV unbinned, the same
   frame rate, synchronised images only — except for the wired-sync mode and the depth delay
   ``depth_delay_off_color_usec = step·i − step·(n−1)/2`` (−240/−80/+80/+240 µs for four at the
   default 160 µs step), with ``subordinate_delay_off_master_usec = 0``: colour exposures
   coincide, the depth lasers never fire together.
4. Starts the subordinates first and the master last (the master's first sync pulse starts
   everyone), lets auto exposure and white balance settle for ``auto_exposure_settle_s``, then
   locks the same manual exposure, white balance, gain and power-line frequency on every device
   (manual exposure set before start can give dark frames).
5. Reads each device's IMU temperature and factory calibration (in OpenCV form, metres).

Iterating starts one reader thread per device; captures go through a queue into a
:class:`capture.assemble.FrameAssembler`, which groups them by device timestamp. A device that
fails or stops delivering for ``capture_timeout_s`` is reported gone (its frames are missing,
with why) and the others keep going.

pyk4a facts this relies on (pyk4a 1.5, checked against its source):

- ``PyK4A(config, device_id, thread_safe)``; with ``thread_safe=True`` (its default) every SDK
  call holds the GIL, so one reader blocked in ``get_capture`` would stall all the others and the
  consumer: the rig passes ``thread_safe=False`` (each thread uses its own device).
- ``sync_jack_status`` is ``(sync_in_connected, sync_out_connected)``.
- The power-line control takes the SDK's codes: 1 = 50 Hz, 2 = 60 Hz.
- ``capture.color`` in MJPG is the compressed frame as a 1-D uint8 array; ``capture.ir`` is the
  depth camera's active-IR image, (H, W) uint16 in the depth mode's geometry (576×640 for
  NFOV unbinned), delivered with every depth image.
- ``color_system_timestamp_nsec`` is on the clock of ``time.perf_counter_ns()``, not
  ``time.time_ns()``; the rig maps it onto the station's host clock (``time.time_ns()``).
- ``Calibration.get_extrinsic_parameters`` returns the translation in metres (pyk4a divides
  the SDK's millimetres by 1000, etiennedub/pyk4a#226); ``depth_to_color_3d`` works in mm.
"""
from __future__ import annotations

import dataclasses
import importlib
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np

from .assemble import FrameAssembler
from .device import (MIN_DEPTH_DELAY_STEP_USEC, CameraFrame, CameraInfo, DepthGeometry, DeviceError,
                     DeviceTimeout, FrameSet, RigInfo, Role, depth_delays_usec)
from calibrate.camera import FactoryCalibration, Intrinsics

__all__ = ["KinectConfig", "KinectRig", "discover", "COLOR_SIZE_PX", "DEPTH_SIZE_PX",
           "PYK4A_MISSING"]

log = logging.getLogger(__name__)

#: The message when pyk4a cannot be imported.
PYK4A_MISSING = "pyk4a is not installed: pip install 'station[kinect]' (needs the Azure Kinect SDK)"

#: (width, height) of colour at 1080p and of NFOV-unbinned depth, pixels.
COLOR_SIZE_PX = (1920, 1080)
DEPTH_SIZE_PX = (640, 576)

_FPS_CHOICES = (5, 15, 30)
_POWERLINE_CODE = {50: 1, 60: 2}            # K4A_COLOR_CONTROL_POWERLINE_FREQUENCY values
_WHITE_BALANCE_RANGE_K = (2500, 12500)      # the SDK's limits; it also wants multiples of 10
_GAIN_RANGE = (0, 255)
_IMU_TIMEOUT_MS = 500                       # the IMU runs at 1.6 kHz once started
_TEMPERATURE_REFRESH_S = 1.0
_HOST_CLOCK_SANITY_NSEC = 5_000_000_000     # a mapped host time further from now is not trusted


@dataclass(frozen=True)
class KinectConfig:
    """How the station drives its Azure Kinects (one per station config).

    Parameters
    ----------
    master_serial : str, optional
        Serial of the device whose Sync Out starts the chain. Required for more than one device;
        with one device it is optional (the device runs standalone).
    serials : sequence of str, optional
        The devices to use, in camera order (``cam0``, ``cam1``, …). Default: every connected
        device, the master as ``cam0`` and the others in the order the SDK enumerates them.
    fps : int
        Frame rate, 5, 15 or 30.
    depth_delay_step_usec : int
        Spacing of the depth exposures of consecutive cameras, µs; at least
        :data:`capture.device.MIN_DEPTH_DELAY_STEP_USEC` (160) so that no two lasers overlap.
    exposure_usec : int
        Manual colour exposure locked on every device, µs (at most one frame period). The
        firmware snaps it to its nearest supported step; each frame records the exposure the
        device reports.
    white_balance_k : int
        Manual white balance, kelvin: 2500…12500 in steps of 10.
    gain : int
        Manual colour gain, 0…255.
    powerline_hz : int
        Mains frequency for anti-flicker, 50 or 60.
    auto_exposure_settle_s : float
        How long auto exposure runs after start before the manual values are locked, s.
    capture_timeout_s : float
        A device that delivers nothing for this long is reported gone, s.
    ir : bool
        Keep the depth camera's IR image of every capture (``CameraFrame.ir``); calibration
        takes need it to find the board in the depth camera. Costs 0.74 MB per camera-frame.
    """
    master_serial: str | None = None
    serials: tuple[str, ...] | None = None
    fps: int = 30
    depth_delay_step_usec: int = MIN_DEPTH_DELAY_STEP_USEC
    exposure_usec: int = 10000
    white_balance_k: int = 4500
    gain: int = 128
    powerline_hz: int = 50
    auto_exposure_settle_s: float = 1.0
    capture_timeout_s: float = 2.0
    ir: bool = False

    def __post_init__(self):
        if self.master_serial is not None:
            object.__setattr__(self, "master_serial", str(self.master_serial))
        if self.serials is not None:
            serials = tuple(str(s) for s in ([self.serials] if isinstance(self.serials, str) else self.serials))
            if not serials:
                raise ValueError("serials is empty: leave it out to use every connected Kinect")
            dupes = sorted({s for s in serials if serials.count(s) > 1})
            if dupes:
                raise ValueError(f"serials lists {', '.join(dupes)} more than once")
            if self.master_serial is not None and self.master_serial not in serials:
                raise ValueError(f"master_serial {self.master_serial} is not among serials {list(serials)}")
            object.__setattr__(self, "serials", serials)
        if self.fps not in _FPS_CHOICES:
            raise ValueError(f"fps must be one of {_FPS_CHOICES}, got {self.fps}")
        if int(self.depth_delay_step_usec) != self.depth_delay_step_usec \
                or self.depth_delay_step_usec < MIN_DEPTH_DELAY_STEP_USEC:
            raise ValueError(f"depth_delay_step_usec must be a whole number ≥ {MIN_DEPTH_DELAY_STEP_USEC} µs "
                             f"(the depth lasers of two Kinects must fire at least that far apart), "
                             f"got {self.depth_delay_step_usec}")
        period_usec = 1e6 / self.fps
        if not 0 < self.exposure_usec <= period_usec:
            raise ValueError(f"exposure_usec must be in (0, {period_usec:.0f}] µs at {self.fps} fps, "
                             f"got {self.exposure_usec}")
        lo, hi = _WHITE_BALANCE_RANGE_K
        if not lo <= self.white_balance_k <= hi or self.white_balance_k % 10:
            raise ValueError(f"white_balance_k must be {lo}…{hi} K in steps of 10, got {self.white_balance_k}")
        lo, hi = _GAIN_RANGE
        if not lo <= self.gain <= hi:
            raise ValueError(f"gain must be {lo}…{hi}, got {self.gain}")
        if self.powerline_hz not in _POWERLINE_CODE:
            raise ValueError(f"powerline_hz must be 50 or 60, got {self.powerline_hz}")
        if not self.auto_exposure_settle_s >= 0:
            raise ValueError(f"auto_exposure_settle_s must be ≥ 0, got {self.auto_exposure_settle_s}")
        if not self.capture_timeout_s > 0:
            raise ValueError(f"capture_timeout_s must be > 0, got {self.capture_timeout_s}")
        if not isinstance(self.ir, bool):
            raise ValueError(f"ir must be true or false, got {self.ir!r}")

    @property
    def frame_period_usec(self) -> float:
        return 1e6 / self.fps

    def capture_settings(self) -> dict:
        """The settings a session manifest records (``SessionWriter(capture_settings=…)``)."""
        return {"exposure_usec": int(self.exposure_usec), "white_balance_k": int(self.white_balance_k),
                "gain": int(self.gain), "powerline_hz": int(self.powerline_hz),
                "depth_delay_step_usec": int(self.depth_delay_step_usec), "fps": int(self.fps),
                "ir": bool(self.ir)}

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["serials"] = list(self.serials) if self.serials is not None else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "KinectConfig":
        """From a station config's ``kinect`` section; unknown keys are refused."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown Kinect settings {unknown} (known: {sorted(names)})")
        return cls(**d)


# ---- pyk4a access ---------------------------------------------------------------------------------

def _pyk4a():
    """Import pyk4a (or the fake a test installed) on first use."""
    try:
        return importlib.import_module("pyk4a")
    except ModuleNotFoundError as e:
        if e.name == "pyk4a":
            raise DeviceError(PYK4A_MISSING) from None
        # pyk4a is there but its native part (k4a_module, libk4a) is not
        raise DeviceError(f"pyk4a could not load the Azure Kinect SDK ({e}): install the SDK "
                          "(libk4a1.4) and reinstall pyk4a") from None
    except (ImportError, OSError) as e:
        raise DeviceError(f"pyk4a could not load the Azure Kinect SDK ({e}): install the SDK "
                          "(libk4a1.4) and reinstall pyk4a") from None


def _why(e: BaseException) -> str:
    """pyk4a's exceptions usually carry no message: name the kind at least."""
    text = str(e).strip()
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def discover() -> list[tuple[int, str]]:
    """The connected Azure Kinects as (SDK index, serial), in the SDK's order.

    Each device is opened briefly to read its serial, so a device in use by another program
    raises :class:`capture.device.DeviceError` naming its index.
    """
    pk = _pyk4a()
    found = []
    for index in range(int(pk.connected_device_count())):
        device = pk.PyK4A(device_id=index)
        try:
            device.open()
        except pk.K4AException as e:
            raise DeviceError(f"Kinect at index {index} could not be opened ({_why(e)}): "
                              "is another program using it?") from None
        try:
            found.append((index, str(device.serial)))
        except pk.K4AException as e:
            raise DeviceError(f"Kinect at index {index}: could not read its serial ({_why(e)})") from None
        finally:
            device.close()
    return found


# ---- the rig --------------------------------------------------------------------------------------

@dataclass
class _Device:
    name: str
    index: int
    serial: str
    role: Role
    depth_delay_off_color_usec: int
    k4a: Any = None            # pyk4a.PyK4A
    opened: bool = False
    started: bool = False
    temperature_c: float = float("nan")

    def label(self) -> str:
        return f"Kinect {self.serial} ({self.name}, {self.role.value})"


@dataclass(frozen=True)
class _Gone:
    camera: str
    why: str


class KinectRig:
    """Daisy-chained Azure Kinects as a :class:`capture.device.Rig`.

    Parameters
    ----------
    config : KinectConfig
    sleep : callable, optional
        ``sleep(seconds)`` for the auto-exposure settle (tests pass a recorder).
    max_queued_frames : int, optional
        Captures that may wait for the consumer before new ones are dropped (and counted in
        ``host_dropped``); default two seconds of every camera's frames.

    ``ir`` (default ``config.ir``): whether frames carry the IR image; :meth:`set_ir` changes
    it from the next capture on, open or not (:func:`capture.record.record` calls it).

    Attributes (after :meth:`open`)
    -------------------------------
    info : RigInfo
    temperatures_c : dict of str → float
        IMU temperature per camera name at start, °C (NaN where unreadable); refreshed about
        once a second while iterating and carried by every :class:`CameraFrame`.
    locked_exposure_usec : dict of str → int
        The exposure each device reports after locking (the firmware snaps to its steps).
    host_dropped : dict of str → int
        Captures dropped on the host because the consumer fell behind.
    assembler : FrameAssembler or None
        The assembler of the current iteration (its ``stats`` say what was dropped or late).
    """

    def __init__(self, config: KinectConfig, *, sleep: Callable[[float], None] = time.sleep,
                 max_queued_frames: int | None = None):
        if not isinstance(config, KinectConfig):
            raise TypeError(f"config must be a KinectConfig, got {type(config).__name__}")
        self.config = config
        self.ir = bool(config.ir)
        self._warned_no_ir: set[str] = set()
        self._sleep = sleep
        self.info: RigInfo | None = None
        self.temperatures_c: dict[str, float] = {}
        self.locked_exposure_usec: dict[str, int] = {}
        self.host_dropped: dict[str, int] = {}
        self.assembler: FrameAssembler | None = None
        self._devices: list[_Device] = []
        self._pk = None
        self._open = False
        self._stop = threading.Event()        # the current iteration's; set by close()
        self._threads: list[threading.Thread] = []
        self._max_queued = int(max_queued_frames) if max_queued_frames else None
        self._perf_to_wall_nsec = 0

    # ---- Rig protocol ----------------------------------------------------------------------------

    def open(self) -> RigInfo:
        """Validate the chain, configure and start the devices, lock exposure (idempotent)."""
        if self._open:
            return self.info
        self._pk = _pyk4a()
        try:
            self._devices = self._plan(discover())
            self._open_devices()
            self._check_sync_jacks()
            factory = {d.name: self._factory_calibration(d) for d in self._devices}
            self._start_devices()
            self._lock_color_controls()
            self._read_temperatures()
            self._perf_to_wall_nsec = time.time_ns() - time.perf_counter_ns()
            self._drain()
        except BaseException:
            self._shutdown_devices()
            raise
        n = len(self._devices)
        self._max_queued = self._max_queued or max(8, 2 * self.config.fps * n)
        self.host_dropped = {d.name: 0 for d in self._devices}
        self.info = RigInfo("kinect", tuple(
            CameraInfo(d.name, d.serial, d.role, factory[d.name],
                       depth_delay_off_color_usec=d.depth_delay_off_color_usec,
                       subordinate_delay_off_master_usec=0) for d in self._devices),
            float(self.config.fps), color_resolution="1080P", color_format="MJPG",
            depth_mode="NFOV_UNBINNED")
        self._open = True
        return self.info

    def set_ir(self, enabled: bool) -> None:
        """Keep (or stop keeping) each capture's IR image, from the next capture on."""
        self.ir = bool(enabled)

    def __iter__(self) -> Iterator[FrameSet]:
        if not self._open:
            raise DeviceError("KinectRig is not open: call open() or use it as a context manager")
        # A new iteration replaces an abandoned one (a `for` left with break): one consumer.
        self._stop_readers()
        return self._run()

    def close(self) -> None:
        """Stop the readers, then the devices (master first); safe to call twice."""
        self._stop_readers()
        self._shutdown_devices()
        self._open = False

    def _stop_readers(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=self._poll_ms() / 1000 + 2.0)
            if t.is_alive():
                log.warning("reader %s did not stop in time", t.name)
        self._threads = []

    def __enter__(self) -> "KinectRig":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- open(), step by step ----------------------------------------------------------------------

    def _plan(self, found: list[tuple[int, str]]) -> list[_Device]:
        """Which devices, in which camera order, with which role and depth delay."""
        cfg = self.config
        if not found:
            raise DeviceError("no Azure Kinect found (pyk4a sees 0 devices): check USB and power")
        by_serial = {serial: index for index, serial in found}
        connected = ", ".join(s for _, s in found)
        if cfg.serials is not None:
            for serial in cfg.serials:
                if serial not in by_serial:
                    raise DeviceError(f"Kinect {serial} (from the station config) is not connected "
                                      f"(connected: {connected})")
            order = list(cfg.serials)
        else:
            order = [s for _, s in found]
        n = len(order)
        master = cfg.master_serial
        if master is not None and master not in by_serial:
            raise DeviceError(f"master Kinect {master} is not connected (connected: {connected})")
        if n > 1 and master is None:
            raise DeviceError(f"{n} Kinects connected ({connected}) but no master_serial configured: "
                              "name the device whose Sync Out starts the chain")
        if master is not None and master not in order:
            raise DeviceError(f"master Kinect {master} is not among the configured serials {order}")
        if cfg.serials is None and master is not None:
            order.remove(master)
            order.insert(0, master)
        delays = depth_delays_usec(n, int(cfg.depth_delay_step_usec))
        devices = []
        for i, serial in enumerate(order):
            role = Role.STANDALONE if n == 1 else (Role.MASTER if serial == master else Role.SUBORDINATE)
            devices.append(_Device(f"cam{i}", by_serial[serial], serial, role, delays[i]))
        return devices

    def _pyk4a_config(self, d: _Device):
        pk = self._pk
        sync = {Role.MASTER: pk.WiredSyncMode.MASTER, Role.SUBORDINATE: pk.WiredSyncMode.SUBORDINATE,
                Role.STANDALONE: pk.WiredSyncMode.STANDALONE}[d.role]
        return pk.Config(
            color_resolution=pk.ColorResolution.RES_1080P,
            color_format=pk.ImageFormat.COLOR_MJPG,
            depth_mode=pk.DepthMode.NFOV_UNBINNED,
            camera_fps=getattr(pk.FPS, f"FPS_{self.config.fps}"),
            synchronized_images_only=True,
            depth_delay_off_color_usec=int(d.depth_delay_off_color_usec),
            wired_sync_mode=sync,
            subordinate_delay_off_master_usec=0,
        )

    def _open_devices(self) -> None:
        pk = self._pk
        for d in self._devices:
            d.k4a = pk.PyK4A(config=self._pyk4a_config(d), device_id=d.index, thread_safe=False)
            try:
                d.k4a.open()
            except pk.K4AException as e:
                raise DeviceError(f"{d.label()}: could not be opened ({_why(e)})") from None
            d.opened = True
            serial = str(d.k4a.serial)
            if serial != d.serial:      # unplugged and replugged between discovery and now
                raise DeviceError(f"Kinect at index {d.index} is now {serial}, was {d.serial}: "
                                  "devices changed while opening; try again")

    def _check_sync_jacks(self) -> None:
        if len(self._devices) == 1:
            return
        pk = self._pk
        problems = []
        for d in self._devices:
            try:
                sync_in, sync_out = d.k4a.sync_jack_status
            except pk.K4AException as e:
                raise DeviceError(f"{d.label()}: could not read its sync jacks ({_why(e)})") from None
            if d.role is Role.MASTER:
                if not sync_out:
                    problems.append(f"master Kinect {d.serial} has nothing in Sync Out "
                                    "(cable it to the first subordinate's Sync In)")
                if sync_in:
                    problems.append(f"master Kinect {d.serial} has a cable in Sync In, so it is not "
                                    "the head of the chain (is master_serial right?)")
            elif not sync_in:
                problems.append(f"subordinate Kinect {d.serial} has nothing in Sync In "
                                "(cable it from the previous device's Sync Out)")
        if problems:
            raise DeviceError("sync chain does not match the station config: " + "; ".join(problems))

    def _factory_calibration(self, d: _Device) -> FactoryCalibration:
        pk = self._pk
        try:
            cal = d.k4a.calibration
            ct = pk.CalibrationType
            color = Intrinsics(*COLOR_SIZE_PX, np.asarray(cal.get_camera_matrix(ct.COLOR), dtype=np.float64),
                               np.asarray(cal.get_distortion_coefficients(ct.COLOR), dtype=np.float64))
            depth = Intrinsics(*DEPTH_SIZE_PX, np.asarray(cal.get_camera_matrix(ct.DEPTH), dtype=np.float64),
                               np.asarray(cal.get_distortion_coefficients(ct.DEPTH), dtype=np.float64))
            depth_to_color = _depth_to_color(cal, ct)
        except pk.K4AException as e:
            raise DeviceError(f"{d.label()}: could not read its factory calibration ({_why(e)})") from None
        except ValueError as e:
            raise DeviceError(f"{d.label()}: unusable factory calibration ({e})") from None
        return FactoryCalibration(color, depth, depth_to_color)

    def _start_devices(self) -> None:
        """Subordinates first, then the master, whose first sync pulse starts them all."""
        pk = self._pk
        order = ([d for d in self._devices if d.role is not Role.MASTER]
                 + [d for d in self._devices if d.role is Role.MASTER])
        for d in order:
            try:
                d.k4a.start()
            except pk.K4AException as e:
                raise DeviceError(f"{d.label()}: could not start ({_why(e)})") from None
            d.started = True

    def _lock_color_controls(self) -> None:
        """Auto exposure and white balance for a moment, then the same manual values everywhere."""
        pk = self._pk
        cfg = self.config
        for d in self._devices:
            try:
                d.k4a.exposure_mode_auto = True
                d.k4a.whitebalance_mode_auto = True
            except pk.K4AException as e:
                raise DeviceError(f"{d.label()}: could not enable auto exposure ({_why(e)})") from None
        if cfg.auto_exposure_settle_s > 0:
            self._sleep(cfg.auto_exposure_settle_s)
        for d in self._devices:
            try:
                # Power-line first: which exposures are flicker-free depends on it.
                d.k4a.powerline_frequency = _POWERLINE_CODE[cfg.powerline_hz]
                d.k4a.exposure = int(cfg.exposure_usec)
                d.k4a.whitebalance = int(cfg.white_balance_k)
                d.k4a.gain = int(cfg.gain)
            except pk.K4AException as e:
                raise DeviceError(f"{d.label()}: could not lock exposure/white balance/gain ({_why(e)})") from None
        self.locked_exposure_usec = {}
        for d in self._devices:
            try:
                self.locked_exposure_usec[d.name] = int(d.k4a.exposure)
            except pk.K4AException as e:
                log.warning("%s: could not read back the exposure (%s)", d.label(), _why(e))
        if len(set(self.locked_exposure_usec.values())) > 1:
            got = ", ".join(f"{name} {value} µs" for name, value in self.locked_exposure_usec.items())
            raise DeviceError(f"the Kinects did not lock the same exposure ({got}): check their firmware")
        for name, value in self.locked_exposure_usec.items():
            if value != cfg.exposure_usec:
                log.info("%s: exposure %d µs asked, the device runs %d µs", name, cfg.exposure_usec, value)

    def _read_temperatures(self) -> None:
        for d in self._devices:
            d.temperature_c = self._imu_temperature(d, _IMU_TIMEOUT_MS)
            self.temperatures_c[d.name] = d.temperature_c
            log.info("%s: IMU temperature %.1f °C", d.label(), d.temperature_c)

    def _imu_temperature(self, d: _Device, timeout_ms: int) -> float:
        try:
            sample = d.k4a.get_imu_sample(timeout=timeout_ms)
            return float(sample["temperature"]) if sample is not None else float("nan")
        except (self._pk.K4AException, KeyError, TypeError, ValueError):
            return float("nan")

    def _drain(self) -> None:
        """Discard captures queued in the SDK (the auto-exposure ones, or stale ones)."""
        pk = self._pk
        for d in self._devices:
            for _ in range(4 * self.config.fps):
                try:
                    d.k4a.get_capture(timeout=0)
                except pk.K4ATimeoutException:
                    break
                except pk.K4AException as e:
                    raise DeviceError(f"{d.label()}: capture failed ({_why(e)})") from None

    def _shutdown_devices(self) -> None:
        """Master first (the chain stops with its pulses), then the rest; errors are logged."""
        if not self._devices or self._pk is None:
            return
        pk = self._pk
        order = ([d for d in self._devices if d.role is Role.MASTER]
                 + [d for d in self._devices if d.role is not Role.MASTER])
        for d in order:
            if d.k4a is None:
                continue
            try:
                if d.started:
                    d.k4a.stop()           # stops cameras and IMU and closes the device
                elif d.opened:
                    d.k4a.close()
            except pk.K4AException as e:
                log.warning("%s: error while stopping (%s)", d.label(), _why(e))
            d.started = d.opened = False

    # ---- iteration ---------------------------------------------------------------------------------

    def _poll_ms(self) -> int:
        """How long one get_capture waits: short enough for close() to be prompt."""
        return int(max(10, min(250, self.config.capture_timeout_s * 1000 / 4)))

    def _run(self) -> Iterator[FrameSet]:
        self._drain_quietly()
        names = [d.name for d in self._devices]
        master_first = ([d.name for d in self._devices if d.role is not Role.SUBORDINATE]
                        + [d.name for d in self._devices if d.role is Role.SUBORDINATE])
        assembler = FrameAssembler(master_first, self.config.frame_period_usec)
        self.assembler = assembler
        self._stop = stop = threading.Event()
        frames: queue.Queue = queue.Queue()
        self._threads = [threading.Thread(target=self._reader, args=(d, frames, stop),
                                          name=f"kinect-{d.name}", daemon=True) for d in self._devices]
        for t in self._threads:
            t.start()
        live = set(names)
        while live:
            try:
                item = frames.get(timeout=0.1)
            except queue.Empty:
                if stop.is_set():
                    break
                continue
            if isinstance(item, _Gone):
                live.discard(item.camera)
                log.warning("%s is gone: %s", item.camera, item.why)
                yield from assembler.camera_gone(item.camera, item.why)
            else:
                yield from assembler.push(item)
        yield from assembler.flush()

    def _drain_quietly(self) -> None:
        try:
            self._drain()
        except DeviceError as e:      # the reader will meet the same fault and report it
            log.warning("%s", e)

    def _reader(self, d: _Device, frames: queue.Queue, stop: threading.Event) -> None:
        """One device's loop: captures → CameraFrames on the queue, until stop or failure."""
        pk = self._pk
        timeout_s = self.config.capture_timeout_s
        poll_ms = self._poll_ms()
        last_capture = time.monotonic()
        last_temperature = last_capture
        try:
            while not stop.is_set():
                try:
                    capture = d.k4a.get_capture(timeout=poll_ms)
                except pk.K4ATimeoutException:
                    waited = time.monotonic() - last_capture
                    if waited >= timeout_s:
                        raise DeviceTimeout(f"{d.label()}: timeout, no capture for {waited:.1f} s") from None
                    continue
                now = time.monotonic()
                last_capture = now
                if now - last_temperature >= _TEMPERATURE_REFRESH_S:
                    t = self._imu_temperature(d, 0)
                    if not math.isnan(t):
                        d.temperature_c = self.temperatures_c[d.name] = t
                    last_temperature = now
                frame = self._camera_frame(d, capture)
                if frames.qsize() >= self._max_queued:
                    self.host_dropped[d.name] += 1
                    continue
                frames.put(frame)
        except DeviceError as e:
            why = str(e)
        except pk.K4AException as e:
            why = f"{d.label()}: device error ({_why(e)})"
        except Exception as e:  # a bug must still end this camera visibly, not the thread silently
            log.exception("%s: reader failed", d.label())
            why = f"{d.label()}: reader failed ({_why(e)})"
        else:
            return
        if not stop.is_set():
            frames.put(_Gone(d.name, why))

    def _camera_frame(self, d: _Device, capture) -> CameraFrame:
        color = capture.color
        depth = capture.depth
        errors = []
        if color is None:
            errors.append("no colour image in the capture")
        if depth is None:
            errors.append("no depth image in the capture")
        color_bytes = None if color is None else np.asarray(color, dtype=np.uint8).tobytes()
        ir = None
        if self.ir and depth is not None:
            raw_ir = capture.ir
            if raw_ir is None:
                # Still a usable colour + depth frame; the journal shows it lacks IR. Said once
                # per device: at 30 fps a line per capture would bury everything else.
                if d.name not in self._warned_no_ir:
                    self._warned_no_ir.add(d.name)
                    log.warning("%s: captures without an IR image (first at %d µs); those frames are "
                                "recorded without IR", d.label(), int(capture.depth_timestamp_usec))
            else:
                # Own the pixels: the SDK's buffer goes back to its pool with the capture.
                ir = np.array(raw_ir, dtype=np.uint16, copy=True)
        host_nsec = self._host_nsec(getattr(capture, "color_system_timestamp_nsec", 0) if color is not None
                                    else getattr(capture, "depth_system_timestamp_nsec", 0))
        try:
            exposure_usec = int(capture.color_exposure_usec)
        except (AttributeError, self._pk.K4AException):
            exposure_usec = int(self.locked_exposure_usec.get(d.name, self.config.exposure_usec))
        color_ts = int(capture.color_timestamp_usec) if color is not None else 0
        depth_ts = int(capture.depth_timestamp_usec) if depth is not None else 0
        if color is None and depth is not None:
            color_ts = depth_ts - d.depth_delay_off_color_usec
        return CameraFrame(
            camera=d.name, color=color_bytes, depth=depth, depth_geometry=DepthGeometry.DEPTH_CAMERA,
            color_timestamp_usec=color_ts, depth_timestamp_usec=depth_ts, host_timestamp_nsec=host_nsec,
            exposure_usec=exposure_usec, temperature_c=d.temperature_c,
            error="; ".join(errors) or None, ir=ir)

    def _host_nsec(self, system_nsec: int) -> int:
        """The SDK's system timestamp (perf_counter clock) on the host clock (time.time_ns)."""
        now = time.time_ns()
        if not system_nsec:
            return now
        mapped = int(system_nsec) + self._perf_to_wall_nsec
        return mapped if abs(mapped - now) < _HOST_CLOCK_SANITY_NSEC else now


def rig_from_config(path=None) -> "KinectRig":
    """The Kinect rig of a station config file (JSON; its ``kinect`` object, or the whole file),
    or of the defaults when ``path`` is None."""
    import json
    from pathlib import Path
    if not path:
        return KinectRig(KinectConfig())
    try:
        station = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot read the station config ({e})") from None
    return KinectRig(KinectConfig.from_dict(station.get("kinect", station)))


def _depth_to_color(cal, ct) -> np.ndarray:
    """Depth-camera → colour-camera 4×4 in metres from a pyk4a Calibration.

    Uses ``get_extrinsic_parameters`` where this pyk4a has it (rotation row-major, translation
    in metres), else maps points through ``depth_to_color_3d`` (millimetres). The rotation is
    re-orthonormalised (the SDK works in float32).
    """
    get_extrinsics = getattr(cal, "get_extrinsic_parameters", None)
    if get_extrinsics is not None:
        rotation, translation = get_extrinsics(ct.DEPTH, ct.COLOR)
        R = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        t_m = np.asarray(translation, dtype=np.float64).reshape(3)
        # The two sensors sit ~32 mm apart in one housing: a norm above 1 is millimetres (a
        # pyk4a that passes the SDK's units through), never metres.
        if np.linalg.norm(t_m) > 1.0:
            t_m = t_m / 1000.0
    else:
        origin_mm = np.asarray(cal.depth_to_color_3d((0.0, 0.0, 0.0)), dtype=np.float64)
        axes_mm = [np.asarray(cal.depth_to_color_3d(tuple(1000.0 * e)), dtype=np.float64) - origin_mm
                   for e in np.eye(3)]
        R = np.column_stack(axes_mm) / 1000.0
        t_m = origin_mm / 1000.0
    u, _, vt = np.linalg.svd(R)
    R_orth = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    if np.abs(R_orth - R).max() > 1e-3 or np.linalg.det(R_orth) < 0:
        raise ValueError(f"depth→colour rotation is not a rotation: {R.round(4).tolist()}")
    T = np.eye(4)
    T[:3, :3] = R_orth
    T[:3, 3] = t_m
    return T
