"""ReplayRig: sources, Kinect-like timestamps, injected faults, health checks."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from capture.device import DepthGeometry, DeviceError, FrameSet, Rig, Role, depth_delays_usec
from capture.health import check_sync, stagger_ok, sync_spread_usec
from capture.session import SessionWriter, open_session
from sim.replay import (Corrupt, Disconnect, Drop, ReplayRig, Stall, TimestampJump, corrupt_jpeg)

HOST_START_NSEC = 1_700_000_000_000_000_000


def _play(path, **kw) -> tuple[object, list[FrameSet]]:
    kw.setdefault("host_start_nsec", HOST_START_NSEC)
    with ReplayRig(path, **kw) as rig:
        return rig.info, list(rig)


@pytest.fixture
def published(tmp_path, make_session):
    return make_session(tmp_path, name="scene_pub", station=False, n_cameras=4,
                        frame_numbers=range(1, 9), size_px=(16, 12))


@pytest.fixture
def station(tmp_path, make_session):
    return make_session(tmp_path, name="station", n_cameras=2, frame_numbers=(1, 2, 3))


# ---- sources --------------------------------------------------------------------------------

def test_station_session_replays_its_spool(station):
    info, sets = _play(station.path)
    assert isinstance(ReplayRig(station.path), Rig)
    assert info.backend == "replay"
    assert [(c.name, c.serial) for c in info.cameras] == \
        [(c.name, c.serial) for c in station.rig.cameras]
    assert info.cameras[0].factory.to_dict() == station.rig.cameras[0].factory.to_dict()
    assert [fs.index for fs in sets] == [1, 2, 3]
    for fs in sets:
        assert fs.complete
        for cam, f in fs.frames.items():
            assert f.color_is_encoded and f.color == station.spool_color[cam, fs.index]
            np.testing.assert_array_equal(f.depth, station.spool_depth[cam, fs.index])
            assert f.depth_geometry is DepthGeometry.DEPTH_CAMERA
            assert f.exposure_usec == 8000


def test_published_scene_replays_registered_frames_with_a_synthesised_rig(published):
    info, sets = _play(published.path)
    assert info.fps == 30.0
    assert [c.serial for c in info.cameras] == published.serials
    assert [c.role for c in info.cameras] == [Role.MASTER] + [Role.SUBORDINATE] * 3
    assert [c.depth_delay_off_color_usec for c in info.cameras] == [-240, -80, 80, 240]
    for k, c in enumerate(info.cameras):
        # The frames are undistorted and registered, so colour and depth share the optimal K.
        np.testing.assert_allclose(c.factory.color.K, published.optimal[k].K, atol=1e-12)
        np.testing.assert_array_equal(c.factory.depth.K, c.factory.color.K)
        assert c.factory.depth.size == c.factory.color.size == (16, 12)
        assert not np.any(c.factory.color.dist)
        np.testing.assert_array_equal(c.factory.depth_to_color, np.eye(4))
    assert [fs.index for fs in sets] == list(range(1, 9))
    f = sets[4].frames["cam2"]
    np.testing.assert_array_equal(f.color, published.rgb["cam2", 5])
    np.testing.assert_array_equal(f.depth, published.depth["cam2", 5])
    assert f.depth_geometry is DepthGeometry.COLOR_UNDISTORTED


def test_station_session_without_spool_replays_rgbd(tmp_path, make_session):
    made = make_session(tmp_path, spool=False)
    info, sets = _play(made.path)
    assert info.cameras[1].serial == made.serials[1]
    np.testing.assert_array_equal(info.cameras[1].factory.color.K, made.optimal[1].K)
    np.testing.assert_array_equal(sets[2].frames["cam1"].color, made.rgb["cam1", 3])
    assert sets[2].frames["cam1"].depth_geometry is DepthGeometry.COLOR_UNDISTORTED


def test_frame_subset_and_argument_checks(published):
    _, sets = _play(published.path, frames=[6, 2])
    assert [fs.index for fs in sets] == [2, 6]
    with pytest.raises(ValueError, match="99"):
        ReplayRig(published.path, frames=[1, 99]).open()
    with pytest.raises(ValueError, match="cam7"):
        ReplayRig(published.path, faults=[Drop("cam7", [1])]).open()
    with pytest.raises(ValueError, match="2 values for 4 cameras"):
        ReplayRig(published.path, clock_drift_ppm=[1, 2]).open()
    with pytest.raises(ValueError):
        ReplayRig(published.path, speed=0)


def test_iterating_before_open_and_after_close(published):
    rig = ReplayRig(published.path)
    with pytest.raises(DeviceError):
        iter(rig)
    rig.open()
    got = []
    for fs in rig:
        got.append(fs.index)
        if fs.index == 3:
            rig.close()
    assert got == [1, 2, 3]


# ---- timestamps -----------------------------------------------------------------------------

def test_colour_timestamps_agree_within_jitter_and_depth_is_staggered_exactly(published):
    jitter = 3
    info, sets = _play(published.path, color_jitter_usec=jitter)
    delays = depth_delays_usec(4)
    spreads = [sync_spread_usec(fs) for fs in sets]
    assert max(spreads) <= 2 * jitter
    assert max(spreads) > 0  # the jitter is really there
    for fs in sets:
        assert [f.depth_timestamp_usec - f.color_timestamp_usec for f in fs.frames.values()] == delays
        assert stagger_ok(fs, info, tol_usec=2 * jitter)


def test_frame_period_and_start(published):
    info, sets = _play(published.path, color_jitter_usec=0, start_timestamp_usec=5_000_000, fps=15)
    period = 1e6 / 15
    assert info.frame_period_usec == period
    for fs in sets:
        for f in fs.frames.values():
            assert f.color_timestamp_usec == round(5_000_000 + (fs.index - 1) * period)
    _, jittered = _play(published.path, color_jitter_usec=2)
    ts = np.array([fs.frames["cam1"].color_timestamp_usec for fs in jittered])
    np.testing.assert_allclose(np.diff(ts), 1e6 / 30, atol=4 + 1)


def test_clock_drift_accumulates(published):
    drift = [0.0, 250.0, -400.0, 1000.0]
    _, sets = _play(published.path, clock_drift_ppm=drift, color_jitter_usec=0)
    for fs in sets:
        t_usec = (fs.index - 1) * 1e6 / 30
        base = fs.frames["cam0"].color_timestamp_usec
        for k, ppm in enumerate(drift):
            offset = fs.frames[f"cam{k}"].color_timestamp_usec - base
            assert abs(offset - t_usec * ppm * 1e-6) <= 1  # rounding only
    # 1000 ppm over 7 frame periods is 233 µs, far beyond the rounding.
    gaps = [fs.frames["cam3"].color_timestamp_usec - fs.frames["cam0"].color_timestamp_usec
            for fs in sets]
    assert gaps[0] == 0 and gaps[-1] >= 233 and gaps == sorted(gaps)


def test_host_timestamps_have_latency_and_jitter(published):
    _, sets = _play(published.path, host_latency_usec=4000, host_jitter_usec=800)
    lat = []
    for fs in sets:
        for f in fs.frames.values():
            lat.append((f.host_timestamp_nsec - HOST_START_NSEC) / 1e3 - (fs.index - 1) * 1e6 / 30)
    assert min(lat) >= 4000 - 1e-3 and max(lat) <= 4800 + 1e-3
    assert np.ptp(lat) > 100  # jittered, not constant


def test_same_seed_same_timestamps_other_seed_other_jitter(published):
    def stamps(seed):
        _, sets = _play(published.path, seed=seed)
        return [(f.color_timestamp_usec, f.host_timestamp_nsec) for fs in sets for f in fs.frames.values()]
    assert stamps(3) == stamps(3)
    assert stamps(3) != stamps(4)


def test_realtime_paces_to_the_frame_rate(published):
    t0 = time.monotonic()
    _play(published.path, realtime=True, speed=20.0, frames=[1, 2, 3, 4])
    elapsed_s = time.monotonic() - t0
    assert elapsed_s >= 3 * (1 / 30) / 20


# ---- faults ---------------------------------------------------------------------------------

def test_drop(published):
    _, clean = _play(published.path)
    _, sets = _play(published.path, faults=[Drop("cam2", [3, 5])])
    for fs, ref in zip(sets, clean):
        if fs.index in (3, 5):
            expected = ref.frames["cam2"].color_timestamp_usec
            assert fs.missing == {"cam2": f"dropped (expected device timestamp {expected} usec)"}
            assert set(fs.frames) == {"cam0", "cam1", "cam3"} and not fs.complete
        else:
            assert fs.complete and set(fs.frames) == {"cam0", "cam1", "cam2", "cam3"}


def test_stall_shows_the_backlog_in_host_time(published):
    period_usec = 1e6 / 30
    _, clean = _play(published.path)
    _, sets = _play(published.path, faults=[Stall("cam1", start=2, n_frames=3)])
    for fs, ref in zip(sets, clean):
        if 2 <= fs.index <= 4:
            assert fs.missing["cam1"].startswith("stalled")
            continue
        f, r = fs.frames["cam1"], ref.frames["cam1"]
        # The device clock kept running: device timestamps are untouched.
        assert f.color_timestamp_usec == r.color_timestamp_usec
        assert f.depth_timestamp_usec == r.depth_timestamp_usec
        late_usec = (f.host_timestamp_nsec - r.host_timestamp_nsec) / 1e3
        if fs.index < 2:
            assert late_usec == 0
        else:
            # First frame back is late by the stall, then the backlog drains half a period a frame.
            expected = max(0.0, 3 * period_usec - (fs.index - 5) * period_usec / 2)
            assert abs(late_usec - expected) < 1e-3
    late_first = (sets[4].frames["cam1"].host_timestamp_nsec -
                  clean[4].frames["cam1"].host_timestamp_nsec) / 1e3
    assert abs(late_first - 3 * period_usec) < 1e-3
    # The others never noticed.
    assert all(fs.frames["cam0"].host_timestamp_nsec == ref.frames["cam0"].host_timestamp_nsec
               for fs, ref in zip(sets, clean))


def test_disconnect(published):
    _, sets = _play(published.path, faults=[Disconnect("cam3", at=4)])
    for fs in sets:
        if fs.index >= 4:
            assert fs.missing == {"cam3": "disconnected"}
            assert set(fs.frames) == {"cam0", "cam1", "cam2"}
        else:
            assert fs.complete


def test_timestamp_jump_is_caught_by_the_health_check(published):
    info, clean = _play(published.path)
    _, sets = _play(published.path, faults=[TimestampJump("cam2", at=6, jump_usec=-700)])
    for fs, ref in zip(sets, clean):
        shift = fs.frames["cam2"].color_timestamp_usec - ref.frames["cam2"].color_timestamp_usec
        assert shift == (-700 if fs.index >= 6 else 0)
        assert fs.frames["cam2"].depth_timestamp_usec - ref.frames["cam2"].depth_timestamp_usec == shift
        report = check_sync(fs, info, stagger_tol_usec=10, spread_tol_usec=10)
        assert stagger_ok(fs, info, tol_usec=10) is (fs.index < 6)
        if fs.index >= 6:
            assert not report and "cam2" in report.problems[0]
            assert report.stagger_error_usec["cam2"] == 0  # depth moved with colour
            assert report.spread_usec >= 700 - 4


def test_health_flags_a_wrong_depth_delay(published):
    info, sets = _play(published.path, frames=[1])
    fs = sets[0]
    fs.frames["cam1"].depth_timestamp_usec += 160  # one slot off: lasers would collide
    report = check_sync(fs, info)
    assert not report.ok and report.stagger_error_usec["cam1"] == 160
    assert "cam1" in report.problems[0]


def test_corrupt_colour_does_not_decode_and_depth_is_intact(published, station):
    _, clean = _play(published.path)
    _, sets = _play(published.path, faults=[Corrupt("cam1", frame=4)])
    bad = sets[3].frames["cam1"]
    assert bad.color_is_encoded
    assert cv2.imdecode(np.frombuffer(bad.color, np.uint8), cv2.IMREAD_COLOR) is None
    np.testing.assert_array_equal(bad.depth, clean[3].frames["cam1"].depth)
    np.testing.assert_array_equal(sets[3].frames["cam0"].color, published.rgb["cam0", 4])
    # From an MJPEG spool, too.
    _, spooled = _play(station.path, faults=[Corrupt("cam0", frame=2)])
    data = spooled[1].frames["cam0"].color
    assert data != station.spool_color["cam0", 2]
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is None
    good = spooled[0].frames["cam0"].color
    assert cv2.imdecode(np.frombuffer(good, np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)


def test_corrupt_jpeg_even_for_a_large_image():
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (270, 480, 3), dtype=np.uint8), (5, 5), 0)
    data = cv2.imencode(".jpg", img)[1].tobytes()
    assert cv2.imdecode(np.frombuffer(corrupt_jpeg(data, rng), np.uint8), cv2.IMREAD_COLOR) is None


def test_faults_recorded_through_the_writer_are_journaled(published, tmp_path):
    with ReplayRig(published.path, faults=[Drop("cam0", [2]), Corrupt("cam3", 3)],
                   frames=[1, 2, 3], host_start_nsec=HOST_START_NSEC) as rig:
        with SessionWriter(tmp_path / "rec", rig.info, name="rec", scene="s",
                           capture_settings={}) as writer:
            records = [writer.append(fs) for fs in rig]
    assert [r["status"] for r in records] == ["complete", "incomplete", "incomplete"]
    assert records[1]["missing"]["cam0"].startswith("dropped")
    assert "JPEG" in records[2]["cameras"]["cam3"]["error"]
    s = open_session(tmp_path / "rec")
    assert s.journal() == records
    # And the recording replays in turn, now from its spool.
    info, sets = _play(tmp_path / "rec")
    assert [c.depth_delay_off_color_usec for c in info.cameras] == [-240, -80, 80, 240]
    assert sets[1].missing == {"cam0": "not in the source session"}
    np.testing.assert_array_equal(sets[0].frames["cam2"].color, published.rgb["cam2", 1])
    assert sets[0].frames["cam2"].depth_geometry is DepthGeometry.COLOR_UNDISTORTED


# ---- IR --------------------------------------------------------------------------------------

def test_spooled_ir_is_delivered_where_the_frame_has_it(tmp_path, make_session):
    made = make_session(tmp_path, name="plain", n_cameras=2, frame_numbers=(1, 2))
    rng = np.random.default_rng(5)
    irs = {}
    root = tmp_path / "ir"
    with SessionWriter(root, made.rig, name="ir", scene="s", capture_settings={"ir": True}) as w:
        for fs in made.framesets:
            n = fs.index + 1
            for cam, f in fs.frames.items():
                if (cam, n) != ("cam1", 2):
                    f.ir = irs[cam, n] = rng.integers(0, 65536, f.depth.shape, dtype=np.uint16)
            w.append(fs)
    _, sets = _play(root)
    for fs in sets:
        for cam, f in fs.frames.items():
            if (cam, fs.index) in irs:
                np.testing.assert_array_equal(f.ir, irs[cam, fs.index])
            else:
                assert f.ir is None
    _, sets = _play(root, ir=False)
    assert all(f.ir is None for fs in sets for f in fs.frames.values())
    from sim.replay import replay_report
    report = replay_report(root)
    assert {c: v["with_ir"] for c, v in report["cameras"].items()} == {"cam0": 2, "cam1": 1}


def test_published_scene_has_no_ir(published):
    _, sets = _play(published.path, frames=[1])
    assert all(f.ir is None for f in sets[0].frames.values())
