"""Recording at line rate, and recovery after a crash.

The rig is read on its own thread into a bounded queue, so the writer can never stall the
device read loop; if the writer falls behind by more than the queue holds, the framesets that
do not fit are journaled as dropped, with why, never lost silently. Each frameset's spool files
are written (temp name, fsync, rename) before its journal line, so a crash at any instant
leaves a journal whose every line is finalizable (:func:`recover` tidies the rest).
"""
from __future__ import annotations

import errno
import queue
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from .device import FrameSet, Rig, RigInfo
from .health import check_sync
from ._io import SessionError
from .integrity import jpeg_problem
from .session import SessionWriter, _read_journal, _read_manifest, _rig_from_manifest, open_session

__all__ = ["record", "recover", "RecordResult", "RecoverResult", "planned_bytes", "DiskFull",
           "BYTES_PER_CAMERA_FRAME"]

#: What one camera-frame costs in the spool: MJPEG 1080p (~0.4 MB at the Kinect's quality)
#: plus raw NFOV depth (640×576×2 = 0.74 MB), with a margin.
BYTES_PER_CAMERA_FRAME = 1_400_000
#: And the raw NFOV IR image when it is kept (640×576×2).
IR_BYTES_PER_CAMERA_FRAME = 737_280


class DiskFull(OSError):
    """The disk filled during a recording; the session is closed and its journal intact."""


@dataclass
class RecordResult:
    session: Path
    framesets: int
    complete: int
    dropped_by_host: int
    seconds: float
    spool_bytes: int
    max_queue: int
    stop_reason: str
    missing: dict[str, int] = field(default_factory=dict)
    live_check: object | None = None       # the calibration checker, when one ran

    @property
    def spool_mb_per_s(self) -> float:
        return self.spool_bytes / 1e6 / self.seconds if self.seconds > 0 else 0.0


def planned_bytes(info: RigInfo, seconds: float, *, ir: bool = False) -> int:
    per_frame = BYTES_PER_CAMERA_FRAME + (IR_BYTES_PER_CAMERA_FRAME if ir else 0)
    return int(seconds * info.fps * len(info.cameras) * per_frame)


def _check_disk(root: Path, need: int) -> None:
    probe = root if root.exists() else root.parent
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < need:
        raise DiskFull(errno.ENOSPC, f"{root}: the planned recording needs about {need / 1e9:.1f} GB "
                                     f"and only {free / 1e9:.1f} GB are free")


def record(rig: Rig, session_dir, *, seconds: float, name: str | None = None, scene: str = "session",
           capture_settings: dict | None = None, queue_seconds: float = 2.0, progress: bool = True,
           check_disk: bool = True, stop_event: threading.Event | None = None, ir: bool = False,
           live_check=None) -> RecordResult:
    """Record ``seconds`` of framesets from ``rig`` into a new session at ``session_dir``.

    Raises :class:`DiskFull` (after closing the session cleanly) when the disk fills, and
    refuses to start when the free space is below the planned size.

    ``stop_event``, when given and set from another thread (the GUI's Stop button), ends the
    recording early as Ctrl-C does: the rig is read no further, every frameset already read is
    written, and ``stop_reason`` says the operator stopped it.

    ``ir`` keeps the depth camera's IR image of every frame (spool ``<n>_ir.npy``, journal
    ``files.ir``); a rig with ``set_ir`` (see :class:`capture.device.Rig`) is told. Without it,
    IR a rig delivers anyway is not written, so the session holds exactly what was asked for.
    ``capture_settings["ir"]`` records the choice.

    ``live_check``, when given, is called with the opened rig's :class:`RigInfo` and returns
    a checker (:class:`calibrate.live.LiveCheck`, or None for none) that every written
    frameset is offered to; it runs on its own thread and takes only what it has time for.
    """
    from tqdm import tqdm

    root = Path(session_dir)
    ir = bool(ir)
    set_ir = getattr(rig, "set_ir", None)
    if set_ir is not None:
        set_ir(ir)
    info = rig.open()
    checker = live_check(info) if live_check is not None else None
    target = max(1, int(round(seconds * info.fps)))
    if check_disk:
        _check_disk(root, planned_bytes(info, seconds, ir=ir))
    settings = dict(capture_settings or {})
    settings["ir"] = ir
    settings.setdefault("fps", info.fps)
    settings.setdefault("depth_delays_usec", {c.name: c.depth_delay_off_color_usec for c in info.cameras})
    q: queue.Queue = queue.Queue(maxsize=max(2, int(queue_seconds * info.fps)))
    stop = threading.Event()
    reader_error: list[BaseException] = []
    dropped: list[FrameSet] = []
    lock = threading.Lock()

    def read_loop():
        n = 0
        try:
            for fs in rig:
                if stop.is_set() or (stop_event is not None and stop_event.is_set()):
                    break
                try:
                    q.put_nowait(fs)
                except queue.Full:
                    with lock:
                        dropped.append(FrameSet(fs.index, {}, {c.name: f"dropped: the writer fell behind "
                                                                       f"(queue of {q.maxsize} framesets full)"
                                                               for c in info.cameras}))
                n += 1
                if n >= target:
                    break
        except BaseException as e:          # surfaced by the writer thread below
            reader_error.append(e)
        finally:
            while not stop.is_set():        # the end marker; give up once the writer has stopped
                try:
                    q.put(None, timeout=0.1)
                    break
                except queue.Full:
                    pass

    writer = SessionWriter(root, info, name=name or root.name, scene=scene, capture_settings=settings)
    reader = threading.Thread(target=read_loop, name="rig-reader", daemon=True)
    t0 = time.monotonic()
    written = complete = spool_bytes = max_queue = host_dropped = 0
    missing: dict[str, int] = {}
    stop_reason = "planned duration reached"
    bar = tqdm(total=target, desc="record", unit="frameset", disable=not progress)

    def journal(fs: FrameSet) -> None:
        nonlocal written, complete, spool_bytes
        if not ir:
            for f in fs.frames.values():
                f.ir = None
        sync = check_sync(fs, info) if len(fs.frames) > 1 else None
        entry = writer.append(fs, notes={"sync_problems": list(sync.problems)} if sync is not None and not sync else None)
        written += 1
        if checker is not None:
            checker.offer(fs)
        complete += entry.get("status") == "complete"
        for cam in entry.get("missing", {}):
            missing[cam] = missing.get(cam, 0) + 1
        for cam, f in fs.frames.items():
            spool_bytes += (len(f.color) if f.color_is_encoded else getattr(f.color, "nbytes", 0)) + \
                getattr(f.depth, "nbytes", 0) + getattr(f.ir, "nbytes", 0)
        bar.update()

    try:
        reader.start()
        while True:
            fs = q.get()
            max_queue = max(max_queue, q.qsize() + 1)
            with lock:
                early = [d for d in dropped if fs is None or d.index < fs.index]
                for d in early:
                    dropped.remove(d)
            for d in early:
                journal(d)
                host_dropped += 1
            if fs is None:
                break
            journal(fs)
        if stop_event is not None and stop_event.is_set() and written < target:
            stop_reason = f"stopped by the operator after {written} framesets"
    except OSError as e:
        stop.set()
        if e.errno != errno.ENOSPC:
            raise
        stop_reason = f"disk full after {written} framesets ({e.strerror or e})"
    except KeyboardInterrupt:
        stop.set()
        stop_reason = f"stopped by the operator after {written} framesets"
    finally:
        bar.close()
        stop.set()
        reader.join(timeout=5)
        rig.close()
        if checker is not None:
            checker.close()
        writer.manifest["stop_reason"] = stop_reason
        assembler = getattr(rig, "assembler", None)      # rigs that assemble from per-device streams
        if assembler is not None:
            writer.manifest["assembly"] = assembler.stats.to_dict()
        writer.manifest["host_dropped_framesets"] = host_dropped
        try:
            writer.close()
        except OSError as e:
            if e.errno != errno.ENOSPC:
                raise
            # Not even the manifest fits: the journal is still intact; recover() after freeing
            # space finishes what close() could not.
            stop_reason += "; session.json could not be updated: run `station-capture recover` after freeing space"
    result = RecordResult(root, written, complete, host_dropped, time.monotonic() - t0, spool_bytes,
                          max_queue, stop_reason, missing, checker)
    if reader_error:
        raise reader_error[0]
    if stop_reason.startswith("disk full"):
        raise DiskFull(errno.ENOSPC, f"{root}: {stop_reason}; the journal is intact and the "
                                     f"{written} framesets in it can be finalized")
    return result


@dataclass
class RecoverResult:
    session: Path
    framesets: int
    camera_frames: int
    unreadable: list[str]
    removed_partial_files: int
    journal_truncated: bool
    damaged_lines: list[str] = field(default_factory=list)
    rejournaled: list[int] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def recover(session_dir) -> RecoverResult:
    """Make a crashed or damaged recording consistent: cut a partial last journal line, move
    lines that are not frameset records to ``frames.jsonl.damaged``, remove spool files no
    journal line refers to (partial temp files), give every frameset the spool or session.json
    knows of and the journal does not a journal line (its cameras whose spool files are whole;
    the others, and framesets with nothing left, listed as missing with why), verify every
    journaled spool file, and mark the session "recorded". Idempotent.

    ``problems`` says what was found damaged or lost (the command prints them and exits 2);
    ``unreadable`` the journaled spool files that do not read."""
    from .reconcile import account, quarantine_bad_lines, rejournal
    root = Path(session_dir)
    manifest_path = root / "session.json"
    manifest = _read_manifest(manifest_path)
    rig = _rig_from_manifest(manifest, manifest_path)
    journal_path = root / "frames.jsonl"
    raw = journal_path.read_bytes() if journal_path.exists() else b""
    truncated = bool(raw) and not raw.endswith(b"\n")
    n_tmp = len(list(root.glob("spool/*/.*.tmp")))
    for tmp in root.glob("spool/*/.*.tmp"):
        tmp.unlink()
    damaged = quarantine_bad_lines(journal_path)
    problems = [f"{journal_path}: moved to frames.jsonl.damaged: {d.split(': ', 1)[-1]}" for d in damaged]
    session = open_session(root)
    acc = account(session, live=False)
    added, left_out = rejournal(session, acc)
    problems += [p for p in acc.problems if "run `station-capture recover`" not in p]
    problems += [f"frameset {n}: re-journaled from its spool files" for n in added if n in acc.unjournaled]
    problems += left_out
    counted = manifest.get("frames_journaled") if isinstance(manifest.get("frames_journaled"), int) else 0
    writer = SessionWriter(root, rig, name=manifest.get("name", root.name), scene=manifest.get("scene", "session"),
                           capture_settings=manifest.get("capture", {}), resume=True)
    writer.manifest.setdefault("stop_reason", "crashed during recording; recovered")
    # Never count fewer framesets than the manifest did: that count is what shows one was lost.
    writer._next_n = max(writer._next_n, counted + 1)
    writer.close()
    session = open_session(root)
    records = _read_journal(journal_path)
    unreadable, n_frames = [], 0
    for r in records:
        for cam, entry in r.get("cameras", {}).items():
            try:
                color, depth = session.read_spool(cam, r["index"])
                session.read_spool_ir(cam, r["index"])
            except SessionError as e:
                unreadable.append(f"frameset {r['index']} {cam}: {e}")
                continue
            # Cheap (no decode): a JPEG cut short after the journal vouched for it; `info --deep`
            # decodes every one.
            if isinstance(color, bytes) and not entry.get("error") and (why := jpeg_problem(color)):
                unreadable.append(f"frameset {r['index']} {cam}: {root / 'spool' / cam}/{r['index']}_color.jpg: {why}")
                continue
            n_frames += color is not None
    return RecoverResult(root, len(records), n_frames, unreadable, n_tmp, truncated, damaged, added, problems)
