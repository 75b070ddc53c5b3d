"""A fake of the pyk4a 1.5 API surface the Kinect backend uses, with daisy-chain behaviour.

Names, signatures, enum values and units follow pyk4a 1.5 (``pyk4a/config.py``, ``pyk4a.py``,
``capture.py``, ``calibration.py``, ``errors.py``); behind them is a small state machine of
the SDK instead of ``k4a_module``:

- ``connected_device_count()`` and ``PyK4A(config, device_id, thread_safe)``; ``open()`` fails
  for an unknown index or a device another handle holds; ``serial``, ``sync_jack_status``
  (``(sync_in, sync_out)``), the colour controls, ``calibration`` and ``get_imu_sample`` need an
  opened device, as in pyk4a.
- ``start()`` validates the configuration as the SDK does (a master needs Sync Out, a
  subordinate Sync In; delays within a frame period; ``subordinate_delay_off_master_usec`` only
  for subordinates) and starts cameras and IMU; ``stop()`` also closes the device.
- Frames come in real time from the chain's clock: a master's start starts every subordinate
  that is already running (one started later misses the frames before its start); a
  standalone device runs on its own. ``get_capture(timeout)`` (ms; 0 polls, −1 waits) returns
  the oldest queued capture, dropping the oldest beyond ``queue_size``, or raises
  ``K4ATimeoutException``. Colour device timestamps are equal across the chain; depth = colour
  + the device's ``depth_delay_off_color_usec``; system timestamps are on the bus's clock
  (:class:`PerfClock`, the real SDK's ``time.perf_counter_ns()``, unless a test injects
  another, e.g. :class:`ManualClock`, on which frames come without waiting); colour in MJPG is a 1-D uint8 JPEG buffer; ``ir`` is the
  depth camera's (H, W) uint16 active-IR image (:func:`fake_ir_image`), made when first read.
- Faults per serial (:class:`Fault`): after some captures, time out forever or fail.

Every call that matters is appended to :attr:`FakeK4A.log` as a tuple, e.g.
``("start", serial)``, ``("color_control", serial, "EXPOSURE_TIME_ABSOLUTE", "MANUAL", 8000)``,
so tests can assert order.

It is a pytest plugin (registered in ``tests/conftest.py``): the :func:`fake_k4a` fixture
installs a fresh bus as ``pyk4a`` for one test — ``bus = fake_k4a(devices, clock=…, **options)``
— through pytest's ``monkeypatch``. Each bus is its own ``pyk4a`` module object: nothing is
kept in this module between tests.
"""
from __future__ import annotations

import functools
import sys
import threading
import time
import types
from dataclasses import dataclass, field
from enum import IntEnum
from functools import lru_cache
from typing import Optional, Tuple

import cv2
import numpy as np
import pytest

__all__ = [
    "FPS", "ImageFormat", "DepthMode", "ColorResolution", "WiredSyncMode", "ColorControlCommand",
    "ColorControlMode", "Config", "CalibrationType", "Calibration", "PyK4A", "PyK4ACapture",
    "K4AException", "K4ATimeoutException",
    # fake-only
    "FakeK4A", "FakeDevice", "Fault", "install", "fake_k4a", "PerfClock", "ManualClock", "fake_ir_image",
    "FAKE_IR_DN_AT_1M",
]
_PYK4A_API = ("FPS", "ImageFormat", "DepthMode", "ColorResolution", "WiredSyncMode", "ColorControlCommand",
              "ColorControlMode", "Config", "CalibrationType", "Calibration", "PyK4ACapture", "K4AException",
              "K4ATimeoutException")


class PerfClock:
    """The SDK's clock: ``time.perf_counter`` seconds, and a real sleep."""

    def now_s(self) -> float:
        return time.perf_counter()

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


class ManualClock:
    """A clock that moves only when slept on or :meth:`advance`d, so frame timing is exact and
    nothing waits. For one thread: two sleeping threads would each move it."""

    def __init__(self, start_s: float = 1000.0):
        self.t_s = float(start_s)

    def now_s(self) -> float:
        return self.t_s

    def sleep(self, seconds: float) -> None:
        self.t_s += max(0.0, seconds)

    def advance(self, seconds: float) -> None:
        self.t_s += seconds


# ---- pyk4a/config.py ------------------------------------------------------------------------------

class FPS(IntEnum):
    FPS_5 = 0
    FPS_15 = 1
    FPS_30 = 2


class ImageFormat(IntEnum):
    COLOR_MJPG = 0
    COLOR_NV12 = 1
    COLOR_YUY2 = 2
    COLOR_BGRA32 = 3
    DEPTH16 = 4
    IR16 = 5
    CUSTOM8 = 6
    CUSTOM16 = 7
    CUSTOM = 8


class DepthMode(IntEnum):
    OFF = 0
    NFOV_2X2BINNED = 1
    NFOV_UNBINNED = 2
    WFOV_2X2BINNED = 3
    WFOV_UNBINNED = 4
    PASSIVE_IR = 5


class ColorResolution(IntEnum):
    OFF = 0
    RES_720P = 1
    RES_1080P = 2
    RES_1440P = 3
    RES_1536P = 4
    RES_2160P = 5
    RES_3072P = 6


class WiredSyncMode(IntEnum):
    STANDALONE = 0
    MASTER = 1
    SUBORDINATE = 2


class ColorControlCommand(IntEnum):
    EXPOSURE_TIME_ABSOLUTE = 0
    AUTO_EXPOSURE_PRIORITY = 1  # deprecated
    BRIGHTNESS = 2
    CONTRAST = 3
    SATURATION = 4
    SHARPNESS = 5
    WHITEBALANCE = 6
    BACKLIGHT_COMPENSATION = 7
    GAIN = 8
    POWERLINE_FREQUENCY = 9


class ColorControlMode(IntEnum):
    AUTO = 0
    MANUAL = 1


class Config:
    def __init__(
        self,
        color_resolution: ColorResolution = ColorResolution.RES_720P,
        color_format: ImageFormat = ImageFormat.COLOR_BGRA32,
        depth_mode: DepthMode = DepthMode.NFOV_UNBINNED,
        camera_fps: FPS = FPS.FPS_30,
        synchronized_images_only: bool = True,
        depth_delay_off_color_usec: int = 0,
        wired_sync_mode: WiredSyncMode = WiredSyncMode.STANDALONE,
        subordinate_delay_off_master_usec: int = 0,
        disable_streaming_indicator: bool = False,
    ):
        self.color_resolution = color_resolution
        self.color_format = color_format
        self.depth_mode = depth_mode
        self.camera_fps = camera_fps
        self.synchronized_images_only = synchronized_images_only
        self.depth_delay_off_color_usec = depth_delay_off_color_usec
        self.wired_sync_mode = wired_sync_mode
        self.subordinate_delay_off_master_usec = subordinate_delay_off_master_usec
        self.disable_streaming_indicator = disable_streaming_indicator
        assert self.subordinate_delay_off_master_usec >= 0

    def unpack(self) -> Tuple[ImageFormat, ColorResolution, DepthMode, FPS, bool, int, WiredSyncMode, int, bool]:
        return (
            self.color_format,
            self.color_resolution,
            self.depth_mode,
            self.camera_fps,
            self.synchronized_images_only,
            self.depth_delay_off_color_usec,
            self.wired_sync_mode,
            self.subordinate_delay_off_master_usec,
            self.disable_streaming_indicator,
        )


# ---- pyk4a/errors.py ------------------------------------------------------------------------------

class K4AException(Exception):
    pass


class K4ATimeoutException(K4AException):
    pass


# ---- the fake SDK state ---------------------------------------------------------------------------

_FPS_HZ = {FPS.FPS_5: 5, FPS.FPS_15: 15, FPS.FPS_30: 30}
_RESOLUTION_PX = {ColorResolution.RES_720P: (1280, 720), ColorResolution.RES_1080P: (1920, 1080),
                  ColorResolution.RES_1440P: (2560, 1440), ColorResolution.RES_1536P: (2048, 1536),
                  ColorResolution.RES_2160P: (3840, 2160), ColorResolution.RES_3072P: (4096, 3072)}
_DEPTH_PX = {DepthMode.NFOV_2X2BINNED: (320, 288), DepthMode.NFOV_UNBINNED: (640, 576),
             DepthMode.WFOV_2X2BINNED: (512, 512), DepthMode.WFOV_UNBINNED: (1024, 1024),
             DepthMode.PASSIVE_IR: (1024, 1024)}


@dataclass(frozen=True)
class Fault:
    """After ``after_captures`` captures the device times out forever ("timeout") or fails
    every call ("error")."""
    kind: str
    after_captures: int


@dataclass
class FakeDevice:
    """One Azure Kinect on the bus. Intrinsics are normalised like the SDK's raw calibration
    (cx, cy, fx, fy as fractions of width/height) and converted per mode."""
    serial: str
    sync_in: bool = False
    sync_out: bool = False
    temperature_c: float = 30.0
    color_norm: tuple = (0.4996, 0.5088, 0.4780, 0.8499)
    color_dist: tuple = (0.330, -2.489, -1.62e-4, -1.29e-4, 1.454, 0.209, -2.303, 1.375)
    depth_norm: tuple = (0.5200, 0.5292, 0.7884, 0.8762)
    depth_dist: tuple = (0.548, -0.021, 2.06e-5, -7.2e-5, -0.00265, 0.8897, 0.0861, -0.0139)
    depth_to_color_R: tuple = ((0.9999992, 0.0011818, -0.0004481),
                               (-0.0011388, 0.9962806, 0.0861603),
                               (0.0005483, -0.0861598, 0.9962812))
    depth_to_color_t_mm: tuple = (-32.0834, -2.2054, 3.8837)
    fault: Fault | None = None
    depth_mm: int = 1500
    ir: bool = True               # False: captures without an IR image (capture.ir is None)
    # runtime
    holder: object = field(default=None, repr=False)
    config: Config | None = field(default=None, repr=False)
    running: bool = False
    start_time: float | None = None
    controls: dict = field(default_factory=dict, repr=False)
    delivered: int = 0
    next_frame: int = 0
    jpeg: bytes = field(default=b"", repr=False)


class FakeK4A:
    """The bus: devices in SDK index order, the chain's clock and the call log."""

    def __init__(self, devices, *, queue_size: int = 60, extrinsics_api: bool = True,
                 latency_usec: int = 2000, timestamp_origin_usec: int = 500_000, clock=None):
        self.devices: list[FakeDevice] = list(devices)
        self.clock = clock if clock is not None else PerfClock()
        self.queue_size = int(queue_size)
        self.extrinsics_api = bool(extrinsics_api)
        self.latency_usec = int(latency_usec)
        self.timestamp_origin_usec = int(timestamp_origin_usec)
        self.log: list[tuple] = []
        self.lock = threading.RLock()
        self.chain_t0: float | None = None      # clock.now_s() of the master's start
        for k, d in enumerate(self.devices):
            d.controls = {c: (ColorControlMode.AUTO, 0) for c in ColorControlCommand}
            d.controls[ColorControlCommand.EXPOSURE_TIME_ABSOLUTE] = (ColorControlMode.AUTO, 15625)
            d.controls[ColorControlCommand.WHITEBALANCE] = (ColorControlMode.AUTO, 4200)
            d.controls[ColorControlCommand.POWERLINE_FREQUENCY] = (ColorControlMode.MANUAL, 2)
            img = np.full((18, 32, 3), (40 * k % 256, 80, 200 - 30 * k % 200), np.uint8)
            ok, buf = cv2.imencode(".jpg", img)
            assert ok
            d.jpeg = buf.tobytes()

    def record(self, *entry) -> None:
        with self.lock:
            self.log.append(entry)

    def device(self, serial: str) -> FakeDevice:
        for d in self.devices:
            if d.serial == serial:
                return d
        raise KeyError(serial)

    def events(self, kind: str) -> list[tuple]:
        return [e for e in self.log if e[0] == kind]


def install(monkeypatch, devices, **options) -> FakeK4A:
    """Make ``import pyk4a`` give a fake on a fresh bus of ``devices`` (options: :class:`FakeK4A`'s)
    until the test ends; returns the bus."""
    bus = FakeK4A(devices, **options)
    module = types.ModuleType("pyk4a", "fake pyk4a 1.5 (tests/fake_pyk4a.py)")
    for name in _PYK4A_API:
        setattr(module, name, globals()[name])
    module.PyK4A = type("PyK4A", (PyK4A,), {"_bus": bus})
    module.connected_device_count = lambda: len(bus.devices)
    monkeypatch.setitem(sys.modules, "pyk4a", module)
    return bus


@pytest.fixture
def fake_k4a(monkeypatch):
    """``fake_k4a(devices, clock=…, **options)``: the fake pyk4a installed for this test on a
    fresh bus of ``devices``, which it returns."""
    return functools.partial(install, monkeypatch)


# ---- pyk4a/calibration.py -------------------------------------------------------------------------

class CalibrationType(IntEnum):
    UNKNOWN = -1
    DEPTH = 0
    COLOR = 1
    GYRO = 2
    ACCEL = 3
    NUM = 4


def _f32(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float32).astype(np.float64)


class Calibration:
    def __init__(self, handle: object, depth_mode: DepthMode, color_resolution: ColorResolution,
                 thread_safe: bool = True):
        self._calibration_handle: FakeDevice = handle
        self.thread_safe = thread_safe
        self._depth_mode = depth_mode
        self._color_resolution = color_resolution

    @property
    def depth_mode(self) -> DepthMode:
        return self._depth_mode

    @property
    def color_resolution(self) -> ColorResolution:
        return self._color_resolution

    def _intrinsics(self, camera: CalibrationType) -> list[float]:
        """14 parameters as k4a_module.calibration_get_intrinsics gives them:
        cx, cy, fx, fy, k1…k6, codx, cody, p2, p1 — in pixels for the calibration's mode."""
        d = self._calibration_handle
        if camera == CalibrationType.COLOR:
            (w, h), norm, dist = _RESOLUTION_PX[self._color_resolution], d.color_norm, d.color_dist
        else:
            (w, h), norm, dist = _DEPTH_PX[self._depth_mode], d.depth_norm, d.depth_dist
        cx, cy, fx, fy = norm[0] * w - 0.5, norm[1] * h - 0.5, norm[2] * w, norm[3] * h
        k1, k2, p1, p2, k3, k4, k5, k6 = dist
        return list(_f32([cx, cy, fx, fy, k1, k2, k3, k4, k5, k6, 0.0, 0.0, p2, p1]))

    def get_camera_matrix(self, camera: CalibrationType) -> np.ndarray:
        if camera not in [CalibrationType.COLOR, CalibrationType.DEPTH]:
            raise ValueError("Camera matrix only available for color and depth cameras.")
        cx, cy, fx, fy = self._intrinsics(camera)[:4]
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])

    def get_distortion_coefficients(self, camera: CalibrationType) -> np.ndarray:
        if camera not in [CalibrationType.COLOR, CalibrationType.DEPTH]:
            raise ValueError("Distortion coefficients only available for color and depth cameras.")
        params = self._intrinsics(camera)
        return np.array([params[4], params[5], params[13], params[12], *params[6:10]])

    def _extrinsics_mm(self, source: CalibrationType, target: CalibrationType):
        d = self._calibration_handle
        R = np.asarray(d.depth_to_color_R, dtype=np.float64)
        t = np.asarray(d.depth_to_color_t_mm, dtype=np.float64)
        if (source, target) == (CalibrationType.DEPTH, CalibrationType.COLOR):
            return R, t
        if (source, target) == (CalibrationType.COLOR, CalibrationType.DEPTH):
            return R.T, -R.T @ t
        if source == target:
            return np.eye(3), np.zeros(3)
        raise K4AException("fake: only depth/colour extrinsics")

    def get_extrinsic_parameters(self, source_camera: CalibrationType,
                                 target_camera: CalibrationType) -> Tuple[np.ndarray, np.ndarray]:
        R, t = self._extrinsics_mm(source_camera, target_camera)
        rotation = np.reshape(_f32(R.ravel()), [3, 3])
        translation = np.reshape(_f32(t), [1, 3]) / 1000  # pyk4a converts the SDK's mm to m
        return rotation, translation

    def _convert_3d_to_3d(self, source_point_3d, source_camera, target_camera):
        R, t = self._extrinsics_mm(source_camera, target_camera)
        p = _f32(source_point_3d)
        return tuple(float(v) for v in _f32(R @ p + t))

    def depth_to_color_3d(self, point_3d):
        return self._convert_3d_to_3d(point_3d, CalibrationType.DEPTH, CalibrationType.COLOR)

    def color_to_depth_3d(self, point_3d):
        return self._convert_3d_to_3d(point_3d, CalibrationType.COLOR, CalibrationType.DEPTH)


class _CalibrationWithoutExtrinsics(Calibration):
    """A pyk4a build from before ``get_extrinsic_parameters`` (the method is not there)."""

    def __getattribute__(self, name):
        if name == "get_extrinsic_parameters":
            raise AttributeError(f"'Calibration' object has no attribute {name!r}")
        return super().__getattribute__(name)


# ---- pyk4a/capture.py -----------------------------------------------------------------------------

#: A white wall head-on at 1 m gives about this many IR counts (the real NFOV recording in
#: ../shared gives counts·z² ≈ 450–800 over its mixed room surfaces).
FAKE_IR_DN_AT_1M = 1000.0


def fake_ir_image(w: int, h: int, depth_mm: int, seed: tuple) -> np.ndarray:
    """An active-IR image of a flat wall at ``depth_mm`` as the Kinect delivers it: brightest
    in the middle of the illuminator's cone, falling off as 1/r² and towards the edges, shot
    and read noise, a saturated (65535) retro-reflective spot, and 0 outside the illuminated
    region (the NFOV image's cut corners). ``seed`` = (device, capture number) picks the
    noise, so every capture of every device has its own image, reproducibly.

    The reader threads call this at the frame rate of four devices, so the image and a noise
    field are made once per device and each capture takes its own window of the noise
    (about 1 ms instead of 20).
    """
    device, k = seed
    clean, sigma, noise, dark = _fake_ir_parts(w, h, depth_mm, device)
    dy, dx = divmod(int(k) % 97 * 7, _NOISE_PAD)
    noisy = clean + sigma * noise[dy:dy + h, dx:dx + w]
    out = np.clip(np.rint(noisy), 0, 65535).astype(np.uint16)
    out[dark] = 0
    cy, cx = h // 3, w // 3
    out[cy:cy + max(2, h // 60), cx:cx + max(2, w // 60)] = 65535
    return out


_NOISE_PAD = 32


@lru_cache(maxsize=16)
def _fake_ir_parts(w: int, h: int, depth_mm: int, device: int):
    v, u = np.mgrid[0:h, 0:w]
    x, y = (u - (w - 1) / 2) / (w / 2), (v - (h - 1) / 2) / (h / 2)
    clean = (FAKE_IR_DN_AT_1M * 0.6 / (depth_mm / 1000.0) ** 2 * np.exp(-(x ** 2 + y ** 2) / 1.5)).astype(np.float32)
    sigma = np.sqrt(clean + 16.0)                        # shot noise (1 count per electron) + read noise 4
    noise = np.random.default_rng(device).standard_normal((h + _NOISE_PAD, w + _NOISE_PAD), dtype=np.float32)
    dark = (np.abs(x) + np.abs(y)) > 1.6
    for a in (clean, sigma, noise, dark):
        a.flags.writeable = False
    return clean, sigma, noise, dark


class PyK4ACapture:
    def __init__(self, calibration: Calibration, capture_handle: object, color_format: ImageFormat,
                 thread_safe: bool = True):
        self._calibration = calibration
        self._capture_handle: dict = capture_handle
        self.thread_safe = thread_safe
        self._color_format = color_format

    @property
    def color(self) -> Optional[np.ndarray]:
        return self._capture_handle["color"]

    @property
    def color_timestamp_usec(self) -> int:
        return self._capture_handle["color_timestamp_usec"]

    @property
    def color_system_timestamp_nsec(self) -> int:
        return self._capture_handle["color_system_timestamp_nsec"]

    @property
    def color_exposure_usec(self) -> int:
        return self._capture_handle["exposure_usec"]

    @property
    def color_white_balance(self) -> int:
        return self._capture_handle["white_balance"]

    @property
    def depth(self) -> Optional[np.ndarray]:
        return self._capture_handle["depth"]

    @property
    def depth_timestamp_usec(self) -> int:
        return self._capture_handle["depth_timestamp_usec"]

    @property
    def depth_system_timestamp_nsec(self) -> int:
        return self._capture_handle["depth_system_timestamp_nsec"]

    @property
    def ir(self) -> Optional[np.ndarray]:
        spec = self._capture_handle.get("ir")
        if spec is None:
            return None
        if isinstance(spec, tuple):       # made on first read: most tests never look at IR
            spec = self._capture_handle["ir"] = fake_ir_image(*spec)
        return spec

    @property
    def transformed_depth(self) -> Optional[np.ndarray]:
        raise NotImplementedError("fake pyk4a: no transformation engine")

    @property
    def transformed_color(self) -> Optional[np.ndarray]:
        if self._color_format != ImageFormat.COLOR_BGRA32:
            raise RuntimeError("color color_image must be of color_format K4A_IMAGE_FORMAT_COLOR_BGRA32 for "
                               "transformation_color_image_to_depth_camera")
        raise NotImplementedError("fake pyk4a: no transformation engine")


# ---- pyk4a/pyk4a.py -------------------------------------------------------------------------------

class PyK4A:
    TIMEOUT_WAIT_INFINITE = -1
    _bus: FakeK4A | None = None        # set on the subclass each install makes

    @property
    def _st(self) -> FakeK4A:
        if self._bus is None:
            raise RuntimeError("fake pyk4a not installed: use the fake_k4a fixture")
        return self._bus

    def __init__(self, config: Optional[Config] = None, device_id: int = 0, thread_safe: bool = True):
        self._device_id = device_id
        self._config: Config = config if (config is not None) else Config()
        self.thread_safe = thread_safe
        self._device_handle: Optional[FakeDevice] = None
        self._calibration: Optional[Calibration] = None
        self.is_running = False
        self._st.record("init", device_id, thread_safe)

    # -- lifecycle
    def start(self):
        if not self.opened:
            self.open()
        self._start_cameras()
        self.is_running = True

    def stop(self):
        self._validate_is_opened()
        d = self._device_handle
        with self._st.lock:
            d.running = False
            d.start_time = None
            if d.config is not None and d.config.wired_sync_mode == WiredSyncMode.MASTER:
                self._st.chain_t0 = None
        self._st.record("stop", d.serial)
        self._device_close()
        self.is_running = False

    @property
    def opened(self) -> bool:
        return self._device_handle is not None

    def open(self):
        if self.opened:
            raise K4AException("Device already opened")
        st = self._st
        with st.lock:
            if not 0 <= self._device_id < len(st.devices):
                raise K4AException()
            d = st.devices[self._device_id]
            if d.holder is not None:
                raise K4AException()       # the SDK refuses a second handle on a device
            d.holder = self
        self._device_handle = d
        st.record("open", d.serial)

    def close(self):
        self._validate_is_opened()
        self._device_close()

    def _device_close(self):
        d = self._device_handle
        with self._st.lock:
            d.holder = None
        self._st.record("close", d.serial)
        self._device_handle = None

    def _start_cameras(self):
        st = self._st
        d = self._device_handle
        c = self._config
        period_usec = 1e6 / _FPS_HZ[c.camera_fps]
        if d.running:
            raise K4AException()
        if abs(c.depth_delay_off_color_usec) >= period_usec:
            raise K4AException()
        if c.wired_sync_mode != WiredSyncMode.SUBORDINATE and c.subordinate_delay_off_master_usec != 0:
            raise K4AException()
        if c.wired_sync_mode == WiredSyncMode.MASTER and not d.sync_out:
            raise K4AException()
        if c.wired_sync_mode == WiredSyncMode.SUBORDINATE and not d.sync_in:
            raise K4AException()
        if c.synchronized_images_only and (c.color_resolution == ColorResolution.OFF or c.depth_mode == DepthMode.OFF):
            raise K4AException()
        with st.lock:
            d.config = c
            d.running = True
            d.start_time = st.clock.now_s()
            d.delivered = 0
            d.next_frame = 0
            if c.wired_sync_mode == WiredSyncMode.MASTER:
                st.chain_t0 = d.start_time
        st.record("start", d.serial)

    # -- captures
    def _clock(self, d: FakeDevice) -> Optional[float]:
        st = self._st
        if d.config.wired_sync_mode == WiredSyncMode.STANDALONE:
            return d.start_time
        return st.chain_t0

    def get_capture(self, timeout=TIMEOUT_WAIT_INFINITE) -> PyK4ACapture:
        self._validate_is_opened()
        st = self._st
        d = self._device_handle
        if not d.running:
            raise K4AException()
        deadline = None if timeout < 0 else st.clock.now_s() + timeout / 1000
        if d.fault is not None and d.delivered >= d.fault.after_captures:
            if d.fault.kind == "error":
                raise K4AException()
            if deadline is not None:
                st.clock.sleep(max(0.0, deadline - st.clock.now_s()))
            raise K4ATimeoutException()
        period_s = 1.0 / _FPS_HZ[d.config.camera_fps]
        while True:
            with st.lock:
                if not d.running:
                    raise K4AException()
                t0 = self._clock(d)
                now = st.clock.now_s()
                if t0 is not None and now >= t0:
                    latest = int((now - t0) / period_s)
                    first = 0 if d.start_time <= t0 else int(np.ceil((d.start_time - t0) / period_s))
                    k = max(d.next_frame, first, latest - st.queue_size + 1)
                    if k <= latest:
                        d.next_frame = k + 1
                        d.delivered += 1
                        return self._make_capture(d, t0, k)
                    wait = t0 + (latest + 1) * period_s - now
                else:
                    wait = 0.005
            if deadline is not None:
                remaining = deadline - st.clock.now_s()
                if remaining <= 0:
                    raise K4ATimeoutException()
                wait = min(wait, remaining)
            st.clock.sleep(max(wait, 0.0005))

    def _make_capture(self, d: FakeDevice, t0: float, k: int) -> PyK4ACapture:
        st = self._st
        c = d.config
        fps = _FPS_HZ[c.camera_fps]
        color_ts = st.timestamp_origin_usec + round(k * 1e6 / fps)
        color_sys = int(t0 * 1e9) + round(k * 1e9 / fps) + st.latency_usec * 1000
        w, h = _DEPTH_PX[c.depth_mode]
        handle = {
            "color": np.frombuffer(d.jpeg, dtype=np.uint8).copy(),
            "color_timestamp_usec": color_ts,
            "color_system_timestamp_nsec": color_sys,
            "exposure_usec": d.controls[ColorControlCommand.EXPOSURE_TIME_ABSOLUTE][1],
            "white_balance": d.controls[ColorControlCommand.WHITEBALANCE][1],
            "depth": np.full((h, w), d.depth_mm, dtype=np.uint16),
            "depth_timestamp_usec": color_ts + int(c.depth_delay_off_color_usec),
            "depth_system_timestamp_nsec": color_sys + int(c.depth_delay_off_color_usec) * 1000,
            "ir": (w, h, d.depth_mm, (int(d.serial) if d.serial.isdigit() else len(d.serial), k)) if d.ir else None,
        }
        return PyK4ACapture(self.calibration, handle, c.color_format, self.thread_safe)

    def get_imu_sample(self, timeout: int = TIMEOUT_WAIT_INFINITE):
        self._validate_is_opened()
        d = self._device_handle
        self._st.record("get_imu_sample", d.serial)
        if not d.running:
            raise K4AException()
        return {"temperature": d.temperature_c, "acc_sample": (0.0, 0.0, -9.81), "acc_timestamp": 0,
                "gyro_sample": (0.0, 0.0, 0.0), "gyro_timestamp": 0}

    # -- device info
    @property
    def serial(self) -> str:
        self._validate_is_opened()
        return self._device_handle.serial

    @property
    def sync_jack_status(self) -> Tuple[bool, bool]:
        self._validate_is_opened()
        d = self._device_handle
        return d.sync_in, d.sync_out

    @property
    def calibration(self) -> Calibration:
        self._validate_is_opened()
        if not self._calibration:
            cls = Calibration if self._st.extrinsics_api else _CalibrationWithoutExtrinsics
            self._calibration = cls(handle=self._device_handle, depth_mode=self._config.depth_mode,
                                    color_resolution=self._config.color_resolution,
                                    thread_safe=self.thread_safe)
        return self._calibration

    # -- colour controls (as pyk4a: the setters of value properties switch to MANUAL)
    def _get_color_control(self, cmd: ColorControlCommand) -> Tuple[int, ColorControlMode]:
        self._validate_is_opened()
        mode, value = self._device_handle.controls[cmd]
        return value, ColorControlMode(mode)

    def _set_color_control(self, cmd: ColorControlCommand, value: int, mode=ColorControlMode.MANUAL):
        self._validate_is_opened()
        d = self._device_handle
        d.controls[cmd] = (ColorControlMode(mode), int(value))
        self._st.record("color_control", d.serial, cmd.name, ColorControlMode(mode).name, int(value))

    @property
    def gain(self) -> int:
        return self._get_color_control(ColorControlCommand.GAIN)[0]

    @gain.setter
    def gain(self, value: int):
        self._set_color_control(ColorControlCommand.GAIN, value)

    @property
    def powerline_frequency(self) -> int:
        return self._get_color_control(ColorControlCommand.POWERLINE_FREQUENCY)[0]

    @powerline_frequency.setter
    def powerline_frequency(self, value: int):
        self._set_color_control(ColorControlCommand.POWERLINE_FREQUENCY, value)

    @property
    def exposure(self) -> int:
        return self._get_color_control(ColorControlCommand.EXPOSURE_TIME_ABSOLUTE)[0]

    @exposure.setter
    def exposure(self, value: int):
        self._set_color_control(ColorControlCommand.EXPOSURE_TIME_ABSOLUTE, value)

    @property
    def exposure_mode_auto(self) -> bool:
        return self._get_color_control(ColorControlCommand.EXPOSURE_TIME_ABSOLUTE)[1] == ColorControlMode.AUTO

    @exposure_mode_auto.setter
    def exposure_mode_auto(self, mode_auto: bool, value: int = 2500):
        mode = ColorControlMode.AUTO if mode_auto else ColorControlMode.MANUAL
        self._set_color_control(ColorControlCommand.EXPOSURE_TIME_ABSOLUTE, value=value, mode=mode)

    @property
    def whitebalance(self) -> int:
        return self._get_color_control(ColorControlCommand.WHITEBALANCE)[0]

    @whitebalance.setter
    def whitebalance(self, value: int):
        self._set_color_control(ColorControlCommand.WHITEBALANCE, value)

    @property
    def whitebalance_mode_auto(self) -> bool:
        return self._get_color_control(ColorControlCommand.WHITEBALANCE)[1] == ColorControlMode.AUTO

    @whitebalance_mode_auto.setter
    def whitebalance_mode_auto(self, mode_auto: bool, value: int = 2500):
        mode = ColorControlMode.AUTO if mode_auto else ColorControlMode.MANUAL
        self._set_color_control(ColorControlCommand.WHITEBALANCE, value=value, mode=mode)

    def _validate_is_opened(self):
        if not self.opened:
            raise K4AException("Device is not opened")
