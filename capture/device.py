"""The device interface every rig implements (Kinect, sim, replay).

The camera model (poses, pixel centres, distortion order, :class:`~calibrate.camera.Intrinsics`,
:class:`~calibrate.camera.FactoryCalibration`) is stated once in :mod:`calibrate.camera`; this
module adds what devices deliver:
- Device timestamps are microseconds of the device clock; host timestamps are nanoseconds of
  ``time.time_ns()`` when the host received the capture.

Downstream code sees only these records and the :class:`Rig` protocol, never a backend.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from calibrate.camera import FactoryCalibration

__all__ = [
    "CameraInfo", "RigInfo", "CameraFrame", "FrameSet",
    "Rig", "Role", "DepthGeometry", "DeviceError", "DeviceTimeout",
    "depth_delays_usec", "MIN_DEPTH_DELAY_STEP_USEC",
]

#: Two Azure Kinect depth lasers must fire at least this far apart (9 × 125 µs pulses).
MIN_DEPTH_DELAY_STEP_USEC = 160


class DeviceError(RuntimeError):
    """A device (camera, port) failed; the message names the device."""


class DeviceTimeout(DeviceError):
    """A device did not deliver within its timeout."""


class Role(str, enum.Enum):
    MASTER = "master"
    SUBORDINATE = "subordinate"
    STANDALONE = "standalone"


class DepthGeometry(str, enum.Enum):
    """Which camera's pixel grid a depth image lives on."""
    DEPTH_CAMERA = "depth_camera"            # raw sensor geometry (e.g. 640×576 NFOV unbinned)
    COLOR_UNDISTORTED = "color_undistorted"  # registered to colour, undistorted (dataset layout)


@dataclass(frozen=True)
class CameraInfo:
    name: str                       # "cam0" … ; the dataset's folder name
    serial: str
    role: Role
    factory: FactoryCalibration
    depth_delay_off_color_usec: int = 0
    subordinate_delay_off_master_usec: int = 0

    def to_dict(self) -> dict:
        return {"name": self.name, "serial": self.serial, "role": self.role.value,
                "depth_delay_off_color_usec": int(self.depth_delay_off_color_usec),
                "subordinate_delay_off_master_usec": int(self.subordinate_delay_off_master_usec),
                "factory_calibration": self.factory.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "CameraInfo":
        return cls(d["name"], str(d["serial"]), Role(d["role"]),
                   FactoryCalibration.from_dict(d["factory_calibration"]),
                   int(d.get("depth_delay_off_color_usec", 0)),
                   int(d.get("subordinate_delay_off_master_usec", 0)))


@dataclass(frozen=True)
class RigInfo:
    backend: str                    # "kinect", "sim", "replay"
    cameras: tuple[CameraInfo, ...]
    fps: float
    color_resolution: str = "1080P"
    color_format: str = "MJPG"
    depth_mode: str = "NFOV_UNBINNED"

    def camera(self, name: str) -> CameraInfo:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera named {name!r} (have {[c.name for c in self.cameras]})")

    @property
    def frame_period_usec(self) -> float:
        return 1e6 / self.fps

    def to_dict(self) -> dict:
        return {"backend": self.backend, "fps": self.fps, "color_resolution": self.color_resolution,
                "color_format": self.color_format, "depth_mode": self.depth_mode,
                "cameras": [c.to_dict() for c in self.cameras]}

    @classmethod
    def from_dict(cls, d: dict) -> "RigInfo":
        return cls(d["backend"], tuple(CameraInfo.from_dict(c) for c in d["cameras"]), float(d["fps"]),
                   d.get("color_resolution", "1080P"), d.get("color_format", "MJPG"),
                   d.get("depth_mode", "NFOV_UNBINNED"))


@dataclass
class CameraFrame:
    """One camera's capture within a frameset.

    ``color`` is either the sensor's MJPEG bytes or a decoded H×W×3 uint8 BGR array;
    ``depth`` is uint16 millimetres on the grid named by ``depth_geometry`` (0 = no
    measurement). Either may be ``None`` when the device delivered only one image;
    ``error`` says why when the frame is unusable (a corrupt image, say). ``ir`` is the depth
    camera's infrared image (uint16, the depth camera's raw geometry, e.g. 576×640 for NFOV
    unbinned; what pyk4a's ``capture.ir`` gives), or ``None`` when IR is not recorded.
    """
    camera: str
    color: bytes | np.ndarray | None
    depth: np.ndarray | None
    depth_geometry: DepthGeometry
    color_timestamp_usec: int
    depth_timestamp_usec: int
    host_timestamp_nsec: int
    exposure_usec: int = 0
    temperature_c: float = float("nan")
    error: str | None = None
    ir: np.ndarray | None = None

    @property
    def color_is_encoded(self) -> bool:
        return isinstance(self.color, (bytes, bytearray, memoryview))


@dataclass
class FrameSet:
    """The cameras' frames of one instant; ``missing`` maps camera name → why it is absent."""
    index: int
    frames: dict[str, CameraFrame]
    missing: dict[str, str] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return not self.missing and all(f.error is None for f in self.frames.values())


@runtime_checkable
class Rig(Protocol):
    """A set of synchronised RGB-D cameras.

    ``open()`` connects and returns what the rig is; iterating yields framesets until the
    source ends or ``close()`` is called. Rigs are context managers.

    A rig that can deliver the depth camera's IR image (``CameraFrame.ir``) has a method
    ``set_ir(enabled)``, which takes effect from the next capture, even on an open rig, and
    reads back as the attribute ``ir``. :func:`capture.record.record` calls it with its own
    ``ir``; a method, not an attribute to assign, so that wrappers forwarding attribute
    look-ups (the GUI's ``TapRig``) pass it on.
    """

    def open(self) -> RigInfo: ...

    def __iter__(self) -> Iterator[FrameSet]: ...

    def close(self) -> None: ...

    def __enter__(self): ...

    def __exit__(self, *exc) -> None: ...


def depth_delays_usec(n_cameras: int, step_usec: int = MIN_DEPTH_DELAY_STEP_USEC) -> list[int]:
    """Depth-exposure offsets from the common colour exposure, camera i = 0 … n−1.

    ``160·i − 80·(n−1)`` for the default step: −240/−80/+80/+240 µs for four cameras, so
    colour exposures coincide and no two depth lasers fire together.
    """
    if step_usec < MIN_DEPTH_DELAY_STEP_USEC:
        raise ValueError(f"depth delay step {step_usec} µs is below the {MIN_DEPTH_DELAY_STEP_USEC} µs "
                         "the Azure Kinect lasers need to stay apart")
    if n_cameras < 1:
        raise ValueError("need at least one camera")
    return [int(step_usec * i - step_usec * (n_cameras - 1) / 2) for i in range(n_cameras)]
