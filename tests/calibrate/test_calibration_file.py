"""The calibration record and its file (calibrate.calibration): one parser, same bytes back."""
from __future__ import annotations

import json

import numpy as np
import pytest

from calibrate.calibration import (CALIBRATION_NAME, FORMAT, FORMAT_VERSION, CalibrationError, read_calibration,
                                   write_calibration)
from calibrate.camera import look_at


def _rig_document() -> dict:
    """A calibration.json as ``station-calibrate rig`` writes it: typed keys, diagnostics around
    them, a raw-depth camera whose depth keys come after the diagnostics."""
    K = [[918.5, 0.0, 955.25], [0.0, 917.75, 548.5], [0.0, 0.0, 1.0]]
    cams = []
    for k in range(2):
        T = look_at([1.5 * k, -2.0, 1.2], [0.0, 0.0, 1.0])
        c = {"name": f"cam{k}", "serial": f"00{k}", "image_size": [1920, 1080], "K": K,
             "dist": [0.5, -2.25, 0.0, 0.0, 1.5, 0.25, -2.0, 1.25], "K_optimal": K, "world_to_camera": T.tolist(),
             "rms_px": 0.125, "n_views": 12, "pose_std": {"rotation_deg": 0.01, "translation_mm": 0.5},
             "rejected_views": {"3": "corners are collinear"}}
        if k == 1:
            c.update({"depth": {"image_size": [640, 576], "K": [[504.0, 0.0, 320.5], [0.0, 504.25, 330.0],
                                                                  [0.0, 0.0, 1.0]], "dist": [0.0] * 8},
                      "depth_to_color": np.eye(4).tolist(), "depth_source": "ir",
                      "factory": {"depth_to_color": np.eye(4).tolist()}})
        cams.append(c)
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "date": "2026-01-02T03:04:05Z",
            "board": "charuco:5x7:0.04:0.03:DICT_4X4_50", "world": "cam0", "source": "images",
            "cameras": cams, "pairs": [{"a": "cam0", "b": "cam1", "rms_px": 0.2}], "rms_px": 0.125,
            "loop_closure": {"rotation_deg": None, "translation_mm": None, "cycles": []}}


def test_a_rig_file_reads_typed_and_writes_back_byte_for_byte(tmp_path):
    doc = _rig_document()
    src = tmp_path / "in.json"
    src.write_text(json.dumps(doc, indent=2) + "\n")
    cal = read_calibration(src)
    assert cal.names == ["cam0", "cam1"] and cal.world == "cam0" and cal.format_version == FORMAT_VERSION
    c0, c1 = cal.cameras
    assert c0.color.size == (1920, 1080) and c0.color.K[0, 0] == 918.5 and c0.serial == "000"
    np.testing.assert_array_equal(c0.world_to_camera, np.asarray(doc["cameras"][0]["world_to_camera"]))
    assert c0.depth is None and c0.depth_to_color is None
    assert c1.depth.size == (640, 576) and c1.depth.K[1, 1] == 504.25
    assert c1.extra["depth_source"] == "ir"
    (tmp_path / "out").mkdir()
    out = write_calibration(tmp_path / "out", cal)
    assert out == tmp_path / "out" / CALIBRATION_NAME
    assert out.read_bytes() == src.read_bytes()


def test_pose_only_documents_and_their_poses(tmp_path):
    T = look_at([0.0, -2.0, 1.0], [0.0, 0.0, 1.0])
    cal = read_calibration({"cameras": [{"name": "cam0", "K": np.eye(3).tolist(), "world_to_camera": T.tolist()},
                                        {"name": "cam1", "K": np.eye(3).tolist()}]})
    assert list(cal.poses()) == ["cam0"]
    np.testing.assert_array_equal(cal.poses()["cam0"], T)
    with pytest.raises(CalibrationError, match=r"cameras\[1\] lacks 'world_to_camera'"):
        cal.require_poses()
    with pytest.raises(CalibrationError, match="no image_size"):
        cal.camera("cam0").color
    moved = cal.cameras[0].with_pose(np.eye(4))
    assert moved.to_dict()["world_to_camera"] == np.eye(4).tolist() and "dist" not in moved.to_dict()


@pytest.mark.parametrize("doc, says", [
    ({"cameras": []}, "no 'cameras' list"),
    ({"cameras": [{"K": np.eye(3).tolist()}]}, "lacks 'name'"),
    ({"cameras": [{"name": "cam0", "K": [[1, 0], [0, 1]]}]}, "K must be 3×3"),
    ({"cameras": [{"name": "cam0", "K": np.eye(3).tolist(), "world_to_camera": np.eye(3).tolist()}]},
     "world_to_camera must be 4×4"),
    ({"cameras": [{"name": "cam0", "K": np.eye(3).tolist(), "image_size": [64.5, 48]}]}, "image_size must be"),
    ({"format_version": FORMAT_VERSION + 1, "cameras": [{"name": "cam0", "K": np.eye(3).tolist()}]},
     "newer than this station reads"),
])
def test_malformed_files_are_refused_naming_the_file(tmp_path, doc, says):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=says) as e:
        read_calibration(tmp_path / "bad.json")
    assert str(path) in str(e.value)


def test_unreadable_json_is_a_calibration_error(tmp_path):
    (tmp_path / CALIBRATION_NAME).write_text("{")
    with pytest.raises(CalibrationError, match="invalid JSON"):
        read_calibration(tmp_path)
