"""Fault injection: each kind of file a session holds is damaged, and every command that reads it
is held to the contract (docs/reliability.md): nothing lost, nothing stale, nothing wrong passed
off as complete; a bad input is one stderr line naming the file and exit status 2; a bug keeps
its traceback, says it is a bug and exits 1.

``FAULTS`` is the table of docs/reliability.md: ``python tests/test_faults.py docs/reliability.md``
writes it, :func:`test_reliability_doc_is_the_fault_table` checks the file is what it writes and
:func:`test_fault` runs every row. The ``test_hole_*`` tests are the eight holes of issue 14, each
failing on the code before it.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import build_session  # noqa: E402

DOC = Path(__file__).resolve().parent.parent / "docs" / "reliability.md"


# --------------------------------------------------------------------------------------------
# the session every fault starts from, and the commands
# --------------------------------------------------------------------------------------------

def _session(tmp_path: Path, *, finalized: bool = True):
    """A 2-camera, 3-frameset station session (64×48 px), finalized: spool, journal, manifest,
    rgbd/ and camera_pose/ all present and consistent."""
    from capture.finalize import finalize
    made = build_session(tmp_path, dataset=False)
    # Random spool depth does not survive registration: a tilted plane with a raised box does.
    h, w = made.spool_depth["cam0", 1].shape
    y, x = np.mgrid[0:h, 0:w]
    for cam, n in made.spool_depth:
        d = (1500 + 10 * x + 5 * y + 37 * n).astype(np.uint16)
        d[h // 4:h // 2, w // 4:w // 2] -= 400
        np.save(made.path / "spool" / cam / f"{n}_depth.npy", d)
    if finalized:
        finalize(made.path, workers=1, progress=False)
    return made


def _calibration(made, **change) -> Path:
    """calibration.json inside the session with its own lenses and poses (``change``: camera 0's
    world_to_camera replaced)."""
    from capture.session import open_session
    s = open_session(made.path)
    cams = []
    for k, cam in enumerate(made.camera_names):
        c = s.cameras[cam]
        T = np.asarray(made.world_to_camera[k], float)
        if k == 0 and "world_to_camera" in change:
            T = change["world_to_camera"](T.copy())
        cams.append({"name": cam, "serial": c.serial, "image_size": list(c.intrinsics.size),
                     "K": c.intrinsics.K.tolist(), "dist": c.intrinsics.dist.tolist(),
                     "K_optimal": c.optimal.K.tolist(), "world_to_camera": T.tolist()})
    path = made.path / "calibration.json"
    path.write_text(json.dumps({"cameras": cams}))        # NaN is written as JSON NaN
    return path


def capture(*args) -> list[str]:
    return ["capture", *args]


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    tool, rest = argv[0], argv[1:]
    if tool == "capture":
        from capture.cli import main
    else:
        from process.cli import main
    capsys.readouterr()
    rc = main(rest)
    out, err = capsys.readouterr()
    return rc, out, err


def _process(made, *extra) -> list[str]:
    return ["process", "run", str(made.path), "--outputs", "ptcl", "--out", str(made.path / "out"),
            "--workers", "1", "--no-progress", "--voxel", "0.05", *extra]


def _ptcl(made, n: int) -> Path:
    return next((made.path / "out").rglob(f"ptcl/{n}.ply"))


# --------------------------------------------------------------------------------------------
# the faults
# --------------------------------------------------------------------------------------------

def _delete_journal_line(made, n: int = 2) -> None:
    path = made.path / "frames.jsonl"
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(line for line in lines if json.loads(line)["index"] != n))


def _garbage_last_journal_line(made) -> None:
    path = made.path / "frames.jsonl"
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(lines[:-1]) + b'{"index": 3, "cameras": \x00\x01garbage}\n')


def _manifest_counts_more(made) -> None:
    path = made.path / "session.json"
    m = json.loads(path.read_text())
    m["frames_journaled"] = 4
    path.write_text(json.dumps(m))


def _manifest_garbage(made) -> None:
    (made.path / "session.json").write_bytes(b'{"format": "station-session", \x00')


def _factory_K_nan(made) -> None:
    path = made.path / "session.json"
    m = json.loads(path.read_text())
    m["rig"]["cameras"][0]["factory_calibration"]["color"]["K"][0][0] = float("nan")
    path.write_text(json.dumps(m))


def _jpeg_cut_inside(made) -> None:
    """Entropy-coded data cut short but the end-of-image marker kept: only libjpeg's warning
    tells (the image decodes, its lower part grey)."""
    path = made.path / "spool" / "cam1" / "2_color.jpg"
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2] + b"\xff\xd9")


def _jpeg_truncated(made) -> None:
    path = made.path / "spool" / "cam1" / "2_color.jpg"
    path.write_bytes(path.read_bytes()[:-300])


def _npy_garbage(made) -> None:
    path = made.path / "spool" / "cam0" / "2_depth.npy"
    path.write_bytes(np.random.default_rng(1).integers(0, 256, path.stat().st_size, dtype=np.uint8).tobytes())


def _npy_truncated(made) -> None:
    path = made.path / "spool" / "cam0" / "2_depth.npy"
    path.write_bytes(path.read_bytes()[:-100])


def _png_truncated(made) -> None:
    path = made.path / "rgbd" / "cam1" / "trans_depth" / "2_depth.png"
    path.write_bytes(path.read_bytes()[:-40])


def _png_bit_flip(made) -> None:
    path = made.path / "rgbd" / "cam0" / "rgb" / "2.png"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def _rgbd_deleted(made) -> None:
    shutil.rmtree(made.path / "rgbd")


def _with_pose(f: Callable[[np.ndarray], np.ndarray]) -> Callable:
    return lambda made: _calibration(made, world_to_camera=f)


def _nan(T):
    T[0, 3] = np.nan
    return T


def _mirrored(T):
    T[:3, 0] *= -1
    return T


def _scaled(T):
    T[:3, :3] *= 1.01
    return T


def _zero(T):
    T[:3, :3] = 0
    return T


def _ply_truncated(made) -> None:
    p = _ptcl(made, 2)
    p.write_bytes(p.read_bytes()[:-24])


def _ply_garbage(made) -> None:
    _ptcl(made, 2).write_bytes(b"\x00garbage" * 20)


def _processed(made) -> None:
    from process.cli import main
    assert main(_process(made)[1:]) == 0


def _full_disk(made, monkeypatch) -> None:
    import shutil as sh
    usage = sh.disk_usage(made.path)
    monkeypatch.setattr("capture.finalize.shutil.disk_usage",
                        lambda p: usage._replace(free=1000))
    shutil.rmtree(made.path / "rgbd")


def _bug(made, monkeypatch) -> None:
    # A library refusing a value we let through unchecked: a bug, whatever its class.
    monkeypatch.setattr("capture.finalize._plan", lambda s: json.dumps(float("nan"), allow_nan=False))


@dataclass(frozen=True)
class Damage:
    """What is done to a session: ``inject`` damages ``file`` (``before`` runs first, e.g. to
    make the outputs; ``patched``: inject takes (made, monkeypatch))."""
    id: str
    file: str
    what: str
    inject: Callable
    before: Callable | None = None
    patched: bool = False
    finalized: bool = True                   # damage a finalized session (else one just recorded)


@dataclass(frozen=True)
class Fault:
    """One row of docs/reliability.md: after ``damage``, ``command`` does ``does``, exits ``rc``
    with ``says`` on stderr; ``then`` is what a user does next."""
    damage: Damage
    command: Callable
    rc: int
    says: str
    does: str
    then: str


_FIN = lambda made: capture("finalize", str(made.path), "--workers", "1", "--quiet")  # noqa: E731
_INFO = lambda made: capture("info", str(made.path))                                 # noqa: E731
_DEEP = lambda made: capture("info", str(made.path), "--deep")                       # noqa: E731
_REC = lambda made: capture("recover", str(made.path))                               # noqa: E731
_PROC = _process
_PROC_ALLOW = lambda made: _process(made, "--allow-missing-cameras")                 # noqa: E731
_GCS = lambda made: ["process", "metrics", "gcs", str(_ptcl(made, 2))]               # noqa: E731


def _compress(made, *extra) -> list[str]:
    """The cheapest benchmark that still has a lossy point: 8-bit H.265 at QP 45 and the two
    lossless coders, colour kept lossless, distortion on frame 1 only, renders of 32×24 px."""
    return ["process", "compress", str(made.path), "--pipelines", "h265-y,lossless", "--qps", "45",
            "--colour-qp", "lossless", "--eval-frames", "1", "--voxel", "0.05", "--scale", "0.5", "--n-random", "2",
            "--no-progress", "--out", str(made.path / "compress"), *extra]


def _describe(made, *extra) -> list[str]:
    return ["process", "metrics", "describe", str(made.path), "--no-gcs-ssim", "--geometry", str(made.path / "out"),
            "--out", str(made.path / "describe"), *extra]

LINE_DELETED = Damage("journal-line-deleted", "frames.jsonl", "a line in the middle deleted", _delete_journal_line)
GARBAGE_LINE = Damage("journal-garbage-line", "frames.jsonl", "last line complete but garbage",
                      _garbage_last_journal_line)
COUNT = Damage("manifest-count", "session.json", "counts a frameset the journal and spool lack", _manifest_counts_more)
MANIFEST = Damage("manifest-garbage", "session.json", "not JSON", _manifest_garbage)
FACTORY_NAN = Damage("factory-K-nan", "session.json", "NaN in a factory colour K", _factory_K_nan)
JPEG_CUT = Damage("jpeg-damaged", "spool MJPEG", "entropy data cut, end marker kept", _jpeg_cut_inside, finalized=False)
JPEG_SHORT = Damage("jpeg-truncated", "spool MJPEG", "last 300 bytes cut", _jpeg_truncated, finalized=False)
NPY_GARBAGE = Damage("npy-garbage", "spool depth .npy", "overwritten with random bytes", _npy_garbage, finalized=False)
NPY_SHORT = Damage("npy-truncated", "spool depth .npy", "last 100 bytes cut", _npy_truncated, finalized=False)
PNG_SHORT = Damage("png-truncated", "rgbd/ depth PNG", "last 40 bytes cut", _png_truncated)
PNG_FLIP = Damage("png-bit-flip", "rgbd/ colour PNG", "one bit flipped in the image data", _png_bit_flip)
RGBD_GONE = Damage("rgbd-deleted", "rgbd/", "the whole folder deleted", _rgbd_deleted)
DISK_FULL = Damage("full-disk", "the disk", "no room for the PNGs", _full_disk, patched=True)
POSE_NAN = Damage("pose-nan", "calibration.json", "NaN in a world_to_camera", _with_pose(_nan))
POSE_MIRROR = Damage("pose-mirrored", "calibration.json", "a rotation with det −1", _with_pose(_mirrored))
POSE_SCALED = Damage("pose-scaled", "calibration.json", "a rotation scaled by 1.01", _with_pose(_scaled))
POSE_ZERO = Damage("pose-zero", "calibration.json", "an all-zero rotation", _with_pose(_zero))
VOXEL = Damage("voxel-negative", "the command line", "--voxel -1", lambda made: None)
PLY_SHORT = Damage("ply-truncated", "output PLY", "last 24 bytes cut", _ply_truncated, before=_processed)
PLY_GARBAGE = Damage("ply-garbage", "output PLY", "overwritten with garbage", _ply_garbage, before=_processed)
BUG = Damage("bug", "(our code)", "a library refuses a value we let through", _bug, patched=True)


def _compressed(made) -> None:
    from process.cli import main
    assert main(_compress(made)[1:]) == 0


def _described(made) -> None:
    from process.cli import main
    _processed(made)
    assert main(_describe(made)[1:]) == 0


def _cut_in_half(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:path.stat().st_size // 2])


COMPRESS_JSON = Damage("compress-json-truncated", "compress.json", "cut in half",
                       lambda made: _cut_in_half(made.path / "compress" / "compress.json"), before=_compressed)
COMPRESS_PLOT = Damage("compress-plot-truncated", "fig9_compression.png", "cut in half",
                       lambda made: _cut_in_half(made.path / "compress" / "fig9_compression.png"), before=_compressed)
DESCRIBE_TABLE = Damage("describe-table-truncated", "table4.md", "cut in half",
                        lambda made: _cut_in_half(made.path / "describe" / "table4.md"), before=_described)

_RECOVER = "`station-capture recover`, then finalize again"
_LOST = "nothing to repair: the camera-frame stays missing, the session 'recorded'"
_REMAKE = "`station-capture finalize` re-makes it (it checks every kept PNG's CRCs)"
_RECALIBRATE = "re-export or re-run the calibration"
_FAILED = "makes the other frames, records frame 2 as failed with the file"
_PARTIAL = "writes the rest, lists the camera-frame as missing"
_NAMED = "refuses, naming file, camera and key"
_UNMADE = "refuses before making anything"
FAULTS = [
    Fault(LINE_DELETED, _INFO, 2, "frameset 2 has no journal line but its spool files are on disk",
          "reports the frameset and its spool files", "`station-capture recover`"),
    Fault(LINE_DELETED, _FIN, 2, "cam0 frame 2 not written: not in frames.jsonl",
          "writes the rest, lists the frameset's cameras as missing, keeps the session 'recorded'", _RECOVER),
    Fault(LINE_DELETED, _REC, 2, "frameset 2: re-journaled from its spool files",
          "gives the frameset its journal line back from its whole spool files", "finalize again"),
    Fault(GARBAGE_LINE, _INFO, 2, "line 3 is not valid JSON", "refuses, naming the line", "`station-capture recover`"),
    Fault(GARBAGE_LINE, _REC, 2, "moved to frames.jsonl.damaged",
          "moves the line aside, re-journals frameset 3 from its spool", "finalize again"),
    Fault(COUNT, _INFO, 2, "frameset 4 has no journal line and no spool files", "reports the frameset as lost",
          "`station-capture recover` records it as lost"),
    Fault(COUNT, _FIN, 2, "frameset lost", "writes the rest, keeps the session 'recorded'", _RECOVER),
    Fault(MANIFEST, _INFO, 2, "session.json: invalid JSON", "refuses, naming the file",
          "restore session.json from a backup (the journal and spool are intact)"),
    Fault(FACTORY_NAN, _FIN, 2, "factory_calibration.color.K holds NaN", _NAMED + ", before writing anything",
          "restore session.json (the rig's factory calibration)"),
    Fault(JPEG_CUT, _FIN, 2, "colour JPEG is damaged (libjpeg", _PARTIAL + ", with libjpeg's warning", _LOST),
    Fault(JPEG_CUT, _DEEP, 2, "2_color.jpg: colour JPEG is damaged", "reports the file", _LOST),
    Fault(JPEG_SHORT, _FIN, 2, "colour JPEG is truncated", _PARTIAL, _LOST),
    Fault(JPEG_SHORT, _REC, 2, "colour JPEG is truncated", "lists the journaled file as unreadable", _LOST),
    Fault(NPY_GARBAGE, _FIN, 2, "not a .npy file (no NumPy header)", _PARTIAL, _LOST),
    Fault(NPY_GARBAGE, _REC, 2, "not a .npy file (no NumPy header)", "lists the journaled file as unreadable", _LOST),
    Fault(NPY_SHORT, _FIN, 2, "depth .npy is truncated or damaged", _PARTIAL, _LOST),
    Fault(PNG_SHORT, _PROC, 2, "2_depth.png: truncated", _FAILED, _REMAKE + ", or `--allow-missing-cameras`"),
    Fault(PNG_SHORT, _PROC_ALLOW, 0, "frame 2 made without cam1 (damaged:", "makes frame 2 without cam1, records why",
          "repair the file; the next run re-makes frame 2"),
    Fault(PNG_SHORT, _DEEP, 2, "2_depth.png: truncated", "reports the file", _REMAKE),
    Fault(PNG_FLIP, _PROC, 2, "2.png: CRC error", _FAILED, _REMAKE),
    Fault(RGBD_GONE, _FIN, 0, "", "creates the folders, writes every PNG again (same bytes)", "nothing"),
    Fault(DISK_FULL, _FIN, 2, "and only 0.00 GB are free", "refuses before writing, with the space needed and free",
          "free space, then finalize again"),
    Fault(POSE_NAN, _INFO, 2, "world_to_camera holds NaN", _NAMED, _RECALIBRATE),
    Fault(POSE_NAN, _PROC, 2, "world_to_camera holds NaN", _UNMADE, _RECALIBRATE),
    Fault(POSE_MIRROR, _PROC, 2, "determinant −1", _UNMADE, _RECALIBRATE),
    Fault(POSE_SCALED, _INFO, 2, "rotation is not orthonormal", _NAMED, _RECALIBRATE),
    Fault(POSE_ZERO, _PROC, 2, "rotation is not orthonormal", _UNMADE, _RECALIBRATE),
    Fault(VOXEL, lambda made: _process(made, "--voxel", "-1"), 2, "--voxel -1: must be ≥ 0", "refuses",
          "a voxel ≥ 0 (0: none)"),
    Fault(PLY_SHORT, _PROC, 0, "", "re-makes that output only (its size no longer matches)", "nothing"),
    Fault(PLY_GARBAGE, _GCS, 2, "not a PLY file", "refuses, naming the file",
          "re-run `station-process run` (it re-makes it)"),
    Fault(PNG_FLIP, _compress, 2, "2.png: CRC error", "refuses before coding anything", _REMAKE),
    Fault(PNG_FLIP, _describe, 2, "2.png: CRC error", "refuses before computing anything", _REMAKE),
    Fault(PLY_GARBAGE, _describe, 2, "2.ply: not a PLY file", "refuses, naming the file",
          "re-run `station-process run` (it re-makes it)"),
    Fault(COMPRESS_JSON, _compress, 0, "", "makes every point again (nothing in the record to keep)", "nothing"),
    Fault(COMPRESS_PLOT, _compress, 0, "", "keeps every point, draws the plot and table again", "nothing"),
    Fault(DESCRIBE_TABLE, _describe, 0, "", "keeps the rows, writes the table and plots again", "nothing"),
    Fault(BUG, _FIN, 1, "this is a bug in the station", "prints the traceback and that it is a bug",
          "report it with the traceback"),
]


class _Dummy:
    path = Path("SESSION")
    camera_names = ["cam0"]


def _command_name(f: Fault) -> str:
    try:
        argv = f.command(_Dummy())
    except StopIteration:                       # needs outputs on disk: the metrics command
        return "station-process metrics gcs"
    name = f"station-{argv[0]} {argv[1]}" + (f" {argv[2]}" if argv[1] == "metrics" else "")
    return name + (" --deep" if "--deep" in argv else "") + \
        (" --allow-missing-cameras" if "--allow-missing-cameras" in argv else "")


@pytest.mark.parametrize("fault", FAULTS, ids=[f"{f.damage.id}:{_command_name(f).split()[1]}" for f in FAULTS])
def test_fault(fault, tmp_path, capsys, monkeypatch):
    d = fault.damage
    made = _session(tmp_path, finalized=d.finalized)
    if d.before is not None:
        d.before(made)
    if d.patched:
        d.inject(made, monkeypatch)
    else:
        d.inject(made)
    rc, out, err = _run(fault.command(made), capsys)
    assert rc == fault.rc, err
    assert fault.says in err, err
    if rc == 2 and "error:" in err:
        assert err.count("\n") == 1, err               # an input error is one line
    if rc == 1:
        assert "Traceback" in err, err


# --------------------------------------------------------------------------------------------
# the eight holes of issue 14
# --------------------------------------------------------------------------------------------

def _journal_numbers(made) -> list[int]:
    return [json.loads(line)["index"] for line in (made.path / "frames.jsonl").read_text().splitlines()]


def _state(made) -> str:
    return json.loads((made.path / "session.json").read_text())["state"]


def test_hole_1_a_frameset_cannot_vanish(tmp_path, capsys):
    made = _session(tmp_path)
    png = made.path / "rgbd" / "cam0" / "rgb" / "2.png"
    finalized_png = png.read_bytes()
    _delete_journal_line(made, 2)
    rc, out, err = _run(_INFO(made), capsys)
    assert rc == 2 and "frameset 2 has no journal line" in err and "spool/cam0/2_color.jpg" in err
    assert json.loads(out)["problems"]
    rc, out, err = _run(_FIN(made), capsys)
    assert rc == 2 and json.loads(out)["finalized"] is False and _state(made) == "recorded"
    assert {(m["camera"], m["n"]) for m in json.loads(out)["missing"]} == {("cam0", 2), ("cam1", 2)}
    rc, out, err = _run(_REC(made), capsys)
    assert rc == 2 and json.loads(out)["rejournaled"] == [2] and _journal_numbers(made) == [1, 2, 3]
    rec = json.loads((made.path / "frames.jsonl").read_text().splitlines()[1])
    assert rec["status"] == "complete" and rec["cameras"]["cam1"]["files"]["depth"] == "spool/cam1/2_depth.npy"
    rc, out, err = _run(_FIN(made), capsys)
    assert rc == 0 and json.loads(out)["finalized"] is True and png.read_bytes() == finalized_png
    assert _run(_REC(made), capsys)[0] == 0                  # idempotent: nothing left to repair


def test_hole_2_resume_remakes_what_its_inputs_or_settings_no_longer_make(tmp_path, capsys):
    from geometry.ply import read_ply
    made = _session(tmp_path)
    assert _run(_process(made), capsys)[0] == 0
    doc_path = next((made.path / "out").rglob("process.json"))
    coarse = {n: len(read_ply(_ptcl(made, n))["x"]) for n in (1, 2, 3)}
    rc, out, err = _run(_process(made, "--voxel", "0"), capsys)      # every pixel a point
    assert rc == 0 and "3 outputs made, 0 already complete" in out
    doc = json.loads(doc_path.read_text())
    assert doc["config"]["ptcl"]["voxel_m"] is None
    fine = {n: len(read_ply(_ptcl(made, n))["x"]) for n in (1, 2, 3)}
    assert all(fine[n] > coarse[n] for n in fine)
    # each record's output was made with the settings process.json names for it
    for r in doc["records"]:
        assert doc["configs"][r["outputs"]["ptcl"]["params"]]["ptcl"]["voxel_m"] is None
    # another calibration (camera 0 moved 1 cm): every frame again
    _calibration(made, world_to_camera=lambda T: T + np.pad(np.array([[0.01]]), ((0, 3), (3, 0))))
    rc, out, err = _run(_process(made, "--voxel", "0"), capsys)
    assert rc == 0 and "3 outputs made" in out
    # a truncated output is not complete
    _ply_truncated(made)
    rc, out, err = _run(_process(made, "--voxel", "0"), capsys)
    assert rc == 0 and "1 outputs made, 2 already complete" in out
    assert len(read_ply(_ptcl(made, 2))["x"]) == fine[2]
    # frames outside --frames stay described while their files are there
    rc, out, err = _run(_process(made, "--voxel", "0", "--frames", "1"), capsys)
    assert rc == 0 and json.loads(doc_path.read_text())["frames"] == [1, 2, 3]


def test_hole_3_a_corrupt_input_image_fails_its_frame_and_a_repair_remakes_it(tmp_path, capsys):
    from geometry.ply import read_ply
    made = _session(tmp_path)
    depth = made.path / "rgbd" / "cam1" / "trans_depth" / "2_depth.png"
    good = depth.read_bytes()
    _png_truncated(made)
    rc, out, err = _run(_process(made), capsys)
    assert rc == 2 and f"frame 2 failed: cam1: {depth}: truncated" in err
    doc_path = next((made.path / "out").rglob("process.json"))
    doc = json.loads(doc_path.read_text())
    assert doc["state"] == "incomplete" and doc["frames_failed"] == [2]
    assert not list((made.path / "out").rglob("ptcl/2.ply"))
    rc, out, err = _run(_process(made, "--allow-missing-cameras"), capsys)
    assert rc == 0 and "frame 2 made without cam1 (damaged:" in err
    without = len(read_ply(_ptcl(made, 2))["x"])
    assert "damaged" in json.loads(doc_path.read_text())["records"][1]["missing_cameras"]["cam1"]
    rc, out, err = _run(_process(made, "--allow-missing-cameras"), capsys)     # nothing changed: note kept
    assert "0 outputs made" in out and "cam1" in json.loads(doc_path.read_text())["records"][1]["missing_cameras"]
    depth.write_bytes(good)
    rc, out, err = _run(_process(made), capsys)
    assert rc == 0 and "1 outputs made, 2 already complete" in out
    assert len(read_ply(_ptcl(made, 2))["x"]) > without
    assert "missing_cameras" not in json.loads(doc_path.read_text())["records"][1]


def test_a_run_killed_half_way_leaves_a_record_of_only_what_is_there(tmp_path, capsys, monkeypatch):
    """process.json describes the files beside it even when a run with new settings dies after
    its first frame: the outputs it was about to re-make have left disk and record first."""
    import process.run as run_module
    from geometry.ply import read_ply
    made = _session(tmp_path)
    assert _run(_process(made), capsys)[0] == 0
    real_make, made_frames = run_module._make, []

    def dies_on_frame_2(scene, n, *args):
        if n == 2:
            raise KeyboardInterrupt               # what kill -9 leaves, less the last record write
        made_frames.append(n)
        return real_make(scene, n, *args)
    monkeypatch.setattr(run_module, "_make", dies_on_frame_2)
    assert _run(_process(made, "--voxel", "0"), capsys)[0] == 130
    doc = json.loads(next((made.path / "out").rglob("process.json")).read_text())
    on_disk = {p.relative_to(made.path / "out").as_posix(): p.stat().st_size
               for p in (made.path / "out").rglob("ptcl/*.ply")}
    described = {rel: size for r in doc["records"] for e in r["outputs"].values() for rel, size in e["files"].items()}
    assert made_frames == [1] and described == on_disk and len(on_disk) == 1
    assert doc["configs"][doc["records"][0]["outputs"]["ptcl"]["params"]]["ptcl"]["voxel_m"] is None
    monkeypatch.undo()
    rc, out, err = _run(_process(made, "--voxel", "0"), capsys)
    assert rc == 0 and "2 outputs made, 1 already complete" in out
    assert len(read_ply(_ptcl(made, 2))["x"]) > 0


@pytest.mark.parametrize("pose", [_nan, _zero, _mirrored, _scaled])
def test_hole_4_broken_calibrations_and_options_are_refused(pose, tmp_path, capsys):
    made = _session(tmp_path)
    cal = _calibration(made, world_to_camera=pose)
    for argv in (_INFO(made), _process(made)):
        rc, out, err = _run(argv, capsys)
        assert rc == 2 and err.count("\n") == 1 and f"{cal}: cameras[0].world_to_camera" in err, err
    assert not (made.path / "out").exists()


def test_hole_4_a_negative_voxel_is_refused(tmp_path, capsys):
    made = _session(tmp_path)
    rc, out, err = _run(_process(made, "--voxel", "-1"), capsys)
    assert rc == 2 and "--voxel -1: must be ≥ 0" in err


def test_hole_5_a_damaged_jpeg_is_not_finalized(tmp_path, capsys):
    made = _session(tmp_path)
    img = cv2.imdecode(np.frombuffer(made.spool_color["cam1", 2][:len(made.spool_color["cam1", 2]) // 2]
                                     + b"\xff\xd9", np.uint8), cv2.IMREAD_COLOR)
    assert img is not None                                    # OpenCV alone returns an image
    (made.path / "rgbd" / "cam1" / "rgb" / "2.png").unlink()
    _jpeg_cut_inside(made)
    rc, out, err = _run(_FIN(made), capsys)
    assert rc == 2 and "cam1 frame 2 not written" in err and "libjpeg" in err
    assert _state(made) == "recorded" and not (made.path / "rgbd" / "cam1" / "rgb" / "2.png").exists()


@pytest.mark.parametrize("gone", ["rgbd", "rgbd/cam1", "rgbd/cam1/trans_depth"])
def test_hole_6_finalize_regenerates_deleted_folders(gone, tmp_path, capsys):
    made = _session(tmp_path)
    before = {p.relative_to(made.path): p.read_bytes() for p in (made.path / "rgbd").rglob("*.png")}
    shutil.rmtree(made.path / gone)
    rc, out, err = _run(_FIN(made), capsys)
    assert rc == 0 and json.loads(out)["finalized"] is True
    assert {p.relative_to(made.path): p.read_bytes() for p in (made.path / "rgbd").rglob("*.png")} == before


def test_hole_7_bugs_keep_their_traceback(tmp_path, capsys, monkeypatch):
    made = _session(tmp_path)
    for bug in (lambda s: json.dumps(float("nan"), allow_nan=False), lambda s: {}["cameras"],
                lambda s: np.load(__file__)):
        monkeypatch.setattr("capture.finalize._plan", bug)
        rc, out, err = _run(_FIN(made), capsys)
        assert rc == 1 and "Traceback" in err and "this is a bug in the station" in err, err
    monkeypatch.undo()
    # an OSError naming its file is the user's: one line, exit 2
    rc, out, err = _run(capture("info", str(made.path / "nowhere")), capsys)
    assert rc == 2 and err.count("\n") == 1


def test_hole_7_a_broken_depth_png_is_not_taken_for_no_depth(tmp_path):
    from types import SimpleNamespace
    from align.apriltag import session_views
    from calibrate.depth_bias import session_depth_bias
    from capture.session import SessionError, open_session
    made = _session(tmp_path)
    cv2.imwrite(str(made.path / "rgbd" / "cam0" / "trans_depth" / "1_depth.png"), np.zeros((5, 5), np.uint16))
    s = open_session(made.path)
    with pytest.raises(SessionError, match="1_depth.png: image is 5×5 px"):
        session_views(s, {"cameras": []}, frames=3, depth_bias=False)
    with pytest.raises(SessionError, match="1_depth.png: image is 5×5 px"):
        session_depth_bias(s, SimpleNamespace(names=["cam0"], board_to_world={1: None}), np.zeros((4, 3)))
    (made.path / "rgbd" / "cam0" / "trans_depth" / "1_depth.png").unlink()     # absent: a colour-only view
    views = session_views(open_session(made.path), {"cameras": []}, frames=3, depth_bias=False)
    assert [v.depth_mm is None for v in views if v.camera == "cam0"] == [True, False, False]


def test_hole_8_messages_name_the_file_and_the_cause(tmp_path, capsys, monkeypatch):
    made = _session(tmp_path)
    _factory_K_nan(made)
    rc, out, err = _run(_FIN(made), capsys)
    assert rc == 2 and f"{made.path / 'session.json'}: rig camera cam0" in err and "NaN" in err
    made = _session(tmp_path / "b")
    _npy_garbage(made)
    (made.path / "rgbd" / "cam0" / "rgb" / "2.png").unlink()
    rc, out, err = _run(_FIN(made), capsys)
    assert rc == 2 and f"{made.path / 'spool/cam0/2_depth.npy'}: not a .npy file" in err and "pickled" not in err
    made = _session(tmp_path / "e")
    _processed(made)
    _ply_garbage(made)
    rc, out, err = _run(_GCS(made), capsys)
    assert rc == 2 and "not a PLY file" in err and "no faces" not in err
    made = _session(tmp_path / "c")
    _full_disk(made, monkeypatch)
    rc, out, err = _run(_FIN(made), capsys)
    assert rc == 2 and f"{made.path}: finalizing 6 camera-frame(s) needs about" in err
    monkeypatch.undo()
    made = _session(tmp_path / "d")
    _garbage_last_journal_line(made)
    rc, out, err = _run(_REC(made), capsys)
    assert rc == 2 and _journal_numbers(made) == [1, 2, 3]
    assert b"garbage" in (made.path / "frames.jsonl.damaged").read_bytes()
    assert _run(_FIN(made), capsys)[0] == 0


def test_deep_info_checks_a_published_scene_too(tmp_path, capsys):
    made = build_session(tmp_path, station=False)
    assert _run(_DEEP(made), capsys)[0] == 0
    _png_bit_flip(made)
    rc, out, err = _run(_DEEP(made), capsys)
    assert rc == 2 and f"{made.path / 'rgbd/cam0/rgb/2.png'}: CRC error" in err


def test_a_write_on_a_full_disk_names_its_file(tmp_path, monkeypatch):
    import errno
    from capture._io import _atomic_write_bytes

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as e:
        _atomic_write_bytes(tmp_path / "x.png", b"data", fsync=True)
    assert e.value.filename == str(tmp_path / "x.png") and not list(tmp_path.iterdir())


def test_decoders_see_what_opencv_lets_through():
    from capture.integrity import decode_jpeg, png_problem
    real = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real" / "azure_kinect"
    if not real.is_dir():
        pytest.skip("../shared/data/real is absent")
    jpg = (real / "color_0000.jpg").read_bytes()
    assert decode_jpeg(jpg, "x").shape == (720, 1280, 3)
    damaged = bytearray(jpg)
    damaged[len(jpg) // 2:len(jpg) // 2 + 2048] = np.random.default_rng(0).integers(0, 256, 2048, np.uint8).tobytes()
    assert cv2.imdecode(np.frombuffer(bytes(damaged), np.uint8), cv2.IMREAD_COLOR) is not None
    with pytest.raises(ValueError, match="x: colour JPEG is damaged"):
        decode_jpeg(bytes(damaged), "x")
    png = (real / "depth_0000.png").read_bytes()
    assert png_problem(png) is None
    flipped = bytearray(png)
    flipped[len(png) // 2] ^= 1
    assert "CRC error in its IDAT chunk" in png_problem(bytes(flipped))
    assert "truncated" in png_problem(png[:-100])


# --------------------------------------------------------------------------------------------
# metrics and compression resume: every point and row records what made it
# --------------------------------------------------------------------------------------------

def _counting(monkeypatch, target: str) -> list:
    """Wrap the function ``target`` (module.attr) so that each call is counted in the list."""
    import importlib
    module, name = target.rsplit(".", 1)
    real, calls = getattr(importlib.import_module(module), name), []

    def counted(*a, **kw):
        calls.append(a)
        return real(*a, **kw)
    monkeypatch.setattr(target, counted)
    return calls


def _points(made) -> dict[tuple[str, str], dict]:
    doc = json.loads((made.path / "compress" / "compress.json").read_text())
    return {(p["pipeline"], p["setting"]): p for p in doc["points"]}


def _noisy_png(path: Path, seed: int) -> None:
    """Re-write a colour PNG whole, with other pixels (another digest, still a valid image)."""
    img = cv2.imread(str(path))
    img[::2] = np.random.default_rng(seed).integers(0, 256, img[::2].shape, dtype=np.uint8)
    cv2.imwrite(str(path), img)


def test_compress_resume_makes_only_the_points_whose_inputs_or_settings_changed(tmp_path, capsys, monkeypatch):
    from capture.integrity import png_problem
    made = _session(tmp_path)
    measured = _counting(monkeypatch, "process.compress.benchmark._distortion")   # one per point and eval frame
    coded = _counting(monkeypatch, "process.compress.benchmark._code_camera")
    out = made.path / "compress"
    assert _run(_compress(made), capsys)[0] == 0
    first = _points(made)
    assert set(first) == {("h265-y", "QP 45"), ("lossless", "PNG 16-bit"), ("lossless", "delta + zstd 3")}
    assert len(measured) == 2 and len(coded) == 2            # the two lossless coders decode alike: one measure
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.suffix in (".md", ".png")}

    # unchanged: nothing coded or measured, the plot and the table untouched
    measured.clear(), coded.clear()
    rc, out_text, _ = _run(_compress(made), capsys)
    assert rc == 0 and not measured and not coded and _points(made) == first
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.suffix in (".md", ".png")} == mtimes

    # one more QP: only its point is made, the others are kept as they were
    rc, _, _ = _run(_compress(made, "--qps", "45,35"), capsys)
    points = _points(made)
    assert rc == 0 and len(measured) == 1 and measured[0] and set(points) == set(first) | {("h265-y", "QP 35")}
    assert all(points[k] == first[k] for k in first)
    assert "| QP 35 |" in (out / "compress.md").read_text()

    # a changed parameter re-makes every point that depends on it
    measured.clear()
    assert _run(_compress(made, "--voxel", "0.04"), capsys)[0] == 0
    assert len(measured) == 2 and all(_points(made)[k]["digest"] != first[k]["digest"] for k in first)

    # a changed input file (frame 2, not measured but coded: every bitrate) re-makes every point
    assert _run(_compress(made), capsys)[0] == 0
    back = _points(made)
    assert {k: p["digest"] for k, p in back.items()} == {k: p["digest"] for k, p in first.items()}
    measured.clear()
    _noisy_png(made.path / "rgbd" / "cam0" / "rgb" / "2.png", seed=5)
    assert _run(_compress(made), capsys)[0] == 0
    changed = _points(made)
    assert len(measured) == 2 and changed[("lossless", "PNG 16-bit")]["colour_mbps"] > first[("lossless", "PNG 16-bit")]["colour_mbps"]

    # a kept plot cut short is drawn again; the points stay
    plot = out / "fig9_compression.png"
    plot.write_bytes(plot.read_bytes()[:200])
    measured.clear()
    assert _run(_compress(made), capsys)[0] == 0
    assert not measured and png_problem(plot.read_bytes()) is None and _points(made) == changed
    doc = json.loads((out / "compress.json").read_text())
    assert doc["report"]["files"]["fig9_compression.png"] == plot.stat().st_size

    # a compress.json cut short describes nothing: every point is made again
    _cut_in_half(out / "compress.json")
    assert _run(_compress(made), capsys)[0] == 0 and len(measured) == 2


def test_compress_refuses_a_damaged_input_and_keeps_its_record(tmp_path, capsys):
    made = _session(tmp_path)
    _compressed(made)
    record = (made.path / "compress" / "compress.json").read_bytes()
    _png_bit_flip(made)
    rc, _, err = _run(_compress(made, "--qps", "35"), capsys)
    assert rc == 2 and err.count("\n") == 1 and f"{made.path / 'rgbd/cam0/rgb/2.png'}: CRC error" in err
    assert (made.path / "compress" / "compress.json").read_bytes() == record


def test_describe_resume_remakes_a_row_only_when_its_inputs_or_settings_change(tmp_path, capsys, monkeypatch):
    from capture.integrity import png_problem
    made = _session(tmp_path)
    _processed(made)
    rows = _counting(monkeypatch, "process.metrics.dataset.session_row")
    out = made.path / "describe"
    assert _run(_describe(made), capsys)[0] == 0 and len(rows) == 1
    table = out / "table4.md"
    first, mtime = json.loads((out / "describe.json").read_text())["rows"][0], table.stat().st_mtime_ns

    rows.clear()
    assert _run(_describe(made), capsys)[0] == 0
    assert not rows and table.stat().st_mtime_ns == mtime
    assert json.loads((out / "describe.json").read_text())["rows"][0] == first

    # another setting, then another input file (the point clouds it takes V-TI from)
    assert _run(_describe(made, "--frames", "1-2"), capsys)[0] == 0 and len(rows) == 1
    assert json.loads((out / "describe.json").read_text())["rows"][0]["frames"] == 2
    rows.clear()
    assert _run(_describe(made), capsys)[0] == 0 and len(rows) == 1
    again = json.loads((out / "describe.json").read_text())["rows"][0]
    assert again.pop("elapsed_s") > 0 and again == {k: v for k, v in first.items() if k != "elapsed_s"}
    assert _run(_process(made, "--voxel", "0.02"), capsys)[0] == 0
    rows.clear()
    assert _run(_describe(made), capsys)[0] == 0 and len(rows) == 1
    assert json.loads((out / "describe.json").read_text())["rows"][0]["vti_mm"] != first["vti_mm"]

    # a kept plot cut short is drawn again, the row kept
    plot = out / "si_ti.png"
    plot.write_bytes(plot.read_bytes()[:100])
    rows.clear()
    assert _run(_describe(made), capsys)[0] == 0
    assert not rows and png_problem(plot.read_bytes()) is None


def test_a_metric_plot_is_kept_while_its_inputs_and_settings_are_unchanged(tmp_path, capsys, monkeypatch):
    from capture.integrity import png_problem
    from process.scene import Scene
    made = _session(tmp_path)
    real, read = Scene.views, []
    monkeypatch.setattr(Scene, "views", lambda self, n: read.append(n) or real(self, n))
    plot = tmp_path / "plots" / "siti.png"
    siti = ["process", "metrics", "siti", str(made.path), "--plot", str(plot), "--json"]
    rc, out, _ = _run(siti, capsys)
    first, mtime = json.loads(out), plot.stat().st_mtime_ns
    assert rc == 0 and read == [1, 2, 3] and first["plots"] == [str(plot)]
    assert json.loads((tmp_path / "plots" / "siti.png.json").read_text())["report"]["files"] == {
        "siti.png": plot.stat().st_size}
    read.clear()
    rc, out, _ = _run(siti, capsys)
    assert rc == 0 and not read and json.loads(out) == first and plot.stat().st_mtime_ns == mtime
    assert _run(siti + ["--domain", "luma"], capsys)[0] == 0 and read == [1, 2, 3]      # a setting changed
    assert _run(siti, capsys)[0] == 0
    read.clear()
    _noisy_png(made.path / "rgbd" / "cam1" / "rgb" / "2.png", seed=7)                   # an input changed
    rc, out, _ = _run(siti, capsys)
    assert rc == 0 and read == [1, 2, 3] and json.loads(out)["ti"] != first["ti"]
    read.clear()
    plot.write_bytes(plot.read_bytes()[:300])                                           # the plot cut short
    assert _run(siti, capsys)[0] == 0 and read == [1, 2, 3] and png_problem(plot.read_bytes()) is None
    # the point clouds of V-TI are inputs by their content
    from geometry.ply import point_fields, write_ply
    rng = np.random.default_rng(0)
    clouds = [write_ply(tmp_path / f"{k}.ply", point_fields(rng.random((200, 3)).astype(np.float32))) for k in (0, 1)]
    vti = ["process", "metrics", "vti", *map(str, clouds), "--voxel", "0", "--plot", str(tmp_path / "vti.png")]
    fits = _counting(monkeypatch, "process.metrics.vti.pair_motion")
    assert _run(vti, capsys)[0] == 0 and len(fits) == 1
    assert _run(vti, capsys)[0] == 0 and len(fits) == 1
    write_ply(clouds[1], point_fields(rng.random((200, 3)).astype(np.float32)))
    assert _run(vti, capsys)[0] == 0 and len(fits) == 2


# --------------------------------------------------------------------------------------------
# docs/reliability.md
# --------------------------------------------------------------------------------------------

def fault_table() -> str:
    rows = ["| fault | file | damage | command | what it does | exit | stderr says | what a user does next |",
            "|---|---|---|---|---|---|---|---|"]
    for f in FAULTS:
        d = f.damage
        rows.append(f"| {d.id} | {d.file}{'' if d.finalized else ' (before finalize)'} | {d.what} | "
                    f"`{_command_name(f)}` | {f.does} | {f.rc} | "
                    f"{('`' + f.says.replace('|', '/') + '`') if f.says else '—'} | {f.then} |")
    return "\n".join(rows) + "\n"


_BEGIN, _END = "<!-- fault table: begin -->\n", "<!-- fault table: end -->\n"


def write_doc(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    head, rest = text.split(_BEGIN)
    _, tail = rest.split(_END)
    path.write_text(head + _BEGIN + fault_table() + _END + tail, encoding="utf-8")


def test_reliability_doc_is_the_fault_table():
    text = DOC.read_text(encoding="utf-8")
    table = text.split(_BEGIN)[1].split(_END)[0]
    assert table == fault_table(), "run: python tests/test_faults.py docs/reliability.md"


if __name__ == "__main__":
    write_doc(Path(sys.argv[1]))
