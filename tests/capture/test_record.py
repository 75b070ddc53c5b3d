"""Recording through the rig interface: journal and spool at line rate, faults journaled, disk
guard, ENOSPC, kill -9 and recovery."""
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from capture import session as session_mod
from capture.record import DiskFull, recover, record
from capture.session import open_session
from sim.replay import Corrupt, Disconnect, Drop, ReplayRig, Stall, TimestampJump


@pytest.fixture
def source(make_session, tmp_path):
    return make_session(tmp_path, name="src", n_cameras=4, frame_numbers=range(1, 6)).path


def _journal(root: Path) -> list[dict]:
    return [json.loads(line) for line in (root / "frames.jsonl").read_text().splitlines()]


def test_records_every_frameset_with_its_spool(source, tmp_path):
    out = tmp_path / "rec"
    res = record(ReplayRig(source, length=24), out, seconds=24 / 30, progress=False)
    assert (res.framesets, res.complete, res.dropped_by_host) == (24, 24, 0)
    s = open_session(out)
    assert s.manifest["state"] == "recorded" and len(s.journal()) == 24
    src = open_session(source)
    for r in s.journal():
        for cam in r["cameras"]:
            color, depth = s.read_spool(cam, r["index"])
            src_color, src_depth = src.read_spool(cam, (r["index"] - 1) % 5 + 1)
            assert color == src_color and np.array_equal(depth, src_depth)


def test_faults_and_an_unplugged_camera_are_journaled(source, tmp_path):
    out = tmp_path / "rec"
    rig = ReplayRig(source, length=30, faults=[Drop("cam1", (4,)), Disconnect("cam2", 20)])
    res = record(rig, out, seconds=1.0, progress=False)
    j = _journal(out)
    assert res.framesets == 30 and len(j) == 30
    assert j[3]["status"] == "incomplete" and "dropped" in j[3]["missing"]["cam1"]
    assert all(r["missing"].get("cam2", "").startswith("disconnected") for r in j[19:])
    assert all(set(r["cameras"]) == {"cam0", "cam1", "cam3"} for r in j[19:])
    assert res.missing == {"cam1": 1, "cam2": 11}


def test_a_writer_that_falls_behind_journals_what_it_could_not_take(source, tmp_path, monkeypatch):
    slow_append = session_mod.SessionWriter.append

    def slow(self, fs, **kw):
        time.sleep(0.02)
        return slow_append(self, fs, **kw)
    monkeypatch.setattr(session_mod.SessionWriter, "append", slow)
    out = tmp_path / "rec"
    res = record(ReplayRig(source, length=60, realtime=True, speed=4.0), out, seconds=2.0,
                 queue_seconds=0.1, progress=False)
    j = _journal(out)
    assert res.dropped_by_host > 0 and len(j) == 60          # every frameset is in the journal
    dropped = [r for r in j if any("writer fell behind" in v for v in r["missing"].values())]
    assert len(dropped) == res.dropped_by_host
    assert [r["rig_index"] for r in j] == sorted(r["rig_index"] for r in j)


def test_refuses_to_start_without_the_planned_disk_space(source, tmp_path, monkeypatch):
    monkeypatch.setattr("shutil.disk_usage", lambda p: os.statvfs_result((0,) * 10) and
                        type("U", (), {"free": 10_000_000, "total": 0, "used": 0})())
    with pytest.raises(DiskFull, match="needs about"):
        record(ReplayRig(source, length=300), tmp_path / "rec", seconds=10, progress=False)
    assert not (tmp_path / "rec").exists()


def test_disk_full_stops_cleanly_with_the_journal_intact(source, tmp_path, monkeypatch):
    real = session_mod._atomic_write_bytes
    calls = {"n": 0}

    def failing(path, data, *, fsync):
        # the big spool writes fail first; a small manifest still fits
        calls["n"] += "spool" in str(path)
        if calls["n"] > 30 and "spool" in str(path):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data, fsync=fsync)
    monkeypatch.setattr(session_mod, "_atomic_write_bytes", failing)
    out = tmp_path / "rec"
    with pytest.raises(DiskFull, match="journal is intact"):
        record(ReplayRig(source, length=100), out, seconds=100 / 30, progress=False)
    monkeypatch.setattr(session_mod, "_atomic_write_bytes", real)
    s = open_session(out)
    assert s.manifest["state"] == "recorded" and s.manifest["stop_reason"].startswith("disk full")
    j = s.journal()
    assert 0 < len(j) < 100
    for r in j:
        for cam in r["cameras"]:
            color, depth = s.read_spool(cam, r["index"])
            assert color is not None and depth is not None


def test_kill_9_then_recover_keeps_every_frameset_that_reached_disk(source, tmp_path):
    out = tmp_path / "rec"
    cmd = [sys.executable, "-m", "capture", "record", "--rig", "sim", "--source", str(source),
           "--session", str(out), "--seconds", "20", "--quiet"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline:
        if (out / "frames.jsonl").exists() and len((out / "frames.jsonl").read_bytes().splitlines()) >= 15:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert json.loads((out / "session.json").read_text())["state"] == "recording"
    res = recover(out)
    assert res.framesets >= 15 and not res.unreadable
    assert res.camera_frames == sum(len(r["cameras"]) for r in open_session(out).journal())
    assert open_session(out).manifest["state"] == "recorded"
    assert not list(out.glob("spool/*/.*.tmp"))
    again = recover(out)                                       # idempotent
    assert again.framesets == res.framesets and not again.journal_truncated


@pytest.mark.parametrize("fault, check", [
    (Drop("cam1", (7,)), lambda r: "dropped" in r["missing"]["cam1"]),
    (Stall("cam3", 7, 1), lambda r: "stalled" in r["missing"]["cam3"]),
    (Disconnect("cam0", 7), lambda r: r["missing"]["cam0"].startswith("disconnected")),
    (TimestampJump("cam2", 7, 5_000), lambda r: any("cam2" in p for p in r["sync_problems"])),
    (Corrupt("cam1", 7), lambda r: "error" in r["cameras"]["cam1"]),
], ids=["drop", "stall", "disconnect", "timestamp-jump", "corrupt"])
def test_every_replay_fault_is_journaled(source, tmp_path, fault, check):
    out = tmp_path / "rec"
    record(ReplayRig(source, length=10, faults=[fault]), out, seconds=10 / 30, progress=False)
    j = _journal(out)
    assert len(j) == 10
    assert all(r["status"] == "complete" and "sync_problems" not in r for r in j[:6])
    assert j[6]["status"] == "incomplete" or "sync_problems" in j[6]
    assert check(j[6])


# ---- IR frames ------------------------------------------------------------------------------

@pytest.fixture
def ir_source(make_session, tmp_path):
    """A 3-frameset, 4-camera session whose frames carry IR images (each camera-frame its own),
    and the IR written, by (camera, frame)."""
    from capture.device import CameraFrame, FrameSet
    from capture.session import SessionWriter
    made = make_session(tmp_path, name="plain", n_cameras=4, frame_numbers=(1, 2, 3))
    src = open_session(made.path)
    rng = np.random.default_rng(11)
    irs = {}
    root = tmp_path / "ir_src"
    with SessionWriter(root, made.rig, name="ir_src", scene="s", capture_settings={"ir": True}) as w:
        for fs in made.framesets:
            n = fs.index + 1
            frames = {}
            for cam, f in fs.frames.items():
                irs[cam, n] = rng.integers(0, 65536, f.depth.shape, dtype=np.uint16)
                frames[cam] = CameraFrame(cam, f.color, f.depth, f.depth_geometry, f.color_timestamp_usec,
                                          f.depth_timestamp_usec, f.host_timestamp_nsec, f.exposure_usec,
                                          f.temperature_c, ir=irs[cam, n])
            w.append(FrameSet(fs.index, frames))
    assert src.has_spool
    return root, irs


def _tree(root: Path, under: str) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted((root / under).rglob("*")) if p.is_file()}


def test_record_ir_through_the_sim_rig_keeps_every_ir_frame(ir_source, tmp_path, capsys):
    from capture.cli import main
    src, irs = ir_source
    out = tmp_path / "rec_ir"
    assert main(["record", "--rig", "sim", "--source", str(src), "--session", str(out),
                 "--seconds", "0.2", "--ir", "--quiet"]) == 0
    s = open_session(out)
    assert s.manifest["capture"]["ir"] is True
    j = s.journal()
    assert len(j) == 6
    for r in j:
        for cam, entry in r["cameras"].items():
            assert entry["files"]["ir"] == f"spool/{cam}/{r['index']}_ir.npy"
            np.testing.assert_array_equal(s.read_spool_ir(cam, r["index"]), irs[cam, (r["index"] - 1) % 3 + 1])
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert {c: v["ir_frames"] for c, v in info["cameras"].items()} == {f"cam{k}": 6 for k in range(4)}


def test_record_without_ir_writes_none_even_from_a_source_that_has_it(ir_source, tmp_path):
    src, _ = ir_source
    out = tmp_path / "rec"
    record(ReplayRig(src, length=4), out, seconds=4 / 30, progress=False)
    s = open_session(out)
    assert s.manifest["capture"]["ir"] is False
    assert all(set(e["files"]) == {"color", "depth"} for r in s.journal() for e in r["cameras"].values())
    assert not list(out.glob("spool/*/*_ir.npy"))


def test_record_ir_from_a_source_without_ir_is_refused_in_one_line(source, tmp_path, capsys):
    from capture.cli import main
    assert main(["record", "--rig", "sim", "--source", str(source), "--session", str(tmp_path / "r"),
                 "--seconds", "0.1", "--ir", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(source) in err and "IR" in err
    assert not (tmp_path / "r").exists()


def test_finalize_ignores_ir_and_drop_spool_removes_it(ir_source, tmp_path):
    from capture.finalize import finalize
    src, _ = ir_source
    results = {}
    for ir in (True, False):
        out = tmp_path / f"rec_{ir}"
        record(ReplayRig(src, length=3), out, seconds=3 / 30, progress=False, ir=ir)
        res = finalize(out, workers=1, progress=False)
        results[ir] = (res.framesets, res.written, res.finalized, [m.to_dict() for m in res.missing],
                       _tree(out, "rgbd"))
    assert results[True][2] and results[True][1] == 12
    assert results[True] == results[False]            # the same dataset, byte for byte
    out = tmp_path / "rec_True"
    assert len(list(out.glob("spool/*/*_ir.npy"))) == 12
    res = finalize(out, workers=1, progress=False, drop_spool=True)
    assert res.spool_dropped and not (out / "spool").exists()


def test_recover_verifies_journaled_ir_files(ir_source, tmp_path):
    src, _ = ir_source
    out = tmp_path / "rec"
    record(ReplayRig(src, length=3), out, seconds=3 / 30, progress=False, ir=True)
    assert not recover(out).unreadable
    (out / "spool" / "cam2" / "2_ir.npy").write_bytes(b"\x93NUMPY garbage")
    (out / "spool" / "cam3" / "3_ir.npy").unlink()
    bad = recover(out).unreadable
    assert len(bad) == 2
    assert "frameset 2 cam2" in bad[0] and "2_ir.npy" in bad[0]
    assert "frameset 3 cam3" in bad[1] and "3_ir.npy" in bad[1]


class _Wrapper:
    """A rig wrapper like the GUI's TapRig: attribute look-ups go to the wrapped rig."""

    def __init__(self, rig):
        self._rig = rig

    def __iter__(self):
        return iter(self._rig)

    def __getattr__(self, name):
        return getattr(self._rig, name)


@pytest.mark.parametrize("ir", [True, False])
def test_record_tells_a_wrapped_rig_whether_to_deliver_ir(ir_source, tmp_path, ir):
    src, irs = ir_source
    inner = ReplayRig(src, length=3, ir=not ir)
    record(_Wrapper(inner), tmp_path / "rec", seconds=3 / 30, progress=False, ir=ir)
    assert inner.ir is ir
    s = open_session(tmp_path / "rec")
    assert len(s.spool_ir_frames("cam0")) == (3 if ir else 0)
