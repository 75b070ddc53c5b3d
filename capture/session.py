"""The session format: what the station writes while capturing and what every stage reads.

A session directory holds the published SceneHub4D tree (see docs/dataset-layout.md) plus the
station's own files::

    <session>/
    ├── rgbd/cam<k>/rgb/<n>.png                 8-bit BGR (cv2), undistorted at the optimal K
    ├── rgbd/cam<k>/trans_depth/<n>_depth.png   uint16 mm, registered to colour; 0 = none
    ├── camera_pose/intrinsics/<scene>_config.json      values at 2× the image scale
    ├── camera_pose/extrinsics/extrinsics_<scene>.npy   (N, 4, 4) world→camera, metres
    ├── session.json        manifest (format "station-session", version 1)
    ├── frames.jsonl        journal, one JSON line per frameset, fsynced as written
    ├── spool/cam<k>/<n>_color.jpg|png, <n>_depth.npy   what the sensor delivered, verbatim
    │                   <n>_ir.npy    the depth camera's IR image (uint16), when recorded
    └── calibration.json    written by the calibration stage; only read here

``session.json``::

    {"format": "station-session", "format_version": 1, "software_version": str, "name": str,
     "created_utc": ISO 8601, "state": one of STATES, "rig": RigInfo.to_dict(),
     "capture": {exposure_usec, white_balance_k, gain, powerline_hz, …}, "scene": str,
     "closed_utc", "frames_journaled", "resumed_utc": [...] (added as they happen)}

``frames.jsonl``, one record per frameset (``n`` is the writer's count from 1)::

    {"index": n, "rig_index": FrameSet.index, "status": "complete" | "incomplete",
     "host_timestamp_nsec": earliest camera host time (null if no camera delivered),
     "cameras": {"cam0": {"color_timestamp_usec", "depth_timestamp_usec",
                          "host_timestamp_nsec", "exposure_usec", "temperature_c" (null if
                          unknown), "depth_geometry", "files": {"color": relpath | null,
                          "depth": relpath | null, "ir": relpath (only when IR was
                          recorded)}, "error": why (only if unusable)}, …},
     "missing": {"cam2": why},
     "recovered": why (only on a line ``recover`` re-made from the spool; its timestamps are null)}

Frame numbers ``n`` start at 1, are not zero-padded and are sorted numerically. A published
scene has only ``rgbd/`` (and perhaps ``camera_pose/``); readers never need the station files.

Crash safety: a spool file is written under a temporary name and renamed before the journal
line that references it is appended, so the journal never points at a partial file; a crash
can leave at most a truncated last journal line, which :meth:`Session.journal` ignores. Journal,
manifest and spool are accounted for against each other by :mod:`capture.reconcile`.

Every problem with a file on disk raises :class:`SessionError` whose one-line message starts
with the offending path and says what is wrong.
"""
from __future__ import annotations

import io
import json
import math
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from calibrate.calibration import CalibrationError, read_calibration
from calibrate.camera import Intrinsics, optimal_intrinsics
from capture.device import CameraFrame, DepthGeometry, FrameSet, RigInfo
# SessionError and the camera_pose API live in their own modules; re-exported here.
from capture._io import (_CAM_RE, SessionError, _atomic_write_bytes, _camera_index,
                         load_json)
from capture.integrity import check_camera_matrix, check_finite, check_rigid, jpeg_problem, load_npy
from capture.camera_pose import (CONFIG_SCALE, CameraPose, _config_paths, _peek_camera_count,
                                 _pick_scene, read_camera_pose, write_camera_pose)

__all__ = [
    "SessionError", "SessionWriter", "Session", "SessionCamera", "CameraPose",
    "open_session", "write_camera_pose", "read_camera_pose",
    "FORMAT", "FORMAT_VERSION", "STATES", "CONFIG_SCALE",
    "rgb_relpath", "depth_relpath",
]

FORMAT = "station-session"
FORMAT_VERSION = 1
#: Manifest states, in the order a session normally passes through them.
STATES = ("recording", "recorded", "finalized", "crashed")

MANIFEST_NAME = "session.json"
JOURNAL_NAME = "frames.jsonl"
CALIBRATION_NAME = "calibration.json"

_RGB_RE = re.compile(r"^(\d+)\.png$")
_DEPTH_RE = re.compile(r"^(\d+)_depth\.png$")
_SPOOL_COLOR_RE = re.compile(r"^(\d+)_color\.(jpg|png)$")
_SPOOL_DEPTH_RE = re.compile(r"^(\d+)_depth\.npy$")
_SPOOL_IR_RE = re.compile(r"^(\d+)_ir\.npy$")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------------------------
# paths and small helpers
# --------------------------------------------------------------------------------------------

def rgb_relpath(cam: str, n: int) -> str:
    """Path of frame ``n``'s colour PNG relative to the session root (POSIX separators)."""
    return f"rgbd/{cam}/rgb/{int(n)}.png"


def depth_relpath(cam: str, n: int) -> str:
    """Path of frame ``n``'s registered depth PNG relative to the session root."""
    return f"rgbd/{cam}/trans_depth/{int(n)}_depth.png"


def _spool_color_relpath(cam: str, n: int, ext: str) -> str:
    return f"spool/{cam}/{int(n)}_color.{ext}"


def _spool_depth_relpath(cam: str, n: int) -> str:
    return f"spool/{cam}/{int(n)}_depth.npy"


def _spool_ir_relpath(cam: str, n: int) -> str:
    return f"spool/{cam}/{int(n)}_ir.npy"


def _numbered(directory: Path, pattern: re.Pattern) -> dict[int, Path]:
    """Files in ``directory`` whose names match ``pattern`` (group 1 = frame number)."""
    out: dict[int, Path] = {}
    if not directory.is_dir():
        return out
    for p in directory.iterdir():
        m = pattern.match(p.name)
        if m:
            n = int(m.group(1))
            if n in out:
                raise SessionError(f"{p}: frame {n} also stored as {out[n].name}")
            out[n] = p
    return out


def _encode_png(image: np.ndarray, compression: int, what: str) -> bytes:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise SessionError(f"{what}: OpenCV could not encode the image as PNG")
    return buf.tobytes()


def _png_size_px(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk, without decoding the image."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise SessionError(f"{path}: cannot read ({e.strerror})") from None
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise SessionError(f"{path}: not a PNG file")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _json_number(x: float) -> float | None:
    # JSON has no NaN; an unknown value (temperature of a frame without IMU data) is null.
    x = float(x)
    return None if math.isnan(x) else x


def _utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


# --------------------------------------------------------------------------------------------
# manifest, calibration.json
# --------------------------------------------------------------------------------------------

def _read_manifest(path: Path) -> dict:
    m = load_json(path)
    if not isinstance(m, dict):
        raise SessionError(f"{path}: expected a JSON object at the top level")
    if m.get("format") != FORMAT:
        raise SessionError(f"{path}: format is {m.get('format')!r}, expected {FORMAT!r}")
    if m.get("format_version") != FORMAT_VERSION:
        raise SessionError(f"{path}: format_version {m.get('format_version')!r} is not supported "
                           f"(this station reads {FORMAT_VERSION})")
    for key in ("name", "state", "rig"):
        if key not in m:
            raise SessionError(f"{path}: missing key {key}")
    if not isinstance(m["state"], str):
        raise SessionError(f"{path}: state must be a string, got {m['state']!r}")
    return m


def _rig_from_manifest(manifest: dict, path: Path) -> RigInfo:
    try:
        rig = RigInfo.from_dict(manifest["rig"])
    except KeyError as e:
        raise SessionError(f"{path}: rig is missing key {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        raise SessionError(f"{path}: rig is malformed ({e})") from None
    for c in rig.cameras:
        where = f"{path}: rig camera {c.name} factory_calibration"
        for kind in ("color", "depth"):
            lens = getattr(c.factory, kind)
            check_camera_matrix(lens.K, lens.size, f"{where}.{kind}.K")
            check_finite(lens.dist, None, f"{where}.{kind}.dist")
        check_rigid(c.factory.depth_to_color, f"{where}.depth_to_color")
    names = [c.name for c in rig.cameras]
    if not names or len(set(names)) != len(names):
        raise SessionError(f"{path}: rig camera names must be distinct and non-empty, got {names}")
    for nm in names:
        _camera_index(nm, path)
    return rig


@dataclass(frozen=True)
class SessionCamera:
    """What is known about one camera of a session.

    Attributes
    ----------
    name : str
        ``cam<k>``.
    serial : str
        Device serial ("" when no source names it).
    intrinsics : Intrinsics
        Lens model of the colour camera at image scale (1920×1080 for the dataset), with
        distortion.
    optimal : Intrinsics
        Intrinsics of the undistorted ``rgbd/`` images (zero distortion).
    world_to_camera : ndarray of shape (4, 4) or None
        Pose in metres; None when only a factory calibration is known.
    source : str
        Where these came from: the calibration.json or config path, or ``"factory"``.
    """
    name: str
    serial: str
    intrinsics: Intrinsics
    optimal: Intrinsics
    world_to_camera: np.ndarray | None
    source: str


def _read_calibration(path: Path, names: Sequence[str]) -> dict[str, SessionCamera]:
    try:
        cal = read_calibration(path)
    except CalibrationError as e:
        raise SessionError(str(e)) from None
    by_name: dict[str, SessionCamera] = {}
    for i, c in enumerate(cal.cameras):
        where = f"cameras[{i}]"
        for key in ("serial", "image_size", "dist", "K_optimal"):
            if key not in c.key_order:
                raise SessionError(f"{path}: missing key {where}.{key}")
        w, h = c.image_size_px
        K = check_camera_matrix(c.K, (w, h), f"{path}: {where}.K")
        K_opt = check_camera_matrix(c.K_optimal, (w, h), f"{path}: {where}.K_optimal")
        check_finite(c.dist, None, f"{path}: {where}.dist")
        pose = None if c.world_to_camera is None else check_rigid(c.world_to_camera, f"{path}: {where}.world_to_camera")
        by_name[c.name] = SessionCamera(c.name, c.serial, Intrinsics(w, h, K, c.dist),
                                        Intrinsics(w, h, K_opt, np.zeros(8)), pose, str(path))
    lacking = [nm for nm in names if nm not in by_name]
    if lacking:
        raise SessionError(f"{path}: no entry for camera(s) {lacking}")
    return {nm: by_name[nm] for nm in names}


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------

class Session:
    """A session directory opened for reading: see :func:`open_session`.

    Attributes
    ----------
    root : Path
    name : str
        From the manifest, else the directory name.
    manifest : dict or None
        ``session.json``; None for a published scene.
    rig : RigInfo or None
        The rig that recorded it; None for a published scene.
    camera_names : list of str
        ``cam<k>`` in numeric order.
    frame_numbers : list of int
        Frame numbers with an ``rgb/<n>.png`` in any camera, sorted numerically.
    cameras : dict of str to SessionCamera
    scene : str or None
        The camera_pose scene used, if any.
    """

    def __init__(self, root: Path, *, camera_pose_dir: Path | None = None, scene: str | None = None):
        self.root = root
        manifest_path = root / MANIFEST_NAME
        self.manifest: dict | None = _read_manifest(manifest_path) if manifest_path.exists() else None
        self.rig: RigInfo | None = (_rig_from_manifest(self.manifest, manifest_path)
                                    if self.manifest is not None else None)
        self.name: str = str(self.manifest["name"]) if self.manifest else root.name
        self.camera_names: list[str] = self._find_cameras()
        self._rgb = {c: _numbered(root / "rgbd" / c / "rgb", _RGB_RE) for c in self.camera_names}
        if self.manifest is None:
            for c, frames in self._rgb.items():
                if not frames:
                    raise SessionError(f"{root / 'rgbd' / c / 'rgb'}: no frames (<n>.png)")
        self.frame_numbers: list[int] = sorted(set().union(*self._rgb.values()))
        self.scene: str | None = None
        self.cameras: dict[str, SessionCamera] = self._find_calibration(camera_pose_dir, scene)
        self._journaled_ir: dict[tuple[str, int], str] = {}
        self._journaled_ir_upto = 0

    # ---- structure ---------------------------------------------------------------------------

    def _find_cameras(self) -> list[str]:
        rgbd = self.root / "rgbd"
        on_disk = []
        if rgbd.is_dir():
            on_disk = [p.name for p in rgbd.iterdir() if p.is_dir() and _CAM_RE.match(p.name)]
        if self.rig is None:
            if not rgbd.is_dir():
                raise SessionError(f"{self.root}: no rgbd/ directory (not a session or a scene)")
            if not on_disk:
                raise SessionError(f"{rgbd}: no cam<k> folders")
            return sorted(on_disk, key=lambda c: _camera_index(c, rgbd))
        names = [c.name for c in self.rig.cameras]
        stray = sorted(set(on_disk) - set(names))
        if stray:
            raise SessionError(f"{rgbd}: folders {stray} are not cameras of the rig in "
                               f"{MANIFEST_NAME} ({names})")
        return sorted(names, key=lambda c: _camera_index(c, self.root / MANIFEST_NAME))

    def _image_size_px(self, cam: str) -> tuple[int, int] | None:
        frames = self._rgb.get(cam)
        if frames:
            return _png_size_px(frames[min(frames)])
        if self.rig is not None:
            return self.rig.camera(cam).factory.color.size
        return None

    def _find_calibration(self, camera_pose_dir: Path | None, scene: str | None
                          ) -> dict[str, SessionCamera]:
        # An explicit camera_pose_dir is what the caller asked for, so it outranks the files the
        # session happens to contain; otherwise the full calibration beats the published config.
        calibration_path = self.root / CALIBRATION_NAME
        if camera_pose_dir is None and calibration_path.exists():
            return _read_calibration(calibration_path, self.camera_names)
        pose_dir = camera_pose_dir if camera_pose_dir is not None else self.root / "camera_pose"
        if camera_pose_dir is not None or _config_paths(pose_dir):
            if scene is None and self.manifest is not None and len(_config_paths(pose_dir)) > 1:
                scene = self.manifest.get("scene")
            return self._from_camera_pose(pose_dir, scene)
        if self.rig is not None:
            # Finalize undistorts to the factory lens's alpha-0 optimal camera, so that is
            # what the rgbd/ images are until a calibration says otherwise.
            return {c.name: SessionCamera(c.name, c.serial, c.factory.color,
                                          Intrinsics(*c.factory.color.size, optimal_intrinsics(
                                              c.factory.color.K, c.factory.color.dist, *c.factory.color.size)),
                                          None, "factory")
                    for c in self.rig.cameras}
        raise SessionError(f"{self.root}: no calibration.json, camera_pose/ or session.json to "
                           "give camera intrinsics; pass camera_pose_dir= (the scene family's "
                           "camera_pose folder)")

    def _from_camera_pose(self, pose_dir: Path, scene: str | None) -> dict[str, SessionCamera]:
        scene, config_path = _pick_scene(pose_dir, scene)
        indices = {c: _camera_index(c, self.root) for c in self.camera_names}
        # Sizes are needed per config index; cameras absent from the session keep the first
        # camera's size (only their intrinsics object carries it, and nobody reads those).
        fallback = self._image_size_px(self.camera_names[0])
        if fallback is None:
            raise SessionError(f"{self.root}: no rgb image or rig to give {self.camera_names[0]}'s "
                               "image size")
        cfg_n = _peek_camera_count(config_path)
        sizes = [fallback] * cfg_n
        for c, k in indices.items():
            if k >= cfg_n:
                raise SessionError(f"{config_path}: no camera_config entry for {c} "
                                   f"(config has cameras 0…{cfg_n - 1})")
            sizes[k] = self._image_size_px(c) or fallback
        pose = read_camera_pose(pose_dir, scene=scene, image_sizes_px=sizes)
        self.scene = pose.scene
        out = {}
        for c, k in indices.items():
            serial = pose.serials[k]
            if self.rig is not None and self.rig.camera(c).serial != serial:
                raise SessionError(f"{config_path}: {c} has serial {serial!r} but the rig in "
                                   f"{MANIFEST_NAME} says {self.rig.camera(c).serial!r}")
            world_to_camera = None if pose.world_to_camera is None else pose.world_to_camera[k]
            out[c] = SessionCamera(c, serial, pose.intrinsics[k], pose.optimal[k],
                                   world_to_camera, str(config_path))
        return out

    def rgbd_intrinsics(self) -> dict[str, np.ndarray]:
        """K of each camera's ``rgbd/`` images: what finalize undistorted them to (its
        ``finalize.json``), else the calibration this session reads (``cameras[cam].optimal``).
        The two differ when a calibration.json was added after finalizing."""
        path = self.root / "finalize.json"
        if not path.exists():
            return {c: self.cameras[c].optimal.K for c in self.camera_names}
        try:
            cams = json.loads(path.read_text(encoding="utf-8"))["params"]["cameras"]
            return {c: np.asarray(cams[c]["K_optimal"], np.float64).reshape(3, 3) for c in self.camera_names}
        except (OSError, KeyError, ValueError, TypeError):
            raise SessionError(f"{path}: no params.cameras.<cam>.K_optimal for every camera") from None

    # ---- frames ------------------------------------------------------------------------------

    def camera_frames(self, cam: str) -> list[int]:
        """Frame numbers with a colour PNG for ``cam``, sorted numerically."""
        return sorted(self._rgb[self._check_cam(cam)])

    def _check_cam(self, cam: str) -> str:
        if cam not in self._rgb:
            raise KeyError(f"{self.root}: no camera {cam!r} (have {self.camera_names})")
        return cam

    def read_rgb(self, cam: str, n: int) -> np.ndarray:
        """Frame ``n`` of ``cam`` as an (H, W, 3) uint8 BGR array (undistorted, optimal K)."""
        path = self.root / rgb_relpath(self._check_cam(cam), n)
        img = _imread(path)
        if img.dtype != np.uint8:
            raise SessionError(f"{path}: dtype {img.dtype}, expected 8-bit colour")
        if img.ndim == 3 and img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        if img.ndim != 3 or img.shape[2] != 3:
            raise SessionError(f"{path}: shape {img.shape}, expected a 3-channel colour image")
        self._check_size(path, cam, img)
        return img

    def read_depth(self, cam: str, n: int) -> np.ndarray:
        """Frame ``n`` of ``cam`` as an (H, W) uint16 array of millimetres (0 = no measurement),
        registered to the undistorted colour image."""
        path = self.root / depth_relpath(self._check_cam(cam), n)
        img = _imread(path)
        if img.dtype != np.uint16:
            raise SessionError(f"{path}: dtype {img.dtype}, expected uint16 millimetres")
        if img.ndim != 2:
            raise SessionError(f"{path}: shape {img.shape}, expected a single-channel depth image")
        self._check_size(path, cam, img)
        return img

    def _check_size(self, path: Path, cam: str, img: np.ndarray) -> None:
        w, h = self.cameras[cam].optimal.size
        if img.shape[:2] != (h, w):
            raise SessionError(f"{path}: image is {img.shape[1]}×{img.shape[0]} px but {cam}'s "
                               f"intrinsics are for {w}×{h} px")

    def journal(self) -> list[dict]:
        """The frameset journal, one dict per line of ``frames.jsonl``.

        A last line without its newline that is not valid JSON is what a crash mid-append
        leaves: it is ignored. Any other malformed line is a :class:`SessionError`. A session
        without a journal (a published scene) gives an empty list.
        """
        return _read_journal(self.root / JOURNAL_NAME)

    def spool_frames(self, cam: str) -> list[int]:
        """Frame numbers with a spooled colour or depth file for ``cam``, sorted numerically."""
        d = self.root / "spool" / self._check_cam(cam)
        return sorted(set(_numbered(d, _SPOOL_COLOR_RE)) | set(_numbered(d, _SPOOL_DEPTH_RE)))

    def _ir_journaled(self, cam: str, n: int) -> bool:
        # Read once, and again only for frames past what was read (a session still recording).
        if n > self._journaled_ir_upto:
            records = self.journal()
            self._journaled_ir = {(c, r["index"]): (e.get("files") or {})["ir"] for r in records
                                  for c, e in (r.get("cameras") or {}).items()
                                  if isinstance(e, dict) and (e.get("files") or {}).get("ir")}
            self._journaled_ir_upto = max((r["index"] for r in records), default=0)
        return (cam, n) in self._journaled_ir

    def spool_ir_frames(self, cam: str) -> list[int]:
        """Frame numbers with a spooled IR image for ``cam``, sorted numerically."""
        return sorted(_numbered(self.root / "spool" / self._check_cam(cam), _SPOOL_IR_RE))

    @property
    def has_spool(self) -> bool:
        """Whether any camera has spooled frames (the raw record of a station capture)."""
        return any(self.spool_frames(c) for c in self.camera_names)

    def read_spool(self, cam: str, n: int) -> tuple[bytes | np.ndarray | None, np.ndarray | None]:
        """The raw record of frame ``n`` of ``cam``.

        Returns
        -------
        color : bytes or ndarray or None
            The sensor's MJPEG bytes verbatim (``.jpg``), or an (H, W, 3) uint8 BGR array when
            the rig delivered decoded colour (``.png``); None when no colour was recorded.
        depth : ndarray of shape (H, W), uint16, or None
            Millimetres, in the geometry the journal names (the depth camera's, normally).
        """
        d = self.root / "spool" / self._check_cam(cam)
        jpg, png = d / f"{int(n)}_color.jpg", d / f"{int(n)}_color.png"
        depth_path = d / f"{int(n)}_depth.npy"
        color: bytes | np.ndarray | None = None
        if jpg.exists():
            color = jpg.read_bytes()
        elif png.exists():
            color = _imread(png)
        depth = None
        if depth_path.exists():
            depth = load_npy(depth_path, "depth")
            if depth.dtype != np.uint16 or depth.ndim != 2:
                raise SessionError(f"{depth_path}: {depth.dtype} {depth.shape}, expected a 2-D "
                                   "uint16 depth image")
        if color is None and depth is None:
            raise SessionError(f"{d}: no spooled colour or depth for frame {n}")
        return color, depth

    def read_spool_ir(self, cam: str, n: int) -> np.ndarray | None:
        """Frame ``n``'s IR image of ``cam``: (H, W) uint16 in the depth camera's raw geometry
        (the rig's factory depth lens size), or None when that frame has no IR recorded.

        A frame whose journal line names an IR file that is not there is a
        :class:`SessionError` (lost data, not a frame without IR)."""
        path = self.root / _spool_ir_relpath(self._check_cam(cam), n)
        if not path.exists():
            if self._ir_journaled(cam, int(n)):
                raise SessionError(f"{path}: the journal lists this IR file but it is missing")
            return None
        ir = load_npy(path, "IR")
        if ir.dtype != np.uint16 or ir.ndim != 2:
            raise SessionError(f"{path}: {ir.dtype} {ir.shape}, expected a 2-D uint16 IR image")
        if self.rig is not None:
            w, h = self.rig.camera(cam).factory.depth.size
            if ir.shape != (h, w):
                raise SessionError(f"{path}: IR image is {ir.shape[1]}×{ir.shape[0]} px but {cam}'s "
                                   f"depth camera is {w}×{h} px")
        return ir


def _imread(path: Path) -> np.ndarray:
    if not path.is_file():
        raise SessionError(f"{path}: file not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SessionError(f"{path}: unreadable or corrupt image")
    return img


def _read_journal(path: Path) -> list[dict]:
    if not path.exists():
        return []
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SessionError(f"{path}: cannot read ({e.strerror})") from None
    lines = data.split(b"\n")
    # split() leaves b"" after a final newline; anything else there is an unterminated line.
    unterminated = lines.pop()
    records = []
    for i, raw in enumerate(lines, start=1):
        if raw.strip():
            records.append(_journal_record(raw, path, i))
    if unterminated.strip():
        try:
            records.append(_journal_record(unterminated, path, len(lines) + 1))
        except SessionError:
            pass  # the partial append of a crash: the frameset never made it to the journal
    return records


def _journal_record(raw: bytes, path: Path, line_no: int) -> dict:
    try:
        rec = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SessionError(f"{path}: line {line_no} is not valid JSON ({e})") from None
    if not isinstance(rec, dict) or not isinstance(rec.get("index"), int):
        raise SessionError(f"{path}: line {line_no} is not a frameset record (no integer index)")
    return rec


def open_session(path: str | os.PathLike, *, camera_pose_dir: str | os.PathLike | None = None,
                 scene: str | None = None) -> Session:
    """Open a station session or a published SceneHub4D scene for reading.

    Parameters
    ----------
    path : path
        The session (or scene) directory, the one holding ``rgbd/``.
    camera_pose_dir : path, optional
        A ``camera_pose`` folder to take intrinsics and poses from (a published scene keeps it
        beside the scenes). When given it is used in preference to the session's own files.
    scene : str, optional
        Which scene's config to use when the camera_pose folder holds several; defaults to the
        manifest's ``scene``.

    Returns
    -------
    Session

    Notes
    -----
    Calibration comes, in order, from ``camera_pose_dir``, ``calibration.json``, the session's
    ``camera_pose/``, then the rig's factory calibration (no poses). Opening reads only headers;
    images are decoded by the ``read_*`` methods.
    """
    root = Path(path)
    if not root.is_dir():
        raise SessionError(f"{root}: not a directory")
    pose_dir = None if camera_pose_dir is None else Path(camera_pose_dir)
    if pose_dir is not None and not pose_dir.is_dir():
        raise SessionError(f"{pose_dir}: camera_pose_dir is not a directory")
    return Session(root, camera_pose_dir=pose_dir, scene=scene)


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------

class SessionWriter:
    """Writes a station session: manifest, spool, journal and dataset frames.

    Parameters
    ----------
    root : path
        Session directory; created. An existing non-empty directory is refused unless
        ``resume=True``, which continues its journal after the last complete frameset.
    rig : RigInfo
        The rig being recorded (stored in the manifest).
    name : str
        Session name.
    scene : str
        Scene name for the ``camera_pose`` files.
    capture_settings : dict
        Free-form JSON-serialisable settings (exposure_usec, white_balance_k, gain,
        powerline_hz, depth_delay_step_usec, …).
    software_version : str, optional
        Defaults to the installed ``station`` package version.
    png_compression : int
        ``cv2.IMWRITE_PNG_COMPRESSION`` level for PNGs (1: ~0.2 s per 1080p RGB-D frame).
    fsync : bool
        Fsync each spool file and journal line (on by default: that is what makes a crash lose
        at most the frameset being written).
    clock : callable returning an ISO-8601 UTC string, optional
        Source of the manifest's timestamps (a fixed one makes synthetic sessions
        byte-identical).

    Use as a context manager: leaving normally sets state "recorded"; leaving on an exception
    sets "crashed".
    """

    def __init__(self, root: str | os.PathLike, rig: RigInfo, *, name: str, scene: str,
                 capture_settings: dict, software_version: str | None = None,
                 resume: bool = False, png_compression: int = 1, fsync: bool = True,
                 clock: Callable[[], str] | None = None):
        self.root = Path(root)
        self.rig = rig
        self.png_compression = int(png_compression)
        self.fsync = bool(fsync)
        self._clock = clock or _utc_now
        self._pool: ThreadPoolExecutor | None = None
        self._manifest_path = self.root / MANIFEST_NAME
        self._journal_path = self.root / JOURNAL_NAME
        self._closed = False
        try:
            json.dumps(capture_settings, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise SessionError(f"{self._manifest_path}: capture_settings are not JSON ({e})") from None
        if self.root.exists() and not self.root.is_dir():
            raise SessionError(f"{self.root}: exists and is not a directory")
        existing = self.root.is_dir() and any(self.root.iterdir())
        if existing and not resume:
            raise SessionError(f"{self.root}: directory exists and is not empty "
                               "(choose a new directory, or resume an interrupted recording)")
        names = [c.name for c in rig.cameras]
        for nm in names:
            _camera_index(nm, self._manifest_path)
        self._next_n = 1
        if existing:
            self.manifest = self._resume(rig)
        else:
            self.manifest = {
                "format": FORMAT, "format_version": FORMAT_VERSION,
                "software_version": software_version or _package_version(),
                "name": name, "created_utc": self._clock(), "state": "recording",
                "rig": rig.to_dict(), "capture": dict(capture_settings), "scene": scene,
            }
        for c in names:
            for sub in ("rgbd/{c}/rgb", "rgbd/{c}/trans_depth", "spool/{c}"):
                (self.root / sub.format(c=c)).mkdir(parents=True, exist_ok=True)
        self.manifest["state"] = "recording"
        self._write_manifest()
        self._journal = open(self._journal_path, "ab")

    def _resume(self, rig: RigInfo) -> dict:
        manifest = _read_manifest(self._manifest_path)
        old = _rig_from_manifest(manifest, self._manifest_path)
        if [(c.name, c.serial) for c in old.cameras] != [(c.name, c.serial) for c in rig.cameras]:
            raise SessionError(f"{self._manifest_path}: recorded with cameras "
                               f"{[(c.name, c.serial) for c in old.cameras]}, cannot resume with "
                               f"{[(c.name, c.serial) for c in rig.cameras]}")
        records = _read_journal(self._journal_path)
        self._truncate_partial_journal_line()
        for tmp in self.root.glob("spool/*/.*.tmp"):
            tmp.unlink()  # partial spool files from the crash; no journal line refers to them
        if records:
            self._next_n = max(r["index"] for r in records) + 1
        manifest.setdefault("resumed_utc", []).append(_utc_now())
        return manifest

    def _truncate_partial_journal_line(self) -> None:
        # Appending after a crash's partial line would glue the two into one malformed line.
        if not self._journal_path.exists():
            return
        data = self._journal_path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end != len(data):
            with open(self._journal_path, "r+b") as f:
                f.truncate(end)

    # ---- context manager ---------------------------------------------------------------------

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and not self._closed:
            self.set_state("crashed")
            self._journal.close()
            self._closed = True
        else:
            self.close()

    # ---- manifest ----------------------------------------------------------------------------

    def _write_manifest(self) -> None:
        data = json.dumps(self.manifest, indent=2, allow_nan=False) + "\n"
        _atomic_write_bytes(self._manifest_path, data.encode(), fsync=self.fsync)

    def set_state(self, state: str) -> None:
        """Record the session's state in the manifest (one of :data:`STATES`)."""
        if state not in STATES:
            raise ValueError(f"state {state!r} is not one of {STATES}")
        self.manifest["state"] = state
        self._write_manifest()

    def close(self) -> None:
        """Close the journal and mark the session "recorded" (idempotent)."""
        if self._closed:
            return
        self._journal.close()
        self._closed = True
        if self._pool is not None:
            self._pool.shutdown()
        self.manifest["closed_utc"] = self._clock()
        self.manifest["frames_journaled"] = self._next_n - 1
        self.set_state("recorded")

    # ---- frames ------------------------------------------------------------------------------

    def append(self, frameset: FrameSet, *, notes: dict | None = None) -> dict:
        """Spool a frameset's images and append its journal line.

        Every rig camera appears in the record: under ``cameras`` when it delivered (with
        ``error`` set when its frame is unusable) or under ``missing`` with the reason. The
        frame number ``n`` is the writer's own count from 1; the rig's index is kept as
        ``rig_index``. ``notes`` (JSON-serialisable) are added to the record as they are, e.g.
        the sync problems a recorder found in the frameset.

        Returns
        -------
        dict
            The journal record as written.
        """
        if self._closed:
            raise SessionError(f"{self._journal_path}: writer is closed")
        names = [c.name for c in self.rig.cameras]
        stray = sorted(set(frameset.frames) - set(names))
        if stray:
            raise SessionError(f"{self._manifest_path}: frameset {frameset.index} has cameras "
                               f"{stray} that are not in the rig ({names})")
        n = self._next_n
        missing = {cam: frameset.missing.get(cam, "absent from the frameset")
                   for cam in names if cam not in frameset.frames}
        present = [cam for cam in names if cam in frameset.frames]
        # The cameras' files are written (and fsynced) concurrently: fsync latency, not
        # bandwidth, limits a serial writer (measured here: 23.5 ms per 4-camera frameset
        # serially, 6 ms with 8 threads; 30 fps leaves 33 ms).
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=max(1, len(names)), thread_name_prefix="spool")
        entries = self._pool.map(lambda cam: self._spool(cam, n, frameset.frames[cam]), present)
        cameras: dict[str, dict] = dict(zip(present, entries))
        hosts = [c["host_timestamp_nsec"] for c in cameras.values()]
        complete = not missing and all("error" not in c for c in cameras.values())
        record = {
            "index": n, "rig_index": int(frameset.index),
            "status": "complete" if complete else "incomplete",
            "host_timestamp_nsec": min(hosts) if hosts else None,
            "cameras": cameras, "missing": missing,
        }
        if notes:
            record.update(notes)
        line = json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n"
        self._journal.write(line.encode())
        self._journal.flush()
        if self.fsync:
            os.fsync(self._journal.fileno())
        self._next_n = n + 1
        return record

    def _spool(self, cam: str, n: int, frame: CameraFrame) -> dict:
        files: dict[str, str | None] = {"color": None, "depth": None}
        problems = [frame.error] if frame.error else []
        if frame.color is None:
            problems.append("no colour image")
        elif frame.color_is_encoded:
            data = bytes(frame.color)
            if not frame.error and (why := jpeg_problem(data)):
                problems.append(why)
            files["color"] = _spool_color_relpath(cam, n, "jpg")
        else:
            arr = np.asarray(frame.color)
            if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
                raise SessionError(f"{self.root / 'spool' / cam}: frame {n} colour is "
                                   f"{arr.dtype} {arr.shape}, expected (H, W, 3) uint8 BGR")
            data = _encode_png(arr, self.png_compression, f"{self.root / 'spool' / cam}")
            files["color"] = _spool_color_relpath(cam, n, "png")
        if files["color"] is not None:
            _atomic_write_bytes(self.root / files["color"], data, fsync=self.fsync)
        if frame.depth is None:
            problems.append("no depth image")
        else:
            depth = np.asarray(frame.depth)
            if depth.dtype != np.uint16 or depth.ndim != 2:
                raise SessionError(f"{self.root / 'spool' / cam}: frame {n} depth is "
                                   f"{depth.dtype} {depth.shape}, expected (H, W) uint16 mm")
            files["depth"] = _spool_depth_relpath(cam, n)
            _atomic_write_bytes(self.root / files["depth"], _npy_bytes(depth), fsync=self.fsync)
        if frame.ir is not None:
            ir = np.asarray(frame.ir)
            if ir.dtype != np.uint16 or ir.ndim != 2:
                raise SessionError(f"{self.root / 'spool' / cam}: frame {n} IR is "
                                   f"{ir.dtype} {ir.shape}, expected (H, W) uint16")
            # IR and depth come off the same sensor: other sizes mean a backend bug, and a
            # reader could not tell which image is wrong.
            if (frame.depth is not None and frame.depth_geometry == DepthGeometry.DEPTH_CAMERA
                    and ir.shape != np.shape(frame.depth)):
                raise SessionError(f"{self.root / 'spool' / cam}: frame {n} IR is {ir.shape[1]}×{ir.shape[0]} px "
                                   f"but its depth is {np.shape(frame.depth)[1]}×{np.shape(frame.depth)[0]} px")
            files["ir"] = _spool_ir_relpath(cam, n)
            _atomic_write_bytes(self.root / files["ir"], _npy_bytes(ir), fsync=self.fsync)
        entry = {
            "color_timestamp_usec": int(frame.color_timestamp_usec),
            "depth_timestamp_usec": int(frame.depth_timestamp_usec),
            "host_timestamp_nsec": int(frame.host_timestamp_nsec),
            "exposure_usec": int(frame.exposure_usec),
            "temperature_c": _json_number(frame.temperature_c),
            "depth_geometry": DepthGeometry(frame.depth_geometry).value,
            "files": files,
        }
        if problems:
            entry["error"] = "; ".join(problems)
        return entry

    def write_dataset_frame(self, cam: str, n: int, rgb_bgr: np.ndarray, depth_mm: np.ndarray
                            ) -> tuple[Path, Path]:
        """Write frame ``n`` of ``cam`` into the published ``rgbd/`` tree.

        Parameters
        ----------
        cam : str
            A rig camera name.
        n : int
            Frame number, ≥ 1.
        rgb_bgr : ndarray of shape (H, W, 3), uint8
            Undistorted colour (optimal intrinsics), BGR.
        depth_mm : ndarray of shape (H, W), uint16
            Depth registered to ``rgb_bgr`` in millimetres; 0 = no measurement.

        Returns
        -------
        rgb_path, depth_path : Path
        """
        if cam not in [c.name for c in self.rig.cameras]:
            raise SessionError(f"{self.root / 'rgbd'}: {cam!r} is not a rig camera")
        if int(n) < 1:
            raise SessionError(f"{self.root / 'rgbd' / cam}: frame numbers start at 1, got {n}")
        rgb, depth = np.asarray(rgb_bgr), np.asarray(depth_mm)
        rgb_path, depth_path = self.root / rgb_relpath(cam, n), self.root / depth_relpath(cam, n)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise SessionError(f"{rgb_path}: colour is {rgb.dtype} {rgb.shape}, expected (H, W, 3) uint8")
        if depth.dtype != np.uint16 or depth.shape != rgb.shape[:2]:
            raise SessionError(f"{depth_path}: depth is {depth.dtype} {depth.shape}, expected "
                               f"uint16 {rgb.shape[:2]} to match the colour image")
        _atomic_write_bytes(rgb_path, _encode_png(rgb, self.png_compression, str(rgb_path)),
                            fsync=self.fsync)
        _atomic_write_bytes(depth_path, _encode_png(depth, self.png_compression, str(depth_path)),
                            fsync=self.fsync)
        return rgb_path, depth_path


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def _package_version() -> str:
    from importlib import metadata
    try:
        return metadata.version("station")
    except metadata.PackageNotFoundError:
        return "unknown"
