"""Session format: round trips, the published layout, validation, the journal."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from capture.device import CameraFrame, DepthGeometry, FrameSet
from capture.session import (CONFIG_SCALE, SessionError, SessionWriter, open_session,
                             read_camera_pose, write_camera_pose)


def _assert_one_line_naming(excinfo, fragment: str) -> None:
    msg = str(excinfo.value)
    assert "\n" not in msg
    assert fragment in msg, msg


# ---- round trip -----------------------------------------------------------------------------

def test_station_round_trip_images_calibration_and_manifest(tmp_path, make_session):
    made = make_session(tmp_path)
    s = open_session(made.path)

    assert s.name == "session"
    assert s.camera_names == made.camera_names
    assert s.frame_numbers == made.frame_numbers
    assert s.manifest["state"] == "recorded"
    assert s.manifest["format"] == "station-session" and s.manifest["format_version"] == 1
    assert s.manifest["capture"] == made.capture_settings
    assert s.manifest["scene"] == made.scene
    assert s.rig.to_dict() == made.rig.to_dict()
    for k, cam in enumerate(made.camera_names):
        for n in made.frame_numbers:
            np.testing.assert_array_equal(s.read_rgb(cam, n), made.rgb[cam, n])
            depth = s.read_depth(cam, n)
            assert depth.dtype == np.uint16
            np.testing.assert_array_equal(depth, made.depth[cam, n])
        c = s.cameras[cam]
        assert c.serial == made.serials[k]
        np.testing.assert_allclose(c.intrinsics.K, made.intrinsics[k].K, rtol=0, atol=1e-12)
        np.testing.assert_allclose(c.intrinsics.dist, made.intrinsics[k].dist, rtol=0, atol=1e-15)
        np.testing.assert_allclose(c.optimal.K, made.optimal[k].K, rtol=0, atol=1e-12)
        assert not np.any(c.optimal.dist)
        assert c.intrinsics.size == (64, 48)
        np.testing.assert_allclose(c.world_to_camera, made.world_to_camera[k], rtol=0, atol=0)
    assert s.scene == made.scene


def test_spool_round_trip_is_verbatim(tmp_path, make_session):
    made = make_session(tmp_path)
    s = open_session(made.path)
    assert s.has_spool
    for (cam, n), jpg in made.spool_color.items():
        color, depth = s.read_spool(cam, n)
        assert color == jpg
        assert depth.dtype == np.uint16
        np.testing.assert_array_equal(depth, made.spool_depth[cam, n])


def test_journal_round_trip(tmp_path, make_session):
    made = make_session(tmp_path)
    journal = open_session(made.path).journal()
    assert [r["index"] for r in journal] == [1, 2, 3]
    for rec, fs in zip(journal, made.framesets):
        assert rec["status"] == "complete" and rec["missing"] == {}
        assert rec["rig_index"] == fs.index
        assert rec["host_timestamp_nsec"] == min(f.host_timestamp_nsec for f in fs.frames.values())
        for cam, f in fs.frames.items():
            entry = rec["cameras"][cam]
            assert entry["color_timestamp_usec"] == f.color_timestamp_usec
            assert entry["depth_timestamp_usec"] == f.depth_timestamp_usec
            assert entry["host_timestamp_nsec"] == f.host_timestamp_nsec
            assert entry["exposure_usec"] == f.exposure_usec
            assert entry["temperature_c"] == f.temperature_c
            assert entry["depth_geometry"] == "depth_camera"
            assert (made.path / entry["files"]["color"]).read_bytes() == f.color
            np.testing.assert_array_equal(np.load(made.path / entry["files"]["depth"]), f.depth)


def test_config_json_is_at_twice_image_scale_with_named_distortion(tmp_path, make_session):
    made = make_session(tmp_path)
    cfg = json.loads((made.path / "camera_pose/intrinsics/testroom_config.json").read_text())
    assert cfg["camera_config"] == {str(k): s for k, s in enumerate(made.serials)}
    for k, serial in enumerate(made.serials):
        entry = cfg["device_calibration"][serial]
        K, Ko, d = made.intrinsics[k].K, made.optimal[k].K, made.intrinsics[k].dist
        assert entry["intrinsics"] == {"fx": 2 * K[0, 0], "fy": 2 * K[1, 1],
                                       "cx": 2 * K[0, 2], "cy": 2 * K[1, 2]}
        assert entry["optimal_intrinsics"]["cx"] == 2 * Ko[0, 2]
        # OpenCV order is k1 k2 p1 p2 k3 k4 k5 k6.
        assert [entry["distortion"][key] for key in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")] \
            == d.tolist()
    poses = np.load(made.path / "camera_pose/extrinsics/extrinsics_testroom.npy")
    assert poses.shape == (2, 4, 4)
    np.testing.assert_array_equal(poses, made.world_to_camera)


def test_png_compression_level_is_a_parameter(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    img = np.zeros((48, 64, 3), np.uint8)  # compressible, unlike the fixture's noise
    img[:, :, 1] = np.arange(64, dtype=np.uint8)
    sizes = {}
    for level in (0, 9):
        w = SessionWriter(tmp_path / f"l{level}", made.rig, name="x", scene="s",
                          capture_settings={}, png_compression=level)
        with w:
            rgb_path, _ = w.write_dataset_frame("cam0", 1, img, made.depth["cam0", 1])
        sizes[level] = rgb_path.stat().st_size
        np.testing.assert_array_equal(cv2.imread(str(rgb_path)), img)
    # Level 0 stores the pixels raw (at least width × height × 3 bytes); level 9 compresses.
    assert sizes[0] >= img.size > sizes[9]


# ---- the published layout -------------------------------------------------------------------

def _published_config(serials, intr_4k, opt_4k, dist):
    return {"camera_config": {str(k): s for k, s in enumerate(serials)},
            "device_calibration": {
                s: {"intrinsics": dict(zip(("fx", "fy", "cx", "cy"), intr_4k[k])),
                    "distortion": dict(zip(("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), dist[k])),
                    "optimal_intrinsics": dict(zip(("fx", "fy", "cx", "cy"), opt_4k[k]))}
                for k, s in enumerate(serials)}}


def test_published_scene_reads_with_4k_config_halved_by_multiplication(tmp_path):
    scene_dir = tmp_path / "arena_scene1_100"
    serials = ["000111", "000222"]
    for k in range(2):
        for sub in ("rgb", "trans_depth"):
            (scene_dir / "rgbd" / f"cam{k}" / sub).mkdir(parents=True)
        for n in (1, 2):
            rgb = np.full((1080, 1920, 3), 10 * n + k, np.uint8)
            depth = np.full((1080, 1920), 1000 * n + k, np.uint16)
            cv2.imwrite(str(scene_dir / "rgbd" / f"cam{k}" / "rgb" / f"{n}.png"), rgb)
            cv2.imwrite(str(scene_dir / "rgbd" / f"cam{k}" / "trans_depth" / f"{n}_depth.png"), depth)
    intr_4k = [(3000.0, 3001.0, 1919.5, 1079.5), (2990.5, 2991.5, 1921.0, 1081.25)]
    opt_4k = [(2900.0, 2901.0, 1917.5, 1077.5), (2890.0, 2891.0, 1923.0, 1083.0)]
    dist = [(0.1, -0.2, 0.001, 0.002, 0.3, 0.01, 0.02, 0.03),
            (0.4, -0.5, 0.003, 0.004, 0.6, 0.04, 0.05, 0.06)]
    pose_dir = tmp_path / "camera_pose"
    (pose_dir / "intrinsics").mkdir(parents=True)
    (pose_dir / "extrinsics").mkdir()
    (pose_dir / "intrinsics" / "arena_config.json").write_text(
        json.dumps(_published_config(serials, intr_4k, opt_4k, dist)))
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, :3, 3] = [1.0, 0.0, 0.5]
    np.save(pose_dir / "extrinsics" / "extrinsics_arena.npy", poses)

    s = open_session(scene_dir, camera_pose_dir=pose_dir)
    assert s.manifest is None and s.rig is None
    assert s.name == "arena_scene1_100" and s.scene == "arena"
    assert s.camera_names == ["cam0", "cam1"] and s.frame_numbers == [1, 2]
    cam0 = s.cameras["cam0"]
    assert cam0.optimal.K[0, 2] == 958.75 and cam0.intrinsics.K[0, 2] == 959.75  # not 959
    assert cam0.intrinsics.K[1, 2] == 539.75
    assert cam0.intrinsics.size == (1920, 1080)
    for k in range(2):
        c = s.cameras[f"cam{k}"]
        assert c.serial == serials[k]
        np.testing.assert_array_equal(
            [c.intrinsics.K[0, 0], c.intrinsics.K[1, 1], c.intrinsics.K[0, 2], c.intrinsics.K[1, 2]],
            np.array(intr_4k[k]) / CONFIG_SCALE)
        np.testing.assert_array_equal(
            [c.optimal.K[0, 0], c.optimal.K[1, 1], c.optimal.K[0, 2], c.optimal.K[1, 2]],
            np.array(opt_4k[k]) / CONFIG_SCALE)
        # Distortion does not scale with resolution; names map to OpenCV order.
        np.testing.assert_array_equal(c.intrinsics.dist, dist[k])
        np.testing.assert_array_equal(c.world_to_camera, poses[k])
        np.testing.assert_array_equal(s.read_rgb(f"cam{k}", 2), np.full((1080, 1920, 3), 20 + k))
        np.testing.assert_array_equal(s.read_depth(f"cam{k}", 1), np.full((1080, 1920), 1000 + k))


def test_published_scene_takes_its_image_size_from_the_rgb(tmp_path, make_session):
    made = make_session(tmp_path, station=False, size_px=(40, 30))
    s = open_session(made.path)
    assert s.manifest is None
    for k, cam in enumerate(made.camera_names):
        assert s.cameras[cam].intrinsics.size == (40, 30)
        np.testing.assert_allclose(s.cameras[cam].optimal.K, made.optimal[k].K, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(s.read_rgb(cam, 3), made.rgb[cam, 3])


def test_frames_sort_numerically(tmp_path, make_session):
    made = make_session(tmp_path, station=False, frame_numbers=(10, 2, 1))
    s = open_session(made.path)
    assert s.frame_numbers == [1, 2, 10]
    assert s.camera_frames("cam1") == [1, 2, 10]
    np.testing.assert_array_equal(s.read_rgb("cam1", 10), made.rgb["cam1", 10])


def test_cameras_sort_numerically(tmp_path, make_session):
    made = make_session(tmp_path, station=False, n_cameras=11, frame_numbers=(1,),
                        size_px=(8, 6), camera_pose=False)
    write_camera_pose(made.path, "s", made.camera_names, made.serials, made.intrinsics,
                      made.optimal, np.tile(np.eye(4), (11, 1, 1)))
    s = open_session(made.path)
    assert s.camera_names == [f"cam{k}" for k in range(11)]
    assert s.cameras["cam10"].serial == made.serials[10]


def test_a_single_config_is_used_whatever_its_name(tmp_path, make_session):
    made = make_session(tmp_path, station=False, scene="some_other_name")
    s = open_session(made.path)
    assert s.scene == "some_other_name"
    np.testing.assert_array_equal(s.cameras["cam1"].world_to_camera, made.world_to_camera[1])


def test_several_scenes_need_a_choice(tmp_path, make_session):
    made = make_session(tmp_path, station=False, scene="alpha")
    shifted = made.world_to_camera.copy()
    shifted[:, 0, 3] += 1.0
    write_camera_pose(made.path, "beta", made.camera_names, made.serials, made.intrinsics,
                      made.optimal, shifted)
    with pytest.raises(SessionError) as e:
        open_session(made.path)
    _assert_one_line_naming(e, "intrinsics")
    assert "alpha" in str(e.value) and "beta" in str(e.value)
    s = open_session(made.path, scene="beta")
    np.testing.assert_array_equal(s.cameras["cam0"].world_to_camera, shifted[0])


def test_station_manifest_scene_picks_among_several(tmp_path, make_session):
    made = make_session(tmp_path, scene="alpha")
    write_camera_pose(made.path, "beta", made.camera_names, made.serials, made.intrinsics,
                      made.optimal, made.world_to_camera[::-1].copy())
    s = open_session(made.path)
    assert s.scene == "alpha"
    np.testing.assert_array_equal(s.cameras["cam0"].world_to_camera, made.world_to_camera[0])


def test_calibration_json_takes_precedence_over_camera_pose(tmp_path, make_session):
    made = make_session(tmp_path)
    K = [[70.0, 0, 30.25], [0, 71.0, 20.5], [0, 0, 1]]
    K_opt = [[69.0, 0, 31.0], [0, 69.0, 22.0], [0, 0, 1]]
    pose = np.eye(4)
    pose[2, 3] = 4.5
    cal = {"cameras": [{"name": cam, "serial": made.serials[k], "image_size": [64, 48], "K": K,
                        "dist": [0.5, 0.25, 0, 0, 0.125], "K_optimal": K_opt,
                        "world_to_camera": pose.tolist()}
                       for k, cam in enumerate(made.camera_names)]}
    (made.path / "calibration.json").write_text(json.dumps(cal))
    s = open_session(made.path)
    c = s.cameras["cam1"]
    np.testing.assert_array_equal(c.intrinsics.K, K)
    np.testing.assert_array_equal(c.intrinsics.dist, [0.5, 0.25, 0, 0, 0.125])
    np.testing.assert_array_equal(c.optimal.K, K_opt)
    np.testing.assert_array_equal(c.world_to_camera, pose)
    assert c.source.endswith("calibration.json")
    # An explicit camera_pose_dir is what the caller asked for.
    s2 = open_session(made.path, camera_pose_dir=made.path / "camera_pose")
    np.testing.assert_allclose(s2.cameras["cam1"].intrinsics.K, made.intrinsics[1].K, atol=1e-12)


def test_factory_calibration_when_nothing_else(tmp_path, make_session):
    made = make_session(tmp_path, camera_pose=False)
    s = open_session(made.path)
    for k, cam in enumerate(made.camera_names):
        c = s.cameras[cam]
        factory = made.rig.cameras[k].factory.color
        np.testing.assert_array_equal(c.intrinsics.K, factory.K)
        np.testing.assert_array_equal(c.intrinsics.dist, factory.dist)
        assert c.world_to_camera is None and c.source == "factory"


def test_spool_only_station_session_opens(tmp_path, make_session):
    made = make_session(tmp_path, dataset=False, camera_pose=False)
    s = open_session(made.path)
    assert s.frame_numbers == []
    assert s.spool_frames("cam0") == [1, 2, 3]


def test_read_camera_pose_scales_to_given_sizes(tmp_path, make_session):
    made = make_session(tmp_path, station=False)
    pose = read_camera_pose(made.path / "camera_pose", image_sizes_px=(128, 96))
    assert pose.intrinsics[0].size == (128, 96)
    np.testing.assert_allclose(pose.intrinsics[1].K, made.intrinsics[1].K, atol=1e-12)


# ---- validation -----------------------------------------------------------------------------

def _break_no_rgbd(made):
    shutil.rmtree(made.path / "rgbd")
    return "rgbd"


def _break_empty_camera(made):
    for p in (made.path / "rgbd/cam1/rgb").iterdir():
        p.unlink()
    return "cam1/rgb"


def _break_config_key(made):
    path = made.path / "camera_pose/intrinsics/testroom_config.json"
    cfg = json.loads(path.read_text())
    del cfg["device_calibration"][made.serials[1]]["optimal_intrinsics"]["cy"]
    path.write_text(json.dumps(cfg))
    return "testroom_config.json"


def _break_config_json(made):
    (made.path / "camera_pose/intrinsics/testroom_config.json").write_text("{not json")
    return "testroom_config.json"


def _break_extrinsics_shape(made):
    np.save(made.path / "camera_pose/extrinsics/extrinsics_testroom.npy", np.zeros((2, 3, 4)))
    return "extrinsics_testroom.npy"


def _break_extrinsics_count(made):
    np.save(made.path / "camera_pose/extrinsics/extrinsics_testroom.npy", np.tile(np.eye(4), (3, 1, 1)))
    return "extrinsics_testroom.npy"


@pytest.mark.parametrize("breaker", [_break_no_rgbd, _break_empty_camera, _break_config_key,
                                     _break_config_json, _break_extrinsics_shape,
                                     _break_extrinsics_count])
def test_broken_published_scene_raises_naming_the_file(tmp_path, make_session, breaker):
    made = make_session(tmp_path, station=False)
    fragment = breaker(made)
    with pytest.raises(SessionError) as e:
        open_session(made.path)
    _assert_one_line_naming(e, fragment)


def test_not_a_directory(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("x")
    for path in (f, tmp_path / "absent"):
        with pytest.raises(SessionError) as e:
            open_session(path)
        _assert_one_line_naming(e, str(path))


def test_published_scene_without_calibration_says_what_to_pass(tmp_path, make_session):
    made = make_session(tmp_path, station=False, camera_pose=False)
    with pytest.raises(SessionError) as e:
        open_session(made.path)
    _assert_one_line_naming(e, "camera_pose_dir")


@pytest.mark.parametrize("text, fragment", [
    ("{broken", "invalid JSON"),
    (None, "format_version 2"),
    ("[1, 2]", "JSON object"),
])
def test_broken_manifest(tmp_path, make_session, text, fragment):
    made = make_session(tmp_path)
    path = made.path / "session.json"
    if text is None:
        m = json.loads(path.read_text())
        m["format_version"] = 2
        text = json.dumps(m)
    path.write_text(text)
    with pytest.raises(SessionError) as e:
        open_session(made.path)
    _assert_one_line_naming(e, "session.json")
    assert fragment in str(e.value)


def test_corrupt_png_and_wrong_depth_dtype(tmp_path, make_session):
    made = make_session(tmp_path, station=False)
    rgb = made.path / "rgbd/cam0/rgb/2.png"
    rgb.write_bytes(rgb.read_bytes()[:200])
    depth = made.path / "rgbd/cam1/trans_depth/3_depth.png"
    cv2.imwrite(str(depth), made.depth["cam1", 3].astype(np.uint8))
    s = open_session(made.path)
    with pytest.raises(SessionError) as e:
        s.read_rgb("cam0", 2)
    _assert_one_line_naming(e, "cam0/rgb/2.png")
    assert "corrupt" in str(e.value)
    with pytest.raises(SessionError) as e:
        s.read_depth("cam1", 3)
    _assert_one_line_naming(e, "3_depth.png")
    assert "uint8" in str(e.value) and "uint16" in str(e.value)
    # Frames that are fine still read.
    np.testing.assert_array_equal(s.read_rgb("cam0", 1), made.rgb["cam0", 1])


def test_garbage_first_png_fails_at_open(tmp_path, make_session):
    made = make_session(tmp_path, station=False)
    (made.path / "rgbd/cam1/rgb/1.png").write_bytes(b"definitely not a png, just text")
    with pytest.raises(SessionError) as e:
        open_session(made.path)
    _assert_one_line_naming(e, "cam1/rgb/1.png")


def test_image_size_mismatch(tmp_path, make_session):
    made = make_session(tmp_path)
    cv2.imwrite(str(made.path / "rgbd/cam0/trans_depth/2_depth.png"), np.zeros((10, 12), np.uint16))
    s = open_session(made.path)
    with pytest.raises(SessionError) as e:
        s.read_depth("cam0", 2)
    _assert_one_line_naming(e, "2_depth.png")
    assert "12×10" in str(e.value)


def test_serial_mismatch_between_rig_and_config(tmp_path, make_session):
    made = make_session(tmp_path)
    write_camera_pose(made.path, made.scene, made.camera_names, made.serials[::-1],
                      made.intrinsics, made.optimal, made.world_to_camera)
    with pytest.raises(SessionError) as e:
        open_session(made.path)
    _assert_one_line_naming(e, "testroom_config.json")


def test_write_camera_pose_rejects_bad_names(tmp_path, make_session):
    made = make_session(tmp_path, station=False, camera_pose=False)
    with pytest.raises(SessionError):
        write_camera_pose(tmp_path, "s", ["cam0", "cam2"], made.serials, made.intrinsics,
                          made.optimal, np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(SessionError):
        write_camera_pose(tmp_path, "s", made.camera_names, made.serials, made.intrinsics,
                          made.optimal, np.eye(4))


# ---- the journal ----------------------------------------------------------------------------

def test_truncated_last_journal_line_is_ignored(tmp_path, make_session):
    made = make_session(tmp_path)
    path = made.path / "frames.jsonl"
    data = path.read_bytes()
    path.write_bytes(data + data.split(b"\n")[0][:37])  # a crash mid-append
    journal = open_session(made.path).journal()
    assert [r["index"] for r in journal] == [1, 2, 3]


def test_malformed_middle_journal_line_names_the_line(tmp_path, make_session):
    made = make_session(tmp_path)
    path = made.path / "frames.jsonl"
    lines = path.read_bytes().split(b"\n")
    lines[1] = lines[1][:25]
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(SessionError) as e:
        open_session(made.path).journal()
    _assert_one_line_naming(e, "frames.jsonl")
    assert "line 2" in str(e.value)


# ---- the writer -----------------------------------------------------------------------------

def _frame(cam, n, color, depth, ts=1000):
    return CameraFrame(cam, color, depth, DepthGeometry.DEPTH_CAMERA, ts, ts - 80, 5_000_000 + n)


def test_writer_refuses_a_non_empty_directory(tmp_path, make_session):
    made = make_session(tmp_path)
    with pytest.raises(SessionError) as e:
        SessionWriter(made.path, made.rig, name="again", scene="s", capture_settings={})
    _assert_one_line_naming(e, str(made.path))
    assert "not empty" in str(e.value)


def test_missing_and_errored_cameras_are_journaled_incomplete(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    jpg = cv2.imencode(".jpg", made.rgb["cam0", 1])[1].tobytes()
    depth = np.ones((24, 32), np.uint16)
    with SessionWriter(tmp_path / "w", made.rig, name="w", scene="s", capture_settings={}) as w:
        r1 = w.append(FrameSet(7, {"cam0": _frame("cam0", 1, jpg, depth)},
                               missing={"cam1": "dropped (expected device timestamp 1000 usec)"}))
        r2 = w.append(FrameSet(8, {"cam0": _frame("cam0", 2, jpg, depth)}))  # cam1 silently absent
        bad = _frame("cam1", 3, jpg, depth)
        bad.error = "sensor said so"
        r3 = w.append(FrameSet(9, {"cam0": _frame("cam0", 3, jpg[: len(jpg) // 2], depth), "cam1": bad}))
        r4 = w.append(FrameSet(10, {"cam0": _frame("cam0", 4, jpg, depth),
                                    "cam1": _frame("cam1", 4, jpg, None)}))
    assert [r["index"] for r in (r1, r2, r3, r4)] == [1, 2, 3, 4]
    assert all(r["status"] == "incomplete" for r in (r1, r2, r3, r4))
    assert r1["missing"] == {"cam1": "dropped (expected device timestamp 1000 usec)"}
    assert r2["missing"] == {"cam1": "absent from the frameset"}
    assert r3["cameras"]["cam1"]["error"] == "sensor said so"
    assert "truncated" in r3["cameras"]["cam0"]["error"]
    assert r4["cameras"]["cam1"]["error"] == "no depth image"
    assert r4["cameras"]["cam1"]["files"]["depth"] is None
    s = open_session(tmp_path / "w")
    assert s.journal() == [r1, r2, r3, r4]
    assert s.manifest["state"] == "recorded"
    # What the device delivered is kept, even when it is unusable.
    assert s.read_spool("cam0", 3)[0] == jpg[: len(jpg) // 2]


def test_decoded_colour_is_spooled_as_png(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    img, depth = made.rgb["cam1", 2], made.depth["cam1", 2]
    with SessionWriter(tmp_path / "w", made.rig, name="w", scene="s", capture_settings={}) as w:
        rec = w.append(FrameSet(0, {c: _frame(c, 1, img, depth) for c in made.camera_names}))
    assert rec["status"] == "complete"
    assert rec["cameras"]["cam1"]["files"]["color"] == "spool/cam1/1_color.png"
    color, d = open_session(tmp_path / "w").read_spool("cam1", 1)
    np.testing.assert_array_equal(color, img)
    np.testing.assert_array_equal(d, depth)


def test_exception_marks_the_session_crashed_and_resume_continues(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    jpg = cv2.imencode(".jpg", made.rgb["cam0", 1])[1].tobytes()
    depth = np.ones((24, 32), np.uint16)
    frames = {c: _frame(c, 1, jpg, depth) for c in made.camera_names}
    root = tmp_path / "w"
    with pytest.raises(RuntimeError):
        with SessionWriter(root, made.rig, name="w", scene="s", capture_settings={"gain": 3}) as w:
            w.append(FrameSet(0, frames))
            w.append(FrameSet(1, frames))
            raise RuntimeError("power cut")
    assert open_session(root).manifest["state"] == "crashed"
    # The crash also left half a journal line and a partial spool file.
    with open(root / "frames.jsonl", "ab") as f:
        f.write(b'{"index": 3, "status": "compl')
    (root / "spool/cam0/.3_color.jpg.tmp").write_bytes(b"\xff\xd8partial")
    with SessionWriter(root, made.rig, name="w", scene="s", capture_settings={}, resume=True) as w:
        assert open_session(root).manifest["state"] == "recording"
        rec = w.append(FrameSet(2, frames))
    assert rec["index"] == 3
    s = open_session(root)
    assert [r["index"] for r in s.journal()] == [1, 2, 3]
    assert s.manifest["state"] == "recorded" and s.manifest["capture"] == {"gain": 3}
    assert not (root / "spool/cam0/.3_color.jpg.tmp").exists()
    assert s.read_spool("cam1", 3)[0] == jpg


def test_set_state_validates(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    with SessionWriter(tmp_path / "w", made.rig, name="w", scene="s", capture_settings={}) as w:
        with pytest.raises(ValueError):
            w.set_state("exploded")
        w.set_state("finalized")
        assert open_session(tmp_path / "w").manifest["state"] == "finalized"


def test_write_dataset_frame_validates(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    with SessionWriter(tmp_path / "w", made.rig, name="w", scene="s", capture_settings={}) as w:
        with pytest.raises(SessionError) as e:
            w.write_dataset_frame("cam0", 1, made.rgb["cam0", 1], made.depth["cam0", 1].astype(np.float32))
        _assert_one_line_naming(e, "1_depth.png")
        with pytest.raises(SessionError):
            w.write_dataset_frame("cam0", 0, made.rgb["cam0", 1], made.depth["cam0", 1])
        with pytest.raises(SessionError):
            w.write_dataset_frame("cam9", 1, made.rgb["cam0", 1], made.depth["cam0", 1])


# ---- IR frames ------------------------------------------------------------------------------

def _ir_image(shape, rng) -> np.ndarray:
    """IR counts like the depth camera's: most of the range used, some saturated glints."""
    ir = rng.integers(0, 4000, shape, dtype=np.uint16)
    ir[rng.random(shape) < 0.01] = 65535
    return ir


def _write_with_ir(root, rig, ir_for, rng, n_frames=2):
    """Spool ``n_frames`` framesets of every rig camera; ``ir_for(cam, n)`` says which carry IR.
    Returns {(cam, n): (jpeg, depth, ir or None)} as written."""
    written = {}
    with SessionWriter(root, rig, name="ir", scene="s", capture_settings={"ir": True}) as w:
        for n in range(1, n_frames + 1):
            frames = {}
            for k, c in enumerate(rig.cameras):
                dw, dh = c.factory.depth.size
                ok, jpg = cv2.imencode(".jpg", rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
                depth = rng.integers(0, 5000, (dh, dw), dtype=np.uint16)
                ir = _ir_image((dh, dw), rng) if ir_for(c.name, n) else None
                written[c.name, n] = (jpg.tobytes(), depth, ir)
                frames[c.name] = CameraFrame(c.name, jpg.tobytes(), depth, DepthGeometry.DEPTH_CAMERA,
                                             1000 * n, 1000 * n + c.depth_delay_off_color_usec, 10**18 + n,
                                             ir=ir)
            w.append(FrameSet(n, frames))
    return written


def test_ir_spool_round_trip_and_the_journal_key_only_where_recorded(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    rng = np.random.default_rng(3)
    written = _write_with_ir(tmp_path / "ir", made.rig, lambda cam, n: (cam, n) != ("cam1", 2), rng)
    s = open_session(tmp_path / "ir")
    journal = {r["index"]: r for r in s.journal()}
    for (cam, n), (jpg, depth, ir) in written.items():
        files = journal[n]["cameras"][cam]["files"]
        got = s.read_spool_ir(cam, n)
        color, got_depth = s.read_spool(cam, n)
        assert color == jpg and np.array_equal(got_depth, depth)
        if ir is None:
            assert got is None and set(files) == {"color", "depth"}
        else:
            assert got.dtype == np.uint16 and np.array_equal(got, ir)
            assert list(files) == ["color", "depth", "ir"] and files["ir"] == f"spool/{cam}/{n}_ir.npy"
    assert s.spool_ir_frames("cam0") == [1, 2] and s.spool_ir_frames("cam1") == [1]
    # IR files are not colour/depth frames of their own
    assert s.spool_frames("cam1") == [1, 2]


def test_a_session_without_ir_writes_the_journal_it_always_did(tmp_path, make_session):
    """Without IR, the journal lines are byte-identical to the format before IR existed: the
    same keys, in the same order, and no IR files."""
    made = make_session(tmp_path, n_cameras=2, frame_numbers=(1, 2))
    for line in (made.path / "frames.jsonl").read_bytes().splitlines():
        rec = json.loads(line)
        for cam, entry in rec["cameras"].items():
            assert list(entry) == ["color_timestamp_usec", "depth_timestamp_usec", "host_timestamp_nsec",
                                   "exposure_usec", "temperature_c", "depth_geometry", "files"]
            n = rec["index"]
            assert entry["files"] == {"color": f"spool/{cam}/{n}_color.jpg", "depth": f"spool/{cam}/{n}_depth.npy"}
        assert json.dumps(rec, allow_nan=False, separators=(",", ":")).encode() == line
    s = open_session(made.path)
    assert not list(made.path.glob("spool/*/*_ir.npy"))
    assert all(s.read_spool_ir(c, 1) is None for c in s.camera_names)


def test_corrupt_or_wrong_size_ir_file_is_a_session_error_naming_it(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    _write_with_ir(tmp_path / "ir", made.rig, lambda cam, n: True, np.random.default_rng(4))
    s = open_session(tmp_path / "ir")
    path = tmp_path / "ir" / "spool" / "cam0" / "1_ir.npy"
    path.write_bytes(path.read_bytes()[:100])                      # cut short, as a crash leaves it
    with pytest.raises(SessionError) as e:
        s.read_spool_ir("cam0", 1)
    _assert_one_line_naming(e, str(path))
    dw, dh = made.rig.cameras[1].factory.depth.size
    other = tmp_path / "ir" / "spool" / "cam1" / "2_ir.npy"
    np.save(other, np.zeros((dh + 1, dw), np.uint16))
    with pytest.raises(SessionError) as e:
        s.read_spool_ir("cam1", 2)
    _assert_one_line_naming(e, str(other))
    assert f"{dw}×{dh}" in str(e.value)
    np.save(other, np.zeros((dh, dw), np.float32))
    with pytest.raises(SessionError) as e:
        s.read_spool_ir("cam1", 2)
    _assert_one_line_naming(e, "uint16")


def test_writer_refuses_ir_that_is_not_the_depth_cameras_image(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    dw, dh = made.rig.cameras[0].factory.depth.size
    depth = np.ones((dh, dw), np.uint16)
    ok, jpg = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    for bad, why in ((np.ones((dh, dw), np.float32), "uint16"), (np.ones((dh, dw + 2), np.uint16), "its depth")):
        with SessionWriter(tmp_path / f"w{why[:3]}", made.rig, name="x", scene="s", capture_settings={}) as w:
            frame = CameraFrame("cam0", jpg.tobytes(), depth, DepthGeometry.DEPTH_CAMERA, 0, 0, 0, ir=bad)
            with pytest.raises(SessionError) as e:
                w.append(FrameSet(1, {"cam0": frame}))
            _assert_one_line_naming(e, why)


def test_a_journaled_ir_file_that_is_gone_is_an_error_not_a_frame_without_ir(tmp_path, make_session):
    made = make_session(tmp_path, spool=False, dataset=False, camera_pose=False)
    _write_with_ir(tmp_path / "ir", made.rig, lambda cam, n: cam == "cam0", np.random.default_rng(5))
    path = tmp_path / "ir" / "spool" / "cam0" / "2_ir.npy"
    path.unlink()
    s = open_session(tmp_path / "ir")
    assert s.read_spool_ir("cam0", 1) is not None and s.read_spool_ir("cam1", 2) is None
    with pytest.raises(SessionError) as e:
        s.read_spool_ir("cam0", 2)
    _assert_one_line_naming(e, str(path))
