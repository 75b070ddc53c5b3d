"""Journal, manifest and spool accounted for against each other.

The writer numbers framesets 1, 2, 3, … and writes each one's spool files before its journal
line, and its count into session.json when it closes; so in a sound session every frameset
number up to the largest that any of the three knows of has exactly one journal line, and every
spool file is named by one. A frameset that one of them knows of and the journal does not is
damage (a deleted or garbled line) or a crash between the spool files and the line: ``info``
and ``finalize`` report it, :func:`rejournal` (run by ``recover``) gives it back a journal
line when its spool files are whole.

``deep_problems`` decodes every file a session holds (``info --deep``).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capture._io import SessionError, _atomic_write_bytes
from capture.device import DepthGeometry
from capture.integrity import decode_jpeg, load_npy, png_problem

__all__ = ["Accounting", "account", "rejournal", "deep_problems", "quarantine_bad_lines"]

_KINDS = (("color", ("{n}_color.jpg", "{n}_color.png")), ("depth", ("{n}_depth.npy",)), ("ir", ("{n}_ir.npy",)))


@dataclass
class Accounting:
    """Where journal, manifest and spool disagree; ``problems`` has one line for each."""
    expected: int
    journaled: list[int]
    unjournaled: dict[int, list[str]] = field(default_factory=dict)   # n → its spool files (relpaths)
    lost: list[int] = field(default_factory=list)                      # known of, nothing left
    stray_files: list[str] = field(default_factory=list)               # spool files no line names
    missing_files: list[str] = field(default_factory=list)             # named by a line, not on disk
    problems: list[str] = field(default_factory=list)

    def __bool__(self) -> bool:
        return not self.problems


def _spool_files(root: Path, cams: list[str]) -> dict[int, list[str]]:
    out: dict[int, list[str]] = {}
    for cam in cams:
        d = root / "spool" / cam
        if not d.is_dir():
            continue
        for p in d.iterdir():
            stem = p.name.split("_", 1)[0]
            if stem.isdigit() and not p.name.startswith("."):
                out.setdefault(int(stem), []).append(f"spool/{cam}/{p.name}")
    return {n: sorted(v) for n, v in out.items()}


def _named_files(record: dict) -> list[str]:
    return [rel for entry in (record.get("cameras") or {}).values() if isinstance(entry, dict)
            for rel in (entry.get("files") or {}).values() if rel]


def account(session, *, live: bool | None = None) -> Accounting:
    """Every frameset in the journal, the manifest's count or the spool, accounted for.
    ``live``: the session is still being recorded (default: its state says so)."""
    root, manifest = session.root, session.manifest or {}
    journal = session.journal()
    numbers = [r["index"] for r in journal]
    spool = _spool_files(root, session.camera_names)
    spool_dropped = _spool_dropped(root)
    recording = manifest.get("state") == "recording" if live is None else live
    counted = manifest.get("frames_journaled") if isinstance(manifest.get("frames_journaled"), int) else 0
    top_journal = max(numbers, default=0)
    # A live recording writes a frameset's spool files just before its line: not damage.
    top_spool = 0 if recording else max(spool, default=0)
    acc = Accounting(max(counted, top_journal, top_spool), sorted(numbers))
    seen: set[int] = set()
    for n in numbers:
        if n in seen:
            acc.problems.append(f"{root / 'frames.jsonl'}: frameset {n} is journaled twice")
        seen.add(n)
    for n in range(1, acc.expected + 1):
        if n in seen:
            continue
        if n in spool:
            acc.unjournaled[n] = spool[n]
            acc.problems.append(f"{root / 'frames.jsonl'}: frameset {n} has no journal line but its spool "
                                f"files are on disk ({', '.join(spool[n])}): run `station-capture recover`")
        else:
            acc.lost.append(n)
            acc.problems.append(f"{root / 'frames.jsonl'}: frameset {n} has no journal line and no spool files "
                                f"(session.json counts {counted}, the journal ends at {top_journal}): lost")
    if not recording and counted and counted != len(journal) and not acc.lost and not acc.unjournaled:
        acc.problems.append(f"{root / 'session.json'}: counts {counted} framesets, frames.jsonl has {len(journal)}")
    named = {rel for r in journal for rel in _named_files(r)}
    for n, files in spool.items():
        if n in seen:
            acc.stray_files += [rel for rel in files if rel not in named]
    if acc.stray_files:
        acc.problems.append(f"{root / 'spool'}: {len(acc.stray_files)} file(s) no journal line names, "
                            f"first {acc.stray_files[0]}")
    if not spool_dropped:
        acc.missing_files = sorted(rel for rel in named if not (root / rel).is_file())
        if acc.missing_files:
            acc.problems.append(f"{root / acc.missing_files[0]}: journaled but missing "
                                f"({len(acc.missing_files)} journaled spool file(s) missing)")
    return acc


def _spool_dropped(root: Path) -> bool:
    try:
        return bool(json.loads((root / "finalize.json").read_text()).get("spool_dropped"))
    except (OSError, ValueError, AttributeError):
        return False


# --------------------------------------------------------------------------------------------
# recover: lines back for whole spool files
# --------------------------------------------------------------------------------------------

def quarantine_bad_lines(journal_path: Path) -> list[str]:
    """Move complete journal lines that are not frameset records (garbage, though whole) to
    ``frames.jsonl.damaged`` beside it, so the journal reads again; returns one line each. An
    unterminated last line (a crash mid-append) is left for the writer to cut."""
    from capture.session import _journal_record
    if not journal_path.exists():
        return []
    lines = journal_path.read_bytes().split(b"\n")
    tail = lines.pop()
    keep, bad, notes = [], [], []
    for i, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        try:
            _journal_record(raw, journal_path, i)
            keep.append(raw)
        except SessionError as e:
            bad.append(raw)
            notes.append(str(e))
    if bad:
        damaged = journal_path.with_name(journal_path.name + ".damaged")
        with open(damaged, "ab") as f:
            f.write(b"".join(b + b"\n" for b in bad))
            f.flush()
            os.fsync(f.fileno())
        _atomic_write_bytes(journal_path, b"".join(b + b"\n" for b in keep) + tail, fsync=True)
    return notes


def _whole(root: Path, rel: str, depth_size: tuple[int, int]) -> str | None:
    path = root / rel
    try:
        if rel.endswith(".jpg"):
            decode_jpeg(path.read_bytes(), str(path))
        elif rel.endswith(".png"):
            why = png_problem(path.read_bytes())
            if why:
                return f"{path}: {why}"
        else:
            a = load_npy(path, "spool")
            if a.dtype != np.uint16 or a.ndim != 2:
                return f"{path}: {a.dtype} {a.shape}, expected 2-D uint16"
            if a.shape != depth_size[::-1] and rel.endswith("_ir.npy"):
                return f"{path}: {a.shape[1]}×{a.shape[0]} px, the depth camera is {depth_size[0]}×{depth_size[1]} px"
    except SessionError as e:
        return str(e)
    except OSError as e:
        return f"{path}: cannot read ({e.strerror})"
    return None


def rejournal(session, acc: Accounting) -> tuple[list[int], list[str]]:
    """Journal lines for the framesets ``acc`` found in the spool only: every camera whose
    files are whole, the others under ``missing`` with why. The journal is rewritten in frameset
    order (atomically). Returns the framesets re-journaled and one line per file left out."""
    root = session.root
    journal = session.journal()
    geometry = _usual_geometry(journal)
    added, left_out = [], []
    for n in acc.lost:
        journal.append({"index": n, "rig_index": None, "status": "incomplete", "host_timestamp_nsec": None,
                        "cameras": {}, "missing": {c: "lost: no journal line and no spool files when recovered"
                                                   for c in session.camera_names},
                        "recovered": "frameset known only from session.json's count; nothing of it is left"})
        added.append(n)
    for n in sorted(acc.unjournaled):
        cameras, missing = {}, {}
        for cam in session.camera_names:
            files, why = {}, None
            for kind, patterns in _KINDS:
                for pattern in patterns:
                    rel = f"spool/{cam}/{pattern.format(n=n)}"
                    if (root / rel).is_file():
                        files[kind] = rel
                        why = why or _whole(root, rel, session.rig.camera(cam).factory.depth.size)
            if not files:
                missing[cam] = "no spool files (frameset re-journaled by recover)"
                continue
            if why or "color" not in files or "depth" not in files:
                why = why or f"no {'colour' if 'color' not in files else 'depth'} in the spool"
                missing[cam] = f"spool damaged: {why}"
                left_out.append(f"frameset {n} {cam}: {why}")
                continue
            cameras[cam] = {"color_timestamp_usec": None, "depth_timestamp_usec": None,
                            "host_timestamp_nsec": None, "exposure_usec": None, "temperature_c": None,
                            "depth_geometry": geometry.get(cam, DepthGeometry.DEPTH_CAMERA.value),
                            "files": {"color": files["color"], "depth": files["depth"],
                                      **({"ir": files["ir"]} if "ir" in files else {})}}
        journal.append({"index": n, "rig_index": None, "status": "incomplete" if missing else "complete",
                        "host_timestamp_nsec": None, "cameras": cameras, "missing": missing,
                        "recovered": "journal line re-made by recover from the spool files; "
                                     "timestamps unknown"})
        added.append(n)
    if added:
        journal.sort(key=lambda r: r["index"])
        text = "".join(json.dumps(r, allow_nan=False, separators=(",", ":")) + "\n" for r in journal)
        _atomic_write_bytes(root / "frames.jsonl", text.encode(), fsync=True)
    return added, left_out


def _usual_geometry(journal: list[dict]) -> dict[str, str]:
    out: dict[str, str] = {}
    for r in journal:
        for cam, entry in (r.get("cameras") or {}).items():
            if isinstance(entry, dict) and entry.get("depth_geometry"):
                out.setdefault(cam, entry["depth_geometry"])
    return out


# --------------------------------------------------------------------------------------------
# info --deep
# --------------------------------------------------------------------------------------------

def deep_problems(session) -> list[str]:
    """Every journal camera checked (its rig camera, its files whole) and every ``rgbd/`` PNG
    decoded; one line per problem."""
    root, problems = session.root, []
    rig_names = set(session.camera_names)
    for r in session.journal():
        n = r["index"]
        for cam, entry in (r.get("cameras") or {}).items():
            if cam not in rig_names or not isinstance(entry, dict):
                problems.append(f"{root / 'frames.jsonl'}: frameset {n} names camera {cam!r}, not in the rig")
                continue
            depth_size = session.rig.camera(cam).factory.depth.size
            for rel in (entry.get("files") or {}).values():
                if rel and (root / rel).is_file():
                    why = _whole(root, rel, depth_size)
                    if why:
                        problems.append(why)
    for cam in session.camera_names:
        for n in session.camera_frames(cam):
            for rel, read in ((f"rgbd/{cam}/rgb/{n}.png", session.read_rgb),
                              (f"rgbd/{cam}/trans_depth/{n}_depth.png", session.read_depth)):
                path = root / rel
                if not path.is_file():
                    problems.append(f"{path}: missing (its colour image is there)")
                    continue
                why = png_problem(path.read_bytes())
                if why:
                    problems.append(f"{path}: {why}")
                    continue
                try:
                    read(cam, n)
                except SessionError as e:
                    problems.append(str(e))
    return problems
