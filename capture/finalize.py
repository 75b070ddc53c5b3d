"""Finalize a recorded session: from the raw spool to the published ``rgbd/`` tree.

For every camera-frame the journal says was delivered, the spooled MJPEG colour is decoded,
undistorted to the session's optimal intrinsics (``open_session(...).cameras[cam]``: the
calibration.json when there is one, else camera_pose/, else the factory lens's alpha-0 optimal
camera) and the raw depth is registered to that undistorted colour camera with the factory
depth intrinsics and depth→colour transform from session.json (:mod:`capture.register`). Both
PNGs are written under a temporary name and renamed.

With a calibration (``calibration=`` / ``--calibration``, a calibration.json from
``station-calibrate rig``) the colour is undistorted with its colour lens to its
``K_optimal`` and the depth registered with its depth lens and depth→colour; where it has no
``depth`` or ``depth_to_color`` the unit's factory values are used and ``notes`` says so (see
:mod:`capture.finalize_calibration`, also for calibrations made from the undistorted images).
Then session.json gets ``"calibration": {"path", "digest", "camera_pose": {relpath: sha256}}``
(path relative to the session when inside it; digest of the numbers used), later plain runs
keep using that calibration, ``factory=True`` goes back; and the session's
``camera_pose/<scene>`` files are written from it (lens, the K_optimal of the images, poses),
the ones they replace kept as ``…before_calibration`` until ``factory=True`` puts them back.

State and record: ``finalize.json`` beside session.json::

    {"format": "station-finalize", "format_version": 1,
     "state": "running" | "complete" | "incomplete",
     "params_digest": sha256 of the canonical JSON of "params",
     "camera_digests": {cam: sha256 of "png", "register" and that camera's "params"},
     "params": {"png": {...}, "register": {...}, "cameras": {cam: {"lens", "K_optimal",
                "factory", and with a calibration where they differ from the factory's:
                "depth", "depth_to_color", "undistort_to"}}},
     "calibration_source": {cam: "calibration.json" | "camera_pose/…" | "factory" | the calibration},
     "calibration": {"path", "digest", "camera_pose", "cameras": {cam: where its colour lens,
                     depth lens and depth→colour came from}, "notes"}   (with a calibration only),
     "software": {"station", "opencv", "numpy"},
     "framesets": int, "camera_frames": int (journaled as delivered), "written": int,
     "missing": [{"camera", "n", "why"}, …]   (delivered, not written, with why),
     "absent_at_capture": [{"camera", "n", "why"}, …]   (the journal's own "missing"),
     "spool_dropped": bool}

It holds no clock times, so finalizing two copies of a session gives identical bytes
(PNGs and finalize.json). A re-run skips each camera-frame of a camera whose digest is
unchanged and whose two PNGs exist and are complete (header for the expected size and type,
IEND chunk at the end), re-making only absent or incomplete PNGs; a camera whose digest
changed (a recalibration of that camera, another PNG level for all) first has the PNGs of
every frame it can re-make removed and re-done, so an interrupted run never leaves a camera
mixing two calibrations (PNGs of frames whose spool is gone are left in place, and those
frames are reported missing). PNGs are not fsynced: a file cut short by a power cut fails the
completeness check and is re-made on the next run.

The manifest state becomes "finalized" only when every journaled camera-frame was written.
Frames the journal already marks unusable (a truncated JPEG, no depth image) and frames whose
spool file is missing or whose colour does not decode are listed under ``missing`` with why,
and keep the session "recorded". Cameras the journal lists as absent from a frameset never
reached the spool; they are reported under ``absent_at_capture`` and do not block.

PNG encoding: by default :mod:`capture.png` (one filter per kind in NumPy, ISA-L's deflate at
level 1: SUB for colour, UP for depth), which ``bench/bench_finalize.py`` measured at a quarter
to a sixth of OpenCV's time for the same size or smaller on the demo's 1080p capture
(docs/benchmarks.md, "Finalize"). The record says ``"library": "station"`` and which
``"deflate"`` made the files ("isal", or "zlib" where the ``isal`` package is missing: same
pixels, other bytes, so a run in the other environment re-makes the frames). With
``png_compression`` the PNGs are OpenCV's at that level, as before. OpenCV's settings that were
the default until then (:data:`CV2_PNG`, chosen by ``bench/bench_png.py``: level 1 with the RLE
strategy and SUB filter for colour, plain level 1 for depth) are the benchmark's baseline; a
session finalized with them is re-made by the next run (the parameters changed).
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from capture._io import SessionError, _atomic_write_bytes, _camera_index, load_json
from capture.camera_pose import write_camera_pose
from calibrate.camera import Intrinsics
from capture.finalize_calibration import (CameraGeometry, calibration_geometry, factory_geometry,
                                          geometry_digest)
from capture.register import load_depth_rays, register_depth, save_depth_rays, undistort_color
from capture.register import warm_up as _warm_up
from capture.png import deflate_name, encode_png
from capture.integrity import decode_jpeg, digest as _digest, file_digest as _file_digest, png_problem
from capture.reconcile import account
from capture.session import (JOURNAL_NAME, MANIFEST_NAME, Session, _package_version, depth_relpath,
                             open_session, rgb_relpath)

__all__ = ["finalize", "FinalizeResult", "MissingFrame", "FINALIZE_NAME", "DEFAULT_PNG", "CV2_PNG"]

FINALIZE_NAME = "finalize.json"
FINALIZE_FORMAT = "station-finalize"
FINALIZE_VERSION = 1

#: Default encoder settings per image kind, for :func:`capture.png.encode_png` (see the module
#: docstring for the measurements).
DEFAULT_PNG = {
    "rgb": {"level": 1, "filter": "SUB"},
    "depth": {"level": 1, "filter": "UP"},
}
#: OpenCV's settings, finalize's default before :mod:`capture.png` (the benchmark's baseline).
CV2_PNG = {
    "rgb": {"compression": 1, "strategy": "RLE", "filter": "SUB"},
    "depth": {"compression": 1, "strategy": "DEFAULT", "filter": None},
}
_STRATEGIES = {"DEFAULT": cv2.IMWRITE_PNG_STRATEGY_DEFAULT, "RLE": cv2.IMWRITE_PNG_STRATEGY_RLE,
               "FILTERED": cv2.IMWRITE_PNG_STRATEGY_FILTERED,
               "HUFFMAN_ONLY": cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
               "FIXED": cv2.IMWRITE_PNG_STRATEGY_FIXED}
_FILTERS = {"NONE": cv2.IMWRITE_PNG_FILTER_NONE, "SUB": cv2.IMWRITE_PNG_FILTER_SUB,
            "UP": cv2.IMWRITE_PNG_FILTER_UP, "AVG": cv2.IMWRITE_PNG_FILTER_AVG,
            "PAETH": cv2.IMWRITE_PNG_FILTER_PAETH}
_REGISTER = {"max_gap_mm": 50.0, "max_gap_rel": 0.03}   # register_depth's defaults, recorded
#: Upper bounds of a PNG's bytes per pixel (1080p, facts.md "PNG encoding": level 0 RGB
#: 6.2 MB and depth 4.1 MB, level 1 RGB 3.6 MB and depth 1.5 MB), for the free-space check.
_PNG_BYTES_PER_PX = {"rgb": (3.0, 1.8), "depth": (2.0, 0.75)}


@dataclass(frozen=True)
class MissingFrame:
    camera: str
    n: int
    why: str

    def to_dict(self) -> dict:
        return {"camera": self.camera, "n": self.n, "why": self.why}


@dataclass
class FinalizeResult:
    """What :func:`finalize` did.

    ``written`` and ``skipped`` count camera-frames of this run (skipped: already complete
    from an earlier run with the same parameters); ``missing`` are journaled camera-frames
    that have no dataset PNGs, with why; ``absent`` the cameras the journal itself lists as
    missing from a frameset. ``finalized`` says whether the session state is now "finalized".
    ``calibration`` is the calibration.json that made the files (None: the factory
    calibration), ``calibration_digest`` the digest of the numbers taken from it, ``sources``
    per camera where its colour lens, depth lens and depth→colour came from, ``notes`` what the
    calibration lacked or what was left undone, ``remade_cameras`` the cameras whose
    parameters changed since the last run (all their frames re-made).
    """
    session: Path
    framesets: int
    camera_frames: int
    written: int
    skipped: int
    missing: list[MissingFrame] = field(default_factory=list)
    absent: list[MissingFrame] = field(default_factory=list)
    finalized: bool = False
    spool_dropped: bool = False
    spool_kept_why: str | None = None
    workers: int = 1
    elapsed_s: float = 0.0
    params_digest: str = ""
    calibration: str | None = None
    calibration_digest: str | None = None
    sources: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    remade_cameras: list[str] = field(default_factory=list)
    written_per_camera: dict[str, int] = field(default_factory=dict)

    @property
    def framesets_per_s(self) -> float:
        return self.framesets / self.elapsed_s if self.elapsed_s > 0 else float("inf")


# --------------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------------

def _png_settings(png_compression: int | None) -> dict:
    """The "png" record: which library, and its settings per image kind."""
    if png_compression is None:
        return {"library": "station", "deflate": deflate_name(), **{k: dict(v) for k, v in DEFAULT_PNG.items()}}
    level = int(png_compression)
    if not 0 <= level <= 9:
        raise ValueError(f"png_compression must be 0…9, got {png_compression}")
    return {"library": "cv2", **{k: {"compression": level, "strategy": "DEFAULT", "filter": None}
                                 for k in ("rgb", "depth")}}


def _encoder(png: dict, kind: str):
    """image → PNG bytes for ``kind`` ("rgb", "depth") under the "png" record ``png``."""
    setting = png[kind]
    if png["library"] == "station":
        return lambda image: encode_png(image, filter=setting["filter"], level=setting["level"])
    params = _cv2_params(setting)

    def cv2_encode(image):
        ok, buf = cv2.imencode(".png", image, params)
        if not ok:
            raise cv2.error("OpenCV could not encode the PNG")
        return buf.tobytes()
    return cv2_encode


def _cv2_params(setting: dict) -> list[int]:
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(setting["compression"]),
              cv2.IMWRITE_PNG_STRATEGY, _STRATEGIES[setting["strategy"]]]
    if setting.get("filter"):
        params += [cv2.IMWRITE_PNG_FILTER, _FILTERS[setting["filter"]]]
    return params


def _camera_params(g: CameraGeometry, factory) -> dict:
    p = {"lens": g.lens.to_dict(), "K_optimal": np.asarray(g.K_optimal).tolist(), "factory": factory.to_dict()}
    # Beyond today's three keys only what differs from them, so that a plain finalize's record
    # and digests stay what they were, and a calibration that changes nothing re-makes nothing.
    if not np.array_equal(g.undistort_to, g.K_optimal):
        p["undistort_to"] = np.asarray(g.undistort_to).tolist()
    if g.registration.depth.to_dict() != factory.depth.to_dict():
        p["depth"] = g.registration.depth.to_dict()
    if not np.array_equal(g.registration.depth_to_color, factory.depth_to_color):
        p["depth_to_color"] = g.registration.depth_to_color.tolist()
    return p


def _relative(session: Session, path: str) -> str:
    try:
        return Path(path).relative_to(session.root).as_posix()
    except ValueError:
        return str(path)


def _params(session: Session, png: dict, geometry: dict[str, CameraGeometry]) -> tuple[dict, dict]:
    """The parameters that decide the output's content, and where each calibration came from."""
    cams, sources = {}, {}
    for cam in session.camera_names:
        g = geometry[cam]
        factory = session.rig.camera(cam).factory
        if g.lens.size != factory.color.size:
            raise SessionError(f"{session.root}: {cam}'s calibration ({g.sources['colour']}) is for "
                               f"{g.lens.width_px}×{g.lens.height_px} px but the camera "
                               f"recorded {factory.color.size[0]}×{factory.color.size[1]} px")
        cams[cam] = _camera_params(g, factory)
        sources[cam] = _relative(session, g.sources["colour"])
    return {"png": dict(png), "register": dict(_REGISTER), "cameras": cams}, sources


def _camera_digests(params: dict) -> dict[str, str]:
    """One digest per camera over everything that decides that camera's PNGs, so that a
    recalibration of one camera re-makes only that camera."""
    return {cam: _digest({"png": params["png"], "register": params["register"], "camera": p})
            for cam, p in params["cameras"].items()}


def _previous_camera_digests(previous: dict | None) -> dict[str, str]:
    if previous is None:
        return {}
    if isinstance(previous.get("camera_digests"), dict):
        return previous["camera_digests"]
    try:                          # a record from before per-camera digests: same inputs, same digests
        return _camera_digests(previous["params"])
    except (KeyError, TypeError, AttributeError):
        return {}


# --------------------------------------------------------------------------------------------
# per-frame work (runs in the workers, or in-process for workers=1)
# --------------------------------------------------------------------------------------------

_W: dict = {}


def _init_worker(root: str, png: dict, geometry: dict[str, CameraGeometry]) -> None:
    cv2.setNumThreads(1)          # one frame per core; OpenCV's own threads would oversubscribe
    try:
        _setup(Path(root), png, geometry)
        _warm_up()                # the registration kernel, before the first frame's clock starts
    except Exception as e:        # a Pool whose initializer raises respawns it forever: report instead
        _W["init_error"] = f"worker could not start (open the session, load the kernel): {type(e).__name__}: {e}"


def _setup(root: Path, png: dict, geometry: dict[str, CameraGeometry]) -> None:
    session = open_session(root)
    _W.clear()
    _W.update(root=root, session=session, geometry=geometry,
              encode={k: _encoder(png, k) for k in ("rgb", "depth")})


def _finalize_one(task: tuple[str, int, tuple[str, ...], str | None]) -> tuple[str, int, str | None]:
    cam, n, kinds, rays_path = task
    if "init_error" in _W:
        return cam, n, _W["init_error"]
    try:
        if rays_path is not None and "depth" in kinds:
            load_depth_rays(_W["geometry"][cam].registration.depth, rays_path)
        return cam, n, _make_frame(cam, n, kinds)
    except SessionError as e:
        return cam, n, str(e)
    except (OSError, cv2.error) as e:
        return cam, n, f"{type(e).__name__}: {e}"


def _make_frame(cam: str, n: int, kinds: tuple[str, ...] = ("rgb", "depth")) -> str | None:
    """Write the ``kinds`` ("rgb", "depth") PNGs of frame ``n`` of ``cam``; None on success,
    else why not."""
    session: Session = _W["session"]
    root: Path = _W["root"]
    g: CameraGeometry = _W["geometry"][cam]
    color, depth = session.read_spool(cam, n)
    if color is None:
        return "no colour in the spool"
    if depth is None:
        return "no depth in the spool"
    if isinstance(color, bytes):
        img = decode_jpeg(color, str(root / "spool" / cam / f"{n}_color.jpg"))
    else:
        img = color
    if img.shape[:2] != (g.lens.height_px, g.lens.width_px):
        return (f"colour is {img.shape[1]}×{img.shape[0]} px, the calibration is for "
                f"{g.lens.width_px}×{g.lens.height_px} px")
    out = []
    if "rgb" in kinds:
        out.append((root / rgb_relpath(cam, n), undistort_color(img, g.lens, g.undistort_to), "rgb"))
    if "depth" in kinds:
        out.append((root / depth_relpath(cam, n),
                    register_depth(depth, g.registration, g.K_optimal, g.size, **_REGISTER), "depth"))
    for path, image, kind in out:
        try:
            data = _W["encode"][kind](image)
        except cv2.error:
            return f"{path}: OpenCV could not encode the PNG"
        _atomic_write_bytes(path, data, fsync=False)
    return None


def _save_rays(task: tuple[str, str]) -> tuple[str, str | None]:
    """In a worker: compute camera ``cam``'s depth rays and save them for the other workers."""
    cam, path = task
    if "init_error" in _W:
        return cam, None
    try:
        save_depth_rays(_W["geometry"][cam].registration.depth, path)
    except OSError:
        return cam, None            # each worker then computes them itself, as without sharing
    return cam, path


def _share_rays(pool, make: list, tmp: str) -> dict[str, str]:
    """Each depth camera's rays computed once, by one worker, and saved where every worker
    loads them (half a second a camera, which every worker would otherwise spend on every
    camera): camera → file."""
    cams = sorted({cam for cam, _, kinds in make if "depth" in kinds}, key=lambda c: _camera_index(c, "finalize"))
    done = pool.map(_save_rays, [(cam, os.path.join(tmp, f"{cam}_rays.npz")) for cam in cams], chunksize=1)
    return {cam: path for cam, path in done if path is not None}


def _verify_one(task: tuple[str, int, int, int]) -> tuple[str, int, str | None]:
    """Decode both PNGs of a camera-frame fully (libpng checks every chunk's CRC)."""
    cam, n, w, h = task
    if "init_error" in _W:
        return cam, n, _W["init_error"]
    root: Path = _W["root"]
    for rel, dtype, ndim in ((rgb_relpath(cam, n), np.uint8, 3), (depth_relpath(cam, n), np.uint16, 2)):
        img = cv2.imread(str(root / rel), cv2.IMREAD_UNCHANGED)
        if img is None:
            return cam, n, f"{rel}: does not decode"
        if img.dtype != dtype or img.ndim != ndim or img.shape[:2] != (h, w):
            return cam, n, f"{rel}: {img.dtype} {img.shape}, expected {np.dtype(dtype)} {h}×{w}"
    return cam, n, None


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def _png_complete(path: Path, w: int, h: int, bit_depth: int, color_type: int) -> bool:
    """Whether ``path`` is a whole PNG (every chunk's CRC, IEND last) of the expected size and
    type; read, not decoded."""
    try:
        data = path.read_bytes()
    except OSError:
        return False
    return (png_problem(data) is None and data[12:16] == b"IHDR"
            and int.from_bytes(data[16:20], "big") == w and int.from_bytes(data[20:24], "big") == h
            and data[24] == bit_depth and data[25] == color_type)


def _incomplete(root: Path, cam: str, n: int, w: int, h: int) -> tuple[str, ...]:
    """Which of the frame's two PNGs ("rgb", "depth") are absent or incomplete."""
    return tuple(kind for kind, rel, bits, ctype in (("rgb", rgb_relpath(cam, n), 8, 2),
                                                     ("depth", depth_relpath(cam, n), 16, 0))
                 if not _png_complete(root / rel, w, h, bits, ctype))


def _write_json(path: Path, obj: dict) -> None:
    """One top-level key per line, lists of records one record per line: small and diffable."""
    def dump(v):
        return json.dumps(v, separators=(",", ":"), allow_nan=False)
    lines = []
    for k, v in obj.items():
        if isinstance(v, list) and v:
            v = "[\n" + ",\n".join("  " + dump(x) for x in v) + "\n ]"
        else:
            v = dump(v)
        lines.append(f" {dump(k)}: {v}")
    _atomic_write_bytes(path, ("{\n" + ",\n".join(lines) + "\n}\n").encode(), fsync=True)


def _set_state(root: Path, state: str) -> None:
    _update_manifest(root, state=state)


_UNSET = object()


def _update_manifest(root: Path, *, state: str | None = None, calibration=_UNSET) -> None:
    """Set the manifest's state and/or its ``calibration`` record (None removes it); the file is
    rewritten only when something changes, so a plain finalize leaves its bytes alone."""
    path = root / MANIFEST_NAME
    manifest = load_json(path)
    before = json.dumps(manifest, sort_keys=True)
    if state is not None:
        manifest["state"] = state
    if calibration is not _UNSET:
        if calibration is None:
            manifest.pop("calibration", None)
        else:
            manifest["calibration"] = calibration
    if json.dumps(manifest, sort_keys=True) != before:
        _atomic_write_bytes(path, (json.dumps(manifest, indent=2, allow_nan=False) + "\n").encode(),
                            fsync=True)


def _default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:       # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _plan(session: Session) -> tuple[list[dict], list[tuple[str, int, str | None]], list[MissingFrame],
                                     list[MissingFrame]]:
    """The journal; journaled usable camera-frames as (cam, n, why the spool cannot make it or
    None); camera-frames the journal marks unusable; cameras absent at capture."""
    journal = session.journal()
    usable, unusable, absent = [], [], []
    seen = set()
    for rec in journal:
        n = rec["index"]
        if n in seen:
            raise SessionError(f"{session.root / JOURNAL_NAME}: frameset {n} is journaled twice")
        seen.add(n)
        for cam, why in sorted((rec.get("missing") or {}).items()):
            absent.append(MissingFrame(cam, n, f"absent at capture: {why}"))
        for cam, entry in (rec.get("cameras") or {}).items():
            if cam not in session.camera_names:
                raise SessionError(f"{session.root / JOURNAL_NAME}: frameset {n} names camera {cam!r}, "
                                   f"not in the rig ({session.camera_names})")
            if entry.get("error"):
                unusable.append(MissingFrame(cam, n, f"unusable at capture: {entry['error']}"))
                continue
            files = entry.get("files") or {}
            lacking = [f"{kind} ({files.get(kind) or 'not journaled'})" for kind in ("color", "depth")
                       if not files.get(kind) or not (session.root / files[kind]).is_file()]
            usable.append((cam, n, "spool file missing: " + ", ".join(lacking) if lacking else None))
    return journal, usable, unusable, absent


def _unaccounted(session: Session) -> tuple[list[MissingFrame], list[str]]:
    """Framesets that session.json or the spool know of and the journal does not (a deleted or
    garbled line): each camera of them missing, so the session is not called finalized."""
    acc = account(session)
    out = []
    for n, files in acc.unjournaled.items():
        for cam in sorted({rel.split("/")[1] for rel in files}, key=lambda c: _camera_index(c, "spool")):
            out.append(MissingFrame(cam, n, "not in frames.jsonl though its spool files are: "
                                            "run `station-capture recover`"))
    for n in acc.lost:
        out += [MissingFrame(cam, n, "frameset lost: no journal line, no spool files") for cam in session.camera_names]
    return out, acc.problems


def _check_free_space(root: Path, make: list, sizes: dict, png: dict) -> None:
    """Refuse to start when the PNGs to write would not fit (a full disk half-way is worse)."""
    need = 0.0
    for cam, n, kinds in make:
        w, h = sizes[cam]
        need += w * h * sum(_PNG_BYTES_PER_PX[k][png[k].get("compression", png[k].get("level")) > 0]
                            for k in kinds)
    free = shutil.disk_usage(root).free
    if need > free:
        raise SessionError(f"{root}: finalizing {len(make)} camera-frame(s) needs about {need / 1e9:.2f} GB "
                           f"and only {free / 1e9:.2f} GB are free (free space, or finalize fewer frames)")


def _key(cam: str, n: int) -> tuple[int, int]:
    return _camera_index(cam, "finalize"), n


def _sorted_missing(frames: list[MissingFrame]) -> list[MissingFrame]:
    return sorted(frames, key=lambda m: _key(m.camera, m.n))


def _remove_stale(root: Path, frames) -> None:
    for cam, n in frames:
        for rel in (rgb_relpath(cam, n), depth_relpath(cam, n)):
            try:
                (root / rel).unlink()
            except FileNotFoundError:
                pass


def _drop_spool(session: Session, journal: list[dict]) -> None:
    root = session.root
    for rec in journal:
        for entry in (rec.get("cameras") or {}).values():
            for rel in (entry.get("files") or {}).values():
                if rel:
                    try:
                        (root / rel).unlink()
                    except FileNotFoundError:
                        pass
    spool = root / "spool"
    for tmp in spool.glob("*/.*.tmp"):
        tmp.unlink()
    for d in sorted(p for p in spool.glob("*") if p.is_dir()):
        try:
            d.rmdir()
        except OSError:
            pass                 # files the journal does not name: left for a person to look at
    try:
        spool.rmdir()
    except OSError:
        pass


# --------------------------------------------------------------------------------------------
# the entry point
# --------------------------------------------------------------------------------------------

def _calibration_to_use(session: Session, calibration, factory: bool) -> Path | None:
    """The calibration.json this run uses: the one given, else the one session.json says made
    the files (a plain re-run keeps them consistent), else none (the factory calibration)."""
    if calibration is not None:
        if factory:
            raise ValueError("finalize: give a calibration or factory=True, not both")
        path = Path(calibration)
        path = path / "calibration.json" if path.is_dir() else path
        if not path.is_file():
            raise SessionError(f"{path}: no such calibration file")
        return path
    record = session.manifest.get("calibration")
    if factory or not isinstance(record, dict):
        return None
    path = Path(record.get("path", ""))
    path = path if path.is_absolute() else session.root / path
    if not path.is_file():
        raise SessionError(f"{session.root / MANIFEST_NAME}: its files were made with the calibration "
                           f"{record.get('path')!r}, which is gone: pass --calibration FILE, or --factory "
                           "to go back to the factory calibration")
    return path


_BACKUP_SUFFIX = ".before_calibration"


def _forget_calibration(session: Session) -> list[str]:
    """Back to the factory calibration: drop session.json's calibration record, remove the
    camera_pose/ files finalize wrote for it (unless someone changed them since) and put back
    the ones they replaced."""
    record = session.manifest.get("calibration")
    notes = []
    if not isinstance(record, dict):
        return notes
    for rel, digest in (record.get("camera_pose") or {}).items():
        path = session.root / rel
        backup = path.with_name(path.name + _BACKUP_SUFFIX)
        if path.is_file() and _file_digest(path) != digest:
            notes.append(f"{path}: changed since finalize wrote it for {record.get('path')}: left in place")
            continue
        if backup.is_file():
            os.replace(backup, path)
        elif path.is_file():
            path.unlink()
    _update_manifest(session.root, calibration=None)
    return notes


def _rgbd_now(session: Session, previous: dict | None) -> dict[str, CameraGeometry]:
    """How the session's rgbd/ colour is made today: the previous finalize's lens and Ks, else
    what a plain finalize would use."""
    now = factory_geometry(session)
    cams = ((previous or {}).get("params") or {}).get("cameras") or {}
    for cam, g in now.items():
        p = cams.get(cam)
        try:
            now[cam] = replace(g, lens=Intrinsics.from_dict(p["lens"]), K_optimal=np.asarray(p["K_optimal"], float),
                               undistort_to=np.asarray(p.get("undistort_to", p["K_optimal"]), float))
        except (KeyError, TypeError, ValueError):
            pass                 # no usable record for this camera: as a plain finalize makes it
    return now


def _write_session_camera_pose(session: Session, geometry: dict[str, CameraGeometry]
                               ) -> tuple[dict[str, str], list[str]]:
    """camera_pose/ of the session, describing the rgbd/ images this run makes (their K and
    the calibration's poses); relpath → sha256 of what was written. Files there that finalize
    did not write are kept beside them (``…before_calibration``) for ``factory=True``."""
    names = session.camera_names
    unposed = [c for c in names if geometry[c].world_to_camera is None]
    if unposed:
        return {}, [f"{session.root / 'camera_pose'}: not written, the calibration has no world_to_camera "
                    f"for {unposed}"]
    scene = session.manifest.get("scene") or session.name
    ours = (session.manifest.get("calibration") or {}).get("camera_pose") or {}
    for rel in (f"camera_pose/intrinsics/{scene}_config.json", f"camera_pose/extrinsics/extrinsics_{scene}.npy"):
        path = session.root / rel
        backup = path.with_name(path.name + _BACKUP_SUFFIX)
        if path.is_file() and ours.get(rel) != _file_digest(path) and not backup.exists():
            os.replace(path, backup)
    try:
        paths = write_camera_pose(
            session.root, scene, names, [session.rig.camera(c).serial for c in names],
            [geometry[c].lens for c in names],
            [Intrinsics(*geometry[c].size, geometry[c].K_optimal, np.zeros(8)) for c in names],
            np.stack([geometry[c].world_to_camera for c in names]))
    except SessionError as e:
        return {}, [f"camera_pose/ not written: {e}"]
    return {p.relative_to(session.root).as_posix(): _file_digest(p) for p in paths}, []


def finalize(session_dir: str | os.PathLike, *, workers: int | None = None, drop_spool: bool = False,
             png_compression: int | None = None, progress: bool = True,
             calibration: str | os.PathLike | None = None, factory: bool = False) -> FinalizeResult:
    """Write the dataset PNGs of every journaled camera-frame of a recorded session.

    Parameters
    ----------
    session_dir : path
        A station session (session.json, frames.jsonl, spool/). State "recording" is refused.
    workers : int, optional
        Processes (spawned; each opens the session itself). Default: every core this process
        may run on; 1 works in-process.
    drop_spool : bool
        After a complete run, decode every PNG again, check the counts against the journal,
        then delete the spool. Not done (and ``spool_kept_why`` says why) when anything is
        missing or fails the check.
    png_compression : int, optional
        OpenCV PNG level 0…9 for both images (default strategy); None: the measured default
        (:data:`DEFAULT_PNG`). Part of the parameters: changing it re-makes every frame.
    progress : bool
        Show a tqdm bar.
    calibration : path, optional
        A calibration.json from ``station-calibrate rig`` (or its folder): its colour lenses,
        K_optimal, depth lenses and depth→colour replace the factory's (those it lacks stay the
        factory's, said in ``notes``); session.json records it, and the session's camera_pose/
        is written from it. Without it, a session whose session.json records a calibration is
        finalized with that one again, any other as it always was.
    factory : bool
        Go back to the factory calibration: forget the recorded calibration and remove the
        camera_pose/ files finalize wrote for it.

    Returns
    -------
    FinalizeResult
    """
    t0 = time.perf_counter()
    root = Path(session_dir)
    session = open_session(root)
    if session.manifest is None or session.rig is None:
        raise SessionError(f"{root}: no {MANIFEST_NAME}; only a station session can be finalized")
    state = session.manifest.get("state")
    if state == "recording":
        raise SessionError(f"{root / MANIFEST_NAME}: state is 'recording' (still being written, or its "
                           "writer was killed: reopen it with SessionWriter(resume=True) and close it)")
    png = _png_settings(png_compression)
    state_path = root / FINALIZE_NAME
    previous = load_json(state_path) if state_path.exists() else None
    if not isinstance(previous, dict):
        previous = None
    cal_path = _calibration_to_use(session, calibration, factory)
    notes: list[str] = []
    if cal_path is None:
        if factory and isinstance(session.manifest.get("calibration"), dict):
            if previous is not None and previous.get("spool_dropped"):
                raise SessionError(f"{state_path}: the spool was dropped after finalizing with "
                                   f"{session.manifest['calibration'].get('path')}; the dataset frames cannot "
                                   "be re-made with the factory calibration")
            notes += _forget_calibration(session)
            session = open_session(root)          # camera_pose/ may be gone: the colour lens with it
        geometry = factory_geometry(session)
    else:
        geometry, cal_notes = calibration_geometry(cal_path, session, _rgbd_now(session, previous))
        notes += cal_notes
    params, sources = _params(session, png, geometry)
    digest = _digest(params)
    cam_digests = _camera_digests(params)
    old_digests = _previous_camera_digests(previous)
    changed = [c for c in session.camera_names if old_digests.get(c) != cam_digests[c]]
    journal, usable, unusable, absent = _plan(session)
    unaccounted, problems = _unaccounted(session)
    notes += problems
    journaled = sorted([(c, n) for c, n, _ in usable] + [(m.camera, m.n) for m in unusable],
                       key=lambda f: _key(*f))
    if changed:
        if previous is not None and previous.get("spool_dropped"):
            raise SessionError(f"{state_path}: the spool was dropped after finalizing with other "
                               f"parameters (cameras {changed}); the dataset frames cannot be re-made")
        # Frames about to be re-made lose their old PNGs first, so that an interrupted run
        # cannot leave old-parameter files a resume would take as done. PNGs that cannot be
        # re-made (no spool) are left in place; those frames are reported missing.
        _remove_stale(root, [(c, n) for c, n, why in usable if why is None and c in changed])
    for tmp in root.glob("rgbd/*/*/.*.tmp"):
        tmp.unlink()            # partial PNGs of an interrupted run
    for cam in session.camera_names:   # rgbd/ may have been deleted to regenerate it
        for sub in ("rgb", "trans_depth"):
            (root / "rgbd" / cam / sub).mkdir(parents=True, exist_ok=True)

    cal_record = None
    if cal_path is not None:
        cal_digest = geometry_digest(geometry)
        camera_pose, pose_notes = _write_session_camera_pose(session, geometry)
        notes += pose_notes
        cal_record = {"path": _recorded_path(cal_path, root), "digest": cal_digest, "camera_pose": camera_pose}
        sources = {c: cal_record["path"] for c in session.camera_names}
        _update_manifest(root, calibration=cal_record)
    sizes = {c: geometry[c].size for c in session.camera_names}
    skipped, make, missing = 0, [], list(unusable) + unaccounted
    # Checking a kept PNG reads it whole (CRCs): ~6 ms a 1080p pair, so on threads (zlib and
    # file reads release the GIL).
    with ThreadPoolExecutor(max_workers=int(workers) if workers else _default_workers()) as threads:
        incomplete = list(threads.map(lambda f: _incomplete(root, f[0], f[1], *sizes[f[0]])
                                      if f[0] not in changed else ("rgb", "depth"), usable))
    for (cam, n, spool_why), kinds in zip(usable, incomplete):
        if not kinds:
            skipped += 1
        elif spool_why:
            missing.append(MissingFrame(cam, n, spool_why))
        else:
            make.append((cam, n, kinds))
    record = {
        "format": FINALIZE_FORMAT, "format_version": FINALIZE_VERSION, "state": "running",
        "params_digest": digest, "camera_digests": cam_digests, "params": params,
        "calibration_source": sources,
    }
    if cal_record is not None:
        record["calibration"] = {**cal_record, "cameras": _recorded_sources(geometry, root), "notes": notes}
    record.update({
        "software": {"station": _package_version(), "opencv": cv2.__version__, "numpy": np.__version__},
        "framesets": len(journal), "camera_frames": len(journaled),
    })
    _check_free_space(root, make, sizes, png)
    _write_json(state_path, record)

    jobs = max(len(make), len(journaled) if drop_spool else 0, 1)
    n_workers = max(1, min(int(workers) if workers else _default_workers(), jobs))
    pool = None
    if n_workers > 1:
        pool = mp.get_context("spawn").Pool(n_workers, initializer=_init_worker,
                                            initargs=(str(root), png, geometry))
    else:
        _setup(root, png, geometry)
    failed: list[MissingFrame] = []
    kept_why = None
    dropped = False
    rays_dir = tempfile.TemporaryDirectory(prefix="station-finalize-")
    try:
        from tqdm import tqdm
        rays = _share_rays(pool, make, rays_dir.name) if pool is not None and make else {}
        tasks = [(cam, n, kinds, rays.get(cam)) for cam, n, kinds in make]
        # The whole take: frames kept from an earlier run count as done, so the bar's
        # fraction and its ETA are for the session, not for what this run has left.
        bar = tqdm(total=len(make) + skipped, initial=skipped, desc=f"finalize {root.name}",
                   unit="camera-frame", disable=not progress, dynamic_ncols=True)
        try:
            chunk = max(1, min(8, len(make) // (4 * n_workers) or 1))
            results = (pool.imap_unordered(_finalize_one, tasks, chunksize=chunk) if pool
                       else map(_finalize_one, tasks))
            for cam, n, why in results:
                if why is not None:
                    failed.append(MissingFrame(cam, n, why))
                bar.update()
        finally:
            bar.close()
        missing = _sorted_missing(missing + failed)
        complete = not missing
        if drop_spool:
            if not complete:
                kept_why = f"{len(missing)} journaled camera-frame(s) have no dataset PNGs"
            else:
                kept_why = _check_before_drop(session, journaled, sizes, pool)
                if kept_why is None:
                    _drop_spool(session, journal)
                    dropped = True
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        _W.clear()
        rays_dir.cleanup()

    record.update({
        "state": "complete" if complete else "incomplete",
        "written": len(journaled) - len(missing) + len(unaccounted),
        "missing": [m.to_dict() for m in missing],
        "absent_at_capture": [m.to_dict() for m in _sorted_missing(absent)],
        "spool_dropped": dropped or bool(previous and not changed and previous.get("spool_dropped")),
    })
    _write_json(state_path, record)
    if complete:
        _set_state(root, "finalized")
    elif state == "finalized":
        _set_state(root, "recorded")
    bad = {(m.camera, m.n) for m in failed}
    per_cam = {c: 0 for c in session.camera_names}
    for cam, n, _ in make:
        per_cam[cam] += (cam, n) not in bad
    return FinalizeResult(root, len(journal), len(journaled), len(make) - len(failed), skipped,
                          missing, _sorted_missing(absent), complete, record["spool_dropped"], kept_why,
                          n_workers, time.perf_counter() - t0, digest,
                          None if cal_record is None else cal_record["path"],
                          None if cal_record is None else cal_record["digest"],
                          _recorded_sources(geometry, root), notes, changed, per_cam)


def _recorded_path(path: Path, root: Path) -> str:
    """Relative to the session when inside it (so copies of a session record the same), else
    absolute."""
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(path.resolve())


def _recorded_sources(geometry: dict[str, CameraGeometry], root: Path) -> dict[str, dict]:
    return {c: {k: v if v == "factory" or k == "depth_source" else _recorded_path(Path(v), root)
                for k, v in g.sources.items()} for c, g in geometry.items()}


def _check_before_drop(session: Session, journaled: list[tuple[str, int]], sizes: dict, pool) -> str | None:
    """None when every journaled camera-frame's PNGs decode with the right size and the rgb
    folders hold exactly the journaled frames; else why the spool is kept."""
    root = session.root
    per_cam: dict[str, set[int]] = {c: set() for c in session.camera_names}
    for cam, n in journaled:
        per_cam[cam].add(n)
    for cam, frames in per_cam.items():
        on_disk = {int(p.stem) for p in (root / "rgbd" / cam / "rgb").glob("*.png") if p.stem.isdigit()}
        on_disk_d = {int(p.name[:-len("_depth.png")]) for p in (root / "rgbd" / cam / "trans_depth").glob("*_depth.png")
                     if p.name[:-len("_depth.png")].isdigit()}
        if on_disk != frames or on_disk_d != frames:
            return (f"{root / 'rgbd' / cam}: {len(on_disk)} colour and {len(on_disk_d)} depth PNGs on disk, "
                    f"{len(frames)} frames journaled")
    tasks = [(c, n, *sizes[c]) for c, n in journaled]
    results = pool.imap_unordered(_verify_one, tasks, chunksize=8) if pool else map(_verify_one, tasks)
    bad = sorted((c, n, why) for c, n, why in results if why is not None)
    if bad:
        c, n, why = bad[0]
        return f"{len(bad)} PNG pair(s) failed to re-read, first {c} frame {n}: {why}"
    return None
