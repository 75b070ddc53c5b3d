"""The Kinect backend against a fake pyk4a 1.5: configuration, start order, locking, chain
checks and iteration with a failing device."""
import sys
import time

import cv2
import numpy as np
import pytest

import fake_pyk4a as fk
from capture.device import DepthGeometry, DeviceError, Rig, Role
from capture.kinect import PYK4A_MISSING, KinectConfig, KinectRig, discover

MASTER = "000111201512"
SUBS = ["000222201512", "000333201512", "000444201512"]


def chain(n_subordinates: int = 3, master_index: int = 1):
    """A daisy chain cabled correctly, the master not at SDK index 0; temperatures differ."""
    subs = [fk.FakeDevice(s, sync_in=True, sync_out=(k < n_subordinates - 1), temperature_c=31.0 + k)
            for k, s in enumerate(SUBS[:n_subordinates])]
    master = fk.FakeDevice(MASTER, sync_in=False, sync_out=True, temperature_c=29.5,
                           depth_to_color_t_mm=(-32.1, -2.0, 4.0))
    devices = list(subs)
    devices.insert(min(master_index, len(devices)), master)
    return devices


@pytest.fixture
def k4a(fake_k4a):
    """The fake pyk4a on a correctly cabled chain of four (master at SDK index 1)."""
    return fake_k4a(chain())


def settings(**kw) -> KinectConfig:
    base = dict(master_serial=MASTER, exposure_usec=8000, white_balance_k=4500, gain=10,
                powerline_hz=50, capture_timeout_s=0.5)
    base.update(kw)
    return KinectConfig(**base)


def make_rig(k4a, **kw) -> KinectRig:
    return KinectRig(settings(**kw), sleep=lambda s: k4a.record("sleep", s))


def expected_unpack(delay_usec, sync, fps=fk.FPS.FPS_30):
    return (fk.ImageFormat.COLOR_MJPG, fk.ColorResolution.RES_1080P, fk.DepthMode.NFOV_UNBINNED, fps,
            True, delay_usec, sync, 0, False)


# ---- configuration ---------------------------------------------------------------------------------

def test_each_of_four_devices_gets_its_exact_config(k4a):
    rig = make_rig(k4a)
    with rig:
        info = rig.info
    order = [MASTER] + SUBS
    delays = [-240, -80, 80, 240]
    assert [c.serial for c in info.cameras] == order
    assert [c.name for c in info.cameras] == ["cam0", "cam1", "cam2", "cam3"]
    assert [c.role for c in info.cameras] == [Role.MASTER] + [Role.SUBORDINATE] * 3
    assert [c.depth_delay_off_color_usec for c in info.cameras] == delays
    assert all(c.subordinate_delay_off_master_usec == 0 for c in info.cameras)
    for serial, delay in zip(order, delays):
        sync = fk.WiredSyncMode.MASTER if serial == MASTER else fk.WiredSyncMode.SUBORDINATE
        assert k4a.device(serial).config.unpack() == expected_unpack(delay, sync), serial
    # every handle releases the GIL (thread_safe=False), or one blocked reader stalls the rest
    rig_handles = [e for e in k4a.events("init")][-4:]
    assert all(thread_safe is False for _, _, thread_safe in rig_handles)
    assert (info.backend, info.fps, info.color_resolution, info.color_format, info.depth_mode) == \
        ("kinect", 30.0, "1080P", "MJPG", "NFOV_UNBINNED")


def test_depth_delay_step_200_spreads_the_lasers_wider(k4a):
    with make_rig(k4a, depth_delay_step_usec=200) as rig:
        assert [c.depth_delay_off_color_usec for c in rig.info.cameras] == [-300, -100, 100, 300]
    assert [k4a.device(s).config.depth_delay_off_color_usec for s in [MASTER] + SUBS] == [-300, -100, 100, 300]


def test_depth_delay_step_below_160_is_refused():
    with pytest.raises(ValueError, match="160"):
        KinectConfig(master_serial=MASTER, depth_delay_step_usec=100)


@pytest.mark.parametrize("bad", [dict(fps=25), dict(powerline_hz=55), dict(white_balance_k=4505),
                                 dict(gain=300), dict(exposure_usec=40000), dict(serials=[MASTER, MASTER])])
def test_bad_settings_are_refused_with_the_field_named(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        KinectConfig(master_serial=MASTER, **bad)


def test_fps_15(k4a):
    with make_rig(k4a, fps=15) as rig:
        assert rig.info.fps == 15.0
    for serial in [MASTER] + SUBS:
        assert k4a.device(serial).config.camera_fps == fk.FPS.FPS_15


def test_factory_calibration_in_opencv_form_and_metres(k4a):
    with make_rig(k4a) as rig:
        cam0 = rig.info.cameras[0].factory
    d = k4a.device(MASTER)
    cx, cy, fx, fy = d.color_norm
    assert cam0.color.size == (1920, 1080) and cam0.depth.size == (640, 576)
    np.testing.assert_allclose(cam0.color.K, [[fx * 1920, 0, cx * 1920 - 0.5], [0, fy * 1080, cy * 1080 - 0.5],
                                              [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(cam0.color.dist, d.color_dist, rtol=1e-5)   # k1 k2 p1 p2 k3 k4 k5 k6
    np.testing.assert_allclose(cam0.depth.dist, d.depth_dist, rtol=1e-5)
    np.testing.assert_allclose(cam0.depth_to_color[:3, 3], np.array(d.depth_to_color_t_mm) / 1000, atol=1e-7)
    np.testing.assert_allclose(cam0.depth_to_color[:3, :3], d.depth_to_color_R, atol=1e-6)
    R = cam0.depth_to_color[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_without_get_extrinsic_parameters_the_point_mapping_gives_the_same_pose(fake_k4a):
    k4a = fake_k4a(chain(), extrinsics_api=False)
    with make_rig(k4a) as rig:
        T = rig.info.cameras[0].factory.depth_to_color
    d = k4a.device(MASTER)
    np.testing.assert_allclose(T[:3, 3], np.array(d.depth_to_color_t_mm) / 1000, atol=1e-6)
    np.testing.assert_allclose(T[:3, :3], d.depth_to_color_R, atol=1e-5)


# ---- start order and locking -----------------------------------------------------------------------

def test_subordinates_start_before_the_master(k4a):
    with make_rig(k4a):
        starts = [serial for _, serial in k4a.events("start")]
    assert sorted(starts[:3]) == sorted(SUBS)
    assert starts[3] == MASTER and len(starts) == 4


def test_auto_exposure_settles_then_every_device_locks_the_same_manual_settings(k4a):
    with make_rig(k4a):
        log = list(k4a.log)
    last_start = max(i for i, e in enumerate(log) if e[0] == "start")
    first_control = min(i for i, e in enumerate(log) if e[0] == "color_control")
    assert first_control > last_start                      # nothing is set before every device runs
    sleep_at = [i for i, e in enumerate(log) if e[0] == "sleep"]
    assert [log[i] for i in sleep_at] == [("sleep", 1.0)]
    before = [e[1:] for e in log[:sleep_at[0]] if e[0] == "color_control"]
    after = [e[1:] for e in log[sleep_at[0]:] if e[0] == "color_control"]
    for serial in [MASTER] + SUBS:
        assert [(c, m) for s, c, m, _ in before if s == serial] == \
            [("EXPOSURE_TIME_ABSOLUTE", "AUTO"), ("WHITEBALANCE", "AUTO")], serial
        assert [(c, m, v) for s, c, m, v in after if s == serial] == [
            ("POWERLINE_FREQUENCY", "MANUAL", 1), ("EXPOSURE_TIME_ABSOLUTE", "MANUAL", 8000),
            ("WHITEBALANCE", "MANUAL", 4500), ("GAIN", "MANUAL", 10)], serial


def test_60_hz_mains_uses_the_sdk_code_2_and_the_settle_time_is_configurable(k4a):
    with make_rig(k4a, powerline_hz=60, exposure_usec=8330, auto_exposure_settle_s=0.25) as rig:
        assert rig.locked_exposure_usec == {f"cam{k}": 8330 for k in range(4)}
    assert k4a.events("sleep") == [("sleep", 0.25)]
    powerline = {e[1]: e[4] for e in k4a.events("color_control") if e[2] == "POWERLINE_FREQUENCY"}
    assert powerline == {s: 2 for s in [MASTER] + SUBS}


def test_imu_temperature_is_read_per_device(k4a):
    with make_rig(k4a) as rig:
        assert rig.temperatures_c == {"cam0": 29.5, "cam1": 31.0, "cam2": 32.0, "cam3": 33.0}
    assert {e[1] for e in k4a.events("get_imu_sample")} == {MASTER, *SUBS}


# ---- chain checks ----------------------------------------------------------------------------------

def assert_nothing_started_and_all_closed(k4a):
    assert k4a.events("start") == []
    assert all(d.holder is None for d in k4a.devices)


def test_master_without_sync_out_is_refused_naming_it(fake_k4a):
    devices = chain()
    next(d for d in devices if d.serial == MASTER).sync_out = False
    k4a = fake_k4a(devices)
    with pytest.raises(DeviceError, match=f"master Kinect {MASTER} has nothing in Sync Out") as e:
        make_rig(k4a).open()
    assert "\n" not in str(e.value)
    assert_nothing_started_and_all_closed(k4a)


def test_master_with_sync_in_is_refused(fake_k4a):
    devices = chain()
    next(d for d in devices if d.serial == MASTER).sync_in = True
    k4a = fake_k4a(devices)
    with pytest.raises(DeviceError, match=f"master Kinect {MASTER} has a cable in Sync In"):
        make_rig(k4a).open()
    assert_nothing_started_and_all_closed(k4a)


def test_subordinate_without_sync_in_is_refused_naming_it(fake_k4a):
    devices = chain()
    next(d for d in devices if d.serial == SUBS[1]).sync_in = False
    k4a = fake_k4a(devices)
    with pytest.raises(DeviceError, match=f"subordinate Kinect {SUBS[1]} has nothing in Sync In") as e:
        make_rig(k4a).open()
    assert MASTER not in str(e.value) and SUBS[0] not in str(e.value)
    assert_nothing_started_and_all_closed(k4a)


def test_master_serial_not_connected_is_named(k4a):
    with pytest.raises(DeviceError, match="master Kinect 999999999999 is not connected"):
        make_rig(k4a, master_serial="999999999999").open()
    assert_nothing_started_and_all_closed(k4a)


def test_configured_serial_not_connected_is_named(k4a):
    with pytest.raises(DeviceError, match="Kinect 000555201512 .* is not connected"):
        make_rig(k4a, serials=[MASTER, "000555201512"]).open()


def test_several_devices_need_a_master_serial(k4a):
    with pytest.raises(DeviceError, match="no master_serial"):
        make_rig(k4a, master_serial=None).open()


def test_configured_serials_set_the_camera_order(k4a):
    order = [SUBS[2], MASTER, SUBS[0]]
    with make_rig(k4a, serials=order) as rig:
        assert [c.serial for c in rig.info.cameras] == order
        assert [c.role for c in rig.info.cameras] == [Role.SUBORDINATE, Role.MASTER, Role.SUBORDINATE]
        assert [c.depth_delay_off_color_usec for c in rig.info.cameras] == [-160, 0, 160]
    assert k4a.device(SUBS[1]).config is None                 # the unlisted device is left alone


def test_single_device_runs_standalone_without_sync_cables(fake_k4a):
    k4a = fake_k4a([fk.FakeDevice(MASTER)])
    with make_rig(k4a, master_serial=None) as rig:
        assert rig.info.cameras[0].role is Role.STANDALONE
        assert rig.info.cameras[0].depth_delay_off_color_usec == 0
        fs = next(iter(rig))
    assert k4a.device(MASTER).config.unpack() == expected_unpack(0, fk.WiredSyncMode.STANDALONE)
    assert fs.complete and list(fs.frames) == ["cam0"]


def test_discover_lists_index_and_serial_and_releases_the_devices(k4a):
    assert discover() == [(0, SUBS[0]), (1, MASTER), (2, SUBS[1]), (3, SUBS[2])]
    assert all(d.holder is None for d in k4a.devices)


def test_frames_on_an_injected_clock_come_at_the_frame_rate_without_waiting(fake_k4a):
    clock = fk.ManualClock(start_s=50.0)
    bus = fake_k4a([fk.FakeDevice(MASTER)], clock=clock, latency_usec=2000, timestamp_origin_usec=500_000)
    import pyk4a
    dev = pyk4a.PyK4A(pyk4a.Config(camera_fps=pyk4a.FPS.FPS_30, wired_sync_mode=pyk4a.WiredSyncMode.STANDALONE))
    dev.start()
    caps = [dev.get_capture() for _ in range(3)]
    # frame k at k/30 s after the start: device time from the origin, system time + the latency
    assert [c.color_timestamp_usec for c in caps] == [500_000 + round(k * 1e6 / 30) for k in range(3)]
    assert [c.color_system_timestamp_nsec for c in caps] == [int(50.0 * 1e9) + round(k * 1e9 / 30) + 2_000_000
                                                             for k in range(3)]
    assert clock.now_s() == pytest.approx(50.0 + 2 / 30, abs=1e-3)   # slept on the clock until frame 2, no further
    clock.advance(1.0)                                      # 30 frames later: the queue keeps the newest 60
    assert dev.get_capture().color_timestamp_usec == 500_000 + round(3 * 1e6 / 30)
    dev.stop()
    assert bus.events("start") == [("start", MASTER)] and bus.events("stop") == [("stop", MASTER)]


def test_pyk4a_missing_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyk4a", None)
    with pytest.raises(DeviceError) as e:
        KinectRig(settings()).open()
    assert str(e.value) == PYK4A_MISSING == \
        "pyk4a is not installed: pip install 'station[kinect]' (needs the Azure Kinect SDK)"
    with pytest.raises(DeviceError, match="pyk4a is not installed"):
        discover()


# ---- iteration -------------------------------------------------------------------------------------

def test_iteration_yields_complete_framesets_of_four_cameras(k4a):
    rig = make_rig(k4a)
    assert isinstance(rig, Rig)
    got = []
    with rig:
        delays = {c.name: c.depth_delay_off_color_usec for c in rig.info.cameras}
        for fs in rig:
            got.append(fs)
            if len(got) == 5:
                break
    assert all(fs.complete for fs in got)
    assert [fs.index for fs in got] == [1, 2, 3, 4, 5]
    now = time.time_ns()
    for fs in got:
        assert sorted(fs.frames) == ["cam0", "cam1", "cam2", "cam3"]
        assert len({f.color_timestamp_usec for f in fs.frames.values()}) == 1   # colour together
        for name, f in fs.frames.items():
            assert f.color_is_encoded and isinstance(f.color, bytes)
            assert cv2.imdecode(np.frombuffer(f.color, np.uint8), cv2.IMREAD_COLOR).shape == (18, 32, 3)
            assert f.depth.dtype == np.uint16 and f.depth.shape == (576, 640)
            assert f.depth_geometry is DepthGeometry.DEPTH_CAMERA
            assert f.depth_timestamp_usec - f.color_timestamp_usec == delays[name]
            assert abs(f.host_timestamp_nsec - now) < 2e9          # on the time.time_ns() clock
            assert f.exposure_usec == 8000
            assert f.temperature_c == rig.temperatures_c[name]
    stamps = [fs.frames["cam0"].color_timestamp_usec for fs in got]
    assert np.all(np.diff(stamps) > 0)
    stops = [serial for _, serial in k4a.events("stop")]
    assert stops[0] == MASTER and sorted(stops[1:]) == sorted(SUBS)
    assert all(d.holder is None and not d.running for d in k4a.devices)


def test_a_device_that_times_out_is_reported_missing_and_the_others_keep_going(fake_k4a):
    devices = chain()
    next(d for d in devices if d.serial == SUBS[1]).fault = fk.Fault("timeout", after_captures=4)
    k4a = fake_k4a(devices)
    rig = make_rig(k4a, capture_timeout_s=0.2, fps=15)   # 15 fps: more slack on a busy machine
    got = []
    deadline = time.monotonic() + 8.0
    with rig:
        lost = rig.info.cameras[2].name
        assert rig.info.cameras[2].serial == SUBS[1]
        for fs in rig:
            got.append(fs)
            gone = [g for g in got if "timeout" in g.missing.get(lost, "")]
            if len(gone) >= 5 or time.monotonic() > deadline:
                break
    assert any(fs.complete for fs in got)
    gone = [fs for fs in got if "timeout" in fs.missing.get(lost, "")]
    assert len(gone) >= 5
    assert SUBS[1] in gone[0].missing[lost]
    for fs in gone:
        assert sorted(fs.frames) == sorted({"cam0", "cam1", "cam2", "cam3"} - {lost})
        assert list(fs.missing) == [lost]
    assert all(d.holder is None for d in k4a.devices)


def test_a_new_iteration_replaces_one_left_with_break(k4a):
    with make_rig(k4a) as rig:
        first = next(iter(rig))
        again = next(iter(rig))           # the first iteration's readers are stopped and replaced
        assert first.complete and again.complete
        assert again.frames["cam0"].color_timestamp_usec > first.frames["cam0"].color_timestamp_usec
        assert len([t for t in rig._threads if t.is_alive()]) == 4
    assert rig._threads == []


def test_station_capture_record_drives_the_kinect_chain_end_to_end(k4a, tmp_path):
    import json as _json
    from capture.cli import main
    from capture.session import open_session
    config = tmp_path / "station.json"
    config.write_text(_json.dumps({"kinect": {"master_serial": MASTER, "auto_exposure_settle_s": 0.0}}))
    out = tmp_path / "rec"
    assert main(["record", "--rig", "kinect", "--config", str(config), "--session", str(out),
                 "--seconds", "0.3", "--quiet"]) == 0
    s = open_session(out)
    j = s.journal()
    assert len(j) == 9 and all(r["status"] == "complete" for r in j)
    assert s.rig.cameras[0].serial == MASTER and [c.depth_delay_off_color_usec for c in s.rig.cameras] == [-240, -80, 80, 240]
    color, depth = s.read_spool("cam2", 5)
    assert cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR) is not None and depth.dtype == np.uint16
    assert s.manifest["capture"]["exposure_usec"] == KinectConfig().exposure_usec
    assert "assembly" in s.manifest


# ---- IR --------------------------------------------------------------------------------------------

def test_with_ir_every_frame_carries_its_captures_ir_image(k4a):
    with make_rig(k4a, ir=True) as rig:
        serial = {c.name: c.serial for c in rig.info.cameras}
        # completeness is another test's; a busy machine may leave a frameset incomplete
        got = [fs for fs, _ in zip(rig, range(12)) if fs.complete][:3]
    assert len(got) == 3
    for fs in got:
        for name, f in fs.frames.items():
            assert f.ir.dtype == np.uint16 and f.ir.shape == f.depth.shape == (576, 640)
            assert f.ir.flags.owndata             # a copy: the SDK reuses its buffers
            # The fake's image for this device's capture: a wall at depth_mm, counts ∝ 1/z².
            dev = k4a.device(serial[name])
            centre = f.ir[250:326, 280:360].astype(float)
            expected = fk.FAKE_IR_DN_AT_1M * 0.6 / (dev.depth_mm / 1000) ** 2
            assert abs(np.median(centre) - expected) < 0.05 * expected
            assert (f.ir == 65535).any() and (f.ir == 0).any()
        # each camera's image is its own capture's, not a shared buffer
        assert len({f.ir.tobytes() for f in fs.frames.values()}) == 4


def test_without_ir_frames_carry_none_and_ir_can_be_asked_before_iterating(k4a):
    rig = make_rig(k4a)
    assert rig.ir is False and KinectConfig().capture_settings()["ir"] is False
    with rig:
        assert all(f.ir is None for f in next(iter(rig)).frames.values())
        rig.set_ir(True)                  # an open rig: from the next capture on
        fs = next(iter(rig))
        assert fs.frames and all(f.ir is not None for f in fs.frames.values())


def test_a_capture_without_ir_is_still_a_usable_frame(fake_k4a, caplog):
    devices = chain()
    devices[0].ir = False
    k4a = fake_k4a(devices)
    with make_rig(k4a, ir=True) as rig:
        name = next(c.name for c in rig.info.cameras if c.serial == devices[0].serial)
        # a busy machine may start the chain with an incomplete frameset
        sets = [fs for fs, _ in zip(rig, range(10)) if fs.complete][:3]
    assert len(sets) >= 2
    for fs in sets:
        assert fs.frames[name].ir is None and fs.frames[name].error is None
        assert all(f.ir is not None for cam, f in fs.frames.items() if cam != name)
    said = [r for r in caplog.records if "without an IR image" in r.getMessage()]
    assert len(said) == 1 and devices[0].serial in said[0].getMessage()      # once, not per capture


def test_station_capture_record_ir_keeps_the_kinects_ir(k4a, tmp_path):
    import json as _json
    from capture.cli import main
    from capture.session import open_session
    config = tmp_path / "station.json"
    config.write_text(_json.dumps({"kinect": {"master_serial": MASTER, "auto_exposure_settle_s": 0.0}}))
    out = tmp_path / "rec"
    assert main(["record", "--rig", "kinect", "--config", str(config), "--session", str(out),
                 "--seconds", "0.2", "--ir", "--quiet"]) == 0
    s = open_session(out)
    assert s.manifest["capture"]["ir"] is True
    j = s.journal()
    assert len(j) == 6
    for r in j:
        for cam, entry in r["cameras"].items():
            ir = s.read_spool_ir(cam, r["index"])
            _, depth = s.read_spool(cam, r["index"])
            assert entry["files"]["ir"] and ir.shape == depth.shape and ir.dtype == np.uint16
            assert np.median(ir[250:326, 280:360]) > 100
