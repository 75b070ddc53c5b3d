"""Frameset assembly from per-camera capture streams, as the device read loops deliver them:
independent device clocks, arrival out of order, drops, stalls, disconnects, clock jumps, drift."""
import dataclasses

import numpy as np
import pytest

from capture.assemble import FrameAssembler
from sim.replay import Disconnect, Drop, ReplayRig, Stall, TimestampJump

N_FRAMES = 60
CLOCK_OFFSETS_USEC = [0, 7_345_123, -2_000_777, 123_456_789]    # each device counts from its own start


def _streams(path, *, faults=(), drift=None, seed=0):
    """The replayed session as per-camera captures, each camera on its own clock, in host
    arrival order (ties broken at random: the host interleaves the devices' USB transfers)."""
    caps = []
    with ReplayRig(path, faults=faults, clock_drift_ppm=drift, seed=seed) as rig:
        names = [c.name for c in rig.info.cameras]
        period = rig.info.frame_period_usec
        for fs in rig:
            for name, f in fs.frames.items():
                off = CLOCK_OFFSETS_USEC[names.index(name)]
                caps.append((fs.index, dataclasses.replace(
                    f, color_timestamp_usec=f.color_timestamp_usec + off,
                    depth_timestamp_usec=f.depth_timestamp_usec + off)))
    rng = np.random.default_rng(seed)
    order = np.lexsort((rng.random(len(caps)), [c.host_timestamp_nsec for _, c in caps]))
    return names, period, [caps[i] for i in order]


def _assemble(names, period, caps, gone=None):
    asm = FrameAssembler(names, period)
    source_of = {id(c): n for n, c in caps}
    out = []
    for n, c in caps:
        if gone and n == gone[1]:
            out += asm.camera_gone(gone[0], "disconnected")
            gone = None
        out += asm.push(c)
    out += asm.flush()
    groups = [{name: source_of[id(f)] for name, f in fs.frames.items()} for fs in out]
    return asm, out, groups


@pytest.fixture
def session(make_session, tmp_path):
    return make_session(tmp_path, n_cameras=4, frame_numbers=range(1, N_FRAMES + 1)).path


def test_groups_by_device_time_across_independent_clocks(session):
    names, period, caps = _streams(session)
    asm, out, groups = _assemble(names, period, caps)
    assert len(out) == N_FRAMES and all(fs.complete for fs in out)
    for g in groups:                                   # each frameset holds one instant
        assert len(set(g.values())) == 1
    assert [next(iter(g.values())) for g in groups] == list(range(1, N_FRAMES + 1))
    assert asm.stats.max_spread_usec < 10 and not asm.stats.dropped


def test_drops_are_journaled_with_the_gap(session):
    names, period, caps = _streams(session, faults=[Drop("cam2", (10, 11))])
    asm, out, groups = _assemble(names, period, caps)
    assert len(out) == N_FRAMES
    bad = [fs for fs in out if not fs.complete]
    assert [fs.index for fs in bad] == [10, 11]
    assert all(set(fs.missing) == {"cam2"} and fs.missing["cam2"].startswith("dropped") for fs in bad)
    assert asm.stats.dropped == {"cam2": 2}
    assert all(len(set(g.values())) == 1 for g in groups)


def test_a_stalled_camera_is_reported_missing_then_late(session):
    names, period, caps = _streams(session, faults=[Stall("cam1", 20, 5)])
    asm, out, groups = _assemble(names, period, caps)
    assert len(out) == N_FRAMES
    incomplete = [fs.index for fs in out if not fs.complete]
    assert set(range(20, 25)) <= set(incomplete)
    assert all("cam1" in out[i - 1].missing for i in range(20, 25))
    assert all(len(set(g.values())) == 1 for g in groups)


def test_disconnect_stops_the_wait_and_the_others_go_on(session):
    names, period, caps = _streams(session, faults=[Disconnect("cam3", 30)])
    asm, out, _ = _assemble(names, period, caps, gone=("cam3", 30))
    assert len(out) == N_FRAMES
    assert all(fs.complete for fs in out[:29])
    assert all(fs.missing == {"cam3": "disconnected"} for fs in out[29:])


@pytest.mark.parametrize("camera", ["cam0", "cam3"])
def test_clock_jump_is_detected_and_grouping_survives_it(session, camera):
    names, period, caps = _streams(session, faults=[TimestampJump(camera, 25, 9_000)])
    asm, out, groups = _assemble(names, period, caps)
    assert len(out) == N_FRAMES and all(fs.complete for fs in out)
    assert all(len(set(g.values())) == 1 for g in groups)
    (jump,) = asm.stats.clock_jumps[camera]
    assert jump == pytest.approx(9_000, abs=2_000)      # measured from host time: ms precision


def test_clock_drift_is_measured(session):
    names, period, caps = _streams(session, drift=[0, 80, 0, -40])
    asm, out, groups = _assemble(names, period, caps)
    assert all(fs.complete for fs in out) and all(len(set(g.values())) == 1 for g in groups)
    assert asm.stats.drift_ppm["cam1"] == pytest.approx(80, abs=5)
    assert asm.stats.drift_ppm["cam3"] == pytest.approx(-40, abs=5)
