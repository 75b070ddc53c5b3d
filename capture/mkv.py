"""Import Azure Kinect recorder MKV files (one per device) as a station session, then finalize it.

What is read (PyAV), following the SDK's own reader (Azure-Kinect-Sensor-SDK,
src/record/internal/matroska_read.cpp):

- the colour track (tag ``K4A_COLOR_TRACK``): MJPEG packets are kept verbatim as the spool
  colour (other colour formats are decoded by FFmpeg to BGR);
- the depth track (``K4A_DEPTH_TRACK``): 16-bit samples stored big-endian (``b16g``), which
  ``convert_block_to_image`` byte-swaps; here decoded to native uint16 millimetres;
- the IR track (``K4A_IR_TRACK``), when the recording has one: the same big-endian 16-bit
  format and the same block timestamps as depth (both come off one sensor read); kept as the
  spool's IR image (``CameraFrame.ir``) of the capture whose depth has its timestamp;
- timestamps: the SDK's device timestamp is ``block_timestamp / 1000 + start_timestamp_offset``
  with the offset from the ``K4A_START_OFFSET_NS`` tag, i.e. device µs = packet pts (µs) +
  K4A_START_OFFSET_NS / 1000. That offset is what lets two recordings be lined up;
- colour and depth blocks are grouped into a capture as ``get_capture`` does: blocks whose
  timestamps (depth shifted back by ``K4A_DEPTH_DELAY_NS``) are within half a frame period;
- the factory calibration from the ``calibration.json`` attachment (the SDK's JSON), converted
  to OpenCV form for the recorded modes by :func:`kinect_calibration` (see there);
- the IMU track is not imported (the station format has no place for it).

Several files (a synchronised rig) are grouped into framesets by device timestamp: captures of
different devices within half a frame period of each other form one frameset; a device without
a capture in that window is recorded as missing from it, with why. The files' cameras are
``cam0, cam1, …`` in the order given. An MKV has no host timestamps: the journal's
``host_timestamp_nsec`` is 0 (``capture_settings["host_timestamps"]`` says so).
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from capture.device import CameraFrame, CameraInfo, DepthGeometry, FrameSet, RigInfo, Role
from calibrate.camera import FactoryCalibration, Intrinsics
from capture.session import SessionWriter

__all__ = ["import_mkv", "kinect_calibration", "read_mkv", "MkvRecording", "MkvCapture",
           "COLOR_MODES", "DEPTH_MODES"]

# Mode tables of the SDK's transformation_get_mode_specific_{color,depth}_camera_calibration
# (src/transformation/mode_specific_calibration.c): for each mode, the resolution the
# normalised sensor calibration is scaled to ("calibration_image_binned_resolution"), the crop
# offset subtracted from the principal point in that scaled image, and the output size.
# Colour modes start from the 4:3 sensor (4096×3072); a legacy 16:9 calibration is converted
# to 4:3 first. E.g. 720P: scale to 1280×960 (= 4096×3072 · 1280/4096), crop 120 rows off the
# top (= (3072 − 4096·9/16)/2 sensor rows · 1280/4096), keep 1280×720.
COLOR_MODES = {
    "720P": ((1280, 960), (0, 120), (1280, 720)),
    "1080P": ((1920, 1440), (0, 180), (1920, 1080)),
    "1440P": ((2560, 1920), (0, 240), (2560, 1440)),
    "1536P": ((2048, 1536), (0, 0), (2048, 1536)),
    "2160P": ((3840, 2880), (0, 360), (3840, 2160)),
    "3072P": ((4096, 3072), (0, 0), (4096, 3072)),
}
# Depth modes from the 1024×1024 sensor. Note NFOV is not a centred crop vertically: the SDK
# crops 192 columns and 180 rows (a centred 576-row crop would be 224 rows).
DEPTH_MODES = {
    "NFOV_2X2BINNED": ((512, 512), (96, 90), (320, 288)),
    "NFOV_UNBINNED": ((1024, 1024), (192, 180), (640, 576)),
    "WFOV_2X2BINNED": ((512, 512), (0, 0), (512, 512)),
    "WFOV_UNBINNED": ((1024, 1024), (0, 0), (1024, 1024)),
    "PASSIVE_IR": ((1024, 1024), (0, 0), (1024, 1024)),
}
_LEGACY_16_9 = ((4096, 2304), (0, -384), (4096, 3072))
_ROLES = {"MASTER": Role.MASTER, "SUBORDINATE": Role.SUBORDINATE, "STANDALONE": Role.STANDALONE}
_DEPTH_LOCATION = "CALIBRATION_CameraLocationD0"
_COLOR_LOCATION = "CALIBRATION_CameraLocationPV0"


# --------------------------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------------------------

def _sdk_camera(cal: dict, location: str, where: str) -> dict:
    try:
        cams = cal["CalibrationInformation"]["Cameras"]
    except (KeyError, TypeError):
        raise ValueError(f"{where}: not an Azure Kinect calibration (no CalibrationInformation.Cameras)") from None
    for c in cams:
        if c.get("Location") == location:
            return c
    raise ValueError(f"{where}: no camera at location {location}")


def _mode_intrinsics(cam: dict, mode: tuple, where: str, *, color: bool) -> Intrinsics:
    """Follows transformation_get_mode_specific_camera_calibration: the normalised, 0-cornered
    parameters (cx, cy, fx, fy divided by the sensor size; (0, 0) = the top-left corner of the
    top-left pixel) are multiplied by the mode's binned resolution, the crop offset is taken off
    the principal point, and 0.5 px is subtracted to put pixel centres at integers (OpenCV).
    The parameter order is the SDK struct's: cx, cy, fx, fy, k1…k6, codx, cody, p2, p1."""
    intr = cam.get("Intrinsics") or {}
    model = intr.get("ModelType")
    if model != "CALIBRATION_LensDistortionModelBrownConrady":
        # Rational6KT (early internal units) has other tangential terms; Theta/Polynomial3K are
        # not OpenCV models.
        raise ValueError(f"{where}: lens model {model!r} is not supported (Brown–Conrady only)")
    p = [float(v) for v in intr.get("ModelParameters", [])]
    if len(p) < 14:
        raise ValueError(f"{where}: {len(p)} model parameters, expected 14")
    cx, cy, fx, fy, k1, k2, k3, k4, k5, k6, codx, cody, p2, p1 = p[:14]
    if codx or cody:
        raise ValueError(f"{where}: a centre of distortion ({codx}, {cody}) has no OpenCV equivalent")
    sw, sh = int(cam["SensorWidth"]), int(cam["SensorHeight"])
    if color:
        if sw * 9 // 16 == sh:                      # legacy 16:9 calibration → 4:3, still unitised
            (bw, bh), (ox, oy), (ow, oh) = _LEGACY_16_9
            cx, cy = (cx * bw - ox) / ow, (cy * bh - oy) / oh
            fx, fy = fx * bw / ow, fy * bh / oh
        elif sw * 3 // 4 != sh:
            raise ValueError(f"{where}: colour sensor {sw}×{sh} is neither 4:3 nor 16:9")
    elif (sw, sh) != (1024, 1024):
        raise ValueError(f"{where}: depth sensor is {sw}×{sh}, the SDK's depth modes need 1024×1024")
    (bw, bh), (ox, oy), (ow, oh) = mode
    K = np.array([[fx * bw, 0.0, cx * bw - ox - 0.5],
                  [0.0, fy * bh, cy * bh - oy - 0.5],
                  [0.0, 0.0, 1.0]])
    # The SDK's Brown–Conrady tangential terms, x += (r² + 2x²)·p2 + 2xy·p1 and
    # y += (r² + 2y²)·p1 + 2xy·p2 (intrinsic_transformation.c), are OpenCV's p1, p2 as named.
    return Intrinsics(ow, oh, K, [k1, k2, p1, p2, k3, k4, k5, k6])


def _rt(cam: dict) -> np.ndarray:
    """A camera's Rt as 4×4 (metres). In the SDK's JSON each camera's Rt maps depth-camera
    (D0) coordinates to that camera's (transformation_get_extrinsic_transformation treats it
    as world→camera), rotation row-major, translation in metres (calibration.c multiplies by
    1000 to get the millimetres of k4a_calibration_extrinsics_t)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam["Rt"]["Rotation"], dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(cam["Rt"]["Translation"], dtype=np.float64)
    return T


def kinect_calibration(calibration: dict | str | bytes, color_mode: str, depth_mode: str, *,
                       where: str = "calibration.json") -> FactoryCalibration:
    """The SDK's factory calibration JSON → :class:`FactoryCalibration` for the given modes.

    ``color_mode`` is a resolution key of :data:`COLOR_MODES` ("720P", "1080P", …) and
    ``depth_mode`` one of :data:`DEPTH_MODES`. ``depth_to_color`` = Rt(colour) · Rt(depth)⁻¹.
    """
    if isinstance(calibration, (str, bytes)):
        calibration = json.loads(calibration)
    if color_mode not in COLOR_MODES:
        raise ValueError(f"{where}: unknown colour resolution {color_mode!r} (know {sorted(COLOR_MODES)})")
    if depth_mode not in DEPTH_MODES:
        raise ValueError(f"{where}: unknown depth mode {depth_mode!r} (know {sorted(DEPTH_MODES)})")
    dcam = _sdk_camera(calibration, _DEPTH_LOCATION, where)
    ccam = _sdk_camera(calibration, _COLOR_LOCATION, where)
    color = _mode_intrinsics(ccam, COLOR_MODES[color_mode], f"{where} (colour)", color=True)
    depth = _mode_intrinsics(dcam, DEPTH_MODES[depth_mode], f"{where} (depth)", color=False)
    T_d, T_c = _rt(dcam), _rt(ccam)
    R, t = T_d[:3, :3], T_d[:3, 3]
    T_d_inv = np.eye(4)
    T_d_inv[:3, :3] = R.T
    T_d_inv[:3, 3] = -R.T @ t
    return FactoryCalibration(color, depth, T_c @ T_d_inv)


# --------------------------------------------------------------------------------------------
# reading one recording
# --------------------------------------------------------------------------------------------

@dataclass
class MkvCapture:
    """One capture of a recording: colour (MJPEG bytes or BGR array) and/or depth, device µs."""
    color: bytes | np.ndarray | None
    depth: np.ndarray | None
    color_timestamp_usec: int | None
    depth_timestamp_usec: int | None
    error: str | None = None
    ir: np.ndarray | None = None


@dataclass
class MkvRecording:
    path: Path
    serial: str
    role: Role
    depth_delay_usec: int
    subordinate_delay_usec: int
    start_offset_usec: int
    fps: float
    color_format: str          # "MJPG", "BGRA", "NV12", "YUY2"
    color_resolution: str      # "720P", …
    depth_mode: str
    factory: FactoryCalibration
    calibration_sha256: str
    captures: list[MkvCapture]
    tags: dict


def _track(container, key: str, title: str):
    for s in container.streams.video:
        if key in s.metadata or s.metadata.get("title") == title:
            return s
    return None


def _int_tag(tags: dict, key: str, default: int = 0) -> int:
    try:
        return int(tags.get(key, default))
    except ValueError:
        raise ValueError(f"tag {key}={tags.get(key)!r} is not an integer") from None


def read_mkv(path: str | os.PathLike) -> MkvRecording:
    """Read an Azure Kinect recording entirely (colour packets, depth images, calibration)."""
    import av

    path = Path(path)
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as e:
        raise ValueError(f"{path}: cannot open as a Matroska file ({e})") from None
    with container:
        tags = dict(container.metadata)
        if "K4A_DEVICE_SERIAL_NUMBER" not in tags and not any(
                k.startswith("K4A_") for s in container.streams for k in s.metadata):
            raise ValueError(f"{path}: not an Azure Kinect recording (no K4A_* tags)")
        color_s = _track(container, "K4A_COLOR_TRACK", "COLOR")
        depth_s = _track(container, "K4A_DEPTH_TRACK", "DEPTH")
        ir_s = _track(container, "K4A_IR_TRACK", "IR")
        if color_s is None or depth_s is None:
            raise ValueError(f"{path}: needs both a colour and a depth track "
                             f"(colour {'found' if color_s else 'absent'}, depth {'found' if depth_s else 'absent'})")
        color_mode = color_s.metadata.get("K4A_COLOR_MODE", "")
        fmt, _, res = color_mode.partition("_")
        depth_mode = depth_s.metadata.get("K4A_DEPTH_MODE", "")
        att = [s for s in container.streams if s.type == "attachment"
               and (s.metadata.get("filename") == "calibration.json" or "K4A_CALIBRATION_FILE" in s.metadata)]
        if not att:
            raise ValueError(f"{path}: no calibration.json attachment")
        raw_cal = bytes(att[0].data)
        factory = kinect_calibration(raw_cal, res, depth_mode, where=f"{path} calibration.json")
        if (color_s.codec_context.width, color_s.codec_context.height) != factory.color.size:
            raise ValueError(f"{path}: colour track is {color_s.codec_context.width}×"
                             f"{color_s.codec_context.height}, mode {color_mode} means "
                             f"{factory.color.size[0]}×{factory.color.size[1]}")
        rate = color_s.average_rate or color_s.guessed_rate or depth_s.average_rate
        if not rate:
            raise ValueError(f"{path}: no frame rate on the colour or depth track")
        fps = float(Fraction(rate))
        start_usec = _int_tag(tags, "K4A_START_OFFSET_NS") // 1000
        depth_delay = _int_tag(tags, "K4A_DEPTH_DELAY_NS") // 1000
        sub_delay = _int_tag(tags, "K4A_SUBORDINATE_DELAY_NS") // 1000
        role = _ROLES.get(tags.get("K4A_WIRED_SYNC_MODE", "STANDALONE").upper())
        if role is None:
            raise ValueError(f"{path}: unknown K4A_WIRED_SYNC_MODE {tags.get('K4A_WIRED_SYNC_MODE')!r}")
        dw, dh = factory.depth.size
        color_pk, depth_pk, ir_pk = [], [], {}
        for pkt in container.demux(*(s for s in (color_s, depth_s, ir_s) if s is not None)):
            if pkt.size == 0 or pkt.pts is None:
                continue                        # the demuxer's end-of-stream flush packets
            usec = int(Fraction(pkt.pts) * pkt.time_base * 1_000_000) + start_usec
            if pkt.stream.index == color_s.index:
                if fmt == "MJPG":
                    color_pk.append((usec, bytes(pkt), None))
                else:
                    frames = color_s.codec_context.decode(pkt)
                    img = frames[0].to_ndarray(format="bgr24") if frames else None
                    color_pk.append((usec, img, None if img is not None else f"{fmt} colour did not decode"))
            elif pkt.stream.index == depth_s.index:
                data = bytes(pkt)
                if len(data) != dw * dh * 2:
                    depth_pk.append((usec, None, f"depth block is {len(data)} bytes, expected {dw}×{dh}×2"))
                else:
                    depth_pk.append((usec, np.frombuffer(data, ">u2").reshape(dh, dw).astype(np.uint16), None))
            else:
                data = bytes(pkt)
                # An IR block of another size has no pixel grid we know: the capture goes
                # without IR rather than failing the import of its colour and depth.
                if len(data) == dw * dh * 2:
                    ir_pk[usec] = np.frombuffer(data, ">u2").reshape(dh, dw).astype(np.uint16)
    period = 1e6 / fps
    captures = _pair(color_pk, depth_pk, depth_delay, period)
    for cap in captures:
        if cap.depth_timestamp_usec is not None:
            cap.ir = ir_pk.get(cap.depth_timestamp_usec)
    return MkvRecording(path, str(tags.get("K4A_DEVICE_SERIAL_NUMBER", "")), role, depth_delay, sub_delay,
                        start_usec, fps, fmt, res, depth_mode, factory,
                        hashlib.sha256(raw_cal).hexdigest(), captures,
                        {k: v for k, v in tags.items() if k.startswith("K4A_")})


def _pair(color_pk: list, depth_pk: list, depth_delay_usec: int, period_usec: float) -> list[MkvCapture]:
    """Group colour and depth blocks into captures like the SDK's get_capture: blocks within
    half a period (depth taken back by its delay off colour) belong together."""
    color_pk = sorted(color_pk, key=lambda p: p[0])
    depth_pk = sorted(depth_pk, key=lambda p: p[0])
    out, i, j = [], 0, 0
    while i < len(color_pk) or j < len(depth_pk):
        c = color_pk[i] if i < len(color_pk) else None
        d = depth_pk[j] if j < len(depth_pk) else None
        tc = c[0] if c else None
        td = d[0] - depth_delay_usec if d else None
        if c and d and abs(tc - td) < period_usec / 2:
            out.append(MkvCapture(c[1], d[1], c[0], d[0], "; ".join(e for e in (c[2], d[2]) if e) or None))
            i, j = i + 1, j + 1
        elif c and (d is None or tc < td):
            out.append(MkvCapture(c[1], None, c[0], None, c[2]))
            i += 1
        else:
            out.append(MkvCapture(None, d[1], None, d[0], d[2]))
            j += 1
    return out


def _capture_time(cap: MkvCapture, depth_delay_usec: int) -> int:
    return cap.color_timestamp_usec if cap.color_timestamp_usec is not None else \
        cap.depth_timestamp_usec - depth_delay_usec


# --------------------------------------------------------------------------------------------
# the import
# --------------------------------------------------------------------------------------------

def _framesets(recs: list[MkvRecording], names: list[str], period_usec: float) -> list[FrameSet]:
    """Captures of all devices grouped by device time: a frameset opens at the earliest capture
    not yet placed and takes, per device, its capture within half a period of that time."""
    events = sorted((_capture_time(c, r.depth_delay_usec), k, idx)
                    for k, r in enumerate(recs) for idx, c in enumerate(r.captures))
    placed = set()
    out = []
    i = 0
    while i < len(events):
        t0, k0, idx0 = events[i]
        if (k0, idx0) in placed:
            i += 1
            continue
        group = {}
        j = i
        while j < len(events) and events[j][0] - t0 < period_usec / 2:
            _, k, idx = events[j]
            if (k, idx) not in placed and k not in group:
                group[k] = idx
                placed.add((k, idx))
            j += 1
        frames, missing = {}, {}
        for k, name in enumerate(names):
            if k not in group:
                missing[name] = (f"{recs[k].path.name} has no capture within ±{period_usec / 2:.0f} µs of "
                                 f"device time {t0} µs")
                continue
            cap = recs[k].captures[group[k]]
            frames[name] = CameraFrame(
                name, cap.color, cap.depth, DepthGeometry.DEPTH_CAMERA,
                cap.color_timestamp_usec if cap.color_timestamp_usec is not None else 0,
                cap.depth_timestamp_usec if cap.depth_timestamp_usec is not None else 0,
                0, error=cap.error, ir=cap.ir)
        out.append(FrameSet(len(out), frames, missing))
        i += 1
    return out


def import_mkv(files: Sequence[str | os.PathLike], session_dir: str | os.PathLike, *,
               name: str | None = None, scene: str | None = None, finalize: bool = True,
               workers: int | None = None, png_compression: int | None = None,
               progress: bool = True) -> Path:
    """Import Azure Kinect recorder MKVs (one per device, ``cam0…`` in this order) as a session.

    Writes session.json (rig backend "mkv", the factory calibration of each file for its
    recorded modes), the journal and the spool through :class:`SessionWriter` (every capture
    of every file, grouped into framesets by device timestamp), then runs
    :func:`capture.finalize.finalize` unless ``finalize=False``.

    Parameters
    ----------
    files : sequence of paths
        One MKV per device; all must share colour mode, depth mode and frame rate.
    session_dir : path
        The new session; must not exist or be empty.
    name, scene : str, optional
        Session and scene names (default: the directory's name).
    finalize : bool
        Make the dataset PNGs right away.
    workers, png_compression, progress
        Passed to :func:`capture.finalize.finalize`.

    Returns
    -------
    Path
        ``session_dir``.
    """
    files = [Path(f) for f in files]
    if not files:
        raise ValueError("import_mkv: no files given")
    out = Path(session_dir)
    recs = [read_mkv(f) for f in files]
    first = recs[0]
    for r in recs[1:]:
        for attr in ("color_format", "color_resolution", "depth_mode", "fps"):
            if getattr(r, attr) != getattr(first, attr):
                raise ValueError(f"{r.path}: {attr} {getattr(r, attr)!r} differs from {first.path}'s "
                                 f"{getattr(first, attr)!r}; a session needs identical modes")
    serials = [r.serial for r in recs]
    if len(recs) > 1 and len(set(serials)) != len(serials):
        raise ValueError(f"import_mkv: device serials {serials} are not distinct (the same file twice?)")
    names = [f"cam{k}" for k in range(len(recs))]
    cams = tuple(CameraInfo(nm, r.serial, r.role, r.factory, r.depth_delay_usec, r.subordinate_delay_usec)
                 for nm, r in zip(names, recs))
    rig = RigInfo("mkv", cams, first.fps, first.color_resolution, first.color_format, first.depth_mode)
    period = 1e6 / first.fps
    settings = {
        "source": "mkv",
        "files": [{"camera": nm, "file": r.path.name, "serial": r.serial, "captures": len(r.captures),
                   "start_offset_usec": r.start_offset_usec, "calibration_sha256": r.calibration_sha256,
                   "k4a_tags": r.tags} for nm, r in zip(names, recs)],
        "fps": first.fps,
        "host_timestamps": "unknown: an MKV records device timestamps only; host_timestamp_nsec is 0",
        "exposure": "not recorded in the MKV; exposure_usec is 0",
        "ir": any(c.ir is not None for r in recs for c in r.captures),
    }
    nm = name or out.name
    with SessionWriter(out, rig, name=nm, scene=scene or nm, capture_settings=settings, fsync=False) as w:
        for fs in _framesets(recs, names, period):
            w.append(fs)
    if finalize:
        from capture.finalize import finalize as _finalize
        _finalize(out, workers=workers, png_compression=png_compression, progress=progress)
    return out
