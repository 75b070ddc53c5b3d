"""Finalize: spool → dataset PNGs, resumable, byte-identical, honest about what is missing."""
from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pytest

from calibrate.camera import FactoryCalibration, Intrinsics
from capture.finalize import FINALIZE_NAME, finalize
from capture.register import register_depth, undistort_color
from capture.session import SessionError, depth_relpath, open_session, rgb_relpath


def _pngs(root):
    return sorted(p for p in (root / "rgbd").rglob("*.png"))


def _state(root) -> str:
    return json.loads((root / "session.json").read_text())["state"]


def _smooth_spool_depth(made):
    """The fixture spools random depth, which no 2×2 cell survives registration with; give
    each frame a tilted plane with a raised box (an edge) instead, so registration fills most
    of the image."""
    h, w = made.spool_depth["cam0", 1].shape
    y, x = np.mgrid[0:h, 0:w]
    for (cam, n) in made.spool_depth:
        d = (1500 + 10 * x + 5 * y + 37 * n).astype(np.uint16)
        d[h // 4:h // 2, w // 4:w // 2] -= 400
        np.save(made.path / "spool" / cam / f"{n}_depth.npy", d)
    return made


def _expected(root, cam, n):
    """What finalize must write for (cam, n): computed here from the spool with the functions
    of capture.register and the calibration open_session picks."""
    s = open_session(root)
    color, depth = s.read_spool(cam, n)
    img = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR)
    sc = s.cameras[cam]
    rgb = undistort_color(img, sc.intrinsics, sc.optimal.K)
    reg = register_depth(depth, s.rig.camera(cam).factory, sc.optimal.K, sc.optimal.size)
    return rgb, reg


def test_pngs_are_undistorted_colour_and_registered_depth(tmp_path, make_session):
    # dataset=True: the fixture's own (random) rgbd PNGs are there and must be replaced.
    made = _smooth_spool_depth(make_session(tmp_path))
    expected = {(c, n): _expected(made.path, c, n) for c in made.camera_names for n in (1, 2, 3)}
    r = finalize(made.path, workers=1, progress=False)

    assert (r.framesets, r.camera_frames, r.written, r.skipped) == (3, 6, 6, 0)
    assert r.missing == [] and r.finalized and _state(made.path) == "finalized"
    s = open_session(made.path)
    for (cam, n), (rgb, reg) in expected.items():
        np.testing.assert_array_equal(s.read_rgb(cam, n), rgb)
        np.testing.assert_array_equal(s.read_depth(cam, n), reg)
    assert all((reg > 0).mean() > 0.5 for _, reg in expected.values())   # depth really registered
    rec = json.loads((made.path / FINALIZE_NAME).read_text())
    assert rec["state"] == "complete" and rec["written"] == 6 and rec["missing"] == []
    assert rec["calibration_source"] == {c: "camera_pose/intrinsics/testroom_config.json"
                                         for c in made.camera_names}


def test_resume_rewrites_only_the_missing_png(tmp_path, make_session):
    made = make_session(tmp_path, dataset=False)
    finalize(made.path, workers=1, progress=False)
    before = {p: (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes()) for p in _pngs(made.path)}
    gone = made.path / depth_relpath("cam1", 2)
    gone.unlink()
    r = finalize(made.path, workers=1, progress=False)

    assert (r.written, r.skipped, r.finalized) == (1, 5, True)
    for p, (ino, mtime, data) in before.items():
        assert p.read_bytes() == data
        if p != gone:
            assert (p.stat().st_ino, p.stat().st_mtime_ns) == (ino, mtime), p
    # A file cut short (no IEND) is not "complete": it is re-made too.
    cut = made.path / rgb_relpath("cam0", 3)
    cut.write_bytes(before[cut][2][:-20])
    r = finalize(made.path, workers=1, progress=False)
    assert (r.written, r.skipped) == (1, 5) and cut.read_bytes() == before[cut][2]


def test_progress_is_for_the_whole_take_with_an_eta(tmp_path, make_session, capsys):
    """A resumed run's bar counts the frames kept from before as done: its fraction and ETA are
    the session's, not only what this run has left."""
    made = make_session(tmp_path, dataset=False)
    finalize(made.path, workers=1, progress=False)
    for cam, n in (("cam0", 2), ("cam1", 3)):
        (made.path / depth_relpath(cam, n)).unlink()
    capsys.readouterr()
    r = finalize(made.path, workers=1, progress=True)
    assert (r.written, r.skipped) == (2, 4)
    bar = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()
    first, last = bar[0], bar[-1]
    assert f"finalize {made.path.name}" in first and " 4/6 " in first
    assert " 6/6 " in last and "camera-frame" in last
    assert re.search(r"\[\d\d:\d\d<\d\d:\d\d", last)        # elapsed<remaining: the ETA


def test_pngs_record_the_writer_that_made_them(tmp_path, make_session):
    """The default PNGs are capture.png's, and the record says which deflate made them (the
    bytes differ between ISA-L and zlib); --png-compression still means OpenCV's."""
    from capture.png import deflate_name
    made = make_session(tmp_path, dataset=False)
    finalize(made.path, workers=1, progress=False)
    png = json.loads((made.path / FINALIZE_NAME).read_text())["params"]["png"]
    assert png == {"library": "station", "deflate": deflate_name(), "rgb": {"level": 1, "filter": "SUB"},
                   "depth": {"level": 1, "filter": "UP"}}
    finalize(made.path, workers=1, progress=False, png_compression=3)
    png = json.loads((made.path / FINALIZE_NAME).read_text())["params"]["png"]
    assert png["library"] == "cv2" and png["rgb"]["compression"] == 3


def test_byte_identical_across_copies_and_worker_counts(tmp_path, make_session):
    made = _smooth_spool_depth(make_session(tmp_path, dataset=False))
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(made.path, a)
    shutil.copytree(made.path, b)
    finalize(a, workers=1, progress=False)
    rb = finalize(b, workers=2, progress=False)        # the spawn pool path
    assert rb.workers == 2 and rb.finalized

    files_a = sorted(p.relative_to(a) for p in _pngs(a)) + [FINALIZE_NAME]
    assert len(files_a) == 13
    assert files_a == sorted(p.relative_to(b) for p in _pngs(b)) + [FINALIZE_NAME]
    for rel in files_a:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_new_calibration_redoes_everything(tmp_path, make_session):
    made = _smooth_spool_depth(make_session(tmp_path, dataset=False))
    finalize(made.path, workers=1, progress=False)
    old = {p: p.read_bytes() for p in _pngs(made.path)}
    first_K = {c: made.optimal[k].K for k, c in enumerate(made.camera_names)}
    cal = {"cameras": [{"name": cam, "serial": made.serials[k], "image_size": [64, 48],
                        "K": made.intrinsics[k].K.tolist(), "dist": made.intrinsics[k].dist.tolist(),
                        "K_optimal": (made.optimal[k].K * [[0.9], [0.9], [1]]).tolist()}
                       for k, cam in enumerate(made.camera_names)]}
    (made.path / "calibration.json").write_text(json.dumps(cal))
    # Until it is re-finalized, the session's images keep the intrinsics they were made with.
    stale = open_session(made.path)
    for cam, K in stale.rgbd_intrinsics().items():
        np.testing.assert_allclose(K, first_K[cam])
        assert not np.allclose(stale.cameras[cam].optimal.K, K)
    r = finalize(made.path, workers=1, progress=False)

    assert (r.written, r.skipped) == (6, 0)
    assert all(p.read_bytes() != data for p, data in old.items())
    rgb, reg = _expected(made.path, "cam1", 2)
    s = open_session(made.path)
    np.testing.assert_array_equal(s.read_rgb("cam1", 2), rgb)
    np.testing.assert_array_equal(s.read_depth("cam1", 2), reg)
    assert json.loads((made.path / FINALIZE_NAME).read_text())["calibration_source"]["cam0"] == "calibration.json"
    for k, (cam, K) in enumerate(s.rgbd_intrinsics().items()):
        np.testing.assert_allclose(K, cal["cameras"][k]["K_optimal"])


def test_corrupt_colour_and_missing_spool_are_recorded_not_skipped(tmp_path, make_session):
    made = make_session(tmp_path, dataset=False)
    jpg = made.path / "spool" / "cam1" / "2_color.jpg"
    jpg.write_bytes(b"\xff\xd8" + bytes(200) + b"\xff\xd9")      # markers intact, no image in it
    (made.path / "spool" / "cam0" / "3_depth.npy").unlink()
    r = finalize(made.path, workers=1, progress=False, drop_spool=True)

    assert [(m.camera, m.n) for m in r.missing] == [("cam0", 3), ("cam1", 2)]
    assert "spool file missing" in r.missing[0].why and "depth" in r.missing[0].why
    assert str(jpg) in r.missing[1].why and "does not decode" in r.missing[1].why
    assert r.written == 4 and not r.finalized and _state(made.path) == "recorded"
    assert not (made.path / rgb_relpath("cam1", 2)).exists()
    rec = json.loads((made.path / FINALIZE_NAME).read_text())
    assert rec["state"] == "incomplete" and rec["written"] == 4
    assert [(m["camera"], m["n"]) for m in rec["missing"]] == [("cam0", 3), ("cam1", 2)]
    # drop_spool was asked for, but the spool stays while anything is missing.
    assert not r.spool_dropped and "have no dataset PNGs" in r.spool_kept_why
    assert (made.path / "spool" / "cam1" / "1_color.jpg").exists()
    # The failed frames are retried on the next run (and fail again, still reported).
    r2 = finalize(made.path, workers=1, progress=False)
    assert (r2.written, r2.skipped, len(r2.missing)) == (0, 4, 2)


def test_drop_spool_after_verifying_every_png(tmp_path, make_session):
    made = make_session(tmp_path, dataset=False)
    finalize(made.path, workers=1, progress=False)
    # A PNG with a damaged IDAT still looks complete (header, IEND) but fails its CRC: a resume
    # re-makes it from the spool instead of keeping it, then the drop goes ahead.
    bad = made.path / rgb_relpath("cam0", 2)
    good = bad.read_bytes()
    data = bytearray(good)
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    r = finalize(made.path, workers=1, progress=False, drop_spool=True)
    assert (r.skipped, r.written, r.spool_dropped, r.finalized) == (5, 1, True, True)
    assert bad.read_bytes() == good
    assert not (made.path / "spool").exists()
    assert not open_session(made.path).has_spool
    assert json.loads((made.path / FINALIZE_NAME).read_text())["spool_dropped"] is True
    # Same parameters: nothing to do, still finalized. Other parameters: impossible, said so.
    r = finalize(made.path, workers=1, progress=False)
    assert (r.written, r.skipped, r.finalized, r.spool_dropped) == (0, 6, True, True)
    with pytest.raises(SessionError, match="spool was dropped"):
        finalize(made.path, workers=1, progress=False, png_compression=6)


def test_after_the_spool_is_dropped_only_the_same_calibration_runs(tmp_path, make_session):
    made = make_session(tmp_path, dataset=False)
    cal = _true_calibration(made)
    cal_path = _write_cal(tmp_path / "cal.json", cal)
    assert finalize(made.path, workers=1, progress=False, calibration=cal_path, drop_spool=True).spool_dropped
    kept = {p: p.read_bytes() for p in made.path.rglob("*") if p.is_file()}
    assert finalize(made.path, workers=1, progress=False).skipped == 6        # the recorded one: nothing to do
    cal["cameras"][0]["depth_to_color"][0][3] += 0.001
    _write_cal(cal_path, cal)
    with pytest.raises(SessionError, match=r"spool was dropped.*\['cam0'\]"):
        finalize(made.path, workers=1, progress=False, calibration=cal_path)
    with pytest.raises(SessionError, match="spool was dropped.*factory"):
        finalize(made.path, workers=1, progress=False, factory=True)
    assert {p: p.read_bytes() for p in made.path.rglob("*") if p.is_file()} == kept


def test_refuses_a_session_still_recording(tmp_path, make_session):
    made = make_session(tmp_path, dataset=False)
    manifest = json.loads((made.path / "session.json").read_text())
    manifest["state"] = "recording"
    (made.path / "session.json").write_text(json.dumps(manifest))
    with pytest.raises(SessionError, match="recording"):
        finalize(made.path, workers=1, progress=False)


# --------------------------------------------------------------------------------------------
# finalize with a calibration (issue 13, item 4)
# --------------------------------------------------------------------------------------------

def _rot_y(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _true_calibration(made) -> dict:
    """A calibration.json whose colour lenses are the fixture's calibrated ones and whose depth
    lenses and depth→colour are 'the truth': each deliberately off the factory's (2° and 2 cm
    on depth→colour, 1 % on the depth focal length), so registering with one or the other
    gives visibly different depth."""
    cams = []
    for k, cam in enumerate(made.camera_names):
        f = made.rig.camera(cam).factory
        K_depth = f.depth.K.copy()
        K_depth[:2, :2] *= 1.01
        K_depth[0, 2] += 0.5
        d2c = f.depth_to_color.copy()
        d2c[:3, :3] = _rot_y(2.0 + k) @ d2c[:3, :3]
        d2c[:3, 3] += [0.02, -0.01, 0.005]
        cams.append({"name": cam, "serial": made.serials[k], "image_size": [64, 48],
                     "K": made.intrinsics[k].K.tolist(), "dist": made.intrinsics[k].dist.tolist(),
                     "K_optimal": made.optimal[k].K.tolist(), "world_to_camera": made.world_to_camera[k].tolist(),
                     "depth": {"image_size": [32, 24], "K": K_depth.tolist(), "dist": (f.depth.dist * 1.1).tolist()},
                     "depth_to_color": d2c.tolist(), "depth_source": "calibrated"})
    return {"cameras": cams}


def _expected_with(root, cal_cam: dict, cam, n):
    """rgb and registered depth of (cam, n) computed here from the spool and the calibration's
    numbers with capture.register's functions (undistort to K_optimal, register with its depth
    lens and depth→colour)."""
    s = open_session(root)
    color, depth = s.read_spool(cam, n)
    img = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR)
    lens = Intrinsics(*cal_cam["image_size"], np.array(cal_cam["K"]), np.array(cal_cam["dist"]))
    K_opt = np.array(cal_cam["K_optimal"])
    d = cal_cam["depth"]
    reg_cal = FactoryCalibration(lens, Intrinsics(*d["image_size"], np.array(d["K"]), np.array(d["dist"])),
                                 np.array(cal_cam["depth_to_color"]))
    return undistort_color(img, lens, K_opt), register_depth(depth, reg_cal, K_opt, lens.size)


def _files(root):
    return {p: (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes()) for p in _pngs(root)}


def _write_cal(path, cal):
    path.write_text(json.dumps(cal))
    return path


def test_calibration_registers_with_its_depth_lens_and_depth_to_color(tmp_path, make_session):
    made = _smooth_spool_depth(make_session(tmp_path, dataset=False))
    cal = _true_calibration(made)
    cal_path = _write_cal(tmp_path / "calibration.json", cal)
    pooled = tmp_path / "pooled"
    shutil.copytree(made.path, pooled)
    r = finalize(made.path, workers=1, progress=False, calibration=cal_path)
    assert finalize(pooled, workers=2, progress=False, calibration=cal_path).workers == 2   # the spawn pool path
    for p in _pngs(made.path):
        assert (pooled / p.relative_to(made.path)).read_bytes() == p.read_bytes(), p

    assert (r.written, r.skipped, r.finalized) == (6, 0, True)
    assert r.calibration == str(cal_path.resolve()) and len(r.calibration_digest) == 64
    assert r.notes == []
    s = open_session(made.path)
    for k, cam in enumerate(made.camera_names):
        factory = made.rig.camera(cam).factory
        for n in (1, 2, 3):
            rgb, reg = _expected_with(made.path, cal["cameras"][k], cam, n)
            np.testing.assert_array_equal(s.read_rgb(cam, n), rgb)
            np.testing.assert_array_equal(s.read_depth(cam, n), reg)
            _, depth = s.read_spool(cam, n)
            with_factory = register_depth(depth, factory, made.optimal[k].K, (64, 48))
            both = (reg > 0) & (with_factory > 0)
            assert (reg > 0).mean() > 0.4 and both.mean() > 0.3
            assert (reg[both] != with_factory[both]).mean() > 0.5      # the registration really moved
        # The images, finalize's record, session.json and camera_pose/ all say the same K and lens.
        np.testing.assert_array_equal(s.rgbd_intrinsics()[cam], cal["cameras"][k]["K_optimal"])
        np.testing.assert_array_equal(s.cameras[cam].optimal.K, cal["cameras"][k]["K_optimal"])
        np.testing.assert_array_equal(s.cameras[cam].intrinsics.dist, cal["cameras"][k]["dist"])
        np.testing.assert_array_equal(s.cameras[cam].world_to_camera, cal["cameras"][k]["world_to_camera"])
    rec = json.loads((made.path / FINALIZE_NAME).read_text())
    assert rec["calibration"]["path"] == str(cal_path.resolve())
    assert rec["calibration"]["digest"] == r.calibration_digest
    assert rec["calibration"]["cameras"]["cam1"] == {"colour": str(cal_path.resolve()), "depth_source": "calibrated",
                                                     "depth": str(cal_path.resolve()),
                                                     "depth_to_color": str(cal_path.resolve())}
    assert set(rec["camera_digests"]) == {"cam0", "cam1"}
    manifest = json.loads((made.path / "session.json").read_text())
    assert manifest["calibration"]["path"] == str(cal_path.resolve())
    assert manifest["calibration"]["digest"] == r.calibration_digest
    assert sorted(manifest["calibration"]["camera_pose"]) == [
        "camera_pose/extrinsics/extrinsics_testroom.npy", "camera_pose/intrinsics/testroom_config.json"]
    # The camera_pose/ the fixture had is kept beside, for --factory.
    assert (made.path / "camera_pose/intrinsics/testroom_config.json.before_calibration").is_file()


def test_recalibration_remakes_exactly_the_cameras_that_changed(tmp_path, make_session):
    made = _smooth_spool_depth(make_session(tmp_path, dataset=False))
    plain = tmp_path / "plain"
    shutil.copytree(made.path, plain)
    finalize(plain, workers=1, progress=False)
    cal = _true_calibration(made)
    cal_path = _write_cal(tmp_path / "cal.json", cal)
    first = finalize(made.path, workers=1, progress=False, calibration=cal_path)
    before = _files(made.path)

    # Same calibration again (given, or remembered by session.json): nothing is touched.
    for again in (finalize(made.path, workers=1, progress=False, calibration=cal_path),
                  finalize(made.path, workers=1, progress=False)):
        assert (again.written, again.skipped, again.remade_cameras) == (0, 6, [])
        assert again.calibration_digest == first.calibration_digest
        assert _files(made.path) == before

    # cam1's depth→colour recalibrated: only cam1's frames are re-made, cam0's stay untouched.
    T = np.array(cal["cameras"][1]["depth_to_color"])
    T[:3, 3] += [0.003, 0.0, 0.0]
    cal["cameras"][1]["depth_to_color"] = T.tolist()
    _write_cal(cal_path, cal)
    r = finalize(made.path, workers=1, progress=False, calibration=cal_path)
    assert r.remade_cameras == ["cam1"] and r.written_per_camera == {"cam0": 0, "cam1": 3}
    assert (r.written, r.skipped) == (3, 3) and r.calibration_digest != first.calibration_digest
    after = _files(made.path)
    for p, old in before.items():
        if "/cam0/" in p.as_posix():
            assert after[p] == old, p
        elif "trans_depth" in p.as_posix():
            assert after[p][2] != old[2], p
        else:
            assert after[p][2] == old[2], p            # cam1's colour did not change: same bytes
    s = open_session(made.path)
    for n in (1, 2, 3):
        _, reg = _expected_with(made.path, cal["cameras"][1], "cam1", n)
        np.testing.assert_array_equal(s.read_depth("cam1", n), reg)

    # Back to the factory: the session is again exactly what a plain finalize makes of it.
    r = finalize(made.path, workers=1, progress=False, factory=True)
    assert r.calibration is None and r.written == 6
    assert "calibration" not in json.loads((made.path / "session.json").read_text())
    for rel in [p.relative_to(plain) for p in plain.rglob("*") if p.is_file() and "spool" not in p.parts]:
        assert (made.path / rel).read_bytes() == (plain / rel).read_bytes(), rel
    assert not list(made.path.rglob("*.before_calibration"))


def test_calibration_without_depth_keys_keeps_the_factory_registration(tmp_path, make_session, capsys):
    from capture.cli import main
    made = _smooth_spool_depth(make_session(tmp_path, dataset=False))
    cal = _true_calibration(made)
    for c in cal["cameras"]:
        del c["depth"], c["depth_to_color"], c["depth_source"]
    cal_path = _write_cal(tmp_path / "c.json", cal)
    capsys.readouterr()
    assert main(["finalize", str(made.path), "--calibration", str(cal_path), "--workers", "1", "--quiet"]) == 0
    out, err = capsys.readouterr()
    r = json.loads(out)
    assert r["calibration"] == str(cal_path.resolve()) and r["written"] == 6
    assert r["sources"]["cam0"]["depth"] == r["sources"]["cam0"]["depth_to_color"] == "factory"
    assert r["sources"]["cam0"]["colour"] == str(cal_path.resolve())
    assert len(r["notes"]) == 2 and all("factory" in note and "c.json" in note for note in r["notes"])
    assert err.count("factory depth and depth_to_color") == 2
    s = open_session(made.path)
    _, depth = s.read_spool("cam1", 2)
    np.testing.assert_array_equal(s.read_depth("cam1", 2), register_depth(
        depth, made.rig.camera("cam1").factory, made.optimal[1].K, (64, 48)))


def test_calibration_of_the_undistorted_images_keeps_their_colour(tmp_path, make_session):
    made = _smooth_spool_depth(make_session(tmp_path, dataset=False))
    cal = _true_calibration(made)
    cal_path = _write_cal(tmp_path / "cal.json", cal)
    finalize(made.path, workers=1, progress=False, calibration=cal_path)
    before = _files(made.path)
    # Made from rgbd/: K = the images' K_optimal, no distortion; cam0's depth→colour moved.
    undist = json.loads(json.dumps(cal))
    for c in undist["cameras"]:
        c["K"], c["dist"] = c["K_optimal"], [0.0] * 8
    T = np.array(undist["cameras"][0]["depth_to_color"])
    T[:3, 3] += [-0.004, 0.002, 0.0]
    undist["cameras"][0]["depth_to_color"] = T.tolist()
    r = finalize(made.path, workers=1, progress=False, calibration=_write_cal(tmp_path / "undist.json", undist))

    assert r.remade_cameras == ["cam0"] and any("colour is kept" in note for note in r.notes)
    s = open_session(made.path)
    for n in (1, 2, 3):
        assert (made.path / rgb_relpath("cam0", n)).read_bytes() == before[made.path / rgb_relpath("cam0", n)][2]
        _, reg = _expected_with(made.path, {**cal["cameras"][0], "depth_to_color": T.tolist()}, "cam0", n)
        np.testing.assert_array_equal(s.read_depth("cam0", n), reg)
    np.testing.assert_array_equal(s.rgbd_intrinsics()["cam0"], cal["cameras"][0]["K_optimal"])


def _bad(cal, what):
    c0 = cal["cameras"][0]
    if what == "names":
        c0["name"] = "cam5"
    elif what == "size":
        c0["image_size"] = [128, 96]
    elif what == "nan":
        c0["K"][0][0] = float("nan")
    elif what == "depth_size":
        c0["depth"]["image_size"] = [64, 48]
    elif what == "not_rigid":
        c0["depth_to_color"][0][0] = 1.5
    elif what == "undistorted_elsewhere":
        c0["K"], c0["dist"] = (np.array(c0["K_optimal"]) * [[1.1], [1.1], [1]]).tolist(), [0.0] * 8
    elif what == "serial":
        c0["serial"] = "999"
    return cal


@pytest.mark.parametrize("what, says", [
    ("names", "cam5"), ("size", "128×96"), ("nan", "NaN"), ("depth_size", "depth.image_size"),
    ("not_rigid", "rigid"), ("undistorted_elsewhere", "dist is all zero"), ("serial", "serial")])
def test_bad_calibration_is_one_line_exit_2_and_touches_nothing(tmp_path, make_session, capsys, what, says):
    from capture.cli import main
    made = make_session(tmp_path, dataset=False)
    finalize(made.path, workers=1, progress=False)
    before = {p: p.read_bytes() for p in made.path.rglob("*") if p.is_file()}
    bad = tmp_path / "bad_calibration.json"
    bad.write_text(json.dumps(_bad(_true_calibration(made), what)))     # NaN is written as JSON NaN
    capsys.readouterr()
    rc = main(["finalize", str(made.path), "--calibration", str(bad), "--workers", "1", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and str(bad) in err and says in err, err
    assert "Traceback" not in err
    assert {p: p.read_bytes() for p in made.path.rglob("*") if p.is_file()} == before


def _sim_true_calibration(src) -> tuple[dict, dict]:
    """A calibration.json holding the simulator's true lenses, depth→colour and poses."""
    gt = json.loads((src / "ground_truth" / "cameras.json").read_text())
    cams = []
    for c in gt["cameras"]:
        col, dep = c["color"], c["depth"]
        cams.append({"name": c["name"], "serial": c["serial"], "image_size": [col["width_px"], col["height_px"]],
                     "K": col["K"], "dist": col["dist"], "K_optimal": c["K_optimal"],
                     "world_to_camera": c["world_to_color"],
                     "depth": {"image_size": [dep["width_px"], dep["height_px"]], "K": dep["K"], "dist": dep["dist"]},
                     "depth_to_color": c["depth_to_color"], "depth_source": "calibrated"})
    return {"cameras": cams}, gt


def sim_registration_errors_mm(session, src, gt) -> dict[str, np.ndarray]:
    """Registered depth minus the true depth (mm), per camera over both frames, compared where
    the file says each pixel looks: the true z map (raw colour geometry, true lens) is resampled
    to the K the rgbd/ images claim. The unit's true depth bias is taken out of the measured
    depth first, so what is left is registration and noise."""
    s = open_session(session)
    Ks = s.rgbd_intrinsics()
    unit_mm = json.loads((src / "ground_truth" / "sim.json").read_text())["depth_unit_m"] * 1e3
    out = {}
    for c in gt["cameras"]:
        cam, col, dm = c["name"], c["color"], c["depth_model"]
        m1, m2 = cv2.initUndistortRectifyMap(np.array(col["K"]), np.array(col["dist"]), None, Ks[cam],
                                             (col["width_px"], col["height_px"]), cv2.CV_32FC1)
        errs = []
        for n in s.camera_frames(cam):
            z_true = cv2.imread(str(src / "ground_truth" / "depth" / cam / f"{n}_color.png"), cv2.IMREAD_UNCHANGED)
            z_true = cv2.remap(z_true.astype(np.float64) * unit_mm, m1, m2, cv2.INTER_NEAREST)
            z = s.read_depth(cam, n).astype(np.float64)
            ok = (z > 0) & (z_true > 0)
            errs.append((z[ok] - dm["offset_mm"]) / dm["scale"] - z_true[ok])
        out[cam] = np.concatenate(errs)
    return out


def test_sim_true_calibration_registers_closer_than_the_factory(sim_capture, tmp_path):
    """On a simulated capture whose units report an imperfect factory calibration, finalizing
    with the true calibration puts the registered depth on the true surface (median signed
    error ≈ 0 once the depth bias is out; what is left is sensor noise) and closer to it than
    the factory registration, camera by camera."""
    cal, gt = _sim_true_calibration(sim_capture)
    assert json.loads((sim_capture / "ground_truth" / "sim.json").read_text())["factory_error"] == "typical"
    cal_path = _write_cal(tmp_path / "true_calibration.json", cal)
    runs = {}
    for name, kw in (("factory", {"factory": True}), ("true", {"calibration": cal_path})):
        session = tmp_path / name
        shutil.copytree(sim_capture, session, ignore=shutil.ignore_patterns("ground_truth", "photogrammetry"))
        assert finalize(session, workers=1, progress=False, **kw).finalized
        runs[name] = sim_registration_errors_mm(session, sim_capture, gt)
    medians = {name: {cam: float(np.median(np.abs(e))) for cam, e in errs.items()} for name, errs in runs.items()}
    print("median |registered − true depth| mm (bias removed):", json.dumps(medians))
    print("signed median mm:", json.dumps({name: {cam: float(np.median(e)) for cam, e in errs.items()}
                                           for name, errs in runs.items()}))
    for cam in runs["true"]:
        assert abs(np.median(runs["true"][cam])) < 0.5, cam
        assert medians["true"][cam] < medians["factory"][cam], cam
    assert sum(medians["true"].values()) < 0.6 * sum(medians["factory"].values())
